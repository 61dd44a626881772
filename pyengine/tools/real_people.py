"""The two real people of the test clips as subjects: models trained from the
clips (``train --from-video``, cached), and their tracked landmarks.

``tests/data/face_clip.mp4`` is a woman, ``tests/data/man_clip.mp4`` a man
(``tests/data/README.md``). ``pyengine bench transfer`` measures real hybrids
and person-to-person transfers on them, the test suite's ``real_models``
fixture trains them once per session, and ``docs/sheet_real.jpg`` is drawn
from them. Training needs the landmark detector (``pyengine[annotate]``);
:func:`available` says why not when it cannot run.
"""

from __future__ import annotations

import os

import numpy as np

#: name -> the clip in tests/data it is trained from
CLIPS = {"woman": "face_clip.mp4", "man": "man_clip.mp4"}
#: frames of a clip the landmark detector may not be trusted on (the woman's hand covers her face)
OCCLUDED = {"woman": range(140, 260)}


def data_dir() -> str | None:
    """``tests/data`` of the checkout this pyengine runs from (or of the current directory)."""
    import pyengine

    for root in (os.path.dirname(os.path.dirname(os.path.abspath(pyengine.__file__))), os.getcwd()):
        path = os.path.join(root, "tests", "data")
        if all(os.path.isfile(os.path.join(path, f)) for f in CLIPS.values()):
            return path
    return None


def available() -> str | None:
    """None when the real people can be made here, else why not."""
    from .annotate import INSTALL_HINT, detector_available

    if data_dir() is None:
        return "the real clips (tests/data/face_clip.mp4, man_clip.mp4) are not in this checkout"
    if not detector_available("dlib"):
        return f"the landmark detector is not installed ({INSTALL_HINT})"
    return None


def clip(name: str) -> str:
    d = data_dir()
    if d is None:
        raise FileNotFoundError("tests/data with the real clips is not in this checkout")
    return os.path.join(d, CLIPS[name])


def train_person(name: str, workdir, cfg=None, step: int | None = None):
    """The model of real person ``name`` (``woman`` or ``man``), trained from
    its clip as ``pyengine train --from-video`` does (annotate, refine, train;
    16 frames), or loaded from ``workdir/NAME.npz`` when it is there."""
    from ..aam.model import TrainingConfig, load_model, save_model
    from ..errors import PyengineError
    from .annotate import annotate_video

    path = os.path.join(os.fspath(workdir), f"{name}.npz")
    if os.path.isfile(path):
        try:
            return load_model(path)
        except PyengineError:
            pass  # an older or broken file: train again
    os.makedirs(os.fspath(workdir), exist_ok=True)
    video = clip(name)
    if step is None:
        step = 4 if name == "woman" else 2  # (the woman's clip is 472 frames, the man's 72)
    ann = annotate_video(video, os.path.join(os.fspath(workdir), f"{name}_frames"), step=step,
                         cfg=TrainingConfig() if cfg is None else cfg, name_hint=name)  # fmt: skip
    save_model(ann.model, path)
    return load_model(path)


def track_person(model, name: str, max_frames: int | None = None) -> dict[int, np.ndarray]:
    """``{frame: (68, 2)}`` where ``model`` tracks the face of ``name``'s clip."""
    from ..aam.track import Tracker
    from ..video.io import Reader, frame_to_rgb

    tracker = Tracker(model)
    out: dict[int, np.ndarray] = {}
    r = Reader(clip(name))
    try:
        for i, item in enumerate(r.frames()):
            if max_frames is not None and i >= max_frames:
                break
            res = tracker.step(frame_to_rgb(item))
            if res.tracked and res.source != "detector" and i not in OCCLUDED.get(name, ()):
                out[i] = np.asarray(res.shape, dtype=np.float64)
    finally:
        r.close()
    return out


def spread(keys, n: int) -> list[int]:
    """``n`` of ``keys`` (sorted), evenly spread."""
    keys = sorted(keys)
    if len(keys) <= n:
        return keys
    return [keys[int(round(i))] for i in np.linspace(0, len(keys) - 1, n)]
