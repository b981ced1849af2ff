"""The paper's theory (Sec. II) holding numerically: D_phi maps beside their analytic values.

Writes ``<out>/theory.png`` and ``<out>/metrics.json`` (default ``results/theory/``). No simulator:
analytic planes seen by a pinhole camera with the paper's 30 x 20 degree field of view.

Rows of the figure, each at phi = 0 and phi = pi/2, computed by :mod:`divergence.ground_truth`
beside the value the theory predicts:

- pan (perspective): the residual's closed form (docs/design.md §3 item 1), below 2 |omega| r / f;
- pan and roll (spherical), roll (perspective): exactly zero (the paper's ``D_phi f_rot = 0``);
- pan, the perspective flow reprojected onto the sphere
  (:func:`divergence.ground_truth.spherical_divergence_of_flow`, finite differences): zero to
  second order, the reprojection that removes the perspective residual from a measured flow;
- approach towards a slanted plane (spherical): the paper's ``v_perp / Z`` plus its tan(beta) term
  for the parallel part of the translation at every pixel; (perspective): the same paper value, so
  the row shows how far the perspective image departs from the image sphere at 30 x 20 degrees;
- parallel translation past the slanted plane (spherical): the paper's tan(beta) formula at every
  pixel; (perspective): the paper's value on the optical axis, which holds at every pixel because
  the translational flow of a plane is affine in the image.

metrics.json holds the settings, the maximum residual of each row, the perspective rotation
residual against its bound, an independent check of the field against moved 3D points, and the
paper's Z_min bound on seeded random scenes.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from divergence import _analytic as analytic
from divergence import ground_truth as gt
from divergence.files import write_atomically


@dataclass(frozen=True)
class Settings:
    width_px: int = 240  # [px] image columns: 30 deg horizontal field of view ...
    height_px: int = 160  # [px] image rows: ... and 20 deg vertical, as in the paper's camera
    focal_px: float = 448.0  # [px] 120 / tan(15 deg)
    plane_distance_m: float = 1.0  # [m] the plane crosses the optical axis here
    plane_slant_rad: float = 0.7  # [rad] 40 deg between the plane's normal and the optical axis
    plane_tilt_rad: float = 0.5  # [rad] direction of that tilt in the image, from +x towards +y
    rotation_rad_per_frame: float = 0.01  # [rad / frame] pan and roll rates
    speed_m_per_frame: float = 0.01  # [m / frame] approach and parallel speeds
    bound_scenes: int = 400  # [1] random smooth scenes for the Z_min bound
    seed: int = 0  # [1] the random scenes' generator seed


PHIS = (0.0, np.pi / 2)


def camera_matrix(s: Settings) -> np.ndarray:
    return np.array(
        [
            [s.focal_px, 0.0, (s.width_px - 1) / 2.0],
            [0.0, s.focal_px, (s.height_px - 1) / 2.0],
            [0.0, 0.0, 1.0],
        ]
    )


def slanted_plane(s: Settings) -> np.ndarray:
    """Plane vector q (q . P = 1); its normal points away from the camera."""
    b, a = s.plane_slant_rad, s.plane_tilt_rad
    normal = np.array([np.sin(b) * np.cos(a), np.sin(b) * np.sin(a), np.cos(b)])
    return analytic.plane_through(normal, [0.0, 0.0, s.plane_distance_m])


def paper_map(
    q: np.ndarray, k: np.ndarray, shape: tuple[int, int], linear: np.ndarray
) -> np.ndarray:
    """The paper's D_phi (perp + par terms) on the image sphere at every pixel: (2, H, W)."""
    frames = gt.tangent_frames(k, shape)
    out = np.empty((len(PHIS), *shape))
    for row in range(shape[0]):
        for col in range(shape[1]):
            e_x, e_y, ray = frames[:, :, row, col]
            out[:, row, col] = analytic.paper_divergence(q, ray, e_x, e_y, linear, np.array(PHIS))
    return out


