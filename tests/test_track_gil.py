"""The tracking stage's GIL (issues 14 and 12): the OpenCL fit's device writes and reads through
ctypes (:meth:`pyengine.aam.opencl.GilFreeLauncher.write` / ``read``, the GIL released) against
pyopencl's ``enqueue_copy`` (the reference path, ``PYENGINE_GIL_FREE_LAUNCH=0``)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from pyengine.aam import fit, opencl, track
from pyengine.aam.model import from_level, to_level

from .test_fit import held_out, perturb, trained

HAVE_CL = bool(opencl.list_devices())
needs_cl = pytest.mark.skipif(not HAVE_CL, reason="no OpenCL platform")


@pytest.fixture(scope="module")
def cl_kernels():
    ctx, queue = opencl.get_context(required=True)
    kern = fit.CLKernels(ctx, queue)
    if kern.transfer is None:
        pytest.skip("no OpenCL library loadable through ctypes")
    return kern


@pytest.fixture(scope="module")
def setup():
    model = trained()
    imgs, truths = held_out()
    return model, imgs, truths


def _reference_path(fitter: fit.Fitter) -> fit.Fitter:
    """``fitter``'s model on a fresh kernel set that launches, writes and reads through pyopencl."""
    kern = fit.CLKernels(fitter.kernels.ctx, fitter.kernels.queue)
    kern.launch = kern.transfer = None
    fitter.kernels = kern
    return fitter


@needs_cl
def test_ctypes_write_then_read_round_trips_every_byte(cl_kernels):
    """Random float32 and int32 arrays written by clEnqueueWriteBuffer come back unchanged by
    clEnqueueReadBuffer and by pyopencl's own read (the two paths see the same buffer)."""
    kern = cl_kernels
    rng = np.random.default_rng(5)
    for host in (rng.standard_normal(100_003).astype(np.float32), rng.integers(-(2**31), 2**31 - 1, 4099, np.int32)):
        buf = kern.empty(host.nbytes + 64)  # larger than the data: only the start is written and read
        kern.write(buf, host.copy())
        back = kern.read(buf, host.shape, host.dtype)
        assert np.array_equal(back, host)
        other = np.empty_like(host)
        kern.cl.enqueue_copy(kern.queue, other, buf, is_blocking=True)
        assert np.array_equal(other, host)
        assert kern._keep == []  # the blocking read released the written arrays


@needs_cl
def test_ctypes_transfers_refuse_arrays_that_do_not_fit_or_are_not_contiguous(cl_kernels):
    kern = cl_kernels
    buf = kern.empty(64)
    with pytest.raises(ValueError, match="buffer of 64"):
        kern.transfer.write(kern.queue, buf, np.zeros(17, np.float32))
    with pytest.raises(ValueError, match="C-contiguous"):
        kern.transfer.write(kern.queue, buf, np.zeros((4, 4), np.float32)[:, ::2])
    with pytest.raises(ValueError, match="buffer of 64"):
        kern.transfer.read(kern.queue, np.zeros(17, np.float32), buf)
    ro = np.zeros(4, np.float32)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="writable"):
        kern.transfer.read(kern.queue, ro, buf)


@needs_cl
def test_the_switch_turns_ctypes_writes_reads_and_launches_off(monkeypatch):
    monkeypatch.setattr(opencl, "_launcher_state", [])
    monkeypatch.setenv("PYENGINE_GIL_FREE_LAUNCH", "0")
    ctx, queue = opencl.get_context(required=True)
    kern = fit.CLKernels(ctx, queue)
    assert kern.launch is None and kern.transfer is None


@needs_cl
@pytest.mark.parametrize("robust", [None, "tukey"])
def test_fits_through_ctypes_and_through_pyopencl_are_identical(setup, robust):
    """The same kernels on the same uploaded bytes: bit-identical fits one by one and in a batch,
    least squares and robust (whose residual is read back from the device too)."""
    model, imgs, truths = setup
    fast = fit.Fitter(model, backend="opencl", robust=robust)
    if fast.kernels.transfer is None or fast.kernels.launch is None:
        pytest.skip("no ctypes path (PYENGINE_GIL_FREE_LAUNCH=0 or no OpenCL library loadable through ctypes)")
    ref = _reference_path(fit.Fitter(model, backend="opencl", robust=robust))
    rng = np.random.default_rng(17)
    inits = [perturb(model, s, rng, 0.08, 8.0, 0.06) for s in truths]
    pairs = [(fast.fit(i, s), ref.fit(i, s)) for i, s in zip(imgs, inits)]
    pairs += list(zip(fast.fit_batch(imgs, inits), ref.fit_batch(imgs, inits)))
    for a, b in pairs:
        assert np.array_equal(a.shape, b.shape) and np.array_equal(a.params, b.params)
        assert a.quality == b.quality and a.iterations == b.iterations and a.stop == b.stop
        assert np.array_equal(a.appearance, b.appearance)
        assert (a.residual is None) == (b.residual is None) == (robust is None)
        if robust is not None:
            assert np.array_equal(a.residual, b.residual) and a.robust_scale == b.robust_scale


@needs_cl
def test_other_threads_run_while_a_ctypes_write_and_read_copy(cl_kernels):
    """A 64 MB blocking write and read through ctypes: another Python thread keeps counting while
    PoCL copies (pyopencl's enqueue_copy holds the GIL until its copy is done)."""
    kern = cl_kernels
    host = np.arange(16 << 20, dtype=np.float32)
    buf = kern.empty(host.nbytes)
    back = np.empty_like(host)
    count, started, done = [0], threading.Event(), threading.Event()

    def counter():
        started.set()
        while not done.is_set():
            count[0] += 1

    th = threading.Thread(target=counter)
    th.start()
    started.wait()
    inside = []
    try:
        for _ in range(3):
            before = count[0]
            kern.transfer.write(kern.queue, buf, host, blocking=True)
            kern.transfer.read(kern.queue, back, buf)
            inside.append(count[0] - before)
    finally:
        done.set()
        th.join()
    assert np.array_equal(back, host)
    assert sum(inside) > 0


