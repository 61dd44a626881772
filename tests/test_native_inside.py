"""The keep mask that holds a wider avatar inside the person's outline in Rust
(``pyengine._native.InsideOutline`` via ``transfer.inside_outline``) against
its numpy/OpenCV reference (``transfer.inside_box_reference``) and against
its definition: the outline polygon's indicator blurred by a Gaussian of
σ = soft × the eye-corner distance, looked up through the avatar's mesh."""

import math

import cv2
import numpy as np
import pytest

from pyengine.avatar import native_transfer, transfer

pytestmark = pytest.mark.skipif(
    native_transfer.inside_outline_native(transfer._part("face")) is None, reason="the native extension is not built"
)


def _wider(pts, k):
    """The landmarks with the jaw (0-16) pushed out from the face's centre by ``k``."""
    c = pts.mean(axis=0)
    dst = np.array(pts, dtype=np.float64, copy=True)
    dst[:17] = c + k * (pts[:17] - c)
    return dst


def _cases(alice_performance):
    """(source, target) pairs: a 640x480 performance's landmarks, and the same at 1080p scale."""
    out = []
    for i, k in ((0, 1.1), (10, 1.2), (20, 1.06)):
        pts = np.asarray(alice_performance[i][1], dtype=np.float64)
        out.append((pts, _wider(pts, k)))
        big = pts * 2.25 + np.array([100.0, 20.0])  # a 1080p-sized face
        out.append((big, _wider(big, k)))
    return out


def _on_mesh():
    part = transfer._part("face")
    return (np.diff(part.grid_map.tocsr().indptr) > 0).reshape(part.h, part.w)


