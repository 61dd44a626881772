"""Test data shared by the whole session: models trained once, frames rendered once.

Training is most of the suite's set-up time, and several modules need the
same models, so they are made here once per session and every test that asks
gets the same objects. Tests must not change them: every array in them is
read-only, and when the session ends each model is compared with a digest
taken when it was made (a test that replaced a field or added an attribute
fails there).

A module that tests training itself (options, configurations, the file
format) trains its own models instead.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator, Mapping

import numpy as np
import pytest

from pyengine.aam.model import Model, TrainingConfig, train
from pyengine.tools import synth

#: The transfer tests' models: one fitting level, a 2000-pixel reference frame.
SUBJECT_CONFIG = TrainingConfig(n_levels=1, target_pixels=2000)
#: Frame size of the tracking model and of the clips it is tested on.
TRACK_SIZE = (240, 320)
#: Frames of alice's performance (seed 1) that the transfer/compositor tests look at.
PERFORMANCE_FRAMES = 30


def _freeze(obj) -> None:
    """Make every numpy array inside ``obj`` read-only (in place)."""
    if isinstance(obj, np.ndarray):
        obj.setflags(write=False)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for v in vars(obj).values():
            _freeze(v)
    elif isinstance(obj, Mapping):
        for v in obj.values():
            _freeze(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _freeze(v)


def digest(obj) -> str:
    """A digest of everything in ``obj`` (arrays by dtype, shape and content;
    dataclasses by all their attributes, added ones included)."""
    h = hashlib.sha256()

    def add(x):
        if isinstance(x, np.ndarray):
            h.update(f"array{x.dtype.str}{x.shape}".encode())
            h.update(np.ascontiguousarray(x).tobytes())
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            h.update(type(x).__qualname__.encode())
            for k, v in vars(x).items():
                h.update(k.encode())
                add(v)
        elif isinstance(x, Mapping):
            h.update(f"map{len(x)}".encode())
            for k, v in x.items():
                h.update(repr(k).encode())
                add(v)
        elif isinstance(x, (list, tuple)):
            h.update(f"{type(x).__name__}{len(x)}".encode())
            for v in x:
                add(v)
        else:
            h.update(repr(x).encode())

    add(obj)
    return h.hexdigest()


class SharedModels(Mapping):
    """Models made on first use by ``make(name)``, each frozen and kept for the session."""

    def __init__(self, make):
        self._make = make
        self._models: dict[str, Model] = {}
        self._digests: dict[str, str] = {}

    def __getitem__(self, name: str) -> Model:
        if name not in self._models:
            m = self._make(name)
            _freeze(m)
            self._models[name] = m
            self._digests[name] = digest(m)
        return self._models[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._models)  # the models made so far

    def __len__(self) -> int:
        return len(self._models)

    def changed(self) -> list[str]:
        """The names of the models that are no longer what they were when made."""
        return [n for n, m in self._models.items() if digest(m) != self._digests[n]]


class LazyFrames:
    """``(rgb, pts)`` frames of a generator, rendered when first indexed
    (read-only, kept for the session); supports ``len``, indices and slices."""

    def __init__(self, frames, n: int):
        self._it = iter(frames)
        self._n = n
        self._done: list[tuple[np.ndarray, np.ndarray]] = []

    def __len__(self) -> int:
        return self._n

    def _upto(self, last: int) -> None:
        while len(self._done) <= last:
            rgb, pts = next(self._it)
            rgb.setflags(write=False)
            pts.setflags(write=False)
            self._done.append((rgb, pts))

    def __getitem__(self, i):
        idx = range(self._n)[i]
        if isinstance(idx, range):
            if len(idx):
                self._upto(max(idx))
            return [self._done[k] for k in idx]
        self._upto(idx)
        return self._done[idx]


def _check_unchanged(models: SharedModels, what: str) -> None:
    changed = models.changed()
    assert not changed, f"a test changed the shared {what} model(s) {', '.join(changed)}: copy them instead"


@pytest.fixture(scope="session")
def subject_models():
    """Synthetic subjects' models (``synth.training_set(name, n=8, seed=0)``,
    :data:`SUBJECT_CONFIG`), by subject name, trained on first use.

    Used by the transfer, colour-transfer and compositor tests, and as the
    avatar in the annotation test."""

    def make(name):
        data = synth.training_set(name, n=8, seed=0)
        return train([d[0] for d in data], [d[1] for d in data], SUBJECT_CONFIG, name_hint=name, progress=False)

    models = SharedModels(make)
    yield models
    _check_unchanged(models, "subject")


@pytest.fixture(scope="session")
def tracking_model():
    """alice's tracking model: 16 training images at :data:`TRACK_SIZE`, the
    default :class:`TrainingConfig` (two fitting levels, ~10k pixels), with
    the detector calibration training adds."""
    ts = synth.training_set("alice", 16, 0, size=TRACK_SIZE)
    m = train([a for a, _ in ts], [b for _, b in ts], progress=False)
    _freeze(m)
    before = digest(m)
    yield m
    assert digest(m) == before, "a test changed the shared tracking model: copy it instead"


@pytest.fixture(scope="session")
def alice_performance():
    """The first :data:`PERFORMANCE_FRAMES` frames ``(rgb, pts)`` of
    ``synth.performance("alice", seed=1)`` (640x480), rendered when first
    indexed. (A shorter performance of seed 1, e.g. 12 or 24 frames, has
    the same first frames: its script is a prefix of this one.)"""
    return LazyFrames(synth.performance("alice", n_frames=PERFORMANCE_FRAMES, seed=1), PERFORMANCE_FRAMES)


@pytest.fixture(scope="session")
def real_models(tmp_path_factory):
    """The two real people of ``tests/data`` as models, trained from their
    clips once per session as ``pyengine train --from-video`` does
    (:func:`pyengine.tools.real_people.train_person`: dlib's landmarks on 16
    frames, refined by a first AAM), with a small config (two levels, 4000
    reference pixels: ~5 s each here): ``{"woman": Model, "man": Model}``,
    plus ``"dir"``, the directory that holds both as ``NAME.npz`` (a subject
    directory for avatar specs). Skips, saying why, without the landmark
    detector (``pyengine[annotate]``) or the clips."""
    from pyengine.aam.model import TrainingConfig
    from pyengine.tools import real_people

    why = real_people.available()
    if why is not None:
        pytest.skip(why)
    d = tmp_path_factory.mktemp("real_people")
    cfg = TrainingConfig(n_levels=2, target_pixels=4000)
    out = {name: real_people.train_person(name, d, cfg=cfg) for name in real_people.CLIPS}
    for m in out.values():
        _freeze(m)
    before = {n: digest(m) for n, m in out.items()}
    yield {**out, "dir": d}
    assert {n: digest(out[n]) for n in before} == before, "a test changed a shared real model: copy it instead"
