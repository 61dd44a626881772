import numpy as np

from pyengine.aam.landmarks import canonical_template
from pyengine.aam.warp import bilinear, rasterize, sample, warp_to_frame


def test_rasterize_square_two_triangles_covers_each_pixel_once():
    pts = np.array([[2.0, 2.0], [12.0, 2.0], [12.0, 9.0], [2.0, 9.0]])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    r = rasterize(pts, tris, (20, 20))
    # closed test: pixel centres 2..12 x 2..9 inclusive
    assert r.n_pixels == 11 * 8
    assert len(np.unique(r.pixel_index)) == r.n_pixels
    # barycentrics reproduce the pixel centres
    np.testing.assert_allclose(r.positions(pts, tris), r.xy(), atol=1e-9)
    assert np.all(r.bary >= 0) and np.allclose(r.bary.sum(1), 1)


def test_template_raster_area_matches_mesh_area():
    t = canonical_template()
    r = rasterize(t.points, t.triangles, t.grid_shape)
    u = t.points[t.triangles[:, 1]] - t.points[t.triangles[:, 0]]
    v = t.points[t.triangles[:, 2]] - t.points[t.triangles[:, 0]]
    a = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]).sum() / 2
    assert abs(r.n_pixels - a) / a < 0.02


def test_bilinear_is_exact_on_linear_images_and_clamps():
    h, w = 30, 40
    yy, xx = np.mgrid[0:h, 0:w]
    img = 3.0 * xx + 2.0 * yy + 1.0
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [w - 1, h - 1], (500, 2))
    np.testing.assert_allclose(bilinear(img, xy), 3 * xy[:, 0] + 2 * xy[:, 1] + 1, atol=1e-9)
    # outside the image: clamped to the edge
    assert bilinear(img, np.array([[-5.0, -5.0]]))[0] == img[0, 0]
    assert bilinear(img, np.array([[100.0, 100.0]]))[0] == img[-1, -1]
    rgb = np.stack([img, 2 * img, -img], axis=2)
    np.testing.assert_allclose(bilinear(rgb, xy)[:, 1], 2 * bilinear(img, xy))


def test_sample_under_an_affine_map_equals_the_mapped_image():
    t = canonical_template()
    r = rasterize(t.points, t.triangles, t.grid_shape)
    a = np.array([[1.1, 0.2], [-0.15, 0.9]])
    b = np.array([30.0, 60.0])
    moved = t.points @ a.T + b
    h, w = 400, 420
    yy, xx = np.mgrid[0:h, 0:w]
    img = 0.5 * xx + 0.25 * yy
    vals = sample(img, moved, t.triangles, r)
    xy = r.xy() @ a.T + b
    np.testing.assert_allclose(vals, 0.5 * xy[:, 0] + 0.25 * xy[:, 1], atol=1e-6)


def test_forward_warp_identity():
    t = canonical_template()
    tex = np.random.default_rng(2).uniform(0, 255, t.grid_shape)
    out, mask = warp_to_frame(tex, t.points, t.points, t.triangles, t.grid_shape)
    np.testing.assert_allclose(out[mask], tex[mask], atol=1e-9)
    assert mask.sum() > 0.5 * t.grid_shape[0] * t.grid_shape[1] * 0.5
