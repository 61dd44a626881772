"""OpenCL kernels against their numpy references, device selection, build errors,
no usable device: ``auto`` falls back to numpy (saying so once), ``opencl`` fails (exit 17)."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit, landmarks, opencl
from pyengine.aam import model as M
from pyengine.errors import KernelBuildError, OpenCLDeviceError

from .test_fit import held_out, perturb, trained

HAVE_CL = bool(opencl.list_devices())
needs_cl = pytest.mark.skipif(not HAVE_CL, reason="no OpenCL platform")


@pytest.fixture(scope="module")
def kern():
    ctx, queue = opencl.get_context()
    return fit.CLKernels(ctx, queue)


@pytest.fixture(scope="module")
def both():
    model = trained()
    return model, fit.Fitter(model, backend="numpy"), fit.Fitter(model, backend="opencl")


# ---------------------------------------------------------------------------
# kernels vs numpy


@needs_cl
def test_precompute_kernels_match_numpy(both):
    model, fn, fc = both
    assert fc.backend == "opencl" and fn.backend == "numpy"
    for a, b in zip(fn.data, fc.data):
        np.testing.assert_allclose(b.J, a.J, atol=1e-4 * np.abs(a.J).max())
        np.testing.assert_allclose(b.SD, a.SD, atol=1e-4 * np.abs(a.SD).max())
        np.testing.assert_allclose(b.H, a.H, rtol=1e-4, atol=1e-4 * np.abs(a.H).max())
        np.testing.assert_allclose(b.R, a.R, atol=2e-4 * np.abs(a.R).max())


@needs_cl
def test_sd_images_kernel_on_random_inputs(kern):
    rng = np.random.default_rng(0)
    h, w, K = 23, 31, 6
    mask = rng.uniform(size=(h, w)) < 0.8
    a0img = np.where(mask, rng.uniform(0, 255, (h, w)), 0.0)
    pix = np.nonzero(mask.ravel())[0]
    P = len(pix)
    PP = fit._pad_to(P)
    tri_v = rng.integers(0, 68, (P, 3))
    bary = rng.dirichlet([1, 1, 1], P)
    basis = rng.normal(size=(136, K))
    J, SD = kern.sd_images(a0img, mask, pix, tri_v, bary, basis, w, h, P, PP, K)
    Jh = kern.read(J, (K, 2, PP))
    SDh = kern.read(SD, (K, PP))
    Jr, SDr = fit.sd_images_ref(a0img, mask, pix, tri_v, bary, basis)
    np.testing.assert_allclose(Jh[:, :, :P], Jr, atol=1e-4)
    np.testing.assert_allclose(SDh[:, :P], SDr, atol=1e-3)
    assert not Jh[:, :, P:].any() and not SDh[:, P:].any()  # the padding is zero


@needs_cl
def test_warp_error_kernel_matches_numpy_on_0_255_images(kern):
    lv = trained().levels[0]
    ld = fit.Fitter(lv, backend="opencl").data[0]
    import cv2

    rng = np.random.default_rng(1)
    images = []
    for i in range(3):  # full-range 0..255 textures with gradients up to ~40 grey levels per pixel
        n = cv2.GaussianBlur(rng.uniform(0, 255, (130 + 7 * i, 150 + 11 * i)), (0, 0), 1.5)
        images.append(np.float32(255) * ((n - n.min()) / np.ptp(n)).astype(np.float32))
    images[2] = M.to_grey(held_out()[0][0]).astype(np.float32)  # a face image
    images.append(rng.uniform(0, 255, (120, 140)).astype(np.float32))  # and white noise
    F = 5
    face_of = np.array([0, 2, 1, 3, 3])
    c = np.zeros((F, ld.K))
    base = (lv.s0 + [10.0, 8.0] - lv.s0).ravel() @ lv.basis
    c[:] = base + rng.normal(0, 2.0, (F, ld.K))
    c[3, 2] += 200.0  # far off the image: exercises the edge clamp
    sizes = [im.size for im in images]
    info = np.zeros((len(images), 4), np.int32)
    info[:, 0] = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    info[:, 1] = [im.shape[1] for im in images]
    info[:, 2] = [im.shape[0] for im in images]
    packed = kern.upload(np.concatenate([im.ravel() for im in images]))
    err = kern.empty(4 * F * ld.PP)
    dev = ld.device
    pbuf, fbuf, ibuf = kern.upload(fit._f32(c)), kern.upload(fit._i32(face_of)), kern.upload(info)
    kern.warp_error(packed, ibuf, fbuf, pbuf, dev.x0, dev.J, dev.A0, ld.P, ld.PP, ld.K, F, err)
    got = kern.read(err, (F, ld.PP))
    want = fit.warp_error_ref(images, face_of, c, ld.x0, ld.J, lv.A0)
    # within 1e-3 grey levels on natural-looking images (gradients up to ~100 grey levels per
    # pixel). White noise (255 per pixel) needs positions exact to 4e-6 px, at the edge of float32
    # displacement sums of ~10 px: there it stays within 2e-3.
    natural = face_of != 3
    assert max(np.abs(np.diff(im, axis=a)).max() for im in images[:3] for a in (0, 1)) > 50
    assert np.abs(got[natural, : ld.P] - want[natural]).max() < 1e-3
    assert np.abs(got[~natural, : ld.P] - want[~natural]).max() < 2e-3
    assert not got[:, ld.P :].any()


@needs_cl
def test_row_dots_kernel_gives_the_update_within_1e4_relative(kern):
    lv = trained().levels[0]
    ld = fit.Fitter(lv, backend="opencl").data[0]
    rng = np.random.default_rng(2)
    F = 7
    e = fit._padded(rng.normal(0, 40, (F, ld.P)), ld.PP)
    R = fit._padded(ld.R, ld.PP)
    out = kern.read(kern.row_dots(kern.upload(R), kern.upload(e), ld.K, F, ld.PP), (F, ld.K))
    want = fit.row_dots_ref(R.astype(np.float64), e.astype(np.float64))
    for f in range(F):
        assert np.linalg.norm(out[f] - want[f]) <= 1e-4 * np.linalg.norm(want[f])
    # an odd shape: rows shorter than the work-group, one row pair
    x = fit._padded(rng.normal(size=(1, 5)), 8)
    y = fit._padded(rng.normal(size=(1, 5)), 8)
    got = kern.read(kern.row_dots(kern.upload(x), kern.upload(y), 1, 1, 8), (1, 1))
    assert got[0, 0] == pytest.approx(float(x[0] @ y[0]), rel=1e-5)


@needs_cl
def test_row_sqnorms_kernel_and_the_similarity_update(kern, both):
    rng = np.random.default_rng(5)
    e = fit._padded(rng.normal(0, 30, (3, 1000)), 1024)
    got = kern.read(kern.row_sqnorms(kern.upload(e), 3, 1024), (3,))
    np.testing.assert_allclose(got, fit.row_sqnorms_ref(e), rtol=1e-5)
    _, fn, fc = both
    for a, b in zip(fn.data, fc.data):
        np.testing.assert_allclose(b.R4, a.R4, atol=2e-4 * np.abs(a.R4).max())
        rq4 = kern.read(b.device.RQ4, (4 + b.nq, b.PP))
        np.testing.assert_allclose(rq4[:4, : b.P], b.R4, atol=1e-7)
        np.testing.assert_allclose(rq4[4:, : b.P], b.Q.T, atol=1e-6)


@needs_cl
def test_combine_rows_kernel(kern):
    rng = np.random.default_rng(3)
    K, NJ, PP = 5, 4, 128
    X, Y, C = rng.normal(size=(K, PP)), rng.normal(size=(NJ, PP)), rng.normal(size=(K, NJ))
    for a in (1.0, 0.0):
        got = kern.read(kern.combine_rows(kern.upload(fit._f32(X)), kern.upload(fit._f32(Y)), C, a, K, PP), (K, PP))
        np.testing.assert_allclose(got, fit.combine_rows_ref(X, Y, C, a), atol=1e-5)


@needs_cl
@pytest.mark.parametrize("composition,ls", [("similarity", None), ("first_order", None), ("similarity", 16)])
def test_fit_level_kernel_matches_the_numpy_loop(composition, ls):
    model = trained()
    imgs, truths = held_out()
    fc = fit.Fitter(model, backend="opencl", composition=composition)
    kern = fc.kernels
    if ls is not None:  # a wide work-group (the GPU layout: partial sums reduced in local memory)
        kern = fit.CLKernels(kern.ctx, kern.queue)
        kern.level_ls = ls
    rng = np.random.default_rng(11)
    inits = [perturb(model, s, rng, 0.10, 10.0, 0.08) for s in truths]  # large perturbations
    shapes = np.stack(inits)
    per_face, origins = fc._level_images(imgs, shapes)
    F = len(imgs)
    same_iters = []
    for li, (sim, mi, tol, final) in ((1, (30, 30, 0.2, False)), (0, (0, 30, 0.05, True))):
        ld, lv = fc.data[li], fc.levels[li]
        c = fc.project(li, M.to_level(shapes - origins[:, None, :], lv.image_scale))
        div = np.zeros(F, dtype=bool)
        div[-1] = True  # a face that does not iterate
        args = (sim, 0.2, mi, tol, 3, composition, final)
        want = fit.fit_level_ref(ld, [pf[li] for pf in per_face], c, div, *args)
        got = kern.fit_levels([(ld.device, args, None)], [[pf[li]] for pf in per_face], c, div)[0]
        moved = np.abs(fc.shape_of(li, got.c) - fc.shape_of(li, want.c)).max(axis=(1, 2))
        assert moved.max() < 0.05  # level pixels
        assert np.all(got.diverged == want.diverged) and got.diverged[-1] and got.iterations[-1] == 0
        np.testing.assert_allclose(got.c[-1], c[-1], atol=1e-3 * np.abs(c[-1]).max())  # left alone
        same_iters.extend(got.iterations[:-1] == want.iterations[:-1])
        assert np.mean(got.stop == want.stop) >= 0.8 and np.mean(got.converged == want.converged) >= 0.8
        if final:  # the residual statistics of the final parameters
            np.testing.assert_allclose(got.ee, want.ee, rtol=1e-4)
            np.testing.assert_allclose(got.qe, want.qe, atol=1e-4 * np.abs(want.qe).max())
        else:
            assert got.qe is None and want.qe is None
    assert np.mean(same_iters) >= 0.8
    # no iterations at all: the start comes back, max_iters as the reason
    ld = fc.data[0]
    c = fc.project(0, M.to_level(shapes - origins[:, None, :], 1.0))
    args = (0, 0.2, 0, 0.05, 3, composition, True)
    got = kern.fit_levels([(ld.device, args, None)], [[pf[0]] for pf in per_face], c, np.zeros(F, bool))[0]
    assert not got.iterations.any() and set(got.stop) == {"max_iters"} and not got.converged.any()
    np.testing.assert_allclose(got.c, c, atol=1e-3 * np.abs(c).max())


@needs_cl
def test_whole_fit_matches_numpy_within_005_px(both):
    model, fn, fc = both
    imgs, truths = held_out()
    rng = np.random.default_rng(4)
    inits = [perturb(model, s, rng) for s in truths]
    rn, rc = fn.fit_batch(imgs, inits), fc.fit_batch(imgs, inits)
    assert np.mean([a.level_iterations == b.level_iterations for a, b in zip(rn, rc)]) >= 0.8
    assert np.mean([a.stop == b.stop for a, b in zip(rn, rc)]) >= 0.8
    for a, b, s in zip(rn, rc, truths):
        assert np.abs(a.shape - b.shape).max() < 0.05
        assert b.quality == pytest.approx(a.quality, abs=1e-3)
        np.testing.assert_allclose(b.appearance, a.appearance, atol=1e-2 * max(1.0, np.abs(a.appearance).max()))
        assert landmarks.normalised_error(b.shape, s) < 0.02
    # one face at a time gives the batch's answer
    single = fc.fit(imgs[0], inits[0])
    assert np.abs(single.shape - rc[0].shape).max() < 1e-3
    # degenerate inputs stay inside the buffers: a tiny image, a start far outside, NaN
    for img, start in ((imgs[1][:3, :5], truths[1]), (imgs[1], truths[1] + 4000.0), (imgs[1], truths[1] * np.nan)):
        a, b = fn.fit(img, start), fc.fit(img, start)
        assert b.diverged == a.diverged and np.isfinite(b.quality)


# ---------------------------------------------------------------------------
# devices, builds, fallback


@needs_cl
def test_device_by_name_and_bogus_names(monkeypatch):
    plat, dev = opencl.list_devices()[0]
    ctx, _ = opencl.get_context(dev.split()[0])
    assert ctx.devices[0].name.strip() == dev
    assert opencl.get_context(f"{plat[:4]}:{dev[:3]}")[0].devices[0].name.strip() == dev
    assert opencl.get_context("0:0") is not None
    with pytest.raises(OpenCLDeviceError, match="no OpenCL device matches 'no-such-gpu'.*available: 0:0"):
        opencl.get_context("no-such-gpu")
    monkeypatch.setenv(opencl.ENV_DEVICE, "bogus-device")
    with pytest.raises(OpenCLDeviceError, match="PYENGINE_OPENCL"):
        fit.Fitter(trained().levels[1], backend="auto")
    # --device wins over the environment
    assert fit.Fitter(trained().levels[1], backend="opencl", device=dev).backend == "opencl"


@needs_cl
def test_build_errors_carry_the_compiler_log():
    ctx, _ = opencl.get_context()
    bad = "__kernel void k(__global float *x) { x[0] = undeclared_thing + 1.0f; }"
    with pytest.raises(KernelBuildError) as ei:
        opencl.build_program(ctx, "broken.cl", source=bad)
    assert "broken.cl" in str(ei.value) and "undeclared_thing" in str(ei.value)
    # good programs are built once and cached
    assert opencl.build_program(ctx, fit.KERNEL_FILE) is opencl.build_program(ctx, fit.KERNEL_FILE)


class _NoPlatforms:
    """A pyopencl with no platform at all."""

    class Error(Exception):
        pass

    @staticmethod
    def get_platforms():
        return []


class _NoDevices(_NoPlatforms):
    """A pyopencl whose one platform has no device."""

    class _Platform:
        name = "Empty Platform"

        @staticmethod
        def get_devices():
            return []

    @staticmethod
    def get_platforms():
        return [_NoDevices._Platform()]


@pytest.fixture
def no_opencl(monkeypatch):
    """No usable OpenCL device (no platform), and get_context's caches and warning reset."""
    monkeypatch.setattr(opencl, "_cl", lambda: _NoPlatforms)
    monkeypatch.setattr(opencl, "_contexts", {})
    monkeypatch.setattr(opencl, "_unusable", {})
    monkeypatch.setattr(opencl, "_warned", False)
    return monkeypatch


