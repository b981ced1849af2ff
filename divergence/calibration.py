"""Calibration study of the detector's error model on sequences with an exactly known D_phi.

Every sequence but the approach (below) is a texture image under a one-parameter group of
homographies, frame k showing the texture through ``H_k = expm((k - k_mid) G)`` (texture pixel ->
frame pixel, ``k_mid`` the middle frame). The image velocity at frame pixel x is then the same
at every frame, ``v(x) = (G x~)_{1,2} - x (G x~)_3`` (x~ = (x, y, 1)), and the directional
divergence is exactly ``D_phi(x) = e_phi^T (dv / dx) e_phi`` (1 / frame), computed here in closed
form:

- ``translation``: ``G = [[0, 0, t_x], [0, 0, t_y], [0, 0, 0]]``; D = 0.
- ``roll``: rotation about the optical axis, ``G = K [omega z]_x K^-1``; D = 0 (square pixels).
- ``pan`` / ``tilt``: rotation about the camera's y / x axis, ``G = K [omega e]_x K^-1``; D is
  the perspective residual of a rotation (about ``2 omega r / f``), small and known.
- ``zoom``: scaling about the principal point, ``G = a [[1, 0, -c_x], [0, 1, -c_y], [0, 0, 0]]``;
  D = a in every direction.
- ``layers``: a near textured rectangle zooming at ``a`` over a far texture zooming at ``a / 4``
  (an approach with the far layer 4 times as far); D = a on the near layer, a / 4 on the far one;
  pixels within ``edge_band_px`` of the near layer's outline at any central frame are not scored.
- ``approach``: a fronto-parallel textured plane approached along the optical axis, ``r`` its
  depth's change per frame over its depth at the middle frame: frame k shows the texture scaled
  by ``s_k = 1 / (1 - (k - k_mid) r)`` about the principal point (not a one-parameter group: the
  flow grows over the frames, as in the paper's forward runs, and so does D, ``D_k = r s_k``).
  The truth is what the ground truth accumulates (divergence.ground_truth): the mean of ``D_k``
  over the detector's central frames, in every direction.

Sampling is area integration, as a camera sensor does: the texture is upsampled to
``supersample`` times the frame resolution (bicubic), warped there (bilinear), and averaged down
with ``cv2.resize(..., INTER_AREA)``. Then a photometric change (optional, see ``PHOTOMETRIC``),
seeded Gaussian noise of ``noise_grey`` grey levels (the seed a function of the cell and
``--seed``, not of the cell's place in the grid: :func:`cell_noise_seed`), and 8-bit quantisation
(round, clip to 0..255) are applied; in the cells with a photometric change the detector runs with
``photometric_normalisation=True`` (:mod:`divergence.photometric`). The noise the detector is
told in a ``given`` cell is the total, ``sqrt(noise_grey^2 + 1 / 12)`` (quantisation adds a uniform
error of variance 1 / 12); in an ``estimated`` cell the detector estimates it from the frames
(``noise_sigma_grey=None``).

Scores per cell, over the scored pixels (at least ``border_px`` from the frame border, off the
layers' edge band) and their informative directions: ``n`` (informative pixel-directions),
``z = (D_hat - D_true) / stderr`` and the shares of ``|z|`` within 1, 2, 3 (an honest Gaussian
error gives 0.683, 0.954, 0.997), the robust spread ``z_scale = median |z| / 0.6745``, the
fractions of scored pixels labelled danger and caution where D = 0 (translation, roll), the
median of ``|D_hat - D_true| / |D_true|`` where D is constant and nonzero (zoom, layers), and
the informative fraction (informative pixel-directions over scored pixel-directions).

``python -m divergence.calibration --out results/calibration`` runs the default grid (every
texture and motion, noise 1 grey level, plus every noise level on a subset), ``--full`` every
cell; it writes ``calibration.json``, ``calibration.png`` and prints the table. ``--rig`` adds
the rendered rig sequences (:func:`rig_cells`; needs the simulator). Besides the keys above each
cell records ``photometric`` (the light change), ``noise_model`` (given or estimated),
``noise_used_grey`` (the noise std the detector used), ``z_tail_99`` (the 99th percentile of
``|z|``), the signed tails ``z_above_3`` and ``z_below_3`` (the shares of z above +3 and below
-3: an honest Gaussian error puts 0.00135 in each; a bias shows as one tail much larger than the
other, a standard error that is too small as both) and ``coverage_3_by_direction`` (the share of
``|z| <= 3`` in each direction phi of the detection, None where a direction has no informative
pixel: errors tied to straight edges show in the directions across them).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from divergence import _synthetic
from divergence.detector import DetectorParams, central_frames, detect
from divergence.files import write_atomically
from divergence.hazard import Hazard, HazardLevels

MOTIONS: tuple[str, ...] = ("translation", "roll", "pan", "tilt", "zoom", "layers", "approach")
ZERO_D_MOTIONS: tuple[str, ...] = ("translation", "roll")
# Motions whose D is nonzero and the same over the scored pixels (of each layer): the median
# relative error is reported for them.
CONSTANT_D_MOTIONS: tuple[str, ...] = ("zoom", "layers", "approach")
PHOTOMETRIC: tuple[str, ...] = ("none", "gain", "flicker", "gradient")
NOISE_LEVELS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
PORTRAIT = "portrait"


@dataclass(frozen=True)
class CalibrationSettings:
    """Tunables of the study (not of the detector: it runs with its defaults)."""

    width_px: int = 320  # [px] frame width
    height_px: int = 210  # [px] frame height
    hfov_deg: float = 30.0  # [deg] horizontal field of view
    n_frames: int = 24  # [frames] per sequence
    supersample: int = 4  # [-] area-integration factor
    margin_px: int = 64  # [px] texture beyond the frame on each side (covers every motion)
    speed_m_per_frame: float = 0.003  # [m / frame] forward speed that sets the hazard levels
    border_px: int = 16  # [px] scored pixels are at least this far from the frame border
    edge_band_px: int = 14  # [px] layers: unscored band about the near layer's outline
    texel_px: float = 1.0  # [px] frame pixels per texel of a procedural texture
    seed: int = 0  # [-] texture and noise seed


@dataclass(frozen=True)
class Motion:
    """One motion: its name and rate (translation px / frame, rotations deg / frame, zoom
    1 / frame), and its direction (translation only: angle in deg from the x axis)."""

    name: str
    rate: float
    angle_deg: float = 30.0

    @property
    def label(self) -> str:
        unit = {"translation": "px", "roll": "deg", "pan": "deg", "tilt": "deg"}.get(self.name, "")
        return f"{self.name} {self.rate:g}{unit}"


DEFAULT_RATES: dict[str, tuple[float, ...]] = {
    "translation": (0.8, 1.5),
    "roll": (0.3, 0.5),
    "pan": (0.1,),
    "tilt": (0.1,),
    "zoom": (0.005, 0.015),
    "layers": (0.01,),
    "approach": (0.005, 0.01),
}


# ----------------------------------------------------------------------------- textures


def _grey(rgb: np.ndarray) -> np.ndarray:
    return (rgb[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])).astype(np.float32)


def texture_image(name: str, shape: tuple[int, int], *, seed: int, texel_px: float = 1.0):
    """Grey texture ``shape`` (rows, cols) float32 in grey levels, at frame resolution.

    ``name``: a family of :data:`robots.textures.TEXTURE_FAMILIES`, ``"portrait"`` (the
    photograph shipped with matplotlib), or the path of an image file (PNG or JPEG). Images are
    centre-cropped and, where smaller than ``shape``, scaled up to cover it (bicubic).
    """
    from robots import textures

    rows, cols = shape
    if name in textures.TEXTURE_FAMILIES:
        size = (int(np.ceil(rows / texel_px)), int(np.ceil(cols / texel_px)))
        grey = _grey(textures.make_texture(name, seed, size_px=size))
        if texel_px != 1.0:
            grey = cv2.resize(grey, (cols, rows), interpolation=cv2.INTER_CUBIC)
        return np.ascontiguousarray(grey[:rows, :cols])
    if name == PORTRAIT:
        import matplotlib.cbook

        with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as fh:
            data = np.frombuffer(fh.read(), dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
    else:
        path = Path(name)
        if not path.is_file():
            raise ValueError(f"texture image {name!r} is not a file (nor a texture family)")
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"texture image {name!r} could not be read as an image")
    if min(image.shape[:2]) < 32:
        raise ValueError(
            f"texture image {name!r} is too small: {image.shape[1]} x {image.shape[0]}"
        )
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    scale = max(rows / grey.shape[0], cols / grey.shape[1], 1.0)
    if scale > 1.0:
        grey = cv2.resize(
            grey,
            (int(np.ceil(grey.shape[1] * scale)), int(np.ceil(grey.shape[0] * scale))),
            interpolation=cv2.INTER_CUBIC,
        )
    top = (grey.shape[0] - rows) // 2
    left = (grey.shape[1] - cols) // 2
    return np.ascontiguousarray(grey[top : top + rows, left : left + cols])


def texture_label(name: str) -> str:
    """Short name of a texture for tables: the family, ``portrait``, or the file's stem."""
    from robots import textures

    if name in textures.TEXTURE_FAMILIES or name == PORTRAIT:
        return name
    return Path(name).stem


