"""Textures for the scenes: procedural families (deterministic, band-limited) and image files.

Gradient-based flow (the paper's detector, Sec. II-III) needs texture that is strong at the
scales the detector looks at and free of detail finer than the renderer can sample: detail finer
than a pixel aliases and flickers under sub-pixel motion, and nearest-neighbour texel blocks add
edges that move in jumps (docs/rendering.md). So every texture here, procedural or photographed,
ends with the same anti-aliasing rule, a Gaussian low-pass of standard deviation
``band_limit_texels`` (default 1.5 texels). Its response at 1/4 cycle per texel is
``exp(-2 pi^2 sigma^2 / 16)`` (0.06 at 1.5 texels), so a texel-sized step is never visible.

Procedural families
-------------------
Each is a luminance field with a pink (1 / f amplitude) component, shaped per family, pushed
through a smooth soft clip (``tanh``) to a fixed contrast, low-passed, and tinted (colour is for
display; the detector sees grey; a channel that the tint pushes past full scale is clipped):

- ``bark`` (the paper's obstacle): vertical ridges, dark cracks, flakes;
- ``brick``: a running-bond wall of strongly grained bricks (the paper's "broken brick");
- ``stone``: irregular cells (a jittered Voronoi diagram) with dark joints;
- ``wall``: a man-made brick wall: rectangular bricks in courses with flat, lightly mottled
  faces and straight, light mortar joints. Large regions carry almost no gradient and the joints
  are straight lines: the aperture problem's hard case;
- ``planks``: wooden boards with a strongly oriented, parallel grain (features about 12 times
  longer along the boards than across them) and dark seams between boards; nearly every gradient
  points across the boards.

The natural families (bark, brick, stone) carry contrast at every octave from 64 down to 8
texels per cycle; wall and planks by design do not (tests/test_textures.py checks both).

Image files
-----------
``texture`` may also be the path of a PNG or JPEG image (or ``"portrait"``, the photograph of
Grace Hopper that ships with matplotlib: the paper's "human faces"). The image is cropped about its
centre to the face's aspect ratio, resampled to the face's texel grid (area averaging when it
shrinks, bicubic interpolation when it grows), kept in its own colours, and low-passed by the same
rule. A missing, unreadable, empty or tiny (under 32 px a side) image is a ``ValueError``.

Speed and the cache
-------------------
Generation is vectorised in float32 (FFTs at fast lengths, an OpenCV Gaussian, a compiled Voronoi
pass for stone): about 0.1-0.3 s for a 3-megatexel texture. Scenes then ask for textures as PNG
files (:func:`texture_png`), kept in a content-keyed cache: the key hashes this module's source,
the texture (family and seed, or the image file's bytes), the size and every option, so a changed
generator or a changed image never serves a stale file. The cache directory is
``$DIVERGENCE_CACHE_DIR/textures`` if that variable is set, else
``$XDG_CACHE_HOME/divergence-obstacle-avoidance/textures`` (``~/.cache`` when XDG_CACHE_HOME is
unset); ``DIVERGENCE_CACHE_DIR=off`` turns it off (files are then written to the caller's folder).
A cached file is bit-identical to a freshly generated one (PNG is lossless), and files are written
under a temporary name and renamed, so parallel workers never see half a file.

Same texture, seed, size and options give bit-identical arrays.
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np

from divergence.files import write_bytes_atomically

TEXTURE_FAMILIES: tuple[str, ...] = ("bark", "brick", "stone", "wall", "planks")
NATURAL_FAMILIES: tuple[str, ...] = ("bark", "brick", "stone")
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
MIN_IMAGE_SIDE_PX = 32  # [px] smaller images are refused: they hold too little texture

_TINTS: dict[str, tuple[float, float, float]] = {
    # Multipliers of the luminance for (R, G, B); grey = 0.299 R + 0.587 G + 0.114 B stays close
    # to the luminance, so the grey image keeps the contrast built in.
    "bark": (1.18, 0.96, 0.72),
    "brick": (1.25, 0.90, 0.78),
    "stone": (1.02, 1.00, 0.96),
    "wall": (1.22, 0.92, 0.80),
    "planks": (1.15, 0.98, 0.76),
}
_GREY_WEIGHTS = np.array([0.299, 0.587, 0.114])


def _named_images() -> dict[str, Path]:
    """Photographs known by name: installed with the project's dependencies, never downloaded."""
    import matplotlib.cbook

    return {"portrait": Path(matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False))}


