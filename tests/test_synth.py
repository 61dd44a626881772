"""The synthetic subjects: geometry, exact ground truth, textures, Haar
detectability, training sets, performance videos and ``pyengine demo-data``."""

from __future__ import annotations

import dataclasses
import itertools
import json

import cv2
import numpy as np
import pytest

from pyengine.aam.landmarks import canonical_template, folded_triangles, read_pts
from pyengine.tools import synth
from pyengine.tools.cli import main
from pyengine.tools.synth import (
    NEUTRAL,
    SUBJECTS,
    Expression,
    Geometry,
    Pose,
    face_shape,
    posed_shape,
    render,
    similarity,
    training_set,
)

CASCADE = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")


def _lum(rgb):
    return rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def _patch_mean(img, xy, r=3):
    x, y = int(round(xy[0])), int(round(xy[1]))
    return img[y - r : y + r + 1, x - r : x + r + 1].reshape(-1, img.shape[-1] if img.ndim == 3 else 1).mean(0)


def _poly_pixels(img, poly, erode=1):
    m = np.zeros(img.shape[:2], np.uint8)
    cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 1)
    if erode:
        m = cv2.erode(m, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8))
    return img[m.astype(bool)]


def _ratios(g: Geometry):
    p = face_shape(g, NEUTRAL)
    jaw = p[16, 0] - p[0, 0]
    return np.array(
        [
            (p[54, 0] - p[48, 0]) / jaw,  # mouth width
            (p[39, 0] - p[36, 0]) / jaw,  # eye width
            (p[41, 1] - p[37, 1]) / jaw,  # eye height
            (p[35, 0] - p[31, 0]) / jaw,  # nose width
            (p[33, 1] - p[27, 1]) / jaw,  # nose length
            (p[8, 1] - p[27, 1]) / jaw,  # face length
        ]
    )


def _face_box_iou(det, pts):
    x, y, w, h = det
    x0, y0 = pts.min(0)
    x1, y1 = pts.max(0)
    ix = max(0.0, min(x + w, x1) - max(x, x0))
    iy = max(0.0, min(y + h, y1) - max(y, y0))
    inter = ix * iy
    return inter / (w * h + (x1 - x0) * (y1 - y0) - inter)


def _detected(rgb, pts):
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    dets = CASCADE.detectMultiScale(grey, scaleFactor=1.1, minNeighbors=4, minSize=(80, 80))
    return any(_face_box_iou(d, pts) > 0.3 for d in dets)


# ------------------------------------------------------------------ subjects


def test_registry_has_distinct_subjects():
    assert len(SUBJECTS) >= 6
    for name in ("ogre", "goblin", "joker"):
        assert name in SUBJECTS
    kinds = {s.kind for s in SUBJECTS.values()}
    assert kinds == {"human", "avatar"}
    for name, s in SUBJECTS.items():
        assert s.name == name
        with pytest.raises(dataclasses.FrozenInstanceError):
            s.name = "x"  # type: ignore[misc]
    ratios = {n: _ratios(s.geometry) for n, s in SUBJECTS.items()}
    for a, b in itertools.combinations(SUBJECTS, 2):
        rel = np.abs(ratios[a] - ratios[b]) / np.minimum(ratios[a], ratios[b])
        assert rel.max() > 0.15, (a, b, rel)
        ca, cb = (np.asarray(SUBJECTS[n].appearance.skin) for n in (a, b))
        assert np.linalg.norm(ca - cb) > 0.08, (a, b)
    # the avatars are caricatures: the joker's mouth and the elf's eyes stand out
    mouth = {n: r[0] for n, r in ratios.items()}
    eyes = {n: r[1] * r[2] for n, r in ratios.items()}
    assert mouth["joker"] > 1.4 * mouth["alice"] and mouth["goblin"] > 1.4 * mouth["alice"]
    assert eyes["elf"] > 1.5 * eyes["alice"] and eyes["joker"] < 0.6 * eyes["alice"]
    nose = {n: r[3] for n, r in ratios.items()}
    assert nose["ogre"] > 1.5 * nose["alice"]
    with pytest.raises(KeyError, match="unknown subject"):
        synth.get_subject("nobody")


def test_default_geometry_is_the_canonical_template():
    t = canonical_template()
    p = face_shape(Geometry(), NEUTRAL) * 128.0
    p -= p.min(axis=0) - 8.0
    assert np.abs(p - t.points).max() < 1e-3


