"""A measure of "one face": how much each component's border shows (DESIGN §6).

For every component of a transferred frame — the inner components where they
meet the bare face, and the bare face (``face``) where its silhouette meets
the frame — two rings of width ``b`` are laid along the border in the
output frame's geometry (the avatar's shape ``target_points``): one just
inside the component, one just outside it. The measure is

The silhouette's rings are kept where the face meets the person's own skin
(the forehead, ears, neck: outside pixels whose input colour is the skin's,
by Mahalanobis distance to the input under the bare face); where it meets
hair or the background a step of colour is no seam.

* ``de``: ΔE*ab (CIE76, CIELAB by OpenCV, L in 0..100) between the mean
  colours of the two rings, and
* ``grad``: the mean magnitude of the lightness gradient |∇L*| (L* units
  per pixel, central differences) in the band of half-width ``b/2`` across
  the border,

and, for the inner components, ``light``: the 90th percentile of L* over the
component minus the median L* over the bare face (:func:`_light`; a pale
lid inside a component, which the rings do not see),

each computed on the output frame and on the unmodified input frame: skin
meets skin in the input too (brows, lid creases and lip lines are part of
it), so the input's figures are the yardstick (``de`` within +3 of the
input's, ``grad`` within 1.3× of it, for a face that reads as one).

The yardstick is the same component's rings laid at the person's own
tracked shape (``de_in_own``, ``grad_in_own``: the person's own mouth, eye
and silhouette borders, the same border of the unmodified face), not the
output's rings over the input (``de_in``, ``grad_in``, kept beside it).
Wherever the avatar's shape is not the person's (person-to-person, a
synthetic face on a real person) the output's rings fall partly off the
person's lips and brows, so ``de_in`` reads how far the two shapes differ
rather than a face: a seamless face (the avatar's own, in the person's
light) drawn at its own shape fails it, and passes against the person's
own borders (DESIGN §6, docs/BENCHMARKS.md session 9). A border with one
subject's texture on both sides is judged against the person's own
borders alone; a join between two subjects against both
(:func:`summarise`). Where the shapes agree the two are one. ``b`` is a fraction of the avatar's outer-eye-corner
distance (``band`` = 0.08: ~5 px on a 640×360 talking head), so the rings
follow the face's size in the frame. The rings of an inner component lie
where it touches the bare face only (not at its openings, which the
source's own pixels fill, nor at the silhouette).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from ..aam.landmarks import INNER_COMPONENTS, canonical_template
from ..aam.model import component_triangles

#: Ring width as a fraction of the outer-eye-corner distance (points 36, 45).
BAND = 0.08
#: The targets (issue 16): ΔE at most this much above the input's, gradient at most this factor of it.
DE_MARGIN = 3.0
GRAD_RATIO = 1.3
#: The quantile of a component's L* that :func:`_light` compares with the skin's median (its lightest tenth).
LIGHT_QUANTILE = 90.0


@lru_cache(maxsize=1)
def _meshes() -> dict[str, np.ndarray]:
    t = canonical_template()
    out = {c: np.asarray(component_triangles(t, c), dtype=np.int64) for c in ("face",) + INNER_COMPONENTS}
    out["holes"] = np.concatenate([np.asarray(v) for v in t.hole_triangles.values()]).astype(np.int64)
    out["all"] = np.asarray(t.triangles, dtype=np.int64)
    return out


def _fill(shape, pts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    m = np.zeros(shape, dtype=np.uint8)
    p = np.rint(pts * 16).astype(np.int32)  # 4 fractional bits
    for tri in tris:
        cv2.fillConvexPoly(m, p[tri], 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


def _normal(d_a: np.ndarray, d_b: np.ndarray) -> np.ndarray:
    """Unit normal field (2, h, w) across the border between regions A and B,
    from the signed distance ``d_a − d_b`` (points from A into B... either
    way: only its direction up to sign is used)."""
    gy, gx = np.gradient(cv2.GaussianBlur((d_a - d_b).astype(np.float32), (0, 0), 1.0))
    n = np.hypot(gx, gy)
    n[n == 0] = 1.0
    return np.stack([gx / n, gy / n])


def _dist(mask: np.ndarray) -> np.ndarray:
    """Distance of every pixel to the nearest pixel of ``mask`` (0 on it)."""
    return cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)


def regions(target_points: np.ndarray, shape: tuple[int, int], band: float = BAND) -> dict:
    """The rings of every component in a frame of ``shape`` (h, w) for the
    avatar's shape ``target_points`` ((68, 2), frame pixels): per component
    ``(inside, outside, across)`` boolean masks over the crop ``box``
    (``(x0, y0, x1, y1)``), in ``"rings"``; the width ``b`` in pixels."""
    pts = np.asarray(target_points, dtype=np.float64)
    d_eye = float(np.linalg.norm(pts[45] - pts[36]))
    b = max(2.0, band * d_eye)
    h, w = shape[:2]
    lo = np.clip(np.floor(pts.min(axis=0) - 3 * b - 2), 0, [w - 1, h - 1]).astype(int)
    hi = np.clip(np.ceil(pts.max(axis=0) + 3 * b + 2), 0, [w - 1, h - 1]).astype(int)
    cs = (hi[1] - lo[1] + 1, hi[0] - lo[0] + 1)
    rel = pts - lo
    mesh = _meshes()
    face = _fill(cs, rel, mesh["all"])
    holes = _fill(cs, rel, mesh["holes"])
    comps = {c: _fill(cs, rel, mesh[c]) & ~holes for c in INNER_COMPONENTS}
    inner = np.zeros(cs, dtype=bool)
    for m in comps.values():
        inner |= m
    bare = face & ~inner & ~holes
    d_bare = _dist(bare)
    rings = {}
    for c, m in comps.items():
        d_c = _dist(m)
        inside = m & (d_bare > 0) & (d_bare <= b)
        outside = bare & (d_c > 0) & (d_c <= b)
        across = (m & (d_bare <= 0.5 * b + 1)) | (bare & (d_c <= 0.5 * b + 1))
        # only where this component meets the bare face: both sides near each other
        inside &= _dist(outside) <= b + 1
        across &= (_dist(inside) <= 0.5 * b + 1) & (_dist(outside) <= 0.5 * b + 1)
        rings[c] = (inside, outside, across, _normal(d_c, d_bare))
    d_face = _dist(face)
    d_out = _dist(~face)
    f_in = face & ~holes & (d_out <= b)
    f_out = ~face & (d_face > 0) & (d_face <= b)
    f_across = (face & (d_out <= 0.5 * b + 1)) | (~face & (d_face <= 0.5 * b + 1))
    rings["face"] = (f_in, f_out, f_across, _normal(d_face, d_out))
    return {"box": (int(lo[0]), int(lo[1]), int(hi[0]) + 1, int(hi[1]) + 1), "b": b, "rings": rings, "bare": bare,
            "components": comps}  # fmt: skip


def lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB of an RGB uint8 image (float32; L 0..100, a/b about −128..127)."""
    return cv2.cvtColor(np.asarray(rgb[..., :3], dtype=np.float32) / 255.0, cv2.COLOR_RGB2Lab)


