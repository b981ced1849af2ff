"""Procedural textures: deterministic, valid families, contrast at every scale, band-limited."""

from __future__ import annotations

import numpy as np
import pytest

from robots.textures import TEXTURE_FAMILIES, make_texture, texture_file_name

SIZE = (256, 320)


@pytest.mark.parametrize("family", TEXTURE_FAMILIES)
def test_same_seed_same_texture_other_seed_other_texture(family):
    a = make_texture(family, 5, size_px=SIZE)
    assert a.shape == (*SIZE, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, make_texture(family, 5, size_px=SIZE))
    b = make_texture(family, 6, size_px=SIZE)
    assert np.mean(np.abs(a.astype(int) - b.astype(int)) > 10) > 0.5


def _grey(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ [0.299, 0.587, 0.114]


def _octave_rms(grey: np.ndarray, low: float, high: float) -> float:
    """RMS (grey levels) of the part of the spectrum between low and high cycles per texel."""
    # A Hann window: the texture does not tile, and its edges would leak into every band.
    window = np.outer(np.hanning(grey.shape[0]), np.hanning(grey.shape[1]))
    spectrum = np.fft.fft2((grey - grey.mean()) * window) / np.sqrt((window**2).mean())
    f = np.hypot(
        *np.meshgrid(np.fft.fftfreq(grey.shape[0]), np.fft.fftfreq(grey.shape[1]), indexing="ij")
    )
    band = (f >= low) & (f < high)
    return float(np.sqrt((np.abs(spectrum[band]) ** 2).sum()) / grey.size)


@pytest.mark.parametrize("family", TEXTURE_FAMILIES)
def test_textures_are_high_contrast_at_every_scale_and_band_limited(family):
    grey = _grey(make_texture(family, 0, size_px=512))
    assert grey.std() / grey.mean() > 0.3  # RMS contrast
    # Every octave from 64 texels down to 8 texels per cycle carries over 10 grey levels RMS ...
    for low in (1 / 64, 1 / 32, 1 / 16):
        assert _octave_rms(grey, low, 2 * low) > 10.0, low
    # ... and detail finer than 3 texels per cycle is all but gone (the Gaussian low-pass).
    assert _octave_rms(grey, 1 / 3, 1.0) < 0.5
    # Without the low-pass it is not: the check can fail.
    raw = _grey(make_texture(family, 0, size_px=512, band_limit_texels=0.0))
    assert _octave_rms(raw, 1 / 3, 1.0) > 5.0


def test_unknown_family_lists_the_valid_ones():
    with pytest.raises(ValueError, match="bark, brick, stone"):
        make_texture("marble", 0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(size_px=8), "size_px"),
        (dict(size_px=(10, 20, 30)), "size_px"),
        (dict(band_limit_texels=-1.0), "band_limit_texels"),
        (dict(contrast=0.0), "contrast"),
    ],
)
def test_bad_arguments_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_texture("bark", 0, **kwargs)
    with pytest.raises(ValueError, match="seed"):
        make_texture("bark", -1)


def test_file_names_change_with_every_parameter():
    names = {
        texture_file_name("bark", 0, (64, 64), band_limit_texels=1.5),
        texture_file_name("bark", 1, (64, 64), band_limit_texels=1.5),
        texture_file_name("stone", 0, (64, 64), band_limit_texels=1.5),
        texture_file_name("bark", 0, (64, 68), band_limit_texels=1.5),
        texture_file_name("bark", 0, (64, 64), band_limit_texels=1.0),
    }
    assert len(names) == 5
