"""The report's scenes, their references and the error metric.

Scenes: every examples/*.json (the hard one, examples/gap_room.json, is made by `gap_room_doc`),
at half their own resolution in the full report (at least 32 px a side) or a quarter (--quick).
A reference is a high-sample render of a scene, made once and cached under bench/out/report_refs/
(keyed by the scene's hash and the renderer): the Cornell box uses Mitsuba 3's 8192-spp 256^2
render (tests/data; f x f pixel means at 256/f px a side) for both renderers; every other scene has a tolfarm uniform reference for tolfarm's curves and a Mitsuba 3
llvm one for Mitsuba's (see `references`). Every reference
is rendered in independent batches, so its per-pixel, per-channel variance is measured and its
own noise is subtracted from every relMSE.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from renderer.geometry import compile_scene
from renderer.scene import load_scene, scene_hash
from renderer.tasks import merge_rendered, uniform_tasks
from renderer.tracer import TraceSettings

from bench.source_hash import renderer_hash

from .mitsuba_adapter import CONVERSION

ROOT = Path(__file__).resolve().parents[2]
REF_DIR = ROOT / "bench" / "out" / "report_refs"
RELMSE_EPS = 1e-2  # the project's relMSE: mean of (I - ref)^2 / (ref^2 + 1e-2)


@dataclass
class Scene:
    name: str
    doc: dict  # the scene JSON (resolution possibly overridden)
    compiled: object  # renderer CompiledScene
    trace: TraceSettings

    @property
    def size(self) -> tuple[int, int]:
        return self.compiled.camera.width, self.compiled.camera.height

    @property
    def has_sky(self) -> bool:
        return self.doc.get("environment", {}).get("type", "black") != "black"


@dataclass
class Reference:
    image: np.ndarray  # (H, W, 3) float64
    var: np.ndarray  # (H, W, 3) variance of each pixel value of `image`
    renderer: str  # what made it, e.g. "Mitsuba 3 llvm_ad_rgb, 4096 spp"
    seconds: float  # wall time it took to make (0 for a file)
    spp: int = 0  # camera samples per pixel in total

    @property
    def noise_relmse(self) -> float:
        return float(np.mean(self.var / (self.image ** 2 + RELMSE_EPS)))


def relmse(img: np.ndarray, ref: Reference) -> float:
    """Mean over pixels and channels of ((I - ref)^2 - Var[ref]) / (ref^2 + 1e-2)."""
    return float(np.mean(((img - ref.image) ** 2 - ref.var) / (ref.image ** 2 + RELMSE_EPS)))


def rmse(img: np.ndarray, ref: Reference) -> float:
    """sqrt(mean((I - ref)^2 - Var[ref])), linear radiance; 0 where the reference's own variance
    is larger than the squared error (the report prints '< ref noise' and plots no point)."""
    return float(np.sqrt(max(np.mean((img - ref.image) ** 2 - ref.var), 0.0)))


def uniform_sums(scene: Scene, spp: int, seed: int, trace: TraceSettings | None = None, sample_start: int = 0):
    """SampleSums (image order) of a tolfarm uniform render of every pixel on every core, tiles
    of tile_for: the probes, references and curves all render this way."""
    W, H = scene.size
    tasks = uniform_tasks(W, H, spp, tile=tile_for(scene), sample_start=sample_start)
    return merge_rendered(scene.compiled, tasks, seed, W * H, trace or scene.trace)[0]


def emission_seen(scene: Scene, spp: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool each: the pixels that see an emitter directly (the sky included), and those
    whose footprint straddles an emitter's edge. From a render of the emission the camera rays
    hit and nothing else (max_depth 1, no next-event estimation): a pixel wholly on an emitter or
    wholly off one has (nearly, on a sky's gradient) one value at every jittered sample, one on
    an edge has values that differ."""
    W, H = scene.size
    sums = uniform_sums(scene, spp, 99, TraceSettings(max_depth=1, nee=False))
    var = sums.variance()
    seen = sums.mean > 0
    return seen.reshape(H, W), (seen & (var > 1e-3 * sums.mean ** 2)).reshape(H, W)


