"""Issue 16: hybrids that read as one face — Eq. 16 for every component that
is not the bare face's subject (``source`` included), the bare face mapped
to the person's own skin (``color_face="source"``), the colour statistics
filtered in time, and the ring measure of "one face" (``avatar.seams``)."""

import cv2
import numpy as np
import pytest

from pyengine.aam.landmarks import COMPONENT_NAMES, INNER_COMPONENTS
from pyengine.avatar import colour, seams
from pyengine.avatar.transfer import Avatar


@pytest.fixture(scope="module")
def models(subject_models):
    return {n: subject_models[n] for n in ("alice", "ogre", "joker", "goblin")}


@pytest.fixture(scope="module")
def frames(alice_performance):
    return alice_performance[0:30:10]


def _parts(models, **kw):
    p = dict.fromkeys(COMPONENT_NAMES, models["ogre"])
    p.update({k: models[v] for k, v in kw.items()})
    return p


# ------------------------------------------------------------ the colour maths


def test_compose_is_applying_one_matrix_after_the_other():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 4)).astype(np.float32), rng.normal(size=(3, 4)).astype(np.float32)
    x = rng.uniform(0, 255, size=(50, 3))
    np.testing.assert_allclose(colour.apply(colour.compose(a, b), x), colour.apply(a, colour.apply(b, x)), rtol=1e-4,
                               atol=1e-2)  # fmt: skip
    assert colour.compose(None, b) is b and colour.compose(a, None) is a and colour.compose(None, None) is None


def test_median_distribution_is_the_per_channel_median():
    x = np.array([[1, 50, 7], [3, 10, 9], [200, 30, 8]], dtype=np.uint8)
    d = colour.median_distribution(x)
    np.testing.assert_array_equal(d.mean, [3.0, 30.0, 8.0])
    assert not d.cov.any()


def _dist(mean):
    return colour.ColourDistribution(np.array(mean, dtype=np.float64), np.diag([50.0, 40.0, 30.0]))


def test_gain_matrix_is_a_change_of_light():
    src, ref = _dist([173.8, 145.0, 135.2]), _dist([180.0, 138.0, 120.0])  # the woman's skin, a warmer light
    m = colour.gain_matrix(src, ref)
    assert np.count_nonzero(m[:, :3] - np.diag(np.diag(m[:, :3]))) == 0 and not m[:, 3].any()  # per channel, no offset
    # a near-skin avatar: the shift is within the band, the bounded gain is the unbounded one (mean to mean)
    np.testing.assert_allclose(np.diag(m[:, :3]), ref.mean / src.mean, rtol=1e-5)
    np.testing.assert_allclose(colour.apply(m, src.mean), ref.mean, rtol=1e-5)
    unb = colour.gain_matrix(_dist([10.0, 80.0, 60.0]), ref, band=None)
    assert unb[0, 0] == pytest.approx(3.0) and unb[1, 1] == pytest.approx(ref.mean[1] / 80)  # unbounded: in [1/3, 3]


@pytest.mark.parametrize("band", [1.04, colour.WHITE_BAND, 1.15])
def test_a_green_avatar_takes_the_lights_strength_not_the_skins_hue(band):
    ogre, skin = _dist([111.6, 138.8, 68.7]), _dist([167.4, 118.4, 101.7])  # medians measured on the ogre and the man
    g = np.diag(colour.gain_matrix(ogre, skin, band=band)[:, :3]).astype(np.float64)
    unb = skin.mean / ogre.mean
    # the definition, by hand: L = Y(ref)/Y(src) (Rec. 709); w = ln(g/L); s = (ln(band)/max|w|)^2 when that is < 1
    y = lambda v: 0.2126 * v[0] + 0.7152 * v[1] + 0.0722 * v[2]  # noqa: E731
    lum = y(skin.mean) / y(ogre.mean)
    w = np.log(unb / lum)
    assert np.abs(w).max() > np.log(band)  # the green face is far outside any band: clamped
    s = (np.log(band) / np.abs(w).max()) ** 2
    np.testing.assert_allclose(g, lum * np.exp(s * w), rtol=1e-5)
    assert np.all(g <= lum * band * (1 + 1e-6)) and np.all(g >= lum / band * (1 - 1e-6))  # no channel leaves the band
    assert np.abs(np.log(g / lum)).max() == pytest.approx(np.log(band) ** 2 / np.abs(w).max(), rel=1e-4)
    np.testing.assert_array_less(np.abs(np.log(g / lum)), np.abs(w) + 1e-9)  # every channel moved toward L, none past
    after = ogre.mean * g
    assert after[1] > after[0] and after[1] > after[2]  # still green
    assert np.sign(np.log(g / lum)).tolist() == np.sign(w).tolist()  # the light's tint keeps its direction


