"""Face tracking with a person-specific AAM (paper §3.2, DESIGN §4).

The first frame (and any frame after a lost one) starts from the Haar
cascade's detection mapped to a starting shape (:mod:`pyengine.aam.detect`);
every later frame starts from the previous frame's fit. A fit **fails** when

* the parameters diverged, or the shape left the image,
* its quality score (the normalised residual, :mod:`pyengine.aam.fit`) is above
  ``max_quality``,
* a similarity-free shape parameter lies beyond ``±max_sigma`` standard
  deviations of the training set (unless the refit from a new detection
  lands on the same shape: standard deviations from ~16 training images
  understate how far a performance goes, measured on the demo videos), or
* a triangle of the mesh folded over (hole triangles and the template's
  brow-top slivers excluded: :func:`~pyengine.aam.landmarks.fold_test_triangles`).

On a failure the tracker detects the face again and refits; if that fails
too, the frame is skipped (``tracked: false``) and the next frame starts
from a detection. Optional smoothing (``smoothing`` in [0, 1)) is an
exponential moving average of the fine-level shape parameters in image
coordinates; the tracker itself continues from the unsmoothed fit, so the
smoothing adds no drift.

:func:`track_video` is the ``pyengine track`` command's loop: PyAV decodes
the video, one JSON line per frame is written::

    {"frame": i, "tracked": true, "pts": [[x, y], ...], "quality": q}

(0-based pixel coordinates; ``pts`` and ``quality`` are ``null`` on a frame
where no face was tracked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import detect
from .fit import FitResult, get_fitter
from .landmarks import fold_test_triangles, folded_triangles, normalised_error

DEFAULT_MAX_QUALITY = 0.6
DEFAULT_MAX_SIGMA = 3.0
SMOOTHERS = ("one_euro", "ema")  # the shape filter of `smoothing` (DESIGN §10)
# how fast the One Euro filter's cutoff rises with the speed (eye-corner distances / s), for the similarity
# and for the shape modes (expressions move faster than heads: measured with `pyengine bench look`)
ONE_EURO_BETA = (32.0, 512.0)
ONE_EURO_D_CUTOFF = 1.0  # Hz, the velocity's smoothing


@dataclass
class TrackResult:
    """The outcome of one frame."""

    tracked: bool
    shape: np.ndarray | None  # (68, 2) image pixels (smoothed when smoothing is on)
    quality: float | None
    source: str  # "track" (from the previous frame), "detect" (after a (re)detection), "none"
    reason: str = ""  # why the last attempt failed (empty when tracked)
    fit: FitResult | None = None


class Tracker:
    """Frame-to-frame AAM tracking of one face."""

    def __init__(
        self,
        model,
        backend: str = "auto",
        device: str | None = None,
        max_quality: float = DEFAULT_MAX_QUALITY,
        max_sigma: float = DEFAULT_MAX_SIGMA,
        smoothing: float = 0.0,
        smoother: str = "one_euro",
        **fit_options,
    ):
        if not 0.0 <= smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing!r}")
        if smoother not in SMOOTHERS:
            raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
        self.smoother = smoother
        self.model = model
        self.fitter = get_fitter(model, backend, device, **fit_options)
        self.max_quality = float(max_quality)
        self.max_sigma = float(max_sigma)
        self.smoothing = float(smoothing)
        self.agree = 0.01  # two fits agree: mean landmark distance below 1% of the outer-eye-corner distance
        self.reset()

    @property
    def backend(self) -> str:
        return self.fitter.backend

    def reset(self) -> None:
        self.previous: np.ndarray | None = None
        self._smooth_c: np.ndarray | None = None
        self.frames = 0
        self.detections = 0

    def failure(self, r: FitResult, image_shape) -> str:
        """Why ``r`` is a failed fit ("" when it is good)."""
        if r.diverged or not np.all(np.isfinite(r.shape)):
            return "diverged"
        h, w = image_shape[:2]
        c = r.shape.mean(axis=0)
        if not (0 <= c[0] < w and 0 <= c[1] < h):
            return "left the image"
        if r.quality > self.max_quality:
            return f"quality {r.quality:.3f} > {self.max_quality:g}"
        if r.shape_sigmas is not None and r.shape_sigmas.size and np.abs(r.shape_sigmas).max() > self.max_sigma:
            k = int(np.argmax(np.abs(r.shape_sigmas)))
            return f"shape mode {k} at {r.shape_sigmas[k]:+.1f} sd"
        if folded_triangles(r.shape, fold_test_triangles()).any():
            return "folded mesh"
        return ""

    def _detect_start(self, image) -> np.ndarray | None:
        self.detections += 1
        boxes = detect.detect(image)
        if len(boxes) == 0:
            return None
        return detect.initial_shape(self.model, boxes[0])

    def _smooth(self, shape: np.ndarray, source: str) -> np.ndarray:
        """The shape drawn: ``shape`` filtered in time on the fine level's parameters ``c``
        (whole-image coordinates; the first 4 are the similarity, the rest the shape modes,
        in an orthonormal basis, so the output is always a model instance).

        ``smoother="one_euro"`` (default): :class:`~pyengine.aam.filter.OneEuroFilter` with the
        similarity and the shape modes as two groups, at rest as strong as the EMA of the same
        ``smoothing`` (α = 1 − smoothing at 30 frames/s), its cutoff rising with the speed of
        the landmarks in eye-corner distances per second (``ONE_EURO_BETA``), so fast motion
        is not delayed. ``"ema"``: the exponential moving average ``c ← s c + (1 − s) c_new``.
        A new detection restarts the filter."""
        if self.smoothing <= 0.0:
            return shape
        from .model import from_level, to_level

        scale = self.fitter.levels[0].image_scale
        c = self.fitter.project(0, to_level(shape, scale))  # fine-level parameters, whole-image coordinates
        if self.smoother == "ema":
            if self._smooth_c is None or source != "track":
                self._smooth_c = c
            else:
                self._smooth_c = self.smoothing * self._smooth_c + (1.0 - self.smoothing) * c
            return from_level(self.fitter.shape_of(0, self._smooth_c), scale)
        from .filter import OneEuroFilter, cutoff_for_alpha

        f = self._smooth_c
        if not isinstance(f, OneEuroFilter):
            rate = 30.0
            f = self._smooth_c = OneEuroFilter(
                [slice(0, 4), slice(4, len(c))], cutoff_for_alpha(1.0 - self.smoothing, 1.0 / rate),
                ONE_EURO_BETA, ONE_EURO_D_CUTOFF, rate,
            )  # fmt: skip
        if source != "track":
            f.reset()
        eye = float(np.linalg.norm(shape[45] - shape[36])) * scale  # level pixels
        # |Δc| over the orthonormal basis is sqrt(68) × the RMS landmark move
        return from_level(self.fitter.shape_of(0, f(c, np.sqrt(68.0) * max(eye, 1.0))), scale)

    def step(self, image: np.ndarray) -> TrackResult:
        """Track the face in the next frame ``image`` (RGB or grey)."""
        self.frames += 1
        reason = "no face detected"
        last: FitResult | None = None
        attempts = [("track", self.previous)] if self.previous is not None else []
        attempts.append(("detect", None))
        sigma_only: FitResult | None = None
        for source, start in attempts:
            if start is None:
                start = self._detect_start(image)
                if start is None:
                    break
            r = self.fitter.fit(image, start)
            last = r
            why = self.failure(r, np.shape(image))
            if why.startswith("shape mode"):
                # beyond ±max_sigma alone: σ from ~16 training images understates the spread of a
                # performance, so a fit that an independent start (the re-detection) reproduces is
                # kept; one the refit does not reproduce fails
                if sigma_only is not None and normalised_error(r.shape, sigma_only.shape) < self.agree:
                    why = ""
                sigma_only = r
            if not why:
                self.previous = r.shape
                return TrackResult(True, self._smooth(r.shape, source), r.quality, source, "", r)
            reason = why
        self.previous = None
        self._smooth_c = None
        q = None if last is None or not np.isfinite(last.quality) else float(last.quality)
        return TrackResult(False, None, q, "none", reason, last)


# --------------------------------------------------------------------------
# the `pyengine track` loop


def track_frames(tracker: Tracker, frames):
    """Yield ``(i, TrackResult)`` for an iterable of RGB frames."""
    for i, img in enumerate(frames):
        yield i, tracker.step(img)


def record(i: int, r: TrackResult) -> dict:
    """The JSON line of frame ``i``."""
    return {
        "frame": i,
        "tracked": bool(r.tracked),
        "pts": None if r.shape is None else np.round(r.shape, 3).tolist(),
        "quality": None if r.quality is None else round(float(r.quality), 5),
    }
