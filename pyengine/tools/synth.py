"""Synthetic subjects: procedural faces with exact 68-point ground truth.

This module is the built-in demo data and the test data. The geometry part
(:func:`face_shape`) turns a subject's geometry and an expression into the
68 iBUG landmarks in *face units*: the jaw spans x in [-1, 1] for a face of
``width = 1``, y grows downwards, the origin sits between the eyes and the
mouth. Rendering, subjects and performance videos build on it.
"""

from __future__ import annotations

import json
import os
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from fractions import Fraction
from functools import lru_cache

import cv2
import numpy as np

from ..aam.landmarks import canonical_template, write_pts
from ..aam.warp import bilinear, rasterize


@dataclass(frozen=True)
class Geometry:
    """Per-subject face geometry (face units)."""

    width: float = 1.0  # jaw half-width
    height: float = 1.0  # jaw depth multiplier (chin distance)
    jaw_square: float = 2.4  # superellipse exponent of the jaw (2 = ellipse)
    chin_y: float = 1.15  # chin below the origin
    jaw_top_y: float = -0.30  # where points 0 and 16 sit
    eye_y: float = -0.38
    eye_dx: float = 0.42  # eye centre distance from the midline
    eye_w: float = 0.19  # eye half-width
    eye_h: float = 0.085  # eye half-height (open)
    brow_y: float = -0.60  # brow baseline
    brow_arch: float = 0.10
    brow_w: float = 0.34  # brow half-length
    nose_top_y: float = -0.36
    nose_tip_y: float = 0.16
    nose_base_y: float = 0.26
    nose_w: float = 0.17  # half-width of the nostrils
    mouth_y: float = 0.62
    mouth_w: float = 0.38  # half-width
    upper_lip: float = 0.07  # upper lip thickness
    lower_lip: float = 0.09
    mouth_gap: float = 0.025  # inner-lip opening at rest


@dataclass(frozen=True)
class Expression:
    """Expression controls, each roughly in [0, 1] (``brows`` in [-1, 1])."""

    mouth_open: float = 0.0
    smile: float = 0.0
    brows: float = 0.0  # +1 raised, -1 frown
    eyes_closed: float = 0.0
    pucker: float = 0.0
    gaze_x: float = 0.0  # iris offset, -1 (image left) .. +1 (image right); does not move landmarks
    gaze_y: float = 0.0  # -1 up .. +1 down

    def asarray(self) -> np.ndarray:
        return np.array([getattr(self, f.name) for f in fields(self)], dtype=np.float64)


NEUTRAL = Expression()


def _mouth(g: Geometry, e: Expression) -> np.ndarray:
    mw = g.mouth_w * (1.0 + 0.18 * e.smile - 0.30 * e.pucker)
    gap = g.mouth_gap + 0.34 * e.mouth_open
    ul, ll = g.upper_lip * (1 + 0.3 * e.pucker), g.lower_lip * (1 + 0.3 * e.pucker)
    lift = 0.09 * e.smile  # corners go up with a smile
    cy = g.mouth_y + 0.10 * e.mouth_open
    top_in = -gap / 2
    bot_in = gap / 2
    # outer lip 48..59
    outer = [
        (-mw, -lift),
        (-0.62 * mw, top_in - ul * 0.95 - 0.5 * lift),
        (-0.25 * mw, top_in - ul * 1.15),
        (0.0, top_in - ul * 0.92),
        (0.25 * mw, top_in - ul * 1.15),
        (0.62 * mw, top_in - ul * 0.95 - 0.5 * lift),
        (mw, -lift),
        (0.62 * mw, bot_in + ll * 0.92 - 0.3 * lift),
        (0.25 * mw, bot_in + ll * 1.08),
        (0.0, bot_in + ll * 1.12),
        (-0.25 * mw, bot_in + ll * 1.08),
        (-0.62 * mw, bot_in + ll * 0.92 - 0.3 * lift),
    ]
    iw = 0.84 * mw
    inner = [
        (-iw, -0.9 * lift),
        (-0.38 * iw, top_in - 0.3 * lift),
        (0.0, top_in),
        (0.38 * iw, top_in - 0.3 * lift),
        (iw, -0.9 * lift),
        (0.38 * iw, bot_in - 0.2 * lift),
        (0.0, bot_in),
        (-0.38 * iw, bot_in - 0.2 * lift),
    ]
    pts = np.array(outer + inner, dtype=np.float64)
    pts[:, 1] += cy
    return pts


def _eye(cx: float, g: Geometry, e: Expression, right: bool) -> np.ndarray:
    w = g.eye_w
    h = max(g.eye_h * (1.0 - e.eyes_closed) * (1.0 - 0.25 * e.smile), 0.006)
    cy = g.eye_y
    # 36 outer, 37, 38 upper, 39 inner, 40, 41 lower (right eye, image left)
    xs = np.array([-w, -w / 3, w / 3, w, w / 3, -w / 3])
    ys = np.array([0.0, -h, -h, 0.0, h * 0.85, h * 0.85])
    if not right:  # left eye 42 inner ... 45 outer: mirror of the right eye
        xs = -xs[[3, 2, 1, 0, 5, 4]]
        ys = ys[[3, 2, 1, 0, 5, 4]]
    return np.stack([cx + xs, cy + ys], axis=1)


def _brow(cx: float, g: Geometry, e: Expression, right: bool) -> np.ndarray:
    t = np.linspace(0.0, 1.0, 5)
    xs = -g.brow_w + 2 * g.brow_w * t
    arch = g.brow_arch * np.sin(np.pi * (0.15 + 0.8 * t))
    up = 0.11 * e.brows
    # the inner ends move more in a frown; raising moves the brow as a whole
    # (a larger inner lift flips the template's thin 19-23-24 triangle)
    inner_up = 0.04 * min(e.brows, 0.0)
    ys = g.brow_y - arch - up - inner_up * (t if right else 1 - t)
    pts = np.stack([cx + xs, ys], axis=1)
    return pts


def face_shape(g: Geometry = Geometry(), e: Expression = NEUTRAL) -> np.ndarray:
    """The 68 landmarks (face units, 0-based iBUG order) of a frontal face."""
    p = np.zeros((68, 2))
    # jaw 0..16: superellipse from (-w, jaw_top) round the chin to (w, jaw_top)
    theta = np.pi * np.arange(17) / 16.0
    c, s = np.cos(theta), np.sin(theta)
    ex = 2.0 / g.jaw_square
    depth = (g.chin_y - g.jaw_top_y) * g.height + 0.16 * e.mouth_open
    p[0:17, 0] = -np.sign(c) * np.abs(c) ** ex * g.width
    p[0:17, 1] = g.jaw_top_y + np.abs(s) ** ex * depth
    p[17:22] = _brow(-g.eye_dx, g, e, right=True)
    p[22:27] = _brow(g.eye_dx, g, e, right=False)
    # nose bridge 27..30 down the midline, base 31..35 left to right
    p[27:31, 0] = 0.0
    p[27:31, 1] = np.linspace(g.nose_top_y, g.nose_tip_y, 4)
    nx = g.nose_w * np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    ny = g.nose_base_y + np.array([-0.035, 0.0, 0.02, 0.0, -0.035])
    p[31:36] = np.stack([nx, ny], axis=1)
    p[36:42] = _eye(-g.eye_dx, g, e, right=True)
    p[42:48] = _eye(g.eye_dx, g, e, right=False)
    p[48:68] = _mouth(g, e)
    return p


def similarity(points: np.ndarray, scale: float, angle_deg: float, tx: float, ty: float) -> np.ndarray:
    """Apply ``x' = s R(θ) x + t`` to ``(n, 2)`` points."""
    a = np.deg2rad(angle_deg)
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * scale
    return np.asarray(points) @ r.T + np.array([tx, ty])


# ==========================================================================
# Pose and light

#: Face units -> pixels at the default pose in a 640x480 frame: the jaw
#: spans 2 face units, so the face is ~220 px wide (the paper's face size).
FACE_PX = 110.0
#: Vertical offset (face units) of the face origin below the frame centre,
#: so the whole head (crown at v ~ -1.55 to chin at ~1.15) is centred.
_ORIGIN_DV = 0.17


@dataclass(frozen=True)
class Pose:
    """Head pose: an in-plane similarity plus an optional slight yaw.

    ``angle`` in degrees (positive turns the face clockwise on screen),
    ``scale`` relative to the default face size, ``tx``/``ty`` pixel offsets
    from the default position (frame centre). ``yaw`` in about [-0.15, 0.15]
    approximates a head turn: the image-right half of the face is compressed
    by ``1 - yaw``, the other half stretched by ``1 + yaw``, and the nose
    shifts sideways by its depth.
    """

    angle: float = 0.0
    scale: float = 1.0
    tx: float = 0.0
    ty: float = 0.0
    yaw: float = 0.0

    def similarity_params(self, size: tuple[int, int] = (480, 640)) -> tuple[float, float, float, float]:
        """``(scale_px, angle_deg, tx_px, ty_px)`` for :func:`similarity` from
        face units to the pixels of a frame of ``size = (height, width)``."""
        h, w = int(size[0]), int(size[1])
        s = FACE_PX * min(h / 480.0, w / 640.0) * self.scale
        cx = (w - 1) / 2.0 + self.tx
        cy = (h - 1) / 2.0 + _ORIGIN_DV * FACE_PX * min(h / 480.0, w / 640.0) + self.ty
        return float(s), float(self.angle), float(cx), float(cy)


DEFAULT_POSE = Pose()

#: Depth (face units, toward the camera) of the nose landmarks, used by yaw.
_DEPTH = np.zeros(68)
_DEPTH[27:31] = [0.05, 0.10, 0.17, 0.25]
_DEPTH[31:36] = [0.08, 0.12, 0.15, 0.12, 0.08]
_DEPTH[48:68] = 0.04


def _yaw(points: np.ndarray, yaw: float, depth: np.ndarray | None = None) -> np.ndarray:
    p = np.array(points, dtype=np.float64, copy=True)
    if yaw == 0.0:
        return p
    p[:, 0] *= 1.0 - yaw * np.sign(p[:, 0])
    if depth is not None:
        p[:, 0] += 0.6 * yaw * depth
    return p


def posed_shape(
    subject: Subject | str, expression: Expression = NEUTRAL, pose: Pose | None = None, size=(480, 640)
) -> np.ndarray:
    """The exact 0-based pixel landmarks :func:`render` draws (68, 2)."""
    subject = get_subject(subject)
    pose = pose or DEFAULT_POSE
    p = _yaw(face_shape(subject.geometry, expression), pose.yaw, _DEPTH)
    return similarity(p, *pose.similarity_params(size))


@dataclass(frozen=True)
class Light:
    """A directional light. ``direction`` points towards the light in the
    camera frame (x right, y down, z towards the camera)."""

    direction: tuple[float, float, float] = (-0.35, -0.45, 0.82)
    ambient: float = 0.42
    diffuse: float = 0.66
    color: tuple[float, float, float] = (1.0, 0.98, 0.95)
    specular: float = 1.0

    def unit(self) -> np.ndarray:
        d = np.asarray(self.direction, dtype=np.float64)
        return d / np.linalg.norm(d)


DEFAULT_LIGHT = Light()


def random_light(rng: np.random.Generator) -> Light:
    """A plausible indoor light: from the front-top-left/right, varying
    brightness and colour temperature."""
    az = rng.uniform(-0.55, 0.55)
    el = rng.uniform(-0.65, -0.15)
    d = (az, el, 0.85)
    warm = rng.uniform(-0.06, 0.06)
    return Light(
        direction=d,
        ambient=float(rng.uniform(0.34, 0.5)),
        diffuse=float(rng.uniform(0.55, 0.75)),
        color=(1.0 + warm, 1.0, 1.0 - warm),
        specular=float(rng.uniform(0.6, 1.3)),
    )


# ==========================================================================
# Subjects


