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
- Where the speed is not known but the frame rate is (a video), the levels are set as times to
  contact instead (:class:`TimeToContactLevels`): ``D_danger = 1 / (fps danger_ttc_s)``. A time
  T s at ``fps`` is the distance T m at the notional speed 1 m/s, i.e. ``1 / fps`` m / frame, so
  both forms go through the same rule (:meth:`TimeToContactLevels.as_distance_levels`).
- The navigation rule (Sec. III), stated here once because both the streaming command
  (``divergence``) and the closed loop (``control.navigation``) use it: the map is cut by a 3 x 3
  grid (:func:`section_edges`), each section's hazard index is ``danger + 0.1 caution`` pixels
  (:func:`grid_hazard_indices`), and the section with the lowest index is chosen, ties to the
  centre, then to the left (:func:`choose_section`).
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


@dataclass(frozen=True)
class TimeToContactLevels:
    """Time-to-contact levels in seconds, for sequences with a known frame rate but no speed.

    Defaults: danger within 1 s, caution within 2 s (a reaction budget, not tuned on a scene).
    """

    danger_ttc_s: float = 1.0  # [s] contact sooner than this: danger
    caution_ttc_s: float = 2.0  # [s] contact sooner than this: caution

    def __post_init__(self) -> None:
        for name in ("danger_ttc_s", "caution_ttc_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive finite time in seconds, got {value!r}")
        if self.caution_ttc_s < self.danger_ttc_s:
            raise ValueError(
                "caution_ttc_s must be at least danger_ttc_s, got "
                f"caution {self.caution_ttc_s!r} s < danger {self.danger_ttc_s!r} s"
            )

    def as_distance_levels(self, fps: float) -> tuple[HazardLevels, float]:
        """(HazardLevels, speed_m_per_frame) giving the same labels: T s is T m at 1 m/s."""
        rate = _check_fps(fps)
        return (
            HazardLevels(
                danger_distance_m=self.danger_ttc_s, caution_distance_m=self.caution_ttc_s
            ),
            1.0 / rate,
        )

    def thresholds_per_frame(self, fps: float) -> tuple[float, float]:
        """(D_danger, D_caution) in 1 / frame, ``1 / (fps T)``, as the label rule computes them."""
        levels, speed = self.as_distance_levels(fps)
        return levels.thresholds_per_frame(speed)


def _check_fps(fps: float) -> float:
    try:
        rate = float(fps)
    except (TypeError, ValueError):
        rate = float("nan")
    if not np.isfinite(rate) or rate <= 0:
        raise ValueError(
            f"fps must be a positive finite frame rate in frames per second, got {fps!r}"
        )
    return rate


def time_to_contact_s(divergence: np.ndarray, informative: np.ndarray, fps: float) -> np.ndarray:
    """Per-pixel time to contact ``(H, W)`` in seconds, ``1 / (fps max_phi D_phi)``.

    The largest D over the informative directions with D > 0 (the soonest contact any direction
    reports); NaN where no informative direction has a positive D (receding, or no information).
    ``divergence``, ``informative``: ``(n_phi, H, W)``, D in 1 / frame.
    """
    rate = _check_fps(fps)
    d = np.asarray(divergence, dtype=np.float64)
    ok = np.asarray(informative, dtype=bool)
    if d.ndim != 3 or ok.shape != d.shape:
        raise ValueError(
            f"divergence and informative must both be (n_phi, H, W), got {d.shape} and {ok.shape}"
        )
    with np.errstate(invalid="ignore"):
        usable = ok & (d > 0)
    best = np.where(usable, d, 0.0).max(axis=0)
    with np.errstate(divide="ignore"):
        return np.where(best > 0, 1.0 / (rate * best), np.nan)


def section_edges(n: int, sections: int) -> np.ndarray:
    """Pixel edges ``(sections + 1,)`` of ``sections`` near-equal sections of ``n`` pixels."""
    return np.linspace(0, n, sections + 1).round().astype(int)


def grid_hazard_indices(
    labels: np.ndarray, *, rows: int = 3, cols: int = 3, caution_weight: float = 0.1
) -> np.ndarray:
    """Hazard index of each grid section, ``(rows, cols)``: danger + caution_weight * caution
    pixels of the ``(H, W)`` label map (the paper's rule, module docstring)."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be an (H, W) hazard map, got shape {labels.shape}")
    h, w = labels.shape
    if h < rows or w < cols:
        raise ValueError(f"a {h} x {w} map cannot be cut into {rows} x {cols}")
    r_edges, c_edges = section_edges(h, rows), section_edges(w, cols)
    index = np.zeros((rows, cols))
    for i in range(rows):
        for j in range(cols):
            section = labels[r_edges[i] : r_edges[i + 1], c_edges[j] : c_edges[j + 1]]
            danger = np.count_nonzero(section == Hazard.DANGER)
            caution = np.count_nonzero(section == Hazard.CAUTION)
            index[i, j] = danger + caution_weight * caution
    return index


def choose_section(indices: np.ndarray) -> tuple[int, int]:
    """(row, col) of the lowest index; ties go to the centre, then to the left (module docs)."""
    indices = np.asarray(indices, dtype=float)
    if indices.ndim != 2 or indices.size == 0 or not np.isfinite(indices).all():
        raise ValueError(f"indices must be a finite 2-D array, got {indices!r}")
    n_rows, n_cols = indices.shape
    best = indices.min()
    candidates = [(r, c) for r in range(n_rows) for c in range(n_cols) if indices[r, c] == best]
    centre_r, centre_c = (n_rows - 1) / 2, (n_cols - 1) / 2
    return min(
        candidates, key=lambda rc: (abs(rc[1] - centre_c), abs(rc[0] - centre_r), rc[1], rc[0])
    )


def region_time_to_contact_s(
    ttc_s: np.ndarray, labels: np.ndarray, *, rows: int = 3, cols: int = 3
) -> np.ndarray:
    """Per grid section ``(rows, cols)``: the time to contact (s) of its most dangerous part.

    The most dangerous part is the section's pixels of its highest label (danger, else caution,
    else safe); the section's time is their median TTC (a median, so that one noisy pixel does
    not speak for the section). NaN where that part has no finite TTC, or no pixel carries
    information.
    """
    ttc_s = np.asarray(ttc_s, dtype=np.float64)
    labels = np.asarray(labels)
    if ttc_s.shape != labels.shape or labels.ndim != 2:
        raise ValueError(
            f"ttc_s and labels must both be (H, W), got {ttc_s.shape} and {labels.shape}"
        )
    h, w = labels.shape
    r_edges, c_edges = section_edges(h, rows), section_edges(w, cols)
    out = np.full((rows, cols), np.nan)
    for i in range(rows):
        for j in range(cols):
            lab = labels[r_edges[i] : r_edges[i + 1], c_edges[j] : c_edges[j + 1]]
            ttc = ttc_s[r_edges[i] : r_edges[i + 1], c_edges[j] : c_edges[j + 1]]
            top = int(lab.max(initial=0))
            if top <= Hazard.NO_INFORMATION:
                continue
            part = ttc[(lab == top) & np.isfinite(ttc)]
            if part.size:
                out[i, j] = float(np.median(part))
    return out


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
