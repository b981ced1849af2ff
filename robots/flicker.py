"""Sub-pixel flicker: how far a rendered sub-pixel camera move departs from a true translation.

A renderer whose texture sampling is not smooth (nearest-neighbour texels, aliasing) changes
pixels in jumps under sub-pixel motion, which the detector would read as flow. docs/rendering.md
has the measure's values for each backend and supersampling factor
(``python -m robots.render_benchmark``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def translate_subpixel(image: np.ndarray, shift_px: float, *, pad_px: int = 32) -> np.ndarray:
    """``image`` translated by ``shift_px`` along u: ``out(u, v) = image(u + shift_px, v)``.

    Exact for band-limited content (a Fourier phase ramp); the rows are mirror-padded by
    ``pad_px`` first so the image's left and right edges do not wrap into each other.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2:
        raise ValueError(f"image must be (H, W), got shape {image.shape}")
    padded = np.pad(image, ((0, 0), (pad_px, pad_px)), mode="symmetric")
    frequency = np.fft.rfftfreq(padded.shape[1])[None, :]
    spectrum = np.fft.rfft(padded, axis=1) * np.exp(2j * np.pi * frequency * shift_px)
    return np.fft.irfft(spectrum, n=padded.shape[1], axis=1)[:, pad_px : pad_px + image.shape[1]]


def subpixel_flicker(
    grey_before: np.ndarray,
    grey_after: np.ndarray,
    shift_px: float,
    *,
    sigma_px: float = 1.0,
    region: tuple[slice, slice] | None = None,
) -> float:
    """How far a rendered sub-pixel shift departs from a true translation (0 = perfect).

    ``grey_after`` is rendered after a camera move that translates a fronto-parallel plane's
    image by ``shift_px`` along u (content moves left for a positive shift:
    ``after(u) = before(u + shift_px)``). Both images are smoothed with a Gaussian of
    ``sigma_px`` (as the detector does, docs/design.md §4 step 1), and the measure is

        rms(after - T before) / rms(T before - before),   T = exact translation by shift_px,

    over ``region`` (default: all but 16 px at each border). A smooth renderer gives a small
    value; aliasing and texel blocks change pixels in jumps that no translation explains, and
    the measure approaches or exceeds 1.
    """
    before = np.asarray(grey_before, dtype=np.float64)
    after = np.asarray(grey_after, dtype=np.float64)
    if before.shape != after.shape or before.ndim != 2:
        raise ValueError(
            f"images must be (H, W) of one shape, got {before.shape} and {after.shape}"
        )
    if not np.isfinite(shift_px) or shift_px == 0:
        raise ValueError(f"shift_px must be a nonzero finite shift in pixels, got {shift_px!r}")
    if sigma_px > 0:
        before = ndimage.gaussian_filter(before, sigma_px)
        after = ndimage.gaussian_filter(after, sigma_px)
    predicted = translate_subpixel(before, shift_px)
    if region is None:
        region = (slice(16, before.shape[0] - 16), slice(16, before.shape[1] - 16))
    signal = np.sqrt(np.mean((predicted - before)[region] ** 2))
    if signal == 0:
        raise ValueError("the region has no texture: a shift changes nothing there")
    return float(np.sqrt(np.mean((after - predicted)[region] ** 2)) / signal)
