"""The tracker's fit from the previous frame (``Fitter.fit_batch(near=True)``): a smaller crop, the
same fit (issue 12, the per-frame cost)."""

from __future__ import annotations

import threading

import numpy as np

from pyengine.aam import fit as F
from pyengine.aam import track
from pyengine.tools import synth

SIZE = (240, 320)


def _frames(n: int = 4):
    return list(synth.performance("alice", n, 0, size=SIZE))


def test_near_fit_crops_by_its_margin_and_fits_the_same(tracking_model):
    fz = F.get_fitter(tracking_model, "numpy", None)
    (img, gt), (img2, _) = _frames(2)[:2]
    s = np.asarray(gt, dtype=np.float64)
    size = float(np.ptp(s, axis=0).max())
    h, w = img.shape[:2]
    for margin in (fz.crop_margin, fz.near_crop_margin):
        x0, y0, x1, y1 = F._crop_box(s, h, w, margin, fz._factor)
        # the crop holds the shape with `margin` face sizes each side (up to the pyramid's alignment)
        # wherever the image allows
        lo, hi = s.min(axis=0), s.max(axis=0)
        want_lo = np.maximum(lo - margin * size - 2 * fz._factor - fz._factor, 0)
        assert x0 >= want_lo[0] - 1e-9 and y0 >= want_lo[1] - 1e-9
        assert x0 <= max(lo[0] - margin * size, 0) and y0 <= max(lo[1] - margin * size, 0)
        assert x1 >= min(hi[0] + margin * size, w // fz._factor * fz._factor)
    per_face, _ = fz._level_images([img], s[None], fz.near_crop_margin)
    default, _ = fz._level_images([img], s[None])
    assert fz.near_crop_margin < fz.crop_margin and per_face[0][0].size < default[0][0].size
    # from the previous frame's shape, the near fit lands where the default fit does
    a, b = fz.fit(img2, s), fz.fit(img2, s, near=True)
    np.testing.assert_allclose(b.shape, a.shape, atol=0.02)
    assert abs(a.quality - b.quality) < 1e-3


def test_tracker_fits_near_only_from_the_previous_frame(tracking_model, monkeypatch):
    """The "track" attempt asks for the near fit, a detection's start for the default one."""
    tr = track.Tracker(tracking_model, backend="numpy")
    seen: list[bool] = []
    real = tr.fitter.fit

    def spy(image, start, near=False):
        seen.append(near)
        return real(image, start, near)

    monkeypatch.setattr(tr.fitter, "fit", spy)
    out = [tr.step(img) for img, _ in _frames(3)]
    assert [r.source for r in out] == ["detect", "track", "track"]
    assert seen == [False, True, True]


def test_batcher_fits_near_only_when_every_face_starts_near(tracking_model, monkeypatch):
    fz = F.get_fitter(tracking_model, "numpy", None)
    frames = _frames(2)
    calls: list[bool] = []
    real = fz.fit_batch

    def spy(images, starts, near=False):
        calls.append(near)
        return real(images, starts, near)

    monkeypatch.setattr(fz, "fit_batch", spy)
    for nears, want in (((True, True), True), ((True, False), False)):
        b = track.FitBatcher(2, wait_s=60.0)
        b.bind(fz)
        threads = [threading.Thread(target=b.fit, args=(frames[k][0], frames[k][1], nears[k])) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert b.batches == 1 and calls[-1] is want
