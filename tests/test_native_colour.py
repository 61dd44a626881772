"""Eq. 16's robust colour statistics in Rust (``pyengine._native.robust_distributions`` via
``native_transfer.robust_distributions``) against the numpy reference
(``colour.robust_distributions``) and against their definition: the mean and covariance
of the pixels within Mahalanobis distance² ``cutoff`` of the estimate."""

import numpy as np
import pytest

from pyengine.avatar import colour, native_transfer

pytestmark = pytest.mark.skipif(
    native_transfer.robust_distributions({}, []) is None, reason="the native extension is not built"
)


def _boxes(rng):
    """Two boxes of (n, 4) float32 pixels: skin-like clusters with dark and bright features,
    a few negative values (the synthesis is not clipped below)."""
    out = {}
    for name, n, centre in (("face", 5000, (180.0, 130.0, 110.0)), ("mouth", 1500, (150.0, 90.0, 90.0))):
        x = rng.normal(centre, (12.0, 9.0, 8.0), size=(n, 3))
        feat = rng.random(n) < 0.15
        x[feat] = rng.normal((40.0, 30.0, 30.0), 10.0, size=(feat.sum(), 3))  # brows, lip lines
        x[:20] = -3.0
        box = np.empty((n, 4), np.float32)
        box[:, :3] = x
        box[:, 3] = 255.0
        out[name] = box
    return out


def _groups(rng, boxes):
    face_rows = np.arange(0, len(boxes["face"]), 3, dtype=np.int64)
    mouth_rows = rng.permutation(len(boxes["mouth"]))[:900].astype(np.int64)
    w = rng.random(len(mouth_rows))
    w[:50] = 0.0  # weight 0: never counts
    ring = np.arange(100, 700, dtype=np.int64)
    return [("face", face_rows, None), ("mouth", mouth_rows, w), ("face", ring, None)]


def _numpy(boxes, groups, **kw):
    def pixels(b, rows):
        return np.maximum(np.take(boxes[b], rows, axis=0), 0.0)[:, :3]

    return colour.robust_distributions([(pixels(b, r), w) for b, r, w in groups], **kw)


def test_native_robust_distributions_match_the_reference():
    rng = np.random.default_rng(3)
    boxes = _boxes(rng)
    groups = _groups(rng, boxes)
    got = native_transfer.robust_distributions(boxes, groups)
    want = _numpy(boxes, groups)
    assert len(got) == len(want) == 3
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.mean, w.mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g.cov, w.cov, rtol=1e-8, atol=1e-8)
        # and Eq. 16's matrix from them
        np.testing.assert_allclose(colour.pca_matrix(g, want[0]), colour.pca_matrix(w, want[0]), atol=1e-6)
    # a box that is not float32: the caller takes the numpy path
    assert native_transfer.robust_distributions({"face": boxes["face"].astype(np.float64)}, groups[:1]) is None


def test_native_robust_distributions_are_the_inliers_moments():
    """Iterated to convergence, the estimate is the weighted mean and covariance of the
    pixels within distance² ``cutoff`` of itself (written out with numpy.linalg)."""
    from pyengine import _native

    rng = np.random.default_rng(5)
    boxes = _boxes(rng)
    groups = _groups(rng, boxes)
    arrays = [boxes["face"], boxes["mouth"]]
    spec = [(0 if b == "face" else 1, r, w) for b, r, w in groups]
    means, covs = _native.robust_distributions(arrays, spec, 6.25, 60)
    for (b, rows, w), mu, cov in zip(groups, means, covs):
        x = np.maximum(boxes[b][rows, :3].astype(np.float64), 0.0)
        wt = np.ones(len(x)) if w is None else w
        x, wt = x[wt > 0], wt[wt > 0]
        g = cov + np.eye(3) * max(1e-6, 1e-6 * np.trace(cov))
        d2 = np.einsum("ni,ij,nj->n", x - mu, np.linalg.inv(g), x - mu)
        kept = d2 <= 6.25
        assert 0.5 < kept.mean() < 0.95  # the features are left out, most of the skin kept
        direct = colour.distribution(x[kept], wt[kept])
        np.testing.assert_allclose(mu, direct.mean, atol=1e-6)
        np.testing.assert_allclose(cov, direct.cov, atol=1e-5)
        assert np.linalg.norm(mu - np.average(x, axis=0, weights=wt)) > 5.0  # not the plain mean


