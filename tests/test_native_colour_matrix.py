"""Eq. 16's PCA colour matrix in Rust (``pyengine._native.pca_matrix`` via
``colour.pca_matrix_native``) against the numpy reference (``colour.pca_matrix``) and
against its definition: ``x' = μ_t + A (x − μ_s)`` with ``A Σ_s Aᵀ = Σ_t`` (no guard or
gain bound reached), ``A`` the symmetric ``Σ_t^½ / σ`` for an isotropic source, the gains
bounded to ``[1/3, 3]`` along the eigen-axes."""

import numpy as np
import pytest

from pyengine.avatar import colour

pytestmark = pytest.mark.skipif(colour._NATIVE_PCA is None, reason="the native extension is not built")


def _dist(rng, scale=(40.0, 15.0, 4.0), mean=None):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    cov = (q * np.asarray(scale) ** 2) @ q.T
    mu = rng.uniform(40, 220, 3) if mean is None else np.asarray(mean, float)
    return colour.ColourDistribution(mean=mu, cov=cov)


def _parts(m):
    a = np.asarray(m, np.float64)[:, :3]
    return a, np.asarray(m, np.float64)[:, 3] * 255.0


def test_native_pca_matrix_matches_the_reference():
    """Random pairs, including near-degenerate spectra (blocks aligned to the other basis),
    flat components (guards), gains past the bound and unbounded. (An exactly isotropic
    distribution is left to the test below: its eigenbasis is whatever the solver's rounding
    gives, numpy's as much as Rust's, and a degenerate block of the other distribution is
    aligned to that arbitrary basis, so neither result is defined beyond its covariance.)"""
    rng = np.random.default_rng(3)
    scales = [(40.0, 15.0, 4.0), (20.0, 19.0, 3.0), (10.0, 9.5, 9.2), (30.0, 0.2, 0.1), (5.0, 4.9, 4.8),
              (60.0, 8.0, 7.5), (1.0, 0.5, 0.01)]  # fmt: skip
    n = 0
    for s1 in scales:
        for s2 in scales:
            for mg in (3.0, None):
                a, b = _dist(rng, s1), _dist(rng, s2)
                want = colour.pca_matrix(a, b, max_gain=mg)
                got = colour.pca_matrix_native(a, b, max_gain=mg)
                assert got.dtype == np.float32 and got.shape == (3, 4)
                np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"{s1} -> {s2}, max_gain {mg}")
                n += 1
    assert n == 2 * len(scales) ** 2


def test_native_pca_matrix_maps_the_source_covariance_onto_the_target():
    rng = np.random.default_rng(5)
    for _ in range(20):
        src = _dist(rng, rng.uniform([25, 12, 3], [35, 18, 6]))
        ref = _dist(rng, rng.uniform([25, 12, 3], [35, 18, 6]))  # gains within [1/3, 3]: no bound reached
        a, t = _parts(colour.pca_matrix_native(src, ref))
        np.testing.assert_allclose(a @ src.cov @ a.T, ref.cov, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(a @ src.mean + t, ref.mean, atol=1e-3)  # μ_s ↦ μ_t


def test_native_pca_matrix_of_an_isotropic_source_is_the_targets_square_root():
    """An isotropic source has no preferred axes (one degenerate block): its basis is taken
    from the target's, so A = Σ_t^½ / σ (symmetric, no rotation of colours)."""
    rng = np.random.default_rng(7)
    src = colour.ColourDistribution(mean=np.array([120.0, 100.0, 90.0]), cov=np.eye(3) * 20.0**2)
    ref = _dist(rng, (45.0, 25.0, 12.0))
    a, _ = _parts(colour.pca_matrix_native(src, ref))
    lam, e = np.linalg.eigh(ref.cov)
    np.testing.assert_allclose(a, (e * np.sqrt(lam)) @ e.T / 20.0, atol=1e-5)


def test_native_pca_matrix_bounds_the_gains():
    """A flat source against a contrasty target: each eigen-axis' gain stops at 3."""
    rng = np.random.default_rng(9)
    src, ref = _dist(rng, (4.0, 2.0, 1.0)), _dist(rng, (60.0, 40.0, 20.0))
    a, _ = _parts(colour.pca_matrix_native(src, ref))
    assert np.allclose(np.linalg.svd(a, compute_uv=False), 3.0, atol=1e-5)
    a, _ = _parts(colour.pca_matrix_native(src, ref, max_gain=None))
    assert np.allclose(np.sort(np.linalg.svd(a, compute_uv=False)), [15.0, 20.0, 20.0], atol=1e-4)


def test_native_pca_matrix_argument_checks():
    from pyengine import _native

    with pytest.raises(ValueError, match="24"):
        _native.pca_matrix(np.zeros(23))