def test_light_gains_band_one_is_the_luminance_gain_and_a_band_below_one_is_refused():
    src, ref = _dist([111.6, 138.8, 68.7]), _dist([167.4, 118.4, 101.7])
    y_src, y_ref = (0.2126 * d.mean[0] + 0.7152 * d.mean[1] + 0.0722 * d.mean[2] for d in (src, ref))
    np.testing.assert_allclose(colour.light_gains(src, ref, band=1.0), [y_ref / y_src] * 3)
    with pytest.raises(ValueError, match="band"):
        colour.light_gains(src, ref, band=0.9)


def test_colour_filter_smooths_jitter_and_follows_a_change_at_once():
    rng = np.random.default_rng(1)
    f = colour.ColourFilter(smoothing=0.6, snap=8.0)
    cov = np.diag([30.0, 20.0, 10.0])
    raw, out = [], []
    for _ in range(200):
        m = np.array([120.0, 90.0, 70.0]) + rng.normal(0, 1.0, 3)  # a still scene: stats jitter by ~1 level
        raw.append(m)
        out.append(f("skin", colour.ColourDistribution(m, cov)).mean)
    jr, jo = np.diff(raw, axis=0).std(), np.diff(out, axis=0).std()
    assert jo < 0.6 * jr, (jr, jo)
    # the definition: mu <- mu + a (m - mu), a = 1 - s exp(-(|m - mu| / snap)^2)
    prev = out[-1]
    new = np.array([160.0, 90.0, 70.0])  # the light changes by 40 levels
    got = f("skin", colour.ColourDistribution(new, 2 * cov))
    a = 1 - 0.6 * np.exp(-((np.linalg.norm(new - prev) / 8.0) ** 2))
    np.testing.assert_allclose(got.mean, prev + a * (new - prev))
    assert np.linalg.norm(got.mean - new) < 0.01  # followed at once, no lag
    assert f("other", colour.ColourDistribution(new, cov)).mean is not None  # keys are independent
    f.reset()
    first = colour.ColourDistribution(np.zeros(3), cov)
    assert f("skin", first) is first  # after a reset the frame is taken as it is


# ------------------------------------------------------------ the avatar


def test_colour_face_source_maps_the_bare_face_to_the_persons_skin(models, frames):
    f, pts = frames[0]
    av = Avatar(models["alice"], _parts(models))  # default: color_face="source"
    ft = av.analyse(f, pts)
    assert ft.colour_matrices["face"] is not None
    # independent expectation: the medians of all the skin pixels (the gain uses a subsample): alice's skin
    # sampled from the frame on the grid is where the ogre's skin goes, channel by channel
    g = colour.template_masks()
    pix = np.asarray(av.models["face"].components["face"].pixel_index)
    on_skin = g.skin.reshape(-1)[pix]
    src_skin = np.median(np.asarray(ft.source_textures["face"])[on_skin], axis=0)
    ogre_skin = np.median(np.asarray(ft.textures["face"])[on_skin], axis=0)
    after = colour.apply(ft.colour_matrices["face"], ogre_skin)
    assert np.linalg.norm(ogre_skin - src_skin) > 30  # the green ogre on alice
    # a change of light, not of hue: the luminance gain goes to alice's, the white balance moves within the band
    y = np.array([0.2126, 0.7152, 0.0722])
    lum = (y @ src_skin) / (y @ ogre_skin)
    gains = after / np.maximum(ogre_skin, 1)
    assert np.all(np.abs(np.log(gains / lum)) <= np.log(colour.WHITE_BAND) + 0.01), (gains, lum)
    assert np.argmax(after) == np.argmax(ogre_skin)  # the ogre keeps its dominant channel
    m = ft.colour_matrices["face"]
    assert np.count_nonzero(m[:, :3] - np.diag(np.diag(m[:, :3]))) == 0  # a change of light: per channel
    # the same-subject components share the face's matrix; --color-face avatar keeps the face as trained
    assert ft.colour_matrices["nose"] is ft.colour_matrices["face"]
    assert Avatar(models["alice"], _parts(models), color_face="avatar").analyse(f, pts).colour_matrices["face"] is None
    # reshape: the texture is alice's own, nothing to map; --color none: nothing at all
    assert all(m is None for m in av.analyse(f, pts, mode="reshape").colour_matrices.values())
    assert all(m is None for m in av.analyse(f, pts, colour_method="none").colour_matrices.values())


