"""Fuzzing the file readers: model files (load_model) and landmark files
(read_pts / read_ljson). Whatever the bytes, only the user-facing errors come
out (ModelFileError / LandmarkFileError / InputFileError), never another
exception, and nothing is executed. Fixed seeds, a few hundred cases each."""

from __future__ import annotations

import json
import zipfile

import cv2
import numpy as np
import pytest

from pyengine.aam.landmarks import canonical_template, read_ljson, read_pts, write_pts
from pyengine.aam.model import Model, TrainingConfig, load_model, save_model, train
from pyengine.aam.warp import warp_to_frame
from pyengine.errors import InputFileError, LandmarkFileError, ModelFileError
from pyengine.tools import synth

ALLOWED_MODEL = (ModelFileError, InputFileError)
ALLOWED_LANDMARK = (LandmarkFileError, InputFileError)


@pytest.fixture(scope="module")
def model_bytes(tmp_path_factory):
    """A small but complete model file (few modes: fast to load many times)."""
    rng = np.random.default_rng(11)
    t = canonical_template()
    tex = cv2.GaussianBlur(rng.uniform(0, 255, t.grid_shape + (3,)), (0, 0), 3)
    images, shapes = [], []
    for i in range(4):
        f = synth.face_shape(synth.Geometry(), synth.Expression(mouth_open=0.2 * i, smile=0.3 * (i % 2)))
        pts = synth.similarity(f, 45 + 3 * i, 4.0 * i - 6, 100 + 2 * i, 90 - i)
        img, mask = warp_to_frame(tex, t.points, pts, t.triangles, (200, 200))
        img = np.where(mask[..., None], img, 40.0 * (i + 1))
        images.append(np.clip(img, 0, 255).astype(np.uint8))
        shapes.append(pts)
    cfg = TrainingConfig(max_texture_modes=0, max_appearance_modes=2, target_pixels=1200)
    m = train(images, shapes, cfg, name_hint="fuzz", progress=False)
    m.detector = {"scale": 1.25, "offset": [0.5, -2.0]}
    path = tmp_path_factory.mktemp("fuzz") / "fuzz.npz"
    save_model(m, path)
    return path.read_bytes()


def _load(tmp_path, data: bytes, name="case.npz"):
    p = tmp_path / name
    p.write_bytes(data)
    try:
        m = load_model(p)
    except ALLOWED_MODEL as e:
        msg = str(e)
        assert msg.startswith(str(p)) and "\n" not in msg, msg
        return None
    assert isinstance(m, Model)
    return m


def test_valid_file_loads(tmp_path, model_bytes):
    m = _load(tmp_path, model_bytes)
    assert m is not None and m.name == "fuzz" and len(m.components) == 5


def test_random_bytes(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(60):
        n = int(rng.integers(0, 4000))
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if i % 3 == 0:
            data = b"PK\x03\x04" + data  # looks like a zip at first sight
        elif i % 3 == 1:
            data = b"\x93NUMPY" + data  # looks like a .npy
        assert _load(tmp_path, data) is None


def test_truncations(tmp_path, model_bytes):
    n = len(model_bytes)
    rng = np.random.default_rng(1)
    cuts = sorted(set(np.linspace(0, n - 1, 60).astype(int).tolist() + rng.integers(n - 3000, n, 40).tolist()))
    for cut in cuts:
        assert _load(tmp_path, model_bytes[:cut]) is None, cut


def test_byte_mutations(tmp_path, model_bytes):
    rng = np.random.default_rng(2)
    n = len(model_bytes)
    # the zip directory and the small members (header first) sit at known places: hit them often
    hot = [(0, 2000), (n - 6000, n)]
    for i in range(200):
        data = bytearray(model_bytes)
        for _ in range(int(rng.integers(1, 6))):
            if i % 2:
                lo, hi = hot[int(rng.integers(0, 2))]
                k = int(rng.integers(max(lo, 0), hi))
            else:
                k = int(rng.integers(0, n))
            data[k] = int(rng.integers(0, 256))
        m = _load(tmp_path, bytes(data))
        if m is not None:  # a harmless byte (a timestamp, padding): the model must be intact
            assert m.name == "fuzz" and len(m.levels) == 2


def _members(model_bytes):
    import io

    with np.load(io.BytesIO(model_bytes), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(arrays.pop("header").tobytes().decode()), arrays


def _write(header_bytes: bytes, arrays) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, header=np.frombuffer(header_bytes, dtype=np.uint8), **arrays)
    return buf.getvalue()


def test_header_text_mutations(tmp_path, model_bytes):
    """Mutate the JSON header text inside an otherwise valid archive."""
    header, arrays = _members(model_bytes)
    text = json.dumps(header).encode()
    rng = np.random.default_rng(3)
    alphabet = b'{}[]",:0123456789.-eE truefalsnul\\\x00\xff'
    for _ in range(120):
        t = bytearray(text)
        for _ in range(int(rng.integers(1, 4))):
            k = int(rng.integers(0, len(t)))
            op = int(rng.integers(0, 3))
            c = alphabet[int(rng.integers(0, len(alphabet)))]
            if op == 0:
                t[k] = c
            elif op == 1:
                del t[k]
            else:
                t.insert(k, c)
        _load(tmp_path, _write(bytes(t), arrays))


def _paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:3]):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def test_header_value_mutations(tmp_path, model_bytes):
    """Replace header values with values of every wrong type."""
    header, arrays = _members(model_bytes)
    paths = [p for p in _paths(header) if "settings" not in p[:1]]
    rng = np.random.default_rng(4)
    weird = [None, True, -1, 0, 2**70, 1e308, -0.5, float("nan"), "", "x" * 5, [], [1, 2], {}, {"a": 1}]
    for _ in range(150):
        h = json.loads(json.dumps(header))
        path = paths[int(rng.integers(0, len(paths)))]
        d = h
        for k in path[:-1]:
            d = d[k]
        if rng.random() < 0.15 and isinstance(d, dict):
            d.pop(path[-1])
        else:
            d[path[-1]] = weird[int(rng.integers(0, len(weird)))]
        _load(tmp_path, _write(json.dumps(h).encode(), arrays))


