"""iBUG 68-point markup, the component table, the canonical template, and
landmark file I/O (``.pts`` and menpo ``.ljson``).

Indices are 0-based here (DESIGN §2); ``.pts`` files are 1-based on disk
(iBUG/300-W convention) and converted on read/write.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from ..errors import InputFileError, LandmarkFileError

N_POINTS = 68

#: The parts of the iBUG 68-point markup (0-based, inclusive ranges expanded).
PARTS: dict[str, tuple[int, ...]] = {
    "jaw": tuple(range(0, 17)),
    "right_brow": tuple(range(17, 22)),
    "left_brow": tuple(range(22, 27)),
    "nose_bridge": tuple(range(27, 31)),
    "nose_base": tuple(range(31, 36)),
    "right_eye": tuple(range(36, 42)),
    "left_eye": tuple(range(42, 48)),
    "outer_lip": tuple(range(48, 60)),
    "inner_lip": tuple(range(60, 68)),
}

#: The paper's components (Fig. 2), DESIGN §2.
COMPONENTS: dict[str, tuple[int, ...]] = {
    "right_eye": PARTS["right_brow"] + PARTS["right_eye"],
    "left_eye": PARTS["left_brow"] + PARTS["left_eye"],
    "nose": PARTS["nose_bridge"] + PARTS["nose_base"],
    "mouth": PARTS["outer_lip"] + PARTS["inner_lip"],
    "face": tuple(range(N_POINTS)),
}
COMPONENT_NAMES: tuple[str, ...] = ("right_eye", "left_eye", "nose", "mouth", "face")
#: Components drawn over the bare face (everything but ``face``).
INNER_COMPONENTS: tuple[str, ...] = ("right_eye", "left_eye", "nose", "mouth")

#: Missing-texture regions (no model covers them; copied from the source
#: frame every frame, DESIGN §5.8): polygons in boundary order.
HOLES: dict[str, tuple[int, ...]] = {
    "mouth": PARTS["inner_lip"],
    "right_eye": PARTS["right_eye"],
    "left_eye": PARTS["left_eye"],
}

#: Outer eye corners, used to normalise point-to-point errors.
OUTER_EYE_CORNERS = (36, 45)


# --------------------------------------------------------------------------
# Canonical template


@dataclass(frozen=True)
class Template:
    """The canonical 68-point mean face shared by every subject (DESIGN §3).

    ``points`` are pixel coordinates on the canonical synthesis grid of
    ``grid_shape = (height, width)``. ``triangles`` is the whole face mesh
    (hole triangles included); ``component_triangles[c]`` the mesh of
    component ``c`` (indices into the 68 points): holes excluded for the
    inner components, while ``component_triangles["face"]`` is the whole face
    mesh again (``model.component_triangles`` subtracts the holes);
    ``hole_triangles[h]`` the triangles of each missing-texture polygon.
    """

    points: np.ndarray
    grid_shape: tuple[int, int]
    triangles: np.ndarray
    component_triangles: dict[str, np.ndarray]
    hole_triangles: dict[str, np.ndarray]


@lru_cache(maxsize=1)
def canonical_template() -> Template:
    """Load the shipped template (``pyengine/data/template.json``)."""
    text = resources.files("pyengine").joinpath("data/template.json").read_text(encoding="utf-8")
    d = json.loads(text)
    return Template(
        points=np.asarray(d["points"], dtype=np.float64),
        grid_shape=(int(d["grid_shape"][0]), int(d["grid_shape"][1])),
        triangles=np.asarray(d["triangles"], dtype=np.int32),
        component_triangles={
            k: np.asarray(v, dtype=np.int32) for k, v in d["component_triangles"].items()
        },
        hole_triangles={k: np.asarray(v, dtype=np.int32) for k, v in d["hole_triangles"].items()},
    )


def signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Twice the signed area of each triangle (positive = template orientation
    when the template is counter-clockwise in image coordinates)."""
    p = np.asarray(points, dtype=np.float64)
    a, b, c = p[triangles[:, 0]], p[triangles[:, 1]], p[triangles[:, 2]]
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def folded_triangles(points: np.ndarray, triangles: np.ndarray | None = None) -> np.ndarray:
    """Boolean mask of mesh triangles whose orientation flipped relative to the
    canonical template (a folded mesh)."""
    t = canonical_template()
    tris = t.triangles if triangles is None else triangles
    ref = np.sign(signed_areas(t.points, tris))
    return np.sign(signed_areas(points, tris)) != ref


