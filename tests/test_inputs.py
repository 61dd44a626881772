"""Inputs FFmpeg decodes that are not plain 8-bit 4:2:0 at even sizes with
clean timestamps (issue 15): each test writes its own file with PyAV.

Packed B-frames (AVI, out-of-order timestamps), missing timestamps (raw
H.264), odd frame sizes, 10-bit, 4:2:2, 4:4:4, interlaced, rotated, variable
frame rate, several audio and subtitle streams. Every input frame must come
out, with strictly increasing timestamps, at the input's size.
"""

from __future__ import annotations

import json
from fractions import Fraction

import av
import numpy as np
import pytest

from pyengine.video import pipeline
from pyengine.video.io import choose_pix_fmt

from .videos import probe, write_video


def _frame(i: int, w: int, h: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.stack([(xx * 2 + i * 5) % 256, (yy * 3 + i * 7) % 256, (xx + yy + i) % 256], axis=2).astype(np.uint8)


def _decoded(path):
    """[(pts in seconds, pix_fmt, interlaced)] of every decoded video frame, (w, h)."""
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        out = [(f.pts * f.time_base, f.format.name, f.interlaced_frame) for f in c.decode(v)]
        return out, (v.codec_context.width, v.codec_context.height)


def _run(src, dst, tmp_path):
    stats_path = tmp_path / "stats.json"
    stats = pipeline.run(src, dst, progress=False, stats_path=str(stats_path))
    return stats, json.loads(stats_path.read_text())


def _strictly_increasing(ts) -> bool:
    return all(b > a for a, b in zip(ts, ts[1:]))


# --------------------------------------------------------------- timestamps


def write_packed_avi(path, n=60, size=(72, 96), fps=24, audio=True, images=None):
    """An AVI of MPEG-4 Part 2 with DivX-style *packed B-frames*: each P-frame
    shares its packet with the B-frame shown before it, and an N-VOP (a "not
    coded" frame) fills the B-frame's slot. FFmpeg decodes the frames in
    display order, with the packets' timestamps out of order (1, 3, 2, 5, 4,
    ...), as real DivX/Xvid files do."""
    h, w = size
    cc = av.CodecContext.create("mpeg4", "w")
    cc.width, cc.height, cc.pix_fmt = w, h, "yuv420p"
    cc.time_base, cc.framerate = Fraction(1, fps), Fraction(fps)
    cc.max_b_frames, cc.gop_size = 1, 12
    packets = []
    for i in range(n):
        img = _frame(i, w, h) if images is None else images[i]
        f = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuv420p")
        f.pts = i
        packets += [bytes(p) for p in cc.encode(f)]
    packets += [bytes(p) for p in cc.encode(None)]

    def vop_type(b):
        return "IPBS"[b[b.find(b"\x00\x00\x01\xb6") + 4] >> 6]

    nbits = max(1, (fps - 1).bit_length())  # vop_time_increment's width

    def nvop(t):  # P-VOP header, modulo_time_base 0, markers, vop_coded = 0, stuffing
        bits = "01" + "0" + "1" + format(t % fps, f"0{nbits}b") + "1" + "0" + "0"
        bits += "1" * (-len(bits) % 8)
        return b"\x00\x00\x01\xb6" + int(bits, 2).to_bytes(len(bits) // 8, "big")

    # the DivX user data that tells the decoder the B-frames are packed
    k = packets[0].find(b"\x00\x00\x01\xb6")
    packets[0] = packets[0][:k] + b"\x00\x00\x01\xb2DivX503b1393p" + packets[0][k:]
    slots, i = [], 0
    while i < len(packets):
        if i + 1 < len(packets) and vop_type(packets[i + 1]) == "B":
            slots += [packets[i] + packets[i + 1], nvop(i + 1)]
            i += 2
        else:
            slots.append(packets[i])
            i += 1
    c = av.open(str(path), "w", format="avi")
    v = c.add_stream("mpeg4", rate=fps)
    v.width, v.height, v.pix_fmt = w, h, "yuv420p"
    a = None
    if audio:
        a = c.add_stream("mp2", rate=48000)
        a.layout = "mono"
    c.start_encoding()
    audio_pts = 0
    for j, b in enumerate(slots):
        p = av.Packet(b)
        p.pts = p.dts = j
        p.time_base = Fraction(1, fps)
        p.stream = v
        p.is_keyframe = vop_type(b) == "I"
        c.mux(p)
        while a is not None and audio_pts < 48000 * (j + 1) // fps:  # interleaved, as real AVIs are
            af = av.AudioFrame.from_ndarray(np.zeros((1, 1152), np.int16), format="s16", layout="mono")
            af.sample_rate, af.pts = 48000, audio_pts
            audio_pts += 1152
            for q in a.encode(af):
                c.mux(q)
    if a is not None:
        for q in a.encode():
            c.mux(q)
    c.close()


def test_packed_b_frames_avi_out_of_order_timestamps(tmp_path):
    src = tmp_path / "packed.avi"
    write_packed_avi(src, n=60)
    with av.open(str(src)) as c:
        raw = [f.pts for f in c.decode(video=0)]
    assert len(raw) == 60 and not _strictly_increasing(raw)  # the bug's input: pts 1, 3, 2, 5, 4, ...
    out = tmp_path / "o.mp4"
    stats, st = _run(src, out, tmp_path)
    assert stats.frames_in == stats.frames_out == 60
    got, size = _decoded(out)
    ts = [t for t, _, _ in got]
    assert len(ts) == 60 and _strictly_increasing(ts)
    # put back in order: the decoder's frames carry the input's own timestamps, sorted
    # (mp4's time scale for a 1/24 time base is 1/12288: within a millisecond)
    assert np.abs(np.array(ts, float) - np.array(sorted(raw), float) / 24).max() < 1e-3
    assert size == (96, 72)
    assert st["input"]["timestamps_fixed"] > 0 and st["input"]["notes"]
    _, n_audio, _, _ = probe(out)
    assert n_audio > 0


def test_missing_timestamps_raw_h264(tmp_path):
    src = tmp_path / "raw.h264"
    write_video(src, n=20, audio=False, fmt="h264")
    with av.open(str(src)) as c:
        assert all(f.pts is None for f in c.decode(video=0))  # an elementary stream: no timestamps
    out = tmp_path / "o.mp4"
    stats, st = _run(src, out, tmp_path)
    assert stats.frames_out == 20
    got, size = _decoded(out)
    ts = [t for t, _, _ in got]
    assert len(ts) == 20 and _strictly_increasing(ts)
    assert ts[1] - ts[0] == Fraction(1, 25)  # a frame's duration at the guessed rate
    assert size == (96, 64)


# --------------------------------------------------------------- sizes and formats


@pytest.mark.parametrize(
    "size,pix_fmt",
    [((63, 95), "yuv444p"), ((63, 96), "yuv422p"), ((64, 95), "yuv444p")],
    ids=["odd-both", "odd-height", "odd-width"],
)
def test_odd_frame_size_written_at_its_own_size(tmp_path, size, pix_fmt):
    src = tmp_path / "odd.mkv"
    write_video(src, n=12, size=size, codec="mpeg4", audio=False)
    out = tmp_path / "o.mp4"
    stats, st = _run(src, out, tmp_path)
    assert stats.frames_out == 12
    got, (w, h) = _decoded(out)
    assert (h, w) == size and len(got) == 12
    assert {f for _, f, _ in got} == {pix_fmt}
    assert any("odd frame size" in n for n in st["input"]["notes"])


def write_format(path, pix_fmt, n=10, size=(64, 96), codec="libx264", flags=0, images=None):
    h, w = size
    c = av.open(str(path), "w")
    v = c.add_stream(codec, rate=25)
    v.width, v.height, v.pix_fmt = w, h, pix_fmt
    if flags:
        v.codec_context.flags |= flags
    for i in range(n):
        f = av.VideoFrame.from_ndarray(_frame(i, w, h) if images is None else images[i], format="rgb24")
        f.pts = i
        f.time_base = Fraction(1, 25)
        for p in v.encode(f):
            c.mux(p)
    for p in v.encode():
        c.mux(p)
    c.close()


@pytest.mark.parametrize("pix_fmt", ["yuv420p10le", "yuv422p", "yuv444p", "yuv422p10le"])
def test_bit_depth_and_chroma_kept(tmp_path, pix_fmt):
    src = tmp_path / f"{pix_fmt}.mkv"
    write_format(src, pix_fmt)
    out = tmp_path / "o.mp4"
    stats, st = _run(src, out, tmp_path)
    assert stats.frames_out == 10
    got, size = _decoded(out)
    assert len(got) == 10 and {f for _, f, _ in got} == {pix_fmt} and size == (96, 64)
    assert st["input"]["pix_fmt"] == st["input"]["pix_fmt_out"] == pix_fmt
    # processing is 8-bit RGBA: said once, on stderr and in the stats
    assert any("8 bits per channel" in n for n in st["input"]["notes"]) == ("10le" in pix_fmt)


def test_conversion_stated_when_encoder_cannot_keep_format(tmp_path, capfd):
    src = tmp_path / "422.mkv"
    write_format(src, "yuv422p")
    out = tmp_path / "o.avi"
    stats = pipeline.run(src, out, codec="mpeg4", progress=False)
    assert stats.frames_out == 10
    err = capfd.readouterr().err
    assert err.count("pixel format yuv422p written as yuv420p (mpeg4 cannot write yuv422p)") == 1
    assert choose_pix_fmt("mpeg4", ["yuv420p"], "yuv422p", 96, 64)[0] == "yuv420p"
    assert choose_pix_fmt("libx264", ["yuv420p", "yuv420p10le"], "yuv420p12le", 96, 64) == (
        "yuv420p10le", "pixel format yuv420p12le written as yuv420p10le (libx264 writes at most 10 bits here)")


def test_interlaced_kept(tmp_path):
    src = tmp_path / "interlaced.mkv"
    fl = av.codec.context.Flags
    write_format(src, "yuv420p", n=12, flags=int(fl.interlaced_dct | fl.interlaced_me))
    got_in, _ = _decoded(src)
    assert all(i for _, _, i in got_in)
    out = tmp_path / "o.mp4"
    stats, st = _run(src, out, tmp_path)
    assert stats.frames_out == 12 and st["input"]["interlaced"]
    got, size = _decoded(out)
    assert len(got) == 12 and all(i for _, _, i in got) and size == (96, 64)
    assert [t for t, _, _ in got] == [t for t, _, _ in got_in]


# --------------------------------------------------------------- metadata and streams


def test_rotated_270_kept(tmp_path):
    src = tmp_path / "rot.mp4"
    write_video(src, n=10, audio=False, rotation=-90)
    out = tmp_path / "o.mp4"
    stats, _ = _run(src, out, tmp_path)
    assert stats.frames_out == 10
    want, _, rot_in, size_in = probe(src)
    got, _, rot, size = probe(out)
    assert rot == rot_in == -90 and got == want and size == size_in


def test_variable_frame_rate_kept(tmp_path):
    src = tmp_path / "vfr.mp4"
    pts = write_video(src, n=20, audio=True, vfr=True)
    out = tmp_path / "o.mp4"
    stats, st = _run(src, out, tmp_path)
    assert stats.frames_out == 20 and st["input"]["timestamps_fixed"] == 0
    want, _, _, _ = probe(src)
    got, _, _, _ = probe(out)
    assert len(want) == len(pts) and got == want and len(set(np.diff([float(t) for t in got]).round(4))) > 1


def test_several_audio_and_subtitle_streams(tmp_path):
    src = tmp_path / "multi.mkv"
    c = av.open(str(src), "w")
    v = c.add_stream("libx264", rate=25)
    v.width, v.height, v.pix_fmt = 96, 64, "yuv420p"
    auds = []
    for codec, layout in (("aac", "mono"), ("mp2", "stereo")):
        a = c.add_stream(codec, rate=48000)
        a.layout = layout
        auds.append(a)
    # subtitle streams copied from .srt files (the subrip encoder needs an ASS header)
    srts, subs = [], []
    for j in range(2):
        (tmp_path / f"{j}.srt").write_text(
            "".join(f"{k + 1}\n00:00:0{k},000 --> 00:00:0{k},500\nline {k} of track {j}\n\n" for k in range(3))
        )
        srts.append(av.open(str(tmp_path / f"{j}.srt")))
        subs.append(c.add_stream_from_template(srts[j].streams.subtitles[0]))
    for i in range(25):
        f = av.VideoFrame.from_ndarray(_frame(i, 96, 64), format="rgb24")
        f.pts, f.time_base = i, Fraction(1, 25)
        for p in v.encode(f):
            c.mux(p)
    for p in v.encode():
        c.mux(p)
    for a in auds:
        fmt = a.codec_context.format.name
        n = a.codec_context.frame_size or 1024
        for k in range(0, 48000 - n, n):
            chans = 1 if a.layout.name == "mono" else 2
            shape = (chans, n) if fmt.endswith("p") else (1, n * chans)
            data = np.zeros(shape, np.float32 if "flt" in fmt else np.int16)
            af = av.AudioFrame.from_ndarray(data, format=fmt, layout=a.layout.name)
            af.sample_rate, af.pts = 48000, k
            for p in a.encode(af):
                c.mux(p)
        for p in a.encode():
            c.mux(p)
    for srt, s in zip(srts, subs):
        for p in srt.demux():
            if p.dts is not None:
                p.stream = s
                c.mux(p)
        srt.close()
    c.close()

    def streams(path):
        with av.open(str(path)) as cc:
            kinds = [(s.type, s.codec_context.name) for s in cc.streams]
            subs = [bytes(p) for p in cc.demux(subtitles=tuple(range(len(cc.streams.subtitles)))) if p.size]
            return kinds, subs

    kinds_in, subs_in = streams(src)
    assert [k for k, _ in kinds_in].count("audio") == 2 and [k for k, _ in kinds_in].count("subtitle") == 2
    out = tmp_path / "o.mkv"
    stats, _ = _run(src, out, tmp_path)
    assert stats.frames_out == 25
    kinds_out, subs_out = streams(out)
    assert sorted(kinds_out) == sorted(kinds_in)
    assert sorted(subs_out) == sorted(subs_in) and len(subs_in) == 6


# --------------------------------------------------------------- the real transfer


@pytest.fixture(scope="module")
def subjects(subject_models, tmp_path_factory):
    from pyengine.aam.model import save_model

    d = tmp_path_factory.mktemp("subjects")
    for name in ("alice", "ogre"):
        save_model(subject_models[name], d / f"{name}.npz")
    return d


@pytest.mark.parametrize("kind", ["packed-avi", "odd-size", "yuv422p10le"])
def test_pyengine_transfer_keeps_every_frame(tmp_path, subjects, kind):
    """``pyengine transfer`` (the real engine) on alice's performance as each
    kind of input: every frame out, at the input's size and format."""
    from pyengine.tools import synth
    from pyengine.tools.cli import main

    n = 8
    size = (241, 321) if kind == "odd-size" else (240, 320)
    images = [rgb for rgb, _ in synth.performance("alice", n_frames=n, seed=1, size=size)]
    if kind == "packed-avi":
        src, want_fmt = tmp_path / "in.avi", "yuv420p"
        write_packed_avi(src, n=n, size=size, images=images)
    else:
        src = tmp_path / "in.mkv"
        odd = kind == "odd-size"  # (libx264 cannot write the odd-size input: mpeg4 can)
        codec = "mpeg4" if odd else "libx264"
        write_format(src, "yuv420p" if odd else kind, n=n, size=size, images=images, codec=codec)
        want_fmt = "yuv444p" if kind == "odd-size" else kind
    out, stats = tmp_path / "out.mp4", tmp_path / "stats.json"
    rc = main(["transfer", str(src), "-o", str(out), "--source", str(subjects / "alice.npz"), "--avatar", "ogre",
               "--quiet", "--stats", str(stats)])  # fmt: skip
    assert rc == 0
    got, (w, h) = _decoded(out)
    assert len(got) == n and (h, w) == size and {f for _, f, _ in got} == {want_fmt}
    assert _strictly_increasing([t for t, _, _ in got])
    st = json.loads(stats.read_text())
    assert st["frames_out"] == n
    assert st["frames_tracked"] >= n // 2  # the avatar was drawn (at odd sizes too)
