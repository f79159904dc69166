"""Compile a validated `Scene` into the flat arrays of a `CompiledScene`.

Every shape becomes world-space triangles whose winding is the front side (normal =
normalize(cross(v1 - v0, v2 - v0))): mesh faces as given, quads with front cross(edge_u, edge_v),
boxes with their faces outward, heightfields with normals up. Triangles of zero area are dropped
with a warning: they cannot be hit and have no normal, but a mesh exporter produces them easily.
"""
from __future__ import annotations

import math

import numpy as np

from renderer.compiled import ENV_BLACK, ENV_CONSTANT, ENV_SKY, CompiledCamera, CompiledScene
from renderer.heightfield import heightfield_mesh
from renderer.scene import (
    MAX_COORD,
    BoxShape, Camera, ConstantEnvironment, HeightfieldShape, MeshShape, QuadShape, Scene, SceneError,
    SceneLimits, SkyEnvironment, check_scene, scene_hash, unit,
)

# A triangle is degenerate when |cross(e1, e2)| <= DEGENERATE_SIN |e1| |e2|: the sine of its
# largest-possible angle test, so the threshold does not depend on the scene's scale. 1e-10 is far
# above float64 rounding of the cross product (~1e-16) and far below any usable sliver.
DEGENERATE_SIN = 1e-10
# The smallest scene the float32 tracer renders right: the Moller-Trumbore products go as the cube
# of the scene's size and leave float32's normal range below ~1e-13 (a Cornell box scaled to 1e-15
# rendered at a third of its brightness); 1e-10 keeps a margin. The largest is renderer.scene.MAX_COORD.
MIN_SPAN = 1e-10
# Geometry farther from the origin than this many times its own size is warned about: rays leave
# a surface renderer.tracer.OFFSET_REL (1e-5) of its distance from the origin out (float32's
# precision there), over 1% of such a scene. The Cornell box moved 1e4 out came out 6% brighter,
# 1e5 out 38% darker and 1e9 out black (float32 rounds it to one point), without a word (session 35).
FAR_SCENE = 1e3

# Unit-cube faces as (corner, edge_u, edge_v) with cross(edge_u, edge_v) pointing outward.
_BOX_FACES = (
    ((0, 0, 0), (0, 0, 1), (0, 1, 0)),  # -x
    ((1, 0, 0), (0, 1, 0), (0, 0, 1)),  # +x
    ((0, 0, 0), (1, 0, 0), (0, 0, 1)),  # -y
    ((0, 1, 0), (0, 0, 1), (1, 0, 0)),  # +y
    ((0, 0, 0), (0, 1, 0), (1, 0, 0)),  # -z
    ((0, 0, 1), (1, 0, 0), (0, 1, 0)),  # +z
)


def _parallelogram(corner, edge_u, edge_v) -> np.ndarray:
    """(2, 3, 3) triangles of corner + [0,1] edge_u + [0,1] edge_v, front = cross(edge_u, edge_v)."""
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (corner, edge_u, edge_v))
    return _quad_from_vertices(np.stack([c, c + u, c + u + v, c + v]))


def _quad_from_vertices(q: np.ndarray) -> np.ndarray:
    """(4, 3) corners in order around the quad -> (2, 3, 3) triangles (0,1,2), (0,2,3)."""
    return np.stack([q[[0, 1, 2]], q[[0, 2, 3]]])


def quad_triangles(shape: QuadShape) -> np.ndarray:
    """(2, 3, 3) world-space triangles of a quad."""
    if shape.vertices is not None:
        return _quad_from_vertices(np.asarray(shape.vertices, dtype=np.float64))
    return _parallelogram(shape.corner, shape.edge_u, shape.edge_v)


def box_triangles(shape: BoxShape) -> np.ndarray:
    """(12, 3, 3) world-space triangles of a box, faces outward."""
    lo = np.asarray(shape.min, dtype=np.float64)
    span = np.asarray(shape.max, dtype=np.float64) - lo
    tris = np.concatenate([_parallelogram(c, u, v) for c, u, v in _BOX_FACES])  # unit cube
    pts = lo + tris * span  # a positive scale keeps the winding
    if shape.rotate_y_deg != 0.0:
        theta = math.radians(shape.rotate_y_deg)
        c, s = math.cos(theta), math.sin(theta)
        rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # right-handed about +y
        centre = lo + 0.5 * span
        pts = (pts - centre) @ rot.T + centre
    if shape.transform is not None:
        m = np.asarray(shape.transform, dtype=np.float64)
        pts = pts @ m[:3, :3].T + m[:3, 3]
        if np.linalg.det(m[:3, :3] / np.abs(m[:3, :3]).max()) < 0.0:  # a mirror turns the box inside out: swap v1, v2 back
            pts = pts[:, [0, 2, 1]]
    return pts


