"""Project-out IC fitting (pyengine.aam.fit): numpy references, precompute maths,
convergence from perturbed starts, quality score, batching."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from pyengine.aam import fit, landmarks, warp
from pyengine.aam import model as M
from pyengine.tools import synth

# ---------------------------------------------------------------------------
# a small synthetic subject: a textured face mesh drawn at known landmarks


@lru_cache(maxsize=1)
def _texture() -> np.ndarray:
    import cv2

    t = landmarks.canonical_template()
    h, w = t.grid_shape
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 6)
    img = np.clip((base - base.mean()) * 3 + 150, 0, 255)
    for i in range(17, 68):
        x, y = t.points[i]
        cv2.circle(img, (int(x), int(y)), 5, (40, 30, 30), -1)
    return img.astype(np.float64)


def faces(n: int, seed: int, size=(240, 320), face=70.0):
    """``n`` RGB images of one subject under random expressions and poses, with their landmarks."""
    t = landmarks.canonical_template()
    tex = _texture()
    rng = np.random.default_rng(seed)
    imgs, shapes = [], []
    for _ in range(n):
        e = synth.Expression(
            mouth_open=rng.uniform(0, 0.8), smile=rng.uniform(0, 1), brows=rng.uniform(-1, 1),
            eyes_closed=rng.uniform(0, 0.5),
        )  # fmt: skip
        s = synth.similarity(
            synth.face_shape(synth.Geometry(), e),
            face * (1 + rng.uniform(-0.1, 0.1)),
            rng.uniform(-10, 10),
            size[1] / 2 + rng.uniform(-20, 20),
            size[0] / 2 + rng.uniform(-15, 15),
        )
        fimg, mask = warp.warp_to_frame(tex, t.points, s, t.triangles, size)
        bg = 90.0 + rng.normal(0, 3, size + (3,))
        imgs.append(np.clip(np.where(mask[..., None], fimg, bg), 0, 255).astype(np.uint8))
        shapes.append(s)
    return imgs, shapes


@lru_cache(maxsize=4)
def trained(n_levels: int = 2) -> M.Model:
    imgs, shapes = faces(16, 1)
    return M.train(imgs, shapes, M.TrainingConfig(n_levels=n_levels), progress=False)


@lru_cache(maxsize=1)
def held_out():
    return faces(12, 7)


def perturb(model: M.Model, truth: np.ndarray, rng, scale=0.05, rot=5.0, shift=0.04) -> np.ndarray:
    """The model's mean shape aligned to ``truth``, then moved by a random similarity."""
    init = M.align_to(model.levels[0].s0, truth)
    c = init.mean(axis=0)
    size = float(np.ptp(truth, axis=0).max())
    t = c + rng.uniform(-shift, shift, 2) * size
    return synth.similarity(init - c, 1 + rng.uniform(-scale, scale), rng.uniform(-rot, rot), t[0], t[1])


# ---------------------------------------------------------------------------
# numpy references


def test_gradient_ref_central_inside_one_sided_at_the_border():
    yy, xx = np.mgrid[0:6, 0:7].astype(np.float64)
    img = 3.0 * xx - 2.0 * yy + 0.5 * xx**2
    mask = np.zeros((6, 7), dtype=bool)
    mask[1:5, 1:6] = True
    gx, gy = fit.gradient_ref(img, mask)
    # central differences inside: exact for the quadratic in x
    assert gx[2, 3] == pytest.approx(3.0 + 1.0 * 3)
    assert gy[2, 3] == pytest.approx(-2.0)
    # left border of the mask (x=1): one-sided forward difference
    assert gx[2, 1] == pytest.approx(img[2, 2] - img[2, 1])
    assert gx[2, 5] == pytest.approx(img[2, 5] - img[2, 4])
    assert gy[1, 3] == pytest.approx(img[2, 3] - img[1, 3])
    # an isolated pixel has no gradient
    lone = np.zeros((3, 3), dtype=bool)
    lone[1, 1] = True
    assert fit.gradient_ref(img[:3, :3], lone)[0][1, 1] == 0.0


