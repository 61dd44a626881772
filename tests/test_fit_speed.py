"""The fast paths of the OpenCL fit (issue 14) against the numpy references: ``fit_level``'s
vector widths (``-DVW=8`` and ``16``: the pixels its work-items take at a time), and the host
side of one fit (:meth:`pyengine.aam.fit.CLKernels.fit_levels` reusing its buffers, arguments
and staging between calls) giving the numpy backend's fits."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit, landmarks, opencl
from pyengine.aam import model as M

from .test_fit import held_out, perturb, trained

HAVE_CL = bool(opencl.list_devices())
needs_cl = pytest.mark.skipif(not HAVE_CL, reason="no OpenCL platform")


@pytest.fixture(scope="module")
def setup():
    model = trained()
    imgs, truths = held_out()
    return model, imgs, truths, fit.Fitter(model, backend="numpy"), fit.Fitter(model, backend="opencl")


def _kernels(fc, vw: int, ls: int | None = None, options: tuple[str, ...] = ()):
    """A fresh kernel set on ``fc``'s context with ``fit_level`` built for vector width ``vw``."""
    kern = fit.CLKernels(fc.kernels.ctx, fc.kernels.queue)
    kern.level_vw = vw
    kern.level_options = options
    if ls is not None:
        kern.level_ls = ls
    return kern


@needs_cl
def test_cpu_devices_with_16_float_vectors_get_the_16_wide_kernel(setup):
    kern = setup[4].kernels
    dev = kern.ctx.devices[0]
    cpu = bool(dev.type & kern.cl.device_type.CPU)
    assert kern.level_vw == (16 if cpu and dev.native_vector_width_float >= 16 else 8)


@needs_cl
@pytest.mark.parametrize(
    "vw,ls,options", [(8, None, ()), (16, None, ()), (16, None, ("-DNO_HW_GATHER",)), (16, 16, ())]
)
def test_fit_level_at_each_vector_width_matches_the_numpy_loop(setup, vw, ls, options):
    """Both levels, one after the other on the device (the level transfer in the kernel), at
    vector width ``vw`` (16: with AVX-512's gather instruction where the device has it, and
    without) against :func:`fit_level_ref` level by level: the same fits within 0.05 level
    pixels, the same iteration counts and stops for most faces, the final pass's statistics
    within float32 rounding."""
    model, imgs, truths, fn, fc = setup
    kern = _kernels(fc, vw, ls, options)
    rng = np.random.default_rng(21)
    shapes = np.stack([perturb(model, s, rng, 0.10, 10.0, 0.08) for s in truths])  # large perturbations
    per_face, origins = fc._level_images(imgs, shapes)
    F, n = len(imgs), len(fc.levels)
    top = n - 1
    c = fc.project(top, M.to_level(shapes - origins[:, None, :], fc.levels[top].image_scale))
    div = np.zeros(F, dtype=bool)
    div[-1] = True  # a face that does not iterate
    order = list(reversed(range(n)))
    plan = [(fc.data[li].device, fc._level_args(li), fc._transfers[li]) for li in order]
    got = kern.fit_levels(plan, [[pf[li] for li in order] for pf in per_face], c, div)
    want_c, want_div, same = c, div, []
    for i, li in enumerate(order):
        if i:  # the next level starts from this one's end: its reference runs from the kernel's result
            want_c, want_div = fc._transfers[li + 1](got[i - 1].c), got[i - 1].diverged
        want = fit.fit_level_ref(fc.data[li], [pf[li] for pf in per_face], want_c, want_div, *fc._level_args(li))
        g = got[i]
        moved = np.abs(fc.shape_of(li, g.c) - fc.shape_of(li, want.c)).max(axis=(1, 2))
        assert moved.max() < 0.05  # level pixels
        assert np.all(g.diverged == want.diverged) and g.diverged[-1] and g.iterations[-1] == 0
        same.extend(g.iterations[:-1] == want.iterations[:-1])
        assert np.mean(g.stop == want.stop) >= 0.8
    assert np.mean(same) >= 0.8
    fine = got[-1]
    ref = fit.fit_level_ref(fc.data[0], [pf[0] for pf in per_face], fc._transfers[1](got[-2].c), got[-2].diverged,
                            *fc._level_args(0))  # fmt: skip
    np.testing.assert_allclose(fine.ee[:-1], ref.ee[:-1], rtol=2e-3)
    np.testing.assert_allclose(fine.qe[:-1], ref.qe[:-1], atol=2e-3 * np.abs(ref.qe).max())


