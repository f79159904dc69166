// The tolfarm dashboard: the farm (jobs, workers) at #/ and one job at #/jobs/<id>, refreshed every
// REFRESH ms (?refresh=<ms> in the page URL overrides it). Reads only the public REST API, with the
// bearer token saved in localStorage when the API has TOLFARM_API_TOKENS set.
"use strict";

const REFRESH = Number(new URLSearchParams(location.search).get("refresh")) || 1000;
const TERMINAL = new Set(["done", "failed", "cancelled"]);
const $ = (sel) => document.querySelector(sel);

// --- the API -------------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(status, body) {
    const d = body && body.detail;
    super(typeof d === "string" ? d : Array.isArray(d) ? d.map((e) => `${e.loc.join(".")}: ${e.msg}`).join("; ")
                                    : `HTTP ${status}`);
    this.status = status;
  }
}

async function api(path, options = {}) {
  const token = localStorage.getItem("tolfarm.token");
  const headers = token ? {Authorization: `Bearer ${token}`} : {};
  const resp = await fetch(path, {...options, headers: {...headers, ...(options.headers || {})}});
  if (!resp.ok) {
    const body = await resp.json().catch(() => null);
    if (resp.status === 401) notice(`${new ApiError(401, body).message}: enter an API token above`, true);
    throw new ApiError(resp.status, body);
  }
  return resp;
}

const json = async (path, options) => (await api(path, options)).json();

// One status line: what an action did, or why the last refresh failed (cleared by the next one).
function notice(text, fromRefresh = false) {
  const line = $("#notice");
  line.textContent = text || "";
  line.hidden = !text;
  line.dataset.fromRefresh = fromRefresh ? "1" : "";
}

// --- formatting ----------------------------------------------------------------------------------

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) (k in e && k !== "list") ? (e[k] = v) : e.setAttribute(k, v);
  e.append(...children);
  return e;
}

function duration(s) {
  // below a second in ms, as the CLI's service.cli.duration: a 3 ms stage read "0.0 s"
  if (s == null) return "–";
  if (s < 0.9995) {
    const ms = s * 1e3;
    return `${ms.toFixed(ms >= 9.95 ? 0 : ms >= 0.995 ? 1 : 2)} ms`;
  }
  if (s < 60) return `${s.toFixed(1)} s`;
  if (s < 3600) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
}

const number = (v, digits = 4) => (v == null ? "–" : Number(v).toPrecision(digits));

function progress(stage, p) {
  // Tasks done of the stage's total; the final stage also shows rays against the prediction.
  const total = p.tasks_total;
  const bar = el("progress", {max: total || 1, value: total ? p.tasks_done : 0,
                              className: `stage-${stage}`});
  const label = total == null ? "not planned" : `${p.tasks_done} / ${total} tasks`;
  const rays = p.rays_predicted ? `, ${(100 * p.rays_done / p.rays_predicted).toFixed(0)}% of rays` : "";
  return el("span", {className: "progress"}, bar, el("span", {className: "muted"}, ` ${label}${rays}`));
}

// --- the farm view -------------------------------------------------------------------------------

// The listing's newest jobs only: a page of 100 rows refreshed every second stays cheap on a farm
// that keeps thousands; #jobs-cut says when there are more, which the table alone hid.
const JOBS_SHOWN = 100;

