"""Mitsuba 3 scenes in: Mitsuba's own Cornell box (dict and XML) becomes the example Cornell box and
renders to the Mitsuba reference; the subset's edges (transforms, fov axes, meshes, refusals).

tests/data/mitsuba_cornell.json is mi.cornell_box() of Mitsuba 3.9.1 (transforms as their 4x4
float32 matrices), tests/data/mitsuba_cornell.xml the same written as XML; see tests/data/README.md.
"""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from test_peer import assert_matches_mitsuba_reference

from renderer.geometry import compile_camera, compile_scene
from renderer.meshes import inline_mesh_files
from renderer.mitsuba_import import from_mitsuba_dict, from_mitsuba_xml, import_scene
from renderer.scene import SceneError, load_scene

DATA = Path(__file__).parents[1] / "data"
ROOT = Path(__file__).parents[2]


def cornell_dict() -> dict:
    return json.loads((DATA / "mitsuba_cornell.json").read_text())


def cornell_xml() -> str:
    return (DATA / "mitsuba_cornell.xml").read_text()


def triangles(shape) -> np.ndarray:
    return np.asarray(shape.vertices)[np.asarray(shape.faces)]


def assert_same_scene(a, b, atol=2e-7):
    """Equal up to float32 rounding: camera rays, materials, depth, environment, every triangle in
    order with its winding."""
    ca, cb = compile_camera(a.camera), compile_camera(b.camera)
    for f in ("position", "forward", "right", "up"):
        np.testing.assert_allclose(getattr(ca, f), getattr(cb, f), atol=atol, err_msg=f)
    assert (ca.tan_half_h, ca.tan_half_v, ca.width, ca.height) == pytest.approx(
        (cb.tan_half_h, cb.tan_half_v, cb.width, cb.height), abs=atol)
    assert a.materials == b.materials
    assert (a.max_depth, a.environment) == (b.max_depth, b.environment)
    assert [s.material for s in a.shapes] == [s.material for s in b.shapes]
    for i, (sa, sb) in enumerate(zip(a.shapes, b.shapes, strict=True)):
        np.testing.assert_allclose(triangles(sa), triangles(sb), atol=atol, err_msg=f"shape {i}")


def test_mitsuba_cornell_dict_is_the_example_cornell_box():
    # shared/refs/cornell/scene.json IS mi.cornell_box() (box filter): examples/cornell.json was
    # made from its triangles, read out of Mitsuba; the import computes them from the transforms
    imported = from_mitsuba_dict(cornell_dict())
    assert_same_scene(imported.scene, load_scene(ROOT / "examples" / "cornell.json"))
    # the built-in's gaussian pixel filter becomes tolfarm's box filter, and the user is told
    assert "rfilter 'gaussian' (sensor.film.rfilter)" in imported.warnings[0]
    # ... and nothing of its clip planes (near 0.001, far 100), which cut nothing of the box
    assert len(imported.warnings) == 1, imported.warnings


def test_mitsuba_cornell_xml_equals_the_dict_and_renders_to_the_reference():
    xml = from_mitsuba_xml(cornell_xml())
    assert_same_scene(xml.scene, from_mitsuba_dict(cornell_dict()).scene)
    assert "line 29" in xml.warnings[0]  # where the gaussian rfilter is
    assert_matches_mitsuba_reference(compile_scene(xml.scene))


def test_xml_defaults_and_params():
    small = from_mitsuba_xml(cornell_xml(), params={"resx": "64", "resy": "32", "max_depth": "3"}).scene
    assert (small.camera.width, small.camera.height, small.max_depth) == (64, 32, 3)
    # fov_axis 'smaller' on a wide image is the vertical fov (Mitsuba: aspect > 1 -> y)
    assert small.camera.vfov_deg == pytest.approx(39.3077)
    tall = from_mitsuba_xml(cornell_xml(), params={"resx": "32", "resy": "64"}).scene
    # ... and on a tall image the horizontal one
    assert math.tan(math.radians(tall.camera.vfov_deg) / 2) == pytest.approx(
        2 * math.tan(math.radians(39.3077) / 2))
    with pytest.raises(SceneError, match=r"line 11: \$spp has no <default>"):
        from_mitsuba_xml(cornell_xml().replace('value="$max_depth"', 'value="$spp"'))


SENSOR = """<scene version="3.0.0">
  <sensor type="perspective">
    <float name="fov" value="50"/><string name="fov_axis" value="{axis}"/>
    <transform name="to_world"><lookat origin="1, 2, 5" target="0.2, -0.1, 0" up="0.1, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="300"/><integer name="height" value="120"/>
      <rfilter type="box"/></film>
  </sensor>
  {shapes}
  <integrator type="path"/>
</scene>"""


@pytest.mark.parametrize("axis, tan_v", [
    ("x", math.tan(math.radians(25)) * 120 / 300), ("y", math.tan(math.radians(25))),
    ("diagonal", math.tan(math.radians(25)) * 120 / math.hypot(300, 120)),
    ("smaller", math.tan(math.radians(25))), ("larger", math.tan(math.radians(25)) * 120 / 300)])
def test_fov_axis_and_look_at(axis, tan_v):
    # Directions checked once against mitsuba 3.9.1's sensor.sample_ray (to 1e-7) for all axes
    imported = from_mitsuba_xml(SENSOR.format(axis=axis, shapes='<shape type="cube"/>'))
    assert not imported.warnings
    cam = compile_camera(imported.scene.camera)
    assert cam.tan_half_v == pytest.approx(tan_v)
    np.testing.assert_allclose(cam.forward, np.array([-0.8, -2.1, -5]) / np.linalg.norm([0.8, 2.1, 5]))
    np.testing.assert_allclose(cam.position, [1, 2, 5])
    assert cam.up[1] > 0.9 and cam.right[0] > 0.9  # Mitsuba's image right is world +x here


