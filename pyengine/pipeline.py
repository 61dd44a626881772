"""The streaming engine (DESIGN §1, §8): decode ∥ track ∥ transfer ∥ composite ∥ encode.

Four threads joined by bounded queues, so memory stays flat however long the
stream is. Every input frame yields exactly one output frame with the same
``pts``; packets of the other streams (audio, subtitles) are remuxed in their
demux order without re-encoding.

Frames travel as ``(H, W, 4)`` uint8 RGBA arrays (decoded straight to RGBA,
encoded straight from it: the compositor draws into the very array the
decoder made, no frame is copied). The per-frame work is a *processor*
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
"""

from __future__ import annotations

import json
import os
import queue
import re
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import PyengineError
from .io import Reader, Writer, check_encoder, frame_to_rgba, rgba_to_frame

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
    packets_copied: int = 0
    wall_s: float = 0.0
    stages: dict = field(default_factory=dict)
    processor: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "packets_copied": self.packets_copied,
            "wall_s": round(self.wall_s, 4),
            "fps": round(self.frames_out / self.wall_s, 3) if self.wall_s > 0 else None,
            "stages_ms": {k: v.as_dict() for k, v in self.stages.items()},
        }
        d.update(self.processor)
        return d


class Progress:
    """A one-line progress bar on stderr (frames, fps, ETA, tracked %)."""

    def __init__(self, total: int, enabled: bool, label: str = ""):
        self.total = total
        self.enabled = enabled
        self.label = f"{label}: " if label else ""
        self.t0 = time.perf_counter()
        self.last = 0.0

    def update(self, done: int, tracked: int | None = None, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last < 0.25:
            return
        self.last = now
        el = max(now - self.t0, 1e-9)
        fps = done / el
        parts = [f"{done}" + (f"/{self.total}" if self.total else "") + " frames", f"{fps:6.1f} fps"]
        if self.total and fps > 0:
            parts.append(f"ETA {max(self.total - done, 0) / fps:5.1f} s")
        if tracked is not None and done:
            parts.append(f"tracked {100.0 * tracked / done:5.1f}%")
        bar = ""
        if self.total:
            n = int(30 * min(done / self.total, 1.0))
            bar = "[" + "#" * n + "." * (30 - n) + "] "
        sys.stderr.write("\r" + self.label + bar + "  ".join(parts) + "  ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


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


def run(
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
) -> RunStats:
    """Stream ``src`` through ``processor`` into ``dst``; returns the stats.

    On any error (or Ctrl-C) the output is removed (or, with
    ``keep_partial``, finished as a valid file up to the last frame written)
    and the error re-raised.
    """
    processor = processor or IdentityProcessor()
    kw = {} if max_pixels is None else {"max_pixels": max_pixels}
    reader = Reader(src, format=input_format, **kw)
    info = reader.info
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
        return Writer(
            dst,
            info,
            copy_streams=reader.others,
            codec=codec,
            crf=crf,
            preset=preset,
            format=output_format,
            threads=codec_threads,
            keep_partial=keep_partial,
            rotation=rotation,
        )

    def fail(e: BaseException) -> None:
        errors.append(e)
        stop.set()

    def decode():
        clock = stats.stages["decode"]
        q_out = queues[0]
        index = 0
        try:
            t = time.perf_counter()
            for kind, obj in reader.items():
                if kind == "video":
                    rgba = frame_to_rgba(obj)
                    clock.add(time.perf_counter() - t)
                    if not _put(q_out, ("video", index, obj, rgba, _START), stop):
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
            clock.add(time.perf_counter() - t)
            stats.frames_out += 1
            bar.update(stats.frames_out, tracked_fn() if tracked_fn else None)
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
        if hasattr(processor, "stats"):
            stats.processor = processor.stats()
        if stats_path:
            tmp = f"{stats_path}.tmp"
            with open(tmp, "w") as f:
                json.dump(stats.as_dict(), f, indent=1)
            os.replace(tmp, stats_path)
    if stats.frames_out != stats.frames_in:
        raise PyengineError(f"internal error: {stats.frames_in} frames in but {stats.frames_out} out", dst)
    return stats


# --------------------------------------------------------------------------
# The engine: source model + avatar -> avatar replacement, frame by frame


class Engine:
    """Puts an avatar's face on the person in each frame.

    ``source``: the source person's model (a :class:`~pyengine.model.Model`
    or a path). ``avatar``: an avatar spec (``"ogre"``,
    ``"face=ogre,mouth=goblin,eyes=joker"``) or a built
    :class:`~pyengine.transfer.Avatar`; spec names resolve to ``NAME.npz`` in
    ``subject_dir`` (default: the source model's directory).

    Use :meth:`process` on single frames (RGB or RGBA arrays, returned in
    the same layout), :meth:`process_frames` on a stream of
    ``av.VideoFrame`` (timestamps kept), or pass the engine to :func:`run`.
    Frames are expected in order: the tracker carries each fit into the next
    frame.
    """

    def __init__(
        self,
        source,
        avatar,
        *,
        subject_dir=None,
        mode: str = "clone",
        color: str = "pca",
        reference=None,
        compositor: str = "native",
        backend: str = "auto",
        device: str | None = None,
        smoothing: float = 0.3,
        compositor_threads: int = 1,
    ):
        from pathlib import Path

        from . import compose
        from .colour import load_reference
        from .model import Model, load_model
        from .track import Tracker
        from .transfer import Avatar

        if not isinstance(source, Model):
            if subject_dir is None:
                subject_dir = Path(source).resolve().parent
            source = load_model(source)
        self.source = source
        if isinstance(avatar, Avatar):
            self.avatar = avatar
        else:
            ref = load_reference(reference) if isinstance(reference, (str, os.PathLike)) else reference
            self.avatar = Avatar.from_spec(
                avatar, source, subject_dir=subject_dir, mode=mode, colour_method=color, reference=ref
            )
        if compositor not in compose.backends():
            raise ValueError(f"unknown compositor {compositor!r} (choose from {', '.join(compose.backends())})")
        self.compositor = compositor
        self.compositor_threads = compositor_threads
        self._compose = compose.composite
        self.tracker = Tracker(source, backend=backend, device=device, smoothing=smoothing)
        self.frames = 0
        self.tracked = 0
        self.redetected = 0
        self.failures: dict[str, int] = {}

    # ---- the pipeline steps (one thread each in `run`)
    @property
    def steps(self) -> list:
        return [("track", self._track), ("transfer", self._transfer), ("composite", self._composite)]

    def _track(self, rgba, index, state):
        r = self.tracker.step(rgba)
        self.frames += 1
        if not r.tracked:
            why = re.sub(r"[-+]?\d+(\.\d+)?", "N", r.reason)  # "quality 0.71 > 0.6" -> "quality N > N"
            self.failures[why] = self.failures.get(why, 0) + 1
            return None
        self.tracked += 1
        if r.source == "detect":
            self.redetected += 1
        return r.shape

    def _transfer(self, rgba, index, shape):
        return self.avatar.layers(rgba, shape)

    def _composite(self, rgba, index, layers):
        return self.render(rgba, layers)

    def analyse(self, rgb, index=None):
        """Track the face and transfer it: the layers to draw, or ``None``
        when no face is tracked in this frame."""
        shape = self._track(rgb, index, None)
        return None if shape is None else self._transfer(rgb, index, shape)

    def render(self, frame, layers):
        """Composite ``layers`` into ``frame``: an RGBA (H, W, 4) uint8
        C-contiguous frame is drawn into in place and returned; an RGB frame
        is copied into a new RGB result."""
        if frame.shape[2] == 4 and frame.flags.c_contiguous and frame.flags.writeable:
            self._compose(frame, layers, backend=self.compositor, threads=self.compositor_threads)
            return frame
        h, w = frame.shape[:2]
        out = np.empty((h, w, 4), dtype=np.uint8)
        out[..., :3] = frame[..., :3]
        out[..., 3] = frame[..., 3] if frame.shape[2] == 4 else 255
        self._compose(out, layers, backend=self.compositor, threads=self.compositor_threads)
        return out if frame.shape[2] == 4 else out[..., :3]

    # ---- embedding API
    def process(self, frame: np.ndarray) -> np.ndarray:
        """One frame in (``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA uint8), the
        same frame with the avatar out; unchanged where no face is tracked."""
        a = np.asarray(frame)
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (3, 4):
            raise ValueError(f"expected an (H, W, 3|4) uint8 frame, got {a.dtype} {a.shape}")
        layers = self.analyse(a)
        return a.copy() if layers is None else self.render(np.array(a, order="C", copy=True), layers)

    def process_frames(self, frames):
        """Generator: ``av.VideoFrame`` in, ``av.VideoFrame`` out (same pts)."""
        for f in frames:
            rgba = frame_to_rgba(f)  # a fresh array: drawn into in place
            layers = self.analyse(rgba)
            yield rgba_to_frame(rgba if layers is None else self.render(rgba, layers), f)

    def tracked_count(self) -> int:
        return self.tracked

    def stats(self) -> dict:
        return {
            "frames_tracked": self.tracked,
            "frames_skipped": self.frames - self.tracked,
            "frames_redetected": self.redetected,
            "detections": self.tracker.detections,
            "skip_reasons": dict(self.failures),
            "fit_backend": self.tracker.backend,
            "compositor": self.compositor,
            "avatar": self.avatar.label,
        }
