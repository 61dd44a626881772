"""The fast per-frame transfer path (Avatar.layers / analyse) against the
plain float64 reference (Avatar.analyse_reference): composited frames agree."""

import numpy as np
import pytest

from pyengine.aam.landmarks import COMPONENT_NAMES, INNER_COMPONENTS
from pyengine.avatar import colour
from pyengine.avatar.render import composite_reference
from pyengine.avatar.transfer import Avatar, _grid, _part
from pyengine.tools.bench import transfer_timings

SUBJECTS = ("alice", "ogre", "joker", "goblin")


@pytest.fixture(scope="module")
def models(subject_models):
    return {name: subject_models[name] for name in SUBJECTS}  # (shared: read-only)


@pytest.fixture(scope="module")
def frames(alice_performance):
    return alice_performance[0:30:10]


def _hybrid(models, **kw):
    parts = {"face": models["ogre"], "mouth": models["goblin"], "nose": models["ogre"],
             "right_eye": models["joker"], "left_eye": models["joker"]}
    return Avatar(models["alice"], parts, **kw)


def _composite(rgb, layers):
    out = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
    out[..., :3] = rgb
    out[..., 3] = 255
    composite_reference(out, layers)
    return out[..., :3].astype(np.int16)


def _agree(rgb, fast, ref, mean_tol=0.05, max_tol=2):
    a, b = _composite(rgb, fast), _composite(rgb, ref)
    d = np.abs(a - b)
    drawn = np.any(b != rgb, axis=2)
    assert drawn.sum() > 5000  # the avatar is there
    assert d.mean() <= 1.0 and d[drawn].mean() <= mean_tol, (d.mean(), d[drawn].mean())
    assert d.max() <= max_tol, d.max()
    assert (d > 1).mean() < 1e-3
    print(f"|fast - reference|: mean {d.mean():.4f}, mean over the avatar {d[drawn].mean():.4f}, max {d.max()}")
    return d


@pytest.mark.parametrize("mode", ["clone", "reshape"])
def test_fast_layers_composite_like_the_reference(models, frames, mode):
    av = _hybrid(models, mode=mode)
    for rgb, pts in frames:
        ref = av.analyse_reference(rgb, pts)
        fast = av.analyse(rgb, pts)
        _agree(rgb, fast.layers, ref.layers)
        assert len(fast.layers) == len(ref.layers)
        for lf, lr in zip(fast.layers, ref.layers):  # same meshes, same colour matrices (up to sampling noise)
            np.testing.assert_array_equal(lf.triangles, lr.triangles)
            np.testing.assert_allclose(lf.dst, lr.dst, atol=1e-4)
            assert (lf.color is None) == (lr.color is None)
            if lf.color is not None:
                np.testing.assert_allclose(lf.color, lr.color, atol=0.1)
            assert np.all(lf.texture[..., :3] <= lf.texture[..., 3:4])  # premultiplied
        # λ_I: the same up to the fast path's rounded samples (and the face's checkerboard probe)
        for c in COMPONENT_NAMES:
            sd = av.source.components[c].texture_sd
            assert np.all(np.abs(fast.texture_params[c] - ref.texture_params[c]) <= 0.02 * sd + 1.0), c
        # the layers() entry point draws the same as analyse()
        for lf, ll in zip(fast.layers, av.layers(rgb, pts)):
            np.testing.assert_array_equal(lf.texture, ll.texture)


@pytest.mark.parametrize(
    "kw", [dict(colour_method="mk"), dict(blend=False), dict(colour_method="none"), dict(mode="reshape", blend=False)]
)
def test_fast_path_options(models, frames, kw):
    av = _hybrid(models)
    rgb, pts = frames[1]
    _agree(rgb, av.layers(rgb, pts, **kw), av.analyse_reference(rgb, pts, **kw).layers)


@pytest.mark.parametrize("mode", ["clone", "reshape"])
def test_fast_path_user_reference_and_local_skin(models, frames, mode):
    ref = colour.ColourDistribution(np.array([200.0, 120.0, 100.0]), np.diag([60.0, 30.0, 30.0]))
    rgb, pts = frames[2]
    for av in (_hybrid(models, mode=mode, reference=ref), _hybrid(models, mode=mode, skin="local")):
        fast, slow = av.analyse(rgb, pts), av.analyse_reference(rgb, pts)
        for c in COMPONENT_NAMES:
            assert (fast.colour_matrices[c] is None) == (slow.colour_matrices[c] is None)
        _agree(rgb, fast.layers, slow.layers)


