"""Benchmarks: ``pyengine bench SUBCOMMAND``.

Each benchmark registers itself in :data:`BENCHES` with :func:`bench`
(``name -> (help, configure(parser), run(args) -> dict)``); the CLI builds
one sub-command per entry, so a new benchmark is one decorated function.
This module imports only the standard library at the top so ``--help``
stays fast.

``bench fit`` (DESIGN §4): per synthetic subject, train on its 16 training
renders, then fit held-out renders (new expressions, poses, lights) from
perturbed starts — the model's mean shape aligned to the truth by a
similarity, then moved by a random similarity drawn uniformly from the set's
ranges (*small*: ±5 % scale, ±5°, ±4 % of the face size shift in x and y;
*large*: ±10 %, ±10°, ±8 %; face size = the larger side of the landmarks'
bounding box). Errors are the mean point-to-point distance over the outer-
eye-corner distance (landmarks 36 and 45). Both backends fit the same faces
in one run; ``ms`` are per fit, one face per call, and ``batched_ms`` per fit
when ``--batch`` faces go in one call (median and p90 over the batches).
The held-out renders (:func:`pyengine.tools.synth.held_out_set`) share no
expression with the training renders. Then the tracker runs on each
subject's performance video (rendered, or ``--demo DIR`` from ``pyengine
demo-data``): fraction of frames tracked and mean normalised error against
the ground truth on the tracked frames.

The *real* set: a real face clip (``tests/data/face_clip.mp4`` of the
checkout, or ``--real-clip``) annotated by dlib's 68-point detector
(:func:`pyengine.tools.annotate.annotate_video`: the clip's model is trained
on ``--real-train-frames`` of its frames), then fitted, from the same kind of
perturbed starts, on held-out frames at least ``--real-gap`` frames away from
every training frame, with the detector's landmarks as the reference. Without
dlib (the ``annotate`` extra) or the clip, it is reported as skipped, with
the reason. Every result names the backend that ran it; a backend that cannot
run (``opencl`` with no usable OpenCL device) is listed under
``backends_skipped`` with the reason.
"""

from __future__ import annotations

import json
import sys
import time

BENCHES: dict = {}

SETS = {"small": (0.05, 5.0, 0.04), "large": (0.10, 10.0, 0.08)}


def bench(name: str, help: str, configure):
    """Register ``run(args) -> dict`` as ``pyengine bench NAME``."""

    def deco(fn):
        BENCHES[name] = (help, configure, fn)
        return fn

    return deco


def configure_parser(p) -> None:
    """Add one sub-command per registered benchmark to the ``bench`` parser."""
    sub = p.add_subparsers(dest="bench", metavar="BENCHMARK")
    for name, (help_, configure, fn) in BENCHES.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        configure(sp)
        sp.set_defaults(_bench=fn)


def run(args) -> int:
    fn = getattr(args, "_bench", None)
    if fn is None:
        from ..errors import UsageError

        raise UsageError(f"name a benchmark: {', '.join(BENCHES) or '(none registered)'}")
    out = fn(args)
    if getattr(args, "json", False):
        print(json.dumps(out, indent=None if getattr(args, "compact", False) else 2))
    return 0


