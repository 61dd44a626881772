"""The clone synthesis' int16 eigentextures (issue 14: ``pyengine._native.CloneSynth(...,
quantize=True)``, the default) against the float32 matrices they are packed from and against
Eq. 14 written out in float64.

Each eigentexture row of ``rebuild`` is stored as ``q = round(v / s)`` with one scale per row,
``s = max |v| / 32767``, so a box value can move by at most ``Σ_o |c_o| s_o / 2`` (``c_o`` the
row's coefficient, λ_O) from the float32 one: the stated tolerance below, plus the float32 test's
own ``atol`` of 0.02 grey levels."""

import numpy as np
import pytest

from pyengine.aam.landmarks import COMPONENT_NAMES
from pyengine.avatar import native_transfer
from pyengine.avatar.transfer import Avatar, _part


def _packs() -> bool:
    """Whether the built extension packs (``quantize``, issue 14); an older build has no such
    argument."""
    if not native_transfer.available():
        return False
    from pyengine import _native

    return "quantize" in (_native.CloneSynth.__text_signature__ or "")


pytestmark = pytest.mark.skipif(not _packs(), reason="the native extension is not built, or built before quantize")


@pytest.fixture(scope="module")
def avatar(subject_models):
    m = subject_models
    parts = {"face": m["ogre"], "mouth": m["goblin"], "nose": m["ogre"], "right_eye": m["joker"],
             "left_eye": m["joker"]}  # fmt: skip
    return Avatar(m["alice"], parts)


def _float32_synth(av):
    """The default (packed) registration and the same with the float32 matrices."""
    return native_transfer.clone_synth(av), native_transfer.clone_synth(av, quantize=False)


def _registration(av):
    return native_transfer.clone_components(av)


def test_int16_eigentextures_within_their_steps(avatar, alice_performance):
    packed, exact = _float32_synth(avatar)
    comps = _registration(avatar)
    assert packed.nbytes < exact.nbytes
    worst = 0.0
    for rgb, pts in alice_performance[0:40:13]:
        a = native_transfer.run(packed, rgb, pts, True)
        b = native_transfer.run(exact, rgb, pts, True)
        for c, comp in zip(COMPONENT_NAMES, comps):
            part, bases = _part(c), avatar._clone(c)
            tex_a, box_a, t_a, lam_a = a[c]
            tex_b, box_b, t_b, lam_b = b[c]
            np.testing.assert_array_equal(t_a, t_b)  # the samples and the projector are not packed
            np.testing.assert_array_equal(lam_a, lam_b)
            rows, rebuild = comp[7], comp[8].astype(np.float64)
            modes, mean = rebuild[:-1], rebuild[-1]
            coef = bases.texture_map @ lam_a
            steps = np.abs(modes).max(axis=1) / 32767.0
            bound = float(np.abs(coef) @ steps / 2.0)
            # Eq. 14 in float64 on the textured pixels, clipped above at 255
            want = np.minimum(coef @ modes + mean, 255.0).reshape(-1, 3)
            got = box_a.reshape(part.h * part.w, 4)[rows, :3].astype(np.float64).reshape(-1, 3)
            err = np.abs(got - want).max()
            assert err <= bound + 0.02, (c, err, bound)
            worst = max(worst, err)
            # the float32 matrices: the same within the steps
            assert np.abs(box_a.astype(np.float64) - box_b).max() <= bound + 0.02
            # textures: a rounding step at most, on few pixels
            d = np.abs(tex_a.astype(np.int16) - tex_b)
            assert d.max() <= 1 and (d > 0).mean() < 0.01, (c, d.max(), (d > 0).mean())
    assert worst < 0.1  # (on these models, a tenth of a grey level at most)


def test_unquantized_registration_is_float32(avatar, alice_performance):
    """``quantize=False`` keeps the float32 matrices: Eq. 14 within float32 rounding."""
    _, exact = _float32_synth(avatar)
    comps = _registration(avatar)
    rgb, pts = alice_performance[5]
    out = native_transfer.run(exact, rgb, pts, True)
    for c, comp in zip(COMPONENT_NAMES, comps):
        part, bases = _part(c), avatar._clone(c)
        _, box, _, lam = out[c]
        coef = np.append(bases.texture_map @ lam, 1.0)
        want = np.minimum(coef @ comp[8].astype(np.float64), 255.0).reshape(-1, 3)
        got = box.reshape(part.h * part.w, 4)[comp[7], :3].astype(np.float64)
        assert np.abs(got - want).max() <= 2e-2
