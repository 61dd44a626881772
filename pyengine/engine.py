"""The engine API: a source person's model and an avatar, applied to frames.

:class:`Engine` tracks the person (:mod:`pyengine.aam.track`), transfers the
avatar (:mod:`pyengine.avatar.transfer`) and composites it
(:mod:`pyengine.avatar.compose`), frame by frame; :func:`pyengine.video.pipeline.run`
streams a video through it. :func:`track_video` is the ``pyengine track``
command's loop.
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .aam import identity
from .aam.model import Model, load_model
from .aam.occlusion import OcclusionTracker, to_frame
from .aam.track import Tracker, record
from .avatar import compose
from .avatar.colour import load_reference
from .avatar.transfer import Avatar
from .options import TransferOptions, option_names
from .progress import Progress
from .video.io import Reader, frame_to_rgb, frame_to_rgba, rgba_to_frame

# --------------------------------------------------------------------------
# The engine: source model + avatar -> avatar replacement, frame by frame


OCCLUSION_ROBUST = "tukey"  # the robust error function of the fit when occlusion handling is on


class Engine:
    """Puts an avatar's face on the person in each frame (or each person's own
    avatar on them: ``people``).

    ``source``: the source person's model (a :class:`~pyengine.aam.model.Model`
    or a path). ``avatar``: an avatar spec (``"ogre"``,
    ``"face=ogre,mouth=goblin,eyes=joker"``) or a built
    :class:`~pyengine.avatar.transfer.Avatar`; spec names resolve to ``NAME.npz`` in
    ``subject_dir`` (default: the source model's directory).

    ``people``: instead of ``source`` and ``avatar``, a list of ``(source,
    avatar)`` pairs (or a ``{source: avatar}`` dict): each person gets their
    own tracker (their model's residual threshold and, where the model has one,
    their identity descriptor decide whose face is whose) and their own avatar;
    a face one of them holds in a frame is never taken by the next; everyone
    else is left as they are.

    How the avatar is put on the person is a
    :class:`~pyengine.options.TransferOptions` (``options=``), or its fields
    as keywords (``mode="reshape", color="mk", smoothing=0.5,
    scaling=False, ...``), which override ``options``'; the same options the
    command line and the batch manifest take, checked in one place.

    ``fit_batcher``: a :class:`~pyengine.aam.track.FitBatcher` shared by several engines of the
    same source :class:`~pyengine.aam.model.Model` object, each streaming in its own thread: their
    fits run as one batch (one OpenCL launch per pyramid level for all of them).

    Use :meth:`process` on single frames (RGB or RGBA arrays, returned in
    the same layout), :meth:`process_frames` on a stream of
    ``av.VideoFrame`` (timestamps kept), :meth:`stream` for a threaded
    push/pull stream (``feed`` / ``frames``), or pass the engine to :func:`run`.
    Frames are expected in order: the tracker carries each fit into the next
    frame.
    """

    def __init__(
        self,
        source=None,
        avatar=None,
        *,
        people=None,
        subject_dir=None,
        options: TransferOptions | None = None,
        compositor: str = "native",
        backend: str = "auto",
        device: str | None = None,
        compositor_threads: int = 0,
        fit_batcher=None,
        **option_fields,
    ):
        unknown = sorted(set(option_fields) - set(option_names()))
        if unknown:
            raise TypeError(f"Engine() got unknown option {unknown[0]!r} (options: {', '.join(option_names())})")
        opts = options if options is not None else TransferOptions()
        self.options = replace(opts, **option_fields) if option_fields else opts
        if people is None:
            if source is None or avatar is None:
                raise TypeError("Engine() needs a source and an avatar, or people=[(source, avatar), ...]")
            pairs = [(source, avatar)]
        else:
            if source is not None or avatar is not None:
                raise TypeError("Engine() takes either source and avatar or people, not both")
            pairs = list(people.items()) if isinstance(people, dict) else [tuple(p) for p in people]
            if not pairs or any(len(p) != 2 for p in pairs):
                raise TypeError("people must be a non-empty list of (source, avatar) pairs")
        if compositor not in compose.backends():
            raise ValueError(f"unknown compositor {compositor!r} (choose from {', '.join(compose.backends())})")
        self.fit_batcher = fit_batcher
        self.people: list[Person] = [
            self._person(src, av, subject_dir, backend, device) for src, av in pairs
        ]
        # dlib's detector and predictor (the descriptor model where identity is checked) load here,
        # with the models, once per process: not inside the run, on a stream's first frames
        for p in self.people:
            if p.tracker.finder is not None:
                identity.preload(descriptor=p.tracker.descriptor is not None)
        self.source = self.people[0].source
        self.avatar = self.people[0].avatar
        self.tracker = self.people[0].tracker
        self.occlusion = self.people[0].occlusion
        self.compositor = compositor
        self.compositor_threads = compositor_threads
        self._compose = compose.composite
        self.frames = 0
        self.tracked = 0
        self.redetected = 0
        self.failures: dict[str, int] = {}

    def _person(self, source, avatar, subject_dir, backend, device) -> Person:
        sdir = subject_dir
        label = None
        if not isinstance(source, Model):
            label = os.fspath(source)
            if sdir is None:
                sdir = Path(source).resolve().parent
            source = load_model(source)
        if not isinstance(avatar, Avatar):
            ref = self.options.color_reference
            avatar = Avatar.from_spec(
                avatar, source, subject_dir=sdir, reference=None if ref is None else load_reference(ref),
                **self.options.avatar_kwargs(),
            )  # fmt: skip
        occ = self.options.occlusion  # robust fit + occlusion mask (pyengine.aam.occlusion)
        tracker = Tracker(source, backend=backend, device=device, smoothing=self.options.smoothing,
                          batcher=self.fit_batcher, **({"robust": OCCLUSION_ROBUST} if occ else {}))  # fmt: skip
        return Person(source, avatar, tracker, label or source.name, OcclusionTracker(source) if occ else None)

    # ---- the pipeline steps (one thread each in `run`)
    @property
    def steps(self) -> list:
        return [("track", self._track), ("transfer", self._synthesis), ("composite", self._assemble_and_composite)]

    def _track(self, rgba, index, state):
        """Every person's shape in this frame: ``[(person index, shape), ...]``, or ``None`` when
        nobody is tracked."""
        self.frames += 1
        found = []
        for k, p in enumerate(self.people):
            r = p.tracker.step(rgba, exclude=[s for _, s, _ in found])
            p.frames += 1
            if not r.tracked:
                why = re.sub(r"[-+]?\d+(\.\d+)?", "N", r.reason)  # "quality 0.71 > 0.6" -> "quality N > N"
                p.failures[why] = p.failures.get(why, 0) + 1
                if k == 0:
                    self.failures[why] = self.failures.get(why, 0) + 1
                if p.occlusion is not None:
                    p.occlusion.reset()
                continue
            p.tracked += 1
            p.redetected += r.source == "detect"
            if k == 0:
                self.redetected += r.source == "detect"
            occ = None
            if p.occlusion is not None:
                if r.source == "detector":  # no AAM fit this frame: no residual to tell occluders by
                    p.occlusion.reset()
                else:  # the occlusion mask, carried into the frame by the fit itself
                    lv = p.source.levels[0]
                    occ = p.occlusion.update(r.fit, lv, rgba)
                    occ = None if occ is None else to_frame(occ, lv, r.fit.shape, np.shape(rgba)[:2])
            found.append((k, r.shape, occ))
        if not found:
            return None
        self.tracked += 1
        return found

    def _transfer(self, rgba, index, found):
        """The frame's layers (every person's)."""
        return self._assembled(self._synthesis(rgba, index, found))

    def _synthesis(self, rgba, index, found):
        """The pipeline's transfer step: each person's synthesis and Eq. 16 (the avatars'
        temporal filters stepped, in frame order), and a function per person that assembles their
        layers (keep masks, forehead and openings' layers), which the composite step calls: at
        HD the assembly is a third of the transfer's work, and the composite step has room for
        it (the stages balanced)."""
        return [self.people[k].avatar.layers(rgba, shape, occlusion=occ, inside=True, defer=True)
                for k, shape, occ in found]  # fmt: skip

    @staticmethod
    def _assembled(plans) -> list:
        return [layer for assemble in plans for layer in assemble()]

    def _assemble_and_composite(self, rgba, index, plans):
        """The pipeline's composite step: the layers assembled, then drawn."""
        return self.render(rgba, self._assembled(plans))

    def analyse(self, rgb, index=None):
        """Track the face and transfer it: the layers to draw, or ``None``
        when no face is tracked in this frame."""
        tracked = self._track(rgb, index, None)
        return None if tracked is None else self._transfer(rgb, index, tracked)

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

    def stream(self, *, queue_size: int = 8):
        """A :class:`~pyengine.embed.FrameStream` over this engine: ``feed(frame)``
        from a capture loop's thread, ``frames()`` from a send loop's, the
        steps (track ∥ transfer ∥ composite) in threads of their own between
        bounded queues of ``queue_size`` frames. One stream at a time per
        engine (the tracker carries each fit into the next frame)."""
        from .embed import FrameStream

        return FrameStream(self, queue_size=queue_size)

    def tracked_count(self) -> int:
        return self.tracked

    def stats(self) -> dict:
        t = self.tracker
        d = {
            "frames_tracked": self.tracked,
            "frames_skipped": self.frames - self.tracked,
            "frames_redetected": self.redetected,
            "detections": t.detections,
            "skip_reasons": dict(self.failures),
            # the person identified but the AAM failed: the frame got the detector's landmarks on the
            # person's shape model (counted in frames_tracked)
            "frames_from_detector": t.from_detector,
            # the fit from the previous frame kept on the face's visible part (a hand over it; counted in
            # frames_tracked)
            "frames_from_visible": t.from_visible,
            "shot_cuts": t.cuts,
            "identity_checks": t.descriptors,
            "identity_rejections": t.rejected_identity,
            "fits_on_shrunk_crop": t.prescaled,  # a face beyond Tracker.max_face_px (HD): its crop shrunk
            "fit_backend": t.backend,
            "compositor": self.compositor,
            "avatar": self.avatar.label,
            "options": self.options.as_dict(),
        }
        if len(self.people) > 1:
            d["people"] = [p.stats() for p in self.people]
        return d


@dataclass
class Person:
    """One person of an :class:`Engine`: their model, avatar, tracker and counts."""

    source: Model
    avatar: Avatar
    tracker: Tracker
    label: str
    occlusion: OcclusionTracker | None = None
    frames: int = 0
    tracked: int = 0
    redetected: int = 0
    failures: dict = field(default_factory=dict)

    def stats(self) -> dict:
        t = self.tracker
        return {
            "source": self.label, "avatar": self.avatar.label, "frames_tracked": self.tracked,
            "frames_skipped": self.frames - self.tracked, "frames_redetected": self.redetected,
            "frames_from_detector": t.from_detector, "frames_from_visible": t.from_visible,
            "detections": t.detections, "identity_checks": t.descriptors,
            "identity_rejections": t.rejected_identity, "skip_reasons": dict(self.failures),
        }  # fmt: skip


# --------------------------------------------------------------------------
# the `pyengine track` loop


def track_video(
    model,
    video,
    output,
    backend: str = "auto",
    device: str | None = None,
    smoothing: float = 0.0,
    max_quality: float | None = None,
    quiet: bool = False,
    max_frames: int | None = None,
) -> dict:
    """Track every frame of ``video`` and write ``output`` as JSON lines (to a
    temporary name renamed on success). Returns a summary dict. ``max_quality``: None for the
    model's calibrated threshold."""
    tracker = Tracker(model, backend=backend, device=device, smoothing=smoothing, max_quality=max_quality)
    reader = Reader(video)
    output = os.fspath(output)
    tmp = os.path.join(os.path.dirname(output) or ".", f".{os.path.basename(output)}.partial")
    total = reader.info.frames if max_frames is None else min(reader.info.frames or max_frames, max_frames)
    prog = Progress(total, enabled=not quiet, label="track")
    n = tracked = 0
    t0 = time.perf_counter()
    ok = False
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            for item in reader.frames():
                if max_frames is not None and n >= max_frames:
                    break
                r = tracker.step(frame_to_rgb(item))
                f.write(json.dumps(record(n, r)) + "\n")
                n += 1
                tracked += int(r.tracked)
                prog.update(n, tracked)
        ok = True
    finally:
        reader.close()
        prog.update(n, tracked, force=True)
        prog.close()
        if ok:
            os.replace(tmp, output)
        elif os.path.exists(tmp):
            os.remove(tmp)
    el = time.perf_counter() - t0
    return {
        "frames": n,
        "tracked": tracked,
        "detections": tracker.detections,
        "from_detector": tracker.from_detector,
        "from_visible": tracker.from_visible,
        "shot_cuts": tracker.cuts,
        "seconds": round(el, 3),
        "fps": round(n / el, 2) if el > 0 else None,
        "backend": tracker.backend,
    }
