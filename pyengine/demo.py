"""The built-in demo: everything the engine does, on the synthetic subjects.

``pyengine demo`` (the README's first command) writes the demo subjects,
trains each subject's model and describes it. Later stages add to it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def _say(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def run_demo(outdir: str = "demo_out", n_frames: int = 150, quiet: bool = False) -> dict:
    """Run the demo into ``outdir``; returns a summary dict."""
    from .model import TrainingConfig, describe, load_model, load_training_set, save_model, train
    from .synth import SUBJECTS, write_demo_data

    out = Path(outdir)
    subjects_dir = out / "subjects"
    models_dir = out / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _say(quiet, f"demo: writing {len(SUBJECTS)} synthetic subjects to {subjects_dir}")
    write_demo_data(subjects_dir, n_frames=n_frames, quiet=quiet)
    summary = {"subjects": {}, "outdir": str(out)}
    for name in SUBJECTS:
        images, shapes, _ = load_training_set(subjects_dir / name)
        model = train(images, shapes, TrainingConfig(), name_hint=name, progress=not quiet)
        path = models_dir / f"{name}.npz"
        save_model(model, path)
        m = load_model(path)
        _say(quiet, describe(m))
        summary["subjects"][name] = {"model": str(path), "components": sorted(m.components)}
    _say(quiet, f"demo: done in {time.perf_counter() - t0:.1f} s; models in {models_dir}")
    return summary
