"""Issue 12: a face behind an occluder is kept on its visible part (pyengine.aam.accept), and
only the model's person is.

Synthetic and deterministic: alice's tracking model (conftest), the generator's occluder scene
(a skin-coloured hand over up to 60% of the face's height) and bob's face for the wrong person.
"""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import accept
from pyengine.aam.fit import MAD_SCALE, get_fitter
from pyengine.aam.landmarks import normalised_error
from pyengine.aam.track import Tracker
from pyengine.tools import synth

from .conftest import TRACK_SIZE

FIT = {"robust": "tukey"}  # the engine's fit (bench_track.engine_fit_options)
N = 30  # frames of the occluder scene: the hand peaks at frame 15


@pytest.fixture(scope="module")
def occluders():
    return synth.scene_occluders(N, size=TRACK_SIZE)


def _fitter(model):
    return get_fitter(model, "numpy", None, **FIT)


def _texture_basis(model):
    """An orthonormal basis of span{1, A0, A} of the fine level, built here from the model's own
    mean and modes (numpy's QR), independent of the fitter's precompute."""
    lv = model.levels[0]
    cols = np.column_stack([np.ones(lv.n_pixels), np.asarray(lv.A0, float), np.asarray(lv.A, float)])
    return np.linalg.qr(cols)[0]


def test_whole_face_score_is_the_calibrated_robust_score(tracking_model, occluders):
    """Nothing rejected (threshold 0): the score is 1.4826 median|r| / sd(t), r the least-squares
    residual outside span{1, A0, A} (model.calibrate_quality's robust score)."""
    fitter = _fitter(tracking_model)
    rgb, shape = occluders.frames[0], occluders.shapes["alice"][0]
    t = accept.texture(fitter, rgb, shape)
    v = accept.visible_score(fitter, t, reject=0.0)
    Q = _texture_basis(tracking_model)
    r = t - Q @ (Q.T @ t)
    want = MAD_SCALE * np.median(np.abs(r)) / np.std(t)
    assert v.fraction == 1.0 and v.kept[np.unique(tracking_model.levels[0].pixel_tri)].all()
    assert v.score == pytest.approx(want, rel=1e-6)


def test_texture_is_the_frame_warped_to_the_reference(tracking_model, occluders):
    """The texture at the true shape of an unoccluded frame is explained by the model: its
    residual is far below the texture's own spread."""
    fitter = _fitter(tracking_model)
    t = accept.texture(fitter, occluders.frames[0], occluders.shapes["alice"][0])
    assert t.shape == (tracking_model.levels[0].n_pixels,)
    Q = _texture_basis(tracking_model)
    assert np.linalg.norm(t - Q @ (Q.T @ t)) < 0.2 * np.linalg.norm(t - t.mean())


def test_a_covered_half_is_left_out_of_the_score(tracking_model):
    """A model instance with the lower half of its reference frame replaced by a flat grey (an
    occluder): the visible score drops the covered triangles and scores the rest as the noise
    it holds, where the robust score of the whole face is dominated by the cover."""
    fitter = _fitter(tracking_model)
    lv = tracking_model.levels[0]
    rng = np.random.default_rng(3)
    lam = rng.normal(0, 1, lv.A.shape[1]) * np.asarray(lv.app_sd, float)
    t = 1.3 * (np.asarray(lv.A0, float) + np.asarray(lv.A, float) @ lam) + 20.0
    t = t + rng.normal(0, 1.0, t.shape)
    h, w = lv.frame_shape
    y = np.asarray(lv.pixel_index) // w
    covered = y > 0.55 * h
    t_occ = np.where(covered, 200.0, t)
    clean = accept.visible_score(fitter, t)
    v = accept.visible_score(fitter, t_occ)
    tri = np.asarray(lv.pixel_tri)
    kept_px = v.kept[tri]
    assert np.mean(kept_px[covered]) < 0.1  # the cover is left out ...
    assert np.mean(kept_px[~covered]) > 0.8  # ... the rest kept
    assert v.fraction == pytest.approx(np.mean(kept_px))
    assert v.score < 1.5 * clean.score
    Q = _texture_basis(tracking_model)
    r = t_occ - Q @ (Q.T @ t_occ)
    assert MAD_SCALE * np.median(np.abs(r)) / np.std(t_occ) > 3 * v.score  # the whole-face robust score
    # the visible part carried from the last frame, when the cover was smaller (hysteresis: a kept
    # triangle leaves only below KEEP_MIN): the triangles wholly under the grown cover still leave
    before = accept.visible_score(fitter, np.where(y > 0.7 * h, 200.0, t))
    carried = accept.visible_score(fitter, t_occ, kept=before.kept)
    n = np.bincount(tri, minlength=len(v.kept))
    under = (n > 0) & (np.bincount(tri, weights=covered.astype(float), minlength=len(v.kept)) == n)
    assert under.sum() > 10 and not carried.kept[under].any()
    assert before.kept[under].any()  # some of them were kept before the cover grew
    assert carried.score < 1.5 * clean.score