def test_jacobian_is_the_derivative_of_the_warp():
    lv = trained().levels[0]
    ld = fit.precompute(lv)
    tris = landmarks.canonical_template().triangles
    raster = warp.Raster(lv.frame_shape, lv.pixel_index, lv.pixel_tri, lv.pixel_bary)
    c = np.random.default_rng(0).normal(0, 3, ld.K)
    base = raster.positions(lv.s0 + (lv.basis @ c).reshape(68, 2), tris)
    # x(c) = x0 + J c reproduces the piecewise-affine warp of the shape s0 + Bc
    lin = ld.x0.T + np.einsum("kdp,k->pd", ld.J, c)
    np.testing.assert_allclose(lin, base, atol=1e-9)
    for k in (0, 3, ld.K - 1):
        dc = np.zeros(ld.K)
        dc[k] = 1e-3
        moved = raster.positions(lv.s0 + (lv.basis @ (c + dc)).reshape(68, 2), tris)
        np.testing.assert_allclose((moved - base) / 1e-3, ld.J[k].T, atol=1e-6)


def test_update_matrix_is_projected_out_gauss_newton():
    ld = fit.precompute(trained().levels[0])
    # R SDᵀ = I (R = H⁻¹ SDᵀ) and R annihilates the appearance span, constant and A0 included
    np.testing.assert_allclose(ld.R @ ld.SD.T, np.eye(ld.K), atol=1e-8)
    assert np.abs(ld.R @ ld.Q).max() < 1e-9 * np.abs(ld.R).max() * ld.P
    assert np.abs(ld.R @ np.ones(ld.P)).max() < 1e-8
    np.testing.assert_allclose(ld.H, ld.SD @ ld.SD.T, rtol=1e-10)
    np.testing.assert_allclose(ld.Q.T @ ld.Q, np.eye(ld.Q.shape[1]), atol=1e-10)


def test_level_transfer_carries_the_shape_through_image_coordinates():
    model = trained(3)
    f = fit.Fitter(model, backend="numpy")
    rng = np.random.default_rng(12)
    for li in (2, 1):
        c = f.project(li, model.levels[li].s0 + rng.normal(0, 2, (4, 68, 2)) + [30.0, 20.0])
        image = M.from_level(f.shape_of(li, c), model.levels[li].image_scale) + [17.0, 9.0]  # any crop origin
        want = f.project(li - 1, M.to_level(image - [17.0, 9.0], model.levels[li - 1].image_scale))
        xf = fit.LevelTransfer.between(model.levels[li], model.levels[li - 1])
        np.testing.assert_allclose(xf(c), want, atol=1e-9)


def test_warp_error_ref_matches_warp_sample():
    lv = trained().levels[0]
    ld = fit.precompute(lv)
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 255, (150, 170))
    c = fit.Fitter(lv, backend="numpy").project(0, lv.s0 + [20.0, 15.0])[None, :] + rng.normal(0, 1, (1, ld.K))
    got = fit.warp_error_ref([img], [0], c, ld.x0, ld.J, lv.A0)[0] + lv.A0
    raster = warp.Raster(lv.frame_shape, lv.pixel_index, lv.pixel_tri, lv.pixel_bary)
    shape = lv.s0 + (lv.basis @ c[0]).reshape(68, 2)
    want = warp.sample(img, shape, landmarks.canonical_template().triangles, raster)
    np.testing.assert_allclose(got, want, atol=1e-8)


# ---------------------------------------------------------------------------
# fitting


@pytest.mark.parametrize("composition", ["similarity", "first_order"])
def test_fit_converges_from_perturbed_starts(composition):
    model = trained()
    imgs, truths = held_out()
    rng = np.random.default_rng(2)
    inits = [perturb(model, s, rng) for s in truths]
    f = fit.Fitter(model, backend="numpy", composition=composition)
    res = f.fit_batch(imgs, inits)
    from_truth = f.fit_batch(imgs, truths)
    caps = f.max_iters[::-1]  # level_iterations are coarse first, max_iters fine first
    for r, t, s, s_init in zip(res, from_truth, truths, inits):
        e0 = landmarks.normalised_error(s_init, s)
        e1 = landmarks.normalised_error(r.shape, s)
        assert e1 < 0.5 * e0  # better than the start ...
        assert e1 < 0.02  # ... and at the subject's noise floor
        assert r.converged and not r.diverged and r.stop == "tolerance"
        assert 0.0 <= r.quality < 0.5
        assert r.appearance.shape == (model.levels[0].A.shape[1],)
        assert len(r.level_iterations) == 2 and r.iterations == sum(r.level_iterations)
        # off the optimum every level iterates, within its cap (measured: 6-11 fine, 2-6 coarse of 30)
        assert all(0 < n <= cap for n, cap in zip(r.level_iterations, caps)), r.level_iterations
        # started at the truth, each level converges in a few iterations (measured: 2-3), to the same optimum
        assert t.converged and all(0 < n <= 4 for n in t.level_iterations), t.level_iterations
        assert t.iterations < r.iterations
        assert landmarks.normalised_error(r.shape, t.shape) < 0.005


