"""The scene document users write: pydantic models, validation, the JSON Schema and the scene hash.

A scene is a JSON object (schema: `docs/scene.schema.json`, regenerate with
`python -m renderer.scene`):

    {"camera": {...}, "materials": {"name": {...}, ...}, "shapes": [{"type": ...}, ...],
     "environment": {"type": "black" | "constant" | "sky", ...}, "max_depth": 8}

Conventions (those of the Cornell reference, `tests/data/cornell_scene.json`): world space is
right-handed with +y up; lengths have no unit; colours are linear RGB triples; a triangle's front
side is the side its winding normal normalize(cross(v1 - v0, v2 - v0)) points to, and surfaces are
one-sided unless their material says `two_sided`.

`max_depth` lives in the scene because it changes the converged image, not only its noise: it is
the longest path in segments counting the camera ray (Mitsuba's meaning: 1 = emitters seen
directly, 2 = direct lighting only). It is part of `scene_hash`.

`load_scene` is the one entry point for untrusted input: it validates the document, then checks
what a single field cannot (material names, size limits), and raises `SceneError` listing every
problem as `field.path: message`.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

# the rest of tolfarm imports SceneError and parse_json from here
from renderer.scene_errors import SceneError, parse_json, validation_problems

# ---------------------------------------------------------------------------------------------
# Value types. `allow_inf_nan=False` everywhere: a NaN in the scene would poison whole images.
# strict: a number is a JSON number (an int fills a float) and a flag a JSON boolean; lax, true
# was a vfov_deg of 1 degree, "40" a number and "no" / 0 a two_sided false (a bad-input sweep,
# session 33; JobSpec was strict already)

Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
Vec3 = tuple[Finite, Finite, Finite]
Albedo = tuple[
    Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, strict=True)],
    Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, strict=True)],
    Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, strict=True)],
]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False, strict=True)]
# Radiance above this is refused: the error metric sums squares of sample values (float64 holds
# 1e308) and images are float32 (3.4e38); 1e15 leaves room for both, and is 1e8 times the sun's
# radiance in W/(sr m^2), enough for a 1 W light a ten-millionth of a unit across.
MAX_RADIANCE = 1e15
RadianceValue = Annotated[float, Field(ge=0.0, le=MAX_RADIANCE, allow_inf_nan=False, strict=True)]
Radiance = tuple[RadianceValue, RadianceValue, RadianceValue]
# |coordinate| of a point above this is refused (world units): the tracer's geometry is float32,
# whose spacing there is already ~1000 units, and its ray-triangle products overflow near 1e12
# (renderer.geometry checks every triangle against the same bound).
MAX_COORD = 1e10
Coord = Annotated[float, Field(ge=-MAX_COORD, le=MAX_COORD, allow_inf_nan=False, strict=True)]
Point = tuple[Coord, Coord, Coord]
# The narrowest vertical field of view, degrees. Below ~3e-322 its tangent is 0 and the emitter
# outlines' projection (renderer.camera.image_position) divided by it: a ZeroDivisionError
# traceback (session 35). At 1e-20 the tangents, the horizontal one 4096 times smaller, times the
# nearest depth projected (1e-9 of a 1e-10 scene) stay normal floats, and no geometry the other
# bounds allow is finer than that from its farthest point.
MIN_VFOV_DEG = 1e-20
MAX_DEPTH = 1024  # segments per path: a bound on work per camera sample, far past any converged image
Index = Annotated[int, Field(strict=True)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class SceneLimits(_Model):
    """Resource limits on one scene, checked by `load_scene` and `compile_scene`."""

    max_width: int = Field(4096, ge=1, description="image width, pixels")
    max_height: int = Field(4096, ge=1, description="image height, pixels")
    max_triangles: int = Field(2_000_000, ge=1, description="triangles after triangulation")


def _norm(v) -> float:
    """Euclidean length, scaled first so that huge or tiny components neither overflow nor
    underflow (a direction of length 1e200 is a direction)."""
    m = max(abs(c) for c in v)
    if m == 0.0:
        return 0.0
    return m * math.sqrt(sum((c / m) ** 2 for c in v))


def unit(v) -> tuple[float, float, float]:
    """v / |v| for a nonzero v of any magnitude (_norm neither overflows nor underflows)."""
    n = _norm(v)
    return tuple(c / n for c in v)


def _sub(a, b) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# ---------------------------------------------------------------------------------------------
# Camera


class Camera(_Model):
    """Pinhole look-at camera. Image row 0 = top, world `right = normalize(cross(forward, up))`
    appears on the image's right."""

    position: Point
    look_at: Point = Field(description="any point on the view axis")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="need not be orthogonal to the view direction")
    vfov_deg: float = Field(gt=0.0, lt=180.0, allow_inf_nan=False, strict=True,
                            description=f"vertical FULL field of view, degrees (at least {MIN_VFOV_DEG:g})")
    width: int = Field(gt=0, strict=True, description="pixels")
    height: int = Field(gt=0, strict=True, description="pixels")

    @field_validator("look_at")
    @classmethod
    def _not_at_position(cls, v, info):
        pos = info.data.get("position")
        if pos is not None and _norm(_sub(v, pos)) == 0.0:
            raise ValueError("look_at equals position: the view direction is undefined")
        return v

    @field_validator("vfov_deg")
    @classmethod
    def _not_too_narrow(cls, v):
        if v < MIN_VFOV_DEG:  # a pydantic bound would say 0.00000000000000000001
            raise ValueError(f"vfov_deg must be at least {MIN_VFOV_DEG:g} degrees (a narrower view's "
                             f"tangent underflows float arithmetic), got {v:g}")
        return v

    @field_validator("up")
    @classmethod
    def _not_parallel(cls, v, info):
        if _norm(v) == 0.0:
            raise ValueError("up is the zero vector")
        pos, at = info.data.get("position"), info.data.get("look_at")
        if pos is not None and at is not None:
            fwd = _sub(at, pos)
            # relative test: sin(angle between up and forward) below 1e-9 leaves `right` undefined
            if _norm(fwd) > 0.0 and _norm(_cross(unit(fwd), unit(v))) <= 1e-9:
                raise ValueError("up is parallel to the view direction (look_at - position)")
        return v


