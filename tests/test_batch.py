"""pyengine batch: manifests, keyframe segments, Ray (local and a two-node
test cluster), retries, reruns. Ray stays on loopback: every node's address
is checked to be 127.0.0.1."""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import threading
import time
from fractions import Fraction

# before Ray is imported: loopback addresses, no token file in ~/.ray, no usage reports
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_AUTH_MODE"] = "disabled"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"

import av  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pyengine.aam.model import TrainingConfig, save_model, train  # noqa: E402
from pyengine.errors import ManifestError  # noqa: E402
from pyengine.options import TransferOptions  # noqa: E402
from pyengine.tools import synth  # noqa: E402
from pyengine.tools.batch import (  # noqa: E402
    Segment,
    VideoIndex,
    parse_manifest,
    plan_segments,
    run_batch,
    scan,
    split_segments,
)

SIZE = (240, 320)
GOP = 15


def _regop(src, dst, gop=GOP):
    """Re-encode ``src`` with a keyframe every ``gop`` frames (B-frames on), audio copied."""
    with av.open(str(src)) as i, av.open(str(dst), "w") as o:
        vi = i.streams.video[0]
        vo = o.add_stream("libx264", rate=vi.average_rate)
        vo.width, vo.height, vo.pix_fmt = vi.codec_context.width, vi.codec_context.height, "yuv420p"
        vo.time_base = vi.time_base
        vo.codec_context.time_base = vi.time_base
        vo.options = {"g": str(gop), "keyint_min": str(gop), "sc_threshold": "0", "crf": "18", "preset": "veryfast"}
        ao = o.add_stream_from_template(i.streams.audio[0])
        for p in i.demux():
            if p.stream.type == "video":
                for f in p.decode():
                    for q in vo.encode(f):
                        o.mux(q)
            elif p.dts is not None:
                p.stream = ao
                o.mux(p)
        for q in vo.encode():
            o.mux(q)


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    (d / "models").mkdir()
    for name in ("alice", "ogre"):
        data = synth.training_set(name, 12, 0, size=SIZE)
        m = train([a for a, _ in data], [b for _, b in data], TrainingConfig(), name_hint=name, progress=False)
        save_model(m, d / "models" / f"{name}.npz")
    synth.write_performance(d / "raw.mp4", d / "raw.jsonl", "alice", n_frames=75, size=SIZE)
    _regop(d / "raw.mp4", d / "long.mp4")  # 2.5 s, keyframes every 0.5 s
    synth.write_performance(d / "short.mp4", d / "short.jsonl", "alice", n_frames=20, size=SIZE, seed=3)
    return d


def _manifest(path, jobs):
    path.write_text("".join(json.dumps(j) + "\n" for j in jobs))
    return path


def _job(inp, out, **kw):
    return {"input": inp, "output": out, "source": "models/alice.npz", "avatar": "ogre", **kw}


def _frames(path):
    """(pts in seconds, RGB int arrays) of every frame, decoded to the end; and the audio packet count."""
    with av.open(str(path)) as c:
        n_audio = sum(1 for p in c.demux(c.streams.audio[0]) if p.size) if c.streams.audio else 0
    with av.open(str(path)) as c:
        fr = [(f.pts * f.time_base, f.to_ndarray(format="rgb24").astype(np.int16)) for f in c.decode(video=0)]
    return fr, n_audio


def _input_pts(path):
    with av.open(str(path)) as c:
        return sorted(f.pts * f.time_base for f in c.decode(video=0))


def _ray_tmp():
    # a fresh, short temp dir per Ray start (unix socket paths are short; a
    # stale ray_current_cluster made a later ray.init hang)
    return tempfile.mkdtemp(prefix="rb", dir="/tmp")


# ---------------------------------------------------------------- no Ray needed


