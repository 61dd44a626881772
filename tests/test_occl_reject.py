"""The robust fit's occluded triangles (pyengine.aam.fit.robust_reject_ref, kernel fit_level_robust):
a mesh triangle whose mean robust weight is below ROBUST_TRIANGLE_MIN is taken as occluded as a
whole, so the landmarks under an occluder do not drift after its flat texture and its edge."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit
from pyengine.aam import model as M
from pyengine.aam.track import Tracker
from pyengine.tools import synth

from .conftest import TRACK_SIZE
from .test_fit import _occluded, held_out, perturb, trained
from .test_opencl import needs_cl


def test_reject_zeroes_every_triangle_whose_mean_weight_is_below_the_threshold():
    model = trained()
    ld = fit.precompute(model.levels[0], robust="tukey")
    tri = np.asarray(model.levels[0].pixel_tri)
    rng = np.random.default_rng(4)
    w = rng.uniform(0.6, 1.0, (2, ld.P))
    w[1, tri == tri[0]] = 0.1  # one triangle of face 1 occluded
    got = fit.robust_reject_ref(w, ld, 0.8)
    for f in range(2):
        for t in np.unique(tri):
            px = tri == t
            mean = w[f, px].sum() / px.sum()  # the definition: the triangle's mean weight
            want = np.zeros(px.sum()) if mean < 0.8 else w[f, px]
            np.testing.assert_array_equal(got[f, px], want)
    assert np.all(got[1, tri == tri[0]] == 0)
    np.testing.assert_array_equal(fit.robust_reject_ref(w, ld, 0.0), w)  # 0: off
    assert fit.ROBUST_TRIANGLE_MIN < 0.915  # below the mean Tukey weight of Gaussian residuals


@needs_cl
def test_the_kernel_occludes_the_same_triangles_as_the_numpy_loop():
    model = trained()
    imgs, truths = held_out()
    imgs = [_occluded(i, s, 0.3, k) for k, (i, s) in enumerate(zip(imgs[:6], truths[:6]))]
    rng = np.random.default_rng(12)
    shapes = np.stack([perturb(model, s, rng, 0.03, 3.0, 0.02) for s in truths[:6]])
    fc = fit.Fitter(model, backend="opencl", robust="tukey")
    per_face, origins = fc._level_images(imgs, shapes)
    ld, lv = fc.data[0], fc.levels[0]
    assert ld.reject == fit.ROBUST_TRIANGLE_MIN > 0
    c = fc.project(0, M.to_level(shapes - origins[:, None, :], lv.image_scale))
    div = np.zeros(len(imgs), dtype=bool)
    args = (0, 0.2, 30, 0.05, 3, "similarity", True)
    ims = [pf[0] for pf in per_face]
    want = fit.fit_level_ref(ld, ims, c, div, *args)
    got = fc.kernels.fit_levels([(ld.device, args, None)], [[im] for im in ims], c, div)[0]
    moved = np.abs(fc.shape_of(0, got.c) - fc.shape_of(0, want.c)).max(axis=(1, 2))
    assert moved.max() < 0.05
    # the rejection does something on these faces: without it the numpy loop ends elsewhere
    ld_off = fit.precompute(lv, robust="tukey", reject=0.0)
    off = fit.fit_level_ref(ld_off, ims, c, div, *args)
    assert np.abs(fc.shape_of(0, off.c) - fc.shape_of(0, want.c)).max() > 0.2
    # and a kernel built with reject 0 follows the numpy loop without it
    kern_off = fit.Fitter(model, backend="opencl", robust="tukey", robust_reject=0.0).data[0].device
    got_off = fc.kernels.fit_levels([(kern_off, args, None)], [[im] for im in ims], c, div)[0]
    assert np.abs(fc.shape_of(0, got_off.c) - fc.shape_of(0, off.c)).max() < 0.05


def test_landmarks_under_a_bar_drift_less_and_clean_tracking_is_unchanged(tracking_model):
    """Tracked through a flat bar over the lower 30 % of the face (known landmarks, a
    performance the model was not trained on): the landmarks under the bar and the others are
    closer to the truth with the occluded triangles rejected; on the clean frames the fit is the same."""
    perf = list(synth.performance("alice", n_frames=30, seed=3, size=TRACK_SIZE))
    truths = np.array([p for _, p in perf])
    clean = [f for f, _ in perf]
    bar = [_occluded(f, s, 0.3, 0) for f, s in perf]
    lo, hi = truths[..., 1].min(axis=1, keepdims=True), truths[..., 1].max(axis=1, keepdims=True)
    hidden = truths[..., 1] >= hi - 0.3 * (hi - lo)  # (frames, 68) the landmarks under the bar

    def errors(reject, frames):
        tr = Tracker(tracking_model, backend="numpy", robust="tukey", robust_reject=reject)
        out = []
        for f, s in zip(frames, truths):
            r = tr.step(f)
            eye = np.linalg.norm(s[45] - s[36])
            out.append(np.linalg.norm(r.shape - s, axis=1) / eye if r.tracked else np.full(68, np.nan))
        return np.array(out)

    on, off = errors(fit.ROBUST_TRIANGLE_MIN, bar), errors(0.0, bar)
    assert np.isfinite(on[:, 0]).mean() >= np.isfinite(off[:, 0]).mean()
    assert np.nanmean(on[hidden]) < 0.8 * np.nanmean(off[hidden])
    assert np.nanmean(on[~hidden]) < np.nanmean(off[~hidden])
    c_on, c_off = np.nanmean(errors(fit.ROBUST_TRIANGLE_MIN, clean)), np.nanmean(errors(0.0, clean))
    assert c_on == pytest.approx(c_off, rel=0.05)


def test_the_shape_prior_step_is_the_least_squares_solution_of_the_stacked_system():
    """With unit weights the robust Hessian is SDᵀSD exactly, and the step with the prior is the
    least-squares solution of [SDᵀ; √Λ] Δc ≈ [r; √Λ c] (the residual and the prior's rows stacked),
    Λ = μ σ² / (s sd_k)² on the shape modes, s the pose's scale."""
    model = trained()
    ld = fit.precompute(model.levels[0], robust="tukey")
    assert ld.prior == fit.ROBUST_SHAPE_PRIOR > 0 and ld.K > 4
    rng = np.random.default_rng(7)
    r = rng.normal(0, 5, (2, ld.P))
    c = rng.normal(0, 3, (2, ld.K))
    c[:, :4] = 0.0
    c[1, 0] = 0.4  # face 1 at another scale
    sigma = np.array([4.0, 6.0])
    got = fit.robust_step_ref(ld, r, np.ones_like(r), ld.K, c, sigma)
    sd = np.asarray(model.levels[0].shape_sd)
    for f in range(2):
        a1, b = (ld.sim @ c[f, :4])[:2]
        lam = ld.prior * sigma[f] ** 2 / ((1 + a1) ** 2 + b**2) / sd**2
        A = np.concatenate([ld.SD.T, np.concatenate([np.zeros((ld.K - 4, 4)), np.diag(np.sqrt(lam))], axis=1)])
        y = np.concatenate([r[f], np.sqrt(lam) * c[f, 4:]])
        want = np.linalg.lstsq(A, y, rcond=None)[0]
        np.testing.assert_allclose(got[f], want, rtol=2e-5, atol=1e-7)  # (the step's ridge of 1e-6)
    # without c and σ (or μ = 0) it is the plain robust step
    np.testing.assert_allclose(fit.robust_step_ref(ld, r, np.ones_like(r), ld.K), r @ ld.R.T, rtol=2e-5, atol=1e-6)
