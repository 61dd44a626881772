"""Project-out inverse compositional AAM fitting (DESIGN §4), numpy and OpenCL.

Precompute, once per model level (:func:`precompute`):

* ``∇A0`` on the reference frame (central differences inside the mask),
  the warp Jacobian ``J_k(x) = Σ_v bary_v(x) B_k(v)`` and the steepest-descent
  images ``SD_k = ∇A0 · J_k`` (kernel ``sd_images``);
* ``SD`` projected out of ``Q = orth{1, A0, A_1..m}`` (``Q`` by a QR on the
  host; the projection by the ``row_dots`` and ``combine_rows`` kernels),
  the Hessian ``H = SDᵀSD`` (``row_dots``; inverted on the host, it is
  ``K × K``) and the update matrix ``R = H⁻¹SDᵀ`` (``combine_rows``).

Per iteration and face (numpy: :func:`iterate_ref`, batched over the active
faces; OpenCL: kernel ``fit_level`` in ``kernels/fit_level.cl``, a whole level
of the whole batch in **one launch**, one work-group per face iterating until
the face stops; the levels are launched back to back, each starting where the
previous one ended (:class:`LevelTransfer` on the device), with one upload of
the level images before and one read after (:meth:`CLKernels.fit_levels`), so
the per-command cost of PoCL (tens of µs each) is paid a few times per batch,
not per iteration; on a CPU whose native float vectors are 16 wide the kernel takes 16
pixels a vector and reads the bilinear corners with AVX-512's gather instruction, and its
launches, its upload and its read release the GIL, :func:`pyengine.aam.opencl.gil_free_launcher`):

* the position of every reference pixel under the face's parameters,
  ``x(c) = x0 + J c`` (level coordinates), a bilinear sample of the level
  image and ``e = I(W(x; c)) − A0`` (``warp_error_ref``; kernel
  ``warp_error`` does just this step);
* ``Δc = R e`` and ``Qᵀe`` (``R`` and ``Qᵀ`` share one matrix, ``row_dots_ref``)
  and ``‖e‖²`` (``row_sqnorms_ref``).

(In ``fit_level`` the similarity part of ``J c`` is computed in closed form from the pixel
centres, and a level that ends back at its best evaluated parameters reports that
evaluation's ``Qᵀe`` and ``‖e‖²`` instead of a final evaluation; both give the reference's
numbers.)

From ``Qᵀe`` and ``‖e‖²`` comes the residual of every iterate (:func:`quality_ref`):
a face keeps its best iterate and stops when the residual has not improved for
``patience`` iterations ("stalled"; project-out IC otherwise creeps uphill when
the face's appearance is far from A0). At the coarsest level a similarity-only
stage (``R4 = H₄₄⁻¹SD₁..₄``) runs before the full one: it widens the basin
(measured with ``pyengine bench fit``).

The update (:func:`compose_ref`): ``"first_order"`` is ``c ← c − Δc``
(menpofit's first-order composition); ``"similarity"`` (the default) first
maps the reference-frame displacement ``BΔc`` of every landmark through the
current pose's 2×2 similarity before subtracting it and projecting back on
the basis, which is the inverse-compositional update to first order when
the face is not at the reference frame's scale and rotation (it is, here:
the fine level samples the image at full resolution while the reference
frame has ~10k pixels). The fit stops when the largest landmark move is
below ``tol`` level pixels (``coarse_tol`` on the coarser levels, which only
bring the fine one in), when it stalls, or after ``max_iters`` iterations per
level. :func:`fit_level_ref` is one level (both stages, and at the fine level
the final pass for ``λ`` and the quality), the reference of ``fit_level``.

Coarse to fine: each level looks at :func:`pyengine.aam.model.level_image` (in float32) of a
crop around the start shape (``crop_margin`` × the face size each side;
origin and size aligned to the pyramid factors, so inside the crop it is the
whole image's pyramid up to the blur at the crop border); shapes
move between levels through image coordinates and are projected on each
level's basis (``c = Bᵀ(s − s0)``; the basis is orthonormal).

Restarts (``Fitter(restarts=True)``; off by default): a face whose fit scores above the model's
calibrated residual threshold (``Model.max_quality``, ``max_robust_quality`` for robust fits:
the threshold above which the tracker rejects a fit as not this person) is fitted again, in one
batch, from :data:`RESTARTS` (scale, rotation) variations of its start, and keeps the fit with
the lowest residual; a fit below the threshold costs nothing more. (Off in the tracker: on the
real clips it rescued no frame, and the frames the AAM cannot fit — a hand over the face —
paid up to 9 fits per attempt, 6.3 → 21 ms a frame on the woman's clip.)

At the end: ``λ = Aᵀ(I(W) − A0)`` and the **quality** score, the normalised
residual ``‖r‖ / ‖I(W) − mean I(W)‖`` where ``r`` is the part of the warped
texture outside ``span{1, A0, A}``. It lies in [0, 1], 0 is a perfect
reconstruction, and it is blind to global gain and bias. Lower is better.

Each OpenCL kernel (``kernels/fit.cl``, ``kernels/fit_level.cl``) has its numpy
reference with the same maths, ``<kernel>_ref``, in the section just above the kernel wrappers
(:class:`CLKernels`); the ``numpy`` backend runs the references (float64),
the ``opencl`` backend the kernels (float32). ``tests/test_opencl.py`` holds
them together.
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass, field

import numpy as np

from .landmarks import canonical_template
from .model import FitLevel, Model, from_level, level_image, to_grey, to_level

BACKENDS = ("numpy", "opencl")
COMPOSITIONS = ("similarity", "first_order")
ROBUST = (None, "huber", "tukey")  # robust error functions (Gross, Matthews & Baker 2006); None: least squares
HUBER_K = 1.345  # Huber's threshold in robust standard deviations (95% efficiency at the Gaussian)
TUKEY_C = 4.685  # Tukey's biweight cut-off (95% efficiency at the Gaussian)
MAD_SCALE = 1.4826  # median |r| -> standard deviation of a Gaussian
HIST_BINS = 64  # the median's histogram: HIST_BINS bins over [0, HIST_RANGE × rms(r))
HIST_RANGE = 4.0
ROBUST_MIN_ITERS = 3  # a robust stage stops at the tolerance only after this many iterations
ROBUST_LEVELS = 1  # by default the finest levels fitted robustly (the coarser ones bring the fit into the basin)
#: A mesh triangle whose mean robust weight falls below this is occluded as a whole: all its pixels get
#: weight 0 (the outliers of an occluder come in regions, Gross, Matthews & Baker 2006's spatial coherence;
#: Gaussian residuals give a mean Tukey weight of 0.915). Measured with ``pyengine bench look``'s fit error
#: under a 30 % bar (0: off).
ROBUST_TRIANGLE_MIN = 0.8
#: The robust step's Gaussian prior on the shape modes (robust_step_ref): ``μ σ² Σ_k (c_k / (s sd_k))²``
#: added to the weighted residual ``Σ w r²``, ``σ`` the robust scale, ``s`` the pose's scale, ``sd_k`` the
#: training set's spread of mode ``k``; ``μ`` stands for the pixels per independent residual (the
#: residuals of neighbouring pixels are correlated). Measured with ``pyengine bench look`` (0: off).
ROBUST_SHAPE_PRIOR = 30.0
PAD = 64  # reference pixels are padded to a multiple of this (the warp kernels' local size)
LOCAL_DOTS = 16  # work-group size of the row_dots reduction (a power of 2)
KERNEL_FILE = "fit.cl"
LEVEL_KERNEL_FILE = "fit_level.cl"
LEVEL_LS_CPU = 1  # work-group size of fit_level on CPU devices (PoCL runs a group on one core)
LEVEL_LS_GPU = 128
LEVEL_VW = 8  # pixels per vector in fit_level's warp and sums (16 on CPUs with 16-float vectors)


def _pad_to(n: int, m: int = PAD) -> int:
    return ((n + m - 1) // m) * m


# ============================================================================
# numpy references (identical maths to kernels/fit.cl)


def gradient_ref(a0img: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``∇`` of a frame image: central differences where both neighbours lie in
    ``mask``, one-sided where one does, 0 where none does (as ``sd_images``)."""
    a = np.asarray(a0img, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    h, w = a.shape
    gx = np.zeros_like(a)
    gy = np.zeros_like(a)
    inl = np.zeros_like(m)
    inr = np.zeros_like(m)
    inl[:, 1:] = m[:, :-1]
    inr[:, :-1] = m[:, 1:]
    left = np.zeros_like(a)
    right = np.zeros_like(a)
    left[:, 1:] = a[:, :-1]
    right[:, :-1] = a[:, 1:]
    gx = np.where(inl & inr, 0.5 * (right - left), np.where(inr, right - a, np.where(inl, a - left, 0.0)))
    inu = np.zeros_like(m)
    ind = np.zeros_like(m)
    inu[1:, :] = m[:-1, :]
    ind[:-1, :] = m[1:, :]
    up = np.zeros_like(a)
    down = np.zeros_like(a)
    up[1:, :] = a[:-1, :]
    down[:-1, :] = a[1:, :]
    gy = np.where(inu & ind, 0.5 * (down - up), np.where(ind, down - a, np.where(inu, a - up, 0.0)))
    return gx, gy


def sd_images_ref(a0img, mask, pix, tri_v, bary, basis) -> tuple[np.ndarray, np.ndarray]:
    """Warp Jacobian ``J`` (K, 2, P) and steepest-descent images ``SD`` (K, P).

    ``a0img`` (h, w) is A0 scattered into the reference frame, ``mask`` its
    coverage, ``pix`` (P,) flat pixel indices, ``tri_v`` (P, 3) the vertices of
    each pixel's triangle, ``bary`` (P, 3), ``basis`` (136, K).
    """
    gx, gy = gradient_ref(a0img, mask)
    gx, gy = gx.ravel()[pix], gy.ravel()[pix]
    b = np.asarray(basis, dtype=np.float64)
    bx, by = b[0::2], b[1::2]  # (68, K)
    bary = np.asarray(bary, dtype=np.float64)
    jx = np.einsum("pv,pvk->kp", bary, bx[tri_v])
    jy = np.einsum("pv,pvk->kp", bary, by[tri_v])
    J = np.ascontiguousarray(np.stack([jx, jy], axis=1))  # (K, 2, P)
    SD = np.ascontiguousarray(gx[None, :] * jx + gy[None, :] * jy)
    return J, SD


def combine_rows_ref(X, Y, C, a: float) -> np.ndarray:
    """``out[k, p] = a X[k, p] + Σ_j C[k, j] Y[j, p]`` (kernel ``combine_rows``)."""
    out = np.asarray(C, dtype=np.float64) @ np.asarray(Y, dtype=np.float64)
    if a != 0.0:
        out = out + a * np.asarray(X, dtype=np.float64)
    return out


def row_dots_ref(X, Y) -> np.ndarray:
    """``out[n, m] = Σ_p X[m, p] Y[n, p]`` (kernel ``row_dots``); ``Δc = R e`` is
    ``row_dots_ref(R, e)`` with ``e`` (F, P)."""
    return np.asarray(Y, dtype=np.float64) @ np.asarray(X, dtype=np.float64).T


def row_sqnorms_ref(Y) -> np.ndarray:
    """``out[n] = Σ_p Y[n, p]²`` (kernel ``row_sqnorms``)."""
    Y = np.asarray(Y, dtype=np.float64)
    return np.einsum("np,np->n", Y, Y)


def quality_ref(qe: np.ndarray, ee: np.ndarray, ld: LevelData) -> np.ndarray:
    """The quality score (F,) from ``qe = Qᵀe`` (F, q) and ``ee = ‖e‖²``, ``e = I(W) − A0``.

    ``r = e − QQᵀe`` is the part of the warped texture outside
    ``span{1, A0, A}`` (``A0 ∈ span Q``, so it is ``I(W)``'s residual too):
    ``‖r‖² = ‖e‖² − ‖Qᵀe‖²``. The normaliser ``‖I(W) − mean I(W)‖`` comes
    from ``1ᵀe = (Qᵀ1)·(Qᵀe)`` and ``A0ᵀe = (QᵀA0)·(Qᵀe)`` (both in the span).
    """
    qe = np.asarray(qe, dtype=np.float64)
    ee = np.asarray(ee, dtype=np.float64)
    r2 = np.maximum(ee - (qe * qe).sum(axis=1), 0.0)
    e_sum = qe @ ld.q_one
    e_a0 = qe @ ld.q_a0
    # ‖e + A0‖² − (1ᵀ(e + A0))²/P, arranged without the cancellation of ‖A0‖² against (1ᵀA0)²/P
    # (the kernel evaluates it in float32)
    den2 = ee + 2.0 * e_a0 + ld.a0_var - e_sum * (e_sum + 2.0 * ld.a0_sum) / ld.P
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(den2 > 1e-9, np.sqrt(r2 / np.maximum(den2, 1e-300)), 1.0)
    return np.minimum(q, 1.0)


def warp_error_ref(images, face_of, params, x0, J, A0) -> np.ndarray:
    """``e[f] = I_{face_of[f]}(x0 + J c_f) − A0`` (kernel ``warp_error``).

    ``images`` is a list of 2-D level images, ``params`` (F, K), ``x0``
    (2, P), ``J`` (K, 2, P). Bilinear, edge-clamped, pixel centres at
    integer coordinates (``pyengine.aam.warp.bilinear``).
    """
    params = np.asarray(params, dtype=np.float64)
    K, _, P = J.shape
    disp = params @ J.reshape(K, 2 * P)  # (F, 2P): J c
    disp[~np.isfinite(disp)] = 0.0
    out = np.empty((len(params), P))
    for f in range(len(params)):
        img = images[face_of[f]]
        h, w = img.shape
        x = x0[0] + disp[f, :P]
        y = x0[1] + disp[f, P:]
        x = np.clip(x, 0.0, w - 1.0)
        y = np.clip(y, 0.0, h - 1.0)
        ix = np.minimum(x.astype(np.int64), w - 2)
        iy = np.minimum(y.astype(np.int64), h - 2)
        fx = x - ix
        fy = y - iy
        flat = img.ravel()
        i00 = iy * w + ix
        v00 = flat[i00]
        v01 = flat[i00 + 1]
        v10 = flat[i00 + w]
        v11 = flat[i00 + w + 1]
        top = v00 + (v01 - v00) * fx
        bot = v10 + (v11 - v10) * fx
        out[f] = top + (bot - top) * fy - A0
    return out


STOPS = ("max_iters", "tolerance", "stalled", "diverged")  # the kernel's stop codes, in order
_STOP_NAMES = np.array(STOPS, dtype=object)  # a kernel's stop code -> its name (one fancy index)


def compose_ref(ld: LevelData, c: np.ndarray, dc: np.ndarray, composition: str = "similarity") -> np.ndarray:
    """The inverse-compositional update of parameters ``c`` (F, K) by ``Δc`` (as ``fit_level``).

    ``"first_order"``: ``c − Δc``. ``"similarity"``: ``s_new = s − M (BΔc)`` per landmark with
    ``M = [[a, −b], [b, a]]`` the current pose's linear part; projected back,
    ``c_new = c − a Δc − b (BᵀΩB) Δc`` (``BᵀB = I``, ``Ω`` rotates every point by 90°).
    """
    if composition == "first_order":
        return c - dc
    raw = c[:, :4] @ ld.sim.T  # (F, 4): a − 1, b, tx, ty
    a = 1.0 + raw[:, 0:1]
    b = raw[:, 1:2]
    return c - a * dc - b * (dc @ ld.rot.T)


def residual_ref(e: np.ndarray, qe: np.ndarray, ld: LevelData) -> np.ndarray:
    """``r = e − Q(Qᵀe)`` (F, P): the error left outside ``span{1, A0, A}`` (the appearance
    reconstruction's residual), per reference pixel."""
    return np.asarray(e, dtype=np.float64) - np.asarray(qe, dtype=np.float64) @ ld.Q.T


def robust_scale_ref(r: np.ndarray, P: int) -> np.ndarray:
    """``σ = 1.4826 · median |r|`` (F,) per face, the median read from a histogram of
    ``HIST_BINS`` bins over ``[0, HIST_RANGE · rms(r))`` (values beyond in one more bin) and
    interpolated linearly inside its bin, as kernel ``fit_level`` computes it. Floored at
    ``1e-3 · rms`` (a perfect fit)."""
    r = np.abs(np.asarray(r, dtype=np.float64))[:, :P]
    rms = np.sqrt(np.einsum("fp,fp->f", r, r) / P)
    width = np.maximum(HIST_RANGE * rms / HIST_BINS, 1e-30)
    out = np.empty(len(r))
    half = 0.5 * P
    for f in range(len(r)):
        b = np.minimum((r[f] / width[f]).astype(np.int64), HIST_BINS)
        cnt = np.bincount(b, minlength=HIST_BINS + 1).astype(np.float64)
        cum = np.cumsum(cnt) - cnt  # pixels below each bin
        k = int(np.argmax(cum + cnt >= half))
        med = (k + (half - cum[k]) / max(cnt[k], 1.0)) * width[f]
        out[f] = MAD_SCALE * med
    return np.maximum(out, 1e-3 * rms + 1e-12)


def robust_weights_ref(r: np.ndarray, sigma: np.ndarray, kind: str) -> np.ndarray:
    """Per-pixel weights ``w = ρ'(r²)`` of the robust error ``Σ ρ(r²)`` (F, P): Huber
    ``min(1, kσ/|r|)``, Tukey's biweight ``(1 − (r/cσ)²)²`` for ``|r| < cσ``, else 0."""
    r = np.asarray(r, dtype=np.float64)
    sig = np.asarray(sigma, dtype=np.float64)[:, None]
    if kind == "huber":
        t = HUBER_K * sig
        a = np.abs(r)
        return np.where(a <= t, 1.0, t / np.maximum(a, 1e-30))
    if kind == "tukey":
        u = r / (TUKEY_C * sig)
        return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
    raise ValueError(f"robust must be one of {ROBUST}, got {kind!r}")


def robust_reject_ref(w: np.ndarray, ld: LevelData, threshold: float = ROBUST_TRIANGLE_MIN) -> np.ndarray:
    """The weights ``w`` (F, P) with every mesh triangle whose mean weight ``W_t`` is below
    ``threshold`` set to 0 (the whole triangle is taken as occluded: an occluder's outliers
    come in regions, and the pixels of an occluded triangle whose residual happens to be small
    — the occluder's own flat texture, its edge — would otherwise still pull the fit)."""
    w = np.array(w, dtype=np.float64)
    if threshold <= 0:
        return w
    tri = np.asarray(ld.level.pixel_tri, dtype=np.int64)
    occluded = triangle_means_ref(w, ld) < threshold  # (F, NT)
    w[:, : ld.P][occluded[:, tri]] = 0.0
    return w


def robust_step_ref(ld: LevelData, r: np.ndarray, w: np.ndarray, k: int, c: np.ndarray | None = None,
                    sigma: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """The robust Gauss–Newton step ``Δc = H_ρ⁻¹ SDᵀ(w ∘ r)`` (F, K; rows ``k..`` zero) of Gross,
    Matthews & Baker (2006) with the projected-out steepest-descent images, and their
    efficient Hessian: the weight taken constant on each mesh triangle ``t`` (its mean
    ``W_t``), ``H_ρ = Σ_t W_t H_t``, ``H_t = Σ_{x∈t} SD(x) SD(x)ᵀ`` (precomputed,
    ``LevelData.Ht``). ``k = 4``: the similarity alone.

    With the parameters ``c`` (F, K) and the robust scale ``sigma`` (F,) and ``ld.prior`` μ > 0,
    the step of the robust error plus a Gaussian prior on the shape modes (the MAP estimate:
    what the visible face does not tell, the training set's spread does),
    ``Σ w r² + μ σ² Σ_{k≥4} ((c − Δc)_k / (s sd_k))²`` with ``s² = (1 + a)² + b²`` the pose's
    scale (``c``'s modes are in level pixels, ``sd`` in the reference frame's):
    ``(H_ρ + Λ) Δc = SDᵀ(w ∘ r) + Λ c``, ``Λ = diag(μ σ² / (s sd_k)²)`` on the modes."""
    F = len(r)
    g = row_dots_ref(ld.SD[:k], w * r)  # (F, k)
    Wt = triangle_means_ref(w, ld)  # (F, NT)
    H = (Wt @ ld.Ht.reshape(len(ld.Ht), -1)).reshape(F, ld.K, ld.K)[:, :k, :k]
    if c is not None and sigma is not None and ld.prior > 0 and k > 4:
        raw = np.asarray(c, dtype=np.float64)[:, :4] @ ld.sim.T  # a − 1, b, tx, ty
        lam = ld.prior * np.asarray(sigma, dtype=np.float64) ** 2 / ((1.0 + raw[:, 0]) ** 2 + raw[:, 1] ** 2)
        lam = lam[:, None] * ld.inv_sd2[None, : k - 4]  # (F, k − 4)
        H = H.copy()
        H[:, 4:, 4:] += lam[:, :, None] * np.eye(k - 4)
        g = g + np.concatenate([np.zeros((F, 4)), lam * np.asarray(c, dtype=np.float64)[:, 4:k]], axis=1)
    dc = np.zeros((F, ld.K))
    for f in range(F):
        dc[f, :k] = _solve_spd(H[f], g[f])
    return dc


def _solve_spd(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``H⁻¹g`` by Cholesky, a tiny ridge (1e-6 of the mean diagonal) against empty triangles
    (as the kernel)."""
    n = len(g)
    H = H + np.eye(n) * (1e-6 * np.trace(H) / n + 1e-30)
    L = np.linalg.cholesky(H)
    return np.linalg.solve(L.T, np.linalg.solve(L, g))


def triangle_means_ref(w: np.ndarray, ld: LevelData) -> np.ndarray:
    """The mean weight ``W_t`` (F, NT) of every mesh triangle's reference pixels (0 for a
    triangle with none)."""
    tri = np.asarray(ld.level.pixel_tri, dtype=np.int64)
    NT = len(ld.Ht)
    out = np.zeros((len(w), NT))
    for f in range(len(w)):
        out[f] = np.bincount(tri, weights=w[f, : ld.P], minlength=NT)
    return out * ld.inv_count


def robust_quality_ref(sigma: np.ndarray, qe: np.ndarray, ee: np.ndarray, ld: LevelData) -> np.ndarray:
    """The robust quality score (F,): ``σ`` (1.4826 median |r|) over the standard deviation
    of the warped texture ``‖I(W) − mean I(W)‖ / √P`` (as :func:`quality_ref`'s normaliser), at
    most 1. It equals the quality score for Gaussian residuals and ignores the outliers (an
    occluder) up to half the pixels."""
    qe = np.asarray(qe, dtype=np.float64)
    ee = np.asarray(ee, dtype=np.float64)
    e_sum = qe @ ld.q_one
    e_a0 = qe @ ld.q_a0
    den2 = ee + 2.0 * e_a0 + ld.a0_var - e_sum * (e_sum + 2.0 * ld.a0_sum) / ld.P
    sd = np.sqrt(np.maximum(den2, 0.0) / ld.P)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(den2 > 1e-9, np.asarray(sigma) / np.maximum(sd, 1e-300), 1.0)
    return np.minimum(q, 1.0)


def robust_appearance_ref(ld: LevelData, e: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The appearance coefficients in ``Q`` (F, q) by weighted least squares
    ``(QᵀWQ)⁻¹ QᵀW e`` (Gross, Matthews & Baker 2006's robust normalisation: an occluder
    must not set the gain, bias and appearance of the visible face), with ``QᵀWQ`` taken
    per triangle like the Hessian, ``Σ_t W_t Q_tᵀQ_t``."""
    qwe = row_dots_ref(ld.Q.T, w * e)  # (F, q)
    Wt = triangle_means_ref(w, ld)
    G = (Wt @ ld.Gt.reshape(len(ld.Gt), -1)).reshape(len(e), ld.nq, ld.nq)
    return np.stack([_solve_spd(G[f], qwe[f]) for f in range(len(e))])


def robust_eval_ref(ld: LevelData, images, face_of, c: np.ndarray, w_prev: np.ndarray | None = None):
    """One robust evaluation at parameters ``c`` with the previous iterate's weights
    ``w_prev`` (F, P; ``None``: all 1): ``(e, Qᵀe, ‖e‖², r, σ)``, ``r = e − Qλ_w`` the residual
    of the weighted appearance fit (:func:`robust_appearance_ref`)."""
    e = warp_error_ref(images, face_of, c, ld.x0, ld.J, ld.level.A0)
    qe = row_dots_ref(ld.Q.T, e)
    ee = row_sqnorms_ref(e)
    if w_prev is None:
        r = residual_ref(e, qe, ld)
    else:
        r = residual_ref(e, robust_appearance_ref(ld, e, w_prev), ld)
    return e, qe, ee, r, robust_scale_ref(r, ld.P)


@dataclass
class LevelResult:
    """What one level's iterations give, per face (:func:`fit_level_ref`, kernel ``fit_level``)."""

    c: np.ndarray  # (F, K) final parameters
    iterations: np.ndarray  # (F,) over both stages
    stop: np.ndarray  # (F,) object: one of STOPS (the last stage's)
    converged: np.ndarray  # (F,) bool (the last stage's)
    diverged: np.ndarray  # (F,) bool
    qe: np.ndarray | None = None  # (F, q) Qᵀe at the final parameters (final_pass)
    ee: np.ndarray | None = None  # (F,) ‖e‖²
    sigma: np.ndarray | None = None  # (F,) robust fits, final_pass: the robust scale σ
    residual: np.ndarray | None = None  # (F, P) robust fits, final_pass: r = e − QQᵀe


@dataclass
class LevelTransfer:
    """Parameters of one level to the next: ``c' = T c + t`` (the shape ``s0 + B c`` carried
    through image coordinates, :func:`pyengine.aam.model.from_level` then ``to_level``, and
    projected on the next basis; the crop origin cancels)."""

    T: np.ndarray  # (K', K)
    t: np.ndarray  # (K',)
    device: object = None  # [T; t] on the device (kernel fit_level's xf)

    @classmethod
    def between(cls, src: FitLevel, dst: FitLevel) -> LevelTransfer:
        r = dst.image_scale / src.image_scale  # to_level(from_level(p, a), b) = (p + 0.5) r − 0.5
        Bs, Bd = np.asarray(src.basis, dtype=np.float64), np.asarray(dst.basis, dtype=np.float64)
        s0s, s0d = np.asarray(src.s0, dtype=np.float64).ravel(), np.asarray(dst.s0, dtype=np.float64).ravel()
        return cls(r * (Bd.T @ Bs), Bd.T @ (r * (s0s + 0.5) - 0.5 - s0d))

    def __call__(self, c: np.ndarray) -> np.ndarray:
        return c @ self.T.T + self.t


def iterate_ref(ld: LevelData, images, c, diverged, iters, sim_only: bool, max_iters: int, tol: float,
                patience: int, composition: str):  # fmt: skip
    """One stage of a level on the faces not yet diverged (numpy, batched over the active
    faces); updates ``c`` (F, K), ``diverged`` and ``iters`` (F,) in place and returns
    ``(converged, stop, w)`` (``w``: robust stages, the weights of the last evaluation, else
    ``None``). ``images[f]`` is face ``f``'s level image."""
    F = len(c)
    best_c = c.copy()
    best_q = np.full(F, np.inf)
    worse = np.zeros(F, dtype=np.int64)
    converged = np.zeros(F, dtype=bool)
    stop = np.where(diverged, "diverged", "max_iters").astype(object)
    active = np.nonzero(~diverged)[0]
    B = ld.level.basis
    k = 4 if sim_only else ld.K
    RQ = ld.RQ4 if sim_only else ld.RQ
    robust = ld.robust if not sim_only else None  # the similarity-first stage is least squares
    w_prev = np.ones((F, ld.P)) if robust else None  # robust: the previous iterate's weights
    stage_it = np.zeros(F, dtype=np.int64)
    for _ in range(max_iters):
        if active.size == 0:
            break
        ca = c[active]
        if robust:
            # robust (Gross, Matthews & Baker 2006): weights from this iterate's residual and
            # scale, the weighted step; the safeguard compares robust quality scores
            _, qe, ee, r, sig = robust_eval_ref(ld, images, active, ca, w_prev[active])
            w = robust_weights_ref(r, sig, ld.robust)
            dc = robust_step_ref(ld, r, robust_reject_ref(w, ld, ld.reject), k, ca, sig)
            q = robust_quality_ref(sig, qe, ee, ld)
            w_prev[active] = w
        else:
            e = warp_error_ref(images, active, ca, ld.x0, ld.J, ld.level.A0)
            out = row_dots_ref(RQ, e)
            dc = np.zeros((len(active), ld.K))
            dc[:, :k] = out[:, :k]
            # safeguard: the residual of the evaluated parameters; keep the best and stop a face
            # whose residual has not improved for `patience` iterations (project-out IC can
            # creep uphill when the face's appearance is far from A0)
            q = quality_ref(out[:, k:], row_sqnorms_ref(e), ld)
        better = q < best_q[active]
        best_q[active[better]] = q[better]
        best_c[active[better]] = ca[better]
        worse[active] = np.where(better, 0, worse[active] + 1)
        stalled = worse[active] >= patience
        cn = compose_ref(ld, ca, dc, composition)
        iters[active] += 1
        stage_it[active] += 1
        bad = ~np.all(np.isfinite(cn), axis=1)
        with np.errstate(invalid="ignore"):
            d = (cn - ca) @ B.T  # the landmark moves B (c_new − c)
            move = np.sqrt((d[:, 0::2] ** 2 + d[:, 1::2] ** 2).max(axis=1))
        cn[bad | stalled] = ca[bad | stalled]
        c[active] = cn
        diverged[active[bad]] = True
        stop[active[bad]] = "diverged"
        done = (move < tol) & ~bad & ~stalled
        if robust:  # the weights settle over the first iterations (they start at 1)
            done &= stage_it[active] >= ROBUST_MIN_ITERS
        stuck = stalled & ~bad
        converged[active[done | stuck]] = True
        stop[active[done]] = "tolerance"
        stop[active[stuck]] = "stalled"
        active = active[~done & ~bad & ~stalled]
    # faces that stalled or ran out of iterations end at their best evaluated parameters
    back = ((stop == "stalled") | (stop == "max_iters")) & np.isfinite(best_q)
    c[back] = best_c[back]
    return converged, stop, w_prev


def fit_level_ref(ld: LevelData, images, c, diverged, sim_iters: int, sim_tol: float, max_iters: int, tol: float,
                  patience: int, composition: str = "similarity", final_pass: bool = False) -> LevelResult:  # fmt: skip
    """One pyramid level (kernel ``fit_level``): ``sim_iters`` iterations of the similarity
    alone (stopping at ``sim_tol``), then up to ``max_iters`` of the full update (``tol``),
    every face from its own ``c`` (F, K) in its own level image ``images[f]``; faces marked
    ``diverged`` do not iterate. ``final_pass``: also ``Qᵀe`` and ``‖e‖²`` at the end."""
    c = np.array(c, dtype=np.float64)
    diverged = np.array(diverged, dtype=bool)
    iters = np.zeros(len(c), dtype=np.int64)
    if sim_iters > 0:
        iterate_ref(ld, images, c, diverged, iters, True, sim_iters, sim_tol, patience, composition)
    converged, stop, w_last = iterate_ref(ld, images, c, diverged, iters, False, max_iters, tol, patience,
                                          composition)  # fmt: skip
    res = LevelResult(c, iters, stop, converged, diverged)
    if final_pass:
        if ld.robust:
            _, res.qe, res.ee, res.residual, res.sigma = robust_eval_ref(ld, images, np.arange(len(c)), c, w_last)
        else:
            e = warp_error_ref(images, np.arange(len(c)), c, ld.x0, ld.J, ld.level.A0)
            res.qe = row_dots_ref(ld.RQ, e)[:, ld.K :]
            res.ee = row_sqnorms_ref(e)
    return res


# ============================================================================
# OpenCL kernel wrappers


def _f32(a) -> np.ndarray:
    """A C-contiguous float32 copy/view; refuses non-finite input (a float64
    array copied raw into a float buffer would give garbage)."""
    out = np.ascontiguousarray(a, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise ValueError("non-finite values in a device upload")
    return out


def _i32(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int32)


@dataclass
class _Stage:
    """One batch's upload in :class:`CLKernels`' host staging array (:meth:`CLKernels.stage`):
    per level run (coarse first) and face a header (image offset, w, h, 0), then the face states,
    then the level images, face by face."""

    host: np.ndarray
    n: int  # levels
    F: int  # faces
    st_w: int
    st_off: int
    img_off: int
    total: int
    offs: np.ndarray  # (F * n + 1,) image offsets from img_off, face-major
    hw: np.ndarray  # (F, n, 2) image heights and widths

    def view(self, f: int, i: int) -> np.ndarray:
        """Face ``f``'s (h, w) float32 image for the ``i``-th level run, in the upload."""
        o = self.img_off + int(self.offs[f * self.n + i])
        h, w = int(self.hw[f, i, 0]), int(self.hw[f, i, 1])
        return self.host[o : o + h * w].reshape(h, w)


class CLKernels:
    """The compiled ``kernels/fit.cl`` on one context, with typed wrappers.

    Every wrapper keeps Python references to the buffers it enqueues on
    (``self._keep``) until the next blocking read.
    """

    def __init__(self, ctx, queue):
        import pyopencl as cl

        from .opencl import build_program, gil_free_launcher

        self.cl = cl
        self.ctx = ctx
        self.queue = queue
        self.program = build_program(ctx, KERNEL_FILE)
        self.k_sd = cl.Kernel(self.program, "sd_images")
        self.k_combine = cl.Kernel(self.program, "combine_rows")
        self.k_dots = cl.Kernel(self.program, "row_dots")
        self.k_warp = cl.Kernel(self.program, "warp_error")
        self.k_sq = cl.Kernel(self.program, "row_sqnorms")
        self._level_programs: dict = {}
        self._scratch: dict = {}  # reused device buffers
        self._host: dict = {}  # reused host staging arrays
        # one work-group per face: a CPU runs a work-group on one core, vectorised 8 pixels at a
        # time by the kernel itself, so one work-item is fastest there (measured); a GPU wants
        # a wide group
        cpu = bool(ctx.devices[0].type & cl.device_type.CPU)
        self.level_ls = LEVEL_LS_CPU if cpu else LEVEL_LS_GPU
        # the pixels fit_level's work-items take at a time (its float vectors): 16 where the CPU's
        # native float vectors are that wide (AVX-512: the real model's fit kernels 1.45 -> 0.93 ms
        # of CPU a fit, measured), else 8
        self.level_vw = 16 if cpu and ctx.devices[0].native_vector_width_float >= 16 else LEVEL_VW
        # more build options of fit_level (the tests: -DNO_HW_GATHER, the 16-wide build without
        # AVX-512's gather instruction)
        self.level_options: tuple[str, ...] = ()
        # fit_level's launches through ctypes (the GIL released while PoCL runs the kernel inside the
        # call; None: through pyopencl)
        self.launch = gil_free_launcher()
        # device writes and reads through ctypes too (clEnqueueWriteBuffer / clEnqueueReadBuffer, the GIL
        # released; None: through pyopencl's enqueue_copy, which holds the GIL while PoCL copies)
        self.transfer = gil_free_launcher()
        self._keep: list = []
        self._last_args: dict = {}
        self._arg_refs: dict = {}
        self.lock = threading.Lock()

    # -- buffers
    def upload(self, host: np.ndarray):
        cl = self.cl
        if host.dtype not in (np.float32, np.int32, np.uint8) or not host.flags.c_contiguous:
            raise TypeError(f"device uploads are float32/int32/uint8 C-contiguous, got {host.dtype}")
        if host.nbytes == 0:
            host = np.zeros(1, dtype=host.dtype)
        return cl.Buffer(self.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=host)

    def empty(self, nbytes: int):
        cl = self.cl
        return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=max(int(nbytes), 4))

    def write(self, buf, host: np.ndarray) -> None:
        """Non-blocking write of ``host`` into ``buf`` (the array is kept alive)."""
        if host.dtype not in (np.float32, np.int32):
            raise TypeError(f"expected float32/int32, got {host.dtype}")
        self._keep.append(host)
        if self.transfer is not None:  # ctypes: the GIL released (pyopencl's copy waits for it holding the GIL)
            self.transfer.write(self.queue, buf, host)
        else:
            self.cl.enqueue_copy(self.queue, buf, host, is_blocking=False)

    def read(self, buf, shape, dtype=np.float32, blocking: bool = True) -> np.ndarray:
        """Blocking read of ``shape`` ``dtype`` values from the start of ``buf`` (every command
        queued before it done: the host arrays of earlier writes are released). ``blocking=False``:
        the read is only queued; its array holds the values once a later blocking read returned
        (the queue is in order)."""
        out = np.empty(shape, dtype=dtype)
        if self.transfer is not None:
            self.transfer.read(self.queue, out, buf, blocking=blocking)
        else:
            ev = self.cl.enqueue_copy(self.queue, out, buf, is_blocking=blocking)
            if not blocking:
                self._keep.append(ev)
        if blocking:
            self._keep.clear()
        else:
            self._keep.append(out)
        return out

    def _run(self, kernel, gsize, lsize, *args):
        # set_args costs tens of µs on PoCL: skip it when the arguments are those of the last
        # launch of this kernel (the same buffers, equal scalars and local sizes)
        key = tuple(
            a
            if isinstance(a, (np.integer, np.floating))
            else ("local", a.size)
            if isinstance(a, self.cl.LocalMemory)
            else (id(a), a.size)
            for a in args
        )
        if self._last_args.get(id(kernel)) != key:
            kernel.set_args(*args)
            self._last_args[id(kernel)] = key
            self._arg_refs[id(kernel)] = args  # keeps the ids valid
        self.cl.enqueue_nd_range_kernel(self.queue, kernel, gsize, lsize)

    # -- kernels (numpy references above: same names with _ref)
    def sd_images(self, a0img, mask, pix, tri_v, bary, basis, w: int, h: int, P: int, PP: int, K: int):
        """Device ``J`` (K, 2, PP) and ``SD`` (K, PP) buffers; see :func:`sd_images_ref`."""
        ins = [
            self.upload(_f32(a0img)),
            self.upload(np.ascontiguousarray(mask, dtype=np.uint8)),
            self.upload(_i32(pix)),
            self.upload(_i32(tri_v)),
            self.upload(_f32(bary)),
            self.upload(_f32(basis)),
        ]
        J = self.empty(4 * K * 2 * PP)
        SD = self.empty(4 * K * PP)
        i32 = np.int32
        self._run(self.k_sd, (PP,), (PAD,), *ins, i32(w), i32(h), i32(P), i32(PP), i32(K), J, SD)
        self._keep.extend(ins)
        return J, SD

    def combine_rows(self, X, Y, C: np.ndarray, a: float, K: int, PP: int):
        """Device ``out`` (K, PP) = ``a X + C Y``; see :func:`combine_rows_ref`."""
        C = _f32(C)
        nj = C.shape[1]
        cbuf = self.upload(C)
        out = self.empty(4 * K * PP)
        self._run(self.k_combine, (PP, K), (PAD, 1), X, Y, cbuf, np.float32(a), np.int32(nj), np.int32(PP), out)
        self._keep.append(cbuf)
        return out

    def row_dots(self, X, Y, M: int, N: int, PP: int, out=None):
        """Device ``out`` (N, M) with ``out[n, m] = Σ_p X[m, p] Y[n, p]``; see :func:`row_dots_ref`."""
        if PP % 8:
            raise ValueError("row length must be a multiple of 8")
        if out is None:
            out = self.empty(4 * M * N)
        L = LOCAL_DOTS
        self._run(
            self.k_dots, (L, M * N), (L, 1), X, Y, np.int32(M), np.int32(PP // 8), out, self.cl.LocalMemory(4 * L)
        )
        return out

    def row_sqnorms(self, Y, N: int, PP: int, out=None, offset: int = 0):
        """Device ``out[offset + n] = Σ_p Y[n, p]²`` (N values); see :func:`row_sqnorms_ref`."""
        if out is None:
            out = self.empty(4 * (N + offset))
        L = LOCAL_DOTS
        self._run(self.k_sq, (L, N), (L, 1), Y, np.int32(PP // 8), out, np.int32(offset), self.cl.LocalMemory(4 * L))
        return out

    def warp_error(self, images, info, face_of, params, x0, J, A0, P: int, PP: int, K: int, F: int, err):
        """``err`` (F, PP) = warped level images − A0; see :func:`warp_error_ref`."""
        i32 = np.int32
        self._run(
            self.k_warp, (PP, F), (PAD, 1), images, info, face_of, params, x0, J, A0, i32(P), i32(PP), i32(K), err
        )

    # -- the whole-level kernel (fit_level.cl, specialised per K, q and work-group size)
    def level_program(self, K: int, q: int, robust: str | None = None, nt: int = 0,
                      reject: float = ROBUST_TRIANGLE_MIN, prior: float = ROBUST_SHAPE_PRIOR):  # fmt: skip
        """``fit_level.cl`` built for ``K`` parameters and ``q`` span columns (cached); with
        ``robust`` also kernel ``fit_level_robust`` for ``nt`` mesh triangles, occluding those of a
        mean weight below ``reject`` (:func:`robust_reject_ref`), with the shape prior ``prior``
        (:func:`robust_step_ref`)."""
        key = (K, q, self.level_ls, self.level_vw, self.level_options, robust, nt, float(reject), float(prior))
        prg = self._level_programs.get(key)
        if prg is None:
            from .opencl import build_program

            opts = (f"-DNK={K}", f"-DNQ={q}", f"-DLS={self.level_ls}", f"-DVW={self.level_vw}") + self.level_options
            if robust is not None:
                ntp = -(-nt // 8) * 8
                opts += (f"-DROBUST={ROBUST.index(robust)}", f"-DNT={nt}", f"-DNTP={ntp}", f"-DNB={HIST_BINS}",
                         f"-DREJECT={float(reject)!r}f", f"-DPRIOR={float(prior)!r}f")  # fmt: skip
            prg = self._level_programs[key] = build_program(self.ctx, LEVEL_KERNEL_FILE, options=opts)
        return prg

    def buffer(self, name: str, nbytes: int):
        """A scratch device buffer of at least ``nbytes`` (reused between calls)."""
        buf = self._scratch.get(name)
        if buf is None or buf.size < nbytes:
            buf = self._scratch[name] = self.empty(max(int(nbytes), 2 * (buf.size if buf is not None else 0)))
        return buf

    def fit_levels(self, levels, images, c, diverged) -> list[LevelResult]:
        """Pyramid levels for every face: one upload, one launch per level (one work-group per
        face; a level starts where the previous one ended, on the device), one read.

        ``levels``: in the order they run (coarse to fine), ``(dev, args, xf)`` with ``dev``
        the level's :class:`_CLLevel`, ``args`` those of :func:`fit_level_ref` after
        ``diverged`` and ``xf`` the :class:`LevelTransfer` to the next level (``None`` for
        the last). ``images[f][i]``: face ``f``'s image for
        ``levels[i]``; ``c`` (F, K) the first level's start. See :func:`fit_level_ref`.
        """
        st = self.stage([[im.shape for im in pf] for pf in images], max(dev.K for dev, _, _ in levels))
        for fi, pf in enumerate(images):
            for li, im in enumerate(pf):
                st.view(fi, li)[...] = im
        return self.fit_staged(levels, st, c, diverged)

    def stage(self, shapes, kmax: int) -> _Stage:
        """The batch's upload laid out in the reused host staging array for level images of
        ``shapes[f][i]`` ((h, w) of face ``f``'s image for the ``i``-th level run) and parameter
        vectors of up to ``kmax`` values: fill :meth:`_Stage.view` (the level images go straight
        into the upload: no copy), then :meth:`fit_staged`."""
        if self._keep:  # a write not yet followed by a blocking read (an earlier call failed midway):
            self.queue.finish()  # let it finish before its staging array is filled again
            self._keep.clear()
        F, n = len(shapes), len(shapes[0])
        st_w = 1 + kmax
        hw = np.array(shapes, dtype=np.int64).reshape(F, n, 2)
        sizes = hw[:, :, 0] * hw[:, :, 1]  # (F, n)
        st_off = n * F * 4
        img_off = st_off + F * st_w
        offs = np.concatenate([[0], np.cumsum(sizes.ravel())])
        total = img_off + int(offs[-1])
        if total >= 2**31:
            raise ValueError("too many pixels in one batch for 32-bit offsets")
        host = self._host.get("stage")
        if host is None or host.size < total:
            host = self._host["stage"] = np.empty(max(total, 2 * (host.size if host is not None else 0)), np.float32)
        hdr = host[:st_off].view(np.int32).reshape(n, F, 4)
        hdr[:, :, 0] = offs[:-1].reshape(F, n).T
        hdr[:, :, 1] = hw[:, :, 1].T
        hdr[:, :, 2] = hw[:, :, 0].T
        hdr[:, :, 3] = 0
        return _Stage(host, n, F, st_w, st_off, img_off, total, offs, hw)

    def fit_staged(self, levels, st: _Stage, c, diverged) -> list[LevelResult]:
        """:meth:`fit_levels` of a batch whose level images are in ``st`` (:meth:`stage`)."""
        n, F, st_w, st_off, img_off, total, host = st.n, st.F, st.st_w, st.st_off, st.img_off, st.total, st.host
        state = host[st_off:img_off].reshape(F, st_w)
        state[:, 0] = np.asarray(diverged, dtype=bool)
        state[:, 1 : 1 + c.shape[1]] = _f32(c)
        buf = self.buffer("stage", 4 * total)
        self.write(buf, host[:total])
        widths = [dev.K + dev.q + 5 + (dev.robust is not None) for dev, _, _ in levels]
        rob = [li for li, (dev, _, _) in enumerate(levels) if dev.robust is not None]
        if rob:
            scratch = self.buffer("robust", 4 * F * 3 * max(levels[li][0].PP for li in rob))
        out_offs = np.concatenate([[0], np.cumsum([F * w for w in widths])])
        obuf = self.buffer("out", 4 * int(out_offs[-1]))
        i32, f32 = np.int32, np.float32
        for li, (dev, args, xf) in enumerate(levels):
            sim_iters, sim_tol, max_iters, tol, patience, composition, final_pass = args
            # not shared between CLKernels: each sets its own arguments
            kkey = (id(self), self.level_ls, self.level_vw, self.level_options)
            kernel = dev.k_level.get(kkey)
            if kernel is None:  # one kernel object per level: its arguments stay set between fits
                if dev.robust is None:
                    kernel = self.cl.Kernel(self.level_program(dev.K, dev.q), "fit_level")
                else:
                    prg = self.level_program(dev.K, dev.q, dev.robust, dev.NT, dev.reject, dev.prior)
                    kernel = self.cl.Kernel(prg, "fit_level_robust")
                dev.k_level[kkey] = kernel
            if xf is not None and xf.device is None:
                xf.device = self.upload(_f32(np.concatenate([xf.T.ravel(), xf.t])))
            xbuf = dev.consts if xf is None else xf.device  # (unused on the last level)
            rbuf = scratch if dev.robust is not None else None
            # the arguments are those of the last launch of this kernel unless the batch's layout, the
            # stage's options or a buffer changed: then (only) set them again (building and setting
            # ~25 arguments costs tens of µs a launch on PoCL, a good part of a one-face fit's host time)
            sig = (n, F, li, st_w, int(out_offs[li]), args, buf, obuf, xbuf, rbuf)
            hit = dev.launches.get(kkey)
            if hit is None or hit[0] != sig:
                extra = ()
                if dev.robust is not None:
                    extra = (dev.SD, dev.Qrows, dev.Ht, dev.Gt, dev.invn, dev.perm, dev.tstart, scratch,
                             i32(ROBUST_MIN_ITERS))  # fmt: skip
                kn = 0 if xf is None else xf.T.shape[0]
                full = (
                    buf, i32(li * F * 4), i32(st_off), i32(st_w), i32(img_off),
                    dev.x0, dev.J, dev.A0, dev.RQ, dev.RQ4z, dev.consts, i32(dev.P), i32(dev.PP),
                    i32(sim_iters), f32(sim_tol), i32(max_iters), f32(tol), i32(patience),
                    i32(composition == "first_order"), i32(bool(final_pass)), xbuf, i32(kn), obuf,
                    i32(out_offs[li]), *extra,
                )  # fmt: skip
                kernel.set_args(*full)
                dev.launches[kkey] = (sig, full)  # keeps the buffers of sig alive
            if self.launch is not None:  # the GIL released while the kernel runs
                self.launch(self.queue, kernel, F * self.level_ls, self.level_ls)
            else:
                self.cl.enqueue_nd_range_kernel(self.queue, kernel, (F * self.level_ls,), (self.level_ls,))
        # the robust final pass's residual r, left in the scratch buffer: its read queued before the
        # results' (one wait for both; only each face's first row: a one-face fit reads 1/3 of the buffer)
        resid = {}
        for li, (dev, args, _) in enumerate(levels):
            if args[-1] and dev.robust is not None:
                resid[li] = self.read(scratch, (1, 1, dev.PP) if F == 1 else (F, 3, dev.PP), blocking=False)
        out = self.read(obuf, (int(out_offs[-1]),)).astype(np.float64)
        results = []
        for li, (dev, args, _) in enumerate(levels):
            K, q = dev.K, dev.q
            o = out[out_offs[li] : out_offs[li + 1]].reshape(F, widths[li])
            res = LevelResult(
                o[:, :K].copy(),
                o[:, K + q + 1].astype(np.int64),
                _STOP_NAMES[o[:, K + q + 2].astype(np.int64)],
                o[:, K + q + 3] != 0,
                o[:, K + q + 4] != 0,
            )
            if args[-1]:  # final_pass
                res.qe, res.ee = o[:, K : K + q].copy(), o[:, K + q].copy()
                if dev.robust is not None:  # σ, and the residual r left in the scratch buffer
                    res.sigma = o[:, K + q + 5].copy()
                    res.residual = resid[li][:, 0, : dev.P].astype(np.float64)
            results.append(res)
        return results


# ============================================================================
# Precompute


@dataclass
class LevelData:
    """Everything the iteration needs for one level (host side, float64)."""

    level: FitLevel
    P: int
    PP: int
    K: int
    x0: np.ndarray  # (2, P) reference pixel centres
    J: np.ndarray  # (K, 2, P)
    SD: np.ndarray  # (K, P) projected-out steepest-descent images
    H: np.ndarray  # (K, K)
    R: np.ndarray  # (K, P) update matrix
    Q: np.ndarray  # (P, q) orthonormal basis of span{1, A0, A}
    sim: np.ndarray  # (4, 4): raw similarity coefficients (scale-1, rotation, tx, ty) = sim @ c[:4]
    R4: np.ndarray | None = None  # (4, P) update matrix of the similarity alone (the similarity-first stage)
    device: object = None  # _CLLevel when the OpenCL backend is used
    robust: str | None = None  # the robust error function (ROBUST), None: least squares
    reject: float = ROBUST_TRIANGLE_MIN  # robust: triangles of a lower mean weight are occluded (robust_reject_ref)
    prior: float = ROBUST_SHAPE_PRIOR  # robust: the shape modes' prior μ (robust_step_ref)

    def __post_init__(self):
        a0 = np.asarray(self.level.A0, dtype=np.float64)
        self.a0_sq = float(np.sum(a0 * a0))
        self.a0_sum = float(np.sum(a0))
        self.a0_var = float(np.sum((a0 - a0.mean()) ** 2))  # ‖A0‖² − (1ᵀA0)²/P
        self.q_one = self.Q.sum(axis=0)  # Qᵀ1
        self.q_a0 = self.Q.T @ a0  # QᵀA0
        self.q_A = self.Q.T @ np.asarray(self.level.A, dtype=np.float64)  # QᵀA: λ = (QᵀA)ᵀ(Qᵀe)
        self.RQ = np.ascontiguousarray(np.concatenate([self.R, self.Q.T]))  # (K + q, P): one reduction per iteration
        self.RQ4 = np.ascontiguousarray(np.concatenate([self.R4, self.Q.T]))
        B = np.asarray(self.level.basis, dtype=np.float64)
        omega_b = np.empty_like(B)  # Ω B: (x, y) -> (−y, x) for every landmark
        omega_b[0::2] = -B[1::2]
        omega_b[1::2] = B[0::2]
        self.rot = B.T @ omega_b  # (K, K)
        sd = np.asarray(self.level.shape_sd, dtype=np.float64)
        self.inv_sd2 = np.where(sd > 0, 1.0 / np.maximum(sd, 1e-300) ** 2, 0.0)  # 1 / sd_k² (0: no prior)
        if self.robust is not None:
            if self.robust not in ROBUST:
                raise ValueError(f"robust must be one of {ROBUST}, got {self.robust!r}")
            # per mesh triangle t: H_t = Σ_{x∈t} SD(x) SD(x)ᵀ (Σ_t H_t = H) and 1 / its pixel count
            tri = np.asarray(self.level.pixel_tri, dtype=np.int64)
            NT = len(canonical_template().triangles)
            self.Ht = np.zeros((NT, self.K, self.K))
            self.Gt = np.zeros((NT, self.nq, self.nq))  # Q_tᵀQ_t (Σ_t = I)
            order = np.argsort(tri, kind="stable")
            n = np.bincount(tri, minlength=NT)
            start = np.concatenate([[0], np.cumsum(n)])
            for t in np.flatnonzero(n):
                sd = self.SD[:, order[start[t] : start[t + 1]]]
                self.Ht[t] = sd @ sd.T
                qt = self.Q[order[start[t] : start[t + 1]]]
                self.Gt[t] = qt.T @ qt
            self.tri_order, self.tri_start = order, start  # pixels grouped by triangle (the kernel's sums)
            n = n.astype(np.float64)
            self.inv_count = np.where(n > 0, 1.0 / np.maximum(n, 1.0), 0.0)

    @property
    def nq(self) -> int:
        return self.Q.shape[1]


def _frame_inputs(level: FitLevel):
    h, w = level.frame_shape
    pix = np.asarray(level.pixel_index, dtype=np.int64)
    a0img = np.zeros(h * w)
    a0img[pix] = level.A0
    mask = np.zeros(h * w, dtype=bool)
    mask[pix] = True
    tris = canonical_template().triangles
    tri_v = tris[np.asarray(level.pixel_tri)]  # (P, 3)
    return a0img.reshape(h, w), mask.reshape(h, w), pix, tri_v


def appearance_span(level: FitLevel) -> np.ndarray:
    """Orthonormal ``Q`` (P, q) spanning ``{1, A0, A_1..m}`` (QR, dependent columns dropped)."""
    P = level.n_pixels
    M = np.concatenate([np.ones((P, 1)), level.A0[:, None], np.asarray(level.A, dtype=np.float64)], axis=1)
    q, r = np.linalg.qr(M)
    d = np.abs(np.diag(r))
    keep = d > 1e-9 * max(d.max(), 1e-300)
    return np.ascontiguousarray(q[:, keep])


def similarity_coefficients(level: FitLevel) -> np.ndarray:
    """``G`` (4, 4) with ``[a, b, tx, ty] = G c[:4]`` where the similarity part
    ``s0 + B[:, :4] c[:4]`` equals ``(1 + a) s0 + b rot90(s0) + t`` (rotation and
    scale about the origin of the level's coordinates)."""
    s0 = np.asarray(level.s0, dtype=np.float64)
    raw = np.stack(
        [s0.ravel(), np.stack([-s0[:, 1], s0[:, 0]], 1).ravel(), np.tile([1.0, 0.0], 68), np.tile([0.0, 1.0], 68)],
        axis=1,
    )
    B4 = np.asarray(level.basis[:, :4], dtype=np.float64)
    G, *_ = np.linalg.lstsq(raw, B4, rcond=None)
    if np.abs(raw @ G - B4).max() > 1e-6 * max(np.abs(B4).max(), 1.0):
        raise ValueError("the first 4 basis columns do not span the similarity transforms of s0")
    return G


def _inv_hessian(H: np.ndarray) -> np.ndarray:
    H = 0.5 * (H + H.T)
    return np.linalg.inv(H)


def precompute(level: FitLevel, kernels: CLKernels | None = None, robust: str | None = None,
               reject: float = ROBUST_TRIANGLE_MIN, prior: float = ROBUST_SHAPE_PRIOR) -> LevelData:  # fmt: skip
    """The per-level precompute: numpy references, or the OpenCL kernels when
    ``kernels`` is given (device buffers in ``.device``, host copies in float64).
    ``robust``: also the per-triangle Hessians of the robust fit (:func:`robust_step_ref`);
    ``reject``: its occluded triangles' threshold (:func:`robust_reject_ref`), ``prior`` its shape
    prior (:func:`robust_step_ref`)."""
    a0img, mask, pix, tri_v = _frame_inputs(level)
    basis = np.asarray(level.basis, dtype=np.float64)
    P, K = level.n_pixels, basis.shape[1]
    PP = _pad_to(P)
    w = level.frame_shape[1]
    x0 = np.stack([pix % w, pix // w]).astype(np.float64)
    Q = appearance_span(level)
    G = similarity_coefficients(level)
    if kernels is None:
        J, SD = sd_images_ref(a0img, mask, pix, tri_v, level.pixel_bary, basis)
        QtSD = row_dots_ref(Q.T, SD)  # (K, q): [k, j] = Q_j . SD_k
        SD = combine_rows_ref(SD, Q.T, -QtSD, 1.0)
        H = row_dots_ref(SD, SD)
        R = combine_rows_ref(None, SD, _inv_hessian(H), 0.0)
        R4 = combine_rows_ref(None, SD[:4], _inv_hessian(H[:4, :4]), 0.0)
        return LevelData(level, P, PP, K, x0, J, SD, H, R, Q, G, R4, robust=robust, reject=reject, prior=prior)
    dev = _CLLevel(kernels, level, a0img, mask, pix, tri_v, basis, x0, Q)
    ld = LevelData(level, P, PP, K, x0, dev.J_host, dev.SD_host, dev.H, dev.R_host, Q, G, dev.R4_host, device=dev,
                   robust=robust, reject=reject, prior=prior)  # fmt: skip
    with kernels.lock:
        dev.consts = kernels.upload(level_consts(ld))
        if robust is not None:
            dev.robust_buffers(kernels, ld)
    return ld


def level_consts(ld: LevelData) -> np.ndarray:
    """The ``consts`` buffer of kernel ``fit_level`` (float32): basis (136, K), ``BᵀΩB`` (K, K),
    similarity rows 0 and 1 (2, 4), ``Qᵀ1``, ``QᵀA0``, ``‖A0 − mean A0‖²``, ``1ᵀA0``, ``P``, similarity
    rows 2 and 3 (2, 4; the kernel's closed-form similarity displacement), ``1 / sd_k²`` of the
    shape modes (K − 4; the robust step's prior)."""
    parts = [
        np.asarray(ld.level.basis, dtype=np.float64).ravel(),
        ld.rot.ravel(),
        ld.sim[:2].ravel(),
        ld.q_one,
        ld.q_a0,
        [ld.a0_var, ld.a0_sum, float(ld.P)],
        ld.sim[2:].ravel(),
        ld.inv_sd2,
    ]
    return _f32(np.concatenate([np.ravel(p) for p in parts]))


def _padded(a: np.ndarray, PP: int) -> np.ndarray:
    """Rows of ``a`` (..., P) zero-padded to PP, float32."""
    a = np.asarray(a, dtype=np.float32)
    out = np.zeros(a.shape[:-1] + (PP,), dtype=np.float32)
    out[..., : a.shape[-1]] = a
    return out


class _CLLevel:
    """Device buffers of one level, built by the precompute kernels."""

    def __init__(self, kern: CLKernels, level, a0img, mask, pix, tri_v, basis, x0, Q):
        P, K = level.n_pixels, basis.shape[1]
        PP = _pad_to(P)
        h, w = level.frame_shape
        self.P, self.PP, self.K = P, PP, K
        with kern.lock:
            J, SD = kern.sd_images(a0img, mask, pix, tri_v, level.pixel_bary, basis, w, h, P, PP, K)
            q = Q.shape[1]
            Qrows = kern.upload(_padded(Q.T, PP))
            QtSD = kern.read(kern.row_dots(Qrows, SD, q, K, PP), (K, q)).astype(np.float64)
            SDpo = kern.combine_rows(SD, Qrows, -QtSD, 1.0, K, PP)
            H = kern.read(kern.row_dots(SDpo, SDpo, K, K, PP), (K, K)).astype(np.float64)
            self.H = H
            R = kern.combine_rows(SDpo, SDpo, _inv_hessian(H), 0.0, K, PP)
            R4 = kern.combine_rows(SDpo, SDpo, _inv_hessian(H[:4, :4]), 0.0, 4, PP)  # rows 0..3 of SD only
            self.x0 = kern.upload(_padded(x0, PP))
            self.A0 = kern.upload(_padded(level.A0, PP))
            self.J, self.R, self.SD = J, R, SDpo
            self.J_host = kern.read(J, (K, 2, PP))[:, :, :P].astype(np.float64)
            self.SD_host = kern.read(SDpo, (K, PP))[:, :P].astype(np.float64)
            self.R_host = kern.read(R, (K, PP))[:, :P].astype(np.float64)
            # [R; Qᵀ] in one buffer: the per-iteration reduction gives Δc and Qᵀe together
            self.RQ = kern.empty(4 * (K + q) * PP)
            kern.cl.enqueue_copy(kern.queue, self.RQ, R, byte_count=4 * K * PP)
            kern.cl.enqueue_copy(kern.queue, self.RQ, Qrows, byte_count=4 * q * PP, dst_offset=4 * K * PP)
            self.RQ4 = kern.empty(4 * (4 + q) * PP)
            kern.cl.enqueue_copy(kern.queue, self.RQ4, R4, byte_count=4 * 4 * PP)
            kern.cl.enqueue_copy(kern.queue, self.RQ4, Qrows, byte_count=4 * q * PP, dst_offset=4 * 4 * PP)
            # fit_level: [R4; 0; Qᵀ] (the similarity stage with the full stage's row count) and the
            # small constants of the composition, the landmark moves and the quality score
            self.q = q
            self.k_level: dict = {}  # fit_level kernel objects by (CLKernels, work-group size, vector width)
            self.launches: dict = {}  # by the same key: (what their arguments were last set from, those arguments)
            self.RQ4z = kern.upload(np.zeros((K + q) * PP, dtype=np.float32))
            kern.cl.enqueue_copy(kern.queue, self.RQ4z, R4, byte_count=4 * 4 * PP)
            kern.cl.enqueue_copy(kern.queue, self.RQ4z, Qrows, byte_count=4 * q * PP, dst_offset=4 * K * PP)
            self.R4_host = kern.read(R4, (4, PP))[:, :P].astype(np.float64)
            self.Qrows = Qrows
            self._keep = (Qrows, R4)
        self.robust = None

    def robust_buffers(self, kern: CLKernels, ld: LevelData) -> None:
        """The robust kernel's constants (``ld.robust`` set): per-triangle Hessians and
        ``Q_tᵀQ_t`` transposed to (entries, triangles padded to 8), 1 / pixel counts, the
        pixels grouped by triangle."""
        NT = len(ld.Ht)
        NTP = -(-NT // 8) * 8

        def cols(a):  # (NT, n, n) -> (n * n, NTP)
            out = np.zeros((a.shape[1] * a.shape[2], NTP), dtype=np.float32)
            out[:, :NT] = a.reshape(NT, -1).T
            return out

        invn = np.zeros(NTP, dtype=np.float32)
        invn[:NT] = ld.inv_count
        self.NT, self.NTP = NT, NTP
        self.Ht = kern.upload(cols(ld.Ht))
        self.Gt = kern.upload(cols(ld.Gt))
        self.invn = kern.upload(invn)
        self.perm = kern.upload(_i32(ld.tri_order))
        self.tstart = kern.upload(_i32(ld.tri_start))
        self.robust = ld.robust
        self.reject, self.prior = ld.reject, ld.prior


# ============================================================================
# Fitting


@dataclass
class FitResult:
    """One fitted face (image coordinates of the input image)."""

    shape: np.ndarray  # (68, 2)
    params: np.ndarray  # (K,) fine-level parameters c (similarity first)
    shape_params: np.ndarray  # (n,) similarity-free shape parameters (Procrustes-aligned to s0)
    appearance: np.ndarray  # (m,) λ = Aᵀ(I(W) − A0) at the fine level
    quality: float  # normalised residual, 0 (perfect) .. 1; lower is better
    iterations: int  # total over levels
    level_iterations: tuple[int, ...] = field(default=())  # per level, coarse first
    converged: bool = False  # the fine level stopped at the tolerance or at a residual minimum
    diverged: bool = False  # parameters became non-finite
    shape_sigmas: np.ndarray | None = None  # shape_params / shape_sd (the ±3σ test)
    stop: str = ""  # why the fine level stopped: tolerance, stalled, max_iters, diverged
    restarts: int = 0  # restarts tried (the first fit's residual was above the model's threshold)
    # robust fits: ``quality`` is the robust score (robust_quality_ref), ``plain_quality`` the least-squares one
    plain_quality: float | None = None
    robust_scale: float | None = None  # σ = 1.4826 median |r| at the fine level (grey levels)
    residual: np.ndarray | None = None  # (P,) r = e − QQᵀe on the fine level's reference pixels


def _crop_box(shape: np.ndarray, img_h: int, img_w: int, margin: float, f: int) -> tuple[int, int, int, int]:
    """Crop ``(x0, y0, x1, y1)`` around ``shape`` with ``margin`` × its size,
    origin and size multiples of ``f``, inside the image, at least 2f wide."""
    s = np.asarray(shape, dtype=np.float64)
    if not np.all(np.isfinite(s)):
        s = np.array([[0.0, 0.0], [img_w - 1.0, img_h - 1.0]])
    lo, hi = s.min(axis=0), s.max(axis=0)
    m = margin * float(max(hi - lo)) + 2.0 * f
    wf, hf = (img_w // f) * f, (img_h // f) * f
    if wf < 2 * f or hf < 2 * f:  # a tiny image: use it all
        return 0, 0, img_w, img_h
    x0 = int(math.floor((lo[0] - m) / f)) * f
    y0 = int(math.floor((lo[1] - m) / f)) * f
    x1 = int(math.ceil((hi[0] + m) / f)) * f
    y1 = int(math.ceil((hi[1] + m) / f)) * f
    x0, y0 = min(max(x0, 0), wf - 2 * f), min(max(y0, 0), hf - 2 * f)
    x1, y1 = min(max(x1, x0 + 2 * f), wf), min(max(y1, y0 + 2 * f), hf)
    return x0, y0, x1, y1


_GREY = np.array([[0.299, 0.587, 0.114]], dtype=np.float32)


def _grey(img: np.ndarray) -> np.ndarray:
    """:func:`pyengine.aam.model.to_grey` (Rec. 601 weights), float32, fast for uint8 RGB."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] >= 3 and a.dtype == np.uint8:
        import cv2

        # the RGB channels as a contiguous float32 image, then the weighted sum: for RGBA (the
        # pipeline's frames) cv2 drops the alpha first (uint8, GIL released) so that the cast runs on
        # contiguous pixels (numpy's cast of the strided 3-of-4 channels was ~0.35 ms of a 480p fit;
        # RGB crops cast fast as they are); the same float32 values go into the same transform
        rgb = cv2.cvtColor(a, cv2.COLOR_RGBA2RGB) if a.shape[2] == 4 else a[..., :3]
        g = cv2.transform(np.ascontiguousarray(rgb, dtype=np.float32), _GREY)
        return g.reshape(a.shape[:2])
    return to_grey(a).astype(np.float32)


def _at_least_2x2(img: np.ndarray) -> np.ndarray:
    """float32, C-contiguous, edge-padded to 2x2 at least (the bilinear cell needs two pixels)."""
    h, w = img.shape
    if h < 2 or w < 2:
        img = np.pad(img, ((0, max(0, 2 - h)), (0, max(0, 2 - w))), mode="edge")
    return np.ascontiguousarray(img, dtype=np.float32)


def _reused(pool: dict, name: str, shape: tuple) -> np.ndarray:
    """A C-contiguous float32 array of ``shape`` on a buffer of ``pool`` reused between calls (grown
    as needed): no fresh allocation (and page faults) a frame."""
    n = math.prod(shape)
    buf = pool.get(name)
    if buf is None or buf.size < n:
        buf = pool[name] = np.empty(max(n, 2 * (buf.size if buf is not None else 0)), np.float32)
    return buf[:n].reshape(shape)


#: The crop margin (× the face size, each side) of a fit from a start near the answer
#: (``Fitter.fit_batch(near=True)``: the tracker's start from the previous frame's fit; the default
#: ``crop_margin`` 0.3 leaves room for starts far from the face). On the real clips the tracks are the
#: same (fits within 0.01 px, the same frames re-detected) and the crop of the woman's 224 px face has
#: ~30 % fewer pixels to grey, resize, blur and upload. (Dropping the similarity-only stage for such
#: starts too was tried: 5 more re-detections on the woman's clip.)
NEAR_CROP_MARGIN = 0.15


#: The restarts' starts: the first start scaled by ``s`` and turned by ``deg`` degrees about its
#: centre (the corners and edges of ±8 % scale × ±8°; measured with ``pyengine bench track``'s
#: basin: the woman 92.0 % → 94.1 %, ``basin.*.restarts``).
RESTARTS = ((0.92, 0.0), (1.08, 0.0), (1.0, -8.0), (1.0, 8.0), (0.92, -8.0), (0.92, 8.0), (1.08, -8.0), (1.08, 8.0))


def restart_starts(shape: np.ndarray) -> np.ndarray:
    """The restarts' start shapes (len(RESTARTS), 68, 2) from one start ``shape`` (image coordinates)."""
    s = np.asarray(shape, dtype=np.float64)
    c = s.mean(axis=0)
    out = np.empty((len(RESTARTS), 68, 2))
    for i, (sc, deg) in enumerate(RESTARTS):
        a = math.radians(deg)
        r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        out[i] = (s - c) @ r.T * sc + c
    return out


class Fitter:
    """Coarse-to-fine project-out IC fitting of one model (or one level).

    ``backend``: ``"opencl"``, ``"numpy"`` or ``"auto"`` (OpenCL when a
    usable device exists, else numpy after saying so once). ``"opencl"``
    never falls back: with no usable device it raises
    :class:`~pyengine.errors.OpenCLDeviceError` (exit 17). ``device`` names
    the OpenCL device (see :func:`pyengine.aam.opencl.get_context`).
    :attr:`backend` is the backend that runs. ``restarts``: refit from :data:`RESTARTS`
    variations of the start when the first fit scores above ``restart_quality`` (default: the
    model's calibrated threshold; none for a bare :class:`FitLevel`). ``robust``: the robust error
    function of the finest ``robust_levels`` levels (:data:`ROBUST`), the mesh triangles of a mean
    weight below ``robust_reject`` occluded as a whole (:func:`robust_reject_ref`; 0: off), the
    shape modes held by a Gaussian prior of weight ``robust_prior`` (:func:`robust_step_ref`; 0: off).
    """

    def __init__(
        self,
        model: Model | FitLevel,
        backend: str = "auto",
        device: str | None = None,
        max_iters: int | tuple[int, ...] = 30,
        tol: float = 0.05,
        coarse_tol: float = 0.2,
        composition: str = "similarity",
        crop_margin: float = 0.3,
        patience: int = 3,
        similarity_first: bool = True,
        robust: str | None = None,
        robust_levels: int = ROBUST_LEVELS,
        robust_reject: float = ROBUST_TRIANGLE_MIN,
        robust_prior: float = ROBUST_SHAPE_PRIOR,
        restarts: bool = False,
        restart_quality: float | None = None,
        near_crop_margin: float = NEAR_CROP_MARGIN,
        fine_patience: int | None = None,
    ):
        if isinstance(model, FitLevel):
            self.levels = [model]
            self.model = None
        else:
            self.levels = list(model.levels)
            self.model = model
        if not self.levels:
            raise ValueError("the model has no fitting levels")
        if composition not in COMPOSITIONS:
            raise ValueError(f"composition must be one of {COMPOSITIONS}, got {composition!r}")
        if backend not in ("auto",) + BACKENDS:
            raise ValueError(f"backend must be auto, numpy or opencl, got {backend!r}")
        self.kernels = None
        if backend in ("auto", "opencl"):
            from .opencl import get_context

            cq = get_context(device, required=backend == "opencl")
            if cq is not None:  # else (auto) get_context said once that numpy it is
                self.kernels = _shared_kernels(*cq)
        if robust not in ROBUST:
            raise ValueError(f"robust must be one of {ROBUST}, got {robust!r}")
        self.robust = robust
        self.backend = "opencl" if self.kernels is not None else "numpy"
        self.data = [
            precompute(lv, self.kernels, robust if li < robust_levels else None, robust_reject, robust_prior)
            for li, lv in enumerate(self.levels)
        ]
        n = len(self.levels)
        mi = (max_iters,) * n if isinstance(max_iters, int) else tuple(max_iters)
        if len(mi) != n:
            raise ValueError(f"max_iters needs {n} values (fine first), got {len(mi)}")
        self.max_iters = mi  # fine first, like levels
        self.tol = float(tol)
        self.coarse_tol = float(coarse_tol)
        self.composition = composition
        self.crop_margin = float(crop_margin)
        # fits from a start near the answer (fit_batch(near=True): the tracker's start from the previous
        # frame's fit): a smaller crop
        self.near_crop_margin = float(near_crop_margin)
        self.patience = int(patience)
        # the fine level's own patience (None: ``patience``; the tracker's: pyengine.aam.track.FINE_PATIENCE)
        self.fine_patience = self.patience if fine_patience is None else int(fine_patience)
        self.similarity_first = bool(similarity_first)
        # restarts (the basin, issue 12): a face whose first fit scores above the model's calibrated
        # residual threshold (the one the tracker rejects fits by) is fitted again from RESTARTS
        # (scale, rotation) variations of its start, and keeps the fit with the lowest residual
        if restart_quality is None and restarts and self.model is not None:
            restart_quality = self.model.max_robust_quality if robust else self.model.max_quality
        self.restart_quality = float(restart_quality) if restarts and restart_quality is not None else None
        scales = [lv.image_scale for lv in self.levels]
        self._factor = max(1, int(round(1.0 / min(scales))))
        # level li's parameters to level li − 1's (coarse to fine)
        self._transfers = [None] + [LevelTransfer.between(self.levels[i], self.levels[i - 1]) for i in range(1, n)]

    # ------------------------------------------------------------------ helpers
    def project(self, li: int, shape_level: np.ndarray) -> np.ndarray:
        """Parameters ``c = Bᵀ(s − s0)`` of level-coordinate shapes (..., 68, 2)."""
        lv = self.levels[li]
        d = np.asarray(shape_level, dtype=np.float64) - lv.s0
        return d.reshape(d.shape[:-2] + (136,)) @ lv.basis

    def shape_of(self, li: int, c: np.ndarray) -> np.ndarray:
        lv = self.levels[li]
        c = np.asarray(c, dtype=np.float64)
        return lv.s0 + (c @ lv.basis.T).reshape(c.shape[:-1] + (68, 2))

    def compose(self, li: int, c: np.ndarray, dc: np.ndarray) -> np.ndarray:
        """The inverse-compositional update of parameters ``c`` (F, K) by ``Δc`` (:func:`compose_ref`)."""
        return compose_ref(self.data[li], c, dc, self.composition)

    def shape_params(self, li: int, shape_level: np.ndarray) -> np.ndarray:
        """Similarity-free shape parameters: the shape aligned to ``s0`` by the
        best similarity, projected on the PCA columns."""
        from .model import align_to

        lv = self.levels[li]
        aligned = align_to(shape_level, lv.s0)
        return (aligned - lv.s0).ravel() @ lv.basis[:, 4:]

    def _level_images(self, images, shapes, margin: float | None = None) -> tuple[list, np.ndarray]:
        """Per face: crop origin and one float32 level image per level (fine first); the crop
        ``margin`` × the face size each side (default ``crop_margin``)."""
        out, origins = [], np.zeros((len(images), 2))
        f = self._factor
        margin = self.crop_margin if margin is None else float(margin)
        for i, (img, s) in enumerate(zip(images, shapes)):
            img = np.asarray(img)
            if img.ndim not in (2, 3):
                raise ValueError(f"image {i}: expected (H, W) or (H, W, 3), got shape {img.shape}")
            h, w = img.shape[:2]
            x0, y0, x1, y1 = _crop_box(s, h, w, margin, f)
            grey = _grey(img[y0:y1, x0:x1])
            origins[i] = (x0, y0)
            out.append(
                [_at_least_2x2(level_image(grey, lv.image_scale, lv.blur_sigma, np.float32)) for lv in self.levels]
            )
        return out, origins

    def _stage_level_images(self, images, shapes, margin: float | None, order: list[int]):
        """:meth:`_level_images` for the OpenCL backend, straight into the upload
        (:meth:`CLKernels.stage`, the levels in ``order``): the crop's float32 RGB into a reused
        buffer, its grey (the same ``cv2.transform`` as :func:`_grey`) into the upload (into the
        level image itself where a level is the full-size grey), every other level resized and
        blurred (:func:`pyengine.aam.model.level_image`'s calls) into its place there. The same
        values as :meth:`_level_images` then :meth:`CLKernels.fit_levels`' copy; ``None`` (use
        those) unless every image is uint8 RGB(A) and every level image at least 2x2."""
        import cv2

        f = self._factor
        margin = self.crop_margin if margin is None else float(margin)
        boxes, sizes = [], []
        for img, s in zip(images, shapes):
            if not (isinstance(img, np.ndarray) and img.ndim == 3 and img.dtype == np.uint8 and img.shape[2] in (3, 4)):
                return None
            x0, y0, x1, y1 = _crop_box(s, img.shape[0], img.shape[1], margin, f)
            h, w = y1 - y0, x1 - x0
            hw = []
            for li in order:
                sc = self.levels[li].image_scale
                lh, lw = (h, w) if sc == 1.0 else (max(int(round(h * sc)), 1), max(int(round(w * sc)), 1))
                if lh < 2 or lw < 2:
                    return None
                hw.append((lh, lw))
            boxes.append((x0, y0, x1, y1))
            sizes.append(hw)
        kern = self.kernels
        st = kern.stage(sizes, max(self.data[li].device.K for li in order))
        origins = np.array([(b[0], b[1]) for b in boxes], dtype=np.float64).reshape(len(boxes), 2)
        # the level that is the full-size grey itself (scale 1, no blur): the grey is written there
        direct = next((i for i, li in enumerate(order) if self.levels[li].image_scale == 1.0
                       and not self.levels[li].blur_sigma > 0), None)  # fmt: skip
        for fi, (img, (x0, y0, x1, y1)) in enumerate(zip(images, boxes)):
            h, w = y1 - y0, x1 - x0
            crop = img[y0:y1, x0:x1]
            rgb = _reused(kern._host, "rgb", (h, w, 3))
            if crop.shape[2] == 4:
                np.copyto(rgb, cv2.cvtColor(crop, cv2.COLOR_RGBA2RGB))
            else:
                np.copyto(rgb, crop)
            grey = st.view(fi, direct) if direct is not None else _reused(kern._host, "grey", (h, w))
            g = cv2.transform(rgb, _GREY, dst=grey)
            if not np.shares_memory(g, grey):  # (cv2 allocated its own output)
                grey[...] = g.reshape(h, w)
            for i, li in enumerate(order):
                if i == direct:
                    continue
                lv, dst = self.levels[li], st.view(fi, i)
                blur = lv.blur_sigma > 0
                src = grey
                if lv.image_scale != 1.0:
                    tmp = _reused(kern._host, "resized", dst.shape) if blur else dst
                    src = cv2.resize(grey, (dst.shape[1], dst.shape[0]), dst=tmp, interpolation=cv2.INTER_AREA)
                if blur:
                    src = cv2.GaussianBlur(src, (0, 0), lv.blur_sigma, dst=dst, borderType=cv2.BORDER_REPLICATE)
                elif lv.image_scale == 1.0:
                    src = grey
                if not np.shares_memory(src, dst):
                    dst[...] = src
        return st, origins

    # ------------------------------------------------------------------ fitting
    def fit(self, image: np.ndarray, initial_shape: np.ndarray, near: bool = False) -> FitResult:
        return self.fit_batch([image], [initial_shape], near)[0]

    def fit_batch(self, images, initial_shapes, near: bool = False) -> list[FitResult]:
        """Fit every ``(image, initial image-space shape)`` pair; with OpenCL every
        level of the whole batch is one launch (one work-group per face). Returns
        one :class:`FitResult` each.

        ``near``: the starts are near the answer (the tracker's start from the previous frame's
        fit): each face is cropped with ``near_crop_margin`` instead of ``crop_margin`` (fewer
        pixels to grey, resize, blur and upload). Restarts are cropped as usual."""
        F = len(images)
        if F != len(initial_shapes):
            raise ValueError(f"{F} images but {len(initial_shapes)} initial shapes")
        if F == 0:
            return []
        shapes = np.stack([np.asarray(s, dtype=np.float64).reshape(68, 2) for s in initial_shapes])
        if self.kernels is not None:
            with self.kernels.lock:
                return self._with_restarts(images, shapes, near)
        return self._with_restarts(images, shapes, near)

    def _with_restarts(self, images, shapes: np.ndarray, near: bool = False) -> list[FitResult]:
        """:meth:`_fit_batch`, then the restarts of the faces whose fit scored above
        ``restart_quality`` (all of them in one batch), each face keeping its lowest residual."""
        results = self._fit_batch(images, shapes, near)
        if self.restart_quality is None:
            return results
        redo = [f for f, r in enumerate(results) if r.diverged or not r.quality <= self.restart_quality]
        if not redo:
            return results
        starts = [restart_starts(shapes[f]) for f in redo]
        n = len(RESTARTS)
        again = self._fit_batch([images[f] for f in redo for _ in range(n)], np.concatenate(starts))
        for i, f in enumerate(redo):
            cands = [results[f]] + [r for r in again[i * n : (i + 1) * n] if not r.diverged]
            best = min(cands, key=lambda r: r.quality if np.isfinite(r.quality) else np.inf)
            best.restarts = n
            results[f] = best
        return results

    def _level_args(self, li: int) -> tuple:
        """:func:`fit_level_ref`'s stage arguments for level ``li``."""
        n = len(self.levels)
        # at the coarsest level a similarity-only stage first; coarse levels only bring the fine one in
        sim = self.max_iters[li] if (self.similarity_first and li == n - 1 and n > 1) else 0
        tol = self.tol if li == 0 else self.coarse_tol
        patience = self.fine_patience if li == 0 else self.patience
        return (sim, self.coarse_tol, self.max_iters[li], tol, patience, self.composition, li == 0)

    def _fit_batch(self, images, shapes: np.ndarray, near: bool = False) -> list[FitResult]:
        F = len(images)
        margin = self.near_crop_margin if near else None
        n_levels = len(self.levels)
        top = n_levels - 1
        order = list(reversed(range(n_levels)))  # coarse to fine
        staged = None
        if self.kernels is not None:
            staged = self._stage_level_images(images, shapes, margin, order)
        if staged is not None:
            st, origins = staged
        else:
            per_face, origins = self._level_images(images, shapes, margin)
        c = self.project(top, to_level(shapes - origins[:, None, :], self.levels[top].image_scale))
        diverged = ~np.all(np.isfinite(c), axis=1)
        c[diverged] = 0.0  # a non-finite start: nothing to fit (the kernels take finite parameters only)
        if self.kernels is None:
            levels = []
            for li in order:
                if li != top:
                    c = self._transfers[li + 1](levels[-1].c)
                    diverged = levels[-1].diverged
                r = fit_level_ref(self.data[li], [pf[li] for pf in per_face], c, diverged, *self._level_args(li))
                levels.append(r)
        else:
            plan = [(self.data[li].device, self._level_args(li), self._transfers[li]) for li in order]
            if staged is not None:
                levels = self.kernels.fit_staged(plan, st, c, diverged)
            else:
                levels = self.kernels.fit_levels(plan, [[pf[li] for li in order] for pf in per_face], c, diverged)
        iters = np.stack([r.iterations for r in levels[::-1]], axis=1)  # (F, n_levels), fine first
        r = levels[-1]
        c, diverged = r.c, r.diverged
        shapes = from_level(self.shape_of(0, c), self.levels[0].image_scale) + origins[:, None, :]
        # final texture parameters and quality at the fine level (the fine level's final pass)
        ld0, lv = self.data[0], self.levels[0]
        lam, qual = r.qe @ ld0.q_A, quality_ref(r.qe, r.ee, ld0)
        plain = qual
        if self.robust:
            qual = robust_quality_ref(r.sigma, r.qe, r.ee, ld0)
        results = []
        for f in range(F):
            sl = self.shape_of(0, c[f])
            sp = self.shape_params(0, sl) if np.all(np.isfinite(sl)) else np.full(lv.n_shape, np.nan)
            res = FitResult(
                shape=shapes[f],
                params=c[f].copy(),
                shape_params=sp,
                appearance=lam[f],
                quality=float(qual[f]),
                iterations=int(iters[f].sum()),
                level_iterations=tuple(int(v) for v in iters[f][::-1]),
                converged=bool(r.converged[f]),
                diverged=bool(diverged[f]),
                stop=str(r.stop[f]),
            )
            if self.robust:
                res.plain_quality = float(plain[f])
                res.robust_scale = float(r.sigma[f])
                res.residual = r.residual[f]
            with np.errstate(divide="ignore", invalid="ignore"):
                res.shape_sigmas = np.where(lv.shape_sd > 0, sp / lv.shape_sd, 0.0)
            results.append(res)
        return results


_kernels_cache: dict[int, CLKernels] = {}
_fitter_cache: dict[tuple, tuple] = {}
_cache_lock = threading.Lock()


def _shared_kernels(ctx, queue) -> CLKernels:
    with _cache_lock:
        k = _kernels_cache.get(ctx.int_ptr)
        if k is None:
            k = _kernels_cache[ctx.int_ptr] = CLKernels(ctx, queue)
        return k


def get_fitter(model: Model | FitLevel, backend: str = "auto", device: str | None = None, **options) -> Fitter:
    """A cached :class:`Fitter` for ``model`` (the precompute runs once per model, backend and options)."""
    key = (id(model), backend, device, tuple(sorted(options.items())))
    with _cache_lock:
        hit = _fitter_cache.get(key)
        if hit is not None and hit[0]() is model:
            return hit[1]
    fitter = Fitter(model, backend=backend, device=device, **options)
    with _cache_lock:
        _fitter_cache[key] = (weakref.ref(model), fitter)
        for k in [k for k, (ref, _) in _fitter_cache.items() if ref() is None]:
            del _fitter_cache[k]
    return fitter


def fit_batch(model: Model | FitLevel, images, initial_shapes, backend: str = "auto", device=None, **options):
    """Fit a batch of faces: ``images`` (list of (H, W[, 3]) arrays) from
    ``initial_shapes`` (image-space (68, 2) each). See :class:`Fitter`."""
    return get_fitter(model, backend, device, **options).fit_batch(images, initial_shapes)


def fit(model: Model | FitLevel, image, initial_shape, backend: str = "auto", device=None, **options) -> FitResult:
    """Fit one face; see :func:`fit_batch`."""
    return fit_batch(model, [image], [initial_shape], backend, device, **options)[0]
