"""Scene validation: every refusal names the field, and the schema and hash behave."""
from __future__ import annotations

import json
import math
import pathlib

import pytest

from renderer.scene import SceneError, SceneLimits, load_scene, scene_hash, scene_json_schema

ROOT = pathlib.Path(__file__).resolve().parents[2]


def minimal() -> dict:
    return {
        "camera": {"position": [0, 0, 3], "look_at": [0, 0, 0], "up": [0, 1, 0], "vfov_deg": 40,
                   "width": 32, "height": 24},
        "materials": {"white": {"albedo": [0.8, 0.8, 0.8]},
                      "lamp": {"albedo": [0.5, 0.5, 0.5], "emission": [5, 5, 5]}},
        "shapes": [
            {"type": "quad", "corner": [-1, -1, 0], "edge_u": [2, 0, 0], "edge_v": [0, 2, 0], "material": "white"},
            {"type": "mesh", "vertices": [[0, 1, 0], [1, 1, 0], [0, 1, 1]], "faces": [[0, 1, 2]],
             "material": "lamp"},
        ],
    }


def refused(doc, limits=SceneLimits()) -> SceneError:
    with pytest.raises(SceneError) as info:
        load_scene(doc, limits)
    return info.value


def with_change(path: str, value):
    """minimal() with the value at a dotted path replaced."""
    doc = minimal()
    *parents, last = path.split(".")
    node = doc
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    node[int(last) if isinstance(node, list) else last] = value
    return doc


def test_minimal_scene_loads_with_defaults():
    scene = load_scene(minimal())
    assert scene.max_depth == 8
    assert scene.environment.type == "black"
    assert scene.materials["white"].emission == (0.0, 0.0, 0.0)
    assert scene.materials["white"].two_sided is False


def test_loads_json_text_bytes_and_path(tmp_path):
    text = json.dumps(minimal())
    path = tmp_path / "s.json"
    path.write_text(text)
    assert load_scene(text) == load_scene(text.encode()) == load_scene(path) == load_scene(minimal())


@pytest.mark.parametrize("path, value, field", [
    ("camera.position", [0, float("nan"), 3], "camera.position.1"),
    ("camera.vfov_deg", float("inf"), "camera.vfov_deg"),
    ("shapes.0.corner", [0, 0, float("-inf")], "shapes.0.corner.2"),
    ("materials.white.albedo", [0.5, float("nan"), 0.5], "materials.white.albedo.1"),
])
def test_refuses_non_finite_numbers(path, value, field):
    err = refused(with_change(path, value))
    assert f"{field}: Input should be a finite number" in str(err)


@pytest.mark.parametrize("path, value, field, what", [
    ("camera.vfov_deg", True, "camera.vfov_deg", "a valid number"),  # was a 1 degree field of view
    ("camera.vfov_deg", "40", "camera.vfov_deg", "a valid number"),
    ("camera.position", ["0", "0", "3"], "camera.position.0", "a valid number"),
    ("materials.white.albedo", [True, 0.5, 0.5], "materials.white.albedo.0", "a valid number"),
    ("materials.lamp.two_sided", "no", "materials.lamp.two_sided", "a valid boolean"),  # was false
    ("materials.lamp.two_sided", 1, "materials.lamp.two_sided", "a valid boolean"),
])
def test_refuses_numbers_and_flags_of_another_json_type(path, value, field, what):
    """Lax validation took JSON true for 1.0, "40" for 40 and "no" for false (a bad-input sweep,
    session 33): refused as the job spec refuses them, an int still fills a float."""
    assert f"{field}: Input should be {what}" in str(refused(with_change(path, value)))
    assert load_scene(with_change("camera.vfov_deg", 40)).camera.vfov_deg == 40.0


def test_refuses_nan_in_json_text():
    text = json.dumps(minimal()).replace('"vfov_deg": 40', '"vfov_deg": NaN')
    assert "camera.vfov_deg" in str(refused(text))


@pytest.mark.parametrize("albedo, index, bound", [
    ([-0.1, 0.5, 0.5], 0, "greater than or equal to 0"),
    ([0.5, 0.5, 1.01], 2, "less than or equal to 1"),
])
def test_refuses_albedo_outside_unit_interval(albedo, index, bound):
    err = refused(with_change("materials.white.albedo", albedo))
    assert f"materials.white.albedo.{index}: Input should be {bound}" in str(err)