@pytest.mark.parametrize("name", list(SUBJECTS))
def test_meshes_never_fold(name):
    g = SUBJECTS[name].geometry
    extremes = [
        Expression(**dict(zip(("mouth_open", "smile", "brows", "eyes_closed", "pucker"), v)))
        for v in itertools.product((0, 1), (0, 1), (-1, 1), (0, 1), (0, 1))
    ]
    for e in list(synth.TRAINING_EXPRESSIONS) + extremes:
        assert not folded_triangles(face_shape(g, e)).any(), (name, e)
    for e, p in synth.performance_script(150, seed=3):
        assert not folded_triangles(posed_shape(name, e, p)).any()


# -------------------------------------------------------------- ground truth


def test_pts_are_the_similarity_of_the_face_shape():
    s = SUBJECTS["goblin"]
    e = Expression(smile=0.7, mouth_open=0.4, brows=0.3)
    pose = Pose(angle=7.0, scale=1.05, tx=12.0, ty=-9.0)
    rgb, pts = render(s, e, pose)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert pts.shape == (68, 2) and pts.dtype == np.float64
    sc, ang, tx, ty = pose.similarity_params((480, 640))
    assert sc == pytest.approx(synth.FACE_PX * 1.05) and ang == 7.0
    np.testing.assert_allclose(pts, similarity(face_shape(s.geometry, e), sc, ang, tx, ty), atol=1e-12)
    # default pose: ~220 px jaw width, face centred
    _, p0 = render("alice", seed=1)
    width = p0[16, 0] - p0[0, 0]
    assert 190 < width < 230
    assert abs(p0[:, 0].mean() - 319.5) < 2 and 160 < p0[:, 1].mean() < 300
    # smaller frames scale the landmarks with the pixel-centre convention
    _, ps = render("alice", size=(240, 320), seed=1)
    np.testing.assert_allclose(ps, (p0 + 0.5) * 0.5 - 0.5, atol=1e-9)
    # yaw compresses one side; posed_shape is what render returns
    _, py = render("alice", pose=Pose(yaw=0.1))
    np.testing.assert_allclose(py, posed_shape("alice", NEUTRAL, Pose(yaw=0.1)))
    assert (py[16, 0] - py[27, 0]) < 0.9 * (py[27, 0] - py[0, 0])


def test_rendering_moves_exactly_with_the_landmarks():
    """An integer shift of the pose shifts every face pixel by exactly that much."""
    bg = np.full((480, 640, 3), 0.5, np.float32)
    kw = dict(noise=0.0, background=bg)
    e = Expression(mouth_open=0.6, smile=0.3)
    a, pa = render("ogre", e, Pose(), **kw)
    b, pb = render("ogre", e, Pose(tx=9.0, ty=-5.0), **kw)
    np.testing.assert_allclose(pb - pa, np.broadcast_to([9.0, -5.0], pa.shape), atol=1e-9)
    x0, y0 = np.floor(pa.min(0)).astype(int) - 30
    x1, y1 = np.ceil(pa.max(0)).astype(int) + 30
    diff = np.abs(b[y0 - 5 : y1 - 5, x0 + 9 : x1 + 9].astype(int) - a[y0:y1, x0:x1].astype(int))
    assert diff.max() <= 1


@pytest.mark.parametrize("name", list(SUBJECTS))
def test_holes_show_eyes_and_mouth_and_brows_are_dark(name):
    s = SUBJECTS[name]
    rgb, pts = render(s, Expression(mouth_open=1.0), noise=0.0)
    lum = _lum(rgb)
    cheek = _patch_mean(lum[..., None], 0.4 * pts[2] + 0.3 * pts[31] + 0.3 * pts[41], 4)[0]
    for ids in (range(36, 42), range(42, 48)):
        eye = _poly_pixels(lum, pts[list(ids)])
        assert len(eye) > 30
        assert eye.min() < 0.35 * cheek, name  # the pupil / iris
        assert eye.std() > 20, name  # sclera + iris, not a flat skin patch
    mouth = _poly_pixels(lum, pts[60:68])
    assert len(mouth) > 200
    assert np.median(mouth) < 0.6 * cheek, name  # a dark cavity ...
    assert mouth.max() > 0.8 * cheek, name  # ... with teeth in it
    g = s.geometry
    sc = synth.FACE_PX
    for ids in (range(17, 22), range(22, 27)):
        brow = np.median([_patch_mean(lum[..., None], pts[i] + (0, 0.3 * s.appearance.brow_thick * sc), 1)[0]
                          for i in list(ids)[1:4]])
        forehead = _patch_mean(lum[..., None], pts[list(ids)].mean(0) - (0, (0.12 + g.brow_arch) * sc), 3)[0]
        assert brow < 0.8 * forehead, (name, brow, forehead)


