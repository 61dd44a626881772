"""``pyengine bench track``: is the avatar on the right person, in every frame that shows them?

Scenes (per scene and model: frames where the person is visible, ``coverage``, ``wrong``, median
error, re-detections, shot cuts, ms per frame):

* **real** clips from ``tests/data`` (reference: dlib's 68 landmarks on every frame): the woman
  (``face_clip.mp4``), the man (``man_clip.mp4``), the man then a cut to a title
  (``cut_clip.mp4``), and two multi-person clips built from them here (nothing big is committed):
  ``side_by_side`` (the woman on the left, the man on the right, every frame) and ``cut_together``
  (woman, hard cut to the man, hard cut back to the woman). Who is where is known by
  construction (the half of the frame, the frame range), so ``wrong`` never relies on the
  tracker's own identity check;
* **synthetic** scenes from :mod:`pyengine.tools.synth` with exact landmarks
  (:func:`pyengine.tools.synth.track_scene`): two subjects, shot cuts, head turns, partial
  occluders and motion blur.

Definitions: a frame *shows* the person when the reference has their face (real: dlib finds a
face in the person's region; synthetic: the scene says so and at most half the face is covered).
``coverage`` = frames showing the person in which the tracker puts a shape on them (its centre
within the reference face's landmark box) / frames showing them. ``wrong`` = tracked frames whose
shape is not on the person (on another person, or where the person is not in the frame) / tracked
frames; ``wrong_on_other_person`` counts the frames among those whose shape centre lies on another
person's face. ``median_error``: the tracker's landmarks against the reference
(:func:`~pyengine.aam.landmarks.normalised_error`) on the covered frames. ``ms_per_frame``: the
tracker's ``step`` (fit, failure checks, re-detection, identity checks), and
``ms_per_frame_tracking`` the same over the frames tracked from the previous frame on the whole face
(nothing lost); ``from_visible`` counts the frames kept on their visible part (a covered face,
:mod:`pyengine.aam.accept`), ``ms_per_frame_visible`` their mean step.
The trackers fit as the engine does (robust, with occlusion handling on by default;
``--least-squares`` for ``pyengine track``'s fit). ``basin``: on every 8th frame of the woman's and
the man's clips, 4 fits each from dlib's landmarks scaled by up to ±10%, turned by up to ±10° and
moved by up to ±8% of the eye-corner distance; ``converged`` = the fraction ending within 0.05 of
dlib's landmarks, with the fit the tracker runs; ``restarts``: the same starts with
``Fitter(restarts=True)`` (``restarted``: the fits whose first fit scored above the model's
threshold and were fitted again from :data:`pyengine.aam.fit.RESTARTS` variations of the start).
Beside the basin, what the reference allows (:func:`basin`): ``reference_off_model`` (how far
dlib's landmarks lie from the model's shape space: no fit, a model instance, gets much closer),
``from_reference`` (fits started at the reference itself) and ``failing_frames``.
"""

from __future__ import annotations

import os
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from .bench import bench

DATA = Path(__file__).resolve().parents[2] / "tests" / "data"
WOMAN = DATA / "face_clip.mp4"
MAN = DATA / "man_clip.mp4"
CUT = DATA / "cut_clip.mp4"
#: Frames of the multi-person clips.
SIDE_BY_SIDE_FRAMES = 144
CUT_SEGMENTS = ((WOMAN, 0, 100), (MAN, 0, 72), (WOMAN, 100, 172))


@lru_cache(maxsize=4)
def read_clip(path) -> tuple[np.ndarray, ...]:
    """Every frame of a clip (RGB uint8), read once per process."""
    from ..video.io import Reader, frame_to_rgb

    r = Reader(os.fspath(path))
    try:
        return tuple(frame_to_rgb(f) for f in r.frames())
    finally:
        r.close()