def test_no_platform_auto_falls_back_to_numpy_and_says_so_once(no_opencl, capsys):
    lv = trained().levels[1]
    assert fit.Fitter(lv, backend="auto").backend == "numpy"
    assert fit.Fitter(lv, backend="auto", device="whatever").backend == "numpy"
    assert fit.Fitter(lv, backend="auto").backend == "numpy"
    assert opencl.get_context() is None
    assert opencl.list_devices() == []
    err = capsys.readouterr().err
    assert err.count("no OpenCL platform found") == 1 and "numpy backend" in err


@pytest.mark.parametrize("device", [None, "whatever"])
def test_no_platform_opencl_raises_the_device_error_every_time(no_opencl, capsys, device):
    lv = trained().levels[1]
    for _ in range(2):  # also once get_context has cached that there is no device
        with pytest.raises(OpenCLDeviceError, match="opencl backend needs an OpenCL device: no OpenCL platform found"):
            fit.Fitter(lv, backend="opencl", device=device)
    with pytest.raises(OpenCLDeviceError) as ei:
        opencl.get_context(device, required=True)
    assert ei.value.exit_code == 17 and "\n" not in str(ei.value)
    assert "--backend auto or numpy" in str(ei.value)
    assert (f"--device='{device}'" in str(ei.value)) == (device is not None)
    assert "numpy backend" not in capsys.readouterr().err  # no fallback, so no fallback message
    # auto after a refused opencl still falls back (and says so, once)
    assert fit.Fitter(lv, backend="auto", device=device).backend == "numpy"
    assert fit.Fitter(lv, backend="auto", device=device).backend == "numpy"
    assert capsys.readouterr().err.count("using the numpy backend") == 1


