"""Person-specific AAMs: training, the model file format, and inspection.

(Stage 0 of DESIGN §1, the models every later stage uses; DESIGN §3.)

The data classes below are the contract between training (this module),
fitting (``fit.py``) and transfer (``transfer.py``).

Training (:func:`train`):

1. generalised Procrustes alignment of the training shapes to the shipped
   canonical template (:func:`generalised_procrustes`);
2. the greyscale **fitting model**, one :class:`FitLevel` per pyramid level
   (Matthews & Baker, "AAMs revisited", §4.2.2): the subject's mean aligned
   shape ``s0`` drawn in its own reference frame, the 4 orthonormalised
   similarity vectors followed by the PCA eigenshapes orthogonalised against
   them, and a PCA appearance model of the training images sampled in that
   frame;
3. the RGB **synthesis model**, one :class:`ComponentModel` per component, on
   the canonical template's pixel grid (shared by all subjects).

Image pyramid convention (used by training and to be used by the fitter):
level ``k`` looks at the grey image resized by ``image_scale`` with
``cv2.INTER_AREA`` (then a light Gaussian blur of ``blur_sigma`` level pixels
when non-zero), see :func:`level_image`; a point ``p`` of the full-size image
sits at ``(p + 0.5) * image_scale - 0.5`` in the level image (pixel centres),
see :func:`to_level` / :func:`from_level`. Grey is :func:`to_grey` (float64,
0..255, Rec. 601 weights).

Model file (:func:`save_model`, :func:`load_model`): one zip archive written
by ``numpy.savez_compressed`` (every member a ``.npy`` array, no pickles). The
member ``header`` is a uint8 array holding UTF-8 JSON::

    {"format": "pyengine-aam", "format_version": 3, "markup": "ibug68",
     "name": ..., "template_sha256": ..., "component_order": [...],
     "components": {name: {"indices": [...], "n_shape_modes", "n_texture_modes",
                           "n_pixels", "shape_variance_kept", "texture_variance_kept"}},
     "levels": [{"image_scale", "blur_sigma", "frame_shape", "n_pixels",
                 "n_shape_modes", "n_appearance_modes",
                 "shape_variance_kept", "appearance_variance_kept"}, ...],
     "settings": {...}, "detector": {...} | null,
     "tracking": {"max_quality", "loo_quality": {...}, "rule"} | null,
     "identity": {"model", "descriptor": [128 floats], "n_faces", "spread", "threshold"} | null,
     "arrays": {array name: {"dtype": "<f8", "shape": [...], "sha256": ...}}}

Array members: ``mean_shape``, ``training_shapes`` (optional),
``level{k}.{s0,basis,shape_sd,pixel_index,pixel_tri,pixel_bary,A0,A,app_sd}``
and ``component.{name}.{indices,mean_shape,shape_basis,shape_sd,pixel_index,
mean_texture,texture_basis,texture_sd,texture_quantum}``. Arrays are float64
(``<f8``) or integers except (format version 3, issue 14's ≤ 5 MB files):
``level{k}.{A0,A}`` and ``component.*.mean_texture`` are float32
(``<f4``; float64 in memory, holding the float32 values), and the
eigentextures ``component.*.texture_basis`` are int16 (``<i2``, stored column
by column), each column in steps of its ``texture_quantum``
(:func:`texture_quantum`: 1/32 grey level at one standard deviation of the
mode), float32 in memory (:func:`dequantise_texture`). Training rounds every
one of these to the file's precision, so a trained model and the same model
saved and loaded are equal. (Version 2 kept the eigentextures in float32 and
the rest in float64; version 1 the eigentextures in float64.)
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
import zipfile
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputFileError, ModelFileError, TrainingError
from ..progress import Progress
from .landmarks import (
    BORDER_MARGIN,
    COMPONENT_NAMES,
    COMPONENTS,
    N_POINTS,
    beyond_margin,
    canonical_template,
    read_landmarks,
    signed_areas,
)
from .warp import rasterize, sample

FORMAT_NAME = "pyengine-aam"
#: 2: eigentextures (component texture_basis) in float32; the header gained ``tracking`` (the calibrated
#: residual thresholds) and ``identity`` (the person's face descriptor; null when not trained from a clip).
#: 3: smaller files (issue 14): the eigentextures as int16 in steps of ``texture_quantum`` (a member per
#: component, see :func:`texture_quantum`), the mean textures and the fitting levels' ``A0`` and ``A`` in
#: float32.
#: 4: the same layout; ``train --from-video`` also trains from frames whose landmarks lie just outside the
#: frame (:data:`pyengine.aam.landmarks.BORDER_MARGIN`, issue 12's basin): a clip's model changes, so
#: version 3's are retrained.
FORMAT_VERSION = 4
#: The eigentextures' step in the file: grey levels at one standard deviation of the mode (1/32: the
#: texture moves by at most 1/64 grey level per pixel and standard deviation of a mode, about float16's
#: error at the largest entries of a face's eigentextures, far below the 8-bit output's step).
TEXTURE_STEP = 1.0 / 32.0
MARKUP = "ibug68"


@dataclass
class FitLevel:
    """One pyramid level of the greyscale fitting model (DESIGN §3, §4).

    The reference frame is the subject's own mean shape ``s0`` drawn at this
    level's size. A shape in *image* coordinates of this level is
    ``s = s0 + (basis @ c).reshape(68, 2)``; columns 0..3 of ``basis`` are the
    orthonormalised similarity vectors (from s0, its 90° rotation, x and y
    translation), the rest the PCA eigenshapes orthogonalised against them.
    ``basis`` is laid out ``[x0, y0, x1, y1, ...]`` (row-major ``(68, 2)``).
    """

    image_scale: float  # this level samples the input image resized by this factor (1.0, 0.5, ...)
    s0: np.ndarray  # (68, 2) mean shape in reference-frame pixels
    basis: np.ndarray  # (136, 4 + n) orthonormal columns
    shape_sd: np.ndarray  # (n,) standard deviation of each PCA shape parameter
    frame_shape: tuple[int, int]  # (h, w) of the reference frame
    pixel_index: np.ndarray  # (P,) int64 flat indices into h*w
    pixel_tri: np.ndarray  # (P,) int32 triangle of each pixel (template.triangles)
    pixel_bary: np.ndarray  # (P, 3) float64 barycentrics
    A0: np.ndarray  # (P,) float64 mean grey appearance, 0..255 (float32 in the file)
    A: np.ndarray  # (P, m) float64 orthonormal appearance eigenvectors (float32 in the file)
    app_sd: np.ndarray  # (m,) standard deviation of each appearance parameter
    # added by training (defaults keep hand-built levels valid):
    blur_sigma: float = 0.0  # Gaussian blur (level pixels) applied after resizing, see level_image()
    shape_variance_kept: float = 1.0  # fraction of the (similarity-free) shape variance the PCA modes keep
    appearance_variance_kept: float = 1.0  # fraction of the appearance variance the modes keep

    @property
    def n_shape(self) -> int:
        return self.basis.shape[1] - 4

    @property
    def n_pixels(self) -> int:
        return int(self.pixel_index.shape[0])


@dataclass
class ComponentModel:
    """Per-component synthesis model on the canonical grid (DESIGN §3, §5).

    Shapes live in the aligned frame: the canonical template's pixel grid
    after generalised Procrustes alignment to the template.
    """

    name: str
    indices: np.ndarray  # (L,) landmark indices of the component
    mean_shape: np.ndarray  # (L, 2) mean component shape (aligned frame)
    shape_basis: np.ndarray  # (2L, n) orthonormal eigenshapes, [x0, y0, ...]
    shape_sd: np.ndarray  # (n,)
    pixel_index: np.ndarray  # (Pc,) flat indices into the canonical grid (holes excluded)
    mean_texture: np.ndarray  # (Pc, 3) float64 RGB 0..255 (float32 values: the file's precision)
    texture_basis: np.ndarray  # (3*Pc, k) float32 orthonormal eigentextures over the flattened (Pc, 3) texture
    texture_sd: np.ndarray  # (k,)
    # added by training:
    shape_variance_kept: float = 1.0
    texture_variance_kept: float = 1.0
    # the file's eigentextures: int16 (3*Pc, k) in steps of texture_quantum (k,) (texture_quantum());
    # None (hand-built components): quantised when saved
    texture_quantum: np.ndarray | None = None
    texture_int16: np.ndarray | None = None


@dataclass
class Model:
    """One subject's model file."""

    name: str
    levels: list[FitLevel]  # fine first
    components: dict[str, ComponentModel]
    mean_shape: np.ndarray  # (68, 2) mean aligned shape (canonical frame)
    settings: dict = field(default_factory=dict)  # training settings, stored in the header
    detector: dict | None = None  # Haar box -> shape calibration (detect.py), stored in the header
    training_shapes: np.ndarray | None = None  # (N, 68, 2) aligned training shapes
    tracking: dict | None = None  # the calibrated residual threshold (calibrate_quality), stored in the header
    identity: dict | None = None  # the person's face descriptor (identity.py), stored in the header

    @property
    def max_quality(self) -> float | None:
        """The residual above which a fit is not this person (calibrated at training), or None."""
        t = self.tracking or {}
        v = t.get("max_quality")
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    @property
    def max_robust_quality(self) -> float | None:
        """The same for the robust fit's score (calibrated at training), or None."""
        t = self.tracking or {}
        v = t.get("max_robust_quality")
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


