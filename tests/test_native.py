"""The Rust compositor (``pyengine._native``) against the numpy reference
(``pyengine.avatar.render.composite_reference``), and its argument checking."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_erosion
from scipy.spatial import Delaunay

from pyengine.avatar import compose
from pyengine.avatar.render import Layer, composite_reference
from pyengine.tools import bench

_native = pytest.importorskip("pyengine._native", reason="the native extension is not built (pip install -e .)")

CPU_BACKENDS = [b for b in ("fused", "tiny-skia") if b in _native.backends()]


def random_texture(rng, h, w, opaque=False):
    rgb = rng.integers(0, 256, size=(h, w, 3)).astype(np.float64)
    # smooth it a little so bilinear interpolation does real work
    rgb = (rgb + np.roll(rgb, 1, 0) + np.roll(rgb, 1, 1) + np.roll(rgb, (1, 1), (0, 1))) / 4
    a = np.full((h, w), 255.0) if opaque else rng.integers(0, 256, size=(h, w)).astype(np.float64)
    tex = np.empty((h, w, 4), dtype=np.uint8)
    tex[..., :3] = np.rint(rgb * a[..., None] / 255)
    tex[..., 3] = a
    return tex


def random_layer(rng, frame_shape, tex_shape, n=30, color=False, opaque=False):
    H, W = frame_shape
    th, tw = tex_shape
    src = np.column_stack([rng.uniform(-2, tw + 1, n), rng.uniform(-2, th + 1, n)])
    tri = Delaunay(src).simplices.astype(np.int32)
    # destination: a random affine of the source plus jitter, some of it off the frame
    a = rng.normal(0, 0.3, (2, 2)) + np.diag(rng.uniform(0.8, 1.6, 2)) * [W / tw, H / th] * 0.8
    dst = src @ a.T + rng.uniform([-W * 0.1, -H * 0.1], [W * 0.3, H * 0.3]) + rng.normal(0, 1.0, src.shape)
    m = None
    if color:
        m = np.hstack([np.eye(3) + rng.normal(0, 0.15, (3, 3)), rng.normal(0, 0.1, (3, 1))])
    return Layer(random_texture(rng, th, tw, opaque), src, dst, tri, m)


def random_frame(rng, shape):
    f = rng.integers(0, 256, size=shape + (4,), dtype=np.uint8)
    f[..., 3] = 255
    return f


def edge_distance(layers, shape):
    """Distance from every pixel centre to the nearest destination triangle edge."""
    H, W = shape
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    best = np.full(shape, np.inf)
    for ly in layers:
        d = ly.dst.astype(np.float64)
        edges = {tuple(sorted((int(t[i]), int(t[(i + 1) % 3])))) for t in ly.triangles for i in range(3)}
        for i, j in edges:
            a, b = d[i], d[j]
            ab = b - a
            den = max(float(ab @ ab), 1e-12)
            t = np.clip(((xs - a[0]) * ab[0] + (ys - a[1]) * ab[1]) / den, 0, 1)
            best = np.minimum(best, np.hypot(a[0] + t * ab[0] - xs, a[1] + t * ab[1] - ys))
    return best


def parity(frame, layers, backend):
    ref = frame.copy()
    composite_reference(ref, layers)
    out = frame.copy()
    _native.composite(out, compose.native_layers(layers), backend)
    diff = np.abs(out.astype(np.int16) - ref.astype(np.int16))
    far = edge_distance(layers, frame.shape[:2]) > 1.0
    return diff, far


# ------------------------------------------------------------------ parity
@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("seed", range(4))
def test_parity_random_meshes(backend, seed):
    rng = np.random.default_rng(seed)
    shape = (90, 120)
    frame = random_frame(rng, shape)
    # tiny-skia cannot apply a colour matrix while sampling: it bakes it into
    # a copy of the texture, so the clamp to [0, a] acts per texel, not per
    # sample, which on these noisy random-alpha textures is off by up to ~15
    # grey levels; its colour path is checked on the face scene instead
    layers = [
        random_layer(rng, shape, (40, 50), opaque=True),
        random_layer(rng, shape, (30, 30), color=backend == "fused"),
        random_layer(rng, shape, (25, 60), n=12),
    ]
    diff, far = parity(frame, layers, backend)
    assert diff.mean() <= 1.0, f"mean |diff| {diff.mean():.3f}"
    assert far.sum() > 1000
    assert diff[far].max() <= 4, f"max |diff| away from edges {diff[far].max()}"
    if backend == "fused":
        # the fused rasteriser implements the contract itself: it differs only
        # by float32-vs-float64 rounding, and in coverage only for centres
        # within 1/512 px of an edge (its vertices snap to 1/256 px)
        assert diff[far].max() <= 1
        assert (diff > 1).mean() < 1e-3


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_parity_face_scene(backend):
    """The benchmark's face: bare face, four coloured components, holes from the frame."""
    frame, layers = bench.bench_scene(seed=1)
    diff, far = parity(frame, layers, backend)
    assert diff.mean() <= 1.0
    assert diff[far].max() <= 4
    if backend == "fused":
        assert diff[far].max() <= 1


