"""The occlusion mask's cheaper passes (issue 13's cost target) give the same numbers as the
plain numpy they replace: the boolean-mask scatter, the one-pass keep (rint(255 (1 − m))), and
the One Euro filter's slice groups against its written-out equations."""

from __future__ import annotations

import math

import numpy as np

from pyengine.aam import occlusion
from pyengine.aam.filter import OneEuroFilter, alpha


def test_scatter_index_is_the_same_assignment_as_the_fancy_index():
    rng = np.random.default_rng(3)
    idx = np.sort(rng.choice(400, 150, replace=False))
    vals = rng.uniform(-1.0, 300.0, 150).astype(np.float32)
    a, b = np.zeros(400, np.uint8), np.zeros(400, np.uint8)
    a[idx] = np.clip(vals, 0, 255)
    at = occlusion._scatter_index(idx, 400)
    assert at.dtype == bool and at.sum() == 150
    b[at] = np.clip(vals, 0, 255)
    assert np.array_equal(a, b)
    shuffled = rng.permutation(idx)  # not increasing: kept as indices (a mask would reorder the values)
    assert np.array_equal(occlusion._scatter_index(shuffled, 400), shuffled)


def test_keep_on_grid_is_rint_of_255_times_one_minus_the_mask_at_the_samples():
    """On an affine grid map (each grid pixel at its own position) the samples are the mask's
    own values: the keep is ``rint(255 (1 − clip(m, 0, 1)))`` there, with a mask above 1 kept at 0."""
    import scipy.sparse as sp

    h = w = 4 * occlusion.GRID_STEP
    rng = np.random.default_rng(5)
    mask = rng.uniform(0.0, 1.02, (h, w)).astype(np.float32)
    pts = np.zeros((68, 2), np.float32)
    pts[1, 0] = 1.0  # grid pixel (x, y) = x · point 1 + y · point 2 (points 1, 2: the unit vectors)
    pts[2, 1] = 1.0
    ys, xs = np.mgrid[0:h, 0:w]
    rows = np.arange(h * w)
    gm = sp.csr_matrix((np.r_[xs.ravel(), ys.ravel()].astype(np.float64), (np.r_[rows, rows], np.r_[
        np.ones(h * w, int), np.full(h * w, 2)])), shape=(h * w, 68))  # fmt: skip
    fm = occlusion.FrameMask(mask, np.zeros(2), 1.0)
    got = fm.keep_on_grid(gm, h, w, pts)
    s = occlusion.GRID_STEP
    want = np.rint(255.0 * (1.0 - np.clip(mask[::s, ::s].astype(np.float64), 0.0, 1.0)))
    assert np.abs(got[::s, ::s].astype(float) - want).max() <= 0.0


def test_one_euro_with_slice_groups_follows_the_paper_per_group():
    """Two groups (a slice and an index list that is a range): each follows Eq. 1–5 with the
    norm of its own smoothed velocity, written out here with plain floats."""
    rng = np.random.default_rng(7)
    xs = np.cumsum(rng.normal(0.0, 1.0, (40, 5)), axis=0)
    f = OneEuroFilter([slice(0, 2), [2, 3, 4]], min_cutoff=1.2, beta=[0.05, 0.3], d_cutoff=1.0, rate=30.0)
    te = 1.0 / 30.0
    x_hat, dx_hat = None, None
    for x in xs:
        got = f(x, scale=2.0)
        if x_hat is None:
            x_hat, dx_hat = list(x), [0.0] * 5
        else:
            ad = alpha(1.0, te)
            dx_hat = [ad * (x[i] - x_hat[i]) / te + (1 - ad) * dx_hat[i] for i in range(5)]
            new = list(x_hat)
            for grp, beta in (((0, 1), 0.05), ((2, 3, 4), 0.3)):
                speed = math.sqrt(sum(dx_hat[i] ** 2 for i in grp)) / 2.0
                a = alpha(1.2 + beta * speed, te)
                for i in grp:
                    new[i] = a * x[i] + (1 - a) * x_hat[i]
            x_hat = new
        np.testing.assert_allclose(got, x_hat, rtol=1e-12, atol=1e-12)