def test_without_pyopencl_or_devices_opencl_raises_and_auto_falls_back(no_opencl, capsys):
    lv = trained().levels[1]
    no_opencl.setattr(opencl, "_cl", lambda: None)
    with pytest.raises(OpenCLDeviceError, match="pyopencl is not installed"):
        fit.Fitter(lv, backend="opencl")
    assert fit.Fitter(lv, backend="auto").backend == "numpy"
    assert "pyopencl is not installed; using the numpy backend" in capsys.readouterr().err
    no_opencl.setattr(opencl, "_cl", lambda: _NoDevices)
    no_opencl.setattr(opencl, "_contexts", {})
    with pytest.raises(OpenCLDeviceError, match="no device on any OpenCL platform"):
        fit.Fitter(lv, backend="opencl")
    assert fit.Fitter(lv, backend="auto").backend == "numpy"


def _fit_files(tmp_path):
    """A model file, one image and its starting shape, for ``pyengine fit``."""
    import cv2

    from pyengine.aam.landmarks import write_pts

    M.save_model(trained(), tmp_path / "m.npz")
    img, truth = held_out()[0][0], held_out()[1][0]
    cv2.imwrite(str(tmp_path / "face.png"), np.ascontiguousarray(img[..., ::-1]))
    write_pts(tmp_path / "face.pts", truth)
    return [str(tmp_path / "m.npz"), str(tmp_path / "face.png"), "--init", str(tmp_path / "face.pts")]


