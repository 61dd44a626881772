"""Transfer (Eq. 9–15), hybrid composition, colour and seams on synthetic subjects."""

import json
from functools import lru_cache

import cv2
import numpy as np
import pytest
from scipy import ndimage

from pyengine.aam.landmarks import COMPONENTS, INNER_COMPONENTS, canonical_template, folded_triangles
from pyengine.aam.model import ComponentModel, component_triangles, pca, save_model
from pyengine.aam.warp import rasterize
from pyengine.avatar import colour
from pyengine.avatar.spec import load_avatar_models, parse_avatar_spec, resolve_subject
from pyengine.avatar.transfer import (
    Avatar,
    component_shape_params,
    component_transfer,
    grid_image,
    scaling_factor,
    unfold,
)
from pyengine.errors import AvatarSpecError
from pyengine.tools import synth

SUBJECTS = ("alice", "ogre", "joker")


@pytest.fixture(scope="module")
def models(subject_models):
    return {name: subject_models[name] for name in SUBJECTS}  # (shared: read-only)


@pytest.fixture(scope="module")
def subject_dir(models, tmp_path_factory):
    d = tmp_path_factory.mktemp("subjects")
    for name, m in models.items():
        save_model(m, d / f"{name}.npz")
    return d


@pytest.fixture(scope="module")
def frames(alice_performance):
    return alice_performance[0:24:6]


# ----------------------------------------------------------------- specs


def test_parse_avatar_spec():
    p = parse_avatar_spec("face=ogre,mouth=goblin,nose=ogre,eyes=joker")
    assert p == {"right_eye": "joker", "left_eye": "joker", "nose": "ogre", "mouth": "goblin", "face": "ogre"}
    assert parse_avatar_spec("ogre") == dict.fromkeys(p, "ogre")
    assert parse_avatar_spec(" face = ogre , mouth=joker ")["nose"] == "ogre"  # unnamed parts follow the face
    assert parse_avatar_spec("mouth=joker")["face"] == "source"
    with pytest.raises(AvatarSpecError, match="unknown component 'ears'.*right_eye, left_eye, nose, mouth, face, eyes"):
        parse_avatar_spec("face=ogre,ears=goblin")
    with pytest.raises(AvatarSpecError, match="given twice"):
        parse_avatar_spec("eyes=joker,left_eye=ogre")
    with pytest.raises(AvatarSpecError, match="names no subject"):
        parse_avatar_spec("face=")


def test_subject_names_resolve(subject_dir, models):
    assert resolve_subject("ogre", subject_dir) == subject_dir / "ogre.npz"
    assert resolve_subject(str(subject_dir / "joker.npz"), None) == subject_dir / "joker.npz"
    with pytest.raises(AvatarSpecError, match="unknown subject 'shrek'.*subjects: alice, joker, ogre"):
        resolve_subject("shrek", subject_dir)
    got = load_avatar_models("face=ogre,eyes=joker,mouth=source", subject_dir, source=models["alice"])
    assert got["mouth"] is models["alice"] and got["face"].name == "ogre" and got["left_eye"].name == "joker"
    assert got["nose"] is got["face"]  # one subject is loaded once


# ------------------------------------------------------------ Eq. 9, 12–15


def test_scaling_factor_is_target_over_source():
    x = np.array([[1.0, 0], [0, 2], [-1, 0], [0, -2]])  # distances to the centroid 1, 2, 1, 2
    y = np.array([[3.0, 0], [0, 2], [-3, 0], [0, -2]]) + 5.0  # 3, 2, 3, 2
    # hand-computed: mean(3/1, 2/2, 3/1, 2/2) = 2 (the printed, inverted formula would give 2/3)
    assert scaling_factor(x, y) == pytest.approx(2.0)
    assert scaling_factor(y, x) == pytest.approx(0.5 * (1 / 3 + 1))
    # a landmark sitting on the source centroid is left out rather than dividing by ~0
    x2 = np.vstack([x, [[0.0, 0.0]]])
    y2 = np.vstack([y, [[5.0, 5.0]]])
    assert scaling_factor(x2, y2) == pytest.approx(2.0)


