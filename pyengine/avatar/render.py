"""Layers and the numpy reference compositor (DESIGN §6, §7).

A frame is composed from :class:`Layer` s: each is a premultiplied RGBA
texture (usually on the canonical grid) plus a triangle mesh given twice,
once in texture pixels (``src``) and once in frame pixels (``dst``).
:func:`composite_reference` draws them into an RGBA frame in place. It is
the oracle for the Rust compositor (``pyengine._native``), which implements
the same contract:

* Pixel centres are at integer ``(x=col, y=row)``. A frame pixel belongs to
  a destination triangle when its centre lies strictly inside, or exactly on
  a *top* or *left* edge (the top-left fill rule), so a pixel on an edge
  shared by two triangles is drawn exactly once. Degenerate triangles draw
  nothing.
* The pixel takes the bilinear, edge-clamped sample of the premultiplied
  texture at its affine pre-image (the destination→source affine of its
  triangle).
* With a colour matrix ``M`` (3, 4): ``c' = M[:, :3] @ c + M[:, 3] * a`` on
  the premultiplied sample ``(c, a)`` (0..255), clamped to ``[0, a]``.
* With a keep mask ``K`` ((h, w) uint8, the texture's size: an occlusion
  mask, 0 = hidden, 255 = drawn): the bilinear, edge-clamped sample ``k`` of
  ``K`` at the same pre-image scales all four channels of the (colour
  corrected) premultiplied sample: ``s' = s · k / 255``.
* Source-over: ``out = s' + dst · (1 − s'_a / 255)`` for all four
  channels, rounded to the nearest integer (an opaque frame stays opaque).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..aam.warp import bilinear


@dataclass
class Layer:
    texture: np.ndarray  # (h, w, 4) uint8, PREMULTIPLIED RGBA, C-contiguous (e.g. a canonical-grid texture)
    src: np.ndarray  # (n, 2) float32 vertex positions in texture pixels (x=col, y=row, pixel centres at integers)
    dst: np.ndarray  # (n, 2) float32 vertex positions in the frame
    triangles: np.ndarray  # (T, 3) int32 vertex indices
    color: np.ndarray | None = None  # (3, 4) float32 affine colour matrix M applied while sampling:
    # on premultiplied (c, a): c' = M[:, :3] @ c + M[:, 3] * a  (c, a in 0..255), clamped to [0, a]
    keep: np.ndarray | None = None  # (h, w) uint8 occlusion keep mask of the texture's size, sampled like
    # the texture (bilinear, edge-clamped, same pre-image); the sample (after M) is scaled by keep / 255

    def __post_init__(self):
        self.texture = np.ascontiguousarray(self.texture, dtype=np.uint8)
        self.src = np.ascontiguousarray(self.src, dtype=np.float32)
        self.dst = np.ascontiguousarray(self.dst, dtype=np.float32)
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.int32)
        if self.color is not None:
            self.color = np.ascontiguousarray(self.color, dtype=np.float32)
        if self.keep is not None:
            k = np.asarray(self.keep)
            if k.dtype != np.uint8:
                raise ValueError(f"layer keep mask must be uint8 (0..255), got {k.dtype}")
            self.keep = np.ascontiguousarray(k)
        check_layer(self)

    @classmethod
    def on_mesh(cls, texture, src, dst, triangles, color=None, keep=None) -> Layer:
        """A layer built without :meth:`__post_init__`'s conversions and checks where they
        cannot fail (the streaming transfer's layers, ~9 a frame): ``src`` and ``triangles``
        a read-only mesh checked together once (:func:`_mesh_checked`), the per-frame arrays
        already of the contract's types and shapes. Anything else goes through the checked
        constructor, so the contract holds either way."""
        if not (
            isinstance(texture, np.ndarray)
            and texture.dtype == np.uint8
            and texture.ndim == 3
            and texture.shape[2] == 4
            and texture.flags.c_contiguous
            and isinstance(dst, np.ndarray)
            and dst.dtype == np.float32
            and dst.flags.c_contiguous
            and dst.shape == np.shape(src)
            and (color is None or (isinstance(color, np.ndarray) and color.dtype == np.float32
                                   and color.shape == (3, 4) and color.flags.c_contiguous))
            and (keep is None or (isinstance(keep, np.ndarray) and keep.dtype == np.uint8
                                  and keep.shape == texture.shape[:2] and keep.flags.c_contiguous))
            and texture.shape[0] >= 1
            and texture.shape[1] >= 1
            and _mesh_checked(src, triangles)
        ):  # fmt: skip
            return cls(texture=texture, src=src, dst=dst, triangles=triangles, color=color, keep=keep)
        layer = object.__new__(cls)
        layer.texture, layer.src, layer.dst, layer.triangles, layer.color, layer.keep = (
            texture, src, dst, triangles, color, keep)  # fmt: skip
        return layer


def check_layer(layer: Layer) -> None:
    """Raise ValueError when a layer breaks the contract (shapes, dtypes, indices)."""
    t = layer.texture
    if t.ndim != 3 or t.shape[2] != 4 or t.shape[0] < 1 or t.shape[1] < 1:
        raise ValueError(f"layer texture must be (h, w, 4) uint8, got {t.shape}")
    n = len(layer.src)
    if layer.src.shape != (n, 2) or layer.dst.shape != (n, 2):
        raise ValueError(f"layer src/dst must both be (n, 2), got {layer.src.shape} and {layer.dst.shape}")
    tri = layer.triangles
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"layer triangles must be (T, 3), got {tri.shape}")
    if tri.size:
        lo, hi = _index_range(tri)
        if lo < 0 or hi >= n:
            raise ValueError("layer triangle index out of range")
    if layer.color is not None and layer.color.shape != (3, 4):
        raise ValueError(f"layer colour matrix must be (3, 4), got {layer.color.shape}")
    if layer.keep is not None and (layer.keep.dtype != np.uint8 or layer.keep.shape != t.shape[:2]):
        k = layer.keep
        raise ValueError(f"layer keep mask must be {t.shape[:2]} uint8 (the texture's size), got {k.shape} {k.dtype}")


def premultiply(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(h, w, 4) uint8 premultiplied RGBA from RGB (0..255, any float/int) and
    alpha (0..1 float, or 0..255 uint8)."""
    a = np.asarray(alpha)
    a = a.astype(np.float64) / 255.0 if a.dtype == np.uint8 else np.clip(a.astype(np.float64), 0.0, 1.0)
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 255.0) * a[..., None]
    out = np.empty(a.shape + (4,), dtype=np.uint8)
    out[..., :3] = np.rint(c)
    out[..., 3] = np.rint(a * 255.0)
    return out


