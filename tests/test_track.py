"""Tracking (detect -> fit -> track -> failure -> re-detect -> skip), smoothing,
and the fit / track / bench commands."""

from __future__ import annotations

import json
from fractions import Fraction
from functools import lru_cache

import numpy as np
import pytest

from pyengine.aam import detect, landmarks, track
from pyengine.aam import model as M
from pyengine.tools import synth
from pyengine.tools.cli import main

SIZE = (240, 320)  # the tracking model's frame size (conftest.TRACK_SIZE)


@lru_cache(maxsize=1)
def clip(n: int = 8):
    return list(synth.performance("alice", n, 0, size=SIZE))


@pytest.fixture(scope="module")
def model_file(tracking_model, tmp_path_factory):
    p = tmp_path_factory.mktemp("model") / "alice.npz"
    M.save_model(tracking_model, p)
    return p


def test_training_calibrates_the_detector(tracking_model):
    m = tracking_model
    cal = m.detector
    assert cal is not None and cal["n_detected"] >= 12 and cal["n_images"] == 16
    assert 0.2 < cal["radius"] < 0.45 and abs(cal["dx"]) < 0.1
    # the calibrated start from a detection is within the fitter's basin on a new image
    img, truth = synth.render("alice", synth.Expression(smile=0.5), synth.Pose(angle=4, tx=10), size=SIZE, seed=5)
    boxes = detect.detect(img)
    assert len(boxes) >= 1
    start = detect.initial_shape(m, boxes[0])
    assert landmarks.normalised_error(start, truth) < 0.12
    assert detect.match_box(boxes, truth) == 0
    assert len(detect.detect(np.full(SIZE + (3,), 128, np.uint8))) == 0


def test_tracker_follows_a_performance(tracking_model):
    tr = track.Tracker(tracking_model, backend="numpy")
    frames = clip()
    out = [tr.step(img) for img, _ in frames]
    assert all(r.tracked for r in out)
    assert out[0].source == "detect" and all(r.source == "track" for r in out[1:])
    assert tr.detections == 1
    errs = [landmarks.normalised_error(r.shape, gt) for r, (_, gt) in zip(out, frames)]
    assert max(errs) < 0.03
    assert all(0 <= r.quality < track.DEFAULT_MAX_QUALITY for r in out)


def test_lost_face_is_skipped_then_redetected(tracking_model):
    tr = track.Tracker(tracking_model, backend="numpy")
    frames = clip()
    assert tr.step(frames[0][0]).tracked
    blank = np.full(SIZE + (3,), 90, np.uint8)
    r = tr.step(blank)  # the tracked fit fails, re-detection finds nothing: skip
    assert not r.tracked and r.shape is None and r.source == "none" and r.reason
    assert tr.previous is None
    r = tr.step(frames[1][0])
    assert r.tracked and r.source == "detect"
    assert landmarks.normalised_error(r.shape, frames[1][1]) < 0.03


def test_failure_tests(tracking_model):
    m = tracking_model
    img, gt = clip()[2]
    # a residual threshold nothing passes: every attempt fails, the frame is skipped
    r = track.Tracker(m, backend="numpy", max_quality=0.0).step(img)
    assert not r.tracked and r.reason.startswith("quality") and r.quality is not None
    # the ±3σ shape test and folded meshes
    tr = track.Tracker(m, backend="numpy")
    good = tr.fitter.fit(img, gt)
    assert tr.failure(good, img.shape) == ""
    wild = tr.fitter.fit(img, gt)
    wild.shape_sigmas = np.array([0.5, -4.0] + [0.0] * (len(good.shape_sigmas) - 2))
    assert "shape mode 1" in tr.failure(wild, img.shape)
    folded = tr.fitter.fit(img, gt)
    folded.shape = good.shape.copy()
    folded.shape[[48, 54]] = folded.shape[[54, 48]]  # swap the mouth corners: the mesh folds
    assert tr.failure(folded, img.shape) == "folded mesh"
    away = tr.fitter.fit(img, gt)
    away.shape = good.shape + 1000.0
    assert tr.failure(away, img.shape) == "left the image"


