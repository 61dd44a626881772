"""Component-based expression transfer (paper §4.1, Eq. 9–15; DESIGN §5).

Per frame, from the source person's fitted landmarks and the frame itself,
this module synthesises the avatar — possibly a *hybrid* whose components
(``right_eye``, ``left_eye``, ``nose``, ``mouth``, ``face``) come from
different subjects — and returns it as compositor :class:`~pyengine.render.Layer` s:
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

import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import colour
from .errors import AvatarSpecError, InputFileError
from .landmarks import COMPONENT_NAMES, COMPONENTS, INNER_COMPONENTS, canonical_template, folded_triangles
from .model import ComponentModel, Model, component_triangles, load_model, similarity_fit
from .render import Layer, composite_reference, premultiply
from .warp import Raster, rasterize, sample

SPEC_KEYS: tuple[str, ...] = COMPONENT_NAMES + ("eyes",)
SOURCE = "source"  # the avatar-spec name of the source person's own model
MODES = ("clone", "reshape")


# --------------------------------------------------------------------------
# Avatar specs


def parse_avatar_spec(text: str) -> dict[str, str]:
    """Parse ``face=ogre,mouth=goblin,eyes=joker`` into ``{component: name}``
    for all five components (see the module docstring for the defaults).

    Raises :class:`AvatarSpecError` for an unknown component, an empty name
    or contradicting assignments, listing what exists.
    """
    s = (text or "").strip()
    if not s:
        raise AvatarSpecError("empty avatar spec; write e.g. 'ogre' or 'face=ogre,mouth=goblin,eyes=joker'")
    if "=" not in s and "," not in s:
        return {c: s for c in COMPONENT_NAMES}
    given: dict[str, str] = {}
    for item in s.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise AvatarSpecError(
                f"avatar spec {text!r}: {item!r} is not COMPONENT=NAME (components: {', '.join(SPEC_KEYS)})"
            )
        key, name = (v.strip() for v in item.split("=", 1))
        if key not in SPEC_KEYS:
            raise AvatarSpecError(
                f"avatar spec {text!r}: unknown component {key!r}; components are {', '.join(SPEC_KEYS)}"
            )
        if not name:
            raise AvatarSpecError(f"avatar spec {text!r}: component {key!r} names no subject")
        for c in ("right_eye", "left_eye") if key == "eyes" else (key,):
            if c in given and given[c] != name:
                raise AvatarSpecError(f"avatar spec {text!r}: {c} is given twice ({given[c]!r} and {name!r})")
            given[c] = name
    if not given:
        raise AvatarSpecError(f"avatar spec {text!r} names no component")
    face = given.get("face", SOURCE)
    return {c: given.get(c, face) for c in COMPONENT_NAMES}


def available_subjects(subject_dir) -> list[str]:
    """Names of the model files (``NAME.npz``) in ``subject_dir``."""
    if subject_dir is None or not os.path.isdir(subject_dir):
        return []
    return sorted(p.stem for p in Path(subject_dir).glob("*.npz"))


def resolve_subject(name: str, subject_dir) -> Path:
    """The model file a spec name stands for: an existing path, or
    ``subject_dir/NAME.npz``. Unknown names raise :class:`AvatarSpecError`
    listing the subjects that exist."""
    p = Path(name)
    looks_like_path = p.suffix.lower() == ".npz" or os.sep in name or (os.altsep and os.altsep in name)
    if p.is_file():
        return p
    if looks_like_path:
        raise InputFileError("no such model file", p)
    if subject_dir is not None:
        cand = Path(subject_dir) / f"{name}.npz"
        if cand.is_file():
            return cand
    have = available_subjects(subject_dir)
    where = f" in {subject_dir}" if subject_dir is not None else " (no subject directory given)"
    listing = ", ".join(have) if have else "none"
    raise AvatarSpecError(f"unknown subject {name!r}{where}; subjects: {listing} (or '{SOURCE}', or a model path)")


def load_avatar_models(spec, subject_dir, source: Model | None = None, cache: dict | None = None) -> dict[str, Model]:
    """``{component: Model}`` for a spec (text or parsed dict). ``source``
    stands for the name ``source``; ``cache`` (path → Model) avoids loading a
    subject twice."""
    parts = parse_avatar_spec(spec) if isinstance(spec, str) else dict(spec)
    cache = {} if cache is None else cache
    out: dict[str, Model] = {}
    for c in COMPONENT_NAMES:
        name = parts[c]
        if name == SOURCE:
            if source is None:
                raise AvatarSpecError(f"{c}={SOURCE} needs a source model")
            out[c] = source
            continue
        path = os.path.realpath(resolve_subject(name, subject_dir))
        if path not in cache:
            cache[path] = load_model(path)
        out[c] = cache[path]
    return out


def spec_label(parts: dict[str, str]) -> str:
    """A short human label: ``ogre`` or ``face=ogre,eyes=joker,nose=ogre,mouth=goblin``."""
    names = {Path(v).stem if v.lower().endswith(".npz") else v for v in parts.values()}
    if len(names) == 1:
        return names.pop()

    def short(v):
        return Path(v).stem if v.lower().endswith(".npz") else v

    bits = [f"face={short(parts['face'])}"]
    if parts["right_eye"] == parts["left_eye"]:
        bits.append(f"eyes={short(parts['right_eye'])}")
    else:
        bits += [f"right_eye={short(parts['right_eye'])}", f"left_eye={short(parts['left_eye'])}"]
    bits += [f"nose={short(parts['nose'])}", f"mouth={short(parts['mouth'])}"]
    return ",".join(bits)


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
        texture_map=target.texture_basis.T @ source.texture_basis,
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


def _parts_of_points() -> np.ndarray:
    """(68,) part id of each landmark: the index of its inner component, or 4 (jaw)."""
    part = np.full(68, len(INNER_COMPONENTS), dtype=np.int64)
    for k, c in enumerate(INNER_COMPONENTS):
        part[list(COMPONENTS[c])] = k
    return part


def mesh_triangles() -> np.ndarray:
    """The triangles checked for folds: the face mesh plus every component mesh."""
    t = canonical_template()
    tris = [t.triangles] + [t.component_triangles[c] for c in INNER_COMPONENTS]
    return np.unique(np.sort(np.concatenate(tris), axis=1), axis=0).astype(np.int32)


def unfold(base: np.ndarray, target: np.ndarray, triangles: np.ndarray | None = None, steps: int = 8) -> np.ndarray:
    """Move ``base`` (fold-free) towards ``target`` as far as possible without folds.

    Each part (each inner component, and the jaw) has its own factor
    ``u ∈ [0, 1]``: the result is ``base + u_part · (target − base)``. Starting
    from ``u = 1``, each folded triangle blames the part of its vertex that
    moved furthest, and the blamed parts' factors are halved until no
    triangle folds (``steps`` rounds, then every part touching a fold falls
    back to ``base``).
    """
    tris = mesh_triangles() if triangles is None else triangles
    base = np.asarray(base, dtype=np.float64)
    delta = np.asarray(target, dtype=np.float64) - base
    part = _parts_of_points()
    u = np.ones(len(INNER_COMPONENTS) + 1)
    for k in range(steps + 1):
        moved = u[part][:, None] * delta
        pts = base + moved
        bad = folded_triangles(pts, tris)
        if not np.any(bad):
            return pts
        if k == steps:
            break
        vt = tris[bad]  # (B, 3)
        far = np.argmax(np.linalg.norm(moved[vt], axis=2), axis=1)
        u[np.unique(part[vt[np.arange(len(vt)), far]])] *= 0.5
    u[np.unique(part[tris[bad].ravel()])] = 0.0
    pts = base + u[part][:, None] * delta
    return pts if not np.any(folded_triangles(pts, tris)) else base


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
        alpha = {"face": masks.silhouette}
        for c in INNER_COMPONENTS:
            alpha[c] = np.where(rasters[c].mask(), masks.w_c, 0.0).astype(np.float32)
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
            hole_triangles=hole_tris,
            masks=masks,
            alpha=alpha,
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
        if skin not in ("local", "global"):
            raise ValueError(f"skin must be 'local' or 'global', got {skin!r}")
        self.skin = skin
        self.label = label or spec_label({c: m.name for c, m in models.items()})
        self.pairs = {c: component_transfer(source.components[c], models[c].components[c]) for c in COMPONENT_NAMES}
        self.layout = hybrid_layout(self.models)
        self._triangles = mesh_triangles()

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
        motion = face_pair.shape_deformation(p_src["face"])
        # ... the inner components move with their own transferred deformation
        for c in INNER_COMPONENTS:
            pair = self.pairs[c]
            p_src[c] = component_shape_params(self.source.components[c], aligned)
            p_tgt[c] = pair.shape_params(p_src[c])
            motion[list(COMPONENTS[c])] = pair.shape_deformation(p_src[c])
        composed = unfold(neutral, neutral + motion, self._triangles)
        return {
            "similarity": (m, t),
            "aligned": aligned,
            "p_source": p_src,
            "p_target": p_tgt,
            "target_aligned": composed,
            "target_points": to_image(composed, m, t),
        }

    # -------------------------------------------------------------- texture
    def source_textures(self, frame_rgb: np.ndarray, image_points: np.ndarray) -> dict[str, np.ndarray]:
        """The source's texture of every component, sampled on the canonical grid."""
        g = _grid()
        rgb = np.asarray(frame_rgb)[..., :3]
        return {c: sample(rgb, image_points, g.triangles[c], g.rasters[c]) for c in COMPONENT_NAMES}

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
        hard edges, no Eq. 17, for comparisons)."""
        mode = self.mode if mode is None else mode
        blend = self.blend if blend is None else blend
        method = self.colour_method if colour_method is None else colour_method
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        sh = self.transfer_shape(image_points)
        src_tex = self.source_textures(frame_rgb, image_points)
        lam = {c: component_texture_params(self.source.components[c], src_tex[c]) for c in COMPONENT_NAMES}
        if mode == "clone":
            tex = {c: self.pairs[c].texture(lam[c]) for c in COMPONENT_NAMES}
        else:  # reshape: the source's own texture on the target shape
            tex = dict(src_tex)
        matrices = self._colour_matrices(tex, mode, method)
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
        ft.layers = self._layers(frame_rgb, ft, blend)
        return ft

    def _colour_matrices(self, tex: dict, mode: str, method: str) -> dict[str, np.ndarray | None]:
        """Eq. 16 per layer. Reference: the bare-face skin (default) or the
        user's distribution. The bare-face skin is, with ``skin="global"``
        (default, the paper's choice), all the bare-face skin; with
        ``skin="local"`` the skin in a band around each component, so a
        component takes the tone of the face where it sits. With the skin reference only
        components from another subject than the bare face need correcting;
        with a user reference the face is mapped to it too, and components
        from the face's subject share the face's matrix."""
        g = _grid()
        out: dict[str, np.ndarray | None] = {c: None for c in COMPONENT_NAMES}
        if method == "none":
            return out
        face_img = grid_image(tex["face"], "face")
        skin = colour.robust_distribution(face_img[g.masks.skin][::3])  # every 3rd skin pixel is plenty
        if self.reference is not None:
            out["face"] = colour.correction_matrix(skin, self.reference, method)
        face_subject = self.models["face"]
        for c in INNER_COMPONENTS:
            same = mode == "reshape" or self.models[c] is face_subject
            if same:
                out[c] = out["face"]
                continue
            ref = self.reference
            if ref is None:
                ring = g.masks.skin_rings[c]
                ref = colour.robust_distribution(face_img[ring]) if self.skin == "local" and ring.sum() >= 50 else skin
            w = g.masks.w_c.reshape(-1)[g.rasters[c].pixel_index]
            out[c] = colour.correction_matrix(colour.robust_distribution(tex[c], weights=w), ref, method)
        return out

    # --------------------------------------------------------------- layers
    def _layers(self, frame_rgb: np.ndarray, ft: FrameTransfer, blend: bool = True) -> list[Layer]:
        g = _grid()
        dst = ft.target_points.astype(np.float32)
        layers = []
        for c in ("face",) + INNER_COMPONENTS:  # the bare face first, then the inner components over it
            img = grid_image(ft.textures[c], c)
            if c == "face":  # give the openings a colour, so sampling next to them does not pull in black
                flat = img.reshape(-1, 3)
                img = flat[g.face_fill].reshape(img.shape)
            alpha = g.alpha[c] if blend or c == "face" else g.rasters[c].mask().astype(np.float32)
            layers.append(
                Layer(
                    texture=premultiply(img, alpha),
                    src=g.points,
                    dst=dst,
                    triangles=g.triangles[c],
                    color=ft.colour_matrices.get(c),
                )
            )
        layers.append(missing_texture_layer(frame_rgb, ft.image_points, dst, g.hole_triangles))
        if self.forehead:
            layers.insert(0, forehead_layer(frame_rgb, ft.image_points, dst))
        return layers

    def layers(self, frame_rgb: np.ndarray, image_points: np.ndarray, **kw) -> list[Layer]:
        return self.analyse(frame_rgb, image_points, **kw).layers

    def render(self, frame_rgb: np.ndarray, image_points: np.ndarray, **kw) -> np.ndarray:
        """The frame with the avatar drawn in (RGB uint8), by the reference compositor."""
        layers = self.layers(frame_rgb, image_points, **kw)
        rgb = np.asarray(frame_rgb)[..., :3]
        out = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
        out[..., :3] = rgb
        out[..., 3] = 255
        composite_reference(out, layers)
        return out[..., :3].copy()


def missing_texture_layer(
    frame_rgb: np.ndarray, source_points: np.ndarray, target_points: np.ndarray, triangles: np.ndarray, margin: int = 2
) -> Layer:
    """Inner mouth and eye openings copied from the source frame (DESIGN
    §5.8): a crop of the frame around the source's openings, warped from the
    source shape to the target shape."""
    rgb = np.asarray(frame_rgb)[..., :3]
    h, w = rgb.shape[:2]
    used = np.unique(triangles)
    pts = np.asarray(source_points, dtype=np.float64)
    lo = np.clip(np.floor(pts[used].min(axis=0)) - margin, 0, [w - 1, h - 1]).astype(int)
    hi = np.clip(np.ceil(pts[used].max(axis=0)) + margin, 0, [w - 1, h - 1]).astype(int)
    crop = rgb[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    tex = np.empty(crop.shape[:2] + (4,), dtype=np.uint8)
    tex[..., :3] = crop
    tex[..., 3] = 255
    return Layer(texture=tex, src=(pts - lo).astype(np.float32), dst=target_points, triangles=triangles)


def forehead_layer(
    frame_rgb: np.ndarray, source_points: np.ndarray, target_points: np.ndarray, lift: float = 0.06, band: float = 0.1
) -> Layer:
    """A band of the source's own forehead skin drawn just above the avatar's
    brow line, under the bare face, so the source's brows do not show above
    an avatar whose brows sit lower (the 68-point face ends at the brows).

    Its lower edge lies on the avatar's brows (points 17–26) and samples the
    source's skin ``lift`` × the outer-eye-corner distance above the source's
    brows; its upper edge, ``band`` further up, maps onto itself, so the band
    joins the untouched forehead without an edge.
    """
    rgb = np.asarray(frame_rgb)[..., :3]
    h, w = rgb.shape[:2]
    src = np.asarray(source_points, dtype=np.float64)
    dst = np.asarray(target_points, dtype=np.float64)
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
    n = len(lo_src)
    tris = []
    for k in range(n - 1):
        tris += [(k, k + 1, n + k), (k + 1, n + k + 1, n + k)]
    lo = np.clip(np.floor(verts_src.min(axis=0)) - 2, 0, [w - 1, h - 1]).astype(int)
    hi = np.clip(np.ceil(verts_src.max(axis=0)) + 2, 0, [w - 1, h - 1]).astype(int)
    crop = rgb[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    tex = np.empty(crop.shape[:2] + (4,), dtype=np.uint8)
    tex[..., :3] = crop
    tex[..., 3] = 255
    return Layer(
        texture=tex, src=(verts_src - lo).astype(np.float32), dst=verts_dst.astype(np.float32), triangles=tris
    )
