"""Type stub for ``pyengine._native``, the Rust compositor (crate ``engine_rs``,
pyo3 layer in ``engine_rs/src/python.rs``; keep the two in step).

Conventions: images are C-contiguous ``(H, W, 4) uint8`` RGBA; pixel
``(row r, col c)`` has its centre at ``(x, y) = (c, r)``. Bad arguments raise
``ValueError`` with a message naming the argument.
"""

from collections.abc import Sequence
from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray

__version__: str
"""Version of the native core (the crate version)."""

DEFAULT_BACKEND: str
"""Backend ``composite`` uses when ``backend`` is None (``"fused"``)."""

_Layer: TypeAlias = (
    tuple[
        NDArray[np.uint8],
        NDArray[np.float32],
        NDArray[np.float32],
        NDArray[np.int32],
        NDArray[np.float32] | None,
    ]
    | tuple[
        NDArray[np.uint8],
        NDArray[np.float32],
        NDArray[np.float32],
        NDArray[np.int32],
        NDArray[np.float32] | None,
        NDArray[np.uint8] | None,
    ]
)
"""``(texture, src, dst, triangles, color[, keep])``: texture ``(h, w, 4)
uint8`` premultiplied RGBA; src and dst ``(n, 2) float32`` vertex positions
(texture / frame pixels); triangles ``(T, 3) int32`` vertex indices; color
``(3, 4) float32`` colour matrix or None; keep ``(h, w) uint8`` occlusion
mask of the texture's size or None (sampled like the texture; the sample,
after the colour matrix, is scaled by keep / 255). A name of this stub only
(the module has no ``_Layer``)."""

def premultiply(image: NDArray[np.uint8]) -> None:
    """Premultiply an ``(H, W, 4) uint8`` C-contiguous RGBA array in place:
    ``c' = round(c * a / 255)``."""

def composite(
    frame: NDArray[np.uint8],
    layers: Sequence[_Layer],
    backend: str | None = None,
    threads: int = 0,
) -> None:
    """Composite ``layers`` onto ``frame`` in place.

    ``frame``: C-contiguous, writeable ``(H, W, 4) uint8`` RGBA. ``layers``: a
    sequence of ``(texture, src, dst, triangles, color[, keep])`` tuples (see
    ``_Layer``), drawn in order with source-over. ``backend``: one of
    ``backends()`` (None: ``DEFAULT_BACKEND``). ``threads``: 0 = automatic
    (fused: one thread per 150k shaded pixels, at most one per core;
    tiny-skia: one per core).
    The GIL is released while drawing.
    """

def backends() -> list[str]:
    """Names of the compositor backends compiled into this build
    (``"fused"``, ``"tiny-skia"``, and ``"wgpu"`` with that cargo feature)."""

def wgpu_adapter() -> str:
    """The GPU adapter the ``wgpu`` backend renders on; raises
    ``RuntimeError`` saying why when there is none (no Vulkan driver, or a
    build without the ``wgpu`` feature)."""

