"""Is a fit of a partly covered face still this model's person? The robust score on the
visible part of the face (issue 12: a hand over half the face).

The robust fit's own score (:func:`pyengine.aam.fit.robust_quality_ref`, ``1.4826 median|r| /
sd(t)``) ignores outliers up to half the reference pixels; a hand over more than that -- or one
near it -- puts the median on the hand and the fit is rejected although the rest of the face is
the person's. :func:`visible_score` scores the same fit on the face's visible part only:

1. ``t`` = the frame's grey texture warped to the fine level's reference pixels at the fit's
   shape (the fitter's own crop, pyramid and bilinear warp: :func:`pyengine.aam.fit.warp_error_ref`);
2. iteratively reweighted (Tukey's biweight at ``TUKEY_C`` robust standard deviations) least
   squares of ``t`` on ``span{1, A0, A}`` (the model's gain, bias and appearance,
   ``Q`` orthonormal), every mesh triangle whose mean weight falls below the fitter's
   ``ROBUST_TRIANGLE_MIN`` counted as covered as a whole (the fit's own rule,
   :func:`pyengine.aam.fit.robust_reject_ref`; a triangle already kept -- the last frame's visible
   part -- leaves only below ``KEEP_MIN``), the appearance fitted on the other triangles only;
3. the score is ``1.4826 median|r| / sd(t)`` over the kept triangles' pixels: the calibrated
   robust score's definition (:func:`pyengine.aam.model.calibrate_quality`) on the visible part.
   With every triangle kept and the appearance's least-squares fit it *is* that score, so the
   model's calibrated ``max_robust_quality`` applies to it.

``fraction`` is the kept pixels' share. The person's face behind a hand keeps the uncovered
triangles and scores there about as if nothing covered them (``synth_occluders``: 0.05-0.2 against
the model's 0.233); another person's face scores above the threshold on whatever it keeps (0.29-0.31
on the synthetic scenes' two subjects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .fit import MAD_SCALE, ROBUST_TRIANGLE_MIN, TUKEY_C, warp_error_ref
from .model import to_level

#: IRLS iterations of :func:`visible_score` (the kept set is stable after 2-3 on the scenes measured).
ITERATIONS = 4
#: A kept triangle leaves the visible part only when its mean weight falls below this (a triangle joins at
#: the fit's ``ROBUST_TRIANGLE_MIN``): the hysteresis keeps the visible part from shrinking frame after
#: frame onto the best-fitting triangles when the fit of a covered face is a little off (``synth_occluders``
#: frames 29-31: 0.24-0.30 of the face kept without it, 0.50-0.56 with it; another person's face scores
#: higher with it, not lower: 0.286-0.313 against 0.270-0.301, measured on the synthetic scenes' kept sets).
KEEP_MIN = 0.6


@dataclass
class Visible:
    """The visible part of a fit."""

    score: float  # 1.4826 median|r| / sd(t) over the kept pixels (1: nothing kept)
    fraction: float  # kept reference pixels / all
    sigma: float  # the robust scale over the kept pixels (grey levels)
    kept: np.ndarray  # (NT,) bool: the mesh triangles kept


def texture(fitter, image, shape) -> np.ndarray:
    """(P,) the grey texture of ``image`` at the image-space ``shape`` on the fitter's fine-level
    reference pixels (float64; the fitter's crop and level image)."""
    ld, lv = fitter.data[0], fitter.levels[0]
    per_face, origins = fitter._level_images([image], [np.asarray(shape, dtype=np.float64)], 0.15)
    c = fitter.project(0, to_level(np.asarray(shape, dtype=np.float64) - origins[0], lv.image_scale))
    e = warp_error_ref([np.asarray(per_face[0][0], dtype=np.float64)], [0], c[None], ld.x0, ld.J, lv.A0)[0]
    return e + np.asarray(lv.A0, dtype=np.float64)


def visible_score(
    fitter,
    t: np.ndarray,
    kept: np.ndarray | None = None,
    reject: float = ROBUST_TRIANGLE_MIN,
    sigma_min: float = 0.0,
    iterations: int = ITERATIONS,
    keep: float = KEEP_MIN,
) -> Visible:
    """The robust score of the texture ``t`` (P,) on its visible part (module docstring), the IRLS
    started from the triangles ``kept`` (NT,) bool (the previous frame's visible part; None: all),
    its weights' scale at least ``sigma_min`` (the robust scale of the last whole-face fit: the
    scale of the kept pixels alone shrinks as the worst of them leave, and would take the next). A
    triangle joins the visible part at a mean weight of ``reject``; one of the ``kept`` given leaves it
    only below ``min(keep, reject)``."""
    ld = fitter.data[0]
    tri = np.asarray(ld.level.pixel_tri, dtype=np.int64)
    count = np.bincount(tri).astype(np.float64)
    NT = len(count)
    Q = np.asarray(ld.Q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    has = count > 0
    # the hysteresis holds for a visible part carried from the last frame; from the whole face, one rule
    leave = reject if kept is None else min(keep, reject)
    kept = has.copy() if kept is None else (np.asarray(kept, dtype=bool)[:NT] & has)
    w = np.ones(len(t))

    def residual(wk):
        G = Q.T @ (Q * wk[:, None])
        lam = np.linalg.solve(G + np.eye(len(G)) * (1e-9 * np.trace(G) + 1e-12), Q.T @ (wk * t))
        return t - Q @ lam

    for _ in range(max(1, iterations)):
        m = kept[tri]
        if not m.any():
            break
        r = residual(w * m)
        sigma = max(MAD_SCALE * float(np.median(np.abs(r[m]))), sigma_min, 1e-6)
        u = r / (TUKEY_C * sigma)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        mean_w = np.bincount(tri, weights=w, minlength=NT) / np.maximum(count, 1.0)
        new = np.where(kept, mean_w >= leave, mean_w >= reject) & has
        if np.array_equal(new, kept):
            break
        kept = new
    m = kept[tri]
    if m.sum() < len(Q[0]) + 1:  # fewer kept pixels than the appearance has parameters
        return Visible(1.0, float(m.mean()), float("inf"), kept)
    r = residual(m.astype(np.float64))  # the calibrated score's least-squares fit, on the kept pixels
    sigma = MAD_SCALE * float(np.median(np.abs(r[m])))
    sd = float(np.std(t[m]))
    score = min(1.0, sigma / sd) if sd > 1e-9 else 1.0
    return Visible(score, float(m.mean()), sigma, kept)


def visible(
    fitter, image, shape, kept: np.ndarray | None = None, reject: float = ROBUST_TRIANGLE_MIN, sigma_min: float = 0.0
) -> Visible:
    """:func:`visible_score` of the fit ``shape`` (image pixels) in ``image``."""
    return visible_score(fitter, texture(fitter, image, shape), kept, reject, sigma_min)