# --------------------------------------------------------------------------
# Image helpers shared with the fitter


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """RGB (or grey) image -> float64 grey 0..255 (Rec. 601 weights)."""
    a = np.asarray(rgb)
    if a.ndim == 2:
        return a.astype(np.float64)
    a = a[..., :3].astype(np.float64)
    return a[..., 0] * 0.299 + a[..., 1] * 0.587 + a[..., 2] * 0.114


def level_image(grey: np.ndarray, image_scale: float, blur_sigma: float = 0.0, dtype=np.float64) -> np.ndarray:
    """The image a pyramid level looks at: ``grey`` resized by ``image_scale``
    (``cv2.INTER_AREA``), then blurred by ``blur_sigma`` level pixels, in
    ``dtype`` (training uses float64; the fitter float32)."""
    import cv2

    g = np.asarray(grey, dtype=dtype)
    if image_scale != 1.0:
        h, w = g.shape[:2]
        size = (max(int(round(w * image_scale)), 1), max(int(round(h * image_scale)), 1))
        g = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
    if blur_sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), blur_sigma, borderType=cv2.BORDER_REPLICATE)
    return g


def to_level(points: np.ndarray, image_scale: float) -> np.ndarray:
    """Full-size image coordinates -> coordinates in a level's resized image."""
    return (np.asarray(points, dtype=np.float64) + 0.5) * image_scale - 0.5


def from_level(points: np.ndarray, image_scale: float) -> np.ndarray:
    """Inverse of :func:`to_level`."""
    return (np.asarray(points, dtype=np.float64) + 0.5) / image_scale - 0.5


# --------------------------------------------------------------------------
# Training set


IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm")
LANDMARK_EXTENSIONS = (".pts", ".ljson")
MIN_IMAGES = 3


def read_image(path) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB; :class:`InputFileError` if
    it is missing, unreadable or not a decodable image."""
    import cv2

    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise InputFileError("no such file", path) from None
    except OSError as e:
        raise InputFileError(f"cannot read: {e.strerror}", path) from None
    if not data:
        raise InputFileError("empty file, not an image", path)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise InputFileError("not a readable image (corrupt or unsupported format)", path)
    return np.ascontiguousarray(img[:, :, ::-1])


def load_training_set(directory) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
    """Images (png/jpg/jpeg/ppm) with a ``.pts`` (or ``.ljson``) of the same
    stem beside each. Returns ``(images RGB uint8, shapes (68, 2) float64,
    names)`` sorted by name."""
    directory = os.fspath(directory)
    if not os.path.exists(directory):
        raise InputFileError("no such training directory", directory)
    if not os.path.isdir(directory):
        raise InputFileError("not a directory", directory)
    try:
        entries = sorted(os.listdir(directory))
    except OSError as e:
        raise InputFileError(f"cannot list directory: {e.strerror}", directory) from None
    images: dict[str, str] = {}
    marks: dict[str, str] = {}
    for fn in entries:
        full = os.path.join(directory, fn)
        if fn.startswith(".") or not os.path.isfile(full):  # hidden files (.DS_Store, ._img.png) are not data
            continue
        stem, ext = os.path.splitext(fn)
        ext = ext.lower()
        if ext in IMAGE_EXTENSIONS:
            if stem in images:
                raise TrainingError(f"two images named {stem!r} ({os.path.basename(images[stem])}, {fn})", directory)
            images[stem] = full
        elif ext in LANDMARK_EXTENSIONS:
            if stem in marks:
                raise TrainingError(
                    f"two landmark files for {stem!r} ({os.path.basename(marks[stem])}, {fn})", directory
                )
            marks[stem] = full
    for stem in sorted(marks):
        if stem not in images:
            raise TrainingError("landmark file has no image beside it (png/jpg/jpeg/ppm)", marks[stem])
    for stem in sorted(images):
        if stem not in marks:
            raise TrainingError("image has no landmark file beside it (.pts or .ljson)", images[stem])
    if len(images) < MIN_IMAGES:
        raise TrainingError(
            f"need at least {MIN_IMAGES} annotated images to train (found {len(images)}; the paper uses 13-17)",
            directory,
        )
    out_images, out_shapes, names = [], [], []
    for stem in sorted(images):
        img = read_image(images[stem])
        pts = read_landmarks(marks[stem])
        h, w = img.shape[:2]
        if beyond_margin(pts, w, h, edge=0.5):  # a chin just below the image is kept (annotate's frames)
            bad = (pts[:, 0] < -0.5) | (pts[:, 0] > w - 0.5) | (pts[:, 1] < -0.5) | (pts[:, 1] > h - 0.5)
            k = int(np.nonzero(bad)[0][0])
            raise TrainingError(
                f"{int(bad.sum())} landmark(s) outside the {w}x{h} image, by more than {BORDER_MARGIN:g} of the "
                f"outer-eye-corner distance (first: point {k + 1} at x={pts[k, 0] + 1:.1f}, y={pts[k, 1] + 1:.1f}, "
                "1-based)",
                marks[stem],
            )
        out_images.append(img)
        out_shapes.append(pts)
        names.append(stem)
    return out_images, out_shapes, names


# --------------------------------------------------------------------------
# Training configuration


@dataclass
class TrainingConfig:
    """Training settings (stored in the model header)."""

    variance: float = 0.98  # retained variance of the shape and appearance models (capped by n_images - 1 modes)
    max_shape_modes: int | None = None  # cap on fitting shape modes (None = no cap)
    max_appearance_modes: int | None = None  # cap on fitting appearance modes
    target_pixels: int = 10000  # reference-frame pixels of the fine fitting level (DESIGN: 8-12k)
    n_levels: int = 2  # fitting pyramid levels: fine, then half size each
    margin: int = 3  # reference-frame border (level pixels) around s0, room for gradients
    coarse_blur_sigma: float = 0.5  # Gaussian blur (level pixels) of the coarse levels' images
    texture_variance: float = 0.98  # retained variance of the component texture models
    max_texture_modes: int | None = None  # cap on component texture modes
    component_shape_variance: float | None = None  # retained variance of component shapes (None = ``variance``)

    def validate(self) -> None:
        def frac(name, v):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 < v <= 1.0):
                raise TrainingError(f"{name} must be in (0, 1], got {v!r}")

        def cap(name, v):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise TrainingError(f"{name} must be a non-negative integer or None, got {v!r}")

        frac("variance", self.variance)
        frac("texture_variance", self.texture_variance)
        if self.component_shape_variance is not None:
            frac("component_shape_variance", self.component_shape_variance)
        cap("max_shape_modes", self.max_shape_modes)
        cap("max_appearance_modes", self.max_appearance_modes)
        cap("max_texture_modes", self.max_texture_modes)
        if not isinstance(self.target_pixels, int) or not 200 <= self.target_pixels <= 2_000_000:
            raise TrainingError(f"target_pixels must be an integer in [200, 2000000], got {self.target_pixels!r}")
        if not isinstance(self.n_levels, int) or not 1 <= self.n_levels <= 5:
            raise TrainingError(f"n_levels must be 1..5, got {self.n_levels!r}")
        if self.target_pixels / 4 ** (self.n_levels - 1) < 50:
            raise TrainingError(f"{self.n_levels} levels leave fewer than 50 pixels at the coarsest level")
        if not isinstance(self.margin, int) or not 1 <= self.margin <= 100:
            raise TrainingError(f"margin must be 1..100 pixels, got {self.margin!r}")
        if not (math.isfinite(self.coarse_blur_sigma) and 0.0 <= self.coarse_blur_sigma <= 10.0):
            raise TrainingError(f"coarse_blur_sigma must be in [0, 10], got {self.coarse_blur_sigma!r}")


# --------------------------------------------------------------------------
# Procrustes


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares similarity ``x -> M x + t`` (``M = [[a, -b], [b, a]]``)
    mapping ``src`` (n, 2) onto ``dst`` (n, 2). Returns ``(M, t)``."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    x, y = src - ms, dst - md
    nrm = float((x * x).sum())
    if not nrm > 1e-12:
        raise TrainingError("degenerate shape: all landmarks coincide")
    a = float((x * y).sum()) / nrm
    b = float((x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]).sum()) / nrm
    m = np.array([[a, -b], [b, a]])
    return m, md - m @ ms


def align_to(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` moved by the similarity that best maps it onto ``dst``."""
    m, t = similarity_fit(src, dst)
    return np.asarray(src, dtype=np.float64) @ m.T + t


