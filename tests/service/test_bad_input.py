"""Bad input over HTTP (uvicorn, real Redis), table-driven: every row is answered 4xx with a JSON
body naming the field at fault (or saying what is wrong), never a 500 and never a hang (each request
has a 20 s timeout). The API here runs with tight limits so the over-limit rows stay small."""
from __future__ import annotations

import copy
import json
import pathlib
import re

import httpx
import pytest
from conftest import ThreadServer, api_settings

LIMITS = dict(max_width=64, max_height=64, max_pixels=64 * 48, max_triangles=50,
              max_rays=10**5, max_tasks=32, max_json_depth=16, max_body_bytes=64 * 1024)


@pytest.fixture(scope="module")
def limited(redis_url):
    from service.app import create_app

    with ThreadServer(create_app(api_settings(redis_url, **LIMITS))) as srv:
        yield srv.url


@pytest.fixture
def c(limited, r):
    with httpx.Client(base_url=limited, timeout=20) as client:
        yield client


def nested(depth: int, leaf=0):
    for _ in range(depth):
        leaf = {"a": leaf}
    return leaf


def job(**changes):
    """A valid uniform job on the scene, then `changes` (dotted paths; None deletes)."""
    def build(scene):
        body = {"scene": scene, "spp": 4, "pilot": {"spp": 2}, "tile_size": 16}
        return apply(body, changes)
    return build


def tol(**changes):
    """A valid tolerance job on the scene, then `changes`."""
    def build(scene):
        body = {"scene": scene, "tolerance": {"mode": "image_relmse", "value": 0.01}}
        return apply(body, changes)
    return build


def scene(**changes):
    """The scene itself (POST /v1/scenes) with `changes`."""
    return lambda s: apply(s, changes)


def apply(doc, changes):
    doc = copy.deepcopy(doc)
    for path, value in changes.items():
        *parents, last = path.split("__")
        node = doc
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node[p]
        if isinstance(node, list):
            node[int(last)] = value
        elif value is None:
            node.pop(last, None)
        else:
            node[last] = value
    return doc


def raw(text: bytes):
    return lambda _scene: text


MI_DICT = json.loads((pathlib.Path(__file__).parents[1] / "data" / "mitsuba_cornell.json").read_text())
MI_DICT["sensor"]["film"].update(width=32, height=32)


def mi(**changes):
    """The Mitsuba Cornell box as a dict upload (POST /v1/scenes), then `changes` to the dict."""
    return lambda _scene: {"format": "mitsuba_dict", "scene": apply(MI_DICT, changes)}


NAN, INF = float("nan"), float("inf")
FLAT = {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "faces": [[0, 1, 2]], "material": "white"}
J, S = "/v1/jobs", "/v1/scenes"

