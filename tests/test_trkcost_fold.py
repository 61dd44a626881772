"""The tracker's fold test with the template's signs computed once (``track._folded``) is
``folded_triangles(shape, fold_test_triangles()).any()`` (issue 12, the tracking cost)."""

from __future__ import annotations

import numpy as np

from pyengine.aam import landmarks, track


def test_folded_is_the_fold_test_of_the_fold_test_triangles():
    t = landmarks.canonical_template()
    tris = landmarks.fold_test_triangles()
    rng = np.random.default_rng(0)
    size = float(np.ptp(t.points, axis=0).max())
    seen = {True: 0, False: 0}
    for k in range(300):
        # the template moved by a similarity, its points jittered from nothing to folding amounts
        a = rng.uniform(-np.pi, np.pi)
        m = rng.uniform(0.5, 3.0) * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        p = t.points @ m.T + rng.uniform(-200, 200, 2) + rng.normal(0, 0.004 * size * (k % 10), t.points.shape)
        if k % 7 == 0:  # a mirrored face: every triangle flipped
            p = p * [-1.0, 1.0]
        want = bool(landmarks.folded_triangles(p, tris).any())
        assert track._folded(p) is want
        seen[want] += 1
    assert seen[True] >= 30 and seen[False] >= 30  # both outcomes exercised
    assert not track._folded(t.points)  # the template itself
