"""Mitsuba 3 scenes (XML text or the Python dict form) -> tolfarm `Scene`, for the subset tolfarm renders.

Pure: text or dict plus the bytes of uploaded meshes in, a validated Scene out; no file is opened.

The subset, with Mitsuba's meaning kept (`mi.load_file` / `mi.load_dict` render the same image up to
noise and the pixel filter):
  sensor    `perspective`: `to_world` (look-at or any rigid/uniformly scaled matrix), `fov` +
            `fov_axis` (x, y, diagonal, smaller, larger) or `focal_length` (35 mm film, diagonal);
            `near_clip`, `far_clip`, `focus_distance` accepted and ignored (rays start at the camera;
            a warning for a clip plane that cuts the geometry); a uniformly scaled to_world
            is used for its rotation and position, with a warning (Mitsuba refuses it)
  film      `hdrfilm` `width`/`height`; its `rfilter` becomes a box filter (a warning unless `box`)
  sampler   any: tolfarm draws its own samples
  integrator `path` `max_depth` (-1 = unbounded -> 1024; roulette ends paths), `rr_depth` ignored;
            none: path at max_depth -1, with a warning (Mitsuba's mi.render refuses the scene)
  shapes    `rectangle`, `cube`, `obj`, `ply` with `to_world` and `flip_normals`; meshes are shaded
            flat, with a warning for one that is not flat and lacks `face_normals` true (Mitsuba
            shades it smoothly)
  bsdf      `diffuse` with RGB / uniform `reflectance` (default 0.5), `twosided` around one diffuse
            (a shape without a BSDF: diffuse 0.5, or 0 if it emits, as Mitsuba's default)
  emitters  `area` on a shape (front side only), `constant` (the environment)
            (their radiance a uniform <spectrum>: Mitsuba's D65 illuminant times it)
  XML       `<default name= value=>` and `$name` in attribute values, `<ref id=>`, transforms made of
            translate / rotate / scale / matrix / lookat (composed in document order)
Anything else is refused with the plugin's name and where it is: `line N` (XML) or the key path
(dict). Mesh files come from `meshes[filename]`, exactly as the scene spells the file name.

Sides: Mitsuba's front side is where the shading normal points. For `rectangle` and `cube` that is
to_world's normal transform of the local normal, so a mirroring to_world reverses the winding here;
for `obj`/`ply` with vertex normals (and `face_normals` false) it is where the normals point, mapped
by to_world's inverse transpose: each face is wound to face the mean of its vertex normals (then
`flip_normals` reverses it), while tolfarm still shades flat; without normals it is the transformed
winding.
"""
from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from renderer.geometry import check_renderable, shape_triangles
from renderer.meshes import (MeshError, check_normals, inline_mesh_files, linear_part, mesh_shape,
                             parse_mesh_normals, transformed)
from renderer.scene import MAX_RADIANCE, Scene, SceneError, SceneLimits, load_scene, parse_json
from renderer.mitsuba_tree import Node, parse_dict, parse_xml

FORMATS = ("tolfarm", "mitsuba_xml", "mitsuba_dict")
UNBOUNDED_DEPTH = 1024  # the scene model's largest max_depth: Mitsuba's -1 (no limit)
FILM_35MM_DIAGONAL = math.hypot(36.0, 24.0)  # mm: Mitsuba's focal_length refers to 35 mm film
# An emitter's uniform <spectrum> is Mitsuba's D65 illuminant scaled by its value, in RGB that
# (mitsuba 3.9.1 scalar_rgb, the radiance it loads for spectrum 1); a BSDF's stays uniform
D65_RGB = (1.2047939, 0.948291, 0.90891606)

# Mitsuba's local geometry of its built-in shapes (vertex_positions_buffer / faces_buffer of an
# identity to_world in Mitsuba 3.9.1), so that imported triangles are Mitsuba's own.
RECTANGLE_V = np.array([[-1, -1, 0], [1, -1, 0], [-1, 1, 0], [1, 1, 0]], dtype=np.float64)
RECTANGLE_F = np.array([[1, 2, 0], [1, 3, 2]], dtype=np.int64)
CUBE_V = np.array([
    [1, -1, -1], [1, -1, 1], [-1, -1, 1], [-1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, 1, 1], [1, 1, 1],
    [1, -1, -1], [1, 1, -1], [1, 1, 1], [1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1],
    [-1, -1, 1], [-1, 1, 1], [-1, 1, -1], [-1, -1, -1], [1, 1, -1], [1, -1, -1], [-1, -1, -1],
    [-1, 1, -1]], dtype=np.float64)