# ----------------------------------------------------------------------------- geometry


def generator(motion: Motion, k_matrix: np.ndarray) -> np.ndarray:
    """The 3 x 3 generator G of the motion: frame k shows the texture through expm(k G)."""
    cx, cy = k_matrix[0, 2], k_matrix[1, 2]
    if motion.name == "translation":
        a = np.deg2rad(motion.angle_deg)
        return np.array(
            [[0, 0, motion.rate * np.cos(a)], [0, 0, motion.rate * np.sin(a)], [0, 0, 0.0]]
        )
    if motion.name in ("zoom", "layers"):
        return motion.rate * np.array([[1.0, 0, -cx], [0, 1.0, -cy], [0, 0, 0]])
    axis = {"roll": (0, 0, 1.0), "pan": (0, 1.0, 0), "tilt": (1.0, 0, 0)}[motion.name]
    w = np.deg2rad(motion.rate) * np.asarray(axis)
    hat = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    return k_matrix @ hat @ np.linalg.inv(k_matrix)


def _expm(g: np.ndarray) -> np.ndarray:
    # Scaling and squaring with a Taylor series: exact to float64 for these small generators.
    norm = float(np.abs(g).sum(axis=1).max())
    squarings = max(0, int(np.ceil(np.log2(max(norm, 1e-300)))) + 4)
    a = g / 2.0**squarings
    out = np.eye(3)
    term = np.eye(3)
    for i in range(1, 20):
        term = term @ a / i
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def true_divergence(g: np.ndarray, phis: np.ndarray, height: int, width: int) -> np.ndarray:
    """Exact ``D_phi`` ``(n_phi, H, W)`` (1 / frame) of the velocity field of generator g:
    ``v = (G x~)_{12} - x (G x~)_3``, ``dv_i / dx_j = G_ij - delta_ij (G x~)_3 - x_i G_3j``."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    w3 = g[2, 0] * x + g[2, 1] * y + g[2, 2]
    j11 = g[0, 0] - w3 - x * g[2, 0]
    j12 = g[0, 1] - x * g[2, 1]
    j21 = g[1, 0] - y * g[2, 0]
    j22 = g[1, 1] - w3 - y * g[2, 1]
    c, s = np.cos(phis)[:, None, None], np.sin(phis)[:, None, None]
    return c * c * j11 + c * s * (j12 + j21) + s * s * j22


def approach_scales(rate: float, n_frames: int) -> np.ndarray:
    """The approach's image scale per frame, ``s_k = 1 / (1 - (k - k_mid) r)``: a fronto-parallel
    plane at depth ``Z_mid`` at the middle frame, approached at ``r Z_mid`` per frame along the
    optical axis (the scale is ``Z_mid / Z_k``)."""
    tau = np.arange(n_frames, dtype=np.float64) - (n_frames - 1) / 2.0
    return 1.0 / (1.0 - tau * rate)


def approach_homographies(rate: float, k_matrix: np.ndarray, n_frames: int) -> list[np.ndarray]:
    """Frame k of the approach: the texture scaled by :func:`approach_scales` about the principal
    point (texture pixel -> frame pixel)."""
    return [_synthetic.scaling_homography(k_matrix, s) for s in approach_scales(rate, n_frames)]


def approach_divergence(rate: float, n_frames: int) -> float:
    """The approach's D (1 / frame, every pixel and direction) accumulated as the ground truth
    accumulates it (:func:`divergence.ground_truth.accumulated_divergence`): the mean over the
    detector's central frames of the instantaneous ``D_k = d ln s_k / dk = r s_k``. Unlike the
    other motions' flow, the approach's changes over the frames: at a pixel it grows by
    ``r^2 s_k^2 (x - c)`` per frame, and D itself by ``r^2 s_k^2``."""
    scales = approach_scales(rate, n_frames)
    return float(np.mean(rate * scales[list(central_frames(n_frames))]))


def _render(tex_fine: np.ndarray, homographies, settings: CalibrationSettings) -> np.ndarray:
    """Frames ``(N, H, W)`` float32: frame pixel x shows texture point ``H_k^-1 x + margin``,
    area-integrated over ``supersample^2`` sub-pixels."""
    s = settings.supersample
    w, h, m = settings.width_px, settings.height_px, settings.margin_px
    to_fine = np.array([[s, 0.0, (s - 1) / 2.0], [0.0, s, (s - 1) / 2.0], [0.0, 0.0, 1.0]])
    shift = np.array([[1.0, 0.0, -m], [0.0, 1.0, -m], [0.0, 0.0, 1.0]])
    out = np.empty((len(homographies), h, w), dtype=np.float32)
    for k, h_k in enumerate(homographies):
        h_fine = to_fine @ h_k @ shift @ np.linalg.inv(to_fine)
        big = cv2.warpPerspective(
            tex_fine, h_fine, (w * s, h * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        out[k] = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    return out


def _fine(tex: np.ndarray, s: int) -> np.ndarray:
    return cv2.resize(tex, (tex.shape[1] * s, tex.shape[0] * s), interpolation=cv2.INTER_CUBIC)


@dataclass
class Sequence:
    """Noise-free frames ``(N, H, W)`` float32, exact D ``(n_phi, H, W)`` and the scored
    pixels ``(H, W)`` bool."""

    frames: np.ndarray
    d_true: np.ndarray
    scored: np.ndarray
    k_matrix: np.ndarray


def make_sequence(
    texture: str, motion: Motion, settings: CalibrationSettings, phis: np.ndarray
) -> Sequence:
    """The noise-free sequence of one texture under one motion (module docstring)."""
    w, h, m, n = settings.width_px, settings.height_px, settings.margin_px, settings.n_frames
    k_matrix = _synthetic.camera_matrix(w, h, settings.hfov_deg)
    mid = (n - 1) / 2.0
    if motion.name == "approach":
        homographies = approach_homographies(motion.rate, k_matrix, n)
        d_true = np.full((len(phis), h, w), approach_divergence(motion.rate, n))
    else:
        g = generator(motion, k_matrix)
        homographies = [_expm((k - mid) * g) for k in range(n)]
        d_true = true_divergence(g, phis, h, w)
    shape = (h + 2 * m, w + 2 * m)
    s = settings.supersample
    tex = texture_image(texture, shape, seed=settings.seed, texel_px=settings.texel_px)
    frames = _render(_fine(tex, s), homographies, settings)
    scored = np.zeros((h, w), dtype=bool)
    b = settings.border_px
    scored[b : h - b, b : w - b] = True
    if motion.name == "layers":
        far = Motion("zoom", motion.rate / 4.0)
        g_far = generator(far, k_matrix)
        far_frames = _render(
            _fine(np.ascontiguousarray(tex[::-1, ::-1]), s),
            [_expm((k - mid) * g_far) for k in range(n)],
            settings,
        )
        # The near layer: a rectangle of half size (w / 4, h / 4) at the middle frame, about the
        # principal point; at frame k it is scaled by exp((k - mid) a).
        cx, cy = k_matrix[0, 2], k_matrix[1, 2]
        fy, fx = np.mgrid[0 : h * s, 0 : w * s].astype(np.float64)
        fx = (fx - (s - 1) / 2.0) / s - cx
        fy = (fy - (s - 1) / 2.0) / s - cy
        hx, hy = w / 4.0, h / 4.0
        for k in range(n):
            scale = np.exp((k - mid) * motion.rate)
            inside = (np.abs(fx) <= hx * scale) & (np.abs(fy) <= hy * scale)
            alpha = cv2.resize(inside.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
            frames[k] = alpha * frames[k] + (1.0 - alpha) * far_frames[k]
        central = central_frames(n)
        band = settings.edge_band_px
        lo = np.exp((central[0] - mid) * motion.rate)
        hi = np.exp((central[-1] - mid) * motion.rate)
        # Scored: on the near layer at every central frame, or off it at every one, and
        # edge_band_px away from its outline.
        near_core = _inside_rect(h, w, cx, cy, hx * lo - band, hy * lo - band)
        far_core = ~_inside_rect(h, w, cx, cy, hx * hi + band, hy * hi + band)
        scored &= near_core | far_core
        d_true = np.where(near_core[None], d_true, true_divergence(g_far, phis, h, w))
    return Sequence(frames=frames, d_true=d_true, scored=scored, k_matrix=k_matrix)


def _inside_rect(h, w, cx, cy, hx, hy):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return (np.abs(x - cx) <= hx) & (np.abs(y - cy) <= hy)


def photometric(frames: np.ndarray, kind: str, *, strength: float = 1.0) -> np.ndarray:
    """Apply a photometric change to noise-free frames ``(N, H, W)`` (about the middle frame).

    ``gain``: a global gain of 1 %/frame, ``1.01^(k - k_mid)``; ``flicker``: a gain
    ``1 + 0.02 sin(2 pi k / 6)`` (+-2 % at a period of 6 frames); ``gradient``: an illumination
    ramp across the image whose slope grows by 1 % of the image width per frame,
    ``1 + 0.01 (k - k_mid) (x - x_c) / W``. ``strength`` scales the change.
    """
    n, _, w = frames.shape
    mid = (n - 1) / 2.0
    k = np.arange(n, dtype=np.float64)
    if kind == "none":
        return frames
    if kind == "gain":
        gain = (1.0 + 0.01 * strength) ** (k - mid)
        return (frames * gain[:, None, None]).astype(np.float32)
    if kind == "flicker":
        gain = 1.0 + 0.02 * strength * np.sin(2.0 * np.pi * k / 6.0)
        return (frames * gain[:, None, None]).astype(np.float32)
    if kind == "gradient":
        x = (np.arange(w) - (w - 1) / 2.0) / w
        ramp = 1.0 + 0.01 * strength * (k - mid)[:, None, None] * x[None, None, :]
        return (frames * ramp).astype(np.float32)
    raise ValueError(f"photometric change must be one of {PHOTOMETRIC}, got {kind!r}")


def add_noise(frames: np.ndarray, noise_grey: float, seed: int) -> np.ndarray:
    """Seeded Gaussian noise of ``noise_grey`` grey levels, then 8-bit quantisation (uint8)."""
    rng = np.random.default_rng(seed)
    noisy = frames + rng.standard_normal(frames.shape, dtype=np.float32) * np.float32(noise_grey)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- scoring


def z_metrics(
    d_hat: np.ndarray, stderr: np.ndarray, d_true: np.ndarray, informative: np.ndarray
) -> dict[str, float | int | list | None]:
    """The error-model metrics of ``z = (d_hat - d_true) / stderr`` over ``informative``, all
    ``(n_phi, H, W)``: ``n``, ``coverage_1`` .. ``coverage_3``, ``z_scale``, ``z_tail_99``,
    ``z_above_3``, ``z_below_3`` and ``coverage_3_by_direction`` (module docstring); None where
    there is no informative pixel."""
    z = (d_hat[informative] - d_true[informative]) / stderr[informative]
    az = np.abs(z)
    n = int(az.size)
    out: dict[str, float | int | list | None] = {"n": n}
    for q in (1, 2, 3):
        out[f"coverage_{q}"] = float((az <= q).mean()) if n else None
    out["z_scale"] = float(np.median(az) / 0.6745) if n else None
    out["z_tail_99"] = float(np.quantile(az, 0.99)) if n else None
    out["z_above_3"] = float((z > 3).mean()) if n else None
    out["z_below_3"] = float((z < -3).mean()) if n else None
    by_direction: list[float | None] = []
    for j in range(d_hat.shape[0]):
        m = informative[j]
        zj = np.abs(d_hat[j][m] - d_true[j][m]) / stderr[j][m]
        by_direction.append(float((zj <= 3).mean()) if zj.size else None)
    out["coverage_3_by_direction"] = by_direction
    return out


def score(detection, seq: Sequence, motion: Motion) -> dict[str, float | int | list | None]:
    """The cell's metrics (module docstring) from a Detection and its sequence."""
    inf = detection.informative & seq.scored[None]
    d_hat = detection.divergence
    out = z_metrics(d_hat, detection.stderr, seq.d_true, inf)
    n = out["n"]
    n_scored = int(seq.scored.sum())
    if motion.name in ZERO_D_MOTIONS:
        lab = detection.labels[seq.scored]
        out["danger_fraction"] = float((lab == Hazard.DANGER).mean())
        out["caution_fraction"] = float((lab == Hazard.CAUTION).mean())
    else:
        out["danger_fraction"] = None
        out["caution_fraction"] = None
    if motion.name in CONSTANT_D_MOTIONS and n:
        rel = np.abs(d_hat[inf] - seq.d_true[inf]) / np.abs(seq.d_true[inf])
        out["median_rel_error"] = float(np.median(rel))
    else:
        out["median_rel_error"] = None
    out["informative_fraction"] = float(inf.sum() / (n_scored * d_hat.shape[0]))
    return out