@lru_cache(maxsize=1)
def fold_test_triangles(min_angle_deg: float = 10.0) -> np.ndarray:
    """The face-mesh triangles whose flipping means a failed fit.

    Leaves out the hole triangles (a closed mouth or eye collapses them, and
    crossing lids or lips is no mesh failure) and the template's slivers (the
    triangles along the brow tops, smallest angle under ``min_angle_deg``:
    they flip with ordinary straight or frowning brows on real faces)."""
    t = canonical_template()
    holes = {tuple(sorted(tr)) for h in t.hole_triangles.values() for tr in h.tolist()}
    keep = []
    for tr in t.triangles.tolist():
        if tuple(sorted(tr)) in holes:
            continue
        p = t.points[tr]
        angles = []
        for k in range(3):
            u, v = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
            angles.append(np.degrees(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1))))
        if min(angles) >= min_angle_deg:
            keep.append(tr)
    return np.asarray(keep, dtype=np.int32)


def normalisation_distance(points: np.ndarray) -> float:
    """Outer-eye-corner distance (landmarks 36 and 45)."""
    p = np.asarray(points)
    return float(np.linalg.norm(p[OUTER_EYE_CORNERS[0]] - p[OUTER_EYE_CORNERS[1]]))


#: Training landmarks may lie up to this fraction of the outer-eye-corner distance outside the image (a
#: chin just past its lower edge: those few pixels sample the edge row, :func:`pyengine.aam.warp.bilinear`
#: clamps); farther out, ``annotate`` does not take the frame and ``train DIR`` refuses the file. (With
#: none, the woman's clip lost frames 75-142, a hand over the face with the chin 1-7 px below the frame:
#: no training frame showed that pose, and the fits there failed ``bench track``'s basin, issue 12.)
BORDER_MARGIN = 0.06


def outside_frame(points: np.ndarray, w: int, h: int, edge: float = 0.0) -> float:
    """How far (pixels) the point farthest outside ``[−edge, w − 1 + edge] × [−edge, h − 1 + edge]``
    lies outside it (0: all inside); ``edge = 0``: the pixel centres of a ``w`` × ``h`` image, 0.5: its
    pixels' outer edges."""
    s = np.asarray(points, dtype=np.float64)
    lo = -float(edge)
    return float(max(0.0, lo - s.min(), (s[:, 0] - (w - 1 - lo)).max(), (s[:, 1] - (h - 1 - lo)).max()))


def beyond_margin(points: np.ndarray, w: int, h: int, edge: float = 0.0) -> bool:
    """Whether ``points`` lie farther outside the image than :data:`BORDER_MARGIN` × their
    outer-eye-corner distance (:func:`outside_frame`)."""
    return outside_frame(points, w, h, edge) > BORDER_MARGIN * normalisation_distance(points)


def normalised_error(fitted: np.ndarray, truth: np.ndarray) -> float:
    """Mean point-to-point error divided by the outer-eye-corner distance."""
    d = np.linalg.norm(np.asarray(fitted) - np.asarray(truth), axis=1).mean()
    return float(d / normalisation_distance(truth))


# --------------------------------------------------------------------------
# .pts and .ljson


def _read_text(path) -> str:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except FileNotFoundError:
        raise InputFileError("no such file", path) from None
    except UnicodeDecodeError:
        raise LandmarkFileError("not a text file (bad UTF-8)", path) from None
    except OSError as e:
        raise InputFileError(f"cannot read: {e.strerror}", path) from None


def _parse_float(tok: str, path, line: int) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise LandmarkFileError(f"not a number: {tok!r}", path, line) from None
    if not math.isfinite(v):
        raise LandmarkFileError(f"coordinate is not finite: {tok!r}", path, line)
    return v


