import os

import pytest

from pyengine.errors import (
    CodecError,
    CorruptVideoError,
    EmptyVideoError,
    InputFileError,
    NotAVideoError,
    NoVideoStreamError,
    UnsupportedVideoError,
)
from pyengine.video import pipeline

from .videos import probe, write_video


def test_identity_keeps_every_frame_timestamps_and_audio(tmp_path):
    src = tmp_path / "in.mp4"
    pts = write_video(src, n=40, audio=True)
    out = tmp_path / "out.mp4"
    stats = pipeline.run(src, out, progress=False, stats_path=str(tmp_path / "s.json"))
    assert stats.frames_in == stats.frames_out == 40
    got_pts, n_audio, _, size = probe(out)
    want_pts, n_audio_in, _, _ = probe(src)
    assert len(want_pts) == len(pts) == 40
    assert got_pts == want_pts
    assert n_audio == n_audio_in > 0
    assert size == (96, 64)
    assert (tmp_path / "s.json").exists()
    assert not [p for p in os.listdir(tmp_path) if ".partial" in p]


def test_variable_frame_rate_and_rotation_kept(tmp_path):
    src = tmp_path / "vfr.mp4"
    pts = write_video(src, n=25, audio=False, vfr=True, rotation=90)
    out = tmp_path / "o.mkv"
    pipeline.run(src, out, progress=False)
    want, _, rot_in, _ = probe(src)
    assert len(want) == len(pts) and rot_in == 90
    got, _, _, _ = probe(out)
    # matroska stores millisecond timestamps
    assert [round(float(t), 3) for t in got] == [round(float(t), 3) for t in want]
    out2 = tmp_path / "o.mp4"
    pipeline.run(src, out2, progress=False)
    got2, _, rot2, _ = probe(out2)
    assert got2 == want
    assert rot2 == 90


def test_missing_file(tmp_path):
    with pytest.raises(InputFileError, match="no such file"):
        pipeline.run(tmp_path / "nope.mp4", tmp_path / "o.mp4", progress=False)


def test_not_a_video(tmp_path):
    p = tmp_path / "notes.mp4"
    p.write_text("hello, this is not a video\n" * 50)
    with pytest.raises(NotAVideoError):
        pipeline.run(p, tmp_path / "o.mp4", progress=False)
    assert not (tmp_path / "o.mp4").exists()


def test_no_video_stream(tmp_path):
    import av
    import numpy as np

    p = tmp_path / "audio.m4a"
    c = av.open(str(p), "w", format="mp4")
    a = c.add_stream("aac", rate=48000)
    a.layout = "mono"
    for k in range(10):
        f = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        f.sample_rate, f.pts = 48000, k * 1024
        for pk in a.encode(f):
            c.mux(pk)
    for pk in a.encode():
        c.mux(pk)
    c.close()
    with pytest.raises(NoVideoStreamError):
        pipeline.run(p, tmp_path / "o.mp4", progress=False)


def test_truncated_file_processes_then_errors_and_leaves_no_output(tmp_path):
    src = tmp_path / "full.ts"
    write_video(src, n=60, audio=False, fmt="mpegts")
    data = src.read_bytes()
    cut = tmp_path / "cut.ts"
    cut.write_bytes(data[: len(data) // 2] + os.urandom(4000))
    out = tmp_path / "o.mp4"
    try:
        stats = pipeline.run(cut, out, progress=False)
    except CorruptVideoError as e:
        assert "cut.ts" in str(e)
        assert not out.exists()
    else:  # mpegts carries no frame count: a clean cut reads as a shorter stream
        assert 0 < stats.frames_out < 60 and out.exists()


def test_truncated_mp4_reports_frames(tmp_path):
    src = tmp_path / "full.mp4"
    write_video(src, n=60, audio=False, faststart=True)
    data = src.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "o.mp4"
    with pytest.raises(CorruptVideoError, match="truncated|damaged"):
        pipeline.run(cut, out, progress=False)
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if ".partial" in p]
    # with keep_partial: a valid file up to the last frame written
    with pytest.raises(CorruptVideoError):
        pipeline.run(cut, out, progress=False, keep_partial=True)
    got, _, _, _ = probe(out)
    assert 0 < len(got) < 60


def test_zero_frames(tmp_path):
    import av

    p = tmp_path / "empty.mkv"
    c = av.open(str(p), "w")
    v = c.add_stream("libx264", rate=30)
    v.width, v.height, v.pix_fmt = 64, 48, "yuv420p"
    c.start_encoding()
    c.close()
    assert p.stat().st_size > 0
    with pytest.raises((EmptyVideoError, NotAVideoError)):
        pipeline.run(p, tmp_path / "o.mp4", progress=False)


def test_too_large(tmp_path):
    # (odd sizes are written at their own size: tests/test_inputs.py)
    p2 = tmp_path / "big.mkv"
    write_video(p2, n=2, size=(2160, 3840), audio=False, codec="mpeg4")
    with pytest.raises(UnsupportedVideoError, match="over the limit"):
        pipeline.run(p2, tmp_path / "o.mp4", progress=False, max_pixels=1920 * 1080)


def test_unknown_codec(tmp_path):
    src = tmp_path / "in.mp4"
    write_video(src, n=3, audio=False)
    with pytest.raises(CodecError, match="unknown encoder"):
        pipeline.run(src, tmp_path / "o.mp4", codec="nosuchcodec", progress=False)
    assert not (tmp_path / "o.mp4").exists()