def test_closed_mouth_and_eyes_hide_the_holes():
    rgb, pts = render("bob", Expression(eyes_closed=1.0), noise=0.0)
    assert np.abs(pts[37] - pts[41]).max() < 2.0  # the lids meet
    rgb_open, _ = render("bob", NEUTRAL, noise=0.0)
    # the mouth slit at rest is dark but thin; eyes closed shows no white sclera
    eye = _poly_pixels(_lum(rgb), np.array([pts[36], pts[37] - (0, 6), pts[38] - (0, 6), pts[39]]), erode=0)
    eye_open = _poly_pixels(_lum(rgb_open), np.array([pts[36], pts[37] - (0, 6), pts[38] - (0, 6), pts[39]]), erode=0)
    assert eye.max() < eye_open.max() - 20


def test_gaze_moves_the_pupils():
    xs = []
    for gx in (-1.0, 1.0):
        rgb, pts = render("elf", Expression(gaze_x=gx), noise=0.0)
        lum = _lum(rgb)
        x0, y0 = np.floor(pts[36:42].min(0)).astype(int)
        x1, y1 = np.ceil(pts[36:42].max(0)).astype(int)
        win = lum[y0 : y1 + 1, x0 : x1 + 1]
        yy, xx = np.nonzero(win < np.percentile(win, 8))
        xs.append(xx.mean() + x0)
    assert xs[1] - xs[0] > 6


# ----------------------------------------------------------------- textures


@pytest.mark.parametrize("name", list(SUBJECTS))
def test_skin_is_textured_not_flat(name):
    rgb, pts = render(name, noise=0.0)
    lum = _lum(rgb)
    c = 0.4 * pts[3] + 0.3 * pts[31] + 0.3 * pts[48]  # lower cheek
    x, y = np.round(c).astype(int)
    patch = lum[y - 8 : y + 9, x - 8 : x + 9]
    hp = patch - cv2.GaussianBlur(patch, (0, 0), 2.0)
    assert hp.std() > 0.5, (name, hp.std())  # pores, noise
    # shading: a light from the image left brightens the left cheek, from the right the right one
    cheeks = []
    for lx in (-0.7, 0.7):
        lit, _ = render(name, noise=0.0, light=synth.Light(direction=(lx, -0.3, 0.65)))
        ll = _lum(lit)
        cheeks.append([_patch_mean(ll[..., None], 0.5 * pts[j] + 0.5 * pts[30], 6)[0] for j in (2, 14)])
    (l_left, r_left), (l_right, r_right) = cheeks
    assert l_left - r_left > 8 and r_right - l_right > 8, (name, cheeks)
    face = _poly_pixels(lum, pts[[0, 2, 4, 6, 8, 10, 12, 14, 16, 26, 24, 22, 21, 19, 17]], erode=3)
    assert face.std() > 12, name
    # lips differ in colour from the skin
    lip = _patch_mean(rgb.astype(float), 0.5 * pts[57] + 0.5 * pts[66], 1)
    skin = _patch_mean(rgb.astype(float), c, 3)
    assert np.linalg.norm(lip - skin) > 20, name


def test_lighting_changes_the_image_not_the_shape():
    light = synth.Light(direction=(0.6, -0.3, 0.75), ambient=0.3, diffuse=0.8)
    a, pa = render("alice", noise=0.0)
    b, pb = render("alice", noise=0.0, light=light)
    np.testing.assert_array_equal(pa, pb)
    face = np.zeros(a.shape[:2], bool)
    cv2.fillPoly(face.view(np.uint8), [np.round(pa[:17]).astype(np.int32)], 1)
    assert np.abs(a[face].astype(int) - b[face].astype(int)).mean() > 8


# ---------------------------------------------------------------- determinism


def test_deterministic_for_a_seed():
    a = render("joker", Expression(smile=0.5), Pose(angle=3), seed=5)
    b = render("joker", Expression(smile=0.5), Pose(angle=3), seed=5)
    c = render("joker", Expression(smile=0.5), Pose(angle=3), seed=6)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert np.abs(a[0].astype(int) - c[0].astype(int)).mean() > 1  # another background
    t1 = training_set("elf", n=3, seed=2)
    t2 = training_set("elf", n=3, seed=2)
    t3 = training_set("elf", n=3, seed=3)
    for (r1, p1), (r2, p2) in zip(t1, t2):
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(t1[1][1], t3[1][1])


