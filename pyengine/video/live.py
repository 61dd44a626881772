"""Live streams in and out (issue 15): what is live, how it is opened, when it
has ended, what happens when processing falls behind, and the latency clock.

* Live inputs: network streams (``udp://``, ``rtp://``, ``tcp://``,
  ``rtmp(s)://``, ``rtsp://``, and ``http(s)://`` or ``-`` (stdin) with
  ``--live``), and V4L2 cameras (``/dev/videoN``, where PyAV's FFmpeg has the
  ``video4linux2`` demuxer). A live input is opened with a read timeout; its
  end (EOF, a timeout, a disconnect) ends the output cleanly with everything
  so far kept.
* Live outputs: ``udp://`` / ``rtp://`` / ``tcp://`` (mpegts), ``rtmp(s)://``
  (flv), ``-`` (stdout) and a virtual camera (``/dev/videoN`` of
  v4l2loopback, through the ``video4linux2`` muxer, raw frames).
* Live mode (:class:`LiveConfig`): the encoder without lookahead or B-frames
  (x264 ``tune=zerolatency``), queues 2 frames deep, no frame-threaded
  decoding, and the :class:`Behind` policy for frames that arrive late.

This module imports no other stage module; :mod:`.io` and :mod:`.pipeline`
use it.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field
from fractions import Fraction

from ..errors import CodecError, InputFileError, UsageError

#: URL schemes whose streams are live (never a file with an end known in advance).
LIVE_SCHEMES = ("udp", "udplite", "rtp", "tcp", "rtmp", "rtmps", "rtmpt", "rtmpts", "rtsp", "srt")
#: URL schemes that may be either (a file over HTTP or a live HTTP stream): live with ``--live``.
MAYBE_LIVE_SCHEMES = ("http", "https")
#: The container each live output scheme gets when ``--format`` is not given.
OUTPUT_SCHEME_FORMATS = {
    "udp": "mpegts", "udplite": "mpegts", "rtp": "rtp_mpegts", "tcp": "mpegts", "srt": "mpegts",
    "rtmp": "flv", "rtmps": "flv", "rtmpt": "flv", "rtmpts": "flv", "http": "mpegts", "https": "mpegts",
}  # fmt: skip
#: The V4L2 (de)muxer's name in FFmpeg.
V4L2_FORMAT = "video4linux2"

BEHIND_POLICIES = ("drop", "pass", "wait")

_SCHEME = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://")
_DEVICE = re.compile(r"^/dev/video\d+$")


def scheme(url) -> str | None:
    """The URL's scheme in lower case (``None`` for a path or ``-``)."""
    m = _SCHEME.match(str(url))
    return m.group(1).lower() if m else None


def is_url(target) -> bool:
    return scheme(target) is not None


def is_device(target) -> bool:
    """A V4L2 device path (``/dev/videoN``)."""
    return bool(_DEVICE.match(str(target)))


def is_live_input(src) -> bool:
    """Live by default: network stream schemes and V4L2 cameras (stdin and
    http(s) may be files: live only with ``--live``)."""
    return scheme(src) in LIVE_SCHEMES or is_device(src)


def _ffmpeg_protocols(output: bool) -> set[str] | None:
    """The protocols PyAV's FFmpeg was built with (``None`` if they cannot be listed)."""
    try:
        import ctypes
        import glob

        import av

        libs = glob.glob(os.path.join(os.path.dirname(av.__file__), os.pardir, "av.libs", "libavformat*"))
        lib = ctypes.CDLL(libs[0]) if libs else ctypes.CDLL("libavformat.so")
        lib.avio_enum_protocols.restype = ctypes.c_char_p
        lib.avio_enum_protocols.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_int]
        op, names = ctypes.c_void_p(None), set()
        while True:
            n = lib.avio_enum_protocols(ctypes.byref(op), int(output))
            if not n:
                return names
            names.add(n.decode())
    except (OSError, AttributeError, IndexError):
        return None


def supported() -> dict:
    """What this PyAV's FFmpeg can do live: input/output protocols, V4L2 in/out."""
    import av

    fmts = av.formats_available
    return {
        "input_protocols": sorted(_ffmpeg_protocols(False) or ()),
        "output_protocols": sorted(_ffmpeg_protocols(True) or ()),
        "v4l2": V4L2_FORMAT in fmts,
        "formats": sorted(f for f in ("mpegts", "flv", "rtsp", "rtp", "rtp_mpegts", "sdp") if f in fmts),
    }


def check_protocol(target, output: bool) -> None:
    """A clear error for a URL whose protocol this FFmpeg lacks (e.g. srt without libsrt)."""
    s = scheme(target)
    if s is None or s == "rtsp":  # rtsp is a demuxer/muxer over tcp/udp
        return
    have = _ffmpeg_protocols(output)
    if have is not None and s not in have:
        what = "output" if output else "input"
        raise CodecError(
            f"this FFmpeg (inside PyAV) has no {s!r} {what} protocol (available: {', '.join(sorted(have))})",
            str(target),
        )