NAMED_IMAGES: tuple[str, ...] = ("portrait",)


def check_family(family: str) -> str:
    """Return ``family`` if it is a known texture family, else raise ValueError listing them."""
    if family not in TEXTURE_FAMILIES:
        raise ValueError(
            f"unknown texture family {family!r}; expected one of {', '.join(TEXTURE_FAMILIES)}"
        )
    return family


def is_image_texture(texture: str) -> bool:
    """True if ``texture`` names an image (a named photograph or an image file path)."""
    return texture in NAMED_IMAGES or Path(texture).suffix.lower() in IMAGE_SUFFIXES


def image_path(texture: str) -> Path:
    """The file behind an image texture (a name in ``NAMED_IMAGES`` or a path)."""
    return _named_images()[texture] if texture in NAMED_IMAGES else Path(texture)


def check_texture(texture: str) -> str:
    """Return ``texture`` if it is a family name, a named photograph or a readable image file.

    Raises ValueError naming what was expected otherwise; for an image file the file is read
    (so a bad file fails here, before anything is rendered).
    """
    if not isinstance(texture, str) or not texture:
        raise ValueError(f"texture must be a non-empty string, got {texture!r}")
    if texture in TEXTURE_FAMILIES:
        return texture
    if not is_image_texture(texture):
        raise ValueError(
            f"unknown texture {texture!r}; expected a family ({', '.join(TEXTURE_FAMILIES)}), "
            f"a named photograph ({', '.join(NAMED_IMAGES)}) or an image file "
            f"({', '.join(IMAGE_SUFFIXES)})"
        )
    _read_image(image_path(texture))
    return texture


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


def _check_options(band_limit_texels: float, contrast: float = 1.0) -> None:
    if not np.isfinite(band_limit_texels) or band_limit_texels < 0:
        raise ValueError(f"band_limit_texels must be >= 0 texels, got {band_limit_texels!r}")
    if not np.isfinite(contrast) or contrast <= 0:
        raise ValueError(f"contrast must be a positive gain, got {contrast!r}")


@functools.lru_cache(maxsize=16)
def _pink_amplitude(
    full: tuple[int, int], stretch_y: float, stretch_x: float, lowest: float
) -> np.ndarray:
    fy = np.fft.fftfreq(full[0]).astype(np.float32)[:, None] * np.float32(stretch_y)
    fx = np.fft.rfftfreq(full[1]).astype(np.float32)[None, :] * np.float32(stretch_x)
    amplitude = 1.0 / np.maximum(np.sqrt(fx * fx + fy * fy), np.float32(lowest))
    amplitude[0, 0] = 0.0
    amplitude.setflags(write=False)
    return amplitude


def _pink_field(
    rng: np.random.Generator,
    shape: tuple[int, int],
    *,
    stretch_y: float = 1.0,
    stretch_x: float = 1.0,
    largest: float | None = None,
) -> np.ndarray:
    """Zero-mean, unit-variance float32 field with a 1 / f amplitude spectrum on its grid.

    ``stretch_y > 1`` elongates features along the columns (vertical streaks), ``stretch_x > 1``
    along the rows; ``largest`` (grid samples) is the longest wavelength with full amplitude. The
    spectrum is drawn directly (a complex Gaussian per frequency, which is the transform of white
    noise) on a grid of fast FFT lengths at least ``shape``; the field is cropped from it.
    """
    import scipy.fft  # here, not at module level: a cached texture never needs it (0.2 s import)

    rows, cols = shape
    full = (scipy.fft.next_fast_len(rows, real=True), scipy.fft.next_fast_len(cols, real=True))
    lowest = 1.0 / (largest if largest is not None else max(full))
    amplitude = _pink_amplitude(full, float(stretch_y), float(stretch_x), float(lowest))
    spectrum = rng.standard_normal((*amplitude.shape, 2), dtype=np.float32).view(np.complex64)
    spectrum = spectrum[..., 0]
    spectrum *= amplitude
    field = scipy.fft.irfft2(spectrum, s=full)[:rows, :cols]
    return _standardised(field)


