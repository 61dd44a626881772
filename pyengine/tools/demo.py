"""The built-in demo: everything the engine does, on the synthetic subjects.

``pyengine demo`` (the README's first command):

1. writes the synthetic demo subjects (training images + ``.pts``, one
   performance video each) to ``OUTDIR/subjects``;
2. trains each subject's model into ``OUTDIR/models/NAME.npz``;
3. streams the source's performance video through the engine with a hybrid
   avatar into ``OUTDIR/demo.mp4`` (same frames, timestamps and audio);
4. draws a contact sheet of the avatars (``OUTDIR/sheet.png``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

DEMO_SOURCE = "alice"
DEMO_AVATAR = "face=ogre,mouth=goblin,nose=ogre,eyes=joker"
SHEET_AVATARS = ("ogre", "joker", DEMO_AVATAR, "face=goblin,eyes=elf,nose=joker,mouth=ogre")


def _say(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def run_demo(outdir: str = "demo_out", n_frames: int = 150, quiet: bool = False) -> dict:
    """Run the demo into ``outdir``; returns a summary dict (also written to
    ``OUTDIR/summary.json``)."""
    from ..aam.model import TrainingConfig, describe, load_model, load_training_set, save_model, train
    from ..engine import Engine
    from ..video.pipeline import run
    from .sheet import make_sheet, write_sheet
    from .synth import SUBJECTS, write_demo_data

    out = Path(outdir)
    subjects_dir = out / "subjects"
    models_dir = out / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _say(quiet, f"demo: writing {len(SUBJECTS)} synthetic subjects to {subjects_dir}")
    write_demo_data(subjects_dir, n_frames=n_frames, quiet=quiet)
    summary: dict = {"outdir": str(out), "subjects": {}}
    for name in SUBJECTS:
        images, shapes, _ = load_training_set(subjects_dir / name)
        model = train(images, shapes, TrainingConfig(), name_hint=name, progress=not quiet)
        path = models_dir / f"{name}.npz"
        save_model(model, path)
        m = load_model(path)
        _say(quiet, describe(m))
        summary["subjects"][name] = {"model": str(path), "components": sorted(m.components)}

    video = subjects_dir / DEMO_SOURCE / "performance.mp4"
    result = out / "demo.mp4"
    _say(quiet, f"demo: {DEMO_SOURCE}'s performance -> avatar {DEMO_AVATAR} -> {result}")
    engine = Engine(models_dir / f"{DEMO_SOURCE}.npz", DEMO_AVATAR, subject_dir=models_dir)
    stats = run(video, result, engine, progress=not quiet, stats_path=str(out / "stats.json"))
    st = stats.as_dict()
    summary["video"] = {
        "input": str(video),
        "output": str(result),
        "frames": st["frames_out"],
        "tracked": st.get("frames_tracked"),
        "fps": st["fps"],
    }
    _say(quiet, f"demo: {st['frames_out']} frames, {st.get('frames_tracked')} tracked, {st['fps']} fps")

    sheet = out / "sheet.png"
    img = make_sheet(load_model(models_dir / f"{DEMO_SOURCE}.npz"), video, list(SHEET_AVATARS), subject_dir=models_dir)
    write_sheet(sheet, img)
    summary["sheet"] = str(sheet)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    _say(quiet, f"demo: done in {summary['seconds']} s: {result}, {sheet}")
    return summary