def check_v4l2(device, output: bool) -> None:
    """Raise a clear error when a V4L2 device (or FFmpeg's V4L2 support) is absent."""
    import av

    if V4L2_FORMAT not in av.formats_available:
        raise CodecError(
            f"this FFmpeg (inside PyAV) has no {V4L2_FORMAT} {'muxer' if output else 'demuxer'}: "
            "V4L2 cameras and v4l2loopback virtual cameras need a PyAV built against a system FFmpeg",
            str(device),
        )
    if not os.path.exists(device):
        hint = " (load the v4l2loopback kernel module: modprobe v4l2loopback)" if output else ""
        raise InputFileError(f"no such video device{hint}", str(device))


def output_target(dst, format: str | None) -> tuple[str, dict] | None:
    """For a live output (a URL or a V4L2 device): ``(container format, muxer
    options)``; ``None`` for a file or ``-``."""
    if is_device(dst):
        check_v4l2(dst, output=True)
        return V4L2_FORMAT, {}
    s = scheme(dst)
    if s is None:
        return None
    check_protocol(dst, output=True)
    fmt = format or OUTPUT_SCHEME_FORMATS.get(s)
    if fmt is None:
        raise UsageError(f"name the container of {dst} with --format (mpegts, flv)")
    return fmt, muxer_options(fmt)


def muxer_options(fmt: str) -> dict:
    """Muxer options that send each frame as soon as it is encoded."""
    opts = {"flush_packets": "1"}
    if fmt in ("mpegts", "rtp_mpegts"):
        # a PES length on video lets the receiver's demuxer hand the frame on at
        # once instead of waiting for the next frame's start
        opts["omit_video_pes_length"] = "0"
    return opts


def input_options(src, timeout: float, format: str | None = None) -> dict:
    """Demuxer/protocol options for a live input: a short probe, a read timeout.

    MPEG-TS over a network (the format probed, or ``format="mpegts"``) is
    demuxed without FFmpeg's H.264/HEVC parser: each PES packet is one whole
    frame, handed on as soon as it is complete (the parser would hold every
    frame until the next one starts: a frame of latency). A raw elementary
    stream needs the parser: name it (``--input-format h264``). The probe
    reads 50 ms of the stream."""
    opts = {"probesize": "500000", "analyzeduration": "200000"}
    s = scheme(src)
    if s in ("udp", "udplite", "rtp", "tcp", "srt") and format in (None, "mpegts"):
        # a short probe (50 ms: long enough for the audio's parameters): the
        # frames it reads come out in a burst, late by its length
        opts.update({"fflags": "+noparse+nofillin", "probesize": "20000", "analyzeduration": "50000",
                     "fpsprobesize": "0"})  # fmt: skip
    if s in ("udp", "udplite", "rtp"):
        opts.update({"overrun_nonfatal": "1", "fifo_size": "100000", "timeout": str(int(timeout * 1e6))})
    elif s in ("tcp", "http", "https"):
        opts["rw_timeout"] = str(int(timeout * 1e6))
    elif s == "rtsp":
        opts["timeout"] = str(int(timeout * 1e6))
    return opts


def encoder_options(codec: str, rate=None) -> dict:
    """No lookahead, no B-frames, a keyframe every 2 s (a receiver joining late)."""
    if codec == "rawvideo":
        return {}
    opts = {"g": str(max(1, round(2 * float(rate or 30))))}
    opts.update({"tune": "zerolatency"} if codec in ("libx264", "libx265") else {"bf": "0"})
    return opts


@dataclass(frozen=True)
class LiveConfig:
    """The live mode's settings (``pipeline.run(live=...)``)."""

    behind: str = "drop"  # what to do with a frame that arrives too late: drop | pass | wait
    late_ms: float = 100.0  # how late a frame may arrive before it counts as behind
    timeout: float = 5.0  # a live input that sends nothing for this long has ended (s)
    open_timeout: float = 30.0  # how long to wait for a live input to start (s)
    queue_size: int = 2

    def __post_init__(self):
        if self.behind not in BEHIND_POLICIES:
            raise UsageError(f"unknown --behind {self.behind!r} (choose from {', '.join(BEHIND_POLICIES)})")
        if not self.late_ms >= 0:
            raise UsageError("--late-ms must be >= 0")
        if not (self.timeout > 0 and self.open_timeout > 0):
            raise UsageError("--timeout and --open-timeout must be > 0")


class Lateness:
    """How late each frame arrives against the stream's own clock.

    A frame's lateness is ``arrival − (anchor + pts)``, where the anchor is
    the earliest ``arrival − pts`` seen so far: the most punctual frame is on
    time by definition, a burst of frames that were buffered (the input's
    probe at start) is early, and frames the pipeline could not take in time
    (the decoder blocked on a full queue) grow late.
    """

    def __init__(self):
        self.anchor: float | None = None

    def late_s(self, pts, time_base, arrival: float) -> float:
        if pts is None or time_base is None:
            return 0.0
        t = arrival - float(pts * Fraction(time_base))
        if self.anchor is None or t < self.anchor:
            self.anchor = t
        return t - self.anchor


