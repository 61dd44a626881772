"""The occlusion mask's Rust pass (``pyengine._native.OcclusionPass``, behind
``OcclusionTracker.update``) against its numpy/OpenCV reference (``update_numpy``): frame by
frame on a tracked scene with an occluder (robust fits, the colour cue, the memory in time)
and on stand-in residuals through every setting's branch, the masks and frame positions are
identical and the fractions agree to float32 rounding; the same for the mask carried into the
frame (``to_frame``: ``_native.occlusion_frame_mask``) and the avatar's keep on its grid
(``FrameMask.keep_on_grid``: ``_native.GridKeep``).

The Rust code writes OpenCV's operations out as OpenCV 5.1 computes them on x86-64 (its float
``remap`` with fused multiply-adds, the Gaussian's 8-lane vector sums): on another OpenCV or
CPU the two may differ in the last bits, and then these exact comparisons say so."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit, occlusion

from .test_fit import trained

pytestmark = pytest.mark.skipif(not occlusion.native_available(), reason="the Rust extension lacks OcclusionPass")


def _same(a, b, where: str) -> None:
    assert (a is None) == (b is None), f"{where}: one has a mask, the other not"
    if a is None:
        return
    assert a.mask.dtype == b.mask.dtype == np.float32 and a.mask.shape == b.mask.shape, where
    assert np.array_equal(a.mask, b.mask), f"{where}: masks differ by up to {np.abs(a.mask - b.mask).max()}"
    assert abs(a.fraction - b.fraction) <= 1e-6 * max(1.0, b.fraction), where
    assert a.step == b.step and a.level_key == b.level_key and np.array_equal(a.points, b.points), where
    assert (a.positions is None) == (b.positions is None), where
    if a.positions is not None:
        assert np.array_equal(a.positions, b.positions), where


def _pair(model, **kw):
    return occlusion.OcclusionTracker(model, native=True, **kw), occlusion.OcclusionTracker(model, native=False, **kw)


def tracked_hand_scene(model, n: int, rng):
    """bench look's hand scene (a palm and fingers sliding over the lower face) of ``n`` frames,
    tracked with the engine's robust fit: ``(frame index, image, TrackResult)`` per frame."""
    from pyengine.aam.track import Tracker
    from pyengine.engine import OCCLUSION_ROBUST
    from pyengine.tools import bench_look, synth

    from .conftest import TRACK_SIZE

    tr = Tracker(model, robust=OCCLUSION_ROBUST)
    for i, (f, p) in enumerate(synth.performance("alice", n_frames=n, seed=1, size=TRACK_SIZE)):
        m, col = bench_look._hand(TRACK_SIZE, p, i / (n - 1), rng)
        img = bench_look._paste(f, m, col, rng)
        yield i, img, tr.step(img)