def test_fit_from_large_perturbations_with_a_three_level_pyramid():
    model = trained(3)
    imgs, truths = held_out()
    rng = np.random.default_rng(3)
    inits = [perturb(model, s, rng, 0.10, 10.0, 0.08) for s in truths]
    res = fit.fit_batch(model, imgs, inits, backend="numpy")
    errs = [landmarks.normalised_error(r.shape, s) for r, s in zip(res, truths)]
    assert np.mean(np.array(errs) < 0.05) >= 0.9


def test_quality_separates_good_and_bad_fits_and_ignores_gain_and_bias():
    model = trained()
    imgs, truths = held_out()
    f = fit.Fitter(model, backend="numpy", max_iters=0)  # evaluate the start, no iterations
    good = f.fit(imgs[0], truths[0])
    bad = f.fit(imgs[0], truths[0] + [12.0, -9.0])
    assert 0.0 <= good.quality < bad.quality <= 1.0
    bright = np.clip(imgs[0].astype(np.float64) * 0.8 + 30, 0, 255).astype(np.uint8)
    assert f.fit(bright, truths[0]).quality == pytest.approx(good.quality, abs=0.02)
    # λ are the appearance parameters of the warped texture
    lv = model.levels[0]
    raster = warp.Raster(lv.frame_shape, lv.pixel_index, lv.pixel_tri, lv.pixel_bary)
    grey = M.to_grey(imgs[0])  # the fine level looks at the full-size grey image (image_scale 1)
    tex = warp.sample(grey, good.shape, landmarks.canonical_template().triangles, raster)
    np.testing.assert_allclose(good.appearance, lv.A.T @ (tex - lv.A0), atol=1e-3)  # float32 level images


def test_similarity_composition_maps_the_update_through_the_pose():
    lv = trained().levels[0]
    f = fit.Fitter(lv, backend="numpy")
    K = f.data[0].K
    rng = np.random.default_rng(9)
    pose = synth.similarity(lv.s0 - lv.s0.mean(0), 1.7, 25.0, 160.0, 120.0)  # scaled 1.7, rotated 25°
    c = f.project(0, pose)[None, :]
    c[0, 4:] = rng.normal(0, 2, K - 4)  # plus some expression
    dc = rng.normal(0, 1, c.shape)
    got = f.compose(0, c, dc)
    # explicit: every landmark moves by −M (BΔc)_v, M the linear part of the pose
    sim_only = c.copy()
    sim_only[0, 4:] = 0.0
    m, _ = M.similarity_fit(lv.s0, f.shape_of(0, sim_only[0]))
    assert np.hypot(*m[:, 0]) == pytest.approx(1.7) and np.degrees(np.arctan2(m[1, 0], m[0, 0])) == pytest.approx(25)
    s_new = f.shape_of(0, c[0]) - (lv.basis @ dc[0]).reshape(68, 2) @ m.T
    np.testing.assert_allclose(got[0], f.project(0, s_new), atol=1e-8)
    assert np.allclose(fit.Fitter(lv, backend="numpy", composition="first_order").compose(0, c, dc), c - dc)


def test_residual_safeguard_and_similarity_first_stage():
    model = trained()
    imgs, truths = held_out()
    ld = fit.precompute(model.levels[1])
    np.testing.assert_allclose(ld.R4 @ ld.SD[:4].T, np.eye(4), atol=1e-8)  # the similarity-alone update
    # from the truth, many iterations do not creep away: the best iterate is kept
    f = fit.Fitter(model, backend="numpy", max_iters=60, tol=1e-9)
    for img, s in zip(imgs[:4], truths[:4]):
        r = f.fit(img, s)
        # measured 7-8 iterations (2 coarse, then the fine level stalls at its minimum) of up to 2 × 60
        assert r.stop in ("stalled", "tolerance") and r.converged and r.iterations < 15
        assert landmarks.normalised_error(r.shape, s) < 0.02
    # the stage can be switched off; both converge from a small perturbation
    rng = np.random.default_rng(8)
    init = perturb(model, truths[4], rng)
    for sf in (True, False):
        r = fit.Fitter(model, backend="numpy", similarity_first=sf).fit(imgs[4], init)
        assert landmarks.normalised_error(r.shape, truths[4]) < 0.02


