"""Eq. 16 colour transforms and Eq. 17 masks against their definitions."""

import json

import cv2
import numpy as np
import pytest

from pyengine.avatar import colour
from pyengine.avatar.colour import ColourDistribution
from pyengine.errors import ColourReferenceError, InputFileError


def _random_cov(rng, scales):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q @ np.diag(np.asarray(scales, dtype=np.float64) ** 2) @ q.T


def _sample(rng, mean, cov, n=20000):
    return rng.multivariate_normal(mean, cov, size=n)


@pytest.mark.parametrize("method", ["pca", "mk"])
def test_corrected_distribution_matches_reference(method):
    rng = np.random.default_rng(1)
    src_pixels = _sample(rng, [150, 90, 70], _random_cov(rng, [25, 9, 4]))
    ref = ColourDistribution(mean=np.array([200.0, 160.0, 130.0]), cov=_random_cov(rng, [14, 6, 2.5]))
    m = colour.correction_matrix(colour.distribution(src_pixels), ref, method)
    assert m.shape == (3, 4) and m.dtype == np.float32
    out = colour.distribution(colour.apply(m, src_pixels))
    np.testing.assert_allclose(out.mean, ref.mean, atol=1e-3)
    np.testing.assert_allclose(out.cov, ref.cov, atol=1e-3 * np.abs(ref.cov).max() + 2e-3)


def test_pca_matches_paper_composition():
    """T = T_Tj · T_Rj · T_S · T_Ri · T_Ti built from the five 4×4 transforms."""
    rng = np.random.default_rng(2)
    src = ColourDistribution(np.array([120.0, 80, 60]), _random_cov(rng, [20, 10, 3]))
    ref = ColourDistribution(np.array([190.0, 150, 120]), _random_cov(rng, [12, 7, 2]))
    li, ei = colour.sorted_eig(src.cov)
    lj, ej = colour.sorted_eig(ref.cov)
    ej = ej * np.sign(np.sum(ej * ei, axis=0))

    def h(a=np.eye(3), t=np.zeros(3)):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = a, t
        return m

    t = h(t=ref.mean) @ h(ej) @ h(np.diag(np.sqrt(lj / li))) @ h(ei.T) @ h(t=-src.mean)
    m = colour.pca_matrix(src, ref)
    x = rng.uniform(0, 255, size=(50, 3))
    np.testing.assert_allclose(colour.apply(m, x), (np.c_[x, np.ones(50)] @ t.T)[:, :3], atol=1e-3)


def test_same_distribution_maps_to_identity_with_near_degenerate_eigenvalue():
    """No channel flips: two of the three variances nearly equal, so the
    eigenvectors of that pair are arbitrary and differ between two samples of
    the same distribution; the map must still be (close to) the identity."""
    rng = np.random.default_rng(3)
    cov = np.diag([60.0, 59.9, 5.0])  # red and green almost the same spread
    mean = np.array([140.0, 110.0, 90.0])
    for seed in range(20):
        r = np.random.default_rng(seed)
        a = colour.distribution(_sample(r, mean, cov, 4000))
        b = colour.distribution(_sample(r, mean, cov, 4000))
        for method in ("pca", "mk"):
            m = colour.correction_matrix(a, b, method)
            assert np.all(np.diag(m[:, :3]) > 0.9), (method, m)
            np.testing.assert_allclose(m[:, :3], np.eye(3), atol=0.12)
            x = rng.uniform(60, 200, size=(20, 3))
            assert np.abs(colour.apply(m, x) - x).max() < 12.0


def test_sign_fix_never_flips_a_channel():
    """Principal axes on either side of the R–G diagonal: the per-matrix sign
    convention of an eigensolver picks opposite signs for them, and only the
    e_k(j)·e_k(i) > 0 fix keeps the map from mirroring colours."""

    def cov_at(deg):
        a = np.deg2rad(deg)
        e1 = np.array([np.cos(a), np.sin(a), 0.0])
        e2 = np.array([-np.sin(a), np.cos(a), 0.0])
        return 400 * np.outer(e1, e1) + 50 * np.outer(e2, e2) + 10 * np.diag([0, 0, 1.0])

    src = ColourDistribution(np.array([100.0, 100, 100]), cov_at(-44.0))
    ref = ColourDistribution(np.array([100.0, 100, 100]), 1.2 * cov_at(-46.0))
    _, ei = colour.sorted_eig(src.cov)
    _, ej = colour.sorted_eig(ref.cov)
    assert ei[:, 0] @ ej[:, 0] < 0  # the raw eigenvectors do point opposite ways
    m = colour.pca_matrix(src, ref)
    assert np.all(np.diag(m[:, :3]) > 1.0)
    np.testing.assert_allclose(m[:, :3], np.sqrt(1.2) * np.eye(3), atol=0.06)


