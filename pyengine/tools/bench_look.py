"""``pyengine bench look``: what a viewer sees — occluders kept in front, jitter and lag, seams.

Synthetic scenes with exact ground truth (:mod:`pyengine.tools.synth`: alice's
performance at 320×240, her tracking model, the avatar ``ogre``), with
occluders pasted here (a hand-like blob, a microphone bar, hair strands; the
mask of each is exact), and the real clip ``tests/data/face_clip.mp4`` with
a real occluder: a patch of real skin cut from ``tests/data/man_clip.mp4``
(an ellipse of the man's cheek and nose), sliding across the lower half of
her face (the mask is exact). Figures:

* ``clean`` (synthetic) / ``clean_*`` (real): on the frames without an occluder,
  the mean masked fraction of the face, the fraction of frames with a mask, and
  of the pixels the transfer changes, the fraction that occlusion handling
  changes (against ``--no-occlusion``: false masks, and the robust fit's own
  difference from least squares);
* ``occluder_kept``: of the occluder pixels inside the avatar's footprint
  (the pixels the transfer changes on the same frame without the occluder),
  the fraction left unchanged (every channel within 8 levels) with occlusion
  handling; ``avatar_frames``: the fraction of frames with the avatar drawn
  (tracked), with and without (``--no-occlusion``) occlusion handling;
* ``fit_error_ratio``: the mean normalised landmark error (by the outer-eye-
  corner distance) of the tracker on frames with a 30 % occluder over the
  lower face, over the same frames unoccluded (robust fit, and least squares);
  ``ratio_hidden`` / ``ratio_visible``: the same over the landmarks under the
  bar (their place is not in the image: only the shape model and the previous
  frame tell it) and over the others;
* ``jitter``: the RMS of the second temporal difference of (tracked − truth),
  over the eye-corner distance, on a still face (one frame repeated under
  camera noise, σ = 6 grey levels: what trembles) and on the performance
  (σ = 4; the face talks, blinks and moves: a filter that lags the expressions
  is charged for it here); ``lag_frames`` on a fast sideways head move (0.15
  eye-corner distances per frame for 20 frames): the mean of (truth − drawn)
  / speed of the landmarks' centroid over the move; for the One Euro filter
  at the default ``smoothing``, the old EMA at the same value and ``--smooth 0``;
* ``seam``: the mean gradient magnitude in a 5-pixel band across the
  avatar's outline, output over input;
* ``ms``: the occlusion mask (scoring, cleaning, carried into the frame, the keep mask on the grid)
  and the filter, per frame, and the track step with and without the robust fit.
"""

from __future__ import annotations

import time
from pathlib import Path

from .bench import _log, bench

DATA = Path(__file__).resolve().parents[2] / "tests" / "data"


def _look_args(p):
    p.add_argument("--frames", type=int, default=60, help="synthetic performance frames (default 60)")
    p.add_argument("--real-model", default=None, help="model of the person in face_clip.mp4 (default: train one "
                   "with `pyengine train --from-video` into the cache)")  # fmt: skip
    p.add_argument("--real-frames", type=int, default=120, help="real-clip frames with the pasted occluder (120)")
    p.add_argument("--no-real", action="store_true", help="skip the real clip")
    p.add_argument("--sheet", default=None, help="also write a contact sheet (JPEG) of the real clip: the frame, "
                   "the avatar without and with occlusion handling (the pasted patch, then her own hand)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true")


# ----------------------------------------------------------------- occluders


