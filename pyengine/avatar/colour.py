"""Colour correction (paper Eq. 16) and the blending masks (Eq. 17).

Stage "colour/blend" of DESIGN §1, §6.

Colour matrices
---------------
Every colour transform here is a ``(3, 4)`` float32 matrix ``M`` acting on
*normalised* colours (0..1): ``x' = M[:, :3] @ x + M[:, 3]``. On 0..255
colours that reads ``x' = M[:, :3] @ x + 255 * M[:, 3]`` (:func:`apply`), and on
premultiplied 0..255 pixels ``(c, a)`` it is exactly the compositor's rule
``c' = M[:, :3] @ c + M[:, 3] * a`` (``render.Layer.color``), so a matrix from
this module goes into a layer unchanged.

Distributions (:class:`ColourDistribution`) are kept in 0..255 units.

Masks
-----
On the canonical template grid (``landmarks.canonical_template()``):
``W_c`` is the :data:`BLEND_KSIZE` ² Gaussian (the paper's 7×7 at its
face size, scaled to the template's) of the binary mask of all inner components,
normalised to [0, 1] and kept inside the components' own coverage;
``W_b = 1 − W_c``; the ramp is where a component meets the bare face (not
at the openings, nor at the silhouette, where the component fades with the
face instead, over the face layer's own feather :data:`FACE_FEATHER`).
Carried as the component layers' (premultiplied) alpha
over an opaque bare face, source-over compositing *is* Eq. 17. The bare face
layer's alpha is a feathered silhouette (:func:`silhouette_alpha`).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from ..aam.landmarks import INNER_COMPONENTS, canonical_template
from ..aam.warp import rasterize
from ..errors import ColourReferenceError, InputFileError
from ..native import native_function
from ..options import COLOR_METHODS

METHODS = COLOR_METHODS  # one list of the colour methods: pyengine.options


# --------------------------------------------------------------------------
# Distributions


@dataclass(frozen=True)
class ColourDistribution:
    """A normal colour distribution N(mean, cov) in RGB, 0..255 units."""

    mean: np.ndarray  # (3,)
    cov: np.ndarray  # (3, 3) symmetric positive semi-definite

    def to_json(self) -> str:
        return json.dumps({"mean": [float(v) for v in self.mean], "cov": np.asarray(self.cov).tolist()})


def distribution(pixels: np.ndarray, weights: np.ndarray | None = None) -> ColourDistribution:
    """Mean and covariance of ``pixels`` ((N, 3) RGB 0..255), optionally weighted."""
    x = np.asarray(pixels, dtype=np.float64).reshape(-1, 3)
    if weights is None:
        w = np.ones(len(x))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        keep = w > 0
        x, w = x[keep], w[keep]
    if len(x) < 2 or w.sum() <= 0:
        raise ValueError("a colour distribution needs at least two pixels")
    w = w / w.sum()
    mu = w @ x
    d = x - mu
    cov = (d * w[:, None]).T @ d
    return ColourDistribution(mean=mu, cov=0.5 * (cov + cov.T))


def robust_distribution(
    pixels: np.ndarray, weights: np.ndarray | None = None, cutoff: float = 6.25, iters: int = 4
) -> ColourDistribution:
    """The dominant colour mode of ``pixels``: mean and covariance re-estimated
    (``iters`` times) over the pixels within Mahalanobis distance² ``cutoff``
    (6.25 ≈ the 90 % quantile of χ²₃) of the previous estimate.

    A component is mostly skin with a few strong features (brows, lashes,
    nostrils, lip lines); plain statistics let those shift the mean and
    inflate the spread, so Eq. 16 would tint the component's skin away from
    the face's. Falls back to the plain estimate when too few pixels remain.

    :func:`robust_distributions` computes several at once.
    """
    return robust_distributions([(pixels, weights)], cutoff=cutoff, iters=iters)[0]


def robust_distributions(groups, cutoff: float = 6.25, iters: int = 4) -> list[ColourDistribution]:
    """:func:`robust_distribution` of each ``(pixels, weights or None)`` in
    ``groups``, computed together (one pass over all pixels per round).

    Each round's moments are ``Σ w [x, 1][x, 1]ᵀ`` (a 4×4 product per group)
    and the distance² is ``|L⁻¹ (x − μ)|²`` for the Cholesky factor ``L`` of
    the guarded covariance: equal to :func:`distribution` on the kept pixels
    up to rounding, without copying them.
    """
    xs, ws = [], []
    for pixels, weights in groups:
        x = np.asarray(pixels)
        if x.ndim != 2 or x.shape[1] != 3:
            x = x.reshape(-1, 3)
        w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
        pos = w > 0
        if not pos.all():  # pixels of weight 0 never count
            x, w = x[pos], w[pos]
        if len(x) < 2 or w.sum() <= 0:
            raise ValueError("a colour distribution needs at least two pixels")
        xs.append(x)
        ws.append(w)
    n_groups = len(xs)
    if n_groups == 0:
        return []
    sizes = np.array([len(x) for x in xs])
    ends = np.cumsum(sizes)
    segs = [slice(int(e - n), int(e)) for e, n in zip(ends, sizes)]
    xt = np.empty((4, int(ends[-1])))  # rows r, g, b, 1
    for x, sl in zip(xs, segs):
        xt[:3, sl] = x.T
    xt[3] = 1.0
    w_all = np.concatenate(ws)
    mom = np.stack([(xt[:, sl] * w_all[sl]) @ xt[:, sl].T for sl in segs])  # (G, 4, 4)
    need = np.maximum(10, 0.2 * sizes)
    active = np.ones(n_groups, dtype=bool)
    z = np.empty((3, xt.shape[1]))
    white = np.empty((n_groups, 3, 4))
    mu, cov = _from_moments(mom)
    for _ in range(iters):
        tr = np.trace(cov, axis1=1, axis2=2)
        guarded = cov + np.eye(3) * np.maximum(1e-6, 1e-6 * tr)[:, None, None]
        li = np.linalg.inv(np.linalg.cholesky(guarded))
        white[:, :, :3] = li
        white[:, :, 3] = -np.einsum("gij,gj->gi", li, mu)
        for g in np.flatnonzero(active):
            np.matmul(white[g], xt[:, segs[g]], out=z[:, segs[g]])
        np.square(z, out=z)
        keep = z.sum(axis=0) <= cutoff
        counts = np.add.reduceat(keep, ends - sizes)
        active &= counts >= need
        if not active.any():
            break
        wk = w_all * keep
        for g in np.flatnonzero(active):
            sl = segs[g]
            mom[g] = (xt[:, sl] * wk[sl]) @ xt[:, sl].T
        mu_new, cov_new = _from_moments(mom)
        mu[active], cov[active] = mu_new[active], cov_new[active]
    return [ColourDistribution(mean=m, cov=c) for m, c in zip(mu, cov)]


def median_distribution(pixels: np.ndarray) -> ColourDistribution:
    """The per-channel median of ``pixels`` ((N, 3), 0..255) as a
    distribution with no spread: a robust centre, all a change of light
    (:func:`gain_matrix`) needs."""
    x = np.asarray(pixels).reshape(-1, 3)
    if len(x) < 1:
        raise ValueError("a colour median needs at least one pixel")
    return ColourDistribution(mean=np.median(x, axis=0).astype(np.float64), cov=np.zeros((3, 3)))


def _from_moments(mom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Means (G, 3) and covariances (G, 3, 3) from moments ``Σ w [x, 1][x, 1]ᵀ`` (G, 4, 4)."""
    s0 = mom[:, 3, 3]
    mu = mom[:, :3, 3] / s0[:, None]
    cov = mom[:, :3, :3] / s0[:, None, None] - mu[:, :, None] * mu[:, None, :]
    return mu, 0.5 * (cov + cov.transpose(0, 2, 1))


