"""Person-specific AAM training and the model file format (pyengine/model.py)."""

from __future__ import annotations

import json
import os
import zipfile

import cv2
import numpy as np
import pytest

from pyengine.aam.landmarks import COMPONENT_NAMES, COMPONENTS, canonical_template, write_pts
from pyengine.aam.model import (
    FORMAT_VERSION,
    Model,
    TrainingConfig,
    align_to,
    component_triangles,
    describe,
    generalised_procrustes,
    level_image,
    load_model,
    load_training_set,
    save_model,
    similarity_basis,
    similarity_fit,
    to_grey,
    to_level,
    train,
)
from pyengine.aam.warp import rasterize, sample, warp_to_frame
from pyengine.errors import InputFileError, LandmarkFileError, ModelFileError, TrainingError
from pyengine.tools import synth

# ----------------------------------------------------------------- fixtures


def smooth_texture(rng, shape):
    """A random smooth RGB texture (blurred noise + gradients), 0..255 float."""
    h, w = shape
    noise = rng.normal(0, 1, (h, w, 3))
    big = cv2.GaussianBlur(noise, (0, 0), 6) * 400
    fine = cv2.GaussianBlur(noise, (0, 0), 1.5) * 60
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.stack([150 + 60 * xx, 110 + 40 * yy, 90 + 30 * (xx + yy)], axis=-1)
    return np.clip(base + big + fine, 0, 255)


def make_set(n=16, seed=0, size=(480, 640)):
    """``n`` (rgb uint8, pts) pairs of one synthetic subject with varying
    expression, pose and lighting gain, over a noisy background."""
    rng = np.random.default_rng(seed)
    t = canonical_template()
    tex = smooth_texture(rng, t.grid_shape)
    h, w = size
    k = min(h / 480, w / 640)
    out = []
    for _ in range(n):
        e = synth.Expression(
            mouth_open=rng.uniform(0, 0.8),
            smile=rng.uniform(0, 1),
            brows=rng.uniform(-1, 1),
            eyes_closed=rng.uniform(0, 0.6),
        )
        f = synth.face_shape(synth.Geometry(), e)
        pts = synth.similarity(
            f,
            k * rng.uniform(95, 120),
            rng.uniform(-10, 10),
            w / 2 + k * rng.uniform(-40, 40),
            h / 2 - 20 * k + k * rng.uniform(-30, 30),
        )
        bg = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)), (0, 0), 3)
        img, mask = warp_to_frame(tex * rng.uniform(0.85, 1.15), t.points, pts, t.triangles, (h, w))
        frame = np.where(mask[..., None], img, bg) + rng.normal(0, 2, (h, w, 3))
        out.append((np.clip(frame, 0, 255).astype(np.uint8), pts))
    return out


@pytest.fixture(scope="module")
def dataset():
    return make_set(16, seed=0)


@pytest.fixture(scope="module")
def model98(dataset):
    return train(
        [d[0] for d in dataset], [d[1] for d in dataset], TrainingConfig(), name_hint="subj/alice", progress=False
    )


@pytest.fixture(scope="module")
def model100(dataset):
    cfg = TrainingConfig(variance=1.0, texture_variance=1.0)
    return train([d[0] for d in dataset], [d[1] for d in dataset], cfg, name_hint="bob", progress=False)