def test_cli_fit_backend_opencl_with_no_device_exits_17(tmp_path):
    """End to end, in a fresh process: ``PYENGINE_OPENCL=nosuch pyengine fit ... --backend opencl``
    exits 17 with one line (a device that matches nothing where PoCL is installed, no platform at
    all where it is not); ``--backend numpy`` runs and says so."""
    import json
    import os
    import subprocess
    import sys

    args = _fit_files(tmp_path) + ["-o", str(tmp_path / "out")]
    env = {**os.environ, opencl.ENV_DEVICE: "nosuch"}
    cmd = [sys.executable, "-m", "pyengine.tools.cli", "fit", *args]
    r = subprocess.run(cmd + ["--backend", "opencl"], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 17, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pyengine fit: error: ") and "Traceback" not in r.stderr
    assert "nosuch" in lines[0]
    assert not (tmp_path / "out" / "face.pts").exists()
    r = subprocess.run(cmd + ["--backend", "numpy", "--json"], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1])["backend"] == "numpy"


def test_cli_fit_with_no_platform_opencl_exits_17_auto_runs_numpy(no_opencl, tmp_path, capsys):
    import json

    from pyengine.tools.cli import main

    args = _fit_files(tmp_path) + ["-o", str(tmp_path / "out")]
    assert main(["fit", *args, "--backend", "opencl"]) == 17
    io = capsys.readouterr()
    assert io.err.strip().splitlines() == [
        "pyengine fit: error: the opencl backend needs an OpenCL device: no OpenCL platform found; install an "
        "OpenCL driver (PoCL for CPUs: pip install 'pyopencl[pocl]') or use --backend auto or numpy"
    ]
    assert not (tmp_path / "out" / "face.pts").exists()
    assert main(["fit", *args, "--backend", "auto", "--json"]) == 0
    io = capsys.readouterr()
    assert json.loads(io.out)["backend"] == "numpy"
    assert io.err.strip().splitlines() == ["pyengine: no OpenCL platform found; using the numpy backend"]
    assert (tmp_path / "out" / "face.pts").exists()


