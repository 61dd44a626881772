"""Clone-mode synthesis in Rust (pyengine._native.CloneSynth, via
pyengine.avatar.native_transfer) against the numpy fast path it replaces,
and against Eq. 14-15 written out."""

import numpy as np
import pytest

from pyengine.aam.landmarks import COMPONENT_NAMES
from pyengine.avatar import native_transfer
from pyengine.avatar.render import composite_reference
from pyengine.avatar.transfer import Avatar, _part

pytestmark = pytest.mark.skipif(not native_transfer.available(), reason="the native extension is not built")

SUBJECTS = ("alice", "ogre", "joker", "goblin")


@pytest.fixture(scope="module")
def models(subject_models):
    return {name: subject_models[name] for name in SUBJECTS}  # (shared: read-only)


@pytest.fixture(scope="module")
def frames(alice_performance):
    return alice_performance[0:30:10]


def _hybrid(models, **kw):
    parts = {"face": models["ogre"], "mouth": models["goblin"], "nose": models["ogre"],
             "right_eye": models["joker"], "left_eye": models["joker"]}  # fmt: skip
    return Avatar(models["alice"], parts, **kw)


def _composite(rgb, layers):
    out = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
    out[..., :3] = rgb
    out[..., 3] = 255
    composite_reference(out, layers)
    return out[..., :3].astype(np.int16)


@pytest.mark.parametrize("blend", [True, False])
def test_native_synthesis_matches_the_numpy_fast_path(models, frames, blend):
    native = _hybrid(models)
    numpy_path = _hybrid(models)
    numpy_path.native_synthesis = False
    assert native._native_clone() is not None and numpy_path._native_clone() is None
    for rgb, pts in frames:
        rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
        for frame in (rgb, rgba):  # RGB and RGBA frames alike
            a = native.analyse(frame, pts, blend=blend)
            b = numpy_path.analyse(frame, pts, blend=blend)
            for c in COMPONENT_NAMES:
                sd = native.source.components[c].texture_sd
                # λ_I: exact bilinear here, OpenCV's 1/32-pixel remap there
                assert np.all(np.abs(a.texture_params[c] - b.texture_params[c]) <= 0.005 * sd + 0.5), c
            for la, lb in zip(a.layers, b.layers):
                assert la.texture.shape == lb.texture.shape and la.texture.dtype == np.uint8
                d = np.abs(la.texture.astype(np.int16) - lb.texture)
                assert d.max() <= 2 and d.mean() <= 0.05, (d.max(), d.mean())
                assert (la.color is None) == (lb.color is None)
                if la.color is not None:
                    np.testing.assert_allclose(la.color, lb.color, atol=0.02)
            d = np.abs(_composite(rgb, a.layers) - _composite(rgb, b.layers))
            assert d.max() <= 2 and (d > 1).mean() < 1e-3


def test_native_synthesis_is_eq_14_15(models, frames):
    """Each component's texture and λ from the definitions: samples t of the
    source at the probe pixels, λ_I = P t − P ā_I, λ_O = M λ_I, the box
    texture = clip(ā_O + A_O λ_O, ·, 255) · α, rounded."""
    av = _hybrid(models)
    rgb, pts = frames[1]
    out = native_transfer.run(av._native_clone(), rgb, pts, True)
    for c in COMPONENT_NAMES:
        part, b = _part(c), av._clone(c)
        tex, box, t, lam = out[c]
        # t: bilinear samples at the probe positions (barycentric combinations of the landmarks)
        pos = part.list_map[: len(part.probe)] @ np.asarray(pts, dtype=np.float64)
        from pyengine.aam.warp import bilinear

        np.testing.assert_allclose(t.reshape(-1, 3), bilinear(rgb, pos), atol=2e-3)
        proj = np.concatenate(b.project.blocks, axis=1).astype(np.float64)
        np.testing.assert_allclose(lam, proj @ t.astype(np.float64) - b.offset, rtol=1e-4, atol=1e-2)
        coef = np.append(b.texture_map @ lam, 1.0)
        x = np.minimum(coef @ np.concatenate(b.rebuild.blocks, axis=1).astype(np.float64), 255.0)
        np.testing.assert_allclose(box.reshape(-1), x, atol=2e-2)
        a4 = part.alpha4[av._alpha_key(c, "clone", True)]  # (a component from another subject: the wider ramp)
        want = np.clip(np.rint(np.maximum(x, 0.0) * a4.reshape(-1)), 0, 255)
        assert np.abs(tex.reshape(-1).astype(np.float64) - want).max() <= 1


def test_native_synthesis_argument_checks(models, frames):
    s = _hybrid(models)._native_clone()
    rgb, pts = frames[0]
    with pytest.raises(ValueError, match=r"points: expected shape \(68, 2\) float64"):
        s.run(rgb, np.zeros((67, 2)), True)
    with pytest.raises(ValueError, match="points: landmark 3 is not finite"):
        bad = np.array(pts, dtype=np.float64)
        bad[3, 1] = np.nan
        s.run(rgb, bad, True)
    with pytest.raises(ValueError, match=r"frame: expected shape \(H, W, 3\|4\)"):
        s.run(np.zeros((4, 4, 2), np.uint8), np.asarray(pts, dtype=np.float64), True)
    with pytest.raises(ValueError, match="frame: expected dtype uint8"):
        s.run(rgb.astype(np.float32), np.asarray(pts, dtype=np.float64), True)
    from pyengine import _native

    with pytest.raises(ValueError, match="component 0: expected 11 items"):
        _native.CloneSynth([(1, 2)], 68)
    assert s.nbytes > 1_000_000
