"""Frames travel without copies (issue 14): the decoded frame is converted once
to RGBA and the stages draw into a view of that frame's plane; the encoder gets
a frame wrapping the very array (``VideoFrame.from_numpy_buffer``), not a copy
(``from_ndarray``). The output must be what the copying path wrote: the
encoded packets and the decoded frames are compared with a reference that
encodes through ``av.VideoFrame.from_ndarray``, byte for byte.

Also: dlib's detector and predictor are loaded once per process (not once
per thread, not on a stream's first frame) and an Engine loads them when
it is made."""

import threading

import av
import numpy as np
import pytest

from pyengine.aam import identity
from pyengine.video import pipeline
from pyengine.video.io import Reader, Writer, frame_to_rgba, rgba_to_frame

from .videos import write_video

MAN = "tests/data/man_clip.mp4"


def _plane_view(frame: av.VideoFrame) -> np.ndarray:
    p = frame.planes[0]
    return np.frombuffer(p, np.uint8)


def _draw(rgba: np.ndarray, index: int) -> None:
    """What a compositor does: pixels changed in place, differently per frame."""
    h, w = rgba.shape[:2]
    y0, x0 = (7 * index) % max(1, h - 8), (11 * index) % max(1, w - 8)
    rgba[y0 : y0 + 8, x0 : x0 + 8, :3] = (index * 37 % 256, 255 - index % 256, 90)


def _packets(path) -> list[bytes]:
    with av.open(str(path)) as c:
        return [bytes(p) for p in c.demux(video=0) if p.size]


