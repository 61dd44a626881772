"""The streaming engine (DESIGN §1, §8): decode ∥ track ∥ transfer ∥ composite ∥ encode.

Threads (decode, one per processor step, encode: five for the Engine) joined
by bounded queues, so memory stays flat however long the stream is. Every
input frame yields exactly one output frame with the same
``pts``; packets of the other streams (audio, subtitles) are remuxed in their
demux order without re-encoding.

Frames travel as ``(H, W, 4)`` uint8 RGBA arrays: a view of the plane of
the decoded frame's one RGBA conversion (:func:`~pyengine.video.io.frame_to_rgba`),
which the compositor draws into in place and the encoder gets wrapped, not
copied (:func:`~pyengine.video.io.rgba_to_frame`); each frame has its own
buffer, and nothing here keeps it once the frame is encoded. The per-frame work is a *processor*
whose ``steps`` are ``(name, fn)`` pairs, each run in its own thread between
decode and encode: ``fn(rgba, index, state) -> state``. The first step gets
``state=None``; a step that returns ``None`` means "no face here": the later
steps are skipped and the frame passes through unchanged; the last step
returns the output frame (drawing in place is allowed: the array belongs to
the pipeline). The engine's steps are *track* (fit the AAM, from the last
frame's fit) ∥ *transfer* (Eq. 9–17 → layers) ∥ *composite* (Rust). A
processor with ``analyse(rgba, index)`` and ``render(rgba, state)`` instead
gets those two as its steps. A processor may also expose ``stats()`` (a dict
merged into ``--stats``) and ``tracked_count()`` (for the progress bar).

For a part of a stream (a ``pyengine batch`` segment) :func:`run` takes two
hooks: ``timestamps`` gives each decoded frame its output pts (or leaves it
out), ``warmup`` marks the frames that only warm the processor up (the
tracker's fit crosses into the first frame written).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import av

from ..errors import CorruptVideoError, PyengineError
from ..progress import Progress
from . import live as live_mod
from .io import Reader, VideoInfo, Writer, check_encoder, frame_to_rgba, rgba_to_frame

_END = object()


_START = object()  # the state a frame enters the first step with


class IdentityProcessor:
    """Passes every frame through (the codec-only ceiling): no steps."""

    steps: list = []


def processor_steps(processor) -> list:
    """The processor's ``(name, fn)`` steps, one thread each (see the module
    docstring); a processor with only ``analyse``/``render`` gets two."""
    steps = getattr(processor, "steps", None)
    if steps is not None:
        return list(steps)
    return [
        ("analyse", lambda rgba, index, state: processor.analyse(rgba, index)),
        ("composite", lambda rgba, index, state: processor.render(rgba, state)),
    ]


@dataclass
class StageClock:
    """Accumulated wall time of one stage."""

    name: str
    seconds: float = 0.0
    count: int = 0

    def add(self, dt: float) -> None:
        self.seconds += dt
        self.count += 1

    def as_dict(self) -> dict:
        ms = 1000.0 * self.seconds
        return {"total_ms": round(ms, 3), "ms_per_frame": round(ms / self.count, 4) if self.count else None}


@dataclass
class RunStats:
    frames_in: int = 0
    frames_out: int = 0
    frames_warmup: int = 0  # decoded and given to the first step only (``warmup``), not written
    frames_left_out: int = 0  # decoded, neither processed nor written (``timestamps`` gave None)
    frames_dropped: int = 0  # live mode, ``behind="drop"``: arrived too late, not written
    packets_copied: int = 0
    wall_s: float = 0.0
    stages: dict = field(default_factory=dict)
    processor: dict = field(default_factory=dict)
    live: dict = field(default_factory=dict)  # live mode: policy counts, latency p50/p95
    input: dict = field(default_factory=dict)  # pixel formats, timestamps fixed, notes (video/io.py)

    def as_dict(self) -> dict:
        d = {
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "packets_copied": self.packets_copied,
            "wall_s": round(self.wall_s, 4),
            "fps": round(self.frames_out / self.wall_s, 3) if self.wall_s > 0 else None,
            "stages_ms": {k: v.as_dict() for k, v in self.stages.items()},
        }
        if self.frames_warmup or self.frames_left_out:
            d["frames_warmup"], d["frames_left_out"] = self.frames_warmup, self.frames_left_out
        d.update(self.live)
        if self.input:
            d["input"] = self.input
        d.update(self.processor)
        return d


def _put(q: queue.Queue, item, stop: threading.Event) -> bool:
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _get(q: queue.Queue, stop: threading.Event):
    while True:
        try:
            return q.get(timeout=0.1)
        except queue.Empty:
            if stop.is_set():
                return _END


def _put_within(q: queue.Queue, item, seconds: float) -> bool:
    try:
        q.put(item, timeout=seconds)
        return True
    except queue.Full:
        return False


#: The interpreter's thread switch interval while a pipeline runs (issue 14): a stage thread that
#: comes back from a call that released the GIL (a native kernel, PyAV's conversion and codec calls)
#: waits for it until the thread holding it lets go, at the latest after this interval; CPython's
#: default of 5 ms left the 1080p pipeline's threads waiting (py-spy: a fifth of the transfer and
#: composite steps' time and a tenth of the encoder's in that wait) with a core idle; in
#: alternated runs on the loaded 2-core machine 0.5–1 ms gave the 1080p stream ~20 % more frames
#: a second in most pairs and 480p no fewer, though not in every series (docs/BENCHMARKS.md,
#: session 8: to be confirmed idle). ``PYENGINE_SWITCH_INTERVAL`` (seconds; 0: leave the
#: interpreter's) overrides it. Never raised above the interpreter's own setting.
GIL_SWITCH_S = 0.0005

_switch_lock = threading.Lock()
_switch_state = {"users": 0, "saved": None}


def switch_interval_s() -> float:
    """The switch interval :func:`run` uses (``PYENGINE_SWITCH_INTERVAL`` or :data:`GIL_SWITCH_S`;
    0 or less: none, the interpreter's own)."""
    raw = os.environ.get("PYENGINE_SWITCH_INTERVAL")
    if raw is None or raw.strip() == "":
        return GIL_SWITCH_S
    try:
        return float(raw)
    except ValueError:
        raise PyengineError(f"PYENGINE_SWITCH_INTERVAL={raw!r} is not a number of seconds") from None


@contextlib.contextmanager
def gil_switch_interval(seconds: float):
    """``sys.setswitchinterval(seconds)`` while any pipeline runs in this process (counted, so
    runs in several threads at once keep it until the last ends, then the interpreter's own
    setting is back); ``seconds`` <= 0 or above the current setting changes nothing."""
    with _switch_lock:
        if _switch_state["users"] == 0:
            _switch_state["saved"] = sys.getswitchinterval()
            if 0 < seconds < _switch_state["saved"]:
                sys.setswitchinterval(seconds)
        _switch_state["users"] += 1
    try:
        yield
    finally:
        with _switch_lock:
            _switch_state["users"] -= 1
            if _switch_state["users"] == 0:
                sys.setswitchinterval(_switch_state["saved"])


def _run(
    src,
    dst,
    processor=None,
    *,
    input_format: str | None = None,
    output_format: str | None = None,
    codec: str = "libx264",
    crf: int | None = None,
    preset: str | None = None,
    codec_threads: int = 0,
    keep_partial: bool = False,
    max_pixels: int | None = None,
    progress: bool | None = None,
    stats_path: str | None = None,
    queue_size: int = 8,
    output_info: VideoInfo | None = None,
    timestamps: Callable[[av.VideoFrame], int | None] | None = None,
    warmup: Callable[[av.VideoFrame], bool] | None = None,
    on_frame: Callable[[int], None] | None = None,
    live: live_mod.LiveConfig | None = None,
) -> RunStats:
    """Stream ``src`` through ``processor`` into ``dst``; returns the stats. (Called as
    :func:`run`, which sets the interpreter's switch interval meanwhile: :data:`GIL_SWITCH_S`.)

    On any error (or Ctrl-C) the output is removed (or, with
    ``keep_partial``, finished as a valid file up to the last frame written)
    and the error re-raised.

    For writing a part of the stream (``pyengine batch`` segments):
    ``output_info`` describes the output video stream (frame size, time base,
    rate; default: the input's). ``timestamps(frame)`` gives each decoded
    frame its output pts, in ``output_info``'s time base, or ``None`` to leave
    it out (neither processed nor written). ``warmup(frame)`` (asked of the
    frames not left out, before ``timestamps`` retimes them) marks a frame
    that only warms the processor up: it goes through the first step (the
    tracker, which carries its fit on to the next frame) and is not written.
    ``on_frame(n)`` is called after each frame written with the count so far.
    Without these every frame is processed and written with its own pts.

    ``live`` (a :class:`~pyengine.video.live.LiveConfig`) runs in live mode:
    the input is opened with a read timeout and its end (EOF, timeout,
    disconnect) finishes the output with every frame so far; queues are
    ``live.queue_size`` deep; the encoder has no lookahead or B-frames; a
    frame that arrives more than ``live.late_ms`` behind the stream's clock
    and is not taken by the pipeline within one frame's time is dropped
    (``behind="drop"``: not written, the later timestamps stay
    increasing), sent on without processing (``"pass"``: the real face), or
    waited for (``"wait"``); per-frame latency (decoded → muxed) goes into
    the stats.
    """
    processor = processor or IdentityProcessor()
    kw = {} if max_pixels is None else {"max_pixels": max_pixels}
    clock_live = live_mod.LatencyClock() if live is not None else None
    if live is not None:
        if live_mod.is_device(src):
            live_mod.check_v4l2(src, output=False)
            input_format = input_format or live_mod.V4L2_FORMAT
        live_mod.check_protocol(src, output=False)
        kw["options"] = live_mod.input_options(src, live.timeout, input_format)
        kw["timeout"] = (live.open_timeout, live.timeout)
        queue_size = min(queue_size, live.queue_size)
        if preset is None and codec == "libx264":
            preset = "veryfast"
    reader = Reader(src, format=input_format, **kw)
    if live is not None:
        reader.video.thread_type = "SLICE"  # frame threads would hold frames back
        reader.reorder_depth = 0  # a live stream's timestamps are not sorted by holding frames back
    info = reader.info
    out_info = output_info or info
    if progress is None:
        progress = sys.stderr.isatty()
    steps = processor_steps(processor)
    names = ["decode", *(n for n, _ in steps), "encode"]
    stats = RunStats(stages={n: StageClock(n) for n in names})
    stop = threading.Event()
    errors: list[BaseException] = []
    # one bounded queue between each pair of neighbouring threads
    queues = [queue.Queue(maxsize=queue_size) for _ in range(len(steps) + 1)]
    writer_box: dict = {}
    bar = Progress(info.frames, progress)
    check_encoder(codec, output_format)  # a bad codec name fails before any work

    def make_writer(rotation: float) -> Writer:
        # made at the first frame, which carries the rotation to keep
        w = Writer(
            dst,
            out_info,
            copy_streams=reader.others,
            codec=codec,
            crf=crf,
            preset=preset,
            format=output_format,
            threads=codec_threads,
            keep_partial=keep_partial,
            rotation=rotation,
            interlaced=bool(reader.interlaced),
            encoder_options=live_mod.encoder_options(codec, out_info.rate) if live is not None else None,
        )
        if live is not None:
            w.video.thread_type = "SLICE"  # frame-threaded encoding holds frames back (2 at 2 cores)
        return w

    def fail(e: BaseException) -> None:
        errors.append(e)
        stop.set()

    def source():
        if live is None:
            yield from reader.items()
            return
        try:
            yield from reader.items()
        except CorruptVideoError as e:
            if reader.frames_decoded == 0:
                raise
            # a live stream's end (timeout, disconnect, EOF): the output is complete
            why = str(e)
            clock_live.ended = f"no input for {live.timeout:g} s" if "exit requested" in why else why
            try:
                for f in reader.video.decode(None):  # the frames the decoder still holds (B-frames)
                    reader.frames_decoded += 1
                    yield "video", f
            except av.error.FFmpegError:
                pass

    def decode():
        clock = stats.stages["decode"]
        q_out = queues[0]
        index = 0
        lateness = live_mod.Lateness() if live is not None else None
        grace = float(1 / info.rate) if info.rate else 1 / 30  # one frame's time
        try:
            t = time.perf_counter()
            for kind, obj in source():
                if kind == "video":
                    what = "video"
                    late = False
                    if live is not None:
                        arrival = time.perf_counter()
                        late = lateness.late_s(obj.pts, obj.time_base, arrival) * 1000.0 > live.late_ms
                    if timestamps is not None:
                        pts = timestamps(obj)
                        if pts is None:
                            stats.frames_left_out += 1
                            t = time.perf_counter()
                            continue
                    if warmup is not None and warmup(obj):
                        what = "warm"
                    if timestamps is not None:
                        obj.pts, obj.time_base = pts, out_info.time_base  # the output frame copies them
                    rgba = frame_to_rgba(obj)
                    clock.add(time.perf_counter() - t)
                    item = (what, index, obj, rgba, _START)
                    if live is not None:
                        clock_live.arrive(index, arrival)
                        # behind: late against the stream's clock and the pipeline does not take
                        # the frame within one frame's time (a frame late for another reason, e.g.
                        # the input's own buffering, goes on while the pipeline has room)
                        if late and not _put_within(q_out, item, grace):
                            if live.behind == "drop":
                                clock_live.drop(index)
                                stats.frames_dropped += 1
                                t = time.perf_counter()
                                continue
                            if live.behind == "pass":
                                clock_live.passed += 1
                                item = (what, index, obj, rgba, None)  # not processed: the real face
                            else:
                                clock_live.waited += 1
                            if not _put(q_out, item, stop):
                                return
                        elif not late and not _put(q_out, item, stop):
                            return
                    elif not _put(q_out, item, stop):
                        return
                    index += 1
                elif not _put(q_out, ("packet", obj), stop):
                    return
                t = time.perf_counter()
        except BaseException as e:  # noqa: BLE001 - forwarded to the main thread
            # frames before the damage are still processed: the error travels
            # behind them in the queue
            _put(q_out, ("error", e), stop)
            return
        _put(q_out, _END, stop)

    def stage(k: int):
        name, fn = steps[k]
        clock = stats.stages[name]
        q_in, q_out = queues[k], queues[k + 1]
        last = k == len(steps) - 1

        def work():
            try:
                while True:
                    item = _get(q_in, stop)
                    if item is not _END and item[0] == "warm" and k == 0:
                        # a warm-up frame: the first step only, then it is dropped
                        _, index, frame, rgba, state = item
                        t = time.perf_counter()
                        fn(rgba, index, None)
                        clock.add(time.perf_counter() - t)
                        item = ("warm",)
                    if item is _END or item[0] != "video":
                        if not _put(q_out, item, stop) or item is _END or item[0] == "error":
                            return
                        continue
                    _, index, frame, rgba, state = item
                    if state is not None:  # None: no face in this frame, it passes through
                        t = time.perf_counter()
                        state = fn(rgba, index, None if state is _START else state)
                        clock.add(time.perf_counter() - t)
                        if last and state is not None:
                            rgba, state = state, None
                    if not _put(q_out, ("video", index, frame, rgba, state), stop):
                        return
            except BaseException as e:  # noqa: BLE001
                fail(e)

        work.__name__ = name
        return work

    threads = [
        threading.Thread(target=f, name=f"pyengine-{f.__name__}", daemon=True)
        for f in [decode, *(stage(k) for k in range(len(steps)))]
    ]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    pending_packets = []
    clock = stats.stages["encode"]
    tracked_fn = getattr(processor, "tracked_count", None)
    try:
        while True:
            item = _get(queues[-1], stop)
            if item is _END:
                break
            kind = item[0]
            if kind == "error":
                raise item[1]
            if kind == "warm":
                stats.frames_warmup += 1
                continue
            if kind == "packet":
                w = writer_box.get("w")
                if w is None:
                    pending_packets.append(item[1])
                else:
                    w.write_packet(item[1])
                    stats.packets_copied += 1
                continue
            _, index, frame, out, _ = item
            w = writer_box.get("w")
            if w is None:
                w = writer_box["w"] = make_writer(getattr(frame, "rotation", 0) or 0)
                for p in pending_packets:
                    w.write_packet(p)
                    stats.packets_copied += 1
                pending_packets.clear()
            t = time.perf_counter()
            w.write(rgba_to_frame(out, frame))
            t1 = time.perf_counter()
            clock.add(t1 - t)
            if clock_live is not None:
                clock_live.sent(index, t1)
            stats.frames_out += 1
            bar.update(stats.frames_out, tracked_fn() if tracked_fn else None)
            if on_frame is not None:
                on_frame(stats.frames_out)
        if errors:
            raise errors[0]
        stats.frames_in = reader.frames_decoded
        w = writer_box.get("w")
        if w is None:  # cannot happen: the reader raises EmptyVideoError first
            raise PyengineError("no frames were written", dst)
        t = time.perf_counter()
        w.close(ok=True)
        clock.seconds += time.perf_counter() - t
    except BaseException:
        stop.set()
        w = writer_box.get("w")
        if w is not None:
            try:
                w.close(ok=False)
            except PyengineError:
                pass
        raise
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=5)
        reader.close()
        stats.wall_s = time.perf_counter() - t0
        bar.update(stats.frames_out, tracked_fn() if tracked_fn else None, force=True)
        bar.close()
        w = writer_box.get("w")
        stats.input = {
            "pix_fmt": info.pix_fmt,
            "pix_fmt_out": w.pix_fmt if w is not None else None,
            "interlaced": bool(reader.interlaced),
            "timestamps_fixed": reader.timestamps_fixed,
            "notes": reader.notes + (w.notes if w is not None else []),
        }
        if hasattr(processor, "stats"):
            stats.processor = processor.stats()
        if clock_live is not None:
            stats.live = clock_live.as_dict(live)
        if stats_path:
            tmp = f"{stats_path}.tmp"
            with open(tmp, "w") as f:
                json.dump(stats.as_dict(), f, indent=1)
            os.replace(tmp, stats_path)
    if stats.frames_out != stats.frames_in - stats.frames_warmup - stats.frames_left_out - stats.frames_dropped:
        raise PyengineError(f"internal error: {stats.frames_in} frames in but {stats.frames_out} out", dst)
    return stats


@functools.wraps(_run)
def run(*args, **kw) -> RunStats:
    # the arguments and what it does: _run's (its signature and docstring are this function's); the
    # interpreter's switch interval at switch_interval_s() meanwhile
    with gil_switch_interval(switch_interval_s()):
        return _run(*args, **kw)
