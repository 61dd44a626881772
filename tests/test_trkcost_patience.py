"""The fine level's own patience (``Fitter(fine_patience=...)``, the tracker's
``track.FINE_PATIENCE``): the fine level stops after that many non-improving iterations and keeps
its best, the coarse levels keep ``patience`` (issue 12, the tracking cost)."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.aam import fit, landmarks, opencl, track
from pyengine.tools import synth

from .test_fit import held_out, trained

needs_cl = pytest.mark.skipif(not opencl.list_devices(), reason="no OpenCL platform")


def _noisy(sd: float = 25.0, seed: int = 5):
    """The held-out faces with Gaussian grey noise (``sd`` grey levels): a robust fine level that
    stalls on some of them (noise-free faces converge at the tolerance)."""
    imgs, truths = held_out()
    rng = np.random.default_rng(seed)
    out = [np.clip(np.asarray(im, float) + rng.normal(0, sd, np.shape(im)), 0, 255).astype(np.uint8) for im in imgs]
    return out, truths


def test_fine_patience_goes_to_the_fine_level_only(monkeypatch):
    model = trained()
    imgs, truths = held_out()
    seen: list[tuple[bool, int]] = []
    real = fit.fit_level_ref

    def spy(ld, images, c, diverged, sim_iters, sim_tol, max_iters, tol, patience, composition="similarity",
            final_pass=False):  # fmt: skip
        seen.append((final_pass, patience))
        return real(ld, images, c, diverged, sim_iters, sim_tol, max_iters, tol, patience, composition, final_pass)

    monkeypatch.setattr(fit, "fit_level_ref", spy)
    fit.Fitter(model, backend="numpy", fine_patience=1).fit(imgs[0], truths[0])
    assert seen == [(False, 3), (True, 1)]  # coarse first: the fitter's patience; the fine level: its own
    seen.clear()
    f = fit.Fitter(model, backend="numpy")
    f.fit(imgs[0], truths[0])
    assert f.fine_patience == f.patience == 3 and seen == [(False, 3), (True, 3)]


def test_fine_patience_stops_a_stalled_fine_level_sooner_and_nothing_else():
    model = trained()
    imgs, truths = _noisy()
    three = fit.Fitter(model, backend="numpy", robust="tukey").fit_batch(imgs, truths)
    one = fit.Fitter(model, backend="numpy", robust="tukey", fine_patience=1).fit_batch(imgs, truths)
    sooner = 0
    for a, b, s in zip(three, one, truths):
        (ca, fa), (cb, fb) = a.level_iterations, b.level_iterations
        assert ca == cb  # the coarse level keeps its patience: the same iterations
        assert fb <= fa  # patience 1's iterations are the first ones of patience 3's
        if b.stop == "tolerance":
            # every iterate improved (patience 1 never stalled): patience 3 took the same path
            assert a.stop == "tolerance" and fa == fb
            np.testing.assert_array_equal(a.shape, b.shape)
        sooner += b.stop == "stalled" and fb < fa
        assert landmarks.normalised_error(b.shape, s) < 0.02
    assert sooner >= 1  # the noise makes some fine levels stall: those stop sooner


@needs_cl
def test_fine_patience_opencl_matches_numpy():
    model = trained()
    imgs, truths = _noisy()
    rn = fit.Fitter(model, backend="numpy", robust="tukey", fine_patience=1).fit_batch(imgs, truths)
    rc = fit.Fitter(model, backend="opencl", robust="tukey", fine_patience=1).fit_batch(imgs, truths)
    assert any(r.stop == "stalled" for r in rn)
    assert np.mean([a.level_iterations == b.level_iterations and a.stop == b.stop for a, b in zip(rn, rc)]) >= 0.8
    for a, b in zip(rn, rc):
        if a.level_iterations == b.level_iterations:
            assert np.abs(a.shape - b.shape).max() < 0.05
            assert b.quality == pytest.approx(a.quality, abs=1e-3)


def test_tracker_fits_with_its_fine_patience(tracking_model):
    frames = list(synth.performance("alice", 4, 0, size=(240, 320)))
    fast = track.Tracker(tracking_model, backend="numpy", robust="tukey")
    plain = track.Tracker(tracking_model, backend="numpy", robust="tukey", fine_patience=None)
    assert fast.fitter.fine_patience == track.FINE_PATIENCE < fast.fitter.patience == 3
    assert plain.fitter.fine_patience == plain.fitter.patience == 3
    # the least-squares fit keeps the fitter's patience on every level
    ls = track.Tracker(tracking_model, backend="numpy").fitter
    assert ls.fine_patience == ls.patience == 3
    for img, pts in frames:
        a, b = fast.step(img), plain.step(img)
        assert a.tracked and b.tracked and a.source == b.source
        assert landmarks.normalised_error(a.shape, b.shape) < 0.005
        assert landmarks.normalised_error(a.shape, pts) < 0.02