def test_shape_sigma_failures_are_kept_only_when_the_refit_agrees(tracking_model):
    m = tracking_model
    frames = clip()
    for agree, kept in ((0.01, True), (0.0, False)):
        tr = track.Tracker(m, backend="numpy")
        assert tr.step(frames[2][0]).tracked and tr.detections == 1
        tr.max_sigma, tr.agree = 0.01, agree  # now every fit is "beyond ±σ"
        r = tr.step(frames[3][0])
        assert tr.detections == 2  # the tracked fit was flagged: detect again and refit
        if kept:  # the re-detected refit reproduced the tracked fit: keep it
            assert r.tracked and r.source == "detect"
            assert landmarks.normalised_error(r.shape, frames[3][1]) < 0.03
        else:  # no agreement: skip the frame
            assert not r.tracked and r.reason.startswith("shape mode")
    # on a first frame there is no second opinion: skipped
    tr = track.Tracker(m, backend="numpy", max_sigma=0.01)
    assert not tr.step(frames[3][0]).tracked


def test_smoothing_blends_parameters_without_drift(tracking_model):
    m = tracking_model
    frames = clip()
    raw = track.Tracker(m, backend="numpy")
    smooth = track.Tracker(m, backend="numpy", smoothing=0.6, smoother="ema")  # the EMA (One Euro: test_filter)
    prev_s = None
    for img, _ in frames[:4]:
        a, b = raw.step(img), smooth.step(img)
        assert a.tracked and b.tracked
        if prev_s is None:
            np.testing.assert_allclose(b.shape, a.shape, atol=1e-9)  # the first frame is not smoothed
        else:
            want = 0.6 * prev_s + 0.4 * a.shape  # linear model: the shape is the blend of shapes
            np.testing.assert_allclose(b.shape, want, atol=0.5)
            assert np.abs(b.shape - a.shape).max() > 1e-3
        prev_s = b.shape
        np.testing.assert_allclose(smooth.previous, raw.previous, atol=1e-6)  # tracking uses the raw fit
    with pytest.raises(ValueError):
        track.Tracker(m, backend="numpy", smoothing=1.0)


def test_a_large_face_is_fitted_on_a_shrunk_crop(tracking_model):
    """A face beyond ``max_face_scale`` x the reference is fitted on its crop shrunk by an integer
    factor k (block means), the shape carried back as p = k (p' + 0.5) - 0.5 + origin: the same
    landmarks as the fit on the full-size frame, within the tracking tests' tolerance of the truth."""
    m = tracking_model
    big = (3 * SIZE[0], 3 * SIZE[1])  # the face ~3x its training size
    frames = list(synth.performance("alice", 3, 0, size=big))
    full = track.Tracker(m, backend="numpy", max_face_scale=None)
    shrunk = track.Tracker(m, backend="numpy")
    ref = float(np.ptp(m.levels[0].s0, axis=0).max())
    assert shrunk.max_face_px == pytest.approx(track.MAX_FACE_SCALE * ref)
    face = float(np.ptp(frames[0][1], axis=0).max())
    assert face > shrunk.max_face_px  # the case under test: the crop is shrunk
    for img, gt in frames:
        a, b = full.step(img), shrunk.step(img)
        assert a.tracked and b.tracked
        assert landmarks.normalised_error(b.shape, gt) < 0.03
        assert landmarks.normalised_error(b.shape, a.shape) < 0.01
    assert shrunk.prescaled >= len(frames) and full.prescaled == 0
    # the carried-back shape: a fit that moves nothing (0 iterations) returns its start exactly (a
    # model instance: the truth projected on the fine level's shape model)
    one = track.Tracker(m, backend="numpy", max_iters=0)
    start = one.fitter.shape_of(0, one.fitter.project(0, frames[0][1]))
    r = one.fit(frames[0][0], start)
    assert one.prescaled == 1
    np.testing.assert_allclose(r.shape, start, atol=1e-6)
    # a face at its training size is fitted as it is
    img, gt = clip()[0]
    t = track.Tracker(m, backend="numpy")
    assert t.step(img).tracked and t.prescaled == 0
    with pytest.raises(ValueError):
        track.Tracker(m, backend="numpy", max_face_scale=0)