def smooth_keep(rng, h, w):
    """A smooth occlusion mask with fully hidden, partial and kept regions."""
    yy, xx = np.mgrid[0:h, 0:w]
    fx, fy, ph = rng.uniform(0.1, 0.3), rng.uniform(0.1, 0.3), rng.uniform(0, 6)
    return np.clip(127.5 + 200 * np.cos(fx * xx + fy * yy + ph), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("seed", range(3))
def test_parity_keep_mask(backend, seed):
    """Layers with an occlusion keep mask against the reference: the fused
    backend samples the mask per pixel as the contract says; tiny-skia bakes
    it into the texture (per texel), which agrees where the mask is smooth."""
    rng = np.random.default_rng(100 + seed)
    shape = (90, 120)
    frame = random_frame(rng, shape)
    layers = []
    for tex_shape, kw in [((40, 50), dict(opaque=True)), ((30, 30), dict(color=backend == "fused"))]:
        ly = random_layer(rng, shape, tex_shape, **kw)
        layers.append(Layer(ly.texture, ly.src, ly.dst, ly.triangles, ly.color, keep=smooth_keep(rng, *tex_shape)))
    ref_no_keep = frame.copy()
    composite_reference(ref_no_keep, [Layer(ly.texture, ly.src, ly.dst, ly.triangles, ly.color) for ly in layers])
    diff, far = parity(frame, layers, backend)
    ref = frame.copy()
    composite_reference(ref, layers)
    assert np.abs(ref.astype(int) - ref_no_keep).max() > 50, "the mask changes the picture"
    assert diff.mean() <= 1.0, f"mean |diff| {diff.mean():.3f}"
    if backend == "fused":
        assert diff[far].max() <= 1
        assert (diff > 1).mean() < 1e-3
    else:
        # baked per texel: on these noisy textures under a steep mask the
        # product of bilinears and the bilinear of products differ by a few levels
        assert diff[far].max() <= 10


def test_keep_mask_arguments():
    frame, layer = good()
    call(frame, layer + [None])  # six items, no mask
    call(frame, layer + [np.full((4, 4), 255, np.uint8)])
    for bad, needle in [
        (np.zeros((4, 5), np.uint8), "keep: expected shape (4, 4) uint8"),
        (np.zeros((4, 4), np.float32), "keep: expected dtype uint8"),
        (np.zeros((4, 8), np.uint8)[:, ::2], "C-contiguous"),
    ]:
        frame[...] = 3
        with pytest.raises(ValueError, match=__import__("re").escape(needle)):
            call(frame, layer + [bad])
        assert (frame == 3).all()


@pytest.fixture(scope="module")
def demo_avatar_frames(subject_models, alice_performance):
    """A hybrid avatar of two synthetic demo subjects and the layers
    (pyengine.avatar.transfer) of two frames of a performance."""
    from pyengine.avatar.transfer import Avatar

    ms = subject_models
    av = Avatar(ms["alice"], {"face": ms["ogre"], "right_eye": ms["alice"], "left_eye": ms["ogre"],
                              "nose": ms["ogre"], "mouth": ms["alice"]})
    out = []
    for rgb, pts in alice_performance[0:12:6]:
        frame = np.empty(rgb.shape[:2] + (4,), np.uint8)
        frame[..., :3] = rgb
        frame[..., 3] = 255
        out.append((frame, av.layers(rgb, pts)))
    return out


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_parity_demo_avatars(backend, demo_avatar_frames):
    for frame, layers in demo_avatar_frames:
        assert any(ly.color is not None for ly in layers) and len(layers) >= 6
        diff, far = parity(frame, layers, backend)
        assert diff.mean() <= 1.0
        if backend == "fused":
            assert diff[far].max() <= 4
            # on edges the native rasteriser's 1/256-px vertices may give a
            # pixel to the neighbouring triangle or layer: rare, but not zero
            assert (diff > 1).mean() < 1e-3
        else:
            # tiny-skia bakes each colour matrix into the texture, clamping per
            # texel rather than per sample (see test_parity_random_meshes):
            # within the contract's bound without colour, near it with colour
            assert diff[far].max() <= 16
            plain = [Layer(ly.texture, ly.src, ly.dst, ly.triangles) for ly in layers]
            diff, far = parity(frame, plain, backend)
            assert diff.mean() <= 1.0 and diff[far].max() <= 4


@pytest.mark.parametrize("snap", [False, True])
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_shared_edges_no_seam_no_double_blend(backend, snap):
    """Alpha-0 texels with colour add to the frame under source-over, so the
    red channel counts how often each pixel was drawn: exactly once inside
    the mesh, never outside."""
    if backend == "tiny-skia" and snap:
        pytest.skip(
            "tiny-skia's own fill rule double-draws and drops pixel centres lying exactly on a shared edge "
            "(vertices on pixel centres); it is not the default for that reason among others"
        )
    rng = np.random.default_rng(5)
    pts = rng.uniform(5, 75, size=(60, 2))
    if snap:
        pts = np.round(pts)  # vertices on pixel centres: many centres exactly on edges
    tri = Delaunay(pts).simplices.astype(np.int32)
    tex = np.zeros((4, 4, 4), np.uint8)
    tex[..., 0] = 1
    layer = Layer(tex, pts * 0.04, pts, tri)
    ref = np.zeros((80, 80, 4), np.uint8)
    composite_reference(ref, [layer])
    assert ref[..., 0].max() == 1
    out = np.zeros((80, 80, 4), np.uint8)
    compose.composite(out, [layer], backend)
    count, want = out[..., 0], ref[..., 0]
    if backend == "fused":
        # the contract exactly: no seam, no double, same pixels as the
        # reference (its vertices snap to 1/256 px, which moves no centre here)
        assert count.max() == 1
        np.testing.assert_array_equal(count, want)
    else:
        # inside the mesh: every pixel exactly once; on the outline tiny-skia
        # rounds edges its own way (1/64 px), a few pixels in or out
        inner = binary_erosion(want == 1, iterations=2)
        assert count.max() == 1
        assert (count[inner] == 1).all()
        assert (count != want).sum() <= 10


def test_colour_matrix_applied_while_sampling():
    tex = np.zeros((2, 2, 4), np.uint8)
    tex[...] = (100, 50, 20, 128)
    m = np.array([[0, 0, 1, 0], [0, 2, 0, 0.5], [1, 0, 0, 0.1]], np.float32)
    layer = Layer(tex, [[0, 0], [1, 0], [0, 1]], [[-1, -1], [9, -1], [-1, 9]], [[0, 1, 2]], m)
    out = np.zeros((3, 3, 4), np.uint8)
    out[..., :3] = (40, 80, 120)
    out[..., 3] = 255
    ref = out.copy()
    compose.composite(out, [layer])
    composite_reference(ref, [layer])
    np.testing.assert_array_equal(out[0, 0], ref[0, 0])
    k = 1 - 128 / 255
    want = np.rint([20 + 40 * k, 128 + 80 * k, 112.8 + 120 * k, 128 + 255 * k])
    np.testing.assert_array_equal(out[0, 0], want)


# ---------------------------------------------------- in place, no copy
def test_writes_into_the_callers_buffer():
    base = np.zeros((50, 40, 4), np.uint8)
    view = base[10:30]  # C-contiguous view into base
    assert view.flags.c_contiguous and view.base is base
    tex = np.full((2, 2, 4), 255, np.uint8)
    layer = Layer(tex, [[0, 0], [1, 0], [0, 1]], [[0, 0], [100, 0], [0, 100]], [[0, 1, 2]])
    _native.composite(view, compose.native_layers([layer]))
    assert (base[10:30] == 255).all() and (base[:10] == 0).all() and (base[30:] == 0).all()


def test_empty_inputs():
    f = np.full((5, 6, 4), 7, np.uint8)
    _native.composite(f, [])
    tex = np.zeros((1, 1, 4), np.uint8)
    _native.composite(f, [(tex, np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32),
                           np.zeros((0, 3), np.int32), None)])
    _native.composite(np.zeros((0, 4, 4), np.uint8), [])
    assert (f == 7).all()