@pytest.fixture(scope="module")
def model_file(model98, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "alice.npz"
    model98.detector = {"box_to_shape": [[1.0, 0.0, 0.5], [0.0, 1.0, 0.25]], "n": 16}
    try:
        save_model(model98, path)
    finally:
        model98.detector = None
    return path


def rot(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def level_map(model, lv):
    """The similarity that maps the aligned (canonical) frame into a level's frame."""
    m, t = similarity_fit(model.mean_shape, lv.s0)
    assert np.allclose(model.mean_shape @ m.T + t, lv.s0, atol=1e-9)  # s0 is the scaled, shifted mean
    return m, t


# ---------------------------------------------------------------- Procrustes


def test_procrustes_removes_a_known_similarity():
    rng = np.random.default_rng(1)
    shape = canonical_template().points + rng.normal(0, 2, (68, 2))
    for _ in range(20):
        r = rot(rng.uniform(-180, 180)) * rng.uniform(0.2, 5.0)
        moved = shape @ r.T + rng.uniform(-500, 500, 2)
        back = align_to(moved, shape)
        assert np.abs(back - shape).max() < 1e-9
        m, t = similarity_fit(shape, moved)
        assert np.allclose(m, r, atol=1e-12)


def test_generalised_procrustes_is_similarity_invariant(dataset):
    shapes = np.stack([d[1] for d in dataset])
    rng = np.random.default_rng(2)
    moved = np.stack(
        [s @ (rot(rng.uniform(-60, 60)) * rng.uniform(0.5, 2)).T + rng.uniform(-99, 99, 2) for s in shapes]
    )
    tpl = canonical_template().points
    a1, m1 = generalised_procrustes(shapes, tpl)
    a2, m2 = generalised_procrustes(moved, tpl)
    assert np.abs(a1 - a2).max() < 1e-7
    assert np.allclose(m1, a1.mean(axis=0))
    # the mean lives in the template's frame: its best similarity to the template is the identity
    m, t = similarity_fit(m1, tpl)
    assert np.allclose(m, np.eye(2), atol=1e-9) and np.allclose(t, 0, atol=1e-7)
    # every aligned shape is aligned to the mean: no rotation left, same centroid
    for s in a1:
        m, t = similarity_fit(s, m1)
        assert abs(m[1, 0]) < 1e-9 and abs(m[0, 0] - 1) < 0.05
        assert np.allclose(s.mean(axis=0), m1.mean(axis=0), atol=1e-7)


def test_identical_shapes_align_exactly_onto_each_other():
    s = canonical_template().points
    shapes = [s @ (rot(a) * k).T + t for a, k, t in [(0, 1, (0, 0)), (30, 2, (5, 9)), (-70, 0.5, (-40, 3))]]
    aligned, mean = generalised_procrustes(shapes, s)
    assert np.abs(aligned - s).max() < 1e-9 and np.abs(mean - s).max() < 1e-9


# -------------------------------------------------------------- fitting model


def test_level_sizes_and_reference_frame(model98):
    t = canonical_template()
    fine, coarse = model98.levels
    assert (fine.image_scale, coarse.image_scale) == (1.0, 0.5)
    assert 8000 <= fine.n_pixels <= 12000
    assert 0.2 < coarse.n_pixels / fine.n_pixels < 0.3
    assert fine.blur_sigma == 0.0 and coarse.blur_sigma > 0
    for lv in model98.levels:
        h, w = lv.frame_shape
        assert lv.s0.min() >= 2.5 and lv.s0[:, 0].max() <= w - 3 and lv.s0[:, 1].max() <= h - 3
        r = rasterize(lv.s0, t.triangles, lv.frame_shape)
        np.testing.assert_array_equal(r.pixel_index, lv.pixel_index)
        np.testing.assert_array_equal(r.tri, lv.pixel_tri)
        np.testing.assert_allclose(r.bary, lv.pixel_bary)
        assert lv.pixel_index.dtype == np.int64 and lv.pixel_tri.dtype == np.int32
    # the coarse frame is the fine one at half size
    m, _ = similarity_fit(fine.s0, coarse.s0)
    assert np.allclose(m, 0.5 * np.eye(2), atol=1e-9)


@pytest.mark.parametrize("which", ["model98", "model100"])
def test_bases_are_orthonormal(which, request):
    model = request.getfixturevalue(which)
    for lv in model.levels:
        for b in (lv.basis, lv.A):
            np.testing.assert_allclose(b.T @ b, np.eye(b.shape[1]), atol=1e-6)
        assert lv.basis.shape[0] == 136 and lv.n_shape == lv.shape_sd.shape[0] > 0
        assert lv.A.shape == (lv.n_pixels, lv.app_sd.shape[0])
    for c, cm in model.components.items():
        for b in (cm.shape_basis, cm.texture_basis.astype(np.float64)):  # eigentextures: float32
            np.testing.assert_allclose(b.T @ b, np.eye(b.shape[1]), atol=1e-6)
        assert cm.shape_basis.shape[0] == 2 * len(COMPONENTS[c])
        assert cm.texture_basis.shape[0] == 3 * cm.pixel_index.shape[0]


def test_similarity_columns_span_exactly_the_similarities_of_s0(model98):
    rng = np.random.default_rng(3)
    for lv in model98.levels:
        q = lv.basis[:, :4]
        np.testing.assert_allclose(q, similarity_basis(lv.s0), atol=1e-12)
        # any similarity of s0, minus s0, lies in the span of the 4 columns ...
        for _ in range(10):
            moved = lv.s0 @ (rot(rng.uniform(-40, 40)) * rng.uniform(0.7, 1.4)).T + rng.uniform(-20, 20, 2)
            d = (moved - lv.s0).ravel()
            assert np.linalg.norm(d - q @ (q.T @ d)) < 1e-9 * max(1.0, np.linalg.norm(d))
        # ... and the span is no larger: each column is a combination of s0, rot90(s0), x, y
        c = lv.s0.ravel()
        r90 = np.stack([-lv.s0[:, 1], lv.s0[:, 0]], axis=1).ravel()
        g = np.stack([c, r90, np.tile([1.0, 0], 68), np.tile([0, 1.0], 68)], axis=1)
        coef, *_ = np.linalg.lstsq(g, q, rcond=None)
        np.testing.assert_allclose(g @ coef, q, atol=1e-9)
        # the eigenshapes carry no similarity
        np.testing.assert_allclose(q.T @ lv.basis[:, 4:], 0, atol=1e-9)


def _level_shapes(model, lv):
    m, t = level_map(model, lv)
    return model.training_shapes @ m.T + t  # (N, 68, 2) in the level frame


def test_training_shapes_reconstruct_at_full_variance(model100):
    n = model100.training_shapes.shape[0]
    for lv in model100.levels:
        x = _level_shapes(model100, lv).reshape(n, -1)
        c = (x - lv.s0.ravel()) @ lv.basis
        recon = lv.s0.ravel() + c @ lv.basis.T
        assert np.abs(recon - x).max() < 1e-6
        assert lv.n_shape <= n - 1
        np.testing.assert_allclose(lv.shape_sd, c[:, 4:].std(axis=0, ddof=1), rtol=1e-9)
        assert lv.shape_variance_kept == pytest.approx(1.0)


def test_training_shapes_reconstruct_at_98_percent(model98):
    n = model98.training_shapes.shape[0]
    for lv in model98.levels:
        x = _level_shapes(model98, lv).reshape(n, -1) - lv.s0.ravel()
        q = lv.basis[:, :4]
        free = x - (x @ q) @ q.T  # the variance the eigenshapes model
        resid = x - (x @ lv.basis) @ lv.basis.T
        frac = (resid**2).sum() / (free**2).sum()
        assert frac <= 0.02 + 1e-9
        assert 1 - frac == pytest.approx(lv.shape_variance_kept, abs=1e-9)
        assert 0.98 <= lv.shape_variance_kept < 1.0
        # the params' spread: within a few sd, as the fitter's +-3 sigma test assumes
        c = x @ lv.basis[:, 4:]
        np.testing.assert_allclose(lv.shape_sd, c.std(axis=0, ddof=1), rtol=1e-9)


def _grey_textures(dataset, lv):
    t = canonical_template()
    r = rasterize(lv.s0, t.triangles, lv.frame_shape)
    return np.stack(
        [
            sample(
                level_image(to_grey(img), lv.image_scale, lv.blur_sigma), to_level(pts, lv.image_scale), t.triangles, r
            )
            for img, pts in dataset
        ]
    )


def test_appearance_reconstructs(dataset, model100, model98):
    for lv100, lv98 in zip(model100.levels, model98.levels, strict=True):
        tex = _grey_textures(dataset, lv100)
        np.testing.assert_allclose(lv100.A0, tex.mean(axis=0), atol=1e-9)
        assert 20 < lv100.A0.mean() < 235  # grey levels 0..255, not normalised away
        d = tex - lv100.A0
        lam = d @ lv100.A
        assert np.abs(lam @ lv100.A.T - d).max() < 1e-4  # A in float32 (grey levels 0..255)
        np.testing.assert_allclose(lv100.app_sd, lam.std(axis=0, ddof=1), rtol=1e-6)  # sd of the float64 A
        d98 = tex - lv98.A0
        resid = d98 - (d98 @ lv98.A) @ lv98.A.T
        assert (resid**2).sum() / (d98**2).sum() <= 0.02 + 1e-9


def test_component_shapes_reconstruct(model100, model98):
    n = model100.training_shapes.shape[0]
    for c in COMPONENT_NAMES:
        idx = np.array(COMPONENTS[c])
        for model, tol in ((model100, None), (model98, 0.02)):
            cm = model.components[c]
            np.testing.assert_array_equal(cm.indices, idx)
            x = model.training_shapes[:, idx].reshape(n, -1)
            np.testing.assert_allclose(cm.mean_shape.ravel(), x.mean(axis=0), atol=1e-9)
            d = x - cm.mean_shape.ravel()
            p = d @ cm.shape_basis
            resid = d - p @ cm.shape_basis.T
            if tol is None:
                assert np.abs(resid).max() < 1e-6
            else:
                assert (resid**2).sum() / (d**2).sum() <= tol + 1e-9
            np.testing.assert_allclose(cm.shape_sd, p.std(axis=0, ddof=1), rtol=1e-9)


def test_component_textures_reconstruct(dataset, model100, model98):
    t = canonical_template()
    for c in COMPONENT_NAMES:
        tris = component_triangles(t, c)
        r = rasterize(t.points, tris, t.grid_shape)
        cm = model100.components[c]
        np.testing.assert_array_equal(r.pixel_index, cm.pixel_index)
        tex = np.stack([sample(img, pts, tris, r) for img, pts in dataset])  # (N, Pc, 3) RGB
        np.testing.assert_allclose(cm.mean_texture, tex.mean(axis=0), atol=1e-9)
        d = (tex - cm.mean_texture).reshape(len(dataset), -1)
        lam = d @ cm.texture_basis
        assert np.abs(lam @ cm.texture_basis.T - d).max() < 0.15  # int16 eigentextures (measured 0.08 grey level)
        cm98 = model98.components[c]
        resid = d - (d @ cm98.texture_basis) @ cm98.texture_basis.T
        assert (resid**2).sum() / (d**2).sum() <= 0.02 + 1e-9


def test_face_texture_excludes_the_holes(model98):
    t = canonical_template()
    face = set(model98.components["face"].pixel_index.tolist())
    for h, tris in t.hole_triangles.items():
        # pixel centres strictly inside a hole (shrunk polygon) are not bare-face pixels
        centre = t.points[list({int(i) for i in tris.ravel()})].mean(axis=0)
        shrunk = centre + 0.6 * (t.points - centre)
        inner = rasterize(shrunk, tris, t.grid_shape).pixel_index
        assert len(inner) > 0 and not face & set(inner.tolist()), h
    assert model98.components["face"].pixel_index.shape[0] > model98.components["mouth"].pixel_index.shape[0]


def test_mode_caps_and_levels(dataset):
    imgs, shapes = [d[0] for d in dataset[:6]], [d[1] for d in dataset[:6]]
    cfg = TrainingConfig(
        variance=1.0, max_shape_modes=2, max_appearance_modes=1, max_texture_modes=1, n_levels=3, target_pixels=4000
    )
    m = train(imgs, shapes, cfg, progress=False)
    assert [lv.image_scale for lv in m.levels] == [1.0, 0.5, 0.25]
    assert all(lv.n_shape == 2 and lv.A.shape[1] == 1 for lv in m.levels)
    assert 3000 < m.levels[0].n_pixels < 5000
    assert all(cm.texture_basis.shape[1] == 1 for cm in m.components.values())
    # with no cap, the modes are capped by the number of images - 1
    m = train(imgs, shapes, TrainingConfig(variance=1.0, texture_variance=1.0, n_levels=1), progress=False)
    assert len(m.levels) == 1 and m.levels[0].n_shape <= 5 and m.levels[0].A.shape[1] == 5
    assert all(cm.texture_basis.shape[1] == 5 for cm in m.components.values())


def test_training_shows_progress(dataset, capsys):
    # stderr is captured (not a terminal): the progress module's plain lines, ending with every step done
    m = train([d[0] for d in dataset], [d[1] for d in dataset], TrainingConfig(), name_hint="x", progress=True)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    steps = 1 + 16 * TrainingConfig().n_levels + 16 + 5 + 1  # alignment, levels, textures, components, done
    assert last.startswith(f"training: {steps}/{steps} steps")
    assert m.settings["n_images"] == 16 and m.settings["config"]["variance"] == 0.98


@pytest.mark.parametrize(
    "cfg, msg",
    [
        (TrainingConfig(variance=0.0), "variance"),
        (TrainingConfig(variance=1.5), "variance"),
        (TrainingConfig(n_levels=0), "n_levels"),
        (TrainingConfig(target_pixels=10), "target_pixels"),
        (TrainingConfig(max_shape_modes=-1), "max_shape_modes"),
    ],
)
def test_bad_config(dataset, cfg, msg):
    with pytest.raises(TrainingError, match=msg):
        train([d[0] for d in dataset[:3]], [d[1] for d in dataset[:3]], cfg, progress=False)


def test_train_rejects_bad_arrays(dataset):
    imgs, shapes = [d[0] for d in dataset[:3]], [d[1] for d in dataset[:3]]
    with pytest.raises(TrainingError, match="at least 3"):
        train(imgs[:2], shapes[:2], progress=False)
    with pytest.raises(TrainingError, match="68, 2"):
        train(imgs, [shapes[0], shapes[1], shapes[2][:60]], progress=False)
    with pytest.raises(TrainingError, match="degenerate"):
        train(imgs, [shapes[0], shapes[1], np.full((68, 2), 5.0)], progress=False)


# ----------------------------------------------------------------- file format


def _arrays(model: Model) -> dict:
    from pyengine.aam.model import _model_arrays

    return _model_arrays(model)


def test_save_load_round_trip_is_exact(model98, model_file):
    m = load_model(model_file)
    a, b = _arrays(model98), _arrays(m)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k
    assert m.name == "alice" == model98.name
    assert m.settings == json.loads(json.dumps(model98.settings))
    assert m.detector == {"box_to_shape": [[1.0, 0.0, 0.5], [0.0, 1.0, 0.25]], "n": 16}
    for la, lb in zip(model98.levels, m.levels, strict=True):
        assert la.frame_shape == lb.frame_shape and isinstance(lb.frame_shape, tuple)
        assert (la.image_scale, la.blur_sigma) == (lb.image_scale, lb.blur_sigma)
        assert (la.shape_variance_kept, la.appearance_variance_kept) == (
            lb.shape_variance_kept,
            lb.appearance_variance_kept,
        )
        np.testing.assert_array_equal(la.basis, lb.basis)
    assert list(m.components) == list(COMPONENT_NAMES)
    for c in COMPONENT_NAMES:
        ca, cb = model98.components[c], m.components[c]
        assert cb.name == c and ca.texture_variance_kept == cb.texture_variance_kept
        np.testing.assert_array_equal(ca.texture_basis, cb.texture_basis)
    # a second save of the loaded model gives the same arrays and header facts
    assert describe(m) == describe(model98).replace("absent", "present")


def test_model_file_is_a_plain_npz_without_pickles(model_file):
    with np.load(model_file, allow_pickle=False) as z:
        header = json.loads(z["header"].tobytes().decode("utf-8"))
        assert header["format"] == "pyengine-aam" and header["format_version"] == FORMAT_VERSION
        assert header["markup"] == "ibug68"
        assert list(header["components"]) == list(COMPONENT_NAMES)
        assert header["components"]["mouth"]["indices"] == list(range(48, 68))
        assert header["settings"]["config"]["variance"] == 0.98
        for name, info in header["arrays"].items():
            a = z[name]
            assert a.dtype.str == info["dtype"] and list(a.shape) == info["shape"]
            assert a.dtype != object
    assert not [p for p in os.listdir(os.path.dirname(model_file)) if p.endswith(".tmp")]


def _rewrite(src, dst, edit_header=None, edit_arrays=None, drop=(), update_table=True):
    """Copy a model file, editing its header dict and/or arrays; re-signs the
    array table for edited arrays unless ``update_table`` is False."""
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays.pop("header").tobytes().decode("utf-8"))
    if edit_arrays:
        edit_arrays(arrays)
        if update_table:
            import hashlib

            for k, a in arrays.items():
                header["arrays"][k] = {
                    "dtype": a.dtype.str,
                    "shape": list(a.shape),
                    "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest(),
                }
    if edit_header:
        edit_header(header)
    for k in drop:
        if k != "header":
            arrays.pop(k)
    if "header" not in drop:
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    with open(dst, "wb") as f:
        np.savez(f, **arrays)
    return dst


def _set(d, key, value):
    d[key] = value


def _expect(path, *fragments):
    with pytest.raises(ModelFileError) as ei:
        load_model(path)
    text = str(ei.value)
    assert text.startswith(os.fspath(path)), text
    for f in fragments:
        assert f in text, text
    assert "\n" not in text
    return text


def test_load_rejects_files_that_are_not_models(tmp_path, model_file):
    p = tmp_path / "x.npz"
    p.write_text("hello, I am not a model\n")
    _expect(p, "not a zip")
    p.write_bytes(b"")
    _expect(p, "empty")
    data = model_file.read_bytes()
    for cut in (10, len(data) // 3, len(data) - 30):
        p.write_bytes(data[:cut])
        _expect(p)
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("readme.txt", "hi")
    _expect(p, "no 'header'")
    with pytest.raises(InputFileError, match="no such"):
        load_model(tmp_path / "missing.npz")
    with pytest.raises(InputFileError, match="directory"):
        load_model(tmp_path)


def test_load_rejects_bad_headers(tmp_path, model_file):
    p = tmp_path / "m.npz"
    _rewrite(model_file, p, drop=["header"])
    _expect(p, "no 'header'")
    with np.load(model_file, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["header"] = np.frombuffer(b'{"format": "pyengine-aam", ', dtype=np.uint8)
    with open(p, "wb") as f:
        np.savez(f, **arrays)
    _expect(p, "not valid JSON")
    arrays["header"] = np.frombuffer(b"[1, 2]", dtype=np.uint8)
    with open(p, "wb") as f:
        np.savez(f, **arrays)
    _expect(p, "not a JSON object")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "format", "menpo"))
    _expect(p, "format 'menpo'")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "format_version", FORMAT_VERSION + 1))
    _expect(p, "newer", "upgrade")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "format_version", FORMAT_VERSION - 1))
    _expect(p, f"format version {FORMAT_VERSION - 1} is an older version", "retrain")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "format_version", 0))
    _expect(p, "unsupported format version 0")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "format_version", "1"))
    _expect(p, "format_version")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "markup", "lfpw29"))
    _expect(p, "markup")
    _rewrite(model_file, p, edit_header=lambda h: h["levels"][0].pop("frame_shape"))
    _expect(p, "malformed header", "frame_shape")
    _rewrite(model_file, p, edit_header=lambda h: _set(h["levels"][1], "image_scale", "half"))
    _expect(p, "image_scale")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "template_sha256", "0" * 64))
    _expect(p, "template")
    _rewrite(model_file, p, edit_header=lambda h: _set(h, "detector", [1, 2]))
    _expect(p, "detector")