# ---------------------------------------------------------------------------------------------
# Materials


class Material(_Model):
    """Lambertian diffuse surface, optionally an area emitter."""

    albedo: Albedo = Field(description="RGB reflectance, each in [0, 1]")
    emission: Radiance = Field((0.0, 0.0, 0.0), description="RGB radiance emitted from the front side, >= 0")
    two_sided: bool = Field(False, strict=True, description="reflect and emit on both sides (default: front side only)")


# ---------------------------------------------------------------------------------------------
# Shapes. Each knows its triangle count so limits can be checked before anything is allocated.


class MeshShape(_Model):
    """Inline triangle mesh: `faces` index `vertices` (0-based); winding gives the front side."""

    type: Literal["mesh"]
    vertices: list[Vec3] = Field(min_length=3)
    faces: list[tuple[Index, Index, Index]] = Field(min_length=1)
    material: str

    @field_validator("faces")
    @classmethod
    def _indices_in_range(cls, faces, info):
        verts = info.data.get("vertices")
        if verts is None:
            return faces
        n = len(verts)
        bad = [(i, f) for i, f in enumerate(faces) if min(f) < 0 or max(f) >= n]
        if bad:
            shown = ", ".join(f"face {i} = {list(f)}" for i, f in bad[:5])
            more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
            raise ValueError(f"vertex index out of range [0, {n - 1}]: {shown}{more}")
        return faces

    def triangle_count(self) -> int:
        return len(self.faces)


