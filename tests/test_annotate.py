"""Automatic annotation (pyengine annotate, pyengine train --from-video) on a real face clip.

``tests/data/face_clip.mp4`` is a real 20 s clip (640x360, 472 frames) of a woman going from
sad to laughing, with her hand over her face for a while (see ``tests/data/README.md`` for its
source and licence). The tests that need the landmark detector skip, saying how to install it,
when ``pyengine[annotate]`` is not installed; CI installs it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest

from pyengine.aam.landmarks import canonical_template, folded_triangles, normalisation_distance, read_pts, write_pts
from pyengine.aam.model import load_model, save_model, similarity_fit
from pyengine.errors import MissingExtraError, TrainingError
from pyengine.tools import annotate as A
from pyengine.tools import synth
from pyengine.tools.cli import main

CLIP = Path(__file__).parent / "data" / "face_clip.mp4"
HAVE_DETECTOR = A.detector_available("dlib")
needs_detector = pytest.mark.skipif(
    not HAVE_DETECTOR, reason=f"the landmark detector is not installed ({A.INSTALL_HINT})"
)


def _moved(shape, rng, angle=None, scale=None):
    """``shape`` under a random similarity (rotation, scale, translation)."""
    a = rng.uniform(-0.4, 0.4) if angle is None else angle
    s = rng.uniform(0.5, 2.0) if scale is None else scale
    m = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return shape @ m.T + rng.uniform(-100, 300, size=2)


def _expression(kind: str, amount: float) -> np.ndarray:
    """The template with its mouth opened / brows raised / jaw widened by ``amount``."""
    s = canonical_template().points.copy()
    if kind == "mouth":
        s[[56, 57, 58, 65, 66, 67], 1] += amount * 40
        s[5:12, 1] += amount * 30
    elif kind == "brows":
        s[17:27, 1] -= amount * 25
    elif kind == "smile":
        s[[48, 60], 0] -= amount * 20
        s[[54, 64], 0] += amount * 20
        s[[48, 54, 60, 64], 1] -= amount * 10
    return s


# ------------------------------------------------------------------ selection (no detector needed)


def test_selection_covers_expressions_not_poses():
    rng = np.random.default_rng(3)
    kinds = ["mouth", "brows", "smile", "neutral"]
    shapes, labels = [], []
    for k, kind in enumerate(kinds):
        for _ in range(30 if kind == "neutral" else 8):  # the neutral face dominates the clip
            amount = rng.uniform(0.8, 1.0)
            shapes.append(_moved(_expression(kind, amount) + rng.normal(0, 0.5, (68, 2)), rng))
            labels.append(k)
    picked = A.select_frames(np.stack(shapes), 4, seed=0)
    # one frame per expression, whatever the pose (position, rotation, size) of each frame
    assert sorted(labels[i] for i in picked) == [0, 1, 2, 3]
    # evenly spaced frames of the same sequence would miss expressions
    even = np.linspace(0, len(shapes) - 1, 4).round().astype(int)
    assert len({labels[i] for i in even}) < 4


def test_selection_beats_even_spacing_on_coverage():
    rng = np.random.default_rng(5)
    t = np.linspace(0, 1, 200)
    # a clip whose expression varies fast at the start, then stays nearly neutral
    amount = np.where(t < 0.2, np.sin(t * 40) ** 2, 0.05 * rng.random(200))
    shapes = np.stack([_moved(_expression("mouth", a), rng) for a in amount])
    x = A.shape_features(shapes)

    def coverage(idx):  # mean distance of every frame to its nearest chosen frame
        return float(np.sqrt(((x[:, None] - x[idx][None]) ** 2).sum(-1)).min(1).mean())

    picked = A.select_frames(shapes, 8, seed=0)
    even = np.linspace(0, 199, 8).round().astype(int)
    assert len(picked) == 8
    assert coverage(picked) < 0.7 * coverage(even)
    assert A.select_frames(shapes[:5], 8) == [0, 1, 2, 3, 4]  # fewer candidates than wanted: all


def test_uncross_opens_crossed_lids_and_lips_only():
    rng = np.random.default_rng(0)
    s = canonical_template().points.copy()
    s[[61, 62, 63], 1], s[[67, 66, 65], 1] = s[[67, 66, 65], 1] + 2.0, s[[61, 62, 63], 1].copy()  # lips crossed
    s[[37, 38], 1] = s[[41, 40], 1] + 1.0  # a closed right eye, lids crossed
    moved = _moved(s, rng, angle=0.5, scale=1.7)
    assert folded_triangles(moved).any()
    fixed, n = A.uncross(moved)
    assert n == 5
    assert not folded_triangles(fixed).any()
    others = [i for i in range(68) if i not in (37, 38, 40, 41, 61, 62, 63, 65, 66, 67)]
    np.testing.assert_allclose(fixed[others], moved[others], atol=1e-9)
    # each opened pair keeps its midpoint and ends MIN_OPENING apart (template pixels, here x 1.7)
    for up, lo in [(37, 41), (38, 40), (61, 67), (62, 66), (63, 65)]:
        np.testing.assert_allclose(fixed[up] + fixed[lo], moved[up] + moved[lo], atol=1e-9)
        assert np.linalg.norm(fixed[lo] - fixed[up]) == pytest.approx(1.7 * A.MIN_OPENING, rel=0.02)
    again, n2 = A.uncross(_moved(canonical_template().points, rng))
    assert n2 == 0


@pytest.mark.parametrize("turns", [1, 2, 3])
def test_quarter_turn_coordinates_round_trip(turns):
    img = np.zeros((6, 10, 3), np.uint8)
    img[1, 7] = 255  # pixel at (x=7, y=1)
    up = A._upright(img, turns)
    y, x = np.argwhere(up[..., 0] == 255)[0]
    p = A._to_upright(np.array([[7.0, 1.0]]), turns, img.shape)
    np.testing.assert_allclose(p, [[x, y]])
    np.testing.assert_allclose(A._from_upright(p, turns, up.shape), [[7.0, 1.0]])


# ---------------------------------------------------------------- training directory, errors


def _tiny_set(d: Path, n=4):
    import cv2

    data = synth.training_set("alice", n=n, seed=0)
    for k, (img, pts) in enumerate(data):
        cv2.imwrite(str(d / f"{k:03d}.png"), img[..., ::-1])
        write_pts(d / f"{k:03d}.pts", pts)
    return data


def test_train_directory_ignores_the_preview(tmp_path):
    import cv2

    _tiny_set(tmp_path)
    cv2.imwrite(str(tmp_path / A.PREVIEW_NAME), np.zeros((20, 20, 3), np.uint8))
    images, shapes, names = A.load_training_dir(tmp_path)
    assert names == ["000", "001", "002", "003"]
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # the hidden view is gone
    # a real problem is still reported against the user's own file
    (tmp_path / "002.pts").unlink()
    with pytest.raises(TrainingError) as e:
        A.load_training_dir(tmp_path)
    assert str(tmp_path / "002.png") in str(e.value) and ".train-" not in str(e.value)


def test_train_arguments(tmp_path, capsys):
    assert main(["train", "-o", str(tmp_path / "m.npz")]) == 2
    assert "exactly one" in capsys.readouterr().err
    assert main(["train", str(tmp_path), "--from-video", str(CLIP), "-o", str(tmp_path / "m.npz")]) == 2
    assert main(["train", str(tmp_path), "--frames", "5", "-o", str(tmp_path / "m.npz")]) == 2
    assert "--from-video" in capsys.readouterr().err


def test_missing_extra_says_how_to_install(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "dlib", None)  # import dlib -> ImportError
    with pytest.raises(MissingExtraError, match=r"pyengine\[annotate\]"):
        A.get_detector("dlib")
    assert main(["annotate", str(CLIP), "-o", str(tmp_path / "a")]) == MissingExtraError.exit_code == 20
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'pyengine[annotate]'" in err
    assert main(["train", "--from-video", str(CLIP), "-o", str(tmp_path / "m.npz")]) == 20


def test_not_a_video_and_unknown_detector(tmp_path, capsys):
    bad = tmp_path / "x.mp4"
    bad.write_bytes(b"not a video at all")
    assert main(["annotate", str(bad), "-o", str(tmp_path / "a"), "--detector", "nope"]) == 2
    assert "unknown detector" in capsys.readouterr().err
    if HAVE_DETECTOR:
        assert main(["annotate", str(bad), "-o", str(tmp_path / "a")]) == 11


# ------------------------------------------------------------------------ the real clip


@pytest.fixture(scope="module")
def clip_annotation(tmp_path_factory):
    if not HAVE_DETECTOR:
        pytest.skip(f"the landmark detector is not installed ({A.INSTALL_HINT})")
    out = tmp_path_factory.mktemp("annotated")
    ann = A.annotate_video(CLIP, out, n_frames=16, step=2)
    return ann


@needs_detector
def test_clip_annotation_files(clip_annotation):
    ann = clip_annotation
    d = Path(ann.outdir)
    assert ann.names == [f"{k:03d}" for k in range(16)]
    man = json.loads((d / A.MANIFEST_NAME).read_text())
    assert [r["file"] for r in man["images"]] == ann.names
    assert [r["frame"] for r in man["images"]] == ann.frames == sorted(set(ann.frames))
    assert man["frames_in_clip"] == 472 and man["frames_scanned"] == 236 and man["detector"] == "dlib"
    assert man["frames_usable"] >= 150  # the chin leaves the frame now and then; the face is always there
    for name, img, s in zip(ann.names, ann.images, ann.shapes):
        pts = read_pts(d / f"{name}.pts")
        np.testing.assert_allclose(pts, s, atol=1e-5)
        assert img.shape == (360, 640, 3)
        assert not A.beyond_margin(pts, 640, 360)  # in the frame, or its chin just below (landmarks.BORDER_MARGIN)
        # a face: 60..180 px between the outer eye corners, upright, eyes above the mouth
        assert 60 < normalisation_distance(pts) < 180
        m, _ = similarity_fit(canonical_template().points, pts)
        assert abs(np.degrees(np.arctan2(m[1, 0], m[0, 0]))) < 35
        assert pts[36:48, 1].mean() < pts[48:68, 1].mean()
        assert not folded_triangles(pts)[np.isin(canonical_template().triangles, range(60, 68)).all(1)].any()
    import cv2

    preview = cv2.imread(str(d / A.PREVIEW_NAME))
    assert preview.shape == (4 * 240, 4 * 240, 3) and preview.std() > 20
    # the frames cover the clip's expressions: sad (eyes shut, frames ~0-70) to laughing (~300-470)
    assert min(ann.frames) < 80 and max(ann.frames) > 380


@needs_detector
def test_clip_selection_covers_better_than_even_spacing(clip_annotation):
    scan = clip_annotation.scan
    cand = [k for k, ok in enumerate(scan.candidate) if ok]
    shapes = np.stack([scan.detections[k].shape for k in cand])
    x = A.shape_features(shapes)
    pos = {scan.indices[k]: j for j, k in enumerate(cand)}
    chosen = [pos[f] for f in clip_annotation.frames]
    even = np.linspace(0, len(cand) - 1, len(chosen)).round().astype(int)

    def coverage(idx):  # (mean, 90th percentile) distance of every candidate to its nearest chosen frame
        d = np.sqrt(((x[:, None] - x[idx][None]) ** 2).sum(-1)).min(1)
        return float(d.mean()), float(np.percentile(d, 90))

    # measured: (0.120, 0.194) chosen, (0.128, 0.217) evenly spaced, (0.164, 0.324) random on average
    # (the clip's expressions change steadily, so even spacing is not bad here)
    c, e = coverage(chosen), coverage(even)
    assert c[0] < e[0] and c[1] < e[1]
    rng = np.random.default_rng(0)
    rand = np.mean([coverage(rng.choice(len(x), len(chosen), replace=False)) for _ in range(20)], axis=0)
    assert c[0] < 0.85 * rand[0] and c[1] < 0.75 * rand[1]


@needs_detector
def test_clip_refinement(clip_annotation):
    ref = clip_annotation.refinement
    assert ref is not None and clip_annotation.model is not None
    kept = np.array(ref.kept)
    assert 1 <= kept.sum() <= 16
    # kept where the AAM's residual is lower than the detector's, small moves only
    assert (np.array(ref.aam_quality)[kept] < np.array(ref.detector_quality)[kept]).all()
    assert (np.array(ref.moved)[kept] < A.MAX_REFINE_MOVE).all()
    for k, s in enumerate(clip_annotation.shapes):
        same = np.allclose(s, clip_annotation.detector_shapes[k])
        assert same != kept[k]


@needs_detector
def test_clip_model_tracks_the_rest_of_the_clip(clip_annotation, tmp_path):
    model = clip_annotation.model
    path = tmp_path / "clip.npz"
    save_model(model, path)
    m = load_model(path)
    assert m.settings["n_images"] == 16
    ev = A.evaluate_tracking(m, CLIP, clip_annotation.scan, clip_annotation.frames, backend="auto")
    print("tracking the rest of the clip:", json.dumps(ev))
    assert ev["frames"] == 472 and ev["frames_not_used"] == 456
    # measured 0.93 (0.57 before the fold test left out the template's brow-top slivers)
    assert ev["fraction_tracked"] >= 0.8
    # tracked AAM landmarks vs dlib on the frames not used for training (by the eye-corner distance)
    assert ev["compared"] >= 80
    assert ev["mean_disagreement"] < 0.035


def _sub_clip(path, first, n):
    src = av.open(str(CLIP))
    out = av.open(str(path), "w")
    v = out.add_stream("libx264", rate=24)
    v.width, v.height, v.pix_fmt = 640, 360, "yuv420p"
    for i, f in enumerate(src.decode(video=0)):
        if i >= first + n:
            break
        if i >= first:
            g = av.VideoFrame.from_ndarray(f.to_ndarray(format="rgb24"), format="rgb24")
            for p in v.encode(g):
                out.mux(p)
    for p in v.encode():
        out.mux(p)
    out.close()
    src.close()


@needs_detector
def test_cli_annotate_train_and_transfer(tmp_path, subject_models):
    d = tmp_path / "frames"
    r = main(["annotate", str(CLIP), "-o", str(d), "--frames", "6", "--step", "12", "--no-refine", "--quiet"])
    assert r == 0
    assert sorted(os.listdir(d)) == sorted(
        [f"{k:03d}.{e}" for k in range(6) for e in ("png", "pts")] + [A.PREVIEW_NAME, A.MANIFEST_NAME, A.PEOPLE_NAME]
    )
    # hand-corrected annotations: pyengine train DIR takes the directory as it is (preview and people included)
    pts = read_pts(d / "003.pts")
    write_pts(d / "003.pts", pts + 0.5)
    assert main(["train", str(d), "-o", str(tmp_path / "dir.npz"), "--quiet"]) == 0
    assert load_model(tmp_path / "dir.npz").settings["n_images"] == 6
    # annotating into a directory that holds other images is refused
    assert main(["annotate", str(CLIP), "-o", str(d), "--frames", "3", "--step", "40", "--quiet"]) == 2

    # one step: the annotated frames go beside the model
    model = tmp_path / "me.npz"
    assert main(["train", "--from-video", str(CLIP), "-o", str(model), "--frames", "8", "--step", "6", "--quiet"]) == 0
    assert len(list((tmp_path / "me_frames").glob("*.pts"))) == 8
    assert load_model(model).name == "face_clip"

    # pyengine transfer with it drives a (synthetic) demo avatar on a stretch of the clip
    subjects = tmp_path / "subjects"
    subjects.mkdir()
    save_model(subject_models["ogre"], subjects / "ogre.npz")
    part = tmp_path / "part.mp4"
    _sub_clip(part, 380, 24)
    out = tmp_path / "out.mp4"
    stats = tmp_path / "stats.json"
    cmd = [sys.executable, "-m", "pyengine", "transfer", str(part), "-o", str(out), "--source", str(model),
           "--avatar", "ogre", "--subjects", str(subjects), "--quiet", "--stats", str(stats)]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    st = json.loads(stats.read_text())
    assert st["frames_out"] == 24
    assert st["frames_tracked"] >= 12
    with av.open(str(part)) as a, av.open(str(out)) as b:
        fa = [f.to_ndarray(format="rgb24").astype(int) for f in a.decode(video=0)]
        fb = [f.to_ndarray(format="rgb24").astype(int) for f in b.decode(video=0)]
    assert len(fa) == len(fb) == 24
    diff = [np.abs(x - y).mean() for x, y in zip(fa, fb)]
    assert sum(dd > 3 for dd in diff) >= 12  # the avatar's face is drawn on the tracked frames