def generalised_procrustes(
    shapes, reference: np.ndarray, tol: float = 1e-10, max_iter: int = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised Procrustes alignment of ``shapes`` (N, n, 2) in the frame of
    ``reference``: align every shape to the reference, then iterate (mean ->
    align the mean to the reference -> realign every shape to the mean) to
    convergence. The mean of the aligned shapes is itself aligned to the
    reference. Returns ``(aligned (N, n, 2), mean (n, 2))``."""
    ref = np.asarray(reference, dtype=np.float64)
    shapes = np.asarray(shapes, dtype=np.float64)
    aligned = np.stack([align_to(s, ref) for s in shapes])
    mean = aligned.mean(axis=0)
    for _ in range(max_iter):
        mean = align_to(aligned.mean(axis=0), ref)
        new = np.stack([align_to(s, mean) for s in shapes])
        change = float(np.abs(new - aligned).max())
        aligned = new
        if change < tol:
            break
    # Least-squares alignment to the mean shrinks the mean of the aligned shapes
    # slightly; one common similarity puts that mean exactly onto the reference.
    m, t = similarity_fit(aligned.mean(axis=0), ref)
    aligned = aligned @ m.T + t
    return aligned, aligned.mean(axis=0)


# --------------------------------------------------------------------------
# PCA


def _orient(basis: np.ndarray) -> np.ndarray:
    """Deterministic eigenvector signs: the largest-magnitude entry positive."""
    if basis.shape[1] == 0:
        return basis
    k = np.argmax(np.abs(basis), axis=0)
    s = np.sign(basis[k, np.arange(basis.shape[1])])
    s[s == 0] = 1.0
    return basis * s


def pca(
    data: np.ndarray, variance: float, max_modes: int | None = None, mean: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """PCA of the rows of ``data`` (N, D) about ``mean`` (default: their mean).

    Keeps the fewest modes reaching ``variance`` of the total, at most
    ``N - 1``, ``max_modes`` and the number of non-zero eigenvalues. Returns
    ``(mean, basis (D, k) orthonormal, sd (k,), fraction of variance kept)``.
    """
    data = np.asarray(data, dtype=np.float64)
    n = data.shape[0]
    mu = data.mean(axis=0) if mean is None else np.asarray(mean, dtype=np.float64)
    x = data - mu
    if n < 2:
        return mu, np.zeros((data.shape[1], 0)), np.zeros(0), 1.0
    if x.shape[1] > 4 * n:  # wide (textures): thin QR first, then a small SVD (same result, ~2x faster)
        q, r = np.linalg.qr(x.T)
        _, sv, wt = np.linalg.svd(r.T)
        vt = wt @ q.T
    else:
        _, sv, vt = np.linalg.svd(x, full_matrices=False)
    ev = sv**2 / (n - 1)
    total = float(ev.sum())
    if not total > 0:
        return mu, np.zeros((data.shape[1], 0)), np.zeros(0), 1.0
    nonzero = int(np.count_nonzero(ev > total * 1e-12))
    cum = np.cumsum(ev) / total
    k = int(np.searchsorted(cum, variance - 1e-12)) + 1
    k = min(k, nonzero, n - 1, data.shape[1])
    if max_modes is not None:
        k = min(k, max_modes)
    basis = _orient(vt[:k].T.copy())
    params = x @ basis
    sd = params.std(axis=0, ddof=1) if k else np.zeros(0)
    kept = float(ev[:k].sum() / total)
    return mu, basis, sd, kept


# --------------------------------------------------------------------------
# Training


def similarity_basis(s0: np.ndarray) -> np.ndarray:
    """The 4 orthonormalised similarity vectors of Matthews & Baker §4.2.2
    for the mean shape ``s0`` (68, 2): ``(136, 4)``, laid out ``[x0, y0, ...]``."""
    s0 = np.asarray(s0, dtype=np.float64)
    c = s0 - s0.mean(axis=0)
    rot = np.stack([-c[:, 1], c[:, 0]], axis=1)
    tx = np.tile([1.0, 0.0], (len(s0), 1))
    ty = np.tile([0.0, 1.0], (len(s0), 1))
    vs = [v.ravel() for v in (c, rot, tx, ty)]
    q: list[np.ndarray] = []
    for v in vs:  # Gram-Schmidt (twice for numerical orthogonality)
        for _ in range(2):
            for u in q:
                v = v - (u @ v) * u
        nv = np.linalg.norm(v)
        if nv < 1e-9:
            raise TrainingError("degenerate mean shape: similarity vectors are not independent")
        q.append(v / nv)
    return np.stack(q, axis=1)


def _mesh_area(points: np.ndarray, triangles: np.ndarray) -> float:
    return float(np.abs(signed_areas(points, triangles)).sum() / 2.0)


def _face_triangles(template) -> np.ndarray:
    """The face mesh minus the hole triangles (the bare-face texture region)."""
    holes = {tuple(sorted(t)) for h in template.hole_triangles.values() for t in np.asarray(h).tolist()}
    keep = [i for i, t in enumerate(template.triangles.tolist()) if tuple(sorted(t)) not in holes]
    return template.triangles[keep]


def component_triangles(template, name: str) -> np.ndarray:
    """The triangles a component's texture covers on the canonical grid
    (``face``: the whole face mesh minus the holes)."""
    if name == "face":
        return _face_triangles(template)
    return np.asarray(template.component_triangles[name], dtype=np.int32)


def _level_frame(mean_aligned: np.ndarray, scale: float, margin: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The mean aligned shape scaled by ``scale`` about its centroid and moved
    into a frame with ``margin`` pixels of border. Returns ``(s0, frame_shape)``."""
    c = mean_aligned.mean(axis=0)
    s = (mean_aligned - c) * scale
    lo = s.min(axis=0)
    s0 = s - lo + margin
    hi = s0.max(axis=0)
    w = int(math.ceil(hi[0])) + margin + 1
    h = int(math.ceil(hi[1])) + margin + 1
    return s0, (h, w)


def _train_level(
    k: int,
    images_grey: list[np.ndarray],
    shapes: np.ndarray,
    aligned: np.ndarray,
    mean_aligned: np.ndarray,
    fine_scale: float,
    cfg: TrainingConfig,
    template,
    prog: Progress,
) -> FitLevel:
    image_scale = 0.5**k
    blur = cfg.coarse_blur_sigma if k > 0 else 0.0
    scale = fine_scale * image_scale
    s0, frame_shape = _level_frame(mean_aligned, scale, cfg.margin)
    # aligned shapes expressed in this level's frame: the same map that made s0
    centre = mean_aligned.mean(axis=0)
    offset = s0[0] - (mean_aligned[0] - centre) * scale
    in_frame = (aligned - centre) * scale + offset  # (N, 68, 2)

    # shape: similarity vectors, then PCA of the similarity-free deviations
    q = similarity_basis(s0)
    dev = in_frame.reshape(len(in_frame), -1) - s0.ravel()
    dev_free = dev - (dev @ q) @ q.T
    _, eig, _, kept = pca(dev_free, cfg.variance, cfg.max_shape_modes, mean=np.zeros(dev.shape[1]))
    eig = eig - q @ (q.T @ eig)  # re-orthogonalise against the similarity span
    if eig.shape[1]:
        eig, r = np.linalg.qr(eig)
        eig = eig * np.sign(np.diag(r))
    basis = np.concatenate([q, eig], axis=1)
    shape_sd = (dev @ eig).std(axis=0, ddof=1) if eig.shape[1] else np.zeros(0)

    # appearance in the reference frame
    raster = rasterize(s0, template.triangles, frame_shape)
    textures = np.empty((len(images_grey), raster.n_pixels))
    for i, g in enumerate(images_grey):
        img = level_image(g, image_scale, blur)
        textures[i] = sample(img, to_level(shapes[i], image_scale), template.triangles, raster)
        prog.step(f"level {k}: image {i + 1}")
    a0, a, app_sd, app_kept = pca(textures, cfg.variance, cfg.max_appearance_modes)
    return FitLevel(
        image_scale=image_scale,
        s0=s0,
        basis=basis,
        shape_sd=shape_sd,
        frame_shape=frame_shape,
        pixel_index=raster.pixel_index.astype(np.int64),
        pixel_tri=raster.tri.astype(np.int32),
        pixel_bary=raster.bary.astype(np.float64),
        A0=_f32_values(a0),
        A=_f32_values(a),
        app_sd=app_sd,
        blur_sigma=float(blur),
        shape_variance_kept=kept,
        appearance_variance_kept=app_kept,
    )


#: The calibrated residual threshold: ``clip(QUALITY_FACTOR × median leave-one-out residual, QUALITY_FLOOR,
#: QUALITY_CAP)`` (see :func:`calibrate_quality`); the robust fit's (its quality is the robust score,
#: :func:`pyengine.aam.fit.robust_quality_ref`) with the ``ROBUST_*`` constants.
QUALITY_FACTOR = 4.0
QUALITY_FLOOR = 0.2
QUALITY_CAP = 0.6
ROBUST_QUALITY_FACTOR = 3.0
ROBUST_QUALITY_FLOOR = 0.15
ROBUST_QUALITY_CAP = 0.45


def calibrate_quality(level: FitLevel, images_grey: list[np.ndarray], shapes: np.ndarray, cfg: TrainingConfig) -> dict:
    """The residual threshold above which a fit is not this model's person.

    For every training image ``i``: its fine-level texture at its annotated shape, and the
    fitter's quality score of it (``‖r‖ / ‖t − mean t‖``, ``r`` the part of ``t`` outside
    ``span{1, A0, A}``, :func:`pyengine.aam.fit.quality_ref`) under the appearance model built
    **without** image ``i`` (leave-one-out: the residual of a frame of this person the model has not
    seen). The threshold is ``QUALITY_FACTOR`` × their median, clipped to ``[QUALITY_FLOOR,
    QUALITY_CAP]`` (the cap is the tracker's old fixed threshold: a well-modelled person keeps every
    frame it tracked before). Measured on the two real clips: the man's model gets 0.46 (his own
    frames fit at ≤ 0.16, the woman's face under his model at ≥ 0.75), the woman's 0.6 (the man
    under hers at ≥ 0.89).

    The robust fit (occlusion handling) reports the robust score ``1.4826 median|r| / sd(t)``
    instead, which ignores occluders and so also part of another person's difference: its
    threshold ``max_robust_quality`` is ``ROBUST_QUALITY_FACTOR`` × the median robust score of the
    same leave-one-out residuals, clipped to ``[ROBUST_QUALITY_FLOOR, ROBUST_QUALITY_CAP]``.
    """
    template = canonical_template()
    raster = rasterize(level.s0, template.triangles, level.frame_shape)
    t = np.stack(
        [
            sample(level_image(g, level.image_scale, level.blur_sigma), to_level(s, level.image_scale),
                   template.triangles, raster)
            for g, s in zip(images_grey, shapes)
        ]
    )  # fmt: skip
    q, qr = [], []
    for i in range(len(t)):
        rest = np.delete(t, i, axis=0)
        a0, a, _, _ = pca(rest, cfg.variance, cfg.max_appearance_modes)
        basis, _ = np.linalg.qr(np.column_stack([np.ones(len(a0)), a0, a]))
        e = t[i] - t[i].mean()
        r = e - basis @ (basis.T @ e)
        den = float(np.linalg.norm(e))
        q.append(min(1.0, float(np.linalg.norm(r)) / den) if den > 1e-9 else 1.0)
        sd = den / math.sqrt(len(e))
        qr.append(min(1.0, 1.4826 * float(np.median(np.abs(r))) / sd) if sd > 1e-9 else 1.0)
    q, qr = np.asarray(q), np.asarray(qr)
    med, med_r = float(np.median(q)), float(np.median(qr))
    return {
        "max_quality": float(min(QUALITY_CAP, max(QUALITY_FLOOR, QUALITY_FACTOR * med))),
        "max_robust_quality": float(min(ROBUST_QUALITY_CAP, max(ROBUST_QUALITY_FLOOR, ROBUST_QUALITY_FACTOR * med_r))),
        "loo_quality": {"median": med, "p90": float(np.percentile(q, 90)), "max": float(q.max()), "n": int(len(q))},
        "loo_robust_quality": {"median": med_r, "p90": float(np.percentile(qr, 90)), "max": float(qr.max())},
        "rule": f"clip({QUALITY_FACTOR:g} x median leave-one-out residual, {QUALITY_FLOOR:g}, {QUALITY_CAP:g}); "
        f"robust: clip({ROBUST_QUALITY_FACTOR:g} x median, {ROBUST_QUALITY_FLOOR:g}, {ROBUST_QUALITY_CAP:g})",
    }


def train(
    images: list[np.ndarray],
    shapes: list[np.ndarray],
    cfg: TrainingConfig | None = None,
    name_hint: str | None = None,
    progress: bool = True,
    names: list[str] | None = None,
) -> Model:
    """Train a person-specific model from RGB ``images`` and their (68, 2)
    0-based landmark ``shapes`` (DESIGN §3). ``name_hint`` (a name or a
    training directory) names the subject."""
    t_start = time.perf_counter()
    cfg = TrainingConfig() if cfg is None else cfg
    cfg.validate()
    if len(images) != len(shapes):
        raise TrainingError(f"{len(images)} images but {len(shapes)} shapes")
    if len(images) < MIN_IMAGES:
        raise TrainingError(f"need at least {MIN_IMAGES} annotated images to train, got {len(images)}")
    shp = []
    for i, (img, s) in enumerate(zip(images, shapes, strict=True)):
        img = np.asarray(img)
        s = np.asarray(s, dtype=np.float64)
        if img.ndim != 3 or img.shape[2] < 3 or img.dtype != np.uint8:
            raise TrainingError(f"image {i}: expected an (H, W, 3) uint8 RGB image, got {img.dtype} {img.shape}")
        if s.shape != (N_POINTS, 2) or not np.all(np.isfinite(s)):
            raise TrainingError(f"shape {i}: expected finite (68, 2) landmarks, got {s.shape}")
        shp.append(s)
    shapes_arr = np.stack(shp)
    template = canonical_template()
    n = len(images)
    prog = Progress(1 + n * cfg.n_levels + n + len(COMPONENT_NAMES) + 1, progress, label="training", unit="steps")

    aligned, mean_aligned = generalised_procrustes(shapes_arr, template.points)
    prog.step("Procrustes alignment")

    # fine-level scale: the face mesh of s0 covers ~target_pixels
    area = _mesh_area(mean_aligned, template.triangles)
    if not area > 1.0:
        raise TrainingError("degenerate mean shape (the face mesh has no area)")
    fine_scale = math.sqrt(cfg.target_pixels / area)
    s0, fshape = _level_frame(mean_aligned, fine_scale, cfg.margin)
    got = rasterize(s0, template.triangles, fshape).n_pixels
    fine_scale *= math.sqrt(cfg.target_pixels / max(got, 1))

    grey = [to_grey(img) for img in images]
    levels = [
        _train_level(k, grey, shapes_arr, aligned, mean_aligned, fine_scale, cfg, template, prog)
        for k in range(cfg.n_levels)
    ]

    # synthesis model: RGB textures on the canonical grid, one raster per component
    rasters = {
        c: rasterize(template.points, component_triangles(template, c), template.grid_shape) for c in COMPONENT_NAMES
    }
    tex = {c: np.empty((n, rasters[c].n_pixels, 3)) for c in COMPONENT_NAMES}
    for i, img in enumerate(images):
        rgb = np.asarray(img)[..., :3]
        for c in COMPONENT_NAMES:
            tex[c][i] = sample(rgb, shapes_arr[i], component_triangles(template, c), rasters[c])
        prog.step(f"textures: image {i + 1}")
    shape_var = cfg.variance if cfg.component_shape_variance is None else cfg.component_shape_variance
    comps = {}
    for c in COMPONENT_NAMES:
        idx = np.asarray(COMPONENTS[c], dtype=np.int64)
        cs = aligned[:, idx].reshape(n, -1)
        mshape, sbasis, ssd, skept = pca(cs, shape_var)
        flat = tex[c].reshape(n, -1)
        mtex, tbasis, tsd, tkept = pca(flat, cfg.texture_variance, cfg.max_texture_modes)
        tq = texture_quantum(tbasis, tsd)
        tqi = quantise_texture(tbasis, tq)
        comps[c] = ComponentModel(
            name=c,
            indices=idx,
            mean_shape=mshape.reshape(-1, 2),
            shape_basis=sbasis,
            shape_sd=ssd,
            pixel_index=rasters[c].pixel_index.astype(np.int64),
            mean_texture=_f32_values(mtex.reshape(-1, 3)),  # the file's precision (float32)
            texture_basis=dequantise_texture(tqi, tq),  # the file's precision
            texture_sd=tsd,
            shape_variance_kept=skept,
            texture_variance_kept=tkept,
            texture_quantum=tq,
            texture_int16=tqi,
        )
        prog.step(f"component {c}")
    from .. import __version__

    name = _subject_name(name_hint)
    settings = {
        "config": asdict(cfg),
        "n_images": n,
        "image_names": list(names) if names is not None else None,
        "image_sizes": [[int(np.asarray(im).shape[0]), int(np.asarray(im).shape[1])] for im in images],
        "pyengine_version": __version__,
        "train_seconds": round(time.perf_counter() - t_start, 3),
    }
    tracking = calibrate_quality(levels[0], grey, shapes_arr, cfg)
    prog.step("done")
    prog.close()
    from .detect import calibrate  # Haar box -> shape mapping (detect.py)

    return Model(
        name=name,
        levels=levels,
        components=comps,
        mean_shape=mean_aligned,
        settings=settings,
        detector=calibrate(images, shapes_arr),
        training_shapes=aligned,
        tracking=tracking,
    )


def _subject_name(hint) -> str:
    if hint is None:
        return "subject"
    s = os.fspath(hint).rstrip("/\\")
    base = os.path.basename(s) or s
    stem, ext = os.path.splitext(base)
    if ext.lower() in (".npz", ".png", ".jpg", ".jpeg", ".ppm", ".pts"):
        base = stem
    return base or "subject"


# --------------------------------------------------------------------------
# Model file

_LEVEL_ARRAYS = {  # name: (dtype in the file, ndim); float32 members are float64 in memory
    "s0": ("<f8", 2),
    "basis": ("<f8", 2),
    "shape_sd": ("<f8", 1),
    "pixel_index": ("<i8", 1),
    "pixel_tri": ("<i4", 1),
    "pixel_bary": ("<f8", 2),  # float64: Σ bary·s0 is the pixel centre (the fitter's x0) to 1e-12 px
    "A0": ("<f4", 1),
    "A": ("<f4", 2),
    "app_sd": ("<f8", 1),
}
_COMPONENT_ARRAYS = {
    "indices": ("<i8", 1),
    "mean_shape": ("<f8", 2),
    "shape_basis": ("<f8", 2),
    "shape_sd": ("<f8", 1),
    "pixel_index": ("<i8", 1),
    "mean_texture": ("<f4", 2),
    "texture_basis": ("<i2", 2),  # quantised: texture_basis × texture_quantum (dequantise_texture)
    "texture_sd": ("<f8", 1),
    "texture_quantum": ("<f8", 1),
}
_MAX_ARRAY_BYTES = 1 << 31  # no sane model array is this large: refuse before allocating
_MAX_HEADER_BYTES = 1 << 24


def _f32_values(a) -> np.ndarray:
    """``a`` as float64 holding float32 values (what a float32 file member gives back)."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def texture_quantum(basis: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """The int16 step (k,) of each eigentexture column in the file: ``TEXTURE_STEP / sd`` (the
    texture ``basis × λ`` then moves by at most ``TEXTURE_STEP / 2`` grey levels per pixel and
    standard deviation of ``λ``), no coarser than 1/1024 of the column's peak (10 bits for a mode
    of almost no variance) and no finer than 1/32767 of it (int16)."""
    b = np.asarray(basis, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] == 0:
        return np.zeros(0 if b.ndim != 2 else b.shape[1])
    peak = np.abs(b).max(axis=0)
    sd = np.asarray(sd, dtype=np.float64)
    fine = np.where(sd > 0, TEXTURE_STEP / np.maximum(sd, 1e-300), np.inf)
    q = np.maximum(np.minimum(fine, peak / 1024.0), peak / 32767.0)
    return np.where(peak > 0, q, 1.0)


def quantise_texture(basis: np.ndarray, quantum: np.ndarray) -> np.ndarray:
    """The file's int16 eigentextures: ``round(basis / quantum)`` column by column."""
    b = np.asarray(basis, dtype=np.float64)
    return np.clip(np.round(b / np.asarray(quantum, dtype=np.float64)), -32767, 32767).astype(np.int16)