def run_cell(
    seq: Sequence,
    motion: Motion,
    noise_grey: float,
    settings: CalibrationSettings,
    *,
    noise_model: str = "given",
    photometric_kind: str = "none",
    params: DetectorParams | None = None,
    noise_seed: int = 0,
) -> tuple[dict, np.ndarray]:
    """Photometric change, noise, quantisation, detection and scores of one cell.

    ``noise_model``: ``"given"`` (the detector is told the total noise) or ``"estimated"``
    (``noise_sigma_grey=None``: it estimates the noise from the frames). Returns (metrics, z).
    """
    if noise_model not in ("given", "estimated"):
        raise ValueError(f"noise_model must be 'given' or 'estimated', got {noise_model!r}")
    frames = photometric(seq.frames, photometric_kind)
    noisy = add_noise(frames, noise_grey, noise_seed)
    total = float(np.sqrt(noise_grey**2 + 1.0 / 12.0))
    base = params or DetectorParams()
    base = replace(base, noise_sigma_grey=total if noise_model == "given" else None)
    if photometric_kind != "none":
        # Light that changes: the detector's photometric normalisation (opt-in) is switched on.
        base = replace(base, photometric_normalisation=True)
    levels = HazardLevels()
    det = detect(
        noisy,
        seq.k_matrix,
        speed_m_per_frame=settings.speed_m_per_frame,
        params=base,
        levels=levels,
    )
    metrics = score(det, seq, motion)
    inf = det.informative & seq.scored[None]
    z = (det.divergence[inf] - seq.d_true[inf]) / det.stderr[inf]
    metrics["noise_used_grey"] = float(det.thresholds["noise_sigma_grey"][0])
    return metrics, z


