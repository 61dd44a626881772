"""Training faces at the frame's border (issue 12's basin): a face whose landmarks lie just outside
the frame (the woman's chin 1-7 px below it, frames 75-142 of ``face_clip.mp4``) is a training
candidate, its AAM-refined landmarks may stay there, and ``train DIR`` takes it; one farther out
(``landmarks.BORDER_MARGIN`` of the eye-corner distance) is "at the border"."""

import numpy as np

from pyengine.aam import landmarks as L
from pyengine.aam.landmarks import canonical_template, normalisation_distance
from pyengine.tools import annotate as A

H, W = 360, 640


def _face(bottom: float, eye_distance: float = 140.0) -> np.ndarray:
    """The canonical template scaled to ``eye_distance`` between the outer eye corners, centred in x,
    its lowest landmark at ``y = bottom``."""
    t = np.asarray(canonical_template().points, dtype=np.float64)
    s = (t - t.mean(axis=0)) * (eye_distance / normalisation_distance(t))
    return s + np.array([W / 2, bottom - s[:, 1].max()])


def _scan(shapes) -> A.Scan:
    """A scan whose every frame shows one of ``shapes`` (each frame twice in a row: no isolated jump)."""
    dets = [A.Detection(shape=s, score=1.0, box=(0.0, 0.0, 1.0, 1.0)) for s in shapes for _ in range(2)]
    return A.Scan(indices=list(range(len(dets))), detections=dets, candidate=[], n_frames=len(dets), size=(H, W),
                  rotation=0, step=1, seconds=0.0)  # fmt: skip


def test_outside_is_the_farthest_landmark_beyond_the_frame():
    s = _face(H - 20.0)
    assert L.outside_frame(s, W, H) == 0.0
    # the last pixel centre is at (W - 1, H - 1): a landmark there is inside
    assert L.outside_frame(_face(H - 1.0), W, H) == 0.0
    np.testing.assert_allclose(L.outside_frame(_face(H - 1 + 5.0), W, H), 5.0)
    left = s.copy()
    left[0, 0] = -3.5
    np.testing.assert_allclose(L.outside_frame(left, W, H), 3.5)
    right = s.copy()
    right[16, 0] = W - 1 + 2.0
    right[8, 1] = H - 1 + 7.0  # the farthest wins
    np.testing.assert_allclose(L.outside_frame(right, W, H), 7.0)
    # edge 0.5: the pixels' outer edges (train DIR's convention, -0.5 .. w - 0.5)
    np.testing.assert_allclose(L.outside_frame(right, W, H, edge=0.5), 6.5)
    np.testing.assert_allclose(L.outside_frame(left, W, H, edge=0.5), 3.0)


def test_a_chin_just_below_the_frame_is_a_candidate_farther_out_is_not():
    d = 140.0
    inside = _face(H - 10.0, d)
    just_below = _face(H - 1 + 0.5 * L.BORDER_MARGIN * d, d)  # half the margin below the last row
    at_margin = _face(H - 1 + 0.99 * L.BORDER_MARGIN * d, d)
    far_below = _face(H - 1 + 3 * L.BORDER_MARGIN * d, d)
    assert L.outside_frame(just_below, W, H) > 1.0  # really outside, by more than a pixel
    scan = _scan([inside, just_below, at_margin, far_below])
    A._mark_candidates(scan)
    assert scan.candidate == [True, True, True, True, True, True, False, False]
    assert scan.reasons == {"at the border": 2}


def test_the_margin_scales_with_the_face():
    # the same 6 px below the frame: within the margin of a big face, beyond that of a small one
    big, small = _face(H - 1 + 6.0, 140.0), _face(H - 1 + 6.0, 60.0)
    assert 6.0 < L.BORDER_MARGIN * 140.0 and 6.0 > L.BORDER_MARGIN * 60.0
    scan = _scan([big, small])
    A._mark_candidates(scan)
    assert scan.candidate == [True, True, False, False]


def _fake_fitter(fitted):
    """A stand-in for :class:`pyengine.aam.fit.Fitter` whose fits end at ``fitted`` (one shape per
    image) with a lower residual than their starts."""
    from types import SimpleNamespace

    class Fake:
        def __init__(self, model, backend="auto", device=None, max_iters=30):
            self.start = max_iters == 0

        def fit_batch(self, images, shapes):
            out = shapes if self.start else fitted
            return [SimpleNamespace(shape=np.array(s, dtype=np.float64), diverged=False,
                                    quality=0.5 if self.start else 0.2) for s in out]  # fmt: skip

    return Fake


def test_refined_landmarks_are_uncrossed_and_may_lie_just_below_the_frame(monkeypatch):
    from pyengine.aam import fit
    from pyengine.aam.landmarks import folded_triangles, normalised_error

    d = 140.0
    start = _face(H - 1.0, d)  # the chin on the last row
    crossed = start.copy()
    crossed[[61, 62, 63]], crossed[[67, 66, 65]] = start[[67, 66, 65]] + [0, 2.0], start[[61, 62, 63]] - [0, 2.0]
    lips = np.isin(canonical_template().triangles, range(60, 68)).all(axis=1)
    assert folded_triangles(crossed)[lips].any()
    below = start + [0.0, 0.5 * L.BORDER_MARGIN * d]  # the AAM's fit: its chin half the margin below
    far = start + [0.0, 1.5 * L.BORDER_MARGIN * d]  # beyond the margin (a move below MAX_REFINE_MOVE)
    assert normalised_error(far, start) < A.MAX_REFINE_MOVE
    img = np.zeros((H, W, 3), np.uint8)
    monkeypatch.setattr(fit, "Fitter", _fake_fitter([crossed, below, far]))
    shapes, rep = A.refine_shapes(None, [img] * 3, [start] * 3)
    assert rep.kept == [True, True, False]
    # the crossed inner lips are opened about their midpoints, as the detector's are (uncross)
    np.testing.assert_allclose(shapes[0], A.uncross(crossed)[0])
    assert not folded_triangles(shapes[0])[lips].any()
    np.testing.assert_allclose(shapes[1], below)
    np.testing.assert_allclose(shapes[2], start)  # too far out: the detector's shape stays


def test_train_dir_takes_a_chin_just_below_the_image_and_refuses_one_far_below(tmp_path):
    import cv2
    import pytest

    from pyengine.aam.landmarks import write_pts
    from pyengine.aam.model import load_training_set
    from pyengine.errors import TrainingError

    d = 140.0
    img = np.full((H, W, 3), 128, np.uint8)
    shapes = [_face(H - 20.0, d), _face(H - 0.5 + 0.5 * L.BORDER_MARGIN * d, d), _face(H - 10.0, d)]
    for k, s in enumerate(shapes):
        cv2.imwrite(str(tmp_path / f"{k:03d}.png"), img)
        write_pts(tmp_path / f"{k:03d}.pts", s)
    _, got, names = load_training_set(tmp_path)
    assert names == ["000", "001", "002"]
    np.testing.assert_allclose(got[1], shapes[1], atol=1e-3)
    write_pts(tmp_path / "001.pts", _face(H - 0.5 + 1.5 * L.BORDER_MARGIN * d, d))
    with pytest.raises(TrainingError, match="outside the 640x360 image, by more than 0.06"):
        load_training_set(tmp_path)
