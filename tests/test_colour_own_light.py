"""Issue 16, the avatar's own borders: the bare face's change of light
(``colour.light_matrix``) takes the avatar to the person's level without
stretching the avatar's own contrast (its lips, brows, stubble against its
skin) — the plain per-channel gains (``colour.gain_matrix``) did."""

import cv2
import numpy as np
import pytest

from pyengine.aam.landmarks import COMPONENT_NAMES
from pyengine.avatar import colour
from pyengine.avatar.transfer import Avatar


def _dist(mean):
    return colour.ColourDistribution(np.array(mean, dtype=np.float64), np.zeros((3, 3)))


def _lab(rgb):
    x = np.clip(np.asarray(rgb, dtype=np.float32).reshape(1, -1, 3), 0, 255) / 255.0
    return cv2.cvtColor(x, cv2.COLOR_RGB2Lab).reshape(-1, 3).astype(np.float64)


def test_light_matrix_is_the_gain_where_it_darkens_and_an_offset_where_it_brightens():
    src = _dist([120.0, 90.0, 80.0])  # the avatar's skin
    # a brighter person's skin in red and green, a darker one in blue (within the white-balance band)
    ref = _dist([128.0, 94.0, 74.0])
    g = colour.light_gains(src, ref)
    assert g[0] > 1 and g[1] > 1 and g[2] < 1, g
    m = colour.light_matrix(src, ref)
    plain = colour.gain_matrix(src, ref)
    # the centre goes where the plain change of light takes it: g_k mu_k
    np.testing.assert_allclose(colour.apply(m, src.mean), g * src.mean, atol=1e-3)
    np.testing.assert_allclose(colour.apply(m, src.mean), colour.apply(plain, src.mean), atol=1e-3)
    # around it, a brightened channel keeps its differences (slope 1), a darkened one is the gain (slope g)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(20, 200, size=(2, 40, 3))
    d = colour.apply(m, x) - colour.apply(m, y)
    np.testing.assert_allclose(d[:, :2], (x - y)[:, :2], atol=1e-3)
    np.testing.assert_allclose(d[:, 2], g[2] * (x - y)[:, 2], atol=1e-3)
    np.testing.assert_allclose(colour.apply(m, x)[:, 2], colour.apply(plain, x)[:, 2], atol=1e-3)
    # max_slope=None: the plain gains exactly; a darker light everywhere: the plain gains too
    np.testing.assert_array_equal(colour.light_matrix(src, ref, max_slope=None), plain)
    dark = _dist([100.0, 75.0, 66.0])
    np.testing.assert_allclose(colour.light_matrix(src, dark), colour.gain_matrix(src, dark), atol=1e-7)
    # a slope bound above 1 lets the gain through up to it
    m2 = colour.light_matrix(src, ref, max_slope=1.1)
    np.testing.assert_allclose(np.diag(m2[:, :3]), np.minimum(g, 1.1), rtol=1e-6)


def test_a_brighter_light_does_not_raise_the_avatars_own_lip_contrast_and_the_plain_gain_does():
    skin, lip = np.array([120.0, 88.0, 76.0]), np.array([140.0, 72.0, 70.0])  # a darker avatar's skin and lips
    src, ref = _dist(skin), _dist([160.0, 118.0, 100.0])  # a person lit ~1.3x brighter
    assert colour.light_gains(src, ref).min() > 1.2
    own = np.linalg.norm(np.subtract(*_lab([lip, skin])))
    new = np.linalg.norm(np.subtract(*_lab(colour.apply(colour.light_matrix(src, ref), np.stack([lip, skin])))))
    old = np.linalg.norm(np.subtract(*_lab(colour.apply(colour.gain_matrix(src, ref), np.stack([lip, skin])))))
    assert old > own + 1.0, (own, old)  # the plain gain amplifies the avatar's own contrast
    assert new <= own + 0.1, (own, new)  # the bounded slope keeps it (an offset up lowers L* steps a little)
    # and the skin lands on the same colour either way (the person's light is taken all the same)
    sk_new, sk_old = _lab(colour.apply(colour.light_matrix(src, ref), skin)), _lab(colour.apply(colour.gain_matrix(
        src, ref), skin))  # fmt: skip
    assert np.linalg.norm(sk_new - sk_old) < 0.01


@pytest.fixture(scope="module")
def models(subject_models):
    return {n: subject_models[n] for n in ("alice", "ogre")}


def test_the_avatar_uses_the_bounded_light_and_light_slope_none_restores_the_plain_gains(models, alice_performance):
    f, pts = alice_performance[0]
    parts = dict.fromkeys(COMPONENT_NAMES, models["ogre"])
    new = Avatar(models["alice"], parts).analyse(f, pts).colour_matrices["face"]
    old = Avatar(models["alice"], parts, light_slope=None).analyse(f, pts).colour_matrices["face"]
    g, s = np.diag(old[:, :3]).astype(np.float64), np.diag(new[:, :3]).astype(np.float64)
    assert not old[:, 3].any()  # the plain gains: per channel, no offset
    assert np.count_nonzero(new[:, :3] - np.diag(s)) == 0  # still per channel: a change of light, not of hue
    np.testing.assert_allclose(s, np.minimum(g, colour.MAX_LIGHT_SLOPE), rtol=1e-6)
    # the offset lifts exactly the brightened channels, by (g - s) times the avatar's skin centre (> 0)
    lifted = g > colour.MAX_LIGHT_SLOPE
    assert lifted.any(), g  # alice's light is brighter than the ogre's skin in some channel
    assert np.all(new[lifted, 3] > 0) and not new[~lifted, 3].any(), (g, new)
    mu = 255.0 * new[lifted, 3] / (g - s)[lifted]  # the centre the offset implies: the ogre's skin (0..255)
    tex = Avatar(models["alice"], parts).analyse(f, pts).textures["face"]
    skin = colour.template_masks().skin.reshape(-1)[np.asarray(models["ogre"].components["face"].pixel_index)]
    np.testing.assert_allclose(mu, np.median(np.asarray(tex)[skin], axis=0)[lifted], atol=3.0)
    with pytest.raises(ValueError, match="light_slope"):
        Avatar(models["alice"], parts, light_slope=0.0)