@dataclass(frozen=True)
class Cell:
    """One cell of the study."""

    texture: str
    motion: Motion
    noise_grey: float
    photometric: str = "none"
    noise_model: str = "given"


def cell_noise_seed(cell: Cell, settings: CalibrationSettings) -> int:
    """The seed of a cell's noise: a function of the cell itself (texture, motion, noise level,
    light, noise model) and ``settings.seed``, not of its place in the grid, so that a cell gives
    the same result in the default grid, the full one or a subset (``--motion``, ``--texture``)."""
    name = (
        f"{texture_label(cell.texture)}|{cell.motion.name}|{cell.motion.rate!r}|"
        f"{cell.motion.angle_deg!r}|{cell.noise_grey!r}|{cell.photometric}|{cell.noise_model}"
    )
    return settings.seed * 2**32 + zlib.crc32(name.encode())


def default_grid(textures: list[str], *, full: bool) -> list[Cell]:
    """The cells: with ``full`` every texture x motion x rate x noise x noise model, and the
    photometric changes on translation and zoom at every noise level; otherwise every texture
    and motion at its first rate and 1 grey level, every noise level and both noise models on
    translation and zoom, and each photometric change on translation (module docstring)."""
    cells: list[Cell] = []
    if full:
        for tex, name, noise, model in itertools.product(
            textures, MOTIONS, NOISE_LEVELS, ("given", "estimated")
        ):
            for rate in DEFAULT_RATES[name]:
                cells.append(Cell(tex, Motion(name, rate), noise, "none", model))
        for tex, kind, name, noise, model in itertools.product(
            textures, PHOTOMETRIC[1:], ("translation", "zoom"), NOISE_LEVELS, ("given", "estimated")
        ):
            cells.append(Cell(tex, Motion(name, DEFAULT_RATES[name][0]), noise, kind, model))
        return cells
    for tex, name in itertools.product(textures, MOTIONS):
        cells.append(Cell(tex, Motion(name, DEFAULT_RATES[name][0]), 1.0))
    for tex in textures:
        for name in ("translation", "zoom"):
            motion = Motion(name, DEFAULT_RATES[name][-1])
            for noise in NOISE_LEVELS[::3]:
                cells.append(Cell(tex, motion, noise))
            cells.append(Cell(tex, motion, 2.0, "none", "estimated"))
        for kind in PHOTOMETRIC[1:]:
            cells.append(
                Cell(tex, Motion("translation", DEFAULT_RATES["translation"][0]), 1.0, kind)
            )
    return cells


