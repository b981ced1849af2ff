"""The three-panel video of a run (experiments._video): geometry, panels, the GUI's refusal."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image

from experiments import _video


def test_look_at_puts_the_target_at_the_principal_point_and_keeps_up_up():
    eye = np.array([0.2, 0.9, 1.4])
    target = np.array([1.0, 0.0, 1.1])
    pose = _video.look_at(eye, target)
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3))
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    k = np.array([[300.0, 0, 159.5], [0, 300.0, 104.5], [0, 0, 1]])
    up = np.array([0.0, 0.0, 0.1])
    points = np.array([target, target + up, 2 * eye - target])
    uv, in_front = _video.project(points, pose, k)
    assert np.allclose(uv[0], [159.5, 104.5])
    assert uv[1, 1] < 104.5  # above the target (world +z) is up in the image (smaller v)
    assert in_front[:2].all() and not in_front[2]  # behind the eye: not in front


def test_gui_refused_without_a_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ValueError, match="needs a display"):
        _video.check_gui()


@pytest.mark.slow
@pytest.mark.parametrize("warm", [False, True], ids=["fresh", "warm_worker"])
def test_experiment_writes_the_three_panel_video(tmp_path, warm):
    # In a process with a warm worker (make reproduce's steps) the video must render in the
    # worker's client: a process can hold one EGL client only.
    import contextlib

    from experiments import _harness, roll
    from robots.worker import Worker

    video = tmp_path / "v" / "roll.mp4"
    with Worker() if warm else contextlib.nullcontext() as worker:
        code = _harness.main(
            roll.EXPERIMENT, roll.__doc__, ["--out", str(tmp_path / "roll"), "--frames", "14",
                                            "--video", str(video)], worker=worker
        )  # fmt: skip
    assert code == 0
    capture = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    capture.release()
    assert len(frames) == 14 and frames[0].shape == (210, 3 * 320, 3)
    # Before the window is full the hazard panel is black (below its caption).
    assert frames[0][30:, 640:].max() < 40
    with Image.open(video.with_suffix(".gif")) as gif:
        assert gif.n_frames == 7 and gif.size == (480, 105)
    assert not any(p.name.startswith(".") for p in video.parent.iterdir())


def test_gap_video_shows_each_steps_map_from_the_end_of_its_step(monkeypatch):
    from types import SimpleNamespace

    def fake(n, value):
        return SimpleNamespace(
            q=np.full((n, 6), value), rgb=np.zeros((n, 4, 5, 3), np.uint8),
            world_T_camera=np.tile(np.eye(4), (n, 1, 1)),
        )  # fmt: skip

    seen = {}
    monkeypatch.setattr(
        _video,
        "write_panels",
        lambda path, scene, q, rgb, poses, maps, **_: seen.update(q=q, maps=maps),
    )
    labels0 = np.full((4, 5), 3, np.uint8)  # danger everywhere
    labels1 = np.full((4, 5), 1, np.uint8)  # safe everywhere
    from experiments.gap_run import GapStep

    result = SimpleNamespace(
        captures=[(fake(3, 0.0), "forward"), (fake(2, 1.0), "turn"), (fake(3, 2.0), "forward")],
        steps_detail=[
            GapStep(step=k, position_m=[0.0, 0.0, 0.0], heading_deg=0.0, turn_deg=0.0, labels=m)
            for k, m in enumerate((labels0, labels1))
        ],
        scene=None,
    )
    _video.write_gap_video("unused.mp4", result)
    assert seen["q"][:, 0].tolist() == [0, 0, 0, 1, 1, 2, 2, 2]
    maps = seen["maps"]
    assert maps[0] is None and maps[1] is None
    assert (maps[2] == 255).all() and (maps[5] == 255).all() and (maps[6] == 255).all()
    assert (maps[7] == 0).all()  # the second step's (safe: black) map from its last frame