@dataclass
class LatencyClock:
    """Per-frame latency, arrival (the decoder hands the frame on) → sent
    (the encoder's packet is muxed), and the behind policy's counts."""

    arrivals: dict = field(default_factory=dict)
    samples: list = field(default_factory=list)
    dropped: int = 0
    passed: int = 0
    waited: int = 0
    ended: str | None = None  # why the live input ended (None: its own EOF)

    def arrive(self, index: int, t: float) -> None:
        self.arrivals[index] = t

    def drop(self, index: int) -> None:
        self.arrivals.pop(index, None)
        self.dropped += 1

    def sent(self, index: int, t: float | None = None) -> None:
        a = self.arrivals.pop(index, None)
        if a is not None:
            self.samples.append((time.perf_counter() if t is None else t) - a)

    def as_dict(self, cfg: LiveConfig) -> dict:
        import numpy as np

        ms = np.asarray(self.samples, dtype=float) * 1000.0
        lat = {"frames": int(ms.size)}
        if ms.size:
            lat.update(
                p50=round(float(np.percentile(ms, 50)), 2),
                p95=round(float(np.percentile(ms, 95)), 2),
                max=round(float(ms.max()), 2),
            )
        return {
            "live": True,
            "behind": cfg.behind,
            "late_ms": cfg.late_ms,
            "frames_dropped": self.dropped,
            "frames_passed": self.passed,
            "frames_waited": self.waited,
            "latency_ms": lat,
            "live_end": self.ended or "end of stream",
        }


# --------------------------------------------------------------------------
# loopback tools: a real-time sender and a receiver (tests, ``bench live``)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nobody is bound to now (bind port 0, read it, let go)."""
    return free_udp_ports(1, host)[0]


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct UDP ports nobody is bound to now (all held at once while
    they are picked, so two calls in a row cannot return the same port)."""
    import contextlib
    import socket

    with contextlib.ExitStack() as stack:
        socks = [stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(n)]
        for s in socks:
            s.bind((host, 0))
        return [s.getsockname()[1] for s in socks]


def udp_port_bound(port: int, host: str = "127.0.0.1") -> bool:
    """Whether another socket holds ``port`` (our own bind fails)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return True
        return False


def wait_udp_bound(port: int, timeout: float, host: str = "127.0.0.1", alive=None) -> bool:
    """Wait until someone listens on ``port`` (``alive()`` False stops the wait)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if udp_port_bound(port, host):
            return True
        if alive is not None and not alive():
            return False
        time.sleep(0.05)
    return False


def send_realtime(path, url: str, stop=None) -> dict:
    """Remux ``path``'s video as mpegts to ``url`` at the pace of its
    timestamps (a live sender); returns ``{pts: send time}`` (perf_counter)."""
    import av

    sent: dict = {}
    with av.open(str(path)) as inp:
        vin = inp.streams.video[0]
        out = av.open(url, "w", format="mpegts", options=muxer_options("mpegts"))
        try:
            vout = out.add_stream_from_template(vin)
            t0 = first = None
            for pkt in inp.demux(vin):
                if pkt.dts is None:
                    continue
                if stop is not None and stop.is_set():
                    break
                ts = float(pkt.dts * vin.time_base)
                if t0 is None:
                    t0, first = time.perf_counter(), ts
                delay = t0 + (ts - first) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                pts = pkt.pts
                pkt.stream = vout
                out.mux(pkt)
                sent[pts] = time.perf_counter()
        finally:
            out.close()
    return sent


class Receiver:
    """Decode a live mpegts stream from ``url`` in a thread; ``frames`` are
    ``(pts, time received)`` (perf_counter) in decode order. It stops when
    the stream sends nothing for ``timeout`` s (or ``stop()``)."""

    def __init__(self, url: str, timeout: float = 3.0, open_timeout: float = 60.0):
        import threading

        self.url, self.timeout, self.open_timeout = url, timeout, open_timeout
        self.frames: list[tuple[int, float]] = []
        self.error: BaseException | None = None
        self.size: tuple[int, int] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pyengine-receiver", daemon=True)
        self._thread.start()

    def _run(self):
        import av

        try:
            c = av.open(
                self.url, options=input_options(self.url, self.timeout), timeout=(self.open_timeout, self.timeout)
            )
        except av.error.FFmpegError as e:
            self.error = e
            return
        try:
            v = c.streams.video[0]
            v.thread_type = "SLICE"
            for pkt in c.demux(v):
                for f in pkt.decode():
                    self.frames.append((f.pts, time.perf_counter()))
                    self.size = (f.width, f.height)
                if self._stop.is_set():
                    break
        except av.error.FFmpegError:
            pass  # the stream's end (the read timed out)
        finally:
            c.close()

    def wait_bound(self, timeout: float) -> bool:
        """Wait until the receiver listens on its port; False when it gave up
        (``error`` says why) or ``timeout`` s passed."""
        from urllib.parse import urlsplit

        u = urlsplit(self.url)
        return wait_udp_bound(u.port, timeout, u.hostname or "127.0.0.1", alive=self.is_alive)

    def stop(self):
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def is_alive(self) -> bool:
        return self._thread.is_alive()
