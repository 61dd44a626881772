"""Face detection (OpenCV's Haar frontal-face cascade, the paper's AdaBoost
detector, with OpenCV's profile cascade for turned faces) and the calibrated
mapping from a detection box to a starting shape. The tracker uses these
where dlib is not installed (:mod:`pyengine.aam.identity` otherwise).

The box→shape mapping is measured on a subject's training images
(:func:`calibrate`, called at the end of ``model.train``): for every image
where the cascade finds the annotated face, the landmarks' centroid offset
from the box centre and their RMS radius, both in units of the box width.
:func:`initial_shape` places the model's mean shape (upright) with the mean
offset and radius. Models without a calibration (or where no training face
was detected) use :data:`DEFAULT_CALIBRATION`, measured on the synthetic
demo subjects.
"""

from __future__ import annotations

import threading

import numpy as np

CASCADE = "haarcascade_frontalface_default.xml"
#: Turned faces (the tracker's fallback when the frontal cascade finds none; run on the image and its mirror).
PROFILE_CASCADE = "haarcascade_profileface.xml"
#: Detection runs on the image downscaled so its longer side is at most this (speed).
DETECT_MAX_SIDE = 320
SCALE_FACTOR = 1.1
MIN_NEIGHBORS = 4
MIN_FACE_FRACTION = 0.12  # smallest face side, as a fraction of the image's shorter side

#: Used when a model has no calibration: centroid offset (dx, dy) and RMS
#: radius, in box widths (measured on the demo subjects, see ``calibrate``).
DEFAULT_CALIBRATION = {"dx": -0.007, "dy": 0.14, "radius": 0.31}

_local = threading.local()


def _cascade(name: str = CASCADE):
    """One CascadeClassifier per thread and file (OpenCV's detector is not re-entrant)."""
    d = getattr(_local, "cascades", None)
    if d is None:
        d = _local.cascades = {}
    c = d.get(name)
    if c is None:
        import cv2

        path = cv2.data.haarcascades + name
        c = cv2.CascadeClassifier(path)
        if c.empty():
            raise RuntimeError(f"cannot load the Haar cascade {path}")
        d[name] = c
    return c


def _grey_u8(image: np.ndarray) -> np.ndarray:
    import cv2

    a = np.asarray(image)
    if a.ndim == 3:
        a = cv2.cvtColor(np.ascontiguousarray(a[..., :3], dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    elif a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return a


def detect(image: np.ndarray, profile: bool = False) -> np.ndarray:
    """Frontal faces in an RGB (or grey) image: ``(n, 4)`` float boxes
    ``(x, y, w, h)`` in image pixels, largest first. With ``profile``, when
    the frontal cascade finds none, the profile cascade on the image and on
    its mirror (faces turned either way)."""
    import cv2

    g = _grey_u8(image)
    h, w = g.shape
    f = min(1.0, DETECT_MAX_SIDE / max(h, w))
    small = cv2.resize(g, (max(1, round(w * f)), max(1, round(h * f))), interpolation=cv2.INTER_AREA) if f < 1 else g
    small = cv2.equalizeHist(small)
    side = max(20, int(MIN_FACE_FRACTION * min(small.shape)))
    boxes = _cascade().detectMultiScale(small, SCALE_FACTOR, MIN_NEIGHBORS, minSize=(side, side))
    if len(boxes) == 0 and profile:
        prof = _cascade(PROFILE_CASCADE)
        found = [np.asarray(b, dtype=np.float64).reshape(-1, 4)
                 for b in (prof.detectMultiScale(small, SCALE_FACTOR, MIN_NEIGHBORS, minSize=(side, side)),)]
        mirrored = prof.detectMultiScale(np.ascontiguousarray(small[:, ::-1]), SCALE_FACTOR, MIN_NEIGHBORS,
                                         minSize=(side, side))  # fmt: skip
        if len(mirrored):
            m = np.asarray(mirrored, dtype=np.float64).reshape(-1, 4)
            m[:, 0] = small.shape[1] - m[:, 0] - m[:, 2]
            found.append(m)
        boxes = np.concatenate(found) if found else np.zeros((0, 4))
    if len(boxes) == 0:
        return np.zeros((0, 4))
    boxes = np.asarray(boxes, dtype=np.float64) / f
    return boxes[np.argsort(-boxes[:, 2] * boxes[:, 3])]


def _centre_radius(shape: np.ndarray) -> tuple[np.ndarray, float]:
    s = np.asarray(shape, dtype=np.float64)
    c = s.mean(axis=0)
    return c, float(np.sqrt(((s - c) ** 2).sum(axis=1).mean()))


def match_box(boxes: np.ndarray, shape: np.ndarray) -> int | None:
    """The box that holds the annotated face (its centre inside the landmarks'
    bounding box and a plausible size), or ``None``."""
    s = np.asarray(shape, dtype=np.float64)
    lo, hi = s.min(axis=0), s.max(axis=0)
    size = float(max(hi - lo))
    best, best_d = None, np.inf
    for i, (x, y, w, h) in enumerate(np.asarray(boxes).reshape(-1, 4)):
        cx, cy = x + w / 2, y + h / 2
        if not (lo[0] <= cx <= hi[0] and lo[1] <= cy <= hi[1]) or not 0.5 * size <= w <= 2.0 * size:
            continue
        d = float(np.hypot(cx - (lo[0] + hi[0]) / 2, cy - (lo[1] + hi[1]) / 2))
        if d < best_d:
            best, best_d = i, d
    return best


def calibrate(images, shapes) -> dict | None:
    """Measure the box→shape mapping on annotated images.

    Returns ``{"dx", "dy", "radius", "dx_sd", "dy_sd", "radius_sd",
    "n_detected", "n_images", "cascade", ...}`` (offsets and radius in box
    widths), or ``None`` when the cascade finds none of the annotated faces.
    """
    offs, radii = [], []
    for img, s in zip(images, shapes):
        boxes = detect(img)
        i = match_box(boxes, s)
        if i is None:
            continue
        x, y, w, h = boxes[i]
        c, r = _centre_radius(s)
        offs.append(((c[0] - (x + w / 2)) / w, (c[1] - (y + h / 2)) / w))
        radii.append(r / w)
    if not radii:
        return None
    o = np.asarray(offs)
    rr = np.asarray(radii)
    return {
        "dx": float(o[:, 0].mean()),
        "dy": float(o[:, 1].mean()),
        "radius": float(rr.mean()),
        "dx_sd": float(o[:, 0].std()),
        "dy_sd": float(o[:, 1].std()),
        "radius_sd": float(rr.std()),
        "n_detected": int(len(rr)),
        "n_images": int(len(images)),
        "cascade": CASCADE,
        "scale_factor": SCALE_FACTOR,
        "min_neighbors": MIN_NEIGHBORS,
        "detect_max_side": DETECT_MAX_SIDE,
    }


def initial_shape(model, box) -> np.ndarray:
    """A starting shape (68, 2) in image pixels for a detection ``box``
    ``(x, y, w, h)``: the model's mean shape, upright, placed and sized by the
    model's calibration (or :data:`DEFAULT_CALIBRATION`)."""
    cal = getattr(model, "detector", None) or DEFAULT_CALIBRATION
    mean = np.asarray(model.levels[0].s0 if hasattr(model, "levels") else model.s0, dtype=np.float64)
    c, r = _centre_radius(mean)
    x, y, w, h = (float(v) for v in box)
    centre = np.array([x + w / 2 + cal["dx"] * w, y + h / 2 + cal["dy"] * w])
    return (mean - c) * (cal["radius"] * w / r) + centre