def dequantise_texture(q: np.ndarray, quantum: np.ndarray) -> np.ndarray:
    """The eigentextures in memory (float32) from the file's int16 ones: ``q × quantum``, made
    orthonormal again by the nearest orthonormal matrix (the polar factor ``B (BᵀB)^-½``; the
    quantisation leaves ``BᵀB`` off the identity by ~1e-4, the correction is of the quantisation's
    size), so the transfer's projections ``Bᵀt`` and maps ``B_Oᵀ B_I`` stay exact for a model with
    itself. Training applies the same to its PCA basis, so trained and loaded models are equal."""
    b = np.asarray(q, dtype=np.float64) * np.asarray(quantum, dtype=np.float64)
    if b.ndim == 2 and b.shape[1]:
        w, v = np.linalg.eigh(b.T @ b)
        if w.min() > 0.5:  # (a degenerate basis, e.g. a zero column, is left as it is)
            b = b @ ((v / np.sqrt(w)) @ v.T)
    return b.astype(np.float32)


def template_digest() -> str:
    """sha256 of the canonical template (points, grid, mesh) a model was trained against."""
    t = canonical_template()
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(t.points, dtype="<f8").tobytes())
    h.update(np.asarray(t.grid_shape, dtype="<i8").tobytes())
    h.update(np.ascontiguousarray(t.triangles, dtype="<i4").tobytes())
    return h.hexdigest()