def test_layer_boxes_hold_every_visible_texel():
    """A component's texture is its box of the canonical grid: everything
    outside it is transparent in the full-grid texture, and the layer's
    source triangles (with a pixel for bilinear sampling) lie inside it."""
    g = _grid()
    for c in COMPONENT_NAMES:
        p = _part(c)
        outside = np.ones(g.shape, dtype=bool)
        outside[p.y0 : p.y0 + p.h, p.x0 : p.x0 + p.w] = False
        assert not np.any(g.alpha[c][outside] > 0)
        used = p.src[np.unique(p.triangles)]
        assert used.min() >= 0 or p.x0 == 0 or p.y0 == 0
        assert np.all(used.max(axis=0) <= [p.w - 1, p.h - 1]) or p.x0 + p.w == g.shape[1] or p.y0 + p.h == g.shape[0]
    assert _part("face").h * _part("face").w < g.shape[0] * g.shape[1]
    assert all(_part(c).h * _part(c).w < 0.1 * g.shape[0] * g.shape[1] for c in INNER_COMPONENTS)


def test_bench_transfer_reports_both_paths(models, frames):
    pts = [p for _, p in frames]
    rgb = [f for f, _ in frames]
    out = transfer_timings(rgb, pts, models["alice"], _hybrid(models).models, reference_frames=1)
    for mode in ("clone", "reshape"):
        r = out["modes"][mode]
        assert r["ms_median"] > 0 and r["reference_ms_median"] > 0 and r["frames"] == len(frames)


def test_bench_transfer_costs_time_the_variants_in_turn(models, frames, tmp_path, monkeypatch):
    from pyengine.aam.model import save_model
    from pyengine.tools import bench

    for name in ("ogre", "goblin", "joker"):
        save_model(models[name], tmp_path / f"{name}.npz")
    spec = "face=ogre,mouth=goblin,nose=ogre,eyes=joker"
    calls = []
    real_layers = Avatar.layers

    def layers(self, rgb, pts, **kw):  # which variant draws, in which order
        calls.append((self.colour_method, self.color_face, self.colour_filter.smoothing, self.forehead_blend))
        return real_layers(self, rgb, pts, **kw)

    monkeypatch.setattr(Avatar, "layers", layers)
    rgb, pts = [f for f, _ in frames], [p for _, p in frames]
    out = bench.transfer_costs(rgb, pts, models["alice"], spec, subject_dir=tmp_path, rounds=2, warmup=1)
    assert out["frames"] == 2 * len(frames) and set(out["ms_median"]) == set(bench.COST_VARIANTS)
    assert all(v > 0 for v in out["ms_median"].values())
    for k in ("colour_ms", "issue16_colour_ms", "forehead_blend_ms"):
        assert np.isfinite(out[k])
    timed = calls[len(bench.COST_VARIANTS):]  # after one warm-up frame each
    assert len(timed) == 2 * len(frames) * len(bench.COST_VARIANTS)
    variants = {("none", "source", 0.6, True), ("pca", "avatar", 0.0, True), ("pca", "source", 0.6, True),
                ("pca", "source", 0.6, False)}  # fmt: skip
    assert set(timed) == variants
    firsts = [timed[i] for i in range(0, len(timed), len(variants))]
    assert len(set(firsts[: len(variants)])) == len(variants)  # the order rotates from frame to frame


@pytest.mark.parametrize("kw", [{}, {"scaling": False}])
def test_target_points_match_the_shape_transfer(models, alice_performance, kw):
    """The streaming path's shape (one composed affine map of the aligned landmarks) against
    :meth:`Avatar.transfer_shape`'s per-component Eq. 12 projections, frame by frame, and after
    the pairs change (the map is rebuilt)."""
    from dataclasses import replace

    av = _hybrid(models, **kw)
    for _, pts in alice_performance[0:60:3]:
        np.testing.assert_allclose(av.target_points(pts), av.transfer_shape(pts)["target_points"], atol=1e-9)
    pts = alice_performance[5][1]
    before = av.target_points(pts)
    av.pairs = {c: replace(p, alpha=1.3 * p.alpha) for c, p in av.pairs.items()}
    after = av.target_points(pts)
    np.testing.assert_allclose(after, av.transfer_shape(pts)["target_points"], atol=1e-9)
    assert np.abs(after - before).max() > 0.1  # (a larger alpha moves the points)
    with pytest.raises(ValueError, match="68, 2"):
        av.target_points(np.zeros((67, 2)))