def test_fit_batcher_runs_concurrent_fits_as_one_batch(tracking_model):
    """Two trackers' fits, each from its own thread, become one fit_batch with each caller's own
    result, equal to the fits one by one; a stream that leaves is not waited for; an error reaches
    every caller of its batch; one batcher serves one fitter."""
    import threading

    m = tracking_model
    frames = clip()
    alone = track.Tracker(m, backend="numpy")
    want = [alone.fitter.fit(img, gt) for img, gt in frames[:2]]
    b = track.FitBatcher(2, wait_s=60.0)  # no timeout within the test: the batch forms on the second face
    trackers = [track.Tracker(m, backend="numpy", batcher=b) for _ in range(2)]
    assert b.fitter is alone.fitter  # the cached fitter of the model and options
    got: list = [None, None]

    def one(k):
        got[k] = trackers[k].fit(frames[k][0], frames[k][1])

    threads = [threading.Thread(target=one, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert b.batches == 1 and b.fits == 2
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.shape, w.shape, atol=1e-6)
        assert g.quality == pytest.approx(w.quality, abs=1e-9) and g.iterations == w.iterations
    b.leave()  # one stream ended: the other's fit runs on its own at once
    r = trackers[0].fit(frames[2][0], frames[2][1])
    np.testing.assert_allclose(r.shape, alone.fitter.fit(frames[2][0], frames[2][1]).shape, atol=1e-6)
    assert b.batches == 2 and b.stats()["mean_batch"] == 1.5
    with pytest.raises(ValueError, match="one model"):
        track.Tracker(m, backend="numpy", batcher=b, robust="tukey")  # another fitter
    with pytest.raises(ValueError, match="expected"):
        b.fit(np.zeros((4, 4, 3, 1), np.uint8), frames[0][1])  # the fitter's own error, raised in the caller


def test_cut_signature_is_the_grey_histogram():
    """The integer grey of uint8 frames bins as the Rec. 601 float grey (16 bins of 16 levels)."""
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (97, 131, 4), dtype=np.uint8)
    a = img[::8, ::8].astype(np.float64)
    g = a[..., 0] * 0.299 + a[..., 1] * 0.587 + a[..., 2] * 0.114
    want = np.bincount(np.floor(g / 16).astype(int).ravel(), minlength=16) / g.size
    np.testing.assert_allclose(track.cut_signature(img), want, atol=1e-12)
    np.testing.assert_allclose(track.cut_signature(img[..., :3]), want, atol=1e-12)
    assert track.cut_signature(np.full((16, 16, 3), 255, np.uint8))[15] == 1.0
    assert track.cut_signature(np.zeros((16, 16), np.uint8))[0] == 1.0


# ---------------------------------------------------------------------------
# commands


def _write_mp4(path, frames, fps=10):
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = SIZE[1], SIZE[0], "yuv420p"
        s.codec_context.time_base = Fraction(1, fps)
        s.options = {"crf": "16"}
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            f.time_base = Fraction(1, fps)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)


