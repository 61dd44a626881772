"""Occlusion masks from the robust fit's residual (DESIGN §10; Gross, Matthews & Baker 2006).

A robust fit (:class:`pyengine.aam.fit.Fitter` with ``robust=``) leaves, on
the fine level's reference pixels, the residual ``r = e − Qλ_w`` of the
weighted appearance fit and its robust scale ``σ`` (1.4826 median |r|).
Pixels the person's own model cannot explain — a hand, a microphone, hair —
have ``|r| ≫ σ``. Per frame (:meth:`OcclusionTracker.update`):

1. a soft score per reference pixel, ``s = clip((|r|/σ − lo) / (hi − lo), 0, 1)``
   (``lo``, ``hi`` in robust standard deviations; Tukey's weight is 0 beyond 4.685);
2. scattered into the reference frame (the fine level's ``frame_shape``),
   morphologically opened (specks out) and closed (holes in) with OpenCV, then
   blurred by a normalised Gaussian (the mask's edge, not the face's border, is
   what softens);
3. stabilised in time in the reference frame (it moves with the face, so a
   still occluder on a moving face stays put): a rising score is taken at once
   (an occluder is never painted over while it comes in), a falling one decays
   as ``m ← d·m + (1 − d)·s``;
4. below ``min_fraction`` of the face the mask is empty (no work downstream).

The mask is carried to the avatar's layers through the canonical grid: a
canonical-grid pixel lies in a template triangle, the same triangle of the
reference frame's mesh ``s0`` gives its reference position
(:func:`grid_map`), and :meth:`Occlusion.keep_grid` is ``255 (1 − m)`` on the
whole grid; each layer's ``keep`` (:class:`pyengine.avatar.render.Layer`) is
its box of it, so the compositor draws the avatar with alpha × (1 − occlusion)
and what covers the face stays in front.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .landmarks import canonical_template
from .warp import rasterize


@dataclass
class Occlusion:
    """One frame's occlusion mask in the fine level's reference frame."""

    mask: np.ndarray  # (h, w) float32 in [0, 1], the reference frame (frame_shape)
    fraction: float  # the mean of the mask over the face's reference pixels
    level_key: int  # id of the FitLevel whose reference frame it is in

    def keep_grid(self, level) -> np.ndarray:
        """``255 (1 − m)`` (uint8) on the whole canonical grid (the layers' texture grid)."""
        import cv2

        mx, my = grid_map(level)
        occ = cv2.remap(self.mask, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return np.ascontiguousarray(np.rint(255.0 * (1.0 - np.clip(occ, 0.0, 1.0))).astype(np.uint8))


_MAPS: dict[int, tuple] = {}


def grid_map(level) -> tuple[np.ndarray, np.ndarray]:
    """``(map_x, map_y)`` float32 on the canonical grid: the reference-frame position of every
    grid pixel through the template mesh → ``level.s0`` (−1 outside the face)."""
    key = id(level)
    hit = _MAPS.get(key)
    if hit is not None and hit[0] is level:
        return hit[1]
    maps = _grid_map(np.asarray(level.s0, dtype=np.float64))
    if len(_MAPS) > 16:
        _MAPS.clear()
    _MAPS[key] = (level, maps)
    return maps


def _grid_map(s0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = canonical_template()
    ras = _grid_raster()
    h, w = t.grid_shape
    pos = ras.positions(s0, t.triangles)  # (P, 2) reference-frame positions of the grid's face pixels
    mx = np.full(h * w, -1.0, dtype=np.float32)
    my = np.full(h * w, -1.0, dtype=np.float32)
    mx[ras.pixel_index] = pos[:, 0]
    my[ras.pixel_index] = pos[:, 1]
    return mx.reshape(h, w), my.reshape(h, w)


@lru_cache(maxsize=1)
def _grid_raster():
    t = canonical_template()
    return rasterize(t.points, t.triangles, t.grid_shape)


class OcclusionTracker:
    """Per-frame occlusion masks of one tracked face, stable in time (see the module doc).

    ``lo``, ``hi``: the soft threshold in robust standard deviations; ``open_frac``,
    ``close_frac``: the structuring elements' sizes as fractions of the reference frame's
    width (a skin-coloured hand shows mostly at its edges and where it hides the face's
    structure: the closing fills it in; the opening removes specks); ``blur``: the
    Gaussian's σ (pixels); ``decay``: the falling score's memory per frame;
    ``min_fraction``: below it the mask is empty. The defaults are the trade-off measured on
    ``bench look``'s scenes (a real skin patch on the real clip: 0.55 of its reference pixels
    found at 0.9 % false positives; a clean synthetic face: < 1 %).
    """

    def __init__(self, lo: float = 2.0, hi: float = 3.5, open_frac: float = 0.04, close_frac: float = 0.3,
                 blur: float = 1.5, decay: float = 0.6, min_fraction: float = 0.005):  # fmt: skip
        if not 0 < lo < hi:
            raise ValueError("need 0 < lo < hi")
        self.lo, self.hi = float(lo), float(hi)
        self.open_frac, self.close_frac = float(open_frac), float(close_frac)
        self.blur = float(blur)
        self.decay = float(decay)
        self.min_fraction = float(min_fraction)
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None
        self._key: int | None = None

    def update(self, fit, level) -> Occlusion | None:
        """The mask of a robust fit ``fit`` (:class:`~pyengine.aam.fit.FitResult` with
        ``residual`` and ``robust_scale``) on ``level`` (the fine :class:`FitLevel`), or
        ``None`` (no fit, not robust, or nothing occluded). ``None`` for a frame without a
        fit also resets the memory."""
        if fit is None or fit.residual is None or not fit.robust_scale or not np.isfinite(fit.robust_scale):
            self.reset()
            return None
        import cv2

        h, w = level.frame_shape
        pix = np.asarray(level.pixel_index)
        a = np.abs(np.asarray(fit.residual, dtype=np.float32)) / np.float32(fit.robust_scale)
        s = np.clip((a - self.lo) / (self.hi - self.lo), 0.0, 1.0)
        img = np.zeros(h * w, dtype=np.float32)
        img[pix] = s
        img = img.reshape(h, w)
        inside = _inside(level)
        op, cl = int(round(self.open_frac * w)), int(round(self.close_frac * w / 2))
        u = np.rint(img * 255.0).astype(np.uint8)  # (uint8 morphology: several times faster)
        if op > 1:
            u = cv2.morphologyEx(u, cv2.MORPH_OPEN, _ellipse(op))
        if cl > 1:  # the large closing at half resolution (its size is a fraction of the face anyway)
            small = cv2.resize(u, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)
            small = cv2.morphologyEx(small, cv2.MORPH_CLOSE, _ellipse(cl))
            u = np.maximum(u, cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))
        img = u.astype(np.float32) * (inside / 255.0)  # the closing does not grow the mask past the face
        if self.blur > 0:  # normalised: the face's border does not darken the mask
            num = cv2.GaussianBlur(img * inside, (0, 0), self.blur)
            den = cv2.GaussianBlur(inside, (0, 0), self.blur)
            img = np.where(inside > 0, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
        key = id(level)
        if self._prev is not None and self._key == key:
            fall = self.decay * self._prev + (1.0 - self.decay) * img
            img = np.maximum(img, fall)
        self._prev, self._key = img, key
        frac = float(img.ravel()[pix].mean())
        if frac < self.min_fraction:
            return None
        return Occlusion(img, frac, key)


@lru_cache(maxsize=32)
def _ellipse(n: int) -> np.ndarray:
    import cv2

    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (n, n))


_INSIDE: dict[int, tuple] = {}


def _inside(level) -> np.ndarray:
    hit = _INSIDE.get(id(level))
    if hit is not None and hit[0] is level:
        return hit[1]
    h, w = level.frame_shape
    m = np.zeros(h * w, dtype=np.float32)
    m[np.asarray(level.pixel_index)] = 1.0
    m = m.reshape(h, w)
    if len(_INSIDE) > 16:
        _INSIDE.clear()
    _INSIDE[id(level)] = (level, m)
    return m


@dataclass
class FrameMask:
    """An occlusion mask in frame coordinates: ``mask`` (float32 in [0, 1]) covers the frame
    crop from ``origin`` (x, y) at ``scale`` mask pixels per frame pixel."""

    mask: np.ndarray
    origin: np.ndarray
    scale: float

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The mask at frame positions ``(x, y)`` (float32 arrays of one shape; 0 outside)."""
        import cv2

        mx = ((np.asarray(x, np.float32) - self.origin[0]) * self.scale).astype(np.float32)
        my = ((np.asarray(y, np.float32) - self.origin[1]) * self.scale).astype(np.float32)
        return cv2.remap(self.mask, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def to_frame(occ: Occlusion, level, shape: np.ndarray, frame_hw: tuple[int, int]) -> FrameMask:
    """``occ`` carried into the frame by the fitted ``shape`` (image coordinates, the fit's own):
    every reference pixel lands where the fit's piecewise-affine warp puts it, on a grid of
    about one reference pixel per cell, and the cells between take their neighbours' value
    (a normalised Gaussian)."""
    import cv2

    pts = np.asarray(shape, dtype=np.float64)
    pos = _warp_matrix(level) @ pts  # (P, 2): the fit's piecewise-affine warp of every reference pixel
    lo = np.floor(pts.min(axis=0)) - 4  # (the reference pixels lie inside the mesh of the 68 points)
    hi = np.ceil(pts.max(axis=0)) + 4
    area = float(np.prod(np.maximum(hi - lo, 1.0)))
    scale = min(1.0, float(np.sqrt(1.5 * level.n_pixels / area)))  # ~ one reference pixel per cell or more
    size = np.ceil((hi - lo) * scale).astype(int) + 2
    img = np.zeros((size[1], size[0]), np.float32)
    hit = np.zeros_like(img)
    cell = np.rint((pos - lo) * scale).astype(np.int64)
    img[cell[:, 1], cell[:, 0]] = occ.mask.ravel()[np.asarray(level.pixel_index)]
    hit[cell[:, 1], cell[:, 0]] = 1.0
    # normalised convolution: the cells no reference pixel landed on take their neighbours' value
    num = cv2.GaussianBlur(img, (0, 0), 0.8)
    den = cv2.GaussianBlur(hit, (0, 0), 0.8)
    img = np.where(den > 0.05, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    del frame_hw  # (positions outside the frame are sampled as 0 by FrameMask.sample)
    return FrameMask(img, lo, scale)


_WARPS: dict[int, tuple] = {}


def _warp_matrix(level):
    """Sparse (P, 68): row p holds reference pixel p's barycentric weights on its triangle's vertices."""
    hit = _WARPS.get(id(level))
    if hit is not None and hit[0] is level:
        return hit[1]
    import scipy.sparse as sp

    tri = canonical_template().triangles[np.asarray(level.pixel_tri)]
    P = len(tri)
    m = sp.csr_matrix((np.asarray(level.pixel_bary, dtype=np.float64).ravel(), (np.repeat(np.arange(P), 3),
                       tri.ravel())), shape=(P, 68))  # fmt: skip
    if len(_WARPS) > 16:
        _WARPS.clear()
    _WARPS[id(level)] = (level, m)
    return m
