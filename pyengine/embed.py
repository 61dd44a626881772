"""Push/pull embedding: another program's capture loop feeds frames, its send
loop takes them back, each from its own threads.

:class:`FrameStream` (made by :meth:`pyengine.engine.Engine.stream`) runs the
processor's steps (the engine's *track* ∥ *transfer* ∥ *composite*, see
:mod:`pyengine.video.pipeline`) in one thread each, joined by bounded queues
as in :func:`pyengine.video.pipeline.run`: the throughput is the pipeline's
and memory stays flat, since a producer that outruns the steps waits (or is
told, ``block=False``) when the input queue is full.

Policies:

* :meth:`~FrameStream.feed` takes an ``(H, W, 3)`` RGB or ``(H, W, 4)`` RGBA
  uint8 array or an ``av.VideoFrame``; the frame is copied, so the caller may
  reuse its buffer at once. With ``block=True`` (the default) it waits for
  room, up to ``timeout`` seconds (``None``: as long as it takes), then
  raises :class:`StreamFull`; ``block=False`` raises at once when the queue
  is full. Safe to call from several threads (frames are processed in the
  order their ``feed`` calls went in).
* Frames come out of :meth:`~FrameStream.frames` / :meth:`~FrameStream.get`
  in the order they were fed, one for each, in the input's kind: an array in
  the same layout (like :meth:`Engine.process`), an ``av.VideoFrame`` with
  the input's ``pts`` and ``time_base``. Whatever ``meta`` went in with a
  frame comes out with it in :meth:`~FrameStream.items`.
* :meth:`~FrameStream.close` (or leaving the ``with`` block) is the end of
  the stream: the consumer's iterator ends after the last frame, and the
  threads end. Leaving the ``with`` block on an exception, or
  :meth:`~FrameStream.abort`, drops the frames in flight and ends the
  threads at once; so does breaking out of :meth:`~FrameStream.frames`.
* An error in a step reaches the consumer after the frames before it (the
  frame that failed and those behind it are dropped); ``feed`` raises it too
  from then on, so the producer stops.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time

import av
import numpy as np

from .errors import PyengineError
from .video.io import frame_to_rgba, rgba_to_frame
from .video.pipeline import processor_steps

__all__ = ["FrameStream", "StreamClosed", "StreamFull"]

_END = object()  # end of stream, travels behind the last frame
_START = object()  # the state a frame enters the first step with
_POLL = 0.05  # seconds between checks of the stop conditions while waiting


class StreamFull(PyengineError, queue.Full):
    """``feed`` found no room in the input queue (``block=False``, or after ``timeout``)."""


class StreamClosed(PyengineError):
    """``feed`` after ``close`` / ``abort``."""


class FrameStream:
    """Frames pushed in with :meth:`feed`, pulled out processed with :meth:`frames`.

    ``processor``: an :class:`~pyengine.engine.Engine` (or any processor
    :func:`pyengine.video.pipeline.run` takes). ``queue_size``: the bound of
    each queue between the threads (the input queue included), in frames.
    See the module docstring for the policies.
    """

    def __init__(self, processor, *, queue_size: int = 8):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self._steps = processor_steps(processor)
        self._queues = [queue.Queue(maxsize=queue_size) for _ in range(len(self._steps) + 1)]
        self._feed_lock = threading.Lock()
        self._get_lock = threading.Lock()
        self._closed = False  # no more feeds (close / abort)
        self._ended = False  # the consumer has seen the end (or the error)
        self._abort = threading.Event()
        self._error: BaseException | None = None
        self._error_step: int | None = None  # the step that failed: those before it stop
        self._index = 0
        self._threads = [
            threading.Thread(target=self._work, args=(k,), name=f"pyengine-stream-{name}", daemon=True)
            for k, (name, _) in enumerate(self._steps)
        ]
        for th in self._threads:
            th.start()

    # ---- the producer's side
    def feed(self, frame, meta=None, *, block: bool = True, timeout: float | None = None) -> int:
        """Queue ``frame`` (with ``meta``, given back by :meth:`items`);
        returns its index in the stream. Raises :class:`StreamFull` (see the
        module docstring), :class:`StreamClosed` after :meth:`close`, or the
        error a step raised."""
        if isinstance(frame, av.VideoFrame):
            rgba, kind = frame_to_rgba(frame), frame  # a fresh array: drawn into in place
        else:
            a = np.asarray(frame)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] not in (3, 4):
                raise ValueError(f"expected an (H, W, 3|4) uint8 frame or an av.VideoFrame, got {a.dtype} {a.shape}")
            if a.shape[2] == 4:
                rgba = np.array(a, order="C", copy=True)
            else:
                rgba = np.empty(a.shape[:2] + (4,), dtype=np.uint8)
                rgba[..., :3] = a
                rgba[..., 3] = 255
            kind = a.shape[2]
        deadline = None if timeout is None else time.monotonic() + timeout
        if not self._feed_lock.acquire(blocking=block, timeout=-1 if timeout is None or not block else timeout):
            raise StreamFull("the stream's input queue is full")
        try:
            self._check_feed()
            index = self._index
            item = ("frame", index, kind, meta, rgba, _START)
            if not self._put(0, item, -1, block, deadline, feeding=True):
                raise StreamFull("the stream's input queue is full")
            self._index += 1
            return index
        finally:
            self._feed_lock.release()

    def close(self, timeout: float | None = None) -> None:
        """End of stream: no more :meth:`feed`; the consumer's iterator ends
        after the last frame fed. Waits for room in the input queue (up to
        ``timeout``, then raises :class:`StreamFull`); a second call does
        nothing."""
        deadline = None if timeout is None else time.monotonic() + timeout
        if not self._feed_lock.acquire(timeout=-1 if timeout is None else timeout):
            raise StreamFull("the stream's input queue is full")
        try:
            if self._closed:
                return
            if self._error is None and not self._abort.is_set():
                if not self._put(0, _END, -1, True, deadline, feeding=True):
                    raise StreamFull("the stream's input queue is full")
            self._closed = True
        finally:
            self._feed_lock.release()

    def abort(self, timeout: float = 5.0) -> None:
        """Stop now: the frames in flight are dropped, :meth:`feed` raises
        :class:`StreamClosed`, the consumer's iterator ends; waits up to
        ``timeout`` seconds for the threads to end."""
        self._abort.set()
        self._closed = True
        self.join(timeout)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the stream's threads to end (after the consumer has taken
        the last frame, or an :meth:`abort`); ``True`` if they all did."""
        deadline = None if timeout is None else time.monotonic() + timeout
        for th in self._threads:
            th.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        return not any(th.is_alive() for th in self._threads)

    def __enter__(self) -> FrameStream:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # ---- the consumer's side
    def get_item(self, timeout: float | None = None):
        """The next processed frame and its ``meta``, as ``(frame, meta)``.
        Raises :class:`EOFError` after the last frame (or an :meth:`abort`),
        :class:`TimeoutError` when none came within ``timeout`` seconds, or
        the error a step raised."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._get_lock:
            if self._ended:
                raise EOFError("end of stream")
            q = self._queues[-1]
            while True:
                try:
                    item = q.get(timeout=_POLL)
                    break
                except queue.Empty:
                    if self._abort.is_set():
                        self._ended = True
                        raise EOFError("end of stream (aborted)") from None
                    if deadline is not None and time.monotonic() >= deadline:
                        raise TimeoutError(f"no frame within {timeout} s") from None
            if item is _END:
                self._ended = True
                self.join(5.0)
                raise EOFError("end of stream")
            if item[0] == "error":
                self._ended = True
                self.abort()
                raise item[1]
            _, _, kind, meta, rgba, _ = item
        if isinstance(kind, av.VideoFrame):
            return rgba_to_frame(rgba, kind), meta
        return (rgba if kind == 4 else rgba[..., :3]), meta

    def get(self, timeout: float | None = None):
        """The next processed frame (see :meth:`get_item`)."""
        return self.get_item(timeout)[0]

    def items(self):
        """Generator of ``(frame, meta)``, in order, until the end of the
        stream; re-raises a step's error. Leaving it early aborts the stream."""
        try:
            while True:
                try:
                    yield self.get_item()
                except EOFError:
                    return
        finally:
            if not self._ended:
                self.abort()

    def frames(self):
        """Generator of the processed frames, in order (see :meth:`items`)."""
        for frame, _ in self.items():
            yield frame

    def __iter__(self):
        return self.frames()

    async def aframes(self):
        """``async for`` over the processed frames (each wait in a worker
        thread, so the event loop is not blocked)."""
        try:
            while True:
                try:
                    item = await asyncio.to_thread(self.get_item)
                except EOFError:
                    return
                yield item[0]
        finally:
            if not self._ended:
                self.abort()

    async def afeed(self, frame, meta=None) -> int:
        """:meth:`feed` from a coroutine (waits for room in a worker thread)."""
        return await asyncio.to_thread(self.feed, frame, meta)

    # ---- the threads
    def _check_feed(self) -> None:
        if self._error is not None:
            raise self._error
        if self._closed or self._abort.is_set():
            raise StreamClosed("feed() after close()")

    def _stopped(self, k: int) -> bool:
        """Whether the thread of step ``k`` (-1: the producer) is to stop waiting."""
        return self._abort.is_set() or (self._error_step is not None and self._error_step > k)

    def _put(self, qi: int, item, k: int, block: bool, deadline: float | None, feeding: bool = False) -> bool:
        q = self._queues[qi]
        while True:
            if feeding:
                self._check_feed_waiting()
            elif self._stopped(k):
                return False
            try:
                wait = _POLL if deadline is None else min(_POLL, max(0.0, deadline - time.monotonic()))
                q.put(item, block=block and wait > 0, timeout=wait if block and wait > 0 else None)
                return True
            except queue.Full:
                if not block or (deadline is not None and time.monotonic() >= deadline):
                    return False

    def _check_feed_waiting(self) -> None:
        if self._error is not None:
            raise self._error
        if self._abort.is_set():
            raise StreamClosed("the stream was aborted")

    def _work(self, k: int) -> None:
        _, fn = self._steps[k]
        q_in = self._queues[k]
        last = k == len(self._steps) - 1
        while True:
            try:
                item = q_in.get(timeout=_POLL)
            except queue.Empty:
                if self._stopped(k):
                    return
                continue
            if item is _END or item[0] == "error":
                self._put(k + 1, item, k, True, None)
                return
            tag, index, kind, meta, rgba, state = item
            if state is not None:  # None: no face in this frame, it passes through
                try:
                    state = fn(rgba, index, None if state is _START else state)
                except BaseException as e:  # noqa: BLE001 - forwarded to the consumer
                    self._error, self._error_step = e, k
                    self._put(k + 1, ("error", e), k, True, None)
                    return
                if last and state is not None:
                    rgba, state = state, None
            if not self._put(k + 1, (tag, index, kind, meta, rgba, state), k, True, None):
                return
