"""Dense-flow baseline: OpenCV DIS optical flow, then the directional divergence of the flow.

What a user would reach for today (docs/design.md §4, last paragraph), kept so every claim about
the detector is a comparison on the same frames:

1. DIS optical flow (``cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST``) between consecutive frames
   k -> k+1, k = 0 .. N-2, on uint8 frames (DIS needs 8 bits; float frames are rounded and
   clipped to 0..255). Flow ``(2, H, W)`` in px / frame at the pixels of frame k.
2. Accumulation: the mean flow over the pairs; D_phi of the mean flow from its Jacobian
   ``J = d(u, v) / d(x, y)`` (derivative-of-Gaussian, ``derivative_sigma_px``):
   ``D_phi = e^T J e = cos^2 phi u_x + sin^2 phi v_y + sin phi cos phi (u_y + v_x)`` (the paper's
   formula, Sec. II), for the detector's phis. The mean over pairs of the divergence at each pair's
   first frame is what the ground truth accumulates (divergence is linear in the flow).
3. Standard error: from the two halves of the pairs, ``|D_A - D_B| / 2`` (D_A, D_B: D of the mean
   flow of the first and second half), a one-degree-of-freedom estimate of the error of the mean
   that costs two Jacobians, so the baseline's time is DIS's.
4. Information and labels: the detector's rule
   (``|D| >= z stderr`` or ``|D| + z stderr < D_caution``)
   and :func:`divergence.hazard.label_hazard`, so the two are labelled alike.

The returned :class:`divergence.detection.Detection` has the detector's layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from divergence import _filters
from divergence.detection import Detection
from divergence.detector import check_frames, check_intrinsics
from divergence.hazard import HazardLevels, label_hazard

__all__ = ["BaselineParams", "detect_dis", "dis_flows"]

_DEFAULT_LEVELS = HazardLevels()


@dataclass(frozen=True)
class BaselineParams:
    """Baseline tunables."""

    n_directions: int = 4  # [-] principal directions j pi / n over [0, pi), as the detector
    derivative_sigma_px: float = (
        3.0  # [px] Gaussian scale of the flow's Jacobian (DIS patches 8 px)
    )
    significance: float = 3.0  # [standard errors] z of the information test, as the detector

    def __post_init__(self) -> None:
        if not isinstance(self.n_directions, int | np.integer) or self.n_directions < 2:
            raise ValueError(f"n_directions must be an integer >= 2, got {self.n_directions!r}")
        for name in ("derivative_sigma_px", "significance"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be positive and finite, got {value!r}")

    @property
    def phis(self) -> np.ndarray:
        """Principal directions ``(n_directions,)`` in radians."""
        return np.arange(self.n_directions) * (np.pi / self.n_directions)


def _to_uint8(stack: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(stack), 0, 255).astype(np.uint8)


def dis_flows(frames: np.ndarray) -> np.ndarray:
    """DIS ultrafast flows between consecutive frames: ``(N-1, 2, H, W)`` px / frame, [.., 0] = u.

    frames: ``(N, H, W)`` grey levels 0..255 (uint8 or float, rounded to uint8).
    """
    stack = _to_uint8(check_frames(frames))
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    out = np.empty((stack.shape[0] - 1, 2, *stack.shape[1:]), dtype=np.float32)
    for k in range(stack.shape[0] - 1):
        flow = dis.calc(stack[k], stack[k + 1], None)
        out[k, 0] = flow[..., 0]
        out[k, 1] = flow[..., 1]
    return out


def _directional_divergence(flow: np.ndarray, phis: np.ndarray, sigma_px: float) -> np.ndarray:
    """D_phi ``(n_phi, H, W)`` of one flow ``(2, H, W)`` (paper Sec. II formula)."""
    ux, uy = _filters.gradients(np.ascontiguousarray(flow[0]), sigma_px)
    vx, vy = _filters.gradients(np.ascontiguousarray(flow[1]), sigma_px)
    c = np.cos(phis)[:, None, None]
    s = np.sin(phis)[:, None, None]
    return (c * c * ux + s * s * vy + s * c * (uy + vx)).astype(np.float64)


def detect_dis(
    frames: np.ndarray,
    intrinsics: object,
    *,
    speed_m_per_frame: float,
    params: BaselineParams = BaselineParams(),
    levels: HazardLevels = _DEFAULT_LEVELS,
) -> Detection:
    """The DIS baseline on the same input as :func:`divergence.detector.detect`.

    Parameters
    ----------
    frames, intrinsics, speed_m_per_frame, levels
        As for :func:`divergence.detector.detect`; float frames are rounded and clipped to uint8
        for DIS.
    params : BaselineParams
        The baseline's tunables.

    Returns
    -------
    divergence.detection.Detection
        D_phi ``(n_phi, H, W)`` [1 / frame] of the mean DIS flow over the N - 1 frame pairs, its
        split-half standard error, where it is informative, and the hazard labels ``(H, W)``.

    Raises
    ------
    ValueError
        On bad input (shape, type, non-finite values, K not matching the frames).

    Examples
    --------
    Eight frames of a still texture: no flow, so D_phi is exactly zero and nothing is a hazard.

    >>> import numpy as np
    >>> still = np.random.default_rng(0).integers(0, 256, (96, 128), dtype=np.uint8)
    >>> k_matrix = np.array([[240.0, 0, 63.5], [0, 240.0, 47.5], [0, 0, 1]])
    >>> found = detect_dis(np.stack([still] * 8), k_matrix, speed_m_per_frame=0.003)
    >>> found.divergence.shape, float(np.abs(found.divergence).max())
    ((4, 96, 128), 0.0)
    >>> from divergence.hazard import Hazard
    >>> bool((found.labels == Hazard.SAFE).all())
    True
    """
    if not isinstance(params, BaselineParams):
        raise ValueError(f"params must be a BaselineParams, got {type(params).__name__}")
    stack = check_frames(frames)
    _, height, width = stack.shape
    check_intrinsics(intrinsics, height, width)
    d_danger, d_caution = levels.thresholds_per_frame(speed_m_per_frame)
    phis = params.phis

    flows = dis_flows(stack)
    n_pairs = flows.shape[0]
    # D is linear in the flow, so D of the mean flow is the mean of the per-pair D. The standard
    # error comes from the two halves of the pairs: var(mean) ~ (D_A - D_B)^2 / 4 (one degree of
    # freedom; two Jacobians instead of one per pair keep the baseline as cheap as DIS itself).
    first = max(1, n_pairs // 2)
    d_a = _directional_divergence(flows[:first].mean(axis=0), phis, params.derivative_sigma_px)
    d_b = _directional_divergence(flows[first:].mean(axis=0), phis, params.derivative_sigma_px)
    divergence = (first * d_a + (n_pairs - first) * d_b) / n_pairs
    stderr = np.abs(d_a - d_b) / 2.0
    z = params.significance
    informative = (np.abs(divergence) >= z * stderr) | (np.abs(divergence) + z * stderr < d_caution)
    labels = label_hazard(
        divergence, speed_m_per_frame=speed_m_per_frame, levels=levels, informative=informative
    )
    tau_danger, tau_caution = levels.tau_frames(speed_m_per_frame)
    thresholds = {
        "divergence_danger": (d_danger, "1 / frame"),
        "divergence_caution": (d_caution, "1 / frame"),
        "tau_danger": (tau_danger, "frames"),
        "tau_caution": (tau_caution, "frames"),
        "significance": (z, "standard errors"),
        "derivative_sigma": (params.derivative_sigma_px, "px"),
    }
    return Detection(
        divergence=divergence,
        stderr=stderr,
        informative=informative,
        labels=labels,
        phis=phis.copy(),
        thresholds=thresholds,
        frames_used=n_pairs,  # measured at the first frame of each pair: 0 .. N-2
    )