def test_training_set_spreads_expressions_and_poses():
    s = SUBJECTS["bob"]
    pairs = training_set(s, n=16, seed=0)
    assert len(pairs) == 16
    sims = []
    ref = face_shape(s.geometry, NEUTRAL)
    for rgb, pts in pairs:
        assert rgb.shape == (480, 640, 3)
        assert (pts >= 0).all() and (pts[:, 0] < 640).all() and (pts[:, 1] < 480).all()
        # similarity from the neutral shape (least squares on the rigid points)
        rig = [0, 16, 27, 36, 39, 42, 45]
        a = np.column_stack([ref[rig].ravel(), np.c_[-ref[rig, 1], ref[rig, 0]].ravel(),
                             np.tile([1, 0], len(rig)), np.tile([0, 1], len(rig))])
        sol = np.linalg.lstsq(a, pts[rig].ravel(), rcond=None)[0]
        sims.append((np.hypot(sol[0], sol[1]), np.degrees(np.arctan2(sol[1], sol[0])), sol[2], sol[3]))
    sims = np.array(sims)
    assert np.abs(sims[:, 1]).max() < 12 and np.ptp(sims[:, 1]) > 8  # rotations within about ±10°
    assert np.ptp(sims[:, 0]) / synth.FACE_PX > 0.08  # scale spread
    assert np.ptp(sims[:, 2]) > 30 and np.ptp(sims[:, 3]) > 15  # shifts
    mouth_open = [np.linalg.norm(p[66] - p[62]) for _, p in pairs]
    eye_open = [np.linalg.norm(p[41] - p[37]) for _, p in pairs]
    assert max(mouth_open) > 8 * min(mouth_open) and min(eye_open) < 0.2 * max(eye_open)


# ------------------------------------------------------------ Haar detection


@pytest.mark.parametrize("name", list(SUBJECTS))
def test_haar_cascade_finds_every_subject(name):
    pairs = training_set(name, n=16, seed=0)
    hits = [_detected(rgb, pts) for rgb, pts in pairs]
    assert sum(hits) >= 15, (name, hits)
    script = synth.performance_script(60, seed=1)[::12]
    hits = [_detected(*render(name, e, p, seed=i)) for i, (e, p) in enumerate(script)]
    assert sum(hits) >= 4, (name, hits)


def test_flat_grey_image_has_no_face():
    """Sanity check of the detector check itself."""
    assert not _detected(np.full((480, 640, 3), 128, np.uint8), posed_shape("alice"))


# -------------------------------------------------------------- performances


def test_performance_script_is_smooth_and_expressive():
    script = synth.performance_script(150, seed=0)
    assert len(script) == 150
    ex = np.array([[e.mouth_open, e.smile, e.brows, e.eyes_closed, e.pucker] for e, _ in script])
    po = np.array([[p.angle, p.scale, p.tx, p.ty, p.yaw] for _, p in script])
    assert ex[:, 0].max() > 0.9 and ex[:, 1].max() > 0.8 and ex[:, 2].max() > 0.9 and ex[:, 2].min() < -0.7
    assert ex[:, 3].max() > 0.9 and ex[:, 4].max() > 0.9
    step = np.abs(np.diff(ex, axis=0)).max(0)
    assert (step[[0, 1, 2, 4]] < 0.3).all(), step
    assert step[3] < 0.5
    pstep = np.abs(np.diff(po, axis=0)).max(0)
    assert pstep[0] < 1.5 and pstep[2] < 4 and pstep[3] < 3 and pstep[1] < 0.02, pstep
    assert np.ptp(po[:, 0]) > 3 and np.ptp(po[:, 2]) > 10
    assert synth.performance_script(150, seed=0)[77] == script[77]
    assert synth.performance_script(150, seed=1)[77] != script[77]