def test_load_rejects_bad_arrays(tmp_path, model_file):
    p = tmp_path / "m.npz"
    _rewrite(model_file, p, drop=["level0.A0"])
    _expect(p, "'level0.A0' is missing")
    _rewrite(model_file, p, edit_header=lambda h: h["arrays"].pop("component.nose.shape_basis"))
    _expect(p, "'component.nose.shape_basis' is missing")

    def tamper(a):
        a["component.mouth.mean_texture"] = a["component.mouth.mean_texture"].copy()
        a["component.mouth.mean_texture"][7, 1] += 1e-3  # (float32 in the file)

    _rewrite(model_file, p, edit_arrays=tamper, update_table=False)
    _expect(p, "checksum mismatch", "component.mouth.mean_texture")

    def as_f8(a):
        a["level0.A0"] = a["level0.A0"].astype(np.float64)

    _rewrite(model_file, p, edit_arrays=as_f8, update_table=False)
    _expect(p, "'level0.A0' has dtype <f8, expected <f4")
    _rewrite(model_file, p, edit_arrays=as_f8)
    _expect(p, "header dtype '<f8'")

    def as_f4_basis(a):  # the eigentextures are int16 in the file
        a["component.nose.texture_basis"] = a["component.nose.texture_basis"].astype(np.float32)

    _rewrite(model_file, p, edit_arrays=as_f4_basis)
    _expect(p, "'component.nose.texture_basis'", "expected <i2")

    def bad_quantum(a):
        a["component.nose.texture_quantum"] = -a["component.nose.texture_quantum"]

    _rewrite(model_file, p, edit_arrays=bad_quantum)
    _expect(p, "component nose", "texture_quantum out of range")

    def short_basis(a):
        a["level1.basis"] = a["level1.basis"][:134].copy()

    _rewrite(model_file, p, edit_arrays=short_basis, update_table=False)
    _expect(p, "'level1.basis' has shape")
    _rewrite(model_file, p, edit_arrays=short_basis)
    _expect(p, "134 rows, expected 136")

    def nan(a):
        a["level0.A"] = a["level0.A"].copy()
        a["level0.A"][3, 0] = np.nan

    _rewrite(model_file, p, edit_arrays=nan)
    _expect(p, "non-finite", "level0.A")

    def out_of_range(a):
        a["level0.pixel_index"] = a["level0.pixel_index"].copy()
        a["level0.pixel_index"][-1] = 10**9

    _rewrite(model_file, p, edit_arrays=out_of_range)
    _expect(p, "pixel_index out of range")

    def bad_tri(a):
        a["level1.pixel_tri"] = a["level1.pixel_tri"].copy()
        a["level1.pixel_tri"][0] = 999

    _rewrite(model_file, p, edit_arrays=bad_tri)
    _expect(p, "pixel_tri out of range")

    def texture_rows(a):
        a["component.face.mean_texture"] = a["component.face.mean_texture"][:-1].copy()

    _rewrite(model_file, p, edit_arrays=texture_rows)
    _expect(p, "component face", "mean_texture does not match")

    def sd_len(a):
        a["component.left_eye.texture_sd"] = a["component.left_eye.texture_sd"][:-1].copy()

    _rewrite(model_file, p, edit_arrays=sd_len)
    _expect(p, "texture_sd does not match")

    def indices(a):
        a["component.nose.indices"] = a["component.nose.indices"] + 1

    _rewrite(model_file, p, edit_arrays=indices)
    _expect(p, "landmark indices")

    def obj(a):
        a["mean_shape"] = np.array([{"x": 1}], dtype=object)

    with np.load(model_file, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    obj(arrays)
    with open(p, "wb") as f:
        np.savez(f, **arrays)  # numpy pickles object arrays: the loader must refuse them
    _expect(p, "mean_shape")


def test_save_is_atomic(tmp_path, model98):
    p = tmp_path / "m.npz"
    p.write_bytes(b"old")
    model98.detector = {"bad": object()}
    try:
        with pytest.raises(ValueError):
            save_model(model98, p)
    finally:
        model98.detector = None
    assert p.read_bytes() == b"old" and sorted(os.listdir(tmp_path)) == ["m.npz"]
    save_model(model98, p)  # no .npz suffix added, no temp left behind
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]
    save_model(model98, tmp_path / "model.aam")
    assert load_model(tmp_path / "model.aam").name == "alice"


