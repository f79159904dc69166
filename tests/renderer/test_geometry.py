"""compile_scene: triangles, normals, emitters, camera and environment arrays."""
from __future__ import annotations

import json
import math
import pathlib
import warnings

import numpy as np
import pytest

from renderer.compiled import ENV_BLACK, ENV_CONSTANT, ENV_SKY
from renderer.geometry import compile_scene
from renderer.scene import SceneError, SceneLimits, load_scene, scene_hash

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"


@pytest.fixture(scope="module")
def cornell_ref() -> dict:
    return json.loads((DATA / "cornell_scene.json").read_text())


@pytest.fixture(scope="module")
def cornell():
    return compile_scene(load_scene(ROOT / "examples" / "cornell.json"))


def scene_with(shapes, materials=None, environment=None, **camera):
    cam = {"position": [0, 0, 5], "look_at": [0, 0, 0], "up": [0, 1, 0], "vfov_deg": 40, "width": 64, "height": 32}
    cam.update(camera)
    doc = {"camera": cam, "shapes": shapes,
           "materials": materials or {"m": {"albedo": [0.5, 0.5, 0.5]},
                                      "lamp": {"albedo": [0, 0, 0], "emission": [1, 2, 3]}}}
    if environment:
        doc["environment"] = environment
    return load_scene(doc)


def test_cornell_example_triangles_equal_the_reference(cornell, cornell_ref):
    expected = np.concatenate([np.asarray(s["vertices"])[np.asarray(s["faces"])] for s in cornell_ref["shapes"]])
    assert cornell.n_triangles == 36
    got = np.stack([cornell.v0, cornell.v0 + cornell.e1, cornell.v0 + cornell.e2], axis=1)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(cornell.vertices_f32, expected.astype(np.float32))


def test_cornell_example_materials_and_light(cornell, cornell_ref):
    names = [s["material"] for s in cornell_ref["shapes"]]
    refl = np.array([cornell_ref["materials"][n]["reflectance"] for n in names]).repeat(
        [len(s["faces"]) for s in cornell_ref["shapes"]], axis=0)
    np.testing.assert_array_equal(cornell.albedo[cornell.material], refl)
    np.testing.assert_array_equal(cornell.emit_tri, [0, 1])  # the light is the first shape
    np.testing.assert_array_equal(cornell.emission[cornell.material[0]], [18.387, 13.9873, 6.75357])
    assert not cornell.two_sided.any()
    assert cornell.emit_area == pytest.approx(cornell_ref["shapes"][0]["area"], rel=1e-7)
    assert cornell.env_kind == ENV_BLACK and cornell.warnings == ()


def test_cornell_normals_point_into_the_room_and_down_for_the_light(cornell, cornell_ref):
    start = 0
    for shape in cornell_ref["shapes"]:
        n = len(shape["faces"])
        if "front_normal" in shape:  # walls, floor, ceiling, light
            np.testing.assert_allclose(cornell.normal[start:start + n], [shape["front_normal"]] * n, atol=1e-7)
        start += n
    np.testing.assert_allclose(cornell.normal[:2], [[0, -1, 0]] * 2, atol=1e-7)  # light: down
    np.testing.assert_allclose(cornell.normal[2:4], [[0, 1, 0]] * 2, atol=1e-7)  # floor: up
    np.testing.assert_allclose(np.linalg.norm(cornell.normal, axis=1), 1.0, rtol=1e-14)


def test_cornell_camera(cornell):
    cam = cornell.camera
    np.testing.assert_array_equal(cam.position, [0, 0, 3.9])
    np.testing.assert_allclose(cam.forward, [0, 0, -1])
    np.testing.assert_allclose(cam.right, [1, 0, 0])  # world +x on the image's right
    np.testing.assert_allclose(cam.up, [0, 1, 0])
    assert cam.tan_half_v == cam.tan_half_h == pytest.approx(math.tan(math.radians(39.3077 / 2)))
    assert (cam.width, cam.height) == (256, 256)