def test_source_components_are_colour_corrected_toward_the_bare_face(models, frames):
    f, pts = frames[0]
    av = Avatar(models["alice"], _parts(models, right_eye="alice", left_eye="alice"), color_face="avatar")
    ft = av.analyse(f, pts)
    for c in ("right_eye", "left_eye"):  # alice's own eyes (the spec name `source`) on the ogre's face
        assert ft.colour_matrices[c] is not None
        g = colour.template_masks()
        pix = np.asarray(models["alice"].components[c].pixel_index)
        w = g.w_c.reshape(-1)[pix] * g.borders[c].reshape(-1)[pix]
        before = colour.robust_distribution(ft.textures[c], weights=w)
        after = colour.robust_distribution(colour.apply(ft.colour_matrices[c], ft.textures[c]), weights=w)
        face_img = np.zeros(g.skin.shape + (3,))
        face_img[np.unravel_index(models["ogre"].components["face"].pixel_index, g.skin.shape)] = ft.textures["face"]
        skin = colour.robust_distribution(face_img[g.skin])
        assert np.linalg.norm(before.mean - skin.mean) > 20
        assert np.linalg.norm(after.mean - skin.mean) < 3
    # with the face mapped to alice's skin, each component's matrix is the face's after its own Eq. 16
    src = Avatar(models["alice"], _parts(models, right_eye="alice", left_eye="alice")).analyse(f, pts)
    np.testing.assert_allclose(src.colour_matrices["right_eye"],
                               colour.compose(src.colour_matrices["face"], ft.colour_matrices["right_eye"]),
                               atol=0.06)  # fmt: skip  (the two estimate the skin on other subsamples)


def test_layers_filter_the_colour_in_time_and_analyse_does_not(models, frames):
    av = Avatar(models["alice"], _parts(models, nose="joker"))
    (f0, p0), (f1, p1) = frames[0], frames[1]
    own = {k: av.analyse(f, p).colour_matrices for k, (f, p) in enumerate(((f0, p0), (f1, p1)))}
    assert np.abs(own[0]["nose"] - own[1]["nose"]).max() > 1e-4  # the statistics move between the frames
    av.colour_filter.reset()
    # layers: the forehead band, the forehead blend, the face, the inner ones, ...
    nose = int(av.forehead) + int(av.forehead_blend) + 1 + INNER_COMPONENTS.index("nose")
    first = [lay.color for lay in av.layers(f0, p0)]
    second = [lay.color for lay in av.layers(f1, p1)]
    np.testing.assert_allclose(first[nose], own[0]["nose"], atol=1e-3)  # a first frame is its own
    # the second frame's nose matrix is pulled toward the first's: between the two frames' own
    d_own = np.abs(second[nose] - own[1]["nose"]).max()
    assert 1e-5 < d_own < np.abs(own[0]["nose"] - own[1]["nose"]).max()
    assert np.abs(av.analyse(f1, p1).colour_matrices["nose"] - own[1]["nose"]).max() == 0  # analyse: one frame alone
    av.colour_filter.reset()
    av.layers(f1, p1)
    third = [lay.color for lay in av.layers(f1, p1)]
    np.testing.assert_allclose(third[nose], own[1]["nose"], atol=1e-3)  # the same frame again: no change