def _hand(shape, pts, t: float, rng):
    """A hand-like blob (palm + four fingers) over the lower face, sliding with ``t`` in [0, 1]."""
    import cv2
    import numpy as np

    h, w = shape
    eye = float(np.linalg.norm(pts[45] - pts[36]))
    cx = pts[48, 0] + (pts[54, 0] - pts[48, 0]) * (t * 1.6 - 0.3)
    cy = pts[57, 1] + 0.1 * eye
    m = np.zeros((h, w), np.uint8)
    cv2.ellipse(m, (int(cx), int(cy)), (int(0.45 * eye), int(0.35 * eye)), 15, 0, 360, 255, -1)
    for k in range(4):
        x = cx - 0.3 * eye + k * 0.2 * eye
        cv2.line(m, (int(x), int(cy)), (int(x + 0.1 * eye), int(cy - 0.75 * eye)), 255, max(2, int(0.13 * eye)))
    return m, np.array([205, 150, 125], np.float32)


def _mic(shape, pts, t: float, rng):
    import cv2
    import numpy as np

    h, w = shape
    eye = float(np.linalg.norm(pts[45] - pts[36]))
    x = pts[62, 0] + (t - 0.5) * 0.8 * eye
    m = np.zeros((h, w), np.uint8)
    cv2.line(m, (int(x), h - 1), (int(x), int(pts[57, 1] + 0.2 * eye)), 255, max(3, int(0.18 * eye)))
    cv2.circle(m, (int(x), int(pts[57, 1] + 0.15 * eye)), int(0.22 * eye), 255, -1)
    return m, np.array([40, 40, 45], np.float32)


def _hair(shape, pts, t: float, rng):
    import cv2
    import numpy as np

    h, w = shape
    eye = float(np.linalg.norm(pts[45] - pts[36]))
    m = np.zeros((h, w), np.uint8)
    for k in range(5):
        x0 = pts[17, 0] + k * 0.35 * eye + (t - 0.5) * 0.3 * eye
        ys = np.linspace(pts[19, 1] - 0.3 * eye, pts[30, 1], 12)
        xs = x0 + 0.25 * eye * np.sin(ys / eye * 2.0 + k)
        cv2.polylines(m, [np.stack([xs, ys], 1).astype(np.int32)], False, 255, max(2, int(0.07 * eye)))
    return m, np.array([60, 40, 25], np.float32)


def _paste(rgb, mask, colour, rng):
    """``rgb`` with a textured occluder of ``colour`` where ``mask`` (exact: the pasted pixels)."""
    import numpy as np

    out = rgb.copy()
    sel = mask > 0
    tex = colour + rng.normal(0, 10, (int(sel.sum()), 3))
    out[sel] = np.clip(tex, 0, 255).astype(np.uint8)
    return out


def _bar30(rgb, pts, rng):
    """A flat bar over the lower 30 % of the face's box (the fit-error scene)."""
    import numpy as np

    lo, hi = pts.min(axis=0), pts.max(axis=0)
    m = np.zeros(rgb.shape[:2], np.uint8)
    y0 = int(hi[1] - 0.3 * (hi[1] - lo[1]))
    m[y0 : int(hi[1]) + 1, int(lo[0]) : int(hi[0]) + 1] = 255
    return _paste(rgb, m, np.array([120, 90, 160], np.float32), rng), m


# ----------------------------------------------------------------- measures


def _kept(outs_on, clean_outs, frames, clean_frames, masks) -> tuple[float, int]:
    """Of the occluder pixels inside the avatar's footprint (the pixels the transfer changes on
    the same frame without the occluder), the fraction left unchanged (every channel within 8
    levels) with occlusion handling; and how many there are."""
    import numpy as np

    n_cov = n_kept = 0
    for on, co, f, cf, m in zip(outs_on, clean_outs, frames, clean_frames, masks):
        covered = (m > 0) & (np.abs(co.astype(np.int16) - cf.astype(np.int16)).max(axis=2) > 8)
        kept = covered & (np.abs(on.astype(np.int16) - f.astype(np.int16)).max(axis=2) <= 8)
        n_cov += int(covered.sum())
        n_kept += int(kept.sum())
    return (n_kept / n_cov if n_cov else float("nan")), n_cov


