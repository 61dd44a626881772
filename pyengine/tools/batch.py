"""Batches on Ray: many videos, and long videos split into segments.

``pyengine batch MANIFEST -o OUTDIR`` runs every job of a JSON-lines
manifest (one ``{"input", "output", "source", "avatar", ...}`` object a line)
on a Ray cluster — a local one started with this machine's cores, or the
cluster ``--ray-address`` names. Ray does the scheduling, the shipping of
data (object store) and the restarting of tasks whose worker died; this
module only cuts the work into tasks and puts the results back together:

1. **scan** (driver): the input's video packets in decode order (pts, key
   flag), without decoding; the frame count and every frame's pts.
2. **plan**: cuts at the keyframes nearest to every ``S`` seconds (a video
   shorter than 1.5 S is one segment). Segment *i* owns the frames whose pts
   lie in ``[cut_i, cut_i+1)``; its packets start at the keyframe at or before
   the frame ``K`` frames before ``cut_i`` (the warm-up) and end at the next
   cut (plus the next keyframe's leading pictures for open-GOP streams).
3. **split** (driver): one demux pass copies each segment's packets into its
   own NUT file (stream copy, no re-encode; NUT keeps any codec and the
   timestamps exactly).
4. **segment task** (worker, one CPU): streams its file through the same
   decode ∥ track ∥ transfer ∥ composite ∥ encode loop as ``pyengine
   transfer`` (:func:`pyengine.video.pipeline.run`) with its own tracker: the
   ``K`` warm-up frames before its first frame are only tracked (``warmup``:
   not written), so the tracking state crosses the cut; frames of the
   neighbouring segments are left out, and its own frames get their pts on
   the input's timeline back (``timestamps``); they are encoded with the
   job's encoder settings into an mp4 (the first frame an IDR frame: a fresh
   encoder's). The source and avatar models come from the object store: put
   there once per batch, fetched once per node, the
   :class:`~pyengine.avatar.transfer.Avatar` built once per worker process.
5. **join** (driver): the segments' packets are remuxed one after another
   (no re-encoding; their codec headers — SPS/PPS — must be identical, which
   is checked) together with the original input's audio and subtitle streams
   (stream copy, interleaved by time) into the output under a temporary name,
   renamed when complete. Every input frame is there with its original pts
   (checked against the scan).

A task whose worker dies is retried by Ray (``max_retries``); a task that
raises anything but a :class:`~pyengine.errors.PyengineError` (a user error,
deterministic) is resubmitted up to ``retries`` times. The summary's
``task_attempts`` counts every run of every segment task, Ray's retries
included: each task reports Ray's attempt number with its result (or error),
so an attempt whose worker was killed, however early, is counted. A job that
still fails is reported with its error in the summary while the other jobs
finish. A completed job leaves a record (its settings, input and output
sizes); a rerun skips jobs whose record matches and whose output is intact.

Progress (jobs, segments, frames, fps) goes to stderr; the summary is
``OUTDIR/batch_summary.json`` (and :func:`run_batch`'s return value).
"""

from __future__ import annotations

import bisect
import hashlib
import heapq
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

from ..errors import BatchError, ManifestError, MissingExtraError, PyengineError, UsageError
from ..options import FIELDS as OPTION_FIELDS
from ..options import TransferOptions
from ..progress import Progress, say

#: Manifest keys: required ones, then the optional ones with their defaults
#: (the transfer options' keys and checks are :mod:`pyengine.options`').
REQUIRED_KEYS = ("input", "output", "source", "avatar")
#: Several people: ``"map": {"A.npz": "SPEC_A", "B.npz": "SPEC_B"}`` (or a list of ``[model, spec]``
#: pairs) instead of ``source`` and ``avatar``; each model's person gets their own avatar.
MAP_KEY = "map"
OPTIONAL_KEYS = {
    **{f.name: f.default for f in OPTION_FIELDS},
    "subjects": None,
    "codec": "libx264",
    "crf": None,
    "preset": None,
    "compositor": "native",
    "backend": "auto",
}
OUTPUT_EXTS = (".mp4", ".mkv", ".mov", ".ts")
STATE_DIR = ".pyengine-batch"
SUMMARY_NAME = "batch_summary.json"
DEFAULT_SEGMENT_SECONDS = 10.0
DEFAULT_WARMUP = 15


# ---------------------------------------------------------------------------
# manifest


@dataclass
class Job:
    """One manifest line, paths resolved (inputs relative to the manifest's
    directory, ``output`` relative to OUTDIR)."""

    line: int
    input: str
    output: str
    rel_output: str
    source: str
    avatar: str
    options: TransferOptions = field(default_factory=TransferOptions)
    subjects: str | None = None
    codec: str = "libx264"
    crf: int | None = None
    preset: str | None = None
    compositor: str = "native"
    backend: str = "auto"
    people: list = field(default_factory=list)  # [[model path, avatar spec], ...]; the first is source/avatar

    @property
    def key(self) -> str:
        return hashlib.sha1(self.rel_output.encode()).hexdigest()[:16]


def _map_pairs(value) -> list[tuple[str, str]] | None:
    """The ``map`` key's (model, spec) pairs, or None when malformed."""
    items = list(value.items()) if isinstance(value, dict) else value
    if not isinstance(items, list) or not items:
        return None
    out = []
    for it in items:
        if not isinstance(it, (list, tuple)) or len(it) != 2:
            return None
        m, a = it
        if not (isinstance(m, str) and m and isinstance(a, str) and a):
            return None
        out.append((m, a))
    return out


