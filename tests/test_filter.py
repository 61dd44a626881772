"""The One Euro filter (pyengine.aam.filter) against Casiez et al. 2012's equations,
and the tracker's use of it (pyengine.aam.track.Tracker._smooth)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pyengine.aam import filter as F


def _paper_one_euro(xs, rate, min_cutoff, beta, d_cutoff):
    """The paper's algorithm (its Fig. 1 pseudo-code), one scalar, written out independently."""

    def smoothing_factor(te, cutoff):
        r = 2 * math.pi * cutoff * te
        return r / (r + 1)

    te = 1.0 / rate
    out, x_prev, dx_prev = [], None, 0.0
    for x in xs:
        if x_prev is None:
            x_prev = x
            out.append(x)
            continue
        a_d = smoothing_factor(te, d_cutoff)
        dx = (x - x_prev) / te
        dx_hat = a_d * dx + (1 - a_d) * dx_prev
        cutoff = min_cutoff + beta * abs(dx_hat)
        a = smoothing_factor(te, cutoff)
        x_hat = a * x + (1 - a) * x_prev
        out.append(x_hat)
        x_prev, dx_prev = x_hat, dx_hat
    return np.array(out)


def test_one_scalar_group_is_the_papers_filter():
    rng = np.random.default_rng(0)
    xs = np.cumsum(rng.normal(0, 1, 200)) + np.where(np.arange(200) > 100, 30.0, 0.0)
    f = F.OneEuroFilter([[0]], min_cutoff=1.3, beta=0.07, d_cutoff=1.0, rate=30.0)
    got = np.array([f(np.array([x]))[0] for x in xs])
    np.testing.assert_allclose(got, _paper_one_euro(xs, 30.0, 1.3, 0.07, 1.0), rtol=1e-12, atol=1e-12)


def test_alpha_and_its_inverse():
    for a in (0.1, 0.5, 0.9):
        assert F.alpha(F.cutoff_for_alpha(a, 1 / 30), 1 / 30) == pytest.approx(a)
    # tau = 1 / (2 pi fc): at fc = Te / (2 pi)^-1 ... alpha = 1/2 when tau = Te
    assert F.alpha(30.0 / (2 * math.pi), 1 / 30) == pytest.approx(0.5)


def test_beta_zero_is_an_ema_and_groups_are_independent_and_rotation_invariant():
    rng = np.random.default_rng(1)
    xs = rng.normal(0, 1, (50, 5))
    a = 0.3
    f = F.OneEuroFilter([slice(0, 2), slice(2, 5)], min_cutoff=F.cutoff_for_alpha(a, 1 / 30), beta=0.0)
    ema = xs[0].copy()
    for i, x in enumerate(xs):
        y = f(x)
        if i:
            ema = a * x + (1 - a) * ema
        np.testing.assert_allclose(y, ema, atol=1e-12)
    # with beta > 0: one group's speed does not change the other's smoothing
    g1 = F.OneEuroFilter([slice(0, 2), slice(2, 5)], 1.0, 5.0)
    g2 = F.OneEuroFilter([slice(0, 2), slice(2, 5)], 1.0, 5.0)
    for i in range(30):
        x = np.zeros(5)
        x[2:] = np.sin(0.1 * i)
        y1 = g1(x)
        x[:2] = 10.0 * i  # fast motion in group 0 only
        y2 = g2(x)
        np.testing.assert_allclose(y1[2:], y2[2:], atol=1e-12)
    # rotating a group's coordinates rotates the output (the cutoff uses the velocity's norm)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    h1, h2 = F.OneEuroFilter([slice(0, 3)], 1.0, 2.0), F.OneEuroFilter([slice(0, 3)], 1.0, 2.0)
    for x in rng.normal(0, 3, (40, 3)).cumsum(axis=0):
        np.testing.assert_allclose(h1(x) @ q.T, h2(x @ q.T), atol=1e-9)


def test_still_jitter_falls_and_a_fast_ramp_is_followed():
    rng = np.random.default_rng(2)
    n = 120
    noise = rng.normal(0, 1.0, n)
    f = F.OneEuroFilter([[0]], min_cutoff=F.cutoff_for_alpha(0.3, 1 / 30), beta=0.5)
    still = np.array([f(np.array([v]))[0] for v in noise])
    second = lambda s: np.sqrt(np.mean(np.diff(s[20:], 2) ** 2))  # noqa: E731
    assert second(still) < 0.4 * second(noise)
    # a fast ramp (600 units/s): the output's lag behind the input is well under 1 sample at speed
    f.reset()
    ramp = 20.0 * np.arange(60)
    out = np.array([f(np.array([v]))[0] for v in ramp])
    lag = (ramp[30:] - out[30:]) / 20.0
    assert lag.max() < 1.0
    with pytest.raises(ValueError):
        F.OneEuroFilter([[0]], min_cutoff=0.0)


def test_tracker_filter_keeps_model_instances_and_restarts_on_detection():
    from pyengine.aam.track import Tracker

    from .test_fit import trained

    model = trained()
    tr = Tracker(model, backend="numpy", smoothing=0.6)
    fitter = tr.fitter
    rng = np.random.default_rng(3)
    base = fitter.shape_of(0, np.r_[np.zeros(4), rng.normal(0, 1, fitter.levels[0].basis.shape[1] - 4)])
    base = base + np.array([160.0, 120.0]) - base.mean(axis=0)
    outs = []
    for i in range(20):
        s = base + rng.normal(0, 0.3, base.shape) + np.array([0.2 * i, 0.0])
        outs.append(tr._smooth(s, "track" if i else "detect"))
    # the output is an instance of the fine level's shape model (its residual off the basis is tiny)
    c = fitter.project(0, outs[-1])
    assert np.abs(fitter.shape_of(0, c) - outs[-1]).max() < 1e-6
    # a detection restarts: the sample passes through as the model's projection of it
    s = base + 50.0
    got = tr._smooth(s, "detect")
    np.testing.assert_allclose(got, fitter.shape_of(0, fitter.project(0, s)), atol=1e-6)
    # the EMA smoother is still there
    tr2 = Tracker(model, backend="numpy", smoothing=0.5, smoother="ema")
    a, b = base, base + 2.0
    tr2._smooth(a, "detect")
    np.testing.assert_allclose(tr2._smooth(b, "track"), fitter.shape_of(0, fitter.project(0, base + 1.0)), atol=1e-6)
    with pytest.raises(ValueError):
        Tracker(model, backend="numpy", smoother="kalman")


def test_one_beta_per_group():
    a = 0.4
    f = F.OneEuroFilter([[0], [1]], min_cutoff=F.cutoff_for_alpha(a, 1 / 30), beta=(0.0, 50.0))
    ema = np.zeros(2)
    for i in range(20):
        x = np.array([float(i), float(i)])  # the same ramp in both groups
        y = f(x)
        ema = x if i == 0 else a * x + (1 - a) * ema
        assert y[0] == pytest.approx(ema[0])  # beta 0: the plain EMA
    assert x[1] - y[1] < 0.2 * (x[0] - y[0])  # beta 50: follows the ramp much closer
    with pytest.raises(ValueError):
        F.OneEuroFilter([[0], [1]], beta=(1.0, -1.0))