def load_reference_json(path) -> ColourDistribution:
    """Read ``{"mean": [r, g, b], "cov": [[...], [...], [...]]}`` (0..255 units;
    ``"covariance"`` is accepted for ``"cov"``)."""
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except FileNotFoundError:
        raise InputFileError("no such file", path) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ColourReferenceError(f"not a JSON colour distribution: {e}", path) from None
    if not isinstance(d, dict) or "mean" not in d or not ({"cov", "covariance"} & set(d)):
        raise ColourReferenceError('expected {"mean": [r, g, b], "cov": [[3x3]]}', path)
    try:
        mu = np.asarray(d["mean"], dtype=np.float64)
        cov = np.asarray(d.get("cov", d.get("covariance")), dtype=np.float64)
    except (TypeError, ValueError):
        raise ColourReferenceError("mean/cov must be numbers", path) from None
    if mu.shape != (3,) or cov.shape != (3, 3) or not (np.all(np.isfinite(mu)) and np.all(np.isfinite(cov))):
        raise ColourReferenceError("mean must be 3 finite numbers and cov a finite 3x3 matrix", path)
    if not np.allclose(cov, cov.T, atol=1e-6 * max(1.0, np.abs(cov).max())):
        raise ColourReferenceError("cov is not symmetric", path)
    if np.linalg.eigvalsh(cov).min() < -1e-6 * max(1.0, np.abs(cov).max()):
        raise ColourReferenceError("cov is not positive semi-definite", path)
    return ColourDistribution(mean=mu, cov=0.5 * (cov + cov.T))