def run_study(
    cells: list[Cell],
    settings: CalibrationSettings = CalibrationSettings(),
    params: DetectorParams | None = None,
    progress=None,
) -> tuple[list[dict], dict[str, np.ndarray]]:
    """Run every cell (sequences rendered once per texture and motion). Returns the cell
    records (``calibration.json``'s ``cells``) and the z values per texture label."""
    phis = (params or DetectorParams()).phis
    records: list[dict] = []
    z_by_texture: dict[str, list[np.ndarray]] = {}
    cache: dict[tuple[str, Motion], Sequence] = {}
    for cell in cells:
        key = (cell.texture, cell.motion)
        if key not in cache:
            cache.clear()  # cells are ordered so each sequence is used in one run of cells
            cache[key] = make_sequence(cell.texture, cell.motion, settings, phis)
        seq = cache[key]
        noise_seed = cell_noise_seed(cell, settings)
        metrics, z = run_cell(
            seq,
            cell.motion,
            cell.noise_grey,
            settings,
            noise_model=cell.noise_model,
            photometric_kind=cell.photometric,
            params=params,
            noise_seed=noise_seed,
        )
        label = texture_label(cell.texture)
        record = {
            "texture": label,
            "motion": cell.motion.label,
            "noise_grey": cell.noise_grey,
            "photometric": cell.photometric,
            "noise_model": cell.noise_model,
            **metrics,
        }
        records.append(record)
        z_by_texture.setdefault(label, []).append(z)
        if progress is not None:
            progress(record)
    return records, {k: np.concatenate(v) for k, v in z_by_texture.items()}


