"""Issue 16 on real people: the two people of ``tests/data`` (models from the
``real_models`` fixture: trained from their clips once per session) as
avatars on each other, alone and in hybrids with the synthetic subjects,
measured with the one-face ring measure (``pyengine.avatar.seams``)."""

import shutil

import numpy as np
import pytest

from pyengine.aam.model import save_model
from pyengine.tools import real_people
from pyengine.tools.bench import seam_measure
from pyengine.tools.sheet import read_video_frames

N = 4  # frames per measure
INNER = ("right_eye", "left_eye", "nose", "mouth")


@pytest.fixture(scope="module")
def subjects(real_models, subject_models, tmp_path_factory):
    """A subject directory with both real people and the synthetic ogre, joker and goblin."""
    d = tmp_path_factory.mktemp("subjects")
    for name in ("woman", "man"):
        shutil.copyfile(real_models["dir"] / f"{name}.npz", d / f"{name}.npz")
    for name in ("ogre", "joker", "goblin"):
        save_model(subject_models[name], d / f"{name}.npz")
    return d


@pytest.fixture(scope="module")
def clips(real_models):
    """Per person: N tracked frames of their own clip and the landmarks there."""
    out = {}
    for who in ("man", "woman"):
        marks = real_people.track_person(real_models[who], who)
        assert len(marks) > 0.5 * (72 if who == "man" else 300)  # the small model tracks its own clip
        idx = real_people.spread(marks, N)
        frames = read_video_frames(real_people.clip(who), idx)
        out[who] = ([frames[i] for i in idx], [marks[i] for i in idx])
    return out


def _measure(real_models, subjects, clips, who, spec, **kw):
    frames, pts = clips[who]
    r = seam_measure(real_models[who], spec, subjects, frames, pts, **kw)["components"]
    print(who, spec, kw, {c: (v["de_out"], v["de_in"], v["grad_ratio"]) for c, v in r.items()})
    return r


@pytest.mark.parametrize("who, other", [("man", "woman"), ("woman", "man")])
def test_real_face_with_synthetic_components_reads_as_one_face(real_models, subjects, clips, who, other):
    r = _measure(real_models, subjects, clips, who, f"face={other},mouth=ogre,eyes=joker,nose=goblin")
    assert r["face"]["de_excess"] <= 3.0 and r["face"]["grad_ratio"] <= 1.3, r["face"]  # the silhouette
    for c in ("right_eye", "left_eye", "nose", "mouth"):
        assert r[c]["border"] == "seam"
        assert r[c]["de_excess"] <= 3.0, (c, r[c])  # skin meets skin: no step of colour at the border
    plain = _measure(real_models, subjects, clips, who, f"face={other},mouth=ogre,eyes=joker,nose=goblin",
                     colour_method="none")  # fmt: skip
    # --color none still shows the uncorrected look: the synthetic components stand out
    assert np.mean([plain[c]["de_out"] for c in ("right_eye", "left_eye", "nose", "mouth")]) > np.mean(
        [r[c]["de_out"] for c in ("right_eye", "left_eye", "nose", "mouth")]
    ) + 3


@pytest.mark.parametrize("who, other", [("man", "woman"), ("woman", "man")])
def test_source_eyes_on_another_real_face_are_colour_corrected(real_models, subjects, clips, who, other):
    r = _measure(real_models, subjects, clips, who, f"face={other},eyes=source")
    for c in ("right_eye", "left_eye"):  # the person's own eyes on the other person's face
        assert r[c]["border"] == "seam" and r[c]["de_excess"] <= 3.0, (c, r[c])


@pytest.mark.parametrize("who, other", [("man", "woman"), ("woman", "man")])
def test_person_to_person_takes_the_persons_light(real_models, subjects, clips, who, other):
    own = _measure(real_models, subjects, clips, who, other)
    kept = _measure(real_models, subjects, clips, who, other, color_face="avatar")
    assert all(v["border"] == "own" for c, v in own.items() if c != "face")
    # the avatar's face mapped to the person's skin meets the person's own skin (forehead, ears, neck)
    # without a step of colour, and never with a larger one than the avatar's colours as trained
    assert own["face"]["de_excess"] <= 3.0 and own["face"]["grad_ratio"] <= 1.3, own["face"]
    # (since the silhouette's wide feather both are well below the input's own step, where they may
    # swap by noise: measured 5.6 and 5.1 against the input's 10.0 for the woman, 11.1 / 10.9 before)
    assert own["face"]["de_out"] <= max(kept["face"]["de_out"] + 0.5, own["face"]["de_in"])


@pytest.mark.parametrize("who, other", [("man", "woman"), ("woman", "man")])
def test_avatars_own_borders_are_its_own_face_in_the_persons_light(real_models, subjects, clips, who, other):
    """Person-to-person, the avatar's own borders (its mouth in its face, both sides its
    texture) are measured beside the same rings on the avatar's own frames: the transfer adds
    no step there beyond what the avatar's face has itself in the person's light (the mouth's
    excess over the person's input rings, 3.5–4.4, is the avatar's stubble and lips)."""
    frames, pts = clips[who]
    r = seam_measure(real_models[who], other, subjects, frames, pts, avatar_frames=clips[other])["components"]
    print(who, other, {c: (v["de_out"], v["de_in"], v.get("de_avatar"), v.get("de_avatar_lit")) for c, v in r.items()})
    assert "de_avatar" not in r["face"]  # the silhouette joins two subjects: no such yardstick
    for c in INNER:
        v = r[c]
        assert v["border"] == "own" and np.isfinite(v["de_avatar"]) and np.isfinite(v["de_avatar_lit"]), (c, v)
        assert v["de_out"] <= v["de_avatar_lit"] + 3.0, (c, v)  # the margin, against the avatar's own face
    # the light is applied to the reference: a brighter scene raises the avatar's own contrast with it
    assert any(abs(r[c]["de_avatar_lit"] - r[c]["de_avatar"]) > 0.1 for c in INNER)
