"""`pyengine transfer` and the Engine API end to end on real files (synthetic
subjects at 320x240 to keep it quick): every frame out with its timestamp,
audio remuxed, pipes, bad input with a clear one-line error and a distinct
exit code, interruption leaving no output."""

import os
import signal
import subprocess
import sys
import time

import av
import numpy as np
import pytest

from pyengine.aam.model import TrainingConfig, save_model, train
from pyengine.engine import Engine
from pyengine.tools import synth

from .videos import probe, write_video

SIZE = (240, 320)
AVATAR = "face=ogre,mouth=goblin,nose=ogre,eyes=ogre"


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline")
    for name in ("alice", "ogre", "goblin"):
        data = synth.training_set(name, 12, 0, size=SIZE)
        m = train([a for a, _ in data], [b for _, b in data], TrainingConfig(), name_hint=name, progress=False)
        save_model(m, d / f"{name}.npz")
    video = d / "alice.mp4"
    synth.write_performance(video, d / "alice.jsonl", "alice", n_frames=24, size=SIZE, audio=True)
    return d, video


def cli(*args, stdin=None, env=None):
    e = dict(os.environ, **(env or {}))
    return subprocess.run(
        [sys.executable, "-m", "pyengine", *map(str, args)], input=stdin, capture_output=True, env=e, timeout=300
    )


def one_line_error(r):
    err = r.stderr.decode()
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_transfer_file_to_file_keeps_frames_timestamps_audio(assets, tmp_path):
    d, video = assets
    out = tmp_path / "out.mp4"
    stats = tmp_path / "stats.json"
    r = cli("transfer", video, "-o", out, "--source", d / "alice.npz", "--avatar", AVATAR, "--stats", stats, "--quiet")
    assert r.returncode == 0, r.stderr.decode()
    got, n_audio, _, size = probe(out)
    want, n_audio_in, _, size_in = probe(video)
    assert got == want and size == size_in and n_audio == n_audio_in > 0
    import json

    s = json.loads(stats.read_text())
    assert s["frames_out"] == 24 and s["frames_tracked"] >= 20
    assert set(s["stages_ms"]) == {"decode", "track", "transfer", "composite", "encode"}
    # the avatar really is drawn: tracked frames differ from the input around the face
    with av.open(str(video)) as a, av.open(str(out)) as b:
        fa = next(a.decode(video=0)).to_ndarray(format="rgb24").astype(int)
        fb = next(b.decode(video=0)).to_ndarray(format="rgb24").astype(int)
    assert np.abs(fa - fb).mean() > 3.0


def test_transfer_stdin_to_stdout_mpegts_and_fragmented_mp4(assets, tmp_path):
    d, video = assets
    ts = tmp_path / "in.ts"
    with av.open(str(video)) as i, av.open(str(ts), "w", format="mpegts") as o:
        vs = o.add_stream_from_template(i.streams.video[0])
        as_ = o.add_stream_from_template(i.streams.audio[0])
        for p in i.demux():
            if p.dts is None:
                continue
            p.stream = vs if p.stream.type == "video" else as_
            o.mux(p)
    r = cli("transfer", "-", "-o", "-", "--source", d / "alice.npz", "--avatar", "ogre", "--format", "mp4",
            "--subjects", d, "--quiet", stdin=ts.read_bytes())  # fmt: skip
    assert r.returncode == 0, r.stderr.decode()
    out = tmp_path / "out.mp4"
    out.write_bytes(r.stdout)
    got, n_audio, _, _ = probe(out)
    want, n_audio_in, _, _ = probe(ts)
    assert len(got) == len(want) == 24 and n_audio > 0
    # and the fragmented mp4 back in through a pipe, out as matroska
    r2 = cli("transfer", "-", "-o", "-", "--source", d / "alice.npz", "--avatar", "ogre", "--format", "matroska",
             "--quiet", stdin=out.read_bytes())  # fmt: skip
    assert r2.returncode == 0, r2.stderr.decode()
    mkv = tmp_path / "o.mkv"
    mkv.write_bytes(r2.stdout)
    assert len(probe(mkv)[0]) == 24


def test_bad_inputs_give_one_line_errors_and_distinct_codes(assets, tmp_path):
    d, video = assets
    base = ["--source", d / "alice.npz", "--avatar", AVATAR, "--quiet"]
    text = tmp_path / "notes.mp4"
    text.write_text("not a video\n" * 100)
    audio_only = tmp_path / "a.mkv"
    with av.open(str(video)) as i, av.open(str(audio_only), "w") as o:
        s = o.add_stream_from_template(i.streams.audio[0])
        for p in i.demux(i.streams.audio[0]):
            if p.dts is not None:
                p.stream = s
                o.mux(p)
    cut = tmp_path / "cut.mp4"
    full = tmp_path / "full.mp4"
    write_video(full, n=60, size=(64, 96), audio=False, faststart=True)
    cut.write_bytes(full.read_bytes()[: int(full.stat().st_size * 0.6)])
    empty = tmp_path / "empty.mkv"
    c = av.open(str(empty), "w")
    v = c.add_stream("libx264", rate=30)
    v.width, v.height, v.pix_fmt = 64, 48, "yuv420p"
    c.start_encoding()
    c.close()
    big = tmp_path / "4k.mkv"
    write_video(big, n=1, size=(2160, 3840), codec="mpeg4", audio=False)
    bad_model = tmp_path / "bad.npz"
    bad_model.write_bytes((d / "alice.npz").read_bytes()[:5000])
    cases = {
        "missing": ([tmp_path / "nope.mp4", *base], 3, "no such file"),
        "not a video": ([text, *base], 11, "not a video"),
        "no video stream": ([audio_only, *base], 12, "no video stream"),
        "truncated": ([cut, *base], 13, "truncated"),
        "zero frames": ([empty, *base], None, ""),
        # (odd sizes are written at their own size: tests/test_inputs.py)
        "4K": ([big, *base], 15, "over the limit"),
        "codec": ([video, *base, "--codec", "nosuchcodec"], 16, "unknown encoder"),
        "model": ([video, "--source", bad_model, "--avatar", AVATAR, "--quiet"], 6, "bad.npz"),
        "avatar": ([video, "--source", d / "alice.npz", "--avatar", "face=nobody", "--quiet"], 7, "nobody"),
        "component": ([video, "--source", d / "alice.npz", "--avatar", "ears=ogre", "--quiet"], 7, "ears"),
    }
    codes = {}
    for what, (args, code, needle) in cases.items():
        out = tmp_path / f"out-{what.replace(' ', '_')}.mp4"
        r = cli("transfer", args[0], "-o", out, *args[1:])
        line = one_line_error(r)
        assert r.returncode != 0, what
        if code is not None:
            assert r.returncode == code, (what, r.returncode, line)
        assert needle in line, (what, line)
        assert not out.exists(), what
        assert not [p for p in os.listdir(tmp_path) if ".partial" in p], what
        codes[what] = r.returncode
    assert codes["zero frames"] in (11, 14)