def test_cache_dirs(monkeypatch, tmp_path):
    monkeypatch.setenv("PYENGINE_CACHE", str(tmp_path / "c"))
    assert opencl.cache_dir() == str(tmp_path / "c")
    monkeypatch.delenv("PYENGINE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert opencl.cache_dir() == str(tmp_path / "x" / "pyengine")
    monkeypatch.setenv("POCL_CACHE_DIR", "placeholder")  # so teardown restores the original state
    monkeypatch.delenv("POCL_CACHE_DIR")
    opencl._set_pocl_cache()
    import os

    assert os.environ["POCL_CACHE_DIR"] == str(tmp_path / "x" / "pyengine" / "pocl")
    assert os.path.isdir(os.environ["POCL_CACHE_DIR"])


# ---------------------------------------------------------------------------
# the robust kernel (fit_level_robust) against its numpy reference


@needs_cl
@pytest.mark.parametrize("robust,ls", [("huber", None), ("tukey", None), ("tukey", 16)])
def test_robust_fit_level_kernel_matches_the_numpy_loop(robust, ls):
    from .test_fit import _occluded

    model = trained()
    imgs, truths = held_out()
    imgs = [_occluded(i, s, 0.3, k) if k % 2 else i for k, (i, s) in enumerate(zip(imgs, truths))]
    fc = fit.Fitter(model, backend="opencl", robust=robust)
    kern = fc.kernels
    if ls is not None:  # a wide work-group: the histogram by local atomics, sums reduced in local memory
        kern = fit.CLKernels(kern.ctx, kern.queue)
        kern.level_ls = ls
    rng = np.random.default_rng(12)
    shapes = np.stack([perturb(model, s, rng, 0.03, 3.0, 0.02) for s in truths])
    per_face, origins = fc._level_images(imgs, shapes)
    F = len(imgs)
    ld, lv = fc.data[0], fc.levels[0]
    assert ld.robust == robust and fc.data[1].robust is None  # the fine level only (ROBUST_LEVELS)
    c = fc.project(0, M.to_level(shapes - origins[:, None, :], lv.image_scale))
    div = np.zeros(F, dtype=bool)
    div[-1] = True
    args = (0, 0.2, 30, 0.05, 3, "similarity", True)
    want = fit.fit_level_ref(ld, [pf[0] for pf in per_face], c, div, *args)
    got = kern.fit_levels([(ld.device, args, None)], [[pf[0]] for pf in per_face], c, div)[0]
    moved = np.abs(fc.shape_of(0, got.c) - fc.shape_of(0, want.c)).max(axis=(1, 2))
    assert moved.max() < 0.05
    assert np.mean(got.iterations == want.iterations) >= 0.8 and np.mean(got.stop == want.stop) >= 0.8
    assert got.diverged[-1] and got.iterations[-1] == 0
    ok = ~div
    np.testing.assert_allclose(got.sigma[ok], want.sigma[ok], rtol=2e-3)
    np.testing.assert_allclose(got.ee[ok], want.ee[ok], rtol=1e-4)
    scale = np.abs(want.residual[ok]).max()
    assert np.abs(got.residual[ok] - want.residual[ok]).max() < 2e-3 * scale
    # the whole fit: the same answer on both backends, robust quality and residual included
    fn = fit.Fitter(model, backend="numpy", robust=robust)
    a, b = fn.fit_batch(imgs, truths), fc.fit_batch(imgs, truths)
    for x, y in zip(a, b):
        assert np.abs(x.shape - y.shape).max() < 0.05
        assert y.quality == pytest.approx(x.quality, abs=1e-3) and y.plain_quality == pytest.approx(
            x.plain_quality, abs=1e-3
        )
        assert y.robust_scale == pytest.approx(x.robust_scale, rel=2e-3)


def test_similarity_part_of_the_warp_is_the_similarity_of_the_pixel_centres():
    """fit_level computes J c's similarity part (basis columns 0..3) in closed form: the similarity
    of s0 interpolated by a pixel's barycentrics is that similarity applied to the pixel centre
    x0, (a − 1) x0 + b rot90(x0) + t with [a − 1, b, tx, ty] = sim c[:4] (level_consts' rows)."""
    lv = trained().levels[0]
    ld = fit.precompute(lv)
    rng = np.random.default_rng(2)
    c4 = rng.normal(0, 20, 4)
    want = np.einsum("k,kdp->dp", c4, ld.J[:4])  # Σ_k J_k c_k over the similarity columns
    a1, b, tx, ty = ld.sim @ c4
    x, y = ld.x0
    got = np.stack([a1 * x - b * y + tx, b * x + a1 * y + ty])
    np.testing.assert_allclose(got, want, atol=1e-9 * np.abs(want).max())
    consts = fit.level_consts(ld)
    n = ld.K - 4  # then the shape modes' 1 / sd² (the robust step's prior) at the end
    np.testing.assert_allclose(consts[-8 - n : len(consts) - n], ld.sim[2:].ravel(), rtol=1e-6)  # rows 2, 3
    np.testing.assert_allclose(consts[len(consts) - n :], 1.0 / np.asarray(lv.shape_sd) ** 2, rtol=1e-6)


@needs_cl
def test_fit_level_final_statistics_are_those_of_the_final_parameters():
    """A level that ends back at its best evaluated parameters (stalled, out of iterations) reports
    that evaluation's Qᵀe and ‖e‖² instead of evaluating again: they must be the statistics of the
    final parameters, as a fresh numpy evaluation there gives them."""
    model = trained()
    imgs, truths = held_out()
    fc = fit.Fitter(model, backend="opencl")
    rng = np.random.default_rng(12)
    shapes = np.stack([perturb(model, s, rng, 0.10, 10.0, 0.08) for s in truths])
    per_face, origins = fc._level_images(imgs, shapes)
    ld, lv = fc.data[0], fc.levels[0]
    c = fc.project(0, M.to_level(shapes - origins[:, None, :], lv.image_scale))
    F = len(imgs)
    for args in ((0, 0.2, 30, 0.0, 2, "similarity", True), (0, 0.2, 3, 0.0, 1000, "similarity", True)):
        got = fc.kernels.fit_levels([(ld.device, args, None)], [[pf[0]] for pf in per_face], c, np.zeros(F, bool))[0]
        assert set(got.stop) <= {"stalled", "max_iters"}  # tol 0: every face ends back at its best
        e = fit.warp_error_ref([pf[0] for pf in per_face], np.arange(F), got.c, ld.x0, ld.J, lv.A0)
        np.testing.assert_allclose(got.ee, fit.row_sqnorms_ref(e), rtol=1e-4)
        qe = fit.row_dots_ref(ld.Q.T, e)
        np.testing.assert_allclose(got.qe, qe, atol=1e-4 * np.abs(qe).max())