def test_describe(model98):
    text = describe(model98)
    assert "alice" in text and "training images: 16" in text and "detector calibration: absent" in text
    for c in COMPONENT_NAMES:
        assert c in text
    lv = model98.levels[0]
    h, w = lv.frame_shape
    assert f"frame {w}x{h}, {lv.n_pixels} pixels, {lv.n_shape} shape modes" in text
    d = json.loads(describe(model98, as_json=True))
    assert d["name"] == "alice" and d["training_images"] == 16 and d["detector_calibration"] is False
    assert list(d["components"]) == list(COMPONENT_NAMES)
    assert d["components"]["mouth"]["landmarks"] == 20
    assert d["levels"][1]["pixels"] == model98.levels[1].n_pixels
    assert d["levels"][0]["shape_variance_kept"] >= 0.98


# ------------------------------------------------------------- training sets


def write_set(directory, data, fmt="png", landmarks="pts"):
    os.makedirs(directory, exist_ok=True)
    for i, (img, pts) in enumerate(data):
        ok = cv2.imwrite(os.path.join(directory, f"img{i:02d}.{fmt}"), img[:, :, ::-1])
        assert ok
        if landmarks == "pts":
            write_pts(os.path.join(directory, f"img{i:02d}.pts"), pts)
        else:
            with open(os.path.join(directory, f"img{i:02d}.ljson"), "w") as f:
                json.dump({"landmarks": {"points": pts[:, ::-1].tolist()}}, f)
    return directory


