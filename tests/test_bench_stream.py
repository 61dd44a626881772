import json
import os
import subprocess
import sys

import pytest

import pyengine
from pyengine.aam import opencl
from pyengine.tools import bench
from pyengine.tools.cli import main


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """The bench's work directory (models and videos cached between the tests here)."""
    return tmp_path_factory.mktemp("bench-stream")


@pytest.fixture
def checkout_cwd(tmp_path, monkeypatch):
    """The current directory is like a checkout's root after a non-editable ``pip install .``: it holds
    a ``pyengine/`` package that must not be imported (there, the unbuilt one without ``_native``)."""
    fake = tmp_path / "checkout" / "pyengine"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('imported the pyengine/ of the current directory')\n")
    monkeypatch.chdir(fake.parent)
    return fake.parent


def test_bench_children_import_this_pyengine_not_the_current_directorys(checkout_cwd):
    code = "import pyengine, pyengine.tools.bench; print(pyengine.__file__)"
    r = bench._python_child(code)
    assert r.returncode == 0, r.stderr
    assert os.path.samefile(r.stdout.strip(), pyengine.__file__)
    # what the child launch did before: python -c puts the current directory first on sys.path
    bare = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert bare.returncode != 0 and "imported the pyengine/ of the current directory" in bare.stderr


def test_bench_stream_reports_its_figures(work, checkout_cwd, capsys):
    # run from a directory with a stray pyengine/ package: the measured children must not import it
    rc = main(["bench", "stream", "--frames", "10", "--long-factor", "2", "--hd-frames", "4", "--streams", "2",
               "--rounds", "2", "--workdir", str(work), "--json", "--quiet"])  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for k in ("fps_end_to_end", "fps_codec_only", "ratio_to_ceiling", "peak_rss_mb", "stages_ms"):
        assert k in out
    assert out["fps_codec_only"] > 0 and out["fps_end_to_end"] > 0
    assert out["ratio_to_ceiling"] == round(out["fps_end_to_end"] / out["fps_codec_only"], 4)
    assert set(out["stages_ms"]) == {"decode", "track", "transfer", "composite", "encode"}
    assert out["setup_s"] > 0  # the engine's setup (models, dlib), measured outside the fps clock
    assert out["long"]["frames"] == 20 and out["peak_rss_mb"] > 0
    # the synthetic performance keeps the face in view: every frame is tracked, in both videos
    assert out["frames_tracked"] == out["frames"] == 10
    assert out["long"]["frames_tracked"] == 20
    assert out["fit_backend"] in ("numpy", "opencl")
    assert out["fit_backend"] == ("opencl" if opencl.list_devices() else "numpy")
    # the hd entry: the same figures at 1920x1080, a face of at least 400 px, every frame tracked
    hd = out["hd"]
    assert hd["size"] == [1920, 1080] and hd["face_px"] >= 400 and hd["frames"] == 4
    for k in ("fps_end_to_end", "fps_codec_only", "ratio_to_ceiling", "peak_rss_mb", "stages_ms"):
        assert k in hd
    assert hd["ratio_to_ceiling"] == round(hd["fps_end_to_end"] / hd["fps_codec_only"], 4)
    assert set(hd["stages_ms"]) == set(out["stages_ms"]) and hd["frames_tracked"] == 4
    # two rounds each: both listed, the reported figures those of the round with the lower ratio (the lower
    # middle of two), each round's ratio its own fps pair's
    for entry in (out, hd):
        rounds = entry["rounds"]
        assert len(rounds) == 2
        for r in rounds:
            assert r["ratio_to_ceiling"] == round(r["fps_end_to_end"] / r["fps_codec_only"], 4)
        low = min(rounds, key=lambda r: r["ratio_to_ceiling"])
        assert {k: entry[k] for k in low} == low
    # two streams in one process against two processes: every frame of both, the aggregate fps
    st = out["streams"]
    assert st["n"] == 2 and st["one_process"]["frames_tracked"] == 20
    assert len(st["one_process"]["fps_per_stream"]) == 2 and st["separate_processes"]["frames_out"] == 20
    assert st["ratio_one_process_to_separate"] == round(st["one_process"]["fps"] / st["separate_processes"]["fps"], 4)
    # in one process the two streams' fits ran batched: every fit of both in the batches, most in pairs
    one = st["one_process"]
    assert st["fits_batched"] is True and one["fits_batched"] >= 20 and 1.0 <= one["mean_batch"] <= 2.0
    assert st["one_process_unbatched"]["frames_tracked"] == 20
    assert st["ratio_batched_to_unbatched"] == round(one["fps"] / st["one_process_unbatched"]["fps"], 4)