class QuadShape(_Model):
    """A parallelogram `corner + s edge_u + t edge_v` (s, t in [0,1]), front side
    cross(edge_u, edge_v); or any planar quad given as 4 `vertices` in order around it, front side
    cross(v1 - v0, v2 - v0). Two triangles."""

    type: Literal["quad"]
    corner: Vec3 | None = None
    edge_u: Vec3 | None = None
    edge_v: Vec3 | None = None
    vertices: tuple[Vec3, Vec3, Vec3, Vec3] | None = None
    material: str

    @model_validator(mode="after")
    def _one_form(self):
        parallelogram = (self.corner, self.edge_u, self.edge_v)
        if self.vertices is not None:
            if any(p is not None for p in parallelogram):
                raise ValueError("give either corner/edge_u/edge_v or vertices, not both")
        elif any(p is None for p in parallelogram):
            raise ValueError("give corner, edge_u and edge_v (or 4 vertices)")
        if self.vertices is not None:
            _check_quad_vertices(self.vertices)
        return self

    def triangle_count(self) -> int:
        return 2


# how far (over the quad's size) a 4th vertex may lie off the plane of the other three: float32
# rounding of a planar quad is ~1e-7 of its size
QUAD_PLANARITY = 1e-6


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _check_quad_vertices(vertices) -> None:
    """ValueError unless the 4 vertices go round one plane: the quad is rendered as the triangles
    (v0, v1, v2) and (v0, v2, v3), so vertices out of order gave two triangles facing opposite ways
    over other ground (half of it invisible from the front), and a 4th vertex off the plane a fold,
    both without a word (a walk through the docs, session 35). Coincident vertices are left to
    compile_scene, which drops a zero-area triangle with a warning."""
    v0 = vertices[0]
    offsets = [_sub(v, v0) for v in vertices[1:]]
    size = max(abs(c) for o in offsets for c in o)
    if size == 0.0:
        return
    a, b, c = ([x / size for x in o] for o in offsets)  # scaled: no overflow, no underflow
    n1, n2 = _cross(a, b), _cross(b, c)  # (v0, v1, v2)'s and (v0, v2, v3)'s normals
    l1, l2 = _norm(n1), _norm(n2)
    if l1 == 0.0 or l2 == 0.0:
        return
    if _dot(n1, n2) < 0.0:
        raise ValueError("vertices are not in order around the quad: its triangles (v0, v1, v2) and "
                         "(v0, v2, v3) face opposite ways")
    off = abs(_dot(n1, c)) / l1
    if off > QUAD_PLANARITY:
        raise ValueError(f"the 4 vertices are not in one plane (v3 is {off * size:.3g} off the plane of v0, v1, "
                         "v2): give a planar quad, or a mesh of two triangles")


class BoxShape(_Model):
    """Axis-aligned box [min, max], optionally rotated by `rotate_y_deg` about the vertical axis
    through its centre (counter-clockwise seen from +y), then mapped by `transform` (a row-major 4x4
    or 3x4 affine matrix, world = M @ [x, y, z, 1]). Faces point outward. 12 triangles."""

    type: Literal["box"]
    min: Vec3
    max: Vec3
    rotate_y_deg: Finite = 0.0
    transform: list[tuple[Finite, Finite, Finite, Finite]] | None = Field(
        None, min_length=3, max_length=4, description="row-major affine matrix, 3 or 4 rows of 4")
    material: str

    @field_validator("max")
    @classmethod
    def _max_above_min(cls, v, info):
        lo = info.data.get("min")
        if lo is not None and not all(b > a for a, b in zip(lo, v)):
            raise ValueError(f"max {list(v)} must exceed min {list(lo)} on every axis")
        return v

    @field_validator("transform")
    @classmethod
    def _affine_invertible(cls, m):
        if m is None:
            return m
        if len(m) == 4 and tuple(m[3]) != (0.0, 0.0, 0.0, 1.0):
            raise ValueError("the 4th row of an affine transform must be [0, 0, 0, 1]")
        scale = max(_norm(row[:3]) for row in m[:3])
        if scale == 0.0:
            raise ValueError("the transform is singular (it flattens the box)")
        # |det| <= 1e-12 scale^3, computed on the rows over scale so that a uniform scale of 1e200
        # or 1e-200 neither overflows nor underflows into "singular" (the triangles' coordinates
        # are bounded by renderer.geometry instead)
        a = [[c / scale for c in row[:3]] for row in m[:3]]
        det = (a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
               - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
               + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]))
        if abs(det) <= 1e-12:
            raise ValueError("the transform is singular (it flattens the box)")
        return m

    def triangle_count(self) -> int:
        return 12