def _sha256(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _jsonable(x, where: str = "value"):
    """Plain JSON types from dicts/lists/numpy values (for settings, detector)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v, where) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist(), where)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        if not math.isfinite(v):
            raise ValueError(f"{where}: non-finite number {v!r} cannot be stored in the model header")
        return v
    if x is None or isinstance(x, str):
        return x
    raise ValueError(f"{where}: {type(x).__name__} cannot be stored in the model header")


def _model_arrays(model: Model) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {"mean_shape": np.ascontiguousarray(model.mean_shape, dtype="<f8")}
    if model.training_shapes is not None:
        arrays["training_shapes"] = np.ascontiguousarray(model.training_shapes, dtype="<f8")
    for k, lv in enumerate(model.levels):
        for name, (dt, _) in _LEVEL_ARRAYS.items():
            arrays[f"level{k}.{name}"] = np.ascontiguousarray(getattr(lv, name), dtype=dt)
    for c, cm in model.components.items():
        tq, tqi = cm.texture_quantum, cm.texture_int16
        if tq is None or tqi is None or not np.array_equal(dequantise_texture(tqi, tq), cm.texture_basis):
            # hand-built, or texture_basis replaced since: quantise what is in memory
            tq = texture_quantum(cm.texture_basis, cm.texture_sd)
            tqi = quantise_texture(cm.texture_basis, tq)
        for name, (dt, _) in _COMPONENT_ARRAYS.items():
            if name == "texture_basis":  # column by column in the file (Fortran order): it deflates better
                arrays[f"component.{c}.{name}"] = np.asfortranarray(tqi)
            elif name == "texture_quantum":
                arrays[f"component.{c}.{name}"] = np.ascontiguousarray(tq, dtype=dt)
            else:
                arrays[f"component.{c}.{name}"] = np.ascontiguousarray(getattr(cm, name), dtype=dt)
    return arrays


def save_model(model: Model, path) -> None:
    """Write ``model`` as one ``.npz`` file (see the module docstring), via a
    temporary name and ``os.replace`` so a failure never leaves a half file."""
    path = os.fspath(path)
    arrays = _model_arrays(model)
    for name, a in arrays.items():
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(f"model array {name} has non-finite values")
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "markup": MARKUP,
        "n_points": N_POINTS,
        "name": str(model.name),
        "template_sha256": template_digest(),
        "component_order": list(model.components),
        "components": {
            c: {
                "indices": [int(i) for i in np.asarray(cm.indices)],
                "n_shape_modes": int(cm.shape_basis.shape[1]),
                "n_texture_modes": int(cm.texture_basis.shape[1]),
                "n_pixels": int(np.asarray(cm.pixel_index).shape[0]),
                "shape_variance_kept": float(cm.shape_variance_kept),
                "texture_variance_kept": float(cm.texture_variance_kept),
            }
            for c, cm in model.components.items()
        },
        "levels": [
            {
                "image_scale": float(lv.image_scale),
                "blur_sigma": float(lv.blur_sigma),
                "frame_shape": [int(lv.frame_shape[0]), int(lv.frame_shape[1])],
                "n_pixels": lv.n_pixels,
                "n_shape_modes": lv.n_shape,
                "n_appearance_modes": int(lv.A.shape[1]),
                "shape_variance_kept": float(lv.shape_variance_kept),
                "appearance_variance_kept": float(lv.appearance_variance_kept),
            }
            for lv in model.levels
        ],
        "settings": _jsonable(model.settings, "settings"),
        "detector": None if model.detector is None else _jsonable(model.detector, "detector"),
        "tracking": None if model.tracking is None else _jsonable(model.tracking, "tracking"),
        "identity": None if model.identity is None else _jsonable(model.identity, "identity"),
        "arrays": {
            name: {"dtype": a.dtype.str, "shape": list(a.shape), "sha256": _sha256(a)} for name, a in arrays.items()
        },
    }
    blob = np.frombuffer(json.dumps(header, indent=1, allow_nan=False).encode("utf-8"), dtype=np.uint8)
    d = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(d, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, header=blob, **arrays)
        os.replace(tmp, path)
    except OSError as e:
        raise InputFileError(f"cannot write model file: {e.strerror or e}", path) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class _Reader:
    """Reads and checks the members of a model archive."""

    def __init__(self, zf: zipfile.ZipFile, path: str):
        self.zf = zf
        self.path = path
        self.members = {}
        for info in zf.infolist():
            if info.filename.endswith(".npy"):
                self.members[info.filename[:-4]] = info

    def fail(self, msg: str) -> ModelFileError:
        return ModelFileError(msg, self.path)

    def raw(self, name: str, limit: int) -> bytes:
        info = self.members.get(name)
        if info is None:
            raise self.fail(f"array {name!r} is missing")
        if info.file_size > limit:
            raise self.fail(f"array {name!r} is implausibly large ({info.file_size} bytes)")
        if info.compress_type == zipfile.ZIP_STORED and info.file_size != info.compress_size:
            raise self.fail(f"array {name!r}: archive sizes disagree (truncated or tampered)")
        if info.compress_type == zipfile.ZIP_DEFLATED and info.file_size > 1100 * info.compress_size + 4096:
            raise self.fail(f"array {name!r}: archive sizes disagree (truncated or tampered)")
        try:
            return self.zf.read(info)
        except Exception as e:  # zipfile/zlib raise many types for corrupt data: BadZipFile, zlib.error, EOFError...
            kind = "compressed data" if type(e).__name__ == "error" else type(e).__name__
            raise self.fail(f"array {name!r} is corrupt, the file is damaged ({kind}: {e})") from None

    def array(self, name: str, dtype: str, shape: tuple[int, ...] | None, limit: int = _MAX_ARRAY_BYTES) -> np.ndarray:
        data = self.raw(name, limit)
        try:
            f = io.BytesIO(data)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shp, fortran, dt = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shp, fortran, dt = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unsupported .npy version {version}")
        except Exception as e:  # numpy raises ValueError, SyntaxError, EOFError... on a corrupt .npy header
            raise self.fail(f"array {name!r} has a corrupt .npy header ({type(e).__name__})") from None
        if dt.hasobject or dt.str != dtype:
            raise self.fail(f"array {name!r} has dtype {dt.str}, expected {dtype}")
        if shape is not None and tuple(shp) != tuple(shape):
            raise self.fail(f"array {name!r} has shape {tuple(shp)}, expected {tuple(shape)}")
        count = math.prod(int(v) for v in shp)
        if len(data) - f.tell() != count * dt.itemsize:
            raise self.fail(f"array {name!r}: data size does not match its shape {tuple(shp)} (truncated?)")
        a = np.frombuffer(data, dtype=dt, count=count, offset=f.tell())
        a = a.reshape(shp, order="F" if fortran else "C")
        return np.ascontiguousarray(a).copy()


def _fraction(d, key, what) -> float:
    v = float(_req(d, key, (int, float), what))
    if not (math.isfinite(v) and 0.0 <= v <= 1.0 + 1e-9):
        raise ValueError(f"{what}.{key} is not a fraction in [0, 1]: {v!r}")
    return v


def _req(d, key, types, what):
    """``d[key]`` if ``d`` is a dict holding a value of ``types`` there (bools are not numbers)."""
    if not isinstance(d, dict) or key not in d:
        raise KeyError(f"{what} has no {key!r}")
    v = d[key]
    allowed = types if isinstance(types, tuple) else (types,)
    if not isinstance(v, allowed) or (isinstance(v, bool) and bool not in allowed):
        raise TypeError(f"{what}.{key} has the wrong type ({type(v).__name__})")
    return v


def load_model(path) -> Model:
    """Load a model file written by :func:`save_model`.

    Raises :class:`~pyengine.errors.ModelFileError` naming the file and the
    problem for anything but an intact model of a supported version (never
    executes anything: no pickles), :class:`~pyengine.errors.InputFileError`
    if the file is missing or unreadable.
    """
    path = os.fspath(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise InputFileError("no such model file", path) from None
    except IsADirectoryError:
        raise InputFileError("is a directory, not a model file", path) from None
    except OSError as e:
        raise InputFileError(f"cannot read model file: {e.strerror}", path) from None
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
        except OSError as e:
            raise InputFileError(f"cannot read model file: {e.strerror}", path) from None
        if size == 0:
            raise ModelFileError("empty file, not a pyengine model", path)
        try:
            zf = zipfile.ZipFile(f)
        except Exception as e:  # BadZipFile, OSError, ValueError, EOFError, struct.error...
            raise ModelFileError(f"not a pyengine model file (not a zip archive, or truncated: {e})", path) from None
        with zf:
            return _read_model(_Reader(zf, path), path)


def _read_model(r: _Reader, path: str) -> Model:
    if "header" not in r.members:
        raise r.fail("no 'header' member: not a pyengine model file")
    blob = r.array("header", "|u1", None, limit=_MAX_HEADER_BYTES)
    if blob.ndim != 1:
        raise r.fail("the header is not a 1-D byte array")
    try:
        header = json.loads(blob.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise r.fail(f"the header is not valid JSON ({type(e).__name__})") from None
    if not isinstance(header, dict):
        raise r.fail("the header is not a JSON object")
    fmt = header.get("format")
    if fmt != FORMAT_NAME:
        raise r.fail(f"not a pyengine model file (format {fmt!r}, expected {FORMAT_NAME!r})")
    ver = header.get("format_version")
    if isinstance(ver, bool) or not isinstance(ver, int):
        raise r.fail(f"bad format_version {ver!r}")
    if ver > FORMAT_VERSION:
        raise r.fail(f"format version {ver} is newer than this pyengine reads ({FORMAT_VERSION}); upgrade pyengine")
    if 1 <= ver < FORMAT_VERSION:
        raise r.fail(
            f"format version {ver} is an older version than this pyengine reads ({FORMAT_VERSION}); "
            "retrain the model with `pyengine train`"
        )
    if ver < 1 or ver != FORMAT_VERSION:
        raise r.fail(f"unsupported format version {ver} (this pyengine reads {FORMAT_VERSION})")
    if header.get("markup") != MARKUP:
        raise r.fail(f"unsupported landmark markup {header.get('markup')!r} (expected {MARKUP!r})")
    try:
        return _build_model(r, header)
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as e:
        msg = e.args[0] if e.args and isinstance(e.args[0], str) else str(e)
        raise r.fail(f"malformed header: {msg}") from None


def _build_model(r: _Reader, header: dict) -> Model:
    template = canonical_template()
    if header.get("template_sha256") != template_digest():
        raise r.fail("trained against a different canonical template (retrain with this pyengine)")
    if header.get("n_points") != N_POINTS:
        raise r.fail(f"expected {N_POINTS} landmarks, header says {header.get('n_points')!r}")
    name = _req(header, "name", str, "header")
    declared = _req(header, "arrays", dict, "header")
    settings = _req(header, "settings", dict, "header")
    detector = header.get("detector")
    if detector is not None and not isinstance(detector, dict):
        raise r.fail("detector calibration is not an object")
    tracking = header.get("tracking")
    if tracking is not None:
        if not isinstance(tracking, dict):
            raise r.fail("tracking calibration is not an object")
        for key in ("max_quality", "max_robust_quality"):
            mq = tracking.get(key)
            if isinstance(mq, bool) or not isinstance(mq, (int, float)) or not 0 < mq <= 1:
                raise r.fail(f"tracking.{key} {mq!r} is not a number in (0, 1]")
    identity = header.get("identity")
    if identity is not None:
        if not isinstance(identity, dict):
            raise r.fail("identity is not an object")
        d = identity.get("descriptor")
        if (
            not isinstance(d, list)
            or len(d) != 128
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in d)
        ):
            raise r.fail("identity.descriptor is not a list of 128 finite numbers")
        th = identity.get("threshold")
        if isinstance(th, bool) or not isinstance(th, (int, float)) or not 0 < th < 10:
            raise r.fail(f"identity.threshold {th!r} is not a positive number")

    def get(aname: str, dtype: str, ndim: int) -> np.ndarray:
        info = declared.get(aname)
        if not isinstance(info, dict):
            raise r.fail(f"array {aname!r} is missing from the header's array table")
        shape = info.get("shape")
        if (
            not isinstance(shape, list)
            or len(shape) != ndim
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**40 for s in shape)
        ):
            raise r.fail(f"array {aname!r}: bad shape {shape!r} in the header")
        if info.get("dtype") != dtype:
            raise r.fail(f"array {aname!r}: header dtype {info.get('dtype')!r}, expected {dtype}")
        a = r.array(aname, dtype, tuple(shape))
        if info.get("sha256") != _sha256(a):
            raise r.fail(f"array {aname!r}: checksum mismatch (the file was modified or damaged)")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise r.fail(f"array {aname!r} has non-finite values")
        return a

    def check(cond: bool, msg: str) -> None:
        if not cond:
            raise r.fail(msg)

    mean_shape = get("mean_shape", "<f8", 2)
    check(mean_shape.shape == (N_POINTS, 2), f"mean_shape has shape {mean_shape.shape}, expected (68, 2)")
    training_shapes = None
    if "training_shapes" in declared:
        training_shapes = get("training_shapes", "<f8", 3)
        check(training_shapes.shape[1:] == (N_POINTS, 2), "training_shapes is not (N, 68, 2)")

    levels_h = _req(header, "levels", list, "header")
    check(1 <= len(levels_h) <= 8, f"bad number of fitting levels ({len(levels_h)})")
    n_tri = len(template.triangles)
    levels = []
    for k, lh in enumerate(levels_h):
        w = f"level {k}"
        scale = _req(lh, "image_scale", (int, float), w)
        blur = _req(lh, "blur_sigma", (int, float), w)
        fs = _req(lh, "frame_shape", list, w)
        check(
            len(fs) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 100_000 for v in fs),
            f"{w}: bad frame_shape {fs!r}",
        )
        check(math.isfinite(scale) and 0 < scale <= 1, f"{w}: bad image_scale {scale!r}")
        check(math.isfinite(blur) and 0 <= blur <= 100, f"{w}: bad blur_sigma {blur!r}")
        a = {n: get(f"level{k}.{n}", dt, nd) for n, (dt, nd) in _LEVEL_ARRAYS.items()}
        p = a["pixel_index"].shape[0]
        check(a["s0"].shape == (N_POINTS, 2), f"{w}: s0 is not (68, 2)")
        check(a["basis"].shape[0] == 2 * N_POINTS, f"{w}: shape basis has {a['basis'].shape[0]} rows, expected 136")
        nb = a["basis"].shape[1]
        check(nb >= 4, f"{w}: shape basis lacks the 4 similarity columns")
        check(a["shape_sd"].shape == (nb - 4,), f"{w}: shape_sd does not match the shape basis")
        check(p >= 1, f"{w}: the reference frame has no pixels")
        check(a["pixel_tri"].shape == (p,), f"{w}: pixel_tri does not match pixel_index")
        check(a["pixel_bary"].shape == (p, 3), f"{w}: pixel_bary does not match pixel_index")
        check(a["A0"].shape == (p,), f"{w}: A0 does not match pixel_index")
        check(a["A"].shape[0] == p, f"{w}: appearance basis rows do not match the pixel count")
        check(a["app_sd"].shape == (a["A"].shape[1],), f"{w}: app_sd does not match the appearance basis")
        hw = fs[0] * fs[1]
        pi = a["pixel_index"]
        check(bool(np.all(pi >= 0) and np.all(pi < hw)), f"{w}: pixel_index out of range of the frame")
        check(bool(np.all(np.diff(pi) > 0)), f"{w}: pixel_index is not strictly increasing")
        pt = a["pixel_tri"]
        check(bool(np.all(pt >= 0) and np.all(pt < n_tri)), f"{w}: pixel_tri out of range of the mesh")
        check(bool(np.all(a["pixel_bary"] >= -1e-9) and np.all(a["pixel_bary"] <= 1 + 1e-9)), f"{w}: bad barycentrics")
        levels.append(
            FitLevel(
                image_scale=float(scale),
                s0=a["s0"],
                basis=a["basis"],
                shape_sd=a["shape_sd"],
                frame_shape=(int(fs[0]), int(fs[1])),
                pixel_index=pi,
                pixel_tri=pt,
                pixel_bary=a["pixel_bary"],
                A0=a["A0"].astype(np.float64),
                A=a["A"].astype(np.float64),
                app_sd=a["app_sd"],
                blur_sigma=float(blur),
                shape_variance_kept=_fraction(lh, "shape_variance_kept", w),
                appearance_variance_kept=_fraction(lh, "appearance_variance_kept", w),
            )
        )

    order = _req(header, "component_order", list, "header")
    comps_h = _req(header, "components", dict, "header")
    check(sorted(map(str, order)) == sorted(COMPONENT_NAMES), f"components {order!r}, expected {list(COMPONENT_NAMES)}")
    check(set(comps_h) == set(COMPONENT_NAMES), "the header's component table does not list the 5 components")
    grid = template.grid_shape[0] * template.grid_shape[1]
    comps = {}
    for c in order:
        ch = comps_h[c]
        w = f"component {c}"
        a = {n: get(f"component.{c}.{n}", dt, nd) for n, (dt, nd) in _COMPONENT_ARRAYS.items()}
        idx = tuple(int(i) for i in a["indices"])
        check(idx == COMPONENTS[c], f"{w}: landmark indices do not match the iBUG 68 component table")
        check(_req(ch, "indices", list, w) == list(idx), f"{w}: header indices disagree with the array")
        ln = len(idx)
        pc = a["pixel_index"].shape[0]
        check(a["mean_shape"].shape == (ln, 2), f"{w}: mean_shape is not ({ln}, 2)")
        rows = a["shape_basis"].shape[0]
        check(rows == 2 * ln, f"{w}: shape basis has {rows} rows, expected {2 * ln}")
        check(a["shape_sd"].shape == (a["shape_basis"].shape[1],), f"{w}: shape_sd does not match the shape basis")
        check(pc >= 1, f"{w}: no pixels")
        check(a["mean_texture"].shape == (pc, 3), f"{w}: mean_texture does not match pixel_index")
        check(a["texture_basis"].shape[0] == 3 * pc, f"{w}: texture basis rows do not match 3 x pixels")
        check(a["texture_sd"].shape == (a["texture_basis"].shape[1],), f"{w}: texture_sd does not match the basis")
        tq = a["texture_quantum"]
        check(tq.shape == (a["texture_basis"].shape[1],), f"{w}: texture_quantum does not match the basis")
        check(bool(np.all(tq > 0) and np.all(tq <= 1)), f"{w}: texture_quantum out of range")
        pi = a["pixel_index"]
        check(bool(np.all(pi >= 0) and np.all(pi < grid)), f"{w}: pixel_index out of range of the canonical grid")
        check(bool(np.all(np.diff(pi) > 0)), f"{w}: pixel_index is not strictly increasing")
        comps[c] = ComponentModel(
            name=c,
            indices=a["indices"],
            mean_shape=a["mean_shape"],
            shape_basis=a["shape_basis"],
            shape_sd=a["shape_sd"],
            pixel_index=pi,
            mean_texture=a["mean_texture"].astype(np.float64),
            texture_basis=dequantise_texture(a["texture_basis"], tq),
            texture_sd=a["texture_sd"],
            shape_variance_kept=_fraction(ch, "shape_variance_kept", w),
            texture_variance_kept=_fraction(ch, "texture_variance_kept", w),
            texture_quantum=tq,
            texture_int16=a["texture_basis"],
        )
    return Model(
        name=name,
        levels=levels,
        components=comps,
        mean_shape=mean_shape,
        settings=settings,
        detector=detector,
        training_shapes=training_shapes,
        tracking=tracking,
        identity=identity,
    )


# --------------------------------------------------------------------------
# Inspection


def summary(model: Model) -> dict:
    """The facts :func:`describe` prints, as a JSON-ready dict."""
    n_train = model.settings.get("n_images")
    if n_train is None and model.training_shapes is not None:
        n_train = int(model.training_shapes.shape[0])
    return {
        "name": model.name,
        "format_version": FORMAT_VERSION,
        "markup": MARKUP,
        "training_images": n_train,
        "detector_calibration": model.detector is not None,
        "max_quality": model.max_quality,
        "max_robust_quality": model.max_robust_quality,
        "identity": None
        if model.identity is None
        else {k: model.identity.get(k) for k in ("model", "n_faces", "spread", "threshold", "source")},
        "levels": [
            {
                "level": k,
                "image_scale": lv.image_scale,
                "frame_shape": [int(lv.frame_shape[0]), int(lv.frame_shape[1])],
                "pixels": lv.n_pixels,
                "shape_modes": lv.n_shape,
                "appearance_modes": int(lv.A.shape[1]),
                "shape_variance_kept": round(float(lv.shape_variance_kept), 6),
                "appearance_variance_kept": round(float(lv.appearance_variance_kept), 6),
            }
            for k, lv in enumerate(model.levels)
        ],
        "components": {
            c: {
                "landmarks": int(len(cm.indices)),
                "shape_modes": int(cm.shape_basis.shape[1]),
                "texture_modes": int(cm.texture_basis.shape[1]),
                "pixels": int(cm.pixel_index.shape[0]),
                "shape_variance_kept": round(float(cm.shape_variance_kept), 6),
                "texture_variance_kept": round(float(cm.texture_variance_kept), 6),
            }
            for c, cm in model.components.items()
        },
        "settings": _jsonable(model.settings.get("config", {}), "settings"),
    }


def describe(model: Model, as_json: bool = False) -> str:
    """Human-readable (or JSON) description of a model, for ``pyengine inspect``."""
    d = summary(model)
    if as_json:
        return json.dumps(d, indent=2)
    lines = [
        f"subject: {d['name']}",
        f"format: {FORMAT_NAME} v{d['format_version']}, markup {d['markup']}",
        f"training images: {d['training_images'] if d['training_images'] is not None else 'unknown'}",
        f"detector calibration: {'present' if d['detector_calibration'] else 'absent'}",
        "residual threshold: "
        + ("none (tracker default)" if d["max_quality"] is None
           else f"{d['max_quality']:.3f} (robust fit: {d['max_robust_quality']:.3f})"),  # fmt: skip
        "identity descriptor: "
        + ("none (not trained from a clip)" if d["identity"] is None
           else f"{d['identity']['model']} from {d['identity']['n_faces']} faces"),  # fmt: skip
        f"fitting levels: {len(d['levels'])}",
    ]
    for lv in d["levels"]:
        h, w = lv["frame_shape"]
        lines.append(
            f"  level {lv['level']} (image x{lv['image_scale']:g}): frame {w}x{h}, {lv['pixels']} pixels, "
            f"{lv['shape_modes']} shape modes ({100 * lv['shape_variance_kept']:.1f}% variance), "
            f"{lv['appearance_modes']} appearance modes ({100 * lv['appearance_variance_kept']:.1f}% variance)"
        )
    lines.append(f"components: {len(d['components'])}")
    for c, cd in d["components"].items():
        lines.append(
            f"  {c:<10} {cd['landmarks']:2d} landmarks, {cd['shape_modes']} shape modes "
            f"({100 * cd['shape_variance_kept']:.1f}%), {cd['texture_modes']} texture modes "
            f"({100 * cd['texture_variance_kept']:.1f}%), {cd['pixels']} pixels"
        )
    return "\n".join(lines)
