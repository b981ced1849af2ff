"""Textures: deterministic, valid families, contrast at every scale, band-limited; image files;
the content-keyed cache."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from robots import textures
from robots.scene import Obstacle
from robots.textures import (
    NATURAL_FAMILIES,
    TEXTURE_FAMILIES,
    check_texture,
    load_image_texture,
    make_texture,
    read_texture,
    texture_file_name,
    texture_png,
    texture_rgb,
)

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


@pytest.mark.parametrize("family", NATURAL_FAMILIES)
def test_natural_textures_are_high_contrast_at_every_scale(family):
    grey = _grey(make_texture(family, 0, size_px=512))
    assert grey.std() / grey.mean() > 0.3  # RMS contrast
    # Every octave from 64 texels down to 8 texels per cycle carries over 10 grey levels RMS.
    for low in (1 / 64, 1 / 32, 1 / 16):
        assert _octave_rms(grey, low, 2 * low) > 10.0, low


@pytest.mark.parametrize("family", TEXTURE_FAMILIES)
def test_every_family_is_band_limited(family):
    grey = _grey(make_texture(family, 0, size_px=512))
    # Detail finer than 3 texels per cycle is all but gone (the Gaussian low-pass) ...
    assert _octave_rms(grey, 1 / 3, 1.0) < 0.5
    # ... and without the low-pass it is not: the check can fail.
    raw = _grey(make_texture(family, 0, size_px=512, band_limit_texels=0.0))
    assert _octave_rms(raw, 1 / 3, 1.0) > 3.0


def _gradient_energy(grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gy, gx = np.gradient(grey)
    return gx, gy


def test_wall_has_flat_faces_and_straight_joints():
    grey = _grey(make_texture("wall", 3, size_px=(512, 640)))
    gx, gy = _gradient_energy(grey)
    magnitude = np.hypot(gx, gy)
    # Flat faces: most texels carry almost no gradient (under 2 grey levels per texel); in a
    # natural family few do.
    assert np.mean(magnitude < 2.0) > 0.4
    for family in NATURAL_FAMILIES:
        gx, gy = _gradient_energy(_grey(make_texture(family, 3, size_px=512)))
        assert np.mean(np.hypot(gx, gy) < 2.0) < 0.15, family
    # Straight horizontal joints: some rows are joint all along (bright across the whole width),
    # so the row means swing far more than in a texture without courses.
    row_means = grey.mean(axis=1)
    assert row_means.max() - np.median(row_means) > 40.0


def test_planks_are_strongly_oriented_across_the_boards():
    gx, gy = _gradient_energy(_grey(make_texture("planks", 3, size_px=512)))
    # The grain runs along x: nearly all gradient energy is along y.
    assert np.sum(gy**2) > 10.0 * np.sum(gx**2)
    gx, gy = _gradient_energy(_grey(make_texture("stone", 3, size_px=512)))
    assert 0.5 < np.sum(gy**2) / np.sum(gx**2) < 2.0  # an isotropic family is not


def test_unknown_family_lists_the_valid_ones():
    with pytest.raises(ValueError, match="bark, brick, stone, wall, planks"):
        make_texture("marble", 0)
    with pytest.raises(ValueError, match=r"expected a family .* or an image file"):
        check_texture("marble")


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


# --- image files as textures ---------------------------------------------------------------


def _write(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))
    return path


def test_an_image_of_the_right_size_round_trips_exactly(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, size=(60, 80, 3), dtype=np.uint8)
    path = _write(tmp_path / "noise.png", rgb)
    out = load_image_texture(str(path), size_px=(60, 80), band_limit_texels=0.0)
    np.testing.assert_array_equal(out, rgb)
    np.testing.assert_array_equal(texture_rgb(str(path), 0, (60, 80), band_limit_texels=0.0), rgb)


def test_an_image_is_cropped_about_its_centre_to_the_face_aspect(tmp_path):
    rgb = np.random.default_rng(1).integers(0, 256, size=(40, 100, 3), dtype=np.uint8)
    path = _write(tmp_path / "wide.png", rgb)
    out = load_image_texture(str(path), size_px=(40, 40), band_limit_texels=0.0)
    np.testing.assert_array_equal(out, rgb[:, 30:70])
    tall = _write(tmp_path / "tall.png", rgb.transpose(1, 0, 2).copy())
    out = load_image_texture(str(tall), size_px=(40, 40), band_limit_texels=0.0)
    np.testing.assert_array_equal(out, rgb.transpose(1, 0, 2)[30:70])


def test_image_textures_are_band_limited_like_the_families(tmp_path):
    rgb = np.random.default_rng(2).integers(0, 256, size=(512, 512, 3), dtype=np.uint8)
    path = _write(tmp_path / "noise.jpg", rgb)
    assert (
        _octave_rms(
            _grey(load_image_texture(str(path), size_px=512, band_limit_texels=0.0)), 1 / 3, 1.0
        )
        > 5.0
    )
    grey = _grey(load_image_texture(str(path), size_px=512))
    assert _octave_rms(grey, 1 / 3, 1.0) < 0.5


def test_the_portrait_ships_with_the_dependencies_and_keeps_its_colours():
    rgb = load_image_texture("portrait", size_px=(400, 480))
    assert rgb.shape == (400, 480, 3) and rgb.dtype == np.uint8
    # A colour photograph: the channels differ (the flag's red, the uniform's blue).
    assert np.mean(np.abs(rgb[..., 0].astype(int) - rgb[..., 2].astype(int)) > 30) > 0.1
    assert check_texture("portrait") == "portrait"


def test_bad_image_files_are_clear_errors_before_anything_is_built(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "junk.jpg").write_bytes(b"this is not an image" * 10)
    _write(tmp_path / "tiny.png", np.zeros((20, 40, 3), np.uint8))
    cases = {
        str(tmp_path / "missing.png"): "does not exist",
        str(tmp_path / "empty.png"): "is empty",
        str(tmp_path / "junk.jpg"): "could not be read",
        str(tmp_path / "tiny.png"): "at least 32 px",
    }
    for path, match in cases.items():
        with pytest.raises(ValueError, match=match):
            check_texture(path)
        with pytest.raises(ValueError, match=match):
            Obstacle(name="a", center_m=(0, 0, 0), size_m=(1, 1, 1), texture=path)


# --- the cache ----------------------------------------------------------------------------


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("DIVERGENCE_CACHE_DIR", str(folder))
    return folder / "textures"


def test_cached_textures_are_bit_identical_to_fresh_ones(cache, tmp_path, monkeypatch):
    shape = (96, 128)
    first = texture_png("stone", 4, shape)
    assert first.parent == cache and first.is_file()
    fresh = make_texture("stone", 4, size_px=shape)
    np.testing.assert_array_equal(read_texture(first), fresh)
    # A second request is served from the cache without generating anything.
    monkeypatch.setattr(textures, "texture_rgb", lambda *a, **k: pytest.fail("regenerated"))
    assert texture_png("stone", 4, shape) == first
    monkeypatch.undo()
    # With the cache off the file goes to the caller's folder, identical.
    monkeypatch.setenv("DIVERGENCE_CACHE_DIR", "off")
    assert textures.cache_dir() is None
    off = texture_png("stone", 4, shape, fallback_dir=tmp_path)
    assert off.parent == tmp_path
    np.testing.assert_array_equal(read_texture(off), fresh)
    with pytest.raises(ValueError, match="fallback_dir"):
        texture_png("stone", 4, shape)


def test_cache_files_are_whole_and_readable_by_others(cache):
    old = os.umask(0o022)
    try:
        path = texture_png("bark", 1, (64, 64))
    finally:
        os.umask(old)
    assert sorted(p.name for p in cache.iterdir()) == [path.name]  # no temporary left behind
    assert path.stat().st_mode & 0o777 == 0o644


def test_cache_keys_cover_every_input(tmp_path, monkeypatch):
    names = {
        texture_file_name("bark", 0, (64, 64)),
        texture_file_name("bark", 1, (64, 64)),
        texture_file_name("wall", 0, (64, 64)),
        texture_file_name("bark", 0, (64, 68)),
        texture_file_name("bark", 0, (64, 64), band_limit_texels=1.0),
    }
    assert len(names) == 5
    # A changed generator gets new keys ...
    monkeypatch.setattr(textures, "_generator_digest", lambda: "another generator")
    assert texture_file_name("bark", 0, (64, 64)) not in names
    monkeypatch.undo()
    # ... and so does a changed image file under the same name.
    path = _write(tmp_path / "photo.png", np.full((40, 40, 3), 100, np.uint8))
    before = texture_file_name(str(path), 0, (64, 64))
    _write(path, np.full((40, 40, 3), 101, np.uint8))
    os.utime(path, ns=(1, 1))
    assert texture_file_name(str(path), 0, (64, 64)) != before