@dataclass(frozen=True)
class Appearance:
    """Colours (linear-ish RGB in [0, 1]) and texture settings of a subject."""

    skin: tuple[float, float, float]
    lip: tuple[float, float, float]
    brow: tuple[float, float, float]
    hair: tuple[float, float, float]
    iris: tuple[float, float, float]
    shirt: tuple[float, float, float]
    hair_style: str = "short"  # long | short | bald | spiky | slick | parted
    ears: str = "human"  # human | round | pointy | long
    freckles: float = 0.0
    blush: float = 0.25
    blush_color: tuple[float, float, float] = (0.85, 0.35, 0.35)
    warts: float = 0.0
    stubble: float = 0.0
    wrinkles: float = 0.2
    pores: float = 0.018
    mottling: float = 0.05
    eye_shadow: tuple[float, float, float] | None = None
    eye_shadow_amount: float = 0.0
    brow_thick: float = 0.09
    iris_size: float = 0.46  # iris radius over eye half-width
    teeth: tuple[float, float, float] = (0.93, 0.9, 0.82)
    fangs: bool = False
    shine: float = 0.18
    lash: tuple[float, float, float] = (0.08, 0.06, 0.05)
    tex_seed: int = 0


@dataclass(frozen=True)
class Subject:
    """A synthetic subject (a person or an avatar): geometry + appearance."""

    name: str
    geometry: Geometry
    appearance: Appearance
    kind: str = "human"  # human | avatar


SUBJECTS: dict[str, Subject] = {
    s.name: s
    for s in [
        Subject(
            "alice",
            Geometry(
                width=0.95, jaw_square=2.2, chin_y=1.12, eye_h=0.095, brow_arch=0.12, brow_y=-0.61,
                nose_w=0.15, nose_tip_y=0.15, nose_base_y=0.25, mouth_w=0.36, upper_lip=0.07, lower_lip=0.1,
            ),
            Appearance(
                skin=(0.86, 0.68, 0.58), lip=(0.72, 0.32, 0.36), brow=(0.24, 0.15, 0.1), hair=(0.38, 0.22, 0.12),
                iris=(0.3, 0.45, 0.22), shirt=(0.2, 0.35, 0.6), hair_style="long", freckles=0.6, blush=0.35,
                brow_thick=0.075, stubble=0.0, wrinkles=0.1, tex_seed=11,
            ),
        ),
        Subject(
            "bob",
            Geometry(
                width=1.02, jaw_square=2.9, chin_y=1.18, eye_h=0.075, brow_y=-0.57, brow_arch=0.05,
                brow_w=0.36, nose_w=0.19, nose_tip_y=0.18, nose_base_y=0.28, mouth_w=0.4, upper_lip=0.055,
                lower_lip=0.075, mouth_y=0.64,
            ),
            Appearance(
                skin=(0.66, 0.47, 0.35), lip=(0.55, 0.3, 0.27), brow=(0.12, 0.08, 0.06), hair=(0.12, 0.09, 0.07),
                iris=(0.3, 0.18, 0.1), shirt=(0.55, 0.56, 0.52), hair_style="short", blush=0.12,
                stubble=0.7, brow_thick=0.11, wrinkles=0.3, tex_seed=23,
            ),
        ),
        Subject(
            "ogre",
            Geometry(
                width=1.15, height=1.05, jaw_square=3.2, chin_y=1.2, eye_dx=0.38, eye_w=0.15, eye_h=0.07,
                brow_y=-0.55, brow_arch=0.04, brow_w=0.3, nose_top_y=-0.3, nose_tip_y=0.22, nose_base_y=0.34,
                nose_w=0.3, mouth_y=0.74, mouth_w=0.5, upper_lip=0.09, lower_lip=0.12,
            ),
            Appearance(
                skin=(0.48, 0.6, 0.28), lip=(0.4, 0.38, 0.2), brow=(0.14, 0.16, 0.06), hair=(0.2, 0.22, 0.1),
                iris=(0.55, 0.4, 0.1), shirt=(0.45, 0.32, 0.18), hair_style="bald", ears="round", blush=0.15,
                blush_color=(0.6, 0.45, 0.25), warts=1.0, brow_thick=0.12, wrinkles=0.45, pores=0.028,
                mottling=0.09, teeth=(0.86, 0.82, 0.6), shine=0.3, tex_seed=37,
            ),
            kind="avatar",
        ),
        Subject(
            "goblin",
            Geometry(
                width=0.92, height=1.1, jaw_square=1.8, chin_y=1.25, eye_dx=0.4, eye_w=0.18, eye_h=0.09,
                brow_arch=0.16, brow_y=-0.63, nose_top_y=-0.35, nose_tip_y=0.3, nose_base_y=0.38, nose_w=0.16,
                mouth_y=0.76, mouth_w=0.55, upper_lip=0.05, lower_lip=0.06,
            ),
            Appearance(
                skin=(0.62, 0.6, 0.34), lip=(0.36, 0.22, 0.2), brow=(0.16, 0.12, 0.06), hair=(0.1, 0.1, 0.1),
                iris=(0.7, 0.42, 0.04), shirt=(0.32, 0.14, 0.12), hair_style="spiky", ears="long", blush=0.2,
                blush_color=(0.7, 0.4, 0.3), warts=0.5, wrinkles=0.7, pores=0.026, mottling=0.08,
                teeth=(0.85, 0.8, 0.55), fangs=True, brow_thick=0.08, iris_size=0.5, shine=0.28, tex_seed=41,
            ),
            kind="avatar",
        ),
        Subject(
            "joker",
            Geometry(
                width=1.0, jaw_square=2.4, eye_dx=0.44, eye_w=0.14, eye_h=0.055, brow_y=-0.66, brow_arch=0.2,
                brow_w=0.3, nose_w=0.15, mouth_y=0.66, mouth_w=0.6, upper_lip=0.06, lower_lip=0.08,
            ),
            Appearance(
                skin=(0.9, 0.89, 0.86), lip=(0.75, 0.08, 0.1), brow=(0.1, 0.1, 0.1), hair=(0.18, 0.5, 0.2),
                iris=(0.25, 0.35, 0.2), shirt=(0.42, 0.18, 0.52), hair_style="slick", blush=0.1,
                eye_shadow=(0.1, 0.1, 0.14), eye_shadow_amount=0.8, brow_thick=0.08, pores=0.014,
                mottling=0.03, iris_size=0.5, shine=0.25, tex_seed=53,
            ),
            kind="avatar",
        ),
        Subject(
            "elf",
            Geometry(
                width=0.86, height=1.05, jaw_square=2.0, chin_y=1.2, eye_dx=0.43, eye_w=0.22, eye_h=0.125,
                brow_y=-0.64, brow_arch=0.12, nose_w=0.12, nose_tip_y=0.14, mouth_w=0.3, upper_lip=0.06,
                lower_lip=0.085,
            ),
            Appearance(
                skin=(0.93, 0.8, 0.72), lip=(0.8, 0.42, 0.48), brow=(0.24, 0.16, 0.08), hair=(0.88, 0.78, 0.5),
                iris=(0.2, 0.45, 0.75), shirt=(0.2, 0.5, 0.3), hair_style="parted", ears="pointy", blush=0.3,
                freckles=0.15, eye_shadow=(0.42, 0.3, 0.48), eye_shadow_amount=0.45, brow_thick=0.08,
                iris_size=0.55, wrinkles=0.0, pores=0.014, shine=0.2, tex_seed=67, lash=(0.12, 0.09, 0.06),
            ),
            kind="avatar",
        ),
    ]
}


def get_subject(subject: Subject | str) -> Subject:
    if isinstance(subject, Subject):
        return subject
    try:
        return SUBJECTS[subject]
    except KeyError:
        raise KeyError(f"unknown subject {subject!r} (known: {', '.join(SUBJECTS)})") from None


# ==========================================================================
# Drawing helpers (float32 images in [0, 1])