def _seam(outs, frames) -> float:
    import cv2
    import numpy as np

    num = den = 0.0
    for o, f in zip(outs, frames):
        changed = (np.abs(o.astype(np.int16) - f.astype(np.int16)).max(axis=2) > 8).astype(np.uint8)
        if changed.sum() < 100:
            continue
        changed = cv2.morphologyEx(changed, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
        band = cv2.morphologyEx(changed, cv2.MORPH_GRADIENT, np.ones((5, 5), np.uint8)) > 0

        def grad(img):
            g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
            return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))

        num += float(grad(o)[band].mean())
        den += float(grad(f)[band].mean())
    return num / den if den else float("nan")


def _engine(model, avatar, occlusion: bool, smoothing: float = 0.0):
    from ..engine import Engine

    return Engine(model, avatar, smoothing=smoothing, occlusion=occlusion)


def _run(engine, frames, fractions=None):
    """The engine's output frames and the fraction of frames tracked; ``fractions``: a list to
    append each frame's masked fraction of the face to (0 where nothing is masked)."""
    outs = []
    for f in frames:
        outs.append(engine.process(f))
        if fractions is not None:
            last = None if engine.occlusion is None else engine.occlusion.last
            fractions.append(0.0 if last is None else last.fraction)
    return outs, engine.tracked / max(engine.frames, 1)


def _changed(a_outs, b_outs, frames) -> float:
    """Of the pixels the transfer changes (``b_outs`` against ``frames``), the fraction where
    ``a_outs`` differs from ``b_outs`` (any channel by more than 8 levels)."""
    import numpy as np

    n = d = 0
    for a, b, f in zip(a_outs, b_outs, frames):
        foot = np.abs(b.astype(np.int16) - f.astype(np.int16)).max(axis=2) > 8
        n += int(foot.sum())
        d += int((foot & (np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2) > 8)).sum())
    return d / n if n else float("nan")


def _track_errors(tracker, frames, truths, per_point: bool = False):
    """The tracker's normalised error per frame (NaN: not tracked); ``per_point``: per
    landmark, (frames, 68), each over the outer-eye-corner distance."""
    import numpy as np

    from ..aam.landmarks import normalised_error

    errs = []
    for f, s in zip(frames, truths):
        r = tracker.step(f)
        if per_point:
            eye = float(np.linalg.norm(s[45] - s[36]))
            errs.append(np.linalg.norm(r.shape - s, axis=1) / eye if r.tracked else np.full(len(s), np.nan))
        else:
            errs.append(normalised_error(r.shape, s) if r.tracked else np.nan)
    return np.array(errs)


def _trajectory(tracker, frames):
    import numpy as np

    out = []
    for f in frames:
        r = tracker.step(f)
        out.append(r.shape if r.tracked else np.full((68, 2), np.nan))
    return np.array(out)


def _jitter(traj, truth) -> float:
    import numpy as np

    eye = np.linalg.norm(truth[:, 45] - truth[:, 36], axis=1)
    d = traj - truth
    dd = d[2:] - 2 * d[1:-1] + d[:-2]  # (n-2, 68, 2)
    v = np.sqrt((dd**2).sum(axis=2).mean(axis=1)) / eye[1:-1]
    return float(np.sqrt(np.nanmean(v**2)))


@bench("look", "what a viewer sees: occluders in front, fit under occlusion, jitter and lag, seams, costs",
       _look_args)  # fmt: skip