def _sorted_cells(cells: list[Cell]) -> list[Cell]:
    order = {c: i for i, c in enumerate(cells)}
    return sorted(cells, key=lambda c: (c.texture, c.motion.name, c.motion.rate, order[c]))


# ----------------------------------------------------------------------------- rendered rig

RIG_MOTIONS: dict[str, float] = {
    # [m / frame] for translations, [deg / frame] for rotations: the rig's experiments' speeds
    "forward": 0.003,
    "parallel": 0.001,
    "pan": 0.12,
    "tilt": 0.12,
    "roll": 0.3,
}


def rig_cells(
    *,
    textures: tuple[str, ...] = ("bark",),
    noise_levels: tuple[float, ...] = (1.0,),
    settings: CalibrationSettings = CalibrationSettings(),
    progress=None,
) -> list[dict]:
    """Rendered rig sequences (the paper's Fig. 2 scene in PyBullet, needs the simulator) scored
    against the analytic ground truth accumulated over the detector's central frames.

    Per texture and motion of :data:`RIG_MOTIONS` one capture (``settings``' size, field of view
    and frame count), then per noise level seeded noise, 8-bit rounding, detection with the noise
    given, and the metrics of :func:`score` over the pixels at least ``edge_band_px`` from every
    depth discontinuity of the used frames and ``border_px`` from the border, with these
    readings for a rendered scene: danger and caution are the fractions of scored pixels so
    labelled where the ground truth labels them safe (false alarms), and the median relative
    error is over the pixels whose true ``|D|`` exceeds the caution level.
    """
    import math

    from control import trajectories
    from divergence.ground_truth import accumulated_divergence, depth_discontinuities
    from divergence.hazard import label_hazard
    from robots.camera import Intrinsics
    from robots.capture import capture
    from robots.scene import fig2_scene

    intrinsics = Intrinsics.from_fov(settings.width_px, settings.height_px, settings.hfov_deg)
    start = trajectories.default_start_pose()
    n = settings.n_frames
    used = list(central_frames(n))
    levels = HazardLevels()
    records = []
    for tex in textures:
        scene = fig2_scene(
            camera_start_world_T_camera=start,
            obstacle_distance_m=0.35,
            texture=tex,
            seed=settings.seed,
            obstacle_size_m=(0.09, 0.07, 0.03),
        )
        for name, rate in RIG_MOTIONS.items():
            if name in ("forward", "parallel"):
                traj = getattr(trajectories, name)(start, n_frames=n, speed_m_per_frame=rate)
            else:
                traj = getattr(trajectories, name)(
                    start, n_frames=n, speed_rad_per_frame=math.radians(rate)
                )
            cap = capture(scene, traj, intrinsics=intrinsics)
            translation = float(np.linalg.norm(cap.twists[:, :3], axis=1).mean())
            speed = translation if translation > 1e-9 else settings.speed_m_per_frame
            phis = DetectorParams().phis
            truth = accumulated_divergence(cap.depth_m, intrinsics.K, cap.twists, phis, frames=used)
            edges = np.zeros(truth.shape[1:], dtype=bool)
            for k in used:
                edges |= depth_discontinuities(cap.depth_m[k])
            band = 2 * settings.edge_band_px + 1
            near_edge = cv2.dilate(edges.astype(np.uint8), np.ones((band, band), np.uint8)) > 0
            scored = ~near_edge & np.isfinite(truth).all(axis=0)
            b = settings.border_px
            scored[:b] = scored[-b:] = False
            scored[:, :b] = scored[:, -b:] = False
            truth_labels = label_hazard(
                np.nan_to_num(truth), speed_m_per_frame=speed, levels=levels
            )
            _, d_caution = levels.thresholds_per_frame(speed)
            for i, noise_grey in enumerate(noise_levels):
                frames = add_noise(
                    cap.grey.astype(np.float32), noise_grey, settings.seed * 1000 + i
                )
                total = float(np.sqrt(noise_grey**2 + 1.0 / 12.0))
                det = detect(
                    frames,
                    intrinsics.K,
                    speed_m_per_frame=speed,
                    params=DetectorParams(noise_sigma_grey=total),
                    levels=levels,
                )
                inf = det.informative & scored[None]
                safe = scored & (truth_labels == Hazard.SAFE)
                big = inf & (np.abs(truth) > d_caution)
                rel = np.abs(det.divergence[big] - truth[big]) / np.abs(truth[big])
                record = {
                    "texture": texture_label(tex),
                    "motion": f"rig {name} {rate:g}"
                    f"{'m' if name in ('forward', 'parallel') else 'deg'}",
                    "noise_grey": noise_grey,
                    "photometric": "none",
                    "noise_model": "given",
                    **z_metrics(det.divergence, det.stderr, truth, inf),
                    "danger_fraction": float((det.labels[safe] == Hazard.DANGER).mean())
                    if safe.any()
                    else None,
                    "caution_fraction": float((det.labels[safe] == Hazard.CAUTION).mean())
                    if safe.any()
                    else None,
                    "median_rel_error": float(np.median(rel)) if rel.size else None,
                    "informative_fraction": float(inf.sum() / (scored.sum() * len(phis))),
                    "noise_used_grey": total,
                }
                records.append(record)
                if progress is not None:
                    progress(record)
    return records


