import json

import numpy as np
import pytest

from pyengine.aam import landmarks as lm
from pyengine.errors import InputFileError, LandmarkFileError


def test_markup_tables():
    assert sum(len(v) for v in lm.PARTS.values()) == 68
    assert sorted(i for v in lm.PARTS.values() for i in v) == list(range(68))
    assert lm.COMPONENTS["right_eye"] == tuple(range(17, 22)) + tuple(range(36, 42))
    assert lm.COMPONENTS["left_eye"] == tuple(range(22, 27)) + tuple(range(42, 48))
    assert lm.COMPONENTS["nose"] == tuple(range(27, 36))
    assert lm.COMPONENTS["mouth"] == tuple(range(48, 68))
    assert lm.COMPONENTS["face"] == tuple(range(68))
    assert set(lm.COMPONENT_NAMES) == set(lm.COMPONENTS)


def test_pts_round_trip_is_one_based(tmp_path):
    pts = np.random.default_rng(0).uniform(0, 500, (68, 2))
    p = tmp_path / "a.pts"
    lm.write_pts(p, pts)
    text = p.read_text().splitlines()
    assert text[0] == "version: 1" and text[1] == "n_points: 68" and text[2] == "{" and text[-1] == "}"
    x, y = map(float, text[3].split())
    assert x == pytest.approx(pts[0, 0] + 1, abs=1e-6) and y == pytest.approx(pts[0, 1] + 1, abs=1e-6)
    np.testing.assert_allclose(lm.read_pts(p), pts, atol=1e-6)


def _pts_text(lines):
    return "version: 1\nn_points: 68\n{\n" + "\n".join(lines) + "\n}\n"


GOOD = [f"{i + 1}.5 {2 * i + 1}.25" for i in range(68)]


@pytest.mark.parametrize(
    "text, needle, line",
    [
        (_pts_text(GOOD[:67]), "n_points: 68 but the file has 67", None),
        (_pts_text(GOOD[:10] + ["1.0 abc"] + GOOD[11:]), "not a number", 14),
        (_pts_text(GOOD[:5] + ["nan 3"] + GOOD[6:]), "not finite", 9),
        (_pts_text(GOOD[:5] + ["1 2 3"] + GOOD[6:]), "two coordinates", 9),
        ("version: 1\nn_points: 68\n" + "\n".join(GOOD) + "\n}\n", "expected 'key: value'", 3),
        ("version: 1\nn_points: 68\n{\n" + "\n".join(GOOD) + "\n", "missing closing brace", None),
        ("version: 1\n{\n" + "\n".join(GOOD) + "\n}\n", "no 'n_points'", None),
        ("version: 1\nn_points: 5\n{\n" + "\n".join(GOOD[:5]) + "\n}\n", "expected 68 points", None),
        (_pts_text(GOOD) + "junk\n", "after closing brace", 73),
        ("", "missing opening brace", None),
    ],
)
def test_pts_malformed_names_file_and_line(tmp_path, text, needle, line):
    p = tmp_path / "bad.pts"
    p.write_text(text)
    with pytest.raises(LandmarkFileError) as ei:
        lm.read_pts(p)
    msg = str(ei.value)
    assert needle in msg and str(p) in msg
    if line is not None:
        assert ei.value.line == line and f"line {line}" in msg


def test_pts_missing_and_binary(tmp_path):
    with pytest.raises(InputFileError, match="no such file"):
        lm.read_pts(tmp_path / "nope.pts")
    b = tmp_path / "bin.pts"
    b.write_bytes(b"\xff\xfe\x00\x81" * 20)
    with pytest.raises(LandmarkFileError):
        lm.read_pts(b)


def test_ljson_reads_menpo_yx(tmp_path):
    pts = np.random.default_rng(1).uniform(0, 300, (68, 2))
    p = tmp_path / "a.ljson"
    p.write_text(json.dumps({"version": 2, "landmarks": {"points": pts[:, ::-1].tolist()}}))
    np.testing.assert_allclose(lm.read_landmarks(p), pts)
    for bad, needle in [
        ("{", "invalid JSON"),
        ('{"landmarks": {}}', "landmarks.points"),
        ('{"landmarks": {"points": [[1, "a"]]}}', "non-number"),
        ('{"landmarks": {"points": [[1, 2]]}}', "expected 68"),
        ('{"landmarks": {"points": [[1, NaN]]}}', "not finite"),
    ]:
        p.write_text(bad)
        with pytest.raises(LandmarkFileError, match=needle):
            lm.read_ljson(p)


def test_template_mesh():
    t = lm.canonical_template()
    assert t.points.shape == (68, 2)
    h, w = t.grid_shape
    assert t.points[:, 0].min() > 0 and t.points[:, 0].max() < w and t.points[:, 1].max() < h
    # the face mesh is consistently oriented, covers every point, and no triangle is degenerate
    areas = lm.signed_areas(t.points, t.triangles)
    assert np.all(areas > 0)
    assert set(t.triangles.ravel()) == set(range(68))
    assert not lm.folded_triangles(t.points).any()
    # the hole polygons are triangulated by their own vertices and are part of the face mesh
    face = {tuple(sorted(tr)) for tr in t.triangles.tolist()}
    for h_name, poly in lm.HOLES.items():
        tris = t.hole_triangles[h_name]
        assert len(tris) == len(poly) - 2 and set(tris.ravel()) <= set(poly)
        assert {tuple(sorted(tr)) for tr in tris.tolist()} <= face
    # component meshes use only their own points and exclude the holes
    for c, tris in t.component_triangles.items():
        assert set(tris.ravel()) <= set(lm.COMPONENTS[c])
        if c != "face":
            for poly in lm.HOLES.values():
                assert not any(set(tr) <= set(poly) for tr in tris.tolist())


def test_folded_triangles_detects_a_fold():
    t = lm.canonical_template()
    p = t.points.copy()
    p[30] = p[8] + (0, 40)  # drag the nose tip below the chin
    assert lm.folded_triangles(p).any()


def test_normalised_error():
    t = lm.canonical_template()
    d = lm.normalisation_distance(t.points)
    assert d == pytest.approx(np.linalg.norm(t.points[36] - t.points[45]))
    assert lm.normalised_error(t.points + [0.0, 0.1 * d], t.points) == pytest.approx(0.1)


def test_fold_test_triangles_leave_out_holes_and_slivers():
    t = lm.canonical_template()
    tris = lm.fold_test_triangles()
    holes = {tuple(sorted(tr)) for h in t.hole_triangles.values() for tr in h.tolist()}
    kept = {tuple(sorted(tr)) for tr in tris.tolist()}
    assert not kept & holes
    assert (19, 23, 24) not in kept and (19, 20, 23) not in kept  # the brow-top slivers
    assert len(tris) >= len(t.triangles) - len(holes) - 4
    # a clear fold is still seen
    p = t.points.copy()
    p[30] = p[8] + (0, 40)
    assert lm.folded_triangles(p, tris).any()
    # lifting one brow point by 3 px flips a brow-top sliver, which is no failure
    q = t.points.copy()
    q[23, 1] -= 3.0
    assert lm.folded_triangles(q).any() and not lm.folded_triangles(q, tris).any()