# ---- Tracker._project: the detector's landmarks on the person's shape model (issue 12)


def _posed(tracker, p: np.ndarray, scale: float, shift) -> np.ndarray:
    """Image-pixel landmarks of the fine level's mean shape plus the modes ``p`` (level pixels at the
    reference's scale), scaled by ``scale`` about the level origin and shifted: in the model's span."""
    lv = tracker.fitter.levels[0]
    s = lv.s0 + (lv.basis[:, 4:] @ p).reshape(68, 2)
    return from_level(scale * s + np.asarray(shift, dtype=np.float64), lv.image_scale)


@pytest.mark.parametrize("scale", [0.6, 1.0, 2.5])
def test_projection_keeps_the_modes_of_a_shape_within_max_sigma_at_any_face_scale(tracking_model, scale):
    """A detector shape 2 sd out along the first two modes (inside ±max_sigma = 3 sd) on a face
    drawn at 0.6x, 1x and 2.5x the reference size comes back as itself: the modes of ``c`` grow
    with the face (level pixels), so their bound must too (without the pose's scale, the 2.5x face's
    modes read 5 sd and were flattened to 3)."""
    tr = track.Tracker(tracking_model, backend="numpy")
    sd = np.asarray(tr.fitter.levels[0].shape_sd, dtype=np.float64)
    p = np.zeros_like(sd)
    p[:2] = 2.0 * sd[:2] * np.array([1.0, -1.0])
    shape = _posed(tr, p, scale, (7.0, -4.0))
    out = tr._project(shape)
    eye = np.linalg.norm(shape[45] - shape[36])
    assert np.abs(out - shape).max() < 1e-6 * eye
    # and a shape 5 sd out is clipped to 3 sd at every scale: its first mode, taken back at the
    # reference's scale, reads max_sigma sd
    p[0] = 5.0 * sd[0]
    out = tr._project(_posed(tr, p, scale, (7.0, -4.0)))
    c = tr.fitter.project(0, to_level(out, tr.fitter.levels[0].image_scale))
    assert c[4] / (scale * sd[0]) == pytest.approx(tr.max_sigma, rel=1e-6)
    assert c[5] / (scale * sd[1]) == pytest.approx(-2.0, rel=1e-6)


# ---- the fit's grey conversion (fit._grey): the same float32 values into the same transform


def test_the_fits_grey_of_uint8_crops_is_the_rec601_transform_of_their_float32_rgb():
    """RGBA crops (strided views of a frame, as the fitter takes them), RGB crops and RGBA's alpha
    ignored: ``_grey`` is bit for bit ``cv2.transform`` of the contiguous float32 RGB with the
    Rec. 601 weights (the definition it had), and within float32 rounding of ``model.to_grey``."""
    import cv2

    from pyengine.aam.model import to_grey

    rng = np.random.default_rng(11)
    frame = rng.integers(0, 256, (121, 157, 4), dtype=np.uint8)
    for a in (frame, frame[7:99, 13:140], frame[::2, 1::3], frame[5:60, 3:90, :3], frame[..., :3].copy()):
        want = cv2.transform(np.ascontiguousarray(a[..., :3], dtype=np.float32), fit._GREY).reshape(a.shape[:2])
        got = fit._grey(a)
        assert got.dtype == np.float32 and got.shape == a.shape[:2]
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
        np.testing.assert_allclose(got, to_grey(a[..., :3]), atol=1e-3)
    other = frame.copy()
    other[..., 3] = 255 - other[..., 3]  # the alpha does not count
    assert np.array_equal(fit._grey(other), fit._grey(frame))


# ---- the occlusion mask's setup made when the tracker is made (not on the stream's first frame)


@pytest.mark.parametrize("native", [True, False])
def test_an_occlusion_tracker_prepared_at_construction_gives_the_masks_of_one_prepared_on_first_use(
    tracking_model, native
):
    """OcclusionTracker(model) builds its fine level's pass (Rust) or geometry (numpy) at once;
    the masks frame by frame on a hand scene are those of a tracker whose pass is made lazily by
    its first update (the old behaviour), and the level's geometry is already cached."""
    from pyengine.aam import occlusion

    from .test_occl_native import tracked_hand_scene

    if native and not occlusion.native_available():
        pytest.skip("the Rust extension lacks OcclusionPass")
    lv = tracking_model.levels[0]
    occlusion._GEOM.pop(id(lv), None)
    prepared = occlusion.OcclusionTracker(tracking_model, native=native)
    assert id(lv) in occlusion._GEOM
    assert (prepared._pass is not None and prepared._pass[0] is lv) == native
    lazy = occlusion.OcclusionTracker(tracking_model, native=native)
    lazy._pass = None  # as before: made by the first update
    rng = np.random.default_rng(0)
    masked, n = 0, 8
    for i, img, r in tracked_hand_scene(tracking_model, n, rng):
        fr = r.fit if r.tracked else None
        a, b = prepared.update(fr, lv, img), lazy.update(fr, lv, img)
        assert (a is None) == (b is None), f"frame {i}"
        if a is not None:
            masked += 1
            assert np.array_equal(a.mask, b.mask) and a.fraction == b.fraction, f"frame {i}"
    assert masked >= n // 2