def bench_look(args) -> dict:
    import numpy as np

    from ..aam.model import train
    from ..aam.track import Tracker
    from ..avatar.transfer import Avatar
    from ..engine import OCCLUSION_ROBUST
    from . import synth

    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    size = (240, 320)
    ts = synth.training_set("alice", 16, 0, size=size)
    model = train([a for a, _ in ts], [b for _, b in ts], progress=False)
    from ..aam.model import TrainingConfig

    og = synth.training_set("ogre", 8, 0)
    ogre = train([a for a, _ in og], [b for _, b in og], TrainingConfig(n_levels=1, target_pixels=2000),
                 name_hint="ogre", progress=False)  # fmt: skip
    avatar = Avatar(model, {c: ogre for c in ("face", "right_eye", "left_eye", "nose", "mouth")})
    perf = list(synth.performance("alice", n_frames=args.frames, seed=1, size=size))
    frames = [f for f, _ in perf]
    truths = np.array([p for _, p in perf])
    _log(args, f"trained, {len(frames)} frames ({time.perf_counter() - t0:.1f} s)")
    out: dict = {"synthetic": {}, "frames": len(frames)}

    # occluders on the synthetic performance
    clean_fr: list = []
    clean_outs, _ = _run(_engine(model, avatar, True), frames, clean_fr)
    clean_off, _ = _run(_engine(model, avatar, False), frames)
    out["synthetic"]["clean"] = {"masked_fraction": round(float(np.mean(clean_fr)), 4),
                                 "frames_masked": round(float(np.mean(np.asarray(clean_fr) > 0)), 4),
                                 "changed_by_occlusion": round(_changed(clean_outs, clean_off, frames), 4)}  # fmt: skip
    _log(args, f"clean: {out['synthetic']['clean']}")
    kinds = {"hand": _hand, "mic": _mic, "hair": _hair}
    hand_frames = None
    for name, make in kinds.items():
        occ_frames, masks = [], []
        for i, (f, p) in enumerate(perf):
            m, col = make(size, p, i / max(len(perf) - 1, 1), rng)
            occ_frames.append(_paste(f, m, col, rng))
            masks.append(m)
        if name == "hand":
            hand_frames = occ_frames
        on, tracked_on = _run(_engine(model, avatar, True), occ_frames)
        off, tracked_off = _run(_engine(model, avatar, False), occ_frames)
        kept, n = _kept(on, clean_outs, occ_frames, frames, masks)
        out["synthetic"][name] = {"occluder_kept": round(kept, 4), "covered_px": n,
                                  "avatar_frames": round(tracked_on, 4), "avatar_frames_no_occlusion":
                                  round(tracked_off, 4)}  # fmt: skip
        _log(args, f"{name}: kept {kept:.3f} of {n} px, avatar frames {tracked_on:.3f}")

    # fit error under a 30 % occluder, relative to the same frames unoccluded
    bar = [_bar30(f, p, rng)[0] for f, p in perf]
    lo_y, hi_y = truths[..., 1].min(axis=1, keepdims=True), truths[..., 1].max(axis=1, keepdims=True)
    hidden = truths[..., 1] >= hi_y - 0.3 * (hi_y - lo_y)  # (frames, 68): the landmarks under the bar
    fe = {}
    for label, kw in (("robust", {"robust": OCCLUSION_ROBUST}), ("least_squares", {}),
                      ("robust_all_levels", {"robust": OCCLUSION_ROBUST, "robust_levels": 2})):  # fmt: skip
        clean = _track_errors(Tracker(model, **kw), frames, truths, per_point=True)
        occl = _track_errors(Tracker(model, **kw), bar, truths, per_point=True)
        fe[label] = {"clean": round(float(np.nanmean(clean)), 5), "occluded": round(float(np.nanmean(occl)), 5),
                     "ratio": round(float(np.nanmean(occl) / np.nanmean(clean)), 3),
                     "tracked_occluded": round(float(np.mean(np.isfinite(occl[:, 0]))), 4)}  # fmt: skip
        for part, sel in (("hidden", hidden), ("visible", ~hidden)):  # the landmarks under the bar, the others
            fe[label][f"ratio_{part}"] = round(float(np.nanmean(occl[sel]) / np.nanmean(clean[sel])), 3)
    out["fit_error_30pct"] = fe
    _log(args, f"fit error ratio under 30 % occlusion: {fe}")

    # jitter (a still face under camera noise, and the performance) and lag (a fast sideways move)
    import cv2

    from ..options import TransferOptions

    still = [np.clip(perf[0][0] + rng.normal(0, 6, perf[0][0].shape), 0, 255).astype(np.uint8) for _ in perf]
    still_truth = np.repeat(truths[:1], len(perf), axis=0)
    noisy = [np.clip(f + rng.normal(0, 4, f.shape), 0, 255).astype(np.uint8) for f in frames]
    eye0 = float(np.linalg.norm(truths[0, 45] - truths[0, 36]))
    speed = 0.15 * eye0
    n_lag = min(40, len(frames))
    shift = (np.concatenate([np.zeros(10), speed * np.arange(1, 21), np.full(10, 20 * speed)]) - 5 * speed)[:n_lag]
    moved = [cv2.warpAffine(noisy[i], np.float32([[1, 0, shift[i]], [0, 1, 0]]), (size[1], size[0]),
                            borderMode=cv2.BORDER_REPLICATE) for i in range(n_lag)]  # fmt: skip
    moved_truth = truths[:n_lag].copy()
    moved_truth[..., 0] += shift[:, None]
    default_s = TransferOptions().smoothing
    jl = {}
    for label, kw in (("one_euro", {"smoothing": default_s}), ("ema", {"smoothing": default_s, "smoother": "ema"}),
                      ("smooth_0", {"smoothing": 0.0})):  # fmt: skip
        js = _jitter(_trajectory(Tracker(model, **kw), still), still_truth)
        jp = _jitter(_trajectory(Tracker(model, **kw), noisy), truths)
        tl = _trajectory(Tracker(model, **kw), moved)
        ramp = slice(12, 30)  # on the move (after its first frames)
        lag = (moved_truth[ramp, :, 0].mean(axis=1) - tl[ramp, :, 0].mean(axis=1)) / speed
        jl[label] = {"jitter_still": round(js, 6), "jitter_performance": round(jp, 6),
                     "lag_frames": round(float(np.nanmean(lag)), 3)}  # fmt: skip
    for k in ("jitter_still", "jitter_performance"):
        jl[f"{k}_ratio_one_euro_vs_smooth_0"] = round(jl["one_euro"][k] / jl["smooth_0"][k], 3)
    jl["smoothing"] = default_s
    out["jitter_lag"] = jl
    _log(args, f"jitter/lag: {jl}")

    # seam and costs on the clean performance
    eng = _engine(model, avatar, True, default_s)
    outs, _ = _run(eng, frames)
    out["seam"] = round(_seam(outs, frames), 3)
    out["ms"] = _costs(model, frames, default_s, hand_frames)
    _log(args, f"seam {out['seam']}, ms {out['ms']}")

    if not args.no_real:
        out["real"] = _real(args, rng)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def _costs(model, frames, smoothing, occluded=None) -> dict:
    """Median ms per frame of the occlusion mask (scored and cleaned, carried into the frame,
    sampled on the avatar's face grid through its mesh: here the source's shape) and of the
    filter, on ``frames``; with ``occluded`` (frames with an occluder) the same there
    (``*_occluded``: the mask is drawn on most of them); and the track step robust / least
    squares."""
    import numpy as np

    from ..aam.filter import OneEuroFilter, cutoff_for_alpha
    from ..aam.occlusion import OcclusionTracker, to_frame
    from ..aam.track import ONE_EURO_BETA, Tracker
    from ..avatar.transfer import frame_keep
    from ..engine import OCCLUSION_ROBUST

    lv = model.levels[0]
    ms = lambda v: round(1000 * float(np.median(v)), 3) if len(v) else None  # noqa: E731
    out: dict = {}
    for suffix, scene in (("", frames), ("_occluded", occluded)):
        if scene is None:
            continue
        tr = Tracker(model, robust=OCCLUSION_ROBUST)
        plain = Tracker(model)
        occ = OcclusionTracker(model)
        t_mask, t_filter, t_rob, t_plain = [], [], [], []
        drawn = 0
        flt = OneEuroFilter([slice(0, 4), slice(4, lv.basis.shape[1])], cutoff_for_alpha(1 - smoothing, 1 / 30),
                            ONE_EURO_BETA)  # fmt: skip
        for f in scene:
            a = time.perf_counter()
            r = tr.step(f)
            t_rob.append(time.perf_counter() - a)
            a = time.perf_counter()
            plain.step(f)
            t_plain.append(time.perf_counter() - a)
            if not r.tracked:
                continue
            a = time.perf_counter()
            o = occ.update(r.fit, lv, f)
            if o is not None:  # into the frame, and the avatar layers' keep through the (here: source's) mesh
                frame_keep(None, to_frame(o, lv, r.fit.shape, f.shape[:2]), r.shape, r.shape, False)
                drawn += 1
            t_mask.append(time.perf_counter() - a)
            c = tr.fitter.project(0, r.shape)
            a = time.perf_counter()
            tr.fitter.shape_of(0, flt(c, 60.0))
            tr.fitter.project(0, r.shape)
            t_filter.append(time.perf_counter() - a)
        out.update({f"mask{suffix}": ms(t_mask), f"filter{suffix}": ms(t_filter),
                    f"mask_plus_filter{suffix}": ms(np.add(t_mask, t_filter)),
                    f"frames_masked{suffix}": round(drawn / max(len(t_mask), 1), 4)})  # fmt: skip
        if not suffix:
            out.update({"track_robust": ms(t_rob), "track_least_squares": ms(t_plain), "fit_backend": tr.backend})
    return out