def test_zero_iterations_return_the_projected_start():
    model = trained()
    imgs, truths = held_out()
    r = fit.Fitter(model, backend="numpy", max_iters=0).fit(imgs[1], truths[1])
    assert r.iterations == 0 and not r.converged
    # the start projected onto the model (similarity + shape modes) is close to the truth
    assert landmarks.normalised_error(r.shape, truths[1]) < 0.02


def test_batch_equals_single_fits_and_mixed_image_sizes():
    model = trained()
    imgs, truths = held_out()
    rng = np.random.default_rng(4)
    inits = [perturb(model, s, rng) for s in truths[:3]]
    # a different image size in the batch: pad the second image
    imgs = [imgs[0], np.pad(imgs[1], ((10, 30), (5, 40), (0, 0)), mode="edge"), imgs[2]]
    inits[1] = inits[1] + [5.0, 10.0]
    truth1 = truths[1] + [5.0, 10.0]
    f = fit.Fitter(model, backend="numpy")
    batch = f.fit_batch(imgs, inits)
    for i, r in enumerate(batch):
        single = f.fit(imgs[i], inits[i])
        np.testing.assert_allclose(r.shape, single.shape, atol=1e-9)
        assert r.iterations == single.iterations
    assert landmarks.normalised_error(batch[1].shape, truth1) < 0.02


def test_grey_input_and_degenerate_starts():
    model = trained()
    imgs, truths = held_out()
    f = fit.Fitter(model, backend="numpy")
    grey = M.to_grey(imgs[2])
    r = f.fit(grey, perturb(model, truths[2], np.random.default_rng(5)))
    assert landmarks.normalised_error(r.shape, truths[2]) < 0.02
    nan = f.fit(imgs[2], np.full((68, 2), np.nan))
    assert nan.diverged and not nan.converged
    far = f.fit(imgs[2], truths[2] + 5000.0)  # entirely outside the image: no crash, a bad score
    assert far.quality > 0.5 or far.diverged
    tiny = f.fit(imgs[2][:3, :5], truths[2])  # an image smaller than the pyramid's cells: no crash, a bad score
    assert tiny.quality > 0.5 or tiny.diverged
    assert tiny.shape.shape == (68, 2) and tiny.iterations <= sum(f.max_iters)


def test_fit_level_only_and_cached_fitters():
    model = trained()
    imgs, truths = held_out()
    lv = model.levels[0]
    r = fit.fit(lv, imgs[3], perturb(model, truths[3], np.random.default_rng(6), 0.02, 2, 0.01), backend="numpy")
    assert len(r.level_iterations) == 1 and 0 < r.iterations == r.level_iterations[0] <= 30
    assert r.converged and r.stop == "tolerance"
    assert landmarks.normalised_error(r.shape, truths[3]) < 0.02
    assert fit.get_fitter(model, "numpy") is fit.get_fitter(model, "numpy")
    with pytest.raises(ValueError):
        fit.Fitter(model, backend="cuda")
    with pytest.raises(ValueError):
        fit.Fitter(model, backend="numpy", max_iters=(5, 5, 5))


# ---------------------------------------------------------------------------
# robust fitting (Gross, Matthews & Baker 2006)


def _occluded(img: np.ndarray, truth: np.ndarray, frac: float = 0.3, seed: int = 0) -> np.ndarray:
    """``img`` with a flat bar over the lower ``frac`` of the face's box."""
    out = img.copy()
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    y0 = int(hi[1] - frac * (hi[1] - lo[1]))
    out[y0 : int(hi[1]) + 1, int(lo[0]) : int(hi[0]) + 1] = np.random.default_rng(seed).uniform(0, 255, 3)
    return out


