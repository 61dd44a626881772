"""The transfer options: one definition used by the CLI, the manifest and Engine."""

import argparse
import dataclasses

import numpy as np
import pytest

from pyengine import options
from pyengine.aam.model import TrainingConfig, train
from pyengine.avatar.transfer import Avatar, component_shape_params, scaling_factor
from pyengine.errors import UsageError
from pyengine.options import FIELDS, TransferOptions
from pyengine.tools import synth
from pyengine.tools.cli import build_parser


def test_table_and_dataclass_agree():
    # the flag table and the dataclass are two declarations of the same options: they must not drift
    dc = {f.name: f.default for f in dataclasses.fields(TransferOptions)}
    assert dc == {f.name: f.default for f in FIELDS}


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"mode": "morph"}, "mode must be one of clone, reshape"),
        ({"color": "rgb"}, "color must be one of"),
        ({"smoothing": 1.5}, "smoothing must be a number in [0, 0.95]"),
        ({"smoothing": True}, "smoothing must be a number"),
        ({"smoothing": "0.3"}, "smoothing must be a number"),
        ({"forehead": "yes"}, "forehead must be true or false"),
        ({"scaling": 1}, "scaling must be true or false"),
        ({"skin": "cheek"}, "skin must be one of global, local"),
        ({"color_face": "person"}, "color_face must be one of source, avatar"),
        ({"color_reference": ""}, "color_reference must be a non-empty path"),
    ],
)
def test_bad_values_name_the_option(kw, needle):
    with pytest.raises(UsageError) as ei:
        TransferOptions(**kw)
    assert needle in str(ei.value)


def test_from_mapping_resolves_the_reference_and_ignores_other_keys(tmp_path):
    o = TransferOptions.from_mapping({"input": "a.mp4", "smoothing": 0, "color_reference": "ref.json"}, base=tmp_path)
    assert o.smoothing == 0.0 and isinstance(o.smoothing, float)
    assert o.color_reference == str(tmp_path / "ref.json")
    absolute = TransferOptions.from_mapping({"color_reference": "/abs/r.json"}, base=tmp_path)
    assert absolute.color_reference == "/abs/r.json"


def _transfer_args(*extra):
    return build_parser().parse_args(["transfer", "in.mp4", "-o", "out.mp4", "--source", "s.npz", "--avatar", "ogre",
                                      *extra])  # fmt: skip


def test_every_option_is_on_the_command_line():
    a = _transfer_args()
    assert TransferOptions.from_args(a) == TransferOptions()
    a = _transfer_args("--mode", "reshape", "--color", "mk", "--color-reference", "r.json", "--smoothing", "0.5",
                       "--no-forehead", "--no-blend", "--skin", "local", "--no-scaling",
                       "--color-face", "avatar")  # fmt: skip
    o = TransferOptions.from_args(a)
    assert o == TransferOptions(
        mode="reshape", color="mk", color_reference="r.json", smoothing=0.5, forehead=False, blend=False,
        skin="local", scaling=False, color_face="avatar",
    )  # fmt: skip
    assert TransferOptions.from_args(_transfer_args("--smooth", "0.2")).smoothing == 0.2  # the old spelling
    # each field of the dataclass is reachable from the transfer command
    dests = {act.dest for act in _subparser("transfer")._actions}
    assert {f.name for f in FIELDS} <= dests


def _subparser(name):
    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_cli_rejects_a_bad_option_with_exit_2(tmp_path, capsys):
    from pyengine.tools.cli import main

    rc = main(["transfer", str(tmp_path / "in.mp4"), "-o", str(tmp_path / "o.mp4"), "--source", "s.npz",
               "--avatar", "ogre", "--smoothing", "3"])  # fmt: skip
    assert rc == 2
    assert "smoothing must be a number in [0, 0.95], got 3.0" in capsys.readouterr().err
    assert not (tmp_path / "o.mp4").exists()


@pytest.fixture(scope="module")
def small_models():
    cfg = TrainingConfig(n_levels=1, target_pixels=2000)
    out = {}
    for name in ("alice", "ogre"):
        data = synth.training_set(name, n=8, seed=0)
        out[name] = train([d[0] for d in data], [d[1] for d in data], cfg, name_hint=name, progress=False)
    return out


def test_no_scaling_is_eq12_with_alpha_one(small_models):
    alice, ogre = small_models["alice"], small_models["ogre"]
    models = {c: ogre for c in ("face", "right_eye", "left_eye", "nose", "mouth")}
    on = Avatar(alice, models, **TransferOptions().avatar_kwargs())
    off = Avatar(alice, models, **TransferOptions(scaling=False).avatar_kwargs())
    # an expressive frame of alice, its landmarks aligned into the model frame as the transfer does
    _, pts = synth.render("alice", synth.Expression(mouth_open=0.8, smile=0.5))
    m, t = on.transfer_shape(pts)["similarity"]
    aligned = pts @ m.T + t
    for c in ("mouth", "face"):
        src, tgt = alice.components[c], ogre.components[c]
        p_i = component_shape_params(src, aligned)
        inner = tgt.shape_basis.T @ src.shape_basis  # Eq. 12's S_O^T S_I, computed here
        a = scaling_factor(src.mean_shape, tgt.mean_shape)  # Eq. 9 (target over source)
        assert abs(a - 1.0) > 0.005  # the subjects' components differ in size, so the option matters
        np.testing.assert_allclose(on.pairs[c].shape_params(p_i), a * inner @ p_i, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(off.pairs[c].shape_params(p_i), inner @ p_i, rtol=1e-9, atol=1e-12)
    # the option reaches the drawn shape
    assert not np.allclose(on.transfer_shape(pts)["target_points"], off.transfer_shape(pts)["target_points"])


def test_engine_takes_the_same_options(small_models, tmp_path):
    from pyengine.aam.model import save_model
    from pyengine.engine import Engine

    for name, m in small_models.items():
        save_model(m, tmp_path / f"{name}.npz")
    e = Engine(tmp_path / "alice.npz", "ogre", scaling=False, smoothing=0.0, mode="reshape", color_face="avatar")
    assert e.options == TransferOptions(scaling=False, smoothing=0.0, mode="reshape", color_face="avatar")
    assert e.avatar.scaling is False and e.avatar.mode == "reshape" and e.tracker.smoothing == 0.0
    assert e.avatar.color_face == "avatar" and Engine(tmp_path / "alice.npz", "ogre").avatar.color_face == "source"
    assert TransferOptions.from_mapping({"color_face": "avatar"}).color_face == "avatar"  # the manifest key
    assert e.stats()["options"]["scaling"] is False
    base = TransferOptions(color="mk")
    assert Engine(tmp_path / "alice.npz", "ogre", options=base, blend=False).options == TransferOptions(
        color="mk", blend=False
    )
    with pytest.raises(TypeError, match="unknown option 'colour'"):
        Engine(tmp_path / "alice.npz", "ogre", colour="pca")
    with pytest.raises(UsageError, match="smoothing"):
        Engine(tmp_path / "alice.npz", "ogre", smoothing=2.0)


def test_option_names():
    assert options.option_names() == tuple(f.name for f in FIELDS)