def test_mirroring_transforms_keep_mitsubas_front_side():
    """rectangle/cube: Mitsuba's front is the normal transform of the local normal, also through a
    mirror (checked against mitsuba 3.9.1's vertex normals)."""
    shapes = ('<shape type="rectangle"><transform name="to_world"><scale x="-1" y="2"/>'
              '<rotate value="0.3 1 0.2" angle="33"/><translate value="0.1 0.2 0.3"/></transform></shape>'
              '<shape type="cube"><transform name="to_world">'
              '<matrix value="0.5 0.1 0 1  0 -0.7 0 0  0.2 0 0.9 0  0 0 0 1"/></transform></shape>')
    scene = from_mitsuba_xml(SENSOR.format(axis="x", shapes=shapes)).scene
    rect = triangles(scene.shapes[0])
    # Mitsuba 3 uses rotate's axis as given, not normalised (so this rotation also scales)
    m = np.diag([-1.0, 2.0, 1.0])
    a = np.array([0.3, 1, 0.2])
    c, s = math.cos(math.radians(33)), math.sin(math.radians(33))
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    full = (c * np.eye(3) + s * k + (1 - c) * np.outer(a, a)) @ m
    normal = np.linalg.inv(full).T @ [0, 0, 1]
    winding = np.cross(rect[:, 1] - rect[:, 0], rect[:, 2] - rect[:, 0])
    assert np.all(winding @ normal > 0)
    cube = triangles(scene.shapes[1])
    centre = np.array([1.0, 0.0, 0.0])
    outward = np.einsum("ij,ij->i", np.cross(cube[:, 1] - cube[:, 0], cube[:, 2] - cube[:, 0]),
                        cube.mean(axis=1) - centre)
    assert np.all(outward > 0)  # det < 0: the cube's faces still point outward


# -- meshes --------------------------------------------------------------------------------------

QUAD_OBJ = b"# unit quad in z = 0, front +z\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"


def quad_ply() -> bytes:
    import trimesh

    mesh = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    return trimesh.exchange.ply.export_ply(mesh)


@pytest.mark.parametrize("kind", ["obj", "ply"])
def test_obj_and_ply_shapes_with_transforms(kind):
    data = QUAD_OBJ if kind == "obj" else quad_ply()
    shapes = (f'<shape type="{kind}"><string name="filename" value="meshes/quad.{kind}"/>'
              '<transform name="to_world"><scale value="2"/><translate z="-3"/></transform>'
              '<bsdf type="twosided"><bsdf type="diffuse"><rgb name="reflectance" value="0.2, 0.4, 0.6"/>'
              '</bsdf></bsdf></shape>'
              f'<shape type="{kind}"><string name="filename" value="meshes/quad.{kind}"/>'
              '<boolean name="flip_normals" value="true"/></shape>')
    imported = from_mitsuba_xml(SENSOR.format(axis="x", shapes=shapes), meshes={f"meshes/quad.{kind}": data})
    assert imported.mesh_files == (f"meshes/quad.{kind}",)
    first, second = imported.scene.shapes
    tris = triangles(first)
    assert tris.shape == (2, 3, 3) and np.allclose(tris[..., 2], -3) and tris[..., :2].max() == 2
    assert np.all(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[:, 2] > 0)  # file winding
    assert imported.scene.materials[first.material].two_sided
    assert imported.scene.materials[first.material].albedo == (0.2, 0.4, 0.6)
    flipped = triangles(second)
    assert np.all(np.cross(flipped[:, 1] - flipped[:, 0], flipped[:, 2] - flipped[:, 0])[:, 2] < 0)
    assert imported.scene.materials[second.material].albedo == (0.5, 0.5, 0.5)  # Mitsuba's default BSDF


def test_native_scene_with_mesh_file():
    doc = json.loads((ROOT / "examples" / "cornell.json").read_text())
    doc["shapes"].append({"type": "mesh_file", "file": "quad.obj", "material": "red",
                          "transform": [[0.1, 0, 0, 0], [0, 0.1, 0, 0], [0, 0, 0.1, 0.5]]})
    imported = import_scene(doc, "tolfarm", {"quad.obj": QUAD_OBJ})
    assert imported.mesh_files == ("quad.obj",)
    added = triangles(imported.scene.shapes[-1])
    assert added.shape == (2, 3, 3) and np.allclose(added[..., 2], 0.5) and added.max() == pytest.approx(0.5)
    with pytest.raises(SceneError, match=r"shapes\.8: mesh file 'quad.obj' is missing"):
        inline_mesh_files(doc, {})
    with pytest.raises(SceneError, match=r"shapes\.8: mesh file 'quad.obj': not a readable OBJ|no triangles"):
        inline_mesh_files(doc, {"quad.obj": b"hello"})
    bad = {**doc, "shapes": doc["shapes"][:-1] + [{**doc["shapes"][-1], "transform": [[0] * 4] * 3}]}
    with pytest.raises(SceneError, match=r"shapes\.8\.transform: the transform is singular"):
        inline_mesh_files(bad, {"quad.obj": QUAD_OBJ})
    lax = {**doc, "shapes": doc["shapes"][:-1] + [{**doc["shapes"][-1], "flip_normals": "no",
                                                    "transform": [["0.1", 0, 0, 0], [0, 0.1, 0, 0], [0, 0, 0.1, True]]}]}
    with pytest.raises(SceneError) as info:  # as the scene's own fields: strict since session 33
        inline_mesh_files(lax, {"quad.obj": QUAD_OBJ})
    assert [w for w, _ in info.value.problems] == ["shapes.8.transform.0.0", "shapes.8.transform.2.3",
                                                  "shapes.8.flip_normals"], info.value.problems


