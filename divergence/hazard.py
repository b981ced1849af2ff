"""Hazard levels and labels shared by the detector and the ground truth.

The paper (Sec. III) labels each image region "danger", "caution" or "safe". Both the detector and
the analytic ground truth label with the same rule, defined here once:

- A directional divergence D_phi (1 / frame) is the inverse of a time to contact,
  ``tau = 1 / D`` frames (Sec. II: ``D_phi f_perp = v_perp / Z``).
- The levels are set as distances at the known forward speed: an object closer than
  ``danger_distance_m`` at ``speed_m_per_frame`` has ``tau < danger_distance_m / speed`` frames.
  So ``D_danger = speed / danger_distance_m`` and ``D_caution = speed / caution_distance_m``.
  Nothing here is tuned on a scene: the levels are geometry and speed.
- The hazard score of a pixel is ``max_phi |D_phi|`` over the directions that carry information.
  Any clearly nonzero D_phi means something near (Sec. II, the Z_min bound), whichever its sign,
  and an object on a collision course gives a positive D_phi for some phi.
- Pixels without information in any direction are ``NO_INFORMATION``: distinct in the result,
  drawn as safe (black) in the paper's colours.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numba
import numpy as np


class Hazard(IntEnum):
    """Hazard label codes (``uint8``), ordered by severity."""

    NO_INFORMATION = 0
    SAFE = 1
    CAUTION = 2
    DANGER = 3


# The paper's colours: white danger, grey caution, black safe (and black for no information).
HAZARD_GREY_LEVELS: dict[Hazard, int] = {
    Hazard.NO_INFORMATION: 0,
    Hazard.SAFE: 0,
    Hazard.CAUTION: 128,
    Hazard.DANGER: 255,
}


@dataclass(frozen=True)
class HazardLevels:
    """Time-to-contact levels, as distances at the known forward speed."""

    danger_distance_m: float = 0.5  # [m] closer than this at the forward speed: danger
    caution_distance_m: float = 1.0  # [m] closer than this: caution

    def __post_init__(self) -> None:
        for name in ("danger_distance_m", "caution_distance_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(
                    f"{name} must be a positive finite distance in metres, got {value!r}"
                )
        if self.caution_distance_m < self.danger_distance_m:
            raise ValueError(
                "caution_distance_m must be at least danger_distance_m, got "
                f"caution {self.caution_distance_m!r} m < danger {self.danger_distance_m!r} m"
            )

    def tau_frames(self, speed_m_per_frame: float) -> tuple[float, float]:
        """(tau_danger_frames, tau_caution_frames) at the given forward speed."""
        speed = _check_speed(speed_m_per_frame)
        return self.danger_distance_m / speed, self.caution_distance_m / speed

    def thresholds_per_frame(self, speed_m_per_frame: float) -> tuple[float, float]:
        """(D_danger, D_caution) in 1 / frame: ``speed / distance``."""
        tau_danger, tau_caution = self.tau_frames(speed_m_per_frame)
        return 1.0 / tau_danger, 1.0 / tau_caution


def _check_speed(speed_m_per_frame: float) -> float:
    speed = float(speed_m_per_frame)
    if not np.isfinite(speed) or speed <= 0:
        raise ValueError(
            f"speed_m_per_frame must be a positive finite speed in metres per frame, got {speed!r}"
        )
    return speed


def hazard_score(divergence: np.ndarray, informative: np.ndarray | None = None) -> np.ndarray:
    """``max_phi |D_phi|`` over informative directions; NaN where no direction is informative.

    divergence: ``(n_phi, H, W)`` in 1 / frame. informative: boolean mask of the same shape
    (default: every finite value).
    """
    d = np.ascontiguousarray(divergence, dtype=np.float64)
    if d.ndim != 3:
        raise ValueError(f"divergence must have shape (n_phi, H, W), got shape {d.shape}")
    if informative is None:
        ok = np.ones(d.shape, dtype=bool)
    else:
        ok = np.ascontiguousarray(informative, dtype=bool)
        if ok.shape != d.shape:
            raise ValueError(
                f"informative mask must have the divergence's shape {d.shape}, got {ok.shape}"
            )
    score = np.empty(d.shape[1:])
    _score_kernel(d.reshape(d.shape[0], -1), ok.reshape(d.shape[0], -1), score.reshape(-1))
    return score


@numba.njit(cache=True, nogil=True)
def _score_kernel(d, ok, score):
    # max |D| over the directions that are informative and finite; NaN where there is none.
    # Planes (n_phi, P): branch-free loops over the pixels (they vectorise).
    n_phi, size = d.shape
    for p in range(size):
        score[p] = -1.0
    for j in range(n_phi):
        dj = d[j]
        oj = ok[j]
        for p in range(size):
            v = abs(dj[p])
            better = oj[p] & (v < np.inf) & (v > score[p])  # NaN compares False
            score[p] = v if better else score[p]
    for p in range(size):
        score[p] = score[p] if score[p] >= 0.0 else np.nan


def label_hazard(
    divergence: np.ndarray,
    *,
    speed_m_per_frame: float,
    levels: HazardLevels = HazardLevels(),
    informative: np.ndarray | None = None,
) -> np.ndarray:
    """Hazard labels ``(H, W)`` uint8 from a directional divergence stack ``(n_phi, H, W)``.

    danger where the score reaches ``D_danger``, caution where it reaches ``D_caution``, safe
    elsewhere; NO_INFORMATION where no direction carries information.
    """
    d_danger, d_caution = levels.thresholds_per_frame(speed_m_per_frame)
    score = hazard_score(divergence, informative)
    labels = np.full(score.shape, Hazard.SAFE, dtype=np.uint8)
    labels[score >= d_caution] = Hazard.CAUTION
    labels[score >= d_danger] = Hazard.DANGER
    labels[np.isnan(score)] = Hazard.NO_INFORMATION
    return labels


def hazard_image(labels: np.ndarray) -> np.ndarray:
    """The paper's picture of a hazard map: uint8 grey, white danger, grey caution, black safe."""
    labels = np.asarray(labels)
    lut = np.zeros(256, dtype=np.uint8)
    for code, grey in HAZARD_GREY_LEVELS.items():
        lut[int(code)] = grey
    if labels.dtype != np.uint8 or labels.max(initial=0) > max(Hazard):
        raise ValueError(f"labels must be uint8 Hazard codes 0..{int(max(Hazard))}")
    return lut[labels]