def test_guarded_eigenvalues_keep_gain_finite():
    """A flat (single-colour) component would need infinite gain; the guard keeps it bounded."""
    flat = colour.distribution(np.tile([[120.0, 60.0, 50.0]], (100, 1)) + np.r_[0, 1e-9, 0])
    ref = ColourDistribution(np.array([200.0, 150, 120]), np.diag([100.0, 64, 36]))
    for method in ("pca", "mk"):
        m = colour.correction_matrix(flat, ref, method, max_gain=None)
        assert np.all(np.isfinite(m))
        assert np.linalg.svd(m[:, :3], compute_uv=False).max() == pytest.approx(20.0, rel=1e-3)  # sqrt(100 / 0.25)
        np.testing.assert_allclose(colour.apply(m, [[120.0, 60.0, 50.0]])[0], ref.mean, atol=1e-3)
        m = colour.correction_matrix(flat, ref, method)  # default: gains within [1/3, 3]
        assert np.linalg.svd(m[:, :3], compute_uv=False).max() <= 3.0 + 1e-5
        np.testing.assert_allclose(colour.apply(m, [[120.0, 60.0, 50.0]])[0], ref.mean, atol=1e-3)


def test_robust_distribution_ignores_a_minority_of_features():
    """Skin with 15 % dark brow pixels: the robust estimate is the skin's."""
    rng = np.random.default_rng(6)
    skin = rng.normal([200, 160, 140], [5, 4, 4], size=(1700, 3))
    brow = rng.normal([40, 30, 25], [6, 5, 5], size=(300, 3))
    x = np.vstack([skin, brow])
    plain = colour.distribution(x)
    robust = colour.robust_distribution(x)
    assert np.abs(plain.mean - skin.mean(0)).max() > 15
    np.testing.assert_allclose(robust.mean, skin.mean(0), atol=1.0)
    assert np.sqrt(np.diag(robust.cov)).max() < 6.0


def test_none_method_and_unknown_method():
    d = ColourDistribution(np.zeros(3), np.eye(3))
    assert colour.correction_matrix(d, d, "none") is None
    with pytest.raises(ValueError, match="pca"):
        colour.correction_matrix(d, d, "lab")


def test_reference_from_json_and_image(tmp_path):
    p = tmp_path / "skin.json"
    p.write_text(json.dumps({"mean": [200, 150, 120], "cov": [[30, 5, 0], [5, 20, 1], [0, 1, 10]]}))
    d = colour.load_reference(p)
    np.testing.assert_allclose(d.mean, [200, 150, 120])
    assert d.cov[0, 1] == 5
    rng = np.random.default_rng(5)
    rgb = np.clip(rng.normal([180, 120, 100], [10, 6, 4], size=(40, 40, 3)), 0, 255).astype(np.uint8)
    img = tmp_path / "patch.png"
    cv2.imwrite(str(img), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    d = colour.load_reference(img)
    np.testing.assert_allclose(d.mean, rgb.reshape(-1, 3).mean(0), atol=1e-9)
    np.testing.assert_allclose(d.cov, np.cov(rgb.reshape(-1, 3).T, bias=True), atol=1e-9)


def test_reference_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"mean": [1, 2], "cov": [[1]]}')
    with pytest.raises(ColourReferenceError, match="3 finite"):
        colour.load_reference(bad)
    notpsd = tmp_path / "np.json"
    notpsd.write_text('{"mean": [1, 2, 3], "cov": [[1, 0, 0], [0, -4, 0], [0, 0, 1]]}')
    with pytest.raises(ColourReferenceError, match="semi-definite"):
        colour.load_reference(notpsd)
    junk = tmp_path / "x.png"
    junk.write_bytes(b"not a png")
    with pytest.raises(ColourReferenceError, match="image"):
        colour.load_reference(junk)
    with pytest.raises(InputFileError):
        colour.load_reference(tmp_path / "missing.json")


def test_masks_sum_to_one_and_follow_eq17():
    m = colour.template_masks()
    np.testing.assert_array_equal(m.w_b + m.w_c, np.ones_like(m.w_c))
    assert m.w_c.min() >= 0.0 and m.w_c.max() == pytest.approx(1.0)
    inner = np.zeros_like(m.holes)
    for c in m.components.values():
        inner |= c
    assert np.all(m.w_c[~inner] == 0.0)  # kept inside the components' own coverage
    # deep inside a component the component wins; at its boundary the weight has ramped down
    dist = cv2.distanceTransform(np.pad((inner | m.holes).astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    assert np.all(m.w_c[inner & (dist > 8)] > 0.99)
    assert m.w_c[inner & (dist <= 1.5)].max() < 0.15
    # skin reference excludes the components and is well inside the silhouette
    assert not np.any(m.skin & inner) and np.all(m.silhouette[m.skin] == 1.0)


def test_blend_weights_literal_recipe():
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    w = colour.blend_weights(mask, inset=0)
    g = cv2.GaussianBlur(mask.astype(np.float32), (7, 7), 0, borderType=cv2.BORDER_CONSTANT)
    np.testing.assert_allclose(w, np.where(mask, g / g.max(), 0), atol=1e-6)


def test_silhouette_is_feathered():
    mask = np.zeros((60, 60), bool)
    mask[5:55, 5:55] = True
    a = colour.silhouette_alpha(mask, feather=6)
    assert np.all(a[~mask] == 0) and a[30, 30] == 1.0
    row = a[30, 5:15]
    assert np.all(np.diff(row) >= 0) and row[0] < 0.1 and row[-1] == 1.0