# ----------------------------------------------------------------------------- report

TARGETS = {
    "coverage_3": 0.99,
    "coverage_2": 0.95,
    "danger_fraction": 0.005,
    "caution_fraction": 0.02,
}


def failures(record: dict) -> list[str]:
    """The targets a cell misses (coverage at least, danger and caution at most)."""
    out = []
    for key in ("coverage_3", "coverage_2"):
        if record[key] is not None and record[key] < TARGETS[key]:
            out.append(key)
    for key in ("danger_fraction", "caution_fraction"):
        if record[key] is not None and record[key] > TARGETS[key]:
            out.append(key)
    return out


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(records: list[dict]) -> str:
    """The study as a fixed-width text table, one line per cell."""
    head = (
        f"{'texture':<12} {'motion':<18} {'light':<8} {'noise':>5} {'model':<5} {'n':>7} "
        f"{'cov1':>6} {'cov2':>6} {'cov3':>6} {'zscl':>5} {'dang':>6} {'caut':>6} {'relerr':>6} "
        f"{'inform':>6} {'sig':>5} {'z>3':>6} {'z<-3':>6}  misses"
    )
    lines = [head]
    for r in records:
        lines.append(
            f"{r['texture']:<12} {r['motion']:<18} {r['photometric']:<8} {r['noise_grey']:>5g} "
            f"{r['noise_model'][:5]:<5} {r['n']:>7d} {_fmt(r['coverage_1'], '6.3f')} "
            f"{_fmt(r['coverage_2'], '6.3f')} {_fmt(r['coverage_3'], '6.3f')} "
            f"{_fmt(r['z_scale'], '5.2f')} {_fmt(r['danger_fraction'], '6.4f')} "
            f"{_fmt(r['caution_fraction'], '6.4f')} {_fmt(r['median_rel_error'], '6.3f')} "
            f"{r['informative_fraction']:6.3f} {r['noise_used_grey']:5.2f} "
            f"{_fmt(r.get('z_above_3'), '6.4f')} {_fmt(r.get('z_below_3'), '6.4f')}  "
            f"{','.join(failures(r))}"
        )
    bad = sum(1 for r in records if failures(r))
    lines.append(f"{len(records)} cells, {bad} miss a target")
    return "\n".join(lines)


