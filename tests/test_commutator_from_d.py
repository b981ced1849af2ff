"""The commutator's A from D (divergence.detector, step 16): A's symmetric part from directional
divergences, its error on an exact zoom against the first fine pass's, and the calibration cells
whose misses it takes out."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from divergence import calibration as cal
from divergence import detector as det_mod
from divergence.detector import DetectorParams, symmetric_gradient

SETTINGS = cal.CalibrationSettings()
PHIS = DetectorParams().phis


def _directional(a_sym: np.ndarray, phis: np.ndarray) -> np.ndarray:
    # D_phi = e^T A e of the flow gradient A, from its symmetric part (A_xx, A_xy + A_yx, A_yy).
    c, s = np.cos(phis), np.sin(phis)
    axx, axy2, ayy = a_sym
    return np.stack(
        [ci * ci * axx + ci * si * axy2 + si * si * ayy for ci, si in zip(c, s, strict=True)]
    )


@pytest.mark.parametrize("n_phi", [3, 4, 6])
def test_symmetric_gradient_recovers_a_known_gradient(n_phi):
    rng = np.random.default_rng(3)
    phis = np.arange(n_phi) * np.pi / n_phi
    # A full (non-symmetric) gradient: only its symmetric part shows in D, and is recovered.
    a = rng.normal(0, 0.01, size=(2, 2, 7, 5))
    a_sym = np.stack([a[0, 0], a[0, 1] + a[1, 0], a[1, 1]])
    d = _directional(a_sym, phis)
    se = rng.uniform(1e-4, 1e-3, size=d.shape)
    out, variance = symmetric_gradient(d, se, np.ones(d.shape, bool), phis)
    np.testing.assert_allclose(out, a_sym, rtol=0, atol=1e-13)
    # The variances: the diagonal of the inverse normal matrix, here by np.linalg.inv.
    rows = np.stack([np.cos(phis) ** 2, np.cos(phis) * np.sin(phis), np.sin(phis) ** 2], axis=1)
    for i, j in [(0, 0), (6, 4), (3, 2)]:
        w = 1.0 / se[:, i, j] ** 2
        ref = np.diag(np.linalg.inv((rows * w[:, None]).T @ rows))
        np.testing.assert_allclose(variance[:, i, j], ref, rtol=1e-9)


def test_symmetric_gradient_needs_three_directions_and_weights_by_the_stderr():
    rng = np.random.default_rng(4)
    phis = PHIS
    a_sym = rng.normal(0, 0.01, size=(3, 4, 6))
    d = _directional(a_sym, phis)
    se = rng.uniform(1e-4, 1e-3, size=d.shape)
    enough = np.ones(d.shape, bool)
    # Three directions left: still exact; two: no answer.
    enough[1, 0, :] = False
    enough[1:3, 1, :] = False
    d[1, 0, :] = np.nan  # not used: never read
    out, variance = symmetric_gradient(d, se, enough, phis)
    np.testing.assert_allclose(out[:, 0], a_sym[:, 0], rtol=0, atol=1e-13)
    assert np.isnan(out[:, 1]).all() and np.isnan(variance[:, 1]).all()
    assert np.isfinite(variance[:, 0]).all() and (variance[:, 0] > 0).all()
    np.testing.assert_allclose(out[:, 2:], a_sym[:, 2:], rtol=0, atol=1e-13)
    # Inconsistent data (four directions, three unknowns): the weighted least squares of
    # np.linalg.lstsq on the rows scaled by 1 / se.
    d = _directional(a_sym, phis) + rng.normal(0, 1e-3, size=d.shape)
    out, _ = symmetric_gradient(d, se, np.ones(d.shape, bool), phis)
    rows = np.stack([np.cos(phis) ** 2, np.cos(phis) * np.sin(phis), np.sin(phis) ** 2], axis=1)
    for i, j in [(0, 0), (2, 5), (3, 1)]:
        w = 1.0 / se[:, i, j]
        ref = np.linalg.lstsq(rows * w[:, None], d[:, i, j] * w, rcond=None)[0]
        np.testing.assert_allclose(out[:, i, j], ref, rtol=1e-10, atol=1e-16)


def test_symmetric_gradient_bad_input_is_a_clear_error():
    d = np.zeros((4, 3, 3))
    with pytest.raises(ValueError, match="n_phi"):
        symmetric_gradient(d, np.ones((4, 3, 2)), np.ones((4, 3, 3), bool), PHIS)
    with pytest.raises(ValueError, match="n_phi = 3"):
        symmetric_gradient(d, np.ones((4, 3, 3)), np.ones((4, 3, 3), bool), PHIS[:3])
    with pytest.raises(ValueError, match="commutator_from_divergence"):
        DetectorParams(commutator_from_divergence="yes")


def _fine_pass_terms(monkeypatch, seq, noise_grey, params):
    # The commutator terms the fine pass's accumulation receives (the call with the halves'
    # runs), and the flow they were made along.
    seen = {}
    original = det_mod._accumulate

    def spy(*args, **kwargs):
        if kwargs.get("runs") is not None:
            seen["terms"] = np.array(kwargs["commutator"])
            seen["flow"] = np.array(args[4])
        return original(*args, **kwargs)

    monkeypatch.setattr(det_mod, "_accumulate", spy)
    frames = cal.add_noise(seq.frames, noise_grey, 7)
    det_mod.detect(frames, seq.k_matrix, speed_m_per_frame=0.003, params=params)
    return seen


def test_the_d_pass_gives_an_approach_s_gradient_better_than_the_flow_s_differences(monkeypatch):
    # The wall approached at 0.01 / frame: A = D(tau) I at every pixel, its mean over the central
    # frames the study's truth, so the commutator's terms are sigma^2 (D, 0, D). Step 10's (the
    # first fine pass's flow, its differences over the window) against step 16's (D of a pass of
    # its own), over the scored pixels. (Measured: rms 2.1e-3, 1.5e-3, 2.0e-3 / frame against
    # 5.6e-4, 1.2e-3, 4.9e-4.)
    motion = cal.Motion("approach", 0.01)
    seq = cal.make_sequence("wall", motion, SETTINGS, PHIS)
    noise = 0.5
    params = DetectorParams(noise_sigma_grey=float(np.hypot(noise, np.sqrt(1 / 12))))
    sigma2 = det_mod.commutator_sigma_px(params) ** 2
    d_mean = cal.approach_divergence(0.01, SETTINGS.n_frames)
    truth = np.array([d_mean, 0.0, d_mean])[:, None] * sigma2
    rms = {}
    for on in (False, True):
        seen = _fine_pass_terms(
            monkeypatch, seq, noise, replace(params, commutator_from_divergence=on)
        )
        if not on:
            # Without step 16 the fine pass gets exactly step 10's terms of its flow.
            ref = det_mod._commutator_terms(
                seen["flow"], det_mod.commutator_sigma_px(params), params.window_px
            )
            np.testing.assert_array_equal(seen["terms"], ref)
        err = seen["terms"][:, seq.scored] - truth
        rms[on] = np.sqrt(np.mean(err**2, axis=1)) / sigma2
    assert np.sqrt(np.sum(rms[True] ** 2)) < 0.5 * np.sqrt(np.sum(rms[False] ** 2)), rms
    assert rms[True][0] < 1e-3 and rms[True][2] < 1e-3, rms
    assert rms[False][0] > 1.5e-3 and rms[False][2] > 1.5e-3, rms


# The approach at 0.01 / frame at 0.5 grey levels on the wall and the portrait: the cells the
# full grid still missed with step 10's A (0.984 and 0.986 within 3 stderr, seed 0); with the
# exact A they give 0.999.
APPROACH_CELLS = [("wall", 0.5), ("portrait", 0.5)]


@pytest.mark.parametrize(("texture", "noise_grey"), APPROACH_CELLS)
def test_fast_approach_meets_the_targets_with_the_commutator_from_d(texture, noise_grey):
    motion = cal.Motion("approach", 0.01)
    seq = cal.make_sequence(texture, motion, SETTINGS, PHIS)
    out = {}
    for on in (False, True):
        metrics, z = cal.run_cell(
            seq,
            motion,
            noise_grey,
            SETTINGS,
            params=DetectorParams(commutator_from_divergence=on),
            noise_seed=7,
        )
        assert metrics["n"] == z.size > 150_000
        out[on] = metrics
    assert out[False]["coverage_3"] < 0.99 <= out[True]["coverage_3"]
    assert out[True]["coverage_2"] >= 0.95
    # Not bought with silence: the informative fraction stays within a point.
    assert out[True]["informative_fraction"] >= out[False]["informative_fraction"] - 0.01


def test_an_incredible_d_does_not_reach_the_commutator(monkeypatch):
    # A degenerate window of the D pass (|D| = 40 / frame where the flow's gradient is 0.01, as
    # measured once on the rig's wall) is left out: a flow within the motion limit at both ends of
    # the window cannot change by more than twice that limit across it. Left in, the window's
    # average of A would spread it over its neighbours.
    motion = cal.Motion("zoom", 0.01)
    seq = cal.make_sequence("bark", motion, SETTINGS, PHIS)
    frames = cal.add_noise(seq.frames, 1.0, 7)
    calls = []
    original = det_mod.fine_commutator

    def spy(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    monkeypatch.setattr(det_mod, "fine_commutator", spy)
    det_mod.detect(frames, seq.k_matrix, speed_m_per_frame=0.003)
    args, kwargs = calls[0]
    monkeypatch.setattr(det_mod, "fine_commutator", original)
    clean = original(*args, **kwargs)
    fitter = det_mod._fit_directions

    def wild(*a, **k):
        out = fitter(*a, **k)
        if k.get("pool") == 4 and k.get("affine_across"):
            out["d"][0, 25, 40] = 40.0
            out["d_se"][0, 25, 40] = 1e-3  # as confident as its neighbours
            out["enough"][0, 25, 40] = True
        return out

    monkeypatch.setattr(det_mod, "_fit_directions", wild)
    gated = original(*args, **kwargs)
    params = args[1]
    sigma2 = det_mod.commutator_sigma_px(params) ** 2
    near = np.s_[:, 25 * 4 - 30 : 25 * 4 + 30, 40 * 4 - 30 : 40 * 4 + 30]
    # Left out: the neighbourhood's A moves by far less than A itself (0.01), not by 40 / 25.
    assert np.max(np.abs(gated[near] - clean[near])) / sigma2 < 2e-3
    # Without the test, the same D is taken and spreads.
    monkeypatch.setattr(det_mod, "_credible_divergence", lambda fit, _params: fit["enough"])
    spread = original(*args, **kwargs)
    assert np.max(np.abs(spread[near] - clean[near])) / sigma2 > 0.1
