"""Mitsuba 3 documents (XML text, or the dict form of `mi.load_dict`) -> one plugin tree of `Node`s.

Both forms become the same tree, every node and value tagged with where it came from (`line N` in
the XML, the key path like `sensor.film.rfilter` in the dict), so `renderer.mitsuba_import` checks
and converts one structure and names the place of anything it refuses.

XML: `<default name value>` (anywhere; the first of a name wins, as in Mitsuba; `params` override them) and `$name` in attribute values are
substituted as Mitsuba does; `<transform>` children (translate, rotate, scale, matrix, lookat) are
composed in document order, each applied after the ones before it; a `<lookat>` without `up` takes
Mitsuba's (`default_up`, not world +y). `<include>`, `<alias>`, `<path>`
and DOCTYPE declarations are refused: the importer never opens a file.
"""
from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any
from xml.parsers import expat

import numpy as np

from renderer.scene import MAX_COORD, SceneError

MAX_XML_DEPTH = 64  # elements (and a dict's objects); real scenes nest < 10 deep
PLUGIN_TAGS = ("scene", "integrator", "sensor", "film", "rfilter", "sampler", "bsdf", "shape",
               "emitter", "texture", "medium", "phase", "volume")
INT64_MIN, INT64_MAX = -(1 << 63), (1 << 63) - 1
PROPERTY_TAGS = ("float", "integer", "boolean", "string", "rgb", "spectrum", "point", "vector", "transform")

# Plugin type -> kind, for the dict form (where no tag says it) and for messages.
KINDS = {
    **dict.fromkeys(("perspective", "thinlens", "orthographic", "radiancemeter", "irradiancemeter",
                     "batch", "distant"), "sensor"),
    **dict.fromkeys(("hdrfilm", "specfilm"), "film"),
    **dict.fromkeys(("box", "gaussian", "tent", "lanczos", "mitchell", "catmullrom"), "rfilter"),
    **dict.fromkeys(("independent", "stratified", "multijitter", "orthogonal", "ldsampler"), "sampler"),
    **dict.fromkeys(("path", "direct", "volpath", "volpathmis", "prb", "prb_basic", "aov", "moment",
                     "ptracer", "depth", "stokes", "direct_projective", "prb_projective"), "integrator"),
    **dict.fromkeys(("diffuse", "twosided", "conductor", "roughconductor", "dielectric", "thindielectric",
                     "roughdielectric", "plastic", "roughplastic", "principled", "principledthin", "mask",
                     "blendbsdf", "bumpmap", "normalmap", "null", "polarizer", "retarder", "measured",
                     "hair", "pplastic", "circular"), "bsdf"),
    **dict.fromkeys(("rectangle", "cube", "obj", "ply", "sphere", "disk", "cylinder", "serialized",
                     "shapegroup", "instance", "bsplinecurve", "linearcurve", "sdfgrid", "ellipsoids",
                     "ellipsoidsmesh", "merge"), "shape"),
    **dict.fromkeys(("area", "constant", "point", "spot", "directional", "envmap", "projector",
                     "directionalarea", "sunsky"), "emitter"),
    **dict.fromkeys(("bitmap", "checkerboard", "mesh_attribute", "volume"), "texture"),
    "scene": "scene",
}


@dataclass
class Value:
    kind: str  # float integer boolean string rgb spectrum array transform point vector
    value: Any
    where: str


@dataclass
class Node:
    kind: str | None  # the plugin kind (tag), "ref" for a reference, None if unknown
    type: str  # the plugin type ("ref" for a reference)
    id: str | None
    where: str
    props: dict[str, Value] = field(default_factory=dict)
    children: list[tuple[str | None, Node]] = field(default_factory=list)


def _refuse(where: str, msg: str) -> SceneError:
    return SceneError([(where, msg)])


def _integer(n: int, where: str) -> Value:
    """An integer property, within Mitsuba's int64: a larger one (a 400-digit width) overflowed
    the importer's float() with a traceback, a 500 over the API (a bad-input sweep, session 33)."""
    if not INT64_MIN <= n <= INT64_MAX:
        raise _out_of_range(str(n), where)
    return Value("integer", n, where)


def _out_of_range(text: str, where: str) -> SceneError:
    sign, digits = ("-" if text.startswith("-") else ""), text.strip().lstrip("+-")
    return _refuse(where, f"integer {sign}{digits[:12]}... ({len(digits)} digits) is outside a Mitsuba "
                          "integer's 64-bit range")


# ------------------------------------------------------------------------------------------------
# XML


@dataclass
class _Elem:
    tag: str
    attrs: dict[str, str]
    line: int
    children: list[_Elem] = field(default_factory=list)