def _fbm(shape, rng, cells=((48, 1.0), (16, 0.5), (6, 0.25), (2.5, 0.12))) -> np.ndarray:
    """Fractal value noise, zero mean, unit std; ``cells`` = (feature px, amplitude)."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    for cell, amp in cells:
        gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    out -= out.mean()
    return out / (out.std() + 1e-6)


def _fix(pts) -> np.ndarray:
    return np.round(np.asarray(pts, dtype=np.float64) * 16).astype(np.int32).reshape(-1, 1, 2)


def _poly_mask(shape, pts, blur: float = 0.0) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [_fix(pts)], 255, cv2.LINE_AA, 4)
    f = m.astype(np.float32) / 255.0
    return cv2.GaussianBlur(f, (0, 0), blur) if blur > 0 else f


def _line_mask(shape, pts, thickness: int, blur: float = 0.0, closed: bool = False) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.polylines(m, [_fix(pts)], closed, 255, max(1, int(round(thickness))), cv2.LINE_AA, 4)
    f = m.astype(np.float32) / 255.0
    return cv2.GaussianBlur(f, (0, 0), blur) if blur > 0 else f


def _lerp(img, color, alpha):
    a = np.asarray(alpha, np.float32)[..., None]
    return img * (1.0 - a) + np.asarray(color, np.float32) * a


def _gauss(x, y, cx, cy, sx, sy):
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2)).astype(np.float32)


def _pair(x, y, cx, cy, sx, sy):
    """A symmetric pair of Gaussian bumps at (±cx, cy), smooth across x = 0."""
    return _gauss(x, y, cx, cy, sx, sy) + _gauss(x, y, -cx, cy, sx, sy)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / np.maximum(e1 - e0, 1e-6), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _normals(height: np.ndarray, px_per_unit: float) -> np.ndarray:
    gy, gx = np.gradient(height.astype(np.float32) * np.float32(px_per_unit))
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


def _shade(normals: np.ndarray, light: Light, angle_deg: float, shine: np.ndarray | float):
    """(diffuse factor (H, W), specular (H, W)) with the light rotated into the face frame."""
    l = light.unit()
    a = np.deg2rad(-angle_deg)
    lx, ly = np.cos(a) * l[0] - np.sin(a) * l[1], np.sin(a) * l[0] + np.cos(a) * l[1]
    lv = np.array([lx, ly, l[2]], np.float32)
    ndl = normals @ lv
    wrap = np.clip((ndl + 0.25) / 1.25, 0.0, 1.0)
    diff = light.ambient + light.diffuse * wrap
    hv = lv + np.array([0, 0, 1], np.float32)
    hv /= np.linalg.norm(hv)
    spec = np.clip(normals @ hv, 0.0, 1.0) ** 24 * (light.specular * shine)
    return diff.astype(np.float32), spec.astype(np.float32)


def _jaw_v(u, g: Geometry):
    """The neutral jaw curve v(u) (face units) for |u| <= width."""
    depth = (g.chin_y - g.jaw_top_y) * g.height
    r = np.clip(np.abs(u) / g.width, 0.0, 1.0)
    return g.jaw_top_y + (1.0 - r**g.jaw_square) ** (1.0 / g.jaw_square) * depth


def _head_top(g: Geometry) -> float:
    return g.brow_y - 0.95


def _head_outline(g: Geometry, n: int = 64) -> np.ndarray:
    """Closed head silhouette (face units): skull arc over the top, jaw below."""
    th = np.linspace(0.0, np.pi, n)
    top = g.jaw_top_y - _head_top(g)
    skull = np.stack([-np.cos(th) * g.width * 1.02, g.jaw_top_y - np.sin(th) ** (2 / 2.3) * top], axis=1)
    u = np.linspace(g.width, -g.width, n)
    jaw = np.stack([u, _jaw_v(u, g)], axis=1)
    return np.concatenate([skull, jaw])


# ==========================================================================
# Per-subject assets: the texture on the canonical template grid (warped
# with the landmarks) and a head "canvas" in face units (moved by the pose
# only): background-free shoulders, neck, hair, ears and forehead.

_FIELD_PX = 128.0  # skin field resolution (px per normalised face unit)
_FIELD_U = (-2.0, 2.0)
_FIELD_V = (-2.4, 2.0)
_CANVAS_PX = 92.0
_CANVAS_U = (-3.3, 3.3)
_CANVAS_V = (-2.5, 3.6)


@dataclass(frozen=True)
class _Assets:
    grid_albedo: np.ndarray  # (Ht, Wt, 3) template-grid albedo
    grid_alpha: np.ndarray  # (Ht, Wt) coverage (feathered outline)
    grid_smile: np.ndarray  # (Ht, Wt) darkening with a smile (folds, cheeks)
    grid_frown: np.ndarray  # (Ht, Wt) darkening with a frown
    grid_normals: np.ndarray  # (Ht, Wt, 3)
    grid_shine: np.ndarray  # (Ht, Wt) specular weight
    canvas_albedo: np.ndarray  # (Hc, Wc, 3) premultiplied
    canvas_alpha: np.ndarray  # (Hc, Wc)
    canvas_normals: np.ndarray
    canvas_shine: np.ndarray
    canvas_wrinkle: np.ndarray  # (Hc, Wc) forehead lines (raised brows)
    front_albedo: np.ndarray  # premultiplied
    front_alpha: np.ndarray
    skin_tris: np.ndarray  # template triangles without the holes


def _template_frame():
    """Template points and the map (k, offset) from neutral face units to the grid."""
    t = canonical_template()
    f0 = face_shape(Geometry(), NEUTRAL)
    a = np.column_stack([f0.ravel(), np.tile([1.0, 0.0], 68), np.tile([0.0, 1.0], 68)])
    sol, *_ = np.linalg.lstsq(a, t.points.ravel(), rcond=None)
    return t, float(sol[0]), np.array(sol[1:3])


def _skin_field(s: Subject):
    """Albedo (H, W, 3) and bump height (H, W) over normalised face units."""
    ap = s.appearance
    rng = np.random.default_rng(ap.tex_seed)
    h = int((_FIELD_V[1] - _FIELD_V[0]) * _FIELD_PX)
    w = int((_FIELD_U[1] - _FIELD_U[0]) * _FIELD_PX)
    base = np.asarray(ap.skin, np.float32)
    low = _fbm((h, w), rng, ((60, 1.0), (25, 0.6)))
    tint = _fbm((h, w), rng, ((40, 1.0), (14, 0.4)))
    pores = _fbm((h, w), rng, ((1.4, 1.0), (3.0, 0.35)))
    alb = np.empty((h, w, 3), np.float32)
    alb[:] = base
    alb *= (1.0 + ap.mottling * low)[..., None]
    alb += (ap.mottling * 0.6 * tint)[..., None] * np.array([0.6, -0.2, -0.3], np.float32)
    alb *= (1.0 + ap.pores * pores)[..., None]
    bump = 0.0006 * pores
    uu, vv = np.meshgrid(
        _FIELD_U[0] + (np.arange(w) + 0.5) / _FIELD_PX, _FIELD_V[0] + (np.arange(h) + 0.5) / _FIELD_PX
    )
    if ap.freckles > 0:
        n = int(900 * ap.freckles)
        fu = rng.normal(0, 0.42, n)
        fv = rng.normal(0.0, 0.22, n) - 0.02
        m = np.zeros((h, w), np.float32)
        for x, y, r, k in zip(fu, fv, rng.uniform(0.7, 2.0, n), rng.uniform(0.3, 1.0, n)):
            cv2.circle(m, (int((x - _FIELD_U[0]) * _FIELD_PX), int((y - _FIELD_V[0]) * _FIELD_PX)), int(r + 0.5),
                       float(k), -1, cv2.LINE_AA)
        m = cv2.GaussianBlur(np.minimum(m, 1.0), (0, 0), 0.8)
        alb = _lerp(alb, base * np.array([0.72, 0.55, 0.45], np.float32), 0.55 * m)
    if ap.warts > 0:
        n = int(22 * ap.warts)
        wu = rng.uniform(-0.9, 0.9, n)
        wv = rng.uniform(-1.3, 1.0, n)
        for x, y, r in zip(wu, wv, rng.uniform(0.015, 0.04, n)):
            g = _gauss(uu, vv, x, y, r, r)
            bump = bump + 0.018 * g * (r / 0.03)
            alb = _lerp(alb, base * np.array([0.78, 0.72, 0.6], np.float32), 0.6 * g)
    return alb, bump.astype(np.float32)


def _sample_field(field: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    mx = ((u - _FIELD_U[0]) * _FIELD_PX - 0.5).astype(np.float32)
    my = ((v - _FIELD_V[0]) * _FIELD_PX - 0.5).astype(np.float32)
    return cv2.remap(field, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _face_height(u, v):
    """Macro relief of the canonical face (neutral face units)."""
    z = np.sqrt(np.clip(1.0 - (u / 1.08) ** 2 - ((v + 0.18) / 1.55) ** 2, 0.0, 1.0)) ** 0.8 * 0.9
    z -= 0.1 * _pair(u, v, 0.42, -0.36, 0.2, 0.13)  # eye sockets
    z += 0.05 * _pair(u, v, 0.4, -0.6, 0.35, 0.07)  # brow ridge
    ridge = _smoothstep(-0.42, 0.2, v) * (1.0 - _smoothstep(0.18, 0.3, v))
    z += 0.2 * ridge * np.exp(-0.5 * (u / (0.06 + 0.05 * _smoothstep(-0.4, 0.2, v))) ** 2)
    z += 0.1 * _gauss(u, v, 0.0, 0.15, 0.09, 0.08)  # nose tip
    z += 0.05 * _pair(u, v, 0.14, 0.21, 0.06, 0.06)  # alae
    z += 0.06 * _pair(u, v, 0.52, 0.02, 0.2, 0.17)  # cheekbones
    z += 0.04 * _gauss(u, v, 0.0, 0.62, 0.33, 0.09)  # lips
    z -= 0.02 * _gauss(u, v, 0.0, 0.8, 0.2, 0.05)  # under the lip
    z += 0.05 * _gauss(u, v, 0.0, 1.0, 0.22, 0.12)  # chin
    return z.astype(np.float32)


def _strands(shape, rng, along_x: bool = False) -> np.ndarray:
    h, w = shape
    if along_x:
        g = rng.standard_normal((max(2, h // 2), max(2, w // 30))).astype(np.float32)
    else:
        g = rng.standard_normal((max(2, h // 30), max(2, w // 2))).astype(np.float32)
    s = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    s2 = _fbm(shape, rng, ((30, 1.0),))
    return np.clip(0.5 + 0.22 * s + 0.12 * s2, 0.0, 1.0)


@lru_cache(maxsize=16)
def _assets(s: Subject) -> _Assets:
    g, ap = s.geometry, s.appearance
    rng = np.random.default_rng(ap.tex_seed + 1)
    field, bump_field = _skin_field(s)
    fieldb = np.concatenate([field, bump_field[..., None]], axis=-1)

    # ---------------------------------------------------------------- template grid
    t, k, off = _template_frame()
    T = t.points
    ht, wt = t.grid_shape
    X, Y = np.meshgrid(np.arange(wt, dtype=np.float32), np.arange(ht, dtype=np.float32))
    U, V = (X - off[0]) / k, (Y - off[1]) / k
    fb = _sample_field(fieldb, U, V)
    alb, bump = fb[..., :3].copy(), fb[..., 3].copy()
    height = _face_height(U, V) + bump
    shine = np.full((ht, wt), ap.shine, np.float32)
    shp = (ht, wt)
    up = k  # grid px per face unit
    # fades overlays out towards the mesh outline (the texture must meet the canvas there)
    hull = cv2.convexHull(T.astype(np.float32)).reshape(-1, 2)
    inside = (_poly_mask(shp, hull) > 0.5).astype(np.uint8)
    edge = _smoothstep(0.0, 0.1 * up, cv2.distanceTransform(inside, cv2.DIST_L2, 5)).astype(np.float32)

    # darker, warmer periphery; rosy cheeks and nose tip
    alb *= (1.0 - 0.10 * _smoothstep(0.55, 1.05, np.hypot(U / 1.0, (V - 0.3) / 1.1)))[..., None]
    for sx in (-1, 1):
        cx = 0.55 * T[36 if sx < 0 else 45] + 0.45 * T[48 if sx < 0 else 54] + np.array([sx * 0.05 * up, 0.0])
        alb = _lerp(alb, ap.blush_color, ap.blush * edge * _gauss(X, Y, cx[0], cx[1], 0.17 * up, 0.13 * up))
    alb = _lerp(alb, ap.blush_color, 0.5 * ap.blush * _gauss(X, Y, T[30, 0], T[30, 1], 0.07 * up, 0.06 * up))

    # stubble: dense fine dark dots around the mouth, chin and jaw
    if ap.stubble > 0:
        region = _poly_mask(shp, np.concatenate([T[3:14], T[[54, 35, 33, 31, 48]]]), blur=6)
        region = np.clip(region * 1.4, 0, 1) * (1 - _poly_mask(shp, T[48:60], blur=1.5))
        dots = (_fbm(shp, rng, ((1.3, 1.0), (3, 0.4))) > 0.6).astype(np.float32)
        alb = _lerp(alb, np.asarray(ap.hair) * 0.9, ap.stubble * region * (0.22 + 0.5 * dots))

    # nasolabial folds (deepen with a smile)
    smile = np.zeros(shp, np.float32)
    frown = np.zeros(shp, np.float32)
    fold = np.zeros(shp, np.float32)
    for a, b, sx in ((31, 48, -1), (35, 54, 1)):
        p0 = T[a] + np.array([sx * 0.06, -0.05]) * up
        p2 = T[b] + np.array([sx * 0.05, 0.03]) * up
        p1 = (p0 + p2) / 2 + np.array([sx * 0.06, 0.0]) * up
        ts = np.linspace(0, 1, 12)[:, None]
        curve = (1 - ts) ** 2 * p0 + 2 * (1 - ts) * ts * p1 + ts**2 * p2
        fold = np.maximum(fold, _line_mask(shp, curve, 2, blur=2.2))
        smile = np.maximum(smile, _line_mask(shp, curve, 4, blur=4.0))
        # cheek bulge above the fold with a smile
        c = T[a] + np.array([sx * 0.2, -0.06]) * up
        smile -= 0.5 * _gauss(X, Y, c[0], c[1], 0.1 * up, 0.08 * up)
    alb *= (1.0 - (0.1 + 0.25 * ap.wrinkles) * fold)[..., None]
    height -= 0.01 * fold
    # frown lines between the brows
    for sx in (-1, 1):
        x0 = (T[21, 0] + T[22, 0]) / 2 + sx * 0.05 * up
        seg = [(x0, T[21, 1] + 0.03 * up), (x0 - sx * 0.01 * up, T[27, 1])]
        frown = np.maximum(frown, _line_mask(shp, seg, 2, 1.2))
    # crow's feet and under-eye lines
    if ap.wrinkles > 0:
        wr = np.zeros(shp, np.float32)
        for corner, sx in ((36, -1), (45, 1)):
            c = T[corner]
            for ang in (-25, 0, 25):
                d = np.array([np.cos(np.deg2rad(ang)) * sx, np.sin(np.deg2rad(ang))])
                wr = np.maximum(wr, _line_mask(shp, [c + d * 0.04 * up, c + d * 0.13 * up], 1, 0.7))
        for a, b in ((41, 40), (47, 46)):
            m = (T[a] + T[b]) / 2 + np.array([0, 0.07 * up])
            wr = np.maximum(wr, _line_mask(shp, [m - (0.08 * up, -0.01 * up), m, m + (0.08 * up, 0.01 * up)], 1, 1.0))
        alb *= (1.0 - 0.28 * ap.wrinkles * wr)[..., None]
        smile += 0.6 * wr

    # nose: nostrils, alae creases, bridge shadows come from the relief
    nose_w = abs(T[35, 0] - T[31, 0]) / 2
    nost = np.zeros(shp, np.uint8)
    for a, b, sx in ((31, 32, -1), (35, 34, 1)):
        c = 0.45 * T[a] + 0.55 * T[b] + np.array([0.0, -0.028 * up])
        axes = (max(2, int(round(0.3 * nose_w))), max(1, int(round(0.13 * nose_w))))
        cv2.ellipse(nost, (int(round(c[0])), int(round(c[1]))), axes, 18 * sx, 0, 360, 255, -1, cv2.LINE_AA)
    nost_f = cv2.GaussianBlur(nost.astype(np.float32) / 255, (0, 0), 1.2)
    alb *= (1.0 - 0.78 * nost_f)[..., None]
    height -= 0.02 * nost_f
    alae = np.zeros(shp, np.float32)
    for a, sx in ((31, -1), (35, 1)):
        c = T[a]
        arc = [c + np.array([sx * 0.01, -0.12]) * up, c + np.array([sx * 0.045, -0.06]) * up,
               c + np.array([sx * 0.03, 0.0]) * up, c + np.array([-sx * 0.02, 0.02]) * up]
        alae = np.maximum(alae, _line_mask(shp, arc, 2, 1.6))
    alb *= (1.0 - 0.3 * alae)[..., None]
    # shadow under the nose base
    alb *= (1.0 - 0.18 * _gauss(X, Y, T[33, 0], T[33, 1] + 0.035 * up, 0.12 * up, 0.03 * up))[..., None]

    # lips: colour, vertical lines, darker upper lip, lower-lip highlight
    lips = _poly_mask(shp, T[48:60], blur=0.9)
    lines = 0.5 + 0.5 * np.cos(2 * np.pi * (X + 2.0 * _fbm(shp, rng, ((6, 1.0),))) / 3.4)
    lipcol = np.empty((ht, wt, 3), np.float32)
    lipcol[:] = ap.lip
    upper = (Y < (T[62, 1] + T[66, 1]) / 2).astype(np.float32)
    upper = cv2.GaussianBlur(upper, (0, 0), 1.0)
    lipcol *= (1.0 - 0.2 * lines**3 * (1 - 0.5 * upper) - 0.12 * upper)[..., None]
    lipcol *= (1.0 - 0.25 * _line_mask(shp, T[60:68], 3, 1.5, closed=True))[..., None]
    hl = _gauss(X, Y, T[57, 0], (T[57, 1] + T[66, 1]) / 2, 0.12 * up, 0.025 * up)
    lipcol = _lerp(lipcol, (1, 0.92, 0.92), 0.18 * hl)
    alb = _lerp(alb, lipcol, lips)
    shine = shine + 0.5 * lips
    height += 0.012 * lips
    # philtrum
    for sx in (-1, 1):
        seg = [T[33] + (sx * 0.025 * up, 0.01 * up), T[51] + (sx * 0.035 * up, -0.01 * up)]
        alb *= (1 - 0.08 * _line_mask(shp, seg, 2, 1.5))[..., None]

    # eyes: eyelids, crease, eye shadow, lashes, lower-lid line, under-eye shadow
    for ids in ((36, 37, 38, 39, 40, 41), (42, 43, 44, 45, 46, 47)):
        P = T[list(ids)]
        c = (P[0] + P[3]) / 2
        ew = abs(P[3, 0] - P[0, 0]) / 2
        eh = abs(P[1, 1] - P[4, 1]) / 2
        upper_lid = P[[0, 1, 2, 3]]
        crease = upper_lid.copy()
        crease[1:3, 1] -= 0.055 * up
        crease[[0, 3], 1] -= 0.01 * up
        lid_region = _poly_mask(shp, np.concatenate([upper_lid, crease[::-1]]), blur=2.0)
        # periorbital darkening (also what a Haar cascade keys on: eyes darker than cheeks)
        alb *= (1 - 0.13 * _gauss(X, Y, c[0], c[1] - 0.02 * up, 1.35 * ew, 0.1 * up))[..., None]
        alb *= (1 - 0.08 * lid_region)[..., None]
        if ap.eye_shadow is not None:
            region = _gauss(X, Y, c[0], c[1] - 0.05 * up, ew * 1.25, eh * 1.9 + 0.04 * up)
            alb = _lerp(alb, ap.eye_shadow, ap.eye_shadow_amount * region * edge)
        alb *= (1 - 0.3 * _line_mask(shp, crease, 2, 1.3))[..., None]
        lash = upper_lid.copy()
        lash[:, 1] -= 1.2
        alb = _lerp(alb, ap.lash, 0.92 * _line_mask(shp, lash, 3, 0.6))
        lower_lid = P[[3, 4, 5, 0]] + np.array([0.0, 1.0])
        alb = _lerp(alb, ap.lash, 0.35 * _line_mask(shp, lower_lid, 1, 0.7))
        alb *= (1 - 0.14 * _gauss(X, Y, c[0], c[1] + eh + 0.06 * up, ew * 1.1, 0.05 * up))[..., None]

    # brows: a soft base and many hair strokes slanting to the temples
    for ids, sx in ((range(17, 22), -1), (range(22, 27), 1)):
        B = T[list(ids)]
        if sx < 0:
            B = B[::-1]  # inner end first
        dense = np.linspace(0, 1, 40)
        seg = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(B, axis=0), axis=1))])
        bx = np.interp(dense * seg[-1], seg, B[:, 0])
        by = np.interp(dense * seg[-1], seg, B[:, 1])
        thick = ap.brow_thick * up * (1.0 - 0.55 * dense**1.5)
        band = np.concatenate([np.stack([bx, by + 0.1 * thick], 1), np.stack([bx, by + thick], 1)[::-1]])
        base_m = _poly_mask(shp, band, blur=1.5)
        alb = _lerp(alb, ap.brow, 0.6 * base_m)
        strokes = np.zeros(shp, np.uint8)
        n = int(260 * ap.brow_thick / 0.06)
        tt = rng.uniform(0, 1, n)
        off_ = rng.uniform(0.1, 1.0, n)
        for ti, oi in zip(tt, off_):
            x = np.interp(ti, dense, bx)
            y = np.interp(ti, dense, by) + oi * np.interp(ti, dense, thick)
            ang = np.deg2rad(-20 - 25 * ti + rng.normal(0, 8))  # up and out towards the temple
            L = rng.uniform(0.035, 0.07) * up
            p0 = np.array([x, y])
            p1 = p0 + np.array([sx * np.cos(ang) * L, np.sin(ang) * L])
            cv2.line(strokes, tuple(_fix(p0)[0, 0]), tuple(_fix(p1)[0, 0]), int(rng.uniform(150, 255)), 1,
                     cv2.LINE_AA, 4)
        sm = strokes.astype(np.float32) / 255
        inside = _poly_mask(shp, np.concatenate([T[17:27], T[[16, 0]]]), blur=0)
        alb = _lerp(alb, np.asarray(ap.brow) * 0.8, 0.95 * sm * inside)
        height += 0.004 * base_m

    grid_normals = _normals(height, up)
    # coverage: feathered along the mesh outline except the brows' top edges (the
    # brow hair sits right below its landmarks and must stay opaque)
    hull_idx = cv2.convexHull(T.astype(np.float32), returnPoints=False).ravel()
    soft = np.zeros(shp, np.uint8)
    for a, b in zip(hull_idx, np.roll(hull_idx, -1)):
        if (17 <= a <= 21 and 17 <= b <= 21) or (22 <= a <= 26 and 22 <= b <= 26):
            continue
        cv2.line(soft, tuple(_fix(T[a])[0, 0]), tuple(_fix(T[b])[0, 0]), 255, 1, cv2.LINE_8, 4)
    dist = cv2.distanceTransform((soft == 0).astype(np.uint8), cv2.DIST_L2, 5)
    grid_alpha = _smoothstep(0.0, 0.05 * up, dist) * _poly_mask(shp, hull)

    # ---------------------------------------------------------------- canvas (face units)
    hc = int((_CANVAS_V[1] - _CANVAS_V[0]) * _CANVAS_PX)
    wc = int((_CANVAS_U[1] - _CANVAS_U[0]) * _CANVAS_PX)
    cshape = (hc, wc)
    cu, cv_ = np.meshgrid(
        (_CANVAS_U[0] + (np.arange(wc) + 0.5) / _CANVAS_PX).astype(np.float32),
        (_CANVAS_V[0] + (np.arange(hc) + 0.5) / _CANVAS_PX).astype(np.float32),
    )

    def to_c(p):
        p = np.asarray(p, np.float64)
        cx = (p[..., 0] - _CANVAS_U[0]) * _CANVAS_PX - 0.5
        return np.stack([cx, (p[..., 1] - _CANVAS_V[0]) * _CANVAS_PX - 0.5], -1)

    cp = _CANVAS_PX
    col = np.zeros((hc, wc, 3), np.float32)  # straight (not premultiplied) colour
    alpha = np.zeros(cshape, np.float32)
    nrm = np.zeros((hc, wc, 3), np.float32)
    nrm[..., 2] = 1
    cshine = np.zeros(cshape, np.float32)

    def put(c_rgb, a, n=None, sh=0.0):
        nonlocal col, alpha, nrm, cshine
        a = np.clip(a, 0, 1).astype(np.float32)
        col = col * (1 - a[..., None]) + c_rgb * a[..., None]
        if n is not None:
            nrm = nrm * (1 - a[..., None]) + n * a[..., None]
        cshine = cshine * (1 - a) + sh * a
        alpha = alpha + a * (1 - alpha)

    head_top = _head_top(g)
    chin = g.jaw_top_y + (g.chin_y - g.jaw_top_y) * g.height
    skin_field = _sample_field(fieldb, cu / g.width, cv_)

    # shoulders and shirt
    au = np.abs(cu)
    # shoulder line: from the neck down to the deltoids, then the arms
    shoulder = chin + 0.34 + 0.3 * _smoothstep(0.45, 1.7, au) + 0.9 * _smoothstep(1.55, 2.35, au) ** 2
    collar = chin + 0.5 + 0.25 * (cu / (0.62 * g.width)) ** 2
    shirt_a = _smoothstep(0, 3 / cp, cv_ - shoulder) * _smoothstep(0, 3 / cp, cv_ - np.minimum(collar, shoulder + 0.6))
    shirt_a *= _smoothstep(0, 3 / cp, 2.3 + 0.12 * np.clip(cv_ - chin - 1.0, 0, None) - au)
    fabric = _fbm(cshape, rng, ((40, 1.0), (8, 0.3), (2, 0.15)))
    folds = np.sin(cu * 9 + 2 * _fbm(cshape, rng, ((60, 1.0),))) * _smoothstep(0.2, 1.2, cv_ - shoulder)
    shirt = np.asarray(ap.shirt, np.float32) * (1 + 0.06 * fabric + 0.08 * folds)[..., None]
    # a darker collar band
    shirt *= (1 - 0.25 * (1 - _smoothstep(0.0, 0.06, cv_ - collar)) * (au < 0.8 * g.width))[..., None]
    shirt_h = np.sqrt(np.clip(1 - (cu / 2.4) ** 2, 0, 1)) * 0.8 + 0.2 * _smoothstep(0, 0.4, cv_ - shoulder)

    # hair behind the head
    hair = np.asarray(ap.hair, np.float32)
    strands = _strands(cshape, rng)
    hair_col = hair * (0.6 + 0.8 * strands)[..., None]
    hcy = (head_top + g.jaw_top_y) / 2 + 0.05
    hry = (g.jaw_top_y - head_top) * 0.62 + 0.12
    hrx = g.width * 1.17
    if ap.hair_style in ("long", "parted"):
        length = chin + (0.75 if ap.hair_style == "long" else 0.55)
        wave = 0.06 * np.sin(cu * 14)
        back = ((cu / hrx) ** 2 + ((cv_ - hcy) / hry) ** 2 < 1) | (
            (au < hrx * (1.0 + 0.08 * (cv_ - hcy))) & (cv_ > hcy) & (cv_ < length + wave)
        )
        back_a = cv2.GaussianBlur(back.astype(np.float32), (0, 0), 1.5)
        hz = np.sqrt(np.clip(1 - (cu / (hrx * 1.3)) ** 2, 0, 1)) * 0.8
        put(hair_col * 0.8, back_a, _normals(hz, cp), 0.4)
    elif ap.hair_style == "spiky":
        spikes = np.zeros(cshape, np.float32)
        for i in range(11):
            a = np.deg2rad(-160 + i * 14 + rng.normal(0, 4))
            base_c = np.array([0.0, hcy])
            r0 = np.array([hrx * 0.85, hry * 0.85])
            tip = base_c + np.array([np.cos(a), np.sin(a)]) * r0 * rng.uniform(1.35, 1.6)
            b1 = base_c + np.array([np.cos(a - 0.2), np.sin(a - 0.2)]) * r0 * 0.7
            b2 = base_c + np.array([np.cos(a + 0.2), np.sin(a + 0.2)]) * r0 * 0.7
            spikes = np.maximum(spikes, _poly_mask(cshape, to_c(np.array([b1, tip, b2]))))
        put(hair_col, spikes, None, 0.3)
    elif ap.hair_style == "slick":
        back = (cu / (hrx * 1.02)) ** 2 + ((cv_ - hcy + 0.12) / (hry * 1.12)) ** 2 < 1
        put(hair_col, cv2.GaussianBlur(back.astype(np.float32), (0, 0), 1.5), None, 0.5)

    # neck (drawn first so the collar sits over it)
    nw = 0.56 * g.width
    neck_a = _smoothstep(0, 2.5 / cp, nw - au) * _smoothstep(0, 0.05, cv_ - (g.jaw_top_y + 0.3))
    neck_a *= _smoothstep(0, 0.1, 3.0 - cv_)
    jaw_here = _jaw_v(np.clip(cu, -g.width, g.width), g)
    under = _smoothstep(0.0, 0.5, cv_ - jaw_here)
    neck_col = skin_field[..., :3] * (0.55 + 0.4 * under)[..., None] * 0.92
    neck_n = np.stack([cu / (nw * 1.3), np.zeros_like(cu), np.sqrt(np.clip(1 - (cu / (nw * 1.3)) ** 2, 0.05, 1))], -1)
    put(neck_col, neck_a, neck_n, 0.05)
    put(shirt, shirt_a, _normals(shirt_h, cp), 0.02)

    # ears
    ear_v = (g.eye_y + g.nose_base_y) / 2 - 0.02
    for sx in (-1, 1):
        ex = sx * g.width * 0.97
        if ap.ears in ("human", "round"):
            rx, ry = (0.13, 0.27) if ap.ears == "human" else (0.22, 0.32)
            outline = np.stack([ex + sx * rx * 0.6 + rx * np.cos(np.linspace(0, 2 * np.pi, 40)),
                                ear_v + ry * np.sin(np.linspace(0, 2 * np.pi, 40))], 1)
        elif ap.ears == "pointy":
            outline = np.array([[ex, ear_v + 0.25], [ex + sx * 0.16, ear_v + 0.12], [ex + sx * 0.22, ear_v - 0.2],
                                [ex + sx * 0.3, ear_v - 0.62], [ex + sx * 0.05, ear_v - 0.3], [ex, ear_v - 0.2]])
        else:  # long goblin ears, out to the sides
            outline = np.array([[ex, ear_v + 0.2], [ex + sx * 0.3, ear_v + 0.12], [ex + sx * 0.75, ear_v - 0.22],
                                [ex + sx * 0.62, ear_v - 0.36], [ex + sx * 0.25, ear_v - 0.32], [ex, ear_v - 0.22]])
        m = _poly_mask(cshape, to_c(outline), blur=1.0)
        c = outline.mean(0)
        inner = c + (outline - c) * 0.6 + np.array([-sx * 0.02, 0.0])
        inner_m = _poly_mask(cshape, to_c(inner), blur=3.0)
        ear_col = skin_field[..., :3] * (0.92 - 0.35 * inner_m)[..., None]
        ear_col = _lerp(ear_col, ap.blush_color, 0.15 * inner_m)
        ez = cv2.GaussianBlur(m, (0, 0), 6.0) * 0.08 - 0.03 * inner_m
        put(ear_col, m, _normals(ez, cp), ap.shine)

    # head skin (forehead, temples; the face mesh covers the rest)
    head_m = _poly_mask(cshape, to_c(_head_outline(g)), blur=0.8)
    hu, hv = cu / g.width, cv_
    z = _face_height(hu, hv)
    z += 0.04 * _pair(hu, hv, 0.45, head_top + 0.45, 0.3, 0.3)  # frontal bossing
    z += skin_field[..., 3]
    head_col = skin_field[..., :3] * (1.0 - 0.1 * _smoothstep(0.55, 1.05, np.hypot(hu, (hv - 0.3) / 1.1)))[..., None]
    put(head_col, head_m, _normals(z, cp), ap.shine)
    # forehead lines (shown when the brows rise)
    wrinkle = np.zeros(cshape, np.float32)
    for i, dv in enumerate((0.2, 0.3, 0.41)):
        us = np.linspace(-0.45 + 0.06 * i, 0.45 - 0.06 * i, 12) * g.width
        vs = g.brow_y - g.brow_arch - dv - 0.02 * np.cos(us * 4)
        wrinkle = np.maximum(wrinkle, _line_mask(cshape, to_c(np.stack([us, vs], 1)), 2, 1.5))
    wrinkle *= head_m

    # hair in front (cap, fringe, locks)
    f_a = np.zeros(cshape, np.float32)
    in_cap = (cu / (hrx * 0.97)) ** 2 + ((cv_ - hcy) / (hry * 0.98)) ** 2 < 1
    side = np.clip(au / g.width - 0.8, 0, None)
    if ap.hair_style == "long":
        fringe = -1.08 + 0.22 * (cu / g.width) + 0.025 * np.sin(cu * 7) + 3.0 * side
        f_a = (in_cap & (cv_ < fringe)).astype(np.float32)
        lock = (au > g.width * 0.93) & (au < g.width * 1.2) & (cv_ > hcy) & (cv_ < chin + 0.5) & (
            au > np.abs(_jaw_wide(cu, g)) + 0.02
        )
        f_a = np.maximum(f_a, lock.astype(np.float32))
    elif ap.hair_style == "parted":
        fringe = -1.0 - 0.12 * np.exp(-0.5 * (cu / 0.22) ** 2) + 0.02 * np.sin(cu * 11) + 3.5 * side
        f_a = (in_cap & (cv_ < fringe)).astype(np.float32)
    elif ap.hair_style == "short":
        fringe = -1.12 + 0.02 * np.sin(cu * 13) + 0.02 * cu + 4.0 * side
        f_a = (in_cap & (cv_ < fringe) & (cv_ < -0.3)).astype(np.float32)
    elif ap.hair_style == "spiky":
        fringe = -1.2 + 0.14 * np.abs(np.sin(cu * 9)) + 2.0 * side
        f_a = (in_cap & (cv_ < fringe) & (cv_ < -0.55)).astype(np.float32)
    elif ap.hair_style == "slick":
        fringe = -1.32 + 0.2 * (au / g.width) ** 2 + 2.5 * side
        f_a = (in_cap & (cv_ < fringe) & (cv_ < -0.7)).astype(np.float32)
    f_a = cv2.GaussianBlur(f_a, (0, 0), 1.2)
    sweep = _strands(cshape, rng)
    front_col = hair * (0.55 + 0.9 * sweep)[..., None]
    # shadow the hair casts onto the forehead
    shadow = cv2.GaussianBlur(f_a, (0, 0), 5.0)
    col *= (1.0 - 0.3 * np.clip(shadow - f_a, 0, 1))[..., None]
    grid_smile = np.clip(smile, -1, 1) * 0.25
    grid_frown = frown * 0.3
    skin_tris = _skin_triangles()
    return _Assets(
        grid_albedo=np.clip(alb, 0, 1).astype(np.float32),
        grid_alpha=grid_alpha.astype(np.float32),
        grid_smile=grid_smile.astype(np.float32),
        grid_frown=grid_frown.astype(np.float32),
        grid_normals=grid_normals,
        grid_shine=shine.astype(np.float32),
        canvas_albedo=(np.clip(col, 0, 1) * alpha[..., None]).astype(np.float32),
        canvas_alpha=alpha.astype(np.float32),
        canvas_normals=(nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)).astype(np.float32),
        canvas_shine=cshine.astype(np.float32),
        canvas_wrinkle=wrinkle.astype(np.float32),
        front_albedo=(np.clip(front_col, 0, 1) * f_a[..., None]).astype(np.float32),
        front_alpha=f_a.astype(np.float32),
        skin_tris=skin_tris,
    )


def _jaw_wide(u, g: Geometry):
    return np.clip(u, -g.width, g.width)


@lru_cache(maxsize=1)
def _skin_triangles() -> np.ndarray:
    t = canonical_template()
    holes = {tuple(sorted(tr)) for v in t.hole_triangles.values() for tr in v.tolist()}
    keep = [tr for tr in t.triangles.tolist() if tuple(sorted(tr)) not in holes]
    return np.asarray(keep, dtype=np.int32)


@lru_cache(maxsize=8)
def _background(seed: int, size: tuple[int, int]) -> np.ndarray:
    """A room-like, non-flat background: gradient, blurred shapes, noise."""
    h, w = size
    rng = np.random.default_rng(10_000 + seed)
    top = rng.uniform(0.25, 0.75, 3).astype(np.float32)
    bot = (top * rng.uniform(0.5, 0.9, 3)).astype(np.float32)
    t = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    img = np.broadcast_to(top * (1 - t) + bot * t, (h, w, 3)).copy()
    img *= (1 + 0.08 * _fbm((h, w), rng, ((90, 1.0), (30, 0.5))))[..., None]
    for _ in range(int(rng.integers(4, 8))):
        c = rng.uniform(0.15, 0.9, 3)
        x0, y0 = int(rng.uniform(-0.1, 0.9) * w), int(rng.uniform(-0.1, 0.8) * h)
        x1, y1 = x0 + int(rng.uniform(0.08, 0.35) * w), y0 + int(rng.uniform(0.1, 0.5) * h)
        m = np.zeros((h, w), np.float32)
        if rng.uniform() < 0.7:
            cv2.rectangle(m, (x0, y0), (x1, y1), 1.0, -1)
        else:
            cv2.ellipse(m, ((x0 + x1) // 2, (y0 + y1) // 2), ((x1 - x0) // 2, (y1 - y0) // 3), 0, 0, 360, 1.0, -1)
        img = _lerp(img, c, 0.45 * cv2.GaussianBlur(m, (0, 0), 2.5))
    if rng.uniform() < 0.6:  # a window-ish bright patch with a soft glow
        cx, cy = rng.uniform(0.05, 0.95) * w, rng.uniform(0.05, 0.4) * h
        img += (0.25 * _gauss(*np.meshgrid(np.arange(w), np.arange(h)), cx, cy, 0.15 * w, 0.15 * h))[..., None]
    xx, yy = np.meshgrid(np.linspace(-1, 1, w), np.linspace(-1, 1, h))
    img *= (1 - 0.25 * (xx**2 + yy**2) / 2)[..., None].astype(np.float32)
    img = np.clip(cv2.GaussianBlur(img, (0, 0), 1.2), 0, 1).astype(np.float32)
    img.setflags(write=False)
    return img


# ==========================================================================
# Rendering


def _eye_frame(P):
    c = (P[0] + P[3]) / 2
    e1 = P[3] - P[0]
    a = np.linalg.norm(e1) / 2
    e1 = e1 / max(2 * a, 1e-9)
    e2 = np.array([-e1[1], e1[0]])
    return c, e1, e2, a


def _patch(img_shape, P, pad=3):
    h, w = img_shape[:2]
    x0, y0 = np.floor(P.min(0)).astype(int) - pad
    x1, y1 = np.ceil(P.max(0)).astype(int) + pad
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, w - 1), min(y1, h - 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1 + 1, y1 + 1


def _draw_eye(img, P, expr: Expression, ap: Appearance, bright: float, s_px: float, rng):
    box = _patch(img.shape, P)
    if box is None:
        return
    x0, y0, x1, y1 = box
    c, e1, e2, a = _eye_frame(P)
    X, Y = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    dx, dy = X - c[0], Y - c[1]
    S, Tt = dx * e1[0] + dy * e1[1], dx * e2[0] + dy * e2[1]
    up_h = max(-float(np.mean((P[1:3] - c) @ e2)), 0.0)
    lo_h = max(float(np.mean((P[4:6] - c) @ e2)), 0.0)
    top = -up_h * np.clip(1 - (S / a) ** 2, 0, None) / (8 / 9)
    # sclera
    col = np.empty(X.shape + (3,), np.float32)
    col[:] = (0.93, 0.9, 0.87)
    col *= (1 - 0.28 * np.clip(S / a, -1, 1) ** 2)[..., None]
    # iris + pupil, following the gaze
    r = ap.iris_size * a
    ic = c + e1 * (expr.gaze_x * 0.33 * a) + e2 * (expr.gaze_y * 0.25 * r - 0.08 * r)
    d = np.hypot(X - ic[0], Y - ic[1])
    ang = np.arctan2(Y - ic[1], X - ic[0])
    rr = d / max(r, 1e-6)
    streak = 0.78 + 0.22 * np.cos(ang * 23 + 2.5 * np.sin(ang * 7)) * np.clip(rr, 0, 1)
    iris = np.asarray(ap.iris, np.float32) * (streak * (0.55 + 0.6 * np.clip(rr, 0, 1)))[..., None]
    iris *= (1 - 0.55 * _smoothstep(0.82, 1.0, rr))[..., None]
    ia = 1 - _smoothstep(0.97, 1.03, rr)
    col = _lerp(col, iris, ia)
    col = _lerp(col, (0.03, 0.025, 0.03), 1 - _smoothstep(0.38, 0.44, rr))
    hx, hy = ic + np.array([-0.32, -0.36]) * r
    col = _lerp(col, (1.0, 1.0, 1.0), 0.9 * (1 - _smoothstep(0.12 * r, 0.2 * r, np.hypot(X - hx, Y - hy))))
    # the upper lid shades the top of the eyeball
    below = Tt - top
    col *= (0.45 + 0.55 * _smoothstep(0.0, 0.55 * max(up_h, 1.0), below))[..., None]
    col *= (0.8 + 0.2 * _smoothstep(0.0, 0.35 * max(lo_h, 1.0), (lo_h - Tt)))[..., None]
    m = _poly_mask((y1 - y0, x1 - x0), P - [x0, y0])
    img[y0:y1, x0:x1] = _lerp(img[y0:y1, x0:x1], col * bright, m)


def _draw_mouth(img, P, ap: Appearance, bright: float, s_px: float):
    box = _patch(img.shape, P)
    if box is None:
        return
    x0, y0, x1, y1 = box
    c, e1, e2, a = _eye_frame(P[[0, 2, 2, 4]])  # corners 60, 64
    X, Y = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    dx, dy = X - c[0], Y - c[1]
    S, Tt = dx * e1[0] + dy * e1[1], dx * e2[0] + dy * e2[1]
    rel = (P - c) @ np.stack([e1, e2], 1)
    up_s, up_t = rel[[0, 1, 2, 3, 4], 0], rel[[0, 1, 2, 3, 4], 1]
    lo_s, lo_t = rel[[4, 5, 6, 7, 0], 0][::-1], rel[[4, 5, 6, 7, 0], 1][::-1]
    o = np.argsort(up_s)
    top = np.interp(S, up_s[o], up_t[o])
    o = np.argsort(lo_s)
    bot = np.interp(S, lo_s[o], lo_t[o])
    opening = np.clip(bot - top, 0, None)
    u = s_px  # pixels per face unit
    col = np.empty(X.shape + (3,), np.float32)
    col[:] = (0.3, 0.07, 0.08)
    mid = (top + bot) / 2
    depth = 1 - np.clip(np.abs(Tt - mid) / np.maximum(opening / 2, 0.5), 0, 1)
    col *= (1 - 0.7 * depth * np.clip(opening / (0.15 * u), 0, 1))[..., None]
    sn = np.clip(S / max(a, 1e-6), -1, 1)
    # tongue
    tongue_c = bot - 0.2 * opening
    tg = (((S / (0.5 * a)) ** 2 + ((Tt - tongue_c) / np.maximum(0.28 * opening, 0.5)) ** 2) < 1) & (Tt > mid)
    groove = 1 - 0.25 * np.exp(-0.5 * (S / (0.05 * a + 0.5)) ** 2)
    tshade = (0.8 + 0.2 * (1 - np.abs(sn))) * groove * (0.6 + 0.4 * _smoothstep(tongue_c - 0.3 * opening, tongue_c, Tt))
    tcol = np.array([0.62, 0.24, 0.27], np.float32) * tshade[..., None]
    col = _lerp(col, tcol, cv2.GaussianBlur(tg.astype(np.float32), (0, 0), 0.8) * np.clip(opening / (0.08 * u), 0, 1))
    # teeth: upper row under the upper lip, lower row above the lower lip
    widths = np.array([0.06, 0.05, 0.045, 0.045, 0.04, 0.04, 0.04]) * u
    edges = np.concatenate([[0], np.cumsum(widths)])
    k = np.searchsorted(edges, np.abs(S)) - 1
    k = np.clip(k, 0, len(widths) - 1)
    centre = (edges[k] + edges[k + 1]) / 2
    local = (np.abs(S) - centre) / (widths[k] / 2)
    th_full = 0.085 * u * (1 - 0.12 * k) * (1 - 0.18 * local**2)
    if ap.fangs:
        th_full = np.where(k == 2, 0.17 * u * (1 - np.abs(local)), th_full)
    avail = np.clip(opening - 0.03 * u, 0, None)
    th = np.minimum(th_full, 0.6 * avail)
    tcolr = np.asarray(ap.teeth, np.float32)
    upper = (Tt >= top - 1) & (Tt < top + th)
    shade = (1 - 0.55 * sn**2) * (1 - 0.35 * np.clip((Tt - top) / np.maximum(th, 1e-3), 0, 1))
    gap = 1 - 0.5 * np.exp(-0.5 * ((np.abs(S) - edges[k]) / 0.6) ** 2) * (k > 0)
    gap = np.minimum(gap, 1 - 0.5 * np.exp(-0.5 * (S / 0.6) ** 2))
    col = _lerp(col, tcolr * (shade * gap)[..., None], upper.astype(np.float32))
    tl = np.minimum(0.045 * u * (1 - 0.1 * k), 0.35 * np.clip(opening - 0.12 * u, 0, None))
    lower = (Tt <= bot + 1) & (Tt > bot - tl)
    col = _lerp(col, tcolr * 0.85 * (shade * gap)[..., None], lower.astype(np.float32))
    m = _poly_mask((y1 - y0, x1 - x0), P - [x0, y0])
    img[y0:y1, x0:x1] = _lerp(img[y0:y1, x0:x1], col * bright, m)


def _lid_lines(img, pts, ap: Appearance, s_px: float):
    th = max(1, int(round(0.016 * s_px)))
    for ids in ((36, 37, 38, 39), (42, 43, 44, 45)):
        P = pts[list(ids)]
        box = _patch(img.shape, P, pad=4)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        m = _line_mask((y1 - y0, x1 - x0), P - [x0, y0], th, 0.5)
        img[y0:y1, x0:x1] = _lerp(img[y0:y1, x0:x1], ap.lash, 0.85 * m)
    for ids in ((39, 40, 41, 36), (45, 46, 47, 42)):
        P = pts[list(ids)]
        box = _patch(img.shape, P, pad=3)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        m = _line_mask((y1 - y0, x1 - x0), P - [x0, y0], 1, 0.4)
        img[y0:y1, x0:x1] = _lerp(img[y0:y1, x0:x1], ap.lash, 0.3 * m)


def _frame_to_canvas_maps(size, pose: Pose):
    h, w = size
    s, ang, tx, ty = pose.similarity_params(size)
    a = np.deg2rad(ang)
    ca, sa = np.float32(np.cos(a) / s), np.float32(np.sin(a) / s)
    xs = np.arange(w, dtype=np.float32) - np.float32(tx)
    ys = np.arange(h, dtype=np.float32) - np.float32(ty)
    qu = ca * xs[None, :] + sa * ys[:, None]
    qv = -sa * xs[None, :] + ca * ys[:, None]
    if pose.yaw != 0.0:
        qu = qu / (1.0 - np.float32(pose.yaw) * np.sign(qu))
    mx = (qu - np.float32(_CANVAS_U[0])) * np.float32(_CANVAS_PX) - 0.5
    my = (qv - np.float32(_CANVAS_V[0])) * np.float32(_CANVAS_PX) - 0.5
    return mx.astype(np.float32), my.astype(np.float32)


@lru_cache(maxsize=8)
def _shaded_canvas(subject: Subject, light: Light):
    """The head canvas lit by ``light`` (premultiplied RGBA back and front
    layers). The canvas is lit in the face frame (head rotation ignored), so
    it is computed once per subject and light."""
    A = _assets(subject)
    diff, spec = _shade(A.canvas_normals, light, 0.0, A.canvas_shine)
    lc = np.asarray(light.color, np.float32)
    rgb = (A.canvas_albedo * diff[..., None] + (spec * A.canvas_alpha)[..., None]) * lc
    back = np.concatenate([rgb, A.canvas_alpha[..., None]], axis=-1)
    frgb = A.front_albedo * (0.85 * diff[..., None] + 0.6 * spec[..., None]) * lc
    front = np.concatenate([frgb, A.front_alpha[..., None]], axis=-1)
    back.setflags(write=False)
    front.setflags(write=False)
    return back, front


@lru_cache(maxsize=2)
def _noise_bank(size: tuple[int, int]) -> np.ndarray:
    rng = np.random.default_rng(99)
    return rng.standard_normal((size[0] + 64, size[1] + 64, 3), dtype=np.float32)


def _shaded_grid(A: _Assets, expr: Expression, light: Light, angle: float):
    # lit in the face frame like the canvas (the light turns with the head), so the two match at the seam
    diff, spec = _shade(A.grid_normals, light, 0.0, A.grid_shine)
    dark = 1.0 - expr.smile * A.grid_smile - max(-expr.brows, 0.0) * A.grid_frown
    rgb = (A.grid_albedo * (dark * diff)[..., None] + spec[..., None]) * np.asarray(light.color, np.float32)
    return np.concatenate([rgb, A.grid_alpha[..., None]], axis=-1)


def render(
    subject: Subject | str,
    expression: Expression = NEUTRAL,
    pose: Pose | None = None,
    size: tuple[int, int] = (480, 640),
    seed: int = 0,
    light: Light | None = None,
    *,
    noise: float = 0.01,
    background: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render ``subject`` with ``expression`` at ``pose`` into an RGB image.

    Returns ``(rgb uint8 (H, W, 3), pts float64 (68, 2))``; ``pts`` are the
    exact 0-based pixel landmarks the face mesh was drawn with
    (:func:`posed_shape`). ``seed`` picks the background and the sensor
    noise; ``light`` defaults to :data:`DEFAULT_LIGHT`.
    """
    subject = get_subject(subject)
    pose = pose or DEFAULT_POSE
    light = light or DEFAULT_LIGHT
    size = (int(size[0]), int(size[1]))
    h, w = size
    A = _assets(subject)
    ap = subject.appearance
    pts = posed_shape(subject, expression, pose, size)
    s_px = pose.similarity_params(size)[0]
    img = np.array(_background(seed, size) if background is None else background, dtype=np.float32, copy=True)

    # head canvas: shoulders, neck, hair, ears, forehead
    back, front = _shaded_canvas(subject, light)
    mx, my = _frame_to_canvas_maps(size, pose)
    wb = cv2.remap(back, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    img *= 1 - wb[..., 3:4]
    img += wb[..., :3]
    if expression.brows > 0.02:  # forehead lines
        wr = cv2.remap(A.canvas_wrinkle, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        img *= (1 - np.float32(0.3 * expression.brows) * wr)[..., None]

    # the face: template texture warped onto the landmarks (holes excluded)
    t = canonical_template()
    tex = _shaded_grid(A, expression, light, pose.angle)
    r = rasterize(pts, A.skin_tris, size)
    if r.n_pixels:
        vals = bilinear(tex, r.positions(t.points, A.skin_tris)).astype(np.float32)
        flat = img.reshape(-1, 3)
        a = vals[:, 3:4]
        flat[r.pixel_index] = flat[r.pixel_index] * (1 - a) + vals[:, :3] * a

    # the holes: eyeballs and the inner mouth
    bright = light.ambient + light.diffuse * max(light.unit()[2], 0.0) * 0.9
    lc = np.asarray(light.color, np.float32)
    rng = np.random.default_rng(seed)
    for ids in (range(36, 42), range(42, 48)):
        _draw_eye(img, pts[list(ids)], expression, ap, bright * lc, s_px, rng)
    _draw_mouth(img, pts[60:68], ap, bright * lc, s_px)
    _lid_lines(img, pts, ap, s_px)

    wf = cv2.remap(front, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    img *= 1 - wf[..., 3:4]
    img += wf[..., :3]

    img = cv2.GaussianBlur(img, (0, 0), 0.55)
    if noise > 0:
        bank = _noise_bank(size)
        oy, ox = (int(v) for v in rng.integers(0, 64, 2))
        img += bank[oy : oy + h, ox : ox + w] * np.float32(noise)
    img *= 255
    img += 0.5
    rgb = np.clip(img, 0, 255, out=img).astype(np.uint8)
    return rgb, pts


# ==========================================================================
# Training sets and performances

#: The expressions of a training set (first 16 are used for n=16).
TRAINING_EXPRESSIONS: tuple[Expression, ...] = (
    NEUTRAL,
    Expression(smile=0.6),
    Expression(smile=1.0, mouth_open=0.25),
    Expression(mouth_open=0.5),
    Expression(mouth_open=1.0, brows=0.6),
    Expression(brows=1.0),
    Expression(brows=-0.8),
    Expression(eyes_closed=1.0),
    Expression(pucker=1.0),
    Expression(mouth_open=0.25, smile=0.3, gaze_x=0.6),
    Expression(smile=0.8, brows=0.5, gaze_x=-0.6),
    Expression(mouth_open=0.7, smile=0.5),
    Expression(eyes_closed=0.5, brows=-0.4, gaze_y=0.5),
    Expression(mouth_open=0.35, pucker=0.5, brows=0.4),
    Expression(smile=0.4, eyes_closed=0.3, mouth_open=0.1, gaze_x=0.3),
    Expression(mouth_open=0.15, brows=-0.3, pucker=0.2, gaze_y=-0.4),
)


@dataclass(frozen=True)
class Sample:
    """What one annotated render of a set is made of: :func:`render`'s arguments."""

    expression: Expression
    pose: Pose
    light: Light
    seed: int  # render seed: background and sensor noise


def _random_expression(rng: np.random.Generator) -> Expression:
    """A random mix of the expression controls (training sets beyond the fixed list, held-out sets)."""
    return Expression(
        mouth_open=float(rng.uniform(0, 0.8)), smile=float(rng.uniform(0, 1)),
        brows=float(rng.uniform(-0.7, 1)),
        eyes_closed=float(rng.choice([0.0, 0.0, 0.5, 1.0])), pucker=float(rng.uniform(0, 0.5)),
        gaze_x=float(rng.uniform(-0.6, 0.6)),
    )  # fmt: skip


def _random_pose(rng: np.random.Generator) -> Pose:
    return Pose(
        angle=float(rng.uniform(-10, 10)),
        scale=float(rng.uniform(0.9, 1.1)),
        tx=float(rng.uniform(-40, 40)),
        ty=float(rng.uniform(-20, 20)),
        yaw=float(rng.uniform(-0.07, 0.07)),
    )


def training_params(subject: Subject | str, n: int = 16, seed: int = 0) -> list[Sample]:
    """The expressions, poses, lights and render seeds of :func:`training_set`: the first
    ``len(TRAINING_EXPRESSIONS)`` expressions from that list, random mixes beyond it."""
    subject = get_subject(subject)
    rng = np.random.default_rng([seed, zlib.crc32(subject.name.encode())])
    out = []
    for i in range(n):
        e = TRAINING_EXPRESSIONS[i % len(TRAINING_EXPRESSIONS)]
        if i >= len(TRAINING_EXPRESSIONS):  # beyond the list: random mixes
            e = _random_expression(rng)
        pose = _random_pose(rng)
        if i == 0:
            pose = Pose(angle=float(rng.uniform(-3, 3)))
        light = random_light(rng)
        out.append(Sample(e, pose, light, int(rng.integers(1 << 30))))
    return out


def training_set(subject: Subject | str, n: int = 16, seed: int = 0, size=(480, 640)) -> list:
    """``n`` annotated images ``[(rgb, pts), ...]`` of ``subject``: a spread of
    expressions, poses (rotation within ±10°, scale ±10 %, shifts, slight yaw)
    and lights. Deterministic for a seed."""
    return [
        render(subject, p.expression, p.pose, size=size, seed=p.seed, light=p.light)
        for p in training_params(subject, n, seed)
    ]


#: The expression controls that move landmarks (the gaze moves only the irises).
SHAPE_CONTROLS = ("mouth_open", "smile", "brows", "eyes_closed", "pucker")
#: Every held-out expression differs from every training expression by at least this much in
#: one of :data:`SHAPE_CONTROLS` (the controls run over about [0, 1]).
HELD_OUT_MIN_DISTANCE = 0.1


def expression_distance(a: Expression, b: Expression) -> float:
    """The largest difference between ``a`` and ``b`` over :data:`SHAPE_CONTROLS`."""
    return max(abs(getattr(a, k) - getattr(b, k)) for k in SHAPE_CONTROLS)


def held_out_params(
    subject: Subject | str,
    n: int = 40,
    seed: int = 0,
    train_n: int = 16,
    train_seed: int | None = None,
    min_distance: float = HELD_OUT_MIN_DISTANCE,
) -> list[Sample]:
    """``n`` samples for testing a model trained on ``training_set(subject, train_n, train_seed)``
    (``train_seed`` defaults to ``seed``): random expression mixes, poses and lights from a random
    stream of their own (not the training set's), and every expression at least ``min_distance``
    (:func:`expression_distance`) from every training expression; a draw closer than that is
    thrown away. So no held-out face repeats a training face's expression, whatever the pose."""
    subject = get_subject(subject)
    train = training_params(subject, train_n, seed if train_seed is None else train_seed)
    taken = [t.expression for t in train]
    rng = np.random.default_rng([seed, zlib.crc32(subject.name.encode()), zlib.crc32(b"held out")])
    out: list[Sample] = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 1000 * (n + 1):
            raise ValueError(f"no expressions {min_distance} away from the training set's: lower min_distance")
        e = _random_expression(rng)
        pose = _random_pose(rng)
        light = random_light(rng)
        render_seed = int(rng.integers(1 << 30))
        if min(expression_distance(e, t) for t in taken) < min_distance:
            continue
        out.append(Sample(e, pose, light, render_seed))
    return out


def held_out_set(
    subject: Subject | str, n: int = 40, seed: int = 0, size=(480, 640), train_n: int = 16,
    train_seed: int | None = None,
) -> list:  # fmt: skip
    """``n`` annotated images ``[(rgb, pts), ...]`` of :func:`held_out_params`: faces none of which
    repeats an expression of ``training_set(subject, train_n, train_seed)``."""
    return [
        render(subject, p.expression, p.pose, size=size, seed=p.seed, light=p.light)
        for p in held_out_params(subject, n, seed, train_n, train_seed)
    ]


def _smooth_series(rng, n, fps, periods, amps):
    t = np.arange(n) / fps
    out = np.zeros(n)
    for p, a in zip(periods, amps):
        out += a * np.sin(2 * np.pi * t / p + rng.uniform(0, 2 * np.pi))
    return out


#: The acts of a performance (target levels; talking adds syllables).
_ACTS = (
    dict(),
    dict(talk=0.45),
    dict(smile=0.9),
    dict(brows=1.0, mouth_open=0.15),
    dict(talk=0.5, smile=0.3),
    dict(mouth_open=1.0, brows=0.7),
    dict(brows=-0.8),
    dict(pucker=1.0),
    dict(smile=1.0, mouth_open=0.35),
    dict(talk=0.4, brows=0.4),
    dict(eyes_closed=0.6, smile=0.4),
)


def performance_script(n_frames: int = 150, seed: int = 0, fps: float = 30.0) -> list[tuple[Expression, Pose]]:
    """The per-frame ``(expression, pose)`` of a performance: acts (talk,
    smile, raise brows, open wide, frown, pucker, ...) blended smoothly,
    blinks every few seconds, gaze drift and smooth head motion."""
    rng = np.random.default_rng([seed, 7])
    n = int(n_frames)
    t = np.arange(n) / fps
    act_len = 0.6
    keys = ("mouth_open", "smile", "brows", "eyes_closed", "pucker", "talk")
    order = list(range(len(_ACTS)))
    seq = []
    cycles = 0
    while len(seq) * act_len < t[-1] + 2 * act_len if n else False:
        seq += order if cycles == 0 else list(rng.permutation(order))
        cycles += 1
    chans = {k: np.zeros(n) for k in keys}
    if n:
        pos = t / act_len
        i0 = np.floor(pos).astype(int)
        f = pos - i0
        blend = _smoothstep(0.55, 1.0, f)  # hold, then move to the next act
        for k in keys:
            v = np.array([_ACTS[a].get(k, 0.0) for a in seq])
            chans[k] = v[i0] * (1 - blend) + v[np.minimum(i0 + 1, len(seq) - 1)] * blend
    syll = 0.5 + 0.5 * np.sin(2 * np.pi * 4.2 * t + 1.5 * np.sin(2 * np.pi * 0.9 * t + rng.uniform(0, 6)))
    mouth = np.clip(chans["mouth_open"] + chans["talk"] * syll, 0, 1)
    blink = np.zeros(n)
    tb = rng.uniform(0.8, 1.6)
    while tb < (t[-1] if n else 0) + 1:
        blink = np.maximum(blink, np.exp(-0.5 * ((t - tb) / 0.055) ** 2))
        tb += rng.uniform(1.6, 3.2)
    eyes = np.clip(np.maximum(chans["eyes_closed"], blink), 0, 1)
    gx = np.clip(_smooth_series(rng, n, fps, (3.1, 1.7), (0.35, 0.15)), -0.8, 0.8)
    gy = np.clip(_smooth_series(rng, n, fps, (2.3,), (0.2,)), -0.5, 0.5)
    ang = _smooth_series(rng, n, fps, (3.7, 1.9), (4.5, 1.8))
    tx = _smooth_series(rng, n, fps, (4.3, 2.1), (16.0, 5.0))
    ty = _smooth_series(rng, n, fps, (3.3, 1.6), (8.0, 3.0))
    sc = 1 + _smooth_series(rng, n, fps, (5.1, 2.4), (0.04, 0.015))
    yaw = _smooth_series(rng, n, fps, (4.7,), (0.05,))
    out = []
    for i in range(n):
        e = Expression(
            mouth_open=float(mouth[i]), smile=float(chans["smile"][i]), brows=float(chans["brows"][i]),
            eyes_closed=float(eyes[i]), pucker=float(chans["pucker"][i]), gaze_x=float(gx[i]), gaze_y=float(gy[i]),
        )
        pose = Pose(angle=float(ang[i]), scale=float(sc[i]), tx=float(tx[i]), ty=float(ty[i]), yaw=float(yaw[i]))
        out.append((e, pose))
    return out


def performance(
    subject: Subject | str, n_frames: int = 150, seed: int = 0, size: tuple[int, int] = (480, 640)
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The subject acting :func:`performance_script`: yields ``(rgb, pts)``."""
    for _, rgb, pts in _performance_frames(subject, n_frames, seed, size):
        yield rgb, pts


def _performance_frames(subject, n_frames, seed, size):
    subject = get_subject(subject)
    light = Light(direction=(-0.3, -0.5, 0.8))
    bg_seed = 500 + seed * 1000 + zlib.crc32(subject.name.encode()) % 1000  # a room of its own per subject
    bg = _background(bg_seed, (int(size[0]), int(size[1])))
    for i, (e, p) in enumerate(performance_script(n_frames, seed)):
        rgb, pts = render(subject, e, p, size=size, seed=seed * 100_000 + i, light=light, background=bg)
        yield (e, p), rgb, pts


def write_performance(
    path_mp4, path_jsonl, subject: Subject | str, n_frames: int = 150, fps: int = 30, seed: int = 0,
    size: tuple[int, int] = (480, 640), audio: bool = True, crf: int = 18,
) -> None:
    """Encode the performance as H.264 (libx264, yuv420p, ``fps``) with an
    optional AAC tone track, and write the ground truth as JSON lines
    ``{"frame": i, "pts": [[x, y], ...], "expression": {...}, "pose": {...}}``
    (0-based pixels). Files appear under their names only when complete."""
    import av

    subject = get_subject(subject)
    path_mp4, path_jsonl = os.fspath(path_mp4), os.fspath(path_jsonl)
    tmp_mp4 = os.path.join(os.path.dirname(path_mp4) or ".", f".{os.path.basename(path_mp4)}.partial")
    tmp_jsonl = f"{path_jsonl}.partial"
    h, w = int(size[0]), int(size[1])
    rate = 48_000
    try:
        with av.open(tmp_mp4, mode="w", format="mp4") as container, open(tmp_jsonl, "w", encoding="utf-8") as jf:
            vs = container.add_stream("libx264", rate=fps)
            vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
            vs.options = {"crf": str(crf), "preset": "veryfast"}
            vs.codec_context.time_base = Fraction(1, fps)
            astream = None
            if audio:
                astream = container.add_stream("aac", rate=rate)
                astream.codec_context.layout = "mono"
                astream.codec_context.time_base = Fraction(1, rate)
            a_next = 0
            frame_size = 1024
            for i, ((e, p), rgb, pts) in enumerate(_performance_frames(subject, n_frames, seed, size)):
                vf = av.VideoFrame.from_ndarray(rgb, format="rgb24")
                vf.pts = i
                vf.time_base = Fraction(1, fps)
                for pkt in vs.encode(vf):
                    container.mux(pkt)
                rec = {"frame": i, "pts": np.round(pts, 4).tolist(), "expression": asdict(e), "pose": asdict(p)}
                jf.write(json.dumps(rec) + "\n")
                if astream is not None:
                    until = int(round((i + 1) * rate / fps))
                    while a_next + frame_size <= until or (i == n_frames - 1 and a_next < until):
                        tt = (a_next + np.arange(frame_size)) / rate
                        amp = 0.08 + 0.25 * e.mouth_open
                        tone = (amp * np.sin(2 * np.pi * 220 * tt) + 0.3 * amp * np.sin(2 * np.pi * 440 * tt))
                        af = av.AudioFrame.from_ndarray(tone.astype(np.float32)[None, :], format="fltp", layout="mono")
                        af.sample_rate = rate
                        af.pts = a_next
                        af.time_base = Fraction(1, rate)
                        for pkt in astream.encode(af):
                            container.mux(pkt)
                        a_next += frame_size
            for pkt in vs.encode(None):
                container.mux(pkt)
            if astream is not None:
                for pkt in astream.encode(None):
                    container.mux(pkt)
        os.replace(tmp_mp4, path_mp4)
        os.replace(tmp_jsonl, path_jsonl)
    finally:
        for p in (tmp_mp4, tmp_jsonl):
            if os.path.exists(p):
                os.remove(p)


def _write_subject(name: str, d: str, n_images: int, n_frames: int, seed: int) -> str:
    os.makedirs(d, exist_ok=True)
    for i, (rgb, pts) in enumerate(training_set(name, n=n_images, seed=seed)):
        stem = os.path.join(d, f"{i:03d}")
        if not cv2.imwrite(stem + ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"cannot write {stem}.png")
        write_pts(stem + ".pts", pts)
    if n_frames > 0:
        mp4, jsonl = os.path.join(d, "performance.mp4"), os.path.join(d, "performance.jsonl")
        write_performance(mp4, jsonl, name, n_frames, seed=seed)
    return f"{n_images} images, {n_frames} frames"


def _init_worker():
    cv2.setNumThreads(1)


def write_demo_data(
    outdir, n_images: int = 16, n_frames: int = 150, seed: int = 0, quiet: bool = False, workers: int | None = None
) -> dict:
    """Write every subject to ``outdir/<name>/``: ``NNN.png`` + ``NNN.pts``
    training images and ``performance.mp4`` + ``performance.jsonl``.

    Subjects are rendered by ``workers`` processes (default: up to 2, one per
    core, when there is enough work to pay for starting them). Returns
    ``{name: directory}``."""
    t0 = time.perf_counter()
    outdir = os.fspath(outdir)
    os.makedirs(outdir, exist_ok=True)
    out = {name: os.path.join(outdir, name) for name in SUBJECTS}

    def say(name, what):
        if not quiet:
            print(f"demo-data: {name}: {what} ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)

    if workers is None:
        workers = min(2, os.cpu_count() or 1) if n_images + n_frames >= 40 else 1
    if workers <= 1:
        for name, d in out.items():
            say(name, _write_subject(name, d, n_images, n_frames, seed))
        return out
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as ex:
        futures = {ex.submit(_write_subject, name, d, n_images, n_frames, seed): name for name, d in out.items()}
        for fut in as_completed(futures):
            say(futures[fut], fut.result())
    return out


__all__ = [
    "Geometry",
    "Expression",
    "NEUTRAL",
    "face_shape",
    "similarity",
    "Pose",
    "DEFAULT_POSE",
    "FACE_PX",
    "posed_shape",
    "Light",
    "DEFAULT_LIGHT",
    "random_light",
    "Appearance",
    "Subject",
    "SUBJECTS",
    "get_subject",
    "render",
    "TRAINING_EXPRESSIONS",
    "Sample",
    "training_params",
    "training_set",
    "SHAPE_CONTROLS",
    "HELD_OUT_MIN_DISTANCE",
    "expression_distance",
    "held_out_params",
    "held_out_set",
    "performance_script",
    "performance",
    "write_performance",
    "write_demo_data",
]


# --------------------------------------------------------------------------
# Tracking scenes with exact ground truth (``pyengine bench track``)


@dataclass
class TrackScene:
    """Frames of one or more subjects, with each subject's exact landmarks per frame (None where
    the subject is not in the frame) and how much of their face an occluder covers."""

    name: str
    subjects: list[str]
    frames: list[np.ndarray]
    shapes: dict[str, list]  # subject -> per frame (68, 2) pixel landmarks or None
    covered: dict[str, list[float]]  # subject -> per frame fraction of the face mesh's box covered
    cuts: list[int] = field(default_factory=list)  # frames that start a new shot

    def visible_shapes(self, who: str, max_covered: float = 0.5) -> list:
        """The subject's landmarks where their face is in the frame and at most ``max_covered`` hidden."""
        return [s if s is not None and c <= max_covered else None for s, c in zip(self.shapes[who], self.covered[who])]


def _scene_of(subject, n, seed, size, script=None):
    """A subject's performance (or ``script``'s (expression, pose) list) in a room of its own."""
    subject = get_subject(subject)
    light = Light(direction=(-0.3, -0.5, 0.8))
    bg = _background(700 + seed * 1000 + zlib.crc32(subject.name.encode()) % 1000, (int(size[0]), int(size[1])))
    script = performance_script(n, seed) if script is None else script
    out = []
    for i, (e, p) in enumerate(script):
        out.append(render(subject, e, p, size=size, seed=seed * 100_000 + i, light=light, background=bg))
    return out


def scene_two_subjects(n: int = 60, size=(480, 640)) -> TrackScene:
    """alice (left half) and bob (right half), each acting a performance, in every frame."""
    h, w = size
    half = (h, w // 2)
    a = _scene_of("alice", n, 11, half)
    b = _scene_of("bob", n, 12, half)
    frames = [np.ascontiguousarray(np.concatenate([fa, fb], axis=1)) for (fa, _), (fb, _) in zip(a, b)]
    return TrackScene("two_subjects", ["alice", "bob"], frames,
                      {"alice": [p for _, p in a], "bob": [p + (w // 2, 0) for _, p in b]},
                      {"alice": [0.0] * n, "bob": [0.0] * n})  # fmt: skip


def scene_cuts(n: int = 60, size=(480, 640)) -> TrackScene:
    """alice, a hard cut to bob (another room), a hard cut back to alice (another take)."""
    k = n // 3
    parts = [("alice", k, 21), ("bob", k, 22), ("alice", n - 2 * k, 23)]
    frames, shapes, cuts = [], {"alice": [], "bob": []}, []
    for who, m, seed in parts:
        if frames:
            cuts.append(len(frames))
        for rgb, pts in _scene_of(who, m, seed, size):
            frames.append(rgb)
            shapes[who].append(pts)
            shapes["bob" if who == "alice" else "alice"].append(None)
    return TrackScene("cuts", ["alice", "bob"], frames, shapes, {"alice": [0.0] * n, "bob": [0.0] * n}, cuts)


#: The renderer's largest head turn (``Pose.yaw``: a 2-D approximation, see :class:`Pose`).
MAX_YAW = 0.15


def scene_head_turns(n: int = 60, size=(480, 640)) -> TrackScene:
    """alice turning her head to :data:`MAX_YAW` each way (the renderer's largest turn) and tilting
    to ±20° while talking."""
    base = performance_script(n, 31)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    script = [(e, Pose(angle=20 * np.sin(2 * ti), scale=p.scale, tx=p.tx, ty=p.ty, yaw=MAX_YAW * np.sin(ti)))
              for (e, p), ti in zip(base, t)]  # fmt: skip
    out = _scene_of("alice", n, 31, size, script)
    return TrackScene("head_turns", ["alice"], [f for f, _ in out], {"alice": [p for _, p in out]},
                      {"alice": [0.0] * n})  # fmt: skip


def _occlude(rgb: np.ndarray, pts: np.ndarray, frac: float, rng) -> tuple[np.ndarray, float]:
    """A skin-coloured 'hand' (a filled ellipse) over the lower part of the face, ``frac`` of its
    height; returns the frame and the fraction of the landmark box it covers."""
    import cv2

    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if frac <= 0:
        return rgb, 0.0
    img = rgb.copy()
    top = hi[1] - frac * (hi[1] - lo[1])
    centre = (int((lo[0] + hi[0]) / 2 + rng.normal(0, 3)), int((top + hi[1]) / 2 + frac * (hi[1] - lo[1]) * 0.2))
    axes = (int(0.6 * (hi[0] - lo[0])), int(max(2, 0.5 * (hi[1] - top) * 1.2)))
    cv2.ellipse(img, centre, axes, 0, 0, 360, (214, 170, 140), -1, cv2.LINE_AA)
    mask = np.zeros(rgb.shape[:2], np.uint8)
    cv2.ellipse(mask, centre, axes, 0, 0, 360, 1, -1)
    x0, y0, x1, y1 = int(lo[0]), int(lo[1]), int(np.ceil(hi[0])), int(np.ceil(hi[1]))
    box = mask[max(0, y0) : y1 + 1, max(0, x0) : x1 + 1]
    return img, float(box.mean()) if box.size else 0.0


def scene_occluders(n: int = 60, size=(480, 640)) -> TrackScene:
    """alice talking while a hand rises over her mouth to cover up to 60% of the face's height and
    goes away again."""
    rng = np.random.default_rng(41)
    out = _scene_of("alice", n, 41, size)
    frames, cov = [], []
    for i, (rgb, pts) in enumerate(out):
        frac = 0.6 * max(0.0, np.sin(np.pi * i / max(1, n - 1))) ** 2
        img, c = _occlude(rgb, pts, frac, rng)
        frames.append(img)
        cov.append(c)
    return TrackScene("occluders", ["alice"], frames, {"alice": [p for _, p in out]}, {"alice": cov})


def scene_motion_blur(n: int = 60, size=(480, 640)) -> TrackScene:
    """alice's head swinging side to side fast (up to ~12 px a frame) with the motion blur of that
    speed (a linear kernel along the motion, as long as the move)."""
    import cv2

    base = performance_script(n, 51)
    xs = 60 * np.sin(np.linspace(0, 4 * np.pi, n))
    script = [(e, Pose(angle=p.angle, scale=p.scale, tx=float(x), ty=p.ty, yaw=p.yaw)) for (e, p), x in zip(base, xs)]
    out = _scene_of("alice", n, 51, size, script)
    frames = []
    for i, (rgb, _) in enumerate(out):
        v = abs(xs[i] - xs[i - 1]) if i else 0.0
        k = max(1, int(round(v)))
        if k > 1:
            kern = np.zeros((k, k), np.float32)
            kern[k // 2, :] = 1.0 / k
            rgb = cv2.filter2D(rgb, -1, kern, borderType=cv2.BORDER_REFLECT)
        frames.append(rgb)
    return TrackScene("motion_blur", ["alice"], frames, {"alice": [p for _, p in out]}, {"alice": [0.0] * n})


#: The scenes of ``pyengine bench track`` (name -> ``make(n_frames)``).
TRACK_SCENES = {
    "two_subjects": scene_two_subjects,
    "cuts": scene_cuts,
    "head_turns": scene_head_turns,
    "occluders": scene_occluders,
    "motion_blur": scene_motion_blur,
}