def test_manifest_errors_name_the_line(tmp_path):
    out = tmp_path / "out"
    m = tmp_path / "m.jsonl"
    cases = [
        ('{"input": "a.mp4", "output": "a.mp4", "source": "s.npz"}', "missing 'avatar'"),
        ("not json", "not JSON"),
        ("[1, 2]", "expected a JSON object"),
        ('{"input": "a.mp4", "output": "../a.mp4", "source": "s.npz", "avatar": "x"}', "inside OUTDIR"),
        ('{"input": "a.mp4", "output": "a.avi", "source": "s.npz", "avatar": "x"}', "must end in"),
        ('{"input": "a.mp4", "output": "a.mp4", "source": "s.npz", "avatar": "x", "speed": 2}', "unknown key 'speed'"),
        ('{"input": "a.mp4", "output": "a.mp4", "source": "s.npz", "avatar": "x", "mode": "paint"}',
         "mode must be one of clone, reshape, got 'paint'"),
        ('{"input": "a.mp4", "output": "a.mp4", "source": "s.npz", "avatar": "x", "scaling": "no"}',
         "scaling must be true or false"),
        ('{"input": "a.mp4", "output": "a.mp4", "source": "s.npz", "avatar": "x", "smoothing": 2}',
         "smoothing must be a number in [0, 0.95]"),
        ('{"input": "a.mp4", "output": "a.mp4", "source": "s.npz", "avatar": "x", "crf": "high"}', "'crf'"),
    ]
    for text, want in cases:
        m.write_text("# a comment\n\n" + text + "\n")
        with pytest.raises(ManifestError) as e:
            parse_manifest(m, out)
        assert want in str(e.value) and "(line 3)" in str(e.value) and str(m) in str(e.value), str(e.value)
    m.write_text(json.dumps(_job("a.mp4", "x/o.mp4")) + "\n" + json.dumps(_job("b.mp4", "x/o.mp4")) + "\n")
    with pytest.raises(ManifestError, match=r"also written by line 1 \(line 2\)"):
        parse_manifest(m, out)
    m.write_text(json.dumps(_job("a.mp4", "x/o.mp4", crf=20, mode="reshape", scaling=False, color_reference="r.json"))
                 + "\n")  # fmt: skip
    (job,) = parse_manifest(m, out)
    assert job.input == str(tmp_path / "a.mp4") and job.output == str(out / "x" / "o.mp4")
    assert job.source == str(tmp_path / "models" / "alice.npz") and job.crf == 20
    # the transfer options of the line, as the command line and Engine take them; the reference beside the manifest
    assert job.options == TransferOptions(mode="reshape", scaling=False, color_reference=str(tmp_path / "r.json"))


def test_plan_cuts_at_keyframes_with_warmup():
    # 100 frames at 1/30 s, keyframes every 10 frames, decode order = presentation order
    pts = list(range(100))
    idx = VideoIndex(pts, [p % 10 == 0 for p in pts], Fraction(1, 30), Fraction(30), 64, 64, "h264")
    segs = plan_segments(idx, 1.0, warmup=5)
    assert [s.start for s in segs] == [0, 30, 60] and [s.end for s in segs] == [30, 60, None]
    assert [s.frames for s in segs] == [30, 30, 40]
    # warm-up: the 5 frames before each start, decoded from the keyframe at or before them
    assert [s.warm for s in segs] == [0, 25, 55] and [s.warm_frames for s in segs] == [0, 5, 5]
    assert [(s.first_packet, s.last_packet) for s in segs] == [(0, 30), (20, 60), (50, 100)]
    assert plan_segments(idx, 2.5) == [Segment(0, 0, None, 0, 0, 100, 100, 0)]  # shorter than 1.5 S: whole
    assert len(plan_segments(idx, None)) == 1
    # keyframes only every 25 frames: the cuts move to the nearest ones (30 -> 25, 60 -> 50)
    idx2 = VideoIndex(pts, [p % 25 == 0 for p in pts], Fraction(1, 30), Fraction(30), 64, 64, "h264")
    assert [s.start for s in plan_segments(idx2, 1.0, warmup=5)] == [0, 25, 50]
    # keyframes every 40: both targets are nearest to 40, one cut
    idx3 = VideoIndex(pts, [p % 40 == 0 for p in pts], Fraction(1, 30), Fraction(30), 64, 64, "h264")
    assert [s.start for s in plan_segments(idx3, 1.0, warmup=5)] == [0, 40]
    # an open GOP: after the keyframe at 50 (decode order) come two leading pictures shown before it;
    # they belong to the segment before the cut
    op = list(range(50)) + [50, 48.5, 49.5] + list(range(51, 100))
    op = [int(2 * p) for p in op]
    opkeys = [p in (0, 100) for p in op]
    idx4 = VideoIndex(op, opkeys, Fraction(1, 60), Fraction(30), 64, 64, "h264")
    seg4 = plan_segments(idx4, 1.6, warmup=3)
    assert [x.start for x in seg4] == [0, 100] and seg4[0].last_packet == 53 and seg4[1].first_packet == 0
    assert [x.frames for x in seg4] == [52, 50] and seg4[1].warm == 97


