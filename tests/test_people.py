"""The avatar on the right person: identity descriptor, people in a clip, the calibrated residual
threshold, several people at once (Engine people=, transfer --map, the batch manifest's map).

Real material: ``tests/data/face_clip.mp4`` (a woman) and ``man_clip.mp4`` (a man), and two
multi-person clips built from them in :mod:`pyengine.tools.bench_track` (side by side; cut
together). The tests that need dlib skip, saying how to install it, without the annotate extra.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pyengine.aam import identity as idn
from pyengine.aam import model as M
from pyengine.aam.track import Tracker
from pyengine.errors import ModelFileError
from pyengine.tools import bench_track as BT
from pyengine.tools import synth
from pyengine.tools.cli import main, parse_map, transfer_people

needs_dlib = pytest.mark.skipif(not idn.available(), reason=f"dlib is not installed ({idn.INSTALL_HINT})")


# ---------------------------------------------------------------- clustering (no dlib needed)


def test_cluster_groups_by_distance_largest_first():
    rng = np.random.default_rng(0)
    centres = rng.normal(0, 1, (3, 128))
    centres *= 1.0 / np.linalg.norm(centres, axis=1, keepdims=True)  # ~1.41 apart: three people
    sizes = (5, 12, 8)
    x = np.concatenate([c + rng.normal(0, 0.01, (n, 128)) for c, n in zip(centres, sizes)])
    lab = idn.cluster(x)
    # one label per group, groups never mixed, 0 = the largest group (12), then 8, then 5
    groups = [lab[:5], lab[5:17], lab[17:]]
    assert [len(set(g)) for g in groups] == [1, 1, 1]
    assert [int(g[0]) for g in groups] == [2, 0, 1]
    assert idn.cluster(x[:1]).tolist() == [0] and idn.cluster(np.zeros((0, 128))).size == 0
    # the cut: two points 0.5 apart are one person at dlib's threshold 0.6, two at 0.4
    pair = np.stack([np.zeros(128), np.r_[0.5, np.zeros(127)]])
    assert idn.cluster(pair).tolist() == [0, 0]
    assert sorted(idn.cluster(pair, threshold=0.4).tolist()) == [0, 1]


# ---------------------------------------------------------------- the calibrated residual threshold


def test_threshold_is_the_leave_one_out_residual_of_the_definition():
    data = synth.training_set("alice", 8, seed=0, size=(240, 320))
    imgs, shapes = [d[0] for d in data], [d[1] for d in data]
    cfg = M.TrainingConfig(n_levels=1, target_pixels=2000)
    model = M.train(imgs, shapes, cfg, name_hint="alice", progress=False)
    t = model.tracking
    # independent expectation: for each image, a model trained WITHOUT it (train itself), its
    # texture at its own landmarks in that model's frame, and the definition of the quality score:
    # the part outside span{1, A0, A} over the texture's spread about its mean
    from pyengine.aam.landmarks import canonical_template
    from pyengine.aam.warp import rasterize, sample

    tris = canonical_template().triangles
    qs, qr = [], []
    for i in range(len(imgs)):
        rest = M.train(imgs[:i] + imgs[i + 1 :], shapes[:i] + shapes[i + 1 :], cfg, progress=False).levels[0]
        raster = rasterize(rest.s0, tris, rest.frame_shape)
        tex = sample(M.level_image(M.to_grey(imgs[i]), 1.0), shapes[i], tris, raster)
        span = np.linalg.qr(np.column_stack([np.ones(len(tex)), rest.A0, rest.A]))[0]
        r = tex - span @ (span.T @ tex)
        qs.append(np.linalg.norm(r) / np.linalg.norm(tex - tex.mean()))
        qr.append(1.4826 * np.median(np.abs(r)) / tex.std())
    # the calibration samples every image in the full model's frame, the refits in their own:
    # the same residual up to that resampling
    assert t["loo_quality"]["median"] == pytest.approx(float(np.median(qs)), rel=0.05)
    assert t["loo_quality"]["max"] == pytest.approx(float(np.max(qs)), rel=0.05)
    assert t["max_quality"] == pytest.approx(
        min(M.QUALITY_CAP, max(M.QUALITY_FLOOR, M.QUALITY_FACTOR * t["loo_quality"]["median"]))
    )
    # the robust score of the same residuals: 1.4826 median|r| over the texture's standard deviation
    assert t["max_robust_quality"] == pytest.approx(
        min(M.ROBUST_QUALITY_CAP, max(M.ROBUST_QUALITY_FLOOR, M.ROBUST_QUALITY_FACTOR * float(np.median(qr)))), rel=0.05
    )
    assert Tracker(model, backend="numpy").max_quality == t["max_quality"]
    assert Tracker(model, backend="numpy", robust="tukey").max_quality == t["max_robust_quality"]
    assert Tracker(model, backend="numpy", max_quality=0.33).max_quality == 0.33


def test_model_file_keeps_tracking_and_identity_and_refuses_version_1(tmp_path, tracking_model):
    import dataclasses
    import zipfile

    ident = {"model": idn.DESCRIPTOR_MODEL, "descriptor": [0.01 * k for k in range(128)], "n_faces": 3,
             "spread": 0.2, "threshold": 0.6, "source": "clip"}  # fmt: skip
    m = dataclasses.replace(tracking_model, identity=ident)
    p = tmp_path / "m.npz"
    M.save_model(m, p)
    back = M.load_model(p)
    assert back.identity == ident and back.tracking == tracking_model.tracking
    assert back.max_quality == tracking_model.max_quality and 0 < back.max_quality <= M.QUALITY_CAP
    assert "identity descriptor: dlib_face_recognition_resnet_model_v1 from 3 faces" in M.describe(back)

    def rewrite(edit, out):
        with zipfile.ZipFile(p) as z:
            members = {n: z.read(n) for n in z.namelist()}
        import io

        h = json.loads(np.load(io.BytesIO(members["header.npy"])).tobytes())
        edit(h)
        buf = io.BytesIO()
        np.save(buf, np.frombuffer(json.dumps(h).encode(), dtype=np.uint8))
        members["header.npy"] = buf.getvalue()
        with zipfile.ZipFile(out, "w") as z:
            for n, b in members.items():
                z.writestr(n, b)

    old = tmp_path / "old.npz"
    rewrite(lambda h: h.update(format_version=1), old)
    with pytest.raises(ModelFileError, match="format version 1 is an older version"):
        M.load_model(old)
    bad = tmp_path / "bad.npz"
    rewrite(lambda h: h["identity"].update(descriptor=[0.0] * 5), bad)
    with pytest.raises(ModelFileError, match="identity.descriptor"):
        M.load_model(bad)
    rewrite(lambda h: h["tracking"].update(max_quality=3), bad)
    with pytest.raises(ModelFileError, match="max_quality"):
        M.load_model(bad)
    assert main(["inspect", str(old)]) != 0


# ---------------------------------------------------------------- real people (dlib)


@pytest.fixture(scope="module")
def people(tmp_path_factory):
    if not idn.available():
        pytest.skip(f"dlib is not installed ({idn.INSTALL_HINT})")
    d = tmp_path_factory.mktemp("people")
    return {
        "woman": BT.train_clip_model(BT.WOMAN, d, frames=10, step=3),
        "man": BT.train_clip_model(BT.MAN, d, frames=10, step=2),
    }


@needs_dlib
def test_descriptor_tells_the_two_people_apart(people):
    w, m = BT.read_clip(BT.WOMAN), BT.read_clip(BT.MAN)
    finder = idn.FaceFinder()

    def desc(img):
        faces = finder.find(idn.grey_u8(img))
        assert len(faces) == 1
        return idn.descriptor(img, faces[0][1])

    dw = [desc(w[i]) for i in (0, 300, 460)]
    dm = [desc(m[i]) for i in (0, 60)]
    same = [idn.distance(a, b) for a in dw for b in dw if a is not b] + [idn.distance(dm[0], dm[1])]
    other = [idn.distance(a, b) for a in dw for b in dm]
    assert max(same) < idn.SAME_PERSON < min(other)
    # each model holds its own person's descriptor
    for who, ds in (("woman", dw), ("man", dm)):
        info = people[who].identity
        assert info["model"] == idn.DESCRIPTOR_MODEL and len(info["descriptor"]) == 128
        assert all(idn.distance(d, info["descriptor"]) < idn.SAME_PERSON for d in ds)
    assert idn.distance(people["woman"].identity["descriptor"], people["man"].identity["descriptor"]) > 0.6


@needs_dlib
def test_each_model_tracks_only_its_person_side_by_side(people):
    frames, truth = BT.side_by_side(48)
    half = frames[0].shape[1] // 2
    for who, side in (("woman", 0), ("man", 1)):
        tr = Tracker(people[who], backend="numpy")
        res = [tr.step(f) for f in frames]
        xs = [r.shape.mean(axis=0)[0] for r in res if r.tracked]
        assert len(xs) >= 0.9 * len(frames)
        assert all((x >= half) == bool(side) for x in xs), who  # never on the other person
        assert tr.rejected_identity >= 1  # the other face was found and refused


@needs_dlib
def test_residual_alone_refuses_the_other_person(people):
    # without the descriptor (identity=False), the model's calibrated residual threshold decides
    m = BT.read_clip(BT.MAN)
    tr = Tracker(people["woman"], backend="numpy", identity=False)
    assert tr.descriptor is None
    res = [tr.step(f) for f in m[:24]]
    assert not any(r.tracked for r in res)
    assert all(r.reason.startswith("quality") for r in res)


@needs_dlib
def test_cut_together_never_carries_the_woman_onto_the_man(people):
    frames, truth = BT.cut_together()
    frames = frames[90:120]  # woman 90..99, cut, man 0..19
    tr = Tracker(people["woman"], backend="numpy")
    res = [tr.step(f) for f in frames]
    assert tr.cuts == 1
    assert all(r.tracked for r in res[:10])
    assert not any(r.tracked for r in res[10:])


@needs_dlib
def test_engine_puts_each_avatar_on_its_own_person(people, subject_models):
    from pyengine.avatar.transfer import Avatar
    from pyengine.engine import Engine

    ogre, joker = subject_models["ogre"], subject_models["joker"]
    comps = ("right_eye", "left_eye", "nose", "mouth", "face")
    eng = Engine(
        people=[(people["woman"], Avatar(people["woman"], dict.fromkeys(comps, ogre))),
                (people["man"], Avatar(people["man"], dict.fromkeys(comps, joker)))],
        backend="numpy", compositor="reference",
    )  # fmt: skip
    frames, _ = BT.side_by_side(12)
    half = frames[0].shape[1] // 2
    for f in frames:
        found = eng._track(f, None, None)
        assert found is not None and sorted(k for k, _, _ in found) == [0, 1]
        for k, shape, _ in found:
            assert (shape.mean(axis=0)[0] >= half) == (k == 1)
        out = eng.render(f, eng._transfer(f, None, found))
        assert np.abs(out[:, :half].astype(int) - f[:, :half]).mean() > 0.5  # both halves drawn on
        assert np.abs(out[:, half:].astype(int) - f[:, half:]).mean() > 0.5
    st = eng.stats()
    assert [p["frames_tracked"] for p in st["people"]] == [12, 12]
    with pytest.raises(TypeError):
        Engine(people["woman"], "ogre", people=[(people["woman"], "ogre")])


# ---------------------------------------------------------------- --map parsing and errors


def test_parse_map_and_people_arguments(tmp_path, capsys):
    assert parse_map("a.npz=ogre") == ("a.npz", "ogre")
    assert parse_map("d/alice.npz=face=ogre,mouth=goblin") == ("d/alice.npz", "face=ogre,mouth=goblin")
    assert parse_map("alice=ogre") == ("alice", "ogre")
    assert transfer_people("s.npz", "ogre", None) == [("s.npz", "ogre")]
    assert transfer_people(None, None, ["a.npz=ogre", "b.npz=joker"]) == [("a.npz", "ogre"), ("b.npz", "joker")]
    v = tmp_path / "v.mp4"
    v.write_bytes(b"")
    for argv, msg in [
        (["--map", "a.npz=ogre", "--source", "a.npz"], "not both"),
        (["--map", "a.npz=ogre", "--map", "a.npz=joker"], "the same model twice"),
        (["--map", "a.npz="], "expected MODEL.npz=AVATAR_SPEC"),
        ([], "give --source MODEL and --avatar SPEC"),
    ]:
        assert main(["transfer", str(v), "-o", str(tmp_path / "o.mp4"), *argv]) == 2
        assert msg in capsys.readouterr().err


def test_batch_manifest_map(tmp_path):
    from pyengine.errors import ManifestError
    from pyengine.tools.batch import parse_manifest

    man = tmp_path / "m.jsonl"
    lines = [
        {"input": "a.mp4", "output": "a.mp4", "map": {"w.npz": "ogre", "m.npz": "face=joker"}},
        {"input": "b.mp4", "output": "b.mp4", "map": [["w.npz", "ogre"]]},
        {"input": "c.mp4", "output": "c.mp4", "source": "w.npz", "avatar": "ogre"},
    ]
    man.write_text("\n".join(json.dumps(x) for x in lines))
    jobs = parse_manifest(man, tmp_path / "out")
    assert [(p[0].split("/")[-1], p[1]) for p in jobs[0].people] == [("w.npz", "ogre"), ("m.npz", "face=joker")]
    assert jobs[0].source.endswith("w.npz") and jobs[0].avatar == "ogre"
    assert len(jobs[1].people) == 1 and len(jobs[2].people) == 1
    for bad, msg in [
        ({"input": "a.mp4", "output": "x.mp4", "map": {}}, "non-empty"),
        ({"input": "a.mp4", "output": "x.mp4", "map": {"w.npz": "ogre"}, "source": "w.npz"}, "not both"),
        ({"input": "a.mp4", "output": "x.mp4", "map": [["w.npz", "ogre"], ["./w.npz", "joker"]]}, "twice"),
    ]:
        man.write_text(json.dumps(bad))
        with pytest.raises(ManifestError, match=msg):
            parse_manifest(man, tmp_path / "out")


# ---------------------------------------------------------------- one person per model from a clip


def _write_clip(path, frames):
    import av

    out = av.open(str(path), "w")
    v = out.add_stream("libx264", rate=24)
    v.width, v.height, v.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
    for f in frames:
        for p in v.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
            out.mux(p)
    for p in v.encode():
        out.mux(p)
    out.close()


@needs_dlib
def test_train_from_a_two_person_clip_models_one_person(tmp_path, capsys):
    from pyengine.tools import annotate as A

    w, m = BT.read_clip(BT.WOMAN), BT.read_clip(BT.MAN)
    clip = tmp_path / "two.mp4"
    _write_clip(clip, list(w[380:400]) + list(m[:36]))  # the woman 20 frames, a cut, the man 36
    assert main(["train", "--from-video", str(clip), "-o", str(tmp_path / "x.npz"), "--list-people", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "2 people" in out and "person 0: 36 frames" in out and "person 1: 20 frames" in out
    assert (tmp_path / "x_frames" / A.PEOPLE_NAME).is_file()
    assert not (tmp_path / "x.npz").exists()
    # default: the person seen most (the man); every training frame is his
    assert main(["train", "--from-video", str(clip), "-o", str(tmp_path / "man.npz"), "--frames", "8",
                 "--quiet"]) == 0  # fmt: skip
    man = M.load_model(tmp_path / "man.npz")
    man_desc = people_desc(m[10])
    assert idn.distance(man.identity["descriptor"], man_desc) < 0.4 and man.identity["people_in_clip"] == 2
    manifest = json.loads((tmp_path / "man_frames" / A.MANIFEST_NAME).read_text())
    assert all(r["frame"] >= 20 for r in manifest["images"]) and manifest["person"] == 0
    # --person PHOTO: the woman
    photo = tmp_path / "her.png"
    A._write_png(photo, w[100])
    assert main(["train", "--from-video", str(clip), "-o", str(tmp_path / "her.npz"), "--frames", "8",
                 "--person", str(photo), "--quiet"]) == 0  # fmt: skip
    manifest = json.loads((tmp_path / "her_frames" / A.MANIFEST_NAME).read_text())
    assert all(r["frame"] < 20 for r in manifest["images"]) and manifest["person"] == 1
    her = M.load_model(tmp_path / "her.npz")
    d_her = people_desc(w[100])  # the photo: another part of her clip (eyes shut), so not very near
    assert idn.distance(her.identity["descriptor"], d_her) < idn.SAME_PERSON
    assert idn.distance(her.identity["descriptor"], man_desc) > idn.SAME_PERSON
    # a photo of nobody in the clip
    A._write_png(photo, np.full((200, 200, 3), 90, np.uint8))
    assert main(["train", "--from-video", str(clip), "-o", str(tmp_path / "no.npz"), "--person", str(photo),
                 "--quiet"]) == 2  # fmt: skip
    assert "no face found" in capsys.readouterr().err


def people_desc(img):
    faces = idn.FaceFinder().find(idn.grey_u8(img))
    return idn.descriptor(img, faces[0][1])
