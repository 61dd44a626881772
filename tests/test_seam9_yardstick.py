"""The one-face measure's second yardstick (``avatar.seams``, issue 16): the input's
rings laid at the person's own shape (``input_points``) beside those at the output's
geometry. A synthetic person whose features are drawn at one shape and an "avatar" whose
identical features are drawn at a shifted shape: the output is a face with no seam, whose
rings at its own geometry read the features' own contrast (CIELAB from its definition
here); the input under the shifted rings is bare skin, the input at the person's shape is
the same contrast again."""

import numpy as np
import pytest

from pyengine.aam.landmarks import INNER_COMPONENTS, canonical_template
from pyengine.avatar import seams

SKIN = (182, 140, 118)
FEATURES = {"right_eye": (120, 92, 80), "left_eye": (150, 110, 96), "nose": (200, 160, 140), "mouth": (150, 70, 80)}


def _lab(rgb) -> np.ndarray:
    """CIELAB (D65, CIE 1976) of an sRGB colour from the definitions, not OpenCV."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]])  # fmt: skip
    xyz = m @ lin / np.array([0.950456, 1.0, 1.088754])
    d = 6 / 29
    f = np.where(xyz > d**3, np.cbrt(xyz), xyz / (3 * d * d) + 4 / 29)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def _de(a, b) -> float:
    return float(np.linalg.norm(_lab(a) - _lab(b)))


def _paint(frame: np.ndarray, pts: np.ndarray) -> None:
    """Each inner component of the shape ``pts`` (minus the holes) in its own flat colour."""
    r = seams.regions(pts, frame.shape[:2])
    x0, y0, x1, y1 = r["box"]
    sub = frame[y0:y1, x0:x1]
    for c, colour in FEATURES.items():
        sub[r["components"][c]] = colour


@pytest.fixture(scope="module")
def scene():
    t = canonical_template()
    person = np.asarray(t.points[:68], dtype=np.float64) * 1.2 + 30.0
    width = float(np.ptp(person[:, 0]))
    avatar = person + [round(width + 60.0), 0.0]  # a whole pixel shift: the same masks, moved
    h = int(np.ceil(person[:, 1].max())) + 60
    w = int(np.ceil(avatar[:, 0].max())) + 60
    inp = np.full((h, w, 3), SKIN, dtype=np.uint8)
    _paint(inp, person)  # the person's own features at the person's shape
    out = np.full((h, w, 3), SKIN, dtype=np.uint8)
    _paint(out, avatar)  # the same features drawn at the avatar's shape: a face with no seam
    return inp, out, person, avatar


def test_the_persons_own_rings_read_the_persons_features(scene):
    inp, out, person, avatar = scene
    got = seams.frame_seams(inp, out, avatar, input_points=person)
    for c, colour in FEATURES.items():
        want = _de(colour, SKIN)
        assert want > 5.0  # every feature stands out of the skin
        # (OpenCV's CIELAB is a table: within 2 % of the definition's)
        assert got[c]["de_out"] == pytest.approx(want, rel=0.02), c  # the avatar's features at its rings
        assert got[c]["de_in_own"] == pytest.approx(got[c]["de_out"], abs=1e-4), c  # the person's at theirs
        assert got[c]["de_in"] == pytest.approx(0.0, abs=1e-3), c  # the shifted rings: bare skin
        assert got[c]["grad_in"] == pytest.approx(0.0, abs=1e-6), c
        # the same drawing a whole number of pixels away: the same gradient across the same border
        assert got[c]["grad_in_own"] == pytest.approx(got[c]["grad_out"], rel=1e-6) and got[c]["grad_out"] > 0.3
        assert got[c]["light_in_own"] == pytest.approx(got[c]["light_out"], abs=1e-4), c
    # the silhouette (its inside ring takes in the eye components' brows): the person's own
    # silhouette reads what the avatar's does, the input under the avatar's is bare skin
    assert got["face"]["de_out"] > 1.0
    assert got["face"]["de_in_own"] == pytest.approx(got["face"]["de_out"], abs=1e-4)
    assert got["face"]["de_in"] == pytest.approx(0.0, abs=1e-3)


def test_the_verdict_tells_a_face_from_a_seam(scene):
    inp, out, person, avatar = scene
    per = [seams.frame_seams(inp, out, avatar, input_points=person)] * 2
    s = seams.summarise(per, own=INNER_COMPONENTS)  # one subject's texture on both sides of each border
    joins = seams.summarise(per)  # the same borders taken as joins between two subjects
    for c in INNER_COMPONENTS:
        # at the output's geometry the input is bare skin: the features' own contrast reads as a seam
        assert s[c]["de_excess"] == pytest.approx(_de(FEATURES[c], SKIN), rel=0.02)
        assert s[c]["ok_output_geometry"] is False
        # against the person's own borders it is the face it is
        assert s[c]["de_excess_own"] == pytest.approx(0.0, abs=1e-3)
        assert s[c]["grad_ratio_own"] == pytest.approx(1.0, rel=1e-6)
        assert s[c]["ok_own_geometry"] is True
        assert s[c]["yardstick"] == "own" and s[c]["ok"] is True
        # a join must meet both yardsticks: the step under the output's rings fails it
        assert joins[c]["yardstick"] == "both" and joins[c]["ok_own_geometry"] is True and joins[c]["ok"] is False
    # a real seam on the same face: the avatar's mouth component 10 levels darker than its skin
    # on one side of its border (inside ring = the lips, a step added at the lips' edge)
    seam = out.copy()
    r = seams.regions(avatar, out.shape[:2])
    x0, y0, x1, y1 = r["box"]
    inside = r["rings"]["mouth"][0]
    lips = np.asarray(FEATURES["mouth"]) - 40
    seam[y0:y1, x0:x1][inside] = lips
    t = seams.summarise([seams.frame_seams(inp, seam, avatar, input_points=person)], own=("mouth",))
    want = _de(lips, SKIN)
    assert t["mouth"]["de_out"] == pytest.approx(want, rel=0.02)
    assert t["mouth"]["de_excess_own"] == pytest.approx(want - _de(FEATURES["mouth"], SKIN), abs=0.5)
    assert t["mouth"]["de_excess_own"] > seams.DE_MARGIN and t["mouth"]["ok"] is False


def test_without_the_persons_shape_the_yardsticks_are_one(scene):
    inp, out, person, avatar = scene
    got = seams.frame_seams(inp, out, avatar)
    for c, f in got.items():
        assert f["de_in_own"] == f["de_in"] and f["grad_in_own"] == f["grad_in"], c
    for own in ((), INNER_COMPONENTS):
        for c, f in seams.summarise([got], own=own).items():
            assert f["ok"] == f["ok_output_geometry"] == f["ok_own_geometry"], (c, own)


def test_a_step_only_the_persons_own_borders_see_fails_either_kind(scene):
    """The input has the features where the avatar draws them and bare skin at the person's own
    shape: under the output's rings nothing changed (the old yardstick passes), against the
    person's own borders the features are a step the person's face does not have."""
    _, out, person, avatar = scene
    inp = out.copy()
    per = [seams.frame_seams(inp, out, avatar, input_points=person)]
    for own in ((), INNER_COMPONENTS):
        s = seams.summarise(per, own=own)
        for c, colour in FEATURES.items():
            assert s[c]["de_excess"] == pytest.approx(0.0, abs=1e-4) and s[c]["ok_output_geometry"] is True
            assert s[c]["de_excess_own"] == pytest.approx(_de(colour, SKIN), rel=0.02)
            assert s[c]["ok_own_geometry"] is False and s[c]["ok"] is False, (c, own)