class HeightfieldShape(_Model):
    """Procedural fractal terrain (spectral synthesis, `renderer.heightfield`): a regular grid of
    `resolution` x `resolution` cells over x in center.x +- size[0]/2, z in center.z +- size[1]/2,
    with heights center.y + [0, height]. Normals point up (+y)."""

    type: Literal["heightfield"]
    center: Vec3 = Field((0.0, 0.0, 0.0), description="x, z of the grid's centre; y of its base")
    size: tuple[Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)], Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]] = Field(
        description="extent in x and in z, world units")
    height: NonNeg = Field(description="height of the highest point above the base, world units")
    resolution: int = Field(gt=0, le=4096, strict=True, description="grid cells per side")
    beta: float = Field(2.0, ge=0.0, le=4.0, allow_inf_nan=False, strict=True, description=(
        "spectral exponent: amplitude ~ 1/f^beta (power ~ 1/f^(2 beta)); larger = smoother, "
        "lower-frequency terrain. beta = H + 1 for a fractional Brownian surface of Hurst exponent H"))
    mountain: bool = Field(True, strict=True, description=(
        "shape the terrain as one mountain: the fractal rides on a dome that falls to the base at "
        "the border (false: plain periodic fractal terrain)"))
    seed: int = Field(0, ge=0, strict=True, description="numpy default_rng seed")
    material: str

    def triangle_count(self) -> int:
        return 2 * self.resolution * self.resolution


Shape = Annotated[Union[MeshShape, QuadShape, BoxShape, HeightfieldShape], Field(discriminator="type")]
SHAPE_TYPES = ("mesh", "quad", "box", "heightfield")


# ---------------------------------------------------------------------------------------------
# Environment: the radiance of rays that leave the scene.


class BlackEnvironment(_Model):
    type: Literal["black"]


class ConstantEnvironment(_Model):
    type: Literal["constant"]
    radiance: Radiance


class SkyEnvironment(_Model):
    """Gradient sky: horizon + (zenith - horizon) * d.y above the horizon (d = unit direction, world
    +y up), `ground` below it, plus an optional sun disc of uniform radiance."""

    type: Literal["sky"]
    zenith: Radiance
    horizon: Radiance
    ground: Radiance = (0.0, 0.0, 0.0)
    sun_direction: Vec3 = Field((0.0, 1.0, 0.0), description="towards the sun; normalised on compile")
    sun_radiance: Radiance = Field((0.0, 0.0, 0.0), description="radiance of the disc; 0 = no sun")
    # at least 1e-4 degrees: below that 1 - cos(radius), the disc's solid angle over 2 pi, has
    # lost most of its float64 digits (1e-7 gave exactly 0, and a NaN image)
    sun_angular_radius_deg: float = Field(0.265, ge=1e-4, le=90.0, allow_inf_nan=False, strict=True,
                                          description="angular radius of the sun disc, degrees")

    @field_validator("sun_direction")
    @classmethod
    def _nonzero(cls, v):
        if _norm(v) == 0.0:
            raise ValueError("sun_direction is the zero vector")
        return v


Environment = Annotated[
    Union[BlackEnvironment, ConstantEnvironment, SkyEnvironment], Field(discriminator="type")]
ENV_TYPES = ("black", "constant", "sky")


# ---------------------------------------------------------------------------------------------
# Scene


