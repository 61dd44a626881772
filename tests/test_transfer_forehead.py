"""The forehead blend (issue 13): the avatar's face fades into the person's forehead along a
curved edge above its brows instead of stopping at the 68-point markup's brow line."""

import cv2
import numpy as np
import pytest

from pyengine.avatar import colour
from pyengine.avatar import transfer as T
from pyengine.avatar.render import composite_reference, unpremultiply
from pyengine.avatar.transfer import Avatar


def _face_frame(points):
    """In the avatar's face frame: the brows' middle, the eye line's unit vector, up, ``d``."""
    p = np.asarray(points, dtype=np.float64)
    d = float(np.linalg.norm(p[45] - p[36]))
    e = (p[45] - p[36]) / d
    return p[17:27].mean(axis=0), e, np.array([e[1], -e[0]]), d


def _points(scale=1.6, angle=0.0, shift=(160.0, 90.0)):
    t = T.canonical_template().points
    c, s = np.cos(angle), np.sin(angle)
    return (t - t.mean(axis=0)) @ np.array([[c, -s], [s, c]]).T * scale + t.mean(axis=0) * scale + shift


@pytest.mark.parametrize("angle", [0.0, 0.3])
def test_forehead_alpha_by_its_definition(angle):
    pts = _points(angle=angle)
    c, e, up, d = _face_frame(pts)
    f = 5.0
    # 1 on the brow points and in the strip of one feather below them
    for k in range(17, 27):
        for drop in (0.0, 0.9 * f):
            q = pts[k] - drop * up
            assert T.forehead_alpha(np.array([q[0]]), np.array([q[1]]), pts, pts, f)[0] == pytest.approx(1.0)
    # on a vertical line up the face: decreasing from the brow line to 0 at v_brow + T(u)
    u = np.array([0.0, 0.3 * d])
    bu, bv = (pts[17:27] - c) @ e, (pts[17:27] - c) @ up
    order = np.argsort(bu)
    left = max(bu.min() - T.FOREHEAD_SIDE * d, (pts[0] - c) @ e)
    right = min(bu.max() + T.FOREHEAD_SIDE * d, (pts[16] - c) @ e)
    mid, half = 0.5 * (left + right), 0.5 * (right - left)
    for uu in u:
        vb = np.interp(uu, bu[order], bv[order])
        rise = d * (T.FOREHEAD_MIN_RISE + (T.FOREHEAD_RISE - T.FOREHEAD_MIN_RISE) * (1 - ((uu - mid) / half) ** 2))
        hs = np.linspace(0.0, 1.2 * rise, 60)
        q = c + uu * e + (vb + hs)[:, None] * up
        a = T.forehead_alpha(q[:, 0], q[:, 1], pts, pts, f)
        assert np.all(np.diff(a) <= 1e-6) and a[0] == pytest.approx(1.0)
        t = np.clip(hs / rise, 0, 1)
        np.testing.assert_allclose(a, 1 - t * t * (3 - 2 * t), atol=1e-5)  # the smoothstep, by definition
        assert np.all(a[hs >= rise] == 0)
    # nothing beyond the span (past the temples), nothing far below the brows
    for q in (c + (right + 0.01 * d) * e, c + (left - 0.01 * d) * e, pts[30], c - (np.ptp(bv) + 3 * f) * up):
        assert T.forehead_alpha(np.array([q[0]]), np.array([q[1]]), pts, pts, f)[0] == 0.0


def test_the_blend_stays_inside_the_persons_temples():
    person = _points(scale=1.4, shift=(175.0, 100.0))
    avatar = person.copy()
    avatar[:17] = (avatar[:17] - avatar[:17].mean(0)) * 1.3 + avatar[:17].mean(0)  # the avatar's face wider
    c, e, up, _ = _face_frame(avatar)
    ys, xs = np.mgrid[0:400, 0:500].astype(np.float32)
    a = T.forehead_alpha(xs, ys, person, avatar, 4.0)
    u = (xs - c[0]) * e[0] + (ys - c[1]) * e[1]
    assert a.max() == pytest.approx(1.0)
    assert not np.any(a[u < (person[0] - c) @ e]) and not np.any(a[u > (person[16] - c) @ e])