CUBE_F = np.array([[0, 1, 2], [3, 0, 2], [4, 5, 6], [7, 4, 6], [8, 9, 10], [11, 8, 10], [12, 13, 14],
                   [15, 12, 14], [16, 17, 18], [19, 16, 18], [20, 21, 22], [23, 20, 22]], dtype=np.int64)

SUPPORTED = "perspective sensor, hdrfilm, path integrator, rectangle/cube/obj/ply shapes, " \
            "diffuse/twosided BSDFs, area/constant emitters"
IGNORED_FILTERS = ("gaussian", "tent", "lanczos", "mitchell", "catmullrom")


@dataclass(frozen=True)
class Imported:
    """An imported scene, what was approximated (`warnings`) and the uploaded files it used."""

    scene: Scene
    warnings: tuple[str, ...] = ()
    mesh_files: tuple[str, ...] = ()


class _Refused(Exception):
    def __init__(self, where: str, msg: str):
        self.where, self.msg = where, msg


def _plugin_refused(node: Node, hint: str = "") -> _Refused:
    kind = f"{node.kind} " if node.kind else ""
    return _Refused(node.where, f"the {kind}plugin '{node.type}' is not supported"
                                + (f" ({hint})" if hint else f"; tolfarm renders: {SUPPORTED}"))


