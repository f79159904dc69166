"""Output encodings: exact EXR round trip, sRGB PNG values, rate- and count-map colours."""
from __future__ import annotations

import io

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from service.images import (
    BLUE, RED, VIRIDIS, count_map_png, count_map_rgb, exr_bytes, png_bytes, rate_map_png, rate_map_rgb,
    read_exr, srgb8, write_exr, write_png,
)


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


@pytest.fixture
def img() -> np.ndarray:
    rng = np.random.default_rng(0)
    a = (rng.standard_normal((5, 7, 3)) * 10.0).astype(np.float32)
    a[0, 0] = [0.0, 1e-30, 3.4e38]  # zero, a denormal-range value and near float32 max
    a[4, 6] = [-2.5, 18.387, 6.75357]
    return a


def test_exr_round_trip_is_exact(tmp_path, img):
    path = tmp_path / "img.exr"
    write_exr(path, img)
    back = read_exr(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    np.testing.assert_array_equal(back, img)


def test_exr_bytes_is_the_same_file(tmp_path, img):
    data = exr_bytes(img)
    assert data[:4] == b"\x76\x2f\x31\x01"  # the OpenEXR magic number
    path = tmp_path / "from_bytes.exr"
    path.write_bytes(data)
    np.testing.assert_array_equal(read_exr(path), img)


def test_exr_rows_stay_top_down(tmp_path):
    a = np.zeros((4, 2, 3), np.float32)
    a[0, :, 0] = 1.0  # top row red
    write_exr(tmp_path / "a.exr", a)
    np.testing.assert_array_equal(read_exr(tmp_path / "a.exr")[0, :, 0], [1.0, 1.0])


def test_read_exr_accepts_half_channels_and_names_missing_ones(tmp_path):
    chans = {c: np.full((2, 3), v, np.float16) for c, v in zip("RGB", (0.5, 1.0, 2.0))}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans).write(
        str(tmp_path / "half.exr"))
    np.testing.assert_array_equal(read_exr(tmp_path / "half.exr")[1, 2], [0.5, 1.0, 2.0])
    OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Y": np.zeros((2, 3), np.float32)}).write(str(tmp_path / "y.exr"))
    with pytest.raises(ValueError, match="no channel"):
        read_exr(tmp_path / "y.exr")


def test_write_exr_refuses_wrong_shape(tmp_path):
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        write_exr(tmp_path / "x.exr", np.zeros((4, 4)))


def test_srgb8_known_values():
    linear = np.array([0.0, 0.0031308, 0.18, 0.2, 0.5, 1.0, 2.0, -1.0, np.nan])
    np.testing.assert_array_equal(srgb8(linear), [0, 10, 118, 124, 188, 255, 255, 0, 0])


def test_png_of_known_pixels(tmp_path):
    a = np.zeros((2, 3, 3))
    a[0, 0] = [1.0, 0.0, 0.0]  # top-left red
    a[1, 2] = [0.5, 0.18, 5.0]
    expected = np.zeros((2, 3, 3), np.uint8)
    expected[0, 0] = [255, 0, 0]
    expected[1, 2] = [188, 118, 255]
    np.testing.assert_array_equal(decode_png(png_bytes(a)), expected)
    write_png(tmp_path / "a.png", a)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png")), expected)


def test_rate_map_colours():
    rates = np.array([[1.0, 2.0, 4.0, 0.5, 0.25, 0.0, np.nan]])
    rgb = rate_map_rgb(rates, r_min=0.25, r_max=4.0).astype(int)
    white, half_red, red, half_blue, blue, killed, nodata = rgb[0]
    assert (white == 255).all()
    assert half_red[0] > half_red[1] == half_red[2] and half_blue[2] > half_blue[0]  # r > 1 red, r < 1 blue
    np.testing.assert_array_equal(red, np.round(RED * 255))
    np.testing.assert_array_equal(blue, np.round(BLUE * 255))
    np.testing.assert_array_equal(killed, blue)
    np.testing.assert_array_equal(nodata, [0, 0, 0])
    # a log axis: 2x and 1/2 are equally far from white (half way to full colour)
    assert 255 - half_red[1] == pytest.approx((255 - red[1]) / 2, abs=1)
    assert 255 - half_blue[0] == pytest.approx((255 - blue[0]) / 2, abs=1)


def test_rate_map_default_range_and_png():
    rates = np.array([[1.0, 3.0], [1.5, 0.9]])
    rgb = rate_map_rgb(rates)
    np.testing.assert_array_equal(rgb[0, 1], np.round(RED * 255))  # the max is fully red
    np.testing.assert_array_equal(rgb[1, 1], np.round(BLUE * 255))  # the min is fully blue
    np.testing.assert_array_equal(decode_png(rate_map_png(rates)), rgb)
    only_split = rate_map_rgb(np.array([[1.0, 2.0]]))  # no r < 1: nothing turns blue
    assert (only_split[0, 0] == 255).all() and only_split[0, 1][0] > only_split[0, 1][2]


def test_count_map_log_scale_viridis():
    values = np.array([[1.0, 10.0, 100.0, 0.0]])
    rgb = count_map_rgb(values)
    np.testing.assert_array_equal(rgb[0, 0], np.floor(VIRIDIS[0] * 255 + 0.5))
    np.testing.assert_array_equal(rgb[0, 1], np.floor(VIRIDIS[4] * 255 + 0.5))  # geometric middle
    np.testing.assert_array_equal(rgb[0, 2], np.floor(VIRIDIS[-1] * 255 + 0.5))
    np.testing.assert_array_equal(rgb[0, 3], [0, 0, 0])
    np.testing.assert_array_equal(decode_png(count_map_png(values)), rgb)
    # lightness rises along the map: a perceptual order from few to many rays
    ramp = count_map_rgb(np.geomspace(1, 1000, 50)[None, :]).astype(float)[0]
    luma = ramp @ [0.2126, 0.7152, 0.0722]
    assert (np.diff(luma) > 0).all()


def test_maps_refuse_images():
    with pytest.raises(ValueError, match=r"\(H, W\) map"):
        rate_map_png(np.ones((2, 2, 3)))