def test_member_swaps_and_pickles(tmp_path, model_bytes):
    """Arrays swapped, replaced by pickled objects, or renamed."""
    import io

    header, arrays = _members(model_bytes)
    names = sorted(arrays)
    rng = np.random.default_rng(5)
    text = json.dumps(header).encode()
    for _ in range(40):
        a = dict(arrays)
        i, j = rng.choice(len(names), 2, replace=False)
        x, y = a[names[i]], a[names[j]]
        if x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes():
            continue  # e.g. two empty sd vectors: swapping changes nothing
        a[names[i]], a[names[j]] = y, x
        assert _load(tmp_path, _write(text, a)) is None
    for k in names[:: max(1, len(names) // 10)]:
        a = dict(arrays)
        a[k] = np.array([print], dtype=object)  # would need pickle to load
        assert _load(tmp_path, _write(text, a)) is None
    # a stray member and an extra (unlisted) array are ignored; a valid model still loads
    buf = io.BytesIO(_write(text, dict(arrays, extra=np.zeros(3))))
    with zipfile.ZipFile(buf, "a") as zf:
        zf.writestr("README", "extra")
    assert _load(tmp_path, buf.getvalue()) is not None


# ------------------------------------------------------------------ landmarks


@pytest.fixture(scope="module")
def pts_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("pts") / "a.pts"
    write_pts(p, synth.similarity(synth.face_shape(), 80, 5, 200, 150))
    return p.read_bytes()


def _read_pts(tmp_path, data: bytes, ext=".pts"):
    p = tmp_path / f"case{ext}"
    p.write_bytes(data)
    try:
        pts = read_pts(p) if ext == ".pts" else read_ljson(p)
    except ALLOWED_LANDMARK as e:
        assert str(e).startswith(str(p)) and "\n" not in str(e), str(e)
        return None
    assert pts.shape == (68, 2) and pts.dtype == np.float64 and np.all(np.isfinite(pts))
    return pts


def test_pts_random_bytes_truncations_mutations(tmp_path, pts_bytes):
    rng = np.random.default_rng(6)
    assert _read_pts(tmp_path, pts_bytes) is not None
    for _ in range(60):
        _read_pts(tmp_path, rng.integers(0, 256, int(rng.integers(0, 600)), dtype=np.uint8).tobytes())
    for cut in np.linspace(0, len(pts_bytes) - 2, 60).astype(int):  # keep at least the '}' off
        assert _read_pts(tmp_path, pts_bytes[:cut]) is None
    alphabet = b"0123456789.-+eE{}: \n\t\r\x00\xff\xc3nNaIif_"
    for _ in range(200):
        t = bytearray(pts_bytes)
        for _ in range(int(rng.integers(1, 5))):
            k = int(rng.integers(0, len(t)))
            c = alphabet[int(rng.integers(0, len(alphabet)))]
            op = int(rng.integers(0, 3))
            if op == 0:
                t[k] = c
            elif op == 1:
                del t[k]
            else:
                t.insert(k, c)
        _read_pts(tmp_path, bytes(t))


def test_ljson_mutations(tmp_path, pts_bytes):
    pts = read_pts_from_bytes(tmp_path, pts_bytes)
    text = json.dumps({"landmarks": {"points": pts[:, ::-1].tolist()}}).encode()
    assert _read_pts(tmp_path, text, ".ljson") is not None
    rng = np.random.default_rng(7)
    alphabet = b'{}[]",:0123456789.-eE truefalsnulNaI\x00\xff'
    for _ in range(150):
        t = bytearray(text)
        for _ in range(int(rng.integers(1, 4))):
            k = int(rng.integers(0, len(t)))
            t[k] = alphabet[int(rng.integers(0, len(alphabet)))]
        _read_pts(tmp_path, bytes(t), ".ljson")


def read_pts_from_bytes(tmp_path, data):
    p = tmp_path / "src.pts"
    p.write_bytes(data)
    return read_pts(p)