# -- refusals name the plugin and where it is ------------------------------------------------------


@pytest.mark.parametrize("old, new, where, what", [
    ('<bsdf type="diffuse" id="red">', '<bsdf type="roughconductor" id="red">', "line 41",
     "the bsdf plugin 'roughconductor' is not supported"),
    ('<shape type="cube" id="small-box">', '<shape type="sphere" id="small-box">', "line 92",
     "the shape plugin 'sphere' is not supported (tessellate it"),
    ('<sensor type="perspective">', '<sensor type="thinlens">', "line 14", "the sensor plugin 'thinlens'"),
    ('<integrator type="path">', '<integrator type="volpath">', "line 10", "the integrator plugin 'volpath'"),
    ('<rgb name="reflectance" value="0.105421, 0.37798, 0.076425"/>',
     '<texture name="reflectance" type="bitmap"/>', "line 39", "the texture plugin 'bitmap'"),
    ('<emitter type="area">', '<emitter type="point">', "line 52", "one 'area' emitter"),
    ('<ref id="green"/>', '<ref id="blue"/>', "line 82", "reference to unknown id 'blue'"),
    ('<float name="fov" value="39.3077"/>', '<float name="fov" value="39.3077"/><float name="shutter_open" value="0"/>',
     "line 19", "property 'shutter_open' of the sensor plugin 'perspective'"),
    ('<default name="resx" value="256"/>', '<include filename="/etc/passwd"/>', "line 6",
     "<include> is not supported (the importer opens no file)"),
    ('<rotate x="1" angle="-90"/>', '<scale z="0"/>', "line 58", "singular"),
    # found by a bad-input sweep (session 33): an OverflowError traceback, a misleading message,
    # and a second definition of an id silently replacing the first (Mitsuba refuses it)
    ('value="$resx"', 'value="' + "9" * 400 + '"', "line 27",
     "integer 999999999999... (400 digits) is outside a Mitsuba integer's 64-bit range"),
    ('value="$resx"', 'value="' + "9" * 5000 + '"', "line 27", "(5000 digits) is outside"),
    ('<bsdf type="diffuse" id="red">', '<bsdf type="diffuse" id="white">', "line 41",
     "duplicate id 'white' (the first is at line 35)"),
    ('<rotate x="1" angle="90"/>', '<rotate x="1e300" angle="90"/>', "line 46",
     "'to_world' overflows: its composed matrix has numbers beyond float64's range"),  # was "must be a 4x4 transform"
    ('<float name="fov" value="39.3077"/>', '<string name="focal_length" value="1.2.3mm"/>', "line 19",
     "focal_length '1.2.3mm' must be a length in mm like '50mm'"),  # a ValueError until session 33
    ('<float name="fov" value="39.3077"/>', '<string name="focal_length" value="1e-320mm"/>', "line 19",
     "focal_length '1e-320mm' is too short: its field of view is 180 degrees"),  # was said as camera.vfov_deg
    ('value="18.387, 13.9873, 6.75357"', 'value="1e300"', "line 53",
     "'radiance' [1e+300, 1e+300, 1e+300] must be finite and in [0, 1e+15]"),  # was said as materials.*
    ('<ref id="green"/>', '<ref id="loop"/></shape><bsdf type="twosided" id="loop"><ref id="loop"/></bsdf><shape type="cube">',
     "line 82", "the twosided BSDF 'loop' wraps itself (through <ref>)"),  # a RecursionError until session 33
    # numbers as Mitsuba reads them: Python's float() and int() took these, Mitsuba refuses them
    ('<float name="fov" value="39.3077"/>', '<float name="fov" value="3_9.3"/>', "line 19", "float '3_9.3' is not a number"),
    ('<float name="fov" value="39.3077"/>', '<float name="fov" value="\u0663\u0669"/>', "line 19", "is not a number"),
    # one number is said as one ('is not a list of numbers' until session 35); a list as a list
    ('<float name="fov" value="39.3077"/>', '<float name="fov" value="nan"/>', "line 19", "float 'nan' is not a number"),
    ('value="0.885809, 0.698859, 0.666422"', 'value="0.5, x, 0.5"', "line 36", "rgb '0.5, x, 0.5' is not a list of numbers"),
    ('value="$resx"', 'value="2_56"', "line 27", "integer '2_56' is not an integer"),
    # one number: said as one ("must be 1 finite numbers" until session 34)
    ('<float name="fov" value="39.3077"/>', '<float name="fov" value="1e400"/>', "line 19",
     "float '1e400' must be a finite number"),
])
def test_xml_outside_the_subset_is_refused_naming_the_line(old, new, where, what):
    text = cornell_xml()
    assert old in text
    with pytest.raises(SceneError) as info:
        from_mitsuba_xml(text.replace(old, new, 1), params={"resx": "256"})
    assert any(w == where and what in msg for w, msg in info.value.problems), info.value.problems


def test_dict_outside_the_subset_is_refused_naming_the_key_path():
    d = cornell_dict()
    d["red"] = {"type": "plastic"}
    d["sensor"]["film"]["rfilter"] = {"type": "mystery"}
    d["large-box"]["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": [1, 2, -3]}}
    with pytest.raises(SceneError) as info:
        from_mitsuba_dict(d)
    found = dict(info.value.problems)
    assert "the bsdf plugin 'plastic' is not supported" in found["red"]
    assert "the plugin 'mystery' is not supported (as 'rfilter'" in found["sensor.film.rfilter"]
    assert "'radiance' [1.0, 2.0, -3.0] must be finite and in [0, 1e+15]" in found["large-box.emitter.radiance"]