def side_by_side(n: int = SIDE_BY_SIDE_FRAMES) -> tuple[list[np.ndarray], dict]:
    """The woman (left half) and the man (right half, his clip played forth and back) in every
    frame: ``(frames, truth)`` with ``truth[person] = [(x0, x1) region or None per frame]``."""
    w, m = read_clip(WOMAN), read_clip(MAN)
    mm = list(m) + list(m[::-1])
    frames = [np.ascontiguousarray(np.concatenate([w[i % len(w)], mm[i % len(mm)]], axis=1)) for i in range(n)]
    half = w[0].shape[1]
    return frames, {"woman": [(0, half)] * n, "man": [(half, 2 * half)] * n}


def cut_together() -> tuple[list[np.ndarray], dict]:
    """The woman, a hard cut to the man, a hard cut back to the woman: ``(frames, truth)``."""
    frames: list[np.ndarray] = []
    truth: dict[str, list] = {"woman": [], "man": []}
    for path, a, b in CUT_SEGMENTS:
        clip = read_clip(path)
        for i in range(a, b):
            frames.append(clip[i])
            who = "woman" if path == WOMAN else "man"
            truth[who].append((0, clip[i].shape[1]))
            truth["man" if who == "woman" else "woman"].append(None)
    return frames, truth


def cut_clip() -> tuple[list[np.ndarray], dict]:
    """``tests/data/cut_clip.mp4``: the man until frame 71, a cut at 72 to a title with no face."""
    frames = list(read_clip(CUT))
    w = frames[0].shape[1]
    return frames, {"man": [(0, w) if i < 72 else None for i in range(len(frames))]}


def single(path, who: str) -> tuple[list[np.ndarray], dict]:
    frames = list(read_clip(path))
    return frames, {who: [(0, frames[0].shape[1])] * len(frames)}


REAL_SCENES = {
    "woman": lambda: single(WOMAN, "woman"),
    "man": lambda: single(MAN, "man"),
    "cut_clip": cut_clip,
    "side_by_side": side_by_side,
    "cut_together": cut_together,
}


def dlib_reference(frames) -> list[list[np.ndarray]]:
    """dlib's 68 landmarks of every face in every frame (:class:`pyengine.aam.identity.FaceFinder`)."""
    from ..aam import identity as idn

    finder = idn.FaceFinder(max_side=960)
    return [[s for _, s, _ in finder.find(idn.grey_u8(f), limit=8)] for f in frames]


def reference_faces(ref_faces: list[list[np.ndarray]], truth: dict) -> dict[str, list]:
    """Per person and frame: their reference landmarks (the face whose centre lies in their region),
    or None."""
    out: dict[str, list] = {}
    for who, regions in truth.items():
        col = []
        for faces, reg in zip(ref_faces, regions):
            mine = None
            if reg is not None:
                inside = [s for s in faces if reg[0] <= s.mean(axis=0)[0] < reg[1]]
                if inside:
                    mine = max(inside, key=lambda s: float(np.ptp(s[:, 0])))
            col.append(mine)
        out[who] = col
    return out


def _on(shape: np.ndarray, face: np.ndarray | None, grow: float = 0.1) -> bool:
    """Whether ``shape``'s centre lies in ``face``'s landmark box (grown by ``grow`` of its size)."""
    if face is None:
        return False
    lo, hi = face.min(axis=0), face.max(axis=0)
    pad = grow * (hi - lo)
    c = np.asarray(shape).mean(axis=0)
    return bool(np.all(c >= lo - pad) and np.all(c <= hi + pad))


