"""The basin's account of its reference (``bench track``'s ``basin``, issue 12): how far the
reference lies from the model's shape space, and which frames fail."""

import numpy as np

from pyengine.aam import fit
from pyengine.aam.landmarks import normalisation_distance, normalised_error
from pyengine.aam.model import from_level, to_level
from pyengine.tools import bench_track as BT

from .test_fit import held_out, trained


def _closest_instance_by_lstsq(model, shape):
    """The model instance (fine level, similarity + modes) closest to ``shape`` in the least-squares
    sense, solved by ``lstsq`` on the level's basis (not by the fitter's projection)."""
    lv = model.levels[0]
    B = np.asarray(lv.basis)
    d = to_level(shape, lv.image_scale).ravel() - np.asarray(lv.s0).ravel()
    c, *_ = np.linalg.lstsq(B, d, rcond=None)
    return from_level((np.asarray(lv.s0).ravel() + B @ c).reshape(68, 2), lv.image_scale)


def test_off_model_is_the_distance_to_the_closest_model_instance():
    model = trained()
    f = fit.get_fitter(model, "numpy", None)
    truth = held_out()[1][0]
    # a model instance lies in the shape space: no distance
    inst = from_level(f.shape_of(0, f.project(0, to_level(truth, f.levels[0].image_scale))), f.levels[0].image_scale)
    assert BT.off_model(f, inst) < 1e-9
    # a shape moved off the space by a point displacement: the distance to the least-squares instance
    rng = np.random.default_rng(1)
    off = truth + rng.normal(0, 0.03, (68, 2)) * normalisation_distance(truth)
    want = normalised_error(_closest_instance_by_lstsq(model, off), off)
    assert want > 0.005
    np.testing.assert_allclose(BT.off_model(f, off), want, rtol=1e-9)
    # and no fit (a model instance) comes closer to it than the closest instance does in the L2 sense
    r = f.fit(held_out()[0][0], off)
    d_fit = np.sqrt(((r.shape - off) ** 2).sum())
    d_best = np.sqrt(((_closest_instance_by_lstsq(model, off) - off) ** 2).sum())
    assert d_fit >= d_best - 1e-6


def test_basin_reports_the_failing_frames_with_their_reference():
    """``failing_frames`` lists exactly the frames whose fits from the perturbed starts ended 0.05 or
    more from the reference (recomputed here), with the reference's distance from the shape space
    and the fit started at the reference itself."""
    model = trained()
    imgs, truths = held_out()
    imgs, truths = list(imgs[:4]), list(truths[:4])
    # one frame with a wrong reference (shifted by a third of the eye-corner distance): it must fail
    bad = truths[2] + 0.33 * normalisation_distance(truths[2])
    truths[2] = bad
    out = BT.basin(model, imgs, truths, {}, "numpy", every=1, tries=2, seed=5)
    f = fit.get_fitter(model, "numpy", None)
    rng = np.random.default_rng(5)
    fails = {}
    for i, (img, t) in enumerate(zip(imgs, truths)):
        for _ in range(2):
            e = normalised_error(f.fit(img, BT.perturb(t, rng)).shape, t)
            if not e < 0.05:
                fails[i] = fails.get(i, 0) + 1
    assert "2" in out["failing_frames"] and set(out["failing_frames"]) == {str(i) for i in fails}
    for k, v in out["failing_frames"].items():
        i = int(k)
        assert v["failed"] == fails[i] and v["of"] == 2
        assert v["reference_off_model"] == round(BT.off_model(f, truths[i]), 5)
        assert v["from_reference_error"] == round(normalised_error(f.fit(imgs[i], truths[i]).shape, truths[i]), 5)
    from_ref = [normalised_error(f.fit(img, t).shape, t) < 0.05 for img, t in zip(imgs, truths)]
    assert out["from_reference"] == round(float(np.mean(from_ref)), 4)
    assert out["reference_off_model"]["max"] >= out["reference_off_model"]["median"] >= 0
