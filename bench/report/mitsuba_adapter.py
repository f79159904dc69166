"""Mitsuba 3 as the peer renderer: a tolfarm scene converted to Mitsuba's form, rendered in a child
process (bench/report/mitsuba_child.py) with the `path` integrator, the scene's max_depth, rr_depth
5, a box pixel filter, the same resolution and every core.

Conversion (`export`), from the compiled scene so both renderers see the same triangles: one PLY
per material (flat face normals; Mitsuba's front side is the winding side, as tolfarm's), `diffuse`
BSDFs (`twosided` where tolfarm's material is), `area` emitters with the same RGB radiance, a
`constant` emitter for a constant environment. tolfarm's gradient sky becomes an `envmap` (2048 x
1024 latitude-longitude texels in Mitsuba's convention: u = atan2(x, -z) / 2 pi, v = acos(y) / pi,
texel j at u = j / W, row i at v = i / (H - 1), bilinear; texels near the horizon are tent-filtered
averages). Its sun disc becomes what tolfarm samples it as, an emitter of its own: a `disk` with an
`area` emitter, SUN_DISTANCE scene extents away in the sun's direction, facing the scene, its radius
giving the sun's angular radius and its radiance the sun's plus the sky's behind it. (Until session
12 the sun was baked into the envmap; Mitsuba then found it only through its envmap sampling and
had 14-22x tolfarm's error per sample on the mountains, a handicap of the conversion, not of
Mitsuba.) Seen from the scene the disk is the sun to within 1 / SUN_DISTANCE radians of parallax;
sky scenes still get a Mitsuba reference of their own and the report prints how far it is from
tolfarm's (session 12: 1.0000 +- 0.0001 on the low mountain, mismatch relMSE below the noise).

Light sampling is made the same as tolfarm's: tolfarm's next-event estimation picks only area
lights and the sun (half and half when a scene has both) and reaches the sky's gradient, or a
constant environment, only by BSDF-sampled rays; so the envmap / constant emitter gets
`sampling_weight` 0 when the scene has another emitter (Mitsuba then weights BSDF hits on it by 1).
Mitsuba's default, every emitter picked alike, spent half of its light samples on the smooth sky:
measured on the low mountain at 64^2, relMSE x spp 0.131 at weight 1, 0.026 at 0.1, 0.0137 at 0
(tolfarm's 0.012), the mean unchanged.

Bench-only dependency: `pip install mitsuba` and, for llvm_ad_rgb, `apt-get install libllvm19`
(Debian 12's LLVM 15 aborts drjit; DRJIT_LIBLLVM_PATH is set as ../shared/peer/ does). When either
is missing, `available` / `variants` say so and the report prints why instead of Mitsuba curves.
"""
from __future__ import annotations

import glob
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
LLVM_GLOBS = ["/usr/lib/*-linux-gnu/libLLVM.so.19*", "/usr/lib/*-linux-gnu/libLLVM-19.so*",
              "/usr/lib/llvm-19/lib/libLLVM.so*", "/usr/lib64/libLLVM.so.19*", "/usr/local/lib/libLLVM.so.19*"]
ENV_W, ENV_H = 2048, 1024
# what Mitsuba is given changes with this number, and its cached references are keyed by it
# (bench/report/scenes.mitsuba_reference); 2: the sun as a disk emitter and the environment left
# out of light sampling (session 12)
CONVERSION = 2
# the sun disk's distance in scene extents: its parallax across the scene, 1e-4 rad, is 0.4% of a
# 1.5 degree sun's radius, while float32 still resolves the disk's hit point to ~1e-3 extents
SUN_DISTANCE = 1e4


def find_libllvm() -> str | None:
    p = os.environ.get("DRJIT_LIBLLVM_PATH")
    if p:
        return p if os.path.exists(p) else None
    for g in LLVM_GLOBS:
        hits = sorted(glob.glob(g))
        if hits:
            return hits[0]
    return None


def _write_ply(path: Path, tris: np.ndarray) -> None:
    """Binary PLY of (T, 3, 3) triangles, 3 vertices per triangle (no sharing: flat faces)."""
    n = tris.shape[0]
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {3 * n}\nproperty float x\n"
            f"property float y\nproperty float z\nelement face {n}\n"
            f"property list uchar int vertex_indices\nend_header\n").encode()
    faces = np.zeros(n, dtype=[("k", "u1"), ("i", "<i4", 3)])
    faces["k"] = 3
    faces["i"] = np.arange(3 * n, dtype=np.int32).reshape(n, 3)
    with open(path, "wb") as fh:
        fh.write(head)
        fh.write(tris.astype("<f4").tobytes())
        fh.write(faces.tobytes())


