"""Live streams (issue 15) end to end on real loopback sockets (127.0.0.1
only, free ports, every step bounded in time): a clip sent in real time as
mpegts over UDP into ``pyengine transfer``, its output received over UDP by a
thread, whole; the live stream's end (the sender stops: a read timeout) ends
the output cleanly with every frame (exit 0); the behind policies; clear
messages for what this FFmpeg cannot do. Timings are not asserted here (the
latency figure comes from ``pyengine bench live``)."""

import json
import os
import subprocess
import sys
import threading
import time
from fractions import Fraction

import av
import numpy as np
import pytest

from pyengine.aam.model import TrainingConfig, save_model, train
from pyengine.tools import synth
from pyengine.video import live
from pyengine.video.pipeline import run

SIZE = (240, 320)
N = 45  # 1.5 s at 30 fps


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    for name in ("alice", "ogre"):
        data = synth.training_set(name, 12, 0, size=SIZE)
        m = train([a for a, _ in data], [b for _, b in data], TrainingConfig(), name_hint=name, progress=False)
        save_model(m, d / f"{name}.npz")
    video = d / "alice.mp4"
    synth.write_performance(video, d / "alice.jsonl", "alice", n_frames=N, size=SIZE, audio=False)
    return d, video


def transfer(d, src, dst, *extra, stdin=None):
    """Start ``pyengine transfer`` (a process; the caller waits for it)."""
    args = [sys.executable, "-m", "pyengine", "transfer", str(src), "-o", str(dst), "--source", str(d / "alice.npz"),
            "--avatar", "ogre", "--quiet", *map(str, extra)]  # fmt: skip
    return subprocess.Popen(args, stdin=stdin, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def send_when_bound(proc, port, video):
    """Send ``video`` in real time to ``port`` once ``proc`` listens there."""
    assert live.wait_udp_bound(port, 60, alive=lambda: proc.poll() is None), proc.communicate(timeout=5)[1].decode()
    return live.send_realtime(video, f"udp://127.0.0.1:{port}?pkt_size=1316")


def finish(proc, timeout=30):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"transfer did not end: {err.decode()}") from None
    return proc.returncode, out, err.decode()


def bound_receiver(timeout=4.0):
    """A Receiver listening on a free port (another port is tried when the
    one picked was taken in between: the test does not depend on that race)."""
    error = None
    for _ in range(3):
        port = live.free_udp_port()
        rx = live.Receiver(f"udp://127.0.0.1:{port}", timeout=timeout, open_timeout=60)
        if rx.wait_bound(60):
            return rx, port
        rx.stop()
        rx.join(10)
        error = rx.error
    raise AssertionError(f"no receiver could listen on a free UDP port: {error}")


def decoded_pts(path):
    with av.open(str(path)) as c:
        return [f.pts * f.time_base for f in c.decode(video=0)]


def test_udp_in_udp_out_arrives_whole(assets, tmp_path):
    d, video = assets
    rx, pout = bound_receiver()
    pin = live.free_udp_port()  # not pout: the receiver holds it
    try:
        stats = tmp_path / "stats.json"
        # --behind wait: no frame is given up even on a loaded machine (the default, drop, is tested below)
        proc = transfer(d, f"udp://127.0.0.1:{pin}", f"udp://127.0.0.1:{pout}", "--timeout", "1.5",
                        "--behind", "wait", "--stats", stats)  # fmt: skip
        sent = send_when_bound(proc, pin, video)
        rc, _, err = finish(proc)
        assert rc == 0, err
        rx.join(15)
        assert not rx.is_alive() and rx.error is None
    finally:
        rx.stop()
    assert len(sent) == N
    s = json.loads(stats.read_text())
    assert s["live"] is True and s["behind"] == "wait" and s["frames_dropped"] == 0
    assert s["frames_in"] == s["frames_out"] == N and s["frames_tracked"] > 0
    assert s["latency_ms"]["frames"] == N and s["latency_ms"]["p95"] >= s["latency_ms"]["p50"] > 0
    assert "no input for 1.5 s" in s["live_end"]
    pts = [p for p, _ in rx.frames]
    assert len(pts) == N and all(b > a for a, b in zip(pts, pts[1:]))
    assert rx.size == (SIZE[1], SIZE[0])


