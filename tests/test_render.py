"""The reference compositor against the Layer contract."""

import cv2
import numpy as np
import pytest

from pyengine.aam.landmarks import canonical_template
from pyengine.aam.warp import rasterize
from pyengine.avatar import colour
from pyengine.avatar.render import Layer, composite_reference, premultiply, triangle_pixels, unpremultiply


def _opaque(h, w, rgb=(10, 20, 30)):
    f = np.zeros((h, w, 4), np.uint8)
    f[..., :3] = rgb
    f[..., 3] = 255
    return f


def _solid(rgb, alpha=1.0, size=(8, 8)):
    return premultiply(np.broadcast_to(np.asarray(rgb, float), size + (3,)), np.full(size, alpha))


def _coverage_count(points, triangles, shape):
    count = np.zeros(shape, np.int32)
    for t in triangles:
        xs, ys = triangle_pixels(points[t], shape)
        np.add.at(count, (ys, xs), 1)
    return count


def test_interior_pixels_match_point_in_triangle():
    tri = np.array([[3.3, 2.7], [25.6, 6.1], [9.2, 21.9]])
    xs, ys = triangle_pixels(tri, (30, 30))
    got = np.zeros((30, 30), bool)
    got[ys, xs] = True
    yy, xx = np.mgrid[0:30, 0:30]
    a, b, c = tri

    def cross(p, q, x, y):
        return (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0])

    e = np.stack([cross(a, b, xx, yy), cross(b, c, xx, yy), cross(c, a, xx, yy)])
    inside = np.all(e > 0, axis=0) | np.all(e < 0, axis=0)
    np.testing.assert_array_equal(got, inside)  # no pixel centre lies exactly on these edges


def test_shared_edges_and_vertices_are_covered_once():
    # vertices on integer pixel centres: many pixel centres lie exactly on edges and vertices
    t = canonical_template()
    pts = np.round(t.points)
    count = _coverage_count(pts, t.triangles, t.grid_shape)
    assert count.max() == 1
    # every pixel strictly inside the mesh's outline is covered (no cracks)
    closed = rasterize(pts, t.triangles, t.grid_shape).mask()
    interior = cv2.erode(closed.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.all(count[interior] == 1)
    # a square split along its diagonal, with a half-transparent layer: blended exactly once everywhere
    frame = _opaque(12, 12, (0, 0, 0))
    sq = np.array([[1, 1], [10, 1], [10, 10], [1, 10]], np.float32)
    layer = Layer(_solid((200, 200, 200), 0.5), src=np.full((4, 2), 3.5), dst=sq, triangles=[[0, 1, 2], [0, 2, 3]])
    composite_reference(frame, [layer])
    vals = set(np.unique(frame[..., 0]).tolist())
    assert vals == {0, 100}  # premultiplied 100, over black: once (twice would give 150)
    # top-left rule on the axis-aligned square: the top and left edges are in, the bottom and right out
    drawn = frame[..., 0] == 100
    assert drawn[1, 1:10].all() and drawn[1:10, 1].all() and not drawn[10, :].any() and not drawn[:, 10].any()


def test_affine_bilinear_sampling():
    # texture = linear ramp; any affine warp of a linear function is linear, bilinear reproduces it exactly
    h, w = 16, 20
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([10 * xx, 12 * yy, 5 * xx + 5 * yy], -1).astype(float)
    tex = premultiply(rgb, np.ones((h, w)))
    src = np.array([[0, 0], [19, 0], [19, 15], [0, 15]], np.float32)
    dst = src * 2.0 + np.array([3.0, 4.0], np.float32)
    frame = _opaque(50, 50, (0, 0, 0))
    composite_reference(frame, [Layer(tex, src, dst, [[0, 1, 2], [0, 2, 3]])])
    fy, fx = np.mgrid[4:34, 3:41]
    u, v = (fx - 3) / 2.0, (fy - 4) / 2.0
    expect = np.stack([10 * u, 12 * v, 5 * u + 5 * v], -1)
    got = frame[4:34, 3:41, :3].astype(float)
    assert np.abs(got - np.rint(expect)).max() <= 1


def test_edge_clamped_sampling():
    tex = np.zeros((2, 2, 4), np.uint8)
    tex[..., 3] = 255
    tex[:, 0, 0] = 50
    tex[:, 1, 0] = 150
    # the pre-image reaches beyond the texture on both sides: values clamp to the edge pixels
    src = np.array([[-3, -3], [4, -3], [4, 4], [-3, 4]], np.float32)
    dst = np.array([[0, 0], [7, 0], [7, 7], [0, 7]], np.float32)
    frame = _opaque(8, 8, (0, 0, 0))
    composite_reference(frame, [Layer(tex, src, dst, [[0, 1, 2], [0, 2, 3]])])
    row = frame[3, :7, 0]
    assert row[0] == 50 and row[-1] == 150 and np.all(np.diff(row.astype(int)) >= 0)


def test_source_over_and_colour_matrix():
    frame = _opaque(10, 10, (40, 80, 120))
    tex = _solid((200, 100, 50), alpha=0.6)  # premultiplied (120, 60, 30, 153)
    m = np.zeros((3, 4), np.float32)
    m[:, :3] = np.diag([0.5, 2.0, 1.0])
    m[:, 3] = [0.1, 0.0, -1.0]  # + 0.1·a on red; blue driven below zero → clamped to 0
    quad = np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.float32)
    layer = Layer(tex, np.full((4, 2), 4.0), quad, [[0, 1, 2], [0, 2, 3]], color=m)
    composite_reference(frame, [layer])
    c, a = tex[0, 0, :3].astype(float), float(tex[0, 0, 3])
    cs = np.clip(np.diag([0.5, 2.0, 1.0]) @ c + np.array([0.1, 0, -1.0]) * a, 0, a)
    expect = np.rint(cs + np.array([40, 80, 120]) * (1 - a / 255))
    np.testing.assert_array_equal(frame[5, 5, :3], expect)
    assert frame[5, 5, 3] == 255  # an opaque frame stays opaque
    # green went over a (2·60 = 120 < 153 stays), red = 0.5·120 + 0.1·153
    assert cs[1] == 120 and cs[2] == 0