def _gradient(cs, d: np.ndarray) -> np.ndarray:
    """tolfarm's sky without the sun, (..., 3), in unit directions d (..., 3)."""
    y = d[..., 1:2]
    return np.where(y >= 0, cs.sky_horizon + (cs.sky_zenith - cs.sky_horizon) * y, cs.sky_ground)


def _sky(cs, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The sky's gradient (..., 3) in directions (theta from +y, phi as Mitsuba's u); the sun is
    the disk of sun_disk."""
    theta, phi = np.broadcast_arrays(theta, phi)
    st = np.sin(theta)
    return _gradient(cs, np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], axis=-1))


def _tent_average(cs, rows: np.ndarray, cols: np.ndarray, sub: int = 8) -> np.ndarray:
    """(len(rows), len(cols), 3): sin(theta)-weighted tent average of the sky over +-1 texel."""
    dth, dph = np.pi / (ENV_H - 1), 2 * np.pi / ENV_W
    o = (np.arange(sub) + 0.5) / sub * 2 - 1  # offsets in texels
    w = 1 - np.abs(o)
    th = np.clip(rows[:, None, None, None] * dth + o[None, None, :, None] * dth, 0, np.pi)
    ph = cols[None, :, None, None] * dph + o[None, None, None, :] * dph
    th, ph = np.broadcast_arrays(th, ph)
    wt = (w[:, None] * w[None, :]) * np.maximum(np.sin(th), 1e-6)
    return np.einsum("rcab,rcabk->rck", wt, _sky(cs, th, ph)) / wt.sum(axis=(2, 3))[..., None]


def sky_envmap(cs) -> np.ndarray:
    """(ENV_H, ENV_W, 3) float32 environment map of the compiled scene's sky gradient (no sun)."""
    rows, cols = np.arange(ENV_H), np.arange(ENV_W)
    env = _sky(cs, rows[:, None] * np.pi / (ENV_H - 1), cols[None, :] * 2 * np.pi / ENV_W)
    h = ENV_H // 2
    band = np.arange(h - 3, h + 3)  # the gradient's kink at the horizon
    env[band] = _tent_average(cs, band, cols)
    return env.astype(np.float32)