class Scene(_Model):
    """A whole scene. Build it with `load_scene` (which also checks names and limits)."""

    description: str = ""
    camera: Camera
    materials: dict[Annotated[str, Field(min_length=1)], Material]
    shapes: list[Shape]
    environment: Environment = BlackEnvironment(type="black")
    max_depth: int = Field(8, ge=1, le=MAX_DEPTH, strict=True, description=(
        "longest path in segments counting the camera ray (Mitsuba): 1 = emitters only, 2 = direct"))

    @field_validator("shapes")
    @classmethod
    def _not_empty(cls, shapes):
        if not shapes:
            raise ValueError("the scene has no shapes")
        return shapes

    def triangle_count(self) -> int:
        """Triangles before degenerate ones are dropped."""
        return sum(s.triangle_count() for s in self.shapes)


def check_scene(scene: Scene, limits: SceneLimits = SceneLimits()) -> None:
    """What one field cannot check: material names and resource limits. Raises SceneError."""
    problems: list[tuple[str, str]] = []
    known = ", ".join(sorted(scene.materials)) or "(none)"
    for i, shape in enumerate(scene.shapes):
        if shape.material not in scene.materials:
            problems.append((f"shapes.{i}.material",
                             f"shape {i} ({shape.type}) uses unknown material {shape.material!r}; known: {known}"))
    cam = scene.camera
    if cam.width > limits.max_width:
        problems.append(("camera.width", f"{cam.width} px exceeds the limit of {limits.max_width}"))
    if cam.height > limits.max_height:
        problems.append(("camera.height", f"{cam.height} px exceeds the limit of {limits.max_height}"))
    n_tri = scene.triangle_count()
    if n_tri > limits.max_triangles:
        biggest = max(range(len(scene.shapes)), key=lambda i: scene.shapes[i].triangle_count())
        problems.append(("shapes", f"{n_tri} triangles exceed the limit of {limits.max_triangles} "
                                   f"(largest: shapes.{biggest}, {scene.shapes[biggest].triangle_count()})"))
    if problems:
        raise SceneError(problems)


def load_scene(obj: dict | str | bytes | os.PathLike, limits: SceneLimits = SceneLimits()) -> Scene:
    """Validate a scene given as a dict, JSON text (str or bytes), or a path to a JSON file.

    Raises SceneError listing every problem as `field.path: message`."""
    if isinstance(obj, os.PathLike):
        with open(obj, "rb") as fh:
            obj = fh.read()
    if isinstance(obj, (str, bytes)):
        obj = parse_json(obj)
    if not isinstance(obj, dict):
        raise SceneError([("(document)", f"a scene is a JSON object, not {type(obj).__name__}")])
    try:
        scene = Scene.model_validate(obj)
    except ValidationError as exc:
        raise SceneError(validation_problems(exc, SHAPE_TYPES, ENV_TYPES)) from None
    check_scene(scene, limits)
    return scene


def canonical_json(scene: Scene) -> str:
    """Sorted keys, no whitespace, defaults filled in: equal scenes give equal text."""
    return json.dumps(scene.model_dump(mode="json"), sort_keys=True, separators=(",", ":"),
                      allow_nan=False)


def scene_hash(scene: Scene) -> str:
    """sha256 (hex) of `canonical_json(scene)`: the cache key of the Embree build."""
    return hashlib.sha256(canonical_json(scene).encode("utf-8")).hexdigest()


def scene_json_schema() -> dict[str, Any]:
    """The published JSON Schema (draft 2020-12) of a scene document."""
    schema = Scene.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "tolfarm scene"
    return schema


if __name__ == "__main__":  # python -m renderer.scene [out.json]: regenerate the published schema
    import sys

    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "docs", "scene.schema.json")
    with open(out, "w") as fh:
        json.dump(scene_json_schema(), fh, indent=1, sort_keys=True)
        fh.write("\n")
    print(f"wrote {os.path.normpath(out)}")