def score(results, faces: dict[str, list], who: str, times: list[float], present: list[bool] | None = None) -> dict:
    """The scene's figures for the tracker of ``who`` (see the module docstring). ``present``:
    per frame, whether the person is in the frame at all (None: wherever their reference face is)."""
    from ..aam.landmarks import normalised_error

    mine = faces[who]
    others = [faces[o] for o in faces if o != who]
    n = len(results)
    visible = sum(f is not None for f in mine)
    covered = wrong = on_other = unverified = 0
    errs = []
    for i, r in enumerate(results):
        if not r.tracked:
            continue
        if _on(r.shape, mine[i]):
            covered += 1
            errs.append(normalised_error(r.shape, mine[i]))
            continue
        other = any(_on(r.shape, o[i]) for o in others)
        here = present[i] if present is not None else mine[i] is not None
        if other or not here:
            wrong += 1
            on_other += other
        else:
            unverified += 1  # on the person's part of the frame where the reference found no face
    tracked = sum(r.tracked for r in results)
    # tracked from the previous frame on the whole face (nothing lost), and on the visible part only
    track_ms = [t for t, r in zip(times, results) if r.source == "track" and getattr(r, "visible", None) is None]
    visible_ms = [t for t, r in zip(times, results) if getattr(r, "visible", None) is not None]
    return {
        "frames": n,
        "visible": visible,
        "tracked": tracked,
        "covered": covered,
        "coverage": round(covered / visible, 4) if visible else None,
        "wrong": round(wrong / tracked, 4) if tracked else 0.0,
        "wrong_frames": wrong,
        "wrong_on_other_person": on_other,
        "tracked_unverified": unverified,
        "median_error": round(float(np.median(errs)), 5) if errs else None,
        "ms_per_frame": round(1000 * float(np.mean(times)), 3) if times else None,
        "ms_per_frame_tracking": round(1000 * float(np.mean(track_ms)), 3) if track_ms else None,
        "ms_per_frame_visible": round(1000 * float(np.mean(visible_ms)), 3) if visible_ms else None,
    }


def run_tracker(tracker, frames) -> tuple[list, list[float]]:
    """Every frame through ``tracker.step``: the results and each step's seconds."""
    res, times = [], []
    for f in frames:
        t0 = time.perf_counter()
        res.append(tracker.step(f))
        times.append(time.perf_counter() - t0)
    return res, times