def _decoded(path) -> list[tuple[int, np.ndarray]]:
    with av.open(str(path)) as c:
        return [(f.pts, f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]


def _reference(src, dst, draw=True) -> None:
    """The copying path as it was: a fresh RGBA copy of each frame, drawn into,
    and ``from_ndarray`` (a second copy) for the encoder."""
    r = Reader(src)
    w = Writer(dst, r.info, codec="libx264", preset="ultrafast", interlaced=False)
    for i, f in enumerate(r.frames()):
        rgba = np.array(f.to_ndarray(format="rgba"), order="C", copy=True)
        if draw:
            _draw(rgba, i)
        out = av.VideoFrame.from_ndarray(rgba, format="rgba")
        out.pts, out.time_base = f.pts, f.time_base
        w.write(out)
    w.close()
    r.close()


class _Drawer:
    """A one-step processor drawing in place (as the engine's compositor does)."""

    def __init__(self):
        self.seen: list[np.ndarray] = []

    @property
    def steps(self):
        def draw(rgba, index, state):
            assert rgba.flags.c_contiguous and rgba.flags.writeable
            self.seen.append(rgba)
            _draw(rgba, index)
            return rgba

        return [("draw", draw)]


# ---- the conversions


def test_decoded_frame_is_a_view_of_its_rgba_conversion():
    with av.open(MAN) as c:
        f = next(c.decode(video=0))
    assert f.format.name != "rgba" and f.width * 4 % 64 == 0  # 640 wide: rows unpadded
    a = frame_to_rgba(f)
    assert a.shape == (f.height, f.width, 4) and a.dtype == np.uint8
    assert a.flags.c_contiguous and a.flags.writeable and not a.flags.owndata
    # the array's memory is an RGBA VideoFrame's plane, not a copy of it
    base = a
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    assert isinstance(base, av.video.plane.VideoPlane)
    assert np.shares_memory(a, np.frombuffer(base, np.uint8))
    # and holds what swscale's conversion gives
    np.testing.assert_array_equal(a, f.to_ndarray(format="rgba"))
    assert (a[..., 3] == 255).all()


@pytest.mark.parametrize("size", [(48, 90), (63, 854 // 8 * 8 + 6)])
def test_padded_rows_are_copied_to_contiguous(tmp_path, size):
    # widths whose RGBA rows FFmpeg pads (line_size > 4 W): the compositor needs C-contiguous rows
    path = tmp_path / "padded.mp4"
    write_video(path, n=2, size=(size[0] + size[0] % 2, size[1]), audio=False)
    with av.open(str(path)) as c:
        f = next(c.decode(video=0))
    rgba = f.reformat(format="rgba")
    assert rgba.planes[0].line_size > 4 * f.width
    a = frame_to_rgba(f)
    assert a.flags.c_contiguous and a.flags.writeable
    np.testing.assert_array_equal(a, f.to_ndarray(format="rgba"))


def test_rgba_input_frame_is_copied_not_shared():
    # an RGBA frame is not converted (swscale's no-op): its buffer is the caller's (or a decoder's
    # reference frame) and must not be drawn into
    src = np.random.default_rng(1).integers(0, 256, (32, 48, 4), dtype=np.uint8)
    f = av.VideoFrame.from_ndarray(src, format="rgba")
    a = frame_to_rgba(f)
    assert not np.shares_memory(a, _plane_view(f))
    a[...] = 0
    np.testing.assert_array_equal(f.to_ndarray(), src)


def test_encoder_frame_wraps_the_array():
    rgba = np.zeros((32, 48, 4), np.uint8)
    rgba[..., 3] = 255
    with av.open(MAN) as c:
        like = next(c.decode(video=0))
    out = rgba_to_frame(rgba, like)
    assert np.shares_memory(_plane_view(out), rgba)  # no copy
    assert out.pts == like.pts and out.time_base == like.time_base
    # a new frame's properties, not the decoded frame's (its picture type would force the encoder's)
    assert like.pict_type != av.video.frame.PictureType.NONE
    assert out.pict_type == av.video.frame.PictureType.NONE
    np.testing.assert_array_equal(out.to_ndarray(), rgba)
    # an array whose rows are not packed is copied into one that is
    strided = np.zeros((32, 96, 4), np.uint8)[:, ::2]
    out2 = rgba_to_frame(strided, like)
    assert not np.shares_memory(_plane_view(out2), strided)
    np.testing.assert_array_equal(out2.to_ndarray(), strided)


# ---- the output is what the copying path wrote


@pytest.mark.parametrize(
    "clip",
    ["man", "padded", "odd"],
)
def test_pipeline_output_identical_to_copying_path(tmp_path, clip):
    if clip == "man":
        src = MAN
    else:
        # 854 wide: padded RGBA rows; 99x65 (FFV1 in): odd sizes, written as 4:4:4 (see choose_pix_fmt)
        src = tmp_path / (f"{clip}.mp4" if clip == "padded" else f"{clip}.mkv")
        if clip == "padded":
            write_video(src, n=12, size=(480, 854), audio=False)
        else:
            write_video(src, n=12, size=(65, 99), audio=False, codec="ffv1")
    ref, new = tmp_path / "ref.mp4", tmp_path / "new.mp4"
    _reference(src, ref)
    drawer = _Drawer()
    st = pipeline.run(src, new, drawer, preset="ultrafast", progress=False)
    assert st.frames_out == len(drawer.seen) > 0
    assert _packets(new) == _packets(ref)  # the encoder was given the same pictures
    got, want = _decoded(new), _decoded(ref)
    assert [p for p, _ in got] == [p for p, _ in want]
    for (_, g), (_, w) in zip(got, want):
        np.testing.assert_array_equal(g, w)
    # every frame had its own buffer: nothing drawn into one frame's memory after it was encoded
    for a, b in zip(drawer.seen, drawer.seen[1:]):
        assert not np.shares_memory(a, b)


def test_identity_pipeline_is_the_codec_ceiling_unchanged(tmp_path):
    # the codec-only ceiling (bench stream's IdentityProcessor): frames straight through
    ref, new = tmp_path / "ref.mp4", tmp_path / "new.mp4"
    _reference(MAN, ref, draw=False)
    pipeline.run(MAN, new, None, preset="ultrafast", progress=False)
    assert _packets(new) == _packets(ref)


def test_processor_returning_another_array(tmp_path):
    # a last step may return a new array (Engine.render does for frames it cannot draw into)
    class Fresh:
        steps = [("new", lambda rgba, i, s: np.ascontiguousarray(255 - rgba))]

    out = tmp_path / "o.mp4"
    pipeline.run(MAN, out, Fresh(), preset="ultrafast", progress=False)
    ref = tmp_path / "r.mp4"
    r = Reader(MAN)
    w = Writer(ref, r.info, codec="libx264", preset="ultrafast")
    for f in r.frames():
        o = av.VideoFrame.from_ndarray(255 - f.to_ndarray(format="rgba"), format="rgba")
        o.pts, o.time_base = f.pts, f.time_base
        w.write(o)
    w.close()
    r.close()
    assert _packets(out) == _packets(ref)


# ---- dlib's models: once per process


def test_dlib_objects_are_process_wide():
    if not identity.available():
        pytest.skip(f"dlib not installed ({identity.INSTALL_HINT})")
    identity.preload()
    got = []
    ths = [threading.Thread(target=lambda: got.append((identity._HOG.get(), identity._SP68.get()))) for _ in range(3)]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    assert len(got) == 3 and all(g[0] is got[0][0] and g[1] is got[0][1] for g in got)
    assert got[0][0] is identity._HOG.get()


def test_dlib_calls_from_threads_match_one_thread():
    # one shared detector and predictor used from several threads at once give what one thread gives
    if not identity.available():
        pytest.skip(f"dlib not installed ({identity.INSTALL_HINT})")
    with av.open(MAN) as c:
        greys = [identity.grey_u8(f.to_ndarray(format="rgb24")) for _, f in zip(range(4), c.decode(video=0))]
    want = []
    for g in greys:
        boxes, _ = identity.find_boxes(g)
        want.append([identity.landmarks(g, b) for b in boxes[:1]])
    assert any(len(w) for w in want)
    got: dict = {}

    def work(k):
        out = []
        for _ in range(3):
            boxes, _ = identity.find_boxes(greys[k])
            out.append([identity.landmarks(greys[k], b) for b in boxes[:1]])
        got[k] = out

    ths = [threading.Thread(target=work, args=(k,)) for k in range(len(greys))]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    for k, w in enumerate(want):
        for rep in got[k]:
            assert len(rep) == len(w)
            for a, b in zip(rep, w):
                np.testing.assert_array_equal(a, b)


def test_engine_loads_dlib_when_made(tracking_model, subject_models):
    if not identity.available():
        pytest.skip(f"dlib not installed ({identity.INSTALL_HINT})")
    from pyengine.avatar.transfer import Avatar
    from pyengine.engine import Engine

    # a process that never used dlib: the shared objects forgotten for this test
    saved = [(s, s._obj) for s in (identity._HOG, identity._SP68, identity._REC)]
    try:
        for s, _ in saved:
            s._obj = None
        parts = ("face", "mouth", "nose", "right_eye", "left_eye")
        avatar = Avatar(tracking_model, dict.fromkeys(parts, subject_models["ogre"]))
        eng = Engine(tracking_model, avatar)
        assert eng.tracker.finder is not None
        assert identity._HOG._obj is not None and identity._SP68._obj is not None
        # the descriptor model only where the tracker checks identity (the synthetic model has none)
        assert (identity._REC._obj is not None) == (eng.tracker.descriptor is not None)
    finally:
        for s, obj in saved:
            if s._obj is None:
                s._obj = obj