def test_cli_track_writes_one_json_line_per_frame(tmp_path, model_file, capsys):
    frames = clip()
    video = tmp_path / "clip.mp4"
    _write_mp4(video, [f for f, _ in frames])
    out = tmp_path / "marks.jsonl"
    assert main(["track", str(model_file), str(video), "-o", str(out), "--backend", "numpy"]) == 0
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert [d["frame"] for d in lines] == list(range(len(frames)))
    for d, (_, gt) in zip(lines, frames):
        assert set(d) == {"frame", "tracked", "pts", "quality"}
        assert d["tracked"] is True and 0 <= d["quality"] < 1
        assert landmarks.normalised_error(np.asarray(d["pts"]), gt) < 0.03
    err = capsys.readouterr().err
    assert "track:" in err and f"{len(frames)}/{len(frames)} frames tracked" in err  # progress + summary
    # --quiet, --max-frames and smoothing; no temp file left behind
    out2 = tmp_path / "m2.jsonl"
    args = ["track", str(model_file), str(video), "-o", str(out2), "--quiet", "--max-frames", "3", "--smooth", "0.5"]
    assert main(args + ["--backend", "numpy"]) == 0
    assert len(out2.read_text().splitlines()) == 3 and capsys.readouterr().err == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4", "m2.jsonl", "marks.jsonl"]
    # errors: not a video, bad smoothing
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all")
    assert main(["track", str(model_file), str(bad), "-o", str(tmp_path / "x.jsonl"), "--quiet"]) != 0
    assert main(["track", str(model_file), str(video), "-o", str(tmp_path / "x.jsonl"), "--smooth", "2"]) == 2
    assert not (tmp_path / "x.jsonl").exists()


def test_cli_fit_writes_pts_and_json(tmp_path, model_file, capsys):
    import cv2

    frames = clip()
    paths = []
    for i in (0, 5):
        p = tmp_path / f"img{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(frames[i][0], cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    out = tmp_path / "out"
    assert main(["fit", str(model_file), *paths, "-o", str(out), "--json", "--backend", "numpy"]) == 0
    recs = [json.loads(s) for s in capsys.readouterr().out.splitlines()]
    assert [r["image"] for r in recs] == paths
    for r, i in zip(recs, (0, 5)):
        assert {"image", "ms", "iterations", "quality", "converged"} <= set(r)
        assert r["ms"] > 0 and r["iterations"] >= 1 and r["converged"] is True
        got = landmarks.read_pts(out / f"img{i}.pts")
        assert landmarks.normalised_error(got, frames[i][1]) < 0.03
    # from given starting shapes (projected onto the model), without --json
    init = tmp_path / "start.pts"
    landmarks.write_pts(init, frames[5][1] + [4.0, -3.0])
    out2 = tmp_path / "out2"
    assert main(["fit", str(model_file), paths[1], "--init", str(init), "-o", str(out2), "--backend", "numpy"]) == 0
    assert capsys.readouterr().out == ""
    assert landmarks.normalised_error(landmarks.read_pts(out2 / "img5.pts"), frames[5][1]) < 0.03
    # user errors: --init count, an image without a face
    assert main(["fit", str(model_file), *paths, "--init", str(init), "-o", str(out2)]) == 2
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full(SIZE + (3,), 90, np.uint8))
    rc = main(["fit", str(model_file), str(blank), "-o", str(out2), "--json", "--backend", "numpy"])
    io = capsys.readouterr()
    assert rc == 19 and "no face detected" in io.err and json.loads(io.out)["error"] == "no face detected"
    assert not (out2 / "blank.pts").exists()


def test_cli_bench_fit_json(capsys):
    args = ["bench", "fit", "--subjects", "alice", "--fits", "3", "--frames", "3", "--batch", "2", "--size", "240x320"]
    assert main(args + ["--backends", "numpy", "--json", "--quiet"]) == 0
    d = json.loads(capsys.readouterr().out)
    r = d["results"]["numpy"]
    for s in ("small", "large"):
        assert r[s]["fits"] == 3
        assert {"median", "p90"} <= set(r[s]["ms"]) and r[s]["ms"]["median"] > 0
        assert set(r[s]["error"]) >= {"mean", "median", "below_0.05"}
    # measured: every fit within 0.006 of the eye-corner distance, every frame tracked within 0.003
    assert r["small"]["error"]["median"] < 0.02 and r["large"]["error"]["below_0.05"] >= 2 / 3
    assert r["tracking"]["frames"] == 3 and r["tracking"]["tracked_fraction"] == 1.0
    assert r["tracking"]["error_max"] < 0.03
    assert d["config"]["size"] == [240, 320]
    assert main(["bench"]) == 2 and "name a benchmark" in capsys.readouterr().err