@pytest.fixture(scope="module")
def small_set():
    return make_set(4, seed=5, size=(120, 160))


def test_load_training_set(tmp_path, small_set):
    d = write_set(tmp_path / "s", small_set[:2], "png")
    write_set(tmp_path / "s2", small_set[2:], "ppm", landmarks="ljson")
    for f in os.listdir(tmp_path / "s2"):
        os.rename(tmp_path / "s2" / f, d / f.replace("img0", "zz0"))
    (d / "notes.txt").write_text("ignored")
    (d / "._img00.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")  # hidden: ignored
    images, shapes, names = load_training_set(d)
    assert names == ["img00", "img01", "zz00", "zz01"]
    for (img, pts), im, sh in zip(small_set, images, shapes, strict=True):
        assert im.dtype == np.uint8 and im.shape == (120, 160, 3)
        np.testing.assert_array_equal(im, img)  # lossless formats, RGB order restored
        np.testing.assert_allclose(sh, pts, atol=1e-5)


@pytest.mark.parametrize("case", ["missing", "file", "few", "no_pts", "no_image", "count", "corrupt", "outside"])
def test_load_training_set_errors(tmp_path, small_set, case):
    d = write_set(tmp_path / "set", small_set[:3])
    if case == "missing":
        with pytest.raises(InputFileError, match="no such training directory") as ei:
            load_training_set(tmp_path / "nope")
        assert "nope" in str(ei.value)
        return
    if case == "file":
        with pytest.raises(InputFileError, match="not a directory"):
            load_training_set(d / "img00.png")
        return
    if case == "few":
        os.remove(d / "img02.png")
        os.remove(d / "img02.pts")
        exc, target, msg = TrainingError, d, "at least 3"
    elif case == "no_pts":
        os.remove(d / "img01.pts")
        exc, target, msg = TrainingError, d / "img01.png", "no landmark file"
    elif case == "no_image":
        os.remove(d / "img01.png")
        exc, target, msg = TrainingError, d / "img01.pts", "no image"
    elif case == "count":
        write_pts(d / "img02.pts", small_set[2][1][:67])
        exc, target, msg = LandmarkFileError, d / "img02.pts", "expected 68 points"
    elif case == "corrupt":
        (d / "img01.png").write_bytes((d / "img01.png").read_bytes()[:40])
        exc, target, msg = InputFileError, d / "img01.png", "not a readable image"
    else:
        pts = small_set[0][1].copy()
        pts[8, 1] = 130.0  # chin below the 120-row image
        write_pts(d / "img00.pts", pts)
        exc, target, msg = TrainingError, d / "img00.pts", "outside the 160x120 image"
    with pytest.raises(exc, match=msg) as ei:
        load_training_set(d)
    assert str(ei.value).startswith(os.fspath(target))