def test_scan_and_split_real_video(assets, tmp_path):
    idx = scan(assets / "long.mp4")
    assert len(idx.pts) == 75 and sum(idx.keys) == 5
    segs = plan_segments(idx, 1.0, warmup=8)
    assert [s.start * idx.time_base for s in segs] == [0, 1, 2] and sum(s.frames for s in segs) == 75
    assert [s.warm_frames for s in segs] == [0, 8, 8]
    paths = split_segments(assets / "long.mp4", segs, tmp_path)
    for s, p in zip(segs, paths):  # stream copy: the packets decode to the same frames
        with av.open(str(p)) as c:
            assert c.streams.video[0].codec_context.name == "h264"
            n = sum(1 for _ in c.decode(video=0))
        assert n == s.last_packet - s.first_packet


def test_cli_manifest_error_exit_code(tmp_path, capsys):
    from pyengine.tools.cli import main

    m = tmp_path / "m.jsonl"
    m.write_text(json.dumps(_job("a.mp4", "a.mp4")) + "\n{oops\n")
    assert main(["batch", str(m), "-o", str(tmp_path / "out"), "--quiet"]) == ManifestError.exit_code
    err = capsys.readouterr().err
    assert "pyengine batch: error:" in err and "(line 2)" in err and "Traceback" not in err


# ---------------------------------------------------------------- Ray

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'pyengine[ray]')")


def _loopback_only():
    nodes = [n for n in ray.nodes() if n["Alive"]]
    assert nodes and all(n["NodeManagerAddress"] == "127.0.0.1" for n in nodes), nodes
    return nodes


@pytest.fixture(scope="module")
def local_ray():
    tmp = _ray_tmp()
    ray.init(address="local", num_cpus=2, include_dashboard=False, _temp_dir=tmp)
    try:
        _loopback_only()
        yield
    finally:
        ray.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)