def test_dict_values_python_cannot_convert_or_hash_are_refused_naming_the_key_path():
    """Each was a traceback (a 500 over the API) until session 33: integers beyond int64 (float()
    overflowed), a list holding one, a list where a string or ref id goes (unhashable), and
    nesting deep enough to exhaust the recursion of the tree's walk."""
    nest = {"type": "diffuse"}
    for _ in range(3000):
        nest = {"type": "twosided", "bsdf": nest}
    for change, where, what in (
            (lambda d: d["sensor"].update(fov=10**400), "sensor.fov",
             "integer 100000000000... (401 digits) is outside a Mitsuba integer's 64-bit range"),
            (lambda d: d["sensor"]["film"].update(height=-(10**30)), "sensor.film.height",
             "integer -100000000000... (31 digits) is outside a Mitsuba integer's 64-bit range"),
            (lambda d: d["light"]["to_world"][0].__setitem__(0, 10**400), "light.to_world",
             "a number in this list is beyond the float64 range"),
            (lambda d: d["floor"].update(bsdf={"type": "ref", "id": ["white"]}), "floor.bsdf",
             "a ref's 'id' must be a string, got ['white']"),
            (lambda d: d["sensor"].update(fov_axis=[1, 2]), "sensor.fov_axis",
             "fov_axis '[1.0, 2.0]' must be x, y, diagonal, smaller or larger"),
            (lambda d: d.update(deep=nest), "deep" + ".bsdf" * 63, "nested deeper than 64 objects"),
            # a sensor's flattens the view ('the shape' until session 35), a shape's the shape
            (lambda d: d["sensor"].update(to_world=[[0, 0, 0, 0]] * 3 + [[0, 0, 0, 1]]), "sensor.to_world",
             "'to_world' is singular (it flattens the view)"),
            (lambda d: d["floor"].update(to_world=[[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
             "floor.to_world", "'to_world' is singular (it flattens the shape)")):
        d = cornell_dict()
        change(d)
        with pytest.raises(SceneError) as info:
            from_mitsuba_dict(d)
        assert info.value.problems == [(where, what)]


def test_a_mesh_over_the_triangles_left_says_so():
    """The mesh files' budget is what the shapes before them leave of the limit: the message said
    "1 triangles exceed the limit of -6" (session 33)."""
    from renderer.scene import SceneLimits

    text = cornell_xml().replace("</scene>", '<shape type="obj"><string name="filename" value="q.obj"/></shape></scene>')
    with pytest.raises(SceneError) as info:
        from_mitsuba_xml(text, {"q.obj": QUAD_OBJ}, limits=SceneLimits(max_triangles=30))
    assert info.value.problems == [("line 108", "mesh file 'q.obj': 2 triangles exceed the 0 left of the scene's triangle limit")]


def test_bad_xml_and_doctype_are_refused():
    with pytest.raises(SceneError, match="line 3: not well-formed XML"):
        from_mitsuba_xml('<scene version="3.0.0">\n<shape type="cube">\n</scene>')
    with pytest.raises(SceneError, match="DOCTYPE declarations are not supported"):
        from_mitsuba_xml('<?xml version="1.0"?><!DOCTYPE x [<!ENTITY a "b">]><scene/>')
    with pytest.raises(SceneError, match="exactly one sensor"):
        from_mitsuba_xml('<scene version="3.0.0"><shape type="cube"/></scene>')


def test_constant_emitter_focal_length_default_integrator_and_a_twosided_light():
    shapes = '<shape type="cube"/><emitter type="constant"><rgb name="radiance" value="0.5, 1, 2"/></emitter>'
    text = SENSOR.format(axis="x", shapes=shapes).replace(
        '<float name="fov" value="50"/><string name="fov_axis" value="{axis}"/>'.format(axis="x"),
        '<string name="focal_length" value="35mm"/>').replace('value="300"', 'value="200"').replace(
        'value="120"', 'value="100"').replace('<integrator type="path"/>', '')
    imported = from_mitsuba_xml(text)
    scene = imported.scene
    assert scene.environment.type == "constant" and scene.environment.radiance == (0.5, 1.0, 2.0)
    # no integrator: Mitsuba's mi.render refuses the scene ("No integrator specified!", 3.9.1);
    # tolfarm assumes path with max_depth -1 (unbounded) and says so where the scene starts
    assert scene.max_depth == 1024
    assert imported.warnings == ("line 1: the scene has no integrator: Mitsuba's mi.render refuses it "
                                 "(\"No integrator specified!\"); tolfarm assumes 'path' with max_depth -1 "
                                 "(unbounded)",)
    # 35 mm: Mitsuba's x_fov 57.8712 deg at 2:1 (mitsuba 3.9.1), i.e. diagonal fov on 36 x 24 mm film
    tan_h = compile_camera(scene.camera).tan_half_h
    assert math.degrees(2 * math.atan(tan_h)) == pytest.approx(57.871193, abs=1e-4)
    # a focal length so long that its angle underflows is refused where it is written, not as the
    # converted camera's vfov_deg
    with pytest.raises(SceneError, match=r"focal_length '1e308mm' is too long: its field of view is 0 degrees"):
        from_mitsuba_xml(text.replace('value="35mm"', 'value="1e308mm"'))
    lit = shapes.replace('<shape type="cube"/>', '<shape type="cube"><bsdf type="twosided"><bsdf type="diffuse"/>'
                         '</bsdf><emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>')
    with pytest.raises(SceneError, match="an area emitter on a twosided BSDF"):
        from_mitsuba_xml(SENSOR.format(axis="x", shapes=lit))


def test_a_bad_bsdf_referenced_by_many_shapes_is_one_problem():
    text = cornell_xml()
    old = '<rgb name="reflectance" value="0.885809, 0.698859, 0.666422"/>'  # white: six shapes use it
    assert text.count('<ref id="white"/>') == 6
    with pytest.raises(SceneError) as info:
        from_mitsuba_xml(text.replace(old, '<rgb name="reflectance" value="1.5, 0.5, 0.5"/>', 1), params={"resx": "256"})
    problems = info.value.problems
    assert problems and len(problems) == len(set(problems)), problems


def test_a_mesh_files_uniform_scale_is_not_singular_however_large_or_small():
    # audit: scale ** 3 over- or underflowed, so 1e200 and 1e-120 were refused as "singular"
    from renderer.meshes import MeshFileShape

    for k in (1e200, 1e-120):
        shape = MeshFileShape(type="mesh_file", file="m.obj", material="white",
                              transform=[[k, 0, 0, 0], [0, k, 0, 0], [0, 0, k, 0]])
        assert shape.checked_transform()[0, 0] == k
    flat = MeshFileShape(type="mesh_file", file="m.obj", material="white",
                         transform=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1e-13, 0]])
    with pytest.raises(ValueError, match="singular"):
        flat.checked_transform()


def test_an_obj_face_with_index_0_is_refused_naming_the_line():
    # audit: "f 0 1 2" (OBJ counts from 1) came back as a confusing "at least 3 items" error
    from renderer.meshes import MeshError, parse_mesh

    good = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    vertices, faces = parse_mesh(good, "t.obj", 10)
    assert faces.tolist() == [[0, 1, 2]]
    with pytest.raises(MeshError, match=r"mesh file 't.obj': line 4 has vertex index 0 in a face \(OBJ indices start at 1\)"):
        parse_mesh(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0/1 1 2\n", "t.obj", 10)


def test_an_obj_face_past_the_last_vertex_is_refused_naming_the_face():
    """trimesh's own words were passed on: 'not a readable OBJ file (index 8 is out of bounds for
    axis 0 with size 3)'. Counted over the whole file, as trimesh reads it; polygons and negative
    indices (from the end) alike."""
    from renderer.meshes import MeshError, parse_mesh

    three = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"
    cases = [
        (three + b"f 1 2 3\nf 1 2 9\n", "face 2 (line 5) refers to vertex 9, but the file has 3 vertices"),
        (three + b"f 1 2 3\nf -4 -2 -1\n", "face 2 (line 5) refers to vertex -4, but the file has 3 vertices"),
        (three + b"v 1 1 0\nf 1 2 4 3\nf 1/1 2/1 3/1 5/1\n", "face 2 (line 6) refers to vertex 5, but the file has 4 vertices"),
        (b"v 0 0 0\nf 1 2 3\n", "face 1 (line 2) refers to vertex 2, but the file has 1 vertex"),
    ]
    for data, said in cases:
        with pytest.raises(MeshError) as info:
            parse_mesh(data, "t.obj", 10)
        assert str(info.value) == f"mesh file 't.obj': {said}"
    # faces before their vertices are as trimesh reads them: not an error
    assert parse_mesh(b"f 1 2 3\n" + three, "t.obj", 10)[1].tolist() == [[0, 1, 2]]


def test_a_transform_of_scale_1e300_is_too_large_not_singular_and_warns_nothing():
    """A <scale value="1e300"/> overflowed det() and scale ** 3: two numpy warnings, then the shape
    was called singular; it is a shape beyond the scene's size limit (a numerics sweep)."""
    import warnings

    from renderer.scene import SceneError

    text = cornell_xml().replace('<rotate x="1" angle="-90"/>', '<scale value="1e300"/>', 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(SceneError) as info:
            import_scene(text, "mitsuba_xml", params={"resx": "16", "resy": "16"})
    text = str(info.value)
    assert "1e+10 is supported" in text and "singular" not in text, text


def test_a_lookat_without_up_takes_mitsubas_default_up():
    """QA sweep: a <lookat> without `up` used world +y; Mitsuba 3 takes the first tangent of
    coordinate_system(direction). Expected numbers: mitsuba 3.9.1 (scalar_rgb) loading this XML, the
    sensor's world_transform().matrix and the rectangle's vertex_positions_buffer()."""
    text = SENSOR.format(axis="x", shapes='<shape type="rectangle"><transform name="to_world">'
                         '<lookat origin="0.3, 0.2, 3.5" target="0, -0.1, 0"/></transform></shape>')
    text = text.replace(' up="0.1, 1, 0"', "")
    scene = from_mitsuba_xml(text).scene
    mitsuba_sensor = np.array([[-0.02923827, 0.98886162, -0.14593779, 1.0],
                               [0.92324954, -0.02923827, -0.38308668, 2.0],
                               [-0.38308668, -0.14593779, -0.91211116, 5.0]])
    cam = compile_camera(scene.camera)
    np.testing.assert_allclose(cam.position, mitsuba_sensor[:, 3], atol=1e-6)
    np.testing.assert_allclose(cam.forward, mitsuba_sensor[:, 2], atol=1e-6)
    np.testing.assert_allclose(cam.up, mitsuba_sensor[:, 1], atol=1e-6)
    np.testing.assert_allclose(cam.right, -mitsuba_sensor[:, 0], atol=1e-6)  # Mitsuba's right is -x
    mitsuba_rect = np.array([[-0.69273305, -0.792733, 3.6701827], [-0.6999999, 1.2, 3.5],
                             [1.3, -0.8, 3.5], [1.2927331, 1.192733, 3.3298173]])
    np.testing.assert_allclose(triangles(scene.shapes[0]), mitsuba_rect[[[1, 2, 0], [1, 3, 2]]], atol=1e-6)


def test_a_lookat_up_of_any_size_is_a_direction_and_a_far_origin_is_refused_at_its_line():
    """Bad-input sweep, session 33: an up of 1e308 or 1e-320 overflowed or underflowed the cross
    product (numpy warnings, then "up is parallel to the view direction"), and an origin at 1e308
    was refused with that message too."""
    text = cornell_xml()
    base = compile_camera(from_mitsuba_xml(text).scene.camera)
    for up in ("0, 1e308, 0", "0, 1e-320, 0"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            cam = compile_camera(from_mitsuba_xml(text.replace('up="0, 1, 0"', f'up="{up}"', 1)).scene.camera)
        np.testing.assert_array_equal(cam.up, base.up)
    with pytest.raises(SceneError) as info:
        from_mitsuba_xml(text.replace('origin="0, 0, 3.90"', 'origin="0, 0, 1e308"', 1))
    assert info.value.problems == [("line 21", "lookat origin '0, 0, 1e308' lies beyond 1e+10 world units "
                                                "(float32 ray tracing): scale the scene down")]


def test_of_two_defaults_of_one_name_the_first_wins():
    """QA sweep: the last <default> of a name won; Mitsuba 3.9.1's mi.load_string of this document
    gives a 40 x 40 film (the first, also when a later one is nested deeper), 70 x 70 with w=70."""
    text = ('<scene version="3.0.0"><default name="w" value="40"/>\n'
            '<sensor type="perspective"><default name="w" value="50"/><film type="hdrfilm">'
            '<integer name="width" value="$w"/><integer name="height" value="$w"/></film></sensor>\n'
            '<default name="w" value="60"/><shape type="cube"/></scene>')
    cam = from_mitsuba_xml(text).scene.camera
    assert (cam.width, cam.height) == (40, 40)
    cam = from_mitsuba_xml(text, params={"w": "70"}).scene.camera
    assert (cam.width, cam.height) == (70, 70)


def test_clip_planes_other_than_mitsubas_defaults_are_warnings_naming_where():
    """QA sweep: near_clip / far_clip were ignored silently (m3: near_clip 4 hides Mitsuba's light,
    tolfarm drew it). Mitsuba 3.9.1's defaults: near_clip() 0.01, far_clip() 10000."""
    text = SENSOR.format(axis="x", shapes='<shape type="cube"/>').replace(
        '<float name="fov" value="50"/>', '<float name="fov" value="50"/><float name="near_clip" value="4.5"/>'
        '<float name="far_clip" value="10000"/>')
    warnings = from_mitsuba_xml(text).warnings
    assert len(warnings) == 1  # far_clip 10000 is Mitsuba's default: nothing to say
    # the cube's corners lie 4.03 to 6.91 deep from the camera: 4.5 cuts its front
    assert warnings[0].startswith("line 3: near_clip 4.5 is ignored: tolfarm's camera rays start at the "
                                  "camera and are not clipped"), warnings
    assert not from_mitsuba_xml(text.replace('value="4.5"', 'value="4"')).warnings  # cuts nothing
    d = cornell_dict()  # the box is 2.9 to 4.9 deep from its camera
    d["sensor"]["near_clip"], d["sensor"]["far_clip"] = 0.01, 4.0
    found = {w.split(":")[0]: w for w in from_mitsuba_dict(d).warnings}
    assert "far_clip 4 is ignored" in found["sensor.far_clip"] and "sensor.near_clip" not in found
    d["sensor"]["near_clip"], d["sensor"]["far_clip"] = 2.0, 5.5  # planes that cut nothing: nothing to say
    assert not [w for w in from_mitsuba_dict(d).warnings if "_clip" in w]


def test_a_scaled_sensor_and_no_integrator_are_warnings_naming_where():
    """QA sweep: a scaled sensor to_world was accepted silently although Mitsuba 3.9.1 refuses it
    ("Scale factors in the camera-to-world transformation are not allowed!": a scale of 1.0005 is
    refused, 1.0001 is not), and a scene with no integrator rendered though mi.render refuses it."""
    scaled = SENSOR.format(axis="x", shapes='<shape type="cube"/>').replace(
        '</transform>', '<scale value="1.0005"/></transform>', 1)
    warnings = from_mitsuba_xml(scaled).warnings
    assert len(warnings) == 1 and warnings[0].startswith("line 4: the sensor's to_world scales by 1.0005: "
                                                         "Mitsuba refuses this"), warnings
    assert "tolfarm uses its rotation and position" in warnings[0]
    assert not from_mitsuba_xml(scaled.replace("1.0005", "1.0001")).warnings  # Mitsuba takes this one
    d = cornell_dict()
    del d["integrator"]
    d["sensor"]["to_world"] = (np.asarray(d["sensor"]["to_world"]) @ np.diag([2.0, 2, 2, 1])).tolist()
    found = {w.split(":")[0]: w for w in from_mitsuba_dict(d).warnings}
    assert "the sensor's to_world scales by 2" in found["sensor.to_world"]
    assert "the scene has no integrator" in found["(document)"]


PANEL_VN_INVERTED = b"""# qa6/panel_vninv.obj: wound to face +z, its normals say -z
v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvn 0 0 -1\nf 1//1 2//1 3//1\nf 1//1 3//1 4//1\n"""


def panel_ply_with_normals() -> bytes:  # qa6/panel_vn.ply: wound to face +z, normals +z
    import trimesh

    mesh = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]],
                           vertex_normals=np.tile([0.0, 0.0, 1.0], (4, 1)), process=False)
    return trimesh.exchange.ply.export_ply(mesh, vertex_normal=True)


@pytest.mark.parametrize("file, mirror, flip, face_normals, front_z", [
    # Mitsuba 3.9.1 (scalar_rgb): si.sh_frame.n of a ray down -z at the panel, for each of these
    ("panel.obj", False, False, False, +1), ("panel.obj", True, False, False, -1),  # no normals: winding
    ("panel_vninv.obj", False, False, False, -1), ("panel_vninv.obj", True, False, False, -1),
    ("panel_vninv.obj", False, True, False, +1), ("panel_vninv.obj", True, True, False, +1),
    ("panel_vninv.obj", False, False, True, +1),  # face_normals: Mitsuba drops the file's normals
    ("panel_vn.ply", True, False, False, +1), ("panel_vn.ply", True, True, False, -1),
    ("panel_vn.ply", True, False, True, -1)])
def test_obj_and_ply_vertex_normals_decide_the_front_side(file, mirror, flip, face_normals, front_z):
    """QA sweep: the front of a mesh with vertex normals was its (transformed) winding; Mitsuba's is
    where the normals point (mapped by to_world's inverse transpose; a mirror turns the winding, not
    them), so an emitting panel lit the wrong side (s12b, s12d, s13b: 95% of pixels |z|>4)."""
    meshes = {"panel.obj": QUAD_OBJ.replace(b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0",
                                            b"v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0"),
              "panel_vninv.obj": PANEL_VN_INVERTED, "panel_vn.ply": panel_ply_with_normals()}
    shape = (f'<shape type="{file[-3:]}"><string name="filename" value="{file}"/>'
             f'<boolean name="flip_normals" value="{str(flip).lower()}"/>'
             f'<boolean name="face_normals" value="{str(face_normals).lower()}"/>'
             + ('<transform name="to_world"><scale x="-1"/></transform>' if mirror else "") + "</shape>")
    tris = triangles(from_mitsuba_xml(SENSOR.format(axis="x", shapes=shape), meshes=meshes).scene.shapes[0])
    winding = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    assert np.all(np.sign(winding[:, 2]) == front_z), winding


TETRA_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def test_a_mesh_mitsuba_shades_smoothly_is_a_warning_unless_face_normals():
    """QA sweep: Mitsuba 3.9.1 interpolates vertex normals over an OBJ/PLY (its own when the file has
    none) unless face_normals is true; tolfarm shades flat, so a curved mesh differed silently (s12,
    s13: 2-3% of pixels |z|>4; s12e, s13c with face_normals=true: 0.05%). A flat mesh looks the same."""
    shapes = ('<shape type="obj" id="tetra"><string name="filename" value="t.obj"/></shape>\n'
              '<shape type="obj"><string name="filename" value="t.obj"/>'
              '<boolean name="face_normals" value="true"/></shape>\n'
              '<shape type="obj"><string name="filename" value="quad.obj"/>'
              '<transform name="to_world"><rotate x="1" angle="30"/></transform></shape>')
    warnings = from_mitsuba_xml(SENSOR.format(axis="x", shapes=shapes),
                                meshes={"t.obj": TETRA_OBJ, "quad.obj": QUAD_OBJ}).warnings
    assert warnings == ("line 8: the obj shape 'tetra' ('t.obj') is not flat: Mitsuba shades it smoothly "
                        "with its own vertex normals, tolfarm with flat faces; set <boolean "
                        'name="face_normals" value="true"/> for the same image in both',)
    d = cornell_dict()
    d["tetra"] = {"type": "obj", "filename": "t.obj"}
    found = {w.split(":")[0]: w for w in from_mitsuba_dict(d, meshes={"t.obj": TETRA_OBJ}).warnings}
    assert "set 'face_normals' to true" in found["tetra"]


def test_file_normals_are_checked_only_where_they_decide_the_front_side():
    """A NaN vertex normal refuses an OBJ only where its normals are used (the Mitsuba importer,
    face_normals false), not a native mesh_file (normals ignored) nor face_normals=true (dropped);
    normals of ~1e308 still decide the side (their face sum overflowed to inf, a review)."""
    from renderer.meshes import facing_normals, inline_mesh_files

    obj = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn nan nan nan\nf 1//1 2//1 3//1\nf 1//1 3//1 4//1\n"
    doc = {"camera": {"position": [0.5, 0.5, 3], "look_at": [0.5, 0.5, 0], "up": [0, 1, 0], "vfov_deg": 40,
                      "width": 8, "height": 8},
           "materials": {"m": {"albedo": [0.5, 0.5, 0.5], "emission": [1, 1, 1]}},
           "shapes": [{"type": "mesh_file", "file": "q.obj", "material": "m"}]}
    inline_mesh_files(doc, {"q.obj": obj})  # accepted
    shape = ('<shape type="obj"><string name="filename" value="q.obj"/>{flag}'
             '<emitter type="area"><rgb name="radiance" value="1 1 1"/></emitter></shape>')
    text = SENSOR.format(axis="x", shapes=shape.format(flag='<boolean name="face_normals" value="true"/>'))
    from_mitsuba_xml(text, meshes={"q.obj": obj})  # accepted
    with pytest.raises(SceneError, match="its vertex normals are not one finite vector per vertex"):
        from_mitsuba_xml(SENSOR.format(axis="x", shapes=shape.format(flag="")), meshes={"q.obj": obj})
    world = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    faces = np.array([[0, 1, 2]])
    down = np.full((3, 3), [1e308, 0.0, -1e308])  # the winding faces +z, the normals away (and x: inf * 0)
    assert facing_normals(world, faces, down, np.eye(4)).tolist() == [[0, 2, 1]]


def mitsuba_or_skip():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    return mi


def test_an_emitting_shape_without_a_bsdf_reflects_nothing_as_in_mitsuba():
    """QA (session 35): a shape with an area emitter and no BSDF got tolfarm's default diffuse 0.5,
    so the light also reflected its surroundings (a lit panel under a 0.2 sky rendered 8.11 where
    Mitsuba 3.9.1 renders exactly its radiance, 8): Mitsuba gives such a shape a diffuse of
    reflectance 0. A shape without an emitter keeps the 0.5, an emitter with its own BSDF that."""
    shapes = ('<shape type="rectangle" id="lamp"><emitter type="area"><rgb name="radiance" value="10, 8, 6"/>'
              '</emitter></shape><shape type="cube"/>'
              '<shape type="rectangle" id="lit"><bsdf type="diffuse"><rgb name="reflectance" value="0.3"/></bsdf>'
              '<emitter type="area"><rgb name="radiance" value="1"/></emitter></shape>')
    text = SENSOR.format(axis="x", shapes=shapes)
    scene = from_mitsuba_xml(text).scene
    albedos = [scene.materials[s.material].albedo for s in scene.shapes]
    assert albedos == [(0.0, 0.0, 0.0), (0.5, 0.5, 0.5), (0.3, 0.3, 0.3)]
    mi = mitsuba_or_skip()
    found = {s.id(): np.ravel(mi.traverse(s.bsdf())["reflectance.value"]).max() for s in mi.load_string(text).shapes()}
    assert found.pop("lamp") == 0.0 and found.pop("lit") == pytest.approx(0.3)
    assert list(found.values()) == [0.5]


def test_an_emitters_uniform_spectrum_is_mitsubas_d65_illuminant():
    """QA (session 35): <spectrum name="radiance" value="5"/> was read as RGB (5, 5, 5); Mitsuba 3.9.1
    loads an emitter's uniform spectrum as the D65 illuminant scaled by it, (6.02, 4.74, 4.54) in
    its RGB variants, so the light was 17% dimmer in red and 10% brighter in blue. A BSDF's uniform
    spectrum, and a float or rgb radiance, stay uniform."""
    shapes = ('<shape type="cube" id="lamp"><bsdf type="diffuse"><spectrum name="reflectance" value="0.4"/></bsdf>'
              '<emitter type="area"><spectrum name="radiance" value="5"/></emitter></shape>'
              '<shape type="rectangle" id="panel"><emitter type="area"><float name="radiance" value="5"/></emitter></shape>'
              '<emitter type="constant"><spectrum name="radiance" value="0.5"/></emitter>')
    text = SENSOR.format(axis="x", shapes=shapes)
    scene = from_mitsuba_xml(text).scene
    lamp, panel = (scene.materials[s.material] for s in scene.shapes)
    assert lamp.emission == pytest.approx((6.0239695, 4.741455, 4.5445803)) and lamp.albedo == (0.4, 0.4, 0.4)
    assert panel.emission == (5.0, 5.0, 5.0)
    assert scene.environment.radiance == pytest.approx((0.60239695, 0.4741455, 0.45445803))
    d = cornell_dict()
    d["light"]["emitter"]["radiance"] = {"type": "spectrum", "value": 10.0}
    light = from_mitsuba_dict(d).scene
    assert light.materials[light.shapes[0].material].emission == pytest.approx((12.047939, 9.48291, 9.0891606))
    mi = mitsuba_or_skip()
    ms = mi.load_string(text)
    loaded = {s.id(): np.ravel(mi.traverse(s.emitter())["radiance.value"]).tolist() for s in ms.shapes() if s.emitter()}
    loaded["env"] = np.ravel(mi.traverse(ms.environment())["radiance.value"]).tolist()
    assert loaded["lamp"] == pytest.approx(lamp.emission, rel=1e-6)
    assert loaded["panel"] == [5.0] * 3 and loaded["env"] == pytest.approx(scene.environment.radiance, rel=1e-6)


def test_a_property_given_twice_is_refused_naming_both_lines():
    """QA (session 35): of two properties of one name the last won without a word (a BSDF's second
    reflectance, a shape's second to_world); Mitsuba 3.9.1 refuses the scene ('Property
    "reflectance" was specified multiple times!')."""
    shapes = ('<shape type="cube"><bsdf type="diffuse">\n<rgb name="reflectance" value="0.1"/>\n'
              '<rgb name="reflectance" value="0.9"/></bsdf></shape>')
    text = SENSOR.format(axis="x", shapes=shapes)
    with pytest.raises(SceneError, match=r"line 10: property 'reflectance' is given twice \(first at line 9\)"):
        from_mitsuba_xml(text)
    mi = mitsuba_or_skip()
    with pytest.raises(Exception, match="specified multiple times"):
        mi.load_string(text)


def test_a_reference_to_an_object_declared_inside_another_is_resolved():
    """QA (session 35): only top-level ids could be referenced, so a BSDF declared inside one shape
    and referenced by the next was refused as "reference to unknown id 'b1'", an id the file has;
    Mitsuba 3.9.1 loads it (both shapes take it). A nested id is also one of the document's for
    the duplicate check."""
    shapes = ('<shape type="cube"><bsdf type="diffuse" id="b1"><rgb name="reflectance" value="0.1"/></bsdf>'
              '</shape><shape type="rectangle"><ref id="b1"/></shape>')
    text = SENSOR.format(axis="x", shapes=shapes)
    scene = from_mitsuba_xml(text).scene
    assert [s.material for s in scene.shapes] == ["b1", "b1"] and scene.materials["b1"].albedo == (0.1, 0.1, 0.1)
    with pytest.raises(SceneError, match=r"line 8: duplicate id 'b1' \(the first is at line 8\)"):
        from_mitsuba_xml(text.replace('<ref id="b1"/>', '<bsdf type="diffuse" id="b1"/>'))
    mi = mitsuba_or_skip()
    loaded = mi.load_string(text)  # Mitsuba merges the two into one mesh of their BSDF
    assert [np.ravel(mi.traverse(s.bsdf())["reflectance.value"]).tolist() for s in loaded.shapes()] == [
        pytest.approx([0.1] * 3)]