def test_layers_drawn_in_order():
    frame = _opaque(10, 10)
    quad = np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.float32)
    tris = [[0, 1, 2], [0, 2, 3]]
    red = Layer(_solid((255, 0, 0)), np.full((4, 2), 4.0), quad, tris)
    blue = Layer(_solid((0, 0, 255)), np.full((4, 2), 4.0), quad, tris)
    composite_reference(frame, [red, blue])
    assert tuple(frame[4, 4]) == (0, 0, 255, 255)


def test_bare_face_plus_components_is_eq17():
    """Opaque bare face then components with premultiplied alpha W_c:
    the result is W_b·A_b + W_c·A_c (Eq. 17) to within rounding."""
    t = canonical_template()
    m = colour.template_masks()
    h, w = t.grid_shape
    a_b = np.array([200.0, 150.0, 120.0])
    a_c = np.array([90.0, 40.0, 60.0])
    face = Layer(premultiply(np.broadcast_to(a_b, (h, w, 3)), np.ones((h, w))), t.points, t.points, t.triangles)
    comps = [
        Layer(premultiply(np.broadcast_to(a_c, (h, w, 3)), m.w_c), t.points, t.points, t.component_triangles[c])
        for c in ("right_eye", "left_eye", "nose", "mouth")
    ]
    frame = _opaque(h, w, (0, 0, 0))
    composite_reference(frame, [face] + comps)
    expect = m.w_b[..., None] * a_b + m.w_c[..., None] * a_c
    inside = m.skin | np.any(list(m.components.values()), axis=0)
    assert np.abs(frame[..., :3].astype(float) - expect)[inside].max() <= 1.5


def test_premultiply_roundtrip_and_layer_validation():
    rng = np.random.default_rng(0)
    rgb = rng.uniform(0, 255, (5, 5, 3))
    p = premultiply(rgb, np.full((5, 5), 1.0))
    np.testing.assert_allclose(unpremultiply(p), np.rint(rgb), atol=1e-9)
    with pytest.raises(ValueError, match="triangle index"):
        Layer(p, np.zeros((3, 2)), np.zeros((3, 2)), [[0, 1, 3]])
    with pytest.raises(ValueError, match=r"\(h, w, 4\)"):
        Layer(np.zeros((4, 4, 3), np.uint8), np.zeros((3, 2)), np.zeros((3, 2)), [[0, 1, 2]])


def test_keep_mask_scales_the_sample():
    """The keep mask (occlusion): its bilinear sample at the same pre-image
    scales all four channels of the colour-corrected sample, then source-over."""
    frame = _opaque(10, 10, (40, 80, 120))
    tex = _solid((200, 100, 50), alpha=0.6, size=(4, 4))  # premultiplied (120, 60, 30, 153)
    keep = np.array([[0, 85, 170, 255]] * 4, np.uint8)  # a ramp along x: keep = 85·u
    m = np.zeros((3, 4), np.float32)
    m[:, :3] = np.diag([0.5, 2.0, 1.0])
    m[:, 3] = [0.1, 0.0, -1.0]
    quad = np.array([[0, 0], [9, 0], [9, 9], [0, 9]], np.float32)
    src = np.array([[0, 0], [3, 0], [3, 3], [0, 3]], np.float32)  # u = x / 3
    composite_reference(frame, [Layer(tex, src, quad, [[0, 1, 2], [0, 2, 3]], color=m, keep=keep)])
    c, a = tex[0, 0, :3].astype(float), float(tex[0, 0, 3])
    cs = np.clip(np.diag([0.5, 2.0, 1.0]) @ c + np.array([0.1, 0, -1.0]) * a, 0, a)
    for x in range(9):  # column 9 is the quad's right edge: not drawn
        k = 85.0 * (x / 3.0) / 255.0
        expect = cs * k + np.array([40, 80, 120]) * (1 - a * k / 255)
        # rounded to nearest (x = 5 lands on a tie: either neighbour)
        assert np.abs(frame[5, x, :3] - expect).max() <= 0.5 + 1e-6, f"x={x}: {frame[5, x, :3]} vs {expect}"
        assert frame[5, x, 3] == 255
    # all-255 is no mask; all-0 draws nothing
    full, none, plain = _opaque(10, 10), _opaque(10, 10), _opaque(10, 10)
    composite_reference(plain, [Layer(tex, src, quad, [[0, 1, 2], [0, 2, 3]])])
    composite_reference(full, [Layer(tex, src, quad, [[0, 1, 2], [0, 2, 3]], keep=np.full((4, 4), 255, np.uint8))])
    composite_reference(none, [Layer(tex, src, quad, [[0, 1, 2], [0, 2, 3]], keep=np.zeros((4, 4), np.uint8))])
    np.testing.assert_array_equal(full, plain)
    np.testing.assert_array_equal(none, _opaque(10, 10))


def test_keep_mask_validation():
    tex = _solid((1, 2, 3), size=(4, 4))
    args = (tex, np.zeros((3, 2)), np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="keep mask must be"):
        Layer(*args, keep=np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="keep mask must be uint8"):
        Layer(*args, keep=np.zeros((4, 4), np.float32))
