"""The DIS baseline: same layout as the detector, D of known flows, same labelling rule."""

from __future__ import annotations

import numpy as np
import pytest

from divergence import _synthetic as syn
from divergence.baseline import BaselineParams, _directional_divergence, detect_dis, dis_flows
from divergence.detector import detect
from divergence.hazard import Hazard, label_hazard

WIDTH, HEIGHT = 320, 210
K = syn.camera_matrix(WIDTH, HEIGHT)
SPEED = 0.003


@pytest.fixture(scope="module")
def tex():
    return syn.texture(0, (HEIGHT + 200, WIDTH + 200))


def test_divergence_of_an_analytic_flow_is_the_papers_formula():
    # An affine flow u = J x: D_phi = e^T J e exactly, whatever phi.
    y, x = np.mgrid[0:120, 0:160].astype(np.float32)
    jac = np.array([[0.01, -0.004], [0.006, 0.02]])
    flow = np.stack([jac[0, 0] * x + jac[0, 1] * y, jac[1, 0] * x + jac[1, 1] * y])
    phis = np.array([0.0, 0.3, np.pi / 2, 2.5])
    d = _directional_divergence(flow.astype(np.float32), phis, 2.0)
    inner = (slice(None), slice(20, -20), slice(20, -20))
    for j, phi in enumerate(phis):
        e = np.array([np.cos(phi), np.sin(phi)])
        np.testing.assert_allclose(d[j][inner[1:]], e @ jac @ e, atol=1e-6)


def test_same_layout_as_the_detector_and_labels_follow_the_shared_rule(tex):
    frames = syn.render(
        syn.approach_homographies(K, 12, SPEED, 0.35), tex, WIDTH, HEIGHT, (100, 100)
    )
    base = detect_dis(frames, K, speed_m_per_frame=SPEED)
    det = detect(frames, K, speed_m_per_frame=SPEED)
    assert base.frames_used == 11  # the first frames of the 11 pairs
    for name in ("divergence", "stderr", "informative", "labels", "phis"):
        assert getattr(base, name).shape == getattr(det, name).shape
        assert getattr(base, name).dtype == getattr(det, name).dtype
    expected = label_hazard(base.divergence, speed_m_per_frame=SPEED, informative=base.informative)
    assert np.array_equal(base.labels, expected)


def test_dis_finds_a_translation_and_zero_divergence(tex):
    frames = syn.render(syn.translation_homographies(8, (1.0, 0.5)), tex, WIDTH, HEIGHT, (100, 100))
    flows = dis_flows(frames)
    inner = (slice(None), slice(20, -20), slice(20, -20))
    assert np.median(flows[:, 0][inner]) == pytest.approx(1.0, abs=0.05)
    assert np.median(flows[:, 1][inner]) == pytest.approx(0.5, abs=0.05)
    base = detect_dis(frames, K, speed_m_per_frame=SPEED)
    assert (base.labels == Hazard.DANGER).mean() < 0.05


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="at least 3 frames"):
        detect_dis(np.zeros((2, HEIGHT, WIDTH), np.uint8), K, speed_m_per_frame=SPEED)
    with pytest.raises(ValueError, match="principal point"):
        detect_dis(
            np.zeros((4, HEIGHT, WIDTH), np.uint8),
            syn.camera_matrix(64, 48),
            speed_m_per_frame=SPEED,
        )
    with pytest.raises(ValueError, match="derivative_sigma_px"):
        BaselineParams(derivative_sigma_px=0.0)