def test_the_covered_face_stays_tracked(tracking_model, occluders):
    """Every frame of the occluder scene whose face is at most half covered is tracked on the person
    with the visible-part acceptance; without it the frames under the hand are lost."""
    shapes = occluders.visible_shapes("alice")
    runs = {}
    for mv in (None, 0.3):
        tr = Tracker(tracking_model, backend="numpy", min_visible=mv, **FIT)
        runs[mv] = ([tr.step(f) for f in occluders.frames], tr)
    on = [r for r, s in zip(runs[0.3][0], shapes) if s is not None]
    off = [r for r, s in zip(runs[None][0], shapes) if s is not None]
    assert sum(r.tracked for r in on) >= 0.95 * len(on)
    assert sum(r.tracked for r in off) < sum(r.tracked for r in on)
    assert runs[0.3][1].from_visible > 0 and runs[None][1].from_visible == 0
    for r, s in zip(runs[0.3][0], shapes):
        if r.tracked and s is not None:
            assert normalised_error(r.shape, s) < 0.1
    vis = [r.visible for r in runs[0.3][0] if r.visible is not None]
    assert vis and min(vis) >= 0.3


def test_another_person_is_not_taken_for_the_covered_one(tracking_model, occluders):
    """alice's model fitted on bob's face, scored on the visible parts alice's own occluded frames
    kept: every one fails (the calibrated threshold), so the identity is not carried to him."""
    tr = Tracker(tracking_model, backend="numpy", **FIT)
    kepts = []
    for f in occluders.frames:
        tr.step(f)
        if tr._kept is not None:
            kepts.append(tr._kept.copy())
    assert kepts
    bob = synth._scene_of("bob", 4, 12, TRACK_SIZE)
    for rgb, pts in bob:
        r = tr.fitter.fit(rgb, pts)
        for k in kepts:
            tr._kept = k
            v = accept.visible(tr.fitter, rgb, tr._project(r.shape), k, tr.fitter.data[0].reject, tr._sigma)
            assert v.score > tr.max_quality
            assert tr.visible_part(rgb, r) is None


def test_min_visible_is_checked(tracking_model):
    with pytest.raises(ValueError, match="min_visible"):
        Tracker(tracking_model, backend="numpy", min_visible=0.0, **FIT)
    # the least-squares fit has no triangle rejection to score: the acceptance is off
    assert Tracker(tracking_model, backend="numpy").min_visible is None


def test_projection_keeps_texture_coordinates(tracking_model, occluders):
    """accept.texture samples the fine level at the fitter's own crop: the same texture whatever the
    frame's size around the face (a crop of the frame, shifted by a multiple of the level factor)."""
    fitter = _fitter(tracking_model)
    rgb, shape = occluders.frames[3], occluders.shapes["alice"][3]
    t = accept.texture(fitter, rgb, shape)
    f = fitter._factor
    x0 = y0 = 4 * f
    t2 = accept.texture(fitter, np.ascontiguousarray(rgb[y0:, x0:]), shape - (x0, y0))
    assert np.allclose(t, t2, atol=1e-3)


def test_no_identity_is_carried_over_a_cut(tracking_model, occluders):
    """alice behind the hand, then a cut to bob (another room): her model never tracks him, neither
    from her last fit nor on his visible part."""
    frames = list(occluders.frames[:16]) + [f for f, _ in synth._scene_of("bob", 4, 12, TRACK_SIZE)]
    tr = Tracker(tracking_model, backend="numpy", **FIT)
    res = [tr.step(f) for f in frames]
    assert tr.from_visible > 0  # alice was kept on her visible part before the cut
    assert tr.cuts >= 1
    assert not any(r.tracked for r in res[16:])
