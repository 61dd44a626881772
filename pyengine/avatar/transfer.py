"""Component-based expression transfer (paper §4.1, Eq. 9–15; DESIGN §5).

Per frame, from the source person's fitted landmarks and the frame itself,
this module synthesises the avatar — possibly a *hybrid* whose components
(``right_eye``, ``left_eye``, ``nose``, ``mouth``, ``face``) come from
different subjects — and returns it as compositor :class:`~pyengine.avatar.render.Layer` s:
the bare face (alpha = feathered silhouette), the inner components (alpha =
Eq. 17's ``W_c``, colour-corrected by Eq. 16 through the layer's colour
matrix), and the missing textures (inner mouth and eye openings, copied from
the source frame).

Notation follows the paper: source ``I`` (the person in the video), target
``O`` (the subject a component comes from), component ``c``; ``S`` are
eigenshapes, ``A`` eigentextures, ``p``/``λ`` their parameters.

Avatar specs (:func:`parse_avatar_spec`) are what a user writes:
``face=ogre,mouth=goblin,nose=ogre,eyes=joker`` (``eyes`` sets both eyes;
a bare ``ogre`` means every component from ``ogre``; components not named
come from the ``face`` subject; ``face`` not named, or the name ``source``,
means the source person's own model). Names resolve to ``NAME.npz`` in a
subject directory, or are paths to model files.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from functools import lru_cache, partial

import numpy as np

from ..aam.landmarks import COMPONENT_NAMES, COMPONENTS, INNER_COMPONENTS, canonical_template, signed_areas
from ..aam.model import ComponentModel, Model, component_triangles, similarity_fit
from ..aam.warp import Raster, rasterize, sample
from ..errors import AvatarSpecError
from ..native import native_function
from ..options import COLOR_FACES, MODES
from . import colour, native_transfer
from .render import Layer, composite_reference, premultiply, remembered
from .spec import SOURCE, load_avatar_models, parse_avatar_spec, spec_label

# --------------------------------------------------------------------------
# Eq. 9, 12–15 for one component


def scaling_factor(source_mean: np.ndarray, target_mean: np.ndarray, min_radius: float = 0.25) -> float:
    """Eq. 9 as DESIGN §5.2 states it: ``α(I, O)^c = 1/L Σ ‖y − y0‖ / ‖x − x0‖``.

    ``x`` are the landmarks of the source component's mean shape, ``y`` the
    corresponding ones of the target's, ``x0``/``y0`` their centroids. The
    paper prints the ratio the other way round (source over target), but its
    own text and Fig. 10 need target over source: a larger target mouth must
    move *more* for the same source motion, so α > 1 when the target is
    larger. Landmarks closer than ``min_radius`` × the mean radius to the
    source centroid (e.g. the inner-lip midpoints of a closed mouth) give an
    ill-conditioned ratio and are left out of the average.
    """
    x = np.asarray(source_mean, dtype=np.float64).reshape(-1, 2)
    y = np.asarray(target_mean, dtype=np.float64).reshape(-1, 2)
    if x.shape != y.shape:
        raise ValueError(f"corresponding shapes must have the same landmarks, got {x.shape} and {y.shape}")
    dx = np.linalg.norm(x - x.mean(axis=0), axis=1)
    dy = np.linalg.norm(y - y.mean(axis=0), axis=1)
    keep = dx >= min_radius * dx.mean()
    if not np.any(keep) or not dx.mean() > 0:
        raise ValueError("degenerate source component shape (all landmarks at the centroid)")
    return float(np.mean(dy[keep] / dx[keep]))


def component_shape_params(cm: ComponentModel, aligned_points: np.ndarray) -> np.ndarray:
    """``p^c = S^cᵀ (s^c − s̄^c)`` from the 68 landmarks in the aligned frame."""
    s = np.asarray(aligned_points, dtype=np.float64)[np.asarray(cm.indices)]
    return cm.shape_basis.T @ (s - cm.mean_shape).ravel()


def component_texture_params(cm: ComponentModel, texture: np.ndarray) -> np.ndarray:
    """``λ^c = A^cᵀ (a^c − ā^c)`` from the component's texture (Pc, 3) on the canonical grid."""
    return cm.texture_basis.T @ (np.asarray(texture, dtype=np.float64) - cm.mean_texture).ravel()


@dataclass
class ComponentTransfer:
    """The precomputed maps from the source's component to a target's (one (I, O, c))."""

    source: ComponentModel
    target: ComponentModel
    alpha: float  # Eq. 9
    shape_map: np.ndarray  # (n_O, n_I) = S^cᵀ_O S^c_I, Eq. 12's inner products
    texture_map: np.ndarray  # (k_O, k_I) = A^cᵀ_O A^c_I, Eq. 15's inner products

    def shape_params(self, p_source: np.ndarray) -> np.ndarray:
        """Eq. 12: ``p^c_O = α · (S^cᵀ_O S^c_I) p^c_I``."""
        return self.alpha * (self.shape_map @ np.asarray(p_source, dtype=np.float64))

    def shape_deformation(self, p_source: np.ndarray) -> np.ndarray:
        """The target's transferred deformation ``S^c_O p^c_O`` as (L, 2)."""
        return (self.target.shape_basis @ self.shape_params(p_source)).reshape(-1, 2)

    def shape(self, p_source: np.ndarray) -> np.ndarray:
        """Eq. 13: ``s^c_O = s̄^c_O + S^c_O p^c_O`` (aligned frame, (L, 2))."""
        return self.target.mean_shape + self.shape_deformation(p_source)

    def texture_params(self, lam_source: np.ndarray) -> np.ndarray:
        """Eq. 15: ``λ^c_O = (A^cᵀ_O A^c_I) λ^c_I`` (no α)."""
        return self.texture_map @ np.asarray(lam_source, dtype=np.float64)

    def texture(self, lam_source: np.ndarray) -> np.ndarray:
        """Eq. 14: ``a^c_O = ā^c_O + A^c_O λ^c_O``, (Pc, 3) clipped to 0..255."""
        t = self.target.mean_texture + (self.target.texture_basis @ self.texture_params(lam_source)).reshape(-1, 3)
        return np.clip(t, 0.0, 255.0)


_PAIRS: OrderedDict = OrderedDict()
_PAIRS_MAX = 64


def component_transfer(source: ComponentModel, target: ComponentModel) -> ComponentTransfer:
    """The (cached) :class:`ComponentTransfer` of a (source, target, component) triple."""
    if source.name != target.name:
        raise ValueError(f"cannot transfer component {source.name!r} onto {target.name!r}")
    key = (id(source), id(target))
    hit = _PAIRS.get(key)
    if hit is not None and hit.source is source and hit.target is target:
        _PAIRS.move_to_end(key)
        return hit
    if source.texture_basis.shape[0] != target.texture_basis.shape[0] or not np.array_equal(
        source.pixel_index, target.pixel_index
    ):
        raise ValueError(f"component {source.name!r}: the two models do not share the canonical grid")
    pair = ComponentTransfer(
        source=source,
        target=target,
        alpha=scaling_factor(source.mean_shape, target.mean_shape),
        shape_map=target.shape_basis.T @ source.shape_basis,
        # in float64 (the eigentextures are float32): A_Oᵀ A_I of a model with itself stays the identity
        texture_map=target.texture_basis.T.astype(np.float64) @ source.texture_basis.astype(np.float64),
    )
    _PAIRS[key] = pair
    while len(_PAIRS) > _PAIRS_MAX:
        _PAIRS.popitem(last=False)
    return pair


# --------------------------------------------------------------------------
# Pose


def aligning_similarity(image_points: np.ndarray, model: Model) -> tuple[np.ndarray, np.ndarray]:
    """The similarity ``x_aligned = M x_image + t`` taking fitted image
    landmarks onto the model's mean shape (the pose to remove, then re-apply)."""
    return similarity_fit(image_points, model.mean_shape)