async function showFarm() {
  const [page, workers] = await Promise.all([json(`/v1/jobs?limit=${JOBS_SHOWN}`), json("/v1/workers")]);
  $("#jobs tbody").replaceChildren(...page.jobs.map((j) => el("tr", {"data-job": j.id},
    el("td", {}, el("a", {href: `#/jobs/${j.id}`}, el("code", {}, j.id.slice(0, 12)))),
    el("td", {className: `state ${j.state}`}, j.state),
    el("td", {}, progress("pilot", j.progress.pilot)),
    el("td", {}, progress("final", j.progress.final)),
    el("td", {}, j.predicted_error == null ? "–" : number(j.predicted_error, 3)),
    el("td", {className: "eta"}, j.state === "done" ? "–" : duration(j.eta)),
    el("td", {}, duration(j.elapsed)),
    el("td", {}, `${j.width} × ${j.height}`))));
  $("#jobs-empty").hidden = page.jobs.length > 0;
  $("#jobs-cut").hidden = page.total <= page.jobs.length;
  $("#jobs-cut").textContent = `showing the newest ${page.jobs.length} of ${page.total} jobs`;
  const now = Date.now() / 1000;
  $("#workers tbody").replaceChildren(...workers.workers.map((w) => el("tr", {"data-worker": w.name},
    el("td", {}, el("code", {}, w.name)),
    el("td", {className: `state ${w.state}`}, w.state),
    el("td", {}, w.job ? el("a", {href: `#/jobs/${w.job}`}, `${w.job.slice(0, 8)}/${w.task}`) : "–"),
    el("td", {className: "heartbeat"}, `${w.heartbeat_age.toFixed(1)} s ago`),
    el("td", {}, String(w.tiles_done)),
    el("td", {}, duration(now - w.started) + " ago"))));
  $("#workers-empty").hidden = workers.workers.length > 0;
}

// --- the job view --------------------------------------------------------------------------------

const view = {id: null, state: null, progressKey: null, mapsFor: null};

async function showJob(id) {
  if (view.id !== id) Object.assign(view, {id, state: null, progressKey: null, mapsFor: null});
  const job = await json(`/v1/jobs/${id}`);
  view.state = job.state;
  $("#job-id").textContent = job.id;
  $("#job-state").textContent = job.state;
  $("#job-state").className = `state ${job.state}`;
  $("#cancel").disabled = TERMINAL.has(job.state);
  $("#retry").disabled = job.state !== "failed";
  $("#job-error").textContent = job.error || "";
  $("#job-error").hidden = !job.error;
  $("#stages").replaceChildren(...Object.entries(job.progress).map(([stage, p]) =>
    el("div", {className: "stage"}, el("span", {className: "stage-name"}, stage), progress(stage, p))));
  $("#stages").append(el("div", {className: "stage"}, el("span", {className: "stage-name"}, "ETA"),
    el("span", {className: "eta"}, TERMINAL.has(job.state) ? "–" : duration(job.eta))));
  // The image and the summary change only when a task commits: fetched again only then (each
  // is a merge of all committed results on the server).
  const key = `${job.state}:${job.progress.pilot.tasks_done}:${job.progress.final.tasks_done}`;
  if (view.progressKey !== key) {
    await Promise.all([preview(job), summary(job)]);
    view.progressKey = key;
  }
  // The plan's maps exist from the final stage on: fetched once in it and once when done.
  if ((job.state === "final" || job.state === "done") && view.mapsFor !== `${job.id}:${job.state}`) {
    await maps(job);
  }
}

async function blobUrl(path) {
  return URL.createObjectURL(await (await api(path)).blob());
}

async function preview(job) {
  try {
    const url = await blobUrl(job.urls.image_png);
    const img = $("#preview");
    img.onload = () => URL.revokeObjectURL(url);
    img.src = url;
    img.closest(".frame").classList.add("has-image");
    $("#preview-note").textContent = job.state === "done" ? "(final)" : "(preview, refreshing)";
  } catch (e) {
    if (e.status !== 409) throw e;  // 409: nothing committed yet
  }
}

async function maps(job) {
  // The error map (error.exr, decoded here) and the rate maps r1, r2, ... of the plan, side by side.
  view.mapsFor = `${job.id}:${job.state}`;
  try {
    const buf = await (await api(`/v1/jobs/${job.id}/error.exr`)).arrayBuffer();
    const [lo, hi] = Exr.drawLogMap($("#error-map"), await Exr.decode(buf));
    $("#error-map").closest(".frame").classList.add("has-image");
    $("#error-range").textContent = `${number(lo, 3)} … ${number(hi, 3)}`;
  } catch (e) {
    if (e.status !== 409 && e.status !== 404) throw e;  // not yet, or never (it ended before its plan)
  }
  const names = ["samples"];
  for (let i = 1; i <= (view.levels || 0); i++) names.push(`r${i}`);
  const figures = await Promise.all(names.map(async (name) => {
    try {
      const img = el("img", {src: await blobUrl(`/v1/jobs/${job.id}/maps/${name}.png`), alt: `${name} map`,
                             className: "map", "data-map": name});
      const caption = name === "samples" ? "camera samples per pixel" : `rate map, level ${name.slice(1)} (red split, blue roulette)`;
      return el("figure", {}, el("div", {className: "frame has-image"}, img), el("figcaption", {}, caption));
    } catch (e) {
      if (e.status === 409 || e.status === 404) return null;  // not yet, or never (no plan)
      throw e;
    }
  }));
  $("#maps").replaceChildren(...figures.filter(Boolean));
}