def test_array_dtypes_and_shapes(cornell):
    t, m = cornell.n_triangles, len(cornell.albedo)
    expect = {"vertices_f32": ((t, 3, 3), np.float32), "v0": ((t, 3), np.float64), "e1": ((t, 3), np.float64),
              "e2": ((t, 3), np.float64), "normal": ((t, 3), np.float64), "area": ((t,), np.float64),
              "material": ((t,), np.int32), "albedo": ((m, 3), np.float64), "emission": ((m, 3), np.float64),
              "two_sided": ((m,), np.bool_), "emit_tri": ((2,), np.int32), "emit_cdf": ((2,), np.float64)}
    for name, (shape, dtype) in expect.items():
        arr = getattr(cornell, name)
        assert arr.shape == shape and arr.dtype == dtype, name
    for name in ("env_color", "sky_zenith", "sky_horizon", "sky_ground", "sun_dir", "sun_radiance"):
        assert getattr(cornell, name).shape == (3,), name
    assert cornell.content_hash == scene_hash(load_scene(ROOT / "examples" / "cornell.json"))
    assert cornell.extent == pytest.approx(math.sqrt(2 ** 2 + 2.01 ** 2 + 2 ** 2))


def test_emitter_cdf_sums_to_one_by_area():
    shapes = [{"type": "quad", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [0, 1, 0], "material": "lamp"},
              {"type": "quad", "corner": [0, 0, 1], "edge_u": [3, 0, 0], "edge_v": [0, 1, 0], "material": "m"},
              {"type": "quad", "corner": [0, 0, 2], "edge_u": [2, 0, 0], "edge_v": [0, 1, 0], "material": "lamp"}]
    c = compile_scene(scene_with(shapes))
    np.testing.assert_array_equal(c.emit_tri, [0, 1, 4, 5])
    assert c.emit_cdf[-1] == 1.0
    np.testing.assert_allclose(np.diff(c.emit_cdf, prepend=0.0), [1 / 6, 1 / 6, 1 / 3, 1 / 3])
    assert c.emit_area == pytest.approx(3.0)