@pytest.mark.parametrize("bad", ["0", "-1", "two"])
def test_bench_stream_rounds_must_be_a_positive_integer(bad, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", "stream", "--rounds", bad, "--json"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--rounds" in err and "expected an integer >= 1" in err and "Traceback" not in err


def test_bench_stream_child_errors_keep_their_exit_code(work, monkeypatch, capsys):
    """``--backend opencl`` where no OpenCL device matches: the measured child's OpenCLDeviceError
    reaches the command line as exit 17 with its message."""
    monkeypatch.setenv(opencl.ENV_DEVICE, "nosuch")
    rc = main(["bench", "stream", "--frames", "10", "--long-factor", "1", "--hd-frames", "0", "--workdir", str(work),
               "--backend", "opencl", "--json", "--quiet"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 17, err
    assert "bench stream: engine run: " in err and "nosuch" in err and "Traceback" not in err


def test_bench_compose_json(capsys):
    assert main(["bench", "compose", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["speedup_vs_reference"] > 0
    assert all("ms_per_face" in v for v in out["backends"].values())
    hd = out["hd"]
    assert hd["frame"] == [1080, 1920] and min(hd["face_px"]) >= 400
    assert all("ms_per_face" in v for v in hd["backends"].values())
    assert hd["backends"][hd["default_backend"]]["mean_abs_diff_vs_reference"] <= 0.05


def test_bench_transfer_json(tmp_path, capsys):
    assert main(["bench", "transfer", "--frames", "4", "--workdir", str(tmp_path), "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    for mode in ("clone", "reshape"):
        m = out["modes"][mode]
        assert m["frames"] == 4 and m["ms_median"] > 0 and m["reference_ms_median"] > 0
    assert out["fit_backend"] is None and out["landmarks"].startswith("ground truth")  # nothing is fitted


# ------------------------------------------------------------------ bench fit

FIT_ARGS = ["bench", "fit", "--subjects", "alice", "--fits", "3", "--frames", "0", "--batch", "2", "--size", "240x320"]


def test_bench_fit_names_its_backends_skips_what_cannot_run(monkeypatch, capsys):
    """No OpenCL platform: opencl is skipped with the reason, numpy runs and is named; without dlib
    the real set is skipped with the reason (not an error)."""
    from pyengine.errors import MissingExtraError
    from pyengine.tools import annotate

    class NoPlatforms:
        class Error(Exception):
            pass

        @staticmethod
        def get_platforms():
            return []

    def no_dlib(*a, **k):
        raise MissingExtraError(f"the dlib landmark detector is not installed: {annotate.INSTALL_HINT}")

    monkeypatch.setattr(opencl, "_cl", lambda: NoPlatforms)
    monkeypatch.setattr(opencl, "_contexts", {})
    monkeypatch.setattr(opencl, "_unusable", {})
    monkeypatch.setattr(annotate, "get_detector", no_dlib)
    assert main(FIT_ARGS + ["--backends", "numpy,opencl", "--json", "--quiet"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["backends"] == ["numpy"] and list(d["results"]) == ["numpy"]
    assert d["results"]["numpy"]["backend"] == "numpy" and d["results"]["numpy"]["small"]["fits"] == 3
    assert "no OpenCL platform found" in d["backends_skipped"]["opencl"]
    assert d["config"]["held_out"]["min_expression_distance_to_training"] == 0.1
    assert d["real"]["skipped"].startswith("the dlib landmark detector is not installed: pip install")
    assert d["real"]["clip"].endswith("face_clip.mp4")
    # only opencl asked for, and it cannot run: the device error (exit 17), not an empty result
    assert main(FIT_ARGS + ["--backends", "opencl", "--json", "--quiet"]) == 17
    io = capsys.readouterr()
    assert "bench fit: no backend can run: opencl: " in io.err and "no OpenCL platform found" in io.err
    assert not io.out


def test_bench_fit_real_set_without_a_clip_is_skipped(tmp_path):
    import argparse

    args = argparse.Namespace(real_clip=str(tmp_path / "missing.mp4"), quiet=True)
    assert "no clip" in bench._real_set(args, ["numpy"], {}, None, {})["skipped"]
    args.real_clip = "none"
    assert bench._real_set(args, ["numpy"], {}, None, {}) == {"skipped": "--real-clip none"}


def _have_dlib() -> bool:
    from pyengine.tools import annotate

    return annotate.detector_available("dlib")


@pytest.mark.skipif(not _have_dlib(), reason="the annotate extra (dlib) is not installed")
def test_bench_fit_real_set_on_the_face_clip(capsys):
    """Held-out frames of the real clip, away from the frames the clip's model was trained on, fitted
    from perturbed starts with dlib's landmarks as the reference."""
    args = FIT_ARGS + ["--backends", "numpy", "--real-fits", "6", "--real-step", "3", "--real-train-frames", "12"]
    assert main(args + ["--json", "--quiet"]) == 0
    real = json.loads(capsys.readouterr().out)["real"]
    assert "skipped" not in real, real
    assert real["detector"] == "dlib" and real["frames_in_clip"] == 472 and real["scan_step"] == 3
    assert len(real["train_frames"]) == 12 and len(real["held_out_frames"]) == 6
    assert real["held_out_candidates"] >= 6 and real["min_gap_frames"] == 12
    gaps = [min(abs(h - t) for t in real["train_frames"]) for h in real["held_out_frames"]]
    assert min(gaps) >= 12
    r = real["results"]["numpy"]
    assert r["backend"] == "numpy"
    for s in ("small", "large"):
        assert r[s]["fits"] == 6 and r[s]["ms"]["median"] > 0
        assert 0 <= r[s]["error"]["below_0.05"] <= 1 and r[s]["error"]["median"] < r[s]["initial_error_median"]
    assert r["small"]["error"]["median"] < 0.05  # a person-specific model on its own clip