def _standardised(field: np.ndarray) -> np.ndarray:
    field = np.asarray(field, dtype=np.float32)
    mean = np.float32(field.mean(dtype=np.float64))
    std = np.float32(field.std(dtype=np.float64))
    return (field - mean) / std


# Every family below builds its field on a grid of ``step`` texels per sample (1, or 2 when the
# final low-pass removes everything a finer grid would add); lengths are stated in texels.


def _bark(rng: np.random.Generator, shape: tuple[int, int], step: int) -> np.ndarray:
    ridges = _pink_field(rng, shape, stretch_y=4.0)
    cracks_source = _pink_field(rng, shape, stretch_y=6.0, largest=64.0 / step)
    # Cracks: dark valleys where a band-limited field crosses zero (a smooth |.| via sqrt).
    cracks = _standardised(np.sqrt(cracks_source * cracks_source + np.float32(0.05)))
    flakes = _pink_field(rng, shape, stretch_y=1.5, largest=48.0 / step)
    return 0.55 * ridges + 0.65 * cracks + 0.35 * flakes


def _courses(
    shape: tuple[int, int], brick_w: float, brick_h: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Running bond: per grid sample the course and column indices and the distances (samples)
    to the nearest horizontal and vertical joint centre line."""
    rows, cols = shape
    v = np.arange(rows, dtype=np.float32)[:, None] + np.float32(0.5)
    u = np.arange(cols, dtype=np.float32)[None, :] + np.float32(0.5)
    course = np.floor(v / brick_h)
    shifted_u = u + 0.5 * brick_w * (course % 2)
    column = np.floor(shifted_u / brick_w)
    dv = np.minimum(v - course * brick_h, (course + 1) * brick_h - v)
    du = np.minimum(shifted_u - column * brick_w, (column + 1) * brick_w - shifted_u)
    return course.astype(np.int64), column.astype(np.int64), dv, du


def _brick(rng: np.random.Generator, shape: tuple[int, int], step: int) -> np.ndarray:
    brick_w, brick_h, mortar = 96.0 / step, 40.0 / step, 6.0 / step  # [samples]
    course, column, dv, du = _courses(shape, brick_w, brick_h)
    in_mortar = np.minimum(dv, du) < mortar / 2.0
    shade = rng.normal(0.0, 0.8, size=(int(course.max()) + 2, int(column.max()) + 2))
    per_brick = shade.astype(np.float32)[course, column]
    grain = _pink_field(rng, shape, largest=brick_w)
    return np.where(in_mortar, -2.2 + 0.3 * grain, per_brick + 0.6 * grain)


def _wall(rng: np.random.Generator, shape: tuple[int, int], step: int) -> np.ndarray:
    # Bricks 4 x 1.6 cm at the default 0.25 mm texel, joints 2 mm: flat faces dominate.
    brick_w, brick_h, mortar = 160.0 / step, 64.0 / step, 8.0 / step  # [samples]
    course, column, dv, du = _courses(shape, brick_w, brick_h)
    in_mortar = np.minimum(dv, du) < mortar / 2.0
    shade = rng.normal(0.0, 0.35, size=(int(course.max()) + 2, int(column.max()) + 2))
    per_brick = shade.astype(np.float32)[course, column]
    mottle = _pink_field(rng, shape, largest=brick_h)  # light, fine mottling
    return np.where(in_mortar, 1.6 + 0.03 * mottle, per_brick + 0.06 * mottle)


def _planks(rng: np.random.Generator, shape: tuple[int, int], step: int) -> np.ndarray:
    rows, _ = shape
    plank_h, seam = 120.0 / step, 4.0 / step  # [samples] board width across the grain, seam
    v = np.arange(rows, dtype=np.float32)[:, None] + np.float32(0.5)
    board = np.floor(v / plank_h).astype(np.int64)
    dv = np.minimum(v - board * plank_h, (board + 1) * plank_h - v)
    shade = rng.normal(0.0, 0.5, size=int(board.max()) + 2).astype(np.float32)
    # Grain along the boards (image x): features 12 times longer along x than across.
    grain = _pink_field(rng, shape, stretch_x=12.0, largest=plank_h)
    fine = _pink_field(rng, shape, stretch_x=20.0, largest=16.0 / step)
    field = shade[board] + 0.8 * grain + 0.35 * fine
    return np.where(dv < seam / 2.0, np.float32(-2.5), field)


@numba.njit(cache=True, nogil=True)
def _voronoi(jitter: np.ndarray, shade: np.ndarray, rows: int, cols: int, cell: float):
    """Per sample: the shade of the nearest jittered cell point and (second - nearest) distance."""
    out_shade = np.empty((rows, cols), np.float32)
    out_gap = np.empty((rows, cols), np.float32)
    for i in range(rows):
        y = i + 0.5
        gr = int(np.floor(y / cell)) + 1
        for j in range(cols):
            x = j + 0.5
            gc = int(np.floor(x / cell)) + 1
            best = np.inf
            second = np.inf
            best_shade = 0.0
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    r = gr + dr
                    c = gc + dc
                    dy = y - (r - 1 + jitter[r, c, 0]) * cell
                    dx = x - (c - 1 + jitter[r, c, 1]) * cell
                    d2 = dy * dy + dx * dx
                    if d2 < best:
                        second = best
                        best = d2
                        best_shade = shade[r, c]
                    elif d2 < second:
                        second = d2
            out_shade[i, j] = best_shade
            out_gap[i, j] = np.sqrt(second) - np.sqrt(best)
    return out_shade, out_gap


def _stone(rng: np.random.Generator, shape: tuple[int, int], step: int) -> np.ndarray:
    rows, cols = shape
    cell = 36.0 / step  # [samples] mean stone size
    grid_r, grid_c = int(np.ceil(rows / cell)) + 2, int(np.ceil(cols / cell)) + 2
    jitter = rng.uniform(0.1, 0.9, size=(grid_r, grid_c, 2))
    shade = rng.normal(0.0, 0.9, size=(grid_r, grid_c))
    best_shade, gap = _voronoi(jitter, shade, rows, cols, cell)
    joint = np.clip(1.0 - gap / np.float32(5.0 / step), 0.0, 1.0)  # 1 on a joint, 0 in a stone
    grain = _pink_field(rng, shape, largest=2.0 * cell)
    return best_shade + 0.7 * grain - 2.5 * joint


_FAMILY_FIELDS: dict[str, Callable[[np.random.Generator, tuple[int, int], int], np.ndarray]] = {
    "bark": _bark,
    "brick": _brick,
    "stone": _stone,
    "wall": _wall,
    "planks": _planks,
}


def _gaussian(rgb: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian low-pass of a float32 image, support +-4 sigma, mirrored border (abc|cba)."""
    import cv2

    radius = int(4.0 * sigma + 0.5)
    return cv2.GaussianBlur(
        np.ascontiguousarray(rgb, dtype=np.float32),
        (2 * radius + 1, 2 * radius + 1),
        sigmaX=sigma,
        sigmaY=sigma,
        borderType=cv2.BORDER_REFLECT,
    )


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.round(np.clip(rgb, 0.0, 1.0) * np.float32(255.0)).astype(np.uint8)


def _low_pass_to_uint8(rgb: np.ndarray, band_limit_texels: float) -> np.ndarray:
    """The anti-aliasing rule shared by every texture: the Gaussian low-pass, then 8 bits."""
    if band_limit_texels > 0:
        rgb = _gaussian(rgb, band_limit_texels)
    return _to_uint8(rgb)


# With a low-pass of at least one texel, everything above 1/4 cycle per texel is attenuated
# below exp(-2 pi^2 / 16) = 0.29 (0.06 at the default 1.5 texels): a grid of two texels per
# sample (Nyquist 1/4 cycle per texel) then carries all the texture keeps, at a quarter of the
# cost. It is interpolated linearly to the texel grid before the low-pass: the interpolation's
# spectral images lie above 1/4 cycle per texel, where the Gaussian removes them.
_COARSE_GRID_MIN_BAND_LIMIT = 1.0  # [texel]


def make_texture(
    family: str,
    seed: int,
    *,
    size_px: int | tuple[int, int] = 512,
    band_limit_texels: float = 1.5,
    contrast: float = 1.0,
) -> np.ndarray:
    """A procedural texture ``(rows, cols, 3)`` uint8 RGB, deterministic in its arguments.

    family: one of ``TEXTURE_FAMILIES``. size_px: texels, an int (square) or (rows, cols).
    band_limit_texels: standard deviation (texels) of the final Gaussian low-pass; 0 turns it off
    (only for demonstrating aliasing). contrast: gain of the soft clip (1 gives an RMS contrast of
    about 0.4 of the mean).
    """
    check_family(family)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    shape = _check_size(size_px)
    _check_options(band_limit_texels, contrast)
    rng = np.random.default_rng([int(seed), TEXTURE_FAMILIES.index(family)])
    step = 2 if band_limit_texels >= _COARSE_GRID_MIN_BAND_LIMIT else 1
    grid = (-(-shape[0] // step), -(-shape[1] // step))
    field = _standardised(_FAMILY_FIELDS[family](rng, grid, step))
    luminance = 0.5 + 0.45 * np.tanh(np.float32(0.9 * contrast) * field)
    if step > 1:
        import cv2

        luminance = cv2.resize(
            luminance, (grid[1] * step, grid[0] * step), interpolation=cv2.INTER_LINEAR
        )[: shape[0], : shape[1]]
    if band_limit_texels > 0:
        luminance = _gaussian(luminance, band_limit_texels)
    tint = np.array(_TINTS[family]) / float(_GREY_WEIGHTS @ np.array(_TINTS[family]))
    return _tinted_uint8(np.ascontiguousarray(luminance), tint.astype(np.float32))


@numba.njit(cache=True, nogil=True)
def _tinted_uint8(luminance: np.ndarray, tint: np.ndarray) -> np.ndarray:
    """``round(255 clip(luminance * tint, 0, 1))`` per channel, as uint8 (half to even)."""
    rows, cols = luminance.shape
    out = np.empty((rows, cols, 3), np.uint8)
    for i in range(rows):
        for j in range(cols):
            for c in range(3):
                value = min(max(luminance[i, j] * tint[c], np.float32(0.0)), np.float32(1.0))
                out[i, j, c] = np.uint8(np.rint(value * np.float32(255.0)))
    return out


def _read_image(path: Path) -> np.ndarray:
    """An image file as read-only (rows, cols, 3) uint8 RGB, or ValueError saying what is wrong.

    Decoded once per file version (path, size, modification time): a scene checks its textures
    when it is described and reads them again when it is built.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"texture image {str(path)!r} does not exist or is not a file")
    stat = path.stat()
    if stat.st_size == 0:
        raise ValueError(f"texture image {str(path)!r} is empty (0 bytes)")
    return _decoded_image(str(path), stat.st_size, stat.st_mtime_ns)


@functools.lru_cache(maxsize=8)
def _decoded_image(path: str, size: int, mtime_ns: int) -> np.ndarray:
    rgb = _decode_image(Path(path))
    rgb.setflags(write=False)
    return rgb


def _decode_image(path: Path) -> np.ndarray:
    import cv2

    data = np.fromfile(path, dtype=np.uint8)
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"texture image {str(path)!r} could not be read as PNG or JPEG")
    if min(bgr.shape[:2]) < MIN_IMAGE_SIDE_PX:
        raise ValueError(
            f"texture image {str(path)!r} is {bgr.shape[1]} x {bgr.shape[0]} px; expected at "
            f"least {MIN_IMAGE_SIDE_PX} px a side"
        )
    return np.ascontiguousarray(bgr[..., ::-1])


def load_image_texture(
    texture: str | Path,
    *,
    size_px: int | tuple[int, int],
    band_limit_texels: float = 1.5,
) -> np.ndarray:
    """An image file (or named photograph) as a ``(rows, cols, 3)`` uint8 texture of ``size_px``.

    Cropped about its centre to the aspect ratio of ``size_px``, resampled to it (area averaging
    when shrinking, bicubic when growing) and low-passed like the procedural families.
    """
    shape = _check_size(size_px)
    _check_options(band_limit_texels)
    import cv2

    rgb = _read_image(image_path(str(texture)))
    rows, cols = rgb.shape[:2]
    aspect = shape[1] / shape[0]  # cols / rows wanted
    if cols / rows > aspect:  # too wide: crop columns
        keep = max(1, round(rows * aspect))
        start = (cols - keep) // 2
        rgb = rgb[:, start : start + keep]
    else:
        keep = max(1, round(cols / aspect))
        start = (rows - keep) // 2
        rgb = rgb[start : start + keep]
    shrink = rgb.shape[0] >= shape[0]
    resized = cv2.resize(
        rgb.astype(np.float32) / np.float32(255.0),
        (shape[1], shape[0]),
        interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC,
    )
    return _low_pass_to_uint8(resized, band_limit_texels)


def texture_rgb(
    texture: str, seed: int, size_px: tuple[int, int], *, band_limit_texels: float = 1.5
) -> np.ndarray:
    """Any texture (family, named photograph or image file) as ``(rows, cols, 3)`` uint8 RGB."""
    check_texture(texture)
    if texture in TEXTURE_FAMILIES:
        return make_texture(texture, seed, size_px=size_px, band_limit_texels=band_limit_texels)
    return load_image_texture(texture, size_px=size_px, band_limit_texels=band_limit_texels)


@functools.lru_cache(maxsize=1)
def _generator_digest() -> str:
    """Hash of this module's source: a changed generator gets new cache keys."""
    return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()


@functools.lru_cache(maxsize=64)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def texture_key(
    texture: str, seed: int, size_px: tuple[int, int], *, band_limit_texels: float = 1.5
) -> str:
    """Content key of a texture: generator source, texture (family and seed, or image bytes),
    size and options. Equal keys mean bit-identical textures."""
    check_texture(texture)
    shape = _check_size(size_px)
    if texture in TEXTURE_FAMILIES:
        what = f"family={texture};seed={int(seed)}"
    else:
        path = image_path(texture).resolve()
        stat = path.stat()
        what = f"image={_file_digest(str(path), stat.st_size, stat.st_mtime_ns)}"
    text = f"{_generator_digest()};{what};shape={shape};band_limit_texels={band_limit_texels!r}"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def texture_file_name(
    texture: str, seed: int, size_px: tuple[int, int], *, band_limit_texels: float = 1.5
) -> str:
    """A file name unique to the texture's content key (PyBullet caches textures by file name)."""
    stem = texture if texture in TEXTURE_FAMILIES else "image"
    key = texture_key(texture, seed, size_px, band_limit_texels=band_limit_texels)
    return f"tex_{stem}_{size_px[0]}x{size_px[1]}_{key}.png"


def cache_dir() -> Path | None:
    """The texture cache folder (created on use), or None when ``DIVERGENCE_CACHE_DIR=off``."""
    root = os.environ.get("DIVERGENCE_CACHE_DIR")
    if root is not None and root.strip().lower() in ("off", "0", "none", ""):
        return None
    if root is None:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        base = Path(xdg) / "divergence-obstacle-avoidance"
    else:
        base = Path(root)
    return base / "textures"


def _write_png_atomically(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise OSError(f"could not encode texture {path}")
    write_bytes_atomically(path, encoded.tobytes())


def texture_png(
    texture: str,
    seed: int,
    size_px: tuple[int, int],
    *,
    band_limit_texels: float = 1.5,
    fallback_dir: Path | None = None,
) -> Path:
    """The texture as a PNG file, from the cache if it holds it, else generated and stored.

    With the cache off (``DIVERGENCE_CACHE_DIR=off``) the file goes to ``fallback_dir``, which
    must then be given. Returns the file's path.
    """
    name = texture_file_name(texture, seed, size_px, band_limit_texels=band_limit_texels)
    folder = cache_dir()
    if folder is None:
        if fallback_dir is None:
            raise ValueError(
                "the texture cache is off (DIVERGENCE_CACHE_DIR=off): give fallback_dir"
            )
        folder = Path(fallback_dir)
    path = folder / name
    if not path.is_file():
        rgb = texture_rgb(texture, seed, size_px, band_limit_texels=band_limit_texels)
        _write_png_atomically(path, rgb)
    return path


def read_texture(path: Path) -> np.ndarray:
    """A texture PNG written by this module as ``(rows, cols, 3)`` uint8 RGB."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"texture {str(path)!r} does not exist or is not a file")
    return _decode_image(path)


def write_texture(path: Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 texture as PNG (lossless, atomically) and return the path."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (rows, cols, 3) uint8, got {rgb.shape} {rgb.dtype}")
    _write_png_atomically(Path(path), rgb)
    return Path(path)