def to_image(points: np.ndarray, m: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Inverse of ``x_aligned = M x + t``."""
    return (np.asarray(points, dtype=np.float64) - t) @ np.linalg.inv(m).T


# --------------------------------------------------------------------------
# Hybrid mesh


@lru_cache(maxsize=1)
def _parts_of_points() -> np.ndarray:
    """(68,) part id of each landmark: the index of its inner component, or 4 (jaw). Read-only."""
    part = np.full(68, len(INNER_COMPONENTS), dtype=np.int64)
    for k, c in enumerate(INNER_COMPONENTS):
        part[list(COMPONENTS[c])] = k
    part.setflags(write=False)
    return part


_FOLD_REF: dict = {}


def _folded(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """:func:`~pyengine.aam.landmarks.folded_triangles` with the template's
    orientations remembered per mesh."""
    key = (tris.shape, tris.dtype.str, tris.tobytes())
    ref = _FOLD_REF.get(key)
    if ref is None:
        if len(_FOLD_REF) > 16:
            _FOLD_REF.clear()
        ref = _FOLD_REF[key] = np.sign(signed_areas(canonical_template().points, tris))
    return np.sign(signed_areas(points, tris)) != ref


def mesh_triangles() -> np.ndarray:
    """The triangles checked for folds: the face mesh plus every component mesh."""
    t = canonical_template()
    tris = [t.triangles] + [t.component_triangles[c] for c in INNER_COMPONENTS]
    return np.unique(np.sort(np.concatenate(tris), axis=1), axis=0).astype(np.int32)


#: :func:`unfold`'s halvings (its default).
_UNFOLD_STEPS = 8


def unfold(base: np.ndarray, target: np.ndarray, triangles: np.ndarray | None = None, steps: int = 8) -> np.ndarray:
    """Move ``base`` (fold-free) towards ``target`` as far as possible without folds.

    Each part (each inner component, and the jaw) has its own factor
    ``u ∈ [0, 1]``: the result is ``base + u_part · (target − base)``. Starting
    from ``u = 1``, each folded triangle blames the part of its vertex that
    moved furthest, and the blamed parts' factors are halved until no
    triangle folds (``steps`` rounds, then every part touching a fold falls
    back to ``base``).
    """
    tris = mesh_triangles() if triangles is None else np.asarray(triangles)
    base = np.asarray(base, dtype=np.float64)
    delta = np.asarray(target, dtype=np.float64) - base
    part = _parts_of_points()
    u = np.ones(len(INNER_COMPONENTS) + 1)
    for k in range(steps + 1):
        moved = u[part][:, None] * delta
        pts = base + moved
        bad = _folded(pts, tris)
        if not np.any(bad):
            return pts
        if k == steps:
            break
        vt = tris[bad]  # (B, 3)
        far = np.argmax(np.linalg.norm(moved[vt], axis=2), axis=1)
        u[np.unique(part[vt[np.arange(len(vt)), far]])] *= 0.5
    u[np.unique(part[tris[bad].ravel()])] = 0.0
    pts = base + u[part][:, None] * delta
    return pts if not np.any(_folded(pts, tris)) else base


@dataclass
class HybridLayout:
    """Where each component sits in the hybrid's neutral face (aligned frame)."""

    neutral: np.ndarray  # (68, 2) fold-free neutral hybrid shape
    offsets: dict[str, np.ndarray]  # component -> (L, 2) its neutral landmarks


def hybrid_layout(models: dict[str, Model]) -> HybridLayout:
    """Neutral hybrid shape: the face subject's mean shape with each inner
    component's mean shape (from its own subject) anchored by its centroid
    where that component sits in the face subject's mean shape (DESIGN §5.5),
    scaled back towards the face subject's own component where it would fold."""
    face = models["face"].components["face"].mean_shape.copy()
    target = face.copy()
    for c in INNER_COMPONENTS:
        idx = list(COMPONENTS[c])
        m = models[c].components[c].mean_shape
        target[idx] = m - m.mean(axis=0) + face[idx].mean(axis=0)
    neutral = unfold(face, target)
    return HybridLayout(neutral=neutral, offsets={c: neutral[list(COMPONENTS[c])] for c in INNER_COMPONENTS})


# --------------------------------------------------------------------------
# Canonical grid: rasters, fills


@dataclass
class _Grid:
    shape: tuple[int, int]
    points: np.ndarray  # template points (texture coordinates of every layer)
    rasters: dict[str, Raster]
    triangles: dict[str, np.ndarray]  # component -> triangles its texture covers
    hole_triangles: np.ndarray
    masks: colour.Masks
    alpha: dict[str, np.ndarray]  # component -> (h, w) float alpha of its layer
    alpha_foreign: dict[str, np.ndarray]  # inner component -> its alpha when it comes from another subject
    face_fill: np.ndarray  # (h*w,) flat index of the nearest face-texture pixel (fills the holes)


_GRID: _Grid | None = None


def _grid() -> _Grid:
    global _GRID
    if _GRID is None:
        import cv2

        t = canonical_template()
        masks = colour.template_masks()
        tris = {c: component_triangles(t, c) for c in COMPONENT_NAMES}
        rasters = {c: rasterize(t.points, tris[c], t.grid_shape) for c in COMPONENT_NAMES}
        alpha = {"face": colour.silhouette_alpha(colour.coverage(t.triangles), colour.FACE_FEATHER)}
        wide = colour.template_masks(ksize=colour.FOREIGN_KSIZE).w_c
        alpha_foreign = {}
        for c in INNER_COMPONENTS:
            alpha[c] = np.where(rasters[c].mask(), masks.w_c, 0.0).astype(np.float32)
            alpha_foreign[c] = np.where(rasters[c].mask(), wide, 0.0).astype(np.float32)
        face_mask = rasters["face"].mask()
        _, labels = cv2.distanceTransformWithLabels(
            (~face_mask).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        # label -> flat index of that zero pixel
        zy, zx = np.nonzero(face_mask)
        lut = np.zeros(labels.max() + 1, dtype=np.int64)
        lut[labels[zy, zx]] = zy * t.grid_shape[1] + zx
        hole_tris = np.concatenate([t.hole_triangles[h] for h in t.hole_triangles]).astype(np.int32)
        _GRID = _Grid(
            shape=t.grid_shape,
            points=t.points.astype(np.float32),
            rasters=rasters,
            triangles=tris,
            hole_triangles=_readonly(hole_tris),  # (read-only: the layers' checks remember it)
            masks=masks,
            alpha=alpha,
            alpha_foreign=alpha_foreign,
            face_fill=lut[labels.ravel()],
        )
    return _GRID


def _check_grid(model: Model) -> None:
    g = _grid()
    for c in COMPONENT_NAMES:
        if c not in model.components:
            raise AvatarSpecError(f"model {model.name!r} has no {c!r} component")
        if not np.array_equal(model.components[c].pixel_index, g.rasters[c].pixel_index):
            raise AvatarSpecError(
                f"model {model.name!r}: component {c!r} was trained on a different canonical grid; retrain it"
            )


def grid_image(values: np.ndarray, component: str) -> np.ndarray:
    """Scatter a component texture (Pc, 3) into an (h, w, 3) canonical-grid image."""
    g = _grid()
    return g.rasters[component].to_image(np.asarray(values, dtype=np.float64))


# --------------------------------------------------------------------------
# The fast per-frame path: frame-independent work done once


# OpenBLAS runs a matrix-vector product on several threads above ~460k
# elements, and on busy cores that hand-off now and then costs milliseconds;
# the large products below are split into column blocks under that size.
_BLAS_BLOCK = 400_000
_LIST_W = 256  # row length of the pixel lists handed to cv2.remap
# Clone mode needs the source texture only through λ_I = A_Iᵀ (t − ā_I). A
# component with more raster pixels than this (the bare face) is probed on a
# checkerboard of them, with the least-squares projector of its eigentextures
# there: the texture drawn moves by < 0.2 grey levels (measured on the demo).
_CHECKERBOARD_ABOVE = 20000
# Eq. 16's bare-face skin distribution, when it is the reference the
# components are mapped to, from every 9th skin pixel (~3.7k; the reference
# path takes every 3rd): the composited frame moves by ~0.01 grey levels on
# average, at most 1 (measured on the demo). With a user reference the skin
# is what the whole face is mapped from, and every 3rd pixel is used.
_SKIN_STRIDE = 9
# With --color-face source, the source's own skin is sampled on the face's
# probe pixels (the checkerboard): every 12th of those that are skin
_SOURCE_SKIN_STRIDE = 12
# (~1.4k pixels: only their median is used, by the gain)
# The bare face's gain (--color-face source) takes the per-channel median of
# every _GAIN_SKIN_STRIDE-th bare-face skin pixel (~1.2k) and of the
# source's skin pixels above (the temporal filter averages the rest).
_GAIN_SKIN_STRIDE = 27


class _Blocked:
    """A (r, N) float32 matrix kept in column blocks (see ``_BLAS_BLOCK``)."""

    def __init__(self, m: np.ndarray):
        r, n = m.shape
        step = max(_LIST_W, _BLAS_BLOCK // max(r, 1))
        self.rows, self.n = r, n
        self.slices = [slice(i, min(i + step, n)) for i in range(0, n, step)]
        self.blocks = [np.ascontiguousarray(m[:, sl], dtype=np.float32) for sl in self.slices]

    def apply(self, v: np.ndarray) -> np.ndarray:
        """``m @ v`` for (N,) float32 ``v``, as (r,) float64."""
        acc = np.zeros(self.rows)
        for b, sl in zip(self.blocks, self.slices):
            acc += b @ v[sl]
        return acc

    def combine(self, coef: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``coef @ m`` into ``out`` ((N,) float32)."""
        coef = np.asarray(coef, dtype=np.float32)
        for b, sl in zip(self.blocks, self.slices):
            np.matmul(coef, b, out=out[sl])
        return out


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass
class _Part:
    """One component's layer on the canonical grid, restricted to the box of
    the grid that its texture can reach (the pixels with alpha > 0 and the
    footprint of its triangles, plus one pixel for bilinear sampling)."""

    name: str
    y0: int
    x0: int
    h: int
    w: int
    src: np.ndarray  # (68, 2) float32 template points in box pixels (the layer's ``src``)
    triangles: np.ndarray  # (T, 3) int32
    alpha4: dict  # blend (bool, or "foreign": blended from another subject) -> (h, w*4) float32
    # per-channel factors a, a, a, rint(255 a) / 255
    grid_map: object  # scipy CSR (h*w, 68): frame position of every box pixel = rows @ image points
    raster: np.ndarray  # (Pc,) box-flat index of each raster pixel (raster order)
    source_rows: np.ndarray  # (Nn,) box-flat index of the pixels with alpha > 0
    source_of: np.ndarray  # (Nn,) raster position their colour comes from (itself, or the nearest face pixel)
    probe: np.ndarray  # (Np,) raster positions clone mode samples (all, or a checkerboard of them)
    list_map: object  # scipy CSR (Npad, 68): positions of the probed pixels, padded to rows of _LIST_W
    stat_index: np.ndarray  # box-flat index of the pixels the colour statistics use
    stat_weights: np.ndarray | None  # their weights (inner components: Eq. 17's W_c)
    ring_index: dict = field(default_factory=dict)  # face only: component -> box-flat index of its skin ring
    skin_index: np.ndarray | None = None  # face only: every 3rd skin pixel (as the reference path)
    probe_skin: np.ndarray | None = None  # face only: probe positions (clone samples) on the skin, subsampled
    border_index: np.ndarray | None = None  # inner: box-flat index of its pixels near the bare face (Eq. 16 stats)
    border_weights: np.ndarray | None = None  # their W_c
    gain_index: np.ndarray | None = None  # face only: every _GAIN_SKIN_STRIDE-th skin pixel
    upper_index: np.ndarray | None = None  # face only: every 3rd skin pixel above the eyes (the forehead blend)


def _position_rows(raster: Raster, triangles: np.ndarray, which: np.ndarray, rows: np.ndarray, n_rows: int):
    """CSR (n_rows, 68): row ``rows[i]`` holds the barycentric weights of raster pixel ``which[i]``."""
    import scipy.sparse as sp

    cols = np.asarray(triangles)[raster.tri[which]]  # (n, 3)
    vals = raster.bary[which].astype(np.float32)
    r = np.repeat(np.asarray(rows), 3)
    return sp.csr_matrix((vals.ravel(), (r, cols.ravel())), shape=(n_rows, 68), dtype=np.float32)


@lru_cache(maxsize=1)
def _source_skin_positions() -> np.ndarray:
    """Raster positions (face) where the source's own skin is measured for
    ``color_face="source"``: the skin pixels of the face's clone-mode probe
    (every other pixel, a checkerboard), every ``_SOURCE_SKIN_STRIDE``-th.
    The same pixels on both paths."""
    g = _grid()
    r = g.rasters["face"]
    py_, px_ = np.divmod(r.pixel_index, g.shape[1])
    on = g.masks.skin.reshape(-1)[r.pixel_index]
    if r.n_pixels > _CHECKERBOARD_ABOVE:
        on &= (py_ + px_) % 2 == 0
    return _readonly(np.flatnonzero(on)[::_SOURCE_SKIN_STRIDE])


def _make_part(c: str) -> _Part:
    g = _grid()
    hh, ww = g.shape
    r = g.rasters[c]
    tris = np.ascontiguousarray(g.triangles[c], dtype=np.int32)
    alphas = {True: g.alpha[c].astype(np.float32)}
    alphas[False] = alphas[True] if c == "face" else r.mask().astype(np.float32)
    alphas["foreign"] = alphas[True] if c == "face" else g.alpha_foreign[c].astype(np.float32)
    need = (alphas[True] > 0) | (alphas[False] > 0) | (alphas["foreign"] > 0)
    ys, xs = np.nonzero(need)
    used = g.points[np.unique(tris)].astype(np.float64)
    x0 = max(0, min(int(np.floor(used[:, 0].min())) - 1, int(xs.min())))
    y0 = max(0, min(int(np.floor(used[:, 1].min())) - 1, int(ys.min())))
    x1 = min(ww - 1, max(int(np.ceil(used[:, 0].max())) + 1, int(xs.max())))
    y1 = min(hh - 1, max(int(np.ceil(used[:, 1].max())) + 1, int(ys.max())))
    h, w = y1 - y0 + 1, x1 - x0 + 1

    def local(flat):
        fy, fx = np.divmod(np.asarray(flat, dtype=np.int64), ww)
        return (fy - y0) * w + (fx - x0)

    alpha4 = {}
    for b, a in alphas.items():
        a = np.clip(a[y0 : y1 + 1, x0 : x1 + 1].astype(np.float64), 0.0, 1.0)
        f = np.empty((h, w, 4), dtype=np.float32)
        f[..., :3] = a[..., None]
        f[..., 3] = np.rint(a * 255.0) / 255.0  # × 255 (the constant fourth channel) = premultiply's alpha
        alpha4[b] = _readonly(f.reshape(h, w * 4))
    pos_of = np.full(hh * ww, -1, dtype=np.int64)
    pos_of[r.pixel_index] = np.arange(r.n_pixels)
    need_flat = np.flatnonzero(need)
    src_flat = g.face_fill[need_flat] if c == "face" else need_flat
    source_of = pos_of[src_flat]
    if np.any(source_of < 0):
        raise AssertionError(f"component {c!r}: a pixel with alpha > 0 has no texture pixel")
    rows = local(need_flat)
    raster_rows = local(r.pixel_index)
    probe = np.arange(r.n_pixels)
    if r.n_pixels > _CHECKERBOARD_ABOVE:
        py_, px_ = np.divmod(r.pixel_index, ww)
        probe = np.flatnonzero((py_ + px_) % 2 == 0)
    n_pad = -(-len(probe) // _LIST_W) * _LIST_W
    probe_skin = border_index = border_weights = gain_index = upper_index = None
    if c == "face":
        skin = np.flatnonzero(g.masks.skin)
        upper_index = _readonly(local(_upper_skin()))
        stat_index, skin_index = local(skin[::_SKIN_STRIDE]), local(skin[::3])
        gain_index = _readonly(local(skin[::_GAIN_SKIN_STRIDE]))
        rings = {k: local(np.flatnonzero(m)) for k, m in g.masks.skin_rings.items()}
        weights = None
        probe_skin = _readonly(np.searchsorted(probe, _source_skin_positions()))
    else:
        wc = g.masks.w_c.reshape(-1)[r.pixel_index].astype(np.float64)
        keep = wc > 0
        stat_index, weights, rings, skin_index = raster_rows[keep], wc[keep], {}, None
        near = keep & g.masks.borders[c].reshape(-1)[r.pixel_index]
        border_index, border_weights = _readonly(raster_rows[near]), _readonly(wc[near])
    return _Part(
        name=c,
        y0=y0,
        x0=x0,
        h=h,
        w=w,
        src=_readonly((g.points - np.array([x0, y0], dtype=np.float32)).astype(np.float32)),
        triangles=_readonly(tris),
        alpha4=alpha4,
        grid_map=_position_rows(r, tris, source_of, rows, h * w),
        raster=raster_rows,
        source_rows=rows,
        source_of=source_of,
        probe=probe,
        list_map=_position_rows(r, tris, probe, np.arange(len(probe)), n_pad),
        stat_index=stat_index,
        gain_index=gain_index,
        upper_index=upper_index,
        stat_weights=weights,
        ring_index=rings,
        skin_index=skin_index,
        probe_skin=probe_skin,
        border_index=border_index,
        border_weights=border_weights,
    )


@lru_cache(maxsize=1)
def _upper_skin() -> np.ndarray:
    """Flat grid index of every 3rd bare-face skin pixel above the eyes' corners (the temples
    and the skin between the brows): the skin whose colour the forehead blend carries up."""
    g = _grid()
    t = canonical_template()
    top = int(np.floor(min(t.points[36, 1], t.points[45, 1])))
    m = np.array(g.masks.skin, copy=True)
    m[top:] = False
    return _readonly(np.flatnonzero(m)[::3])


_PARTS: dict[str, _Part] = {}


def _part(c: str) -> _Part:
    if c not in _PARTS:
        _PARTS[c] = _make_part(c)
    return _PARTS[c]


@dataclass
class _CloneBases:
    """Clone-mode maps of one (source, target) component pair, float32."""

    project: _Blocked  # A_Iᵀ (k_I, 3 Pc), or its least-squares version on the probed pixels
    offset: np.ndarray  # project · ā_I (float64)
    texture_map: np.ndarray  # (k_O, k_I) Eq. 15's inner products
    rebuild: _Blocked  # (k_O + 1, h*w*4): [A_O; ā_O] laid out on the box (RGB + a constant 255)


def _clone_bases(pair: ComponentTransfer, part: _Part) -> _CloneBases:
    src, tgt = pair.source, pair.target
    k = tgt.texture_basis.shape[1]
    a3 = np.asarray(tgt.texture_basis).reshape(-1, 3, k)
    m = np.zeros((k + 1, part.h * part.w, 4), dtype=np.float32)
    m[:k, part.source_rows, :3] = a3[part.source_of].transpose(2, 0, 1)
    m[k, part.source_rows, :3] = np.asarray(tgt.mean_texture)[part.source_of]
    m[k, :, 3] = 255.0
    basis = np.asarray(src.texture_basis, dtype=np.float64)
    mean = np.asarray(src.mean_texture, dtype=np.float64)
    if len(part.probe) == len(part.raster):
        proj = basis.T  # orthonormal eigentextures: the projector is A_Iᵀ
    else:
        rows = (3 * part.probe[:, None] + np.arange(3)).ravel()
        sub = basis[rows]
        proj = np.linalg.solve(sub.T @ sub, sub.T)
        mean = mean[part.probe]
    return _CloneBases(
        project=_Blocked(proj),
        offset=proj @ mean.ravel(),
        texture_map=np.asarray(pair.texture_map, dtype=np.float64),
        rebuild=_Blocked(m.reshape(k + 1, -1)),
    )


def _frame_crop(frame_rgb: np.ndarray, image_points: np.ndarray, channels: int) -> tuple[np.ndarray, np.ndarray]:
    """The part of the frame that sampling under the mesh at ``image_points``
    can reach (their bounding box, one pixel wider, within the frame), as a
    contiguous float32 RGB or RGBA (alpha 255) image, and its origin (x, y).
    Sampling in it with replicated borders equals edge-clamped sampling in
    the whole frame."""
    import cv2

    rgb = np.asarray(frame_rgb)
    h, w = rgb.shape[:2]
    lim = np.array([w - 1, h - 1])
    lo = np.clip(np.floor(image_points.min(axis=0)) - 1, 0, lim).astype(np.int64)
    hi = np.clip(np.ceil(image_points.max(axis=0)) + 1, 0, lim).astype(np.int64)
    crop = rgb[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1, :3]
    if crop.dtype != np.uint8:
        crop = np.clip(np.rint(crop), 0, 255).astype(np.uint8)
    if channels == 4:
        crop = cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2RGBA)
    return crop.astype(np.float32), lo.astype(np.float64)


# --------------------------------------------------------------------------
# Per frame


@dataclass
class FrameTransfer:
    """Everything synthesised for one frame (kept for tests and the sheet)."""

    image_points: np.ndarray  # (68, 2) source landmarks in the frame
    similarity: tuple[np.ndarray, np.ndarray]  # (M, t): x_aligned = M x_image + t
    source_aligned: np.ndarray  # (68, 2) source landmarks in the aligned frame
    shape_params: dict[str, np.ndarray]  # component -> p^c_I
    target_shape_params: dict[str, np.ndarray]  # component -> p^c_O
    target_aligned: np.ndarray  # (68, 2) composed target shape, aligned frame
    target_points: np.ndarray  # (68, 2) composed target shape in the frame (source's pose)
    source_textures: dict[str, np.ndarray]  # component -> (Pc, 3) sampled from the frame
    texture_params: dict[str, np.ndarray]  # component -> λ^c_I
    textures: dict[str, np.ndarray]  # component -> (Pc, 3) the texture drawn (clone or reshape)
    colour_matrices: dict[str, np.ndarray | None] = field(default_factory=dict)
    layers: list[Layer] = field(default_factory=list)


class Avatar:
    """A (possibly hybrid) avatar driven by one source model.

    ``models`` maps each of the five components to the subject model it
    comes from. Layers, in drawing order: the forehead band (optional,
    :func:`forehead_layer`), the bare face, the inner components, the
    openings. Everything that does not depend on the frame — Eq. 9's α and
    the cross-subject inner products of Eq. 12/15 for every component, the
    neutral hybrid layout, the masks — is computed here once.
    """

    def __init__(
        self,
        source: Model,
        models: dict[str, Model],
        mode: str = "clone",
        colour_method: str = "pca",
        reference: colour.ColourDistribution | None = None,
        label: str | None = None,
        blend: bool = True,
        forehead: bool = True,
        skin: str = "global",
        scaling: bool = True,
        color_face: str = "source",
        colour_smoothing: float = 0.6,
        forehead_blend: bool = True,
        light_slope: float | None = colour.MAX_LIGHT_SLOPE,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if colour_method not in colour.METHODS:
            raise ValueError(f"colour method must be one of {colour.METHODS}, got {colour_method!r}")
        missing = [c for c in COMPONENT_NAMES if c not in models]
        if missing:
            raise AvatarSpecError(f"avatar has no model for {', '.join(missing)}")
        for m in {id(m): m for m in [source, *models.values()]}.values():
            _check_grid(m)
        self.source = source
        self.models = dict(models)
        self.mode = mode
        self.colour_method = colour_method
        self.reference = reference
        self.blend = blend
        self.forehead = forehead
        # the avatar's skin faded into the person's forehead above its brows (forehead_blend_layer)
        self.forehead_blend = bool(forehead_blend)
        if skin not in ("local", "global"):
            raise ValueError(f"skin must be 'local' or 'global', got {skin!r}")
        self.skin = skin
        if color_face not in COLOR_FACES:
            raise ValueError(f"color_face must be one of {COLOR_FACES}, got {color_face!r}")
        self.color_face = color_face
        # how much the bare face's change of light may stretch the avatar's own contrast
        # (colour.light_matrix; None: the plain gains)
        if light_slope is not None and not light_slope > 0:
            raise ValueError(f"light_slope must be > 0 or None, got {light_slope!r}")
        self.light_slope = None if light_slope is None else float(light_slope)
        # Eq. 16's statistics filtered in time on the streaming path (layers());
        # analyse() and analyse_reference() look at one frame alone
        self.colour_filter = colour.ColourFilter(colour_smoothing)
        self.label = label or spec_label({c: m.name for c, m in models.items()})
        self.scaling = bool(scaling)
        self.pairs = {c: component_transfer(source.components[c], models[c].components[c]) for c in COMPONENT_NAMES}
        if not self.scaling:  # Eq. 9 off: alpha = 1 (Theobald et al.'s transfer, the paper's Fig. 10 comparison)
            self.pairs = {c: replace(pair, alpha=1.0) for c, pair in self.pairs.items()}
        self.layout = hybrid_layout(self.models)
        self._triangles = mesh_triangles()
        self._indices = {c: np.asarray(COMPONENTS[c], dtype=np.intp) for c in COMPONENT_NAMES}
        # the fast path's tables for the avatar's own mode now, not on the first frame
        for c in COMPONENT_NAMES:
            _part(c)
            if mode == "clone":
                self._clone(c)

    @classmethod
    def from_spec(cls, spec: str, source: Model, subject_dir=None, cache: dict | None = None, **kw) -> Avatar:
        parts = parse_avatar_spec(spec)
        models = load_avatar_models(parts, subject_dir, source=source, cache=cache)
        label = spec_label({c: (source.name if v == SOURCE else v) for c, v in parts.items()})
        return cls(source, models, label=label, **kw)

    # ---------------------------------------------------------------- shape
    def transfer_shape(self, image_points: np.ndarray) -> dict:
        """Shape part of the transfer: params, composed hybrid shape, pose."""
        pts = np.asarray(image_points, dtype=np.float64)
        if pts.shape != (68, 2) or not np.all(np.isfinite(pts)):
            raise ValueError(f"expected finite (68, 2) image landmarks, got {pts.shape}")
        m, t = aligning_similarity(pts, self.source)
        aligned = pts @ m.T + t
        p_src, p_tgt = {}, {}
        face_pair = self.pairs["face"]
        p_src["face"] = component_shape_params(self.source.components["face"], aligned)
        p_tgt["face"] = face_pair.shape_params(p_src["face"])
        neutral = self.layout.neutral
        # the bare-face motion moves every point (the jaw keeps it) ...
        motion = (face_pair.target.shape_basis @ p_tgt["face"]).reshape(-1, 2)
        # ... the inner components move with their own transferred deformation
        for c in INNER_COMPONENTS:
            pair = self.pairs[c]
            p_src[c] = component_shape_params(self.source.components[c], aligned)
            p_tgt[c] = pair.shape_params(p_src[c])
            motion[self._indices[c]] = (pair.target.shape_basis @ p_tgt[c]).reshape(-1, 2)
        composed = unfold(neutral, neutral + motion, self._triangles)
        return {
            "similarity": (m, t),
            "aligned": aligned,
            "p_source": p_src,
            "p_target": p_tgt,
            "target_aligned": composed,
            "target_points": to_image(composed, m, t),
        }

    def _motion_map(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`transfer_shape`'s motion as one affine map of the aligned landmarks,
        ``motion = L · aligned + b`` ((136, 136), (136,)): per component Eq. 12's projection
        ``p_I = S_Iᵀ (s − s̄_I)``, ``p_O = α S_Oᵀ S_I p_I`` and the target's deformation
        ``S_O p_O`` are linear, composed once per avatar (the bare face moves every point, the
        inner components' rows are then replaced by their own, as in :meth:`transfer_shape`).
        Rebuilt when :attr:`pairs` change."""
        key = tuple(self.pairs.values())  # the pairs themselves (held: an id could be reused once freed)
        hit = self.__dict__.get("_motion")
        if hit is not None and len(hit[0]) == len(key) and all(a is b for a, b in zip(hit[0], key)):
            return hit[1], hit[2]
        n = 2 * len(self.layout.neutral)
        lin, off = np.zeros((n, n)), np.zeros(n)
        for c in ("face",) + INNER_COMPONENTS:  # the face first: its rows are overwritten by the inner ones
            pair, cm = self.pairs[c], self.source.components[c]
            k = pair.alpha * (pair.target.shape_basis @ (pair.shape_map @ cm.shape_basis.T))
            idx = np.asarray(cm.indices)
            sel = np.zeros((2 * len(idx), n))  # aligned[idx].ravel() = sel @ aligned.ravel()
            sel[np.arange(2 * len(idx)), (2 * idx[:, None] + np.arange(2)).ravel()] = 1.0
            rows = slice(None) if c == "face" else (2 * self._indices[c][:, None] + np.arange(2)).ravel()
            lin[rows] = k @ sel
            off[rows] = -k @ np.asarray(cm.mean_shape, dtype=np.float64).ravel()
        self._motion = (key, lin, off)
        return lin, off

    def target_points(self, image_points: np.ndarray) -> np.ndarray:
        """:meth:`transfer_shape`'s ``target_points`` alone (the streaming path): the motion by
        :meth:`_motion_map` (one product instead of a dozen small ones per frame), then the same
        unfolding and pose. Held to :meth:`transfer_shape` by ``tests/test_transfer_speed_parity.py``."""
        pts = np.ascontiguousarray(image_points, dtype=np.float64)
        if pts.shape != (68, 2):
            raise ValueError(f"expected finite (68, 2) image landmarks, got {pts.shape}")
        lin, off = self._motion_map()
        neutral = self.layout.neutral
        fast = self._native_shape() if self.native_shape else None
        if fast is not None:  # the same steps in one Rust call (held to these by tests/test_transfer_host.py)
            fn, mean, tris, ref, part = fast
            neutral64 = self._shape_native[4]
            try:  # (Rust checks the landmarks are finite: a ValueError, and numpy's path below says so)
                return fn(pts, mean, lin, off, neutral64, tris, ref, part, len(INNER_COMPONENTS) + 1, _UNFOLD_STEPS)
            except ValueError:  # a degenerate shape: numpy's path says so (TrainingError)
                pass
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"expected finite (68, 2) image landmarks, got {pts.shape}")
        m, t = aligning_similarity(pts, self.source)
        motion = (lin @ (pts @ m.T + t).ravel() + off).reshape(-1, 2)
        return to_image(unfold(neutral, neutral + motion, self._triangles, _UNFOLD_STEPS), m, t)

    def _native_shape(self):
        """``(pyengine._native.target_points, the source's mean shape, the fold check's template
        orientations, each point's part)`` for :meth:`target_points`, or None without it."""
        hit = self.__dict__.get("_shape_native")
        if hit is None or hit[0] is not self.source or hit[1] is not self._triangles or hit[2] is not self.layout:
            fn = native_function("target_points")
            fast = None
            if fn is not None:
                tris = np.ascontiguousarray(self._triangles, dtype=np.int32)
                ref = np.ascontiguousarray(np.sign(signed_areas(canonical_template().points, tris)), dtype=np.float64)
                mean = np.ascontiguousarray(self.source.mean_shape, dtype=np.float64)
                part = np.ascontiguousarray(_parts_of_points(), dtype=np.int64)
                fast = (fn, mean, tris, ref, part)
            neutral = np.ascontiguousarray(self.layout.neutral, dtype=np.float64)
            hit = self._shape_native = (self.source, self._triangles, self.layout, fast, neutral)
        return hit[3]

    # -------------------------------------------------------------- texture
    def source_textures(self, frame_rgb: np.ndarray, image_points: np.ndarray) -> dict[str, np.ndarray]:
        """The source's texture of every component, sampled on the canonical grid."""
        g = _grid()
        rgb = np.asarray(frame_rgb)[..., :3]
        return {c: sample(rgb, image_points, g.triangles[c], g.rasters[c]) for c in COMPONENT_NAMES}

    def _settings(self, mode, colour_method, blend) -> tuple[str, str, bool]:
        mode = self.mode if mode is None else mode
        blend = self.blend if blend is None else bool(blend)
        method = self.colour_method if colour_method is None else colour_method
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if method not in colour.METHODS:
            raise ValueError(f"colour method must be one of {colour.METHODS}, got {method!r}")
        return mode, method, blend

    def analyse(
        self,
        frame_rgb: np.ndarray,
        image_points: np.ndarray,
        mode: str | None = None,
        colour_method: str | None = None,
        blend: bool | None = None,
    ) -> FrameTransfer:
        """Transfer one frame; the result's ``layers`` are ready to composite.

        ``mode``, ``colour_method`` and ``blend`` override the avatar's
        settings for this frame (``blend=False`` draws the components with
        hard edges, no Eq. 17, for comparisons).

        This is the fast path (:meth:`layers` without the bookkeeping):
        float32, frame-independent work done once, textures written straight
        into premultiplied RGBA boxes of the canonical grid, the frame
        sampled by ``cv2.remap`` (bilinear at 1/32 pixel). The result's
        ``source_textures`` are, in reshape mode, those samples (the texture
        drawn), in clone mode :meth:`source_textures` (the λ_I in
        ``texture_params`` come from the fast path's own samples); clone
        mode's ``textures`` are Eq. 14 in float64 from those λ_I.
        :meth:`analyse_reference` is the
        straightforward float64 implementation it is held to.
        """
        mode, method, blend = self._settings(mode, colour_method, blend)
        work = self._fast(frame_rgb, image_points, mode, method, blend)
        sh = work["shape"]
        if mode == "clone":
            src_tex = self.source_textures(frame_rgb, image_points)
            tex = {c: self.pairs[c].texture(work["lambda"][c]) for c in COMPONENT_NAMES}
        else:
            src_tex = {
                c: t.reshape(-1, 4)[_part(c).raster, :3].astype(np.float64) for c, t in work["samples"].items()
            }
            tex = dict(src_tex)
            work["lambda"] = {
                c: component_texture_params(self.source.components[c], src_tex[c]) for c in COMPONENT_NAMES
            }
        return FrameTransfer(
            image_points=np.asarray(image_points, dtype=np.float64),
            similarity=sh["similarity"],
            source_aligned=sh["aligned"],
            shape_params=sh["p_source"],
            target_shape_params=sh["p_target"],
            target_aligned=sh["target_aligned"],
            target_points=sh["target_points"],
            source_textures=src_tex,
            texture_params=work["lambda"],
            textures=tex,
            colour_matrices=work["matrices"],
            layers=work["layers"],
        )

    def analyse_reference(
        self,
        frame_rgb: np.ndarray,
        image_points: np.ndarray,
        mode: str | None = None,
        colour_method: str | None = None,
        blend: bool | None = None,
    ) -> FrameTransfer:
        """:meth:`analyse` computed the plain way, in float64 on whole
        canonical-grid textures (slow; the reference for the fast path)."""
        mode, method, blend = self._settings(mode, colour_method, blend)
        sh = self.transfer_shape(image_points)
        src_tex = self.source_textures(frame_rgb, image_points)
        lam = {c: component_texture_params(self.source.components[c], src_tex[c]) for c in COMPONENT_NAMES}
        if mode == "clone":
            tex = {c: self.pairs[c].texture(lam[c]) for c in COMPONENT_NAMES}
        else:  # reshape: the source's own texture on the target shape
            tex = dict(src_tex)
        matrices = self._colour_matrices(tex, mode, method, src_tex)
        ft = FrameTransfer(
            image_points=np.asarray(image_points, dtype=np.float64),
            similarity=sh["similarity"],
            source_aligned=sh["aligned"],
            shape_params=sh["p_source"],
            target_shape_params=sh["p_target"],
            target_aligned=sh["target_aligned"],
            target_points=sh["target_points"],
            source_textures=src_tex,
            texture_params=lam,
            textures=tex,
            colour_matrices=matrices,
        )
        ft.layers = self._layers(frame_rgb, ft, blend, mode=mode)
        return ft

    # ------------------------------------------------------------ fast path
    #: clone mode's synthesis in Rust when the native module has it (False: the numpy fast path)
    native_synthesis = True
    #: Eq. 16's robust colour statistics, its pca matrices and the per-channel medians (the gain's centres, the
    #: forehead blend's skin) in Rust when the native module has them (False: numpy)
    native_colour = True
    #: the forehead blend's alpha and texture and the forehead band's mesh in Rust when the native module has
    #: them (False: numpy)
    native_forehead = True
    #: the streaming path's shape (:meth:`target_points`) in Rust when the native module has it (False: numpy)
    native_shape = True

    def _native_clone(self):
        """The avatar's registered native synthesis (pyengine.avatar.native_transfer), or None."""
        if not self.native_synthesis:
            return None
        if "_native_synth" not in self.__dict__:
            self._native_synth = native_transfer.clone_synth(self)
        return self._native_synth

    def _clone(self, c: str) -> _CloneBases:
        cache = self.__dict__.setdefault("_clone_cache", {})
        if c not in cache:
            cache[c] = _clone_bases(self.pairs[c], _part(c))
        return cache[c]

    def _fast(self, frame_rgb, image_points, mode: str, method: str, blend: bool, temporal: bool = False,
              keep=None, inside: bool = False, occlusion=None, full_shape: bool = True,
              defer: bool = False) -> dict:  # fmt: skip
        """One frame by the fast path: shape transfer, per component the
        sampled source (clone: the raster pixels, for λ_I only; reshape: the
        box, which is the texture), the premultiplied box texture, then
        Eq. 16's matrices from the same pixels the reference uses.
        ``full_shape`` False: the shape is :meth:`target_points` alone (``work["shape"]``
        has only ``target_points``). ``defer``: ``work["layers"]`` is a function of no
        arguments that assembles the layers (the keep masks, the forehead layers, the openings'
        layer: the same ones, from this frame), for a later pipeline step to call."""
        import cv2

        pts = np.asarray(image_points, dtype=np.float64)
        sh = self.transfer_shape(pts) if full_shape else {"target_points": self.target_points(pts)}
        native = self._native_clone() if mode == "clone" else None  # Eq. 14-15 in Rust, the GIL released
        if native is not None:
            synth = native_transfer.run(native, frame_rgb, pts, blend)
        else:
            crop, origin = _frame_crop(frame_rgb, pts, 3 if mode == "clone" else 4)
            rel = (pts - origin).astype(np.float32)
            px, py = np.ascontiguousarray(rel[:, 0]), np.ascontiguousarray(rel[:, 1])
        textures, samples, lam, boxes = {}, {}, {}, {}
        for c in COMPONENT_NAMES:
            part = _part(c)
            if native is not None:
                textures[c], boxes[c], t, lam[c] = synth[c]
                if c == "face":
                    samples["source_skin"] = (t.reshape(-1, 3), part.probe_skin)  # (gathered where used)
                continue
            if mode == "clone":
                b = self._clone(c)
                mx = (part.list_map @ px).reshape(-1, _LIST_W)
                my = (part.list_map @ py).reshape(-1, _LIST_W)
                s = cv2.remap(crop, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                t = s.reshape(-1)[: 3 * len(part.probe)]
                if c == "face":
                    samples["source_skin"] = (t.reshape(-1, 3), part.probe_skin)  # (gathered where used)
                lam[c] = b.project.apply(t) - b.offset  # λ_I = A_Iᵀ (t − ā_I)
                coef = np.append(b.texture_map @ lam[c], 1.0)  # Eq. 15, and 1 for the mean row
                x = b.rebuild.combine(coef, np.empty(b.rebuild.n, dtype=np.float32))  # Eq. 14 on the box
                x2 = x.reshape(part.h, part.w * 4)
                cv2.min(x2, 255.0, dst=x2)  # (negatives saturate to 0 below)
                boxes[c] = x.reshape(-1, 4)
                texture = cv2.multiply(x2, part.alpha4[self._alpha_key(c, mode, blend)], dtype=cv2.CV_8U)
            else:
                mx = (part.grid_map @ px).reshape(part.h, part.w)
                my = (part.grid_map @ py).reshape(part.h, part.w)
                s = cv2.remap(crop, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                samples[c] = s
                boxes[c] = s.reshape(-1, 4)
                a4 = part.alpha4[self._alpha_key(c, mode, blend)]
                texture = cv2.multiply(s.reshape(part.h, part.w * 4), a4, dtype=cv2.CV_8U)
            textures[c] = texture.reshape(part.h, part.w, 4)
        matrices, fmed = self._fast_colour(boxes, samples.pop("source_skin", None), mode, method, temporal,
                                           forehead=self.forehead_blend)  # fmt: skip
        assemble = partial(self._assemble, frame_rgb, pts, sh, textures, boxes, matrices, fmed, keep, inside,
                           occlusion)  # fmt: skip
        layers = assemble if defer else assemble()
        return {"shape": sh, "samples": samples, "lambda": lam, "matrices": matrices, "layers": layers}

    def _assemble(self, frame_rgb, pts, sh, textures, boxes, matrices, fmed, keep, inside, occlusion) -> list:
        """:meth:`_fast`'s layers from its textures and matrices (no state of the avatar's changes
        here: the temporal filters ran before, so this may run in another thread, later)."""
        dst = sh["target_points"].astype(np.float32)
        if occlusion is not None or inside:  # what covers the face stays in front; the avatar stays inside
            keep = frame_keep(keep, occlusion, pts, sh["target_points"], inside)
        g = _grid()
        layers = [
            Layer.on_mesh(  # (the contract's checks once per mesh: the parts' read-only src and triangles)
                texture=textures[c],
                src=_part(c).src,
                dst=dst,
                triangles=_part(c).triangles,
                color=matrices.get(c),
                keep=None if keep is None else _box(keep, _part(c)),  # occlusion (pyengine.aam.occlusion)
            )
            for c in ("face",) + INNER_COMPONENTS  # the bare face first, then the inner components over it
        ]
        layers.append(missing_texture_layer(frame_rgb, pts, dst, g.hole_triangles))
        if occlusion is not None:  # the openings copied from the frame: not where the frame is covered
            layers[-1].keep = crop_keep(occlusion, layers[-1], pts)
        if self.forehead_blend:
            part = _part("face")
            if fmed is not None:  # _forehead_skin in Rust (in _fast_colour's call)
                skin = np.minimum(np.maximum(fmed, 0.0), 255.0)
            else:
                skin = self._forehead_skin(np.take(boxes["face"], part.upper_index, axis=0)[:, :3])
            fl = forehead_blend_layer(pts, sh["target_points"], skin, matrices.get("face"),
                                      silhouette_feather_px(sh["target_points"]), occlusion,
                                      native=self.native_forehead)  # fmt: skip
            if fl is not None:
                layers.insert(0, fl)
        if self.forehead:
            layers.insert(0, forehead_layer(frame_rgb, pts, dst, occlusion=occlusion, native=self.native_forehead))
        return layers

    def _alpha_key(self, c: str, mode: str, blend: bool):
        """Which of a component's alphas (``_Part.alpha4``) its layer takes: ``"foreign"`` (the
        wider ramp, ``colour.FOREIGN_KSIZE``) for a blended inner component whose texture comes
        from another subject than the bare face's (clone mode), else ``blend``."""
        if blend and mode == "clone" and c != "face" and self.models[c] is not self.models["face"]:
            return "foreign"
        return blend

    @staticmethod
    def _forehead_skin(pixels: np.ndarray) -> np.ndarray:
        """The forehead blend's colour: the per-channel median of the bare face's skin above the
        eyes (~900 pixels of its texture as drawn, before the colour matrix; the matrix, filtered
        in time on the streaming path, takes it into the scene's light)."""
        return np.clip(colour.median_distribution(np.maximum(np.asarray(pixels, dtype=np.float64), 0.0)).mean,
                       0.0, 255.0)  # fmt: skip

    def _colour_plan(self, mode: str, method: str) -> tuple[list[str], bool]:
        """Which inner components Eq. 16 maps to the bare face (those whose
        texture is not the bare face's subject's: other subjects and
        ``source`` alike; none in reshape mode, where every texture is the
        source's), and whether the bare face itself is mapped to the
        source's own skin (``color_face="source"``, clone mode, no user
        reference)."""
        if method == "none":
            return [], False
        face_subject = self.models["face"]
        foreign = [c for c in INNER_COMPONENTS if not (mode == "reshape" or self.models[c] is face_subject)]
        to_source = self.reference is None and self.color_face == "source" and mode == "clone"
        return foreign, to_source

    def _matrices(self, dists: dict, foreign: list[str], to_source: bool, method: str) -> dict:
        """Eq. 16 per layer from the frame's distributions (DESIGN §6):
        ``dists["skin"]`` the bare face's skin, ``dists[c]`` each foreign
        component's border, ``dists[("ring", c)]`` the skin around it
        (``skin="local"``), ``dists["source"]`` the source's own skin.

        Default reference: each foreign component is mapped to the bare
        face's skin (the paper's correction, inside the face); with
        ``to_source`` the whole face is then mapped to the source's skin (the
        face's matrix, composed after each component's), so the avatar takes
        the scene's light. A user reference: the face and every foreign
        component are mapped to it directly."""
        out: dict[str, np.ndarray | None] = dict.fromkeys(COMPONENT_NAMES)
        skin = dists.get("skin")
        nat = self.native_colour  # Eq. 16's pca matrices in Rust (colour.pca_matrix_native)
        if self.reference is not None:
            out["face"] = colour.correction_matrix(skin, self.reference, method, native=nat)
        elif to_source:
            out["face"] = colour.light_matrix(dists["skin_gain"], dists["source"], max_slope=self.light_slope)
        for c in INNER_COMPONENTS:
            if c not in foreign:
                out[c] = out["face"]
            elif self.reference is not None:
                out[c] = colour.correction_matrix(dists[c], self.reference, method, native=nat)
            else:
                inner = colour.correction_matrix(dists[c], dists.get(("ring", c), skin), method, native=nat)
                out[c] = colour.compose(out["face"], inner)
        return out

    def _fast_colour(
        self, boxes: dict, source_skin, mode: str, method: str, temporal: bool = False, forehead: bool = False
    ):
        """:meth:`_colour_matrices` on the fast path's box textures: each
        foreign component's border pixels weighted by W_c, the bare-face
        skin's every ``_SKIN_STRIDE``-th pixel (every 3rd with a user
        reference; the local rings: all their pixels), the source's skin on
        the face's probe pixels. ``temporal``: the distributions go through
        the avatar's :class:`~pyengine.avatar.colour.ColourFilter` first. ``source_skin``: the
        face's probe samples and the rows of them on the source's skin (gathered in Rust).

        Returns ``(matrices, the forehead blend's skin median or None)``; ``forehead``: that
        median (``_forehead_skin``'s, float64) taken in the same native call as the gain's
        (None without it or the native module: the caller takes the numpy path)."""
        foreign, to_source = self._colour_plan(mode, method)
        face = _part("face")
        nat = self.native_colour and native_function("channel_middles") is not None
        fmed = None
        if self.reference is None and not foreign and not to_source:
            if forehead and nat:
                fmed = native_transfer.channel_medians([(boxes["face"], face.upper_index)], wide=True)[0]
            out = dict.fromkeys(COMPONENT_NAMES)  # nothing to correct
            return out, fmed

        def pixels(c, index):
            v = np.take(boxes[c], index, axis=0)  # (much faster than fancy indexing)
            if v.dtype != np.uint8:
                np.maximum(v, 0.0, out=v)  # the texture's clip at 0 (255 is applied already)
            return v[:, :3]

        groups, plan = self._stat_groups(foreign)
        found = native_transfer.robust_distributions(boxes, None, plan) if self.native_colour else None
        if found is None:  # the numpy reference (colour.robust_distributions)
            found = colour.robust_distributions([(pixels(b, idx), w) for b, idx, w in groups.values()])
        dists = dict(zip(groups, found))
        want = [(boxes["face"], face.gain_index), source_skin] if to_source else []
        if forehead:
            want.append((boxes["face"], face.upper_index))
        # in Rust, the GIL released, all in one call (numpy's np.median, exactly)
        med = native_transfer.channel_medians(want, wide=[False] * (len(want) - forehead) + [True] * forehead) \
            if nat and want else None  # fmt: skip
        if forehead and med is not None:
            fmed = med[-1]
        if to_source:  # the gain needs robust centres only: per-channel medians
            if med is not None:
                dists["skin_gain"], dists["source"] = (colour.ColourDistribution(m, np.zeros((3, 3))) for m in med[:2])
            else:
                dists["skin_gain"] = colour.median_distribution(pixels("face", face.gain_index))
                dists["source"] = colour.median_distribution(np.take(source_skin[0], source_skin[1], axis=0))
        if temporal:
            dists = {k: self.colour_filter((mode, method, k), d) for k, d in dists.items()}
        out = self._matrices(dists, foreign, to_source, method)
        return out, fmed

    def _stat_groups(self, foreign: list[str]) -> tuple[dict, tuple]:
        """:meth:`_fast_colour`'s robust-statistics groups (key -> (box, its rows, their
        weights)) for ``foreign`` and their :func:`native_transfer.robust_plan`, made once per
        plan (they depend on the avatar's settings only)."""
        key = (tuple(foreign), self.reference is None, self.skin)
        cache = self.__dict__.setdefault("_stat_plans", {})
        hit = cache.get(key)
        if hit is None:
            face = _part("face")
            groups = {}
            if foreign or self.reference is not None:
                groups["skin"] = ("face", face.stat_index if self.reference is None else face.skin_index, None)
            for c in foreign:
                part = _part(c)
                groups[c] = (c, part.border_index, part.border_weights)
                ring = face.ring_index[c]
                if self.reference is None and self.skin == "local" and len(ring) >= 50:
                    groups[("ring", c)] = ("face", ring, None)
            hit = cache[key] = (groups, native_transfer.robust_plan(list(groups.values())))
        return hit

    def _colour_matrices(self, tex: dict, mode: str, method: str, source_tex: dict | None = None) -> dict:
        """Eq. 16 per layer (reference path; :meth:`_matrices` says which).
        The bare-face skin is, with ``skin="global"`` (default, the paper's
        choice), all the bare-face skin; with ``skin="local"`` the skin in a
        band around each component, so a component takes the tone of the
        face where it sits. A component's own distribution is that of its
        pixels near the bare face (its border, weighted by W_c): the skin
        that has to meet the face's, not its brows or lips."""
        g = _grid()
        foreign, to_source = self._colour_plan(mode, method)
        if method == "none":
            return dict.fromkeys(COMPONENT_NAMES)
        face_img = grid_image(tex["face"], "face")
        dists = {"skin": colour.robust_distribution(face_img[g.masks.skin][::3])}  # every 3rd skin pixel is plenty
        for c in foreign:
            if self.reference is None:
                ring = g.masks.skin_rings[c]
                if self.skin == "local" and ring.sum() >= 50:
                    dists[("ring", c)] = colour.robust_distribution(face_img[ring])
            border = g.masks.borders[c].reshape(-1)[g.rasters[c].pixel_index]
            w = g.masks.w_c.reshape(-1)[g.rasters[c].pixel_index] * border
            dists[c] = colour.robust_distribution(tex[c], weights=w)
        if to_source:
            # the gain's centres: per-channel medians on the fast path's pixels (the whole face moves with them)
            dists["skin_gain"] = colour.median_distribution(face_img[g.masks.skin][::_GAIN_SKIN_STRIDE])
            dists["source"] = colour.median_distribution(np.asarray(source_tex["face"])[_source_skin_positions()])
        return self._matrices(dists, foreign, to_source, method)

    # --------------------------------------------------------------- layers
    def _layers(self, frame_rgb: np.ndarray, ft: FrameTransfer, blend: bool = True, keep=None,
                mode: str | None = None) -> list[Layer]:  # fmt: skip
        """The layers of the reference path; ``keep``: the occlusion keep mask on the whole
        canonical grid (:meth:`pyengine.aam.occlusion.Occlusion.keep_grid`) or ``None``."""
        g = _grid()
        dst = ft.target_points.astype(np.float32)
        layers = []
        for c in ("face",) + INNER_COMPONENTS:  # the bare face first, then the inner components over it
            img = grid_image(ft.textures[c], c)
            if c == "face":  # give the openings a colour, so sampling next to them does not pull in black
                flat = img.reshape(-1, 3)
                img = flat[g.face_fill].reshape(img.shape)
            key = self._alpha_key(c, self.mode if mode is None else mode, blend)
            if key == "foreign":  # (a component from another subject: the wider ramp)
                alpha = g.alpha_foreign[c]
            elif blend or c == "face":
                alpha = g.alpha[c]
            else:
                alpha = g.rasters[c].mask().astype(np.float32)
            layers.append(
                Layer(
                    texture=premultiply(img, alpha),
                    src=g.points,
                    dst=dst,
                    triangles=g.triangles[c],
                    color=ft.colour_matrices.get(c),
                    keep=keep,
                )
            )
        layers.append(missing_texture_layer(frame_rgb, ft.image_points, dst, g.hole_triangles))
        if self.forehead_blend:
            flat = grid_image(ft.textures["face"], "face").reshape(-1, 3)
            skin = self._forehead_skin(flat[_upper_skin()])
            fl = forehead_blend_layer(ft.image_points, ft.target_points, skin, ft.colour_matrices.get("face"),
                                      silhouette_feather_px(ft.target_points), native=False)  # fmt: skip
            if fl is not None:
                layers.insert(0, fl)
        if self.forehead:
            layers.insert(0, forehead_layer(frame_rgb, ft.image_points, dst, native=False))
        return layers

    def layers(
        self,
        frame_rgb: np.ndarray,
        image_points: np.ndarray,
        mode: str | None = None,
        colour_method: str | None = None,
        blend: bool | None = None,
        keep: np.ndarray | None = None,
        inside: bool = False,
        occlusion=None,
        defer: bool = False,
    ) -> list[Layer]:
        """The frame's layers (what :meth:`analyse` returns in ``layers``, without the bookkeeping).
        ``defer``: a function of no arguments that returns them, the synthesis and Eq. 16 done
        (the temporal filters stepped) and the layers' assembly left to the caller's thread
        (the engine's composite step: the pipeline's stages balanced at HD).
        ``keep``: the occlusion keep mask on the canonical grid (uint8, 255 = draw the avatar;
        :meth:`pyengine.aam.occlusion.Occlusion.keep_grid`), given to the avatar's layers;
        ``inside``: keep an avatar wider than the person inside the person's outline
        (:func:`inside_outline`; the engine's default); ``occlusion``: a
        :class:`pyengine.aam.occlusion.FrameMask`, the frame pixels the avatar must leave
        (through the avatar's own mesh, so exactly those pixels stay)."""
        mode, method, blend = self._settings(mode, colour_method, blend)
        work = self._fast(frame_rgb, image_points, mode, method, blend, temporal=True, keep=keep, inside=inside,
                          occlusion=occlusion, full_shape=False, defer=defer)  # fmt: skip
        return work["layers"]

    def render(self, frame_rgb: np.ndarray, image_points: np.ndarray, **kw) -> np.ndarray:
        """The frame with the avatar drawn in (RGB uint8), by the reference compositor."""
        layers = self.layers(frame_rgb, image_points, **kw)
        rgb = np.asarray(frame_rgb)[..., :3]
        out = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
        out[..., :3] = rgb
        out[..., 3] = 255
        composite_reference(out, layers)
        return out[..., :3].copy()


#: The soft edge of the person's outline that keeps a wider avatar inside (× the eye-corner distance).
INSIDE_SOFT = 0.06


def _outline(points: np.ndarray) -> np.ndarray:
    """The face's outline polygon: the jaw (0–16), then the brows back (26–17)."""
    p = np.asarray(points, dtype=np.float64)
    return np.concatenate([p[0:17], p[26:16:-1]])


def inside_outline(keep: np.ndarray | None, source_points: np.ndarray, target_points: np.ndarray,
                   soft: float = 0.02, native: bool = True) -> np.ndarray | None:  # fmt: skip
    """The keep mask (canonical grid, uint8) that keeps an avatar whose face is wider than the
    person's inside the person's own outline: where a point of the avatar's jaw lies outside
    the source's outline polygon, the bare face's texture pixels whose frame position (through
    the avatar's mesh) falls outside it are kept out, with a soft edge of ``soft`` × the
    outer-eye-corner distance (the polygon blurred by a Gaussian of that σ). ``keep`` (the
    occlusion mask, or ``None``) is combined by the minimum; returns ``keep`` unchanged when
    the avatar lies inside.

    ``native`` (and ``soft`` > 0, and the native module built): the Rust version
    (``pyengine._native.InsideOutline``, the GIL released, its cost independent of the
    frame's size); else :func:`inside_box_reference`, the numpy/OpenCV reference it is
    held to (``tests/test_native_inside.py``)."""
    part = _part("face")
    src = np.ascontiguousarray(source_points, dtype=np.float64)
    dst = np.ascontiguousarray(target_points, dtype=np.float64)
    fast = native_transfer.inside_outline_native(part) if native and soft > 0 else None
    box_keep = fast.run(src, dst, float(soft)) if fast is not None else inside_box_reference(src, dst, soft)
    if box_keep is None:
        return keep
    g = _grid()
    out = np.full(g.shape, 255, np.uint8) if keep is None else np.array(keep, dtype=np.uint8, copy=True)
    box = out[part.y0 : part.y0 + part.h, part.x0 : part.x0 + part.w]
    np.minimum(box, box_keep, out=box)
    return out


def inside_box_reference(source_points: np.ndarray, target_points: np.ndarray, soft: float) -> np.ndarray | None:
    """:func:`inside_outline`'s values on the bare face's box ((h, w) uint8), or ``None``
    when the avatar's jaw lies inside the person's outline (less than a pixel outside): the
    outline filled at frame resolution (``cv2.fillPoly``), blurred there
    (``cv2.GaussianBlur``), sampled at each box pixel's frame position (``cv2.remap``)."""
    import cv2

    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(target_points, dtype=np.float64)
    poly = _outline(src).astype(np.float32)
    if min(cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in dst[0:17]) > -1.0:
        return None
    part = _part("face")
    eye = float(np.linalg.norm(src[45] - src[36]))
    pad = int(np.ceil(3 * soft * eye)) + 2
    both = np.vstack([poly, dst])
    lo = np.floor(both.min(axis=0)).astype(int) - pad
    hi = np.ceil(both.max(axis=0)).astype(int) + pad
    m = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), np.float32)
    cv2.fillPoly(m, [np.rint(poly - lo).astype(np.int32)], 1.0)
    if soft > 0:
        m = cv2.GaussianBlur(m, (0, 0), max(soft * eye, 0.5))
    rel = (dst - lo).astype(np.float32)
    mx = (part.grid_map @ np.ascontiguousarray(rel[:, 0])).reshape(part.h, part.w)
    my = (part.grid_map @ np.ascontiguousarray(rel[:, 1])).reshape(part.h, part.w)
    inside = cv2.remap(m, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return np.rint(255.0 * np.clip(inside, 0.0, 1.0)).astype(np.uint8)


def frame_keep(keep, occlusion, source_points, target_points, inside: bool) -> np.ndarray | None:
    """The avatar layers' keep mask on the canonical grid from frame-space facts: ``1 −
    occlusion`` (a :class:`~pyengine.aam.occlusion.FrameMask`: the frame pixels covered by an
    occluder) and, with ``inside``, :func:`inside_outline`; each bare-face texture pixel is
    looked up where the avatar's mesh puts it in the frame. ``keep`` (a grid mask or ``None``)
    is combined by the minimum."""
    if inside:
        keep = inside_outline(keep, source_points, target_points, INSIDE_SOFT)
    if occlusion is None:
        return keep
    part = _part("face")
    g = _grid()
    out = np.full(g.shape, 255, np.uint8) if keep is None else np.array(keep, dtype=np.uint8, copy=True)
    box = out[part.y0 : part.y0 + part.h, part.x0 : part.x0 + part.w]
    np.minimum(box, occlusion.keep_on_grid(part.grid_map, part.h, part.w, target_points), out=box)
    return out


def crop_keep(occlusion, layer: Layer, source_points: np.ndarray) -> np.ndarray:
    """The keep mask of a layer whose texture is a crop of the frame (its ``src`` are the
    source's points in the crop): ``1 − occlusion`` at the crop's own frame pixels."""
    lo = np.asarray(source_points[0], dtype=np.float32) - layer.src[0]
    h, w = layer.texture.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    occ = occlusion.sample(xs + np.float32(np.rint(lo[0])), ys + np.float32(np.rint(lo[1])))
    return np.ascontiguousarray(np.rint(255.0 * (1.0 - np.clip(occ, 0.0, 1.0))).astype(np.uint8))


def _box(grid: np.ndarray, part: _Part) -> np.ndarray:
    """A part's box of a canonical-grid image."""
    return np.ascontiguousarray(grid[part.y0 : part.y0 + part.h, part.x0 : part.x0 + part.w])


def missing_texture_layer(
    frame_rgb: np.ndarray, source_points: np.ndarray, target_points: np.ndarray, triangles: np.ndarray, margin: int = 2
) -> Layer:
    """Inner mouth and eye openings copied from the source frame (DESIGN
    §5.8): a crop of the frame around the source's openings, warped from the
    source shape to the target shape."""
    frame = np.asarray(frame_rgb)
    h, w = frame.shape[:2]
    used = _used_vertices(triangles)
    pts = np.asarray(source_points, dtype=np.float64)
    p = pts[used]
    (x0, y0), (x1, y1) = p.min(axis=0).tolist(), p.max(axis=0).tolist()
    lo = np.array([_clip_int(math.floor(x0) - margin, w - 1), _clip_int(math.floor(y0) - margin, h - 1)])
    hi = (_clip_int(math.ceil(x1) + margin, w - 1), _clip_int(math.ceil(y1) + margin, h - 1))
    tex = _opaque_crop(frame[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1])
    return Layer(texture=tex, src=(pts - lo).astype(np.float32), dst=target_points, triangles=triangles)


def _clip_int(v: float, hi: int) -> int:
    """``int(np.clip(v, 0, hi))`` of one value without numpy (a frame crop's bound)."""
    return int(min(max(v, 0), hi))


_USED: dict = {}


def _used_vertices(triangles) -> np.ndarray:
    """``np.unique(triangles)``, remembered for the few meshes used every frame."""
    tri = np.asarray(triangles)
    hit = remembered(_USED, (tri,), lambda: np.unique(tri), limit=32)  # a shared read-only mesh: by identity
    if hit is not None:
        return hit
    key = (tri.shape, tri.dtype.str, tri.tobytes())
    hit = _USED.get(key)
    if hit is None:
        if len(_USED) > 32:
            _USED.clear()
        hit = _USED[key] = np.unique(tri)
    return hit


def _opaque_crop(crop: np.ndarray) -> np.ndarray:
    """(h, w, 4) uint8 RGBA copy of an RGB(A) crop (RGB first) with alpha 255."""
    if crop.dtype == np.uint8 and crop.strides[1:] == (3, 1):
        import cv2

        return cv2.cvtColor(crop, cv2.COLOR_RGB2RGBA)  # (much faster than numpy's strided copy)
    if crop.dtype == np.uint8 and crop.ndim == 3 and crop.shape[2] == 4 and crop.strides[1:] == (4, 1):
        import cv2

        tex = np.array(crop)  # an RGBA frame's crop: its rows copied whole, then alpha set (~15x the strided copy)
        return cv2.bitwise_or(tex, (0, 0, 0, 255), dst=tex)
    crop = crop[..., :3]
    tex = np.empty(crop.shape[:2] + (4,), dtype=np.uint8)
    tex[..., :3] = crop
    tex[..., 3] = 255
    return tex


def forehead_layer(
    frame_rgb: np.ndarray,
    source_points: np.ndarray,
    target_points: np.ndarray,
    lift: float = 0.06,
    band: float = 0.1,
    occlusion=None,
    native: bool = True,
) -> Layer:
    """A band of the source's own forehead skin drawn just above the avatar's
    brow line, under the bare face, so the source's brows do not show above
    an avatar whose brows sit lower (the 68-point face ends at the brows).

    Its lower edge lies on the avatar's brows (points 17–26) and samples the
    source's skin ``lift`` × the outer-eye-corner distance above the source's
    brows; its upper edge, ``band`` further up, maps onto itself, so the band
    joins the untouched forehead without an edge. ``occlusion`` (a
    :class:`~pyengine.aam.occlusion.FrameMask`): the band is not drawn over what covers the
    frame where it draws, nor, above the brows (where the fit's mask ends), over what covers the
    source's brow line in that column (hair, a hand going on up): :func:`_band_keep`.
    ``native``: the band's mesh in one Rust call (``pyengine._native.forehead_band``) when the
    module has it; the numpy steps here are its reference (``tests/test_transfer_host.py``).
    """
    h, w = np.shape(frame_rgb)[:2]
    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(target_points, dtype=np.float64)
    fast = _native_band() if native else None
    if fast is not None and src.shape == dst.shape == (68, 2):  # the mesh in one Rust call
        verts_src, verts_dst, e, d = fast(np.ascontiguousarray(src), np.ascontiguousarray(dst), lift, band)
        e = np.array(e)
        up = np.array([e[1], -e[0]])
    else:
        brows = list(range(17, 27))
        eye_line = src[45] - src[36]
        d = float(np.linalg.norm(eye_line))
        e = eye_line / max(d, 1e-9)  # along the brows, towards the image right
        up = np.array([e[1], -e[0]])  # perpendicular, pointing up the face
        lo_src = src[brows] + lift * d * up
        lo_dst = dst[brows]
        # columns beyond both brow ends, mapped onto themselves, so the band ends without an edge
        left = min(src[17] @ e, dst[17] @ e) - 0.08 * d
        right = max(src[26] @ e, dst[26] @ e) + 0.08 * d
        end_l = dst[17] + (left - dst[17] @ e) * e
        end_r = dst[26] + (right - dst[26] @ e) * e
        lo_src = np.vstack([end_l, lo_src, end_r])
        lo_dst = np.vstack([end_l, lo_dst, end_r])
        # the upper edge: above both the lifted source brows and the avatar's brows, mapped onto itself
        reach = np.maximum((lo_src - lo_dst) @ up, 0.0)
        top = lo_dst + (reach.max() * 0.5 + reach * 0.5 + band * d)[:, None] * up
        verts_src = np.vstack([lo_src, top])
        verts_dst = np.vstack([lo_dst, top])
    tris = _band_triangles(len(verts_src) // 2)
    lim = np.array([w - 1, h - 1])
    lo = np.clip(np.floor(verts_src.min(axis=0)) - 2, 0, lim).astype(int)
    hi = np.clip(np.ceil(verts_src.max(axis=0)) + 2, 0, lim).astype(int)
    tex = _opaque_crop(np.asarray(frame_rgb)[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1])
    keep = None
    if occlusion is not None:
        keep = _band_keep(occlusion, tex.shape[:2], (verts_src - lo).astype(np.float32), verts_dst, tris, src, e, up, d)
    return Layer(
        texture=tex, src=(verts_src - lo).astype(np.float32), dst=verts_dst.astype(np.float32), triangles=tris,
        keep=keep,
    )


def _band_keep(occlusion, shape, src_tex, verts_dst, tris, source_points, e, up, d) -> np.ndarray:
    """The forehead band's keep mask (texture-sized uint8): each texel is looked up where the
    band's mesh puts it in the frame (its triangle's affine), and hidden where the frame is
    covered there, or where the source's brow line in that frame column is (the fit's mask
    ends at the brows: hair or a hand over them goes on up). On every 3rd texel, then resized
    (the mask is smooth at that scale)."""
    import cv2

    th, tw = shape
    ids = np.full((th, tw), -1, np.int32)
    tris = np.asarray(tris)
    st = np.asarray(src_tex)
    polys = np.rint(st).astype(np.int32)[tris]  # (T, 3, 2)
    for k in range(len(tris)):
        cv2.fillConvexPoly(ids, polys[k], k)
    aff = _triangle_affines(st, verts_dst, tris)
    out = ids < 0  # texels no triangle covers (the crop's margin): their nearest triangle's affine
    if out.any() and not out.all():
        _, lab = cv2.distanceTransformWithLabels(out.astype(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
        zy, zx = np.nonzero(~out)
        lut = np.zeros(lab.max() + 1, np.int32)
        lut[lab[zy, zx]] = ids[zy, zx]
        ids = lut[lab]
    gy = np.rint(np.linspace(0, th - 1, -(-th // 3))).astype(int)
    gx = np.rint(np.linspace(0, tw - 1, -(-tw // 3))).astype(int)
    tid = ids[np.ix_(gy, gx)]
    xs, ys = np.meshgrid(gx.astype(np.float64), gy.astype(np.float64))
    m = aff[np.maximum(tid, 0)]  # (gh, gw, 2, 3)
    fx = (m[..., 0, 0] * xs + m[..., 0, 1] * ys + m[..., 0, 2]).astype(np.float32)
    fy = (m[..., 1, 0] * xs + m[..., 1, 1] * ys + m[..., 1, 2]).astype(np.float32)
    occ = occlusion.sample(fx, fy)
    src = np.asarray(source_points, dtype=np.float64)[17:27]
    c = src.mean(axis=0)
    u = (fx - c[0]) * e[0] + (fy - c[1]) * e[1]
    bu, bv = (src - c) @ e, (src - c) @ up
    order = np.argsort(bu)
    vb = np.interp(u, bu[order], bv[order]) - 0.03 * d  # a little inside the face, below the brow line
    col = occlusion.sample((c[0] + u * e[0] + vb * up[0]).astype(np.float32),
                           (c[1] + u * e[1] + vb * up[1]).astype(np.float32))  # fmt: skip
    occ = np.maximum(occ, col).astype(np.float32)
    occ = cv2.resize(occ, (tw, th), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(np.rint(255.0 * (1.0 - np.clip(occ, 0.0, 1.0))).astype(np.uint8))


def _triangle_affines(src, dst, tris) -> np.ndarray:
    """Each triangle's affine map ``src → dst`` ((T, 2, 3) float64: ``dst = A [x, y, 1]ᵀ``), all
    at once (one batched determinant, inverse and product instead of three numpy calls per
    triangle); zero for a triangle whose ``src`` is degenerate (``|det| <= 1e-9``)."""
    tris = np.asarray(tris)
    a = np.ones((len(tris), 3, 3))
    a[:, :2, :] = np.asarray(src, dtype=np.float64)[tris].transpose(0, 2, 1)
    ok = np.abs(np.linalg.det(a)) > 1e-9
    a[~ok] = np.eye(3)
    out = np.asarray(dst, dtype=np.float64)[tris].transpose(0, 2, 1) @ np.linalg.inv(a)
    out[~ok] = 0.0
    return out


def _triangle_affines_reference(src, dst, tris) -> np.ndarray:
    """:func:`_triangle_affines` one triangle at a time (its reference, ``tests/test_transfer_gil.py``)."""
    aff = np.zeros((len(tris), 2, 3))
    for k, t in enumerate(tris):
        a = np.vstack([np.asarray(src)[t].T.astype(np.float64), np.ones(3)])
        if abs(np.linalg.det(a)) > 1e-9:
            aff[k] = np.asarray(dst[t], dtype=np.float64).T @ np.linalg.inv(a)
    return aff


@lru_cache(maxsize=4)
def _band_triangles(n: int) -> np.ndarray:
    """Triangles of a band of ``n`` lower and ``n`` upper vertices (read-only)."""
    tris = []
    for k in range(n - 1):
        tris += [(k, k + 1, n + k), (k + 1, n + k + 1, n + k)]
    return _readonly(np.array(tris, dtype=np.int32))


# --------------------------------------------------------------------------
# The forehead blend (issue 13): the avatar's skin carried above its brows and faded out

#: How far above the brows' middle the avatar's skin fades out, × the avatar's outer-eye-corner
#: distance (the top of the fade is an arc over the forehead: ~2/3 of the way to a hairline).
FOREHEAD_RISE = 0.5
#: The fade's height at the ends of the arc (the temples), same unit.
FOREHEAD_MIN_RISE = 0.06
#: How far beyond each brow end the blend reaches sideways (it fades out there), same unit.
FOREHEAD_SIDE = 0.15


def silhouette_feather_px(target_points: np.ndarray) -> float:
    """The bare face layer's silhouette feather (``colour.FACE_FEATHER`` grid pixels) in frame
    pixels for an avatar drawn at ``target_points``."""
    t = canonical_template().points
    d_t = float(np.linalg.norm(t[45] - t[36]))
    p = np.asarray(target_points, dtype=np.float64)
    return colour.FACE_FEATHER * float(np.linalg.norm(p[45] - p[36])) / max(d_t, 1e-6)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass
class _ForeheadGeometry:
    """The forehead blend's frame: origin ``c`` (the middle of the avatar's brows), unit
    vectors ``e`` (its eye line) and ``up``, its outer-eye-corner distance ``d``, the brow line
    ``(bu, bv)`` (sorted by ``u``), its ends and the blend's span ``[left, right]``."""

    c: np.ndarray
    e: np.ndarray
    up: np.ndarray
    d: float
    bu: np.ndarray
    bv: np.ndarray
    u_lo: float
    u_hi: float
    left: float
    right: float


def _forehead_geometry(source_points: np.ndarray, target_points: np.ndarray) -> _ForeheadGeometry:
    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(target_points, dtype=np.float64)
    eye = dst[45] - dst[36]
    d = max(float(np.linalg.norm(eye)), 1e-6)
    e = eye / d
    up = np.array([e[1], -e[0]])  # y grows down the image: up the face
    c = dst[17:27].mean(axis=0)
    bu, bv = (dst[17:27] - c) @ e, (dst[17:27] - c) @ up
    order = np.argsort(bu)
    bu, bv = bu[order], bv[order]
    u_lo, u_hi = float(bu[0]), float(bu[-1])
    side = FOREHEAD_SIDE * d
    left = max(u_lo - side, float((src[0] - c) @ e), float((dst[0] - c) @ e))
    right = min(u_hi + side, float((src[16] - c) @ e), float((dst[16] - c) @ e))
    return _ForeheadGeometry(c, e, up, d, bu, bv, u_lo, u_hi, min(left, u_lo), max(right, u_hi))


def _forehead_alpha_uv(g: _ForeheadGeometry, u: np.ndarray, v: np.ndarray, feather_px: float) -> np.ndarray:
    """:func:`forehead_alpha` at face-frame positions ``(u, v)`` (broadcast together; the
    blend's texture passes a row of ``u`` and a column of ``v``: only the last steps are 2-D)."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    ramp_l = (u - g.left) / (g.u_lo - g.left) if g.u_lo > g.left else np.where(u >= g.left, 1.0, 0.0)
    ramp_r = (g.right - u) / (g.right - g.u_hi) if g.right > g.u_hi else np.where(u <= g.right, 1.0, 0.0)
    across = _smoothstep(np.minimum(ramp_l, ramp_r))  # 1 over the brows, fading to 0 at left / right
    mid, half = 0.5 * (g.left + g.right), max(0.5 * (g.right - g.left), 1e-6)
    arc = np.clip(1.0 - ((u - mid) / half) ** 2, 0.0, 1.0)
    inv_rise = 1.0 / (g.d * (FOREHEAD_MIN_RISE + (FOREHEAD_RISE - FOREHEAD_MIN_RISE) * arc))
    h = v - np.interp(u, g.bu, g.bv)  # height above the brow line
    f = max(float(feather_px), 1.0)
    above = 1.0 - _smoothstep(h * inv_rise)
    below = _smoothstep((h + 2.0 * f) / f)
    return (np.where(h >= 0, above, below) * across).astype(np.float32)


def forehead_alpha(xs: np.ndarray, ys: np.ndarray, source_points: np.ndarray, target_points: np.ndarray,
                   feather_px: float) -> np.ndarray:  # fmt: skip
    """The forehead blend's alpha (0..1, float32) at frame positions ``(xs, ys)``.

    In the avatar's face frame (``u`` along its eye line, ``v`` up the face, from the middle of
    its brows; ``d`` its outer-eye-corner distance): 1 on the brow line (the polyline through
    points 17–26) and in a strip of ``feather_px`` below it (the bare face's own feather, so
    the face fades onto the blend, never onto the source's brows), 0 on a curved top edge —
    an arc ``v_brow(u) + T(u)`` with ``T = d · (FOREHEAD_MIN_RISE + (FOREHEAD_RISE −
    FOREHEAD_MIN_RISE) · (1 − ((u − u_m) / w)²))`` over the span ``[L, R]`` (middle ``u_m``,
    half-width ``w``) — and a smoothstep between, so the feather is narrow at the temples and
    widest at the top of the face. Sideways the blend reaches ``FOREHEAD_SIDE · d`` beyond
    each brow end and fades there, never past the person's or the avatar's temples (points 0
    and 16): it stays inside both outlines. Below the strip it fades over another
    ``feather_px`` (under the opaque face)."""
    g = _forehead_geometry(source_points, target_points)
    x = np.asarray(xs, dtype=np.float64) - g.c[0]
    y = np.asarray(ys, dtype=np.float64) - g.c[1]
    return _forehead_alpha_uv(g, x * g.e[0] + y * g.e[1], x * g.up[0] + y * g.up[1], feather_px)


#: Texels of the forehead blend's texture per outer-eye-corner distance (its alpha is smooth;
#: the compositor's bilinear sampling draws it at the frame's resolution).
FOREHEAD_TEXELS = 40


def forehead_blend_layer(
    source_points: np.ndarray,
    target_points: np.ndarray,
    skin_rgb,
    color: np.ndarray | None = None,
    feather_px: float = 4.0,
    occlusion=None,
    native: bool = True,
) -> Layer | None:
    """The avatar's skin (``skin_rgb``, its own colours: the layer's ``color`` — the bare face's
    colour matrix — takes it into the scene's light like the face) drawn above the avatar's
    brows with :func:`forehead_alpha`, under the bare face: the avatar's face no longer stops
    at the 68-point markup's brow line in a straight edge but fades into the person's
    forehead along a curved edge, over a height that scales with the face.

    The texture is a small grid in the face's own frame (``FOREHEAD_TEXELS`` texels per
    eye-corner distance, rows down the face from the top of the arc, columns along the eye
    line over the span), drawn as one quad through the similarity that puts it on the face;
    ``occlusion`` (a :class:`~pyengine.aam.occlusion.FrameMask`) gives its keep mask at the
    texels' frame positions, and above the brows at least the mask's value at the column's
    brow line (the fit's mask ends at the brows: hair or a hand over them goes on up). None
    when the blend is empty. ``native``: the alpha and texture in one Rust call
    (``pyengine._native.forehead_blend_texture``) when the module has it, else numpy's
    :func:`_forehead_alpha_uv` (the reference, held to it by ``tests/test_transfer_host.py``)."""
    whole = _native_blend() if native and occlusion is None else None
    src_pts = np.asarray(source_points, dtype=np.float64)
    dst_pts = np.asarray(target_points, dtype=np.float64)
    if whole is not None and src_pts.shape == dst_pts.shape == (68, 2):  # the frame, grid and texture in Rust
        s3 = np.asarray(skin_rgb, dtype=np.float32).reshape(3)
        out = whole(np.ascontiguousarray(src_pts), np.ascontiguousarray(dst_pts), float(feather_px),
                    (float(s3[0]), float(s3[1]), float(s3[2])),
                    (float(FOREHEAD_TEXELS), FOREHEAD_SIDE, FOREHEAD_MIN_RISE, FOREHEAD_RISE))  # fmt: skip
        if out is None:
            return None
        tex, corners = out
        nv, nu = tex.shape[:2]
        src = np.array([[0, 0], [nu - 1, 0], [nu - 1, nv - 1], [0, nv - 1]], dtype=np.float32)
        return Layer(texture=tex, src=src, dst=corners.astype(np.float32), triangles=_QUAD, color=color)
    g = _forehead_geometry(source_points, target_points)
    step = g.d / FOREHEAD_TEXELS
    f = max(float(feather_px), 1.0)
    v_top = float(g.bv.max()) + FOREHEAD_RISE * g.d + step
    v_bot = float(g.bv.min()) - 2.0 * f - step
    u0 = g.left - step
    nu = int(np.ceil((g.right + step - u0) / step)) + 1
    nv = int(np.ceil((v_top - v_bot) / step)) + 1
    u = u0 + step * np.arange(nu, dtype=np.float64)
    v = v_top - step * np.arange(nv, dtype=np.float64)
    fast = _native_forehead() if native else None
    if fast is not None:
        s3 = np.asarray(skin_rgb, dtype=np.float32).reshape(3)
        params = (g.u_lo, g.u_hi, g.left, g.right, g.d, f, FOREHEAD_MIN_RISE, FOREHEAD_RISE)
        tex, drawn = fast(u, v, np.ascontiguousarray(g.bu), np.ascontiguousarray(g.bv), params,
                          (float(s3[0]), float(s3[1]), float(s3[2])))  # fmt: skip
        if not drawn:
            return None
    else:
        a = _forehead_alpha_uv(g, u[None, :], v[:, None], f)
        if not np.any(a > 0):
            return None
        # premultiplied: (skin · a, 255 a), in float32, rounded half to even, in one product
        skin4 = np.append(np.clip(np.asarray(skin_rgb, dtype=np.float32), 0, 255), np.float32(255.0))
        tex = np.rint(a[..., None] * skin4).astype(np.uint8)
    corners_uv = np.array([[u[0], v[0]], [u[-1], v[0]], [u[-1], v[-1]], [u[0], v[-1]]])
    dst = g.c + corners_uv[:, :1] * g.e + corners_uv[:, 1:] * g.up
    src = np.array([[0, 0], [nu - 1, 0], [nu - 1, nv - 1], [0, nv - 1]], dtype=np.float32)
    keep = None
    if occlusion is not None:
        x = g.c[0] + u[None, :] * g.e[0] + v[:, None] * g.up[0]
        y = g.c[1] + u[None, :] * g.e[1] + v[:, None] * g.up[1]
        occ = occlusion.sample(x.astype(np.float32), y.astype(np.float32))
        # above the brows the mask knows nothing (the fit's face ends there): what covers the brows
        # of a column (hair, a hand) is taken to go on up it
        vb = np.interp(u, g.bu, g.bv) - 0.5 * f
        col = occlusion.sample((g.c[0] + u * g.e[0] + vb * g.up[0]).astype(np.float32)[None, :],
                               (g.c[1] + u * g.e[1] + vb * g.up[1]).astype(np.float32)[None, :])  # fmt: skip
        occ = np.where(v[:, None] > vb[None, :], np.maximum(occ, col), occ)
        keep = np.ascontiguousarray(np.rint(255.0 * (1.0 - np.clip(occ, 0.0, 1.0))).astype(np.uint8))
    return Layer(texture=tex, src=src, dst=dst.astype(np.float32), triangles=_QUAD, color=color, keep=keep)


_QUAD = _readonly(np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32))


# the forehead's Rust calls, or None without them
_native_band = partial(native_function, "forehead_band")
_native_blend = partial(native_function, "forehead_blend")
_native_forehead = partial(native_function, "forehead_blend_texture")