def _figures(lab_img: np.ndarray, inside, outside, across, normal) -> tuple[float, float]:
    if inside.sum() < 4 or outside.sum() < 4 or across.sum() < 4:
        return float("nan"), float("nan")
    de = float(np.linalg.norm(lab_img[inside].mean(axis=0) - lab_img[outside].mean(axis=0)))
    gy, gx = np.gradient(lab_img[..., 0])
    grad = float(np.abs(gx * normal[0] + gy * normal[1])[across].mean())
    return de, grad


def frame_seams(input_rgb: np.ndarray, output_rgb: np.ndarray, target_points: np.ndarray, band: float = BAND,
                input_points: np.ndarray | None = None) -> dict:
    """Per component ``{de_out, de_in, grad_out, grad_in}`` for one frame
    (``input_rgb`` the frame before the transfer, ``output_rgb`` after, the
    avatar drawn at ``target_points``). The silhouette's rings are kept
    where the face meets the person's own skin (:func:`_skin_side`).

    ``input_points``: the person's own tracked shape in ``input_rgb``. Then
    each component also gets ``de_in_own``/``grad_in_own`` (and
    ``light_in_own``): the same component's rings laid at the person's own
    shape on the input frame — the person's own mouth, eye and silhouette
    borders, the unmodified face's yardstick (:func:`summarise`). Without it
    those are the ``de_in``/``grad_in`` figures (the same geometry)."""
    r = regions(target_points, np.asarray(input_rgb).shape, band)
    x0, y0, x1, y1 = r["box"]
    crop = np.asarray(input_rgb)[y0:y1, x0:x1, :3]
    li = lab(crop)
    lo = lab(np.asarray(output_rgb)[y0:y1, x0:x1])
    rings = dict(r["rings"])
    rings["face"] = _skin_side(crop, r["bare"], *rings["face"], r["b"])
    out = {}
    for c, (inside, outside, across, normal) in rings.items():
        de_o, g_o = _figures(lo, inside, outside, across, normal)
        de_i, g_i = _figures(li, inside, outside, across, normal)
        out[c] = {"de_out": de_o, "de_in": de_i, "grad_out": g_o, "grad_in": g_i}
        if c in r["components"]:
            out[c]["light_out"] = _light(lo, r["components"][c], r["bare"])
            out[c]["light_in"] = _light(li, r["components"][c], r["bare"])
    own = out if input_points is None else frame_seams(input_rgb, input_rgb, input_points, band)
    for c, f in out.items():
        g = own.get(c, {})
        for k in ("de", "grad", "light"):
            if f"{k}_in" in f:
                f[f"{k}_in_own"] = g.get(f"{k}_in", float("nan"))
    return out


