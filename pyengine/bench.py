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
Then the tracker runs on each subject's performance video (rendered, or
``--demo DIR`` from ``pyengine demo-data``): fraction of frames tracked and
mean normalised error against the ground truth on the tracked frames.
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
        from .errors import UsageError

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

    from .model import align_to
    from .synth import similarity

    init = align_to(start, truth)
    c = init.mean(axis=0)
    size = float(np.ptp(truth, axis=0).max())
    t = c + rng.uniform(-shift, shift, 2) * size
    return similarity(init - c, 1 + rng.uniform(-scale, scale), rng.uniform(-rot, rot), t[0], t[1])


def _size(args) -> tuple[int, int]:
    from .errors import UsageError

    try:
        h, w = (int(v) for v in str(args.size).lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must be HxW, e.g. 480x640, got {args.size!r}") from None
    if not (32 <= h <= 4096 and 32 <= w <= 4096):
        raise UsageError(f"--size out of range: {args.size!r}")
    return h, w


def _training_config(args):
    from dataclasses import replace

    from .model import TrainingConfig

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
        from .io import Reader, frame_to_rgb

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


@bench("fit", "AAM fitting: speed, accuracy and robustness on synthetic subjects; tracking", _fit_args)
def bench_fit(args) -> dict:
    import numpy as np

    from . import fit as fitmod
    from . import synth
    from .landmarks import normalised_error
    from .model import train
    from .track import Tracker

    names = list(synth.SUBJECTS) if args.subjects == "all" else [s.strip() for s in args.subjects.split(",")]
    for n in names:
        if n not in synth.SUBJECTS:
            from .errors import UsageError

            raise UsageError(f"unknown subject {n!r} (known: {', '.join(synth.SUBJECTS)})")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    for b in backends:
        if b not in fitmod.BACKENDS:
            from .errors import UsageError

            raise UsageError(f"unknown backend {b!r} (numpy, opencl)")
    options = {"composition": args.composition}
    if args.max_iters:
        mi = tuple(int(v) for v in str(args.max_iters).split(","))
        options["max_iters"] = mi[0] if len(mi) == 1 else mi
    cfg = _training_config(args)
    rng = np.random.default_rng(args.seed)
    per = {b: {s: {"ms": [], "batched_ms": [], "iters": [], "err": [], "init_err": []} for s in SETS} for b in backends}
    track = {b: {"frames": 0, "tracked": 0, "err": [], "ms": []} for b in backends}
    subjects_out = {}
    t_start = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        ts = synth.training_set(name, 16, args.seed, size=_size(args))
        model = train([a for a, _ in ts], [b for _, b in ts], cfg, name_hint=name, progress=False)
        # held out: other expressions, poses, lights
        test = synth.training_set(name, args.fits, args.seed + 1000, size=_size(args))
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
        fitters = {b: fitmod.Fitter(model, backend=b, device=args.device, **options) for b in backends}
        for b, f in fitters.items():
            if f.backend != b:
                _log(args, f"backend {b} unavailable, skipped")
        fitters = {b: f for b, f in fitters.items() if f.backend == b}
        for set_name, (sc, rot, sh) in SETS.items():
            inits = [_perturb(lv.s0, t, rng, sc, rot, sh) for t in truths]
            for b, f in fitters.items():
                acc = per[b][set_name]
                f.fit(imgs[0], inits[0])  # warm up
                for img, init, truth in zip(imgs, inits, truths):
                    t = time.perf_counter()
                    r = f.fit(img, init)
                    acc["ms"].append(1000 * (time.perf_counter() - t))
                    acc["iters"].append(r.iterations)
                    acc["err"].append(normalised_error(r.shape, truth))
                    acc["init_err"].append(normalised_error(init, truth))
                for i in range(0, len(imgs) - args.batch + 1, max(args.batch, 1)):
                    t = time.perf_counter()
                    f.fit_batch(imgs[i : i + args.batch], inits[i : i + args.batch])
                    acc["batched_ms"].append(1000 * (time.perf_counter() - t) / args.batch)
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

    results = {}
    for b in backends:
        if not per[b]["small"]["ms"]:
            continue
        res = {}
        for set_name in SETS:
            acc = per[b][set_name]
            err = np.asarray(acc["err"])
            res[set_name] = {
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
        "subjects": subjects_out,
        "config": {
            "training": {
                k: getattr(cfg, k)
                for k in ("n_levels", "variance", "max_shape_modes", "max_appearance_modes", "target_pixels")
            },
            "fit": {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()},
            "fits_per_subject_and_set": args.fits,
            "batch": args.batch,
            "sets": {k: {"scale": v[0], "rotation_deg": v[1], "shift": v[2]} for k, v in SETS.items()},
            "seed": args.seed,
            "size": list(_size(args)),
        },
        "results": results,
        "seconds": round(time.perf_counter() - t_start, 1),
    }
    if not args.json:
        _print_fit(out)
    return out


def _print_fit(out: dict) -> None:
    def f(v, spec=".2f"):
        return "-" if v is None else format(v, spec)

    for b, res in out["results"].items():
        for s in SETS:
            r = res[s]
            print(
                f"{b:6s} {s:5s}: ms median {f(r['ms']['median'])} p90 {f(r['ms']['p90'])} | batched "
                f"{f(r['batched_ms']['median'])} p90 {f(r['batched_ms']['p90'])}"
                f" | iters {f(r['iterations']['median'], '.0f')}"
                f" | error mean {f(r['error']['mean'], '.4f')} median {f(r['error']['median'], '.4f')}"
                f" <0.05 {f(100 * r['error']['below_0.05'], '.1f')}%"
            )
        if "tracking" in res:
            t = res["tracking"]
            print(
                f"{b:6s} track: {100 * t['tracked_fraction']:.1f}% of {t['frames']} frames tracked, "
                f"error mean {f(t['error_mean'], '.4f')}, {f(t['ms_per_frame']['median'], '.1f')} ms/frame"
            )