def test_interrupt_leaves_no_output(assets, tmp_path):
    d, video = assets
    long = tmp_path / "long.mp4"
    write_video(long, n=3000, size=(240, 320), audio=False)
    out = tmp_path / "o.mp4"
    p = subprocess.Popen(
        [sys.executable, "-m", "pyengine", "transfer", str(long), "-o", str(out), "--source", str(d / "alice.npz"),
         "--avatar", "ogre", "--quiet"], stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.time() + 60
    while time.time() < deadline and not [f for f in os.listdir(tmp_path) if ".partial" in f]:
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err.decode()
    assert "Traceback" not in err.decode()
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if ".partial" in f]


def test_engine_api_process_and_frames(assets):
    d, video = assets
    eng = Engine(d / "alice.npz", "ogre")
    with av.open(str(video)) as c:
        frames = [f for _, f in zip(range(6), c.decode(video=0))]
    rgb = frames[0].to_ndarray(format="rgb24")
    out = eng.process(rgb)
    assert out.shape == rgb.shape and out.dtype == np.uint8 and np.abs(out.astype(int) - rgb).mean() > 1
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)])
    out4 = eng.process(rgba)
    assert out4.shape == rgba.shape and (out4[..., 3] == 255).all()
    outs = list(eng.process_frames(frames))
    assert [f.pts for f in outs] == [f.pts for f in frames]
    with pytest.raises(ValueError):
        eng.process(rgb.astype(np.float32))
    assert eng.stats()["frames_tracked"] >= 6


def test_run_warmup_and_timestamp_map(tmp_path):
    """The hooks batch segments use: frames the timestamp map leaves out are
    neither processed nor written; warm-up frames go through the first step
    only and are not written; the others are written with the mapped pts, in
    ``output_info``'s time base."""
    from dataclasses import replace
    from fractions import Fraction

    from pyengine.video import pipeline
    from pyengine.video.io import Reader

    src = tmp_path / "in.mp4"
    write_video(src, n=30, size=(64, 96), audio=False)
    seen = {"first": [], "last": []}

    def number(frame):  # the input frame's number (30 fps)
        return round(frame.pts * frame.time_base * 30)

    def first(rgba, index, state):
        seen["first"].append(index)
        return index

    def last(rgba, index, state):
        seen["last"].append(index)
        return rgba

    class Steps:
        steps = [("first", first), ("last", last)]

    reader = Reader(src)
    out_info = replace(reader.info, time_base=Fraction(1, 210))
    reader.close()
    done = []
    out = tmp_path / "out.mp4"
    stats = pipeline.run(
        src, out, Steps(), crf=0, progress=False, output_info=out_info,
        timestamps=lambda f: None if not 5 <= number(f) < 25 else (number(f) - 10) * 7,
        warmup=lambda f: number(f) < 10, on_frame=done.append,
    )  # fmt: skip
    assert (stats.frames_in, stats.frames_out, stats.frames_warmup, stats.frames_left_out) == (30, 15, 5, 10)
    assert seen["first"] == list(range(20)) and seen["last"] == list(range(5, 20)) and done == list(range(1, 16))
    d = stats.as_dict()
    assert d["frames_warmup"] == 5 and d["frames_left_out"] == 10
    with av.open(str(src)) as c:
        want = [f.to_ndarray(format="rgb24").astype(int) for f in c.decode(video=0)][10:25]
    with av.open(str(out)) as c:
        got = [(f.pts * f.time_base, f.to_ndarray(format="rgb24").astype(int)) for f in c.decode(video=0)]
    assert [t for t, _ in got] == [Fraction(k, 30) for k in range(15)]
    for k, (_, img) in enumerate(got):  # the right frames (not their neighbours), almost lossless
        diffs = [np.abs(img - w).mean() for w in want]
        assert int(np.argmin(diffs)) == k and diffs[k] < 2.0, (k, diffs[k])
    # without the hooks every frame is processed and written with its own pts
    seen["first"].clear()
    stats = pipeline.run(src, tmp_path / "all.mp4", Steps(), progress=False)
    assert (stats.frames_out, stats.frames_warmup, stats.frames_left_out) == (30, 0, 0) and len(seen["first"]) == 30
    assert "frames_warmup" not in stats.as_dict()
