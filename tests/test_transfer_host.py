"""The transfer's per-frame host work made cheaper (issue 14): the forehead blend's texture in
one Rust call (``pyengine._native.forehead_blend_texture``) held to the numpy reference
(``transfer._forehead_alpha_uv``) and to the blend's definition, and the frame crops of the
forehead band and the openings taken from an RGBA frame without a strided copy."""

import numpy as np
import pytest

from pyengine.avatar import transfer as T
from pyengine.avatar.transfer import Avatar

native = pytest.importorskip("pyengine._native")
needs_native = pytest.mark.skipif(not hasattr(native, "forehead_blend_texture"), reason="no native forehead blend")


def _poses(pts, n, seed=0):
    """``n`` shapes around ``pts``: rotations, scales, shifts and the brows moved point by point."""
    rng = np.random.default_rng(seed)
    c = pts.mean(axis=0)
    for _ in range(n):
        a, s = rng.uniform(-0.5, 0.5), rng.uniform(0.5, 2.5)
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * s
        q = (pts - c) @ r.T + c + rng.uniform(-40, 40, 2)
        q[17:27] += rng.normal(0.0, 2.0, (10, 2))
        yield q


@needs_native
@pytest.mark.parametrize("whole", [True, False])
def test_native_forehead_blend_matches_the_numpy_reference(subject_models, alice_performance, monkeypatch, whole):
    """``whole``: the frame, grid and texture in one call (``_native.forehead_blend``, the
    path without an occlusion mask); else the texture alone (``forehead_blend_texture``, the
    path with one)."""
    if whole and not hasattr(native, "forehead_blend"):
        pytest.skip("no native forehead_blend")
    if not whole:
        monkeypatch.setattr(T, "_native_blend", lambda: None)
    av = Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                ("face", "right_eye", "left_eye", "nose", "mouth")})  # fmt: skip
    worst, drawn = 0, 0
    for k, (_rgb, pts) in enumerate(alice_performance[:4]):
        tp = av.target_points(pts)
        for q_src, q_dst in zip(_poses(pts, 6, k), _poses(tp, 6, k)):
            for skin in (np.array([150.2, 120.5, 100.0]), np.array([300.0, -4.0, 127.5])):
                f = T.silhouette_feather_px(q_dst)
                ref = T.forehead_blend_layer(q_src, q_dst, skin, None, f, native=False)
                got = T.forehead_blend_layer(q_src, q_dst, skin, None, f, native=True)
                assert (ref is None) == (got is None)
                if ref is None:
                    continue
                drawn += 1
                assert got.texture.shape == ref.texture.shape and got.texture.dtype == np.uint8
                np.testing.assert_array_equal(got.src, ref.src)
                np.testing.assert_allclose(got.dst, ref.dst, atol=1e-3)  # float32 of (nearly) the same float64
                np.testing.assert_array_equal(got.triangles, ref.triangles)
                worst = max(worst, int(np.abs(got.texture.astype(int) - ref.texture.astype(int)).max()))
    assert drawn > 20
    assert worst <= 1, worst  # the same float64 formulas (0 here: bit-identical); at most a rounding


@needs_native
def test_native_forehead_alpha_by_its_definition():
    """The texture's alpha on a brow line at height 0, against the definition (DESIGN: 1 on the
    brow line, the smoothstep above it up to the arc, 0 beyond the span)."""
    bu = np.linspace(-20.0, 20.0, 10)
    bv = np.zeros(10)
    d, f, lo, hi = 40.0, 4.0, T.FOREHEAD_MIN_RISE, T.FOREHEAD_RISE
    u = np.array([-45.0, 0.0, 10.0])
    v = np.linspace(-12.0, 30.0, 43)
    tex, drawn = native.forehead_blend_texture(u, v, bu, bv, (-20.0, 20.0, -30.0, 30.0, d, f, lo, hi),
                                               (255.0, 255.0, 255.0))  # fmt: skip
    assert drawn and tex.shape == (43, 3, 4)
    assert np.all(tex[:, 0] == 0)  # beyond the span
    for j, uu in ((1, 0.0), (2, 10.0)):
        arc = max(0.0, 1.0 - (uu / 30.0) ** 2)
        rise = d * (lo + (hi - lo) * arc)
        t = np.clip(v / rise, 0.0, 1.0)
        above = 1.0 - t * t * (3.0 - 2.0 * t)
        tb = np.clip((v + 2.0 * f) / f, 0.0, 1.0)
        want = np.where(v >= 0, above, tb * tb * (3.0 - 2.0 * tb))
        np.testing.assert_allclose(tex[:, j, 3] / 255.0, want, atol=0.5 / 255 + 1e-6)
        np.testing.assert_array_equal(tex[:, j, 0], tex[:, j, 3])  # skin 255: premultiplied = alpha