# ------------------------------------------------------- argument checks
def good():
    tex = np.zeros((4, 4, 4), np.uint8)
    src = np.array([[0, 0], [3, 0], [0, 3]], np.float32)
    dst = np.array([[1, 1], [8, 1], [1, 8]], np.float32)
    tri = np.array([[0, 1, 2]], np.int32)
    return np.zeros((10, 10, 4), np.uint8), [tex, src, dst, tri, None]


def call(frame, layer, **kw):
    _native.composite(frame, [tuple(layer)], **kw)


BAD_LAYERS = [
    (0, lambda t: t.astype(np.float32), "texture: expected dtype uint8"),
    (0, lambda t: np.zeros((4, 4, 3), np.uint8), "texture: expected shape (h, w, 4)"),
    (0, lambda t: np.zeros((4, 8, 4), np.uint8)[:, ::2], "C-contiguous"),
    (1, lambda s: s.astype(np.float64), "src: expected dtype float32"),
    (1, lambda s: s[:, :1].copy(), "src: expected shape"),
    (2, lambda d: d[:2].copy(), "dst: expected shape (3, 2)"),
    (2, lambda d: np.asfortranarray(np.repeat(d, 2, axis=1)[:, ::2]), "C-contiguous"),
    (3, lambda t: t.astype(np.int64), "triangles: expected dtype int32"),
    (3, lambda t: t + 1, "out of range"),
    (3, lambda t: t - 1, "out of range"),
    (3, lambda t: t.reshape(1, 3, 1), "triangles: expected shape"),
    (2, lambda d: np.where(np.arange(6).reshape(3, 2) == 3, np.nan, d).astype(np.float32), "non-finite"),
    (2, lambda d: np.where(np.arange(6).reshape(3, 2) == 0, np.inf, d).astype(np.float32), "non-finite"),
    (1, lambda s: np.where(np.arange(6).reshape(3, 2) == 5, np.nan, s).astype(np.float32), "non-finite"),
    (2, lambda d: d * 1e7, "not within"),
    (4, lambda c: np.zeros((4, 3), np.float32), "color: expected shape (3, 4)"),
    (4, lambda c: np.full((3, 4), np.nan, np.float32), "colour matrix"),
    (0, lambda t: [[1, 2]], "expected a numpy"),
]


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("k,fix,needle", BAD_LAYERS)
def test_bad_layer_raises_value_error(backend, k, fix, needle):
    frame, layer = good()
    call(frame, layer, backend=backend)  # the good one works
    layer[k] = fix(layer[k])
    frame[...] = 3
    with pytest.raises(ValueError, match=__import__("re").escape(needle)):
        call(frame, layer, backend=backend)
    assert (frame == 3).all(), "frame untouched"