def test_native_robust_distributions_argument_checks():
    from pyengine import _native

    box = np.zeros((10, 4), np.float32)
    rows = np.arange(10, dtype=np.int64)
    with pytest.raises(ValueError, match="at least two pixels"):
        _native.robust_distributions([box], [(0, rows[:1], None)])
    with pytest.raises(ValueError, match="row 10 out of range"):
        _native.robust_distributions([box], [(0, rows + 1, None)])
    with pytest.raises(ValueError, match="box 1 out of range"):
        _native.robust_distributions([box], [(1, rows, None)])
    with pytest.raises(ValueError, match="weights"):
        _native.robust_distributions([box], [(0, rows, np.ones(3))])
    with pytest.raises(ValueError, match="float32"):
        _native.robust_distributions([box.astype(np.float64)], [(0, rows, None)])


@pytest.mark.parametrize("kw", [{}, {"skin": "local"}, {"color_face": "avatar", "colour_smoothing": 0.0}])
def test_native_colour_in_the_transfer(subject_models, alice_performance, kw):
    """The streaming transfer's colour matrices with the Rust statistics and with numpy's."""
    from pyengine.avatar.transfer import Avatar

    parts = {"face": subject_models["ogre"], "mouth": subject_models["goblin"], "nose": subject_models["ogre"],
             "right_eye": subject_models["joker"], "left_eye": subject_models["joker"]}  # fmt: skip
    fast, ref = (Avatar(subject_models["alice"], parts, **kw) for _ in range(2))
    ref.native_colour = False
    for rgb, pts in alice_performance[0:30:10]:
        a, b = fast.layers(rgb, pts), ref.layers(rgb, pts)
        assert len(a) == len(b)
        n = 0
        for la, lb in zip(a, b):
            assert np.array_equal(la.texture, lb.texture)  # (the forehead blend's skin: the same median)
            assert (la.color is None) == (lb.color is None)
            if la.color is not None:
                np.testing.assert_allclose(la.color, lb.color, atol=1e-5)
                n += 1
        assert n >= 3  # (the foreign mouth and eyes at least)


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 1001])
def test_native_channel_medians_are_numpys(n):
    """The gain's centres and the forehead blend's skin: np.median of the same pixels, exactly
    (float32 pixels: the middle pair averaged in float32; wide: in float64)."""
    from pyengine.avatar.transfer import Avatar

    rng = np.random.default_rng(n)
    box = np.empty((3 * n + 5, 4), np.float32)
    box[:, :3] = rng.normal(120.0, 60.0, size=(len(box), 3))  # some below 0: clipped
    box[:, 3] = 255.0
    box[::7, 1] = 77.0  # ties
    rows = rng.permutation(len(box))[:n].astype(np.int64)
    skin = np.ascontiguousarray(np.abs(box[rows[::-1], :3]))
    got = native_transfer.channel_medians([(box, rows), (skin, None)])
    assert np.array_equal(got[0], colour.median_distribution(np.maximum(box[rows], 0.0)[:, :3]).mean)
    assert np.array_equal(got[1], colour.median_distribution(skin).mean)
    wide = native_transfer.channel_medians([(box, rows)], wide=True)[0]
    assert np.array_equal(np.clip(wide, 0, 255), Avatar._forehead_skin(box[rows, :3]))
    assert np.array_equal(got[0], np.median(np.maximum(box[rows, :3], 0.0), axis=0))  # and by definition


def test_native_channel_medians_argument_checks():
    from pyengine import _native

    v = np.zeros((4, 4), np.float32)
    with pytest.raises(ValueError, match="at least one pixel"):
        _native.channel_middles([(v, np.zeros(0, np.int64))])
    with pytest.raises(ValueError, match="row 4 out of range"):
        _native.channel_middles([(v, np.array([4], np.int64))])
    with pytest.raises(ValueError, match="RGB"):
        _native.channel_middles([(np.zeros((4, 2), np.float32), None)])
    assert native_transfer.channel_medians([(v.astype(np.float64), None)]) is None