def test_refuses_negative_emission():
    err = refused(with_change("materials.lamp.emission", [1, -2, 1]))
    assert "materials.lamp.emission.1: Input should be greater than or equal to 0" in str(err)


def test_refuses_camera_looking_at_itself():
    err = refused(with_change("camera.look_at", [0, 0, 3]))
    assert "camera.look_at: look_at equals position" in str(err)


@pytest.mark.parametrize("up", [[0, 0, 1], [0, 0, -7], [0, 0, 0]])
def test_refuses_up_parallel_to_view_or_zero(up):
    err = refused(with_change("camera.up", up))
    assert "camera.up: up is" in str(err)


@pytest.mark.parametrize("vfov", [0, -10, 180, 200])
def test_refuses_vfov_outside_open_interval(vfov):
    assert "camera.vfov_deg: Input should be" in str(refused(with_change("camera.vfov_deg", vfov)))


@pytest.mark.parametrize("field", ["width", "height"])
def test_refuses_zero_resolution(field):
    assert f"camera.{field}: Input should be greater than 0" in str(refused(with_change(f"camera.{field}", 0)))


def test_refuses_resolution_over_the_limit():
    doc = with_change("camera.width", 5000)
    err = refused(doc)
    assert "camera.width: 5000 px exceeds the limit of 4096" in str(err)
    assert "camera.height" in str(refused(with_change("camera.height", 100), SceneLimits(max_height=64)))
    load_scene(doc, SceneLimits(max_width=8192))  # a larger limit admits it


def test_refuses_too_many_triangles():
    doc = minimal()
    doc["shapes"].append({"type": "heightfield", "size": [1, 1], "height": 0.1, "resolution": 100,
                          "material": "white"})
    err = refused(doc, SceneLimits(max_triangles=10_000))
    assert "shapes: 20003 triangles exceed the limit of 10000 (largest: shapes.2, 20000)" in str(err)
    assert load_scene(doc, SceneLimits(max_triangles=20_003)).triangle_count() == 20_003


def test_refuses_unknown_material_naming_shape_and_material():
    err = refused(with_change("shapes.1.material", "gold"))
    assert "shapes.1.material: shape 1 (mesh) uses unknown material 'gold'" in str(err)
    assert err.problems[0][0] == "shapes.1.material"


def test_refuses_empty_scene():
    assert "shapes: the scene has no shapes" in str(refused(with_change("shapes", [])))


def test_refuses_out_of_range_face_indices():
    err = refused(with_change("shapes.1.faces", [[0, 1, 2], [0, 3, 1], [-1, 0, 1]]))
    msg = str(err)
    assert "shapes.1.faces: vertex index out of range [0, 2]" in msg
    assert "face 1 = [0, 3, 1]" in msg and "face 2 = [-1, 0, 1]" in msg


def test_refuses_unknown_fields_and_shape_types():
    doc = minimal()
    doc["camera"]["fov"] = 40
    doc["shapes"].append({"type": "sphere", "material": "white"})
    msg = str(refused(doc))
    assert "camera.fov: Extra inputs are not permitted" in msg
    assert "shapes.2: Input tag 'sphere'" in msg


def test_a_shape_or_environment_without_a_type_and_an_empty_name_are_said_plainly():
    """'Unable to extract tag using discriminator 'type'' and 'materials..[key]' until session 35."""
    doc = minimal()
    del doc["shapes"][0]["type"]
    doc["environment"] = {"radiance": [1, 1, 1]}
    doc["materials"][""] = {"albedo": [0.5, 0.5, 0.5]}
    assert sorted(refused(doc).problems) == [
        ("environment", 'give its "type": one of black, constant, sky'),
        ("materials.'' (the name)", "String should have at least 1 character"),
        ("shapes.0", 'give its "type": one of mesh, quad, box, heightfield, mesh_file')]


def test_the_problems_are_said_by_renderer_scene_errors_as_they_were_by_renderer_scene():
    """The error wording moved to its own module (renderer/scene_errors.py, session 35): the
    names the rest of tolfarm imports from renderer.scene are the same objects, and the paths
    still drop the union tags pydantic puts in them (shapes.<i>.<type>, environment.<type>)."""
    import renderer.scene as scene
    import renderer.scene_errors as scene_errors

    assert scene.SceneError is scene_errors.SceneError and scene.parse_json is scene_errors.parse_json
    doc = with_change("shapes.0.corner", [0, 0, float("nan")])
    doc["environment"] = {"type": "sky", "zenith": [1, -1, 1], "horizon": [1, 1, 1]}
    err = refused(doc)
    assert sorted(err.problems) == [
        ("environment.zenith.1", "Input should be greater than or equal to 0"),
        ("shapes.0.corner.2", "Input should be a finite number")]
    assert str(err).startswith("invalid scene (2 problem(s)):\n  ")