def _definition(src, dst, soft, up=8):
    """G_σ * 1_P written out at ``up`` × the frame's resolution: the polygon filled with
    sub-pixel vertices (cv2.fillPoly, 4 fractional bits), blurred by σ·up, sampled at
    every box pixel's frame position (the mesh's barycentric weights)."""
    part = transfer._part("face")
    poly = transfer._outline(src)
    sigma = soft * float(np.linalg.norm(src[45] - src[36]))
    lo = np.floor(np.vstack([poly, dst]).min(axis=0)) - 4 * sigma - 2
    hi = np.ceil(np.vstack([poly, dst]).max(axis=0)) + 4 * sigma + 2
    w, h = ((hi - lo + 1) * up).astype(int)
    m = np.zeros((h, w), np.float32)
    # fine pixel (r, c) has its centre at frame lo + (c + 0.5) / up - 0.5
    cv2.fillPoly(m, [np.rint(((poly - lo + 0.5) * up - 0.5) * 16).astype(np.int32)], 1.0, shift=4)
    m = cv2.GaussianBlur(m, (0, 0), sigma * up)
    rel = dst - lo
    mx = (part.grid_map @ rel[:, 0]).reshape(part.h, part.w)
    my = (part.grid_map @ rel[:, 1]).reshape(part.h, part.w)
    fx, fy = (((v + 0.5) * up - 0.5).astype(np.float32) for v in (mx, my))
    v = cv2.remap(m, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return np.rint(255.0 * np.clip(v, 0.0, 1.0))


def test_native_inside_outline_matches_the_reference(alice_performance):
    on = _on_mesh()
    part = transfer._part("face")
    for src, dst in _cases(alice_performance):
        fast = transfer.inside_outline(None, src, dst, transfer.INSIDE_SOFT)
        ref = transfer.inside_outline(None, src, dst, transfer.INSIDE_SOFT, native=False)
        assert fast is not None and ref is not None and fast.dtype == np.uint8 and fast.shape == ref.shape
        outside = np.ones(fast.shape, bool)
        outside[part.y0 : part.y0 + part.h, part.x0 : part.x0 + part.w] = False
        assert (fast[outside] == 255).all() and (ref[outside] == 255).all()  # only the face's box is kept out
        d = np.abs(transfer._box(fast, part).astype(int) - transfer._box(ref, part).astype(int))[on]
        # the reference rounds the polygon's vertices to whole pixels: up to half a pixel of edge
        # shift, ≤ 0.5 / (σ √(2π)) ≈ 6/255 at σ = 8 px (480p), and OpenCV fills the boundary pixels too
        # (the polygon ~half a pixel wider everywhere)
        assert d.max() <= 16 and d.mean() <= 2.5, (d.max(), d.mean())
        assert (transfer._box(fast, part)[on] < 128).mean() > 0.005  # some of the face is kept out
    # the avatar inside the outline: nothing to do, on both paths; a given keep mask goes through
    src, _ = _cases(alice_performance)[0]
    keep = np.full(transfer._grid().shape, 200, np.uint8)
    assert transfer.inside_outline(keep, src, src, transfer.INSIDE_SOFT) is keep
    assert transfer.inside_outline(None, src, src, transfer.INSIDE_SOFT, native=False) is None
    # combined with a keep mask by the minimum
    src, dst = _cases(alice_performance)[1]
    both = transfer.inside_outline(keep, src, dst, transfer.INSIDE_SOFT)
    assert both.max() == 200 and (transfer._box(both, part)[on] < 128).any()


def test_native_inside_outline_is_the_blurred_polygon(alice_performance):
    """Against the definition (8× supersampled): the native mask is the closer of the two."""
    part = transfer._part("face")
    on = _on_mesh()
    obj = native_transfer.inside_outline_native(part)
    for src, dst in _cases(alice_performance)[0:4:2]:  # (480p: the supersampled definition is costly)
        want = _definition(src, dst, transfer.INSIDE_SOFT)[on]
        got = obj.run(src, dst, transfer.INSIDE_SOFT)[on].astype(float)
        ref = transfer.inside_box_reference(src, dst, transfer.INSIDE_SOFT)[on].astype(float)
        assert np.abs(got - want).max() <= 3 and np.abs(got - want).mean() <= 0.5
        assert np.abs(got - want).mean() <= np.abs(ref - want).mean()


def test_native_inside_outline_on_a_straight_edge():
    """Far from its corners, a straight edge of the outline blurs into 255 Φ(d / σ) (d: the
    signed distance from the edge, σ = soft × eye)."""
    part = transfer._part("face")
    obj = native_transfer.inside_outline_native(part)
    # the person's outline: a 600 x 600 square, its left edge on x = 0 (polygon order: jaw 0-16,
    # then the brows 26 down to 17)
    poly = np.vstack([
        np.column_stack([np.zeros(9), np.linspace(-300, 300, 9)]),  # down the left edge
        np.column_stack([np.linspace(75, 600, 8), np.full(8, 300.0)]),  # along the bottom
        np.column_stack([np.full(5, 600.0), np.linspace(240, -300, 5)]),  # up the right edge
        np.column_stack([np.linspace(480, 60, 5), np.full(5, -300.0)]),  # back along the top
    ])  # fmt: skip
    src = np.full((68, 2), 300.0)
    src[0:17] = poly[0:17]
    src[26:16:-1] = poly[17:27]
    assert np.array_equal(transfer._outline(src), poly)
    src[36], src[45] = [200.0, 0.0], [400.0, 0.0]  # eye = 200: σ = 0.06 · 200 = 12 px
    soft, sigma = 0.06, 12.0
    # the avatar: the template mapped onto x in [-40, 40], y in [-100, 100] (its jaw crosses the
    # edge, so the mask applies); through its mesh every box pixel lands on that affine image
    t = np.asarray(transfer.canonical_template().points, dtype=np.float64)
    lo, hi = t.min(axis=0), t.max(axis=0)
    dst = (t - lo) * (np.array([80.0, 200.0]) / (hi - lo)) + np.array([-40.0, -100.0])
    box = obj.run(src, dst, soft)
    assert box is not None
    on = _on_mesh()
    x = (part.grid_map @ dst[:, 0]).reshape(part.h, part.w)[on]
    want = np.array([127.5 * (1.0 + math.erf(v / (sigma * math.sqrt(2.0)))) for v in x])
    got = box[on].astype(float)
    assert x.min() < -30 and x.max() > 30
    assert np.abs(got - want).max() <= 1.5, np.abs(got - want).max()


def test_native_inside_outline_argument_checks():
    from pyengine import _native

    part = transfer._part("face")
    obj = native_transfer.inside_outline_native(part)
    pts = np.zeros((68, 2))
    with pytest.raises(ValueError, match="soft"):
        obj.run(pts, pts, 0.0)
    with pytest.raises(ValueError, match="target"):
        obj.run(pts, np.zeros((67, 2)), 0.06)
    bad = pts.copy()
    bad[36, 0] = np.nan
    with pytest.raises(ValueError, match="source: landmark 36 is not finite"):
        obj.run(bad, pts, 0.06)
    v = np.zeros((4, 3), np.int32)
    w = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="has"):
        _native.InsideOutline(2, 2, v, w, np.ones(3, bool), 68)
    v[1, 2] = 68
    with pytest.raises(ValueError, match="vertex 68 out of range"):
        _native.InsideOutline(2, 2, v, w, np.ones(4, bool), 68)