def mesh_triangles(shape: MeshShape) -> np.ndarray:
    """(F, 3, 3) world-space triangles of an inline mesh."""
    return np.asarray(shape.vertices, dtype=np.float64)[np.asarray(shape.faces, dtype=np.int64)]


def shape_triangles(shape) -> np.ndarray:
    """(n, 3, 3) float64 world-space triangles of any shape, winding = front side."""
    if isinstance(shape, MeshShape):
        return mesh_triangles(shape)
    if isinstance(shape, QuadShape):
        return quad_triangles(shape)
    if isinstance(shape, BoxShape):
        return box_triangles(shape)
    if isinstance(shape, HeightfieldShape):
        vertices, faces = heightfield_mesh(shape)
        return vertices[faces]
    raise TypeError(f"unknown shape {type(shape).__name__}")


def _normalized(v: np.ndarray) -> np.ndarray:
    """v / |v| for a nonzero (3,) v of any magnitude. The scene accepts an `up` of length 1e-200
    as a direction; its squares underflowed in np.linalg.norm and made the camera frame NaN (a
    numerics sweep). Scaled first only then, so every other camera's frame keeps its bits."""
    with np.errstate(over="ignore", under="ignore"):  # out of range: rescaled below
        n = np.linalg.norm(v)
    if not 1e-150 < n < 1e150:
        v = v / np.max(np.abs(v))
        n = np.linalg.norm(v)
    return v / n


def compile_camera(cam: Camera) -> CompiledCamera:
    """Look-at frame and fov tangents (see CompiledCamera for the ray formula)."""
    pos = np.asarray(cam.position, dtype=np.float64)
    forward = _normalized(np.asarray(cam.look_at, dtype=np.float64) - pos)
    right = _normalized(np.cross(forward, np.asarray(cam.up, dtype=np.float64)))
    up = np.cross(right, forward)
    tan_half_v = math.tan(math.radians(cam.vfov_deg) / 2.0)
    return CompiledCamera(position=pos, forward=forward, right=right, up=up,
                          tan_half_h=tan_half_v * cam.width / cam.height, tan_half_v=tan_half_v,
                          width=cam.width, height=cam.height)


def _environment(env) -> dict:
    """The environment fields of CompiledScene; unused ones are zero (sun: none)."""
    out = dict(env_kind=ENV_BLACK, env_color=np.zeros(3), sky_zenith=np.zeros(3),
               sky_horizon=np.zeros(3), sky_ground=np.zeros(3), sun_dir=np.array([0.0, 1.0, 0.0]),
               sun_radiance=np.zeros(3), sun_cos_half=1.0)
    if isinstance(env, ConstantEnvironment):
        out.update(env_kind=ENV_CONSTANT, env_color=np.asarray(env.radiance, dtype=np.float64))
    elif isinstance(env, SkyEnvironment):
        out.update(env_kind=ENV_SKY, sky_zenith=np.asarray(env.zenith, dtype=np.float64),
                   sky_horizon=np.asarray(env.horizon, dtype=np.float64),
                   sky_ground=np.asarray(env.ground, dtype=np.float64), sun_dir=np.array(unit(env.sun_direction)),
                   sun_radiance=np.asarray(env.sun_radiance, dtype=np.float64),
                   sun_cos_half=math.cos(math.radians(env.sun_angular_radius_deg)))
    return out


