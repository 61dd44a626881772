"""Piecewise-affine warps on a triangle mesh (numpy), shared by every stage.

Conventions: an image is indexed ``image[row, col]``; the pixel at
``(row r, col c)`` has its centre at ``(x, y) = (c, r)``, the convention of
0-based ``.pts`` coordinates and of OpenCV. Bilinear sampling clamps to the
edge.

A *rasterised frame* lists the pixels covered by a mesh drawn at some shape:
for each covered pixel its flat index, the triangle it falls in, and its
barycentric coordinates. The warped position of every such pixel under a new
shape ``s`` is ``Σ_v bary_v · s[tri_v]``: linear in ``s`` (DESIGN §4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Raster:
    """Pixels of a mesh drawn at ``points`` on a ``shape = (h, w)`` grid."""

    shape: tuple[int, int]
    pixel_index: np.ndarray  # (P,) int64 flat index into h*w, ascending
    tri: np.ndarray  # (P,) int32 triangle of each pixel
    bary: np.ndarray  # (P, 3) float64 barycentric coordinates

    @property
    def n_pixels(self) -> int:
        return int(self.pixel_index.shape[0])

    def xy(self) -> np.ndarray:
        """(P, 2) pixel centres ``(x, y)``."""
        w = self.shape[1]
        return np.stack([self.pixel_index % w, self.pixel_index // w], axis=1).astype(np.float64)

    def mask(self) -> np.ndarray:
        m = np.zeros(self.shape[0] * self.shape[1], dtype=bool)
        m[self.pixel_index] = True
        return m.reshape(self.shape)

    def positions(self, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """(P, 2) positions of the raster's pixels when the mesh moves to ``points``."""
        corners = np.asarray(points, dtype=np.float64)[triangles[self.tri]]  # (P, 3, 2)
        return np.einsum("pk,pkd->pd", self.bary, corners)

    def to_image(self, values: np.ndarray, fill=0.0) -> np.ndarray:
        """Scatter per-pixel ``values`` ((P,) or (P, C)) back into an image."""
        values = np.asarray(values)
        h, w = self.shape
        out = np.full((h * w,) + values.shape[1:], fill, dtype=values.dtype)
        out[self.pixel_index] = values
        return out.reshape((h, w) + values.shape[1:])


def barycentric_matrix(tri_pts: np.ndarray) -> np.ndarray:
    """The 3x3 matrix M with ``bary = M @ [x, y, 1]`` for one triangle (3, 2)."""
    a = np.vstack([tri_pts.T, np.ones(3)])  # rows x, y, 1; columns vertices
    return np.linalg.inv(a)


def rasterize(points: np.ndarray, triangles: np.ndarray, shape: tuple[int, int], eps: float = 1e-9) -> Raster:
    """Rasterise the mesh ``(points, triangles)`` onto a grid of ``shape``.

    A pixel belongs to the first triangle (in index order) whose closed area
    contains its centre; degenerate triangles cover nothing.
    """
    pts = np.asarray(points, dtype=np.float64)
    h, w = int(shape[0]), int(shape[1])
    owner = np.full(h * w, -1, dtype=np.int32)
    bary = np.zeros((h * w, 3), dtype=np.float64)
    for t, (i, j, k) in enumerate(np.asarray(triangles)):
        tp = pts[[i, j, k]]
        area2 = (tp[1, 0] - tp[0, 0]) * (tp[2, 1] - tp[0, 1]) - (tp[1, 1] - tp[0, 1]) * (tp[2, 0] - tp[0, 0])
        if abs(area2) < 1e-12:
            continue
        x0, y0 = max(int(np.floor(tp[:, 0].min())), 0), max(int(np.floor(tp[:, 1].min())), 0)
        x1, y1 = min(int(np.ceil(tp[:, 0].max())), w - 1), min(int(np.ceil(tp[:, 1].max())), h - 1)
        if x1 < x0 or y1 < y0:
            continue
        ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
        xs, ys = xs.ravel(), ys.ravel()
        m = barycentric_matrix(tp)
        b = (m @ np.vstack([xs, ys, np.ones_like(xs)])).T  # (n, 3)
        inside = np.all(b >= -eps, axis=1)
        flat = ys[inside] * w + xs[inside]
        free = owner[flat] < 0
        flat = flat[free]
        owner[flat] = t
        bary[flat] = np.clip(b[inside][free], 0.0, 1.0)
    idx = np.nonzero(owner >= 0)[0]
    b = bary[idx]
    b /= b.sum(axis=1, keepdims=True)
    return Raster(shape=(h, w), pixel_index=idx.astype(np.int64), tri=owner[idx].astype(np.int32), bary=b)


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Sample ``image`` ((H, W) or (H, W, C)) at float positions ``xy`` (N, 2).

    Edge-clamped bilinear interpolation, computed in float64.
    """
    img = np.asarray(image)
    h, w = img.shape[:2]
    x = np.clip(xy[:, 0], 0.0, w - 1.0)
    y = np.clip(xy[:, 1], 0.0, h - 1.0)
    x0 = np.minimum(x.astype(np.int64), w - 2) if w > 1 else np.zeros_like(x, dtype=np.int64)
    y0 = np.minimum(y.astype(np.int64), h - 2) if h > 1 else np.zeros_like(y, dtype=np.int64)
    fx = x - x0
    fy = y - y0
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    v00 = img[y0, x0].astype(np.float64)
    v01 = img[y0, x1].astype(np.float64)
    v10 = img[y1, x0].astype(np.float64)
    v11 = img[y1, x1].astype(np.float64)
    top = v00 + (v01 - v00) * fx
    bot = v10 + (v11 - v10) * fx
    return top + (bot - top) * fy


def sample(image: np.ndarray, points: np.ndarray, triangles: np.ndarray, raster: Raster) -> np.ndarray:
    """Backward warp: the values of ``image`` under the mesh at ``points``,
    one per raster pixel (the AAM's ``I(W(x; p))``)."""
    return bilinear(image, raster.positions(points, triangles))


def warp_to_frame(
    texture: np.ndarray,
    texture_points: np.ndarray,
    frame_points: np.ndarray,
    triangles: np.ndarray,
    frame_shape: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Forward warp: draw ``texture`` (mesh at ``texture_points``) into a frame
    of ``frame_shape`` with the mesh at ``frame_points``.

    Returns ``(image, mask)``: the warped values (zeros outside) and the
    covered pixels. Each frame pixel inside the mesh takes the bilinear
    texture value at its barycentric pre-image.
    """
    r = rasterize(frame_points, triangles, frame_shape)
    vals = bilinear(texture, r.positions(texture_points, triangles))
    return r.to_image(vals), r.mask()