def _log(args, msg: str) -> None:
    if not getattr(args, "quiet", False):
        print(f"bench: {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------
# bench fit


def _fit_args(p):
    p.add_argument("--subjects", default="all", help="comma-separated synthetic subjects (default: all)")
    p.add_argument("--fits", type=int, default=40, help="held-out fits per subject and set (default 40)")
    p.add_argument("--backends", default="numpy,opencl", help="backends to compare (default numpy,opencl)")
    p.add_argument("--device", default=None, help="OpenCL device name (default: $PYENGINE_OPENCL or the first)")
    p.add_argument("--batch", type=int, default=16, help="faces per call for the batched timing (default 16)")
    p.add_argument("--levels", type=int, default=None, help="pyramid levels to train (default: TrainingConfig)")
    p.add_argument("--shape-modes", type=int, default=None, help="cap on fitting shape modes")
    p.add_argument("--appearance-modes", type=int, default=None, help="cap on fitting appearance modes")
    p.add_argument("--variance", type=float, default=None, help="retained variance (default: TrainingConfig)")
    p.add_argument("--target-pixels", type=int, default=None, help="fine-level pixels (default: TrainingConfig)")
    p.add_argument("--max-iters", default=None, help="iterations per level, fine first (e.g. 20 or 20,30)")
    p.add_argument("--composition", default="similarity", choices=["similarity", "first_order"])
    p.add_argument("--frames", type=int, default=150, help="performance frames to track per subject (0: skip)")
    p.add_argument("--demo", default=None, help="a pyengine demo-data directory to take the videos from")
    p.add_argument("--size", default="480x640", help="render size HxW (default 480x640, the demo videos' size)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--real-clip", default=None, help="real face clip for the real set (default: the checkout's "
                   "tests/data/face_clip.mp4; 'none' skips the real set)")  # fmt: skip
    p.add_argument("--real-fits", type=int, default=40, help="held-out real frames fitted per set (default 40)")
    p.add_argument("--real-train-frames", type=int, default=16, help="clip frames of the real model (default 16)")
    p.add_argument("--real-gap", type=int, default=12, help="held-out real frames are at least this many frames "
                   "from every training frame (default 12)")  # fmt: skip
    p.add_argument("--real-step", type=int, default=2, help="scan every k-th clip frame with dlib (default 2)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _stats(values) -> dict:
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return {"median": None, "p90": None, "mean": None}
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "mean": float(v.mean())}


def _perturb(start, truth, rng, scale, rot, shift):
    import numpy as np

    from ..aam.model import align_to
    from .synth import similarity

    init = align_to(start, truth)
    c = init.mean(axis=0)
    size = float(np.ptp(truth, axis=0).max())
    t = c + rng.uniform(-shift, shift, 2) * size
    return similarity(init - c, 1 + rng.uniform(-scale, scale), rng.uniform(-rot, rot), t[0], t[1])


def _size(args) -> tuple[int, int]:
    from ..errors import UsageError

    try:
        h, w = (int(v) for v in str(args.size).lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must be HxW, e.g. 480x640, got {args.size!r}") from None
    if not (32 <= h <= 4096 and 32 <= w <= 4096):
        raise UsageError(f"--size out of range: {args.size!r}")
    return h, w


def _training_config(args):
    from dataclasses import replace

    from ..aam.model import TrainingConfig

    cfg = TrainingConfig()
    changes = {
        "n_levels": args.levels,
        "max_shape_modes": args.shape_modes,
        "max_appearance_modes": args.appearance_modes,
        "variance": args.variance,
        "target_pixels": args.target_pixels,
    }
    return replace(cfg, **{k: v for k, v in changes.items() if v is not None})


def _performance(args, name: str, n: int):
    """``(frames RGB, truths)`` of the subject's performance video: decoded from
    ``--demo DIR`` when given, else rendered in memory."""
    import os

    import numpy as np

    from . import synth

    if args.demo:
        from ..video.io import Reader, frame_to_rgb

        d = os.path.join(args.demo, name)
        truths = []
        with open(os.path.join(d, "performance.jsonl"), encoding="utf-8") as f:
            for line in f:
                truths.append(np.asarray(json.loads(line)["pts"], dtype=np.float64))
        frames = []
        r = Reader(os.path.join(d, "performance.mp4"))
        try:
            for kind, item in r.items():
                if kind == "video":
                    frames.append(frame_to_rgb(item))
                    if len(frames) >= n:
                        break
        finally:
            r.close()
        return frames, truths[: len(frames)]
    out = list(synth.performance(name, n, args.seed, size=_size(args)))
    return [a for a, _ in out], [b for _, b in out]


def _new_acc() -> dict:
    return {"ms": [], "batched_ms": [], "iters": [], "err": [], "init_err": []}


def _fit_faces(fitter, imgs, inits, truths, acc: dict, batch: int) -> None:
    """Fit ``imgs`` from ``inits`` one per call (timed, errors against ``truths``), then in
    batches of ``batch`` (timed per fit); the results go into ``acc``."""
    from ..aam.landmarks import normalised_error

    fitter.fit(imgs[0], inits[0])  # warm up
    for img, init, truth in zip(imgs, inits, truths):
        t = time.perf_counter()
        r = fitter.fit(img, init)
        acc["ms"].append(1000 * (time.perf_counter() - t))
        acc["iters"].append(r.iterations)
        acc["err"].append(normalised_error(r.shape, truth))
        acc["init_err"].append(normalised_error(init, truth))
    for i in range(0, len(imgs) - batch + 1, max(batch, 1)):
        t = time.perf_counter()
        fitter.fit_batch(imgs[i : i + batch], inits[i : i + batch])
        acc["batched_ms"].append(1000 * (time.perf_counter() - t) / batch)


def _set_summary(acc: dict) -> dict:
    import numpy as np

    err = np.asarray(acc["err"])
    return {
        "fits": int(err.size),
        "ms": _stats(acc["ms"]),
        "batched_ms": _stats(acc["batched_ms"]),
        "iterations": _stats(acc["iters"]),
        "error": {
            "mean": float(err.mean()),
            "median": float(np.median(err)),
            "below_0.05": float(np.mean(err < 0.05)),
            "p90": float(np.percentile(err, 90)),
        },
        "initial_error_median": float(np.median(acc["init_err"])),
    }


def _fitters(model, backends, device, options, skipped: dict, args) -> dict:
    """``{backend: Fitter}`` for the backends that can run; the others go into ``skipped`` with the reason."""
    from ..aam.fit import Fitter
    from ..errors import OpenCLDeviceError

    out = {}
    for b in backends:
        if b in skipped:
            continue
        try:
            out[b] = Fitter(model, backend=b, device=device, **options)
        except OpenCLDeviceError as e:
            skipped[b] = str(e)
            _log(args, f"backend {b} skipped: {e}")
    if not out:  # nothing to measure (--backends opencl with no usable device): the device error, exit 17
        raise OpenCLDeviceError("bench fit: no backend can run: " + "; ".join(f"{b}: {w}" for b, w in skipped.items()))
    return out


def _default_clip() -> str | None:
    """``tests/data/face_clip.mp4`` of the checkout this pyengine runs from (or of the current directory)."""
    import os

    import pyengine

    for root in (os.path.dirname(os.path.dirname(os.path.abspath(pyengine.__file__))), os.getcwd()):
        path = os.path.join(root, "tests", "data", "face_clip.mp4")
        if os.path.isfile(path):
            return path
    return None


def _real_set(args, backends, options, cfg, skipped: dict) -> dict:
    """The real-face set (module docstring): ``{"skipped": reason}`` when it cannot run."""
    import os
    import tempfile

    import numpy as np

    from ..errors import MissingExtraError
    from . import annotate

    clip = args.real_clip
    if clip is not None and clip.strip().lower() in ("", "none"):
        return {"skipped": "--real-clip none"}
    clip = clip or _default_clip()
    if clip is None or not os.path.isfile(clip):
        return {"clip": clip, "skipped": f"no clip: {clip or 'tests/data/face_clip.mp4 is not in this checkout'} "
                "(give one with --real-clip)"}  # fmt: skip
    try:
        det = annotate.get_detector("dlib")
    except MissingExtraError as e:
        return {"clip": clip, "skipped": str(e)}
    t0 = time.perf_counter()
    _log(args, f"real: annotating {clip} with dlib, training on {args.real_train_frames} frames")
    with tempfile.TemporaryDirectory(prefix="pyengine-bench-real-") as d:
        # the model the way `pyengine train --from-video` makes it (refinement on numpy: the same
        # model whichever backends this machine has)
        ann = annotate.annotate_video(
            clip, d, n_frames=args.real_train_frames, detector=det, step=args.real_step, cfg=cfg, backend="numpy",
            name_hint="face_clip", seed=args.seed,
        )  # fmt: skip
    t_train = time.perf_counter() - t0
    scan, model = ann.scan, ann.model
    used = np.asarray(ann.frames)
    pool = [i for i, ok in zip(scan.indices, scan.candidate) if ok and np.abs(used - i).min() >= args.real_gap]
    if len(pool) < 2:
        return {"clip": clip, "skipped": f"only {len(pool)} usable frames {args.real_gap} frames away from training"}
    pick = sorted({pool[k] for k in np.linspace(0, len(pool) - 1, min(args.real_fits, len(pool))).round().astype(int)})
    frames = annotate._read_frames(clip, set(pick))
    pick = [i for i in pick if i in frames]
    imgs, refs = [frames[i] for i in pick], [scan.shape_at(i) for i in pick]
    lv = model.levels[0]
    fitters = _fitters(model, backends, args.device, options, skipped, args)
    rng = np.random.default_rng([args.seed, 68])
    per = {b: {s: _new_acc() for s in SETS} for b in fitters}
    for set_name, (sc, rot, sh) in SETS.items():
        inits = [_perturb(lv.s0, t, rng, sc, rot, sh) for t in refs]
        for b, f in fitters.items():
            _fit_faces(f, imgs, inits, refs, per[b][set_name], args.batch)
    out = {
        "clip": clip,
        "detector": det.name,
        "reference": "dlib's 68 landmarks (raw, before annotate's uncrossing and refinement)",
        "frames_in_clip": scan.n_frames,
        "scan_step": scan.step,
        "frames_usable": int(sum(scan.candidate)),
        "train_frames": [int(i) for i in ann.frames],
        "refined": None if ann.refinement is None else int(sum(ann.refinement.kept)),
        "min_gap_frames": args.real_gap,
        "held_out_candidates": len(pool),
        "held_out_frames": [int(i) for i in pick],
        "model": {"pixels": lv.n_pixels, "shape_modes": lv.n_shape, "appearance_modes": int(lv.A.shape[1])},
        "results": {
            b: {"backend": f.backend, **{s: _set_summary(per[b][s]) for s in SETS}} for b, f in fitters.items()
        },
        "seconds": {"annotate_and_train": round(t_train, 1), "total": round(time.perf_counter() - t0, 1)},
    }
    _log(args, f"real: {len(pick)} held-out frames fitted in {out['seconds']['total']:.1f} s")
    return out


@bench("fit", "AAM fitting: speed, accuracy and robustness on synthetic subjects and a real clip; tracking", _fit_args)
def bench_fit(args) -> dict:
    import numpy as np

    from ..aam import fit as fitmod
    from ..aam.landmarks import normalised_error
    from ..aam.model import train
    from ..aam.track import Tracker
    from . import synth

    names = list(synth.SUBJECTS) if args.subjects == "all" else [s.strip() for s in args.subjects.split(",")]
    for n in names:
        if n not in synth.SUBJECTS:
            from ..errors import UsageError

            raise UsageError(f"unknown subject {n!r} (known: {', '.join(synth.SUBJECTS)})")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    for b in backends:
        if b not in fitmod.BACKENDS:
            from ..errors import UsageError

            raise UsageError(f"unknown backend {b!r} (numpy, opencl)")
    options = {"composition": args.composition}
    if args.max_iters:
        mi = tuple(int(v) for v in str(args.max_iters).split(","))
        options["max_iters"] = mi[0] if len(mi) == 1 else mi
    cfg = _training_config(args)
    rng = np.random.default_rng(args.seed)
    per = {b: {s: _new_acc() for s in SETS} for b in backends}
    skipped: dict = {}
    track = {b: {"frames": 0, "tracked": 0, "err": [], "ms": []} for b in backends}
    subjects_out = {}
    t_start = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        ts = synth.training_set(name, 16, args.seed, size=_size(args))
        model = train([a for a, _ in ts], [b for _, b in ts], cfg, name_hint=name, progress=False)
        # held out: expressions none of which is in the training set, other poses and lights
        test = synth.held_out_set(name, args.fits, args.seed, size=_size(args), train_n=16, train_seed=args.seed)
        imgs, truths = [a for a, _ in test], [b for _, b in test]
        lv = model.levels[0]
        subjects_out[name] = {
            "levels": [
                {"pixels": level.n_pixels, "shape_modes": level.n_shape, "appearance_modes": int(level.A.shape[1])}
                for level in model.levels
            ],
            "detector_calibrated": model.detector is not None,
        }
        _log(args, f"{name}: trained ({lv.n_pixels} px, {lv.n_shape} shape / {lv.A.shape[1]} appearance modes)")
        fitters = _fitters(model, backends, args.device, options, skipped, args)
        for set_name, (sc, rot, sh) in SETS.items():
            inits = [_perturb(lv.s0, t, rng, sc, rot, sh) for t in truths]
            for b, f in fitters.items():
                _fit_faces(f, imgs, inits, truths, per[b][set_name], args.batch)
        if args.frames > 0:
            frames, gts = _performance(args, name, args.frames)
            for b in fitters:
                tr = Tracker(model, backend=b, device=args.device, **options)
                acc = track[b]
                for img, gt in zip(frames, gts):
                    t = time.perf_counter()
                    r = tr.step(img)
                    acc["ms"].append(1000 * (time.perf_counter() - t))
                    acc["frames"] += 1
                    if r.tracked:
                        acc["tracked"] += 1
                        acc["err"].append(normalised_error(r.shape, gt))
        _log(args, f"{name}: done in {time.perf_counter() - t0:.1f} s")
    real = _real_set(args, backends, options, cfg, skipped)
    if "skipped" in real:
        _log(args, f"real set skipped: {real['skipped']}")

    results = {}
    for b in backends:
        if not per[b]["small"]["ms"]:
            continue
        res = {"backend": b}
        for set_name in SETS:
            res[set_name] = _set_summary(per[b][set_name])
        if track[b]["frames"]:
            tk = track[b]
            res["tracking"] = {
                "frames": tk["frames"],
                "tracked_fraction": tk["tracked"] / tk["frames"],
                "error_mean": float(np.mean(tk["err"])) if tk["err"] else None,
                "error_max": float(np.max(tk["err"])) if tk["err"] else None,
                "ms_per_frame": _stats(tk["ms"]),
            }
        results[b] = res
    out = {
        "benchmark": "fit",
        "backends": list(results),
        "backends_skipped": skipped,
        "subjects": subjects_out,
        "config": {
            "training": {
                k: getattr(cfg, k)
                for k in ("n_levels", "variance", "max_shape_modes", "max_appearance_modes", "target_pixels")
            },
            "fit": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
            "fits_per_subject_and_set": args.fits,
            "held_out": {
                "sampler": "synth.held_out_set",
                "min_expression_distance_to_training": synth.HELD_OUT_MIN_DISTANCE,
            },
            "batch": args.batch,
            "sets": {k: {"scale": v[0], "rotation_deg": v[1], "shift": v[2]} for k, v in SETS.items()},
            "seed": args.seed,
            "size": list(_size(args)),
        },
        "results": results,
        "real": real,
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    if not args.json:
        _print_fit(out)
    return out


def _print_fit(out: dict) -> None:
    def f(v, spec=".2f"):
        return "-" if v is None else format(v, spec)

    def sets(b, res, label=""):
        for s in SETS:
            r = res[s]
            print(
                f"{b:6s} {label}{s:5s}: ms median {f(r['ms']['median'])} p90 {f(r['ms']['p90'])} | batched "
                f"{f(r['batched_ms']['median'])} p90 {f(r['batched_ms']['p90'])}"
                f" | iters {f(r['iterations']['median'], '.0f')}"
                f" | error mean {f(r['error']['mean'], '.4f')} median {f(r['error']['median'], '.4f')}"
                f" <0.05 {f(100 * r['error']['below_0.05'], '.1f')}%"
            )

    for b, res in out["results"].items():
        sets(b, res)
        if "tracking" in res:
            t = res["tracking"]
            print(
                f"{b:6s} track: {100 * t['tracked_fraction']:.1f}% of {t['frames']} frames tracked, "
                f"error mean {f(t['error_mean'], '.4f')}, {f(t['ms_per_frame']['median'], '.1f')} ms/frame"
            )
    for b, why in out.get("backends_skipped", {}).items():
        print(f"{b:6s} skipped: {why}")
    real = out.get("real", {})
    if "skipped" in real:
        print(f"real set skipped: {real['skipped']}")
    elif real:
        print(f"real set: {len(real['held_out_frames'])} held-out frames of {real['clip']} (model on "
              f"{len(real['train_frames'])} frames, reference: dlib)")  # fmt: skip
        for b, res in real["results"].items():
            sets(b, res, "real ")


# --------------------------------------------------------------------------
# bench compose (the compositor; the scene and timing live in compose.py)


def _compose_args(p):
    p.add_argument("--no-hd", action="store_true", help="leave out the hd entry (a 620 px face in a 1920x1080 frame)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")


#: bench compose's hd scene: a 440x620 px face (the size of a face filling a
#: third of the frame's height) in a 1920x1080 frame
HD_FRAME, HD_FACE = (1080, 1920), (440, 620)


@bench("compose", "compositor ms per face (native backends vs the numpy reference, one run; 480p and 1080p)",
       _compose_args)  # fmt: skip
def bench_compose(args) -> dict:
    out = compose_timings()
    if not args.no_hd:
        out["hd"] = compose_timings(repeats=20, reference_repeats=1, frame_shape=HD_FRAME, face_size=HD_FACE)
    if not args.json:
        print(format_compose(out))
        if "hd" in out:
            print(format_compose(out["hd"]))
    return out


# --------------------------------------------------------------------------
# bench stream


def _at_least_one(text: str) -> int:
    """argparse type: an integer >= 1."""
    import argparse

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {n}")
    return n


def _stream_args(p):
    p.add_argument("--frames", type=int, default=600, help="frames of the generated 640x480 video (default 600)")
    p.add_argument("--long-factor", type=int, default=10, help="the long video is this many times longer (default 10)")
    p.add_argument("--source", default="alice", help="synthetic source subject (default alice)")
    p.add_argument("--avatar", default="face=ogre,mouth=goblin,nose=ogre,eyes=joker", help="avatar spec")
    p.add_argument("--codec", default="libx264")
    p.add_argument("--preset", default="ultrafast", help="encoder preset, same for both runs (default ultrafast)")
    p.add_argument("--crf", type=int, default=23)
    p.add_argument("--compositor", default="native")
    p.add_argument("--backend", default="auto", help="fitting backend (default auto)")
    p.add_argument("--hd-frames", type=int, default=150, help="frames of the 1920x1080 video of the hd entry "
                   "(default 150; 0: no hd entry)")  # fmt: skip
    p.add_argument("--streams", type=int, default=1, help="also run N streams at once, in one process and in N "
                   "processes (default 1: no streams entry)")  # fmt: skip
    p.add_argument("--rounds", type=_at_least_one, default=1, help="codec-only and end-to-end runs alternated N "
                   "times per entry; the round with the median ratio reported, every round listed (default 1)")
    p.add_argument("--workdir", default=None, help="keep the generated videos and models here (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")


def _stream_processor(spec: dict, source=None, fit_batcher=None):
    from ..engine import Engine
    from ..video.pipeline import IdentityProcessor

    if spec["kind"] == "codec":
        return IdentityProcessor()
    return Engine(
        spec["source"] if source is None else source, spec["avatar"], subject_dir=spec["models"],
        compositor=spec["compositor"], backend=spec["backend"], fit_batcher=fit_batcher,
    )  # fmt: skip


def _stream_run(spec: dict, proc, output: str) -> dict:
    from ..video.pipeline import run as run_pipeline

    t0 = time.perf_counter()
    st = run_pipeline(
        spec["input"], output, proc, codec=spec["codec"], preset=spec["preset"], crf=spec["crf"], progress=False,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    d = st.as_dict()
    d["fps"] = round(d["frames_out"] / wall, 3)
    d["wall_s"] = round(wall, 4)
    return d


def _stream_child(spec: dict) -> dict:
    """One measured run, in its own process so its peak RSS is its own.
    ``spec["streams"]`` > 1: that many streams of ``spec["input"]`` at once in
    this process (an engine each, one thread per stream), the aggregate fps;
    with ``spec["batch"]`` the engines share one source model and a
    :class:`~pyengine.aam.track.FitBatcher`: their fits run as one batch."""
    n = int(spec.get("streams", 1))
    if n <= 1:
        t0 = time.perf_counter()
        proc = _stream_processor(spec)  # the engine's setup (models, dlib, OpenCL): outside the fps clock, reported
        setup = time.perf_counter() - t0
        d = _stream_run(spec, proc, spec["output"])
        d["setup_s"] = round(setup, 4)
        d["peak_rss_mb"] = _peak_rss_mb()
        return d
    import threading

    batcher = None
    t_setup = time.perf_counter()
    if spec.get("batch"):
        from ..aam.model import load_model
        from ..aam.track import FitBatcher

        source, batcher = load_model(spec["source"]), FitBatcher(n)
        procs = [_stream_processor(spec, source, batcher) for _ in range(n)]
    else:
        procs = [_stream_processor(spec) for _ in range(n)]
    setup = time.perf_counter() - t_setup
    results: list = [None] * n
    errors: list = []

    def one(k):
        try:
            results[k] = _stream_run(spec, procs[k], f"{spec['output']}.{k}.mp4")
        except BaseException as e:  # re-raised below, in this thread
            errors.append(e)
        finally:
            if batcher is not None:
                batcher.leave()  # the other streams stop waiting for this one's fits

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    if errors:
        raise errors[0]
    frames = sum(r["frames_out"] for r in results)
    out = {
        "streams": n, "frames_out": frames, "wall_s": round(wall, 4), "fps": round(frames / wall, 3),
        "fps_per_stream": [r["fps"] for r in results], "peak_rss_mb": _peak_rss_mb(), "setup_s": round(setup, 4),
        "frames_tracked": sum(r.get("frames_tracked") or 0 for r in results),
    }  # fmt: skip
    if batcher is not None:
        out.update(batcher.stats())
    return out


def _peak_rss_mb() -> float:
    """This process's peak resident set size. VmHWM belongs to the process's
    own address space; ru_maxrss would carry the parent's peak across fork+exec."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def _python_child(code: str, *argv: str, cwd: str | None = None):
    """Run ``code`` in a fresh interpreter (``subprocess.CompletedProcess``, text output captured)
    that imports the same ``pyengine`` as this process.

    ``-P`` keeps the current directory off the child's ``sys.path``: run from the root of a
    checkout after a non-editable ``pip install .``, ``python -c`` would otherwise import the
    checkout's unbuilt ``pyengine/`` (no native module) instead of the installed one. The
    directory this process's ``pyengine`` came from goes first instead."""
    import os
    import subprocess

    import pyengine

    root = os.path.dirname(os.path.dirname(os.path.abspath(pyengine.__file__)))
    boot = f"import sys; sys.path.insert(0, {root!r}); "
    return subprocess.run([sys.executable, "-P", "-c", boot + code, *argv], capture_output=True, text=True, cwd=cwd)


def _run_child(spec: dict) -> dict:
    code = (
        "import json, sys\n"
        "from pyengine.errors import PyengineError\n"
        "from pyengine.tools.bench import _stream_child\n"
        "try:\n"
        "    out = _stream_child(json.loads(sys.argv[1]))\n"
        "except PyengineError as e:\n"
        "    print(json.dumps({'error': str(e), 'exit_code': e.exit_code}))\n"
        "    sys.exit(1)\n"
        "print(json.dumps(out))\n"
    )
    r = _python_child(code, json.dumps(spec))
    from ..errors import PyengineError

    last = (r.stdout.strip().splitlines() or [""])[-1]
    try:
        res = json.loads(last)
    except ValueError:
        res = None
    if r.returncode != 0 or not isinstance(res, dict):
        if isinstance(res, dict) and "error" in res:  # a user error in the child keeps its message and exit code
            err = PyengineError(f"bench stream: {spec['kind']} run: {res['error']}")
            err.exit_code = int(res.get("exit_code", 1))
            raise err
        tail = r.stderr.strip().splitlines()[-1:] or ["(no output)"]
        raise PyengineError(f"bench stream: {spec['kind']} run failed (exit {r.returncode}): {tail[0]}")
    return res


def _loop_video(src: str, dst: str, times: int) -> None:
    """``dst`` = ``src`` repeated ``times`` times, by stream copy (no re-encode)."""
    import av

    with av.open(src) as inp, av.open(dst, "w") as out:
        vin = inp.streams.video[0]
        vout = out.add_stream_from_template(vin)
        span = None
        for k in range(times):
            inp.seek(0)
            last = 0
            for pkt in inp.demux(vin):
                if pkt.dts is None:
                    continue
                if span is None and k == 0:
                    last = max(last, pkt.pts + (pkt.duration or 0))
                off = 0 if span is None else k * span
                pkt.pts += off
                pkt.dts += off
                pkt.stream = vout
                out.mux(pkt)
                if k == 0:
                    last = max(last, pkt.pts + (pkt.duration or 0))
            if span is None:
                span = last


def _separate_processes(spec: dict, n: int) -> dict:
    """``n`` single-stream children started together: their aggregate fps
    (all frames over the wall time from the first start to the last end)."""
    import threading

    results: list = [None] * n
    errors: list = []

    def one(k):
        try:
            results[k] = _run_child({**spec, "output": f"{spec['output']}.{k}.mp4"})
        except BaseException as e:
            errors.append(e)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=one, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0  # includes each child's start (imports, model loading)
    if errors:
        raise errors[0]
    frames = sum(r["frames_out"] for r in results)
    # the children's own pipeline walls exclude their start-up: the fair aggregate is frames over the longest
    inner = max(r["wall_s"] for r in results)
    return {
        "processes": n, "frames_out": frames, "fps": round(frames / inner, 3),
        "fps_including_start": round(frames / wall, 3), "fps_per_stream": [r["fps"] for r in results],
        "peak_rss_mb_sum": round(sum(r["peak_rss_mb"] for r in results), 1),
    }  # fmt: skip


def _hd_video(args, work: str) -> tuple[str, float]:
    """A 1920x1080 30 fps performance of ``args.source`` (cached in ``work``) and its face size in pixels
    (the larger side of the landmarks' bounding box, median over the frames)."""
    import os

    import numpy as np

    from .synth import write_performance

    path = os.path.join(work, f"source_hd_{args.hd_frames}.mp4")
    truth = path + ".jsonl"
    if not os.path.exists(path) or not os.path.exists(truth):
        _log(args, f"rendering a {args.hd_frames}-frame 1920x1080 30 fps performance of {args.source}")
        write_performance(path, truth, args.source, n_frames=args.hd_frames, fps=30, seed=1, crf=18,
                          size=(1080, 1920))  # fmt: skip
    sizes = []
    with open(truth, encoding="utf-8") as f:
        for line in f:
            pts = np.asarray(json.loads(line)["pts"], dtype=np.float64)
            sizes.append(float(np.ptp(pts, axis=0).max()))
    return path, round(float(np.median(sizes)), 1)


def _stream_rounds(base: dict, video: str, work: str, tag: str, rounds: int) -> dict:
    """The codec-only ceiling and the end-to-end run of ``video``, alternated ``rounds`` times (each
    pair back to back, so a busy machine slows both alike): :func:`_stream_entry` of the round whose
    ratio is the median (the lower middle one for an even count: a round as measured, its figures
    consistent with each other), and with more than one round every round's fps and ratio."""
    import os

    pairs = []
    for _ in range(rounds):
        codec = _run_child({**base, "kind": "codec", "input": video, "output": os.path.join(work, f"codec{tag}.mp4")})
        e2e = _run_child({**base, "kind": "engine", "input": video, "output": os.path.join(work, f"e2e{tag}.mp4")})
        pairs.append((codec, e2e))
    entries = [_stream_entry(c, e) for c, e in pairs]
    order = sorted(range(rounds), key=lambda k: (entries[k]["ratio_to_ceiling"] or 0.0, k))
    out = entries[order[(rounds - 1) // 2]]
    if rounds > 1:
        out["rounds"] = [{k: e[k] for k in ("fps_codec_only", "fps_end_to_end", "ratio_to_ceiling")} for e in entries]
    return out


def _stream_entry(codec: dict, e2e: dict) -> dict:
    return {
        "fps_codec_only": codec["fps"],
        "fps_end_to_end": e2e["fps"],
        "ratio_to_ceiling": round(e2e["fps"] / codec["fps"], 4) if codec["fps"] else None,
        "setup_s": e2e.get("setup_s"),
        "peak_rss_mb": e2e["peak_rss_mb"],
        "peak_rss_mb_codec_only": codec["peak_rss_mb"],
        "stages_ms": {k: v["ms_per_frame"] for k, v in e2e["stages_ms"].items()},
        "frames_tracked": e2e.get("frames_tracked"),
        "fit_backend": e2e.get("fit_backend"),
    }


def _synthetic_models(args, work: str) -> str:
    """Train (once, cached in ``work/models``) the synthetic subjects that
    ``args.source`` and ``args.avatar`` name; returns the models directory."""
    import os

    from ..aam.model import TrainingConfig, save_model, train
    from ..avatar.spec import parse_avatar_spec
    from .synth import training_set

    models = os.path.join(work, "models")
    os.makedirs(models, exist_ok=True)
    names = {args.source} | {v for v in parse_avatar_spec(args.avatar).values() if v != "source"}
    for name in sorted(names):
        path = os.path.join(models, f"{name}.npz")
        if not os.path.exists(path):
            _log(args, f"training {name}")
            data = training_set(name, 16, 0)
            model = train([d[0] for d in data], [d[1] for d in data], TrainingConfig(), name_hint=name, progress=False)
            save_model(model, path)
    return models


@bench("stream", "end-to-end streaming fps vs the codec-only ceiling, per-stage ms, peak RSS", _stream_args)
def bench_stream(args) -> dict:
    import os
    import tempfile

    from .synth import write_performance

    work = args.workdir or tempfile.mkdtemp(prefix="pyengine-bench-stream-")
    models = _synthetic_models(args, work)
    short = os.path.join(work, f"source_{args.frames}.mp4")
    if not os.path.exists(short):
        _log(args, f"rendering a {args.frames}-frame 640x480 30 fps performance of {args.source}")
        write_performance(short, short + ".jsonl", args.source, n_frames=args.frames, fps=30, seed=1, crf=18)
    long = os.path.join(work, f"source_{args.frames}x{args.long_factor}.mp4")
    if args.long_factor > 1 and not os.path.exists(long):
        _loop_video(short, long, args.long_factor)
    base = {
        "source": os.path.join(models, f"{args.source}.npz"), "avatar": args.avatar, "models": models,
        "codec": args.codec, "preset": args.preset, "crf": args.crf, "compositor": args.compositor,
        "backend": args.backend,
    }  # fmt: skip
    out = {"frames": args.frames, "size": [640, 480], "codec": args.codec, "preset": args.preset, "crf": args.crf}
    _log(args, "codec-only ceiling (decode -> RGBA -> encode, the same conversions as the engine), then end to "
               f"end (track + transfer + composite), {args.rounds} round(s)")  # fmt: skip
    out.update(_stream_rounds(base, short, work, "", args.rounds))
    short_rss = out["peak_rss_mb"]
    if args.long_factor > 1:
        _log(args, f"end to end on the {args.long_factor}x longer video (peak RSS)")
        lg = _run_child({**base, "kind": "engine", "input": long, "output": os.path.join(work, "e2e_long.mp4")})
        out["long"] = {
            "frames": lg["frames_out"], "frames_tracked": lg.get("frames_tracked"), "fps_end_to_end": lg["fps"],
            "peak_rss_mb": lg["peak_rss_mb"],
        }  # fmt: skip
        out["peak_rss_ratio_long_to_short"] = round(lg["peak_rss_mb"] / short_rss, 3)
    if args.hd_frames > 0:
        hd, face_px = _hd_video(args, work)
        _log(args, "hd: codec-only ceiling and end to end at 1920x1080")
        out["hd"] = {"frames": args.hd_frames, "size": [1920, 1080], "face_px": face_px,
                     **_stream_rounds(base, hd, work, "_hd", args.rounds)}  # fmt: skip
    if args.streams > 1:
        n = args.streams
        _log(args, f"{n} streams at once: in one process, then in {n} processes")
        spec = {**base, "kind": "engine", "input": short, "output": os.path.join(work, "e2e_streams")}
        keys = ("fps", "fps_per_stream", "peak_rss_mb", "frames_tracked")
        one = _run_child({**spec, "streams": n, "batch": True})
        unbatched = _run_child({**spec, "streams": n})
        sep = _separate_processes(spec, n)
        out["streams"] = {
            "n": n, "frames_per_stream": args.frames, "fits_batched": True,
            "one_process": {k: one[k] for k in (*keys, "fit_batches", "fits_batched", "mean_batch")},
            "one_process_unbatched": {k: unbatched[k] for k in keys},
            "separate_processes": sep,
            "ratio_one_process_to_separate": round(one["fps"] / sep["fps"], 4) if sep["fps"] else None,
            "ratio_batched_to_unbatched": round(one["fps"] / unbatched["fps"], 4) if unbatched["fps"] else None,
        }  # fmt: skip
    out["workdir"] = work
    if not args.json:
        print(json.dumps(out, indent=2))
    return out


# --------------------------------------------------------------------------
# bench transfer


def _transfer_args(p):
    p.add_argument("--frames", type=int, default=60, help="performance frames to transfer (default 60)")
    p.add_argument("--source", default="alice", help="synthetic source subject (default alice)")
    p.add_argument("--avatar", default="face=ogre,mouth=goblin,nose=ogre,eyes=joker", help="avatar spec")
    p.add_argument("--workdir", default=None, help="keep the trained models here (default: a temp dir)")
    p.add_argument("--seam-frames", type=int, default=8,
                   help="frames per avatar spec of the one-face measure (default 8; 0: no seams section)")
    p.add_argument("--no-real", dest="real", action="store_false",
                   help="no real-people hybrids in the seams section (they train two models from tests/data)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")


#: The avatar specs of the seams section (``REAL``: the other real person; ``OTHER``: a synthetic subject).
REAL_SPECS = ("REAL", "face=REAL,mouth=ogre,eyes=joker,nose=goblin", "face=REAL,eyes=source")
SYNTH_SPECS = ("face=ogre,mouth=goblin,nose=ogre,eyes=joker", "face=goblin,eyes=REAL,nose=joker,mouth=REAL")


@bench("transfer", "per-frame transfer ms (clone, reshape) vs the float64 reference path, one run; the costs "
                   "of the colour work and the forehead blend (costs); the one-face measure of real and synthetic "
                   "hybrids (seams)", _transfer_args)  # fmt: skip
def bench_transfer(args) -> dict:
    import os
    import tempfile

    from ..aam.model import load_model
    from .synth import performance

    work = args.workdir or tempfile.mkdtemp(prefix="pyengine-bench-transfer-")
    models = _synthetic_models(args, work)
    frames, points = zip(*performance(args.source, n_frames=args.frames, seed=1))
    source = load_model(os.path.join(models, f"{args.source}.npz"))
    out = transfer_timings(frames, points, source, args.avatar, subject_dir=models)
    # what the colour work (issue 16) and the forehead blend (issue 13) cost: the hybrid, and one subject
    specs = [args.avatar] + ["ogre"] * (args.avatar != "ogre" and os.path.exists(os.path.join(models, "ogre.npz")))
    out["costs"] = {spec: transfer_costs(frames, points, source, spec, subject_dir=models) for spec in specs}
    out["landmarks"] = "ground truth of the synthetic performance"
    out["fit_backend"] = None  # driven by the ground truth: nothing is fitted
    if args.seam_frames > 0:
        out["seams"] = seams_section(args, work, models, frames, points, source)
    if not args.json:
        print(json.dumps(out, indent=2))
    return out


def seams_section(args, work: str, models: str, frames, points, source) -> dict:
    """The one-face measure (``pyengine.avatar.seams``) per avatar spec and
    component: on the synthetic source's performance with :data:`SYNTH_SPECS`,
    and on each real person of ``tests/data`` driving the other with
    :data:`REAL_SPECS` (models trained from the clips, cached in ``work``)."""
    import os
    import shutil

    from ..avatar import seams
    from . import real_people
    from .synth import training_set

    out = {"band": seams.BAND, "targets": {"de_excess_max": seams.DE_MARGIN, "grad_ratio_max": seams.GRAD_RATIO,
                                           "yardstick": "own borders: the person's own (de_in_own, grad_in_own); "
                                                        "joins between subjects: both (and de_in, grad_in)"},
           "synthetic": {}, "real": {}}  # fmt: skip
    for name in ("ogre", "goblin", "joker"):  # the synthetic subjects the specs name
        if not os.path.exists(os.path.join(models, f"{name}.npz")):
            from ..aam.model import TrainingConfig, save_model, train

            data = training_set(name, 16, 0)
            save_model(train([d[0] for d in data], [d[1] for d in data], TrainingConfig(), name_hint=name,
                             progress=False), os.path.join(models, f"{name}.npz"))  # fmt: skip
    why = real_people.available() if args.real else "--no-real"
    real = {}
    if why is None:
        for who in real_people.CLIPS:
            _log(args, f"seams: the real {who} (trained from tests/data, cached in {work})")
            real[who] = real_people.train_person(who, os.path.join(work, "real"))
            shutil.copyfile(os.path.join(work, "real", f"{who}.npz"), os.path.join(models, f"{who}.npz"))
    else:
        out["real"] = {"skipped": why}
    n = args.seam_frames
    sel = real_people.spread(range(len(frames)), n)
    for spec in SYNTH_SPECS:
        if "REAL" in spec and not real:
            continue
        spec = spec.replace("REAL", "man")
        out["synthetic"][f"{source.name}:{spec}"] = seam_measure(
            source, spec, models, [frames[i] for i in sel], [points[i] for i in sel])
    if real:
        from .sheet import read_video_frames

        clips = {}
        for who, model in real.items():
            marks = real_people.track_person(model, who)
            idx = real_people.spread(marks, n)
            got = read_video_frames(real_people.clip(who), idx)
            clips[who] = ([got[i] for i in idx], [marks[i] for i in idx])
        for who, model in real.items():
            other = next(o for o in real if o != who)
            for spec in REAL_SPECS:
                spec = spec.replace("REAL", other)
                out["real"][f"{who}:{spec}"] = seam_measure(model, spec, models, *clips[who],
                                                            avatar_frames=clips[other])  # fmt: skip
            out["real"][f"{who}:flicker"] = colour_flicker(model, other, models, who)
    return out


def seam_measure(source, spec: str, subject_dir, frames, points, avatar_frames=None, **avatar_kw) -> dict:
    """:func:`pyengine.avatar.seams.summarise` of ``spec`` on ``frames`` (each
    frame on its own: the colour filter is reset), composited by the native
    compositor; each component marked ``seam`` (its border joins two
    subjects' textures: the silhouette, and the components not from the bare
    face's subject) or ``own`` (the bare face's own subject on both sides).

    ``avatar_frames``: ``(frames, points)`` of the bare face's subject's own
    clip (a real person as the avatar). The ``own`` components then get two
    more yardsticks, the same rings on those frames (the avatar's face as it
    is): ``de_avatar``/``grad_avatar`` unmodified, and ``de_avatar_lit``/
    ``grad_avatar_lit`` after the bare face's colour matrix (the mean of the
    measured frames'), i.e. the avatar's own face in the person's light — what
    its own borders look like with nothing of the transfer but the light.
    Reference columns only: the targets stay against the input frame, the
    same component's rings at the person's own tracked shape (``*_own``;
    ``pyengine.avatar.seams``), the output's rings over the input beside them."""
    import numpy as np

    from ..avatar import colour, seams
    from ..avatar.transfer import Avatar
    from .sheet import render_avatar

    av = Avatar.from_spec(spec, source, subject_dir=subject_dir, **avatar_kw)
    per, face_m = [], []
    for rgb, pts in zip(frames, points):
        rgb = np.asarray(rgb)[..., :3]
        drawn = render_avatar(av, rgb, pts)
        per.append(seams.frame_seams(rgb, drawn, av.transfer_shape(pts)["target_points"], input_points=pts))
        if avatar_frames is not None:
            av.colour_filter.reset()
            m = av.analyse(rgb, pts).colour_matrices.get("face")
            face_m.append(colour.identity_matrix() if m is None else m)
    face = av.models["face"]
    own = [c for c in av.models if c != "face" and av.models[c] is face]
    res = seams.summarise(per, own=own)
    for c, r in res.items():
        r["border"] = "own" if c in own else "seam"
    if avatar_frames is not None and any(r["border"] == "own" for r in res.values()):
        lit_m = np.mean(face_m, axis=0)
        for key, m in (("avatar", None), ("avatar_lit", lit_m)):
            ref = []
            for rgb, pts in zip(*avatar_frames):
                rgb = np.asarray(rgb)[..., :3]
                if m is not None:
                    rgb = np.clip(np.rint(colour.apply(m, rgb)), 0, 255).astype(np.uint8)
                ref.append(seams.frame_seams(rgb, rgb, pts))
            ref = seams.summarise(ref)
            for c, r in res.items():
                if r["border"] == "own" and c in ref:
                    r[f"de_{key}"], r[f"grad_{key}"] = ref[c]["de_in"], ref[c]["grad_in"]
    return {"frames": len(per), "components": res}


def colour_flicker(source, avatar: str, subject_dir, who: str, n: int = 40) -> dict:
    """How much the avatar's colour moves from frame to frame on the first
    ``n`` tracked frames of ``who``'s clip (person-to-person, ``color_face``
    source): the mean ΔE*ab between consecutive frames of the bare face's
    skin mean after its colour matrix, with the temporal filter (the
    streaming path) and without it."""
    import numpy as np

    from ..avatar import colour, seams
    from ..avatar.transfer import Avatar
    from . import real_people
    from .sheet import read_video_frames

    marks = real_people.track_person(source, who, max_frames=4 * n)
    idx = sorted(marks)[:n]
    got = read_video_frames(real_people.clip(who), idx)
    out = {}
    for label, smoothing in (("filtered", 0.6), ("unfiltered", 0.0)):
        av = Avatar.from_spec(avatar, source, subject_dir=subject_dir, colour_smoothing=smoothing)
        mu = None
        labs = []
        for i in idx:
            layers = av.layers(got[i], marks[i])
            m = next(lay.color for lay in layers if lay.color is not None) if any(
                lay.color is not None for lay in layers) else colour.identity_matrix()  # fmt: skip
            if mu is None:
                skin = av.analyse(got[i], marks[i]).textures["face"]
                mu = colour.robust_distribution(skin).mean
            rgb = np.clip(colour.apply(m, mu), 0, 255).astype(np.uint8).reshape(1, 1, 3)
            labs.append(seams.lab(rgb)[0, 0])
        d = np.linalg.norm(np.diff(np.asarray(labs), axis=0), axis=1)
        out[label] = round(float(d.mean()), 4)
    out["frames"] = len(idx)
    return out


# --------------------------------------------------------------------------
# bench batch


def _batch_args(p):
    p.add_argument("--videos", type=int, default=4, help="demo videos, one per subject (default 4)")
    p.add_argument("--frames", type=int, default=150, help="frames of each 30 fps video (default 150)")
    p.add_argument("--size", default="480x640", help="frame size HxW of the videos (default 480x640)")
    p.add_argument("--avatar", default="face=ogre,mouth=goblin,nose=ogre,eyes=joker", help="avatar spec")
    p.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray (default 2)")
    p.add_argument("--segment-seconds", type=float, default=10.0, help="as pyengine batch (default 10)")
    p.add_argument("--preset", default="ultrafast", help="encoder preset, same for both runs (default ultrafast)")
    p.add_argument("--crf", type=int, default=23)
    p.add_argument("--workdir", default=None, help="keep the generated videos and models here (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")


@bench("batch", "throughput of pyengine batch on a local Ray vs the same videos one after another", _batch_args)
def bench_batch(args) -> dict:
    """The same ``--videos`` demo videos (each subject's performance, its own
    model as the source, one avatar) through ``pyengine transfer``'s
    streaming engine one after another in this process, then through
    :func:`pyengine.tools.batch.run_batch` on a local Ray with ``--cpus`` CPUs. Ray's
    start is timed separately; the ratio is of frames per second, batch
    (without the start) over sequential."""
    import os
    import tempfile

    from ..aam.model import TrainingConfig, save_model, train
    from ..avatar.spec import parse_avatar_spec
    from ..engine import Engine
    from ..errors import UsageError
    from ..video.pipeline import run as run_pipeline
    from .batch import run_batch
    from .synth import SUBJECTS, training_set, write_performance

    try:
        h, w = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must be HxW, got {args.size!r}") from None
    sources = [s for s in SUBJECTS if s not in set(parse_avatar_spec(args.avatar).values())]
    sources = (sources + [s for s in SUBJECTS if s not in sources])[: args.videos]
    if len(sources) < args.videos:
        raise UsageError(f"--videos at most {len(SUBJECTS)}")
    work = args.workdir or tempfile.mkdtemp(prefix="pyengine-bench-batch-")
    models = os.path.join(work, "models")
    os.makedirs(models, exist_ok=True)
    names = set(sources) | {v for v in parse_avatar_spec(args.avatar).values() if v != "source"}
    for name in sorted(names):
        path = os.path.join(models, f"{name}.npz")
        if not os.path.exists(path):
            _log(args, f"training {name}")
            data = training_set(name, 16, 0, size=(h, w))
            save_model(train([d[0] for d in data], [d[1] for d in data], TrainingConfig(), name_hint=name,
                             progress=False), path)  # fmt: skip
    videos = []
    for i, name in enumerate(sources):
        v = os.path.join(work, f"{name}_{args.frames}_{h}x{w}.mp4")
        if not os.path.exists(v):
            _log(args, f"rendering {name}'s {args.frames}-frame performance")
            write_performance(v, v + ".jsonl", name, n_frames=args.frames, fps=30, seed=10 + i, size=(h, w))
        videos.append((name, v))
    frames = args.frames * len(videos)

    _log(args, f"sequential: {len(videos)} videos one after another")
    seq_dir = os.path.join(work, "sequential")
    os.makedirs(seq_dir, exist_ok=True)
    t0 = time.perf_counter()
    for name, v in videos:
        eng = Engine(os.path.join(models, f"{name}.npz"), args.avatar, subject_dir=models)
        run_pipeline(v, os.path.join(seq_dir, f"{name}.mp4"), eng, preset=args.preset, crf=args.crf, progress=False)
    seq_s = time.perf_counter() - t0

    manifest = os.path.join(work, "manifest.jsonl")
    with open(manifest, "w") as f:
        for name, v in videos:
            job = {"input": v, "output": f"{name}.mp4", "source": os.path.join(models, f"{name}.npz"),
                   "avatar": args.avatar, "preset": args.preset, "crf": args.crf}  # fmt: skip
            f.write(json.dumps(job) + "\n")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from .batch import _import_ray

    ray = _import_ray()
    _log(args, f"starting a local Ray with {args.cpus} CPUs")
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
    start_s = time.perf_counter() - t0
    try:
        _log(args, f"batch: {len(videos)} videos on Ray")
        t0 = time.perf_counter()
        summary = run_batch(manifest, os.path.join(work, "batch"), segment_seconds=args.segment_seconds,
                            force=True, progress=False)  # fmt: skip
        batch_s = time.perf_counter() - t0
    finally:
        ray.shutdown()
    if summary["failed"]:
        from ..errors import PyengineError

        raise PyengineError(f"bench batch: {summary['failed']} jobs failed: {summary['results']}")
    out = {
        "videos": len(videos), "frames_per_video": args.frames, "size": [w, h], "cpus": args.cpus,
        "os_cpus": os.cpu_count(), "segment_seconds": args.segment_seconds,
        "segments": summary["segments"], "preset": args.preset, "crf": args.crf,
        "sequential_s": round(seq_s, 3), "sequential_fps": round(frames / seq_s, 3),
        "ray_start_s": round(start_s, 3), "batch_s": round(batch_s, 3), "batch_fps": round(frames / batch_s, 3),
        "batch_fps_with_ray_start": round(frames / (batch_s + start_s), 3),
        "ratio": round(seq_s / batch_s, 3), "ratio_with_ray_start": round(seq_s / (batch_s + start_s), 3),
        "fit_backends": sorted({b for r in summary["results"] for b in r.get("fit_backends", [])}),
        "workdir": work,
    }  # fmt: skip
    if not args.json:
        print(json.dumps(out, indent=2))
    return out


# --------------------------------------------------------------------------
# stage timings: the compositor on a synthetic face, the per-frame transfer
# (imported lazily like the rest of this module: `pyengine --help` builds this
# module's parser and should not load OpenCV, the models or the compositor)


def _smooth_texture(h: int, w: int, rng):
    """(h, w, 3) float RGB: gradients plus a few sinusoids (bilinear matters)."""
    import numpy as np

    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rgb = np.empty((h, w, 3))
    for c in range(3):
        f = rng.uniform(0.02, 0.15, size=2)
        ph = rng.uniform(0, 2 * np.pi, size=2)
        rgb[..., c] = 128 + 60 * np.sin(f[0] * x + ph[0]) * np.cos(f[1] * y + ph[1]) + 40 * (x / w - y / h)
    return np.clip(rgb, 0, 255)


def _premul(rgb, alpha):
    import numpy as np

    out = np.empty(alpha.shape + (4,), dtype=np.uint8)
    out[..., :3] = np.rint(rgb * alpha[..., None])
    out[..., 3] = np.rint(alpha * 255)
    return out


def bench_scene(
    frame_shape: tuple[int, int] = (480, 640), face_size: tuple[int, int] = (220, 320), seed: int = 0
) -> tuple:
    """A synthetic frame and the layers of one face composite (DESIGN §6):
    the bare face on the canonical grid (the template's 111 triangles,
    feathered alpha), the four inner components (their own textures, a
    colour matrix each, alpha = a soft component mask), and the
    missing-texture layer (mouth and eye holes, sampled from the frame
    itself). The face's destination mesh spans ``face_size = (w, h)`` pixels,
    slightly rotated and deformed, in a ``frame_shape = (H, W)`` frame.
    """
    import math

    import numpy as np

    from ..aam.landmarks import canonical_template
    from ..avatar.render import Layer

    rng = np.random.default_rng(seed)
    t = canonical_template()
    gh, gw = t.grid_shape
    pts = t.points.astype(np.float64)
    H, W = frame_shape
    frame_rgb = _smooth_texture(H, W, rng)
    frame = np.empty((H, W, 4), dtype=np.uint8)
    frame[..., :3] = np.rint(frame_rgb)
    frame[..., 3] = 255

    # destination: template scaled to face_size, rotated 6 degrees, jittered
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    unit = (pts - (lo + hi) / 2) / (hi - lo)
    p = unit * np.asarray(face_size, dtype=np.float64)
    a = math.radians(6.0)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p = p @ rot.T + np.array([W / 2 + 10.3, H / 2 - 3.7]) + rng.normal(0, 1.5, size=p.shape)
    dst = p.astype(np.float32)
    src = pts.astype(np.float32)

    # bare face: opaque inside, feathered silhouette towards the jaw line
    yy, xx = np.mgrid[0:gh, 0:gw].astype(np.float64)
    centre = pts.mean(axis=0)
    r = np.hypot((xx - centre[0]) / (gw / 2), (yy - centre[1]) / (gh / 2))
    face_alpha = np.clip((1.05 - r) / 0.25, 0, 1)
    layers = [Layer(_premul(_smooth_texture(gh, gw, rng), face_alpha), src, dst, t.triangles)]

    comps = [c for c in ("right_eye", "left_eye", "nose", "mouth") if c in t.component_triangles]
    for c in comps:
        tris = t.component_triangles[c]
        used = np.unique(tris)
        cx, cy = pts[used].mean(axis=0)
        ext = np.ptp(pts[used], axis=0) / 2 + 4
        soft = np.clip(1.2 - np.hypot((xx - cx) / ext[0], (yy - cy) / ext[1]), 0, 1)
        m = np.hstack([np.eye(3) * rng.uniform(0.9, 1.1, 3), rng.uniform(-0.05, 0.05, (3, 1))])
        m[0, 1] = 0.03
        layers.append(Layer(_premul(_smooth_texture(gh, gw, rng), soft), src, dst, tris, color=m.astype(np.float32)))

    # missing texture: copied from the source frame around the same landmarks
    holes = [v for v in t.hole_triangles.values()]
    if holes:
        src_frame = (dst + rng.normal(0, 0.7, size=dst.shape)).astype(np.float32)
        layers.append(Layer(frame.copy(), src_frame, dst, np.concatenate(holes)))
    return frame, layers


def _time_ms(fn, repeats: int, min_seconds: float) -> float:
    """Median milliseconds of ``fn()`` over at least ``repeats`` calls and ``min_seconds``."""
    import numpy as np

    fn()  # warm-up
    times = []
    start = time.perf_counter()
    while len(times) < repeats or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if len(times) >= 100 * max(repeats, 1):
            break
    return float(np.median(times) * 1e3)


def compose_timings(
    repeats: int = 50,
    reference_repeats: int = 3,
    threads: int = 0,
    frame_shape: tuple[int, int] = (480, 640),
    face_size: tuple[int, int] = (220, 320),
    seed: int = 0,
) -> dict:
    """Milliseconds per face composite for every native backend and the
    numpy reference, on :func:`bench_scene`, in one run.

    Returns one JSON-able object: ``backends[name] = {"ms_per_face",
    "mean_abs_diff_vs_reference", "max_abs_diff_vs_reference"}`` plus, for
    the default native backend, ``speedup_vs_reference`` (also at top level).
    """
    import numpy as np

    from ..avatar.compose import REFERENCE, _native, default_native_backend, native_backends, native_layers
    from ..avatar.render import composite_reference

    frame0, layers = bench_scene(frame_shape, face_size, seed)
    ref = frame0.copy()
    composite_reference(ref, layers)

    def runner(name, n_threads=threads):
        work = frame0.copy()
        if name == REFERENCE:
            return lambda: composite_reference(work, layers)
        tuples = native_layers(layers)
        mod = _native()
        return lambda: mod.composite(work, tuples, name, n_threads)

    out: dict = {
        "frame": [int(frame_shape[0]), int(frame_shape[1])],
        "face_px": [int(face_size[0]), int(face_size[1])],
        "layers": len(layers),
        "triangles": int(sum(len(ly.triangles) for ly in layers)),
        "face_triangles": int(len(layers[0].triangles)),
        "threads": int(threads) if threads else "auto",
        "cpus": _cpu_count(),
        "backends": {},
    }
    names = native_backends()
    for name in names:
        res = frame0.copy()
        _native().composite(res, native_layers(layers), name, threads)
        diff = np.abs(res.astype(np.int16) - ref.astype(np.int16))
        out["backends"][name] = {
            "ms_per_face": round(_time_ms(runner(name), repeats, 0.5), 4),
            "mean_abs_diff_vs_reference": round(float(diff.mean()), 4),
            "max_abs_diff_vs_reference": int(diff.max()),
        }
        if name != "wgpu" and out["cpus"] > 1 and threads != 1:  # the GPU backend has no CPU threads
            out["backends"][name]["ms_per_face_1_thread"] = round(_time_ms(runner(name, 1), repeats, 0.5), 4)
    out["backends"][REFERENCE] = {"ms_per_face": round(_time_ms(runner(REFERENCE), reference_repeats, 0.0), 3)}
    ref_ms = out["backends"][REFERENCE]["ms_per_face"]
    if names:
        default = default_native_backend()
        out["default_backend"] = default
        speedup = ref_ms / out["backends"][default]["ms_per_face"]
        out["backends"][default]["speedup_vs_reference"] = round(speedup, 1)
        out["speedup_vs_reference"] = round(speedup, 1)
    return out


def _cpu_count() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def format_compose(result: dict) -> str:
    """Human-readable lines for :func:`compose_timings`'s result."""
    lines = [
        f"compose: {result['face_px'][0]}x{result['face_px'][1]} px face, {result['layers']} layers, "
        f"{result['triangles']} triangles ({result['face_triangles']} in the face mesh), "
        f"{result['frame'][1]}x{result['frame'][0]} frame, threads {result['threads']} of {result['cpus']} CPUs"
    ]
    for name, r in result["backends"].items():
        extra = ""
        if "speedup_vs_reference" in r:
            extra += f"  {r['speedup_vs_reference']:.1f}x the reference (default)"
        if "max_abs_diff_vs_reference" in r:
            extra += f"  |diff| mean {r['mean_abs_diff_vs_reference']:.3f} max {r['max_abs_diff_vs_reference']}"
        if "ms_per_face_1_thread" in r:
            extra = f" ({r['ms_per_face_1_thread']:.3f} on 1 thread)" + extra
        lines.append(f"  {name:10s} {r['ms_per_face']:9.3f} ms/face{extra}")
    return "\n".join(lines)


def transfer_timings(
    frames,
    points,
    source,
    avatar,
    subject_dir=None,
    modes=("clone", "reshape"),
    colour_method: str = "pca",
    reference_frames: int = 5,
    warmup: int = 2,
    cv_threads: int | None = 1,
) -> dict:
    """Milliseconds per frame of :meth:`Avatar.layers` (the streaming
    engine's per-frame transfer) for each mode, median over ``frames``
    (RGB uint8) driven by ``points`` ((68, 2) each), and of the float64
    reference path (:meth:`Avatar.analyse_reference`) on the first
    ``reference_frames`` of them, in the same run.

    ``avatar``: a spec (``face=ogre,eyes=joker``, names resolved in
    ``subject_dir``) or ``{component: Model}``. ``cv_threads``: OpenCV's
    thread count while timing (1: one core; None: leave it). The fast path's
    BLAS calls stay single-threaded by construction; for a one-core
    reference figure run with ``OPENBLAS_NUM_THREADS=1``.
    """
    import cv2
    import numpy as np

    from ..avatar.spec import SOURCE, load_avatar_models, parse_avatar_spec, spec_label
    from ..avatar.transfer import Avatar

    frames = list(frames)
    points = [np.asarray(p, dtype=np.float64) for p in points]
    if not frames or len(frames) != len(points):
        raise ValueError(f"need as many landmark sets as frames, got {len(frames)} and {len(points)}")
    if isinstance(avatar, str):
        parts = parse_avatar_spec(avatar)
        models = load_avatar_models(parts, subject_dir, source=source)
        label = spec_label({c: (source.name if v == SOURCE else v) for c, v in parts.items()})
    else:
        models, label = dict(avatar), None
    old_threads = cv2.getNumThreads()
    if cv_threads is not None:
        cv2.setNumThreads(int(cv_threads))
    out = {
        "avatar": label or spec_label({c: m.name for c, m in models.items()}),
        "size": list(np.asarray(frames[0]).shape[:2]),
        "colour": colour_method,
        "cv_threads": cv2.getNumThreads(),
        "modes": {},
    }
    try:
        for mode in modes:
            av = Avatar(source, models, mode=mode, colour_method=colour_method)
            for k in range(min(warmup, len(frames))):  # builds the per-avatar tables
                av.layers(frames[k], points[k])
            fast = []
            for rgb, pts in zip(frames, points):
                t = time.perf_counter()
                av.layers(rgb, pts)
                fast.append(time.perf_counter() - t)
            slow = []
            for rgb, pts in list(zip(frames, points))[: max(0, int(reference_frames))]:
                t = time.perf_counter()
                av.analyse_reference(rgb, pts)
                slow.append(time.perf_counter() - t)
            ms = np.asarray(fast) * 1e3
            r = {"frames": len(fast), "ms_median": float(np.median(ms)), "ms_p90": float(np.percentile(ms, 90))}
            if slow:
                r["reference_ms_median"] = float(np.median(slow) * 1e3)
                r["speedup"] = r["reference_ms_median"] / r["ms_median"]
            out["modes"][mode] = r
    finally:
        cv2.setNumThreads(old_threads)
    return out


#: The variants :func:`transfer_costs` times against each other (``Avatar`` settings, clone mode).
COST_VARIANTS = {
    "no_colour": {"colour_method": "none"},  # the transfer without any colour work (--color none)
    # the paper's Eq. 16 alone (the foreign components to the bare face), before issue 16's colour work
    "paper_colour": {"color_face": "avatar", "colour_smoothing": 0.0},
    "default": {},  # Eq. 16 for the foreign components, the face in the person's light, filtered in time
    "no_forehead_blend": {"forehead_blend": False},  # the default without issue 13's forehead blend
}


def transfer_costs(frames, points, source, avatar: str, subject_dir=None, rounds: int = 3, warmup: int = 2,
                   cv_threads: int | None = 1) -> dict:  # fmt: skip
    """What the colour work and the forehead blend cost per frame, each against the same
    transfer without it, in one run: :meth:`Avatar.layers` (clone mode, the streaming path)
    of every variant of :data:`COST_VARIANTS`, timed frame by frame in turn (the order
    rotated each frame, ``rounds`` passes over ``frames``), so a busy machine slows them
    alike. Medians in ms, and the medians of the paired per-frame differences: ``colour_ms`` =
    default − no_colour (all the colour work), ``issue16_colour_ms`` = default − paper_colour
    (the face in the person's light, the temporal filter, over the paper's Eq. 16),
    ``forehead_blend_ms`` = default − no_forehead_blend."""
    import cv2
    import numpy as np

    from ..avatar.transfer import Avatar

    frames = list(frames)
    points = [np.asarray(p, dtype=np.float64) for p in points]
    avatars = {k: Avatar.from_spec(avatar, source, subject_dir=subject_dir, **kw) for k, kw in COST_VARIANTS.items()}
    old_threads = cv2.getNumThreads()
    if cv_threads is not None:
        cv2.setNumThreads(int(cv_threads))
    times = {k: [] for k in avatars}
    try:
        for av in avatars.values():
            for k in range(min(warmup, len(frames))):
                av.layers(frames[k], points[k])
        names = list(avatars)
        n = 0
        for _ in range(max(1, int(rounds))):
            for rgb, pts in zip(frames, points):
                for k in names[n % len(names):] + names[: n % len(names)]:
                    t = time.perf_counter()
                    avatars[k].layers(rgb, pts)
                    times[k].append(time.perf_counter() - t)
                n += 1
    finally:
        cv2.setNumThreads(old_threads)
    ms = {k: np.asarray(v) * 1e3 for k, v in times.items()}
    out = {"avatar": avatars["default"].label, "frames": len(ms["default"]), "mode": "clone",
           "ms_median": {k: round(float(np.median(v)), 3) for k, v in ms.items()}}  # fmt: skip
    out["colour_ms"] = round(float(np.median(ms["default"] - ms["no_colour"])), 3)
    out["issue16_colour_ms"] = round(float(np.median(ms["default"] - ms["paper_colour"])), 3)
    out["forehead_blend_ms"] = round(float(np.median(ms["default"] - ms["no_forehead_blend"])), 3)
    return out


# --------------------------------------------------------------------------
# bench live


def _live_args(p):
    p.add_argument("--frames", type=int, default=300, help="frames sent in real time (default 300: 10 s)")
    p.add_argument("--size", default="640x360", help="WIDTHxHEIGHT of the generated clip (default 640x360)")
    p.add_argument("--fps", type=int, default=30, help="frame rate of the clip (default 30)")
    p.add_argument("--source", default="alice", help="synthetic source subject (default alice)")
    p.add_argument("--avatar", default="face=ogre,mouth=goblin,nose=ogre,eyes=joker", help="avatar spec")
    p.add_argument("--behind", default="drop", choices=("drop", "pass", "wait"), help="--behind (default drop)")
    p.add_argument("--backend", default="auto", help="fitting backend (default auto)")
    p.add_argument("--workdir", default=None, help="keep the generated clip and models here (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")


@bench("live", "latency of a clip sent in real time over UDP (mpegts) through transfer, received over UDP", _live_args)
def bench_live(args) -> dict:
    """The clip (zerolatency H.264, like a live encoder's) is sent over UDP on
    127.0.0.1 at its own pace into ``pyengine transfer`` (a child process, live
    mode), whose output goes over UDP to a receiver thread here. Reported: the
    transfer's own per-frame latency (decoded → sent, from ``--stats``) and
    the wire-to-wire latency (sent by the sender → decoded by the receiver)."""
    import os
    import subprocess
    import tempfile
    from fractions import Fraction

    import av
    import numpy as np

    from ..errors import PyengineError, UsageError
    from ..video import live
    from .synth import write_performance

    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size {args.size!r}: expected WIDTHxHEIGHT") from None
    work = args.workdir or tempfile.mkdtemp(prefix="pyengine-bench-live-")
    models = _synthetic_models(args, work)
    clip = os.path.join(work, f"live_{w}x{h}_{args.frames}.mp4")
    if not os.path.exists(clip):
        raw = clip + ".src.mp4"
        _log(args, f"rendering a {args.frames}-frame {w}x{h} {args.fps} fps performance of {args.source}")
        write_performance(raw, raw + ".jsonl", args.source, n_frames=args.frames, fps=args.fps, seed=1,
                          size=(h, w), audio=False)  # fmt: skip
        with av.open(raw) as i, av.open(clip + ".partial.mp4", "w") as o:  # as a live encoder sends it
            vs = o.add_stream("libx264", rate=args.fps)
            vs.width, vs.height, vs.pix_fmt = w, h, "yuv420p"
            vs.options = {"tune": "zerolatency", "preset": "veryfast", "crf": "20"}
            for k, f in enumerate(i.decode(video=0)):
                f.pts, f.time_base = k, Fraction(1, args.fps)
                for p in vs.encode(f):
                    o.mux(p)
            for p in vs.encode():
                o.mux(p)
        os.replace(clip + ".partial.mp4", clip)
    pin, pout = live.free_udp_ports(2)
    stats_path = os.path.join(work, "live_stats.json")
    rx = live.Receiver(f"udp://127.0.0.1:{pout}", timeout=5, open_timeout=120)
    if not rx.wait_bound(60):
        raise PyengineError(f"bench live: the receiver could not listen on UDP port {pout}: {rx.error}")
    cmd = [sys.executable, "-m", "pyengine", "transfer", f"udp://127.0.0.1:{pin}", "-o", f"udp://127.0.0.1:{pout}",
           "--source", os.path.join(models, f"{args.source}.npz"), "--avatar", args.avatar, "--subjects", models,
           "--behind", args.behind, "--timeout", "2", "--stats", stats_path, "--quiet",
           "--backend", args.backend]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        if not live.wait_udp_bound(pin, 120, alive=lambda: proc.poll() is None):
            raise PyengineError(f"bench live: transfer did not start: {proc.communicate()[1].decode().strip()}")
        _log(args, f"sending {args.frames} frames in real time")
        sent = live.send_realtime(clip, f"udp://127.0.0.1:{pin}?pkt_size=1316")
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        rx.join(30)
        rx.stop()
    if proc.returncode != 0:
        raise PyengineError(f"bench live: transfer exited {proc.returncode}: {err.decode().strip()}")
    with open(stats_path) as f:
        st = json.load(f)
    with av.open(clip) as c:
        tb = c.streams.video[0].time_base
    sent_s = sorted((float(p * tb), t) for p, t in sent.items())
    s0 = sent_s[0][0]
    by_time = {round(s - s0, 3): t for s, t in sent_s}
    wire = []
    if rx.frames:
        r0 = rx.frames[0][0]
        for p, t in rx.frames:
            a = by_time.get(round(float((p - r0) * Fraction(1, 90000)), 3))
            if a is not None:
                wire.append((t - a) * 1000.0)
    wire_ms = np.asarray(wire)
    out = {
        "size": [w, h], "fps": args.fps, "frames_sent": len(sent), "frames_received": len(rx.frames),
        "frames_out": st["frames_out"], "frames_dropped": st["frames_dropped"], "frames_passed": st["frames_passed"],
        "frames_tracked": st.get("frames_tracked"), "behind": st["behind"],
        "latency_ms": st["latency_ms"],
        "wire_to_wire_ms": {
            "frames": int(wire_ms.size),
            **({"p50": round(float(np.percentile(wire_ms, 50)), 2), "p95": round(float(np.percentile(wire_ms, 95)), 2),
                "max": round(float(wire_ms.max()), 2)} if wire_ms.size else {}),
        },
        "stages_ms": {k: v["ms_per_frame"] for k, v in st["stages_ms"].items()},
        "fit_backend": st.get("fit_backend"), "cpus": _cpu_count(), "workdir": work,
    }  # fmt: skip
    if not args.json:
        print(json.dumps(out, indent=2))
    return out
from . import bench_look, bench_track  # noqa: E402, F401  (register `bench look`, `bench track`)
