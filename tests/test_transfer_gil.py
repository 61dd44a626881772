"""The transfer stage's GIL-held work made smaller (issue 14 item 1, /work/gil_findings.md): each
faster piece held to the plain implementation it replaces (kept beside it as the reference)."""

import numpy as np
import pytest
import scipy.sparse as sp

from pyengine.avatar import native_transfer as NT
from pyengine.avatar import render as R
from pyengine.avatar import transfer as T
from pyengine.avatar.transfer import Avatar


def _ogre_avatar(subject_models):
    return Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                  ("face", "right_eye", "left_eye", "nose", "mouth")})  # fmt: skip


@pytest.mark.parametrize("component", ["face", "mouth", "left_eye"])
def test_probe_rows_match_the_row_by_row_reference(component):
    """The vectorised CSR rows (the native registrations' landmark indices and weights) equal the
    row-by-row loop on the real position maps: the probe list and the whole box grid (whose rows
    off the mesh are empty and whose rows on an edge have fewer than three entries)."""
    part = T._part(component)
    for m, n in ((part.list_map, len(part.probe)), (part.grid_map, part.h * part.w)):
        counts = np.diff(m.tocsr().indptr)[:n]
        got = NT._probe_rows(m, n)
        ref = NT._probe_rows_reference(m, n)
        for g, r in zip(got, ref):
            assert g.dtype == r.dtype and g.shape == r.shape == (n, 3)
            np.testing.assert_array_equal(g, r)
    assert np.any(counts < 3) and np.any(counts == 3)  # the grid has both kinds of row


def test_probe_rows_by_their_definition():
    """Row j's stored (index, weight) pairs in order, then zeros; more than three is an error."""
    rows = [[(4, 0.5), (7, 0.25), (9, 0.25)], [], [(2, 1.0)], [(1, 0.75), (3, 0.25)], [(5, 1.0)]]
    r, c, v = zip(*[(j, i, w) for j, row in enumerate(rows) for i, w in row])
    m = sp.csr_matrix((v, (r, c)), shape=(len(rows), 10))
    verts, weights = NT._probe_rows(m, 4)  # the first 4 rows only
    np.testing.assert_array_equal(verts, [[4, 7, 9], [0, 0, 0], [2, 0, 0], [1, 3, 0]])
    np.testing.assert_array_equal(weights, np.float32([[0.5, 0.25, 0.25], [0, 0, 0], [1, 0, 0], [0.75, 0.25, 0]]))
    four = sp.csr_matrix(([0.25] * 4, ([0] * 4, [0, 1, 2, 3])), shape=(1, 10))
    with pytest.raises(ValueError, match="4 entries"):
        NT._probe_rows(four, 1)


def test_triangle_affines_match_the_per_triangle_reference():
    """The batched affines equal the per-triangle ones, degenerate triangles (zero) included,
    and map each triangle's source corners onto its destination corners."""
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 200, (24, 2)).astype(np.float32)
    src[5] = src[4]  # triangles through 4 and 5 twice: degenerate
    dst = rng.uniform(0, 400, (24, 2))
    tris = T._band_triangles(12)
    tris = np.vstack([tris, [[4, 5, 4]]])
    got = T._triangle_affines(src, dst, tris)
    ref = T._triangle_affines_reference(src, dst, tris)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-9)
    assert np.all(got[-1] == 0.0)
    for k, t in enumerate(tris):
        a = np.vstack([src[t].T.astype(np.float64), np.ones(3)])
        if abs(np.linalg.det(a)) > 1e-9:
            np.testing.assert_allclose(got[k] @ a, dst[t].T, atol=1e-6)


class _Blob:
    """An occluder with a soft edge, a disc around ``(x0, y0)``."""

    def __init__(self, x0, y0):
        self.x0, self.y0 = x0, y0

    def sample(self, x, y):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return np.clip(1.5 - np.hypot(x - self.x0, y - self.y0) / 12.0, 0, 1).astype(np.float32)


