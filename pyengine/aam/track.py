"""Face tracking with a person-specific AAM (paper §3.2, DESIGN §4): the
model's person only, in every frame that shows them.

Each frame starts from the previous frame's fit, unless it starts a new shot
(:func:`cut_signature`: the grey histogram of a strided thumbnail jumps by
more than ``cut_threshold``, or :func:`cut_layout`: the mean greys of a 4×4
grid over it move by more than ``layout_threshold`` on average), where the old
shape says nothing. A fit
**fails** when

* the parameters diverged, or the shape left the image,
* its quality score (the normalised residual, :mod:`pyengine.aam.fit`) is above
  ``max_quality`` -- by default the model's own threshold, calibrated on its
  training images (:func:`pyengine.aam.model.calibrate_quality`): a person's
  AAM reconstructs its person far better than anyone else, so this is the
  first identity test,
* a similarity-free shape parameter lies beyond ``±max_sigma`` standard
  deviations of the training set (unless the refit from a new detection
  lands on the same shape: standard deviations from ~16 training images
  understate how far a performance goes, measured on the demo videos),
* a triangle of the mesh folded over (hole triangles and the template's
  brow-top slivers excluded: :func:`~pyengine.aam.landmarks.fold_test_triangles`), or
* its centre lies on a face another tracked person holds in this frame
  (``exclude``: several people, :class:`pyengine.engine.Engine`).

A fit from the previous frame that fails only its score or the ``±max_sigma`` test may be the
person behind something (a hand): it is kept when its **visible part** passes
(:meth:`Tracker.visible_part`, :mod:`pyengine.aam.accept`): the shape's modes bounded by the
training set's spread until the mesh is unfolded, at least ``min_visible`` of the face's reference
pixels in the mesh triangles the robust fit keeps, and the model's calibrated robust threshold on
those pixels. The identity is carried from the previous kept frame only: within a shot (a cut resets
it), never on a detection, and after the detections: a face the descriptor identifies as the person
gets the detector's landmarks first (on the woman's clip they lie nearer dlib's reference than the
fit's visible part: 0.045 against 0.060 on her hand-over-mouth frames). Without a descriptor, the
frames after the first of an occlusion are tried at once (``from_visible``,
``TrackResult.visible``). A frame lost within a shot leaves the next ``CARRY_LOST`` frames starting
from the last kept fit (then from detections only).

On a failure the tracker detects again: with dlib installed
(:mod:`pyengine.aam.identity`) dlib's HOG faces with dlib's 68 landmarks as
the starting shapes and, when the model holds its person's descriptor,
every face's descriptor compared with it (another person is refused before
any fit); otherwise the Haar cascades (frontal, then profile) with the
model's box calibration. The faces are fitted in turn. When none fits but
one was identified as the person, the frame gets that face's dlib landmarks
projected on the person's shape model (``source: "detector"``); otherwise the
frame is skipped (``tracked: false``) and the next frame starts from a
detection. Optional smoothing (``smoothing`` in [0, 1)) is an exponential
moving average of the fine-level shape parameters in image coordinates; the
tracker itself continues from the unsmoothed fit, so the smoothing adds no
drift.

A face larger than ``max_face_scale`` × the model's fine reference (a 1080p frame's face) is
fitted on its crop shrunk by an integer factor (:meth:`Tracker.fit`), so the cost of a fit does
not grow with the frame. Several streams' trackers of one model can share a :class:`FitBatcher`:
their fits run as one batch (one OpenCL launch per pyramid level for all of them).

:func:`track_video` is the ``pyengine track`` command's loop: PyAV decodes
the video, one JSON line per frame is written::

    {"frame": i, "tracked": true, "pts": [[x, y], ...], "quality": q}

(0-based pixel coordinates; ``pts`` and ``quality`` are ``null`` on a frame
where no face was tracked).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import MissingExtraError
from . import detect
from . import identity as idn
from .fit import FitResult, get_fitter
from .landmarks import canonical_template, fold_test_triangles, normalised_error, signed_areas

DEFAULT_MAX_QUALITY = 0.6  # models without a calibrated threshold (hand-built ones)
DEFAULT_ROBUST_MAX_QUALITY = 0.45  # the same for the robust fit's score
DEFAULT_MAX_SIGMA = 3.0
SMOOTHERS = ("one_euro", "ema")  # the shape filter of `smoothing` (DESIGN §10)
# how fast the One Euro filter's cutoff rises with the speed (eye-corner distances / s), for the similarity
# and for the shape modes (expressions move faster than heads: measured with `pyengine bench look`)
ONE_EURO_BETA = (32.0, 512.0)
ONE_EURO_D_CUTOFF = 1.0  # Hz, the velocity's smoothing
#: A shot cut: the grey histograms of consecutive frames differ by more than this (L1, of 2).
CUT_THRESHOLD = 0.5
#: ... or the mean greys (0..1) of the cells of a ``CUT_GRID`` × ``CUT_GRID`` grid over the thumbnail
#: move by more than this on average (a cut between two shots of one grey histogram: ``bench track``'s
#: synthetic cut from bob's room back to alice, 0.043, whose histograms differ by 0.40). Measured
#: between consecutive frames: the cuts 0.043-0.57; within shots at most 0.009 (the woman's clip), 0.006
#: (the man's), 0.010 (synthetic motion blur), 0.016 (cut_clip's animated title).
CUT_LAYOUT_THRESHOLD = 0.03
CUT_GRID = 4
#: At most this many detected faces are fitted per re-detection.
MAX_CANDIDATES = 3
#: Re-detection: "auto" (dlib's HOG + landmarks where the annotate extra is installed, else the
#: Haar cascades), "dlib", "haar".
FINDERS = ("auto", "dlib", "haar")
#: A face larger than this many times the fine level's reference shape (its larger side) is fitted on
#: a crop resized down to that size (:meth:`Tracker.fit`): at 1080p a face is ~4x the reference, and the
#: fit's cost (the crop's grey and pyramid) would grow with the frame while the model samples no more
#: pixels. At 640x480 and below the faces are smaller: nothing is resized.
MAX_FACE_SCALE = 2.25
#: The resized crop's margin around the starting shape, in face sizes (the fitter crops again inside it).
PRESCALE_MARGIN = 0.5
#: A fit from the previous frame that fails the model's score or the ±max_sigma test is kept when its
#: visible part (:func:`pyengine.aam.accept.visible`: the mesh triangles the robust fit keeps) is at
#: least this fraction of the face's reference pixels and scores within the model's calibrated
#: threshold there (a hand over the face; issue 12). None: off.
MIN_VISIBLE = 0.3
#: A frame lost within a shot: the next ones start from the last fit kept, for at most this many lost frames
#: in a row (then the search starts from detections only), accepted on the whole face or its visible part.
CARRY_LOST = 15
#: The tracker's robust fits (the engine's) stop their fine level after this many iterations in a row
#: that do not improve its best score, and keep the best (the fitter's ``fine_patience``; the coarse
#: levels keep the fitter's ``patience``, 3). The fine level starts from the coarse level's fit and on the real clips
#: nearly always stalls (415 of the woman's 420 fits from the previous frame, 70 of the man's 71), most
#: of them at the start or after one step: the last non-improving iteration changes nothing there and
#: costs ~0.17 ms of a ~2 ms fit (fine iterations per fit from the previous frame, the woman's clip:
#: 5.15 with 3, 4.15 with 2). ``bench track``: every scene's coverage, wrong and re-detections as with
#: 3, the median errors too but synth_cuts' alice (0.0019 -> 0.00191) and synth_motion_blur (0.00509 ->
#: 0.00504); 1 saves another iteration but moves synth_occluders 0.00407 -> 0.00416 and
#: synth_two_subjects' bob 0.00356 -> 0.00362 (docs/BENCHMARKS.md, session 8). The least-squares fit
#: (``pyengine track``'s default, ~1.5 ms a tracked frame) keeps 3: 2 moved its woman's median error
#: 0.01682 -> 0.01684.
FINE_PATIENCE = 2


@dataclass
class TrackResult:
    """The outcome of one frame."""

    tracked: bool
    shape: np.ndarray | None  # (68, 2) image pixels (smoothed when smoothing is on)
    quality: float | None
    source: str  # "track" (from the previous frame), "detect" (after a (re)detection), "detector" (the
    # person identified but the AAM failed: the detector's landmarks on the shape model), "none"
    reason: str = ""  # why the last attempt failed (empty when tracked)
    fit: FitResult | None = None
    visible: float | None = None  # accepted on its visible part (a covered face): the kept pixels' fraction


class Tracker:
    """Frame-to-frame AAM tracking of one person's face (the model's person)."""

    def __init__(
        self,
        model,
        backend: str = "auto",
        device: str | None = None,
        max_quality: float | None = None,
        max_sigma: float = DEFAULT_MAX_SIGMA,
        smoothing: float = 0.0,
        smoother: str = "one_euro",
        identity: bool | None = None,
        finder: str = "auto",
        cut_threshold: float = CUT_THRESHOLD,
        layout_threshold: float = CUT_LAYOUT_THRESHOLD,
        max_face_scale: float | None = MAX_FACE_SCALE,
        batcher: FitBatcher | None = None,
        min_visible: float | None = MIN_VISIBLE,
        fine_patience: int | None = FINE_PATIENCE,
        **fit_options,
    ):
        if not 0.0 <= smoothing < 1.0:
            raise ValueError(f"smoothing must be in [0, 1), got {smoothing!r}")
        if smoother not in SMOOTHERS:
            raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
        self.smoother = smoother
        if finder not in FINDERS:
            raise ValueError(f"unknown finder {finder!r} (choose from {', '.join(FINDERS)})")
        self.model = model
        if fine_patience is not None and fit_options.get("robust") is not None:
            # the robust fit's fine level (measured there); None, or the least-squares fit: the fitter's own
            # (its ``patience`` on every level)
            fit_options["fine_patience"] = int(fine_patience)
        self.fitter = get_fitter(model, backend, device, **fit_options)
        if max_quality is None:  # the model's own threshold, calibrated on its training set (model.py)
            robust = fit_options.get("robust") is not None  # the robust fit reports the robust score
            mq = getattr(model, "max_robust_quality" if robust else "max_quality", None)
            max_quality = (DEFAULT_ROBUST_MAX_QUALITY if robust else DEFAULT_MAX_QUALITY) if mq is None else mq
        self.max_quality = float(max_quality)
        self.max_sigma = float(max_sigma)
        self.smoothing = float(smoothing)
        self.agree = 0.01  # two fits agree: mean landmark distance below 1% of the outer-eye-corner distance
        have_dlib = finder != "haar" and idn.available()
        if finder == "dlib" and not have_dlib:
            raise MissingExtraError(f"finder 'dlib' needs the annotate extra: {idn.INSTALL_HINT}")
        self.finder = idn.FaceFinder() if have_dlib else None
        info = getattr(model, "identity", None)
        want_id = identity if identity is not None else True
        if identity and (info is None or not have_dlib):
            raise MissingExtraError(
                "identity checks need a model trained from a clip (with its face descriptor) and the annotate "
                f"extra: {idn.INSTALL_HINT}"
            )
        self.descriptor = np.asarray(info["descriptor"], dtype=np.float64) if want_id and info and have_dlib else None
        self.id_threshold = float(info.get("threshold", idn.SAME_PERSON)) if info else idn.SAME_PERSON
        self.cut_threshold = float(cut_threshold)
        self.layout_threshold = float(layout_threshold)
        if max_face_scale is not None and not max_face_scale > 0:
            raise ValueError(f"max_face_scale must be > 0 or None, got {max_face_scale!r}")
        # the face size (larger side of the landmarks' box, image pixels) above which fits run on a
        # resized crop; None: never
        ref = float(np.ptp(self.fitter.levels[0].s0, axis=0).max()) / self.fitter.levels[0].image_scale
        self.max_face_px = None if max_face_scale is None else float(max_face_scale) * ref
        if min_visible is not None and not 0.0 < min_visible <= 1.0:
            raise ValueError(f"min_visible must be in (0, 1] or None, got {min_visible!r}")
        # the visible-part acceptance needs the robust fit (its triangle rejection is what it scores)
        self.min_visible = None if min_visible is None or not self.fitter.robust else float(min_visible)
        self.batcher = batcher
        if batcher is not None:
            batcher.bind(self.fitter)
        self.reset()

    @property
    def backend(self) -> str:
        return self.fitter.backend

    def reset(self) -> None:
        self.previous: np.ndarray | None = None
        self._smooth_c: np.ndarray | None = None
        self._thumb: tuple[np.ndarray, np.ndarray] | None = None  # the last frame's (histogram, layout)
        self._known: list[tuple[np.ndarray, float]] = []  # last detection's boxes and descriptor distances
        self.frames = 0
        self.prescaled = 0  # fits run on a resized crop (a face larger than max_face_px)
        self.detections = 0
        self.cuts = 0
        self.descriptors = 0  # descriptor computations
        self.rejected_identity = 0  # detections refused as another person (descriptor)
        self.from_detector = 0  # frames given the detector's landmarks (the AAM fit failed on the person)
        self.from_visible = 0  # frames kept on their visible part (a covered face, MIN_VISIBLE)
        self._kept: np.ndarray | None = None  # the last frame's visible triangles (None: the whole face)
        self._sigma = 0.0  # the robust scale of the last whole-face fit in this shot (accept.visible's floor)
        self._carry = 0  # lost frames left to start from the last kept fit (CARRY_LOST)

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
        if _folded(r.shape):
            return "folded mesh"
        return ""

    # ---- shot cuts
    def is_cut(self, image) -> bool:
        """Whether ``image`` starts a new shot: the L1 distance of the grey histograms (16 bins) of
        a strided thumbnail of this frame and the last is above ``cut_threshold`` (of 2), or the
        mean absolute difference of their :func:`cut_layout` s is above ``layout_threshold``."""
        g = _grey_thumb(image)  # one thumbnail for both signatures
        t = (_histogram(*g), _layout(*g))
        prev, self._thumb = self._thumb, t
        if prev is None:
            return False
        return (float(np.abs(t[0] - prev[0]).sum()) > self.cut_threshold
                or float(np.abs(t[1] - prev[1]).mean()) > self.layout_threshold)  # fmt: skip

    # ---- (re-)detection
    def _candidates(self, image, exclude) -> tuple[list[tuple[str, np.ndarray, float | None]], str]:
        """Starting shapes from a detection, best first: ``(kind, start shape, descriptor distance)``
        and, when every face found was refused, why."""
        self.detections += 1
        grey = idn.grey_u8(image)
        out: list[tuple[str, np.ndarray, float | None]] = []
        why = "no face detected"
        known, self._known = self._known, []
        if self.finder is not None:
            for box, shape, _ in self.finder.find(grey):
                if _inside_any(shape.mean(axis=0), exclude):
                    why = "only other tracked people"
                    continue
                d = None
                if self.descriptor is not None:
                    d = _known_distance(box, known)
                    if d is None:
                        self.descriptors += 1
                        d = idn.distance(idn.descriptor(image, shape), self.descriptor)
                    self._known.append((box, d))
                    if d > self.id_threshold:
                        self.rejected_identity += 1
                        why = f"not the model's person (descriptor distance {d:.2f} > {self.id_threshold:g})"
                        continue
                out.append(("dlib", shape, d))
            if self.descriptor is not None:
                out.sort(key=lambda c: c[2])
        if not out and self.descriptor is None:  # the cascades: no identity to check, the residual decides
            for box in detect.detect(grey, profile=True):
                start = detect.initial_shape(self.model, box)
                if not _inside_any(start.mean(axis=0), exclude):
                    out.append(("haar", start, None))
        return out[:MAX_CANDIDATES], why

    def step(self, image: np.ndarray, exclude=None) -> TrackResult:
        """Track the face in the next frame ``image`` (RGB or grey). ``exclude``: shapes of other
        people tracked in this frame (their faces are never taken for this one)."""
        self.frames += 1
        exclude = [] if exclude is None else list(exclude)
        if self.is_cut(image):  # a new shot: the old shape says nothing about where the face is
            self.cuts += 1
            self.previous = None
            self._known = []
            self._kept = None
            self._sigma = 0.0
        carried = self.previous  # the last kept fit of this shot
        reason = "no face detected"
        last: FitResult | None = None
        sigma_only: FitResult | None = None
        identified: np.ndarray | None = None  # the person's landmarks from the detector (descriptor match)

        tracked_fit = None  # the fit from the previous frame, when it failed, and why

        def attempt(source, start) -> TrackResult | None:
            nonlocal reason, last, sigma_only, tracked_fit
            r = self.fit(image, start, near=source == "track")
            last = r
            why = self.failure(r, np.shape(image))
            if not why and exclude and _inside_any(r.shape.mean(axis=0), exclude):
                why = "on another tracked person"
            if why.startswith("shape mode"):
                # beyond ±max_sigma alone: σ from ~16 training images understates the spread of a
                # performance, so a fit that an independent start (the re-detection) reproduces is
                # kept; one the refit does not reproduce fails
                if sigma_only is not None and normalised_error(r.shape, sigma_only.shape) < self.agree:
                    why = ""
                sigma_only = r
            vis, shape = None, r.shape
            if (why and source == "track" and self._kept is not None and self.descriptor is None
                    and why.startswith(("quality", "shape mode"))):  # fmt: skip
                # an occlusion goes on (the last frame was kept on its visible part) and no descriptor
                # could identify the person in a detection: no re-detection
                got = self.visible_part(image, r)
                if got is not None:
                    (shape, vis), why = got, ""
            if why and source == "track":
                tracked_fit = (r, why)
            if not why:
                self.previous = shape
                self._kept = None if vis is None else vis.kept
                self.from_visible += vis is not None
                if vis is None and r.robust_scale is not None:
                    self._sigma = float(r.robust_scale)
                self._carry = CARRY_LOST
                return TrackResult(True, self._smooth(shape, source), r.quality, source, "", r,
                                   None if vis is None else vis.fraction)  # fmt: skip
            reason = why
            return None

        if self.previous is not None:
            got = attempt("track", self.previous)
            if got is not None:
                return got
        kept, self._kept = self._kept, None
        cands, why = self._candidates(image, exclude)
        if not cands:
            reason = why
        for _kind, start, d in cands:
            got = attempt("detect", start)
            if got is not None:
                return got
            if d is not None and identified is None:
                identified = start
        if identified is not None:
            # the person is there (their descriptor) but the AAM cannot fit them: the frame gets
            # the detector's landmarks projected on the person's shape model
            shape = self._project(identified)
            self.from_detector += 1
            self.previous, self._carry = shape, CARRY_LOST
            return TrackResult(True, self._smooth(shape, "detector"), None, "detector", reason, last)
        if tracked_fit is not None and (kept is None or self.descriptor is not None) and self.min_visible is not None:
            r, why = tracked_fit
            if why.startswith(("quality", "shape mode")):
                # no detection fits, but the fit from the previous frame (the same person: no cut between)
                # may be that person behind something (a hand): scored on the part of the face the robust
                # fit keeps
                self._kept = kept
                got = self.visible_part(image, r)
                if got is not None:
                    shape, vis = got
                    self.previous, self._kept = shape, vis.kept
                    self.from_visible += 1
                    self._carry = CARRY_LOST
                    return TrackResult(True, self._smooth(shape, "track"), r.quality, "track", "", r, vis.fraction)
        if carried is not None and self._carry > 0 and self.min_visible is not None:
            # lost behind something within the shot: the next frame starts from the last fit kept
            # again (and its visible part), for at most CARRY_LOST frames in a row
            self._carry -= 1
            self.previous, self._kept = carried, kept
        else:
            self.previous, self._carry = None, 0
        self._smooth_c = None
        q = None if last is None or not np.isfinite(last.quality) else float(last.quality)
        return TrackResult(False, None, q, "none", reason, last)

    def visible_part(self, image, r: FitResult):
        """The fit ``r`` of a partly covered face, when its visible part passes: ``(shape,
        visible)``, else None. The shape is ``r``'s on the shape model with every mode clipped
        (:meth:`_bounded`: unfolded), inside the image;
        :func:`pyengine.aam.accept.visible` of it (the IRLS started from the last frame's visible
        triangles) keeps at least ``min_visible`` of the face and scores within ``max_quality``
        there."""
        from . import accept

        if r.diverged or not np.all(np.isfinite(r.shape)):
            return None
        shape = self._bounded(r.shape)
        if shape is None:
            return None
        h, w = np.shape(image)[:2]
        c = shape.mean(axis=0)
        if not (0 <= c[0] < w and 0 <= c[1] < h):
            return None
        v = accept.visible(self.fitter, image, shape, self._kept, self.fitter.data[0].reject, self._sigma)
        return (shape, v) if v.fraction >= self.min_visible and v.score <= self.max_quality else None

    def fit(self, image: np.ndarray, start: np.ndarray, near: bool = False) -> FitResult:
        """The model fitted to ``image`` from the image-space shape ``start`` (``near``: the start is
        the previous frame's fit, :meth:`pyengine.aam.fit.Fitter.fit_batch`).

        A face larger than ``max_face_px`` (``max_face_scale`` × the fine level's reference) is
        fitted on the crop around ``start`` (``PRESCALE_MARGIN`` face sizes on each side) shrunk
        by the smallest integer factor ``k`` that brings the face to ``max_face_px`` or below
        (``cv2.INTER_AREA``: the mean of each k×k block of the frame's own uint8 pixels); the
        result's shape is carried back to the frame (pixel centres: ``p = k (p' + 0.5) - 0.5 +
        origin``). So the fit's own work -- the grey
        conversion and the pyramid of its crop -- does not grow with the frame: the reference
        frame samples the same number of pixels of a larger face either way."""
        s = np.asarray(start, dtype=np.float64)
        fit = self.fitter.fit if self.batcher is None else self.batcher.fit
        if self.max_face_px is None or not np.all(np.isfinite(s)):
            return fit(image, s, near)
        lo, hi = s.min(axis=0), s.max(axis=0)
        size = float(max(hi - lo))
        if size <= self.max_face_px:
            return fit(image, s, near)
        import cv2

        a = np.asarray(image)
        h, w = a.shape[:2]
        k = int(np.ceil(size / self.max_face_px))  # an integer factor: cv2's block-average fast path
        m = PRESCALE_MARGIN * size
        x0, y0 = max(0, int(np.floor(lo[0] - m))), max(0, int(np.floor(lo[1] - m)))
        cw, ch = (min(w, int(np.ceil(hi[0] + m)) + 1) - x0) // k, (min(h, int(np.ceil(hi[1] + m)) + 1) - y0) // k
        if cw < 2 or ch < 2:  # the shape is (almost) outside the image: nothing to resize
            return fit(image, s, near)
        small = cv2.resize(a[y0 : y0 + k * ch, x0 : x0 + k * cw], (cw, ch), interpolation=cv2.INTER_AREA)
        scale = 1.0 / k
        origin = np.array([x0, y0], dtype=np.float64)
        r = fit(small, (s - origin + 0.5) * scale - 0.5, near)
        self.prescaled += 1
        r.shape = (r.shape + 0.5) / scale - 0.5 + origin
        from .model import to_level

        r.params = self.fitter.project(0, to_level(r.shape, self.fitter.levels[0].image_scale))
        return r

    def _bounded(self, shape: np.ndarray) -> np.ndarray | None:
        """``shape`` (image pixels) on the fine level's shape model with each mode clipped to ±k
        standard deviations of the training set (times the pose's scale: the modes of ``c`` are in
        level pixels), for the first k of ``max_sigma``, 2, 1, 0 that leaves the mesh unfolded
        (what the visible part of a covered face does not hold, the training set's spread bounds;
        k = 0 is the mean shape in the fit's pose); None when even that folds."""
        from .model import from_level, to_level

        lv = self.fitter.levels[0]
        c = np.array(self.fitter.project(0, to_level(shape, lv.image_scale)), dtype=np.float64)
        sd = self._mode_sd(c)
        for k in (self.max_sigma, 2.0, 1.0, 0.0):
            ck = c.copy()
            if sd.size:
                ck[4:] = np.clip(c[4:], -k * sd, k * sd)
            out = from_level(self.fitter.shape_of(0, ck), lv.image_scale)
            if not _folded(out):
                return out
        return None

    def _mode_sd(self, c: np.ndarray) -> np.ndarray:
        """The training set's standard deviation of each shape mode in the units of the fine level's
        parameters ``c``: the modes of ``c`` are in level pixels of the posed shape, so ``shape_sd``
        (of shapes at the reference's scale) times the similarity's scale ``|1 + a, b|``."""
        lv, ld = self.fitter.levels[0], self.fitter.data[0]
        raw = c[:4] @ np.asarray(ld.sim, dtype=np.float64).T  # a - 1, b, tx, ty
        return float(np.hypot(1.0 + raw[0], raw[1])) * np.asarray(lv.shape_sd, dtype=np.float64)

    def _project(self, shape: np.ndarray) -> np.ndarray:
        """``shape`` (image pixels) projected on the fine level's shape model (similarity + modes,
        each mode clipped to ±max_sigma standard deviations, :meth:`_mode_sd`: at the pose's scale)."""
        from .model import from_level, to_level

        lv = self.fitter.levels[0]
        c = np.array(self.fitter.project(0, to_level(shape, lv.image_scale)), dtype=np.float64)
        sd = self._mode_sd(c)
        if sd.size:
            c[4:] = np.clip(c[4:], -self.max_sigma * sd, self.max_sigma * sd)
        return from_level(self.fitter.shape_of(0, c), lv.image_scale)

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


class FitBatcher:
    """The fits of several trackers of one model, each in a thread of its own (one per stream:
    ``pyengine bench stream --streams N``), run together: one :meth:`~pyengine.aam.fit.Fitter.fit_batch`
    -- one OpenCL launch per pyramid level, a work-group per face -- instead of one launch per
    face and level.

    :meth:`fit` queues a face and waits; the caller that brings the queue to ``streams`` faces
    (or whose wait of ``wait_s`` runs out first) fits the whole queue and hands every caller its
    own result. A stream that ends :meth:`leave` s, so the others stop waiting for it. The
    results are those of one fit each (the same kernels, a work-group per face)."""

    def __init__(self, streams: int, wait_s: float = 0.01):
        if streams < 1:
            raise ValueError(f"streams must be >= 1, got {streams!r}")
        self.streams = int(streams)
        self.wait_s = float(wait_s)
        self.fitter = None
        self._cond = threading.Condition()
        self._queue: list = []
        self.batches = 0  # fit_batch calls
        self.fits = 0  # faces fitted

    def bind(self, fitter) -> None:
        """The fitter every tracker using this batcher shares (the same model and fit options)."""
        with self._cond:
            if self.fitter is None:
                self.fitter = fitter
            elif fitter is not self.fitter:
                raise ValueError("a FitBatcher batches the fits of one model with one set of fit options")

    def leave(self) -> None:
        """One stream has ended: batches no longer wait for its faces."""
        with self._cond:
            self.streams = max(1, self.streams - 1)
            self._cond.notify_all()

    def fit(self, image, start, near: bool = False) -> FitResult:
        slot: dict = {"near": bool(near)}
        with self._cond:
            self._queue.append((image, start, slot))
            self._cond.notify_all()
            deadline = time.monotonic() + self.wait_s
            while "batch" not in slot and len(self._queue) < self.streams:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            batch = None
            if "batch" not in slot:  # this caller runs the queue (itself included)
                batch, self._queue = self._queue, []
                for _, _, sl in batch:
                    sl["batch"] = True
        if batch is not None:
            try:
                # one launch for all: the "near" fit (the smaller crop) only when every face in it
                # starts near
                near_all = all(b[2]["near"] for b in batch)
                results, error = self.fitter.fit_batch([b[0] for b in batch], [b[1] for b in batch], near_all), None
            except BaseException as e:  # noqa: BLE001 - every caller of the batch gets it
                results, error = None, e
            with self._cond:
                self.batches += 1
                self.fits += len(batch)
                for k, (_, _, sl) in enumerate(batch):
                    sl["result"], sl["error"] = (None if results is None else results[k]), error
                self._cond.notify_all()
        with self._cond:
            while "result" not in slot:
                self._cond.wait()
        if slot["error"] is not None:
            raise slot["error"]
        return slot["result"]

    def stats(self) -> dict:
        return {"fit_batches": self.batches, "fits_batched": self.fits,
                "mean_batch": round(self.fits / self.batches, 3) if self.batches else None}  # fmt: skip


def _grey_thumb(image) -> tuple[np.ndarray, float]:
    """The grey (Rec. 601) of every 8th pixel and its scale: for uint8 RGB(A) taken in integers,
    ``1000 g = 299 R + 587 G + 114 B`` (scale 1000), else in floats (scale 1)."""
    a = np.asarray(image)[::8, ::8]
    if a.ndim == 3 and a.shape[2] >= 3 and a.dtype == np.uint8:
        return a[..., 0] * np.int32(299) + a[..., 1] * np.int32(587) + a[..., 2] * np.int32(114), 1000.0
    if a.ndim == 3 and a.shape[2] >= 3:
        return a[..., 0] * 0.299 + a[..., 1] * 0.587 + a[..., 2] * 0.114, 1.0
    return (a if a.ndim == 2 else a[..., 0]), 1.0


def _histogram(g: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1000.0:
        h = np.bincount((g // 16000).ravel(), minlength=16)[:16]
    else:
        h, _ = np.histogram(g, bins=16, range=(0, 256))
    return h / max(1, h.sum())


def _layout(g: np.ndarray, scale: float) -> np.ndarray:
    h, w = g.shape
    n = CUT_GRID
    if h < n or w < n:  # a tiny frame: every cell gets the mean of all
        return np.full((n, n), float(np.mean(g)) / (255.0 * scale))
    rows, cols, counts = _layout_cells(h, w)
    sums = np.add.reduceat(np.add.reduceat(g, rows, axis=0, dtype=np.float64), cols, axis=1)
    return sums / counts / (255.0 * scale)


@lru_cache(maxsize=8)
def _layout_cells(h: int, w: int) -> tuple[list[int], list[int], np.ndarray]:
    """The first rows and columns of the ``CUT_GRID`` × ``CUT_GRID`` cells of an ``h`` × ``w``
    thumbnail and each cell's pixel count (once per frame size, not per frame)."""
    n = CUT_GRID
    rows, cols = [i * h // n for i in range(n)], [j * w // n for j in range(n)]
    counts = np.outer(np.diff(rows + [h]), np.diff(cols + [w]))
    counts.flags.writeable = False
    return rows, cols, counts


def cut_signature(image) -> np.ndarray:
    """A frame's shot signature: the normalised 16-bin histogram of the grey (Rec. 601) of every 8th
    pixel. For uint8 RGB(A) the grey is taken in integers, ``1000 g = 299 R + 587 G + 114 B`` (bin
    ``⌊1000 g / 16000⌋``), counted by ``bincount``: the thumbnail of a 1080p frame costs tens of µs."""
    return _histogram(*_grey_thumb(image))


def cut_layout(image) -> np.ndarray:
    """A frame's layout signature: the mean grey (0..1) of each cell of a ``CUT_GRID`` × ``CUT_GRID``
    grid over the thumbnail of :func:`cut_signature` (every 8th pixel; cell ``(i, j)`` holds the
    thumbnail's rows ``⌊i h / n⌋ .. ⌊(i + 1) h / n⌋ − 1`` and the same for the columns)."""
    return _layout(*_grey_thumb(image))


@lru_cache(maxsize=1)
def _fold_reference() -> tuple[np.ndarray, np.ndarray]:
    """:func:`~pyengine.aam.landmarks.fold_test_triangles` and the sign of each one's area on the
    canonical template (once, not on every fit's test)."""
    tris = fold_test_triangles()
    ref = np.sign(signed_areas(canonical_template().points, tris))
    ref.flags.writeable = False
    return tris, ref


def _folded(shape: np.ndarray) -> bool:
    """Whether a fold-test triangle of ``shape`` flipped: ``folded_triangles(shape,
    fold_test_triangles()).any()`` with the template's signs computed once."""
    tris, ref = _fold_reference()
    return bool((np.sign(signed_areas(shape, tris)) != ref).any())


def _inside_any(point, shapes) -> bool:
    """Whether ``point`` lies inside the landmark bounding box of any of ``shapes``."""
    for s in shapes:
        s = np.asarray(s)
        lo, hi = s.min(axis=0), s.max(axis=0)
        if lo[0] <= point[0] <= hi[0] and lo[1] <= point[1] <= hi[1]:
            return True
    return False


def _iou(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    ix = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    iy = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = ix * iy
    return inter / (aw * ah + bw * bh - inter) if inter > 0 else 0.0


def _known_distance(box, known) -> float | None:
    """The descriptor distance of the last detection's box that overlaps ``box`` (IoU > 0.5): the
    same face one frame on, no new descriptor needed."""
    for b, d in known:
        if _iou(box, b) > 0.5:
            return d
    return None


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