def test_quad_front_side_is_cross_of_edges():
    quad = {"type": "quad", "corner": [0, 0, 0], "edge_u": [0, 0, 2], "edge_v": [3, 0, 0], "material": "m"}
    c = compile_scene(scene_with([quad]))
    np.testing.assert_allclose(c.normal, [[0, 1, 0]] * 2)
    assert c.area.sum() == pytest.approx(6.0)
    four = {"type": "quad", "vertices": [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "material": "m"}
    np.testing.assert_allclose(compile_scene(scene_with([four])).normal, [[0, 0, 1]] * 2)


@pytest.mark.parametrize("extra", [{}, {"rotate_y_deg": 33.0},
                                   {"transform": [[-1, 0, 0, 1], [0, 2, 0, 0], [0, 0, 1, 5]]}])
def test_box_faces_point_outward(extra):
    box = {"type": "box", "min": [-1, 0, 2], "max": [1, 1, 3], "material": "m", **extra}
    c = compile_scene(scene_with([box]))
    centroids = c.v0 + (c.e1 + c.e2) / 3
    centre = centroids.mean(axis=0)
    assert c.n_triangles == 12
    assert (np.einsum("ij,ij->i", c.normal, centroids - centre) > 0).all()
    volume = 2.0 * (2.0 if "transform" in extra else 1.0)  # 2 x 1 x 1, scaled in y by 2
    # divergence theorem: sum of area * (n . x) / 3 = volume, positive only when faces point out
    assert np.sum(c.area * np.einsum("ij,ij->i", c.normal, centroids)) / 3 == pytest.approx(volume)


def test_box_rotation_is_about_its_vertical_centre_axis():
    box = {"type": "box", "min": [0, 0, 0], "max": [2, 1, 2], "rotate_y_deg": 90.0, "material": "m"}
    c = compile_scene(scene_with([box]))
    corners = c.vertices_f32.reshape(-1, 3)
    np.testing.assert_allclose(corners.min(axis=0), [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(corners.max(axis=0), [2, 1, 2], atol=1e-6)


def test_degenerate_triangles_are_dropped_with_a_warning():
    mesh = {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]],
            "faces": [[0, 1, 2], [0, 1, 3], [1, 1, 2]], "material": "m"}
    c = compile_scene(scene_with([mesh]))
    assert c.n_triangles == 1
    assert c.warnings[0] == "shapes.0 (mesh): dropped 2 of 3 degenerate (zero-area) triangles"


def test_all_degenerate_is_an_error():
    mesh = {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "faces": [[0, 1, 2]], "material": "m"}
    with pytest.raises(SceneError, match="shapes: every triangle is degenerate"):
        compile_scene(scene_with([mesh]))


def test_geometry_far_from_the_origin_for_its_size_is_warned_about():
    """Rays leave a surface renderer.tracer.OFFSET_REL of its distance from the origin out, so a
    Cornell box moved 1e5 out rendered 38% darker and 1e9 out black (float32 rounds it to one
    point), both without a word (an extreme-input sweep, session 35)."""
    from renderer.geometry import check_renderable
    from renderer.tracer import OFFSET_REL

    doc = json.loads((ROOT / "examples" / "cornell.json").read_text())

    def moved(by: float) -> dict:
        d = json.loads(json.dumps(doc))
        for shape in d["shapes"]:
            shape["vertices"] = [[c + by for c in v] for v in shape["vertices"]]
        d["camera"]["position"] = [c + by for c in d["camera"]["position"]]
        d["camera"]["look_at"] = [c + by for c in d["camera"]["look_at"]]
        return d

    for by in (1e5, 1e9):
        said = [w for w in compile_scene(load_scene(moved(by))).warnings if "from the origin" in w]
        assert len(said) == 1 and said[0].startswith(
            f"the geometry lies {by + 1:.3g} world units from the origin, ") and said[0].endswith(
            f" times its size: rays leave its surfaces {OFFSET_REL * (by + 1):.3g} out (float32's precision "
            "there), so its light and shadows come out wrong; move the scene nearer the origin"), said
        ratio = float(said[0].split(", ")[1].split(" ")[0])  # the box is about [-1, 1]^3 around by
        assert ratio == pytest.approx((by + 1) / (2 * math.sqrt(3)), rel=0.01)
        assert said == check_renderable(load_scene(moved(by)))  # the API's check at submission says it too
    assert compile_scene(load_scene(moved(100.0))).warnings == ()  # 29 times its size: nothing to say


def test_compile_checks_limits_again():
    quad = {"type": "quad", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [0, 1, 0], "material": "m"}
    with pytest.raises(SceneError, match="shapes: 2 triangles exceed the limit of 1"):
        compile_scene(scene_with([quad]), SceneLimits(max_triangles=1))


def test_no_emitter_and_black_environment_warns():
    quad = {"type": "quad", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [0, 1, 0], "material": "m"}
    c = compile_scene(scene_with([quad]))
    assert c.emit_tri.shape == (0,) and c.emit_cdf.shape == (0,) and c.emit_area == 0.0
    assert any("nothing emits light" in w for w in c.warnings)


def test_camera_frame_for_a_wide_image():
    quad = {"type": "quad", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [0, 1, 0], "material": "lamp"}
    cam = compile_scene(scene_with([quad], position=[1, 2, 3], look_at=[4, 2, 3], up=[2, 3, 0],
                                   width=200, height=100, vfov_deg=60)).camera
    np.testing.assert_allclose(cam.forward, [1, 0, 0])
    np.testing.assert_allclose(cam.right, [0, 0, 1])  # cross(forward, up)
    np.testing.assert_allclose(cam.up, [0, 1, 0], atol=1e-15)
    assert cam.tan_half_v == pytest.approx(math.tan(math.radians(30)))
    assert cam.tan_half_h == pytest.approx(2 * cam.tan_half_v)


def test_environments():
    quad = {"type": "quad", "corner": [0, 0, 0], "edge_u": [1, 0, 0], "edge_v": [0, 1, 0], "material": "m"}
    const = compile_scene(scene_with([quad], environment={"type": "constant", "radiance": [1, 2, 3]}))
    assert const.env_kind == ENV_CONSTANT and not const.has_sun
    np.testing.assert_array_equal(const.env_color, [1, 2, 3])
    sky = compile_scene(scene_with([quad], environment={
        "type": "sky", "zenith": [0.1, 0.2, 0.9], "horizon": [0.8, 0.8, 0.9], "ground": [0.2, 0.2, 0.1],
        "sun_direction": [0, 2, 2], "sun_radiance": [100, 90, 80], "sun_angular_radius_deg": 2.0}))
    assert sky.env_kind == ENV_SKY and sky.has_sun
    np.testing.assert_allclose(sky.sun_dir, [0, math.sqrt(0.5), math.sqrt(0.5)])
    np.testing.assert_array_equal(sky.sky_ground, [0.2, 0.2, 0.1])
    assert sky.sun_cos_half == pytest.approx(math.cos(math.radians(2.0)))


@pytest.mark.parametrize("name, triangles", [("mountain_low", 32770), ("mountain_high", 32770),
                                             ("radiosity_box", 36)])
def test_example_scenes_compile(name, triangles):
    c = compile_scene(load_scene(ROOT / "examples" / f"{name}.json"))
    assert c.n_triangles == triangles and c.warnings == ()
    assert c.has_sun == name.startswith("mountain")
    assert (c.emission[c.material[c.emit_tri]].max(axis=1) > 0).all()


def _scaled_cornell(k: float, size: int = 12) -> dict:
    doc = json.loads((ROOT / "examples" / "cornell.json").read_text())
    doc["camera"]["width"] = doc["camera"]["height"] = size
    for key in ("position", "look_at"):
        doc["camera"][key] = [x * k for x in doc["camera"][key]]
    for sh in doc["shapes"]:
        sh["vertices"] = [[x * k for x in v] for v in sh["vertices"]]
    return doc


def test_a_scene_renders_the_same_at_any_supported_scale():
    # audit: scaled by 1e-15 or 1e15 the Cornell box rendered black (float32 ray-triangle products
    # under- or overflowed), and ray offsets floored at 1e-11 brightened it at 1e-10
    from renderer.tasks import merge_results, run_tasks, uniform_tasks
    from renderer.tracer import TraceSettings

    means = {}
    for k in (1e-9, 1.0, 1e9):
        scene = compile_scene(load_scene(_scaled_cornell(k)))
        tasks = uniform_tasks(12, 12, 8)
        sums, _ = merge_results(144, tasks, run_tasks(scene, tasks, 3, TraceSettings(max_depth=8)))
        means[k] = sums.image().mean()
    assert means[1.0] > 0.05
    assert means[1e-9] == pytest.approx(means[1.0], rel=1e-3) and means[1e9] == pytest.approx(means[1.0], rel=1e-3)


def test_refuses_geometry_beyond_the_supported_scale_naming_the_shape():
    doc = _scaled_cornell(1.0)
    doc["shapes"][0]["vertices"] = [[x * 3e10 for x in v] for v in doc["shapes"][0]["vertices"]]
    with pytest.raises(SceneError, match=r"shapes\.0: mesh reaches 2.97e\+10 world units from the origin; "
                                         r"at most 1e\+10 is supported"):
        compile_scene(load_scene(doc))
    with pytest.raises(SceneError, match=r"shapes: the geometry spans only .* at least 1e-10"):
        compile_scene(load_scene(_scaled_cornell(1e-12)))
    doc = _scaled_cornell(1.0)
    box = {"type": "box", "min": [0, 0, 0], "max": [1, 1, 1], "material": next(iter(doc["materials"])),
           "transform": [[1e200, 0, 0, 0], [0, 1e200, 0, 0], [0, 0, 1e200, 0]]}
    doc["shapes"].append(box)
    with pytest.raises(SceneError, match=r"shapes\.8: box reaches 1e\+200 world units"):
        compile_scene(load_scene(doc))
    doc["shapes"][-1] = {**box, "transform": None, "min": [-1e308] * 3, "max": [1e308] * 3}
    with warnings.catch_warnings():  # numpy's overflow warnings (and "reaches nan") until session 33
        warnings.simplefilter("error")
        with pytest.raises(SceneError, match=r"shapes\.8: box has coordinates beyond float64's range; at most 1e\+10"):
            compile_scene(load_scene(doc))


@pytest.mark.parametrize("scale", [1e-200, 1e-160, 1e160, 1e200])
def test_a_camera_frame_of_any_vector_scale_is_finite_and_the_unit_ones(scale):
    """The scene takes `up` (and look_at - position) of any nonzero length as a direction: an up
    of 1e-200 made the frame NaN (its squares underflowed) and every render a ZeroDivisionError."""
    from renderer.geometry import compile_camera
    from renderer.scene import Camera

    base = dict(position=(0.0, 0.0, 0.0), vfov_deg=40.0, width=4, height=4)
    ref = compile_camera(Camera(look_at=(0.0, 0.3, -3.9), up=(0.0, 1.0, 0.1), **base))
    at = min(scale, 1.0)  # points are bounded (1e10); directions are not
    cam = compile_camera(Camera(look_at=(0.0, 0.3 * at, -3.9 * at), up=(0.0, scale, 0.1 * scale), **base))
    for name in ("forward", "right", "up"):
        got = getattr(cam, name)
        assert np.all(np.isfinite(got)) and np.allclose(got, getattr(ref, name), atol=1e-12), name
