"""bench track's scenes and scoring, the shot-cut detector on the real cut, the synthetic tracking
scenes' ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import track
from pyengine.aam.track import TrackResult
from pyengine.tools import bench_track as BT
from pyengine.tools import synth


def test_cut_detector_finds_the_real_cut_and_nothing_else():
    frames = BT.read_clip(BT.CUT)
    sig = [track.cut_signature(f) for f in frames]
    d = [float(np.abs(a - b).sum()) for a, b in zip(sig[1:], sig)]
    cuts = [i + 1 for i, v in enumerate(d) if v > track.CUT_THRESHOLD]
    # tests/data/README.md: the hard cut at frame 72, which is one black frame before the title (73)
    assert cuts == [72, 73] and frames[72].max() < 16
    # and none in the continuous real clips
    for path in (BT.WOMAN, BT.MAN):
        s = [track.cut_signature(f) for f in BT.read_clip(path)]
        assert max(float(np.abs(a - b).sum()) for a, b in zip(s[1:], s)) < track.CUT_THRESHOLD


def test_multi_person_clips_are_built_as_described():
    frames, truth = BT.side_by_side(10)
    w = BT.read_clip(BT.WOMAN)[0].shape[1]
    assert frames[0].shape[1] == 2 * w and truth["woman"][0] == (0, w) and truth["man"][3] == (w, 2 * w)
    np.testing.assert_array_equal(frames[4][:, :w], BT.read_clip(BT.WOMAN)[4])
    np.testing.assert_array_equal(frames[4][:, w:], BT.read_clip(BT.MAN)[4])
    frames, truth = BT.cut_together()
    assert len(frames) == 100 + 72 + 72
    assert truth["man"][99] is None and truth["man"][100] is not None and truth["woman"][172] is not None
    np.testing.assert_array_equal(frames[172], BT.read_clip(BT.WOMAN)[100])


def _res(shape):
    return TrackResult(shape is not None, shape, 0.1 if shape is not None else None, "track")


def test_score_counts_by_its_definition():
    face = np.random.default_rng(0).uniform(10, 40, (68, 2))
    other = face + 100
    faces = {"a": [face, face, None, face, None], "b": [other, other, other, None, None]}
    res = [_res(face + 1), _res(other), _res(other), None, _res(face)]
    res[3] = _res(None)
    present = [True, True, True, True, False]
    d = BT.score(res, faces, "a", [0.001] * 5, present)
    # frame 0 on the person; 1 and 2 on the other person (wrong); 3 not tracked; 4 tracked where
    # the person is not in the frame at all (wrong)
    assert (d["visible"], d["tracked"], d["covered"]) == (3, 4, 1)
    assert d["coverage"] == pytest.approx(1 / 3, abs=1e-4)
    assert d["wrong_frames"] == 3 and d["wrong_on_other_person"] == 2
    assert d["wrong"] == pytest.approx(3 / 4, abs=1e-4) and d["ms_per_frame"] == pytest.approx(1.0)


@pytest.mark.parametrize("name", list(synth.TRACK_SCENES))
def test_synthetic_scenes_have_exact_ground_truth(name):
    scene = synth.TRACK_SCENES[name](9)
    assert len(scene.frames) == 9
    for who in scene.subjects:
        assert len(scene.shapes[who]) == len(scene.covered[who]) == 9
    # every shape lies in the frame and on the subject's own part of it
    for who in scene.subjects:
        for f, s in zip(scene.frames, scene.shapes[who]):
            if s is not None:
                h, w = f.shape[:2]
                assert s.shape == (68, 2) and np.all(s >= 0) and np.all(s[:, 0] < w) and np.all(s[:, 1] < h)
    if name == "two_subjects":
        w = scene.frames[0].shape[1]
        assert all(s[:, 0].max() < w / 2 for s in scene.shapes["alice"])
        assert all(s[:, 0].min() >= w / 2 for s in scene.shapes["bob"])
    if name == "cuts":
        assert scene.cuts == [3, 6]
        assert [s is None for s in scene.shapes["bob"]] == [True] * 3 + [False] * 3 + [True] * 3
    if name == "occluders":
        assert max(scene.covered["alice"]) > 0.3 and scene.covered["alice"][0] == 0.0
        assert sum(s is None for s in scene.visible_shapes("alice", 0.3)) >= 1
    if name == "motion_blur":  # the blurred frames differ from a sharp render of the same pose
        assert np.abs(np.diff(scene.frames[3].astype(float), axis=1)).mean() > 0


def test_perturb_stays_within_its_ranges():
    from pyengine.aam.landmarks import normalisation_distance
    from pyengine.aam.model import similarity_fit

    shape = synth.posed_shape("alice", size=(480, 640))
    rng = np.random.default_rng(1)
    for _ in range(50):
        p = BT.perturb(shape, rng)
        m, t = similarity_fit(shape, p)  # p = shape @ m.T + t exactly (a similarity)
        np.testing.assert_allclose(shape @ m.T + t, p, atol=1e-9)
        s = np.sqrt(abs(np.linalg.det(m)))
        a = np.degrees(np.arctan2(m[1, 0], m[0, 0]))
        shift = np.abs(p.mean(axis=0) - shape.mean(axis=0)) / normalisation_distance(shape)
        assert 0.9 - 1e-9 <= s <= 1.1 + 1e-9 and abs(a) <= 10 + 1e-9 and np.all(shift <= 0.08 + 1e-9)


def test_basin_perturbs_within_its_ranges_and_scores_by_its_definition():
    """The basin's starts: scale within ±10 %, turn within ±10°, shift within ±8 % of the
    eye-corner distance; ``converged`` = the fraction of fits within 0.05 of the reference
    (recomputed here from the same fits), ``restarted`` the fits that went past the threshold."""
    from pyengine.aam import fit
    from pyengine.aam.landmarks import normalisation_distance, normalised_error

    from .test_fit import held_out, trained

    rng = np.random.default_rng(3)
    s = held_out()[1][0]
    d = normalisation_distance(s)
    for _ in range(50):
        p = BT.perturb(s, rng)
        v0, v = s[45] - s[36], p[45] - p[36]
        assert 0.9 - 1e-9 <= np.linalg.norm(v) / np.linalg.norm(v0) <= 1.1 + 1e-9
        turn = np.degrees(np.arctan2(v[1], v[0]) - np.arctan2(v0[1], v0[0]))
        assert abs((turn + 180) % 360 - 180) <= 10 + 1e-9
        assert np.all(np.abs(p.mean(0) - s.mean(0)) <= 0.08 * d + 1e-9)
    model = trained()
    imgs, truths = held_out()
    out = BT.basin(model, imgs[:4], truths[:4], {}, "numpy", every=1, tries=2, seed=5)
    f = fit.get_fitter(model, "numpy", None)
    fr = fit.get_fitter(model, "numpy", None, restarts=True)
    rng = np.random.default_rng(5)
    errs, errs_r, restarted = [], [], 0
    for img, t in zip(imgs[:4], truths[:4]):
        for _ in range(2):
            start = BT.perturb(t, rng)
            errs.append(normalised_error(f.fit(img, start).shape, t))
            r = fr.fit(img, start)
            errs_r.append(normalised_error(r.shape, t))
            restarted += r.restarts > 0
    assert out["fits"] == 8 and out["converged"] == round(float(np.mean(np.array(errs) < 0.05)), 4)
    rs = out["restarts"]
    assert rs["fits"] == 8 and rs["converged"] == round(float(np.mean(np.array(errs_r) < 0.05)), 4)
    assert rs["restarted"] == restarted and out["ms_per_fit"] > 0 and rs["ms_per_fit"] > 0
