r"""Image noise estimated from the frames themselves (the detector's ``noise_sigma_grey=None``).

The detector's error model needs the per-pixel noise std sigma_n of the frames (grey levels,
independent between frames). When the user does not know it, it is estimated here from the
sequence, by temporal differences along the motion:

- **Motion-compensated 4th temporal difference.** At pixel x of frame k, with a frame step T
  and the integer shift s = round(T w) (w the coarse flow, px / frame),
  ``d4 = I_{k-2T}(x - 2 s) - 4 I_{k-T}(x - s) + 6 I_k(x) - 4 I_{k+T}(x + s) + I_{k+2T}(x + 2 s)``;
  T (1, 2 or 3) is chosen per pixel to bring T w nearest an integer.
  For independent noise its variance is ``(1 + 16 + 36 + 16 + 1) sigma_n^2 = 70 sigma_n^2``.
  The texture, moving by the residual r = T u - s per step (at most 0.5 px),
  gives ``I(x - m r)`` along the samples, whose 4th difference is ``r^4 I''''``: at r = 0.5 a
  texture band-limited at 1.5 px contributes about a hundredth of the noise variance at 0.5 grey
  levels. A brightness that changes smoothly in time (exposure drift, a slow gain) is a smooth
  function of k and is annihilated up to its 4th derivative.
- **Robust spread.** Where the local model fails (motion edges, occlusion, a coarse flow that
  is wrong) d4 carries texture: heavy tails. The spread is a clipped second moment, iterated from
  the median absolute deviation: ``sigma_0 = median |d4| / 0.6745``, then
  ``sigma_{i+1}^2 = mean(d4^2 over |d4| <= 3 sigma_i) / 0.97330`` (0.97330 = the variance of a unit
  normal truncated at +-3, ``1 - 6 phi(3) / (2 Phi(3) - 1)``), five times; the smooth moment
  avoids the granularity of a median of integer-valued differences of 8-bit frames.
  ``sigma_n = sigma / sqrt(70)``.

The result includes the 8-bit quantisation error (variance 1 / 12 for frames rounded to integers),
which is part of the noise the error model must know. Before a flow exists (the detector's coarse
pass), :func:`provisional_noise_sigma` uses the unshifted difference (s = 0): texture moving by
u adds ``u^4 I''''``, so it is an upper bound that is tight for slow motion; the coarse pass only
places the shift, and a high floor there costs samples, not correctness.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["estimate_noise_sigma", "provisional_noise_sigma"]

D4_GAIN = float(np.sqrt(70.0))  # [-] noise std of the 4th difference over sigma_n
_TRUNCATED_VARIANCE_3 = 0.97330  # [-] variance of N(0, 1) truncated to +-3
_ITERATIONS = 5


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _d4_kernel(frames, step, shift, keep, margin, stride, out):
    # out: the 4th differences over frames k + m T at x + m s (m = -2 .. 2; T = step[y, x] frames,
    # s = shift[:, y, x] px per T frames) at every stride-th pixel of every stride-th row where
    # keep is set and whose five samples lie margin px inside the frame, for every k with
    # 2 T <= k < N - 2 T; returns how many were written.
    n_frames, height, width = frames.shape
    count = 0
    for k in range(n_frames):
        for y in range(margin, height - margin, stride):
            for x in range(margin, width - margin, stride):
                if not keep[y, x]:
                    continue
                t = step[y, x]
                if k < 2 * t or k >= n_frames - 2 * t:
                    continue
                sx = shift[0, y, x]
                sy = shift[1, y, x]
                x2 = x + 2 * sx
                y2 = y + 2 * sy
                xm = x - 2 * sx
                ym = y - 2 * sy
                if not (margin <= x2 < width - margin and margin <= xm < width - margin):
                    continue
                if not (margin <= y2 < height - margin and margin <= ym < height - margin):
                    continue
                v = (
                    frames[k - 2 * t, ym, xm]
                    - 4.0 * frames[k - t, y - sy, x - sx]
                    + 6.0 * frames[k, y, x]
                    - 4.0 * frames[k + t, y + sy, x + sx]
                    + frames[k + 2 * t, y2, x2]
                )
                out[count] = v
                count += 1
    return count


def robust_sigma(values: np.ndarray) -> float:
    """Spread of zero-mean ``values`` robust to heavy tails (module docstring): the MAD, then a
    second moment clipped at 3 sigma and corrected for the clipping, iterated."""
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        return float("nan")
    square = values * values
    sigma = float(np.median(np.abs(values))) / 0.6745
    for _ in range(_ITERATIONS):
        if not sigma > 0:
            break
        kept = square[square <= (3.0 * sigma) ** 2]
        sigma = float(np.sqrt(kept.mean() / _TRUNCATED_VARIANCE_3))
    return sigma


def estimate_noise_sigma(
    frames: np.ndarray,
    flow: np.ndarray | None = None,
    *,
    margin: int = 4,
    stride: int = 2,
    max_residual_px: float = 0.25,
) -> float:
    """Per-pixel noise std (grey levels) of a sequence, from motion-compensated 4th temporal
    differences (module docstring).

    frames: ``(N, H, W)`` float32 (N >= 5). flow: ``(2, H, W)`` px / frame, the smooth flow
    whose rounding ``s`` is the shift (frame k+m sampled at ``x + m s``, the detector's
    coarse-to-fine shift), or None for no shift (then every pixel is used). Only pixels whose
    residual ``T flow - s`` is at most ``max_residual_px`` in each component (or, if that leaves
    fewer than a quarter of them, the quarter with the smallest residual) are used: the texture's
    leak into d4 goes as ``r^4``, 16 times less at 0.25 px than at 0.5 px.
    margin: px kept from the border. stride: every stride-th row and column (speed: at 2 a
    320 x 210 sequence of 24 frames still gives some 10^5 differences, a relative precision of
    ``1 / sqrt(2 n)``, 0.2 %).
    Raises ValueError when there are fewer than 5 frames or no sample.
    """
    frames = np.ascontiguousarray(frames, dtype=np.float32)
    if frames.ndim != 3 or frames.shape[0] < 5:
        raise ValueError(f"noise estimation needs (N >= 5, H, W) frames, got shape {frames.shape}")
    n_frames, height, width = frames.shape
    if flow is None:
        step = np.ones((height, width), dtype=np.int64)
        shift = np.zeros((2, height, width), dtype=np.int64)
        keep = np.ones((height, width), dtype=bool)
    else:
        flow = np.asarray(flow, dtype=np.float32)
        if flow.shape != (2, height, width) or not np.isfinite(flow).all():
            raise ValueError(
                f"flow must be finite of shape (2, {height}, {width}), got {flow.shape}"
            )
        # The frame step T (1, 2 or 3, as the sequence allows) whose motion T w lies nearest an
        # integer shift: a flow of 0.4 px / frame leaves 0.4 px per step at T = 1, 0.2 at T = 2.
        # Only every stride-th pixel is used, so only those are examined.
        sub = flow[:, ::stride, ::stride]
        steps = [t for t in (1, 2, 3) if n_frames >= 4 * t + 1]
        residuals = np.stack([np.abs(t * sub - np.rint(t * sub)).max(axis=0) for t in steps])
        best = np.argmin(residuals, axis=0)
        residual = np.take_along_axis(residuals, best[None], axis=0)[0]
        step = np.ones((height, width), dtype=np.int64)
        step[::stride, ::stride] = np.asarray(steps, dtype=np.int64)[best]
        shift = np.rint(step[None] * flow).astype(np.int64)
        # A uniform flow may leave too few pixels below the bound: then the quarter of the pixels
        # with the smallest residual.
        bound = max_residual_px
        if np.mean(residual <= bound) < 0.25:
            bound = float(np.quantile(residual, 0.25))
        keep = np.zeros((height, width), dtype=bool)
        keep[::stride, ::stride] = residual <= bound
    rows = len(range(margin, height - margin, stride))
    cols = len(range(margin, width - margin, stride))
    out = np.empty(max(n_frames * rows * cols, 1), dtype=np.float64)
    count = _d4_kernel(frames, step, shift, keep, int(margin), int(stride), out)
    if count == 0:
        raise ValueError("noise estimation found no pixel whose shifted samples stay in the frame")
    return robust_sigma(out[:count]) / D4_GAIN


def provisional_noise_sigma(frames: np.ndarray, *, margin: int = 4) -> float:
    """Upper bound of the noise std before any flow is known: the unshifted estimate (module
    docstring), on every fourth pixel of every fourth row."""
    return estimate_noise_sigma(frames, None, margin=margin, stride=4)