def rows(s: Settings) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(title, computed (2, H, W), analytic (2, H, W)) for every row of the figure."""
    k = camera_matrix(s)
    shape = (s.height_px, s.width_px)
    q = slanted_plane(s)
    depth = analytic.plane_depth(q, k, shape)
    zero = np.zeros(3)
    pan = np.array([0.0, s.rotation_rad_per_frame, 0.0])
    roll = np.array([0.0, 0.0, s.rotation_rad_per_frame])
    approach = np.array([0.0, 0.0, s.speed_m_per_frame])
    parallel = np.array([s.speed_m_per_frame, 0.0, 0.0])
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    x, y = u - k[0, 2], v - k[1, 2]
    pan_closed_form = np.stack(
        [analytic.perspective_rotation_residual(x, y, s.focal_px, pan, phi) for phi in PHIS]
    )
    # Perspective, parallel translation: the paper's value on the axis, uniform over the plane.
    tilt_facing = s.plane_tilt_rad + np.pi  # tilt of the camera-facing normal
    axis_value = analytic.paper_parallel(
        s.speed_m_per_frame, s.plane_distance_m, s.plane_slant_rad, tilt_facing, np.array(PHIS)
    )

    def computed(linear, angular, projection):
        return gt.directional_divergence(depth, k, linear, angular, PHIS, projection=projection)

    paper_approach = paper_map(q, k, shape, approach)
    paper_parallel = paper_map(q, k, shape, parallel)
    return [
        ("pan, perspective\nvs closed form", computed(zero, pan, "perspective"), pan_closed_form),
        ("pan, spherical\nvs 0", computed(zero, pan, "spherical"), np.zeros((2, *shape))),
        (
            "pan, perspective flow\nreprojected to sphere vs 0",
            gt.spherical_divergence_of_flow(gt.motion_field(depth, k, zero, pan), k, PHIS),
            np.zeros((2, *shape)),
        ),
        ("roll, perspective\nvs 0", computed(zero, roll, "perspective"), np.zeros((2, *shape))),
        ("roll, spherical\nvs 0", computed(zero, roll, "spherical"), np.zeros((2, *shape))),
        ("approach, spherical\nvs paper", computed(approach, zero, "spherical"), paper_approach),
        (
            "approach, perspective\nvs paper (sphere)",
            computed(approach, zero, "perspective"),
            paper_approach,
        ),
        ("parallel, spherical\nvs paper", computed(parallel, zero, "spherical"), paper_parallel),
        (
            "parallel, perspective\nvs paper at the axis",
            computed(parallel, zero, "perspective"),
            np.broadcast_to(axis_value[:, None, None], (2, *shape)),
        ),
    ]


def moved_points_residual(s: Settings) -> float:
    """Max |perspective field - finite difference of moved, reprojected 3D points| (px / frame)."""
    k = camera_matrix(s)
    shape = (s.height_px, s.width_px)
    depth = analytic.plane_depth(slanted_plane(s), k, shape)
    linear = np.array([0.3, -0.2, 1.0]) * s.speed_m_per_frame
    angular = np.array([0.5, 1.0, -0.7]) * s.rotation_rad_per_frame
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    points = depth * np.linalg.solve(k, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).reshape(
        3, *shape
    )
    eps = 1e-4

    def project(sign):
        moved_T_camera = np.linalg.inv(gt.se3_exp(sign * eps * np.concatenate([linear, angular])))
        p = np.einsum("ij,jhw->ihw", moved_T_camera[:3, :3], points)
        p += moved_T_camera[:3, 3, None, None]
        return np.einsum("ij,jhw->ihw", k, p / p[2])[:2]

    fd = (project(1.0) - project(-1.0)) / (2 * eps)
    return float(np.abs(gt.motion_field(depth, k, linear, angular) - fd).max())


def z_min_bound_check(s: Settings) -> dict[str, float]:
    """The paper's bound Z_min <= max(|2 v_perp / D|, |R v_par / (r D)|) on random smooth scenes."""
    rng = np.random.default_rng(s.seed)
    shape = (48, 64)
    k = np.array([[s.focal_px, 0.0, 31.5], [0.0, s.focal_px, 23.5], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    rays = np.linalg.solve(k, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).reshape(3, *shape)
    unit = rays / np.linalg.norm(rays, axis=0)
    ratios = []
    for _ in range(s.bound_scenes):
        beta, alpha = rng.uniform(0.0, np.radians(85.0)), rng.uniform(-np.pi, np.pi)
        normal = np.array(
            [np.sin(beta) * np.cos(alpha), np.sin(beta) * np.sin(alpha), np.cos(beta)]
        )
        q = analytic.plane_through(normal, [0.0, 0.0, rng.uniform(0.3, 5.0)])
        bumps = 1.0 + rng.uniform(0.0, 0.3) * np.sin(
            rng.uniform(0.02, 0.3) * u + rng.uniform(0, 6)
        ) * (np.sin(rng.uniform(0.02, 0.3) * v + rng.uniform(0, 6)))
        depth = bumps / np.einsum("i,ihw->hw", q, rays)
        linear = rng.uniform(-1.0, 1.0, 3) * s.speed_m_per_frame
        angular = rng.uniform(-1.0, 1.0, 3) * s.rotation_rad_per_frame
        phi = rng.uniform(0.0, np.pi)
        d = gt.directional_divergence(
            depth, k, linear, angular, [phi], projection="spherical", max_relative_jump=0.999
        )[0]
        row, col = rng.integers(6, shape[0] - 6), rng.integers(6, shape[1] - 6)
        radius = rng.uniform(1.0, 5.0)
        ray = unit[:, row, col]
        disk = np.arccos(np.clip(np.einsum("i,ihw->hw", ray, unit), -1, 1)) * s.focal_px <= radius
        d_min = float(np.abs(d[disk]).min())
        if d_min == 0.0:
            continue
        z_min = float((depth * np.linalg.norm(rays, axis=0))[disk].min())
        v_perp = float(linear @ ray)
        v_par = float(np.linalg.norm(linear - v_perp * ray))
        ratios.append(z_min / analytic.z_min_bound(v_perp, v_par, d_min, radius, s.focal_px))
    ratios_array = np.array(ratios)
    return {
        "scenes": len(ratios),
        "violations": int((ratios_array > 1.0).sum()),
        "max_z_min_over_bound": float(ratios_array.max()),
        "median_z_min_over_bound": float(np.median(ratios_array)),
    }


def draw(path: Path, table: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        len(table), 4, figsize=(12, 2.0 * len(table)), squeeze=False, layout="constrained"
    )
    # The rotation rows share the pan residual's scale, so "zero" reads as zero next to it.
    rotation = [title.startswith(("pan", "roll")) for title, _, _ in table]
    rotation_scale = max(
        float(np.nanmax(np.abs(c))) for (_, c, _), r in zip(table, rotation, strict=True) if r
    )
    for i, (title, computed, expected) in enumerate(table):
        scale = max(float(np.nanmax(np.abs(computed))), float(np.abs(expected).max()))
        if rotation[i]:
            scale = rotation_scale
        for j, phi_index in enumerate((0, 1)):
            for m, (name, data) in enumerate((("computed", computed), ("analytic", expected))):
                ax = axes[i, 2 * j + m]
                image = ax.imshow(data[phi_index], cmap="RdBu_r", vmin=-scale, vmax=scale)
                ax.set_xticks([])
                ax.set_yticks([])
                phi_label = "0" if phi_index == 0 else "pi/2"
                ax.set_title(f"{name}, phi = {phi_label}", fontsize=8)
        residual = float(np.nanmax(np.abs(computed - expected)))
        axes[i, 0].set_ylabel(f"{title}\nmax |diff| {residual:.1e}", fontsize=8)
        fig.colorbar(image, ax=axes[i, :].tolist(), shrink=0.8, label="D_phi [1/frame]")
    fig.suptitle(
        "Directional divergence D_phi: ground truth beside the paper's theory (30 x 20 deg)"
    )
    _atomic_write(path, lambda handle: fig.savefig(handle, format="png", dpi=90))
    plt.close(fig)


def _atomic_write(path: Path, write) -> None:
    """``write(binary stream)`` into ``path`` through the project's one atomic writer."""

    def fill(tmp: Path) -> None:
        with open(tmp, "wb") as stream:
            write(stream)

    write_atomically(path, fill)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.theory", description=__doc__)
    parser.add_argument(
        "--out", type=Path, default=Path("results/theory"), help="output folder (created)"
    )
    args = parser.parse_args(argv)
    settings = Settings()

    table = rows(settings)
    k = camera_matrix(settings)
    v, u = np.mgrid[0 : settings.height_px, 0 : settings.width_px].astype(np.float64)
    r_px = np.hypot(u - k[0, 2], v - k[1, 2])
    pan_bound = 2.0 * settings.rotation_rad_per_frame * r_px / settings.focal_px
    pan = np.abs(table[0][1])
    metrics = {
        "settings": asdict(settings),
        "max_abs_residual_per_frame": {
            title.replace("\n", " "): float(np.nanmax(np.abs(c - e))) for title, c, e in table
        },
        "max_abs_value_per_frame": {
            title.replace("\n", " "): float(np.nanmax(np.abs(c))) for title, c, _ in table
        },
        "perspective_pan": {
            "max_abs_d_per_frame": float(pan.max()),
            "max_abs_d_over_omega": float(pan.max() / settings.rotation_rad_per_frame),
            "max_ratio_to_bound_2_omega_r_over_f": float(
                (pan / np.maximum(pan_bound, 1e-300)).max()
            ),
            "approach_d_at_plane_distance_per_frame": settings.speed_m_per_frame
            / settings.plane_distance_m,
        },
        "field_vs_moved_points_max_abs_px_per_frame": moved_points_residual(settings),
        "z_min_bound": z_min_bound_check(settings),
    }
    draw(args.out / "theory.png", table)
    text = json.dumps(metrics, indent=2, sort_keys=True) + "\n"
    _atomic_write(args.out / "metrics.json", lambda stream: stream.write(text.encode()))
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