def test_local_ray_segmented_matches_unsegmented(assets, local_ray, tmp_path):
    """A manifest of three jobs (one split into 3 segments, one whole, one
    broken) on a local Ray with 2 CPUs; the split output equals the unsplit
    one frame for frame; a rerun skips the finished jobs."""
    lossless = {"crf": 0, "preset": "ultrafast"}  # compare tracking and compositing, not the encoder
    m = _manifest(
        assets / "m_local.jsonl",
        [
            _job("long.mp4", f"{tmp_path.name}/long_seg.mp4", **lossless),
            _job("short.mp4", f"{tmp_path.name}/short.mp4", avatar="face=ogre,mouth=source"),
            _job("missing.mp4", f"{tmp_path.name}/missing.mp4"),
        ],
    )
    out = tmp_path.parent
    s = run_batch(m, out, segment_seconds=0.8, warmup=15, summary_path=tmp_path / "summary.json")
    r = {x["line"]: x for x in s["results"]}
    assert (s["done"], s["failed"], s["skipped"]) == (2, 1, 0), s
    assert r[1]["segments"] == 3 and r[1]["frames"] == 75 and r[2]["segments"] == 1 and r[2]["frames"] == 20
    assert "missing.mp4: no such file" in r[3]["error"]
    assert s["ray"]["nodes"] == ["127.0.0.1"] and s["models_shipped"] == 2
    assert json.loads((tmp_path / "summary.json").read_text())["results"][0]["status"] == "done"

    # the unsegmented run: the same job as one segment
    m1 = _manifest(assets / "m_whole.jsonl", [_job("long.mp4", f"{tmp_path.name}/long_whole.mp4", **lossless)])
    s1 = run_batch(m1, out, segment_seconds=None, summary_path=tmp_path / "s1.json")
    assert s1["done"] == 1 and s1["results"][0]["segments"] == 1
    seg, n_audio = _frames(tmp_path / "long_seg.mp4")
    whole, n_audio1 = _frames(tmp_path / "long_whole.mp4")
    assert [t for t, _ in seg] == [t for t, _ in whole] == _input_pts(assets / "long.mp4")
    with av.open(str(assets / "long.mp4")) as c:
        assert n_audio == n_audio1 == sum(1 for p in c.demux(c.streams.audio[0]) if p.size) > 0
    diffs = [float(np.abs(a - b).mean()) for (_, a), (_, b) in zip(seg, whole)]
    idx = scan(assets / "long.mp4")
    starts = [round(float(x.start * idx.time_base) * 30) for x in plan_segments(idx, 0.8, 15)]
    assert starts[1:] and max(diffs) < 0.5, (starts, [round(d, 2) for d in diffs])
    assert all(diffs[i] < 0.5 for i in starts), diffs  # tracking state crossed the cuts
    # and the avatar is really there: the output differs from the input where the face is
    src = _frames(assets / "long.mp4")[0]
    assert float(np.abs(seg[0][1] - src[0][1]).mean()) > 1.0
    # the segments' packets were joined, not re-encoded: one IDR per segment start
    with av.open(str(tmp_path / "long_seg.mp4")) as c:
        keys = sorted(p.pts * p.time_base for p in c.demux(c.streams.video[0]) if p.is_keyframe)
    assert len(keys) == 3

    # rerun: the two finished jobs are skipped, the broken one fails again
    s2 = run_batch(m, out, segment_seconds=0.8, summary_path=tmp_path / "s2.json")
    assert [x["status"] for x in s2["results"]] == ["skipped", "skipped", "failed"]
    # an output changed behind the batch's back is redone
    (tmp_path / "short.mp4").write_bytes(b"truncated")
    s3 = run_batch(m, out, segment_seconds=0.8, summary_path=tmp_path / "s3.json")
    assert [x["status"] for x in s3["results"]] == ["skipped", "done", "failed"]
    assert len(_frames(tmp_path / "short.mp4")[0]) == 20


def test_cli_batch_reports_failed_jobs(assets, local_ray, tmp_path, capsys):
    from pyengine.errors import BatchError
    from pyengine.tools.cli import main

    m = _manifest(assets / "m_cli.jsonl", [_job("short.mp4", "ok.mp4"), _job("short.mp4", "bad.mp4", avatar="nobody")])
    rc = main(["batch", str(m), "-o", str(tmp_path), "--json"])
    cap = capsys.readouterr()
    assert rc == BatchError.exit_code, cap.err
    s = json.loads(cap.out)
    assert [r["status"] for r in s["results"]] == ["done", "failed"]
    assert "unknown subject 'nobody'" in s["results"][1]["error"]
    assert "1 of 2 jobs failed" in cap.err and "line 2" in cap.err
    assert len(_frames(tmp_path / "ok.mp4")[0]) == 20 and not (tmp_path / "bad.mp4").exists()


