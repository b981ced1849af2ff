"""The result both detectors return: :func:`divergence.detector.detect` and
:func:`divergence.baseline.detect_dis`.

A module of its own so that code which only reads results (scoring, the experiments, the streaming
detector) needs neither detector.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Detection"]


@dataclass(frozen=True)
class Detection:
    """Detector output; the DIS baseline returns the same layout.

    divergence: ``(n_phi, H, W)`` D_phi in 1 / frame (NaN where it could not be fitted).
    stderr: ``(n_phi, H, W)`` its standard error, 1 / frame.
    informative: ``(n_phi, H, W)`` bool, the value decides its hazard level (the detector's module
    docstring).
    labels: ``(H, W)`` uint8 :class:`divergence.hazard.Hazard` codes, NO_INFORMATION kept distinct.
    phis: ``(n_phi,)`` radians. thresholds: name -> (value, unit) of every derived threshold.
    frames_used: number of frames at which D was measured, the frames over which a ground truth
    must be accumulated: the detector's :func:`divergence.detector.central_frames`, DIS's first
    frame of each pair.
    """

    divergence: np.ndarray
    stderr: np.ndarray
    informative: np.ndarray
    labels: np.ndarray
    phis: np.ndarray
    thresholds: dict[str, tuple[float, str]] = field(default_factory=dict)
    frames_used: int = 0