def error_concentration(img: np.ndarray, ref: Reference, seen: np.ndarray, edge: np.ndarray) -> dict:
    """How few pixels RMSE is made of: the fewest pixels that carry half of the summed squared
    difference to the reference (its noise included: subtracted, the sum can be negative), how
    many of them see an emitter and straddle its edge (emission_seen), and their share of
    relMSE's sum, which weights each pixel by 1 / (ref^2 + 1e-2)."""
    d2 = ((img - ref.image) ** 2).sum(axis=2).ravel()
    rel = ((img - ref.image) ** 2 / (ref.image ** 2 + RELMSE_EPS)).sum(axis=2).ravel()
    order = np.argsort(-d2)
    top = order[:int(np.searchsorted(np.cumsum(d2[order]), 0.5 * d2.sum())) + 1]
    return {"pixels": int(top.size), "pixel_share": top.size / d2.size, "see_emitter": int(seen.ravel()[top].sum()),
            "emitter_edge": int(edge.ravel()[top].sum()), "relmse_share": float(rel[top].sum() / max(rel.sum(), 1e-300))}


# ---------------------------------------------------------------------------------------------
# The hard scene: a room lit only through a narrow slit in its ceiling.

def _quad(corner, eu, ev, mat):
    return {"type": "quad", "corner": corner, "edge_u": eu, "edge_v": ev, "material": mat}


def gap_room_doc() -> dict:
    """A 2x2x2 room (open towards the camera, Cornell conventions) whose only light is a bright
    panel in a closed attic above the ceiling; light enters through a 0.2-wide slit across the
    ceiling. Most of the room sees the light only after one or more bounces off the lit stripe
    or the attic: next-event estimation is occluded almost everywhere."""
    s, y0, y1, top = 0.1, 1.0, 1.02, 1.4  # half slit width, ceiling underside/top, attic ceiling
    shapes = [
        _quad([-0.25, top - 0.01, -0.25], [0.5, 0, 0], [0, 0, 0.5], "light"),  # faces down
        _quad([-1, -1, -1], [0, 0, 2], [2, 0, 0], "white"),  # floor, up
        _quad([-1, -1, -1], [2, 0, 0], [0, 2, 0], "white"),  # back wall
        _quad([-1, -1, -1], [0, 2, 0], [0, 0, 2], "red"),  # left wall
        _quad([1, -1, -1], [0, 0, 2], [0, 2, 0], "green"),  # right wall
        _quad([-1, y0, -1], [2, 0, 0], [0, 0, 1 - s], "white"),  # ceiling underside, back part
        _quad([-1, y0, s], [2, 0, 0], [0, 0, 1 - s], "white"),  # ceiling underside, front part
        _quad([-1, y1, -1], [0, 0, 1 - s], [2, 0, 0], "white"),  # attic floor, back part, up
        _quad([-1, y1, s], [0, 0, 1 - s], [2, 0, 0], "white"),  # attic floor, front part, up
        _quad([-1, y0, -s], [2, 0, 0], [0, y1 - y0, 0], "white"),  # slit side, faces +z
        _quad([-1, y0, s], [0, y1 - y0, 0], [2, 0, 0], "white"),  # slit side, faces -z
        _quad([-1, top, -1], [2, 0, 0], [0, 0, 2], "white"),  # attic ceiling, down
        _quad([-1, y1, -1], [2, 0, 0], [0, top - y1, 0], "white"),  # attic back
        _quad([-1, y1, 1], [0, top - y1, 0], [2, 0, 0], "white"),  # attic front, faces -z
        _quad([-1, y1, -1], [0, top - y1, 0], [0, 0, 2], "white"),  # attic left
        _quad([1, y1, -1], [0, 0, 2], [0, top - y1, 0], "white"),  # attic right
        {"type": "box", "min": [-0.55, -1.0, -0.55], "max": [-0.05, -0.1, -0.05],
         "rotate_y_deg": 20.0, "material": "white"},
        {"type": "box", "min": [0.15, -1.0, -0.2], "max": [0.65, -0.6, 0.3],
         "rotate_y_deg": -15.0, "material": "white"},
    ]
    return {
        "description": "bench/report's hard scene: a room (2 x 2 x 2, open at z = +1, Cornell camera) "
                       "lit only through a 0.2-wide slit across its ceiling by a bright panel in a "
                       "closed attic above. 32 x 32 pixels: uniform path tracing needs ~17000 samples "
                       "per pixel for relMSE 1e-3. Written by `python -m bench.report --write-gap-room`.",
        "camera": {"position": [0.0, 0.0, 3.9], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
                   "vfov_deg": 39.3077, "width": 32, "height": 32},
        "materials": {"white": {"albedo": [0.8, 0.8, 0.8]}, "red": {"albedo": [0.7, 0.1, 0.08]},
                      "green": {"albedo": [0.12, 0.6, 0.15]},
                      "light": {"albedo": [0.0, 0.0, 0.0], "emission": [150.0, 135.0, 110.0]}},
        "shapes": shapes,
        "environment": {"type": "black"},
        "max_depth": 8,
    }