def test_lists_every_problem_at_once():
    doc = with_change("materials.white.albedo", [2, 0, 0])
    doc["camera"]["vfov_deg"] = 0
    err = refused(doc)
    assert {p for p, _ in err.problems} == {"materials.white.albedo.0", "camera.vfov_deg"}


def test_quad_needs_exactly_one_form():
    assert "shapes.0: give corner, edge_u and edge_v" in str(refused(with_change("shapes.0.edge_v", None)))
    doc = with_change("shapes.0.vertices", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert "shapes.0: give either corner/edge_u/edge_v or vertices, not both" in str(refused(doc))


def test_box_refusals_name_the_field():
    box = {"type": "box", "min": [0, 0, 0], "max": [1, 0, 1], "material": "white"}
    assert "shapes.0.max: max [1.0, 0.0, 1.0] must exceed min" in str(refused(with_change("shapes.0", box)))
    singular = dict(box, max=[1, 1, 1], transform=[[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0]])
    assert "shapes.0.transform: the transform is singular" in str(refused(with_change("shapes.0", singular)))


def test_sky_environment_refusals():
    sky = {"type": "sky", "zenith": [1, 1, 1], "horizon": [1, 1, 1], "sun_direction": [0, 0, 0],
           "sun_radiance": [-1, 0, 0]}
    msg = str(refused(with_change("environment", sky)))
    assert "environment.sun_direction: sun_direction is the zero vector" in msg
    assert "environment.sun_radiance.0: Input should be greater than or equal to 0" in msg


def test_invalid_json_and_non_object():
    assert "(document): not valid JSON" in str(refused("{nope"))
    assert "(document): a scene is a JSON object, not list" in str(refused("[]"))


def test_json_the_parser_gives_up_on_is_a_scene_error():
    """A 5000-digit number (json.loads: a bare ValueError advising sys.set_int_max_str_digits)
    and nesting 100 000 deep (a RecursionError) are SceneErrors saying so, not tracebacks, for
    the native and the import path alike."""
    from renderer.mitsuba_import import import_scene

    digits = '{"max_depth": ' + "9" * 5000 + "}"
    deep = '{"a":' * 100_000 + "0" + "}" * 100_000
    for load in (load_scene, lambda text: import_scene(text, "tolfarm", {}, {})):
        with pytest.raises(SceneError, match=r"\(document\): not valid JSON: a number has more than 4300 digits$"):
            load(digits)
        with pytest.raises(SceneError, match=r"\(document\): not valid JSON: nested too deeply$"):
            load(deep)


def test_scene_hash_is_canonical():
    a = load_scene(minimal())
    reordered = dict(reversed(list(minimal().items())))
    reordered["materials"]["white"]["emission"] = [0, 0, 0]  # an explicit default: same scene
    assert scene_hash(load_scene(reordered)) == scene_hash(a)
    assert len(scene_hash(a)) == 64 and int(scene_hash(a), 16) >= 0
    assert scene_hash(load_scene(with_change("camera.vfov_deg", 41))) != scene_hash(a)


def test_published_schema_is_up_to_date():
    schema = scene_json_schema()
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == {"camera", "materials", "shapes"}
    published = json.loads((ROOT / "docs" / "scene.schema.json").read_text())
    assert published == json.loads(json.dumps(schema)), "regenerate: python -m renderer.scene"


@pytest.mark.parametrize("name", ["cornell", "mountain_low", "mountain_high", "radiosity_box"])
def test_examples_load(name):
    scene = load_scene(ROOT / "examples" / f"{name}.json")
    assert scene.camera.width == scene.camera.height == 256
    assert math.isfinite(scene.camera.vfov_deg)


def test_refuses_values_beyond_what_float_arithmetic_can_carry():
    # audit: emission 1e39 wrote inf into image.exr, 1e160 overflowed the pilot's squared sums, a
    # sun radius of 1e-7 degrees gave cos = 1 exactly and a NaN image
    assert "materials.lamp.emission.0: Input should be less than or equal to 1000000000000000" in str(
        refused(with_change("materials.lamp.emission", [1e39, 0, 0])))
    sky = {"type": "sky", "zenith": [1, 1, 1], "horizon": [1, 1, 1], "sun_radiance": [10, 10, 10],
           "sun_angular_radius_deg": 1e-7}
    assert "environment.sun_angular_radius_deg: Input should be greater than or equal to 0.0001" in str(
        refused(with_change("environment", sky)))
    assert "camera.position.2: Input should be less than or equal to 10000000000" in str(
        refused(with_change("camera.position", [0, 0, 3e10])))
    load_scene(with_change("materials.lamp.emission", [1e15, 1e15, 1e15]))
    load_scene(with_change("environment", dict(sky, sun_angular_radius_deg=1e-4)))
    # a field of view of 5e-324 degrees has a tangent of 0, which the outline pass divided by (a
    # ZeroDivisionError traceback until session 35)
    for vfov in (5e-324, 1e-300, 1e-21):
        assert f"camera.vfov_deg: vfov_deg must be at least 1e-20 degrees (a narrower view's tangent " \
               f"underflows float arithmetic), got {vfov:g}" in str(refused(with_change("camera.vfov_deg", vfov)))
    load_scene(with_change("camera.vfov_deg", 1e-20))


def test_directions_of_any_magnitude_are_directions():
    # audit: norms overflowed or underflowed, so a valid up or view direction was refused as
    # parallel or zero, and a 1e200-long sun direction compiled to the zero vector (no sun)
    from renderer.geometry import compile_scene

    for up in ([0, 1e200, 0], [0, 1e-200, 0]):
        load_scene(with_change("camera.up", up))
    load_scene(with_change("camera.look_at", [0, 0, -1e10]))
    sky = {"type": "sky", "zenith": [1, 1, 1], "horizon": [1, 1, 1], "sun_radiance": [10, 10, 10],
           "sun_direction": [-1e200, 1e200, 1e200]}
    sun = compile_scene(load_scene(with_change("environment", sky))).sun_dir
    assert sun == pytest.approx([-3 ** -0.5, 3 ** -0.5, 3 ** -0.5], rel=1e-12)
    tiny = compile_scene(load_scene(with_change("environment", dict(sky, sun_direction=[0, 1e-200, 0])))).sun_dir
    assert tiny == pytest.approx([0, 1, 0])
    box = {"type": "box", "min": [0, 0, 0], "max": [1, 1, 1], "material": "white",
           "transform": [[1e-5, 0, 0, 0], [0, 1e-5, 0, 0], [0, 0, 1e-5, 0]]}
    load_scene(with_change("shapes.0", box))  # a uniform scale is not singular, however small
    load_scene(with_change("shapes.0", dict(box, transform=[[1e200, 0, 0, 0], [0, 1e200, 0, 0], [0, 0, 1e200, 0]])))
    flat = dict(box, transform=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1e-13, 0]])  # flattened along z only
    assert "shapes.0.transform: the transform is singular" in str(refused(with_change("shapes.0", flat)))