@pytest.mark.parametrize(
    "make,needle",
    [
        (lambda: np.zeros((10, 10, 4), np.float32), "frame: expected dtype uint8"),
        (lambda: np.zeros((10, 10, 3), np.uint8), "frame: expected shape (H, W, 4)"),
        (lambda: np.zeros((10, 20, 4), np.uint8)[:, ::2], "frame: array must be C-contiguous"),
        (lambda: np.zeros((10, 10, 4), np.uint8).T.copy().T, "C-contiguous"),
        (lambda: np.zeros((10, 10), np.uint8), "frame: expected shape"),
        (lambda: "frame", "frame: expected a numpy"),
    ],
)
def test_bad_frame_raises_value_error(make, needle):
    _, layer = good()
    with pytest.raises(ValueError, match=__import__("re").escape(needle)):
        call(make(), layer)


def test_read_only_and_aliased_frames():
    frame, layer = good()
    frame.flags.writeable = False
    with pytest.raises(ValueError, match="frame: cannot be written"):
        call(frame, layer)
    frame, layer = good()
    layer[0] = frame  # the texture is the frame itself
    with pytest.raises(ValueError, match="share memory with the frame"):
        call(frame, layer)


def test_bad_layer_list_and_backend():
    frame, layer = good()
    with pytest.raises(ValueError, match="layer 0: expected 5 or 6 items"):
        _native.composite(frame, [tuple(layer[:4])])
    with pytest.raises(ValueError, match="layer 1: expected a tuple"):
        _native.composite(frame, [tuple(layer), layer])
    with pytest.raises(ValueError, match="layers: expected a sequence"):
        _native.composite(frame, 3)
    with pytest.raises(ValueError, match="unknown compositor backend"):
        call(frame, layer, backend="cairo")
    with pytest.raises(ValueError, match="unknown compositor backend"):
        compose.composite(frame, [], backend="cairo")