# ----------------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def train_dir(tmp_path_factory):
    return write_set(tmp_path_factory.mktemp("cli") / "carol", make_set(6, seed=7), "png")


def test_cli_train_and_inspect(train_dir, tmp_path, capsys):
    from pyengine.tools.cli import main

    out = tmp_path / "carol.npz"
    assert main(["train", os.fspath(train_dir), "-o", os.fspath(out), "--quiet"]) == 0
    m = load_model(out)
    assert m.name == "carol" and m.settings["image_names"] == [f"img{i:02d}" for i in range(6)]
    capsys.readouterr()
    assert main(["inspect", os.fspath(out)]) == 0
    text = capsys.readouterr().out
    assert "components: 5" in text
    assert sum(1 for line in text.splitlines() if line.split() and line.split()[0] in COMPONENT_NAMES) == 5
    assert main(["inspect", os.fspath(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert sorted(d["components"]) == sorted(COMPONENT_NAMES) and d["training_images"] == 6
    # options reach the trainer
    out2 = tmp_path / "capped.npz"
    args = ["--shape-modes", "1", "--levels", "3", "--pixels", "6000", "--quiet"]
    assert main(["train", os.fspath(train_dir), "-o", os.fspath(out2), *args]) == 0
    m2 = load_model(out2)
    assert len(m2.levels) == 3 and all(lv.n_shape == 1 for lv in m2.levels)
    assert 5000 < m2.levels[0].n_pixels < 7000


def test_cli_errors_are_one_line(tmp_path, capsys):
    from pyengine.tools.cli import main

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 definitely not a model")
    assert main(["inspect", os.fspath(bad)]) == ModelFileError.exit_code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and os.fspath(bad) in err
    assert (
        main(["train", os.fspath(tmp_path / "none"), "-o", os.fspath(tmp_path / "o.npz")]) == InputFileError.exit_code
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such training directory" in err
    assert not (tmp_path / "o.npz").exists()


def test_cli_bad_variance(train_dir, tmp_path, capsys):
    from pyengine.tools.cli import main

    rc = main(["train", os.fspath(train_dir), "-o", os.fspath(tmp_path / "o.npz"), "--variance", "1.5", "--quiet"])
    assert rc == TrainingError.exit_code
    assert "variance must be in (0, 1]" in capsys.readouterr().err


def test_train_on_synth_training_set(tmp_path):
    """The procedural renderer's training images (smaller frames, fewer images: fast)."""
    pairs = synth.training_set("bob", 6, 0, size=(240, 320))
    m = train([p[0] for p in pairs], [p[1] for p in pairs], TrainingConfig(), name_hint="bob", progress=False)
    assert list(m.components) == list(COMPONENT_NAMES) and 8000 <= m.levels[0].n_pixels <= 12000
    for lv in m.levels:
        assert 1 <= lv.n_shape <= 5 and 1 <= lv.A.shape[1] <= 5 and lv.shape_variance_kept >= 0.98
        np.testing.assert_allclose(lv.basis.T @ lv.basis, np.eye(lv.basis.shape[1]), atol=1e-6)
    save_model(m, tmp_path / "bob.npz")
    assert describe(load_model(tmp_path / "bob.npz")) == describe(m)


def test_eigentextures_in_the_file_are_int16_steps_of_a_grey_level_fraction(model98, model_file):
    """Format 3 (issue 14): each eigentexture column is int16 in steps of its texture_quantum,
    TEXTURE_STEP grey levels at one standard deviation of the mode (finer where the column's
    peak needs it), and the eigentextures in memory lie within the quantisation of the PCA basis."""
    from pyengine.aam.model import TEXTURE_STEP, dequantise_texture, quantise_texture, texture_quantum

    with np.load(model_file, allow_pickle=False) as z:
        q = z["component.face.texture_basis"]
        tq = z["component.face.texture_quantum"]
    cm = model98.components["face"]
    assert q.dtype == np.int16 and q.shape == cm.texture_basis.shape
    assert np.all(tq <= TEXTURE_STEP / cm.texture_sd + 1e-18)  # never coarser than the grey-level step
    np.testing.assert_array_equal(tq, cm.texture_quantum)
    np.testing.assert_array_equal(cm.texture_int16, q)
    np.testing.assert_array_equal(dequantise_texture(q, tq), cm.texture_basis)  # file -> memory
    # an exactly orthonormal basis, quantised and restored, moves by about the quantisation only
    rng = np.random.default_rng(5)
    exact, _ = np.linalg.qr(rng.normal(size=(3000, 4)))
    sd = np.array([400.0, 100.0, 30.0, 5.0])
    tq2 = texture_quantum(exact, sd)
    back = dequantise_texture(quantise_texture(exact, tq2), tq2).astype(np.float64)
    np.testing.assert_allclose(back.T @ back, np.eye(4), atol=1e-6)
    moved = np.abs(back - exact).max(axis=0)
    assert np.all(moved <= 2 * tq2)  # the polar correction is of the quantisation's size
    assert np.all(np.abs(back - exact).max(axis=0) * sd <= TEXTURE_STEP)  # ≤ TEXTURE_STEP grey levels a sd
