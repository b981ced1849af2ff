"""Procedural, deterministic, band-limited textures: bark (the paper's obstacle), brick, stone.

Gradient-based flow (the paper's detector, Sec. II-III) needs texture that is strong at every
scale the detector looks at and free of detail finer than the renderer can sample: detail finer
than a pixel aliases and flickers under sub-pixel motion, and nearest-neighbour texel blocks add
edges that move in jumps (design.md §7). So every family here is built the same way:

1. a luminance field in [0, 1] with a pink (1 / f amplitude) spectrum, equal contrast per octave
   from the texture size down to a few texels, shaped per family (bark: vertical ridges and cracks;
   brick: a running-bond wall; stone: irregular cells with dark joints);
2. a smooth soft clip (``tanh``) to a high, fixed contrast;
3. a tint per family (colour is for display; the detector sees grey);
4. a Gaussian low-pass of standard deviation ``band_limit_texels`` that removes what the first
   steps left above the band. Its response at 1/4 cycle per texel is ``exp(-2 pi^2 sigma^2 / 16)``
   (0.06 at the default sigma of 1.5 texels), so a texel-sized step is never visible.

``robots.scene`` sizes textures so a texel is smaller than a rendered pixel at working distance.
Same family, seed and size give bit-identical arrays.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy import ndimage

TEXTURE_FAMILIES: tuple[str, ...] = ("bark", "brick", "stone")

_TINTS: dict[str, tuple[float, float, float]] = {
    # Multipliers of the luminance for (R, G, B); grey = 0.299 R + 0.587 G + 0.114 B stays close
    # to the luminance, so the grey image keeps the contrast built in.
    "bark": (1.18, 0.96, 0.72),
    "brick": (1.25, 0.90, 0.78),
    "stone": (1.02, 1.00, 0.96),
}
_GREY_WEIGHTS = np.array([0.299, 0.587, 0.114])


def check_family(family: str) -> str:
    """Return ``family`` if it is a known texture family, else raise ValueError listing them."""
    if family not in TEXTURE_FAMILIES:
        raise ValueError(
            f"unknown texture family {family!r}; expected one of {', '.join(TEXTURE_FAMILIES)}"
        )
    return family


def _check_size(size_px: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(size_px, (int, np.integer)) and not isinstance(size_px, bool):
        shape = (int(size_px), int(size_px))
    else:
        try:
            shape = tuple(int(s) for s in size_px)  # type: ignore[union-attr]
        except TypeError:
            raise ValueError(f"size_px must be an int or (rows, cols), got {size_px!r}") from None
        if len(shape) != 2 or any(int(s) != s for s in size_px):  # type: ignore[union-attr]
            raise ValueError(f"size_px must be an int or (rows, cols), got {size_px!r}")
    if min(shape) < 16 or max(shape) > 8192:
        raise ValueError(f"size_px must be between 16 and 8192 texels per side, got {shape}")
    return shape  # type: ignore[return-value]


def _pink_field(
    rng: np.random.Generator,
    shape: tuple[int, int],
    *,
    stretch_y: float = 1.0,
    largest_texels: float | None = None,
) -> np.ndarray:
    """Zero-mean, unit-variance field with a 1 / f amplitude spectrum (cycles per texel).

    ``stretch_y > 1`` elongates features along the rows' direction (vertical streaks).
    """
    rows, cols = shape
    white = rng.standard_normal(shape)
    spectrum = np.fft.rfft2(white)
    fy = np.fft.fftfreq(rows)[:, None]
    fx = np.fft.rfftfreq(cols)[None, :]
    radius = np.hypot(fx, fy * stretch_y)
    lowest = 1.0 / (largest_texels if largest_texels is not None else max(shape))
    amplitude = 1.0 / np.maximum(radius, lowest)
    amplitude[0, 0] = 0.0
    field = np.fft.irfft2(spectrum * amplitude, s=shape)
    return (field - field.mean()) / field.std()


def _bark(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    ridges = _pink_field(rng, shape, stretch_y=4.0)
    cracks_source = _pink_field(rng, shape, stretch_y=6.0, largest_texels=64.0)
    # Cracks: dark valleys where a band-limited field crosses zero (a smooth |.| via sqrt).
    cracks = np.sqrt(cracks_source**2 + 0.05)
    cracks = (cracks - cracks.mean()) / cracks.std()
    flakes = _pink_field(rng, shape, stretch_y=1.5, largest_texels=48.0)
    return 0.55 * ridges + 0.65 * cracks + 0.35 * flakes


def _brick(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    brick_w, brick_h, mortar = 96.0, 40.0, 6.0  # [texel]
    v, u = np.mgrid[0:rows, 0:cols].astype(np.float64)
    course = np.floor(v / brick_h)
    shifted_u = u + 0.5 * brick_w * (course % 2)
    column = np.floor(shifted_u / brick_w)
    # Distance to the nearest mortar line, in texels.
    dv = np.minimum(v - course * brick_h, (course + 1) * brick_h - v)
    du = np.minimum(shifted_u - column * brick_w, (column + 1) * brick_w - shifted_u)
    in_mortar = np.minimum(dv, du) < mortar / 2.0
    n_courses = int(course.max()) + 2
    n_columns = int(column.max()) + 2
    shade = rng.normal(0.0, 0.8, size=(n_courses, n_columns))
    per_brick = shade[course.astype(int), column.astype(int)]
    grain = _pink_field(rng, shape, largest_texels=brick_w)
    field = per_brick + 0.6 * grain
    return np.where(in_mortar, -2.2 + 0.3 * grain, field)


def _stone(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    cell = 36.0  # [texel] mean stone size
    grid_r, grid_c = int(np.ceil(rows / cell)) + 2, int(np.ceil(cols / cell)) + 2
    jitter = rng.uniform(0.1, 0.9, size=(grid_r, grid_c, 2))
    shade = rng.normal(0.0, 0.9, size=(grid_r, grid_c))
    v, u = np.mgrid[0:rows, 0:cols].astype(np.float64)
    gr, gc = np.floor(v / cell).astype(int) + 1, np.floor(u / cell).astype(int) + 1
    # Nearest and second-nearest cell points among the 3 x 3 neighbouring grid cells (squared
    # distances while searching, one square root at the end).
    best = np.full(shape, np.inf)
    second = np.full(shape, np.inf)
    best_shade = np.zeros(shape)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = gr + dr, gc + dc
            dist2 = (v - (r - 1 + jitter[r, c, 0]) * cell) ** 2
            dist2 += (u - (c - 1 + jitter[r, c, 1]) * cell) ** 2
            closer = dist2 < best
            np.copyto(second, np.minimum(second, dist2), where=~closer)
            np.copyto(second, best, where=closer)
            np.copyto(best_shade, shade[r, c], where=closer)
            np.minimum(best, dist2, out=best)
    best, second = np.sqrt(best), np.sqrt(second)
    joint = np.clip(1.0 - (second - best) / 5.0, 0.0, 1.0)  # 1 on a joint, 0 inside a stone
    grain = _pink_field(rng, shape, largest_texels=2.0 * cell)
    return best_shade + 0.7 * grain - 2.5 * joint


_FAMILY_FIELDS: dict[str, Callable[[np.random.Generator, tuple[int, int]], np.ndarray]] = {
    "bark": _bark,
    "brick": _brick,
    "stone": _stone,
}


def make_texture(
    family: str,
    seed: int,
    *,
    size_px: int | tuple[int, int] = 512,
    band_limit_texels: float = 1.5,
    contrast: float = 1.0,
) -> np.ndarray:
    """A procedural texture ``(rows, cols, 3)`` uint8 RGB, deterministic in (family, seed, size).

    family: one of ``TEXTURE_FAMILIES``. size_px: texels, an int (square) or (rows, cols).
    band_limit_texels: standard deviation (texels) of the final Gaussian low-pass; 0 turns it off
    (only for demonstrating aliasing). contrast: gain of the soft clip (1 gives an RMS contrast of
    about 0.4 of the mean).
    """
    check_family(family)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    shape = _check_size(size_px)
    if not np.isfinite(band_limit_texels) or band_limit_texels < 0:
        raise ValueError(f"band_limit_texels must be >= 0 texels, got {band_limit_texels!r}")
    if not np.isfinite(contrast) or contrast <= 0:
        raise ValueError(f"contrast must be a positive gain, got {contrast!r}")
    rng = np.random.default_rng([int(seed), TEXTURE_FAMILIES.index(family)])
    field = _FAMILY_FIELDS[family](rng, shape)
    field = (field - field.mean()) / field.std()
    luminance = 0.5 + 0.45 * np.tanh(0.9 * contrast * field)
    tint = np.array(_TINTS[family]) / float(_GREY_WEIGHTS @ np.array(_TINTS[family]))
    rgb = np.clip(luminance[..., None] * tint[None, None, :], 0.0, 1.0)
    if band_limit_texels > 0:
        rgb = ndimage.gaussian_filter(
            rgb, sigma=(band_limit_texels, band_limit_texels, 0.0), mode="reflect"
        )
    return np.round(rgb * 255.0).astype(np.uint8)


def texture_file_name(family: str, seed: int, size_px: tuple[int, int], **options: float) -> str:
    """A file name unique to the texture's parameters (PyBullet caches textures by file name)."""
    key = repr((family, int(seed), tuple(int(s) for s in size_px), sorted(options.items())))
    digest = hashlib.sha1(key.encode()).hexdigest()[:16]
    return f"tex_{family}_{seed}_{size_px[0]}x{size_px[1]}_{digest}.png"


def write_texture(path: Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 texture as PNG (lossless) and return the path."""
    import cv2  # local: only needed when writing assets

    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (rows, cols, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"could not write texture {path}")
    return Path(path)
