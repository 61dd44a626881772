"""Eq. 16 colour transforms and Eq. 17 masks against their definitions."""

import json

import cv2
import numpy as np
import pytest
from scipy import ndimage

from pyengine.aam.landmarks import INNER_COMPONENTS, canonical_template
from pyengine.aam.warp import rasterize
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
    # the definition of the transfer: the mapped pixels' sample mean and covariance are the reference's
    out = src_pixels @ m[:, :3].T.astype(np.float64) + 255.0 * m[:, 3]  # x' = M x + 255 t on 0..255 colours
    np.testing.assert_allclose(colour.apply(m, src_pixels), out, atol=1e-9)
    np.testing.assert_allclose(out.mean(axis=0), ref.mean, atol=1e-3)
    np.testing.assert_allclose(np.cov(out.T, bias=True), ref.cov, atol=1e-3 * np.abs(ref.cov).max() + 2e-3)


def test_pca_matches_paper_composition():
    """T = T_Tj · T_Rj · T_S · T_Ri · T_Ti built from the five 4×4 transforms."""
    rng = np.random.default_rng(2)
    src = ColourDistribution(np.array([120.0, 80, 60]), _random_cov(rng, [20, 10, 3]))
    ref = ColourDistribution(np.array([190.0, 150, 120]), _random_cov(rng, [12, 7, 2]))
    li, ei = np.linalg.eigh(src.cov)  # ascending, any signs: the same pairing in both, then e_k(j)·e_k(i) > 0
    lj, ej = np.linalg.eigh(ref.cov)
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


def _coverage(tris):
    t = canonical_template()
    return rasterize(t.points, tris, t.grid_shape).mask()


def _gaussian(img, n):
    """The n×n Gaussian (OpenCV's n-tap kernel, zero outside the image) by scipy's separable convolution."""
    k = cv2.getGaussianKernel(n, 0).ravel()
    g = ndimage.convolve1d(img.astype(np.float64), k, axis=0, mode="constant", cval=0.0)
    return ndimage.convolve1d(g, k, axis=1, mode="constant", cval=0.0)


@pytest.mark.parametrize("foreign", [False, True])
def test_component_weight_is_the_gaussian_of_the_component_mask(foreign):
    """Eq. 17's W_c recomputed with scipy from the template mesh: the binary
    mask of the components (the openings and the outside of the face count
    as component: the ramp is only where a component meets bare face), inset
    by the kernel's radius, the paper's 7×7 Gaussian scaled from its faces' 220 px
    to the template's 256 px jaw width (the next odd size), normalised to
    [0, 1], faded with the silhouette, kept inside the components' own coverage.
    ``foreign``: the same with the wider kernel of components from other subjects."""
    t = canonical_template()
    jaw = np.linalg.norm(t.points[16] - t.points[0])
    n = int(np.ceil(7 * jaw / 220)) | 1
    assert colour.BLEND_KSIZE == n == 9
    if foreign:
        n = colour.FOREIGN_KSIZE
        assert n == 11
    m = colour.template_masks(ksize=n)
    inner = np.any([_coverage(t.component_triangles[c]) for c in INNER_COMPONENTS], axis=0)
    holes = np.any([_coverage(tris) for tris in t.hole_triangles.values()], axis=0)
    face = _coverage(t.triangles)
    region = inner | holes | ~face
    ellipse = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (n, n)).astype(bool)
    g = _gaussian(ndimage.binary_erosion(region, structure=ellipse, border_value=1), n)
    assert g.min() == 0.0 and g.max() == pytest.approx(1.0)  # bare-face pixels far from any component, and deep inside
    g = (g - g.min()) / (g.max() - g.min())
    d = ndimage.distance_transform_edt(np.pad(face, 1))[1:-1, 1:-1]  # to the nearest pixel outside the face
    u = np.clip((d - 0.5) / colour.FACE_FEATHER, 0.0, 1.0)
    fade = u * u * (3 - 2 * u)  # the silhouette: smoothstep over the face layer's feather (18 px)
    want = np.where(inner & ~holes, g * fade, 0.0)
    # exact away from the silhouette; along it, OpenCV's 5×5-mask distance differs a little from the exact one
    off = fade == 1.0
    assert off[inner].mean() > 0.6  # (the eyes reach the silhouette at the brows)
    np.testing.assert_allclose(m.w_c[off], want[off], atol=1e-5)
    np.testing.assert_allclose(m.w_c, want, atol=0.05)
    assert np.all(m.w_c <= m.silhouette + 1e-6)  # a component fades out with the face at the silhouette
    # the properties that make it Eq. 17: in [0, 1], zero off the components and in the openings, one deep inside
    assert m.w_c.dtype == np.float32 and m.w_c.min() == 0.0 and m.w_c.max() == pytest.approx(1.0)
    assert np.all(m.w_c[~inner | holes] == 0.0)
    inside = ndimage.distance_transform_edt(inner | holes)  # to the nearest pixel of neither
    assert np.all(m.w_c[inner & (inside > n + 1) & off] > 0.99)  # (off the silhouette's fade)
    assert m.w_c[inner & ~holes & (inside <= 1.5) & off].max() < 0.15  # ramped down where the bare face begins
    # the bare face's weight W_b is the rest: all of it on the skin, none deep inside a component
    np.testing.assert_allclose(m.w_b[m.skin], 1.0)
    assert np.all(m.w_b[inner & (inside > n + 1) & off] < 0.01)
    # skin reference excludes the components and is well inside the silhouette
    assert not np.any(m.skin & inner) and np.all(m.silhouette[m.skin] == 1.0)


