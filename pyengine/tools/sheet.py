"""Contact sheets like the paper's Figs. 5–9 (``pyengine sheet``).

The first row shows source frames picked for their variety of expression;
then, per avatar spec, one row per way of drawing it: *reshape* (the
source's own texture on the avatar's shapes), *clone* without colour
correction and *clone* with it (Eq. 16 and, with ``color_face="source"``,
the bare face mapped to the person's own skin; plus *reshape* with it when a
user colour reference is given. With the default skin reference reshaping
has nothing to correct, nor has a single-subject avatar with
``color_face="avatar"``, so those rows are left out rather than repeated).
Each cell is the same crop around the source's face, so the rows line up.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from ..aam.model import Model, similarity_fit
from ..avatar import colour
from ..avatar.transfer import Avatar
from ..errors import InputFileError, PyengineError, SheetError

# --------------------------------------------------------------------------
# Inputs


def read_landmarks_jsonl(path) -> dict[int, np.ndarray]:
    """``{frame: (68, 2)}`` from JSON lines ``{"frame": i, "pts": [[x, y], ...]}``
    (0-based pixels: the ``performance.jsonl`` ground truth the demo data
    writes, or ``pyengine track`` output, whose untracked frames are skipped)."""
    out: dict[int, np.ndarray] = {}
    try:
        f = open(path, encoding="utf-8")
    except FileNotFoundError:
        raise InputFileError("no such landmarks file", path) from None
    with f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                if rec.get("pts") is None:  # ``pyengine track`` writes null on a frame it lost
                    continue
                pts = np.asarray(rec["pts"], dtype=np.float64)
                idx = int(rec["frame"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
                raise SheetError(f"line {n}: not a landmarks record ({e})", path) from None
            if pts.shape != (68, 2) or not np.all(np.isfinite(pts)):
                raise SheetError(f"line {n}: expected 68 finite [x, y] points", path)
            out[idx] = pts
    if not out:
        raise SheetError("no landmarks in the file", path)
    return out


def default_landmarks_path(video) -> Path | None:
    """``performance.jsonl`` (or ``VIDEO.jsonl``) beside the video, if there is one."""
    v = Path(video)
    for cand in (v.with_suffix(".jsonl"), v.parent / "performance.jsonl"):
        if cand.is_file():
            return cand
    return None


def pick_frames(landmarks: dict[int, np.ndarray], n: int, reference: np.ndarray) -> list[int]:
    """``n`` frames with varied expressions: farthest-point sampling of the
    pose-free shapes, starting from the most neutral one; in frame order."""
    keys = sorted(landmarks)
    if len(keys) <= n:
        return keys
    shapes = []
    for k in keys:
        m, t = similarity_fit(landmarks[k], reference)
        shapes.append((landmarks[k] @ m.T + t).ravel())
    x = np.asarray(shapes)
    chosen = [int(np.argmin(np.linalg.norm(x - x.mean(axis=0), axis=1)))]
    d = np.linalg.norm(x - x[chosen[0]], axis=1)
    while len(chosen) < n:
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(x - x[k], axis=1))
    return sorted(keys[i] for i in chosen)


def track_landmarks(source: Model, video) -> dict[int, np.ndarray]:
    """Track the source's face through the video (:mod:`pyengine.aam.track`):
    ``{frame: (68, 2)}`` for the frames where it was tracked."""
    from ..aam.track import Tracker
    from ..video.io import Reader, frame_to_rgb

    tracker = Tracker(source)
    out: dict[int, np.ndarray] = {}
    r = Reader(video)
    try:
        for i, item in enumerate(r.frames()):
            res = tracker.step(frame_to_rgb(item))
            if res.tracked:
                out[i] = np.asarray(res.shape, dtype=np.float64)
    finally:
        r.close()
    if not out:
        raise SheetError("the source's face was not found in any frame (give --landmarks FILE.jsonl)", video)
    return out


def read_video_frames(video, indices: list[int]) -> dict[int, np.ndarray]:
    """Decode ``video`` and keep the RGB frames at ``indices`` (decode order)."""
    from ..video.io import Reader, frame_to_rgb

    want = set(indices)
    got: dict[int, np.ndarray] = {}
    r = Reader(video)
    try:
        i = 0
        for i, item in enumerate(r.frames(), start=1):
            if i - 1 in want:
                got[i - 1] = frame_to_rgb(item)
                if len(got) == len(want):
                    break
    finally:
        r.close()
    missing = sorted(want - set(got))
    if missing:
        raise SheetError(f"the video has no frame {missing[0]} (it ended after {i} frames)", video)
    return got


# --------------------------------------------------------------------------
# Drawing


def _composite(frame_rgba: np.ndarray, layers) -> None:
    try:
        from ..avatar.compose import composite

        composite(frame_rgba, layers)
    except (ImportError, PyengineError):
        from ..avatar.render import composite_reference

        composite_reference(frame_rgba, layers)


def render_avatar(av: Avatar, rgb: np.ndarray, pts: np.ndarray, **kw) -> np.ndarray:
    """One frame with the avatar drawn in (RGB), through the compositor (a
    frame on its own: the colour statistics are not filtered in time)."""
    av.colour_filter.reset()
    layers = av.layers(rgb, pts, **kw)
    out = np.empty(rgb.shape[:2] + (4,), dtype=np.uint8)
    out[..., :3] = rgb[..., :3]
    out[..., 3] = 255
    _composite(out, layers)
    return out[..., :3].copy()


def _crop_box(all_pts: list[np.ndarray], shape, margin: float = 0.3) -> tuple[int, int, int, int]:
    p = np.concatenate(all_pts)
    lo, hi = p.min(axis=0), p.max(axis=0)
    size = hi - lo
    lo = lo - margin * size * np.array([1.0, 1.2])  # a little more room above, for the brows
    hi = hi + margin * size * np.array([1.0, 0.6])
    h, w = shape[:2]
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(np.ceil(hi[0])), w), min(int(np.ceil(hi[1])), h)
    return x0, y0, x1, y1


def _label_cell(text: str, height: int, width: int) -> np.ndarray:
    cell = np.full((height, width, 3), 255, dtype=np.uint8)
    words = text.split("\n")
    lines: list[str] = []
    for w in words:  # wrap long specs at commas
        cur = ""
        for part in w.split(","):
            nxt = part if not cur else f"{cur},{part}"
            if cv2.getTextSize(nxt, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] > width - 12 and cur:
                lines.append(cur + ",")
                cur = part
            else:
                cur = nxt
        lines.append(cur)
    y = max((height - 18 * len(lines)) // 2 + 12, 14)
    for ln in lines:
        cv2.putText(cell, ln, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        y += 18
    return cell


def make_sheet(
    source: Model,
    video,
    specs: list[str],
    subject_dir=None,
    landmarks: dict[int, np.ndarray] | None = None,
    n_frames: int = 5,
    colour_method: str = "pca",
    reference: colour.ColourDistribution | None = None,
    cell_height: int = 200,
    label_width: int = 210,
    color_face: str = "source",
) -> np.ndarray:
    """The sheet as an RGB image (see the module docstring)."""
    if landmarks is None:
        path = default_landmarks_path(video)
        landmarks = read_landmarks_jsonl(path) if path is not None else track_landmarks(source, video)
    if n_frames < 1:
        raise SheetError(f"--frames must be at least 1, got {n_frames}")
    idx = pick_frames(landmarks, n_frames, source.mean_shape)
    frames = read_video_frames(video, idx)
    pts = {i: landmarks[i] for i in idx}
    cache: dict = {}
    avatars = [Avatar.from_spec(s, source, subject_dir=subject_dir, cache=cache, reference=reference,
                                color_face=color_face) for s in specs]  # fmt: skip

    variants = [("reshape", "none", color_face)]
    if colour_method != "none" and reference is not None:
        variants.append(("reshape", colour_method, color_face))
    variants.append(("clone", "none", color_face))
    if colour_method != "none":
        variants.append(("clone", colour_method, color_face))
        if color_face == "source" and reference is None:  # and the bare face as trained (--color-face avatar)
            variants.append(("clone", colour_method, "avatar"))

    rows: list[tuple[str, list[np.ndarray]]] = [("source", [frames[i] for i in idx])]
    for av in avatars:
        single = len({id(m) for m in av.models.values()}) == 1
        for mode, method, face in variants:
            if single and method != "none" and reference is None and face == "avatar":
                continue  # one subject and the skin reference: nothing to correct, the row would repeat
            av.color_face = face
            cells = [render_avatar(av, frames[i], pts[i], mode=mode, colour_method=method, inside=True) for i in idx]
            av.color_face = color_face
            what = mode if method == "none" else f"{mode} + colour ({method})"
            if method != "none" and mode == "clone" and reference is None:
                what += ", face: " + ("person's light" if face == "source" else "as trained")
            rows.append((f"{av.label}\n{what}", cells))

    x0, y0, x1, y1 = _crop_box(list(pts.values()), frames[idx[0]].shape)
    scale = cell_height / max(y1 - y0, 1)
    cw = max(int(round((x1 - x0) * scale)), 1)
    gap = 4
    out_rows = []
    for label, cells in rows:
        parts = [_label_cell(label, cell_height, label_width)]
        for c in cells:
            crop = c[y0:y1, x0:x1]
            parts.append(np.full((cell_height, gap, 3), 255, np.uint8))
            parts.append(cv2.resize(crop, (cw, cell_height), interpolation=cv2.INTER_AREA))
        out_rows.append(np.hstack(parts))
        out_rows.append(np.full((gap, out_rows[-1].shape[1], 3), 255, np.uint8))
    return np.vstack(out_rows[:-1])


def write_sheet(path, rgb: np.ndarray) -> None:
    """Write the sheet (PNG or anything OpenCV writes by extension) via a temporary name."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1] or ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise SheetError(f"cannot encode an image as {ext!r}", path)
    tmp = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)}.partial")
    try:
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())
        os.replace(tmp, path)
    except OSError as e:
        raise InputFileError(f"cannot write: {e.strerror}", path) from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