def _resolve(base: Path, value: str) -> str:
    if "://" in value:
        return value
    p = Path(value).expanduser()
    return os.path.normpath(p if p.is_absolute() else base / p)


def parse_manifest(path, outdir) -> list[Job]:
    """The jobs of a JSON-lines manifest. Blank lines and lines starting with
    ``#`` are skipped; any other problem raises :class:`ManifestError` naming
    the line."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        from ..errors import InputFileError

        raise InputFileError("no such manifest file", path)
    base = Path(path).resolve().parent
    outdir = Path(outdir).resolve()
    jobs: list[Job] = []
    seen: dict[str, int] = {}
    with open(path, encoding="utf-8") as f:
        for n, raw in enumerate(f, start=1):
            text = raw.strip()
            if not text or text.startswith("#"):
                continue
            try:
                d = json.loads(text)
            except json.JSONDecodeError as e:
                raise ManifestError(f"not JSON ({e.msg} at column {e.colno})", path, n) from None
            if not isinstance(d, dict):
                raise ManifestError(f"expected a JSON object, got {type(d).__name__}", path, n)
            if MAP_KEY in d:
                if "source" in d or "avatar" in d:
                    raise ManifestError(f"give either 'source' and 'avatar' or {MAP_KEY!r}, not both", path, n)
                pairs = _map_pairs(d[MAP_KEY])
                if pairs is None:
                    raise ManifestError(f"{MAP_KEY!r} must be a non-empty object {{model: avatar spec}} or a list "
                                        "of [model, avatar spec] pairs of non-empty strings", path, n)  # fmt: skip
                d = {k: v for k, v in d.items() if k != MAP_KEY}
                d["source"], d["avatar"] = pairs[0]
            else:
                pairs = None
            missing = [k for k in REQUIRED_KEYS if k not in d]
            if missing:
                raise ManifestError(f"missing {', '.join(repr(k) for k in missing)}", path, n)
            unknown = sorted(set(d) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
            if unknown:
                known = ", ".join(list(REQUIRED_KEYS) + list(OPTIONAL_KEYS))
                raise ManifestError(f"unknown key {unknown[0]!r} (keys: {known})", path, n)
            for k in ("input", "output", "source", "avatar", "subjects", "codec", "preset"):
                if k in d and d[k] is not None and (not isinstance(d[k], str) or not d[k]):
                    raise ManifestError(f"{k!r} must be a non-empty string", path, n)
            opts = {k: d.get(k, v) for k, v in OPTIONAL_KEYS.items()}
            try:
                transfer_options = TransferOptions.from_mapping(d, base=base)
            except UsageError as e:
                raise ManifestError(str(e), path, n) from None
            crf = opts["crf"]
            if crf is not None and (isinstance(crf, bool) or not isinstance(crf, int) or not 0 <= crf <= 63):
                raise ManifestError(f"'crf' must be an integer 0..63, got {crf!r}", path, n)
            rel = d["output"]
            rp = Path(rel)
            if rp.is_absolute() or ".." in rp.parts:
                raise ManifestError(f"'output' must be a path inside OUTDIR, got {rel!r}", path, n)
            if rp.suffix.lower() not in OUTPUT_EXTS:
                raise ManifestError(
                    f"'output' must end in {', '.join(OUTPUT_EXTS)} (the container), got {rel!r}", path, n
                )
            rel = rp.as_posix()
            if rel in seen:
                raise ManifestError(f"output {rel!r} is also written by line {seen[rel]}", path, n)
            seen[rel] = n
            inp = _resolve(base, d["input"])
            subj = opts["subjects"]
            out = os.fspath(outdir / rp)
            if "://" not in inp and os.path.abspath(inp) == out:
                raise ManifestError("the output would overwrite the input", path, n)
            jobs.append(
                Job(
                    line=n, input=inp, output=out, rel_output=rel, source=_resolve(base, d["source"]),
                    avatar=d["avatar"],
                    subjects=None if subj is None else _resolve(base, subj),
                    options=transfer_options, codec=opts["codec"], crf=crf, preset=opts["preset"],
                    compositor=opts["compositor"], backend=opts["backend"],
                    people=[[_resolve(base, m), a] for m, a in (pairs or [(d["source"], d["avatar"])])],
                )
            )  # fmt: skip
            if len({os.path.realpath(m) for m, _ in jobs[-1].people}) != len(jobs[-1].people):
                raise ManifestError(f"{MAP_KEY!r}: the same model twice (one avatar per person)", path, n)
    if not jobs:
        raise ManifestError("no jobs (the manifest holds no JSON lines)", path)
    return jobs


# ---------------------------------------------------------------------------
# scan and plan


@dataclass
class VideoIndex:
    """The video stream's packets in decode order, without decoding."""

    pts: list  # int, or None for a packet without timestamp
    keys: list[bool]
    time_base: Fraction
    rate: Fraction | None
    width: int
    height: int
    codec: str
    rotation: float = 0.0