def test_self_transfer_reproduces_parameters(models, frames):
    m = models["alice"]
    rng = np.random.default_rng(0)
    for c in ("mouth", "face", "right_eye"):
        cm = m.components[c]
        pair = component_transfer(cm, cm)
        assert pair.alpha == pytest.approx(1.0)
        p = rng.normal(size=cm.shape_basis.shape[1])
        lam = rng.normal(size=cm.texture_basis.shape[1])
        np.testing.assert_allclose(pair.shape_params(p), p, atol=1e-9)
        np.testing.assert_allclose(pair.texture_params(lam), lam, atol=1e-9)
    assert component_transfer(m.components["nose"], m.components["nose"]) is component_transfer(
        m.components["nose"], m.components["nose"]
    )  # precomputed once per (source, target, component)
    av = Avatar(m, dict.fromkeys(("right_eye", "left_eye", "nose", "mouth", "face"), m))
    for f, pts in frames:
        ft = av.analyse(f, pts, colour_method="none")
        for c in ft.shape_params:
            np.testing.assert_allclose(ft.target_shape_params[c], ft.shape_params[c], atol=1e-9)
        # person to itself: the reconstructed landmarks, back in the frame, sit on the source's (up to the model)
        err = np.linalg.norm(ft.target_points - pts, axis=1).mean()
        assert err < 0.03 * np.linalg.norm(pts[36] - pts[45])


def _mouth_model(shapes: np.ndarray) -> ComponentModel:
    idx = np.asarray(COMPONENTS["mouth"])
    mean, basis, sd, _ = pca(shapes[:, idx].reshape(len(shapes), -1), 0.999)
    n = 4
    return ComponentModel(
        name="mouth",
        indices=idx,
        mean_shape=mean.reshape(-1, 2),
        shape_basis=basis,
        shape_sd=sd,
        pixel_index=np.arange(n),
        mean_texture=np.zeros((n, 3)),
        texture_basis=np.eye(3 * n)[:, :2],
        texture_sd=np.ones(2),
    )


@pytest.mark.parametrize("factor", [2.0, 0.5])
def test_larger_target_mouth_moves_more(factor):
    """Fig. 10: a target mouth ``factor`` times the source's opens ``factor`` times as far."""
    g = synth.Geometry()
    exprs = [synth.Expression(mouth_open=o, smile=s) for o in (0.0, 0.3, 0.6, 0.9) for s in (0.0, 0.5)]
    src = np.stack([synth.face_shape(g, e) * 100 for e in exprs])
    idx = list(COMPONENTS["mouth"])
    centre = src[:, idx].mean(axis=(0, 1))
    tgt = src.copy()
    tgt[:, idx] = (src[:, idx] - centre) * factor + centre + [7.0, -3.0]  # bigger (or smaller) and elsewhere
    ms, mt = _mouth_model(src), _mouth_model(tgt)
    pair = component_transfer(ms, mt)
    assert pair.alpha == pytest.approx(factor, rel=1e-9)
    probe = synth.face_shape(g, synth.Expression(mouth_open=0.75, smile=0.2)) * 100
    out = pair.shape(component_shape_params(ms, probe))

    def opening(m):  # inner-lip gap, points 62 and 66 (indices 14 and 18 of the mouth)
        return np.linalg.norm(m[18] - m[14])

    src_motion = opening(probe[idx]) - opening(ms.mean_shape)
    tgt_motion = opening(out) - opening(mt.mean_shape)
    assert src_motion > 5.0
    assert tgt_motion == pytest.approx(factor * src_motion, rel=1e-6)


# ------------------------------------------------------------------ hybrid