def test_tracked_scene_with_a_hand_gives_the_same_masks(tracking_model):
    """bench look's hand scene (a palm and fingers sliding over the lower face), tracked with the
    robust fit: every frame's mask, with the colour cue and the memory in time, is the
    reference's; the frame masks and keep grids downstream are then the same too."""
    from pyengine.avatar.transfer import _part, frame_keep

    rng = np.random.default_rng(0)
    lv = tracking_model.levels[0]
    nat, ref = _pair(tracking_model)
    masked = 0
    n = 12
    for i, img, r in tracked_hand_scene(tracking_model, n, rng):
        fr = r.fit if r.tracked else None
        a, b = nat.update(fr, lv, img), ref.update(fr, lv, img)
        _same(a, b, f"frame {i}")
        if a is not None:
            masked += 1
            fa = occlusion.to_frame(a, lv, r.fit.shape, img.shape[:2], native=True)
            fb = occlusion.to_frame(b, lv, r.fit.shape, img.shape[:2], native=False)
            assert fa.mask.dtype == fb.mask.dtype and np.array_equal(fa.mask, fb.mask), f"frame {i}: frame masks"
            assert np.array_equal(fa.origin, fb.origin) and fa.scale == fb.scale
            assert fa.mask.max() > 0.5  # (the hand is in the frame mask)
            part = _part("face")
            args = (part.grid_map, part.h, part.w, r.shape)
            ka, kb = fa.keep_on_grid(*args, native=True), fb.keep_on_grid(*args, native=False)
            assert ka.dtype == np.uint8 and np.array_equal(ka, kb), f"frame {i}: keeps differ"
            assert ka.min() < 128  # (the hand is kept in front somewhere on the grid)
            assert np.array_equal(frame_keep(None, fa, r.shape, r.shape, False),
                                  frame_keep(None, fb, r.shape, r.shape, False))  # fmt: skip
    assert masked >= n // 2  # the hand is found on most frames (not a test of nothing)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"confirm": False},
        {"min_area": 0.0},
        {"blur": 0.0},
        {"close_frac": 0.0, "grow_frac": 0.0},
        {"open_frac": 0.0, "pixel_scale": 0.0},
        {"decay": 0.0, "motion_frac": 0.0},
        {"min_area": 0.3},  # every blob a speck
    ],
)
def test_stand_in_residuals_through_every_setting(kw):
    """Residuals with a moving block, specks and noise over a few frames (a frame without a fit
    between: the memory resets), the grey cue alone and with a frame (the colour cue, RGB and
    RGBA), on each setting: the Rust pass and the reference agree."""
    model = trained()
    lv = model.levels[0]
    h, w = lv.frame_shape
    ys, xs = np.divmod(np.asarray(lv.pixel_index), w)
    from .test_fit import held_out

    imgs, truths = held_out()
    rng = np.random.default_rng(1)
    for frame_kind in ("none", "rgb", "rgba"):
        nat, ref = _pair(model if frame_kind != "none" else None, **kw)
        for t in range(7):
            if t == 3:
                _same(nat.update(None, lv), ref.update(None, lv), "no fit")
                continue
            score = np.abs(rng.normal(0, 1, lv.n_pixels))
            x0 = 0.2 + 0.08 * t
            score[(ys > 0.55 * h) & (xs > x0 * w) & (xs < (x0 + 0.35) * w)] = rng.uniform(2.5, 9.0)
            score[rng.choice(lv.n_pixels, 8, replace=False)] = 10.0  # specks
            sigma = float(rng.uniform(1.0, 3.0))
            r = fit.FitResult(shape=truths[t % len(truths)], params=np.zeros(1), shape_params=np.zeros(0),
                              appearance=np.zeros(0), quality=0.1, iterations=1,
                              residual=(score * sigma).astype(np.float64), robust_scale=sigma)  # fmt: skip
            img = None
            if frame_kind != "none":
                img = imgs[t % len(imgs)].copy()
                img[h // 2 :, : w // 2] = (40, 200, 60)  # a patch of another colour
                if frame_kind == "rgba":
                    img = np.dstack([img, np.full(img.shape[:2], 255, np.uint8)])
            _same(nat.update(r, lv, img), ref.update(r, lv, img), f"{kw} {frame_kind} frame {t}")


def test_keep_on_grid_matches_on_an_affine_map_and_off_the_mask():
    """A mask sampled partly outside itself (0 there) through a sheared affine grid map: the Rust
    keep is the reference's, a real comparison (both off and on the mask)."""
    import scipy.sparse as sp

    h, w = 6 * occlusion.GRID_STEP + 3, 5 * occlusion.GRID_STEP + 1
    rng = np.random.default_rng(9)
    mask = rng.uniform(0.0, 1.05, (17, 23)).astype(np.float32)
    pts = np.zeros((68, 2), np.float32)
    pts[1] = (0.9, 0.2)  # grid pixel (x, y) -> x · point 1 + y · point 2 + point 3
    pts[2] = (-0.1, 0.7)
    pts[3] = (-2.5, 1.25)
    ys, xs = np.mgrid[0:h, 0:w]
    rows = np.arange(h * w)
    gm = sp.csr_matrix((np.r_[xs.ravel(), ys.ravel(), np.ones(h * w)].astype(np.float64),
                        (np.r_[rows, rows, rows], np.r_[np.ones(h * w, int), np.full(h * w, 2), np.full(h * w, 3)])),
                       shape=(h * w, 68))  # fmt: skip
    fm = occlusion.FrameMask(mask, np.array([0.5, -1.0]), 0.8)
    a, b = fm.keep_on_grid(gm, h, w, pts, native=True), fm.keep_on_grid(gm, h, w, pts, native=False)
    assert np.array_equal(a, b)
    assert a.max() == 255 and a.min() < 128  # (samples off the mask: none; on it: some)


def test_bad_input_is_a_clear_error():
    from pyengine import _native

    model = trained()
    lv = model.levels[0]
    ot = occlusion.OcclusionTracker(model, native=True)
    p, has_colour = ot._native_pass(lv)
    assert has_colour
    with pytest.raises(ValueError, match="residual"):
        p.update(np.zeros(3, np.float32), 1.0, np.zeros((68, 2), np.float32), None)
    with pytest.raises(ValueError, match="sigma"):
        p.update(np.zeros(lv.n_pixels, np.float32), 0.0, np.zeros((68, 2), np.float32), None)
    with pytest.raises(ValueError, match="points"):
        p.update(np.zeros(lv.n_pixels, np.float32), 1.0, np.zeros((5, 2), np.float32), None)
    with pytest.raises(ValueError, match="too small"):
        _native.OcclusionPass(1, 1, *([None] * 11), 2.0, 3.5, 2.0, 3.5, 0.0, True, 0.0, 0.6, 68)
    with pytest.raises(ValueError, match="step"):
        _native.GridKeep(np.zeros((4, 3), np.int64), np.zeros((4, 3), np.float32), 2, 2, 8, 8, 3, 68)
    with pytest.raises(ValueError, match="verts"):
        _native.GridKeep(np.full((4, 3), 70, np.int64), np.zeros((4, 3), np.float32), 2, 2, 8, 8, 4, 68)
    with pytest.raises(ValueError, match="positions"):
        _native.occlusion_frame_mask(np.zeros(3, np.float32), np.zeros((2, 2), np.float32), 0.0, 0.0, 1.0, 4, 4)
    with pytest.raises(ValueError, match="lo < hi"):
        _native.OcclusionPass(8, 8, *([None] * 11), 3.5, 2.0, 2.0, 3.5, 0.0, True, 0.0, 0.6, 68)