@dataclass
class _Converter:
    meshes: Mapping[str, bytes]
    limits: SceneLimits
    form: str
    ids: dict[str, Node] = field(default_factory=dict)
    materials: dict[str, dict] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    used: list[str] = field(default_factory=list)
    triangles: int = 0
    clips: list[tuple[str, float, float, str]] = field(default_factory=list)  # (name, value, default, where)

    # -- properties ----------------------------------------------------------------------------
    def only(self, node: Node, allowed: set[str]) -> None:
        """Refuse any property or nested plugin `node` has that tolfarm would silently ignore."""
        for name, v in node.props.items():
            if name not in allowed:
                raise _Refused(v.where, f"property '{name}' of the {node.kind} plugin '{node.type}' "
                                        "is not supported")
        for name, child in node.children:
            kind = self.resolve(child).kind
            if kind in (None, "texture") or ((name or kind) not in allowed and kind not in allowed):
                raise _plugin_refused(self.resolve(child), f"as '{name or kind}' of {node.kind} '{node.type}'")

    def number(self, node: Node, name: str, default=None, kinds=("float", "integer")) -> Any:
        v = node.props.get(name)
        if v is None:
            if default is None:
                raise _Refused(node.where, f"the {node.kind} plugin '{node.type}' needs '{name}'")
            return default
        if v.kind not in kinds or not math.isfinite(float(v.value)):
            raise _Refused(v.where, f"'{name}' must be a finite {' or '.join(kinds)}, got {v.value!r}")
        return v.value

    def flag(self, node: Node, name: str) -> bool:
        v = node.props.get(name)
        if v is not None and v.kind != "boolean":
            raise _Refused(v.where, f"'{name}' must be a boolean, got {v.value!r}")
        return bool(v.value) if v is not None else False

    def color(self, node: Node, name: str, default=None, upper: float | None = None,
              illuminant: bool = False) -> list[float]:
        """An RGB triple from rgb, a uniform spectrum, a float or a 3-list; textures refused.
        illuminant: an emitter's radiance, where a uniform spectrum means D65 (D65_RGB)."""
        for child_name, child in node.children:
            if child_name == name:
                raise _plugin_refused(child, f"'{name}' must be an RGB value, not a texture")
        v = node.props.get(name)
        if v is None:
            if default is None:
                raise _Refused(node.where, f"the {node.kind} plugin '{node.type}' needs '{name}'")
            return [float(default)] * 3
        rgb = v.value if v.kind in ("rgb", "array") else [v.value] * 3 if v.kind in ("float", "integer", "spectrum") else None
        if rgb is None or len(rgb) != 3:
            raise _Refused(v.where, f"'{name}' must be an RGB value or one number, got {v.value!r}")
        rgb = [float(c) * (w if illuminant and v.kind == "spectrum" else 1.0) for c, w in zip(rgb, D65_RGB)]
        if not all(math.isfinite(c) and c >= 0.0 and (upper is None or c <= upper) for c in rgb):
            bound = f"in [0, {upper:g}]" if upper is not None else ">= 0"
            raise _Refused(v.where, f"'{name}' {rgb} must be finite and {bound}")
        return rgb

    def matrix(self, node: Node, name: str = "to_world") -> np.ndarray:
        """The affine 4x4 to_world (identity if absent); singular or projective ones refused."""
        v = node.props.get(name)
        if v is None:
            return np.eye(4)
        m = np.asarray(v.value, dtype=np.float64) if v.kind == "transform" else None
        if m is None or m.shape != (4, 4):
            raise _Refused(v.where, f"'{name}' must be a 4x4 transform")
        if not np.isfinite(m).all():  # a <rotate x="1e300"> composes past float64 (said "must be a 4x4 transform")
            raise _Refused(v.where, f"'{name}' overflows: its composed matrix has numbers beyond float64's range")
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
            raise _Refused(v.where, f"'{name}' is projective (last row {m[3].tolist()}): only affine transforms")
        # scaled first: a <scale value="1e300"/> overflowed det() and scale ** 3 (two numpy
        # warnings, then "singular"); it is the shape's size the scene's limits then refuse
        lin = linear_part(m)
        if abs(np.linalg.det(lin)) <= 1e-12 * np.linalg.norm(lin, axis=0).max() ** 3:
            # a sensor's said as a sensor's: "it flattens the shape" named no shape there (session 35)
            raise _Refused(v.where, f"'{name}' is singular (it flattens the {'view' if node.kind == 'sensor' else 'shape'})")
        return m

    def resolve(self, node: Node) -> Node:
        if node.type != "ref":
            return node
        target = self.ids.get(node.id or "")
        if target is None:
            raise _Refused(node.where, f"reference to unknown id {node.id!r}")
        return target

    def nested(self, node: Node, kind: str) -> list[Node]:
        return [self.resolve(c) for _, c in node.children if self.resolve(c).kind == kind]

    # -- plugins -------------------------------------------------------------------------------
    def camera(self, sensor: Node) -> dict:
        if sensor.type != "perspective":
            raise _plugin_refused(sensor, "tolfarm has a pinhole perspective camera only")
        self.only(sensor, {"to_world", "fov", "fov_axis", "focal_length", "near_clip", "far_clip",
                           "focus_distance", "film", "sampler", "principal_point_offset_x",
                           "principal_point_offset_y"})
        for off in ("principal_point_offset_x", "principal_point_offset_y"):
            if self.number(sensor, off, 0.0) != 0.0:
                raise _Refused(sensor.props[off].where, f"'{off}' must be 0 (no off-axis projection)")
        films = self.nested(sensor, "film")
        width, height = self.film(films[0]) if films else (768, 576)  # Mitsuba's default film
        m = self.matrix(sensor)
        a = m[:3, :3]
        norms = np.linalg.norm(a, axis=0)
        if not np.allclose(a.T @ a, np.diag(norms ** 2), rtol=0, atol=1e-5 * norms.max() ** 2) \
                or np.ptp(norms) > 1e-5 * norms.max():
            raise _Refused(sensor.props["to_world"].where, "the sensor's to_world shears or scales "
                           "non-uniformly: give a look-at or a rotation + translation")
        if np.any(np.abs(norms ** 2 - 1.0) > 1e-3):  # Mitsuba 3.9.1's limit, measured: 1.0001 passes, 1.0005 not
            self.warnings.append(f"{sensor.props['to_world'].where}: the sensor's to_world scales by "
                                 f"{float(norms.mean()):.6g}: Mitsuba refuses this (\"Scale factors in the "
                                 "camera-to-world transformation are not allowed!\"); tolfarm uses its "
                                 "rotation and position only")
        forward, up = a[:, 2] / norms[2], a[:, 1] / norms[1]
        # Mitsuba's image right is camera -x; tolfarm's is cross(forward, up): a mirror cannot be drawn
        if np.dot(-a[:, 0], np.cross(forward, up)) <= 0.0:
            raise _Refused(sensor.props["to_world"].where, "the sensor's to_world mirrors the image")
        self.clip_planes(sensor)
        tan_v = self.tan_half_vertical(sensor, width, height)
        position = m[:3, 3]
        return {"position": position.tolist(), "look_at": (position + forward).tolist(), "up": up.tolist(),
                "vfov_deg": math.degrees(2.0 * math.atan(tan_v)), "width": width, "height": height}

    def clip_planes(self, sensor: Node) -> None:
        """Keep near_clip / far_clip other than Mitsuba's defaults (clip_warnings, once the
        geometry is known)."""
        for name, default in (("near_clip", 1e-2), ("far_clip", 1e4)):
            if name in sensor.props and float(self.number(sensor, name)) != default:
                v = sensor.props[name]
                self.clips.append((name, float(v.value), default, v.where))

    def tan_half_vertical(self, sensor: Node, width: int, height: int) -> float:
        """tan(vertical fov / 2) from Mitsuba's fov + fov_axis (or focal_length, diagonal)."""
        if "fov" in sensor.props:
            if "focal_length" in sensor.props:
                raise _Refused(sensor.where, "give fov or focal_length, not both")
            fov = float(self.number(sensor, "fov"))
            if not 0.0 < fov < 180.0:
                raise _Refused(sensor.props["fov"].where, f"fov {fov} must be in (0, 180) degrees")
            axis = sensor.props.get("fov_axis")
            axis_name = str(axis.value) if axis is not None else "x"  # a dict's list: unhashable below
        else:
            v = sensor.props.get("focal_length")
            text = str(v.value) if v is not None else "50mm"
            match = re.fullmatch(r"\s*([0-9.eE+-]+)\s*(mm)?\s*", text)
            try:
                mm = float(match.group(1)) if match else -1.0
            except ValueError:  # '1.2.3' or 'e' fit the pattern: a ValueError, a 500 (session 33)
                mm = -1.0
            if not (match and math.isfinite(mm) and mm > 0):
                raise _Refused(v.where, f"focal_length {text!r} must be a length in mm like '50mm'")
            fov, axis_name = math.degrees(2.0 * math.atan(FILM_35MM_DIAGONAL / (2.0 * mm))), "diagonal"
            if not fov > 0.0:  # so long that the angle underflows
                raise _Refused(v.where, f"focal_length {text!r} is too long: its field of view is 0 degrees")
            if not fov < 180.0:  # so short that atan rounds to 90 degrees (refused as camera.vfov_deg)
                raise _Refused(v.where, f"focal_length {text!r} is too short: its field of view is 180 degrees")
        aspect = width / height
        axis_name = {"smaller": "y" if aspect > 1 else "x", "larger": "x" if aspect > 1 else "y"}.get(
            axis_name, axis_name)
        t = math.tan(math.radians(fov) / 2.0)
        if axis_name == "x":
            return t / aspect
        if axis_name == "y":
            return t
        if axis_name == "diagonal":
            return t * height / math.hypot(width, height)
        raise _Refused(sensor.props["fov_axis"].where, f"fov_axis {axis_name!r} must be x, y, diagonal, "
                       "smaller or larger")

    def film(self, film: Node) -> tuple[int, int]:
        if film.type != "hdrfilm":
            raise _plugin_refused(film, "use hdrfilm")
        self.only(film, {"width", "height", "rfilter", "pixel_format", "component_format",
                         "file_format", "sample_border"})
        pf = film.props.get("pixel_format")
        if pf is not None and pf.value not in ("rgb", "rgba"):
            raise _Refused(pf.where, f"pixel_format {pf.value!r}: tolfarm renders RGB")
        size = []
        for name, default in (("width", 768), ("height", 576)):
            n = self.number(film, name, default, kinds=("integer",))
            limit = getattr(self.limits, f"max_{name}")
            if not 0 < n <= limit:
                raise _Refused(film.props[name].where, f"film {name} {n} must be in [1, {limit}]")
            size.append(int(n))
        filters = self.nested(film, "rfilter")
        kind = filters[0].type if filters else None
        if kind not in ("box", None) and kind not in IGNORED_FILTERS:
            raise _plugin_refused(filters[0], "tolfarm uses a box pixel filter")
        if kind != "box":
            said = f"rfilter '{kind}' ({filters[0].where})" if kind else "no rfilter (Mitsuba's default: gaussian)"
            self.warnings.append(f"{film.where}: {said} replaced by a box filter: each pixel is the plain "
                                 "mean of its samples, a slightly sharper image than Mitsuba's")
        return size[0], size[1]

    def max_depth(self, root: Node, integrators: list[Node]) -> int:
        if not integrators:
            # mi.render refuses such a scene; path with max_depth -1 is what the file most likely means
            self.warnings.append(f"{root.where}: the scene has no integrator: Mitsuba's mi.render refuses "
                                 "it (\"No integrator specified!\"); tolfarm assumes 'path' with max_depth -1 "
                                 "(unbounded)")
            return UNBOUNDED_DEPTH
        if len(integrators) > 1:
            raise _Refused(integrators[1].where, "more than one integrator")
        node = integrators[0]
        if node.type != "path":
            raise _plugin_refused(node, "tolfarm is a unidirectional path tracer: use 'path'")
        self.only(node, {"max_depth", "rr_depth", "hide_emitters"})
        if self.flag(node, "hide_emitters"):
            raise _Refused(node.props["hide_emitters"].where, "hide_emitters is not supported")
        depth = int(self.number(node, "max_depth", -1, kinds=("integer",)))
        if depth == -1:
            return UNBOUNDED_DEPTH
        if not 1 <= depth <= UNBOUNDED_DEPTH:
            raise _Refused(node.props["max_depth"].where, f"max_depth {depth} must be -1 or in [1, {UNBOUNDED_DEPTH}]")
        return depth

    def bsdf(self, node: Node | None, outer: tuple[Node, ...] = ()) -> tuple[list[float], bool]:
        """(albedo, two_sided) of a diffuse or twosided(diffuse) BSDF; None = Mitsuba's default.
        outer: the twosided BSDFs `node` is inside."""
        if node is None:
            return [0.5, 0.5, 0.5], False
        if node.type == "twosided":
            if any(n is node for n in outer):  # a ref to itself recursed to a RecursionError (a 500)
                raise _Refused(node.where, f"the twosided BSDF {node.id!r} wraps itself (through <ref>)")
            self.only(node, {"bsdf"})
            inner = self.nested(node, "bsdf")
            if len(inner) != 1:
                raise _Refused(node.where, "twosided must wrap exactly one BSDF (one for both sides)")
            albedo, _ = self.bsdf(inner[0], outer + (node,))
            return albedo, True
        if node.type != "diffuse":
            raise _plugin_refused(node, "tolfarm renders diffuse BSDFs (optionally twosided)")
        self.only(node, {"reflectance"})
        return self.color(node, "reflectance", 0.5, upper=1.0), False

    def material(self, shape: Node, name: str) -> str:
        """The material name of a shape: its BSDF's id, or its own name if it emits / is inline."""
        bsdfs = [c for _, c in shape.children if self.resolve(c).kind == "bsdf"]
        if len(bsdfs) > 1:
            raise _Refused(bsdfs[1].where, f"shape {name!r} has more than one BSDF")
        bsdf_node = self.resolve(bsdfs[0]) if bsdfs else None
        albedo, two_sided = self.bsdf(bsdf_node)
        emitters = self.nested(shape, "emitter")
        if bsdf_node is None and emitters:
            albedo = [0.0, 0.0, 0.0]  # Mitsuba's default BSDF of an emitting shape reflects nothing (shape.cpp)
        mat: dict[str, Any] = {"albedo": albedo}
        key = bsdf_node.id if bsdf_node is not None and bsdf_node.id and not emitters else name
        if emitters:
            em = emitters[0]
            if em.type != "area" or len(emitters) > 1:
                raise _plugin_refused(em, "a shape emits through one 'area' emitter")
            self.only(em, {"radiance"})
            if two_sided:
                raise _Refused(em.where, f"shape {name!r}: an area emitter on a twosided BSDF (tolfarm's "
                                         "two-sided surfaces emit on both sides, Mitsuba's area lights on one)")
            mat["emission"] = self.color(em, "radiance", upper=MAX_RADIANCE, illuminant=True)  # said at its line, not as materials.*
        if two_sided:
            mat["two_sided"] = True
        while key in self.materials and self.materials[key] != mat:
            key += "'"
        self.materials[key] = mat
        return key

    def shape(self, node: Node, name: str) -> dict:
        common = {"to_world", "flip_normals", "bsdf", "emitter"}
        if node.type in ("rectangle", "cube"):
            self.only(node, common)
            v, f = (RECTANGLE_V, RECTANGLE_F) if node.type == "rectangle" else (CUBE_V, CUBE_F)
            m = self.matrix(node)
            mirrored = np.linalg.det(linear_part(m)) < 0
            flip, normals = mirrored != self.flag(node, "flip_normals"), None
        elif node.type in ("obj", "ply"):
            self.only(node, common | {"filename", "face_normals", "flip_tex_coords"})
            fname = node.props.get("filename")
            if fname is None or fname.kind != "string":
                raise _Refused(node.where, f"the {node.type} shape needs a 'filename' string")
            if fname.value not in self.meshes:
                raise _Refused(fname.where, f"mesh file {fname.value!r} is missing: it was not given with the scene")
            try:
                v, f, normals = parse_mesh_normals(self.meshes[fname.value], fname.value,
                                                   self.limits.max_triangles - self.triangles)
            except MeshError as exc:
                raise _Refused(fname.where, str(exc)) from None
            if fname.value not in self.used:
                self.used.append(fname.value)
            m, flip = self.matrix(node), self.flag(node, "flip_normals")
            if self.flag(node, "face_normals"):
                normals = None  # Mitsuba then drops the file's normals: the winding is the front
            elif not coplanar(v, f):
                # Mitsuba interpolates vertex normals across faces (the file's, or its own); tolfarm
                # shades each face flat, which only agrees where the mesh is one plane
                said = "the file's" if normals is not None else "its own"
                setting = ('<boolean name="face_normals" value="true"/>' if self.form == "XML"
                           else "'face_normals' to true")
                self.warnings.append(f"{node.where}: the {node.type} shape {name!r} ({fname.value!r}) is not "
                                     f"flat: Mitsuba shades it smoothly with {said} vertex normals, tolfarm "
                                     f"with flat faces; set {setting} for the same image in both")
            if normals is not None:  # used for the front sides: checked (not where they are dropped)
                try:
                    check_normals(normals, v, fname.value)
                except MeshError as exc:
                    raise _Refused(fname.where, str(exc)) from None
        else:
            raise _plugin_refused(node, "tessellate it into an OBJ or PLY mesh" if node.type in (
                "sphere", "disk", "cylinder") else "")
        self.triangles += len(f)
        material = self.material(node, name)
        return mesh_shape(*transformed(v, f, m, flip, normals), material)

    def environment(self, emitters: list[Node]) -> dict:
        """The scene-level emitters: none (black) or one `constant`."""
        for em in emitters:
            if em.type != "constant":
                raise _plugin_refused(em, "area emitters go inside a shape" if em.type == "area" else
                                      "tolfarm has area and constant emitters")
        if not emitters:
            return {"type": "black"}
        if len(emitters) > 1:
            raise _Refused(emitters[1].where, "more than one constant emitter")
        self.only(emitters[0], {"radiance"})
        return {"type": "constant", "radiance": self.color(emitters[0], "radiance", upper=MAX_RADIANCE,
                                                           illuminant=True)}

    # -- the scene -----------------------------------------------------------------------------
    def scene(self, root: Node) -> dict:
        if root.type != "scene":
            raise _Refused(root.where, f"the document is a '{root.type}', not a scene")
        problems: list[tuple[str, str]] = []

        def declared(node: Node):  # Mitsuba's ids are the document's: a nested object's can be referenced too
            for _, child in node.children:
                if child.type != "ref":
                    yield child
                    yield from declared(child)

        for child in declared(root):
            if child.id:
                if child.id in self.ids:  # the later one silently replaced the first; Mitsuba refuses it too
                    problems.append((child.where, f"duplicate id {child.id!r} (the first is at "
                                                  f"{self.ids[child.id].where})"))
                    continue
                self.ids[child.id] = child
        by_kind: dict[str, list[Node]] = {}
        for _, child in root.children:
            by_kind.setdefault(self.resolve(child).kind, []).append(self.resolve(child))
        for kind, nodes in by_kind.items():
            if kind not in ("sensor", "integrator", "shape", "bsdf", "emitter"):
                problems.append((nodes[0].where, _plugin_refused(nodes[0]).msg))
        for name in root.props:
            problems.append((root.props[name].where, f"property '{name}' of the scene is not supported"))

        def attempt(convert):  # collect every refusal, one per top-level object
            try:
                return convert()
            except _Refused as exc:
                problems.append((exc.where, exc.msg))

        camera = attempt(lambda: self.camera(self.one_sensor(root, by_kind.get("sensor", []))))
        max_depth = attempt(lambda: self.max_depth(root, by_kind.get("integrator", [])))
        env = attempt(lambda: self.environment(by_kind.get("emitter", [])))
        named = [(n, n.id or f"shape{k}") for k, n in enumerate(by_kind.get("shape", []))]
        shapes = [attempt(lambda n=n, name=name: self.shape(n, name)) for n, name in named]
        if problems:  # once each: a bad BSDF referenced by six shapes is one problem, not six
            raise SceneError(list(dict.fromkeys(problems)))
        return {"description": f"imported from Mitsuba 3 ({self.form}); shapes: "
                               + ", ".join(name for _, name in named),
                "camera": camera, "materials": self.materials, "shapes": shapes,
                "environment": env, "max_depth": max_depth}

    @staticmethod
    def one_sensor(root: Node, sensors: list[Node]) -> Node:
        if len(sensors) != 1:
            raise _Refused(root.where, f"the scene needs exactly one sensor, it has {len(sensors)}")
        return sensors[0]


