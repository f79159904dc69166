"""Mitsuba 3 as the peer renderer: a tolfarm scene converted to Mitsuba's form, rendered in a child
process (bench/report/mitsuba_child.py) with the `path` integrator, the scene's max_depth, rr_depth
5, a box pixel filter, the same resolution and every core.

Conversion (`export`), from the compiled scene so both renderers see the same triangles: one PLY
per material (flat face normals; Mitsuba's front side is the winding side, as tolfarm's), `diffuse`
BSDFs (`twosided` where tolfarm's material is), `area` emitters with the same RGB radiance, a
`constant` emitter for a constant environment. tolfarm's gradient sky with a sun disc becomes an
`envmap` (2048 x 1024 latitude-longitude texels in Mitsuba's convention: u = atan2(x, -z) / 2 pi,
v = acos(y) / pi, texel j at u = j / W, row i at v = i / (H - 1), bilinear); texels near the
horizon and the sun are tent-filtered averages so the interpolated map keeps the sun's power. That
map is an approximation (the sun's edge is blurred over a texel), so sky scenes get a Mitsuba
reference of their own and the report prints how far it is from tolfarm's.

Bench-only dependency: `pip install mitsuba` and, for llvm_ad_rgb, `apt-get install libllvm19`
(Debian 12's LLVM 15 aborts drjit; DRJIT_LIBLLVM_PATH is set as ../shared/peer/ does). When either
is missing, `available` / `variants` say so and the report prints why instead of Mitsuba curves.
"""
from __future__ import annotations

import glob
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


def _sky(cs, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """tolfarm's sky radiance (..., 3) in directions (theta from +y, phi as Mitsuba's u)."""
    theta, phi = np.broadcast_arrays(theta, phi)
    st = np.sin(theta)
    d = np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], axis=-1)
    y = d[..., 1:2]
    out = np.where(y >= 0, cs.sky_horizon + (cs.sky_zenith - cs.sky_horizon) * y, cs.sky_ground)
    if float(np.max(cs.sun_radiance)) > 0:
        out = out + (d @ cs.sun_dir >= cs.sun_cos_half)[..., None] * cs.sun_radiance
    return out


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
    """(ENV_H, ENV_W, 3) float32 environment map of the compiled scene's sky."""
    rows, cols = np.arange(ENV_H), np.arange(ENV_W)
    env = _sky(cs, rows[:, None] * np.pi / (ENV_H - 1), cols[None, :] * 2 * np.pi / ENV_W)
    h = ENV_H // 2
    band = np.arange(h - 3, h + 3)
    env[band] = _tent_average(cs, band, cols)
    if float(np.max(cs.sun_radiance)) > 0:
        th = np.arccos(np.clip(cs.sun_dir[1], -1, 1))
        ph = np.arctan2(cs.sun_dir[0], -cs.sun_dir[2]) % (2 * np.pi)
        rad = np.arccos(cs.sun_cos_half)
        r0 = int(th / (np.pi / (ENV_H - 1)))
        nr = int(rad / (np.pi / (ENV_H - 1))) + 4
        c0 = int(ph / (2 * np.pi / ENV_W))
        nc = int(rad / max(np.sin(th), 0.05) / (2 * np.pi / ENV_W)) + 4
        r = np.arange(max(r0 - nr, 0), min(r0 + nr + 1, ENV_H))
        c = np.arange(c0 - nc, c0 + nc + 1) % ENV_W
        env[np.ix_(r, c)] = _tent_average(cs, r, c)
    return env.astype(np.float32)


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
        path = self.tmp / f"ref_{id(ref)}.npz"
        if not path.exists():
            np.savez(path, image=ref.image, var=ref.var)
        return str(path)

    def sweep(self, scene, variant: str, spp: list[int], repeats: int, ref, seed: int = 0) -> dict:
        """Per spp: wall times, relMSE and RMSE (against ref, its noise subtracted) of each repeat."""
        return self._run(self.folder(scene), {"sweep": {"variant": variant, "spp": spp, "repeats": repeats,
                                                        "seed": seed, "ref": self._ref_file(ref)}})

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