def test_band_keep_unchanged(subject_models, alice_performance, monkeypatch):
    """The forehead band's keep mask with the batched affines is the one the per-triangle loop
    gave, over many poses and an occluder with soft edges."""
    av = _ogre_avatar(subject_models)
    worst = 0
    for k, (rgb, pts) in enumerate(alice_performance[:6]):
        rgb = np.asarray(rgb)[..., :3]
        tp = av.target_points(pts)
        blob = _Blob(float(pts[19 + k % 5, 0]), float(pts[19, 1]))
        got = T.forehead_layer(rgb, pts, tp, occlusion=blob)
        with monkeypatch.context() as mp:
            mp.setattr(T, "_triangle_affines", T._triangle_affines_reference)
            ref = T.forehead_layer(rgb, pts, tp, occlusion=blob)
        assert got.keep.shape == ref.keep.shape and got.keep.min() < 128
        worst = max(worst, int(np.abs(got.keep.astype(int) - ref.keep.astype(int)).max()))
    assert worst <= 1, worst  # the same float64 maths in another order: at most a rounding


def test_openings_crop_bounds_by_their_definition(alice_performance):
    """The openings' crop: the frame box of the used landmarks, ``margin`` wider, clipped to the
    frame; ``src`` the landmarks relative to its corner. Near an edge too."""
    rgb, pts = alice_performance[0]
    rgb = np.asarray(rgb)
    tris = T._grid().hole_triangles
    used = np.unique(tris)
    for shift in ((0.0, 0.0), (-float(pts[used, 0].min()) + 0.6, 0.0), (0.0, 480.0 - float(pts[used, 1].max()) - 1.3)):
        p = np.asarray(pts, np.float64) + shift
        ly = T.missing_texture_layer(rgb, p, p.astype(np.float32), tris)
        lo = np.clip(np.floor(p[used].min(axis=0)) - 2, 0, [639, 479]).astype(int)
        hi = np.clip(np.ceil(p[used].max(axis=0)) + 2, 0, [639, 479]).astype(int)
        assert ly.texture.shape == (hi[1] - lo[1] + 1, hi[0] - lo[0] + 1, 4)
        np.testing.assert_array_equal(ly.texture[..., :3], rgb[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1, :3])
        np.testing.assert_array_equal(ly.src, (p - lo).astype(np.float32))


def test_check_layer_still_sees_a_bad_index():
    """The remembered index range of a read-only mesh does not hide a bad index: a writeable
    mesh (or a view) is looked at every time, a read-only one is its own."""
    tex = np.zeros((4, 4, 4), np.uint8)
    pts = np.zeros((3, 2), np.float32)
    tri = np.array([[0, 1, 2]], np.int32)
    R.Layer(texture=tex, src=pts, dst=pts, triangles=tri)
    tri[0, 2] = 3
    with pytest.raises(ValueError, match="out of range"):
        R.Layer(texture=tex, src=pts, dst=pts, triangles=tri)
    frozen = np.array([[0, 1, 3]], np.int32)
    frozen.setflags(write=False)
    with pytest.raises(ValueError, match="out of range"):
        R.Layer(texture=tex, src=pts, dst=pts, triangles=frozen)
    ok = np.array([[0, 1, 2]], np.int32)
    ok.setflags(write=False)
    R.Layer(texture=tex, src=pts, dst=pts, triangles=ok)
    with pytest.raises(ValueError, match="out of range"):  # the same mesh against fewer vertices
        R.Layer(texture=tex, src=pts[:2], dst=pts[:2], triangles=ok)


def test_target_points_errors_unchanged(subject_models):
    """Non-finite landmarks are refused with the same message on both paths."""
    av = _ogre_avatar(subject_models)
    bad = np.full((68, 2), 100.0)
    bad[30, 1] = np.inf
    for native in (True, False):
        av.native_shape = native
        with pytest.raises(ValueError, match="finite"):
            av.target_points(bad)
        with pytest.raises(ValueError, match="finite"):
            av.target_points(np.zeros((67, 2)))


