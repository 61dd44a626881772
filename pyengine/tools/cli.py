"""Command line: ``pyengine COMMAND ...``.

Each command lives in a small ``cmd_*`` function that parses nothing itself;
errors a user can act on are :class:`~pyengine.errors.PyengineError` and end
as one line on stderr with the error's exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys

# One BLAS thread per stage thread: the pipeline already runs its stages in
# parallel, and multi-threaded OpenBLAS calls on small products stall under
# load (set before numpy is first imported; the user's own setting wins).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from .. import __version__, options
from ..errors import PyengineError

COMMANDS: dict = {}


def command(name: str, help: str, configure):
    """Register ``fn(args)`` as subcommand ``name``; ``configure(parser)`` adds its options.

    Stage modules are imported inside each command so ``--help`` stays fast.
    """

    def deco(fn):
        COMMANDS[name] = (help, configure, fn)
        return fn

    return deco


# ---------------------------------------------------------------------- demo
def _demo_args(p):
    p.add_argument("-o", "--outdir", default="demo_out", help="where to write everything (default demo_out)")
    p.add_argument("--frames", type=int, default=150, help="frames of each performance video (default 150)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


@command("demo", "run the whole job on the built-in demo data (the README's first command)", _demo_args)
def cmd_demo(args):
    from .demo import run_demo

    run_demo(args.outdir, n_frames=args.frames, quiet=args.quiet)


# ----------------------------------------------------------------- demo-data
def _demo_data_args(p):
    p.add_argument("outdir", help="directory to write the subjects into")
    p.add_argument("--images", type=int, default=16, help="training images per subject (default 16)")
    p.add_argument("--frames", type=int, default=150, help="frames of each performance video (default 150)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress output")


@command("demo-data", "write the synthetic demo subjects: training images + .pts, performance videos", _demo_data_args)
def cmd_demo_data(args):
    from .synth import write_demo_data

    write_demo_data(args.outdir, n_images=args.images, n_frames=args.frames, seed=args.seed, quiet=args.quiet)


# --------------------------------------------------------------------- train
def _train_args(p):
    p.add_argument("directory", nargs="?", default=None,
                   help="directory of images (png/jpg/ppm) with a .pts beside each (or use --from-video)")  # fmt: skip
    p.add_argument("--from-video", metavar="VIDEO", default=None,
                   help="annotate a clip of the subject automatically (as pyengine annotate), then train")  # fmt: skip
    p.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    p.add_argument("--frames", type=int, default=None, help="with --from-video: training frames to pick (default 16)")
    p.add_argument("--annotations", metavar="DIR", default=None,
                   help="with --from-video: where to write the annotated frames (default MODEL_frames/ beside "
                   "the model); check its preview.png, correct any .pts, retrain with pyengine train DIR")  # fmt: skip
    _annotate_common_args(p, "with --from-video: ")
    p.add_argument("--variance", type=float, default=0.98, help="retained variance (default 0.98)")
    p.add_argument("--shape-modes", type=int, default=None, help="cap on fitting shape modes")
    p.add_argument("--appearance-modes", type=int, default=None, help="cap on fitting appearance modes")
    p.add_argument("--levels", type=int, default=2, help="fitting pyramid levels, each half the size (default 2)")
    p.add_argument("--pixels", type=int, default=10000, help="fine-level reference-frame pixels (default 10000)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _annotate_common_args(p, prefix=""):
    p.add_argument("--detector", default="dlib", help=f"{prefix}landmark detector (default dlib; pip install "
                   "'pyengine[annotate]')")  # fmt: skip
    p.add_argument("--step", type=int, default=None,
                   help=f"{prefix}detect on every STEP-th frame (default 1; more over 600 frames)")  # fmt: skip
    p.add_argument("--no-refine", action="store_true",
                   help=f"{prefix}keep the detector's landmarks (no AAM refinement)")  # fmt: skip
    p.add_argument("--person", metavar="IMAGE", default=None,
                   help=f"{prefix}the person to model, in a photo (default: who is seen in most frames)")  # fmt: skip
    p.add_argument("--list-people", action="store_true",
                   help=f"{prefix}print who is in the clip (frames each) and write a crop each to people.png; "
                   "train nothing")  # fmt: skip
    _backend_args(p)


def _list_people(video, outdir, args) -> None:
    from .annotate import PEOPLE_NAME, _write_png, describe_people, people_sheet, scan_people

    scan = scan_people(video, detector=args.detector, step=args.step, progress=not args.quiet)
    print(describe_people(scan))
    if scan.people:
        os.makedirs(outdir, exist_ok=True)
        path = os.path.join(outdir, PEOPLE_NAME)
        _write_png(path, people_sheet(video, scan))
        print(f"crops: {path}")


@command("train", "train a person-specific AAM from annotated images (or from a video clip: --from-video)", _train_args)
def cmd_train(args):
    from ..aam.model import TrainingConfig, save_model, train
    from ..errors import UsageError

    if (args.directory is None) == (args.from_video is None):
        raise UsageError("give either a training DIRECTORY or --from-video VIDEO (exactly one)")
    if args.from_video is None and (args.frames is not None or args.annotations is not None or args.step is not None
                                    or args.person is not None or args.list_people):  # fmt: skip
        raise UsageError("--frames, --annotations, --step, --person and --list-people go with --from-video")
    cfg = TrainingConfig(
        variance=args.variance,
        max_shape_modes=args.shape_modes,
        max_appearance_modes=args.appearance_modes,
        n_levels=args.levels,
        target_pixels=args.pixels,
    )
    cfg.validate()
    if args.from_video is not None:
        from .annotate import DEFAULT_FRAMES, annotate_video

        outdir = args.annotations or os.path.splitext(args.output)[0] + "_frames"
        if args.list_people:
            _list_people(args.from_video, outdir, args)
            return
        ann = annotate_video(
            args.from_video, outdir, n_frames=DEFAULT_FRAMES if args.frames is None else args.frames,
            detector=args.detector, step=args.step, refine=not args.no_refine, cfg=cfg, backend=args.backend,
            device=args.device, progress=not args.quiet, person=args.person,
        )  # fmt: skip
        model = ann.model
        if model is None:  # --no-refine: train once on the detector's landmarks
            model = train(ann.images, ann.shapes, cfg, name_hint=ann.name, progress=not args.quiet, names=ann.names)
            model.identity = ann.identity
    else:
        from .annotate import load_training_dir

        images, shapes, names = load_training_dir(args.directory)
        model = train(images, shapes, cfg, name_hint=args.directory, progress=not args.quiet, names=names)
    save_model(model, args.output)
    if not args.quiet:
        print(f"wrote {args.output}", file=sys.stderr)


# ------------------------------------------------------------------ annotate
def _annotate_args(p):
    p.add_argument("video", help="a clip of the subject (a file): their range of expressions and poses")
    p.add_argument("-o", "--outdir", required=True, help="directory to write NNN.png + NNN.pts, preview.png")
    p.add_argument("--frames", type=int, default=16, help="frames to pick, covering its expressions (default 16)")
    _annotate_common_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress output")


@command("annotate", "landmark a clip automatically: pick frames covering its expressions, write .png + .pts",
         _annotate_args)  # fmt: skip
def cmd_annotate(args):
    from .annotate import annotate_video

    if args.list_people:
        _list_people(args.video, args.outdir, args)
        return
    ann = annotate_video(
        args.video, args.outdir, n_frames=args.frames, detector=args.detector, step=args.step,
        refine=not args.no_refine, backend=args.backend, device=args.device, progress=not args.quiet,
        person=args.person,
    )  # fmt: skip
    if not args.quiet:
        print(f"wrote {len(ann.names)} annotated frames to {args.outdir} (check {args.outdir}/preview.png)",
              file=sys.stderr)  # fmt: skip


# ------------------------------------------------------------------- inspect
def _inspect_args(p):
    p.add_argument("model", help="model file")
    p.add_argument("--json", action="store_true", help="machine-readable output")


@command("inspect", "describe a model file: components, modes, variance kept, frame sizes", _inspect_args)
def cmd_inspect(args):
    from ..aam.model import describe, load_model

    m = load_model(args.model)
    print(describe(m, as_json=args.json))


# --------------------------------------------------------------------- sheet
def _sheet_args(p):
    p.add_argument("--source", required=True, help="model file of the person in the video")
    p.add_argument("--video", required=True, help="video of the source person")
    p.add_argument(
        "--avatars",
        required=True,
        nargs="+",
        metavar="SPEC",
        help="avatar specs, e.g. ogre or face=ogre,mouth=goblin,nose=ogre,eyes=joker "
        "(names are NAME.npz in --subjects, or model paths; 'source' is the source's own model)",
    )
    p.add_argument("-o", "--output", required=True, help="image to write (.png)")
    p.add_argument("--subjects", default=None, help="directory of subject models (default: the source model's)")
    p.add_argument(
        "--landmarks",
        default=None,
        help="per-frame landmarks as JSON lines {frame, pts}, e.g. from pyengine track "
        "(default: performance.jsonl beside the video, else track the video)",
    )
    p.add_argument("--frames", type=int, default=5, help="source frames (columns), picked for variety (default 5)")
    options.add_arguments(p, only=("color", "color_reference", "color_face"))
    p.add_argument("--cell-height", type=int, default=200, help="height of each cell in pixels (default 200)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


@command("sheet", "contact sheet: source frames, then each avatar reshaped and cloned (paper Figs. 5-9)", _sheet_args)
def cmd_sheet(args):
    import os

    from ..aam.model import load_model
    from ..avatar.colour import load_reference
    from ..errors import UsageError
    from .sheet import make_sheet, read_landmarks_jsonl, write_sheet

    source = load_model(args.source)
    subjects = args.subjects if args.subjects is not None else os.path.dirname(os.path.abspath(args.source))
    opts = options.TransferOptions.from_args(args)
    reference = None if opts.color_reference is None else load_reference(opts.color_reference)
    marks = read_landmarks_jsonl(args.landmarks) if args.landmarks else None
    if not 16 <= args.cell_height <= 2000:
        raise UsageError(f"--cell-height must be 16..2000, got {args.cell_height}")
    img = make_sheet(
        source,
        args.video,
        args.avatars,
        subject_dir=subjects,
        landmarks=marks,
        n_frames=args.frames,
        colour_method=opts.color,
        reference=reference,
        cell_height=args.cell_height,
        color_face=opts.color_face,
    )
    write_sheet(args.output, img)
    if not args.quiet:
        print(f"wrote {args.output} ({img.shape[1]}x{img.shape[0]})", file=sys.stderr)


# ----------------------------------------------------------------------- fit
def _backend_args(p):
    p.add_argument(
        "--backend", choices=["auto", "opencl", "numpy"], default="auto",
        help="fitting backend (default auto: OpenCL when a device exists, else numpy; opencl with none: exit 17)",
    )  # fmt: skip
    p.add_argument("--device", default=None, help="OpenCL platform/device by name (default: $PYENGINE_OPENCL)")


def _fit_args(p):
    p.add_argument("model", help="model file")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="images to fit (png/jpg/ppm)")
    p.add_argument("--init", nargs="+", metavar="PTS", help="starting shapes (.pts/.ljson), one per image")
    p.add_argument("-o", "--outdir", required=True, help="directory for the fitted OUTDIR/<image stem>.pts")
    p.add_argument("--json", action="store_true", help="print one JSON object per image")
    p.add_argument("--max-iters", type=int, default=30, help="iterations per pyramid level (default 30)")
    _backend_args(p)


@command("fit", "fit a model to images (from detection or --init shapes), write .pts", _fit_args)
def cmd_fit(args):
    import json
    import os
    import time

    from ..aam.detect import detect, initial_shape
    from ..aam.fit import Fitter
    from ..aam.landmarks import read_landmarks, write_pts
    from ..aam.model import load_model, read_image
    from ..errors import NoFaceError, UsageError

    if args.init and len(args.init) != len(args.images):
        raise UsageError(f"--init gives {len(args.init)} shapes for {len(args.images)} images (one per image)")
    stems = [os.path.splitext(os.path.basename(p))[0] for p in args.images]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise UsageError(f"two images share the stem {dup[0]!r}: their .pts would overwrite each other")
    model = load_model(args.model)
    inits = [read_landmarks(p) for p in args.init] if args.init else None
    os.makedirs(args.outdir, exist_ok=True)
    fitter = Fitter(model, backend=args.backend, device=args.device, max_iters=args.max_iters)
    missed = []
    for i, (path, stem) in enumerate(zip(args.images, stems)):
        image = read_image(path)
        t0 = time.perf_counter()
        if inits is not None:
            start = inits[i]
        else:
            boxes = detect(image)
            if len(boxes) == 0:
                missed.append(path)
                if args.json:
                    print(json.dumps({"image": path, "error": "no face detected"}), flush=True)
                continue
            start = initial_shape(model, boxes[0])
        t1 = time.perf_counter()
        r = fitter.fit(image, start)
        ms = 1000 * (time.perf_counter() - t1)
        write_pts(os.path.join(args.outdir, stem + ".pts"), r.shape)
        if args.json:
            rec = {
                "image": path, "ms": round(ms, 3), "iterations": r.iterations, "quality": round(r.quality, 5),
                "converged": r.converged, "detect_ms": None if inits is not None else round(1000 * (t1 - t0), 3),
                "backend": fitter.backend,
            }  # fmt: skip
            print(json.dumps(rec), flush=True)
    if missed:
        raise NoFaceError(f"no face detected in {len(missed)} of {len(args.images)} images (first: {missed[0]})")


# --------------------------------------------------------------------- track
def _track_args(p):
    p.add_argument("model", help="model file")
    p.add_argument("video", help="video file (or - for stdin)")
    p.add_argument("-o", "--output", required=True, help="landmarks to write, one JSON line per frame (.jsonl)")
    options.add_arguments(p, only=("smoothing",))
    p.set_defaults(smoothing=0.0)  # tracking alone: raw fits unless asked
    p.add_argument("--max-quality", type=float, default=None,
                   help="fits with a larger residual fail (default: the model's calibrated threshold)")  # fmt: skip
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _backend_args(p)


@command("track", "track the face through a video, write landmarks per frame as JSON lines", _track_args)
def cmd_track(args):
    from ..aam.model import load_model
    from ..engine import track_video

    smoothing = options.TransferOptions.from_args(args).smoothing
    model = load_model(args.model)
    mq = args.max_quality  # None: the model's calibrated threshold
    summary = track_video(
        model, args.video, args.output, backend=args.backend, device=args.device, smoothing=smoothing,
        max_quality=mq, quiet=args.quiet, max_frames=args.max_frames,
    )  # fmt: skip
    if not args.quiet:
        print(
            f"wrote {args.output}: {summary['tracked']}/{summary['frames']} frames tracked, "
            f"{summary['fps']} fps ({summary['backend']})",
            file=sys.stderr,
        )


# ------------------------------------------------------------------ transfer
def _transfer_args(p):
    p.add_argument("input", help="input video: a file, a URL (udp://, rtmp://, rtsp://, http://, ...), a camera "
                   "/dev/videoN, or - for stdin (mpegts / matroska / fragmented mp4)")  # fmt: skip
    p.add_argument("-o", "--output", required=True, help="output video file, a URL (udp://, rtmp://: mpegts / flv), "
                   "a v4l2loopback /dev/videoN, or - for stdout (see --format)")  # fmt: skip
    p.add_argument("--source", default=None, help="the source person's model file")
    p.add_argument("--avatar", default=None, help="avatar spec: ogre, or face=ogre,mouth=goblin,nose=ogre,eyes=joker")
    p.add_argument("--map", action="append", default=None, metavar="MODEL.npz=SPEC",
                   help="several people: each model's person gets that avatar (repeat; instead of --source and "
                   "--avatar); everyone else stays as they are")  # fmt: skip
    p.add_argument("--subjects", default=None, help="directory of subject models NAME.npz (default: the source's)")
    options.add_arguments(p)
    p.add_argument("--codec", default=None, help="video encoder (default libx264; rawvideo to a /dev/videoN)")
    p.add_argument("--crf", type=int, default=None, help="encoder quality (libx264: 0-51)")
    p.add_argument("--preset", default=None, help="encoder preset (libx264: ultrafast ... veryslow)")
    p.add_argument("--format", default=None, help="output container for -o - or a URL: mpegts (default), matroska, "
                   "mp4 or flv (rtmp://)")  # fmt: skip
    p.add_argument("--input-format", default=None, help="force the input container format (e.g. for a pipe)")
    p.add_argument("--compositor", default="native", help="native (default), a native backend name, or reference")
    p.add_argument("--max-pixels", type=int, default=None, help="largest frame accepted, in pixels (default 1920*1080)")
    p.add_argument("--keep-partial", action="store_true", help="on error keep a valid file up to the last frame")
    p.add_argument("--stats", default=None, metavar="FILE.json", help="write per-stage timings and tracking counts")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _backend_args(p)
    g = p.add_argument_group("live streams")
    g.add_argument("--live", action=argparse.BooleanOptionalAction, default=None,
                   help="live mode: no encoder lookahead/B-frames, 2-frame queues, --behind policy, latency in "
                   "--stats, the input's end (EOF, timeout, disconnect) ends the output cleanly (default: on for "
                   "udp/rtp/tcp/rtmp/rtsp/srt inputs and /dev/videoN cameras; off for files, http, stdin)")  # fmt: skip
    g.add_argument("--behind", default="drop", choices=("drop", "pass", "wait"),
                   help="live: a frame arriving more than --late-ms behind the stream: drop (not written; default), "
                   "pass (written without the avatar) or wait (processed anyway, latency grows)")  # fmt: skip
    g.add_argument("--late-ms", type=float, default=100.0, help="live: how late a frame may be (default 100)")
    g.add_argument("--timeout", type=float, default=5.0,
                   help="live: seconds without input that end the stream (default 5)")  # fmt: skip
    g.add_argument("--open-timeout", type=float, default=30.0,
                   help="live: seconds to wait for the stream to start (default 30)")  # fmt: skip


def parse_map(value: str) -> tuple[str, str]:
    """``MODEL.npz=SPEC`` -> ``(model path, avatar spec)`` (split after ``.npz`` when the spec has
    ``=`` of its own: ``alice.npz=face=ogre,mouth=goblin``)."""
    from ..errors import UsageError

    k = value.lower().find(".npz=")
    model, spec = (value[: k + 4], value[k + 5 :]) if k >= 0 else value.partition("=")[::2]
    if not model or not spec:
        raise UsageError(f"--map {value!r}: expected MODEL.npz=AVATAR_SPEC")
    return model, spec


def transfer_people(source, avatar, maps) -> list[tuple[str, str]]:
    """The (model, avatar spec) pairs of ``transfer``: ``--source`` + ``--avatar``, or the ``--map``s."""
    from ..errors import UsageError

    if maps:
        if source is not None or avatar is not None:
            raise UsageError("give either --source and --avatar, or --map MODEL.npz=SPEC (repeated), not both")
        pairs = [parse_map(m) for m in maps]
        seen = [os.path.realpath(m) for m, _ in pairs]
        if len(set(seen)) != len(seen):
            raise UsageError("--map: the same model twice (one avatar per person)")
        return pairs
    if source is None or avatar is None:
        raise UsageError("give --source MODEL and --avatar SPEC (or --map MODEL.npz=SPEC, repeated)")
    return [(source, avatar)]


@command("transfer", "put an avatar on the person in a video (same timing, same audio)", _transfer_args)
def cmd_transfer(args):
    from ..avatar import compose
    from ..engine import Engine
    from ..errors import UsageError
    from ..video import live
    from ..video.pipeline import run

    if args.compositor not in compose.backends():
        raise UsageError(f"unknown --compositor {args.compositor!r} (choose from {', '.join(compose.backends())})")
    opts = options.TransferOptions.from_args(args)
    if args.output != "-" and args.input != "-" and os.path.abspath(args.output) == os.path.abspath(args.input):
        raise UsageError("the output would overwrite the input")
    is_live = live.is_live_input(args.input) if args.live is None else args.live
    live_cfg = (
        live.LiveConfig(behind=args.behind, late_ms=args.late_ms, timeout=args.timeout, open_timeout=args.open_timeout)
        if is_live
        else None
    )
    codec = args.codec or ("rawvideo" if live.is_device(args.output) else "libx264")
    if live.is_device(args.output):
        live.check_v4l2(args.output, output=True)  # before the models load
    people = transfer_people(args.source, args.avatar, args.map)
    engine = Engine(
        people=people, subject_dir=args.subjects, options=opts, compositor=args.compositor,
        backend=args.backend, device=args.device,
    )  # fmt: skip
    stats = run(
        args.input, args.output, engine, input_format=args.input_format, output_format=args.format,
        codec=codec, crf=args.crf, preset=args.preset, keep_partial=args.keep_partial,
        max_pixels=args.max_pixels, progress=not args.quiet, stats_path=args.stats, live=live_cfg,
    )  # fmt: skip
    if not args.quiet:
        d = stats.as_dict()
        extra = ""
        if live_cfg is not None:
            lat = d["latency_ms"]
            extra = (
                f", {d['frames_dropped']} dropped, {d['frames_passed']} passed; latency p50 {lat.get('p50')} ms "
                f"p95 {lat.get('p95')} ms; input ended: {d['live_end']}"
            )
        print(
            f"wrote {args.output}: {d['frames_out']} frames, {d.get('frames_tracked', 0)} tracked, "
            f"{d['fps']} fps{extra}",
            file=sys.stderr,
        )


# --------------------------------------------------------------------- batch
def _batch_args(p):
    p.add_argument("manifest", help="JSON lines, one job each: input, output (relative to OUTDIR), source, avatar, "
                   f"optional {', '.join(options.option_names())}, subjects, codec, crf, preset, compositor, "
                   "backend")  # fmt: skip
    p.add_argument("-o", "--outdir", required=True, help="directory the outputs (and batch_summary.json) go to")
    p.add_argument("--ray-address", default=None, help="join this Ray cluster (default: start a local Ray)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: this machine's cores)")
    p.add_argument("--segment-seconds", type=float, default=10.0,
                   help="split inputs at the keyframes nearest to every S seconds (default 10; 0: never)")  # fmt: skip
    p.add_argument("--warmup", type=int, default=15, help="frames tracked before each segment's start (default 15)")
    p.add_argument("--retries", type=int, default=2, help="retries of a failed segment task (default 2)")
    p.add_argument("--force", action="store_true", help="redo jobs whose outputs are already complete")
    p.add_argument("--max-pixels", type=int, default=None, help="largest frame accepted, in pixels (default 1920*1080)")
    p.add_argument("--summary", default=None, metavar="FILE.json", help="default: OUTDIR/batch_summary.json")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress line")


@command("batch", "run a manifest of videos on a Ray cluster (long videos split at keyframes)", _batch_args)
def cmd_batch(args):
    import json

    from ..errors import BatchError, UsageError
    from .batch import run_batch

    if args.segment_seconds < 0:
        raise UsageError(f"--segment-seconds must be >= 0, got {args.segment_seconds}")
    if args.warmup < 0 or args.retries < 0:
        raise UsageError("--warmup and --retries must be >= 0")
    summary = run_batch(
        args.manifest, args.outdir, ray_address=args.ray_address, num_cpus=args.num_cpus,
        segment_seconds=args.segment_seconds or None, warmup=args.warmup, retries=args.retries, force=args.force,
        progress=not args.quiet, max_pixels=args.max_pixels, summary_path=args.summary,
    )  # fmt: skip
    if args.json:
        print(json.dumps(summary, indent=1))
    if not args.quiet:
        print(
            f"batch: {summary['done']} done, {summary['skipped']} skipped, {summary['failed']} failed; "
            f"{summary['frames']} frames in {summary['wall_s']} s; summary {summary['summary_path']}",
            file=sys.stderr,
        )
        for r in summary["results"]:
            if r["status"] == "failed":
                print(f"batch: line {r['line']} ({r['input']}): {r['error']}", file=sys.stderr)
    if summary["failed"]:
        raise BatchError(f"{summary['failed']} of {summary['jobs']} jobs failed (see {summary['summary_path']})")


# --------------------------------------------------------------------- bench
def _bench_args(p):
    from .bench import configure_parser

    configure_parser(p)


@command("bench", "benchmarks (bench fit: AAM fitting speed, accuracy, robustness, tracking)", _bench_args)
def cmd_bench(args):
    from .bench import run

    return run(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pyengine",
        description="Put an avatar's face on a person in a video, following every expression.",
    )
    p.add_argument("--version", action="version", version=f"pyengine {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_, configure, fn) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        configure(sp)
        sp.set_defaults(_fn=fn)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_fn", None):
        parser.print_help()
        return 2
    try:
        rc = args._fn(args)
        return int(rc or 0)
    except PyengineError as e:
        print(f"pyengine {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"pyengine {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 141
    except MemoryError:
        print(f"pyengine {args.command}: error: out of memory", file=sys.stderr)
        return 71
    except Exception as e:  # noqa: BLE001 - the last line of defence: one line, never a traceback
        if os.environ.get("PYENGINE_DEBUG"):
            raise
        name = type(e).__module__.split(".")[0]
        kind = "media error" if name == "av" else f"internal error ({type(e).__name__})"
        print(
            f"pyengine {args.command}: {kind}: {e} (set PYENGINE_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return 10 if name == "av" else 70


if __name__ == "__main__":
    raise SystemExit(main())
