"""Scoring a hazard map: the figures of merit every experiment reports.

Masks come from the caller (the experiments derive them from the simulator's segmentation and the
analytic ground truth); this module only counts. Labels are :class:`divergence.hazard.Hazard`
codes. "Flagged" means danger or caution. A pixel without information counts as safe, as the
paper's maps draw it.
"""

from __future__ import annotations

import cv2
import numpy as np

from divergence.hazard import Hazard

LABEL_NAMES: dict[str, tuple[Hazard, ...]] = {
    "danger": (Hazard.DANGER,),
    "caution": (Hazard.CAUTION,),
    "safe": (Hazard.SAFE, Hazard.NO_INFORMATION),
}


def _fraction(selected: np.ndarray, within: np.ndarray) -> float | None:
    """Fraction of ``within`` pixels that are ``selected``; None when ``within`` is empty."""
    n = int(within.sum())
    if n == 0:
        return None
    return float((selected & within).sum()) / n


def interior(mask: np.ndarray, margin_px: int) -> np.ndarray:
    """The pixels of ``mask`` at least ``margin_px`` from any pixel outside it: its interior.

    Parameters
    ----------
    mask : ndarray of bool, shape (H, W)
        A region, e.g. the pixels that see the obstacle in every frame used.
    margin_px : int
        The distance [px] kept from the region's boundary: a pixel stays when the disc of this
        radius about it lies in ``mask``. The image border is not a boundary (what lies beyond
        it is unknown, not another region).

    Returns
    -------
    ndarray of bool, shape (H, W)

    Examples
    --------
    >>> import numpy as np
    >>> square = np.zeros((9, 9), bool)
    >>> square[1:8, 1:8] = True
    >>> interior(square, 2).astype(int)[4]
    array([0, 0, 0, 1, 1, 1, 0, 0, 0])
    """
    if margin_px < 0:
        raise ValueError(f"margin_px must be at least 0, got {margin_px}")
    size = 2 * int(margin_px) + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    return cv2.erode(np.asarray(mask).astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE) > 0


def _check_mask(name: str, mask: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != shape or mask.dtype != bool:
        raise ValueError(
            f"{name} must be a boolean mask of shape {shape}, got dtype {mask.dtype} and shape "
            f"{mask.shape}"
        )
    return mask


def agreement(labels: np.ndarray, reference: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Per-label precision and recall of ``labels`` against ``reference`` labels.

    Pixels where the reference has no information, or outside ``valid``, are not counted.
    Returns ``{name: {"precision": p, "recall": r, "support": n}}`` for danger, caution, safe;
    a precision or recall with an empty denominator is None.
    """
    labels = np.asarray(labels)
    reference = np.asarray(reference)
    if labels.shape != reference.shape:
        raise ValueError(
            "labels and reference must have the same shape, got "
            f"{labels.shape} and {reference.shape}"
        )
    counted = reference != Hazard.NO_INFORMATION
    valid = _check_mask("valid", valid, labels.shape)
    if valid is not None:
        counted &= valid
    result = {}
    for name, codes in LABEL_NAMES.items():
        predicted = np.isin(labels, codes)
        actual = np.isin(reference, codes)
        result[name] = {
            "precision": _fraction(actual, predicted & counted),
            "recall": _fraction(predicted, actual & counted),
            "support": int((actual & counted).sum()),
        }
    return result


def score_hazard_map(
    labels: np.ndarray,
    *,
    obstacle_interior: np.ndarray,
    background_interior: np.ndarray,
    boundary_band: np.ndarray,
    reference: np.ndarray | None = None,
    valid: np.ndarray | None = None,
) -> dict:
    """The hazard-map figures of docs/design.md §6, as fractions in [0, 1] (None where undefined).

    labels: ``(H, W)`` Hazard codes. obstacle_interior / background_interior: obstacle and
    background pixels away from any boundary. boundary_band: pixels near a depth (flow)
    discontinuity. reference: ground-truth labels for the per-label agreement.

    Returns danger_fraction and caution_fraction (of all image pixels), obstacle_danger_recall,
    background_danger_rate, boundary_flag_rate, interior_flag_rate (flagged = danger or caution;
    interior = not in the band), interior_danger_rate, and agreement_with_ground_truth.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise ValueError(f"labels must be an (H, W) array, got shape {labels.shape}")
    shape = labels.shape
    obstacle_interior = _check_mask("obstacle_interior", obstacle_interior, shape)
    background_interior = _check_mask("background_interior", background_interior, shape)
    boundary_band = _check_mask("boundary_band", boundary_band, shape)
    everywhere = np.ones(shape, dtype=bool)
    danger = labels == Hazard.DANGER
    caution = labels == Hazard.CAUTION
    flagged = danger | caution
    interior = ~boundary_band
    scores = {
        "danger_fraction": _fraction(danger, everywhere),
        "caution_fraction": _fraction(caution, everywhere),
        "obstacle_danger_recall": _fraction(danger, obstacle_interior),
        "background_danger_rate": _fraction(danger, background_interior),
        "boundary_flag_rate": _fraction(flagged, boundary_band),
        "interior_flag_rate": _fraction(flagged, interior),
        "interior_danger_rate": _fraction(danger, interior),
    }
    if reference is not None:
        scores["agreement_with_ground_truth"] = agreement(labels, reference, valid)
    return scores