def _elements(text: str | bytes) -> _Elem:
    """The element tree with line numbers (expat; DOCTYPE, hence entities, refused)."""
    parser = expat.ParserCreate()
    stack: list[_Elem] = []
    root: list[_Elem] = []

    def start(tag, attrs):
        if len(stack) >= MAX_XML_DEPTH:  # the tree is walked recursively afterwards
            raise _refuse(f"line {parser.CurrentLineNumber}", f"nested deeper than {MAX_XML_DEPTH} elements")
        e = _Elem(tag, dict(attrs), parser.CurrentLineNumber)
        (stack[-1].children if stack else root).append(e)
        stack.append(e)

    def doctype(*_):
        raise _refuse(f"line {parser.CurrentLineNumber}", "DOCTYPE declarations are not supported")

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    parser.StartDoctypeDeclHandler = doctype
    try:
        parser.Parse(text, True)
    except expat.ExpatError as exc:
        raise _refuse(f"line {exc.lineno}", f"not well-formed XML: {expat.ErrorString(exc.code)}") from None
    except UnicodeEncodeError as exc:  # expat reads UTF-8: a lone surrogate (JSON's "\ud800") was a 500
        line = text[:exc.start].count("\n") + 1
        raise _refuse(f"line {line}", f"not Unicode text: {text[exc.start]!r} is a lone surrogate") from None
    if not root:
        raise _refuse("line 1", "no XML element")
    return root[0]


# A number as Mitsuba's XML parser reads one (ASCII digits, an optional exponent): Python's float()
# and int() also take "1_000" and other scripts' digits ("\u0663"), which Mitsuba refuses
NUMBER = r"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?"
INTEGER = r"[+-]?[0-9]+"


def _numbers(text: str, where: str, what: str, counts: tuple[int, ...]) -> list[float]:
    tokens = [x for x in re.split(r"[,\s]+", text.strip()) if x]
    if not all(re.fullmatch(NUMBER, x) for x in tokens):
        # one number said as one: "float 'nan' is not a list of numbers" (a walk, session 35)
        raise _refuse(where, f"{what} {text!r} is not {'a number' if counts == (1,) else 'a list of numbers'}")
    out = [float(x) for x in tokens]
    if len(out) not in counts or not all(math.isfinite(x) for x in out):
        wanted = "a finite number" if counts == (1,) else f"{' or '.join(map(str, counts))} finite numbers"
        raise _refuse(where, f"{what} {text!r} must be {wanted}")
    return out


def _xyz(attrs: dict, where: str, what: str, default: float) -> list[float]:
    if "value" in attrs:
        v = _numbers(attrs["value"], where, what, (1, 3))
        return v * 3 if len(v) == 1 else v
    return [_numbers(attrs.get(c, str(default)), where, f"{what} {c}", (1,))[0] for c in "xyz"]


def rotation(axis, angle_deg: float) -> np.ndarray:
    """4x4 right-handed rotation about `axis` (Mitsuba 3's Transform4f.rotate, which uses the axis as
    given: an axis that is not a unit vector also scales, in Mitsuba and here alike)."""
    a = np.asarray(axis, dtype=np.float64)
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = c * np.eye(3) + s * k + (1 - c) * np.outer(a, a)
    return m