def coplanar(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether every vertex of `faces` lies in one plane (to 1e-6 of the mesh's size), where
    smooth and flat shading are the same. An affine to_world keeps planes: the file's own
    coordinates decide."""
    used = vertices[np.unique(faces)]
    tri = vertices[faces]
    winding = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(winding, axis=1)
    k = int(np.argmax(area))  # the largest face gives the plane most precisely
    if not area[k] > 0.0:
        return True  # no area at all: nothing is shaded
    size = float(np.ptp(used, axis=0).max())
    return bool(np.abs((used - tri[k, 0]) @ (winding[k] / area[k])).max() <= 1e-6 * size)


def _convert(root: Node, meshes: Mapping[str, bytes], limits: SceneLimits, form: str) -> Imported:
    conv = _Converter(meshes=meshes, limits=limits, form=form)
    try:
        doc = conv.scene(root)
    except _Refused as exc:
        raise SceneError([(exc.where, exc.msg)]) from None
    scene = load_scene(doc, limits)
    return Imported(scene, tuple(conv.warnings) + tuple(clip_warnings(scene, conv.clips)), tuple(conv.used))


def clip_warnings(scene: Scene, clips: list[tuple[str, float, float, str]]) -> list[str]:
    """A warning for each clip plane that cuts the scene's geometry: Mitsuba's rays start at depth
    near_clip and end at far_clip (depth along the view axis), so it does not see what is nearer
    or farther; tolfarm, which has no clipping planes, draws it. A triangle's depths lie between
    its corners'. A plane that cuts nothing changes nothing (Mitsuba's Cornell box sets near 0.001
    and far 100 around a box 2.9-4.9 deep)."""
    if not clips or not scene.shapes:
        return []
    cam = scene.camera
    pos = np.asarray(cam.position, np.float64)
    with np.errstate(all="ignore"):  # a shape beyond the size limit (refused next) overflows here
        forward = np.asarray(cam.look_at, np.float64) - pos
        forward = forward / np.linalg.norm(forward)
        depth = (np.concatenate([shape_triangles(s).reshape(-1, 3) for s in scene.shapes]) - pos) @ forward
        nearest, farthest = float(depth.min()), float(depth.max())
    if not (np.isfinite(nearest) and np.isfinite(farthest)):
        return []
    out = []
    for name, value, default, where in clips:
        if value > nearest if name == "near_clip" else value < farthest:
            side = "nearer" if name == "near_clip" else "farther"
            out.append(f"{where}: {name} {value:g} is ignored: tolfarm's camera rays start at the camera and are "
                       f"not clipped, so the geometry {side} than {value:g} (it lies {nearest:.3g} to "
                       f"{farthest:.3g} deep) is drawn here and not by Mitsuba (default {default:g})")
    return out


def from_mitsuba_xml(text: str | bytes, meshes: Mapping[str, bytes] | None = None,
                     params: Mapping[str, str] | None = None, limits: SceneLimits = SceneLimits()) -> Imported:
    """A Mitsuba 3 XML scene; `params` override its `<default>`s (like `mi.load_file(..., **params)`)."""
    return _convert(parse_xml(text, dict(params or {})), meshes if meshes is not None else {}, limits, "XML")


def from_mitsuba_dict(d: Mapping, meshes: Mapping[str, bytes] | None = None,
                      limits: SceneLimits = SceneLimits()) -> Imported:
    """A Mitsuba 3 scene dict (`mi.load_dict` form). Transforms: 4x4 row-major nested lists, 16
    numbers, or objects with a `.matrix` (mi.ScalarTransform4f)."""
    return _convert(parse_dict(d), meshes if meshes is not None else {}, limits, "dict")


def import_scene(scene: Any, fmt: str = "tolfarm", meshes: Mapping[str, bytes] | None = None,
                 params: Mapping[str, str] | None = None, limits: SceneLimits = SceneLimits(),
                 renderable: bool = True) -> Imported:
    """Any accepted scene form: a native document (dict or JSON text, `mesh_file` shapes resolved
    from `meshes`), Mitsuba XML text, or a Mitsuba dict. Raises SceneError naming where.

    renderable: also what compile_scene would refuse (every triangle degenerate) and its warnings
    (no light, triangles dropped), added to the import's (renderer.geometry.check_renderable), so
    that a scene is refused where it is submitted, not in the workers. False for a caller that
    compiles the scene next, which says the same."""
    imported = _import(scene, fmt, meshes if meshes is not None else {}, params, limits)
    if not renderable:
        return imported
    return replace(imported, warnings=imported.warnings + tuple(check_renderable(imported.scene, limits)))


def _import(scene: Any, fmt: str, meshes: Mapping[str, bytes], params: Mapping[str, str] | None,
            limits: SceneLimits) -> Imported:
    if fmt == "mitsuba_xml":
        if not isinstance(scene, (str, bytes)):
            raise SceneError([("(document)", "a mitsuba_xml scene is XML text")])
        return from_mitsuba_xml(scene, meshes, params, limits)
    if params:
        raise SceneError([("(document)", "params ($name values) are for mitsuba_xml scenes only")])
    if fmt == "mitsuba_dict":
        if not isinstance(scene, Mapping):
            raise SceneError([("(document)", "a mitsuba_dict scene is a JSON object")])
        return from_mitsuba_dict(scene, meshes, limits)
    if fmt != "tolfarm":
        raise SceneError([("(document)", f"unknown scene format {fmt!r}: one of {', '.join(FORMATS)}")])
    if isinstance(scene, (str, bytes)):
        scene = parse_json(scene)
    used = [s.get("file") for s in scene.get("shapes", []) if isinstance(s, dict) and s.get("type") == "mesh_file"] \
        if isinstance(scene, dict) and isinstance(scene.get("shapes"), list) else []
    return Imported(load_scene(inline_mesh_files(scene, meshes, limits), limits),
                    mesh_files=tuple(dict.fromkeys(u for u in used if isinstance(u, str))))