def _triangles(scene: Scene, mat_index: dict[str, int]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every shape's triangles but the degenerate ones: (T,3,3) float64 vertices, (T,) int32
    material ids, and a warning per shape that lost some. SceneError if none is left."""
    warnings: list[str] = []
    tri_parts, mat_parts = [], []
    for i, shape in enumerate(scene.shapes):
        # a box from -1e308 to 1e308 overflows (inf - inf: NaN) and is refused just below: without
        # errstate the CLI printed numpy's warnings, their source lines and "reaches nan" (session 33)
        with np.errstate(over="ignore", invalid="ignore"):
            tris = shape_triangles(shape)
        reach = float(np.abs(tris).max()) if tris.size else 0.0
        if not reach <= MAX_COORD:  # NaN too (a transform of huge coordinates overflows to inf)
            far = f"reaches {reach:.3g} world units from the origin" if math.isfinite(reach) else \
                "has coordinates beyond float64's range"
            raise SceneError([(f"shapes.{i}", f"{shape.type} {far}; at most {MAX_COORD:.0e} is supported "
                               "(float32 ray tracing): scale the scene down")])
        e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
        cross_len = np.linalg.norm(np.cross(e1, e2), axis=1)
        scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        keep = (cross_len > DEGENERATE_SIN * scale) & (scale > 0.0)
        if not keep.all():
            warnings.append(f"shapes.{i} ({shape.type}): dropped {int((~keep).sum())} of {len(tris)} "
                            "degenerate (zero-area) triangles")
        tri_parts.append(tris[keep])
        mat_parts.append(np.full(int(keep.sum()), mat_index[shape.material], dtype=np.int32))
    tris = np.concatenate(tri_parts)
    if len(tris) == 0:
        raise SceneError([("shapes", "every triangle is degenerate (zero area): nothing to render")])
    span = float(np.linalg.norm(tris.reshape(-1, 3).max(axis=0) - tris.reshape(-1, 3).min(axis=0)))
    if span < MIN_SPAN:
        raise SceneError([("shapes", f"the geometry spans only {span:.3g} world units; at least {MIN_SPAN:.0e} "
                                     "is supported (float32 ray tracing underflows below): scale the scene up")])
    reach = float(np.abs(tris).max())
    if reach > FAR_SCENE * span:
        warnings.append(f"the geometry lies {reach:.3g} world units from the origin, {reach / span:.3g} times its "
                        f"size: rays leave its surfaces {1e-5 * reach:.3g} out (float32's precision there), so "
                        "its light and shadows come out wrong; move the scene nearer the origin")
    return tris, np.concatenate(mat_parts), warnings


def _dark_warning(emits: bool, env_kind: int) -> list[str]:
    if not emits and env_kind == ENV_BLACK:
        return ["nothing emits light (no emissive material, black environment): the image is black"]
    return []


def check_renderable(scene: Scene, limits: SceneLimits = SceneLimits()) -> list[str]:
    """What compile_scene would refuse (SceneError) or warn about, without building its tables:
    the API's check at submission, so that a scene no worker can render is a 422 there."""
    check_scene(scene, limits)
    names = list(scene.materials)
    _, material, warnings = _triangles(scene, {name: k for k, name in enumerate(names)})
    emissive = np.array([max(scene.materials[n].emission) > 0.0 for n in names], dtype=bool)
    return warnings + _dark_warning(bool(emissive[material].any()), _environment(scene.environment)["env_kind"])


def compile_scene(scene: Scene, limits: SceneLimits = SceneLimits()) -> CompiledScene:
    """Triangulate and flatten a scene. Raises SceneError if names or limits are violated, or if
    every triangle is degenerate."""
    check_scene(scene, limits)
    names = list(scene.materials)
    tris, material, warnings = _triangles(scene, {name: k for k, name in enumerate(names)})
    v0 = np.ascontiguousarray(tris[:, 0])
    e1 = tris[:, 1] - v0
    e2 = tris[:, 2] - v0
    cross = np.cross(e1, e2)
    cross_len = np.linalg.norm(cross, axis=1)
    normal = cross / cross_len[:, None]
    area = 0.5 * cross_len

    albedo = np.array([scene.materials[n].albedo for n in names], dtype=np.float64).reshape(-1, 3)
    emission = np.array([scene.materials[n].emission for n in names], dtype=np.float64).reshape(-1, 3)
    two_sided = np.array([scene.materials[n].two_sided for n in names], dtype=bool)

    emit_tri = np.flatnonzero(emission.max(axis=1)[material] > 0.0).astype(np.int32)
    emit_area = float(area[emit_tri].sum())
    if len(emit_tri):
        emit_cdf = np.cumsum(area[emit_tri]) / emit_area
        emit_cdf[-1] = 1.0  # exactly, so a sample u < 1 always finds a triangle
    else:
        emit_cdf = np.zeros(0)
    env = _environment(scene.environment)
    warnings += _dark_warning(len(emit_tri) > 0, env["env_kind"])

    lo, hi = tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)
    return CompiledScene(
        vertices_f32=np.ascontiguousarray(tris, dtype=np.float32),
        v0=v0, e1=e1, e2=e2, normal=normal, area=area, material=material,
        albedo=albedo, emission=emission, two_sided=two_sided,
        emit_tri=emit_tri, emit_cdf=emit_cdf, emit_area=emit_area,
        **env,
        camera=compile_camera(scene.camera),
        extent=float(np.linalg.norm(hi - lo)),
        content_hash=scene_hash(scene),
        warnings=tuple(warnings),
    )
