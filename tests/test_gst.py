"""The ``pyengine`` GStreamer element (pyengine/gst) in real ``gst-launch-1.0``
pipelines: every buffer out with its timestamp, the avatar drawn as
``Engine.process`` draws it, an engine error stopping the pipeline.

Needs GStreamer's tools and Python plugin loader (ci/apt.sh installs them);
skipped without them, unless ``PYENGINE_REQUIRE_GST=1`` (ci/test.sh), which
makes their absence a failure."""

import os
import re
import shutil
import subprocess
import sys

import av
import numpy as np
import pytest

from pyengine.aam.model import save_model
from pyengine.engine import Engine
from pyengine.gst import launch_env
from pyengine.tools import synth

from .conftest import TRACK_SIZE

N = 30
H, W = TRACK_SIZE


def _missing(env) -> str | None:
    if shutil.which("gst-launch-1.0") is None:
        return "gst-launch-1.0 is not installed (ci/apt.sh installs gstreamer1.0-tools)"
    r = subprocess.run(["gst-inspect-1.0", "python"], capture_output=True, env=env, timeout=120)
    if r.returncode != 0:
        return "GStreamer's Python plugin loader is not installed (ci/apt.sh: gstreamer1.0-python3-plugin-loader)"
    r = subprocess.run(["/usr/bin/python3", "-c", "import sys; print(sys.version_info[:2])"], capture_output=True)
    system = r.stdout.decode().strip()
    if system != str(sys.version_info[:2]):
        return f"the system's Python {system} (the loader's) is not this venv's {sys.version_info[:2]}"
    return None


@pytest.fixture(scope="module")
def gst(tmp_path_factory):
    env = launch_env()
    env["GST_REGISTRY"] = str(tmp_path_factory.mktemp("gst") / "registry.bin")  # a scan of its own
    why = _missing(env)
    if why:
        if os.environ.get("PYENGINE_REQUIRE_GST") == "1":
            pytest.fail(f"PYENGINE_REQUIRE_GST=1 but {why}")
        pytest.skip(why)
    return env


@pytest.fixture(scope="module")
def models(tmp_path_factory, tracking_model, subject_models):
    d = tmp_path_factory.mktemp("gst_models")
    save_model(tracking_model, d / "alice.npz")
    save_model(subject_models["ogre"], d / "ogre.npz")
    return d


def launch(env, *pipeline, timeout=300):
    return subprocess.run(["gst-launch-1.0", *pipeline], capture_output=True, env=env, timeout=timeout)


def element(models, *extra):
    return ["pyengine", f"source={models / 'alice.npz'}", "avatar=ogre", *extra]


def test_videotestsrc_through_the_element_every_buffer_with_its_pts(gst, models, tmp_path):
    caps = f"video/x-raw,width={W},height={H},framerate=30/1"
    src = ["videotestsrc", f"num-buffers={N}", "!", caps, "!", "videoconvert", "!", "video/x-raw,format=RGBA"]
    r = launch(gst, "-v", *src, "!", *element(models, "queue-size=2"), "!", "fakesink", "silent=false")
    err = r.stderr.decode()
    assert r.returncode == 0, err + r.stdout.decode()
    pts = re.findall(r"chain\s+\*+ \(fakesink0:sink\).*?pts: (\d+):(\d+):(\d+)\.(\d+)", r.stdout.decode())
    got = [((int(h) * 60 + int(m)) * 60 + int(s)) * 10**9 + int(ns) for h, m, s, ns in pts]
    assert got == [i * 10**9 // 30 for i in range(N)]  # videotestsrc's timestamps, in order
    # no face in the test pattern: every frame passes through unchanged
    plain, out = tmp_path / "plain.rgba", tmp_path / "out.rgba"
    assert launch(gst, *src, "!", "filesink", f"location={plain}").returncode == 0
    r = launch(gst, *src, "!", *element(models), "!", "filesink", f"location={out}")
    assert r.returncode == 0, r.stderr.decode()
    assert out.stat().st_size == N * H * W * 4 and out.read_bytes() == plain.read_bytes()


def test_a_performance_gets_the_avatar_as_engine_process_draws_it(gst, models, tmp_path):
    frames = [rgb for rgb, _ in synth.performance("alice", n_frames=N, seed=1, size=TRACK_SIZE)]
    with av.open(str(tmp_path / "f%03d.png"), "w", format="image2", options={"start_number": "0"}) as o:
        s = o.add_stream("png", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "rgb24"
        for f in frames:
            o.mux(s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        o.mux(s.encode())
    out = tmp_path / "out.rgba"
    r = launch(
        gst, "multifilesrc", f"location={tmp_path / 'f%03d.png'}", "index=0", f"stop-index={N - 1}",
        "caps=image/png,framerate=30/1", "!", "pngdec", "!", "videoconvert", "!", "video/x-raw,format=RGBA", "!",
        *element(models, 'options={"smoothing": 0.5}'), "!", "filesink", f"location={out}",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr.decode()
    got = np.frombuffer(out.read_bytes(), np.uint8).reshape(-1, H, W, 4)
    assert len(got) == N
    engine = Engine(models / "alice.npz", "ogre", smoothing=0.5)
    for g, f in zip(got, frames):
        rgba = np.dstack([f, np.full((H, W), 255, np.uint8)])
        np.testing.assert_array_equal(g, engine.process(rgba))
    assert engine.stats()["frames_tracked"] >= N // 2
    assert sum(not np.array_equal(g[..., :3], f) for g, f in zip(got, frames)) == engine.stats()["frames_tracked"]


def test_bad_properties_fail_the_pipeline_with_the_reason(gst, models, tmp_path):
    src = ["videotestsrc", "num-buffers=3", "!", "video/x-raw,format=RGBA,width=64,height=48"]
    r = launch(gst, *src, "!", "pyengine", f"source={tmp_path / 'missing.npz'}", "avatar=ogre", "!", "fakesink")
    assert r.returncode != 0 and "missing.npz" in (r.stdout + r.stderr).decode()
    r = launch(gst, *src, "!", *element(models, 'options={"colour": "pca"}'), "!", "fakesink")
    assert r.returncode != 0 and "unknown option 'colour'" in (r.stdout + r.stderr).decode()
