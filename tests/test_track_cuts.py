"""The shot-cut detector's layout signature (:func:`pyengine.aam.track.cut_layout`): a cut between
two shots of one grey histogram (issue 12)."""

from __future__ import annotations

import numpy as np

from pyengine.aam import track
from pyengine.tools import bench_track as BT
from pyengine.tools import synth


def test_cut_layout_is_the_mean_grey_of_each_cell():
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (203, 331, 3), dtype=np.uint8)
    a = img[::8, ::8].astype(np.float64)
    g = a[..., 0] * 0.299 + a[..., 1] * 0.587 + a[..., 2] * 0.114
    h, w = g.shape
    n = track.CUT_GRID
    want = np.array(
        [[g[i * h // n : (i + 1) * h // n, j * w // n : (j + 1) * w // n].mean() for j in range(n)] for i in range(n)]
    )
    np.testing.assert_allclose(track.cut_layout(img), want / 255.0, atol=1e-5)
    grey = rng.integers(0, 256, (97, 131), dtype=np.uint8)  # a grey frame: its own values
    t = grey[::8, ::8].astype(np.float64)
    h, w = t.shape
    want = np.array(
        [[t[i * h // n : (i + 1) * h // n, j * w // n : (j + 1) * w // n].mean() for j in range(n)] for i in range(n)]
    )
    np.testing.assert_allclose(track.cut_layout(grey), want / 255.0, atol=1e-5)
    # a frame whose halves swap: the same histogram, another layout (what a cut between two shots of
    # one histogram looks like)
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[:, :160] = 50
    frame[:, 160:] = 200
    swapped = np.ascontiguousarray(frame[:, ::-1])
    np.testing.assert_allclose(track.cut_signature(swapped), track.cut_signature(frame), atol=1e-12)
    d = float(np.abs(track.cut_layout(swapped) - track.cut_layout(frame)).mean())
    assert abs(d - 150 / 255) < 1e-5
    tr = track.Tracker.__new__(track.Tracker)  # is_cut alone: its thresholds and the last signature
    tr.cut_threshold, tr.layout_threshold, tr._thumb = track.CUT_THRESHOLD, track.CUT_LAYOUT_THRESHOLD, None
    assert [tr.is_cut(f) for f in (frame, frame, swapped, swapped)] == [False, False, True, False]


def test_tracker_finds_both_synthetic_cuts_and_none_in_the_real_clips(tracking_model):
    """``bench track``'s synthetic cuts (alice → bob → alice, the second between shots whose grey
    histograms differ by less than CUT_THRESHOLD) are both found; the continuous real clips have no
    frame pair above either threshold."""
    scene = synth.scene_cuts(30)
    tr = track.Tracker(tracking_model, backend="numpy")
    found = [i for i, f in enumerate(scene.frames) if tr.is_cut(f)]
    assert found == scene.cuts
    for path in (BT.WOMAN, BT.MAN):
        lay = [track.cut_layout(f) for f in BT.read_clip(path)]
        assert max(float(np.abs(a - b).mean()) for a, b in zip(lay[1:], lay)) < track.CUT_LAYOUT_THRESHOLD / 2