def test_a_quads_vertices_go_round_one_plane():
    """A quad of 4 vertices is rendered as (v0, v1, v2) + (v0, v2, v3): given out of order it was
    two triangles facing opposite ways over other ground, off a plane a fold, both silently."""
    def quad(vertices):
        return with_change("shapes.0", {"type": "quad", "vertices": vertices, "material": "white"})

    assert refused(quad([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])).problems == [
        ("shapes.0", "vertices are not in order around the quad: its triangles (v0, v1, v2) and (v0, v2, v3) "
                     "face opposite ways")]
    assert refused(quad([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.01]])).problems == [
        ("shapes.0", "the 4 vertices are not in one plane (v3 is 0.01 off the plane of v0, v1, v2): "
                     "give a planar quad, or a mesh of two triangles")]
    for fine in ([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 1e-8]],  # float32's rounding of a planar quad
                 [[2e9, 0, 0], [2e9 + 1, 0, 0], [2e9 + 1, 1, 0], [2e9, 1, 0]],
                 [[0, 0, 0], [2, 0, 0], [1, 0.5, 0], [0, 2, 0]],  # concave at v2: the fan from v0 covers it
                 [[0, 0, 0]] * 4):  # zero area: compile_scene drops it with a warning
        load_scene(quad(fine))