def write_gap_room() -> Path:
    path = ROOT / "examples" / "gap_room.json"
    path.write_text(json.dumps(gap_room_doc(), indent=1) + "\n")
    return path


def example_names() -> list[str]:
    return sorted(p.stem for p in (ROOT / "examples").glob("*.json"))


def load(name: str, scale: float = 1.0, heightfield_resolution: int | None = None,
         size: tuple[int, int] | None = None) -> Scene:
    """examples/<name>.json, its resolution times `scale` (or `size`), optionally with every
    heightfield at another grid resolution (the triangle-count scaling)."""
    doc = json.loads((ROOT / "examples" / f"{name}.json").read_text())
    cam = doc["camera"]
    if size is not None:
        cam["width"], cam["height"] = size
    elif scale != 1.0:
        # never below 32 px a side (or the scene's own size, if smaller): gap_room is 32^2 already
        cam["width"] = max(min(cam["width"], 32), int(round(cam["width"] * scale)))
        cam["height"] = max(min(cam["height"], 32), int(round(cam["height"] * scale)))
    if heightfield_resolution is not None:
        for sh in doc["shapes"]:
            if sh["type"] == "heightfield":
                sh["resolution"] = heightfield_resolution
    sc = load_scene(doc)
    return Scene(name=name, doc=doc, compiled=compile_scene(sc), trace=TraceSettings(max_depth=sc.max_depth))