@needs_cl
@pytest.mark.parametrize("robust,vw", [("huber", 16), ("tukey", 16), ("tukey", 8)])
def test_robust_kernel_at_each_vector_width_matches_the_numpy_loop(setup, robust, vw):
    """fit_level_robust (its similarity-first stage by partial_sums, VW pixels at a time) built at
    widths 8 and 16 gives fit_level_ref's robust fit."""
    model, imgs, truths, _, _ = setup
    fc = fit.Fitter(model, backend="opencl", robust=robust, robust_levels=2)
    kern = _kernels(fc, vw)
    rng = np.random.default_rng(5)
    shapes = np.stack([perturb(model, s, rng) for s in truths])
    per_face, origins = fc._level_images(imgs, shapes)
    li = len(fc.levels) - 1
    ld, lv = fc.data[li], fc.levels[li]
    c = fc.project(li, M.to_level(shapes - origins[:, None, :], lv.image_scale))
    div = np.zeros(len(imgs), dtype=bool)
    args = (30, 0.2, 30, 0.2, 3, "similarity", True)
    want = fit.fit_level_ref(ld, [pf[li] for pf in per_face], c, div, *args)
    got = kern.fit_levels([(ld.device, args, None)], [[pf[li]] for pf in per_face], c, div)[0]
    moved = np.abs(fc.shape_of(li, got.c) - fc.shape_of(li, want.c)).max(axis=(1, 2))
    assert np.median(moved) < 0.05 and moved.max() < 0.5  # level pixels (robust weights: more float32 noise)
    np.testing.assert_allclose(got.sigma, want.sigma, rtol=2e-2)


@needs_cl
def test_repeated_single_fits_give_the_numpy_fits_and_the_batch_answer(setup):
    """One face per call, many calls in a row (the buffers, kernel arguments and staging reused
    between calls; a batch in between that grows them), against the numpy backend: the same
    shapes within 0.05 px, qualities within 1e-3; and one face alone gives its batch's answer."""
    model, imgs, truths, fn, fc = setup
    rng = np.random.default_rng(8)
    inits = [perturb(model, s, rng) for s in truths]
    first = [fc.fit(img, s) for img, s in zip(imgs, inits)]
    batch = fc.fit_batch(imgs, inits)
    again = [fc.fit(img, s) for img, s in zip(imgs, inits)]
    ref = fn.fit_batch(imgs, inits)
    for a, b, c, r, t in zip(first, batch, again, ref, truths):
        assert np.abs(a.shape - r.shape).max() < 0.05
        assert a.quality == pytest.approx(r.quality, abs=1e-3)
        np.testing.assert_allclose(a.appearance, r.appearance, atol=1e-2 * max(1.0, np.abs(r.appearance).max()))
        np.testing.assert_allclose(a.shape_params, r.shape_params, atol=0.05)
        assert a.stop == r.stop or a.iterations == pytest.approx(r.iterations, abs=2)
        assert np.abs(a.shape - b.shape).max() < 1e-3 and np.abs(a.shape - c.shape).max() < 1e-6
        assert landmarks.normalised_error(a.shape, t) < 0.02


@needs_cl
def test_fits_through_pyopencl_and_through_the_gil_free_launcher_are_identical(setup):
    """fit_level launched by ctypes (the GIL released) or by pyopencl: the same kernel with the
    same arguments, so bit-identical fits."""
    model, imgs, truths, _, fc = setup
    if fc.kernels.launch is None:
        pytest.skip("no OpenCL library loadable through ctypes")
    rng = np.random.default_rng(3)
    inits = [perturb(model, s, rng) for s in truths]
    plain = fit.Fitter(model, backend="opencl")
    plain.kernels = _kernels(fc, fc.kernels.level_vw)
    plain.kernels.launch = None
    for img, s in zip(imgs, inits):
        a, b = fc.fit(img, s), plain.fit(img, s)
        assert np.array_equal(a.shape, b.shape) and a.quality == b.quality and a.iterations == b.iterations


@needs_cl
def test_the_gil_free_launcher_lets_other_threads_run_during_the_fit_kernels(setup):
    """PoCL's CPU device mostly runs fit_level inside the enqueue: while the launcher's calls
    are in it, another Python thread keeps counting (through pyopencl's launch, which holds the
    GIL for the call, it could not count at all)."""
    import threading

    model, imgs, truths, _, fc = setup
    kern = fc.kernels
    if kern.launch is None:
        pytest.skip("no OpenCL library loadable through ctypes")
    count, started, done = [0], threading.Event(), threading.Event()

    def counter():
        started.set()
        while not done.is_set():
            count[0] += 1

    inside, launch = [], kern.launch

    def counting_launch(queue, kernel, gsize, lsize):
        before = count[0]
        launch(queue, kernel, gsize, lsize)
        inside.append(count[0] - before)

    th = threading.Thread(target=counter)
    th.start()
    started.wait()
    kern.launch = counting_launch
    try:
        rng = np.random.default_rng(9)
        for _ in range(4):
            for img, s in zip(imgs, truths):
                fc.fit(img, perturb(model, s, rng))
    finally:
        kern.launch = launch
        done.set()
        th.join()
    assert len(inside) == 4 * len(imgs) * len(fc.levels)
    assert sum(inside) > 0
