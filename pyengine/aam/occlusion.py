"""Occlusion masks from the robust fit's residual and the person's colour (DESIGN §10; Gross,
Matthews & Baker 2006).

A robust fit (:class:`pyengine.aam.fit.Fitter` with ``robust=``) leaves, on
the fine level's reference pixels, the residual ``r = e − Qλ_w`` of the
weighted appearance fit and its robust scale ``σ`` (1.4826 median |r|).
Pixels the person's own model cannot explain — a hand, a microphone, hair —
have ``|r| ≫ σ``. Per frame (:meth:`OcclusionTracker.update`):

1. a soft score per reference pixel, the larger of two cues:
   * grey: ``clip((|r| / (σ v_p) − lo) / (hi − lo), 0, 1)`` (``lo``, ``hi`` in robust
     standard deviations; ``v_p`` the appearance model's own spread at the pixel over its
     median, at least 0.25: the eyes and the mouth vary more than the cheeks, and so do their
     residuals), 0 on the eyes' and mouth's openings (the transfer copies them from the frame);
   * colour (with the person's model and the frame): the chroma distance of the frame at the
     pixel from the model's RGB face texture there (:class:`ColourModel`), so an occluder of
     another colour is found even where its grey matches (a patch of another person's skin);
2. scattered into the reference frame (the fine level's ``frame_shape``) and cleaned with
   OpenCV on uint8: opened (specks out), gated in time (a pixel enters the mask when it scored
   in the previous frame too, or lies in the previous mask: a speck of one frame does not
   flash), blobs under ``min_area`` of the face removed, closed at a quarter of the
   resolution (a skin-coloured hand shows mostly at its edges and where it hides the face's
   structure: the closing fills it in), grown (to the occluder's edges, where a pixel half on
   the occluder scores low), and blurred by a normalised Gaussian (the mask's edge, not the
   face's border, is what softens);
3. stabilised in time in the reference frame (it moves with the face, so a
   still occluder on a moving face stays put): a rising score is taken at once, a falling one
   decays as ``m ← d·m + (1 − d)·s``;
4. below ``min_fraction`` of the face the mask is empty (no work downstream).

The per-level constants (the warp matrix, the inside and its blurred normaliser, the
openings, ``v_p``, the colour model) are computed once per level and model.

The mask is carried to the avatar's layers through the frame (:func:`to_frame` →
:class:`FrameMask`, sampled on the avatar's texture grid by :meth:`FrameMask.on_grid`) or
through the canonical grid: a canonical-grid pixel lies in a template triangle, the same
triangle of the reference frame's mesh ``s0`` gives its reference position
(:func:`grid_map`), and :meth:`Occlusion.keep_grid` is ``255 (1 − m)`` on the
whole grid; each layer's ``keep`` (:class:`pyengine.avatar.render.Layer`) is
its box of it, so the compositor draws the avatar with alpha × (1 − occlusion)
and what covers the face stays in front.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..native import native_function
from .landmarks import canonical_template
from .warp import rasterize


@dataclass
class Occlusion:
    """One frame's occlusion mask in the fine level's reference frame."""

    mask: np.ndarray  # float32 in [0, 1]: the reference frame (frame_shape) every `step`-th pixel (cell (i, j)
    fraction: float  # is reference pixel (step·i, step·j)); the mean of the mask over the face's cells
    level_key: int  # id of the FitLevel whose reference frame it is in
    points: np.ndarray | None = None  # (68, 2) the fit's shape it came from (image coordinates)
    positions: np.ndarray | None = None  # (n, 2) the frame positions of the cells' pixels (OcclusionTracker's)
    step: int = 1

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The mask at reference-frame positions ``(x, y)`` (float32 arrays of one shape;
        bilinear between cells, 0 outside)."""
        import cv2

        sx = np.asarray(x, np.float32) * np.float32(1.0 / self.step)
        sy = np.asarray(y, np.float32) * np.float32(1.0 / self.step)
        return cv2.remap(self.mask, sx, sy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)

    def at_pixels(self, level) -> np.ndarray:
        """(P,) the mask at ``level``'s reference pixels."""
        h, w = level.frame_shape
        ys, xs = np.divmod(np.asarray(level.pixel_index), w)
        return self.at(xs[None].astype(np.float32), ys[None].astype(np.float32))[0]

    def keep_grid(self, level) -> np.ndarray:
        """``255 (1 − m)`` (uint8) on the whole canonical grid (the layers' texture grid)."""
        mx, my = grid_map(level)
        occ = self.at(mx, my)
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

    ``model``: the person's :class:`~pyengine.aam.model.Model`; with it, and the frame given to
    :meth:`update`, the colour cue is on. ``lo``, ``hi``: the grey residual's soft threshold in
    robust standard deviations; ``pixel_scale``: the power of ``v_p`` that divides the residual
    (0: none); ``colour_lo``, ``colour_hi``: the chroma distance's, in the colour model's
    per-pixel standard deviations; ``open_frac``, ``close_frac``, ``grow_frac``: the
    structuring elements' sizes as fractions of the reference frame's width; ``min_area``: the
    smallest blob kept, as a fraction of the face's pixels; ``confirm``: the gate in time,
    ``motion_frac`` how far (a fraction of the width) an occluder may move in a frame and pass it;
    ``blur``: the Gaussian's σ (pixels); ``decay``: the falling score's memory per frame;
    ``min_fraction``: below it the mask is empty. The defaults are the trade-off measured on
    ``bench look``'s scenes (occluders kept against the masked fraction of clean frames).
    """

    def __init__(self, model=None, lo: float = 2.0, hi: float = 3.5, pixel_scale: float = 1.0,
                 colour_lo: float = 2.0, colour_hi: float = 3.5, open_frac: float = 0.025,
                 close_frac: float = 0.3, grow_frac: float = 0.03, min_area: float = 0.02,
                 confirm: bool = True, motion_frac: float = 0.08, blur: float = 1.5, decay: float = 0.6,
                 min_fraction: float = 0.005, native: bool | None = None):  # fmt: skip
        if not 0 < lo < hi or not 0 < colour_lo < colour_hi:
            raise ValueError("need 0 < lo < hi and 0 < colour_lo < colour_hi")
        self.model = model
        self.lo, self.hi, self.pixel_scale = float(lo), float(hi), float(pixel_scale)
        self.colour_lo, self.colour_hi = float(colour_lo), float(colour_hi)
        self.open_frac, self.close_frac, self.grow_frac = float(open_frac), float(close_frac), float(grow_frac)
        self.min_area, self.confirm, self.motion_frac = float(min_area), bool(confirm), float(motion_frac)
        self.blur = float(blur)
        self.decay = float(decay)
        self.min_fraction = float(min_fraction)
        self.native = native_available() if native is None else bool(native)
        self._pass: tuple | None = None  # (level, its colour model or None, its _native.OcclusionPass)
        self.reset()
        levels = getattr(model, "levels", None)
        if levels:  # the fine level's work made now (setup), not on the stream's first tracked frame
            self.prepare(levels[0])

    def prepare(self, level) -> None:
        """Make what :meth:`update` needs for ``level`` (the fine :class:`FitLevel`) before the first
        frame: the level's geometry (its warp matrices; scipy.sparse imported), the model's colour
        model and, with ``native``, the registered Rust pass. Otherwise the first tracked frame
        does it (~0.2 s holding the GIL on the engine's track thread). Cached: a second tracker of the
        same model and level costs nothing."""
        if self.native:
            self._native_pass(level)
        else:
            _geometry(level)
            if self.model is not None:
                colour_model(self.model, level)

    def reset(self) -> None:
        self._prev: np.ndarray | None = None  # the last mask (float32, the reference frame)
        self._prev_u8: np.ndarray | None = None  # the same as uint8 (the gate in time)
        self._raw: np.ndarray | None = None  # the last opened score (uint8)
        self._key: int | None = None
        self.last: Occlusion | None = None  # the last update's mask (None: nothing occluded)
        if getattr(self, "_pass", None) is not None:
            self._pass[2].reset()

    def update(self, fit, level, frame=None) -> Occlusion | None:
        """The mask of a robust fit ``fit`` (:class:`~pyengine.aam.fit.FitResult` with
        ``residual`` and ``robust_scale``) on ``level`` (the fine :class:`FitLevel`), or
        ``None`` (no fit, not robust, or nothing occluded). ``frame``: the frame fitted (RGB or
        RGBA uint8, image coordinates of ``fit.shape``), for the colour cue. ``None`` for a
        frame without a fit also resets the memory. The mask is on every 2nd reference pixel
        (``Occlusion.step`` 2): the cleaning's sizes are fractions of the face anyway.

        With ``native`` (the default where the extension has it) the whole frame is one Rust
        pass (``pyengine._native.OcclusionPass``, the GIL released); :meth:`update_numpy` is
        the numpy/OpenCV reference it is held to (``tests/test_occl_native.py``)."""
        if not self.native:
            return self.update_numpy(fit, level, frame)
        self.last = None
        if fit is None or fit.residual is None or not fit.robust_scale or not np.isfinite(fit.robust_scale):
            self.reset()
            return None
        p, has_colour = self._native_pass(level)
        pts = np.asarray(fit.shape, dtype=np.float64)
        f = None
        if has_colour and frame is not None:
            f = np.asarray(frame)
            if f.ndim != 3 or f.dtype != np.uint8:
                f = np.ascontiguousarray(f.reshape(f.shape[0], f.shape[1], -1) if f.ndim >= 2 else f, np.uint8)
            elif not f.flags.c_contiguous:
                f = np.ascontiguousarray(f)
        res = np.asarray(fit.residual, dtype=np.float32)
        img, frac, pos = p.update(res if res.flags.c_contiguous else np.ascontiguousarray(res),
                                  float(fit.robust_scale), pts.astype(np.float32), f)  # fmt: skip
        self.last = None if frac < self.min_fraction else Occlusion(img, float(frac), id(level), pts, pos, 2)
        return self.last

    def _native_pass(self, level):
        """``(the registered native pass of level, whether it has the colour cue)``, made on
        first use; a new level starts without memory, as in :meth:`update_numpy`."""
        hit = self._pass
        if hit is not None and hit[0] is level:
            return hit[2], hit[1] is not None
        from .. import _native

        cm = None if self.model is None else colour_model(self.model, level)
        g = _geometry(level)
        h, w = level.frame_shape
        w2 = g.cells[1]
        op, mv = int(round(self.open_frac * w)), int(round(self.motion_frac * w2))
        gr, cl = int(round(self.grow_frac * w2)), int(round(self.close_frac * w2 / 2))
        kern = tuple(_ellipse(n) if n > 1 and on else None
                     for n, on in ((op, True), (mv, self.confirm), (cl, True), (gr, True)))  # fmt: skip
        colour = None
        if cm is not None:
            colour = (cm.mean, cm.inv_sd, cm._valid_f, np.ascontiguousarray(cm.probe, np.int64))
        sv, sw = g.sub_rows()
        blur = self.blur / 2 if self.blur > 0 else 0.0
        p = _native.OcclusionPass(
            h, w, g.pix.astype(np.int64), g.grey_weight(self.pixel_scale), g.inside_u8,
            np.ascontiguousarray(g.inside_255, np.float32), g.inv_den(blur) if blur > 0 else None,
            np.ascontiguousarray(g.face_weight.reshape(g.cells)), g.pix_sub.astype(np.int64), sv, sw, colour, kern,
            self.lo, self.hi, self.colour_lo, self.colour_hi, self.min_area * g.P if self.min_area > 0 else 0.0,
            self.confirm, blur, self.decay, 68)  # fmt: skip
        if hit is not None:  # (a previous level's memory is not carried over)
            self.reset()
        self._pass = (level, cm, p)
        return p, cm is not None

    def update_numpy(self, fit, level, frame=None) -> Occlusion | None:
        """The numpy/OpenCV reference of :meth:`update` (the same arguments and result)."""
        self.last = None
        if fit is None or fit.residual is None or not fit.robust_scale or not np.isfinite(fit.robust_scale):
            self.reset()
            return None
        import cv2

        g = _geometry(level)
        h, w = level.frame_shape
        h2, w2 = g.cells
        sig = float(fit.robust_scale)
        a = np.abs(np.asarray(fit.residual, dtype=np.float32)[: g.P])
        a *= g.grey_weight(self.pixel_scale)  # 1 / v_p^power, 0 on the openings
        a -= np.float32(self.lo * sig)
        a *= np.float32(255.0 / ((self.hi - self.lo) * sig))
        np.clip(a, 0.0, 255.0, out=a)
        u = g.scratch  # full resolution (zero outside the face)
        u.ravel()[g.pix_at] = a  # (float32 → uint8 truncates)
        pts = np.asarray(fit.shape, dtype=np.float64)
        pos = None
        cm = None if self.model is None or frame is None else colour_model(self.model, level)
        if cm is not None:  # on the cells' own pixels, each standing for its 2×2 block
            pos = g.positions(pts)
            d = cm.distance(frame, pos)
            d -= np.float32(self.colour_lo)
            d *= np.float32(255.0 / (self.colour_hi - self.colour_lo))
            np.clip(d, 0.0, 255.0, out=d)
            c = g.scratch2
            c.ravel()[g.pix_sub_at] = d
            np.maximum(u, cv2.dilate(c, _POOL2, anchor=(0, 0)), out=u)
            u *= g.inside_u8  # (the blocks of the face's last row and column)
        op, mv = int(round(self.open_frac * w)), int(round(self.motion_frac * w2))
        img = cv2.morphologyEx(u, cv2.MORPH_OPEN, _ellipse(op)) if op > 1 else u.copy()  # specks out
        key = id(level)
        same = self._prev is not None and self._key == key
        if self.confirm:  # enters when it scored in the previous frame, or lay in its mask, nearby
            if same and self._raw is not None:  # (the gate on the cells, brought to the pixels)
                gate = np.maximum(self._raw, self._prev_u8)
                if mv > 1:
                    gate = cv2.dilate(gate, _ellipse(mv))
                gate = cv2.warpAffine(gate, _HALF_UP, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
                self._raw = _pool(img)
                img = np.minimum(img, gate)
            else:
                self._raw = _pool(img)
        if self.min_area > 0:  # blobs of less than min_area of the face are specks, not occluders
            on = (img > 0).view(np.uint8)
            least = self.min_area * g.P
            if cv2.countNonZero(on) < least:  # all of them together are less: every blob is a speck
                img = np.zeros_like(img)
            else:  # (16-bit labels, their histogram and a lookup table: half the time of the statistics)
                n, lab = cv2.connectedComponents(on, connectivity=8, ltype=cv2.CV_16U)
                if n > 2:  # (one blob has all the pixels counted: not a speck)
                    small = cv2.calcHist([lab], [0], None, [n], [0, n]).ravel() < least
                    small[0] = False
                    if small.any() and n <= 256:
                        lut = np.zeros(256, np.uint8)
                        lut[:n] = np.where(small, 0, 255)
                        img = np.minimum(img, cv2.LUT(lab.astype(np.uint8), lut))
                    elif small.any():
                        img = np.where(small[lab], np.uint8(0), img)
        img = _pool(img)
        gr = int(round(self.grow_frac * w2))
        cl = int(round(self.close_frac * w2 / 2))
        if cl > 1:  # the large closing at half the cells' resolution (its size is a fraction of the face)
            small = cv2.resize(img, ((w2 + 1) // 2, (h2 + 1) // 2), interpolation=cv2.INTER_AREA)
            small = cv2.morphologyEx(small, cv2.MORPH_CLOSE, _ellipse(cl))
            img = np.maximum(img, cv2.resize(small, (w2, h2), interpolation=cv2.INTER_LINEAR))
        if gr > 1:
            img = cv2.dilate(img, _ellipse(gr))
        img = cv2.multiply(img, g.inside_255, dtype=cv2.CV_32F)  # the closing and growth stay inside the face
        if self.blur > 0:  # normalised: the face's border does not darken the mask
            img = cv2.GaussianBlur(img, (0, 0), self.blur / 2)
            img *= g.inv_den(self.blur / 2)
        if same:
            fall = self.decay * self._prev
            fall += (1.0 - self.decay) * img
            np.maximum(img, fall, out=img)
        self._prev, self._key = img, key
        if self.confirm:
            self._prev_u8 = cv2.convertScaleAbs(img, alpha=255.0)  # rint(255 m), saturated (m >= 0)
        frac = float(np.dot(img.ravel(), g.face_weight))  # the mean over the face's cells
        self.last = None if frac < self.min_fraction else Occlusion(img, frac, key, pts, pos, 2)
        return self.last


# BT.601 chroma (Cr, Cb) of RGB, without the offset of 128
_CHROMA = np.array([[0.5, -0.418688, -0.081312], [-0.168736, -0.331264, 0.5]], dtype=np.float32)
COLOUR_FLOOR = 3.0  # chroma levels added in quadrature to the model's spread (camera noise, compression)


@dataclass
class ColourModel:
    """The person's chroma on the mask's cells (every 2nd reference pixel of the fine level),
    from the model's own RGB
    face texture (:class:`~pyengine.aam.model.ComponentModel` ``face``: mean and
    eigentextures on the canonical grid, carried to each reference pixel through its
    triangle): the mean ``(Cr, Cb)`` per pixel, and ``1 / sqrt(s² + COLOUR_FLOOR²)`` with ``s``
    the per-pixel standard deviation of the texture model's chroma (``Σ_i sd_i² (C b_i)²``).
    ``valid``: the pixels the face texture covers (not the eyes' and mouth's openings)."""

    mean: np.ndarray  # (2, n) float32: Cr, Cb
    inv_sd: np.ndarray  # (2, n) float32
    valid: np.ndarray  # (n,) bool
    probe: np.ndarray  # (≤ 255,) indices of valid pixels spread over the face: the offset's median

    def __post_init__(self):
        self._valid_f = self.valid.astype(np.float32)

    def distance(self, frame, pos: np.ndarray) -> np.ndarray:
        """Per cell (n,) float32: the chroma distance of ``frame`` at ``pos`` (n, 2)
        from the model, ``‖(c − μ − δ) / sd‖`` with ``δ`` the face's median offset (the
        camera's white balance and the light's colour), 0 on the openings."""
        import cv2

        f = np.asarray(frame)
        if f.ndim != 3 or f.shape[2] < 3:
            return np.zeros(len(self.valid), np.float32)
        xy = np.asarray(pos, dtype=np.float32)
        px = cv2.remap(f, np.ascontiguousarray(xy[:, 0])[None], np.ascontiguousarray(xy[:, 1])[None],
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]  # fmt: skip
        c = _CHROMA @ px[:, :3].T.astype(np.float32)  # (2, P)
        c -= self.mean
        k = len(self.probe) // 2
        c -= np.partition(c[:, self.probe], k, axis=1)[:, k : k + 1]  # the median (an odd count of probes)
        c *= self.inv_sd
        d = cv2.magnitude(c[0], c[1]).ravel()
        d *= self._valid_f
        return d


_COLOUR: dict[tuple, tuple] = {}


def colour_model(model, level) -> ColourModel | None:
    """The :class:`ColourModel` of ``model`` on ``level`` (cached), or ``None`` without a face
    texture."""
    key = (id(model), id(level))
    hit = _COLOUR.get(key)
    if hit is not None and hit[0] is model and hit[1] is level:
        return hit[2]
    comp = getattr(model, "components", {}).get("face")
    cm = None if comp is None else _colour_model(comp, level, _geometry(level).sub)
    if len(_COLOUR) > 16:
        _COLOUR.clear()
    _COLOUR[key] = (model, level, cm)
    return cm


def _colour_model(comp, level, which: np.ndarray) -> ColourModel:
    import cv2

    t = canonical_template()
    gh, gw = t.grid_shape
    tri = t.triangles[np.asarray(level.pixel_tri)[which]]
    bary = np.asarray(level.pixel_bary, dtype=np.float64)[which]
    gp = np.einsum("pk,pkd->pd", bary, t.points[tri]).astype(np.float32)
    idx = np.asarray(comp.pixel_index)
    mean = np.asarray(comp.mean_texture, dtype=np.float32) @ _CHROMA.T  # (Pc, 2)
    basis = np.asarray(comp.texture_basis, dtype=np.float32).reshape(len(idx), 3, -1)  # (Pc, 3, k)
    cb = np.einsum("cj,pjk->pck", _CHROMA, basis) * np.asarray(comp.texture_sd, dtype=np.float32)
    sd = np.sqrt(np.einsum("pck,pck->pc", cb, cb))  # (Pc, 2)
    grid = np.zeros((gh * gw, 5), np.float32)
    grid[idx, :2] = mean
    grid[idx, 2:4] = sd
    grid[idx, 4] = 1.0
    smp = cv2.remap(grid.reshape(gh, gw, 5)[..., :4].copy(), gp[:, 0][None], gp[:, 1][None], cv2.INTER_LINEAR)[0]
    cover = cv2.remap(grid.reshape(gh, gw, 5)[..., 4].copy(), gp[:, 0][None], gp[:, 1][None], cv2.INTER_LINEAR)[0]
    valid = cover > 0.99
    with np.errstate(divide="ignore", invalid="ignore"):
        m = np.where(valid[:, None], smp[:, :2] / np.maximum(cover[:, None], 1e-6), 0.0)
    inv = 1.0 / np.sqrt(smp[:, 2:4] ** 2 + COLOUR_FLOOR**2)
    vi = np.flatnonzero(valid)
    probe = vi[:: max(1, len(vi) // 255)][:255]
    return ColourModel(np.ascontiguousarray(m.T, dtype=np.float32), np.ascontiguousarray(inv.T, dtype=np.float32),
                       valid, probe)  # fmt: skip


@lru_cache(maxsize=32)
def _ellipse(n: int) -> np.ndarray:
    import cv2

    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (n, n))


class _Geometry:
    """Per level, computed once: the reference pixels, the cells (every 2nd pixel: the mask's
    grid), the face's inside on them (and its blurred normaliser), the piecewise-affine warp
    matrices (every pixel, and the cells' own pixels), a scratch image."""

    def __init__(self, level):
        import cv2
        import scipy.sparse as sp

        h, w = level.frame_shape
        self.pix = np.asarray(level.pixel_index)
        self.P = len(self.pix)
        ys, xs = np.divmod(self.pix, w)
        h2, w2 = self.cells = ((h + 1) // 2, (w + 1) // 2)
        self.scratch = np.zeros((h, w), dtype=np.uint8)  # (zero outside the face: only pix is written)
        self.scratch2 = np.zeros((h, w), dtype=np.uint8)  # (only the cells' pixels are written)
        full = np.zeros(h * w, dtype=np.uint8)
        full[self.pix] = 1
        self.inside_u8 = full.reshape(h, w)
        inside = (cv2.dilate(full.reshape(h, w), _SQUARE3)[::2, ::2] > 0).astype(np.float32)  # a face pixel near
        self.face_cells = np.flatnonzero(inside)
        self.n_cells = len(self.face_cells)
        self.face_weight = (inside.ravel() / np.float32(max(self.n_cells, 1))).astype(np.float32)
        self.inside = np.ascontiguousarray(inside)
        cell = (ys // 2) * w2 + xs // 2
        self.inside_255 = self.inside / np.float32(255.0)
        self.sub = np.flatnonzero((ys % 2 == 0) & (xs % 2 == 0))  # the cells' own pixels (indices into P)
        self.sub_cell = cell[self.sub]
        self.pix_sub = self.pix[self.sub]  # the cells' own pixels in the frame
        self.pix_at, self.pix_sub_at = _scatter_index(self.pix, h * w), _scatter_index(self.pix_sub, h * w)
        tri = canonical_template().triangles[np.asarray(level.pixel_tri)]
        self.warp = sp.csr_matrix((np.asarray(level.pixel_bary, dtype=np.float64).ravel(),
                                   (np.repeat(np.arange(self.P), 3), tri.ravel())), shape=(self.P, 68))  # fmt: skip
        self.warp_sub = self.warp[self.sub].astype(np.float32)  # (float32: half the memory a frame reads)
        self._den: dict = {}
        self._level = level

    def sub_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``warp_sub`` as (n, 3) landmark indices (int64) and weights (float32), in its rows'
        stored order (the order scipy sums them in)."""
        hit = self._den.get("sub_rows")
        if hit is None:
            hit = self._den["sub_rows"] = _three_per_row(self.warp_sub)
        return hit

    def positions(self, pts: np.ndarray) -> np.ndarray:
        """(n, 2): where the piecewise-affine warp onto ``pts`` (68, 2) puts each cell's pixel."""
        return self.warp_sub @ np.asarray(pts, dtype=np.float32)

    def grey_weight(self, power: float) -> np.ndarray:
        """(P,) float32: ``1 / max(v_p / median v, 0.25)^power``, ``v_p = ‖(A diag(sd))_p‖`` the
        appearance model's standard deviation at each pixel; 0 on the eyes' and mouth's openings
        (the template's hole triangles)."""
        d = self._den.get(("grey", power))
        if d is None:
            lv = self._level
            A = np.asarray(lv.A, dtype=np.float64)
            v = np.sqrt(((A * np.asarray(lv.app_sd, dtype=np.float64)) ** 2).sum(axis=1)) if A.size else np.ones(self.P)
            v = v / max(float(np.median(v)), 1e-12)
            t = canonical_template()
            holes = {tuple(sorted(tr)) for hs in t.hole_triangles.values() for tr in np.asarray(hs).tolist()}
            hole_tri = np.array([tuple(sorted(tr)) in holes for tr in t.triangles.tolist()], dtype=bool)
            skin = ~hole_tri[np.asarray(lv.pixel_tri)]
            d = self._den[("grey", power)] = (skin / np.maximum(v, 0.25) ** power).astype(np.float32)
        return d

    def inv_den(self, sigma: float) -> np.ndarray:
        """``inside / blur(inside)`` (0 outside the face): the normalised blur's factor."""
        d = self._den.get(sigma)
        if d is None:
            import cv2

            den = cv2.GaussianBlur(self.inside, (0, 0), sigma)
            d = self._den[sigma] = np.where(self.inside > 0, 1.0 / np.maximum(den, 1e-6), 0.0).astype(np.float32)
        return d


def _scatter_index(idx: np.ndarray, n: int) -> np.ndarray:
    """``idx`` (flat indices into ``n``) as a boolean mask when they are increasing (the same
    assignment ``x[m] = v``, in a fraction of the time of a fancy index), else ``idx``."""
    if len(idx) and not np.all(np.diff(idx) > 0):
        return idx
    m = np.zeros(n, bool)
    m[idx] = True
    return m


_GEOM: dict[int, tuple] = {}


def native_available() -> bool:
    """Whether the Rust extension has the occlusion pass (``pyengine._native.OcclusionPass``)."""
    return native_function("OcclusionPass") is not None


def _geometry(level) -> _Geometry:
    hit = _GEOM.get(id(level))
    if hit is not None and hit[0] is level:
        return hit[1]
    g = _Geometry(level)
    if len(_GEOM) > 16:
        _GEOM.clear()
    _GEOM[id(level)] = (level, g)
    return g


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

    def keep_on_grid(self, grid_map, h: int, w: int, points: np.ndarray, native: bool | None = None) -> np.ndarray:
        """``255 (1 − m)`` (uint8) on an ``(h, w)`` texture grid drawn onto the frame by
        ``points`` (68, 2): ``grid_map`` (sparse ``(h·w, 68)``) gives each grid pixel's frame
        position as ``grid_map @ points``. Sampled at every ``GRID_STEP``-th grid pixel and
        brought back to ``(h, w)`` by bilinear interpolation (an exact affine map): a fraction
        of the work, and the mask is smooth at that scale (the face grid is finer than the
        frame, and the mask is blurred)."""
        import cv2

        if native_available() if native is None else native:  # the same in Rust (_native.GridKeep), the GIL released
            mask = self.mask if self.mask.dtype == np.float32 and self.mask.flags.c_contiguous else \
                np.ascontiguousarray(self.mask, np.float32)  # fmt: skip
            return _grid_keep(grid_map, h, w).run(mask, float(self.origin[0]), float(self.origin[1]), float(self.scale),
                                                  np.asarray(points, dtype=np.float32))  # fmt: skip
        sub, hs, ws = _grid_rows(grid_map, h, w, GRID_STEP)
        xy = sub @ np.asarray(points, dtype=np.float32)  # (hs·ws, 2)
        occ = self.sample(xy[:, 0].reshape(hs, ws), xy[:, 1].reshape(hs, ws))
        np.clip(occ, 0.0, 1.0, out=occ)
        keep = cv2.convertScaleAbs(occ, alpha=-255.0, beta=255.0)  # rint(255 (1 − m)) in one pass
        up = np.float32([[1.0 / GRID_STEP, 0.0, 0.0], [0.0, 1.0 / GRID_STEP, 0.0]])  # grid (x, y) <- sample / step
        return cv2.warpAffine(keep, up, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)  # fmt: skip


GRID_STEP = 4  # FrameMask.keep_on_grid samples every 4th pixel of the avatar's face grid (272 px wide)
_SQUARE3 = np.ones((3, 3), np.uint8)
_POOL2 = np.ones((2, 2), np.uint8)
_HALF_UP = np.float32([[0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])  # pixel (x, y) <- cell (x / 2, y / 2)
_ROWS: dict[tuple, tuple] = {}


def _pool(img: np.ndarray) -> np.ndarray:
    """Pixels to cells: each cell (i, j) the maximum of the 3×3 pixels around pixel (2i, 2j)."""
    import cv2

    return np.ascontiguousarray(cv2.dilate(img, _SQUARE3)[::2, ::2])


_KEEPS: dict[tuple, tuple] = {}


def _grid_keep(grid_map, h: int, w: int):
    """The registered ``_native.GridKeep`` of ``grid_map``'s sample rows (every ``GRID_STEP``-th
    grid pixel: three landmarks and weights each, in the rows' stored order, as scipy sums them)."""
    key = (id(grid_map), h, w)
    hit = _KEEPS.get(key)
    if hit is not None and hit[0] is grid_map:
        return hit[1]
    from .. import _native

    sub, hs, ws = _grid_rows(grid_map, h, w, GRID_STEP)
    verts, wts = _three_per_row(sub)
    k = _native.GridKeep(verts, wts, hs, ws, h, w, GRID_STEP, 68)
    if len(_KEEPS) > 16:
        _KEEPS.clear()
    _KEEPS[key] = (grid_map, k)
    return k


def _three_per_row(m) -> tuple[np.ndarray, np.ndarray]:
    """A CSR matrix with at most three entries a row as (n, 3) column indices (int64) and values
    (float32), in the stored order (unused slots: index 0, weight 0)."""
    n = m.shape[0]
    counts = np.diff(m.indptr)
    if len(counts) and counts.max() > 3:
        raise ValueError("a row with more than three landmarks")
    verts = np.zeros((n, 3), np.int64)
    wts = np.zeros((n, 3), np.float32)
    slot = np.arange(len(m.indices)) - np.repeat(m.indptr[:-1], counts)
    rows = np.repeat(np.arange(n), counts)
    verts[rows, slot] = m.indices
    wts[rows, slot] = m.data
    return verts, wts


def _grid_rows(grid_map, h: int, w: int, step: int):
    """``(S, hs, ws)``: the rows of ``grid_map`` at every ``step``-th pixel of the ``(h, w)`` grid."""
    key = (id(grid_map), step)
    hit = _ROWS.get(key)
    if hit is not None and hit[0] is grid_map and hit[1] == (h, w):
        return hit[2]
    import scipy.sparse as sp

    hs, ws = (h + step - 1) // step, (w + step - 1) // step
    rows = (step * np.arange(hs)[:, None] * w + step * np.arange(ws)[None, :]).ravel()
    out = (sp.csr_matrix(grid_map)[rows].astype(np.float32), hs, ws)
    if len(_ROWS) > 16:
        _ROWS.clear()
    _ROWS[key] = (grid_map, (h, w), out)
    return out


def to_frame(occ: Occlusion, level, shape: np.ndarray, frame_hw: tuple[int, int],
             native: bool | None = None) -> FrameMask:  # fmt: skip
    """``occ`` carried into the frame by the fitted ``shape`` (image coordinates, the fit's own):
    every cell's pixel (every 2nd reference pixel) lands where the fit's piecewise-affine warp
    puts it, on a grid of about one such pixel per cell, and the cells between take their
    neighbours' value (a normalised Gaussian). ``native`` (default: where the extension has
    it): the scatter, blur and division in Rust (``_native.occlusion_frame_mask``); with
    ``False`` the numpy/OpenCV reference."""
    import cv2

    g = _geometry(level)
    pts = np.asarray(shape, dtype=np.float64)
    pos = occ.positions
    if pos is None or occ.points is None or not np.array_equal(occ.points, pts):
        pos = g.positions(pts)  # (n, 2): the fit's piecewise-affine warp of the cells' pixels
    vals = occ.mask.ravel()[g.sub_cell] if occ.step == 2 else occ.mask.ravel()[g.pix[g.sub]]
    lo = np.floor(pts.min(axis=0)) - 4  # (the reference pixels lie inside the mesh of the 68 points)
    hi = np.ceil(pts.max(axis=0)) + 4
    area = float(np.prod(np.maximum(hi - lo, 1.0)))
    scale = min(1.0, float(np.sqrt(1.5 * len(g.sub) / area)))  # ~ one cell's pixel per frame cell or more
    size = np.ceil((hi - lo) * scale).astype(int) + 2
    del frame_hw  # (positions outside the frame are sampled as 0 by FrameMask.sample)
    if native_available() if native is None else native:  # the same in Rust, the GIL released
        from .. import _native

        v32, p32 = np.ascontiguousarray(vals, np.float32), np.ascontiguousarray(pos, np.float32)
        img = _native.occlusion_frame_mask(v32, p32, float(lo[0]), float(lo[1]), scale, int(size[1]), int(size[0]),
                                           0.8, 0.05)  # fmt: skip
        return FrameMask(img, lo, scale)
    both = np.zeros((size[1], size[0], 2), np.float32)  # the value and the hit count, blurred together
    cell = np.rint((pos - lo) * scale).astype(np.intp)
    flat = cell[:, 1] * size[0] + cell[:, 0]
    view = both.reshape(-1, 2)
    view[flat, 0] = vals
    view[flat, 1] = 1.0
    # normalised convolution: the cells no reference pixel landed on take their neighbours' value
    both = cv2.GaussianBlur(both, (0, 0), 0.8)
    num, den = both[..., 0], both[..., 1]
    img = np.zeros_like(num)
    np.divide(num, den, out=img, where=den > 0.05)
    return FrameMask(img, lo, scale)


def _warp_matrix(level):
    """Sparse (P, 68): row p holds reference pixel p's barycentric weights on its triangle's vertices."""
    return _geometry(level).warp