def scan(src, max_pixels: int | None = None) -> VideoIndex:
    """Index ``src``'s video packets (one demux pass, no decoding except the
    first frame, for its rotation). User-facing errors as :class:`~pyengine.video.io.Reader`."""
    import av.error

    from ..errors import CorruptVideoError, EmptyVideoError
    from ..video.io import Reader

    kw = {} if max_pixels is None else {"max_pixels": max_pixels}
    reader = Reader(src, **kw)
    try:
        v = reader.video
        pts, keys = [], []
        try:
            for p in reader.container.demux(v):
                if p.size == 0 and p.dts is None:  # the demuxer's end-of-stream flush
                    continue
                pts.append(p.pts)
                keys.append(bool(p.is_keyframe))
        except av.error.FFmpegError as e:
            raise CorruptVideoError(f"damaged after {len(pts)} packets ({e.strerror or e})", reader.label) from None
        if not pts:
            raise EmptyVideoError("the video stream holds no frames", reader.label)
        info = reader.info
    finally:
        reader.close()
    rotation = 0.0
    try:
        with av.open(os.fspath(src)) as c:
            for frame in c.decode(video=0):
                rotation = float(getattr(frame, "rotation", 0) or 0)
                break
    except av.error.FFmpegError:
        pass
    return VideoIndex(pts, keys, info.time_base, info.rate, info.width, info.height, info.codec, rotation)


@dataclass
class Segment:
    index: int
    start: int  # pts of its first frame (input time base)
    end: int | None  # pts of the next segment's first frame; None: to the end
    warm: int  # pts of the first warm-up frame (tracked, output discarded)
    first_packet: int  # decode-order packet range [first_packet, last_packet)
    last_packet: int
    frames: int  # frames it owns
    warm_frames: int

    @property
    def name(self) -> str:
        return f"seg{self.index:04d}"