def test_live_end_leaves_complete_file_default_drop(assets, tmp_path):
    d, video = assets
    pin = live.free_udp_port()
    out, stats = tmp_path / "live.mp4", tmp_path / "stats.json"
    proc = transfer(d, f"udp://127.0.0.1:{pin}", out, "--timeout", "1.5", "--stats", stats)
    send_when_bound(proc, pin, video)
    rc, _, err = finish(proc)
    assert rc == 0, err
    s = json.loads(stats.read_text())
    assert s["behind"] == "drop"  # the default for a live input
    assert s["frames_in"] == N and s["frames_out"] + s["frames_dropped"] == N and s["frames_out"] > 0
    pts = decoded_pts(out)  # playable, every frame written, timestamps increasing
    assert len(pts) == s["frames_out"] and all(b > a for a, b in zip(pts, pts[1:]))
    assert not [f for f in os.listdir(tmp_path) if ".partial" in f]


def test_stdin_live_to_stdout(assets, tmp_path):
    d, video = assets
    ts = tmp_path / "in.ts"
    with av.open(str(video)) as i, av.open(str(ts), "w", format="mpegts") as o:
        vs = o.add_stream_from_template(i.streams.video[0])
        for p in i.demux(i.streams.video[0]):
            if p.dts is not None:
                p.stream = vs
                o.mux(p)
    stats = tmp_path / "stats.json"
    with open(ts, "rb") as f:
        proc = transfer(d, "-", "-", "--live", "--behind", "wait", "--format", "mpegts", "--stats", stats, stdin=f)
        rc, data, err = finish(proc)
    assert rc == 0, err
    (tmp_path / "out.ts").write_bytes(data)
    assert len(decoded_pts(tmp_path / "out.ts")) == N
    s = json.loads(stats.read_text())
    assert s["live"] is True and s["frames_out"] == N and s["live_end"] == "end of stream"


def test_live_mpegts_with_audio_keeps_audio(tmp_path):
    """The short probe of a live MPEG-TS input still finds the audio's parameters: it is copied."""
    src = tmp_path / "a.mp4"
    synth.write_performance(src, tmp_path / "a.jsonl", "alice", n_frames=30, size=(120, 160), audio=True)
    pin, res = live.free_udp_port(), {}
    out = tmp_path / "out.ts"

    def go():
        try:
            res["stats"] = run(f"udp://127.0.0.1:{pin}", out, None, live=live.LiveConfig(timeout=1.0, open_timeout=20),
                               progress=False).as_dict()  # fmt: skip
        except BaseException as e:  # noqa: BLE001
            res["error"] = e

    th = threading.Thread(target=go, daemon=True)
    th.start()
    assert live.wait_udp_bound(pin, 60, alive=th.is_alive), res.get("error")
    with av.open(str(src)) as inp:  # video + audio, in real time
        o = av.open(f"udp://127.0.0.1:{pin}?pkt_size=1316", "w", format="mpegts", options=live.muxer_options("mpegts"))
        m = {s.index: o.add_stream_from_template(s) for s in inp.streams}
        t0 = time.perf_counter()
        for p in inp.demux():
            if p.dts is None:
                continue
            time.sleep(max(0.0, t0 + float(p.dts * p.time_base) - time.perf_counter()))
            p.stream = m[p.stream.index]
            o.mux(p)
        o.close()
    th.join(20)
    assert not th.is_alive() and "error" not in res, res
    assert res["stats"]["frames_out"] == 30 and res["stats"]["packets_copied"] > 0
    with av.open(str(out)) as c:
        assert [s.type for s in c.streams] == ["video", "audio"] and c.streams.audio[0].rate == 48000
        assert sum(1 for _ in c.decode(video=0)) == 30


