"""Small generated videos for the I/O tests (PyAV, no external files)."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np


def write_video(
    path,
    n=30,
    size=(64, 96),
    fps=30,
    audio=True,
    vfr=False,
    rotation=0,
    codec="libx264",
    fmt=None,
    faststart=False,
):
    """A moving-gradient video of ``n`` frames; returns the list of video pts."""
    h, w = size
    opts = {"movflags": "faststart"} if faststart else {}
    c = av.open(str(path), "w", format=fmt, options=opts)
    v = c.add_stream(codec, rate=fps)
    v.width, v.height, v.pix_fmt = w, h, "yuv420p"
    tb = Fraction(1, 90000) if vfr else Fraction(1, fps * 100)
    v.time_base = tb  # (the muxer may change v.time_base later: frames keep tb)
    v.codec_context.time_base = tb
    if rotation:
        v.set_display_rotation(rotation)
    a = None
    if audio:
        a = c.add_stream("aac", rate=48000)
        a.layout = "mono"
    yy, xx = np.mgrid[0:h, 0:w]
    pts_list = []
    t = 0
    rng = np.random.default_rng(0)
    for i in range(n):
        img = np.stack([(xx * 2 + i * 5) % 256, (yy * 3 + i * 7) % 256, (xx + yy + i) % 256], axis=2).astype(np.uint8)
        f = av.VideoFrame.from_ndarray(img, format="rgb24")
        if vfr:
            t += int(rng.choice([2000, 3000, 4500]))
            f.pts = t
        else:
            f.pts = i * 100
        f.time_base = tb
        pts_list.append(f.pts)
        for p in v.encode(f):
            c.mux(p)
    for p in v.encode():
        c.mux(p)
    if a is not None:
        dur = n / fps
        samples = int(48000 * dur)
        tt = np.arange(samples) / 48000.0
        tone = (0.3 * np.sin(2 * np.pi * 440 * tt)).astype(np.float32)
        for k in range(0, samples, 1024):
            chunk = tone[k : k + 1024]
            if len(chunk) < 1024:
                break
            af = av.AudioFrame.from_ndarray(chunk[None, :], format="fltp", layout="mono")
            af.sample_rate = 48000
            af.pts = k
            af.time_base = Fraction(1, 48000)
            for p in a.encode(af):
                c.mux(p)
        for p in a.encode():
            c.mux(p)
    c.close()
    return pts_list


def probe(path):
    """(sorted video timestamps in seconds (Fractions), n audio packets, rotation of first frame, (w, h))."""
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        n_audio = 0
        pts = []
        rot = None
        streams = [v] + list(c.streams.audio)
        for p in c.demux(streams):
            if p.stream.type == "audio":
                if p.dts is not None:
                    n_audio += 1
                continue
            for f in p.decode():
                pts.append(f.pts * f.time_base)
                if rot is None:
                    rot = f.rotation
        return sorted(pts), n_audio, rot, (v.codec_context.width, v.codec_context.height)
