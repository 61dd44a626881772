"""The fused compositor on a 1080p face (issue 14.3): the benchmark's HD scene (a 440x620 px
face in a 1920x1080 frame, the textures magnified onto it), with occlusion keep masks and
colour matrices, against the numpy reference (``composite_reference``), and its row bands on
one and several threads against each other. The SIMD kernel's four-pixel footprints are held
bit for bit to the portable kernel by ``engine_rs/tests/compose.rs``."""

from __future__ import annotations

import numpy as np
import pytest

from pyengine.avatar import compose
from pyengine.avatar.render import Layer, composite_reference
from pyengine.tools import bench

_native = pytest.importorskip("pyengine._native", reason="the native extension is not built (pip install -e .)")


def _keep(h: int, w: int, seed: int) -> np.ndarray:
    """A smooth keep mask with hidden, partial and kept texels."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    fx, fy, ph = rng.uniform(0.05, 0.2), rng.uniform(0.05, 0.2), rng.uniform(0, 6)
    return np.clip(127.5 + 200 * np.cos(fx * xx + fy * yy + ph), 0, 255).astype(np.uint8)


def _hd_scene(seed: int = 1, keep: bool = True):
    frame, layers = bench.bench_scene(frame_shape=bench.HD_FRAME, face_size=bench.HD_FACE, seed=seed)
    if keep:
        layers = [
            ly if k == len(layers) - 1 else  # (the holes copied from the frame: no mask, as in the engine)
            Layer(ly.texture, ly.src, ly.dst, ly.triangles, ly.color, keep=_keep(*ly.texture.shape[:2], seed + k))
            for k, ly in enumerate(layers)
        ]  # fmt: skip
    return frame, layers


def _edge_distance(layers, box) -> np.ndarray:
    """Distance from every pixel centre of the frame box ``(x0, y0, x1, y1)`` to the nearest
    destination triangle edge of any layer."""
    x0, y0, x1, y1 = box
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
    best = np.full(xs.shape, np.inf)
    for ly in layers:
        d = ly.dst.astype(np.float64)
        edges = {tuple(sorted((int(t[i]), int(t[(i + 1) % 3])))) for t in ly.triangles for i in range(3)}
        for i, j in edges:
            a, ab = d[i], d[j] - d[i]
            t = np.clip(((xs - a[0]) * ab[0] + (ys - a[1]) * ab[1]) / max(float(ab @ ab), 1e-12), 0, 1)
            best = np.minimum(best, np.hypot(a[0] + t * ab[0] - xs, a[1] + t * ab[1] - ys))
    return best


def _box(layers, shape) -> tuple[int, int, int, int]:
    pts = np.vstack([ly.dst for ly in layers])
    h, w = shape
    x0, y0 = np.maximum(np.floor(pts.min(axis=0)).astype(int) - 2, 0)
    x1, y1 = np.minimum(np.ceil(pts.max(axis=0)).astype(int) + 3, [w, h])
    return int(x0), int(y0), int(x1), int(y1)


@pytest.mark.skipif("fused" not in _native.backends(), reason="no fused backend in this build")
@pytest.mark.parametrize("keep", [False, True])
def test_hd_face_matches_the_reference(keep):
    frame, layers = _hd_scene(seed=1, keep=keep)
    ref = frame.copy()
    composite_reference(ref, layers)
    out = frame.copy()
    _native.composite(out, compose.native_layers(layers), "fused", 0)
    x0, y0, x1, y1 = _box(layers, frame.shape[:2])
    outside = np.ones(frame.shape[:2], bool)
    outside[y0:y1, x0:x1] = False
    assert np.array_equal(out[outside], frame[outside]), "pixels off every layer are left as they are"
    diff = np.abs(out.astype(np.int16) - ref.astype(np.int16))[y0:y1, x0:x1]
    far = _edge_distance(layers, (x0, y0, x1, y1)) > 1.0
    assert diff.mean() <= 1.0, f"mean |diff| {diff.mean():.3f}"
    assert diff[far].max() <= 1, "away from triangle edges: float32-vs-float64 rounding only"
    assert (diff > 1).mean() < 1e-3
    # the face was drawn: the composite differs from the frame over most of the face's box
    assert (np.abs(out.astype(int) - frame)[y0:y1, x0:x1].max(axis=2) > 8).mean() > 0.3


@pytest.mark.skipif("fused" not in _native.backends(), reason="no fused backend in this build")
def test_hd_row_bands_on_any_number_of_threads_are_identical():
    frame, layers = _hd_scene(seed=2)
    outs = []
    for threads in (1, 2, 3, 0):
        out = frame.copy()
        _native.composite(out, compose.native_layers(layers), "fused", threads)
        outs.append(out)
    for out in outs[1:]:
        assert np.array_equal(out, outs[0])
    assert not np.array_equal(outs[0], frame)
