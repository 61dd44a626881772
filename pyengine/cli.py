"""Command line: ``pyengine COMMAND ...``.

Each command lives in a small ``cmd_*`` function that parses nothing itself;
errors a user can act on are :class:`~pyengine.errors.PyengineError` and end
as one line on stderr with the error's exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .errors import PyengineError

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
    p.add_argument("directory", help="directory of images (png/jpg/ppm) with a .pts beside each")
    p.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    p.add_argument("--variance", type=float, default=0.98, help="retained variance (default 0.98)")
    p.add_argument("--shape-modes", type=int, default=None, help="cap on fitting shape modes")
    p.add_argument("--appearance-modes", type=int, default=None, help="cap on fitting appearance modes")
    p.add_argument("--levels", type=int, default=2, help="fitting pyramid levels, each half the size (default 2)")
    p.add_argument("--pixels", type=int, default=10000, help="fine-level reference-frame pixels (default 10000)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


@command("train", "train a person-specific AAM from annotated images", _train_args)
def cmd_train(args):
    from .model import TrainingConfig, load_training_set, save_model, train

    cfg = TrainingConfig(
        variance=args.variance,
        max_shape_modes=args.shape_modes,
        max_appearance_modes=args.appearance_modes,
        n_levels=args.levels,
        target_pixels=args.pixels,
    )
    images, shapes, names = load_training_set(args.directory)
    model = train(images, shapes, cfg, name_hint=args.directory, progress=not args.quiet, names=names)
    save_model(model, args.output)
    if not args.quiet:
        print(f"wrote {args.output}", file=sys.stderr)


# ------------------------------------------------------------------- inspect
def _inspect_args(p):
    p.add_argument("model", help="model file")
    p.add_argument("--json", action="store_true", help="machine-readable output")


@command("inspect", "describe a model file: components, modes, variance kept, frame sizes", _inspect_args)
def cmd_inspect(args):
    from .model import describe, load_model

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
        help="per-frame landmarks as JSON lines {frame, pts} (default: performance.jsonl beside the video)",
    )
    p.add_argument("--frames", type=int, default=5, help="source frames (columns), picked for variety (default 5)")
    p.add_argument("--color", choices=("none", "pca", "mk"), default="pca", help="colour correction (default pca)")
    p.add_argument(
        "--reference",
        default="skin",
        help="colour reference: skin (the bare face's, default), a mean+covariance .json, or a sample image",
    )
    p.add_argument("--cell-height", type=int, default=200, help="height of each cell in pixels (default 200)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


@command("sheet", "contact sheet: source frames, then each avatar reshaped and cloned (paper Figs. 5-9)", _sheet_args)
def cmd_sheet(args):
    import os

    from .colour import load_reference
    from .errors import UsageError
    from .model import load_model
    from .sheet import make_sheet, read_landmarks_jsonl, write_sheet

    source = load_model(args.source)
    subjects = args.subjects if args.subjects is not None else os.path.dirname(os.path.abspath(args.source))
    reference = None if args.reference == "skin" else load_reference(args.reference)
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
        colour_method=args.color,
        reference=reference,
        cell_height=args.cell_height,
    )
    write_sheet(args.output, img)
    if not args.quiet:
        print(f"wrote {args.output} ({img.shape[1]}x{img.shape[0]})", file=sys.stderr)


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


if __name__ == "__main__":
    raise SystemExit(main())