# ---------------------------------------------------------------- wrapper
def test_wrapper_defaults_to_native_and_offers_reference():
    assert _native.DEFAULT_BACKEND in _native.backends()
    assert compose.backends()[0] == "native" and compose.backends()[-1] == "reference"
    frame, layers = bench.bench_scene(seed=2)
    a, b = frame.copy(), frame.copy()
    compose.composite(a, layers)
    compose.composite(b, layers, backend="reference")
    assert not np.array_equal(a, frame), "something was drawn"
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 0.05


def test_bench_compose_reports_every_backend():
    res = bench.compose_timings(repeats=1, reference_repeats=1)
    names = set(res["backends"])
    assert names == set(_native.backends()) | {"reference"}
    assert res["default_backend"] == _native.DEFAULT_BACKEND
    for r in res["backends"].values():
        assert r["ms_per_face"] > 0
    d = res["backends"][res["default_backend"]]
    assert d["speedup_vs_reference"] == res["speedup_vs_reference"] > 0
    assert d["mean_abs_diff_vs_reference"] <= 1.0
    assert res["face_triangles"] >= 100 and res["layers"] >= 3
    assert "ms/face" in bench.format_compose(res)


# -------------------------------------------------------------------- wgpu
def wgpu_or_skip():
    if "wgpu" not in _native.backends():
        pytest.skip("pyengine._native was built without the cargo feature `wgpu` (as the default wheel is)")
    try:
        info = _native.wgpu_adapter()
    except RuntimeError as e:
        pytest.skip(f"no Vulkan adapter for the wgpu backend (install Mesa lavapipe: mesa-vulkan-drivers): {e}")
    print(f"wgpu adapter: {info}")


def test_wgpu_adapter_reports_why_when_missing():
    if "wgpu" in _native.backends():
        try:
            assert _native.wgpu_adapter()
        except RuntimeError as e:
            assert "adapter" in str(e) or "Vulkan" in str(e)
    else:
        with pytest.raises(RuntimeError, match="no wgpu backend"):
            _native.wgpu_adapter()


@pytest.mark.parametrize("seed", range(2))
def test_wgpu_parity_with_tolerance(seed):
    wgpu_or_skip()
    rng = np.random.default_rng(seed)
    shape = (90, 120)
    frame = random_frame(rng, shape)
    layers = [
        random_layer(rng, shape, (40, 50), opaque=True),
        random_layer(rng, shape, (30, 30), color=True),
        random_layer(rng, shape, (25, 60), n=12),
    ]
    diff, far = parity(frame, layers, "wgpu")
    print(f"wgpu vs reference: mean {diff.mean():.4f}, max away from edges {diff[far].max()}")
    assert diff.mean() <= 1.0
    assert diff[far].max() <= 4


def test_wgpu_face_scene_and_seams():
    wgpu_or_skip()
    frame, layers = bench.bench_scene(seed=3)
    diff, far = parity(frame, layers, "wgpu")
    assert diff.mean() <= 1.0 and diff[far].max() <= 4
    rng = np.random.default_rng(5)
    pts = rng.uniform(5, 75, size=(60, 2))
    tex = np.zeros((4, 4, 4), np.uint8)
    tex[..., 0] = 1
    out = np.zeros((80, 80, 4), np.uint8)
    compose.composite(out, [Layer(tex, pts * 0.04, pts, Delaunay(pts).simplices)], "wgpu")
    assert out[..., 0].max() == 1, "no pixel drawn twice"