def _robust_state(robust="tukey"):
    model = trained()
    imgs, truths = held_out()
    f = fit.Fitter(model, backend="numpy", robust=robust)
    ld = f.data[0]
    rng = np.random.default_rng(5)
    inits = np.stack([perturb(model, s, rng) for s in truths[:4]])
    per_face, origins = f._level_images(imgs[:4], inits)
    c = f.project(0, inits - origins[:, None, :])
    return f, ld, [pf[0] for pf in per_face], c


def test_robust_step_with_unit_weights_is_the_least_squares_step():
    f, ld, ims, c = _robust_state()
    e, qe, ee, r, sig = fit.robust_eval_ref(ld, ims, np.arange(len(c)), c)
    ones = np.ones_like(r)
    np.testing.assert_allclose(fit.robust_step_ref(ld, r, ones, ld.K), e @ ld.R.T, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(fit.robust_step_ref(ld, r, ones, 4)[:, :4], e @ ld.R4.T, rtol=2e-5, atol=1e-6)
    # and with unit weights the weighted appearance fit is the plain projection Qᵀe
    np.testing.assert_allclose(fit.robust_appearance_ref(ld, e, ones), qe, rtol=2e-5, atol=1e-5)


def test_robust_step_is_the_weighted_gauss_newton_step_of_the_definition():
    f, ld, ims, c = _robust_state()
    e, qe, ee, r, sig = fit.robust_eval_ref(ld, ims, np.arange(len(c)), c)
    rng = np.random.default_rng(0)
    tri = np.asarray(ld.level.pixel_tri)
    # weights constant on each triangle: the per-triangle Hessian is exact
    wt = rng.uniform(0.0, 1.0, (len(c), tri.max() + 1))
    w = wt[:, tri]
    for k in (4, ld.K):
        got = fit.robust_step_ref(ld, r, w, k)
        for i in range(len(c)):
            sd = ld.SD[:k]
            H = (sd * w[i]) @ sd.T  # Σ_x w(x) SD(x) SD(x)ᵀ
            want = np.linalg.solve(H, sd @ (w[i] * r[i]))  # argmin Σ w (r − SD Δc)²
            np.testing.assert_allclose(got[i, :k], want, rtol=1e-5, atol=1e-8 * np.abs(want).max())
    # the weighted appearance fit: argmin_λ Σ w (e − Qλ)² (weighted least squares by lstsq)
    lam = fit.robust_appearance_ref(ld, e, w)
    for i in range(len(c)):
        sw = np.sqrt(w[i])
        want, *_ = np.linalg.lstsq(ld.Q * sw[:, None], e[i] * sw, rcond=None)
        np.testing.assert_allclose(lam[i], want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_robust_scale_weights_and_quality_follow_their_definitions():
    rng = np.random.default_rng(1)
    P = 5000
    r = rng.normal(0.0, 3.0, (3, P))
    r[1, :1500] += 200.0  # 30 % outliers
    sig = fit.robust_scale_ref(r, P)
    for i in range(3):
        want = fit.MAD_SCALE * np.median(np.abs(r[i]))
        width = fit.HIST_RANGE * np.sqrt(np.mean(r[i] ** 2)) / fit.HIST_BINS
        assert abs(sig[i] - want) <= fit.MAD_SCALE * width  # the histogram's median is within one bin
    assert sig[0] == pytest.approx(3.0, rel=0.1) and sig[1] < 6.0 * 3.0  # the outliers barely move it
    s = np.array([2.0])
    x = np.array([[0.0, 1.0, 2.0 * fit.HUBER_K, 10.0, -2.0 * fit.TUKEY_C, -20.0]])
    k2 = 2 * fit.HUBER_K
    np.testing.assert_allclose(
        fit.robust_weights_ref(x, s, "huber"), [[1, 1, 1, k2 / 10, k2 / (2 * fit.TUKEY_C), k2 / 20]]
    )
    u = x / (fit.TUKEY_C * 2.0)
    np.testing.assert_allclose(fit.robust_weights_ref(x, s, "tukey"), np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0))
    with pytest.raises(ValueError):
        fit.Fitter(trained(), backend="numpy", robust="cauchy")


@pytest.mark.parametrize("robust", ["huber", "tukey"])
def test_robust_fit_holds_under_30_percent_occlusion(robust):
    model = trained()
    imgs, truths = held_out()
    occ = [_occluded(i, s, 0.3, k) for k, (i, s) in enumerate(zip(imgs, truths))]
    plain = fit.Fitter(model, backend="numpy")
    rob = fit.Fitter(model, backend="numpy", robust=robust)
    err = lambda rs: np.mean([landmarks.normalised_error(r.shape, s) for r, s in zip(rs, truths)])  # noqa: E731
    # unoccluded: as good as least squares
    assert err(rob.fit_batch(imgs, truths)) < 1.1 * err(plain.fit_batch(imgs, truths))
    # occluded, from the truth (tracking): the robust fit stays much closer
    e_plain, e_rob = err(plain.fit_batch(occ, truths)), err(rob.fit_batch(occ, truths))
    assert e_rob < 0.9 * e_plain
    r = rob.fit(occ[0], truths[0])
    assert r.plain_quality is not None and r.quality < r.plain_quality  # the occluder is left out of it
    assert r.residual.shape == (model.levels[0].n_pixels,) and r.robust_scale > 0


# ---------------------------------------------------------------------------
# restarts (the basin, issue 12)


def test_restart_starts_scale_and_turn_the_start_about_its_centre():
    s = synth.similarity(trained().levels[0].s0 - 50.0, 1.3, 12.0, 200.0, 150.0)
    starts = fit.restart_starts(s)
    assert starts.shape == (len(fit.RESTARTS), 68, 2)
    v0 = s[45] - s[36]
    for (sc, deg), t in zip(fit.RESTARTS, starts, strict=True):
        np.testing.assert_allclose(t.mean(axis=0), s.mean(axis=0), atol=1e-9)
        v = t[45] - t[36]
        assert np.linalg.norm(v) == pytest.approx(sc * np.linalg.norm(v0))
        turn = np.degrees(np.arctan2(v[1], v[0]) - np.arctan2(v0[1], v0[0]))
        assert turn == pytest.approx(deg, abs=1e-9)


@pytest.mark.parametrize("backend", ["numpy", "opencl"])
def test_restarts_only_above_the_threshold_and_never_worse(backend):
    """A fit that scores above the restart threshold is fitted again from RESTARTS variations of
    its start and keeps the lowest residual (never worse than the first); a fit below it runs no
    restart (the tracker's frame-to-frame fits cost what they did)."""
    from pyengine.aam.opencl import get_context

    if backend == "opencl" and get_context(None) is None:
        pytest.skip("no OpenCL device")
    model = trained()
    imgs, truths = held_out()
    rng = np.random.default_rng(21)
    # starts turned by 14-18 degrees and scaled down: many first fits end far from the face
    inits = [synth.similarity(perturb(model, t, rng) - t.mean(0), 0.88, rng.choice([-1, 1]) * rng.uniform(14, 18),
                              *t.mean(0)) for t in truths]  # fmt: skip
    plain = fit.Fitter(model, backend=backend, restarts=False)
    first = plain.fit_batch(imgs, inits)
    qs = np.array([r.quality for r in first])
    thr = float(np.median(qs))  # half of them above
    fr = fit.Fitter(model, backend=backend, restarts=True, restart_quality=thr)
    got = fr.fit_batch(imgs, inits)
    for a, b in zip(first, got, strict=True):
        if a.quality <= thr:
            assert b.restarts == 0
            np.testing.assert_allclose(b.shape, a.shape, atol=1e-9)
        else:
            assert b.restarts == len(fit.RESTARTS)
            assert b.quality <= a.quality + 1e-12
    err_first = [landmarks.normalised_error(r.shape, t) for r, t in zip(first, truths, strict=True)]
    err_got = [landmarks.normalised_error(r.shape, t) for r, t in zip(got, truths, strict=True)]
    assert np.mean(np.array(err_got) < 0.05) > np.mean(np.array(err_first) < 0.05)  # the basin widens (7 -> 11 of 12)
    # the model's own threshold by default (calibrated at training), none for a bare level
    assert fit.Fitter(model, backend="numpy", restarts=True).restart_quality == model.max_quality
    assert fit.Fitter(model, backend="numpy", robust="tukey", restarts=True).restart_quality == model.max_robust_quality
    assert fit.Fitter(model.levels[0], backend="numpy", restarts=True).restart_quality is None
    assert fit.Fitter(model, backend="numpy").restart_quality is None  # off by default (the tracker's fits)