def robust_distributions(
    boxes: Sequence[NDArray[np.float32]],
    groups: Sequence[tuple[int, NDArray[np.int64], NDArray[np.float64] | None]],
    cutoff: float = 6.25,
    iters: int = 4,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Eq. 16's robust colour distributions (``pyengine.avatar.colour.robust_distributions``)
    of ``groups`` ``(box index, rows (k,) int64, weights (k,) float64 or None)`` of pixels
    gathered from ``boxes`` (``(n, 4) float32``, RGB first, clipped below at 0): ``(means
    (G, 3), covariances (G, 3, 3))`` float64. The GIL is released while computing."""

def channel_middles(
    groups: Sequence[tuple[NDArray[np.float32], NDArray[np.int64] | None]],
) -> NDArray[np.float32]:
    """Per channel (RGB) the two middle order statistics (their mean is the median) of each
    group ``(values (n, C) float32, RGB first, rows (k,) int64 or None for all)``, clipped
    below at 0: ``(G, 3, 2)`` float32 ``(lower, upper)``. The GIL is released while computing."""

def pca_matrix(
    params: NDArray[np.float64],
    floor: float = 0.25,
    rel: float = 1e-4,
    degenerate_tol: float = 0.15,
    max_gain: float | None = 3.0,
) -> NDArray[np.float32]:
    """Eq. 16's (3, 4) PCA colour matrix (``pyengine.avatar.colour.pca_matrix``'s rules):
    ``params`` = source mean (3), source covariance (9, row-major), reference mean (3),
    reference covariance (9). A few microseconds; the GIL is kept."""

def forehead_blend_texture(
    u: NDArray[np.float64],
    v: NDArray[np.float64],
    bu: NDArray[np.float64],
    bv: NDArray[np.float64],
    params: tuple[float, float, float, float, float, float, float, float],
    skin: tuple[float, float, float],
) -> tuple[NDArray[np.uint8], bool]:
    """The forehead blend's premultiplied texture ``(nv, nu, 4)`` uint8 on the face-frame grid
    ``v`` (rows) × ``u`` (columns) (``pyengine.avatar.transfer._forehead_alpha_uv``'s alpha;
    ``bu``, ``bv`` the brow line sorted by ``u``; ``params`` = ``(u_lo, u_hi, left, right, d,
    feather, min_rise, rise)``; ``skin`` RGB, clipped to [0, 255]) and whether any alpha is
    above 0."""

def forehead_blend(
    src: NDArray[np.float64],
    dst: NDArray[np.float64],
    feather_px: float,
    skin: tuple[float, float, float],
    constants: tuple[float, float, float, float],
) -> tuple[NDArray[np.uint8], NDArray[np.float64]] | None:
    """The forehead blend's layer without an occlusion mask
    (``pyengine.avatar.transfer.forehead_blend_layer``'s numpy steps): ``src``, ``dst`` (68, 2)
    landmarks, ``constants`` = ``(FOREHEAD_TEXELS, FOREHEAD_SIDE, FOREHEAD_MIN_RISE,
    FOREHEAD_RISE)``; ``(texture (nv, nu, 4) uint8, corners (4, 2))`` or None when empty."""

def forehead_band(
    src: NDArray[np.float64], dst: NDArray[np.float64], lift: float, band: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple[float, float], float]:
    """The forehead band's mesh (``pyengine.avatar.transfer.forehead_layer``'s numpy steps):
    ``src``, ``dst`` (68, 2) landmarks; ``(verts_src (24, 2), verts_dst (24, 2), e, d)`` (the
    source's eye-line unit vector and outer-eye-corner distance)."""

def target_points(
    points: NDArray[np.float64],
    mean_shape: NDArray[np.float64],
    lin: NDArray[np.float64],
    off: NDArray[np.float64],
    neutral: NDArray[np.float64],
    triangles: NDArray[np.int32],
    ref_sign: NDArray[np.float64],
    part: NDArray[np.int64],
    n_parts: int,
    steps: int,
) -> NDArray[np.float64]:
    """The avatar's ``(n, 2)`` landmarks in the frame for the frame's ``points``
    (``pyengine.avatar.transfer.Avatar.target_points``' numpy steps in one call: the
    similarity onto ``mean_shape``, ``motion = lin · aligned + off``, the unfolding of
    ``neutral + motion`` on ``triangles`` (template orientations ``ref_sign``, each point's
    ``part``, ``steps`` halvings), the pose put back). ValueError on bad shapes or a
    degenerate ``points``."""

class CloneSynth:
    """Clone-mode texture synthesis of an avatar's components (Eq. 14–15),
    the matrices registered once (``pyengine.avatar.native_transfer``)."""

    def __init__(self, components: Sequence[tuple], n_points: int, quantize: bool = True) -> None:
        """``components``: per component ``(box_h, box_w, vertices (Np, 3)
        int32, weights (Np, 3) float32, project (k_i, 3 Np) float32, offset
        (k_i,) float64, texture_map (k_o, k_i) float64, rows (Nr,) int32 (the
        box pixels with a texture, increasing), rebuild (k_o + 1, 3 Nr)
        float32 (their RGB), alpha_hard, alpha_blend (box_h * box_w * 4,)
        float32)``. ``quantize`` (default): the eigentexture rows of ``rebuild``
        are kept as int16 with a float32 scale per row (each value within half a
        step, max |row| / 65534, of the float32 one; the mean row and the
        projector stay float32), half the per-frame stream of those rows."""

    def run(
        self, frame: NDArray[np.uint8], points: NDArray[np.float64], blend: bool
    ) -> list[tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.float32], NDArray[np.float64]]]:
        """Per component ``(texture (box_h, box_w, 4) uint8 premultiplied,
        box (box_h * box_w, 4) float32, samples (3 Np,) float32, λ_I (k_i,)
        float64)`` for an ``(H, W, 3|4) uint8`` frame and ``(n_points, 2)``
        float64 landmarks; the GIL is released while computing."""

    @property
    def nbytes(self) -> int:
        """Bytes of the registered matrices."""

class InsideOutline:
    """The keep mask that holds a wider avatar inside the person's outline, for one box of
    the canonical grid (``engine_rs::outline``; ``pyengine.avatar.native_transfer``)."""

    def __init__(
        self,
        h: int,
        w: int,
        vertices: NDArray[np.int32],
        weights: NDArray[np.float32],
        has: NDArray[np.bool_],
        n_points: int,
    ) -> None:
        """``vertices (h * w, 3) int32`` and ``weights (h * w, 3) float32``: each box pixel's
        frame position as a combination of three landmarks; ``has (h * w,) bool``: the pixels
        on the mesh; ``n_points``: landmarks per shape (68)."""

    def run(
        self, source: NDArray[np.float64], target: NDArray[np.float64], soft: float
    ) -> NDArray[np.uint8] | None:
        """The box's keep values ``(h, w) uint8`` (the person's outline, blurred by a Gaussian of
        ``soft`` (> 0) × the eye-corner distance, at each pixel's frame position), or None when
        the avatar's jaw (``target``) lies inside the outline of ``source`` (``(n_points, 2)``
        float64 landmarks); the GIL is released while computing."""