def look_at(origin, target, up) -> np.ndarray:
    """Mitsuba's Transform4f.look_at: columns (left, up', direction, origin); local +z looks ahead."""
    o, t, u = (np.asarray(x, dtype=np.float64) for x in (origin, target, up))
    d = t - o
    left = np.cross(u, d)
    if np.linalg.norm(d) == 0 or np.linalg.norm(left) <= 1e-12 * np.linalg.norm(d) * np.linalg.norm(u):
        raise ValueError("lookat: target equals origin, or up is parallel to the view direction")
    d /= np.linalg.norm(d)
    left /= np.linalg.norm(left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(d, left), d, o
    return m


def default_up(origin, target) -> np.ndarray:
    """The up of a `<lookat>` that gives none: Mitsuba 3 takes the first tangent of
    coordinate_system(normalize(target - origin)) (Duff et al., "Building an orthonormal basis,
    revisited"), not world +y; so a look-at without up is the camera Mitsuba renders (its
    world_transform, to 1e-7)."""
    d = np.asarray(target, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    if np.linalg.norm(d) == 0:
        raise ValueError("lookat: target equals origin, or up is parallel to the view direction")
    n = d / np.linalg.norm(d)
    sign = math.copysign(1.0, n[2])
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    return np.array([1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]])


def _transform(elem: _Elem, values: dict) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused (matrix()), not warned
        return _composed(elem, values)


def _composed(elem: _Elem, values: dict) -> np.ndarray:
    m = np.eye(4)
    for op in elem.children:
        a, where = _subst(op, values), f"line {op.line}"
        step = np.eye(4)
        if op.tag == "translate":
            step[:3, 3] = _xyz(a, where, "translate", 0.0)
        elif op.tag == "scale":
            step[:3, :3] = np.diag(_xyz(a, where, "scale", 1.0))
        elif op.tag == "rotate":
            axis = _xyz(a, where, "rotate axis", 0.0)
            if not any(axis):
                raise _refuse(where, "rotate needs a non-zero axis")
            step = rotation(axis, _numbers(a.get("angle", "0"), where, "angle", (1,))[0])
        elif op.tag == "matrix":
            v = _numbers(a.get("value", ""), where, "matrix", (9, 16))
            if len(v) == 9:
                step[:3, :3] = np.reshape(v, (3, 3))
            else:
                step = np.reshape(v, (4, 4))
        elif op.tag == "lookat":
            vec = {k: _numbers(a[k], where, f"lookat {k}", (3,)) for k in ("origin", "target") if k in a}
            if len(vec) != 2:
                raise _refuse(where, "lookat needs origin and target")
            for k, v in vec.items():  # 1e308 overflowed the norms below: numpy's warnings, then "up is parallel"
                if max(map(abs, v)) > MAX_COORD:
                    raise _refuse(where, f"lookat {k} {a[k]!r} lies beyond {MAX_COORD:.0e} world units "
                                         "(float32 ray tracing): scale the scene down")
            try:
                up = _numbers(a["up"], where, "lookat up", (3,)) if "up" in a else \
                    default_up(vec["origin"], vec["target"])
                size = max(map(abs, up))
                if not 1e-150 < size < 1e150:  # a direction: of 1e308 its cross product overflowed (session 33)
                    up = [c / size for c in up] if size > 0 else up
                step = look_at(vec["origin"], vec["target"], up)
            except ValueError as exc:
                raise _refuse(where, str(exc)) from None
        else:
            raise _refuse(where, f"<{op.tag}> inside <transform> is not supported (translate, rotate, "
                                 "scale, matrix, lookat)")
        m = step @ m
    return m


def _subst(elem: _Elem, values: dict) -> dict[str, str]:
    def one(match):
        if match.group(1) not in values:
            raise _refuse(f"line {elem.line}", f"${match.group(1)} has no <default> and no value given")
        return values[match.group(1)]

    return {k: re.sub(r"\$(\w+)", one, v) for k, v in elem.attrs.items()}


def _property(elem: _Elem, a: dict, values: dict) -> Value:
    where, tag, text = f"line {elem.line}", elem.tag, a.get("value", "")
    if tag == "transform":
        return Value("transform", _transform(elem, values).tolist(), where)
    if tag in ("point", "vector"):
        return Value(tag, _xyz(a, where, tag, 0.0), where)
    if tag == "rgb":
        v = _numbers(text, where, "rgb", (1, 3))
        return Value("rgb", v * 3 if len(v) == 1 else v, where)
    if tag == "spectrum":
        if "filename" in a or ":" in text:
            raise _refuse(where, "a spectrum given by wavelengths or a file is not supported: give rgb")
        return Value("spectrum", _numbers(text, where, "spectrum", (1,))[0], where)
    if tag == "boolean":
        if text.lower() not in ("true", "false"):
            raise _refuse(where, f"boolean {text!r} must be true or false")
        return Value("boolean", text.lower() == "true", where)
    if tag == "integer":
        if not re.fullmatch(INTEGER, text.strip()):
            raise _refuse(where, f"integer {text!r} is not an integer")
        try:
            n = int(text)
        except ValueError:  # over Python's 4300 digits: too long, not a non-integer
            raise _out_of_range(text.strip(), where) from None
        return _integer(n, where)
    if tag == "float":
        return Value("float", _numbers(text, where, "float", (1,))[0], where)
    return Value("string", text, where)


def _xml_node(elem: _Elem, values: dict) -> Node:
    a = _subst(elem, values)
    node = Node(kind=elem.tag, type=a.get("type", "scene" if elem.tag == "scene" else ""), id=a.get("id"),
                where=f"line {elem.line}")
    for child in elem.children:
        ca, where = _subst(child, values), f"line {child.line}"
        if child.tag == "default":
            continue
        if child.tag in PLUGIN_TAGS:
            node.children.append((ca.get("name"), _xml_node(child, values)))
        elif child.tag == "ref":
            node.children.append((ca.get("name"), Node("ref", "ref", ca.get("id"), where)))
        elif child.tag in PROPERTY_TAGS:
            if "name" not in ca:
                raise _refuse(where, f"<{child.tag}> needs a name")
            if ca["name"] in node.props:  # the last one won silently; Mitsuba refuses the scene
                raise _refuse(where, f"property '{ca['name']}' is given twice (first at "
                                     f"{node.props[ca['name']].where})")
            node.props[ca["name"]] = _property(child, ca, values)
        else:
            hint = " (the importer opens no file)" if child.tag in ("include", "path", "resource") else ""
            raise _refuse(where, f"<{child.tag}> is not supported{hint}")
    return node


def parse_xml(text: str | bytes, params: dict[str, str]) -> Node:
    """The plugin tree of Mitsuba XML; `params` give or override `<default>` values."""
    root = _elements(text)
    values: dict[str, str] = {}
    referenced: set[str] = set()
    pending = [root]
    while pending:  # in document order: of two <default>s of one name Mitsuba takes the first
        e = pending.pop()
        if e.tag == "default":
            if "name" not in e.attrs or "value" not in e.attrs:
                raise _refuse(f"line {e.line}", "<default> needs name and value")
            values.setdefault(e.attrs["name"], e.attrs["value"])
        referenced.update(m for v in e.attrs.values() for m in re.findall(r"\$(\w+)", v))
        pending += reversed(e.children)  # the stack pops the first child next
    # a value for a name the scene never uses is a typo (-D rexs=32 rendered at the file's size)
    unused = sorted(str(k) for k in params if str(k) not in values and str(k) not in referenced)
    if unused:
        known = ", ".join(sorted(values | dict.fromkeys(referenced))) or "none"
        raise _refuse("(document)", f"parameter {', '.join(map(repr, unused))} is not used by the scene "
                                    f"(its parameters: {known})")
    values.update({str(k): str(v) for k, v in params.items()})
    if root.tag != "scene":
        raise _refuse(f"line {root.line}", f"the root element is <{root.tag}>, not <scene>")
    return _xml_node(root, values)


# ------------------------------------------------------------------------------------------------
# dict


def _dict_value(v: Any, where: str) -> Value:
    if hasattr(v, "matrix"):  # mi.ScalarTransform4f and friends
        v = np.asarray(v.matrix, dtype=np.float64).tolist()
    if isinstance(v, bool):
        return Value("boolean", v, where)
    if isinstance(v, int):
        return _integer(v, where)
    if isinstance(v, float):
        return Value("float", v, where)
    if isinstance(v, str):
        return Value("string", v, where)
    if isinstance(v, (list, tuple)):
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise _refuse(where, "a list here must hold numbers") from None
        except OverflowError:  # an int beyond float64, e.g. 10**400 in a to_world
            raise _refuse(where, "a number in this list is beyond the float64 range") from None
        if arr.shape in ((4, 4), (16,), (3, 4)):
            m = np.eye(4)
            m[:arr.size // 4] = arr.reshape(-1, 4)
            return Value("transform", m.tolist(), where)
        if arr.ndim == 1:
            return Value("array", arr.tolist(), where)
    raise _refuse(where, f"unsupported value {v!r}")


def parse_dict(d: Any, where: str = "", top: bool = True, depth: int = 0) -> Node:
    """The plugin tree of a Mitsuba dict. At the top level a key is its object's id."""
    here = where or "(document)"
    if not isinstance(d, Mapping) or not isinstance(d.get("type"), str):
        raise _refuse(here, "a Mitsuba object is a dict with a 'type' string")
    if depth >= MAX_XML_DEPTH:  # as the XML's: the tree is walked recursively (a RecursionError at ~1000)
        raise _refuse(here, f"nested deeper than {MAX_XML_DEPTH} objects")
    node = Node(KINDS.get(d["type"]), d["type"], d.get("id") if isinstance(d.get("id"), str) else None, here)
    for key, v in d.items():
        if key in ("type", "id"):
            continue
        path = f"{where}.{key}" if where else str(key)
        kind = v.get("type") if isinstance(v, Mapping) else None
        if kind in ("rgb", "spectrum"):
            if set(v) - {"type", "value"}:
                raise _refuse(path, f"a {kind} value has only 'value' (no wavelengths or files)")
            value = _dict_value(v.get("value"), path)
            if value.kind not in ("array", "float", "integer"):
                raise _refuse(path, f"{kind} value {v.get('value')!r} must be a number or an RGB triple")
            node.props[key] = Value("rgb" if value.kind == "array" else "spectrum", value.value, path)
        elif kind == "ref":
            if not isinstance(v.get("id"), str):  # a list as the id was looked up in a dict: TypeError
                raise _refuse(path, f"a ref's 'id' must be a string, got {v.get('id')!r}")
            node.children.append((key, Node("ref", "ref", v["id"], path)))
        elif isinstance(v, Mapping):
            child = parse_dict(v, path, top=False, depth=depth + 1)
            if top and child.id is None:
                child.id = str(key)
            node.children.append((key, child))
        else:
            node.props[key] = _dict_value(v, path)
    return node