def _brow_profile(out, pts):
    """The lightness of ``out`` on columns above the brows: (columns, rows up from the brows)."""
    c, e, up, d = _face_frame(pts)
    lab = cv2.cvtColor(out.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)[..., 0]
    bu = (pts[17:27] - c) @ e
    us = np.linspace(bu.min() + 0.05 * d, bu.max() - 0.05 * d, 25)
    bv = np.interp(us, np.sort(bu), ((pts[17:27] - c) @ up)[np.argsort(bu)])
    hs = np.arange(1, int(0.6 * d))  # from just above the avatar's brow line up
    q = c + us[:, None, None] * e + (bv[:, None, None] + hs[None, :, None]) * up
    return cv2.remap(lab, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32), cv2.INTER_LINEAR), hs, d


def test_no_straight_edge_at_the_brows(subject_models, alice_performance):
    """On a synthetic frame (the green ogre on alice): what the blend adds above the avatar's
    brow line is the avatar carried on, fading out over the forehead, ending higher in the
    middle than at the temples — a curved edge instead of the brow line's straight one."""
    rgb, pts = alice_performance[6]
    rgb = np.asarray(rgb)[..., :3]
    models = {c: subject_models["ogre"] for c in ("face", "right_eye", "left_eye", "nose", "mouth")}
    out = {}
    for on in (False, True):
        av = Avatar(subject_models["alice"], models, forehead_blend=on)
        layers = av.layers(rgb, pts)
        frame = np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
        composite_reference(frame, layers)
        out[on] = frame[..., :3]
    tp = Avatar(subject_models["alice"], models).transfer_shape(pts)["target_points"]
    off, hs, d = _brow_profile(out[False], tp)
    on, _, _ = _brow_profile(out[True], tp)
    diff = np.abs(on - off)  # what the blend changes, per column and height above the avatar's brow line
    reach = (diff > 3.0).sum(axis=1)  # how far up each column it shows
    first = diff[:, :1]
    spread = ((diff < 0.9 * first) & (diff > 0.1 * first)).sum(axis=1)  # over how many rows it fades (90 → 10 %)
    # it carries the avatar on above its brows, fades over a fifth of an eye-corner distance or more,
    # reaches further up in the middle than at the ends (a curve, not a line), and is gone at 0.6 d
    assert first.mean() > 10.0
    assert np.median(reach) > 0.2 * d and reach.max() - reach.min() > 0.15 * d, reach
    assert reach[len(reach) // 2] > max(reach[0], reach[-1])
    assert np.median(spread) > 0.2 * d, spread
    assert np.all(reach < len(hs))


def test_blend_layer_contract_and_occlusion(subject_models, alice_performance):
    rgb, pts = alice_performance[0]
    tp = Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                ("face", "right_eye", "left_eye", "nose", "mouth")}).transfer_shape(pts)["target_points"]  # fmt: skip
    tp = (tp - tp[27]) @ np.array([[np.cos(0.2), -np.sin(0.2)], [np.sin(0.2), np.cos(0.2)]]).T + tp[27]  # a tilt
    skin = np.array([90.0, 160.0, 70.0])
    m = colour.identity_matrix()
    f = T.silhouette_feather_px(tp)
    layer = T.forehead_blend_layer(pts, tp, skin, m, f)
    assert layer is not None and layer.color is m and layer.keep is None
    # one quad; every texel's alpha is forehead_alpha where the quad's affine puts the texel in the frame
    aff = cv2.getAffineTransform(layer.src[:3], layer.dst[:3])
    np.testing.assert_allclose(aff @ np.r_[layer.src[3], 1.0], layer.dst[3], atol=1e-3)  # a parallelogram
    h, w = layer.texture.shape[:2]
    np.testing.assert_array_equal(layer.src, [[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    fx = aff[0, 0] * xs + aff[0, 1] * ys + aff[0, 2]
    fy = aff[1, 0] * xs + aff[1, 1] * ys + aff[1, 2]
    a = layer.texture[..., 3] / 255.0
    np.testing.assert_allclose(a, T.forehead_alpha(fx, fy, pts, tp, f), atol=1 / 255 + 1e-6)
    assert a.max() == 1.0 and a[0].max() == 0.0 and a[-1].max() == 0.0  # the whole fade fits in the texture
    np.testing.assert_allclose(unpremultiply(layer.texture)[a > 0.5].mean(axis=0), skin, atol=1.0)
    # a texel is at most a fortieth of the eye-corner distance: the fade is resolved
    assert np.hypot(*aff[:, 0]) <= np.linalg.norm(tp[45] - tp[36]) / T.FOREHEAD_TEXELS + 1e-6

    class Covered:  # a FrameMask covering the frame left of the nose bridge
        def sample(self, x, y):
            return (np.asarray(x) < tp[27, 0]).astype(np.float32)

    keep = T.forehead_blend_layer(pts, tp, skin, None, f, occlusion=Covered()).keep
    assert keep.shape == a.shape and keep.dtype == np.uint8
    # (a tilted face: above the brows a texel is also hidden where its column's brow line is covered)
    c, e, up, d = _face_frame(tp)
    u = (fx - c[0]) * e[0] + (fy - c[1]) * e[1]
    v = (fx - c[0]) * up[0] + (fy - c[1]) * up[1]
    bu = (tp[17:27] - c) @ e
    vb = np.interp(u, np.sort(bu), ((tp[17:27] - c) @ up)[np.argsort(bu)]) - 0.5 * f
    xb = c[0] + u * e[0] + vb * up[0]
    hidden = (fx < tp[27, 0]) | ((v > vb) & (xb < tp[27, 0]))
    np.testing.assert_array_equal(keep, np.where(hidden, 0, 255))
    assert np.any(hidden & (fx >= tp[27, 0]))  # the tilt makes the two differ somewhere


def test_hair_over_the_brows_stays_in_front_on_the_forehead(subject_models, alice_performance):
    """A strand that covers the brows goes on up the forehead, where the fit's mask knows
    nothing: the blend leaves the whole strand."""
    rgb, pts = alice_performance[0]
    tp = Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                ("face", "right_eye", "left_eye", "nose", "mouth")}).transfer_shape(pts)["target_points"]  # fmt: skip
    x0 = float(tp[19, 0])
    lo_y = float(tp[17:27, 1].max())  # the mask ends at the brows: nothing above them

    class Strand:
        def sample(self, x, y):
            return ((np.abs(np.asarray(x) - x0) < 5) & (np.asarray(y) > lo_y - 20)).astype(np.float32)

    layer = T.forehead_blend_layer(pts, tp, np.array([90.0, 160.0, 70.0]), None, 4.0, occlusion=Strand())
    frame = np.zeros((rgb.shape[0], rgb.shape[1], 4), np.uint8)
    frame[..., 3] = 255
    composite_reference(frame, [layer])
    column = frame[: int(lo_y), int(round(x0)) - 2 : int(round(x0)) + 3, :3]
    assert column.max() <= 2, column.max()  # nothing drawn on the strand, above the brows included
    assert frame[: int(lo_y), int(round(x0)) + 12, 1].max() > 100  # beside it the blend is drawn


def test_the_forehead_band_leaves_what_covers_the_brows(subject_models, alice_performance):
    """The source's forehead band (drawn above the avatar's brows) is not drawn over an occluder
    that covers the brows, above them included; elsewhere it is."""
    rgb, pts = alice_performance[0]
    rgb = np.asarray(rgb)[..., :3]
    tp = Avatar(subject_models["alice"], {c: subject_models["ogre"] for c in
                ("face", "right_eye", "left_eye", "nose", "mouth")}).transfer_shape(pts)["target_points"]  # fmt: skip
    x0, top = float(pts[19, 0]), float(pts[19, 1]) - 2.0  # a strand over the brow at 19 and down, not above

    class Strand:
        def sample(self, x, y):
            return ((np.abs(np.asarray(x) - x0) < 6) & (np.asarray(y) > top)).astype(np.float32)

    plain = T.forehead_layer(rgb, pts, tp)
    layer = T.forehead_layer(rgb, pts, tp, occlusion=Strand())
    assert plain.keep is None and layer.keep.shape == layer.texture.shape[:2]
    drawn = {}
    for k, ly in (("plain", plain), ("kept", layer)):
        frame = np.zeros(rgb.shape[:2] + (4,), np.uint8)
        frame[..., 3] = 255
        composite_reference(frame, [ly])
        drawn[k] = frame[..., :3].max(axis=2) > 0
    # drawn: in the strand's columns of the frame, next to nothing; above the brows included
    xi = int(round(x0))
    strand = np.s_[:, xi - 2 : xi + 3]
    assert drawn["plain"][strand].sum() > 20
    # (the band's texture is looked up through its source mesh, which may fold where the source's
    # brows sit higher than the avatar's: a texel there serves two frame pixels, so a few remain)
    assert drawn["kept"][strand].sum() <= 0.25 * drawn["plain"][strand].sum()
    far = np.s_[:, xi + 20 : xi + 30]
    assert drawn["kept"][far].sum() >= 0.9 * drawn["plain"][far].sum() > 0  # beside the strand: drawn