async function summary(job) {
  const rows = [["state", job.state], ["stage", job.stage], ["size", `${job.width} × ${job.height}`],
    ["predicted error", number(job.predicted_error)], ["elapsed", duration(job.elapsed)]];
  try {
    const s = await json(job.urls.summary);
    view.levels = s.levels || 0;
    rows.push(["samples per pixel", `${s.samples_per_pixel.min} … ${number(s.samples_per_pixel.mean)} … ${s.samples_per_pixel.max}`],
      ["rays", `${s.rays.total.toLocaleString()} (pilot ${s.rays.pilot.toLocaleString()}, final ${s.rays.final.toLocaleString()}` +
               (s.rays.final_predicted ? ` of ${s.rays.final_predicted.toLocaleString()} predicted)` : ")")],
      ["measured std. error", `mean ${number(s.measured_stderr.mean)}, max ${number(s.measured_stderr.max)}`],
      ...Object.entries(s.seconds).filter(([, v]) => v != null).map(([k, v]) => [`time: ${k}`, duration(v)]));
    if (s.spec.tolerance) rows.push(["tolerance", `${s.spec.tolerance.mode} ${s.spec.tolerance.value}`]);
    else rows.push(["samples per pixel asked", String(s.spec.spp)]);
  } catch (e) {
    if (e.status !== 409) throw e;
  }
  $("#summary").replaceChildren(...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {"data-key": k}, v)]));
}

async function act(method, suffix) {
  try {
    const job = await json(`/v1/jobs/${view.id}${suffix}`, {method});
    notice(`job ${job.id.slice(0, 12)} is now ${job.state}`);
    Object.assign(view, {progressKey: null, mapsFor: null});
    await refresh();
  } catch (e) {
    notice(e.message);
  }
}

// --- routing and refresh -------------------------------------------------------------------------

let timer = null;

async function refresh() {
  clearTimeout(timer);
  const m = location.hash.match(/^#\/jobs\/([0-9a-f]+)$/);
  $("#farm-view").hidden = !!m;
  $("#job-view").hidden = !m;
  try {
    await (m ? showJob(m[1]) : showFarm());
    if ($("#notice").dataset.fromRefresh) notice("");
  } catch (e) {
    if (e.status !== 401) notice(e.status ? e.message : `the API is unreachable (${e.message})`, true);
  }
  document.body.dataset.updated = String(Date.now());  // lets a test wait for a refresh
  timer = setTimeout(refresh, REFRESH);
}

$("#token").value = localStorage.getItem("tolfarm.token") || "";
$("#token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const token = $("#token").value.trim();
  token ? localStorage.setItem("tolfarm.token", token) : localStorage.removeItem("tolfarm.token");
  notice("");
  refresh();
});
$("#download-exr").addEventListener("click", async (ev) => {
  // Through fetch, so that the bearer token goes along (a plain link could not send it).
  ev.preventDefault();
  try {
    const url = await blobUrl(`/v1/jobs/${view.id}/image.exr`);
    const a = el("a", {href: url, download: `${view.id}.exr`});
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 60_000);
  } catch (e) {
    notice(e.status === 409 ? "no image yet" : e.message);
  }
});
$("#cancel").addEventListener("click", () => act("DELETE", ""));
$("#retry").addEventListener("click", () => act("POST", "/retry"));
window.addEventListener("hashchange", refresh);
refresh();