def test_blend_weights_literal_recipe():
    """inset=0: the Gaussian of the mask itself, normalised, kept inside the
    mask. On a square the 2-D Gaussian is the product of two 1-D profiles:
    41/64 at an edge (the centre tap and one side, 9 + 7 + 3.5 + 1 of 32),
    (41/64)² at a corner, 1 from 3 pixels in."""
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    w = colour.blend_weights(mask, inset=0)
    k = np.array([1, 3.5, 7, 9, 7, 3.5, 1]) / 32  # OpenCV's 7-tap Gaussian
    side = np.convolve(np.r_[np.zeros(10), np.ones(20), np.zeros(10)], k, mode="same")
    np.testing.assert_allclose(w, np.where(mask, np.outer(side, side), 0.0), atol=1e-6)
    assert w[20, 10] == pytest.approx(41 / 64, abs=1e-6) and w[10, 10] == pytest.approx((41 / 64) ** 2, abs=1e-6)
    assert np.all(w[13:27, 13:27] == pytest.approx(1.0, abs=1e-6)) and np.all(w[~mask] == 0)
    assert w[20, 11] == pytest.approx(1 - 4.5 / 32, abs=1e-6) and w[20, 12] == pytest.approx(1 - 1 / 32, abs=1e-6)
    # the default inset ends the ramp at the mask's edge: the erosion by the 7×7 ellipse, then the same blur
    w3 = colour.blend_weights(mask)
    core = np.zeros_like(mask)
    core[13:27, 13:27] = True  # a square eroded by the ellipse (its rows and columns reach 3 px) is 3 px smaller
    g = _gaussian(core, 7)
    np.testing.assert_allclose(w3, np.where(mask, g / g.max(), 0.0), atol=1e-6)
    assert w3[20, 10] == pytest.approx(1 / 32, abs=1e-6) and w3[20, 16] == pytest.approx(1.0, abs=1e-6)


def test_silhouette_is_feathered():
    mask = np.zeros((60, 60), bool)
    mask[5:55, 5:55] = True
    a = colour.silhouette_alpha(mask, feather=6)
    assert np.all(a[~mask] == 0) and a[30, 30] == 1.0
    row = a[30, 5:15]
    assert np.all(np.diff(row) >= 0) and row[0] < 0.1 and row[-1] == 1.0