def figure(records: list[dict], z_by_texture: dict[str, np.ndarray], path: Path) -> None:
    """calibration.png: coverage per cell against 68 / 95 / 99.7 %, and z histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 4.8))
    idx = np.arange(len(records))
    for q, nominal, colour in (
        (1, 0.683, "tab:blue"),
        (2, 0.954, "tab:orange"),
        (3, 0.997, "tab:green"),
    ):
        vals = [np.nan if r[f"coverage_{q}"] is None else r[f"coverage_{q}"] for r in records]
        ax.plot(idx, vals, ".", color=colour, label=f"|z| <= {q}")
        ax.axhline(nominal, color=colour, lw=0.8, ls="--")
    ax.set_xlabel("cell")
    ax.set_ylabel("share of informative pixel-directions")
    ax.set_title("coverage per cell (dashed: Gaussian nominal)")
    ax.set_ylim(0.0, 1.02)
    ax.legend(loc="lower left")
    bins = np.linspace(-6, 6, 61)
    for label, z in z_by_texture.items():
        bx.hist(np.clip(z, -6, 6), bins=bins, histtype="step", density=True, label=label)
    grid = np.linspace(-6, 6, 241)
    bx.plot(grid, np.exp(-0.5 * grid**2) / np.sqrt(2 * np.pi), "k--", lw=1, label="N(0, 1)")
    bx.set_yscale("log")
    bx.set_ylim(1e-4, 1.0)
    bx.set_xlabel("z = (D_hat - D_true) / stderr (clipped to +-6)")
    bx.set_title("z per texture, all cells")
    bx.legend(fontsize=8)
    fig.tight_layout()
    _atomic(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


def _atomic(path: Path, write) -> None:
    """``write(temporary path)``, then the rename (:func:`divergence.files.write_atomically`)."""
    write_atomically(path, write)


def main(argv: list[str] | None = None) -> int:
    from robots import textures

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", type=Path, default=Path("results/calibration"), help="output directory"
    )
    parser.add_argument(
        "--full", action="store_true", help="every cell (minutes), not the default grid"
    )
    parser.add_argument(
        "--image",
        action="append",
        default=[],
        metavar="PATH",
        help="an image file as a texture (repeatable)",
    )
    parser.add_argument(
        "--texture", action="append", default=[], help="only these textures (repeatable)"
    )
    parser.add_argument(
        "--motion", action="append", default=[], choices=MOTIONS, help="only these motions"
    )
    parser.add_argument("--seed", type=int, default=0, help="texture and noise seed")
    parser.add_argument(
        "--rig",
        action="store_true",
        help="also the rendered rig sequences (needs the simulator; about a minute each)",
    )
    args = parser.parse_args(argv)
    texs = list(args.texture) or [*textures.TEXTURE_FAMILIES, PORTRAIT]
    texs += list(args.image)
    for name in args.image:
        texture_image(name, (64, 64), seed=0)  # a missing or unreadable file fails here, early
    settings = CalibrationSettings(seed=args.seed)
    cells = default_grid(texs, full=args.full)
    if args.motion:
        cells = [c for c in cells if c.motion.name in args.motion]
    cells = _sorted_cells(cells)
    start = time.perf_counter()
    records, z_by_texture = run_study(cells, settings)
    if args.rig:
        records += rig_cells(settings=settings, noise_levels=(1.0, 4.0) if args.full else (1.0,))
    elapsed = time.perf_counter() - start
    print(table(records))
    print(f"{elapsed:.1f} s")
    doc = {
        "cells": records,
        "settings": {
            **asdict(settings),
            "detector": {k: v for k, v in asdict(DetectorParams()).items()},
            "noise_levels_grey": list(NOISE_LEVELS),
            "targets": TARGETS,
            "full": bool(args.full),
            "command": "python -m divergence.calibration "
            + " ".join(sys.argv[1:] if argv is None else argv),
        },
    }
    out = args.out
    _atomic(
        out / "calibration.json", lambda tmp: Path(tmp).write_text(json.dumps(doc, indent=1) + "\n")
    )
    figure(records, z_by_texture, out / "calibration.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
