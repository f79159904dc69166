"""The flat arrays the numba kernels read: a scene after validation and triangulation.

`renderer.scene` (the pydantic model users write) compiles to a `CompiledScene`; nothing in the
kernels sees pydantic objects. All geometry is world space, float64 unless Embree needs float32.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Environment kinds (CompiledScene.env_kind).
ENV_BLACK = 0
ENV_CONSTANT = 1
ENV_SKY = 2


@dataclass(frozen=True)
class CompiledCamera:
    """Pinhole camera. Image position (x, y) in [0,1]^2, row 0 = top, col 0 = left:
    d = normalize(forward + (2x-1) tan_half_h right + (1-2y) tan_half_v up) (Mitsuba's convention)."""

    position: np.ndarray  # (3,) float64, world units
    forward: np.ndarray  # (3,) float64, unit
    right: np.ndarray  # (3,) float64, unit; world +x on the image's right for the Cornell box
    up: np.ndarray  # (3,) float64, unit, orthogonal to forward and right
    tan_half_h: float  # tan(horizontal fov / 2)
    tan_half_v: float  # tan(vertical fov / 2)
    width: int  # pixels
    height: int  # pixels


@dataclass(frozen=True)
class CompiledScene:
    """Triangles with per-triangle material ids, materials, emitters and the environment.

    Shapes (T triangles, M materials, E emitting triangles):
      vertices_f32  (T, 3, 3) float32  triangle corners, for Embree
      v0, e1, e2    (T, 3)    float64  corner 0 and edges v1-v0, v2-v0
      normal        (T, 3)    float64  unit front normal = normalize(cross(e1, e2)) (winding = front)
      area          (T,)      float64
      material      (T,)      int32    index into the material arrays
      albedo        (M, 3)    float64  Lambertian reflectance in [0, 1]
      emission      (M, 3)    float64  radiance emitted from the front side, >= 0
      two_sided     (M,)      bool     reflect (and emit) on both sides; Mitsuba's diffuse is one-sided
      emit_tri      (E,)      int32    triangles with nonzero emission
      emit_cdf      (E,)      float64  cumulative area fraction, last = 1 (NEE picks by area)
      emit_area     float              total emitting area (NEE area pdf = 1 / emit_area)
    Environment (radiance of a ray that escapes):
      env_kind      ENV_BLACK | ENV_CONSTANT | ENV_SKY
      env_color     (3,) constant radiance (ENV_CONSTANT)
      sky_zenith, sky_horizon, sky_ground (3,) radiance; sky(d) = horizon + (zenith-horizon) d.y for
                    d.y >= 0 (world +y up), ground below the horizon
      sun_dir       (3,) unit direction *towards* the sun; sun_radiance (3,); sun_cos_half: cos of the
                    sun's angular radius (a disc; zero radiance = no sun)
    """

    vertices_f32: np.ndarray
    v0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray
    area: np.ndarray
    material: np.ndarray
    albedo: np.ndarray
    emission: np.ndarray
    two_sided: np.ndarray
    emit_tri: np.ndarray
    emit_cdf: np.ndarray
    emit_area: float
    env_kind: int
    env_color: np.ndarray
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    sky_ground: np.ndarray
    sun_dir: np.ndarray
    sun_radiance: np.ndarray
    sun_cos_half: float
    camera: CompiledCamera
    extent: float  # length of the scene's bounding-box diagonal, world units
    content_hash: str  # sha256 of the canonical scene JSON: the cache key of the Embree build
    warnings: tuple[str, ...] = field(default=())  # e.g. degenerate triangles dropped

    @property
    def n_triangles(self) -> int:
        return int(self.material.shape[0])

    @property
    def emits(self) -> bool:
        """Whether anything lights the scene: an emitting triangle, or an environment of nonzero
        radiance (a sky's parts or its sun)."""
        if self.emit_tri.size:
            return True
        if self.env_kind == ENV_SKY:
            parts = (self.sky_zenith, self.sky_horizon, self.sky_ground, self.sun_radiance)
            return any(float(np.max(a)) > 0.0 for a in parts)
        return self.env_kind != ENV_BLACK and float(np.max(self.env_color)) > 0.0

    @property
    def has_sun(self) -> bool:
        return self.env_kind == ENV_SKY and float(np.max(self.sun_radiance)) > 0.0