class OcclusionPass:
    """One frame of the occlusion mask in one pass (``engine_rs::occlusion``; behind
    ``pyengine.aam.occlusion.OcclusionTracker.update``, whose ``update_numpy`` is the
    reference): the level's constants and the tracker's settings registered once, the memory
    between frames kept here."""

    def __init__(
        self,
        h: int,
        w: int,
        pix: NDArray[np.int64],
        grey_weight: NDArray[np.float32],
        inside_u8: NDArray[np.uint8],
        inside_255: NDArray[np.float32],
        inv_den: NDArray[np.float32] | None,
        face_weight: NDArray[np.float32],
        sub_pix: NDArray[np.int64],
        sub_vert: NDArray[np.int64],
        sub_weight: NDArray[np.float32],
        colour: tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.int64]] | None,
        kernels: tuple[NDArray[np.uint8] | None, NDArray[np.uint8] | None, NDArray[np.uint8] | None,
                       NDArray[np.uint8] | None],
        lo: float,
        hi: float,
        colour_lo: float,
        colour_hi: float,
        least: float,
        confirm: bool,
        blur_sigma: float,
        decay: float,
        n_points: int,
    ) -> None:
        """The fine level's reference frame ``h, w``; ``pix (P,)`` its face pixels (flat) with
        ``grey_weight (P,)``; ``inside_u8 (h, w)`` (0/1); on the cells (``ceil(h/2) × ceil(w/2)``)
        ``inside_255``, ``inv_den`` (None: no blur), ``face_weight``; the cells' own pixels
        ``sub_pix (n,)`` with their warp ``sub_vert (n, 3)`` / ``sub_weight (n, 3)``; ``colour``
        ``(mean (2, n), inv_sd (2, n), valid (n,), probe (k,))`` or None; ``kernels`` the
        structuring elements (open, motion, close, grow; None: that step off); ``least`` the
        smallest blob kept in pixels (0: none); ``blur_sigma`` the Gaussian's σ (0: none)."""

    def reset(self) -> None:
        """Forget the previous frames."""

    def update(
        self,
        residual: NDArray[np.float32],
        sigma: float,
        points: NDArray[np.float32],
        frame: NDArray[np.uint8] | None,
    ) -> tuple[NDArray[np.float32], float, NDArray[np.float32] | None]:
        """One frame: the fit's ``residual``, its robust scale ``sigma`` (> 0), the landmarks
        ``points (n_points, 2)``, the frame ``(H, W, C)`` C-contiguous (None: no colour cue).
        ``(mask (h2, w2), fraction, the cells' pixels' frame positions (n, 2) or None)``; the GIL
        is released while computing."""

def occlusion_frame_mask(
    values: NDArray[np.float32],
    positions: NDArray[np.float32],
    lo_x: float,
    lo_y: float,
    scale: float,
    sh: int,
    sw: int,
    sigma: float = 0.8,
    min_count: float = 0.05,
) -> NDArray[np.float32]:
    """The occlusion mask carried into the frame (``engine_rs::occlusion::frame_mask``;
    ``pyengine.aam.occlusion.to_frame``): ``values (n,)`` put at ``rint((positions − lo)·scale)``
    on an ``(sh, sw)`` grid with a hit count, both blurred by σ ``sigma``, the value over the
    count where the count exceeds ``min_count`` (else 0); the GIL is released."""

class GridKeep:
    """The avatar's keep on its texture grid from a frame mask (``engine_rs::occlusion::keep_grid``;
    ``pyengine.aam.occlusion.FrameMask.keep_on_grid``), the sample pixels registered once."""

    def __init__(
        self,
        verts: NDArray[np.int64],
        weights: NDArray[np.float32],
        hs: int,
        ws: int,
        h: int,
        w: int,
        step: int,
        n_points: int,
    ) -> None:
        """``verts (hs·ws, 3)`` / ``weights (hs·ws, 3)``: each sample pixel (every ``step``-th of
        the ``(h, w)`` grid, ``step`` a power of two ≤ 32) as a combination of three landmarks."""

    def run(
        self, mask: NDArray[np.float32], origin_x: float, origin_y: float, scale: float, points: NDArray[np.float32]
    ) -> NDArray[np.uint8]:
        """``255 (1 − m)`` ``(h, w) uint8`` of ``mask`` (frame pixel ``(x, y)`` at mask
        ``((x − origin)·scale)``, 0 outside) through ``points (n_points, 2)``; the GIL is released."""
