"""The pipeline's thread switch interval (issue 14, ``pyengine.video.pipeline.GIL_SWITCH_S``): set
while a run is going, the interpreter's own setting back after it, counted across runs at once."""

import os
import sys
import threading

import pytest

from pyengine.errors import PyengineError
from pyengine.video import pipeline

CLIP = os.path.join(os.path.dirname(__file__), "data", "man_clip.mp4")


# (the interpreter keeps the interval in whole microseconds)


class _Recorder:
    """One step that notes the interpreter's switch interval on every frame."""

    def __init__(self):
        self.seen = []
        self.steps = [("look", self._look)]

    def _look(self, rgba, index, state):
        self.seen.append(sys.getswitchinterval())
        return rgba


@pytest.fixture
def default_interval():
    saved = sys.getswitchinterval()
    sys.setswitchinterval(0.005)  # CPython's default
    yield 0.005
    sys.setswitchinterval(saved)


def test_run_sets_the_interval_and_puts_it_back(tmp_path, default_interval, monkeypatch):
    monkeypatch.delenv("PYENGINE_SWITCH_INTERVAL", raising=False)
    rec = _Recorder()
    stats = pipeline.run(CLIP, str(tmp_path / "out.mp4"), rec, progress=False)
    assert stats.frames_out == len(rec.seen) > 0
    assert rec.seen == [pytest.approx(pipeline.GIL_SWITCH_S, abs=2e-6)] * len(rec.seen)
    assert sys.getswitchinterval() == pytest.approx(default_interval, abs=2e-6)


def test_the_environment_overrides_it(tmp_path, default_interval, monkeypatch):
    monkeypatch.setenv("PYENGINE_SWITCH_INTERVAL", "0")  # leave the interpreter's
    rec = _Recorder()
    pipeline.run(CLIP, str(tmp_path / "a.mp4"), rec, progress=False)
    assert rec.seen == [pytest.approx(default_interval, abs=2e-6)] * len(rec.seen)
    monkeypatch.setenv("PYENGINE_SWITCH_INTERVAL", "0.002")
    rec = _Recorder()
    pipeline.run(CLIP, str(tmp_path / "b.mp4"), rec, progress=False)
    assert rec.seen == [pytest.approx(0.002, abs=2e-6)] * len(rec.seen)
    monkeypatch.setenv("PYENGINE_SWITCH_INTERVAL", "fast")
    with pytest.raises(PyengineError, match="PYENGINE_SWITCH_INTERVAL='fast' is not a number"):
        pipeline.run(CLIP, str(tmp_path / "c.mp4"), _Recorder(), progress=False)
    assert sys.getswitchinterval() == pytest.approx(default_interval, abs=2e-6)


def test_never_raised_above_the_interpreters(default_interval):
    sys.setswitchinterval(0.0001)
    with pipeline.gil_switch_interval(0.0005):
        assert sys.getswitchinterval() == pytest.approx(0.0001, abs=2e-6)
    assert sys.getswitchinterval() == pytest.approx(0.0001, abs=2e-6)


def test_runs_at_once_keep_it_until_the_last_ends(default_interval):
    """Two holders in two threads, ended in turn (events, no timing): the first to end leaves it
    set, the last puts the interpreter's back."""
    entered, release_a, release_b = threading.Event(), threading.Event(), threading.Event()
    done_a = threading.Event()

    def holder(release, done=None):
        with pipeline.gil_switch_interval(0.0005):
            entered.set()
            release.wait(10)
        if done is not None:
            done.set()

    a = threading.Thread(target=holder, args=(release_a, done_a))
    a.start()
    entered.wait(10)
    entered.clear()
    b = threading.Thread(target=holder, args=(release_b,))
    b.start()
    entered.wait(10)
    release_a.set()
    done_a.wait(10)
    assert sys.getswitchinterval() == pytest.approx(0.0005, abs=2e-6)  # b still runs
    release_b.set()
    a.join(10)
    b.join(10)
    assert sys.getswitchinterval() == pytest.approx(default_interval, abs=2e-6)