def test_hybrid_placement_and_fold_free(models, frames):
    av = Avatar(models["alice"], {"face": models["ogre"], "right_eye": models["joker"], "left_eye": models["joker"],
                                  "nose": models["ogre"], "mouth": models["alice"]})
    neutral = av.layout.neutral
    face_mean = models["ogre"].components["face"].mean_shape
    for c in INNER_COMPONENTS:  # each component's centroid sits where it sits in the bare-face subject's face
        idx = list(COMPONENTS[c])
        np.testing.assert_allclose(neutral[idx].mean(axis=0), face_mean[idx].mean(axis=0), atol=1e-6)
        own = av.models[c].components[c].mean_shape
        np.testing.assert_allclose(neutral[idx] - neutral[idx].mean(0), own - own.mean(0), atol=1e-6)
    tris = canonical_template().triangles
    for f, pts in frames:
        ft = av.analyse(f, pts, colour_method="none")
        assert not folded_triangles(ft.target_aligned, tris).any()
        assert not folded_triangles(ft.target_points, tris).any()


def test_unfold_scales_back_only_what_folds():
    t = canonical_template()
    base = t.points.copy()
    target = base.copy()
    mouth = list(COMPONENTS["mouth"])
    c = base[mouth].mean(axis=0)
    target[mouth] = (base[mouth] - c) * 3.0 + c  # a mouth far too wide: it crosses the jaw
    target[list(COMPONENTS["nose"])] += [0.0, -2.0]  # a harmless nose move
    assert folded_triangles(target).any()
    out = unfold(base, target)
    assert not folded_triangles(out).any()
    np.testing.assert_allclose(out[list(COMPONENTS["nose"])], target[list(COMPONENTS["nose"])])
    assert 1.0 < np.ptp(out[mouth][:, 0]) / np.ptp(base[mouth][:, 0]) < 3.0


def test_pose_follows_the_source(models, frames):
    av = Avatar(models["alice"], dict.fromkeys(("right_eye", "left_eye", "nose", "mouth", "face"), models["ogre"]))
    f, pts = frames[1]
    a = np.deg2rad(12.0)
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * 0.8
    moved = pts @ r.T + [30.0, -10.0]
    s0 = av.transfer_shape(pts)
    s1 = av.transfer_shape(moved)
    np.testing.assert_allclose(s1["target_aligned"], s0["target_aligned"], atol=1e-6)
    np.testing.assert_allclose(s1["target_points"], s0["target_points"] @ r.T + [30.0, -10.0], atol=1e-6)