# ------------------------------------------------------------ the ring measure


def _face_points(models):
    return models["alice"].mean_shape * 1.6 + np.array([120.0, 60.0])


def test_ring_measure_reads_a_step_at_a_border(models):
    pts = _face_points(models)
    h, w = 480, 640
    base = np.full((h, w, 3), (180, 140, 120), np.uint8)
    r = seams.regions(pts, (h, w))
    x0, y0, x1, y1 = r["box"]
    out = base.copy()
    inside, outside, _, _ = r["rings"]["nose"]
    # paint the nose component (everything inside its rings' side) a different colour
    nose = np.zeros((h, w), bool)
    tri_mask = seams._fill((y1 - y0, x1 - x0), pts - [x0, y0], seams._meshes()["nose"])
    nose[y0:y1, x0:x1] = tri_mask
    out[nose] = (90, 110, 150)
    res = seams.frame_seams(base, out, pts)
    lab = lambda c: cv2.cvtColor(np.array([[c]], np.float32) / 255, cv2.COLOR_RGB2Lab)[0, 0]  # noqa: E731
    expect = np.linalg.norm(lab((180, 140, 120)) - lab((90, 110, 150)))
    assert res["nose"]["de_in"] == pytest.approx(0.0, abs=0.01)  # a flat input: no contrast
    assert res["nose"]["de_out"] == pytest.approx(expect, rel=0.02)
    assert res["nose"]["grad_out"] > 0.3 and res["nose"]["grad_in"] == pytest.approx(0.0, abs=1e-6)
    for c in ("mouth", "right_eye", "left_eye", "face"):  # untouched borders read nothing
        assert res[c]["de_out"] == pytest.approx(0.0, abs=0.01)
    assert inside.sum() > 20 and outside.sum() > 20 and not np.any(inside & outside)
    s = seams.summarise([res, res])
    assert s["nose"]["ok"] is False and s["mouth"]["de_excess"] == 0.0
    assert r["b"] == pytest.approx(seams.BAND * np.linalg.norm(pts[45] - pts[36]))


def test_ring_measure_of_an_unchanged_frame_is_the_input(models):
    pts = _face_points(models)
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (0, 0), 3)
    res = seams.summarise([seams.frame_seams(img, img, pts)])
    for c in ("face",) + INNER_COMPONENTS:
        assert res[c]["de_excess"] == 0.0 and res[c]["grad_ratio"] == 1.0 and res[c]["ok"]


def test_components_from_other_subjects_take_the_wider_ramp(models, frames):
    """A component whose texture is another subject's (clone mode) meets the bare face with the
    ramp of colour.FOREIGN_KSIZE; one of the bare face's own subject, and every component in
    reshape mode (all the source's texture), with Eq. 17's own."""
    from pyengine.avatar.transfer import _grid, _part

    av = Avatar(models["alice"], _parts(models, nose="joker"))  # the face and the rest: ogre; the nose: joker
    rgb, pts = frames[0]
    g = _grid()
    wide = colour.template_masks(ksize=colour.FOREIGN_KSIZE).w_c
    for mode in ("clone", "reshape"):
        layers = av.analyse(rgb, pts, mode=mode).layers
        first = int(av.forehead) + int(av.forehead_blend) + 1  # the forehead band, the blend, the face
        for k, c in enumerate(INNER_COMPONENTS):
            p = _part(c)
            box = np.s_[p.y0 : p.y0 + p.h, p.x0 : p.x0 + p.w]
            w_c = wide if (c == "nose" and mode == "clone") else g.masks.w_c
            want = np.rint(255 * np.where(g.rasters[c].mask(), w_c, 0.0)[box])
            np.testing.assert_array_equal(layers[first + k].texture[..., 3], want, err_msg=f"{mode} {c}")
    assert not np.array_equal(wide, g.masks.w_c)
