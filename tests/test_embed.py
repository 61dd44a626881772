"""The push/pull embedding API (:mod:`pyengine.embed`): a producer thread
feeds, a consumer thread takes; every frame out, in order, identical to
``Engine.process``; errors, end of stream, full queues, no thread left behind."""

import asyncio
import threading
import time
from fractions import Fraction

import av
import numpy as np
import pytest

from pyengine.avatar.transfer import Avatar
from pyengine.embed import FrameStream, StreamClosed, StreamFull
from pyengine.engine import Engine
from pyengine.tools import synth

from .conftest import TRACK_SIZE

N_FRAMES = 60
COMPONENTS = ("face", "mouth", "nose", "right_eye", "left_eye")


@pytest.fixture(autouse=True)
def no_threads_left():
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 5
    while True:
        left = [t for t in threading.enumerate() if t not in before and t.name.startswith("pyengine")]
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert not left, f"threads left behind: {[t.name for t in left]}"


@pytest.fixture(scope="module")
def frames():
    return [rgb for rgb, _ in synth.performance("alice", n_frames=N_FRAMES, seed=1, size=TRACK_SIZE)]


def make_engine(tracking_model, subject_models):
    ogre = subject_models["ogre"]
    return Engine(tracking_model, Avatar(tracking_model, dict.fromkeys(COMPONENTS, ogre)))