# (id, path, body builder, status, where): `where` is a loc the error must name (a prefix of one
# error's loc), or a word its detail must contain.
CASES = [
    # --- malformed JSON and wrong top-level shapes ---
    ("not-json", J, raw(b"{not json"), 422, ["body", 1]),
    ("truncated-json", J, raw(b'{"spp": 4, "scene": {'), 422, ["body"]),
    ("empty-body", J, raw(b""), 422, ["body"]),
    ("json-array", J, raw(b"[1, 2, 3]"), 422, ["body"]),
    ("json-string", J, raw(b'"a job"'), 422, ["body"]),
    ("json-null", J, raw(b"null"), 422, ["body"]),
    ("bad-utf8", J, raw(b'{"spp": "\xff\xfe"}'), 400, ["body"]),
    ("scene-not-object", S, raw(b"[1, 2]"), 422, ["body"]),
    # --- wrong types ---
    ("spp-string", J, job(spp="many"), 422, ["body", "spp"]),
    ("spp-numeric-string", J, job(spp="4"), 422, ["body", "spp"]),
    ("spp-bool", J, job(spp=True), 422, ["body", "spp"]),
    ("spp-fraction", J, job(spp=4.5), 422, ["body", "spp"]),
    ("spp-list", J, job(spp=[4]), 422, ["body", "spp"]),
    ("seed-hex-string", J, job(seed="0x10"), 422, ["body", "seed"]),
    ("priority-list", J, job(priority=[]), 422, ["body", "priority"]),
    ("tolerance-number", J, tol(tolerance=0.01), 422, ["body", "tolerance"]),
    ("tolerance-value-string", J, tol(tolerance__value="small"), 422, ["body", "tolerance", "value"]),
    ("pilot-number", J, job(pilot=5), 422, ["body", "pilot"]),
    ("rates-strings", J, tol(pilot={"rates": ["3", "2"]}), 422, ["body", "pilot", "rates", 0]),
    ("scene-list", J, job(scene=[1, 2]), 422, ["body", "scene"]),
    ("scene-id-number", J, lambda s: {"scene_id": 7, "spp": 4}, 422, ["body", "scene_id"]),
    ("scene-id-not-hex", J, lambda s: {"scene_id": "../../etc/passwd", "spp": 4}, 422, ["body", "scene_id"]),
    ("width-float", S, scene(camera__width=32.0), 422, ["body", "camera", "width"]),
    ("width-string", S, scene(camera__width="32"), 422, ["body", "camera", "width"]),
    ("vfov-true", S, scene(camera__vfov_deg=True), 422, ["body", "camera", "vfov_deg"]),  # was 1 degree
    ("vfov-string", S, scene(camera__vfov_deg="40"), 422, ["body", "camera", "vfov_deg"]),
    ("two-sided-string", S, scene(materials__white__two_sided="no"), 422, ["body", "materials", "white", "two_sided"]),
    # --- unknown and missing fields ---
    ("unknown-top", J, job(bogus=1), 422, ["body", "bogus"]),
    ("unknown-in-tolerance", J, tol(tolerance__units="px"), 422, ["body", "tolerance", "units"]),
    ("unknown-in-pilot", J, job(pilot__rate=2), 422, ["body", "pilot", "rate"]),
    ("unknown-in-limits", J, job(limits={"max_time": 5}), 422, ["body", "limits", "max_time"]),
    ("unknown-in-scene", S, scene(lights=[]), 422, ["body", "lights"]),
    ("unknown-in-camera", S, scene(camera__fov=40), 422, ["body", "camera", "fov"]),
    ("no-scene", J, job(scene=None), 422, ["body"]),
    ("scene-and-scene-id", J, job(scene_id="a" * 64), 422, ["body"]),
    ("no-spp-no-tolerance", J, job(spp=None), 422, ["body"]),
    ("spp-and-tolerance", J, tol(spp=4), 422, ["body"]),
    ("tolerance-no-value", J, tol(tolerance={"mode": "image_relmse"}), 422, ["body", "tolerance", "value"]),
    ("tolerance-no-mode", J, tol(tolerance={"value": 0.1}), 422, ["body", "tolerance", "mode"]),
    ("scene-no-camera", S, scene(camera=None), 422, ["body", "camera"]),
    ("scene-no-materials", S, scene(materials=None), 422, ["body", "materials"]),
    ("unknown-scene-id", J, lambda s: {"scene_id": "f" * 64, "spp": 4}, 422, ["body", "scene_id"]),
    # --- NaN, Infinity, overflowing numbers ---
    ("spp-nan", J, job(spp=NAN), 422, ["body", "spp"]),
    ("tolerance-nan", J, tol(tolerance__value=NAN), 422, ["body", "tolerance", "value"]),
    ("tolerance-inf", J, tol(tolerance__value=INF), 422, ["body", "tolerance", "value"]),
    ("tolerance-minus-inf", J, tol(tolerance__value=-INF), 422, ["body", "tolerance", "value"]),
    ("task-rays-inf", J, tol(task_rays=INF), 422, ["body", "task_rays"]),
    ("tolerance-1e400", J, lambda s: json.dumps(tol()(s)).replace('"value": 0.01', '"value": 1e400').encode(),
     422, ["body", "tolerance", "value"]),
    ("vfov-nan", S, scene(camera__vfov_deg=NAN), 422, ["body", "camera", "vfov_deg"]),
    ("position-inf", S, scene(camera__position=[0, 0, INF]), 422, ["body", "camera", "position"]),
    ("albedo-nan", S, scene(materials__white__albedo=[NAN, 0.5, 0.5]), 422, ["body", "materials", "white", "albedo"]),
    ("vertex-nan", S, scene(shapes__1__vertices__0=[NAN, 0, 0]), 422, ["body", "shapes", "1"]),
    ("seed-2-64", J, job(seed=2**64), 422, ["body", "seed"]),
    ("spp-10-30", J, job(spp=10**30), 422, ["body", "spp"]),
    ("int-5000-digits", J, raw(b'{"spp": ' + b"9" * 5000 + b"}"), 400, ["body"]),
    # --- gigantic arrays and deep nesting (all under the 64 KiB body limit) ---
    ("rates-10k", J, tol(pilot={"rates": [2] * 10_000}), 422, ["body", "pilot", "rates"]),
    ("faces-over-triangle-limit", S, scene(shapes=[{"type": "mesh", "material": "white",
                                                    "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                                                    "faces": [[0, 1, 2]] * 2000}]), 422, "triangles"),
    ("heightfield-33M-triangles", S, scene(shapes=[{"type": "heightfield", "material": "white",
                                                    "size": [1, 1], "height": 0.1, "resolution": 4096}]),
     422, "triangles"),
    ("array-body-10k", S, raw(b"[" + b"0," * 10_000 + b"0]"), 422, ["body"]),
    ("scene-nested-20", J, job(scene__extra=nested(20)), 422, ["body", "scene", "extra"]),
    ("scene-upload-nested-20", S, scene(extra=nested(20)), 422, ["body", "extra"]),
    ("body-nested-20000", J, raw(b"[" * 20_000 + b"]" * 20_000), 400, ["body"]),
    ("object-nested-5000", S, raw(b'{"a":' * 5_000 + b"0" + b"}" * 5_000), 400, ["body"]),
    ("rates-nested", J, tol(pilot={"rates": [[[[2]]]]}), 422, ["body", "pilot", "rates", 0]),
    # --- scenes (renderer core rules, over HTTP) ---
    ("camera-look-at-position", S, scene(camera__look_at=[0.0, 0.0, 3.9]), 422, ["body", "camera", "look_at"]),
    ("camera-up-parallel", S, scene(camera__up=[0, 0, 1]), 422, ["body", "camera", "up"]),
    ("camera-up-zero", S, scene(camera__up=[0, 0, 0]), 422, ["body", "camera", "up"]),
    ("camera-fov-180", S, scene(camera__vfov_deg=180), 422, ["body", "camera", "vfov_deg"]),
    ("camera-width-0", S, scene(camera__width=0), 422, ["body", "camera", "width"]),
    ("camera-height-negative", S, scene(camera__height=-4), 422, ["body", "camera", "height"]),
    ("albedo-over-1", S, scene(materials__white__albedo=[1.5, 0.2, 0.2]), 422, ["body", "materials", "white", "albedo"]),
    ("albedo-negative", S, scene(materials__red__albedo=[-0.1, 0.2, 0.2]), 422, ["body", "materials", "red", "albedo"]),
    ("albedo-two-channels", S, scene(materials__red__albedo=[0.1, 0.2]), 422, ["body", "materials", "red", "albedo"]),
    ("emission-negative", S, scene(materials__light__emission=[1, -2, 1]), 422, ["body", "materials", "light"]),
    ("face-index-out-of-range", S, scene(shapes__0__faces=[[0, 1, 99]]), 422, ["body", "shapes", "0", "faces"]),
    ("face-index-negative", S, scene(shapes__0__faces=[[0, -1, 2]]), 422, ["body", "shapes", "0", "faces"]),
    ("unknown-material", S, scene(shapes__0__material="gold"), 422, ["body", "shapes"]),
    ("unknown-shape-type", S, scene(shapes__0__type="nurbs"), 422, ["body", "shapes", "0"]),
    ("empty-scene", S, scene(shapes=[]), 422, ["body", "shapes"]),
    ("resolution-over-width-limit", S, scene(camera__width=65), 422, ["body", "camera"]),
    ("resolution-over-pixel-limit", S, scene(camera__width=64, camera__height=64), 422, ["body", "camera"]),
    ("job-scene-bad-albedo", J, job(scene__materials__white__albedo=[2, 2, 2]), 422, ["body", "scene", "materials"]),
    ("job-scene-over-limit", J, job(scene__camera__width=4096), 422, ["body", "scene", "camera"]),
    # --- tolerances ---
    ("tolerance-zero", J, tol(tolerance__value=0), 422, ["body", "tolerance", "value"]),
    ("tolerance-negative", J, tol(tolerance__value=-0.01), 422, ["body", "tolerance", "value"]),
    ("tolerance-huge", J, tol(tolerance__value=1e300), 422, ["body", "tolerance", "value"]),
    # its variance targets underflowed and the verification's weights overflowed (session 34)
    ("tolerance-1e-300", J, tol(tolerance__value=1e-300), 422, "tolerance value must be at least 1e-30"),
    ("tolerance-unknown-mode", J, tol(tolerance__mode="psnr"), 422, ["body", "tolerance", "mode"]),
    ("tolerance-mode-case", J, tol(tolerance__mode="IMAGE_RELMSE"), 422, ["body", "tolerance", "mode"]),
    ("tolerance-pilot-spp-1", J, tol(pilot={"spp": 1}), 422, ["body"]),
    ("tolerance-floor-zero", J, tol(tolerance__floor=0), 422, ["body", "tolerance", "floor"]),
    ("tolerance-floor-tiny-said-short", J, tol(tolerance__floor=1e-200), 422, "floor must be in [1e-100, 1e+15]"),
    ("tolerance-floor-huge", J, tol(tolerance__floor=1e16), 422, ["body", "tolerance", "floor"]),
    ("tolerance-floor-absolute", J, tol(tolerance__mode="pixel_absolute", tolerance__floor=1.0), 422,
     "floor is for the relative modes"),
    ("tolerance-rate-1", J, tol(pilot={"rates": [1]}), 422, ["body"]),
    # the pilot's paths multiply by its rates: a pilot of hours, or (1e30) a split count overflowed
    ("tolerance-rates-1000-cubed", J, tol(pilot={"rates": [1000, 1000, 1000]}), 422,
     "pilot_rates multiply to more than 65536 paths a camera sample"),
    ("tolerance-rate-10-30", J, tol(pilot={"rates": [10**30]}), 422, "pilot_rates multiply to more than"),
    ("tolerance-rate-10-400", J, tol(pilot={"rates": [10**400] * 16}), 422, "pilot_rates multiply to more than"),
    ("tolerance-task-rays-tiny", J, tol(task_rays=10), 422, ["body", "task_rays"]),
    # --- job numbers and per-job limits ---
    ("spp-zero", J, job(spp=0), 422, ["body", "spp"]),
    ("spp-below-pilot", J, job(spp=1), 422, ["body"]),
    ("spp-over-farm-limit", J, job(spp=2**20 + 1), 422, ["body", "spp"]),
    ("spp-over-job-limit", J, job(limits={"max_spp": 2}), 422, ["body"]),
    ("pilot-over-job-spp-limit", J, tol(pilot={"spp": 64}, limits={"max_spp": 5}), 422,
     "pilot.spp (64) exceeds limits.max_spp (5)"),  # rendered its pilot, then failed, until session 33
    ("rays-over-job-limit", J, job(limits={"max_rays": 100}), 422, ["body", "limits", "max_rays"]),
    ("rays-over-farm-limit", J, job(spp=64, scene__camera__width=48, scene__camera__height=48,
                                    pilot={"spp": 64}), 422, "ray limit"),
    ("tiles-over-limit", J, job(tile_size=4), 422, ["body", "tile_size"]),
    ("tile-size-3", J, job(tile_size=3), 422, ["body", "tile_size"]),
    ("tile-size-huge", J, job(tile_size=10**6), 422, ["body", "tile_size"]),
    ("priority-10", J, job(priority=10), 422, ["body", "priority"]),
    ("priority-negative", J, job(priority=-1), 422, ["body", "priority"]),
    ("seed-negative", J, job(seed=-1), 422, ["body", "seed"]),
    ("pilot-spp-0", J, job(pilot={"spp": 0}), 422, ["body", "pilot", "spp"]),
    ("pilot-rates-uniform", J, job(pilot={"spp": 2, "rates": [3, 2]}), 422, ["body"]),
    ("max-rays-zero", J, job(limits={"max_rays": 0}), 422, ["body", "limits", "max_rays"]),
    # --- Mitsuba dicts with values the importer's float()/hash() could not take (500s until session 33)
    ("mitsuba-fov-int-10-400", S, mi(sensor__fov=10**400), 422, ["body", "scene", "sensor", "fov"]),
    ("mitsuba-width-int-10-400", S, mi(sensor__film__width=10**400), 422, ["body", "scene", "sensor", "film", "width"]),
    ("mitsuba-to-world-int-10-400", S, mi(sensor__to_world=[[10**400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     422, ["body", "scene", "sensor", "to_world"]),
    ("mitsuba-radiance-int-10-400", S, mi(light__emitter__radiance__value=10**400), 422,
     ["body", "scene", "light", "emitter", "radiance"]),
    ("mitsuba-ref-id-list", S, mi(light__bsdf__id=["white"]), 422, ["body", "scene", "light", "bsdf"]),
    ("mitsuba-fov-axis-list", S, mi(sensor__fov_axis=[1, 2]), 422, ["body", "scene", "sensor", "fov_axis"]),
    ("mitsuba-focal-length-1.2.3", S, mi(sensor__focal_length="1.2.3mm", sensor__fov=None), 422,
     ["body", "scene", "sensor", "focal_length"]),  # float() raised ValueError
    ("mitsuba-bsdf-ref-cycle", S, mi(white={"type": "twosided", "bsdf": {"type": "ref", "id": "white"}}), 422,
     ["body", "scene", "white"]),  # a RecursionError
    # --- a lone surrogate ("\ud800": valid JSON, no Unicode text), 500s until session 35: expat could not
    # read it, and an error naming a key holding one could not be written out as UTF-8
    ("xml-lone-surrogate", J, lambda s: {"scene": "<scene version='3.0.0'>\n\ud800</scene>", "format": "mitsuba_xml",
                                         "spp": 4}, 422, ["body", "scene", "line 2"]),
    ("mitsuba-key-lone-surrogate", S, mi(**{"\ud800": 1}), 422, ["body", "scene", "\ud800"]),
    ("mesh-name-lone-surrogate", J, job(meshes={"\ud800": "AAAA"}), 422, ["body", "meshes", "\ud800"]),
    # --- scenes a worker could not render: refused here, not dead-lettered by every worker ---
    ("all-degenerate-scene", S, scene(shapes=[FLAT]), 422, ["body", "shapes"]),
    ("all-degenerate-job", J, job(scene__shapes=[FLAT]), 422, ["body", "scene", "shapes"]),
]


def names(resp) -> list:
    detail = resp.json()["detail"]
    return [e["loc"] for e in detail] if isinstance(detail, list) else []


def names_the_field(resp, where) -> bool:
    body = resp.json()
    if isinstance(where, str):
        return where in json.dumps(body)
    return any(loc[:len(where)] == where for loc in names(resp))


@pytest.mark.parametrize("path, build, status, where", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_body_is_refused_naming_the_field(c, scene_doc, path, build, status, where):
    body = build(scene_doc)
    if isinstance(body, bytes):
        resp = c.post(path, content=body, headers={"content-type": "application/json"})
    else:
        resp = c.post(path, content=json.dumps(body), headers={"content-type": "application/json"})
    assert resp.status_code == status, resp.text[:2000]
    assert resp.headers["content-type"] == "application/json"
    assert names_the_field(resp, where), resp.text[:2000]
    for e in resp.json()["detail"] if isinstance(resp.json()["detail"], list) else []:
        assert e["msg"] and e["type"], e  # every error says what is wrong, not only where


def test_bodies_over_the_limit_are_413_with_or_without_a_length(c, scene_doc):
    big = json.dumps(job(scene__description="x" * 70_000)(scene_doc)).encode()
    resp = c.post(J, content=big, headers={"content-type": "application/json"})
    assert resp.status_code == 413 and "65536 bytes" in resp.json()["detail"]

    def chunks():  # no Content-Length: the limit is counted while the body streams in
        for i in range(0, len(big), 8192):
            yield big[i:i + 8192]

    resp = c.post(S, content=chunks(), headers={"content-type": "application/json"})
    assert resp.status_code == 413 and "limit" in resp.json()["detail"]
    assert c.post(S, json=scene_doc).status_code == 201  # and the API still serves


@pytest.mark.parametrize("content_type", ["text/plain", None, "application/x-www-form-urlencoded"])
def test_a_body_not_sent_as_json_is_415_naming_the_header(c, scene_doc, content_type):
    headers = {"content-type": content_type} if content_type else {}
    for path, body in ((J, job()(scene_doc)), (S, scene_doc)):
        resp = c.post(path, content=json.dumps(body).encode(), headers=headers)
        assert resp.status_code == 415, resp.text
        (err,) = resp.json()["detail"]
        assert err["loc"] == ["header", "content-type"] and "application/json" in err["msg"], err
    assert c.post(J, json=job()(scene_doc)).status_code == 201  # the same body as JSON is fine


def test_scene_warnings_reach_the_client(c, scene_doc):
    """What the local renderer warns about (renderer.geometry.check_renderable) is in the 201."""
    dark = apply(scene_doc, {"materials__light__emission": [0, 0, 0]})
    partly = apply(scene_doc, {"shapes": scene_doc["shapes"] + [FLAT]})
    for path, body in ((S, dark), (J, job()(dark))):
        resp = c.post(path, json=body)
        assert resp.status_code == 201 and any("nothing emits light" in w for w in resp.json()["warnings"]), resp.text
    resp = c.post(S, json=partly)
    n = len(scene_doc["shapes"])
    assert resp.status_code == 201 and f"shapes.{n} (mesh): dropped 1 of 1 degenerate" in " ".join(
        resp.json()["warnings"]), resp.text


QUERY_CASES = [
    ("limit-0", {"limit": 0}, ["query", "limit"]),
    ("limit-huge", {"limit": 10**6}, ["query", "limit"]),
    ("limit-text", {"limit": "ten"}, ["query", "limit"]),
    ("offset-negative", {"offset": -1}, ["query", "offset"]),
    ("offset-huge", {"offset": 10**12}, ["query", "offset"]),
    ("state-unknown", {"state": "sleeping"}, ["query", "state"]),
    # a filter the listing did not apply answered as if it had (session 34): the last of two
    # values won, and an unknown name listed every job
    ("state-twice", [("state", "done"), ("state", "final")], ["query", "state"]),
    ("limit-twice", [("limit", "1"), ("limit", "2")], ["query", "limit"]),
    ("state-misspelt", {"State": "done"}, ["query", "State"]),
    ("status-unknown", {"status": "done"}, ["query", "status"]),
]


@pytest.mark.parametrize("params, where", [q[1:] for q in QUERY_CASES], ids=[q[0] for q in QUERY_CASES])
def test_bad_query_is_422_naming_the_parameter(c, params, where):
    resp = c.get(J, params=params)
    assert resp.status_code == 422 and names_the_field(resp, where), resp.text


def test_every_post_and_delete_refuses_unknown_query_parameters_as_the_listing_does(c, scene_doc):
    """POST /v1/jobs?x=1 was taken without a word, its x ignored, where GET /v1/jobs?x=1 is a 422
    naming it: each route that changes something reads no query parameter, so any is refused
    (service.deps.query_takes, the listing's own check) before anything is stored."""
    job_id = c.post(J, json=job()(scene_doc)).json()["id"]
    routes = [("POST", J, job()(scene_doc)), ("POST", S, scene_doc), ("POST", f"{J}/{job_id}/retry", None),
              ("DELETE", f"{J}/{job_id}", None)]
    for method, path, body in routes:
        resp = c.request(method, path, params={"x": "1"}, json=body)
        assert resp.status_code == 422 and resp.json() == {"detail": [{
            "loc": ["query", "x"], "type": "extra_forbidden",
            "msg": f"unknown query parameter 'x': {method} {path} takes no query parameters"}]}, (method, path, resp.text)
    assert c.get(J).json()["total"] == 1  # no job made by the refused POST
    assert c.get(f"{J}/{job_id}").json()["state"] == "queued"  # nor cancelled by the refused DELETE
    resp = c.get(J, params={"x": "1"})  # the listing says so in the same words
    assert resp.status_code == 422 and resp.json()["detail"][0]["msg"] == (
        "unknown query parameter 'x': GET /v1/jobs takes state, offset, limit")


UNKNOWN_IDS = ["0" * 32, "f" * 64, "x" * 1000, "..", "%2e%2e%2fetc", "caf\u00e9", "a b", "*"]
JOB_PATHS = [("GET", "{}"), ("DELETE", "{}"), ("POST", "{}/retry"), ("GET", "{}/image.png"),
             ("GET", "{}/image.exr"), ("GET", "{}/error.exr"), ("GET", "{}/summary.json"),
             ("GET", "{}/maps/samples.png"), ("GET", "{}/maps/r1.png")]


def test_an_id_naming_another_key_of_a_job_is_404(c, scene_doc):
    """A job's other keys are its id and a suffix (service.keys: `<id>:plan`, `<id>:tasks`, ...):
    as an id such a name read that hash as the job's, 500s until session 33 (the retry and the
    cancel ran their scripts on it)."""
    jid = c.post(J, json=job()(scene_doc)).json()["id"]
    for suffix in (":tasks", ":tries", ":results", ":plan", ":image"):
        for method, template in JOB_PATHS:
            resp = c.request(method, f"{J}/" + template.format(jid + suffix))
            assert resp.status_code == 404 and f"no job {jid}{suffix}" in resp.json()["detail"], (suffix, template, resp.text)
    assert c.get(f"{J}/{jid}").json()["state"] == "queued"


@pytest.mark.parametrize("job_id", UNKNOWN_IDS)
def test_unknown_ids_are_404(c, job_id):
    for method, template in JOB_PATHS:
        resp = c.request(method, f"{J}/" + template.format(job_id))
        assert resp.status_code == 404, (method, template, resp.text)
        assert "no job" in resp.json()["detail"] or resp.json()["detail"] == "Not Found"
    resp = c.get(f"{S}/{job_id}")
    assert resp.status_code == 404 and resp.headers["content-type"] == "application/json"


# What a queued job (no task committed yet) answers: 409 with its state, or 404 for no such map.
QUEUED_CASES = [("GET", "image.png", 409), ("GET", "image.exr", 409), ("GET", "error.exr", 409),
                ("GET", "summary.json", 409), ("GET", "maps/samples.png", 409),
                ("GET", "maps/rays.png", 409), ("GET", "maps/r0.png", 404),
                # a uniform job's rate maps never come: 404 (409 until session 34, as if to ask again)
                ("GET", "maps/r1.png", 404),
                ("GET", "maps/bogus.png", 404), ("POST", "retry", 409),
                # not ASCII digits, or more than int() takes: 500s until session 33
                ("GET", "maps/r\u00b2.png", 404), ("GET", "maps/r" + "9" * 5000 + ".png", 404)]


def test_a_job_without_results_answers_409_with_its_state(c, scene_doc):
    jid = c.post(J, json=job()(scene_doc)).json()["id"]
    for method, tail, status in QUEUED_CASES:
        resp = c.request(method, f"{J}/{jid}/{tail}")
        assert resp.status_code == status, (tail, resp.text)
        if status == 409:
            assert resp.json()["state"] == "queued" and "queued" in resp.json()["detail"], resp.text
    # a tolerance job's rate and error maps come with its plan: 409 until then; 404 once it has ended
    # without one (the error map's said 409 'no predicted error map yet (state cancelled)')
    tid = c.post(J, json=tol()(scene_doc)).json()["id"]
    resp = c.get(f"{J}/{tid}/maps/r1.png")
    assert resp.status_code == 409 and resp.json()["state"] == "queued" and "no rate maps yet" in resp.text, resp.text
    resp = c.get(f"{J}/{tid}/error.exr")
    assert resp.status_code == 409 and resp.json()["state"] == "queued" and "no predicted error map yet" in resp.text
    assert c.delete(f"{J}/{tid}").status_code == 200
    for tail, what in (("maps/r1.png", "rate maps"), ("error.exr", "predicted error map")):
        resp = c.get(f"{J}/{tid}/{tail}")
        assert resp.status_code == 404, resp.text
        assert resp.json()["detail"] == f"job {tid} has no {what}: it ended (cancelled) before its plan was made"


@pytest.mark.timeout(240)
def test_finished_jobs_refuse_cancel_and_a_tolerance_over_the_ray_limit_is_refused_with_its_number(
        c, scene_doc, r):
    """A uniform job run to done refuses cancel and retry (409, state done); a tolerance job
    asking for an absurdly small error is failed by the scheduling stage, before any final task
    is queued, with the predicted number of rays in its error."""
    from worker.loop import Worker

    small = copy.deepcopy(scene_doc)
    small["camera"]["width"] = small["camera"]["height"] = 8
    done = c.post(J, json={"scene": small, "spp": 2, "pilot": {"spp": 1}, "tile_size": 8}).json()["id"]
    absurd = c.post(J, json={"scene": small, "tolerance": {"mode": "image_relmse", "value": 1e-9},
                             "limits": {"max_rays": 1000}, "tile_size": 8})
    assert absurd.status_code == 201, absurd.text
    Worker(r, block_ms=50).run(idle_exit=1.0)
    st = c.get(f"{J}/{done}").json()
    assert st["state"] == "done"
    for method, tail in (("DELETE", ""), ("POST", "/retry")):
        resp = c.request(method, f"{J}/{done}{tail}")
        assert resp.status_code == 409 and resp.json()["state"] == "done", resp.text
    assert c.get(f"{J}/{done}/image.png").status_code == 200

    st = c.get(f"{J}/{absurd.json()['id']}").json()
    assert st["state"] == "failed" and st["stage"] == "scheduling", st
    predicted = int(re.search(r"predicts (\d+) rays", st["error"]).group(1))
    assert predicted > 1000 and "limits.max_rays = 1000" in st["error"]
    assert st["error"].startswith("the scheduling stage refused the plan: "), st["error"]  # not "dead-lettered"
    assert st["progress"]["final"]["tasks_total"] in (None, 0)



def test_a_422_lists_at_most_max_errors_and_counts_the_rest(http):
    """A body of 20k unknown top-level keys: the 422 lists the first MAX_ERRORS errors and one
    entry counting the others (it used to list all of them: 18 MB for 200k keys), same shape."""
    from service.errors import MAX_ERRORS

    body = {f"k{i}": 0 for i in range(20_000)}
    resp = http.post("/v1/jobs", json=body)
    assert resp.status_code == 422 and len(resp.content) < 20_000
    detail = resp.json()["detail"]
    assert len(detail) == MAX_ERRORS + 1 and all(set(e) == {"loc", "msg", "type"} for e in detail)
    assert detail[-1]["type"] == "too_many_errors" and detail[-1]["loc"] == ["body"]
    more = int(detail[-1]["msg"].split()[0])
    assert more == 20_000 - MAX_ERRORS  # every unknown key counted


def test_a_scenes_422_lists_at_most_max_errors_too(http, scene_doc):
    """A scene's own problems (renderer.scene.SceneError, not the body's pydantic errors) are
    capped the same way: 20 000 vertices of strings were 60 000 errors, a 6 MB answer (the 64 MiB
    body limit allows a GB one), until session 33."""
    from service.errors import MAX_ERRORS

    doc = apply(scene_doc, {"shapes": scene_doc["shapes"] + [
        {"type": "mesh", "vertices": [["x", "y", "z"]] * 20_000, "faces": [[0, 1, 2]], "material": "white"}]})
    for path, body in ((S, doc), (J, job()(doc))):
        resp = http.post(path, json=body)
        assert resp.status_code == 422 and len(resp.content) < 20_000, (path, len(resp.content))
        detail = resp.json()["detail"]
        assert len(detail) == MAX_ERRORS + 1 and detail[-1]["type"] == "too_many_errors"
        assert detail[-1]["msg"].startswith(f"{60_000 - MAX_ERRORS} more errors not listed")
        assert detail[0]["loc"][-5:] == ["shapes", "8", "vertices", "0", "0"], detail[0]


def test_the_api_takes_what_the_cli_takes_at_the_edges():
    """A tolerance up to renderer.budget.MAX_TOLERANCE (the CLI's bound, README) and an spp below
    the default uniform pilot's 4 (the pilot pass is then all of it) are valid job specs."""
    from renderer.budget import MAX_TOLERANCE
    from service.jobspec import JobSpec

    for value in (1e7, MAX_TOLERANCE):
        spec = JobSpec.model_validate({"scene_id": "f" * 64, "tolerance": {"mode": "image_relmse", "value": value}})
        assert spec.tolerance.value == value
    with pytest.raises(ValueError, match="less than or equal"):
        JobSpec.model_validate({"scene_id": "f" * 64, "tolerance": {"mode": "image_relmse", "value": 2 * MAX_TOLERANCE}})
    assert [JobSpec.model_validate({"scene_id": "f" * 64, "spp": s}).pilot_spp for s in (1, 3, 4, 9)] == [1, 3, 4, 4]
