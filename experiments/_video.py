"""Watching the arm: a three-panel video of a captured run (``--video PATH`` of the experiments).

Panels, side by side, one video frame per captured frame: (1) a third-person view of the arm
carrying the camera through the scene, rendered with the same renderer from a fixed external
camera behind, left of and above the start pose, with the camera's path drawn in; (2) the
camera's own view; (3) the hazard map of the sliding window that ends at that frame (the paper's
colours: white danger, grey caution, black safe and no information), from the streaming detector
(:class:`divergence.stream.StreamingDetector`, a window of :data:`WINDOW` frames, stride 1, the
experiment's distance levels at its known speed). Writes PATH (mp4) and PATH with suffix .gif
(every other frame, half size), each under a temporary name first.

``--gui`` replays the run in PyBullet's GUI. It needs a display (``DISPLAY`` set); without one
it stops with an error saying so.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import numpy as np

WINDOW = 12  # [frames] the sliding window of the hazard panel
VIDEO_FPS = 10.0  # [frames / s] playback rate of the video
EXTERNAL_HFOV_DEG = 60.0  # [deg] the third-person camera
# [m] the third-person camera relative to the start pose, in world axes: behind, left, above.
EXTERNAL_OFFSET_M = np.array([-0.2, 0.75, 0.3])
EXTERNAL_TARGET_AHEAD_M = 0.2  # [m] it looks at the point this far ahead of the start pose


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``world_T_camera`` (4 x 4, OpenCV axes: x right, y down, z forward) at ``eye`` looking
    at ``target``, level (world +z up)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = eye
    return pose


def external_pose(start_world_T_camera: np.ndarray) -> np.ndarray:
    """The fixed third-person camera for a run starting at ``start_world_T_camera``."""
    start = np.asarray(start_world_T_camera, float)
    ahead = start[:3, 2] * EXTERNAL_TARGET_AHEAD_M
    return look_at(start[:3, 3] + EXTERNAL_OFFSET_M, start[:3, 3] + ahead)


def project(points_world: np.ndarray, world_T_camera: np.ndarray, k_matrix: np.ndarray):
    """Pixel coordinates ``(n, 2)`` of world points ``(n, 3)`` and whether each is in front."""
    camera_T_world = np.linalg.inv(world_T_camera)
    p = points_world @ camera_T_world[:3, :3].T + camera_T_world[:3, 3]
    in_front = p[:, 2] > 1e-6
    uv = (p @ np.asarray(k_matrix).T)[:, :2] / np.where(in_front, p[:, 2], 1.0)[:, None]
    return uv, in_front


def render_external(
    scene, q: np.ndarray, pose: np.ndarray, width: int, height: int, *, worker=None
):
    """RGB ``(N, H, W, 3)`` of the arm at each joint vector ``q`` (N, nq), seen from ``pose``.

    ``worker``: the process's warm robots.worker.Worker, if it has one (a process can hold only
    one EGL client, so the video must render in the worker's).
    """
    from robots.arm import set_arm_visible, set_configuration
    from robots.camera import Intrinsics
    from robots.capture import Rig
    from robots.render import Renderer

    intrinsics = Intrinsics.from_fov(width, height, EXTERNAL_HFOV_DEG)
    out = np.empty((len(q), height, width, 3), np.uint8)
    with Rig(scene, worker=worker) as rig:
        renderer = Renderer(rig.client_id, intrinsics, rig.scene_bodies, supersample=1)
        set_arm_visible(rig.bullet_arm, True)  # the arm is what this view shows
        for i, q_i in enumerate(q):
            set_configuration(rig.bullet_arm, q_i)
            out[i] = renderer.render(pose).rgb
    return out, intrinsics.K


def hazard_panels(frames, k_matrix, speed_m_per_frame: float, levels) -> list[np.ndarray | None]:
    """Per frame, the hazard map (uint8 grey) of the window ending there, None before the first."""
    from divergence.hazard import hazard_image
    from divergence.stream import StreamingDetector

    window = min(WINDOW, len(frames))
    stream = StreamingDetector(
        k_matrix,
        fps=VIDEO_FPS,
        window=window,
        levels=levels,
        speed_m_per_frame=speed_m_per_frame,
    )
    maps: list[np.ndarray | None] = []
    for frame in frames:
        result = stream.push(frame)
        maps.append(None if result is None else hazard_image(result.detection.labels))
    return maps


def _caption(image: np.ndarray, text: str) -> None:
    cv2.rectangle(image, (0, 0), (8 + 8 * len(text), 18), (0, 0, 0), -1)
    cv2.putText(image, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)


def compose(external, path_uv, camera_rgb, hazard, k: int) -> np.ndarray:
    """One video frame (RGB): the three panels of frame ``k`` side by side."""
    height, width = camera_rgb.shape[:2]
    left = cv2.resize(external, (width, height), interpolation=cv2.INTER_AREA)
    scale = np.array([width / external.shape[1], height / external.shape[0]])
    pts = np.round(path_uv * scale).astype(np.int32)
    cv2.polylines(left, [pts], False, (255, 200, 0), 1)
    cv2.circle(left, tuple(int(v) for v in pts[k]), 3, (255, 60, 0), -1)
    _caption(left, "third person")
    middle = np.ascontiguousarray(camera_rgb)
    _caption(middle, f"camera, frame {k}")
    if hazard is None:
        right = np.zeros_like(middle)
        _caption(right, "hazard: no map yet")
    else:
        right = np.ascontiguousarray(np.repeat(hazard[..., None], 3, axis=2))
        _caption(right, "hazard (white danger, grey caution)")
    return np.concatenate([left, middle, right], axis=1)


def write_video(
    path: Path, scene, cap, frames: np.ndarray, speed_m_per_frame: float, levels, *, worker=None
) -> tuple[Path, Path]:
    """Write the three-panel mp4 of one capture at ``path`` and a short GIF beside it; the
    hazard panel is the streaming detector's sliding window over ``frames``."""
    maps = hazard_panels(frames, cap.intrinsics.K, speed_m_per_frame, levels)
    return write_panels(path, scene, cap.q, cap.rgb, cap.world_T_camera, maps, worker=worker)


