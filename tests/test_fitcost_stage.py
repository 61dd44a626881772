"""The OpenCL fit's level images built straight into the upload (``Fitter._stage_level_images``,
``CLKernels.stage`` / ``fit_staged``; issue 14, the fit's cost) are the images of the reference
path (``Fitter._level_images``: ``_grey``, ``model.level_image``, then ``CLKernels.fit_levels``'
copy), bit for bit, and so are the fits."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pyengine.aam import fit
from pyengine.aam import model as M

from .test_fit import held_out, perturb, trained
from .test_opencl import needs_cl


def assert_same_levels(got, want, robust) -> None:
    """Two runs of the level kernels gave the same fits, bit for bit: every level's parameters,
    iterations and stops, and the fine level's scores (and, robust, its scale and residual)."""
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.c, w.c)
        np.testing.assert_array_equal(g.iterations, w.iterations)
        assert list(g.stop) == list(w.stop)
    np.testing.assert_array_equal(got[-1].qe, want[-1].qe)
    np.testing.assert_array_equal(got[-1].ee, want[-1].ee)
    if robust:
        np.testing.assert_array_equal(got[-1].sigma, want[-1].sigma)
        np.testing.assert_array_equal(got[-1].residual, want[-1].residual)


def _staged_images(fc: fit.Fitter, images, shapes, margin=None):
    order = list(reversed(range(len(fc.levels))))
    got = fc._stage_level_images(images, shapes, margin, order)
    if got is None:
        return None
    st, origins = got
    per_face = [[None] * len(order) for _ in images]
    for f in range(len(images)):
        for i, li in enumerate(order):
            per_face[f][li] = st.view(f, i).copy()
    return per_face, origins


def _rgba(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.concatenate([img, np.full(img.shape[:2] + (1,), 200, np.uint8)], axis=2))


@needs_cl
@pytest.mark.parametrize("margin", [None, fit.NEAR_CROP_MARGIN, 2.0])
def test_staged_level_images_are_the_reference_images(margin):
    model = trained()
    imgs, truths = held_out()
    fc = fit.Fitter(model, backend="opencl")
    rng = np.random.default_rng(3)
    shapes = np.stack([perturb(model, s, rng, 0.10, 10.0, 0.08) for s in truths])
    # RGB frames, an RGBA one, a strided (non-contiguous) one and a face near the corner (a clipped crop)
    images = [np.ascontiguousarray(im) for im in imgs]
    images[1] = _rgba(images[1])
    images[2] = np.ascontiguousarray(np.pad(images[2], ((0, 0), (0, 7), (0, 0))))[:, : images[2].shape[1]]
    shapes[3] = shapes[3] - shapes[3].min(axis=0) - 5.0
    want, w_origins = fc._level_images(images, shapes, margin)
    got = _staged_images(fc, images, shapes, margin)
    assert got is not None
    per_face, origins = got
    np.testing.assert_array_equal(origins, w_origins)
    for f in range(len(images)):
        for li in range(len(fc.levels)):
            assert per_face[f][li].dtype == np.float32 and per_face[f][li].shape == want[f][li].shape
            np.testing.assert_array_equal(per_face[f][li], want[f][li])
    # the grey against its definition (Rec. 601 weights), within float32 rounding
    x0, y0 = (int(v) for v in origins[0])
    h, w = per_face[0][0].shape
    ref = M.to_grey(images[0][y0 : y0 + h, x0 : x0 + w])
    np.testing.assert_allclose(per_face[0][0], ref, atol=1e-3)
    # the coarse level: the grey resized (area) and blurred, as the definition says
    lv = fc.levels[-1]
    if lv.image_scale != 1.0:
        want_c = cv2.resize(ref.astype(np.float32), per_face[0][-1].shape[::-1], interpolation=cv2.INTER_AREA)
        if lv.blur_sigma > 0:
            want_c = cv2.GaussianBlur(want_c, (0, 0), lv.blur_sigma, borderType=cv2.BORDER_REPLICATE)
        np.testing.assert_allclose(per_face[0][-1], want_c, atol=2e-3)


@needs_cl
def test_staged_path_falls_back_where_it_cannot_build_the_images():
    model = trained()
    imgs, truths = held_out()
    fc = fit.Fitter(model, backend="opencl")
    order = list(reversed(range(len(fc.levels))))
    grey = M.to_grey(imgs[0]).astype(np.float32)
    assert fc._stage_level_images([grey], truths[:1], None, order) is None  # not uint8 RGB
    assert fc._stage_level_images([imgs[0].astype(np.float64)], truths[:1], None, order) is None
    tiny = np.zeros((2, 2, 3), np.uint8)  # a coarse level below 2x2: the reference pads it
    assert fc._stage_level_images([tiny], truths[:1], None, order) is None
    r = fc.fit(tiny, truths[0])  # and the fit still runs (the reference path)
    assert r.shape.shape == (68, 2)


@needs_cl
def test_staged_fit_is_the_reference_fit():
    """``fit_batch`` (staged) against ``fit_levels`` on ``_level_images`` (the reference host path),
    robust and plain: the same parameters, iterations, stops and statistics, bit for bit."""
    model = trained()
    imgs, truths = held_out()
    rng = np.random.default_rng(8)
    shapes = np.stack([perturb(model, s, rng, 0.05, 5.0, 0.04) for s in truths])
    images = [np.ascontiguousarray(im) for im in imgs]
    images[0] = _rgba(images[0])
    for robust in (None, "tukey"):
        fc = fit.Fitter(model, backend="opencl", robust=robust)
        order = list(reversed(range(len(fc.levels))))
        top = len(fc.levels) - 1
        plan = [(fc.data[li].device, fc._level_args(li), fc._transfers[li]) for li in order]
        per_face, origins = fc._level_images(images, shapes)
        c = fc.project(top, M.to_level(shapes - origins[:, None, :], fc.levels[top].image_scale))
        div = np.zeros(len(images), bool)
        want = fc.kernels.fit_levels(plan, [[pf[li] for li in order] for pf in per_face], c, div)
        st, origins2 = fc._stage_level_images(images, shapes, None, order)
        np.testing.assert_array_equal(origins2, origins)
        got = fc.kernels.fit_staged(plan, st, c, div)
        assert_same_levels(got, want, robust)
        # and the public fit is that fit
        res = fc.fit_batch(images, shapes)
        want_shapes = M.from_level(fc.shape_of(0, want[-1].c), fc.levels[0].image_scale) + origins[:, None, :]
        np.testing.assert_array_equal(np.stack([r.shape for r in res]), want_shapes)
