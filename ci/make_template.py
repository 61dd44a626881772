"""Regenerate pyengine/data/template.json, the shipped canonical template.

The template is a fixed artefact: every model ever trained is aligned to it,
so it is generated once from the synthetic neutral face and committed. Run
only when deliberately changing the template (it invalidates every model):

    python ci/make_template.py
"""

import json
from pathlib import Path

import numpy as np
import triangle  # dev-only: constrained Delaunay (pip install triangle)

from pyengine.aam.landmarks import COMPONENTS, HOLES, INNER_COMPONENTS, PARTS
from pyengine.tools.synth import face_shape

FACE_WIDTH_PX = 256.0  # jaw width on the canonical synthesis grid
MARGIN = 8


def triangulate(points, idx, holes, extra_polys=()):
    """Delaunay of points[idx] (indices back into the 68), hole triangles split off."""
    idx = np.asarray(list(idx))
    local = {int(g): k for k, g in enumerate(idx)}
    segs = []
    for poly in list(holes.values()) + [p for p in extra_polys if set(p) <= set(local)]:
        segs += [(local[a], local[b]) for a, b in zip(poly, poly[1:] + poly[:1])]
    pslg = {"vertices": points[idx]}
    if segs:
        pslg["segments"] = np.array(segs)
    res = triangle.triangulate(pslg, "pc")
    assert len(res["vertices"]) == len(idx), "triangle added Steiner points"
    tri = idx[res["triangles"]]
    hole_sets = {h: set(v) for h, v in holes.items()}
    keep, hole_tris = [], {h: [] for h in holes}
    for t in tri:
        owner = next((h for h, s in hole_sets.items() if set(t.tolist()) <= s), None)
        (hole_tris[owner] if owner else keep).append(t)
    # orient every triangle counter-clockwise in image coordinates (y down)
    def orient(ts):
        ts = np.array(ts, dtype=np.int64).reshape(-1, 3)
        a, b, c = points[ts[:, 0]], points[ts[:, 1]], points[ts[:, 2]]
        cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        ts[cross < 0] = ts[cross < 0][:, [0, 2, 1]]
        return ts
    return orient(keep), {h: orient(v) for h, v in hole_tris.items()}


def check_polygon(tris, poly, name):
    edges = {frozenset(e) for t in tris for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    for a, b in zip(poly, poly[1:] + poly[:1]):
        assert frozenset((a, b)) in edges, f"{name}: edge {a}-{b} missing from the triangulation"


def main():
    p = face_shape()
    p = p * (FACE_WIDTH_PX / 2.0)
    p -= p.min(axis=0) - MARGIN
    grid = (int(np.ceil(p[:, 1].max() + MARGIN)), int(np.ceil(p[:, 0].max() + MARGIN)))
    face_tris, face_holes = triangulate(p, range(68), HOLES, [list(PARTS['outer_lip'])])
    all_face = np.concatenate([face_tris] + [face_holes[h] for h in HOLES])
    for h, poly in HOLES.items():
        check_polygon(all_face, list(poly), f"face/{h}")
        assert len(face_holes[h]) == len(poly) - 2, (h, face_holes[h])
    comp = {"face": all_face}
    for c in INNER_COMPONENTS:
        holes = {h: v for h, v in HOLES.items() if set(v) <= set(COMPONENTS[c])}
        tris, ch = triangulate(p, COMPONENTS[c], holes, [list(PARTS['outer_lip'])])
        for h, poly in holes.items():
            check_polygon(np.concatenate([tris, ch[h]]), list(poly), f"{c}/{h}")
        comp[c] = tris
    out = {
        "description": "pyengine canonical template: 68 iBUG points (0-based pixels) on the synthesis grid",
        "grid_shape": list(grid),
        "points": np.round(p, 4).tolist(),
        "triangles": all_face.tolist(),
        "component_triangles": {k: v.tolist() for k, v in comp.items()},
        "hole_triangles": {h: face_holes[h].tolist() for h in HOLES},
    }
    path = Path(__file__).resolve().parent.parent / "pyengine" / "data" / "template.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {path}: grid {grid}, {len(all_face)} face triangles, "
          + ", ".join(f"{k} {len(v)}" for k, v in comp.items()))


if __name__ == "__main__":
    main()
