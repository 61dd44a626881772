"""Occlusion masks from the robust fit (pyengine.aam.occlusion) and their use in compositing:
what covers the face stays in front of the avatar (Layer.keep)."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit, occlusion
from pyengine.aam.landmarks import canonical_template

from .test_fit import _occluded, held_out, trained


def _residual_fit(level, score, sigma=2.0):
    """A stand-in FitResult carrying a residual of |r| = score · σ on the reference pixels."""
    return fit.FitResult(shape=np.zeros((68, 2)), params=np.zeros(1), shape_params=np.zeros(0),
                         appearance=np.zeros(0), quality=0.1, iterations=1, residual=score * sigma,
                         robust_scale=sigma)  # fmt: skip


def _pixel_spread(lv):
    """The appearance model's standard deviation per reference pixel over its median, at least
    0.25 (the grey cue's per-pixel scale), written out."""
    v = np.array([np.sqrt(sum((lv.A[p, i] * lv.app_sd[i]) ** 2 for i in range(lv.A.shape[1])))
                  for p in range(lv.n_pixels)])  # fmt: skip
    return np.maximum(v / np.median(v), 0.25)


def test_mask_scores_cleans_and_is_stable_in_time():
    lv = trained().levels[0]
    h, w = lv.frame_shape
    ys, xs = np.divmod(np.asarray(lv.pixel_index), w)
    block = (ys > 0.6 * h) & (xs > 0.3 * w) & (xs < 0.7 * w)  # an occluder over the lower face
    rng = np.random.default_rng(0)
    spread = _pixel_spread(lv)
    score = np.abs(rng.normal(0, 1, lv.n_pixels))  # inliers: |r| ~ σ at the pixel's own spread
    score[block] = 8.0
    speck = np.zeros(lv.n_pixels, dtype=bool)
    speck[rng.choice(np.flatnonzero(~block), 5, replace=False)] = True  # isolated outliers
    score[speck] = 9.0
    ot = occlusion.OcclusionTracker()
    o = ot.update(_residual_fit(lv, score * spread), lv)
    m = o.at_pixels(lv)
    inner = block & (ys > 0.65 * h) & (xs > 0.35 * w) & (xs < 0.65 * w)
    assert m[inner].min() > 0.9  # the occluder's inside
    far = ~block & (ys < 0.5 * h)
    assert m[far & ~speck].max() < 0.05 and m[speck & far].max() < 0.5  # specks opened away
    # the face's cells: those whose pixel (step·i, step·j) lies within one pixel of a face pixel
    near = {(int(y + dy) // o.step, int(x + dx) // o.step) for y, x in zip(ys, xs) for dy in (-1, 0, 1)
            for dx in (-1, 0, 1) if (y + dy) % o.step == 0 and (x + dx) % o.step == 0}  # fmt: skip
    cells = np.array(sorted(i * o.mask.shape[1] + j for i, j in near if 0 <= i < o.mask.shape[0] and
                            0 <= j < o.mask.shape[1]))  # fmt: skip
    assert o.fraction == pytest.approx(float(o.mask.ravel()[cells].mean()))
    # time: a rising score is taken at once, a falling one decays (no flash of avatar over the hand)
    o2 = ot.update(_residual_fit(lv, np.abs(rng.normal(0, 1, lv.n_pixels)) * spread), lv)
    m2 = o2.at_pixels(lv)
    assert 0.3 < m2[inner].mean() < 0.8
    for _ in range(10):
        o3 = ot.update(_residual_fit(lv, np.abs(rng.normal(0, 1, lv.n_pixels)) * spread), lv)
    assert o3 is None  # decayed below min_fraction: nothing to do downstream
    assert ot.update(None, lv) is None and ot._prev is None


def test_keep_grid_maps_the_reference_frame_onto_the_canonical_grid():
    lv = trained().levels[0]
    t = canonical_template()
    h, w = lv.frame_shape
    mask = np.zeros((h, w), np.float32)
    # occlude the reference frame's right half (x beyond the mean of s0)
    xm = float(lv.s0[:, 0].mean())
    mask[:, int(np.ceil(xm)) + 1 :] = 1.0
    o = occlusion.Occlusion(mask, 0.5, id(lv))
    keep = o.keep_grid(lv)
    assert keep.shape == t.grid_shape and keep.dtype == np.uint8
    # the template's landmarks left of the centre stay drawn, those right of it are kept out
    n = 0
    for i in range(27, 68):  # inner landmarks (the outline's lie on the raster's edge)
        x, y = t.points[i]
        sx = lv.s0[i, 0]
        if sx < xm - 3:
            assert keep[int(round(y)), int(round(x))] == 255
            n += 1
        elif sx > xm + 3:
            assert keep[int(round(y)), int(round(x))] == 0
            n += 1
    assert n > 20
    # outside the face: drawn (nothing to keep out)
    assert keep[0, 0] == 255


def test_robust_fit_gives_a_mask_over_the_occluder():
    model = trained()
    imgs, truths = held_out()
    lv = model.levels[0]
    f = fit.Fitter(model, backend="numpy", robust="tukey")
    T = canonical_template().triangles
    hits, falses = [], []
    for k in range(4):
        img = _occluded(imgs[k], truths[k], 0.3, k)
        r = f.fit(img, truths[k])
        o = occlusion.OcclusionTracker().update(r, lv)
        assert o is not None
        # the reference pixels under the bar, by the true shape
        pos = (lv.pixel_bary[:, :, None] * truths[k][T[lv.pixel_tri]]).sum(axis=1)
        lo, hi = truths[k].min(axis=0), truths[k].max(axis=0)
        under = pos[:, 1] > hi[1] - 0.3 * (hi[1] - lo[1]) + 2
        clear = pos[:, 1] < hi[1] - 0.3 * (hi[1] - lo[1]) - 6
        m = o.at_pixels(lv)
        hits.append(np.mean(m[under] > 0.5))
        falses.append(np.mean(m[clear] > 0.5))
    assert np.mean(hits) > 0.6 and np.mean(falses) < 0.1


def test_engine_keeps_an_occluder_in_front(subject_models, tracking_model):
    from pyengine.avatar.transfer import Avatar
    from pyengine.engine import Engine
    from pyengine.options import TransferOptions
    from pyengine.tools import bench_look, synth

    from .conftest import TRACK_SIZE

    ogre = subject_models["ogre"]
    avatar = Avatar(tracking_model, {c: ogre for c in ("face", "right_eye", "left_eye", "nose", "mouth")})
    rng = np.random.default_rng(0)
    scene = []
    for i, (f, p) in enumerate(synth.performance("alice", n_frames=6, seed=1, size=TRACK_SIZE)):
        m, col = bench_look._mic(TRACK_SIZE, p, i / 5, rng)
        scene.append((bench_look._paste(f, m, col, rng), m, f))
    kept = {}
    for on in (True, False):
        eng = Engine(tracking_model, avatar, occlusion=on, smoothing=0.0)
        outs = [eng.process(img) for img, _, _ in scene]
        kept[on] = outs
        if on:  # the robust fit holds every frame (least squares loses some under the microphone)
            assert eng.tracked == len(scene)
    clean = Engine(tracking_model, avatar, smoothing=0.0)
    clean_outs = [clean.process(f) for _, _, f in scene]
    occ_frames, masks, frames = ([s[i] for s in scene] for i in range(3))
    frac, covered = bench_look._kept(kept[True], clean_outs, occ_frames, frames, masks)
    assert covered > 500  # the microphone lies over the avatar's footprint
    assert frac > 0.8  # with occlusion handling it stays in front
    frac_off, _ = bench_look._kept(kept[False], clean_outs, occ_frames, frames, masks)
    assert frac_off < frac - 0.3  # without, the avatar is drawn over it (where the face is tracked)
    assert TransferOptions().occlusion is True and TransferOptions(occlusion=False).occlusion is False


def test_a_wider_avatar_stays_inside_the_persons_outline():
    from pyengine.avatar import transfer
    from pyengine.avatar.render import Layer, composite_reference

    t = canonical_template()
    src = t.points.astype(np.float64) * 0.8 + np.array([40.0, 30.0])
    assert transfer.inside_outline(None, src, src) is None  # inside: nothing to do
    c = src.mean(axis=0)
    dst = src.copy()
    dst[:17, 0] = c[0] + 1.25 * (src[:17, 0] - c[0])  # the avatar's jaw wider than the person's
    keep = transfer.inside_outline(None, src, dst)
    assert keep.shape == t.grid_shape and keep.dtype == np.uint8
    # drawn through the avatar's mesh, a white face layer with that keep stays inside the person's outline
    part = transfer._part("face")
    tex = np.zeros((part.h, part.w, 4), np.uint8)
    tex[...] = 255
    frame = np.zeros((320, 320, 4), np.uint8)
    frame[..., 3] = 255
    layer = Layer(texture=tex, src=part.src, dst=dst.astype(np.float32), triangles=part.triangles,
                  keep=transfer._box(keep, part))  # fmt: skip
    composite_reference(frame, [layer])
    import cv2

    inside = np.zeros((320, 320), np.uint8)
    cv2.fillPoly(inside, [np.rint(transfer._outline(src)).astype(np.int32)], 1)
    grown = cv2.dilate(inside, np.ones((7, 7), np.uint8)) > 0
    drawn = frame[..., 0] > 128
    assert drawn.sum() > 1000 and not (drawn & ~grown).any()  # nothing beyond the outline (+ the soft edge)
    shrunk = cv2.erode(inside, np.ones((9, 9), np.uint8)) > 0
    avatar = np.zeros((320, 320), np.uint8)
    cv2.fillPoly(avatar, [np.rint(transfer._outline(dst)).astype(np.int32)], 1)
    assert drawn[shrunk & (avatar > 0)].mean() > 0.95  # and inside it, the avatar is drawn


def test_the_mask_goes_into_the_frame_where_the_fit_puts_each_reference_pixel():
    from pyengine.avatar import transfer

    model = trained()
    lv = model.levels[0]
    imgs, truths = held_out()
    h, w = lv.frame_shape
    ys, xs = np.mgrid[0:h, 0:w]
    mask = (xs > w / 2).astype(np.float32)  # the reference frame's right half occluded
    o = occlusion.Occlusion(mask, 0.5, id(lv))
    shape = truths[0]
    fm = occlusion.to_frame(o, lv, shape, imgs[0].shape[:2])
    T = canonical_template().triangles
    pos = (lv.pixel_bary[:, :, None] * shape[T[lv.pixel_tri]]).sum(axis=1)  # the warp, written out
    want = mask.ravel()[lv.pixel_index]
    got = fm.sample(pos[:, 0].astype(np.float32)[None], pos[:, 1].astype(np.float32)[None])[0]
    far = np.abs(xs.ravel()[lv.pixel_index] - w / 2) > 4
    assert np.abs(got[far] - want[far]).mean() < 0.05
    assert fm.sample(np.float32([[-50.0]]), np.float32([[-50.0]]))[0, 0] == 0.0  # outside: not occluded
    # through the avatar's mesh (here the same shape): the keep mask is 0 over the right half only
    keep = transfer.frame_keep(None, fm, shape, shape, False)
    t = canonical_template()
    for i in (30, 33, 51, 57):  # nose and mouth on the centre line: in between
        assert 0 <= keep[int(t.points[i, 1]), int(t.points[i, 0])] <= 255
    right, left = 45, 36  # the outer eye corners: image left (the face's right) and right
    lx = shape[left, 0] < shape[right, 0]
    a, b = (left, right) if lx else (right, left)
    assert keep[int(t.points[a, 1]), int(t.points[a, 0])] > 200  # drawn where the frame is clear
    assert keep[int(t.points[b, 1]), int(t.points[b, 0])] < 55  # kept out where it is covered


def _bt601_chroma(rgb):
    """(Cr, Cb) − 128 of RGB by ITU-R BT.601 (full range), written out."""
    r, g, b = (np.asarray(rgb, dtype=np.float64)[..., k] for k in range(3))
    y = 0.299 * r + 0.587 * g + 0.114 * b
    return np.stack([(r - y) / 1.402, (b - y) / 1.772], axis=-1)


def test_colour_cue_finds_an_occluder_whose_grey_the_model_explains():
    """A patch of another colour (a clean residual: the grey cue sees nothing) is masked from
    the frame's chroma against the person's face texture; without the model it is not."""
    model = trained()
    imgs, truths = held_out()
    lv = model.levels[0]
    img, truth = imgs[0], truths[0]
    T = canonical_template().triangles
    pos = (lv.pixel_bary[:, :, None] * truth[T[lv.pixel_tri]]).sum(axis=1)  # each reference pixel in the frame
    # the colour model at the cells' pixels is the face texture's chroma carried there (definition)
    cm = occlusion.colour_model(model, lv)
    g = occlusion._geometry(lv)
    comp = model.components["face"]
    gh, gw = canonical_template().grid_shape
    tex = np.zeros((gh * gw, 3))
    tex[comp.pixel_index] = comp.mean_texture
    tp = (lv.pixel_bary[:, :, None] * canonical_template().points[T[lv.pixel_tri]]).sum(axis=1)[g.sub]
    near = np.rint(tp).astype(int)
    want = _bt601_chroma(tex.reshape(gh, gw, 3)[near[:, 1], near[:, 0]])
    ok = cm.valid & (np.abs(tp - near).max(axis=1) < 0.2)
    assert ok.sum() > 100 and np.median(np.abs(cm.mean.T[ok] - want[ok])) < 1.0
    # a saturated green patch over the left cheek, grey level close to the skin's
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    x0, x1 = int(lo[0] + 0.1 * (hi[0] - lo[0])), int(lo[0] + 0.45 * (hi[0] - lo[0]))
    y0, y1 = int(lo[1] + 0.45 * (hi[1] - lo[1])), int(lo[1] + 0.8 * (hi[1] - lo[1]))
    occ_img = img.copy()
    grey = float(np.mean(img[y0:y1, x0:x1] @ np.array([0.299, 0.587, 0.114])))
    occ_img[y0:y1, x0:x1] = np.clip(np.array([grey - 60, grey + 45, grey - 60]), 0, 255)
    clean = fit.FitResult(shape=truth, params=np.zeros(1), shape_params=np.zeros(0), appearance=np.zeros(0),
                          quality=0.1, iterations=1, residual=np.zeros(lv.n_pixels), robust_scale=2.0)  # fmt: skip
    assert occlusion.OcclusionTracker().update(clean, lv, occ_img) is None  # no model: grey alone, nothing
    assert occlusion.OcclusionTracker(model).update(clean, lv, img) is None  # the clean frame: nothing
    o = occlusion.OcclusionTracker(model).update(clean, lv, occ_img)
    assert o is not None
    m = o.at_pixels(lv)
    under = (pos[:, 0] > x0 + 3) & (pos[:, 0] < x1 - 4) & (pos[:, 1] > y0 + 3) & (pos[:, 1] < y1 - 4)
    clear = (pos[:, 0] > x1 + 12) | (pos[:, 1] < y0 - 12) | (pos[:, 1] > y1 + 12)
    assert under.sum() > 200 and m[under].mean() > 0.95
    assert m[clear].mean() < 0.02


def test_a_speck_of_one_frame_or_a_small_blob_is_not_an_occluder():
    lv = trained().levels[0]
    h, w = lv.frame_shape
    ys, xs = np.divmod(np.asarray(lv.pixel_index), w)
    spread = _pixel_spread(lv)
    cy, cx = np.median(ys), np.median(xs)
    blob = (ys - cy) ** 2 + (xs - cx) ** 2 < (0.12 * w) ** 2  # ~4.5 % of the face
    speck = (ys - cy) ** 2 + (xs - cx - 0.25 * w) ** 2 < (0.05 * w) ** 2  # under 2 % of the face
    assert 0.03 < blob.mean() and speck.mean() < 0.02
    quiet = np.zeros(lv.n_pixels)
    ot = occlusion.OcclusionTracker()
    assert ot.update(_residual_fit(lv, quiet), lv) is None
    loud = np.where(blob | speck, 8.0, 0.0) * spread
    o = ot.update(_residual_fit(lv, loud), lv)  # new this frame: not yet (one frame's flash)
    assert o is None or o.at_pixels(lv)[blob].mean() < 0.1
    o = ot.update(_residual_fit(lv, loud), lv)  # the second frame running: the blob, not the speck
    m = o.at_pixels(lv)
    assert m[blob & ((ys - cy) ** 2 + (xs - cx) ** 2 < (0.08 * w) ** 2)].min() > 0.9
    assert m[speck & ((ys - cy) ** 2 + (xs - cx - 0.25 * w) ** 2 < (0.02 * w) ** 2)].max() < 0.1
    first = occlusion.OcclusionTracker().update(_residual_fit(lv, loud), lv)  # after a reset: at once
    assert first is not None and first.at_pixels(lv)[blob].mean() > 0.8


def test_keep_on_grid_is_the_mask_sampled_through_the_mesh():
    """``FrameMask.keep_on_grid`` (every GRID_STEP-th grid pixel, interpolated) against the mask
    sampled at every grid pixel's frame position (``grid_map @ points``)."""
    from pyengine.avatar import transfer

    part = transfer._part("face")
    t = canonical_template()
    pts = t.points * 0.6 + np.array([30.0, 20.0])
    yy, xx = np.mgrid[0:220, 0:220].astype(np.float32)
    mask = np.clip((xx - 90.0) / 20.0, 0.0, 1.0) * np.clip((150.0 - yy) / 20.0, 0.0, 1.0)  # a smooth ramp
    fm = occlusion.FrameMask(mask.astype(np.float32), np.zeros(2), 1.0)
    got = fm.keep_on_grid(part.grid_map, part.h, part.w, pts)
    mx = (part.grid_map @ pts[:, 0]).reshape(part.h, part.w).astype(np.float32)
    my = (part.grid_map @ pts[:, 1]).reshape(part.h, part.w).astype(np.float32)
    want = 255.0 * (1.0 - fm.sample(mx, my))
    face = np.asarray(part.grid_map.sum(axis=1)).reshape(part.h, part.w) > 0.99  # rows on the mesh
    s = occlusion.GRID_STEP
    assert np.abs(got[::s, ::s] - want[::s, ::s])[face[::s, ::s]].max() <= 1.0  # exact at the samples
    inner = face & (np.abs(np.diff(face, axis=0, prepend=False)) == 0)
    assert np.abs(got.astype(float) - want)[inner].mean() < 2.0  # and close between them