def test_channel_medians_in_one_call_match_separate_calls(subject_models, alice_performance):
    """The gain's two medians and the forehead blend's wide one in one native call (per-group
    ``wide``) equal three separate calls, and numpy's ``np.median`` (float64: the wide one)."""
    if NT.channel_medians([]) is None:
        pytest.skip("the native extension is not built")
    rng = np.random.default_rng(5)
    face = T._part("face")
    box = rng.uniform(-20, 270, (face.h * face.w, 4)).astype(np.float32)
    skin = rng.uniform(0, 255, (301, 3)).astype(np.float32)
    rows_a, rows_b = face.gain_index, face.upper_index
    one = NT.channel_medians([(box, rows_a), (skin, None), (box, rows_b)], wide=[False, False, True])
    sep = [NT.channel_medians([(box, rows_a)])[0], NT.channel_medians([(skin, None)])[0],
           NT.channel_medians([(box, rows_b)], wide=True)[0]]  # fmt: skip
    for a, b in zip(one, sep):
        np.testing.assert_array_equal(a, b)
    ref = np.median(np.maximum(box[rows_b, :3].astype(np.float64), 0.0), axis=0)
    np.testing.assert_allclose(one[2], ref, rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="wide flags"):
        NT.channel_medians([(box, rows_a)], wide=[True, False])


def test_layers_alike_with_and_without_the_native_colour(subject_models, alice_performance):
    """The streaming layers' colour matrices and forehead blend with the stats in Rust (one
    medians call) against numpy's path, over a few frames (the filter in time included)."""
    if NT.channel_medians([]) is None:
        pytest.skip("the native extension is not built")
    models = {c: subject_models["ogre"] for c in ("face", "nose")}
    models.update({c: subject_models["goblin"] for c in ("right_eye", "left_eye", "mouth")})
    fast, ref = Avatar(subject_models["alice"], models), Avatar(subject_models["alice"], models)
    ref.native_colour = False
    for rgb, pts in alice_performance[:5]:
        a, b = fast.layers(rgb, pts), ref.layers(rgb, pts)
        assert len(a) == len(b)
        for la, lb in zip(a, b):
            assert (la.color is None) == (lb.color is None)
            if la.color is not None:
                np.testing.assert_allclose(la.color, lb.color, atol=2e-3)
            assert la.texture.shape == lb.texture.shape
            assert int(np.abs(la.texture.astype(int) - lb.texture.astype(int)).max()) <= 1


def test_layer_on_mesh_keeps_the_contract():
    """``Layer.on_mesh`` gives the checked constructor's layer for valid arrays (the same
    objects, no copies) and falls back to it otherwise: conversions done, errors raised."""
    part = T._part("mouth")
    tex = np.zeros((part.h, part.w, 4), np.uint8)
    dst = np.ascontiguousarray(part.src * 2.0, dtype=np.float32)
    col = np.eye(3, 4, dtype=np.float32)
    keep = np.full((part.h, part.w), 255, np.uint8)
    a = R.Layer.on_mesh(tex, part.src, dst, part.triangles, col, keep)
    b = R.Layer(texture=tex, src=part.src, dst=dst, triangles=part.triangles, color=col, keep=keep)
    for f in ("texture", "src", "dst", "triangles", "color", "keep"):
        assert getattr(a, f) is getattr(b, f)
    R.check_layer(a)
    c = R.Layer.on_mesh(tex, part.src, dst.astype(np.float64), part.triangles, col.astype(np.float64))
    assert c.dst.dtype == np.float32 and c.color.dtype == np.float32  # converted by the checked path
    with pytest.raises(ValueError, match="keep"):
        R.Layer.on_mesh(tex, part.src, dst, part.triangles, keep=keep[:-1])
    with pytest.raises(ValueError, match="src/dst"):
        R.Layer.on_mesh(tex, part.src, dst[:-1], part.triangles)
    bad = part.triangles.copy()
    bad[0, 0] = len(part.src)
    bad.setflags(write=False)
    with pytest.raises(ValueError, match="out of range"):
        R.Layer.on_mesh(tex, part.src, dst, bad)