def _real(args, rng) -> dict:
    """face_clip.mp4 with a real skin patch from man_clip.mp4 pasted over the lower face."""
    import numpy as np

    from ..aam.model import load_model
    from ..avatar.transfer import Avatar

    path = args.real_model
    if path is None:
        raise SystemExit("bench look: --real-model MODEL.npz (the person of tests/data/face_clip.mp4) or --no-real")
    model = load_model(path)

    frames, occ_frames, masks, ok = real_patch_frames(
        model, _read_all(DATA / "man_clip.mp4", 10)[5], _read_all(DATA / "face_clip.mp4", args.real_frames)
    )
    from ..aam.model import TrainingConfig, train
    from . import synth

    og = synth.training_set("ogre", 8, 0)
    ogre = train([a for a, _ in og], [b for _, b in og], TrainingConfig(n_levels=1, target_pixels=2000),
                 name_hint="ogre", progress=False)  # fmt: skip
    avatar = Avatar(model, {c: ogre for c in ("face", "right_eye", "left_eye", "nose", "mouth")})
    on, tracked_on = _run(_engine(model, avatar, True), occ_frames)
    off, tracked_off = _run(_engine(model, avatar, False), occ_frames)
    clean_fr: list = []
    clean_outs, _ = _run(_engine(model, avatar, True), frames, clean_fr)
    clean_off, _ = _run(_engine(model, avatar, False), frames)
    kept, n = _kept(on, clean_outs, occ_frames, frames, masks)
    res = {"frames": len(frames), "tracked_unoccluded": round(ok / max(len(frames), 1), 4),
           "clean_masked_fraction": round(float(np.mean(clean_fr)), 4),
           "clean_frames_masked": round(float(np.mean(np.asarray(clean_fr) > 0)), 4),
           "clean_changed_by_occlusion": round(_changed(clean_outs, clean_off, frames), 4),
           "occluder_kept": round(kept, 4), "covered_px": n, "avatar_frames": round(tracked_on, 4),
           "avatar_frames_no_occlusion": round(tracked_off, 4), "seam": round(_seam(on, occ_frames), 3)}  # fmt: skip
    _log(args, f"real: {res}")
    if getattr(args, "sheet", None):
        _sheet(args.sheet, model, avatar, frames, occ_frames, on, off)
    return res


