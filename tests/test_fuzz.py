"""Damaged inputs (issue 15): real clips mutated a few hundred ways (bytes
flipped, cut, spliced, chunks deleted, zeroed or repeated), each run through
the streaming pipeline, and a few through the real ``pyengine transfer``.

Each run happens in a worker process with a timeout (a hang fails the test):
never a traceback, exit 0 or one of the documented bad-input codes (11-15),
and the frames before the damage kept (``keep_partial``: the output holds
them).
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import os
import traceback

import av
import numpy as np
import pytest

from pyengine.errors import (
    CorruptVideoError,
    EmptyVideoError,
    NotAVideoError,
    NoVideoStreamError,
    UnsupportedVideoError,
)

from .test_inputs import write_packed_avi
from .videos import write_video

#: exit codes a damaged input may end with: not a video, no video stream,
#: truncated/corrupt, zero frames, unsupported frame size (a damaged header)
BAD_INPUT = {e.exit_code for e in (NotAVideoError, NoVideoStreamError, CorruptVideoError, EmptyVideoError,
                                   UnsupportedVideoError)}  # fmt: skip
#: a file cut or damaged within its first few kB may not open at all (the
#: container probe or the stream's parameters need those bytes): no frames owed
HEADER_DAMAGED = {NotAVideoError.exit_code, NoVideoStreamError.exit_code}
FRAMES = 24
RUN_TIMEOUT_S = 30  # per run; a tiny clip takes well under a second


def _count_frames(path) -> int:
    """Frames an output holds (0 when none or unreadable)."""
    if not os.path.exists(path):
        return 0
    try:
        with av.open(str(path)) as c:
            return sum(1 for _ in c.decode(video=0))
    except av.error.FFmpegError:
        return 0


def _pipeline_run(src: str, dst: str):
    """(exit code, frames in the output, message) of one identity run; 70 and
    the traceback for anything that is not a PyengineError."""
    from pyengine.errors import PyengineError
    from pyengine.video import pipeline

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            stats = pipeline.run(src, dst, progress=False, keep_partial=True, max_pixels=1920 * 1080)
        rc, msg = 0, ""
        n = stats.frames_out
        assert n == _count_frames(dst), (n, _count_frames(dst))
    except PyengineError as e:
        rc, msg = e.exit_code, str(e)
        n = _count_frames(dst)
    except BaseException:  # noqa: BLE001 - reported to the test
        return 70, -1, traceback.format_exc()
    finally:
        if os.path.exists(src):
            os.unlink(src)
    if os.path.exists(dst):
        os.unlink(dst)
    return rc, n, msg


def _cli_run(argv: list[str], dst: str):
    """(exit code, frames in the output, stderr) of ``pyengine transfer`` in-process."""
    from pyengine.tools.cli import main

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            rc = main(argv)
    except BaseException:  # noqa: BLE001
        return 70, -1, traceback.format_exc()
    return rc, _count_frames(dst), err.getvalue()


# --------------------------------------------------------------- clips and mutations


def _clips(d):
    """name -> (bytes, [end offset of each video packet in decode order], first packet offset)."""
    out = {}
    specs = {
        "mp4": dict(fmt="mp4", faststart=True),
        "ts": dict(fmt="mpegts"),
        "mkv": dict(fmt="matroska", codec="mpeg4"),
    }
    for name, kw in specs.items():
        p = d / f"clip.{name}"
        write_video(p, n=FRAMES, size=(48, 64), fps=24, audio=True, **kw)
        out[name] = p
    p = d / "clip.avi"
    write_packed_avi(p, n=FRAMES, size=(48, 64), audio=True)
    out["avi"] = p
    res = {}
    for name, p in out.items():
        ends = []
        with av.open(str(p)) as c:
            for pk in c.demux(video=0):
                if pk.size and pk.pos is not None and pk.pos >= 0:
                    # (mpegts: a PES packet is spread over 188-byte packets, 4 header bytes each;
                    # matroska: pos is the block's, 4 header bytes before the frame's)
                    extra = {"ts": pk.size * 4 // 184 + 376, "mkv": 4}.get(name, 0)
                    ends.append(pk.pos + pk.size + extra)
        res[name] = (p.read_bytes(), ends)
    return res


def _mutations(data: bytes, rng: np.random.Generator, n: int):
    """n (description, mutated bytes, first damaged offset)."""
    size = len(data)
    for _ in range(n):
        kind = rng.choice(["flip", "flip", "cut", "splice", "delete", "zero", "repeat"])
        b = bytearray(data)
        if kind == "flip":
            k = int(rng.integers(1, 24))
            pos = np.sort(rng.integers(0, size, k))
            for q in pos:
                b[q] ^= int(rng.integers(1, 256))
            yield f"flip {k} bytes from {pos[0]}", bytes(b), int(pos[0])
        elif kind == "cut":
            at = int(rng.integers(0, size))
            yield f"cut at {at}", bytes(b[:at]), at
        else:
            a = int(rng.integers(0, size))
            ln = int(rng.integers(1, max(2, size // 8)))
            if kind == "splice":  # another part of the file pasted in
                src = int(rng.integers(0, size))
                b[a:a] = data[src : src + ln]
            elif kind == "delete":
                del b[a : a + ln]
            elif kind == "zero":
                b[a : a + ln] = bytes(len(b[a : a + ln]))
            else:  # repeat a chunk
                b[a:a] = data[a : a + ln]
            yield f"{kind} {ln} bytes at {a}", bytes(b), a


def _expected_frames(ends: list[int], damage_at: int) -> int:
    """Frames whose packets lie wholly before the damage (the decoder needs
    nothing after them)."""
    return sum(1 for e in ends if e <= damage_at)


def _collect(pool, jobs, label):
    """Results of the submitted jobs, each with a timeout from the last one."""
    out = []
    for desc, expect, res in jobs:
        try:
            out.append((desc, expect, res.get(timeout=RUN_TIMEOUT_S)))
        except multiprocessing.TimeoutError:
            pool.terminate()
            pytest.fail(f"{label}: {desc}: no result in {RUN_TIMEOUT_S} s (hang)")
    return out


@pytest.fixture(scope="module")
def pool():
    ctx = multiprocessing.get_context("spawn")  # no inherited OpenCL or codec threads
    p = ctx.Pool(2, maxtasksperchild=200)
    yield p
    p.terminate()
    p.join()


def test_fuzz_pipeline(tmp_path, pool):
    clips = _clips(tmp_path)
    rng = np.random.default_rng(15)
    jobs, offsets = [], []
    for name, (data, ends) in clips.items():
        for i, (desc, mutated, at) in enumerate(_mutations(data, rng, 75)):
            offsets.append(at)
            src = tmp_path / f"m{name}{i}.{name}"
            src.write_bytes(mutated)
            dst = tmp_path / f"o{name}{i}.mkv"
            jobs.append((f"{name}: {desc}", _expected_frames(ends, at),
                         pool.apply_async(_pipeline_run, (str(src), str(dst)))))  # fmt: skip
    problems = []
    codes = {}
    for (desc, expect, (rc, n, msg)), at in zip(_collect(pool, jobs, "fuzz"), offsets):
        codes[rc] = codes.get(rc, 0) + 1
        if rc != 0 and rc not in BAD_INPUT:
            problems.append(f"{desc}: exit {rc}: {msg}")
        elif n < expect and not (rc in HEADER_DAMAGED and at < 4096):
            problems.append(f"{desc}: exit {rc}, {n} frames kept of the {expect} before the damage ({msg})")
    assert len(jobs) == 300
    assert not problems, f"{len(problems)} of {len(jobs)} runs (exit codes {codes}):\n" + "\n".join(problems[:20])
    assert codes.get(0, 0) > 0 and len(codes) > 1  # (the mutations do reach both outcomes)


def test_fuzz_cli_transfer(tmp_path, pool, subject_models):
    from pyengine.aam.model import save_model

    for name in ("alice", "ogre"):
        save_model(subject_models[name], tmp_path / f"{name}.npz")
    clips = _clips(tmp_path)
    rng = np.random.default_rng(1515)
    jobs, offsets = [], []
    for name, (data, ends) in clips.items():
        for i, (desc, mutated, at) in enumerate(_mutations(data, rng, 5)):
            src = tmp_path / f"m{name}{i}.{name}"
            src.write_bytes(mutated)
            dst = tmp_path / f"o{name}{i}.mp4"
            argv = ["transfer", str(src), "-o", str(dst), "--source", str(tmp_path / "alice.npz"),
                    "--avatar", "ogre", "--quiet", "--keep-partial"]  # fmt: skip
            offsets.append(at)
            jobs.append((f"{name}: {desc}", _expected_frames(ends, at), pool.apply_async(_cli_run, (argv, str(dst)))))
    problems = []
    for (desc, expect, (rc, n, err)), at in zip(_collect(pool, jobs, "fuzz cli"), offsets):
        if (rc != 0 and rc not in BAD_INPUT) or "Traceback" in err:
            problems.append(f"{desc}: exit {rc}: {err.strip()}")
        elif n < expect and not (rc in HEADER_DAMAGED and at < 4096):
            problems.append(f"{desc}: exit {rc}, {n} frames kept of the {expect} before the damage")
    assert not problems, "\n".join(problems)