def read_pts(path, n_points: int | None = N_POINTS) -> np.ndarray:
    """Read an iBUG ``.pts`` file; returns ``(n, 2)`` float64, 0-based pixels.

    Raises :class:`LandmarkFileError` naming the file and line on a
    malformed file (missing header or braces, wrong count, non-numbers, NaN).
    """
    text = _read_text(path)
    lines = text.splitlines()
    i = 0
    header: dict[str, str] = {}
    # header lines until '{'
    while i < len(lines):
        raw = lines[i].strip()
        i += 1
        if not raw:
            continue
        if raw == "{":
            break
        if ":" not in raw:
            raise LandmarkFileError(f"expected 'key: value' header or '{{', got {raw!r}", path, i)
        k, v = raw.split(":", 1)
        header[k.strip()] = v.strip()
    else:
        raise LandmarkFileError("missing opening brace '{'", path, len(lines) or 1)
    if "n_points" not in header:
        raise LandmarkFileError("header has no 'n_points'", path, 1)
    try:
        declared = int(header["n_points"])
    except ValueError:
        raise LandmarkFileError(f"n_points is not an integer: {header['n_points']!r}", path, 1) from None
    pts: list[tuple[float, float]] = []
    closed = False
    while i < len(lines):
        raw = lines[i].strip()
        i += 1
        if not raw:
            continue
        if raw == "}":
            closed = True
            break
        toks = raw.split()
        if len(toks) != 2:
            raise LandmarkFileError(f"expected two coordinates 'x y', got {raw!r}", path, i)
        pts.append((_parse_float(toks[0], path, i), _parse_float(toks[1], path, i)))
    if not closed:
        raise LandmarkFileError("missing closing brace '}'", path, len(lines))
    for j in range(i, len(lines)):
        if lines[j].strip():
            raise LandmarkFileError("unexpected text after closing brace", path, j + 1)
    if len(pts) != declared:
        raise LandmarkFileError(f"header says n_points: {declared} but the file has {len(pts)} points", path, i)
    if n_points is not None and len(pts) != n_points:
        raise LandmarkFileError(f"expected {n_points} points (iBUG 68 markup), got {len(pts)}", path, i)
    return np.asarray(pts, dtype=np.float64) - 1.0


def write_pts(path, points: np.ndarray) -> None:
    """Write ``(n, 2)`` 0-based points as an iBUG ``.pts`` file (1-based)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise ValueError("points must be a finite (n, 2) array")
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(f"version: 1\nn_points: {len(p)}\n{{\n")
        for x, y in p + 1.0:
            f.write(f"{x:.6f} {y:.6f}\n")
        f.write("}\n")
    os.replace(tmp, path)


def read_ljson(path, n_points: int | None = N_POINTS) -> np.ndarray:
    """Read a menpo ``.ljson`` file (``landmarks.points`` as ``[y, x]``).

    menpo stores points as (row, column) = (y, x) with 0-based coordinates.
    """
    text = _read_text(path)
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise LandmarkFileError(f"invalid JSON: {e.msg}", path, e.lineno) from None
    try:
        raw = d["landmarks"]["points"]
    except (KeyError, TypeError):
        raise LandmarkFileError("no 'landmarks.points' array", path) from None
    if not isinstance(raw, list):
        raise LandmarkFileError("'landmarks.points' is not a list", path)
    pts = []
    for k, row in enumerate(raw):
        if not (isinstance(row, list) and len(row) == 2):
            raise LandmarkFileError(f"point {k} is not a [y, x] pair", path)
        vals = []
        for v in row:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v is None:
                raise LandmarkFileError(f"point {k} has a non-number: {v!r}", path)
            if not math.isfinite(v):
                raise LandmarkFileError(f"point {k} is not finite", path)
            vals.append(float(v))
        pts.append((vals[1], vals[0]))
    if n_points is not None and len(pts) != n_points:
        raise LandmarkFileError(f"expected {n_points} points (iBUG 68 markup), got {len(pts)}", path)
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def read_landmarks(path, n_points: int | None = N_POINTS) -> np.ndarray:
    """Read ``.pts`` or ``.ljson`` by extension."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext == ".ljson":
        return read_ljson(path, n_points)
    return read_pts(path, n_points)