def sun_disk(cs, camera_position) -> dict | None:
    """The sun as Mitsuba's disk emitter (module docstring): position, normal (towards the scene),
    radius, RGB radiance; None without a sun. The disk hides the sky behind it, so it carries
    that sky's radiance too (tolfarm adds the sun to the sky)."""
    if float(np.max(cs.sun_radiance)) <= 0:
        return None
    pts = np.concatenate([cs.v0, cs.v0 + cs.e1, cs.v0 + cs.e2, np.asarray(camera_position, float)[None]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = max(float(np.linalg.norm(hi - lo)), 1e-9)
    dist = SUN_DISTANCE * extent
    d = np.asarray(cs.sun_dir, np.float64)
    cos_a = float(cs.sun_cos_half)
    radius = dist * np.sqrt(max(1.0 - cos_a * cos_a, 0.0)) / cos_a  # D tan(alpha): the same solid angle
    return {"position": ((lo + hi) / 2 + dist * d).tolist(), "normal": (-d).tolist(), "radius": float(radius),
            "radiance": (np.asarray(cs.sun_radiance) + _gradient(cs, d)).tolist()}


def export(scene, folder: Path) -> Path:
    """Write the Mitsuba form of a report Scene into folder (spec.json, PLYs, sky.npy)."""
    cs = scene.compiled
    folder.mkdir(parents=True, exist_ok=True)
    tris = np.stack([cs.v0, cs.v0 + cs.e1, cs.v0 + cs.e2], axis=1)
    mats = []
    for m in np.unique(cs.material):
        emission = [float(x) for x in cs.emission[m]]
        if max(emission) > 0 and bool(cs.two_sided[m]):
            raise ValueError("two-sided emitters have no Mitsuba counterpart in this adapter")
        name = f"mat{int(m)}.ply"
        _write_ply(folder / name, tris[cs.material == m])
        mats.append({"file": name, "albedo": [float(x) for x in cs.albedo[m]], "emission": emission,
                     "two_sided": bool(cs.two_sided[m])})
    env = scene.doc.get("environment", {"type": "black"})
    spec_env = {"type": env["type"]}
    if env["type"] == "constant":
        spec_env["radiance"] = [float(x) for x in cs.env_color]
    elif env["type"] == "sky":
        np.save(folder / "sky.npy", sky_envmap(cs))
        spec_env["sun"] = sun_disk(cs, scene.doc["camera"]["position"])
    cam = scene.doc["camera"]
    spec = {"camera": {k: cam[k] for k in ("position", "look_at", "up", "vfov_deg", "width", "height")},
            "materials": mats, "environment": spec_env, "max_depth": scene.trace.max_depth}
    (folder / "spec.json").write_text(json.dumps(spec))
    return folder


class MitsubaAdapter:
    """Runs the child process; `available`/`reason` after `probe()`."""

    def __init__(self, timeout: float = 1800.0, tmp: Path | None = None):
        self.timeout = timeout
        self.tmp = tmp or Path(tempfile.mkdtemp(prefix="tolfarm-report-mitsuba-"))
        self.libllvm = find_libllvm()
        self.env = dict(os.environ)
        if self.libllvm:
            self.env["DRJIT_LIBLLVM_PATH"] = self.libllvm
        self.available, self.reason, self.versions = False, "not probed", {}
        self._exported: dict[str, Path] = {}

    def _run(self, folder: Path | None, job: dict) -> dict:
        cmd = [sys.executable, "-m", "bench.report.mitsuba_child", str(folder or ""), json.dumps(job)]
        p = subprocess.run(cmd, cwd=ROOT, env=self.env, capture_output=True, text=True, timeout=self.timeout)
        if p.returncode != 0:
            tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
            raise RuntimeError(f"Mitsuba child exited {p.returncode}: {' | '.join(tail)}")
        return json.loads(p.stdout.strip().splitlines()[-1])

    def probe(self, scene) -> bool:
        """Import Mitsuba and render one sample of `scene` with llvm_ad_rgb in a child process."""
        if self.libllvm is None:
            self.reason = ("libLLVM 19 not found (apt-get install libllvm19, or set DRJIT_LIBLLVM_PATH): "
                           "llvm_ad_rgb would abort on Debian 12's LLVM 15")
            return False
        try:
            self.versions = self._run(self.folder(scene), {"probe": True, "variant": "llvm_ad_rgb"})
            self.available, self.reason = bool(self.versions.get("ok")), ""
        except (RuntimeError, subprocess.TimeoutExpired, json.JSONDecodeError) as exc:
            self.reason = f"Mitsuba 3 unavailable ({exc}); pip install mitsuba (bench-only dependency)"
        return self.available

    def folder(self, scene) -> Path:
        key = f"{scene.name}_{scene.size[0]}x{scene.size[1]}_{scene.compiled.content_hash[:12]}"
        if key not in self._exported:
            self._exported[key] = export(scene, self.tmp / key)
        return self._exported[key]

    def _ref_file(self, ref) -> str:
        """The reference as a file for the child, named by its content: a name from id(ref) was
        reused once that object was freed, and mountain_high's sweep got gap_room's 32^2 file."""
        h = hashlib.sha256(np.ascontiguousarray(ref.image).tobytes() + np.ascontiguousarray(ref.var).tobytes())
        path = self.tmp / f"ref_{h.hexdigest()[:24]}.npz"
        if not path.exists():
            np.savez(path, image=ref.image, var=ref.var)
        return str(path)

    def sweep(self, scene, variant: str, spp: list[int], repeats: int, ref, seed: int = 0) -> dict:
        """Per spp: wall times, relMSE and RMSE (against ref, its noise subtracted) of each repeat."""
        return self._run(self.folder(scene), {"sweep": {"variant": variant, "spp": spp, "repeats": repeats,
                                                        "seed": seed, "ref": self._ref_file(ref)}})

    def runs(self, scene, variant: str, spp: int, repeats: int, seed: int = 0) -> tuple[list[np.ndarray], dict]:
        """(repeats independent (H, W, 3) images at spp, their meta: times, cold_s, spp done)."""
        out = self.tmp / f"runs_{scene.name}_{scene.size[0]}x{scene.size[1]}_{variant}.npy"
        meta = self._run(self.folder(scene), {"runs": {"variant": variant, "spp": int(spp), "repeats": int(repeats),
                                                       "seed": int(seed), "out": str(out)}})
        return list(np.load(out)), meta

    def means(self, scene, variant: str, spp: int, passes: int, seed: int = 0) -> np.ndarray:
        """(passes, 3) mean RGB of `passes` independent spp-sample Mitsuba images of `scene`."""
        job = {"means": {"variant": variant, "spp": spp, "passes": passes, "seed": seed}}
        return np.array(self._run(self.folder(scene), job)["means"])

    def reference(self, scene, spp_batch: int, max_batches: int, noise_goal: float, max_seconds: float):
        """(list of (H, W, 3) batch images, seconds) rendered by llvm_ad_rgb, or None."""
        if not self.available:
            return None
        out = self.tmp / f"refbatches_{scene.name}.npy"
        meta = self._run(self.folder(scene), {"reference": {"spp_batch": spp_batch, "max_batches": max_batches,
                                                            "noise_goal": noise_goal, "max_seconds": max_seconds,
                                                            "out": str(out)}})
        return list(np.load(out)), meta["seconds"]