def _parent(pid: int) -> int:
    """``pid``'s parent (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return 0


def _ours(pid: int) -> bool:
    """``pid`` descends from this test process (its Ray session's raylet started it): a Ray
    worker of another test run on the same machine is never touched."""
    me = os.getpid()
    for _ in range(64):
        pid = _parent(pid)
        if pid == me:
            return True
        if pid <= 1:
            return False
    return False


def _segment_task_pids():
    """This test's Ray workers running a segment task now (Ray sets the process title)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if cmd.startswith("ray::_ray_segment_task") and _ours(int(d)):
            out.append(int(d))
    return out


def _stopped(pid, timeout=5.0):
    """Wait until every thread of ``pid`` is stopped (SIGSTOP takes effect asynchronously)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            states = []
            for t in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{t}/stat") as f:
                    states.append(f.read().rsplit(")", 1)[1].split()[0])
        except OSError:
            return False
        if states and all(x in "tT" for x in states):
            return True
        time.sleep(0.001)
    return False


def _in_segment(pid):
    """Whether ``pid`` holds a file of a segment's work directory open (the
    segment's input, which the task decodes until its last frame is
    encoded): the task is in the middle of its segment, it has not returned."""
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return False
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if "/pyengine-seg-" in target:
            return True
    return False


def _run_and_kill(m, outdir, summary):
    """Run the batch in a thread and SIGKILL one worker in the middle of a
    segment: a worker running a segment task is stopped (SIGSTOP), and
    killed only if, stopped, it still runs the task and has the segment's
    files open (else it continues and the next one is tried). Returns
    (killed pid or None, batch summary or exception)."""
    box = {}

    def go():
        try:
            box["s"] = run_batch(m, outdir, segment_seconds=0.8, summary_path=summary, force=True)
        except BaseException as e:  # noqa: BLE001
            box["e"] = e

    th = threading.Thread(target=go)
    th.start()
    killed = None
    deadline = time.monotonic() + 60
    while killed is None and th.is_alive() and time.monotonic() < deadline:
        for pid in _segment_task_pids():
            try:
                os.kill(pid, signal.SIGSTOP)
            except ProcessLookupError:
                continue
            try:
                if _stopped(pid) and pid in _segment_task_pids() and _in_segment(pid):
                    os.kill(pid, signal.SIGKILL)
                    killed = pid
                    break
            finally:
                if killed != pid:
                    try:
                        os.kill(pid, signal.SIGCONT)
                    except ProcessLookupError:
                        pass
        time.sleep(0.01)
    th.join(timeout=120)
    return killed, box


def test_killed_worker_is_survived(assets, local_ray, tmp_path):
    """SIGKILL a worker in the middle of a segment (stopped while it decodes
    and encodes the segment): Ray retries the task, the output is complete,
    and the summary counts the retry (one attempt more than segments)."""
    m = _manifest(assets / "m_kill.jsonl", [_job("long.mp4", f"{tmp_path.name}/killed.mp4")])
    killed, box = _run_and_kill(m, tmp_path.parent, tmp_path / "s.json")
    assert killed is not None, "no worker was seen in the middle of a segment"
    assert "e" not in box, box.get("e")
    s = box["s"]
    assert s["done"] == 1, s
    r = s["results"][0]
    assert r["frames"] == 75 and r["segments"] == 3, r
    assert r["task_attempts"] == r["segments"] + 1, r
    fr, _ = _frames(tmp_path / "killed.mp4")
    assert [t for t, _ in fr] == _input_pts(assets / "long.mp4")


def test_two_node_cluster(assets, tmp_path, monkeypatch):
    """The same kind of manifest on ray.cluster_utils.Cluster with two 1-CPU nodes."""
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    tmp = _ray_tmp()
    # the cluster writes its address file under $RAY_TMPDIR/ray: a fresh one, never /tmp/ray
    monkeypatch.setenv("RAY_TMPDIR", tmp)
    os.makedirs(os.path.join(tmp, "ray"))
    cluster = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 1, "include_dashboard": False, "temp_dir": os.path.join(tmp, "ray")},
        enable_token_auth=False,
    )
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        m = _manifest(
            assets / "m_cluster.jsonl",
            [_job("long.mp4", f"{tmp_path.name}/long.mp4"), _job("short.mp4", f"{tmp_path.name}/short.mp4")],
        )
        s = run_batch(m, tmp_path.parent, ray_address=cluster.address, segment_seconds=0.8,
                      summary_path=tmp_path / "s.json")  # fmt: skip
        assert not ray.is_initialized()  # run_batch joined the cluster and left it again
        assert s["done"] == 2 and s["ray"]["cpus"] == 2 and s["ray"]["nodes"] == ["127.0.0.1", "127.0.0.1"], s
        assert s["results"][0]["segments"] == 3
        for name, src in (("long.mp4", "long.mp4"), ("short.mp4", "short.mp4")):
            fr, n_audio = _frames(tmp_path / name)
            assert [t for t, _ in fr] == _input_pts(assets / src) and n_audio > 0
        ray.init(address=cluster.address)
        _loopback_only()
        assert len(ray.nodes()) == 2
    finally:
        ray.shutdown()
        cluster.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