def _light(lab_img: np.ndarray, component: np.ndarray, bare: np.ndarray, q: float = LIGHT_QUANTILE) -> float:
    """How far the lightest part of a component stands above the face's skin: the ``q``
    quantile of L* over the component minus the median L* over the bare face (a pale patch
    inside a component, e.g. a lid lifted above the skin, shows here and not in the rings)."""
    if component.sum() < 4 or bare.sum() < 4:
        return float("nan")
    lum = lab_img[..., 0]
    return float(np.percentile(lum[component], q) - np.median(lum[bare]))


def _skin_side(crop, bare, inside, outside, across, normal, b: float, cutoff: float = 9.0):
    """The silhouette's rings where the face meets the person's own skin
    (forehead, ears, neck): the outside pixels whose input colour is within
    Mahalanobis distance² ``cutoff`` of the person's skin (the input under
    the bare face), and the inside and across pixels next to them. Where the
    face meets hair or the background, a step of colour is no seam."""
    from .colour import robust_distribution

    px = crop[bare].reshape(-1, 3)
    if len(px) < 20:
        return inside & False, outside & False, across & False, normal
    d = robust_distribution(px)
    li = np.linalg.inv(np.linalg.cholesky(d.cov + np.eye(3) * max(1e-6, 1e-6 * np.trace(d.cov))))
    z = (crop.reshape(-1, 3).astype(np.float64) - d.mean) @ li.T
    skin = ((z * z).sum(axis=1) <= cutoff).reshape(bare.shape)
    out = outside & skin
    near_out = _dist(out) <= b + 1
    ins = inside & near_out
    return ins, out, across & near_out & (_dist(ins) <= 0.5 * b + 1), normal


def summarise(per_frame: list[dict], own: tuple[str, ...] | list[str] = ()) -> dict:
    """Means over frames per component, with the targets' verdicts.

    Against the person's own borders (module docstring):
    ``de_excess_own`` = ΔE_out − ΔE_in_own (target ≤ :data:`DE_MARGIN`),
    ``grad_ratio_own`` = grad_out / grad_in_own (target ≤ :data:`GRAD_RATIO`),
    both within: ``ok_own_geometry``. Against the output's rings over the
    input, as first measured: ``de_excess`` = ΔE_out − ΔE_in, ``grad_ratio``
    = grad_out / grad_in, both within: ``ok_output_geometry``.

    ``ok``: for the components named in ``own`` (one subject's texture on
    both sides of the border: no join, so no seam but what the transfer's
    light could add) ``ok_own_geometry`` alone — the output's rings over the
    input fail even a seamless face there, the avatar's own face in the
    person's light (DESIGN §6). For every other component (a join between
    two subjects' textures, the silhouette) both: each yardstick passes
    steps the other sees (a stylised face's colour step against a person
    whose own brows are dark; a step at a person's soft nose), so a join
    must meet the target against both. ``yardstick`` says which
    (``"own"``/``"both"``). Frames measured without the person's shape have
    ``*_in_own`` = ``*_in``, so the two verdicts are one."""
    out = {}
    comps = [c for c in ("face",) + INNER_COMPONENTS if any(c in f for f in per_frame)]
    for c in comps:
        vals = {k: [f[c][k] for f in per_frame if c in f and np.isfinite(f[c][k])] for k in per_frame[0][c]}
        if not all(v for k, v in vals.items() if not k.endswith("_own")):
            continue
        m = {k: float(np.mean(v)) if v else float("nan") for k, v in vals.items()}
        m["de_excess"] = m["de_out"] - m["de_in"]
        m["grad_ratio"] = m["grad_out"] / m["grad_in"] if m["grad_in"] > 0 else float("inf")
        if "light_out" in m:  # no target: how much lighter than the skin the component's lightest part is
            m["light_excess"] = m["light_out"] - m["light_in"]
        m["ok_output_geometry"] = bool(m["de_excess"] <= DE_MARGIN and m["grad_ratio"] <= GRAD_RATIO)
        if "de_in_own" in m:
            m["de_excess_own"] = m["de_out"] - m["de_in_own"]
            m["grad_ratio_own"] = m["grad_out"] / m["grad_in_own"] if m["grad_in_own"] > 0 else float("inf")
            if "light_in_own" in m:
                m["light_excess_own"] = m["light_out"] - m["light_in_own"]
            m["ok_own_geometry"] = bool(m["de_excess_own"] <= DE_MARGIN and m["grad_ratio_own"] <= GRAD_RATIO)
        ok_own = m.get("ok_own_geometry", m["ok_output_geometry"])
        m["yardstick"] = "own" if c in own else "both"
        m["ok"] = ok_own if c in own else bool(ok_own and m["ok_output_geometry"])
        out[c] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in m.items()}
    return out