def write_gap_video(path: Path, result, *, worker=None) -> tuple[Path, Path]:
    """The gap run's video: every captured frame (forward steps and turns); the hazard panel is
    the map each step's decision was made on, shown from the end of that step on.

    ``result``: an :class:`experiments.gap_run.GapResult` (its captures, steps and scene).
    """
    captures = result.captures  # ((Capture, "forward" | "turn"), ...) in order
    labels = [step.labels for step in result.steps_detail]
    from divergence.hazard import hazard_image

    q, rgb, poses, maps = [], [], [], []
    current = None
    forward_index = 0
    for cap, kind in captures:
        n = cap.q.shape[0]
        q.append(cap.q)
        rgb.append(cap.rgb)
        poses.append(cap.world_T_camera)
        maps.extend([current] * (n - 1))
        if kind == "forward":
            step_labels = labels[forward_index] if forward_index < len(labels) else None
            forward_index += 1
            if step_labels is not None:
                current = hazard_image(step_labels)
        maps.append(current)
    return write_panels(
        path,
        result.scene,
        np.concatenate(q),
        np.concatenate(rgb),
        np.concatenate(poses),
        maps,
        worker=worker,
    )


def write_panels(path: Path, scene, q, rgb, poses, maps, *, worker=None) -> tuple[Path, Path]:
    """Render the third-person view of joint vectors ``q`` (N, nq), compose it with the camera's
    ``rgb`` (N, H, W, 3) and the hazard ``maps`` (N entries, uint8 grey or None), and write the
    mp4 at ``path`` and a GIF (every other frame, half size) beside it, each under a temporary
    name first."""
    from PIL import Image

    path = Path(path)
    height, width = rgb.shape[1:3]
    pose = external_pose(poses[0])
    external, k_ext = render_external(scene, q, pose, 2 * width, 2 * height, worker=worker)
    path_uv, _ = project(poses[:, :3, 3], pose, k_ext)
    panels = [compose(external[k], path_uv, rgb[k].copy(), maps[k], k) for k in range(len(maps))]
    path.parent.mkdir(parents=True, exist_ok=True)
    gif = path.with_suffix(".gif")
    tmp_mp4 = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mp4")
    tmp_gif = gif.with_name(f".{gif.stem}.{os.getpid()}.tmp.gif")
    try:
        h, w = panels[0].shape[:2]
        writer = cv2.VideoWriter(str(tmp_mp4), cv2.VideoWriter_fourcc(*"mp4v"), VIDEO_FPS, (w, h))
        if not writer.isOpened():
            raise ValueError(f"OpenCV cannot write an mp4 video at {path}")
        for panel in panels:
            writer.write(cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
        writer.release()
        small = [
            Image.fromarray(cv2.resize(p, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
            for p in panels[::2]
        ]
        small[0].save(
            tmp_gif, save_all=True, append_images=small[1:], duration=int(2000 / VIDEO_FPS), loop=0
        )
        tmp_mp4.replace(path)
        tmp_gif.replace(gif)
    finally:
        tmp_mp4.unlink(missing_ok=True)
        tmp_gif.unlink(missing_ok=True)
    return path, gif


def check_gui() -> None:
    """Raise ValueError unless a display exists for PyBullet's GUI."""
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        raise ValueError(
            "--gui needs a display (DISPLAY is not set here); use --video PATH for a video instead"
        )


def replay_gui(scene, q: np.ndarray, *, seconds_per_frame: float = 1.0 / VIDEO_FPS) -> None:
    """Replay the joint vectors ``q`` (N, nq) in PyBullet's GUI (needs a display)."""
    import tempfile

    import pybullet as p

    from robots.arm import load_pybullet, set_configuration
    from robots.scene import build_scene

    check_gui()
    client = p.connect(p.GUI)
    if client < 0:
        raise ValueError("PyBullet could not open its GUI on this display")
    try:
        with tempfile.TemporaryDirectory(prefix="gui-") as assets:
            build_scene(client, scene, asset_dir=Path(assets))
            arm = load_pybullet(client, Path(assets))
            for q_i in q:
                set_configuration(arm, q_i)
                time.sleep(seconds_per_frame)
    finally:
        p.disconnect(client)
