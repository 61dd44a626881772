"""The ``light`` figure of the one-face measure (``avatar.seams``): how far a component's
lightest tenth stands above the face's skin (a pale lid inside a component), against
CIE L* computed here from its definition."""

import numpy as np

from pyengine.aam.landmarks import INNER_COMPONENTS, canonical_template
from pyengine.avatar import seams


def _cie_l(grey: int) -> float:
    """CIE L* of an sRGB grey level (D65: Y is the linearised value)."""
    c = grey / 255.0
    y = c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4
    f = y ** (1 / 3) if y > (6 / 29) ** 3 else y / (3 * (6 / 29) ** 2) + 4 / 29
    return 116.0 * f - 16.0


def _face():
    t = canonical_template()
    pts = np.asarray(t.points[:68], dtype=np.float64) * 1.5 + 40.0
    h, w = (np.ceil(pts.max(axis=0)) + 60).astype(int)[::-1]
    return pts, (int(h), int(w))


def test_light_is_the_components_lightest_tenth_above_the_skin_median():
    pts, shape = _face()
    skin, lid = 120, 200
    frame = np.full(shape + (3,), skin, dtype=np.uint8)
    r = seams.regions(pts, shape)
    x0, y0, x1, y1 = r["box"]
    painted = np.zeros(shape, dtype=bool)
    painted[y0:y1, x0:x1] = r["components"]["right_eye"]
    # the right eye's upper part lighter (a third of it: above its lightest tenth's quantile)
    ys = np.nonzero(painted)[0]
    lid_rows = painted & (np.arange(shape[0])[:, None] < np.percentile(ys, 33))
    frame[lid_rows] = lid
    got = seams.frame_seams(frame, frame, pts)
    want = _cie_l(lid) - _cie_l(skin)
    assert abs(got["right_eye"]["light_out"] - want) < 0.3, (got["right_eye"], want)
    assert got["right_eye"]["light_in"] == got["right_eye"]["light_out"]  # the same frame in and out
    for c in INNER_COMPONENTS:
        if c != "right_eye":  # all skin: nothing lighter than it
            assert abs(got[c]["light_out"]) < 1e-3, (c, got[c])
    assert "light_out" not in got["face"]  # the silhouette has no such figure


def test_light_excess_is_the_output_over_the_input():
    pts, shape = _face()
    frame = np.full(shape + (3,), 120, dtype=np.uint8)
    out = frame.copy()
    r = seams.regions(pts, shape)
    x0, y0, x1, y1 = r["box"]
    sub = out[y0:y1, x0:x1]
    sub[r["components"]["left_eye"]] = 160  # the whole left eye paler than the skin
    s = seams.summarise([seams.frame_seams(frame, out, pts)])
    assert abs(s["left_eye"]["light_excess"] - (_cie_l(160) - _cie_l(120))) < 0.3
    assert abs(s["nose"]["light_excess"]) < 1e-3