def tile_for(scene: Scene) -> int:
    """Tile edge: the renderer's 32 px, smaller on tiny (--quick) images so both cores get tasks."""
    return int(min(32, max(8, min(scene.size) // 4)))


def _key(scene: Scene) -> str:
    """The scene's hash and the renderer's (bench.source_hash): a reference is re-rendered when
    either changes, never reused across a renderer change."""
    return f"{scene_hash(load_scene(scene.doc))[:16]}_{renderer_hash()}"


def _cached(path: Path) -> Reference | None:
    if not path.exists():
        return None
    d = np.load(path, allow_pickle=False)
    spp = int(d["spp"]) if "spp" in d.files else 0
    return Reference(d["image"], d["var"], str(d["renderer"]), float(d["seconds"]), spp)


def _usable(ref: Reference | None, noise_goal: float, spp_cap: int, max_seconds: float) -> bool:
    """A cached reference serves if it is as quiet as asked (25% slack) or was stopped by its
    caps (more batches would not be rendered now either): a deeper target (run.Config.deep_target)
    asks a cheap scene for a quieter one than an earlier run cached."""
    return ref is not None and (ref.noise_relmse <= 1.25 * noise_goal or ref.spp >= spp_cap
                                or ref.seconds >= max_seconds)


def _save(path: Path, ref: Reference) -> Reference:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, image=ref.image, var=ref.var, renderer=ref.renderer, seconds=ref.seconds, spp=ref.spp)
    return ref


def batches_to_reference(batches: list[np.ndarray], renderer: str, seconds: float, spp: int = 0) -> Reference:
    """Mean of K independent equal-size renders and the variance of that mean, per channel."""
    b = np.stack(batches).astype(np.float64)
    k = b.shape[0]
    return Reference(b.mean(axis=0), b.var(axis=0, ddof=1) / k, renderer, seconds, spp)


def tolfarm_reference(scene: Scene, spp_batch: int, max_batches: int, noise_goal: float,
                      max_seconds: float, regenerate: bool = False) -> Reference:
    """Uniform tolfarm render in batches of spp_batch (distinct sample indices), until the
    reference's own relMSE is below noise_goal, max_batches are done or max_seconds have passed
    (at least 4 batches)."""
    path = REF_DIR / f"{scene.name}_{_key(scene)}_tolfarm.npz"
    if not regenerate and _usable(ref := _cached(path), noise_goal, spp_batch * max_batches, max_seconds):
        return ref
    W, H = scene.size
    t0 = time.perf_counter()
    batches = []
    for b in range(max_batches):
        sums = uniform_sums(scene, spp_batch, 777, sample_start=b * spp_batch)
        batches.append(sums.image().reshape(H, W, 3))
        if b >= 3 and (batches_to_reference(batches, "", 0).noise_relmse <= noise_goal
                       or time.perf_counter() - t0 > max_seconds):
            break
    spp = spp_batch * len(batches)
    return _save(path, batches_to_reference(batches, f"tolfarm uniform, {spp} spp",
                                            time.perf_counter() - t0, spp))


def mitsuba_reference(scene: Scene, adapter, spp_batch: int, max_batches: int, noise_goal: float,
                      max_seconds: float, regenerate: bool = False) -> Reference | None:
    """The same, rendered by Mitsuba 3 llvm_ad_rgb (None if Mitsuba is unavailable)."""
    path = REF_DIR / f"{scene.name}_{_key(scene)}_mitsuba{_conversion(scene)}.npz"
    if not regenerate and _usable(ref := _cached(path), noise_goal, spp_batch * max_batches, max_seconds):
        return ref
    got = adapter.reference(scene, spp_batch, max_batches, noise_goal, max_seconds)
    if got is None:
        return None
    batches, seconds = got
    spp = spp_batch * len(batches)
    return _save(path, batches_to_reference(batches, f"Mitsuba 3 llvm_ad_rgb, {spp} spp", seconds, spp))


def _conversion(scene: Scene) -> str:
    """The Mitsuba conversion's version in a reference's file name, for the scenes whose
    conversion changed with it (only the environment did: '' for black ones, so the boxes'
    cached references stay valid)."""
    return f"_v{CONVERSION}" if scene.has_sky else ""


def cached_image(name: str, size: tuple[int, int]) -> np.ndarray | None:
    """The image of a cached reference of scene `name` at `size` (W, H), for the thumbnails."""
    if name == "cornell" and size[0] == size[1] and 256 % size[0] == 0:
        return downsample(cornell_file_reference(), 256 // size[0]).image
    for path in sorted(REF_DIR.glob(f"{name}_*.npz")):
        img = np.load(path)["image"]
        if img.shape[:2] == (size[1], size[0]):
            return img
    return None


def cornell_file_reference() -> Reference:
    img = np.load(ROOT / "tests/data/cornell_reference.npy").astype(np.float64)
    se = np.load(ROOT / "tests/data/cornell_reference_stderr.npy").astype(np.float64)
    return Reference(img, se ** 2, "Mitsuba 3, 8192 spp (tests/data/cornell_reference.npy)", 0.0, 8192)


def downsample(ref: Reference, f: int) -> Reference:
    """The reference at 1/f the resolution: means of f x f pixel blocks, and their variances."""
    H, W, C = ref.image.shape
    img = ref.image.reshape(H // f, f, W // f, f, C).mean(axis=(1, 3))
    var = ref.var.reshape(H // f, f, W // f, f, C).sum(axis=(1, 3)) / f ** 4
    return Reference(img, var, f"{ref.renderer}, {f} x {f} pixel means", ref.seconds, ref.spp * f * f)


def references(scene: Scene, adapter, cfg, regenerate: bool,
               noise_goal: float | None = None) -> tuple[Reference, Reference | None]:
    """(reference for tolfarm's curves, reference for Mitsuba's curves or None); noise_goal: the
    references' own relMSE asked for (default cfg.ref_noise_goal).

    The Cornell box has Mitsuba's 8192-spp 256^2 render, or its pixel means (validated against tolfarm by
    tests/renderer/test_peer.py) for both. Every other scene gets one reference per renderer, so
    each curve measures its renderer's convergence to its own converged image; how far the two
    references are apart is reported separately (a bias of either renderer or of the conversion)."""
    if scene.name == "cornell" and scene.size[0] == scene.size[1] and 256 % scene.size[0] == 0:
        ref = cornell_file_reference()
        if scene.size != (256, 256):  # a box filter's pixel at 256/f px is the mean of f x f at 256
            ref = downsample(ref, 256 // scene.size[0])
        return ref, ref
    goal = cfg.ref_noise_goal if noise_goal is None else noise_goal
    tref = tolfarm_reference(scene, cfg.ref_spp_batch, cfg.ref_max_batches, goal, cfg.ref_max_seconds, regenerate)
    mref = None
    if adapter.available:
        mref = mitsuba_reference(scene, adapter, cfg.ref_spp_batch_mitsuba, cfg.ref_max_batches,
                                 goal, cfg.ref_max_seconds / 2, regenerate)
    return tref, mref