class Slow:
    """A processor slower than real time (20 fps against 30): paints the frame black."""

    def __init__(self, seconds):
        self.steps = [("slow", self._slow)]
        self.seconds = seconds

    def _slow(self, rgba, index, state):
        time.sleep(self.seconds)
        rgba[..., :3] = 0
        return rgba


@pytest.mark.parametrize("policy", ["drop", "pass", "wait"])
def test_behind_policies(tmp_path, policy):
    src = tmp_path / "in.mp4"
    with av.open(str(src), "w") as c:  # 60 frames at 30 fps, read far faster than real time
        v = c.add_stream("libx264", rate=30)
        v.width, v.height, v.pix_fmt = 96, 64, "yuv420p"
        for i in range(60):
            f = av.VideoFrame.from_ndarray(np.full((64, 96, 3), 200, np.uint8), format="rgb24")
            f.pts, f.time_base = i, Fraction(1, 30)
            for p in v.encode(f):
                c.mux(p)
        for p in v.encode():
            c.mux(p)
    out = tmp_path / "out.mp4"
    st = run(src, out, Slow(0.05), progress=False, live=live.LiveConfig(behind=policy, late_ms=50)).as_dict()
    with av.open(str(out)) as c:
        frames = [(f.pts * f.time_base, f.to_ndarray(format="gray").mean()) for f in c.decode(video=0)]
    pts = [p for p, _ in frames]
    assert all(b > a for a, b in zip(pts, pts[1:])) and len(frames) == st["frames_out"]
    bright = sum(m > 100 for _, m in frames)  # frames that went out unprocessed
    if policy == "drop":
        assert st["frames_dropped"] > 0 and st["frames_out"] + st["frames_dropped"] == 60 and bright == 0
    elif policy == "pass":
        assert st["frames_passed"] > 0 and st["frames_out"] == 60 and bright == st["frames_passed"]
    else:
        assert st["frames_waited"] > 0 and st["frames_out"] == 60 and bright == 0


def test_live_messages(assets, tmp_path):
    d, video = assets
    proc = transfer(d, video, "udp://127.0.0.1:9", "--behind", "sometimes")
    rc, _, err = finish(proc)
    assert rc == 2 and "--behind" in err
    have = live.supported()
    if "srt" not in have["input_protocols"]:
        rc, _, err = finish(transfer(d, "srt://127.0.0.1:9", tmp_path / "o.mp4"))
        assert rc == 16 and "no 'srt' input protocol" in err and "Traceback" not in err
    if not (have["v4l2"] and os.path.exists("/dev/video0")):
        rc, _, err = finish(transfer(d, video, "/dev/video0"))
        assert rc in (3, 16) and ("v4l2loopback" in err or "video4linux2" in err) and "Traceback" not in err
        print("virtual camera skipped:", err.strip())


def test_virtual_camera(assets):
    """v4l2loopback through PyAV's v4l2 muxer, where the module and its device exist."""
    if not live.supported()["v4l2"]:
        pytest.skip("this PyAV's FFmpeg has no video4linux2 muxer (a PyAV built on a system FFmpeg has)")
    dev = next((f"/dev/{n}" for n in sorted(os.listdir("/dev")) if n.startswith("video")), None)
    if dev is None:
        pytest.skip("no v4l2loopback device (modprobe v4l2loopback)")
    d, video = assets
    rc, _, err = finish(transfer(d, video, dev, "--live", "--behind", "wait"))
    assert rc == 0, err


def test_receiver_thread_never_outlives_its_timeout():
    """The test tools themselves are bounded: a receiver with no sender ends."""
    rx = live.Receiver(f"udp://127.0.0.1:{live.free_udp_port()}", timeout=0.5, open_timeout=1.0)
    rx.join(10)
    assert not rx.is_alive() and rx.frames == []
    assert threading.active_count() < 50