def test_threads_feed_and_take_every_frame_in_order_as_process(tracking_model, subject_models, frames):
    engine = make_engine(tracking_model, subject_models)
    got, errors = [], []
    with engine.stream(queue_size=2) as stream:  # small queues: the producer waits for the steps

        def produce():
            try:
                for i, f in enumerate(frames):
                    assert stream.feed(f, meta={"i": i}) == i
                stream.close()
            except BaseException as e:  # noqa: BLE001
                errors.append(e)

        def consume():
            try:
                got.extend(stream.items())
            except BaseException as e:  # noqa: BLE001
                errors.append(e)

        threads = [threading.Thread(target=produce), threading.Thread(target=consume)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
    assert not errors, errors
    assert [m["i"] for _, m in got] == list(range(N_FRAMES))
    assert engine.stats()["frames_tracked"] >= N_FRAMES // 2  # the avatar really is drawn
    fresh = make_engine(tracking_model, subject_models)
    drawn = 0
    for (out, _), f in zip(got, frames):
        want = fresh.process(f)
        assert out.shape == f.shape and out.dtype == np.uint8
        np.testing.assert_array_equal(out, want)
        drawn += int(not np.array_equal(out, f))
    assert drawn == engine.stats()["frames_tracked"]
    assert stream.join(timeout=5)


def test_video_frames_keep_pts_and_rgba_keeps_layout(tracking_model, subject_models, frames):
    engine = make_engine(tracking_model, subject_models)
    vfs = []
    for i, f in enumerate(frames[:8]):
        vf = av.VideoFrame.from_ndarray(f, format="rgb24")
        vf.pts, vf.time_base = 1000 + 3 * i, Fraction(1, 90)
        vfs.append(vf)
    rgba = np.dstack([frames[8], np.full(frames[8].shape[:2], 255, np.uint8)])
    with engine.stream() as stream:
        for vf in vfs:
            stream.feed(vf)
        stream.feed(rgba)
    out = list(stream.frames())
    assert len(out) == 9
    assert [(o.pts, o.time_base) for o in out[:8]] == [(v.pts, v.time_base) for v in vfs]
    fresh = make_engine(tracking_model, subject_models)
    want = list(fresh.process_frames(vfs))
    for o, w in zip(out[:8], want):
        np.testing.assert_array_equal(o.to_ndarray(format="rgba"), w.to_ndarray(format="rgba"))
    assert out[8].shape == rgba.shape
    np.testing.assert_array_equal(out[8], fresh.process(rgba))


# ---- the policies, on processors that need no model


class Steps:
    """Two steps: add 1 to every pixel, then return the frame; fails at ``fail_at``."""

    def __init__(self, fail_at=None, gate=None):
        self.fail_at, self.gate = fail_at, gate
        self.entered = threading.Event()

        def first(rgba, index, state):
            self.entered.set()
            if self.gate is not None:
                self.gate.wait()
            if index == self.fail_at:
                raise RuntimeError(f"step failed at frame {index}")
            rgba[..., 0] += 1
            return index

        def second(rgba, index, state):
            assert state == index
            return rgba

        self.steps = [("first", first), ("second", second)]


def frame(i):
    return np.full((4, 6, 3), i, np.uint8)


def test_close_ends_the_iterator_after_the_last_frame():
    stream = FrameStream(Steps())
    for i in range(3):
        stream.feed(frame(i))
    stream.close()
    stream.close()  # a second close does nothing
    with pytest.raises(StreamClosed):
        stream.feed(frame(9))
    out = list(stream)
    assert [int(o[0, 0, 0]) for o in out] == [1, 2, 3] and [int(o[0, 0, 1]) for o in out] == [0, 1, 2]
    with pytest.raises(EOFError):
        stream.get(timeout=1)
    assert stream.join(timeout=5)


def test_step_error_reaches_consumer_after_earlier_frames_and_stops_producer():
    stream = FrameStream(Steps(fail_at=5), queue_size=2)
    fed, feed_error = [], []

    def produce():
        try:
            for i in range(50):
                fed.append(stream.feed(frame(i)))
            stream.close()
        except RuntimeError as e:
            feed_error.append(e)

    t = threading.Thread(target=produce)
    t.start()
    got = []
    with pytest.raises(RuntimeError, match="step failed at frame 5"):
        for o in stream.frames():
            got.append(int(o[0, 0, 1]))
    t.join(timeout=10)
    assert got == [0, 1, 2, 3, 4]
    assert feed_error and "frame 5" in str(feed_error[0])  # the producer is told, and stops
    with pytest.raises(RuntimeError, match="frame 5"):
        stream.feed(frame(0))
    assert stream.join(timeout=5)


def test_full_queue_blocks_then_raises_or_raises_at_once():
    gate = threading.Event()
    steps = Steps(gate=gate)
    stream = FrameStream(steps, queue_size=1)
    try:
        stream.feed(frame(0), block=False)
        assert steps.entered.wait(10)  # the first step holds frame 0, stuck
        n = 1
        with pytest.raises(StreamFull):
            for _ in range(20):  # its 1-frame input queue fills
                stream.feed(frame(n), block=False)
                n += 1
        assert n == 2
        t0 = time.monotonic()
        with pytest.raises(StreamFull):
            stream.feed(frame(n), timeout=0.3)
        assert 0.25 <= time.monotonic() - t0 < 3
        gate.set()  # room again: a blocking feed goes through
        stream.feed(frame(n), timeout=10)
        stream.close(timeout=10)
        assert [int(o[0, 0, 1]) for o in stream] == list(range(n + 1))
    finally:
        gate.set()
        stream.abort()


def test_abort_and_leaving_early_end_the_threads():
    stream = FrameStream(Steps())
    for i in range(5):
        stream.feed(frame(i))
    for _ in stream.frames():
        break  # leaving the iterator early aborts the stream
    with pytest.raises(StreamClosed):
        stream.feed(frame(0))
    assert stream.join(timeout=5)

    gate = threading.Event()
    with pytest.raises(KeyError):
        with FrameStream(Steps(gate=gate), queue_size=2) as s:  # the first step held at the gate
            for i in range(3):
                s.feed(frame(i))
            threading.Timer(0.2, gate.set).start()
            raise KeyError("the caller's error")  # leaving on an error aborts: the frames queued are dropped
    assert s.join(timeout=5)
    with pytest.raises(EOFError):
        s.get(timeout=1)

    idle = FrameStream(Steps())
    with pytest.raises(TimeoutError):
        idle.get(timeout=0.1)  # nothing fed yet
    idle.abort()
    assert idle.join(timeout=5)


def test_bad_frame_is_refused_in_the_callers_thread():
    with FrameStream(Steps()) as stream:
        with pytest.raises(ValueError, match="uint8"):
            stream.feed(np.zeros((4, 6, 3), np.float32))
        with pytest.raises(ValueError, match="got"):
            stream.feed(np.zeros((4, 6), np.uint8))
    assert list(stream) == []


def test_async_for():
    async def main():
        stream = FrameStream(Steps())
        for i in range(4):
            await stream.afeed(frame(i))
        stream.close()
        return [int(o[0, 0, 1]) async for o in stream.aframes()]

    assert asyncio.run(main()) == [0, 1, 2, 3]
