"""Contacts and clearance between the robot and the obstacles, per frame (PyBullet).

Every link of the arm with a collision shape, and the camera housing box, is checked against every
obstacle body with ``getClosestPoints``, which measures geometry as it is posed (no simulation
step is needed: joints set with ``resetJointState`` are enough). A pair is in contact when their
signed distance is <= ``contact_margin_m`` (0: touching or penetrating). The clearance of a frame
is the smallest signed distance over all pairs (negative: penetration depth), searched out to
``clearance_search_m``; beyond that the clearance is reported as ``inf``.

The background wall is not an obstacle here (it is far away and not what the gap run must avoid);
pass it in ``obstacle_body_ids`` to check it too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from robots.arm import PyBulletArm


@dataclass(frozen=True)
class ContactSettings:
    """How near counts as contact, and how far to look for the clearance."""

    contact_margin_m: float = 0.0  # [m] a pair closer than this is a contact
    clearance_search_m: float = 1.0  # [m] clearances larger than this are reported as inf

    def __post_init__(self) -> None:
        if not np.isfinite(self.contact_margin_m) or self.contact_margin_m < 0:
            raise ValueError(
                f"contact_margin_m must be a finite distance >= 0 m, got {self.contact_margin_m!r}"
            )
        if not np.isfinite(self.clearance_search_m) or self.clearance_search_m <= 0:
            raise ValueError(
                f"clearance_search_m must be a finite distance > 0 m, got "
                f"{self.clearance_search_m!r}"
            )
        if self.clearance_search_m < self.contact_margin_m:
            raise ValueError(
                f"clearance_search_m ({self.clearance_search_m!r} m) must be at least "
                f"contact_margin_m ({self.contact_margin_m!r} m)"
            )


@dataclass(frozen=True)
class ContactReport:
    """Contacts of one robot configuration with the obstacles."""

    pairs: tuple[tuple[str, int], ...]  # (robot link name, obstacle body id) in contact
    min_clearance_m: float  # [m] smallest signed distance robot-obstacle (inf if none in range)

    @property
    def count(self) -> int:
        """Number of (robot link, obstacle) pairs in contact."""
        return len(self.pairs)


def _robot_parts(arm: PyBulletArm) -> list[tuple[str, int, int]]:
    parts = []
    for link in arm.link_indices:
        if link == -1:
            name = p.getBodyInfo(arm.body_id, physicsClientId=arm.client_id)[0].decode()
        else:
            info = p.getJointInfo(arm.body_id, link, physicsClientId=arm.client_id)
            name = info[12].decode()
        parts.append((name, arm.body_id, link))
    parts.append(("camera_housing", arm.housing_body_id, -1))
    return parts


def check_contacts(
    arm: PyBulletArm,
    obstacle_body_ids: tuple[int, ...],
    *,
    settings: ContactSettings | None = None,
) -> ContactReport:
    """Contacts and clearance of the arm as it is currently posed in its PyBullet client."""
    settings = ContactSettings() if settings is None else settings
    pairs: list[tuple[str, int]] = []
    clearance = np.inf
    for name, body, link in _robot_parts(arm):
        for obstacle in obstacle_body_ids:
            points = p.getClosestPoints(
                bodyA=body,
                bodyB=obstacle,
                distance=settings.clearance_search_m,
                linkIndexA=link,
                physicsClientId=arm.client_id,
            )
            if not points:
                continue
            distance = min(point[8] for point in points)
            clearance = min(clearance, distance)
            if distance <= settings.contact_margin_m:
                pairs.append((name, obstacle))
    return ContactReport(pairs=tuple(pairs), min_clearance_m=float(clearance))
