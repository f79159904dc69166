"""Encoding of the service's outputs: linear EXR, sRGB PNG, and false-colour maps of sampling rates.

Images are numpy arrays `[row, col, channel]`, row 0 = top, col 0 = left, everywhere: in the
arrays, in the files and in the maps. Radiance images are linear RGB (H, W, 3).
"""
from __future__ import annotations

import io
import os

import numpy as np
import OpenEXR
from PIL import Image

# ---------------------------------------------------------------------------------------------
# EXR: linear float32 RGB, lossless (ZIP) so a round trip is exact.


def _exr_file(img: np.ndarray) -> OpenEXR.File:
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {img.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    return OpenEXR.File(header, {"RGB": np.ascontiguousarray(img, dtype=np.float32)})


def write_exr(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write an (H, W, 3) linear image as float32 R, G, B channels. Through a Python file, whose
    write and close raise OSError: given the path, the OpenEXR library wrote to a full disk (or
    to /dev/full) without a word, and `tolfarm render -o x.exr` said it had written it."""
    write_file(path, exr_bytes(img))


def write_file(path: str | os.PathLike, data: bytes) -> None:
    """data into the file at path; an OSError names the file: a write's own (a full disk) named
    none, and `tolfarm render -o folder/` said the folder had failed, not which of its files."""
    try:
        with open(path, "wb") as fh:
            fh.write(data)
    except OSError as exc:
        if exc.filename is None:
            exc.filename = os.fspath(path)
        raise


def exr_bytes(img: np.ndarray) -> bytes:
    """The EXR file of `write_exr`, in memory."""
    buf = io.BytesIO()
    _exr_file(img).write(buf)
    return buf.getvalue()


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) float32 from an EXR file with R, G, B channels (half or float)."""
    with OpenEXR.File(os.fspath(path), separate_channels=True) as f:
        channels = f.channels()
        missing = [c for c in "RGB" if c not in channels]
        if missing:
            raise ValueError(f"{os.fspath(path)}: no channel(s) {', '.join(missing)} "
                             f"(has {', '.join(sorted(channels))})")
        return np.stack([np.asarray(channels[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)


# ---------------------------------------------------------------------------------------------
# PNG: 8-bit sRGB, as Mitsuba writes its previews (clip to [0, 1], sRGB curve, round).


def srgb8(img: np.ndarray) -> np.ndarray:
    """Linear values (any shape) -> uint8 sRGB: clamp to [0, 1], the sRGB transfer curve, then
    round half up. NaN becomes 0."""
    x = np.clip(np.nan_to_num(np.asarray(img, dtype=np.float64), nan=0.0), 0.0, 1.0)
    encoded = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)
    return np.floor(encoded * 255.0 + 0.5).astype(np.uint8)


def _png(rgb8: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb8)).save(buf, format="PNG")
    return buf.getvalue()


def png_bytes(img: np.ndarray) -> bytes:
    """8-bit sRGB PNG of an (H, W, 3) linear image."""
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) image, got shape {img.shape}")
    return _png(srgb8(img))


def write_png(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write `png_bytes(img)` to a file."""
    write_file(path, png_bytes(img))


# ---------------------------------------------------------------------------------------------
# False-colour maps. Both use a log axis: sampling rates are ratios, so 2x and 1/2 should look
# equally far from 1.

NO_DATA = np.array([0, 0, 0], dtype=np.uint8)  # NaN in a map: black, which neither scale uses

WHITE = np.array([1.0, 1.0, 1.0])
RED = np.array([0.85, 0.0, 0.0])
BLUE = np.array([0.0, 0.2, 0.85])


def _as_map(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"expected an (H, W) map, got shape {values.shape}")
    return values


def _saturation(log_r: np.ndarray, log_end: float) -> np.ndarray:
    """0 at log r = 0, 1 at log r = log_end (and beyond): one side of the rate scale."""
    if log_end == 0.0:  # the range stops at 1 on this side: anything past it is fully coloured
        return np.ones_like(log_r)
    return np.clip(log_r / log_end, 0.0, 1.0)


def rate_map_rgb(rates: np.ndarray, r_min: float | None = None, r_max: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 colours of splitting / Russian-roulette rates (H, W).

    r = 1 is white; r > 1 turns red, fully at r_max; r < 1 turns blue, fully at r_min; saturation
    grows linearly in log r. The range defaults to the map's own min / max (giving it lets several
    maps share one scale). Rates <= 0 (always killed) take the full blue; NaN is black."""
    rates = _as_map(rates)
    positive = rates[np.isfinite(rates) & (rates > 0.0)]
    r_max = max(float(positive.max()) if positive.size else 1.0, 1.0) if r_max is None else max(r_max, 1.0)
    r_min = min(float(positive.min()) if positive.size else 1.0, 1.0) if r_min is None else min(r_min, 1.0)
    if r_min <= 0.0:
        raise ValueError(f"r_min must be positive (a log scale), got {r_min}")
    with np.errstate(divide="ignore", invalid="ignore"):
        log_r = np.log(np.where(rates > 0.0, rates, 0.0))  # -inf for r <= 0
    up = np.where(log_r > 0.0, _saturation(log_r, np.log(r_max)), 0.0)
    down = np.where(log_r < 0.0, _saturation(log_r, np.log(r_min)), 0.0)
    rgb = WHITE + up[..., None] * (RED - WHITE) + down[..., None] * (BLUE - WHITE)
    out = np.floor(rgb * 255.0 + 0.5).astype(np.uint8)
    out[np.isnan(rates)] = NO_DATA
    return out


def rate_map_png(rates: np.ndarray, r_min: float | None = None, r_max: float | None = None) -> bytes:
    """PNG of `rate_map_rgb`."""
    return _png(rate_map_rgb(rates, r_min, r_max))


# Viridis (matplotlib's perceptually uniform map): entries 0, 32, ..., 224 and 255 of its 256-entry
# table, interpolated linearly. Its lightness rises monotonically, so more rays read as brighter.
VIRIDIS = np.array([
    [0.267004, 0.004874, 0.329415],
    [0.278826, 0.175490, 0.483397],
    [0.229739, 0.322361, 0.545706],
    [0.172719, 0.448791, 0.557885],
    [0.127568, 0.566949, 0.550556],
    [0.157851, 0.683765, 0.501686],
    [0.369214, 0.788888, 0.382914],
    [0.678489, 0.863742, 0.189503],
    [0.993248, 0.906157, 0.143936],
])


def colormap(t: np.ndarray, table: np.ndarray = VIRIDIS) -> np.ndarray:
    """Positions t in [0, 1] (any shape, clipped) -> colours in [0, 1], shape t.shape + (3,)."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    stops = np.linspace(0.0, 1.0, len(table))
    return np.stack([np.interp(t, stops, table[:, k]) for k in range(3)], axis=-1)


def count_map_rgb(values: np.ndarray, v_min: float | None = None, v_max: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 viridis colours of positive counts (H, W) on a log scale, e.g. camera rays per
    pixel: v_min (default: the smallest positive value) is dark purple, v_max (default: the
    largest) yellow. Values <= 0 or NaN are black."""
    values = _as_map(values)
    valid = np.isfinite(values) & (values > 0.0)
    pos = values[valid]
    v_min = float(pos.min()) if v_min is None and pos.size else (v_min or 1.0)
    v_max = float(pos.max()) if v_max is None and pos.size else (v_max or 1.0)
    span = np.log(v_max) - np.log(v_min)
    logs = np.log(np.where(valid, values, 1.0))
    t = (logs - np.log(v_min)) / span if span > 0.0 else np.full(values.shape, 0.5)
    out = np.floor(colormap(t) * 255.0 + 0.5).astype(np.uint8)
    out[~valid] = NO_DATA
    return out


def count_map_png(values: np.ndarray, v_min: float | None = None, v_max: float | None = None) -> bytes:
    """PNG of `count_map_rgb`."""
    return _png(count_map_rgb(values, v_min, v_max))