def train_clip_model(path, cache_dir, frames: int = 16, step: int | None = None):
    """A model trained from a clip (``train --from-video``), cached in ``cache_dir`` by the clip's
    name, size and the model format version."""
    from ..aam.model import FORMAT_VERSION, load_model, save_model
    from .annotate import annotate_video

    p = Path(path)
    st = p.stat()
    out = Path(cache_dir) / f"{p.stem}-{st.st_size}-f{frames}-s{step}-v{FORMAT_VERSION}.npz"
    if out.exists():
        return load_model(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    ann = annotate_video(p, out.with_suffix(""), n_frames=frames, step=step)
    save_model(ann.model, out)
    return load_model(out)


def engine_fit_options() -> dict:
    """The fit the engine (``pyengine transfer``) tracks with: robust (Tukey) when occlusion
    handling is on, as by default."""
    from ..engine import OCCLUSION_ROBUST
    from ..options import TransferOptions

    return {"robust": OCCLUSION_ROBUST} if TransferOptions().occlusion else {}


def perturb(shape: np.ndarray, rng, scale=0.10, angle=10.0, shift=0.08) -> np.ndarray:
    """``shape`` scaled by up to ±``scale``, turned by up to ±``angle`` degrees about its centre and
    moved by up to ±``shift`` of its outer-eye-corner distance in x and y (uniform draws)."""
    from ..aam.landmarks import normalisation_distance

    c = shape.mean(axis=0)
    s = 1 + rng.uniform(-scale, scale)
    a = np.deg2rad(rng.uniform(-angle, angle))
    r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    t = rng.uniform(-shift, shift, 2) * normalisation_distance(shape)
    return (shape - c) @ r.T * s + c + t


def off_model(fitter, shape: np.ndarray) -> float:
    """How far ``shape`` (image pixels) lies from the fitter's shape space: the normalised error
    (:func:`~pyengine.aam.landmarks.normalised_error`) of its least-squares projection on the fine
    level's similarity + shape modes (``c = Bᵀ(s − s0)``, unclipped). Every fit is such a model
    instance, so no fit comes much closer to ``shape`` than this."""
    from ..aam.landmarks import normalised_error
    from ..aam.model import from_level, to_level

    scale = fitter.levels[0].image_scale
    p = from_level(fitter.shape_of(0, fitter.project(0, to_level(shape, scale))), scale)
    return normalised_error(p, shape)


def basin(model, frames, ref: list, fit: dict, backend: str, every: int = 8, tries: int = 4, seed: int = 0) -> dict:
    """Fits from perturbed starts (:func:`perturb` of the reference landmarks) on every ``every``-th
    frame with a reference face: the fraction that converge (error against the reference < 0.05).

    Beside it, what the reference allows on each frame (the measure itself is unchanged):
    ``reference_off_model`` -- the reference's distance from the model's shape space
    (:func:`off_model`; median and max over the frames), ``from_reference`` -- the fraction of
    fits started at the reference itself (unperturbed) that stay within 0.05 of it, and
    ``failing_frames`` -- per frame with a failing fit: failures of ``tries``, the reference's
    distance from the shape space and the error of the fit started at the reference."""
    from ..aam.fit import get_fitter
    from ..aam.landmarks import normalised_error

    fitters = {"plain": get_fitter(model, backend, None, **fit),
               "restarts": get_fitter(model, backend, None, **fit, restarts=True)}  # fmt: skip
    rng = np.random.default_rng(seed)
    errs: dict = {k: [] for k in fitters}
    ms: dict = {k: [] for k in fitters}
    restarted = 0
    off: dict[int, float] = {}
    from_ref: dict[int, float] = {}
    fails: dict[int, int] = {}

    def err(r, i) -> float:
        return normalised_error(r.shape, ref[i]) if np.all(np.isfinite(r.shape)) else np.inf

    for i in range(0, len(frames), every):
        if ref[i] is None:
            continue
        off[i] = off_model(fitters["plain"], ref[i])
        from_ref[i] = err(fitters["plain"].fit(frames[i], ref[i]), i)
        for _ in range(tries):
            start = perturb(ref[i], rng)
            for k, fitter in fitters.items():
                t0 = time.perf_counter()
                r = fitter.fit(frames[i], start)
                ms[k].append(1000 * (time.perf_counter() - t0))
                restarted += k == "restarts" and r.restarts > 0
                errs[k].append(err(r, i))
                if k == "plain" and not errs[k][-1] < 0.05:
                    fails[i] = fails.get(i, 0) + 1

    def summary(k: str) -> dict:
        e = np.asarray(errs[k])
        return {"fits": int(e.size), "converged": round(float(np.mean(e < 0.05)), 4) if e.size else None,
                "median_error": round(float(np.median(e)), 5) if e.size else None,
                "ms_per_fit": round(float(np.median(ms[k])), 3) if e.size else None}  # fmt: skip

    # the fit as the tracker runs it; then with restarts (Fitter(restarts=True)) from the same starts:
    # `restarted` fits scored above the model's threshold and were refitted from aam.fit.RESTARTS
    o = np.asarray(list(off.values()))
    failing = {}
    for i, n in sorted(fails.items()):
        failing[str(i)] = {"failed": n, "of": tries, "reference_off_model": round(off[i], 5),
                           "from_reference_error": round(from_ref[i], 5)}  # fmt: skip
    return {
        **summary("plain"),
        "restarts": {**summary("restarts"), "restarted": restarted},
        "reference_off_model": {"median": round(float(np.median(o)), 5), "max": round(float(o.max()), 5)}
        if o.size
        else None,
        "from_reference": round(float(np.mean(np.asarray(list(from_ref.values())) < 0.05)), 4) if off else None,
        "failing_frames": failing,
    }


def _cache_dir(args) -> Path:
    if args.models:
        return Path(args.models)
    from ..aam.opencl import cache_dir

    return Path(cache_dir()) / "bench_track"


def _track_args(p):
    p.add_argument("--scenes", default=None,
                   help=f"comma-separated scenes (default all: {', '.join(REAL_SCENES)}, synth_*)")  # fmt: skip
    p.add_argument("--models", default=None, help="where the clip-trained models are cached")
    p.add_argument("--backend", default="auto", help="fitting backend (auto, numpy, opencl)")
    p.add_argument("--least-squares", action="store_true",
                   help="the least-squares fit (pyengine track's), not the engine's robust one")  # fmt: skip
    p.add_argument("--synth-frames", type=int, default=60, help="frames of each synthetic scene (default 60)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


@bench("track", "tracking on real and synthetic scenes: coverage, wrong person, error, re-detections, ms", _track_args)
def bench_track(args) -> dict:
    from ..aam.identity import available
    from ..aam.track import Tracker
    from . import synth

    scenes = None if not args.scenes else [s.strip() for s in args.scenes.split(",") if s.strip()]
    fit = {} if args.least_squares else engine_fit_options()
    out: dict = {"fit": fit.get("robust") or "least squares", "scenes": {}}
    t_all = time.perf_counter()
    real = [s for s in REAL_SCENES if scenes is None or s in scenes]
    if real:
        if not available():
            out["real_skipped"] = "dlib (the annotate extra) is not installed: no reference landmarks"
        else:
            cache = _cache_dir(args)
            models = {"woman": train_clip_model(WOMAN, cache), "man": train_clip_model(MAN, cache)}
            for name in real:
                frames, truth = REAL_SCENES[name]()
                faces = reference_faces(dlib_reference(frames), truth)
                sc = {}
                for who in truth:
                    tr = Tracker(models[who], backend=args.backend, **fit)
                    res, times = run_tracker(tr, frames)
                    present = [r is not None for r in truth[who]]
                    sc[who] = {**score(res, faces, who, times, present), "redetections": tr.detections,
                               "shot_cuts": tr.cuts, "from_detector": tr.from_detector,
                               "from_visible": tr.from_visible, "identity_checks": tr.descriptors}  # fmt: skip
                out["scenes"][name] = sc
                if name in ("woman", "man"):  # the basin: fits from ±10% scale, ±10°, ±8% shifts
                    out.setdefault("basin", {})[name] = basin(models[name], frames, faces[name], fit, args.backend)
    for name, make in synth.TRACK_SCENES.items():
        key = f"synth_{name}"
        if scenes is not None and key not in scenes:
            continue
        scene = make(args.synth_frames)
        sc = {}
        for who, model in synth_models(tuple(scene.subjects)).items():
            tr = Tracker(model, backend=args.backend, **fit)
            res, times = run_tracker(tr, scene.frames)
            faces = {w: scene.visible_shapes(w) for w in scene.subjects}
            present = [s is not None for s in scene.shapes[who]]
            sc[who] = {**score(res, faces, who, times, present), "redetections": tr.detections, "shot_cuts": tr.cuts,
                       "from_visible": tr.from_visible}  # fmt: skip
        out["scenes"][key] = sc
    out["seconds"] = round(time.perf_counter() - t_all, 2)
    if not getattr(args, "json", False):
        for name, sc in out["scenes"].items():
            for who, d in sc.items():
                print(f"{name:>14} {who:>8}: visible {d['visible']:4d}  coverage {d['coverage']}  wrong {d['wrong']} "
                      f"({d['wrong_on_other_person']} on another person)  median error {d['median_error']}  "
                      f"redetections {d['redetections']}  {d['ms_per_frame']} ms/frame "
                      f"({d['ms_per_frame_tracking']} tracking)")  # fmt: skip
    return out


@lru_cache(maxsize=4)
def synth_models(subjects: tuple[str, ...]) -> dict:
    """Models of the synthetic subjects (the demo's training set: 16 images each)."""
    from ..aam.model import train
    from . import synth

    out = {}
    for name in subjects:
        data = synth.training_set(name, 16, seed=0)
        out[name] = train([d[0] for d in data], [d[1] for d in data], name_hint=name, progress=False)
    return out