@lru_cache(maxsize=8)
def _grid_barycentrics(component: str, pixel_index: bytes):
    """For each canonical-grid pixel of a component's texture: a triangle of
    the component's mesh that holds it (the most inside one) and its
    barycentric coordinates there, from the template points by plain numpy
    (the piecewise-affine map agrees on shared edges, so any holding triangle will do)."""
    t = canonical_template()
    pix = np.frombuffer(pixel_index, dtype=np.int64)
    tris = component_triangles(t, component)
    xy = np.stack([pix % t.grid_shape[1], pix // t.grid_shape[1]], axis=1).astype(np.float64)
    a, b, c = (t.points[tris[:, k]] for k in range(3))
    v0, v1 = b - a, c - a
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    d = xy[:, None, :] - a[None]
    l1 = (d[..., 0] * v1[:, 1] - d[..., 1] * v1[:, 0]) / den
    l2 = (v0[:, 0] * d[..., 1] - v0[:, 1] * d[..., 0]) / den
    lam = np.stack([1 - l1 - l2, l1, l2], axis=-1)  # (P, T, 3)
    best = np.argmax(lam.min(axis=-1), axis=1)
    bary = lam[np.arange(len(pix)), best]
    assert bary.min() > -1e-9  # every pixel lies in (or on) a triangle
    return tris[best], bary


def _on_shape(points, component, pixel_index):
    """Where each of those grid pixels lands when the template mesh is put on ``points`` (68, 2)."""
    tri, bary = _grid_barycentrics(component, np.asarray(pixel_index, dtype=np.int64).tobytes())
    return np.einsum("pk,pkd->pd", bary, np.asarray(points, dtype=np.float64)[tri])


def _bilinear(img, xy):
    return np.stack(
        [ndimage.map_coordinates(img[..., k].astype(np.float64), [xy[:, 1], xy[:, 0]], order=1, mode="nearest")
         for k in range(3)], axis=1,
    )  # fmt: skip


def _chromaticity(rgb):
    m = np.median(np.asarray(rgb, dtype=np.float64).reshape(-1, 3), axis=0)
    return m / m.sum()


def test_clone_and_reshape_textures(models, frames):
    """Eq. 12–15 and the two modes, against the equations computed here from
    the models' matrices, textures sampled here from the frame, and the
    synthetic subjects' own skin colours."""
    src, ogre = models["alice"], models["ogre"]
    av = Avatar(src, dict.fromkeys(("right_eye", "left_eye", "nose", "mouth", "face"), ogre))
    f, pts = frames[0]
    clone = av.analyse(f, pts, mode="clone", colour_method="none")
    reshape = av.analyse(f, pts, mode="reshape", colour_method="none")
    np.testing.assert_allclose(reshape.target_points, clone.target_points)  # the shape does not depend on the mode
    # the similarity taking the frame's landmarks onto the source's mean shape (least squares, x' = [a -b; b a] x + t)
    x, y = pts[:, 0], pts[:, 1]
    g = np.zeros((136, 4))
    g[0::2] = np.stack([x, -y, np.ones(68), np.zeros(68)], axis=1)
    g[1::2] = np.stack([y, x, np.zeros(68), np.ones(68)], axis=1)
    a, b, tx, ty = np.linalg.lstsq(g, src.mean_shape.ravel(), rcond=None)[0]
    aligned = pts @ np.array([[a, -b], [b, a]]).T + [tx, ty]
    for c in clone.textures:
        ci, co = src.components[c], ogre.components[c]
        idx = list(COMPONENTS[c])
        # Eq. 12: p_O = α (S_Oᵀ S_I) p_I, p_I = S_Iᵀ (s_I − s̄_I) (α: Eq. 9, test_scaling_factor_is_target_over_source)
        p_i = ci.shape_basis.T @ (aligned[idx] - ci.mean_shape).ravel()
        p_o = scaling_factor(ci.mean_shape, co.mean_shape) * (co.shape_basis.T @ (ci.shape_basis @ p_i))
        np.testing.assert_allclose(clone.shape_params[c], p_i, atol=1e-6 * max(1.0, np.abs(p_i).max()))
        np.testing.assert_allclose(clone.target_shape_params[c], p_o, atol=1e-6 * max(1.0, np.abs(p_o).max()))
        # the source's texture: each grid pixel sampled (bilinear) where the template mesh on the landmarks puts it
        a_i = _bilinear(f, _on_shape(pts, c, ci.pixel_index))
        # reshape: that texture itself (measured: within 0.002 grey levels)
        d = np.abs(reshape.textures[c] - a_i)
        assert d.mean() < 0.05 and d.max() < 1.0, (c, d.mean(), d.max())
        # clone, Eq. 14–15: λ_I = A_Iᵀ (a_I − ā_I), λ_O = (A_Oᵀ A_I) λ_I, a_O = ā_O + A_O λ_O (in 0..255)
        lam_i = ci.texture_basis.T @ (a_i - ci.mean_texture).ravel()
        # (the fast path probes the large bare face on a checkerboard of its pixels; measured within 2.3)
        assert np.all(np.abs(clone.texture_params[c] - lam_i) <= 0.02 * ci.texture_sd + 1.0), c
        lam_o = co.texture_basis.T @ (ci.texture_basis @ clone.texture_params[c])
        a_o = np.clip(co.mean_texture + (co.texture_basis @ lam_o).reshape(-1, 3), 0.0, 255.0)
        np.testing.assert_allclose(clone.textures[c], a_o, atol=1e-6)
        lam_o = co.texture_basis.T @ (ci.texture_basis @ lam_i)
        a_o = np.clip(co.mean_texture + (co.texture_basis @ lam_o).reshape(-1, 3), 0.0, 255.0)
        assert np.abs(clone.textures[c] - a_o).max() < 1.0, c  # measured 0.03
    # ground truth: on the bare-face skin, clone mode shows the ogre's skin colour, reshape mode alice's own
    skin = colour.template_masks().skin.ravel()[src.components["face"].pixel_index]
    assert skin.sum() > 10000
    subjects = {n: np.asarray(s.appearance.skin) / sum(s.appearance.skin) for n, s in synth.SUBJECTS.items()}
    for ft, name in ((clone, "ogre"), (reshape, "alice")):
        got = _chromaticity(ft.textures["face"][skin])
        np.testing.assert_allclose(got, subjects[name], atol=0.03)  # measured 0.005 (ogre), 0.015 (alice)
        assert min(subjects, key=lambda n: np.linalg.norm(subjects[n] - got)) == name
    # drawn: each mode's texture on the target shape; in reshape mode that is the source's texture there
    # (where the bare face is opaque: inside its silhouette feather, colour.FACE_FEATHER)
    from pyengine.avatar.transfer import _grid

    skin &= _grid().alpha["face"].ravel()[src.components["face"].pixel_index] >= 1.0
    assert skin.sum() > 10000
    pix = src.components["face"].pixel_index[skin]
    a_src = _bilinear(f, _on_shape(pts, "face", pix))
    for mode, ft in (("clone", clone), ("reshape", reshape)):
        out = av.render(f, pts, mode=mode, colour_method="none")
        drawn = _bilinear(out, _on_shape(ft.target_points, "face", pix))  # (resampled twice: not exact)
        d = np.abs(drawn - ft.textures["face"][skin])
        assert d.mean() < 2.0 and np.percentile(d, 95) < 5.0, (mode, d.mean())  # measured 0.7-0.8, 1.7-2.3
        if mode == "reshape":
            assert np.abs(drawn - a_src).mean() < 2.0
        else:
            assert np.abs(drawn - a_src).mean() > 30  # the ogre's skin, not alice's
    assert [lay.triangles.shape[0] for lay in clone.layers][-1] == 14  # the openings: 6 mouth + 2 × 4 eyes


def test_missing_textures_come_from_the_source_frame(models, frames):
    av = Avatar(models["alice"], dict.fromkeys(("right_eye", "left_eye", "nose", "mouth", "face"), models["joker"]))
    f, pts = max(frames, key=lambda fp: np.linalg.norm(fp[1][66] - fp[1][62]))  # the widest-open mouth
    f = f.copy()
    inner = np.round(pts[60:68]).astype(np.int32)
    cv2.fillPoly(f, [inner], (0, 0, 255))
    ft = av.analyse(f, pts)
    out = av.render(f, pts)
    hole = rasterize(ft.target_points, canonical_template().hole_triangles["mouth"], f.shape[:2]).mask()
    core = cv2.erode(hole.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert core.sum() > 20
    assert np.all(out[core, 2] > 200) and np.all(out[core, 0] < 60)


# ------------------------------------------------------- colour and seams


def _lab(rgb):
    return cv2.cvtColor(rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def _seam_measures(av, frames, **kw):
    """Mean gradient magnitude (Lab) on the 3-px band across each foreign
    component's outline, and the ΔE (CIE76) between the component and the
    bare-face skin around it, over the frames."""
    grads, des = [], []
    tris = canonical_template().component_triangles
    k3, k5, k9 = (np.ones((k, k), np.uint8) for k in (3, 5, 9))
    for f, pts in frames:
        ft = av.analyse(f, pts, **kw)
        out = av.render(f, pts, **kw)
        lab = _lab(out)
        gx = cv2.Sobel(lab, cv2.CV_32F, 1, 0, ksize=3) / 8
        gy = cv2.Sobel(lab, cv2.CV_32F, 0, 1, ksize=3) / 8
        mag = np.sqrt((gx**2 + gy**2).sum(axis=-1))
        for c in INNER_COMPONENTS:
            if av.models[c] is av.models["face"]:
                continue
            m = rasterize(ft.target_points, tris[c], f.shape[:2]).mask().astype(np.uint8)
            band = (cv2.dilate(m, k3) > 0) & ~(cv2.erode(m, k3) > 0)
            grads.append(mag[band].mean())
            inside = cv2.erode(m, k5) > 0
            ring = (cv2.dilate(m, k9) > 0) & ~(cv2.dilate(m, k3) > 0)
            des.append(np.linalg.norm(lab[inside].mean(axis=0) - lab[ring].mean(axis=0)))
    return float(np.mean(grads)), float(np.mean(des))


@pytest.fixture(scope="module")
def hybrid(models):
    return Avatar(models["alice"], {"face": models["ogre"], "right_eye": models["joker"], "left_eye": models["joker"],
                                    "nose": models["joker"], "mouth": models["alice"]})


def test_blending_softens_component_boundaries(hybrid, frames):
    hard, _ = _seam_measures(hybrid, frames, colour_method="none", blend=False)
    soft, _ = _seam_measures(hybrid, frames, colour_method="none", blend=True)
    print(f"boundary gradient: {hard:.2f} without blending, {soft:.2f} with Eq. 17 masks")
    assert soft < 0.75 * hard


@pytest.mark.parametrize("method", ["pca", "mk"])
def test_colour_correction_brings_components_to_the_skin(hybrid, frames, method):
    _, before = _seam_measures(hybrid, frames, colour_method="none")
    _, after = _seam_measures(hybrid, frames, colour_method=method)
    print(f"ΔE component vs bare-face skin: {before:.1f} without, {after:.1f} with {method}")
    assert after < 0.6 * before


def test_colour_matrices_go_to_the_foreign_components_only(models, frames):
    # --color-face avatar: the paper's Eq. 16 alone (the bare face keeps its own colours)
    hybrid = Avatar(models["alice"], {"face": models["ogre"], "right_eye": models["joker"],
                                      "left_eye": models["joker"], "nose": models["joker"], "mouth": models["alice"]},
                    color_face="avatar")  # fmt: skip
    f, pts = frames[0]
    ft = hybrid.analyse(f, pts, colour_method="pca")
    assert ft.colour_matrices["face"] is None and ft.colour_matrices["mouth"] is not None  # alice's mouth is foreign
    assert sum(lay.color is not None for lay in ft.layers) == 4  # both eyes, nose, mouth
    # after Eq. 16 the joker nose's (dominant) colour at its border is the ogre skin's; its spread
    # is the skin's except where the gain limit holds it back
    g = colour.template_masks()
    skin = colour.robust_distribution(grid_image(ft.textures["face"], "face")[g.skin])
    pix = np.asarray(hybrid.models["nose"].components["nose"].pixel_index)
    w = g.w_c.reshape(-1)[pix] * g.borders["nose"].reshape(-1)[pix]
    before = colour.robust_distribution(ft.textures["nose"], weights=w)
    after = colour.robust_distribution(colour.apply(ft.colour_matrices["nose"], ft.textures["nose"]), weights=w)
    np.testing.assert_allclose(after.mean, skin.mean, atol=0.5)  # (the skin estimate subsamples its pixels)
    assert np.linalg.norm(before.mean - skin.mean) > 30  # joker's white nose on the green ogre
    unclamped = colour.pca_matrix(before, skin, max_gain=None)
    if np.linalg.svd(unclamped[:, :3], compute_uv=False).max() <= 3.0:
        np.testing.assert_allclose(after.cov, skin.cov, atol=0.02 * np.abs(skin.cov).max())


def test_user_reference_colours_the_face_too(models, frames):
    ref = colour.ColourDistribution(np.array([200.0, 60.0, 60.0]), np.diag([40.0, 20.0, 20.0]))
    av = Avatar(models["alice"], dict.fromkeys(("right_eye", "left_eye", "nose", "mouth", "face"), models["ogre"]),
                reference=ref)
    f, pts = frames[0]
    ft = av.analyse(f, pts, colour_method="mk")
    assert ft.colour_matrices["face"] is not None and ft.colour_matrices["nose"] is ft.colour_matrices["face"]
    out = av.render(f, pts, colour_method="mk")
    m = rasterize(ft.target_points, canonical_template().triangles, f.shape[:2]).mask()
    core = cv2.erode(m.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    r, g, _ = out[core].astype(float).mean(axis=0)
    assert r > g + 60  # the green ogre turned red


# ------------------------------------------------------------------- sheet


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    d = tmp_path_factory.mktemp("video")
    synth.write_performance(d / "performance.mp4", d / "performance.jsonl", "alice", n_frames=8, audio=False)
    return d / "performance.mp4"


def test_sheet_command(subject_dir, video, tmp_path, capsys):
    from pyengine.tools.cli import main
    from pyengine.tools.sheet import read_landmarks_jsonl

    out = tmp_path / "sheet.png"
    rc = main([
        "sheet", "--source", str(subject_dir / "alice.npz"), "--video", str(video),
        "--avatars", "ogre", "face=ogre,eyes=joker,mouth=alice", "--frames", "3", "--cell-height", "64",
        "-o", str(out), "--quiet",
    ])
    assert rc == 0
    img = cv2.imread(str(out))
    rows = 1 + 3 + 4  # source; ogre: reshape, clone, clone + colour (the face in the person's light); the hybrid: also
    # clone + colour with the face as trained
    assert img.shape[0] == rows * 64 + (rows - 1) * 4
    # the avatar rows differ from the source row (something was drawn), the clone differs from the reshape
    cell = lambda r: img[r * 68 : r * 68 + 64, 214:].astype(float)  # noqa: E731
    assert np.abs(cell(1) - cell(0)).mean() > 1 and np.abs(cell(2) - cell(1)).mean() > 3

    rc = main(["sheet", "--source", str(subject_dir / "alice.npz"), "--video", str(video),
               "--avatars", "face=shrek", "-o", str(out)])
    assert rc == AvatarSpecError.exit_code
    assert "unknown subject 'shrek'" in capsys.readouterr().err
    # landmarks as `pyengine track` writes them (null on lost frames) are read, the lost frames skipped
    marks = tmp_path / "track.jsonl"
    lines = (video.parent / "performance.jsonl").read_text().splitlines()
    recs = [json.loads(ln) for ln in lines]
    for r in recs[::2]:
        r["pts"], r["tracked"] = None, False
    marks.write_text("".join(json.dumps(r) + "\n" for r in recs))
    bare = tmp_path / "bare.mp4"
    bare.write_bytes(video.read_bytes())
    rc = main(["sheet", "--source", str(subject_dir / "alice.npz"), "--video", str(bare), "--landmarks", str(marks),
               "--avatars", "ogre", "--frames", "8", "--cell-height", "32", "-o", str(out), "--quiet"])
    assert rc == 0 and len(read_landmarks_jsonl(marks)) == 4
    white = np.all(cv2.imread(str(out))[:, 210:] == 255, axis=(0, 2))
    assert np.count_nonzero(np.diff(white.astype(int)) == -1) == 4  # the 4 frames left make 4 columns


def test_local_skin_reference(models, frames):
    parts = {"face": models["ogre"], "right_eye": models["ogre"], "left_eye": models["ogre"],
             "nose": models["joker"], "mouth": models["ogre"]}
    f, pts = frames[0]
    local = Avatar(models["alice"], parts, skin="local", color_face="avatar").analyse(f, pts)
    glob = Avatar(models["alice"], parts, color_face="avatar").analyse(f, pts)
    g = colour.template_masks()
    assert g.skin_rings["nose"].sum() > 500 and not np.any(g.skin_rings["nose"] & ~g.skin)
    ring = colour.robust_distribution(grid_image(local.textures["face"], "face")[g.skin_rings["nose"]])
    pix = np.asarray(parts["nose"].components["nose"].pixel_index)
    w = g.w_c.reshape(-1)[pix] * g.borders["nose"].reshape(-1)[pix]  # the nose's border meets the ring
    after = colour.robust_distribution(colour.apply(local.colour_matrices["nose"], local.textures["nose"]), weights=w)
    np.testing.assert_allclose(after.mean, ring.mean, atol=0.5)
    assert not np.allclose(local.colour_matrices["nose"], glob.colour_matrices["nose"])
    with pytest.raises(ValueError, match="local"):
        Avatar(models["alice"], parts, skin="nearby")
