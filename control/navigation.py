"""The paper's navigation rule (Sec. III): steer towards the least hazardous section of the map.

The camera moves straight ahead a short distance while capturing frames; the detector makes a
hazard map; the map is cut by a 3 x 3 grid; each section's hazard index is
``(danger pixels) + 0.1 (caution pixels)``; the heading turns toward the centre of the section with
the lowest index. Only left-right changes are allowed (yaw), so what is really chosen is a column.

Ties are broken towards going straight: among the sections with the lowest index, the one whose
centre is nearest the image centre horizontally wins (then vertically); a remaining left/right tie
goes to the left (the lower column), so the rule is deterministic.

Sign convention: a yaw change is positive to the LEFT (counter-clockwise seen from above, about
world +z for a camera whose y axis points down). A section left of the principal point
(u < cx) gives a positive turn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from divergence.hazard import choose_section, grid_hazard_indices, section_edges

__all__ = ["NavigationParams", "choose_section", "hazard_indices", "heading_change_rad", "yawed"]


@dataclass(frozen=True)
class NavigationParams:
    """The rule's parameters; defaults follow the paper where it gives them."""

    step_length_m: float = 0.05  # [m] straight-ahead travel per step while capturing
    frames_per_step: int = 12  # [frames] captured per step (the detector needs at least 3)
    grid_rows: int = 3  # sections vertically (the paper: 3 x 3)
    grid_cols: int = 3  # sections horizontally
    caution_weight: float = (
        0.1  # hazard index = danger + caution_weight * caution (the paper: 1/10)
    )
    max_turn_rad: float = np.deg2rad(30.0)  # [rad] largest heading change of one step

    def __post_init__(self) -> None:
        if not (np.isfinite(self.step_length_m) and self.step_length_m > 0):
            raise ValueError(f"step_length_m must be positive, got {self.step_length_m!r}")
        if self.frames_per_step < 3:
            raise ValueError(f"frames_per_step must be at least 3, got {self.frames_per_step!r}")
        if self.grid_rows < 1 or self.grid_cols < 1:
            raise ValueError(
                f"grid must be at least 1 x 1, got {self.grid_rows} x {self.grid_cols}"
            )
        if not (np.isfinite(self.caution_weight) and self.caution_weight >= 0):
            raise ValueError(f"caution_weight must be >= 0, got {self.caution_weight!r}")
        if not (np.isfinite(self.max_turn_rad) and self.max_turn_rad > 0):
            raise ValueError(f"max_turn_rad must be positive, got {self.max_turn_rad!r}")

    @property
    def speed_m_per_frame(self) -> float:
        """Forward speed while capturing: the step length over the frame intervals of a step."""
        return self.step_length_m / (self.frames_per_step - 1)


def hazard_indices(labels: np.ndarray, params: NavigationParams = NavigationParams()) -> np.ndarray:
    """Hazard index of each grid section, ``(grid_rows, grid_cols)``: danger + weight * caution
    (the rule's one home is :func:`divergence.hazard.grid_hazard_indices`)."""
    return grid_hazard_indices(
        labels, rows=params.grid_rows, cols=params.grid_cols, caution_weight=params.caution_weight
    )


def heading_change_rad(
    labels: np.ndarray, camera_matrix: np.ndarray, params: NavigationParams = NavigationParams()
) -> tuple[float, tuple[int, int], np.ndarray]:
    """The yaw change (rad, positive left) toward the chosen section's centre, clipped to max_turn.

    Returns (yaw change, chosen (row, col), hazard indices).
    """
    indices = hazard_indices(labels, params)
    row, col = choose_section(indices)
    cols = section_edges(np.asarray(labels).shape[1], params.grid_cols)
    u_centre = (cols[col] + cols[col + 1] - 1) / 2.0  # pixel-centre convention
    k = np.asarray(camera_matrix, dtype=float)
    yaw = -float(np.arctan2(u_centre - k[0, 2], k[0, 0]))
    return float(np.clip(yaw, -params.max_turn_rad, params.max_turn_rad)), (row, col), indices


def yawed(world_T_camera: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The camera pose turned by ``yaw_rad`` about world +z at its own position (positive left)."""
    pose = np.array(world_T_camera, dtype=float)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"world_T_camera must be a finite (4, 4) pose, got shape {pose.shape}")
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    turned = pose.copy()
    turned[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ pose[:3, :3]
    return turned