def real_patch_frames(model, man, frames):
    """``frames`` (the woman's) with a patch of real skin cut from ``man`` (a frame of
    man_clip.mp4: an ellipse of his cheek and nose, ~1.1 of her eye-corner distances wide)
    pasted over her lower face, sliding from left to right over the clip; placed on the least
    squares tracker's shape. ``(frames, occluded frames, exact masks (uint8), frames tracked)``."""
    import cv2
    import numpy as np

    from ..aam import detect
    from ..aam.track import Tracker

    boxes = detect.detect(man)
    x, y, w, h = (int(v) for v in boxes[0][:4])
    patch = man[y + h // 3 : y + h * 5 // 6, x + w // 5 : x + w * 4 // 5].copy()
    ph, pw = patch.shape[:2]
    pm = np.zeros((ph, pw), np.uint8)
    cv2.ellipse(pm, (pw // 2, ph // 2), (pw // 2 - 1, ph // 2 - 1), 0, 0, 360, 255, -1)
    tr = Tracker(model)
    occ_frames, masks = [], []
    ok = 0
    for i, f in enumerate(frames):
        r = tr.step(f)
        m = np.zeros(f.shape[:2], np.uint8)
        g = f.copy()
        if r.tracked:
            ok += 1
            p = r.shape
            eye = float(np.linalg.norm(p[45] - p[36]))
            s = 1.1 * eye / pw  # the patch ~ 1.1 eye-corner distances wide
            pt = cv2.resize(patch, None, fx=s, fy=s)
            mm = cv2.resize(pm, (pt.shape[1], pt.shape[0]), interpolation=cv2.INTER_NEAREST)
            t = i / max(len(frames) - 1, 1)
            cx = p[48, 0] + (p[54, 0] - p[48, 0]) * (t * 1.4 - 0.2)
            cy = p[57, 1]
            x0, y0 = int(cx - pt.shape[1] / 2), int(cy - pt.shape[0] / 2)
            x1, y1 = min(x0 + pt.shape[1], f.shape[1]), min(y0 + pt.shape[0], f.shape[0])
            if x0 >= 0 and y0 >= 0:
                sel = mm[: y1 - y0, : x1 - x0] > 0
                g[y0:y1, x0:x1][sel] = pt[: y1 - y0, : x1 - x0][sel]
                m[y0:y1, x0:x1][sel] = 255
        occ_frames.append(g)
        masks.append(m)
    return frames, occ_frames, masks, ok


def _sheet(path, model, avatar, frames, occ_frames, on, off) -> None:
    """Rows: the input, ``--no-occlusion``, occlusion handling; columns: two frames with the
    pasted patch, then three with her own hand (frames 175, 200, 225 of the clip)."""
    import cv2
    import numpy as np

    cols = [(occ_frames[i], off[i], on[i]) for i in (len(on) // 3, 2 * len(on) // 3)]
    rd = _read_all(DATA / "face_clip.mp4", 226)
    eng_on, eng_off = _engine(model, avatar, True), _engine(model, avatar, False)
    for i, f in enumerate(rd):
        if i < 140:
            continue
        a, b = eng_on.process(f), eng_off.process(f)
        if i in (175, 200, 225):
            cols.append((f, b, a))
    rows = []
    for k in range(3):
        rows.append(np.hstack([cv2.resize(c[k][:, 200:600], (300, 270)) for c in cols]))
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])


def _read_all(p, n):
    import numpy as np

    from ..video.io import Reader, frame_to_rgb

    out = []
    rd = Reader(p)
    try:
        for fr in rd.frames():
            out.append(np.ascontiguousarray(frame_to_rgb(fr)))
            if len(out) >= n:
                break
    finally:
        rd.close()
    return out
