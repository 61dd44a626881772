"""Synthetic subjects: procedural faces with exact 68-point ground truth.

This module is the built-in demo data and the test data. The geometry part
(:func:`face_shape`) turns a subject's geometry and an expression into the
68 iBUG landmarks in *face units*: the jaw spans x in [-1, 1] for a face of
``width = 1``, y grows downwards, the origin sits between the eyes and the
mouth. Rendering, subjects and performance videos build on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np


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
    inner_up = 0.04 * e.brows  # the inner ends move more in a frown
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


__all__ = [
    "Geometry",
    "Expression",
    "NEUTRAL",
    "face_shape",
    "similarity",
    "replace",
    "field",
]
