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
from dataclasses import replace
from pathlib import Path

import numpy as np

from .aam.model import Model, load_model
from .aam.occlusion import OcclusionTracker, to_frame
from .aam.track import DEFAULT_MAX_QUALITY, Tracker, record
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
    """Puts an avatar's face on the person in each frame.

    ``source``: the source person's model (a :class:`~pyengine.aam.model.Model`
    or a path). ``avatar``: an avatar spec (``"ogre"``,
    ``"face=ogre,mouth=goblin,eyes=joker"``) or a built
    :class:`~pyengine.avatar.transfer.Avatar`; spec names resolve to ``NAME.npz`` in
    ``subject_dir`` (default: the source model's directory).

    How the avatar is put on the person is a
    :class:`~pyengine.options.TransferOptions` (``options=``), or its fields
    as keywords (``mode="reshape", color="mk", smoothing=0.5,
    scaling=False, ...``), which override ``options``'; the same options the
    command line and the batch manifest take, checked in one place.

    Use :meth:`process` on single frames (RGB or RGBA arrays, returned in
    the same layout), :meth:`process_frames` on a stream of
    ``av.VideoFrame`` (timestamps kept), :meth:`stream` for a threaded
    push/pull stream (``feed`` / ``frames``), or pass the engine to :func:`run`.
    Frames are expected in order: the tracker carries each fit into the next
    frame.
    """

    def __init__(
        self,
        source,
        avatar,
        *,
        subject_dir=None,
        options: TransferOptions | None = None,
        compositor: str = "native",
        backend: str = "auto",
        device: str | None = None,
        compositor_threads: int = 0,
        **option_fields,
    ):
        unknown = sorted(set(option_fields) - set(option_names()))
        if unknown:
            raise TypeError(f"Engine() got unknown option {unknown[0]!r} (options: {', '.join(option_names())})")
        opts = options if options is not None else TransferOptions()
        self.options = replace(opts, **option_fields) if option_fields else opts
        if not isinstance(source, Model):
            if subject_dir is None:
                subject_dir = Path(source).resolve().parent
            source = load_model(source)
        self.source = source
        if isinstance(avatar, Avatar):
            self.avatar = avatar
        else:
            ref = self.options.color_reference
            self.avatar = Avatar.from_spec(
                avatar, source, subject_dir=subject_dir, reference=None if ref is None else load_reference(ref),
                **self.options.avatar_kwargs(),
            )  # fmt: skip
        if compositor not in compose.backends():
            raise ValueError(f"unknown compositor {compositor!r} (choose from {', '.join(compose.backends())})")
        self.compositor = compositor
        self.compositor_threads = compositor_threads
        self._compose = compose.composite
        occ = self.options.occlusion  # robust fit + occlusion mask (pyengine.aam.occlusion)
        self.tracker = Tracker(source, backend=backend, device=device, smoothing=self.options.smoothing,
                               **({"robust": OCCLUSION_ROBUST} if occ else {}))  # fmt: skip
        self.occlusion = OcclusionTracker() if occ else None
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
            if self.occlusion is not None:
                self.occlusion.reset()
            return None
        self.tracked += 1
        if r.source == "detect":
            self.redetected += 1
        occ = None
        if self.occlusion is not None:  # the occlusion mask, carried into the frame by the fit itself
            lv = self.source.levels[0]
            occ = self.occlusion.update(r.fit, lv)
            occ = None if occ is None else to_frame(occ, lv, r.fit.shape, np.shape(rgba)[:2])
        return r.shape, occ

    def _transfer(self, rgba, index, tracked):
        shape, occ = tracked
        return self.avatar.layers(rgba, shape, occlusion=occ, inside=True)

    def _composite(self, rgba, index, layers):
        return self.render(rgba, layers)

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
        return {
            "frames_tracked": self.tracked,
            "frames_skipped": self.frames - self.tracked,
            "frames_redetected": self.redetected,
            "detections": self.tracker.detections,
            "skip_reasons": dict(self.failures),
            "fit_backend": self.tracker.backend,
            "compositor": self.compositor,
            "avatar": self.avatar.label,
            "options": self.options.as_dict(),
        }


# --------------------------------------------------------------------------
# the `pyengine track` loop


def track_video(
    model,
    video,
    output,
    backend: str = "auto",
    device: str | None = None,
    smoothing: float = 0.0,
    max_quality: float = DEFAULT_MAX_QUALITY,
    quiet: bool = False,
    max_frames: int | None = None,
) -> dict:
    """Track every frame of ``video`` and write ``output`` as JSON lines (to a
    temporary name renamed on success). Returns a summary dict."""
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
        "seconds": round(el, 3),
        "fps": round(n / el, 2) if el > 0 else None,
        "backend": tracker.backend,
    }