def test_write_performance_decodes_with_ground_truth(tmp_path):
    import av

    mp4, jl = tmp_path / "perf.mp4", tmp_path / "perf.jsonl"
    n = 24
    synth.write_performance(mp4, jl, "joker", n_frames=n, seed=4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["perf.jsonl", "perf.mp4"]
    expected = list(synth.performance("joker", n_frames=n, seed=4))
    with av.open(str(mp4)) as c:
        vs = c.streams.video[0]
        assert vs.codec_context.name == "h264" and vs.average_rate == 30
        assert c.streams.audio and c.streams.audio[0].codec_context.name == "aac"
        frames = [f for f in c.decode(video=0)]
        assert len(frames) == n
        assert frames[0].format.name == "yuv420p"
        assert [f.pts for f in frames] == sorted(f.pts for f in frames)
        rgb = [f.to_ndarray(format="rgb24") for f in frames]
    with av.open(str(mp4)) as c:
        samples = sum(f.samples for f in c.decode(audio=0))
    assert abs(samples / 48000 - n / 30) < 0.1
    assert rgb[0].shape == (480, 640, 3)
    for k in (0, n // 2, n - 1):
        err = np.abs(rgb[k].astype(float) - expected[k][0].astype(float)).mean()
        assert err < 6, (k, err)
    lines = jl.read_text().splitlines()
    assert len(lines) == n
    for i, line in enumerate(lines):
        rec = json.loads(line)
        assert rec["frame"] == i
        np.testing.assert_allclose(np.array(rec["pts"]), expected[i][1], atol=1e-4)
    # frame-to-frame landmark motion is smooth
    pts = np.array([p for _, p in expected])
    assert np.linalg.norm(np.diff(pts, axis=0), axis=2).max() < 20


def test_write_performance_without_audio(tmp_path):
    import av

    synth.write_performance(tmp_path / "a.mp4", tmp_path / "a.jsonl", "elf", n_frames=5, audio=False)
    with av.open(str(tmp_path / "a.mp4")) as c:
        assert not c.streams.audio
        assert sum(1 for _ in c.decode(video=0)) == 5


# ---------------------------------------------------------------- demo data


def test_cli_demo_data_writes_every_subject(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo-data", str(out), "--images", "2", "--frames", "3", "--seed", "1"]) == 0
    err = capsys.readouterr().err
    for name in SUBJECTS:
        d = out / name
        names = sorted(p.name for p in d.iterdir())
        assert names == ["000.png", "000.pts", "001.png", "001.pts", "performance.jsonl", "performance.mp4"]
        img = cv2.imread(str(d / "001.png"))
        assert img.shape == (480, 640, 3)
        rgb, pts = training_set(name, n=2, seed=1)[1]
        np.testing.assert_array_equal(img[..., ::-1], rgb)
        np.testing.assert_allclose(read_pts(d / "001.pts"), pts, atol=1e-5)
        assert len((d / "performance.jsonl").read_text().splitlines()) == 3
        assert name in err
    assert main(["demo-data", str(tmp_path / "q"), "--images", "1", "--frames", "0", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


# ------------------------------------------------------------ held-out sets


@pytest.mark.parametrize("name,seed", [("alice", 0), ("goblin", 3)])
def test_held_out_set_is_disjoint_from_the_training_set(name, seed):
    """``bench fit``'s held-out faces: no expression of the training set comes back (the old
    held-out set, ``training_set(name, 40, seed + 1000)``, repeated its 16 fixed expressions)."""
    train = synth.training_params(name, 16, seed)
    held = synth.held_out_params(name, 40, seed)
    assert len(held) == 40
    t_exprs = [t.expression for t in train]
    assert {t.expression for t in train} == set(synth.TRAINING_EXPRESSIONS[:16])
    dist = np.array([[synth.expression_distance(h.expression, t) for t in t_exprs] for h in held])
    assert dist.min() >= synth.HELD_OUT_MIN_DISTANCE
    assert not set(t_exprs) & {h.expression for h in held}
    assert not {t.seed for t in train} & {h.seed for h in held}  # other backgrounds and noise too
    # the landmarks differ, not only the parameters: pose-free shapes more than 0.01 face units
    # (1.1 px at the default face size) apart somewhere
    g = synth.get_subject(name).geometry
    t_shapes = np.stack([face_shape(g, e) for e in t_exprs])
    for h in held:
        gap = np.abs(t_shapes - face_shape(g, h.expression)).max(axis=(1, 2))
        assert gap.min() > 0.01
    # still a spread of expressions and poses, and deterministic
    assert np.ptp([h.expression.mouth_open for h in held]) > 0.5 and np.ptp([h.pose.angle for h in held]) > 10
    assert synth.held_out_params(name, 40, seed) == held
    # the images are those of the samples
    rgb, pts = synth.held_out_set(name, 2, seed, size=(240, 320))[1]
    want = synth.render(name, held[1].expression, held[1].pose, size=(240, 320), seed=held[1].seed, light=held[1].light)
    np.testing.assert_array_equal(rgb, want[0])
    np.testing.assert_array_equal(pts, want[1])


def test_held_out_set_also_avoids_a_larger_training_sets_random_mixes():
    train = synth.training_params("bob", 24, 1)  # 16 fixed expressions + 8 random mixes
    held = synth.held_out_params("bob", 30, 1, train_n=24)
    assert min(synth.expression_distance(h.expression, t.expression) for h in held for t in train) >= 0.1
    with pytest.raises(ValueError, match="min_distance"):
        synth.held_out_params("bob", 5, 1, min_distance=5.0)  # nothing is that far: says so, does not hang
