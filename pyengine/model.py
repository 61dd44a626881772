"""Person-specific AAMs: training, the model file format, and inspection.

(Stage 0 of DESIGN §1, the models every later stage uses; DESIGN §3.)

The data classes below are the contract between training (this module),
fitting (``fit.py``) and transfer (``transfer.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT_VERSION = 1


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
    A0: np.ndarray  # (P,) float64 mean grey appearance, 0..255
    A: np.ndarray  # (P, m) float64 orthonormal appearance eigenvectors
    app_sd: np.ndarray  # (m,) standard deviation of each appearance parameter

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
    mean_texture: np.ndarray  # (Pc, 3) float64 RGB 0..255
    texture_basis: np.ndarray  # (3*Pc, k) orthonormal eigentextures over the flattened (Pc, 3) texture
    texture_sd: np.ndarray  # (k,)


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