def plan_segments(index: VideoIndex, seconds: float | None, warmup: int = DEFAULT_WARMUP) -> list[Segment]:
    """Cut at the keyframes nearest to every ``seconds`` (see the module doc)."""
    pts, keys = index.pts, index.keys
    n = len(pts)
    if any(p is None for p in pts):
        # no timestamps to cut by: one segment, frames in decode order
        return [Segment(0, 0, None, 0, 0, n, n, 0)]
    order = sorted(pts)
    whole = Segment(0, order[0], None, order[0], 0, n, n, 0)
    if not seconds or seconds <= 0 or n < 2:
        return [whole]
    tb = index.time_base
    step = sorted(b - a for a, b in zip(order, order[1:]))[(n - 1) // 2] or 1
    duration = float((order[-1] - order[0] + step) * tb)
    if duration < 1.5 * seconds:
        return [whole]
    decode_at = {p: j for j, p in enumerate(pts)}
    key_pts = sorted(p for p, k in zip(pts, keys) if k)
    # a keyframe is a clean cut if every packet before it in decode order
    # shows an earlier frame
    prefix_max, m = [], None
    for p in pts:
        prefix_max.append(m)
        m = p if m is None else max(m, p)
    clean = [p for p in key_pts if p > order[0] and (prefix_max[decode_at[p]] or order[0]) < p]
    cuts: list[int] = []
    k = 1
    while k * seconds <= duration - 0.5 * seconds and clean:
        target = order[0] + Fraction(k * seconds).limit_denominator(1000) / tb
        c = min(clean, key=lambda p: (abs(p - target), p))
        if not cuts or c > cuts[-1]:
            cuts.append(c)
        k += 1
    if not cuts:
        return [whole]
    bounds = [order[0]] + cuts + [None]
    segs = []
    for i in range(len(bounds) - 1):
        start, end = bounds[i], bounds[i + 1]
        pos = bisect.bisect_left(order, start)
        endpos = n if end is None else bisect.bisect_left(order, end)
        wpos = max(0, pos - max(int(warmup), 0))
        warm = order[wpos]
        if i == 0:
            first = 0
        else:
            wkeys = [p for p in key_pts if p <= warm]
            first = decode_at[wkeys[-1]] if wkeys else 0
        if end is None:
            last = n
        else:
            j = decode_at[end]
            q = j + 1
            while q < n and pts[q] < end:  # leading pictures of an open GOP belong to this segment
                q += 1
            last = q if q > j + 1 else j
        segs.append(Segment(i, start, end, warm, first, last, endpos - pos, pos - wpos))
    return segs


def split_segments(src, segments: list[Segment], workdir) -> list[str]:
    """Copy each segment's packet range into ``workdir/segNNNN.in.nut``
    (stream copy, one demux pass); returns the paths."""
    import av

    os.makedirs(workdir, exist_ok=True)
    paths = [os.path.join(workdir, f"{s.name}.in.nut") for s in segments]
    with av.open(os.fspath(src)) as inp:
        vin = inp.streams.video[0]
        outs: dict[int, tuple] = {}
        try:
            j = 0
            nxt = 0  # next segment to open
            for p in inp.demux(vin):
                if p.size == 0 and p.dts is None:
                    continue
                while nxt < len(segments) and segments[nxt].first_packet <= j:
                    c = av.open(paths[nxt], "w", format="nut")
                    outs[nxt] = (c, c.add_stream_from_template(vin))
                    nxt += 1
                data = bytes(p)
                for i in list(outs):
                    s = segments[i]
                    if j >= s.last_packet:
                        outs.pop(i)[0].close()
                        continue
                    c, st = outs[i]
                    q = av.Packet(data)
                    q.pts, q.dts, q.time_base = p.pts, p.dts, p.time_base
                    if p.duration:
                        q.duration = p.duration
                    q.is_keyframe = p.is_keyframe
                    q.stream = st
                    c.mux(q)
                j += 1
        finally:
            for c, _ in outs.values():
                c.close()
    return paths


# ---------------------------------------------------------------------------
# the segment task (runs in a Ray worker, or directly)


def process_segment(spec: dict, data: bytes, source_model, avatar, report=None, people=None) -> dict:
    """Track, transfer, composite and encode one segment, through the
    streaming engine's loop (:func:`pyengine.video.pipeline.run`, as
    ``pyengine transfer``).

    ``spec``: the segment (``start``, ``end``, ``warm``, ``frames``), the
    input's time base (``tb``: ``[num, den]``), frame size and rate, the
    engine and encoder settings. ``data``: the segment's NUT bytes.
    ``avatar``: a built :class:`~pyengine.avatar.transfer.Avatar`. ``report(n)`` is
    called now and then with the frames done. ``people``: several people
    (``[(model, avatar), ...]``, the engine's ``people``) instead of
    ``source_model`` and ``avatar``. Returns the encoded mp4 bytes and counts.
    """
    from ..engine import Engine
    from ..errors import CorruptVideoError
    from ..video.io import VideoInfo
    from ..video.pipeline import run

    t0 = time.perf_counter()
    tb = Fraction(*spec["tb"])
    engine = Engine(
        people=people if people is not None else [(source_model, avatar)],
        options=TransferOptions(**spec["options"]), compositor=spec["compositor"], backend=spec["backend"],
    )
    with tempfile.TemporaryDirectory(prefix="pyengine-seg-") as td:
        src = os.path.join(td, "in.nut")
        with open(src, "wb") as f:
            f.write(data)
        clock = _SegmentClock(spec, *_segment_timing(src, spec))
        info = VideoInfo(
            width=spec["width"], height=spec["height"], time_base=tb,
            rate=Fraction(*spec["rate"]) if spec["rate"] else None, frames=0, codec=spec["codec"], container="mp4",
        )  # fmt: skip
        out_path = os.path.join(td, "out.mp4")
        last_report = time.perf_counter()

        def on_frame(n):
            nonlocal last_report
            if report is not None and time.perf_counter() - last_report > 0.5:
                report(n)
                last_report = time.perf_counter()

        stats = run(
            src, out_path, engine, codec=spec["codec"], crf=spec["crf"], preset=spec["preset"],
            max_pixels=spec["width"] * spec["height"], progress=False, output_info=info,
            timestamps=clock.output_pts, warmup=clock.is_warmup, on_frame=on_frame,
        )  # fmt: skip
        done = stats.frames_out
        if done != spec["frames"]:
            raise CorruptVideoError(
                f"segment {spec['index']}: decoded {done} of its {spec['frames']} frames", spec["label"]
            )
        with open(out_path, "rb") as f:
            encoded = f.read()
    if report is not None:
        report(done)
    return {
        "data": encoded, "frames": done, "warm_frames": stats.frames_warmup,
        "tracked": stats.stages["composite"].count,  # frames written with the avatar drawn in
        "wall_s": time.perf_counter() - t0, "pid": os.getpid(), "fit_backend": engine.tracker.backend,
    }  # fmt: skip


class _SegmentClock:
    """The segment's frames on the input's timeline: which are its own
    (written, with the input's pts), which warm the tracker up, which belong
    to a neighbour (left out)."""

    def __init__(self, spec: dict, seg_tb: Fraction, shift: Fraction):
        self.tb, self.seg_tb, self.shift = Fraction(*spec["tb"]), seg_tb, shift
        self.start, self.end, self.warm = spec["start"], spec["end"], spec["warm"]
        self.by_decode = spec["ordered_by_decode"]  # no timestamps: every frame is its own, in order
        self.label = spec["label"]

    def input_pts(self, frame) -> int:
        exact = Fraction(frame.pts) * self.seg_tb / self.tb - self.shift
        if exact.denominator != 1:
            from ..errors import CorruptVideoError

            raise CorruptVideoError(f"frame pts {frame.pts} does not map back to the input", self.label)
        return int(exact)

    def output_pts(self, frame) -> int | None:
        """The frame's pts in the input's time base; None: not this segment's."""
        if self.by_decode:
            return frame.pts
        pts = self.input_pts(frame)
        if pts < self.warm or (self.end is not None and pts >= self.end):
            return None
        return pts

    def is_warmup(self, frame) -> bool:
        return not self.by_decode and self.input_pts(frame) < self.start


def _segment_timing(path, spec) -> tuple[Fraction, Fraction]:
    """The segment file's time base, and how far its muxer shifted the
    timestamps (in input time-base units; NUT, like most muxers, moves a
    stream that starts with a negative dts up to 0): its first packet is the
    input's packet ``spec["first_pts"]``."""
    import av

    with av.open(path) as c:
        st = c.streams.video[0]
        for p in c.demux(st):
            if p.pts is None:
                break
            return st.time_base, Fraction(p.pts) * st.time_base / Fraction(*spec["tb"]) - spec["first_pts"]
        return st.time_base, Fraction(0)


# worker-side cache of built avatars: (model refs, transfer options, colour reference) -> Avatar
_AVATARS: dict = {}


def _attempt_number() -> int | None:
    """Which attempt of the running Ray task this is (1: the first; Ray counts
    up each time it runs the task again after its worker died), or None where
    this Ray does not tell."""
    try:
        import ray

        return int(ray._private.worker.global_worker.core_worker.get_current_task_attempt_number()) + 1
    except Exception:  # noqa: BLE001 - a private API: only the summary's attempt count needs it
        return None


def _ray_attempts(ray, error: BaseException, retries: int) -> int:
    """How many times a segment task that ended in ``error`` ran."""
    cause = getattr(error, "cause", None) or error
    n = getattr(cause, "pyengine_attempt", None)
    if isinstance(n, int) and n > 0:
        return n  # it raised, in that attempt
    if isinstance(error, ray.exceptions.WorkerCrashedError):
        return max(retries, 0) + 1  # every attempt's worker died
    return 1


def _ray_segment_task(spec, data, model_refs, reference, board):
    """The Ray task: fetch the models (once per worker), build the avatar
    (once per worker), process the segment. The result (or the error) carries
    Ray's attempt number: an attempt whose worker was killed, however early,
    is counted by the one that ends."""
    attempt = _attempt_number()
    try:
        out = _segment_task_body(spec, data, model_refs, reference, board)
    except Exception as e:
        try:
            e.pyengine_attempt = attempt
        except AttributeError:
            pass
        raise
    out["attempt"] = attempt
    return out


def _segment_task_body(spec, data, model_refs, reference, board):
    key = spec["key"]
    if board is not None:
        board.start.remote(key)  # the progress of this attempt starts from 0
    import ray

    from ..avatar.transfer import Avatar

    options = TransferOptions(**spec["options"])
    person_refs = model_refs if isinstance(model_refs, list) else [model_refs]  # one dict per person
    labels = spec["avatar_label"] if isinstance(spec["avatar_label"], list) else [spec["avatar_label"]]
    avatars = []
    for refs, label in zip(person_refs, labels, strict=True):
        cache_key = (tuple(sorted((c, r.hex()) for c, r in refs.items())), options, spec.get("reference_id"))
        avatar = _AVATARS.get(cache_key)
        if avatar is None:
            # one object per model: the avatar tells components that come from the
            # same subject (or from the source) by identity
            unique = {r.hex(): r for r in refs.values()}
            fetched = dict(zip(unique, ray.get(list(unique.values()))))
            models = {c: fetched[r.hex()] for c, r in refs.items()}
            source = models.pop("__source__")
            avatar = Avatar(source, models, reference=reference, label=label, **options.avatar_kwargs())
            if len(_AVATARS) >= 4 + len(person_refs):
                _AVATARS.pop(next(iter(_AVATARS)))
            _AVATARS[cache_key] = avatar
        avatars.append(avatar)

    def report(n):
        if board is not None:
            board.update.remote(key, n)

    out = process_segment(spec, data, None, None, report, people=[(a.source, a) for a in avatars])
    out["node"] = ray.util.get_node_ip_address()
    return out


class _ProgressBoard:
    """A tiny actor the tasks report to: frames done per segment, starts per segment."""

    def __init__(self):
        self.frames: dict = {}
        self.starts: dict = {}

    def start(self, key):
        self.starts[key] = self.starts.get(key, 0) + 1
        self.frames[key] = 0

    def update(self, key, n):
        self.frames[key] = n

    def snapshot(self):
        return self.frames, self.starts


# ---------------------------------------------------------------------------
# join


def join_segments(src, seg_paths: list[str], dst, rotation: float = 0.0, expected_pts=None) -> dict:
    """Remux the encoded segments' packets, in order, with ``src``'s audio
    and subtitle streams (stream copy) into ``dst`` (temporary name, renamed
    when complete). No re-encoding: the segments' codec headers must match."""
    import av

    from ..video.io import _EXT_FORMATS, _adts_config, _restream, _strip_adts

    dst = os.fspath(dst)
    ext = Path(dst).suffix.lower()
    fmt = _EXT_FORMATS.get(ext)
    headers = []
    for p in seg_paths:
        with av.open(p) as c:
            headers.append(bytes(c.streams.video[0].codec_context.extradata or b""))
    for i, h in enumerate(headers):
        if h != headers[0]:
            raise BatchError(
                f"segment {i}'s codec headers (SPS/PPS) differ from segment 0's: the encoder settings are not "
                "reproducible, cannot join without re-encoding",
                dst,
            )
    os.makedirs(os.path.dirname(dst) or ".", exist_ok=True)
    tmp = os.path.join(os.path.dirname(dst) or ".", f".{os.path.basename(dst)}.partial-{os.getpid()}{ext}")
    inp = av.open(os.fspath(src))
    segs = [av.open(p) for p in seg_paths]
    out = None
    try:
        others = [s for s in inp.streams if s.type in ("audio", "subtitle")]
        out = av.open(tmp, "w", format=fmt)
        vout = out.add_stream_from_template(segs[0].streams.video[0])
        if rotation:
            vout.set_display_rotation(rotation)
        smap, strip = {}, set()
        adts = {s.index for s in others if s.codec_context.name == "aac" and not s.codec_context.extradata}
        asc: dict[int, bytes] = {}
        if adts and fmt != "mpegts":
            # the container header needs the AudioSpecificConfig of ADTS streams
            with av.open(os.fspath(src)) as peek:
                for p in peek.demux([peek.streams[i] for i in adts]):
                    cfg = _adts_config(bytes(p)) if p.size else None
                    if cfg is not None:
                        asc.setdefault(p.stream.index, cfg)
                    if len(asc) == len(adts):
                        break
        for s in others:
            try:
                o = out.add_stream_from_template(s)
            except (av.error.FFmpegError, ValueError) as e:
                print(f"pyengine: warning: cannot copy {s.type} stream {s.index} into {fmt}: {e}", file=sys.stderr)
                continue
            if s.index in asc:
                o.codec_context.extradata = asc[s.index]
            if s.codec_context.name == "aac" and fmt != "mpegts":
                strip.add(s.index)
            smap[s.index] = o

        def video():
            last = None
            for c in segs:
                st = c.streams.video[0]
                for p in c.demux(st):
                    if p.size == 0 and p.dts is None:
                        continue
                    dts = p.dts if p.dts is not None else p.pts
                    t = Fraction(dts) * st.time_base
                    if last is not None and t <= last:  # keep dts strictly increasing across a cut
                        dts = int(last / st.time_base) + 1
                        if p.pts is not None and dts > p.pts:
                            raise BatchError("segments overlap in time: cannot join", dst)
                        p.dts = dts
                        t = Fraction(dts) * st.time_base
                    last = t
                    yield t, 0, p

        def rest():
            if not smap:
                return
            for p in inp.demux([inp.streams[i] for i in smap]):
                if p.dts is None:
                    continue
                yield Fraction(p.dts) * p.time_base, 1, p

        count, seen_pts = 0, []
        for _, kind, p in heapq.merge(video(), rest(), key=lambda x: (x[0], x[1])):
            if kind == 0:
                seen_pts.append(Fraction(p.pts) * p.time_base)
                p.stream = vout
                out.mux(p)
                count += 1
            else:
                o = smap[p.stream.index]
                out.mux(_strip_adts(p, o) if p.stream.index in strip else _restream(p, o))
        out.close()
        out = None
    except BaseException:
        if out is not None:
            try:
                out.close()
            except Exception:  # noqa: BLE001 - the original error matters
                pass
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finally:
        inp.close()
        for c in segs:
            c.close()
    if expected_pts is not None:
        want = sorted(expected_pts)
        if sorted(seen_pts) != want:
            os.unlink(tmp)
            raise BatchError(f"joined output has {len(seen_pts)} frames / timestamps, the input {len(want)}", dst)
    os.replace(tmp, dst)
    return {"frames": count}


# ---------------------------------------------------------------------------
# rerun records


def _stat(path) -> list | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return [st.st_size, st.st_mtime_ns]


def _fingerprint(job: Job) -> dict:
    d = asdict(job)
    d.pop("line")
    d["input_stat"] = _stat(job.input) if "://" not in job.input else None
    d["source_stat"] = _stat(job.source)
    if len(job.people) > 1:
        d["people_stat"] = [_stat(m) for m, _ in job.people]
    return d


def _record_path(outdir: Path, job: Job) -> Path:
    return outdir / STATE_DIR / "done" / f"{job.key}.json"


def is_complete(outdir: Path, job: Job) -> bool:
    """Whether ``job``'s output is complete from an earlier run with the same
    settings and input."""
    rec = _record_path(outdir, job)
    try:
        d = json.loads(rec.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return d.get("fingerprint") == _fingerprint(job) and d.get("output_stat") == _stat(job.output)


def _write_record(outdir: Path, job: Job, extra: dict) -> None:
    rec = _record_path(outdir, job)
    rec.parent.mkdir(parents=True, exist_ok=True)
    tmp = rec.with_suffix(".tmp")
    tmp.write_text(json.dumps({"fingerprint": _fingerprint(job), "output_stat": _stat(job.output), **extra}))
    os.replace(tmp, rec)


# ---------------------------------------------------------------------------
# the driver


@dataclass
class _JobState:
    job: Job
    base_spec: dict = field(default_factory=dict)
    refs: dict = field(default_factory=dict)
    reference: object = None
    status: str = "pending"  # pending, running, done, skipped, failed
    error: str | None = None
    index: VideoIndex | None = None
    segments: list = field(default_factory=list)
    seg_inputs: list = field(default_factory=list)
    seg_outputs: dict = field(default_factory=dict)
    seg_results: dict = field(default_factory=dict)
    submissions: dict = field(default_factory=dict)  # segment -> times the driver submitted it
    attempts: dict = field(default_factory=dict)  # segment -> times it ran (Ray's retries included)
    frames: int = 0
    t0: float = 0.0
    wall_s: float = 0.0
    workdir: str = ""

    def summary(self) -> dict:
        d = {
            "line": self.job.line, "input": self.job.input, "output": self.job.output, "status": self.status,
            "error": self.error, "frames": self.frames, "segments": len(self.segments),
        }  # fmt: skip
        if self.seg_results:
            d["tracked"] = sum(r["tracked"] for r in self.seg_results.values())
            d["task_attempts"] = sum(self.attempts.values())
            d["nodes"] = sorted({r.get("node") for r in self.seg_results.values() if r.get("node")})
            d["fit_backends"] = sorted({r.get("fit_backend") for r in self.seg_results.values()} - {None})
        if self.status == "done":
            d["wall_s"] = round(self.wall_s, 3)
            d["fps"] = round(self.frames / self.wall_s, 2) if self.wall_s > 0 else None
        return d


def _import_ray():
    try:
        import ray
    except ImportError:
        raise MissingExtraError(
            "pyengine batch needs Ray: install it with  pip install 'pyengine[ray]'  (or pip install ray)"
        ) from None
    return ray


def _error_text(e: BaseException) -> str:
    return str(e) if isinstance(e, PyengineError) else f"{type(e).__name__}: {e}"


def run_batch(
    manifest,
    outdir,
    *,
    ray_address: str | None = None,
    num_cpus: int | None = None,
    segment_seconds: float | None = DEFAULT_SEGMENT_SECONDS,
    warmup: int = DEFAULT_WARMUP,
    retries: int = 2,
    force: bool = False,
    progress: bool | None = None,
    max_pixels: int | None = None,
    ray_temp_dir: str | None = None,
    summary_path: str | None = None,
) -> dict:
    """Run a manifest's jobs on Ray; returns (and writes) the summary.

    Uses the Ray connection of this process if there is one; otherwise joins
    ``ray_address`` or starts a local Ray with ``num_cpus`` (default: this
    machine's cores) and shuts it down at the end.
    """
    t_start = time.perf_counter()
    outdir = Path(outdir).resolve()
    jobs = parse_manifest(manifest, outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    states = [_JobState(j) for j in jobs]
    for st in states:
        if not force and is_complete(outdir, st.job):
            st.status = "skipped"
    if progress is None:
        progress = sys.stderr.isatty()
    todo = [st for st in states if st.status == "pending"]
    ray_info: dict = {}
    started_ray = False
    if todo:
        if ray_address is None and "ray" not in sys.modules:
            # a local Ray needs no other machine to reach it: keep it on loopback,
            # and send no usage reports (set these variables to override)
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        ray = _import_ray()
        if not ray.is_initialized():
            kw: dict = {"include_dashboard": False, "log_to_driver": True}
            if ray_address is None:
                kw["address"] = "local"
                kw["num_cpus"] = num_cpus or os.cpu_count() or 1
                if ray_temp_dir:
                    kw["_temp_dir"] = ray_temp_dir
            else:
                kw["address"] = ray_address
            try:
                ray.init(**kw)
            except (ConnectionError, ValueError, RuntimeError) as e:
                raise BatchError(f"cannot start or join Ray ({ray_address or 'local'}): {e}") from None
            started_ray = True
        try:
            ray_info = _drive(ray, todo, outdir, segment_seconds, warmup, retries, progress, max_pixels)
        finally:
            if started_ray:
                ray.shutdown()
    wall = time.perf_counter() - t_start
    done = [s for s in states if s.status == "done"]
    frames = sum(s.frames for s in done)
    summary = {
        "manifest": os.path.abspath(os.fspath(manifest)),
        "outdir": os.fspath(outdir),
        "jobs": len(states),
        "done": len(done),
        "skipped": sum(s.status == "skipped" for s in states),
        "failed": sum(s.status == "failed" for s in states),
        "segments": sum(len(s.segments) for s in done),
        "frames": frames,
        "wall_s": round(wall, 3),
        "fps": round(frames / wall, 2) if wall > 0 and frames else None,
        "segment_seconds": segment_seconds,
        "warmup_frames": warmup,
        **ray_info,
        "results": [s.summary() for s in states],
    }
    path = Path(summary_path) if summary_path else outdir / SUMMARY_NAME
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=1))
    os.replace(tmp, path)
    summary["summary_path"] = os.fspath(path)
    return summary


def _drive(ray, todo, outdir, segment_seconds, warmup, retries, progress, max_pixels) -> dict:
    """Prepare jobs lazily, keep the cluster busy with segment tasks, join
    finished jobs. Mutates the job states."""
    import shutil

    from ..aam.model import load_model
    from ..avatar.colour import load_reference
    from ..avatar.spec import SOURCE, parse_avatar_spec, resolve_subject, spec_label

    cpus = int(ray.cluster_resources().get("CPU", 1)) or 1
    window = cpus + 1  # tasks in flight: every CPU busy, one queued, the object store not flooded
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    board = ray.remote(num_cpus=0)(_ProgressBoard).remote()
    task = ray.remote(num_cpus=1, max_retries=max(retries, 0))(_ray_segment_task)
    model_refs: dict[str, object] = {}  # real path -> ObjectRef (each model shipped once)
    ref_refs: dict[str, object] = {}

    def put_model(path):
        rp = os.path.realpath(path)
        if rp not in model_refs:
            model_refs[rp] = ray.put(load_model(rp))
        return model_refs[rp]

    def fail(st: _JobState, e: BaseException | str) -> None:
        st.status = "failed"
        st.error = e if isinstance(e, str) else _error_text(e)
        for r, (s2, _) in list(in_flight.items()):
            if s2 is st:
                ray.cancel(r, force=False)
                in_flight.pop(r)
        pending[:] = [(s2, i) for s2, i in pending if s2 is not st]
        if st.workdir:
            shutil.rmtree(st.workdir, ignore_errors=True)
        say(progress, f"pyengine batch: job line {st.job.line} failed: {st.error}")

    def prepare(st: _JobState) -> None:
        job = st.job
        st.t0 = time.perf_counter()
        st.status = "running"
        try:
            person_refs, labels = [], []
            for source_path, spec_text in job.people or [(job.source, job.avatar)]:
                subject_dir = job.subjects or os.path.dirname(os.path.abspath(source_path))
                parts = parse_avatar_spec(spec_text)
                refs = {"__source__": put_model(source_path)}
                for c, name in parts.items():
                    refs[c] = refs["__source__"] if name == SOURCE else put_model(resolve_subject(name, subject_dir))
                person_refs.append(refs)
                labels.append(spec_label({c: (Path(source_path).stem if v == SOURCE else v) for c, v in parts.items()}))
            reference = None
            if job.options.color_reference:
                rp = os.path.realpath(job.options.color_reference)
                if rp not in ref_refs:
                    ref_refs[rp] = ray.put(load_reference(rp))
                reference = ref_refs[rp]
            index = scan(job.input, max_pixels)
            segs = plan_segments(index, segment_seconds, warmup)
            st.index, st.segments = index, segs
            st.workdir = os.fspath(outdir / STATE_DIR / "work" / job.key)
            shutil.rmtree(st.workdir, ignore_errors=True)
            st.seg_inputs = split_segments(job.input, segs, st.workdir)
            label = labels[0] if len(labels) == 1 else labels
            st.base_spec = {
                "tb": [index.time_base.numerator, index.time_base.denominator],
                "rate": [index.rate.numerator, index.rate.denominator] if index.rate else None,
                "width": index.width, "height": index.height, "codec": job.codec, "crf": job.crf,
                "preset": job.preset, "options": job.options.as_dict(), "compositor": job.compositor,
                "backend": job.backend, "label": job.input, "avatar_label": label,
                "ordered_by_decode": any(p is None for p in index.pts),
                "reference_id": job.options.color_reference,
            }  # fmt: skip
            st.refs, st.reference = person_refs[0] if len(person_refs) == 1 else person_refs, reference
        except Exception as e:  # noqa: BLE001 - the job fails, the batch goes on
            fail(st, e)
            return
        pending.extend((st, i) for i in range(len(segs)))

    def submit(st: _JobState, i: int) -> None:
        s = st.segments[i]
        first_pts = st.index.pts[s.first_packet]
        spec = {**st.base_spec, "index": i, "start": s.start, "end": s.end, "warm": s.warm, "frames": s.frames,
                "first_pts": 0 if first_pts is None else first_pts, "key": f"{st.job.key}/{i}"}  # fmt: skip
        with open(st.seg_inputs[i], "rb") as f:
            data = ray.put(f.read())
        st.submissions[i] = st.submissions.get(i, 0) + 1
        st.attempts[i] = st.attempts.get(i, 0) + 1  # Ray's retries of it are added when it ends
        in_flight[task.remote(spec, data, st.refs, st.reference, board)] = (st, i)

    def finish(st: _JobState) -> None:
        try:
            outs = [st.seg_outputs[i] for i in range(len(st.segments))]
            expected = None
            if not st.base_spec["ordered_by_decode"]:
                expected = [Fraction(p) * st.index.time_base for p in st.index.pts]
            join_segments(st.job.input, outs, st.job.output, st.index.rotation, expected)
            st.frames = sum(r["frames"] for r in st.seg_results.values())
            st.status = "done"
            st.wall_s = time.perf_counter() - st.t0
            _write_record(outdir, st.job, {"frames": st.frames, "segments": len(st.segments)})
        except Exception as e:  # noqa: BLE001
            fail(st, e)
            return
        shutil.rmtree(st.workdir, ignore_errors=True)

    pending: list = []
    in_flight: dict = {}
    queue = list(todo)
    last_bar = 0.0
    frames_done_final = 0
    bar = Progress(None, progress, label="batch")
    try:
        while queue or pending or in_flight:
            while len(in_flight) < window and (pending or queue):
                if not pending:
                    prepare(queue.pop(0))
                    continue
                st, i = pending.pop(0)
                submit(st, i)
            if not in_flight:
                continue
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
            for r in ready:
                st, i = in_flight.pop(r)
                try:
                    res = ray.get(r)
                except Exception as e:  # noqa: BLE001
                    cause = getattr(e, "cause", None) or e
                    st.attempts[i] += _ray_attempts(ray, e, retries) - 1
                    if isinstance(cause, PyengineError) or st.submissions.get(i, 0) > retries:
                        fail(st, cause)
                    else:
                        pending.insert(0, (st, i))
                    continue
                st.attempts[i] += (res.pop("attempt", None) or 1) - 1
                path = os.path.join(st.workdir, f"{st.segments[i].name}.out.mp4")
                with open(path, "wb") as f:
                    f.write(res.pop("data"))
                st.seg_outputs[i] = path
                st.seg_results[i] = res
                frames_done_final += res["frames"]
                if len(st.seg_outputs) == len(st.segments):
                    finish(st)
            now = time.perf_counter()
            if progress and now - last_bar > 0.5:
                last_bar = now
                _progress_update(bar, ray, board, todo, frames_done_final)
    except BaseException:
        for r in in_flight:
            ray.cancel(r, force=True)
        raise
    finally:
        frames_map, starts = ({}, {})
        try:
            frames_map, starts = ray.get(board.snapshot.remote(), timeout=10)
        except Exception:  # noqa: BLE001 - only for the attempt counts
            pass
        for st in todo:
            # the attempts that reported their start: a lower bound, for a Ray
            # that does not tell a task its attempt number (see _ray_attempts)
            for i in range(len(st.segments)):
                n = starts.get(f"{st.job.key}/{i}")
                if n:
                    st.attempts[i] = max(st.attempts.get(i, 0), n)
        ray.kill(board)
    _progress_update(bar, ray, None, todo, frames_done_final, force=True)
    bar.close()
    return {
        "ray": {
            "address": ray.get_runtime_context().gcs_address,
            "cpus": cpus,
            "nodes": sorted(n["NodeManagerAddress"] for n in nodes),
        },
        "models_shipped": len(model_refs),
    }


def _progress_update(bar: Progress, ray, board, todo, frames_final, force: bool = False) -> None:
    """The batch's progress: frames done (the tasks' reports between their
    results), with jobs and segments done as the status."""
    if not bar.enabled:
        return
    frames = frames_final
    if board is not None:
        try:
            fm, _ = ray.get(board.snapshot.remote(), timeout=2)
            frames = max(frames, sum(fm.values()))
        except Exception:  # noqa: BLE001 - progress is best effort
            pass
    jobs_done = sum(s.status == "done" for s in todo)
    failed = sum(s.status == "failed" for s in todo)
    segs = sum(len(s.segments) for s in todo)
    segs_done = sum(len(s.seg_outputs) for s in todo)
    bar.set_total(sum(sum(x.frames for x in s.segments) for s in todo if s.segments) or None)
    status = f"jobs {jobs_done}/{len(todo)}" + (f" ({failed} failed)" if failed else "")
    status += f", segments {segs_done}/{segs}"
    bar.update(frames, status=status, force=force)