def load_reference_image(path) -> ColourDistribution:
    """The colour distribution of a sample image (e.g. a skin patch). Pixels
    with zero alpha (RGBA PNGs) are ignored."""
    if not os.path.exists(path):
        raise InputFileError("no such file", path)
    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ColourReferenceError("not an image OpenCV can read", path)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        keep = img[..., 3].reshape(-1) > 0
        rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB).reshape(-1, 3)[keep]
    else:
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).reshape(-1, 3)
    if len(rgb) < 2:
        raise ColourReferenceError("the image has no opaque pixels", path)
    return distribution(rgb)


def load_reference(spec) -> ColourDistribution:
    """A user-given reference: a ``.json`` distribution or a sample image."""
    p = os.fspath(spec)
    if p.lower().endswith(".json"):
        return load_reference_json(p)
    return load_reference_image(p)


# --------------------------------------------------------------------------
# Eq. 16 and the Monge–Kantorovich map


def _guard(lam: np.ndarray, floor: float, rel: float) -> np.ndarray:
    """Guard eigenvalues: never below ``floor`` (0..255 units²) nor ``rel`` of the largest."""
    lam = np.asarray(lam, dtype=np.float64)
    return np.maximum(lam, max(floor, rel * float(lam.max(initial=0.0))))


def sorted_eig(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenpairs of a symmetric 3×3 matrix, eigenvalues descending, each
    eigenvector (column) with its largest-magnitude entry positive."""
    lam, e = np.linalg.eigh(0.5 * (cov + np.asarray(cov).T))
    order = np.argsort(lam)[::-1]
    lam, e = lam[order], e[:, order]
    k = np.argmax(np.abs(e), axis=0)
    e = e * np.sign(e[k, np.arange(3)])
    return lam, e


def _blocks(lam: np.ndarray, tol: float) -> list[list[int]]:
    """Groups of consecutive (descending) eigenvalues whose ratio is within
    ``tol``: their eigenvectors are not determined individually (a sampling
    perturbation of a few % rotates them freely inside their span)."""
    groups = [[0]]
    for k in range(1, len(lam)):
        if (lam[k - 1] - lam[k]) <= tol * max(float(lam[k - 1]), 1e-12):
            groups[-1].append(k)
        else:
            groups.append([k])
    return groups


def _polar(a: np.ndarray) -> np.ndarray:
    """The orthonormal factor of ``a`` (closest matrix with orthonormal columns)."""
    u, _, vt = np.linalg.svd(a, full_matrices=False)
    return u @ vt


def _align_block(e_move: np.ndarray, e_fixed: np.ndarray, block: list[int]) -> None:
    """Within a degenerate block of ``e_move``, pick the basis of its span that
    is closest to ``e_fixed``'s columns (in place)."""
    if len(block) < 2:
        return
    b = e_move[:, block]
    proj = b @ (b.T @ e_fixed[:, block])  # the fixed vectors projected on the block's span
    if np.linalg.matrix_rank(proj, tol=1e-9) < len(block):
        return
    e_move[:, block] = _polar(proj)


def pca_matrix(
    src: ColourDistribution,
    ref: ColourDistribution,
    floor: float = 0.25,
    rel: float = 1e-4,
    degenerate_tol: float = 0.15,
    max_gain: float | None = 3.0,
) -> np.ndarray:
    """Eq. 16: ``T = T_Tj · T_Rj · T_S · T_Ri · T_Ti`` as a (3, 4) colour matrix.

    ``x' = μ_j + E_j Λ_j^½ Λ_i^−½ E_iᵀ (x − μ_i)``. Eigenpairs are sorted by
    eigenvalue (descending) in both distributions; consecutive eigenvalues
    within ``degenerate_tol`` (relative) form a block whose basis is chosen to
    match the other distribution's (an eigenbasis of a near-degenerate block
    is arbitrary: a small perturbation would otherwise rotate colours into
    other channels; the price is that inside such a block the output
    covariance matches the reference only up to the block's eigenvalue gap);
    each reference eigenvector's sign is then fixed so that
    ``e_k(j) · e_k(i) > 0``; eigenvalues are guarded (``floor`` in 0..255
    units², ``rel`` of the largest) and the gain along each axis is kept
    within ``[1/max_gain, max_gain]`` (None: unbounded), so a flat component
    is not blown up into clipped, saturated colours.
    """
    lam_i, e_i = sorted_eig(src.cov)
    lam_j, e_j = sorted_eig(ref.cov)
    for blk in _blocks(lam_j, degenerate_tol):
        _align_block(e_j, e_i, blk)
    for blk in _blocks(lam_i, degenerate_tol):
        _align_block(e_i, e_j, blk)
    signs = np.sign(np.sum(e_j * e_i, axis=0))
    signs[signs == 0] = 1.0
    e_j = e_j * signs
    li, lj = _guard(lam_i, floor, rel), _guard(lam_j, floor, rel)
    gain = np.sqrt(lj / li)
    if max_gain is not None:
        gain = np.clip(gain, 1.0 / max_gain, max_gain)
    a = e_j @ np.diag(gain) @ e_i.T
    return _affine(a, src.mean, ref.mean)


def _sqrtm(cov: np.ndarray, floor: float, rel: float, inverse: bool = False) -> np.ndarray:
    lam, e = np.linalg.eigh(0.5 * (cov + cov.T))
    lam = _guard(lam, floor, rel)
    s = 1.0 / np.sqrt(lam) if inverse else np.sqrt(lam)
    return (e * s) @ e.T


def mk_matrix(
    src: ColourDistribution,
    ref: ColourDistribution,
    floor: float = 0.25,
    rel: float = 1e-4,
    max_gain: float | None = 3.0,
) -> np.ndarray:
    """The Monge–Kantorovich linear map (optimal transport between normals):
    ``T = Σ_i^−½ (Σ_i^½ Σ_j Σ_i^½)^½ Σ_i^−½``, ``x' = μ_j + T (x − μ_i)``.
    Symmetric positive definite, so it has no axis or sign ambiguity; its
    eigenvalues (gains) are kept within ``[1/max_gain, max_gain]``."""
    si = _sqrtm(src.cov, floor, rel)
    si_inv = _sqrtm(src.cov, floor, rel, inverse=True)
    mid = _sqrtm(si @ ref.cov @ si, 0.0, 0.0)
    a = si_inv @ mid @ si_inv
    a = 0.5 * (a + a.T)
    if max_gain is not None:
        lam, e = np.linalg.eigh(a)
        a = (e * np.clip(lam, 1.0 / max_gain, max_gain)) @ e.T
    return _affine(a, src.mean, ref.mean)


def _affine(a: np.ndarray, mu_i: np.ndarray, mu_j: np.ndarray) -> np.ndarray:
    """(3, 4) matrix of ``x' = μ_j + A (x − μ_i)`` on normalised (0..1) colours."""
    m = np.zeros((3, 4), dtype=np.float64)
    m[:, :3] = a
    m[:, 3] = (np.asarray(mu_j) - a @ np.asarray(mu_i)) / 255.0
    return m.astype(np.float32)


#: Rec. 709 luma weights: the luminance of a colour (the light's strength)
LUMA = np.array([0.2126, 0.7152, 0.0722])
#: how far (a factor) a channel's gain may leave the luminance gain in :func:`gain_matrix`
WHITE_BAND = 1.12


def unbounded_gains(src: ColourDistribution, ref: ColourDistribution) -> np.ndarray:
    """The per-channel von Kries gains ``μ_j,k / μ_i,k`` that map ``src``'s mean onto ``ref``'s."""
    return np.asarray(ref.mean, dtype=np.float64) / np.maximum(np.asarray(src.mean, dtype=np.float64), 1.0)


def light_gains(
    src: ColourDistribution, ref: ColourDistribution, band: float | None = WHITE_BAND, max_gain: float = 3.0
) -> np.ndarray:
    """The per-channel gains of a change of light from ``src``'s mean to ``ref``'s:
    the luminance gain ``L = Y(μ_j) / Y(μ_i)`` (Rec. 709 luma, within
    ``[1/max_gain, max_gain]``) times a white-balance shift ``w_k = ln(g_k / L)``
    of the unbounded gains ``g`` (:func:`unbounded_gains`), its direction kept
    and its size ``m = max_k |w_k|`` bounded: ``g'_k = L · exp(s w_k)`` with
    ``s = 1`` while ``m <= b = ln(band)`` and ``s = (b / m)²`` beyond, so the
    kept size ``b² / m`` never leaves the band and falls the further the two
    colours are apart.

    Two skins under different lights differ by a small shift (within the
    band the gains are the unbounded ones: the avatar's skin goes to the
    person's); a stylised avatar (a green ogre on a person) differs by a
    large one, which is its own colour, not the light: it keeps its hue,
    takes the light's strength and little of the tint, and its small
    channels' texture noise is not amplified. ``band=None``: unbounded."""
    g = unbounded_gains(src, ref)
    if band is None:
        return np.clip(g, 1.0 / max_gain, max_gain)
    if band < 1.0:
        raise ValueError(f"the white-balance band is a factor >= 1, got {band}")
    y_src, y_ref = (float(LUMA @ np.asarray(d.mean, dtype=np.float64)) for d in (src, ref))
    lum = min(max(y_ref / max(y_src, 1.0), 1.0 / max_gain), max_gain)
    w = np.log(np.maximum(g, 1e-6) / lum)
    big, b = float(np.abs(w).max()), float(np.log(band))
    s = 1.0 if big <= b else (b / big) ** 2
    return lum * np.exp(s * w)


def gain_matrix(
    src: ColourDistribution, ref: ColourDistribution, max_gain: float = 3.0, band: float | None = WHITE_BAND
) -> np.ndarray:
    """A change of light: ``x'_k = g_k x_k`` per channel (von Kries) with the
    gains of :func:`light_gains` (luminance gain times a bounded white-balance
    shift). Maps the mean of ``src`` onto ``ref``'s where the two differ by
    light (no bound reached) and keeps the texture's own contrast and
    saturation, which a full covariance match would stretch when ``src`` is
    nearly grey."""
    m = np.zeros((3, 4), dtype=np.float32)
    m[:, :3] = np.diag(light_gains(src, ref, band=band, max_gain=max_gain))
    return m


#: The most a change of light may stretch the avatar's own contrast (:func:`light_matrix`): 1 —
#: never. A brighter scene moves the avatar's level up without amplifying its features.
MAX_LIGHT_SLOPE = 1.0


def light_matrix(
    src: ColourDistribution,
    ref: ColourDistribution,
    max_gain: float = 3.0,
    band: float | None = WHITE_BAND,
    max_slope: float | None = MAX_LIGHT_SLOPE,
) -> np.ndarray:
    """A change of light that never stretches the avatar's own contrast: per channel
    ``x'_k = g_k μ_i,k + s_k (x_k − μ_i,k)`` with the gains ``g`` of :func:`light_gains`
    (``src``'s centre ``μ_i`` goes where :func:`gain_matrix` takes it) and the slope
    ``s_k = min(g_k, max_slope)``. Where the person's light is darker than the avatar's
    (``g_k <= max_slope``) this is :func:`gain_matrix` exactly; where it is brighter the
    level rises by the same amount but the differences around the centre (lips, brows,
    stubble against the skin) keep their own size instead of growing with the gain: a
    plain gain of 1.2 on a darker avatar's skin raised its lip-to-skin ΔE by ~1/5 above its
    own, more than the person's own face shows (DESIGN §6). ``max_slope=None``: the plain
    gains (:func:`gain_matrix`)."""
    g = light_gains(src, ref, band=band, max_gain=max_gain)
    s = g if max_slope is None else np.minimum(g, float(max_slope))
    mu = np.asarray(src.mean, dtype=np.float64)
    m = np.zeros((3, 4), dtype=np.float64)
    m[:, :3] = np.diag(s)
    m[:, 3] = (g - s) * mu / 255.0
    return m.astype(np.float32)


def identity_matrix() -> np.ndarray:
    m = np.zeros((3, 4), dtype=np.float32)
    m[:, :3] = np.eye(3)
    return m


_NATIVE_PCA = native_function("pca_matrix")  # Eq. 16 in Rust, or None without the native module


def pca_matrix_native(src: ColourDistribution, ref: ColourDistribution, max_gain: float | None = 3.0):
    """:func:`pca_matrix` (its default guards and block tolerance) in Rust
    (``engine_rs/src/colour_matrix.rs``: a 3×3 Jacobi eigen-decomposition, the same
    sorting, sign, block-alignment and guard rules), one call instead of ~60 small
    numpy ones; None without the native module. Held to :func:`pca_matrix` by
    ``tests/test_native_colour_matrix.py``."""
    if _NATIVE_PCA is None:
        return None
    p = np.empty(24)
    p[0:3], p[3:12], p[12:15], p[15:24] = src.mean, np.ravel(src.cov), ref.mean, np.ravel(ref.cov)
    return _NATIVE_PCA(p, max_gain=max_gain)


def correction_matrix(
    src: ColourDistribution,
    ref: ColourDistribution,
    method: str = "pca",
    max_gain: float | None = 3.0,
    native: bool = False,
) -> np.ndarray | None:
    """The (3, 4) matrix for ``method`` (``none`` → None, ``pca`` = Eq. 16, ``mk``).
    ``native``: ``pca`` in Rust where the native module has it (:func:`pca_matrix_native`)."""
    if method == "none":
        return None
    if method == "pca":
        m = pca_matrix_native(src, ref, max_gain=max_gain) if native else None
        return pca_matrix(src, ref, max_gain=max_gain) if m is None else m
    if method == "mk":
        return mk_matrix(src, ref, max_gain=max_gain)
    raise ValueError(f"unknown colour method {method!r}; choose one of {', '.join(METHODS)}")


def compose(outer: np.ndarray | None, inner: np.ndarray | None) -> np.ndarray | None:
    """The (3, 4) matrix of ``outer ∘ inner`` (``inner`` applied first); None is the identity."""
    if outer is None or inner is None:
        return inner if outer is None else outer
    a, b = np.asarray(outer, dtype=np.float64), np.asarray(inner, dtype=np.float64)
    m = np.empty((3, 4))
    m[:, :3] = a[:, :3] @ b[:, :3]
    m[:, 3] = a[:, :3] @ b[:, 3] + a[:, 3]
    return m.astype(np.float32)


class ColourFilter:
    """An adaptive exponential filter of colour distributions in time, one
    state per key (DESIGN §6): ``μ ← μ + a (m − μ)``, ``Σ ← Σ + a (C − Σ)``
    with ``a = 1 − smoothing · exp(−(|m − μ| / snap)²)``.

    A still scene's statistics wander by a grey level or two from frame to
    frame (the fit moves, the expression changes what the masks cover); that
    is averaged away (``smoothing`` 0.6: the frame-to-frame jitter of a
    stationary noise drops to ~½). A real change of light or a cut moves the
    mean by far more than ``snap`` (0..255 units) and is followed at once,
    so the filter never lags behind the scene. ``smoothing=0`` turns it off.
    """

    def __init__(self, smoothing: float = 0.6, snap: float = 8.0):
        if not 0.0 <= smoothing < 1.0 or snap <= 0:
            raise ValueError(f"smoothing must be in [0, 1) and snap > 0, got {smoothing!r}, {snap!r}")
        self.smoothing = float(smoothing)
        self.snap = float(snap)
        self._state: dict = {}

    def reset(self) -> None:
        """Forget every state (the next frame is taken as it is)."""
        self._state.clear()

    def __call__(self, key, d: ColourDistribution) -> ColourDistribution:
        prev = self._state.get(key)
        if prev is None or self.smoothing == 0.0:
            out = d
        else:
            diff = np.asarray(d.mean, dtype=np.float64) - prev.mean
            step = math.sqrt(float(diff @ diff))  # |m − μ| (np.linalg.norm's sum, without its overhead)
            a = 1.0 - self.smoothing * math.exp(-((step / self.snap) ** 2))
            out = ColourDistribution(mean=prev.mean + a * diff, cov=prev.cov + a * (d.cov - prev.cov))
        self._state[key] = out
        return out


def apply(matrix: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Apply a (3, 4) colour matrix to RGB values in 0..255 (any leading shape)."""
    m = np.asarray(matrix, dtype=np.float64)
    x = np.asarray(rgb, dtype=np.float64)
    return x @ m[:, :3].T + 255.0 * m[:, 3]


# --------------------------------------------------------------------------
# Eq. 17 masks and the silhouette, on the canonical grid


def coverage(triangles: np.ndarray, points: np.ndarray | None = None, shape: tuple[int, int] | None = None):
    """Boolean mask of the pixels covered by ``triangles`` on the canonical grid."""
    t = canonical_template()
    pts = t.points if points is None else points
    return rasterize(pts, triangles, shape or t.grid_shape).mask()


@dataclass(frozen=True)
class Masks:
    """Precomputed blending masks on the canonical grid (float32 in [0, 1])."""

    w_c: np.ndarray  # (h, w) Eq. 17 weight of the inner components
    w_b: np.ndarray  # (h, w) 1 − w_c
    silhouette: np.ndarray  # (h, w) feathered alpha of the bare face layer
    components: dict[str, np.ndarray]  # bool coverage of each inner component
    holes: np.ndarray  # bool coverage of the missing-texture polygons
    skin: np.ndarray  # bool: bare-face pixels away from the components
    skin_rings: dict[str, np.ndarray]  # component -> bool: the bare-face skin around it (the default reference)
    borders: dict[str, np.ndarray]  # component -> bool: its pixels near the bare face (its statistics for Eq. 16)


def blend_weights(component_mask: np.ndarray, ksize: int = 7, inset: int | None = None) -> np.ndarray:
    """``W_c``: a ``ksize``×``ksize`` Gaussian of the binary mask, normalised
    to [0, 1], kept inside the mask.

    ``inset`` (default ``ksize // 2``) erodes the mask before blurring so the
    ramp ends at the coverage edge (W_c → 0 there) instead of stepping from
    ½ to 0 where the component's texture stops; ``inset=0`` is the paper's
    literal recipe.
    """
    m = np.asarray(component_mask, dtype=bool)
    inset = ksize // 2 if inset is None else int(inset)
    src = m.astype(np.uint8)
    if inset > 0:
        src = cv2.erode(src, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * inset + 1, 2 * inset + 1)))
    g = cv2.GaussianBlur(src.astype(np.float32), (ksize, ksize), 0, borderType=cv2.BORDER_CONSTANT)
    lo, hi = float(g.min()), float(g.max())
    g = (g - lo) / (hi - lo) if hi > lo else np.zeros_like(g)
    return np.where(m, g, 0.0).astype(np.float32)


def silhouette_alpha(face_mask: np.ndarray, feather: float = 6.0) -> np.ndarray:
    """Feathered alpha of the bare face: rises smoothly from 0 at the
    silhouette to 1 at ``feather`` pixels inside (smoothstep of the distance)."""
    m = np.asarray(face_mask, dtype=np.uint8)
    if feather <= 0:
        return m.astype(np.float32)
    d = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    t = np.clip((d - 0.5) / feather, 0.0, 1.0)
    return (t * t * (3.0 - 2.0 * t)).astype(np.float32) * (m > 0)


#: Eq. 17's Gaussian on the canonical grid: the paper's 7×7 at its faces'
#: ~220 px width, scaled to the template's 256 px jaw width (7 · 256/220 ≈ 8.1,
#: the next odd size). The masks live on the grid and are drawn at the face's
#: size, so the ramp in the output follows each component's size in the frame
#: (DESIGN §6). Wider kernels were measured (15, 21): they lower the border
#: gradient a little but uncover the bare face's own features under the
#: components (ΔE up), so the paper's width, scaled, is kept.
BLEND_KSIZE = 9
#: The ramp of a component from another subject (clone mode: its texture is not the bare face's
#: subject's) where it meets the bare face, on the grid: a little wider than Eq. 17's, the short
#: extra blend at a foreign border issue 16 allows. Measured on the real hybrids (``bench
#: transfer`` seams, with the 18-pixel silhouette): 9 → 11 takes the man's foreign eye borders
#: from 1.26–1.31× the input's gradient to 1.19–1.20× (target 1.3) with every ring ΔE still
#: within target (the ogre's mouth on the woman's face: excess −2.6 → −1.4).
FOREIGN_KSIZE = 11
#: The silhouette feather of the masks on the canonical grid (pixels; :func:`silhouette_alpha`):
#: the skin the colour statistics use starts there, and the components fade with it.
SILHOUETTE_FEATHER = 6.0
#: The bare face layer's own feather (grid pixels, drawn at the face's size: ~0.12 of the
#: outer-eye-corner distance), wider than the masks' so the avatar's outline does not show as
#: an edge against the person's jaw, ears and hair (issue 13's ``seam``).
FACE_FEATHER = 18.0


@lru_cache(maxsize=4)
def template_masks(
    ksize: int = BLEND_KSIZE, feather: float = SILHOUETTE_FEATHER, skin_margin: int = 4, ring: int = 14
) -> Masks:
    """The masks of the canonical template (computed once)."""
    t = canonical_template()
    comps = {c: coverage(t.component_triangles[c]) for c in INNER_COMPONENTS}
    holes = np.zeros(t.grid_shape, dtype=bool)
    for tris in t.hole_triangles.values():
        holes |= coverage(tris)
    inner = np.zeros(t.grid_shape, dtype=bool)
    for m in comps.values():
        inner |= m
    face = coverage(t.triangles)
    sil = silhouette_alpha(face, feather)
    # The blend ramps only where a component meets the bare face: the
    # openings (covered by the missing-texture layer) and the outside of the
    # face (the brows lie on the silhouette) count as component for the blur,
    # and there the component fades out with the silhouette, like the face.
    # ... and fade out with the bare face layer's own feather (FACE_FEATHER, drawn at the face's size), so
    # a component ends at the silhouette (the eyes at the brows) no sharper than the face around it
    w_c = blend_weights(inner | holes | ~face, ksize) * silhouette_alpha(face, max(feather, FACE_FEATHER))
    w_c = np.where(holes | ~inner, 0.0, w_c).astype(np.float32)
    inner &= ~holes
    for c in comps:
        comps[c] = comps[c] & ~holes
    k = 2 * skin_margin + 1
    near = cv2.dilate((inner | holes).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    skin = face & ~near & (sil >= 1.0)
    w_b = (1.0 - w_c).astype(np.float32)
    for m in (w_c, w_b, sil, holes, skin, *comps.values()):
        m.setflags(write=False)
    rings, borders = {}, {}
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring + 1, 2 * ring + 1))
    bare = (face & ~inner & ~holes).astype(np.uint8)
    near_bare = cv2.dilate(bare, disc) > 0
    for c, m in comps.items():
        rings[c] = skin & (cv2.dilate(m.astype(np.uint8), disc) > 0)
        rings[c].setflags(write=False)
        borders[c] = m & near_bare & (w_c > 0)
        borders[c].setflags(write=False)
    return Masks(w_c=w_c, w_b=w_b, silhouette=sil, components=comps, holes=holes, skin=skin, skin_rings=rings,
                 borders=borders)  # fmt: skip