def unpremultiply(rgba: np.ndarray) -> np.ndarray:
    """(…, 3) float64 straight RGB of a premultiplied RGBA image (0 where a = 0)."""
    x = np.asarray(rgba, dtype=np.float64)
    a = x[..., 3:4]
    return np.where(a > 0, x[..., :3] * 255.0 / np.maximum(a, 1e-12), 0.0)


def _edge(p0: np.ndarray, p1: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, bool]:
    """Edge function of the edge p0→p1 at pixel centres, computed from the
    lexicographically smaller endpoint so a shared edge evaluates to exactly
    the negated value in the neighbouring triangle. Returns (values, flipped)."""
    flipped = (p1[0], p1[1]) < (p0[0], p0[1])
    a, b = (p1, p0) if flipped else (p0, p1)
    e = (b[0] - a[0]) * (ys - a[1]) - (b[1] - a[1]) * (xs - a[0])
    return (-e if flipped else e), flipped


def triangle_pixels(tri: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The frame pixels ``(xs, ys)`` (int64) a destination triangle (3, 2)
    covers under the top-left fill rule, clipped to ``shape = (h, w)``."""
    p = np.asarray(tri, dtype=np.float64)
    h, w = int(shape[0]), int(shape[1])
    area2 = (p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[1, 1] - p[0, 1]) * (p[2, 0] - p[0, 0])
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not np.isfinite(area2) or area2 == 0.0:
        return empty
    if area2 < 0:  # orient so that inside means every edge function > 0 (y-down: clockwise on screen)
        p = p[[0, 2, 1]]
    x0, x1 = max(int(np.ceil(p[:, 0].min())), 0), min(int(np.floor(p[:, 0].max())), w - 1)
    y0, y1 = max(int(np.ceil(p[:, 1].min())), 0), min(int(np.floor(p[:, 1].max())), h - 1)
    if x1 < x0 or y1 < y0:
        return empty
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    xs, ys = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    inside = np.ones(len(xs), dtype=bool)
    for k in range(3):
        a, b = p[k], p[(k + 1) % 3]
        e, _ = _edge(a, b, xs, ys)
        d = b - a
        # top edge: horizontal with the triangle below it (d.x > 0 in this orientation); left edge: going up
        top_left = (d[1] == 0 and d[0] > 0) or d[1] < 0
        inside &= (e > 0) | ((e == 0) & top_left)
    return xs[inside].astype(np.int64), ys[inside].astype(np.int64)


def _dst_to_src(dst_tri: np.ndarray, src_tri: np.ndarray) -> np.ndarray:
    """The 2×3 affine mapping destination points onto source points."""
    a = np.vstack([np.asarray(dst_tri, dtype=np.float64).T, np.ones(3)])
    return np.asarray(src_tri, dtype=np.float64).T @ np.linalg.inv(a)


def apply_colour_premultiplied(samples: np.ndarray, color: np.ndarray | None) -> np.ndarray:
    """Apply a (3, 4) colour matrix to premultiplied float samples (N, 4) in
    0..255: ``c' = M[:, :3] c + M[:, 3] a``, clamped to ``[0, a]``."""
    if color is None:
        return samples
    m = np.asarray(color, dtype=np.float64)
    c, a = samples[:, :3], samples[:, 3:4]
    out = np.empty_like(samples)
    out[:, :3] = np.clip(c @ m[:, :3].T + a * m[:, 3], 0.0, a)
    out[:, 3:4] = a
    return out


def composite_reference(frame: np.ndarray, layers: list[Layer]) -> None:
    """Draw ``layers`` in order into ``frame`` ((H, W, 4) uint8 RGBA, in place)."""
    if frame.ndim != 3 or frame.shape[2] != 4 or frame.dtype != np.uint8:
        raise ValueError(f"frame must be (H, W, 4) uint8, got {frame.shape} {frame.dtype}")
    h, w = frame.shape[:2]
    for layer in layers:
        check_layer(layer)
        tex = layer.texture
        src = layer.src.astype(np.float64)
        dst = layer.dst.astype(np.float64)
        for tri in layer.triangles:
            dt = dst[tri]
            xs, ys = triangle_pixels(dt, (h, w))
            if len(xs) == 0:
                continue
            aff = _dst_to_src(dt, src[tri])
            pre = np.stack([xs, ys, np.ones_like(xs)], axis=0).astype(np.float64)
            uv = (aff @ pre).T
            s = apply_colour_premultiplied(bilinear(tex, uv), layer.color)
            if layer.keep is not None:
                s = s * (bilinear(layer.keep, uv) / 255.0)[:, None]
            d = frame[ys, xs].astype(np.float64)
            out = s + d * (1.0 - s[:, 3:4] / 255.0)
            frame[ys, xs] = np.clip(np.rint(out), 0, 255).astype(np.uint8)


def remembered(cache: dict, arrays: tuple, make, limit: int = 64):
    """``make()`` for ``arrays`` remembered by their identities, where every one of them is
    read-only and owns its data (nothing can change it: the meshes every frame's layers share);
    ``None`` (nothing made) otherwise. ``cache`` is the caller's dict, cleared past ``limit``."""
    if not all(isinstance(a, np.ndarray) and not a.flags.writeable and a.base is None for a in arrays):
        return None
    key = tuple(id(a) for a in arrays)
    hit = cache.get(key)
    if hit is not None and all(x is a for x, a in zip(hit[0], arrays)):
        return hit[1]
    if len(cache) > limit:
        cache.clear()
    value = make()
    cache[key] = (arrays, value)
    return value


_RANGES: dict = {}


def _index_range(tri: np.ndarray) -> tuple[int, int]:
    """``(tri.min(), tri.max())``, remembered for the read-only meshes every frame's layers share
    (the canonical grid's, the band's, the quad): two reductions less per layer and frame. A
    writeable array or a view is looked at every time (it could change)."""
    hit = remembered(_RANGES, (tri,), lambda: (int(tri.min()), int(tri.max())))
    return (int(tri.min()), int(tri.max())) if hit is None else hit


_MESHES: dict = {}


def _mesh_checked(src, triangles) -> bool:
    """Whether ``src`` ((n, 2) float32) and ``triangles`` ((T, 3) int32, indices in 0..n) are a
    valid, read-only mesh (arrays owning their data, C-contiguous), remembered per pair."""

    def check() -> bool:
        if not (src.flags.c_contiguous and triangles.flags.c_contiguous):
            return False
        if src.dtype != np.float32 or src.ndim != 2 or src.shape[1] != 2:
            return False
        if triangles.dtype != np.int32 or triangles.ndim != 2 or triangles.shape[1] != 3:
            return False
        return not triangles.size or (int(triangles.min()) >= 0 and int(triangles.max()) < len(src))

    return bool(remembered(_MESHES, (src, triangles), check))
