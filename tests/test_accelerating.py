"""The accelerating flow's fit (divergence.detector, step 15): its sums, its solve, its choice.

Block sums are made here by their definition from samples whose brightness change is drawn from a
known flow that bends in time and whose slope changes linearly over the frames; the fit must give
that slope exactly, the changing flow's fit (step 13) must not, and the compiled fit must equal
the plain normal-equation fit of tests/_fit_oracles.py."""

from __future__ import annotations

import numpy as np
import pytest
from _fit_oracles import block_sum_term, windowed_fit_accelerating

from divergence import _accumulation, _fit
from divergence.detector import DetectorParams

PHIS = np.arange(4) * (np.pi / 4)
HEIGHT, WIDTH, N_FRAMES = 22, 30, 10
TRUE = {
    "a": 0.3, "bx": 0.02, "by": -0.01, "a_t": 0.05, "b_tx": 0.003, "b_ty": -0.002, "a_tt": 0.004,
    "c0": -0.2, "cx": 0.01, "cy": 0.015, "c_t": 0.03,
}  # fmt: skip
OPTIONS = {
    "affine_across": True, "across_test": True, "solve_for": ("d",), "changing_flow": True,
}  # fmt: skip


def _blocks(rng, pool, noise, frames, params=TRUE, tau_origin=None):
    """Block sums (H / pool, 4, N_TIME_BLOCK_SUMS, W / pool) of ALL_SUMS by their definition,
    from samples with g_e, g_p drawn (two in five samples out of the bin: zero) and
    ``y = g_e f + g_p c`` + noise, f and c the flow of ``params`` at the sample's position X
    (from the image centre) and time tau (from ``tau_origin``, default the middle of
    ``frames``)."""
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    x = xx - (WIDTH - 1) / 2
    y = yy - (HEIGHT - 1) / 2
    dx = xx % pool - (pool - 1) / 2
    dy = yy % pool - (pool - 1) / 2
    origin = 0.5 * (frames[0] + frames[-1]) if tau_origin is None else tau_origin
    p = params
    out = np.zeros((HEIGHT // pool, len(PHIS), _accumulation.N_TIME_BLOCK_SUMS, WIDTH // pool))
    for j in range(len(PHIS)):
        for k in frames:
            tau = k - origin
            inside = rng.random((HEIGHT, WIDTH)) < 0.6
            ge = rng.normal(0.0, 5.0, (HEIGHT, WIDTH)) * inside
            gp = rng.normal(0.0, 3.0, (HEIGHT, WIDTH)) * inside
            f = (
                p["a"] + p["bx"] * x + p["by"] * y + p["a_t"] * tau
                + (p["b_tx"] * x + p["b_ty"] * y) * tau + p["a_tt"] * tau * tau
            )  # fmt: skip
            c = p["c0"] + p["cx"] * x + p["cy"] * y + p["c_t"] * tau
            value = ge * f + gp * c + noise * rng.normal(size=(HEIGHT, WIDTH)) * inside
            product = {
                "w": ge * ge, "value": ge * value, "square": value * value,
                "n": inside.astype(float), "cross": ge * gp, "perp_weight": gp * gp,
                "perp_value": gp * value,
            }  # fmt: skip
            for i, name in enumerate(_accumulation.ALL_SUMS):
                term = block_sum_term(name, product, dx, dy, tau)
                np.add.at(out[:, j, i, :], (yy // pool, xx // pool), term)
    return out


def _grid(pool):
    x = np.arange(WIDTH // pool) * float(pool) + (pool - 1) / 2 - (WIDTH - 1) / 2
    y = np.arange(HEIGHT // pool) * float(pool) + (pool - 1) / 2 - (HEIGHT - 1) / 2
    return x, y


def _true_d():
    return (np.cos(PHIS) * TRUE["bx"] + np.sin(PHIS) * TRUE["by"])[:, None, None]


@pytest.mark.parametrize("pool", [1, 2])
def test_the_accelerating_fit_gives_the_slope_of_a_bending_flow_exactly(pool):
    # Noise-free samples of the flow above: the accelerating fit (its 11 parameters hold that
    # flow) gives D = b . e exactly in every window with data; the changing flow's fit (8: no
    # a_tt, no b_t) does not.
    rng = np.random.default_rng(3 + pool)
    blocks = _blocks(rng, pool, 0.0, np.arange(N_FRAMES))
    x, y = _grid(pool)
    window = 9 if pool == 2 else 15
    common = (blocks, x, y, window, PHIS, 1.0, 1e-12)
    v = _accumulation.offset_variance(pool)
    fits = {
        accel: _fit.directional_fits(
            *common, offset_variance=v, accelerating=accel, penalty=-1e300, **OPTIONS
        )
        for accel in (True, False)
    }
    inner = (slice(None), slice(window // 2, -(window // 2)), slice(window // 2, -(window // 2)))
    d11, d8 = fits[True][0][inner], fits[False][0][inner]
    assert np.isfinite(d11).all()
    np.testing.assert_allclose(d11, np.broadcast_to(_true_d(), d11.shape), rtol=0, atol=1e-12)
    assert np.abs(d8 - _true_d()).max() > 1e-4


def test_the_accelerating_fit_equals_the_normal_equations_solved_window_by_window():
    # Noisy samples (pool 2, offset moments): D and its stderr against the oracle's solve.
    rng = np.random.default_rng(11)
    blocks = _blocks(rng, 2, 0.7, np.arange(N_FRAMES))
    x, y = _grid(2)
    window, correlation, sigma_t = 7, 1.3, 0.05
    got = _fit.directional_fits(
        blocks, x, y, window, PHIS, correlation, sigma_t, offset_variance=0.25,
        accelerating=True, penalty=-1e300, **OPTIONS,
    )  # fmt: skip
    checked = 0
    for j, phi in enumerate(PHIS):
        o = windowed_fit_accelerating(blocks[:, j], x, y, window, 0.25)
        c, s = np.cos(phi), np.sin(phi)
        d = c * o["bx"] + s * o["by"]
        s2 = np.maximum(o["rss"] / np.maximum(o["n"] - 11.0, 1.0), sigma_t**2)
        se = np.sqrt(
            correlation * s2 * (c * c * o["m_inv_xx"] + 2 * c * s * o["m_inv_xy"]
                                + s * s * o["m_inv_yy"])
        )  # fmt: skip
        ok = np.isfinite(d)
        assert ok.mean() > 0.5
        np.testing.assert_array_equal(np.isfinite(got[0, j]), ok)
        np.testing.assert_allclose(got[0, j][ok], d[ok], rtol=0, atol=1e-7 * se[ok].max())
        np.testing.assert_allclose(got[1, j][ok], se[ok], rtol=1e-7)
        checked += ok.sum()
    assert checked > 100


def test_the_halves_one_pass_accelerating_fit_equals_each_fit_alone():
    # Two runs of frames, each with its times from its own middle: the whole window's fit from
    # the halves' window sums (the moment images' times moved by the binomial theorem, tau^3 and
    # tau^4 included) equals the fit of their block sums combined; each half's is its own fit,
    # bit for bit.
    rng = np.random.default_rng(5)
    first, second = np.arange(0, 5), np.arange(5, 10)
    a = _blocks(rng, 2, 0.5, first)
    b = _blocks(rng, 2, 0.5, second)
    moves = (4.5 - 2.0, 4.5 - 7.0)
    x, y = _grid(2)
    kw = {"offset_variance": 0.25, "accelerating": True, **OPTIONS}
    common = (x, y, 7, PHIS, 1.0, 0.05)
    whole, half_a, half_b = _fit.directional_fits(a, *common, halves=(b, moves), **kw)
    np.testing.assert_array_equal(half_a, _fit.directional_fits(a, *common, **kw))
    np.testing.assert_array_equal(half_b, _fit.directional_fits(b, *common, **kw))
    combined = _fit.directional_fits(_fit.combine_runs(a, b, *moves), *common, **kw)
    ok = np.isfinite(combined[0])
    assert ok.mean() > 0.5
    np.testing.assert_array_equal(np.isfinite(whole[0]), ok)
    scale = np.nanmax(combined[1])
    np.testing.assert_allclose(whole[0][ok], combined[0][ok], rtol=0, atol=1e-8 * scale)
    np.testing.assert_allclose(whole[1][ok], combined[1][ok], rtol=1e-7)


def test_the_accelerating_fit_is_chosen_by_akaike_s_rule():
    # With an infinite penalty it never wins: the results are the changing flow's fit's, bit for
    # bit. With the default penalty and a bend far above the noise it wins in every window (its
    # results, bit for bit, where the changing flow's are far off); with no bend at all
    # (a_tt = b_t = 0) the changing flow's fit is already the exact one and the results stay
    # exact whichever wins.
    rng = np.random.default_rng(8)
    x, y = _grid(2)
    common = (x, y, 9, PHIS, 1.0, 1e-9)
    kw = {"offset_variance": 0.25, **OPTIONS}
    bent = _blocks(rng, 2, 1e-3, np.arange(N_FRAMES))
    never = _fit.directional_fits(bent, *common, accelerating=True, penalty=1e300, **kw)
    alone = _fit.directional_fits(bent, *common, accelerating=False, penalty=1e300, **kw)
    np.testing.assert_array_equal(never, alone)
    chosen = _fit.directional_fits(bent, *common, accelerating=True, **kw)
    forced = _fit.directional_fits(bent, *common, accelerating=True, penalty=-1e300, **kw)
    inner = (slice(None), slice(None), slice(4, -4), slice(4, -4))
    np.testing.assert_array_equal(chosen[:2][inner], forced[:2][inner])
    assert np.abs(alone[0][inner[1:]] - _true_d()).max() > 1e-4
    straight = dict(TRUE, b_tx=0.0, b_ty=0.0, a_tt=0.0)
    plain = _blocks(rng, 2, 0.0, np.arange(N_FRAMES), params=straight)
    for accel in (True, False):
        got = _fit.directional_fits(plain, *common, accelerating=accel, **kw)[0][inner[1:]]
        np.testing.assert_allclose(got, np.broadcast_to(_true_d(), got.shape), rtol=0, atol=1e-10)


def test_the_accelerating_fit_needs_the_changing_flow_and_the_affine_across_flow():
    blocks = np.zeros((4, 4, _accumulation.N_TIME_BLOCK_SUMS, 5))
    x, y = np.arange(5.0), np.arange(4.0)
    for bad in ({"changing_flow": False}, {"affine_across": False}):
        kw = dict(OPTIONS, **bad)
        with pytest.raises(ValueError, match="accelerating needs changing_flow and affine_across"):
            _fit.directional_fits(blocks, x, y, 3, PHIS, 1.0, 0.1, accelerating=True, **kw)
    with pytest.raises(ValueError, match="accelerating_flow must be True or False, got 1"):
        DetectorParams(accelerating_flow=1)