def test_opaque_crop_of_an_rgba_frame():
    rng = np.random.default_rng(3)
    rgba = rng.integers(0, 256, (60, 80, 4), dtype=np.uint8)
    crop4 = rgba[10:40, 5:70]
    got = T._opaque_crop(crop4)
    assert got.shape == (30, 65, 4) and got.flags.c_contiguous
    np.testing.assert_array_equal(got[..., :3], crop4[..., :3])
    assert np.all(got[..., 3] == 255)
    np.testing.assert_array_equal(got, T._opaque_crop(crop4[..., :3]))  # the RGB path's result
    np.testing.assert_array_equal(got, T._opaque_crop(np.ascontiguousarray(crop4[..., :3])))
    assert np.array_equal(rgba[10:40, 5:70], crop4)  # the frame is untouched


def test_band_and_openings_layers_alike_from_rgb_and_rgba(alice_performance):
    rgb, pts = alice_performance[0]
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)])
    dst = (pts * 1.02).astype(np.float32)
    for make in (lambda fr: T.forehead_layer(fr, pts, dst),
                 lambda fr: T.missing_texture_layer(fr, pts, dst, T._grid().hole_triangles)):  # fmt: skip
        a, b = make(rgb), make(rgba)
        np.testing.assert_array_equal(a.texture, b.texture)
        np.testing.assert_array_equal(a.src, b.src)
        assert np.all(b.texture[..., 3] == 255)


needs_shape = pytest.mark.skipif(not hasattr(native, "target_points"), reason="no native shape")


@needs_shape
def test_native_target_points_match_the_numpy_steps(subject_models, alice_performance, monkeypatch):
    """The streaming shape in Rust against the numpy steps it replaces (similarity, the motion
    map, the unfolding, the pose) on poses that fold too (where the unfolding halves a part)."""
    av = Avatar(subject_models["alice"], {"face": subject_models["ogre"], "right_eye": subject_models["joker"],
                "left_eye": subject_models["joker"], "nose": subject_models["ogre"],
                "mouth": subject_models["goblin"]})  # fmt: skip
    calls = []
    folded = T._folded
    monkeypatch.setattr(T, "_folded", lambda p, t: calls.append(1) or folded(p, t))
    rng = np.random.default_rng(5)
    refolded, worst = 0, 0.0
    for k, (_rgb, pts) in enumerate(alice_performance[:3]):
        for q in list(_poses(pts, 8, k)):
            for jitter in (0.0, 3.0, 8.0):
                p = q.copy()
                p[27:68] += rng.normal(0.0, jitter, (41, 2))  # the inner components pulled about: folds
                av.native_shape = False
                calls.clear()
                ref = av.target_points(p)
                refolded += len(calls) > 1
                av.native_shape = True
                got = av.target_points(p)
                assert got.shape == (68, 2) and got.dtype == np.float64
                worst = max(worst, float(np.abs(got - ref).max()))
    assert refolded >= 5, refolded  # the unfolding's halvings were exercised
    assert worst < 1e-9, worst
    # and the fast path against the full reference transfer (Eq. 12 per component)
    _rgb, pts = alice_performance[0]
    np.testing.assert_allclose(av.target_points(pts), av.transfer_shape(pts)["target_points"], atol=1e-9)


@needs_shape
def test_native_target_points_errors(subject_models, alice_performance):
    av = Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                ("face", "right_eye", "left_eye", "nose", "mouth")})  # fmt: skip
    with pytest.raises(ValueError, match="finite"):
        av.target_points(np.full((68, 2), np.nan))
    from pyengine.errors import TrainingError

    with pytest.raises(TrainingError):  # all landmarks in one place: numpy's error, as before
        av.target_points(np.ones((68, 2)))
    lin, off = av._motion_map()
    n = av.layout.neutral
    fn, mean, tris, ref, part = av._native_shape()
    with pytest.raises(ValueError, match="part"):
        fn(np.ones((68, 2)) + np.arange(136).reshape(68, 2), mean, lin, off, n, tris, ref, part + 10, 5, 8)
    with pytest.raises(ValueError, match="lin"):
        fn(np.ones((68, 2)), mean, lin[:10], off, n, tris, ref, part, 5, 8)


needs_band = pytest.mark.skipif(not hasattr(native, "forehead_band"), reason="no native forehead band")


@needs_band
def test_native_forehead_band_matches_the_numpy_reference(subject_models, alice_performance):
    av = Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                ("face", "right_eye", "left_eye", "nose", "mouth")})  # fmt: skip
    n = 0
    for k, (rgb, pts) in enumerate(alice_performance[:3]):
        rgba = np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
        tp = av.target_points(pts)
        for q_src, q_dst in zip(_poses(pts, 6, 10 + k), _poses(tp, 6, 10 + k)):
            for fr in (rgb, rgba):
                ref = T.forehead_layer(fr, q_src, q_dst.astype(np.float32), native=False)
                got = T.forehead_layer(fr, q_src, q_dst.astype(np.float32), native=True)
                np.testing.assert_array_equal(got.triangles, ref.triangles)
                np.testing.assert_allclose(got.src, ref.src, atol=1e-4)  # float32 of the same float64 values
                np.testing.assert_allclose(got.dst, ref.dst, atol=1e-4)
                np.testing.assert_array_equal(got.texture, ref.texture)  # the same crop
                n += 1
    assert n == 36
    with pytest.raises(ValueError, match="src"):
        native.forehead_band(np.zeros((67, 2)), np.zeros((68, 2)), 0.06, 0.1)
