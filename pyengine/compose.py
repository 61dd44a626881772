"""The compositing stage: draw :class:`~pyengine.render.Layer` s into a frame.

:func:`composite` uses the Rust compositor (``pyengine._native``) by default
and the numpy reference (:func:`pyengine.render.composite_reference`) when
asked (``backend="reference"``, the pipeline's ``--compositor reference``).
Both implement the contract in :mod:`pyengine.render`.

The native module has several rasterisers (``native_backends()``):
``fused``, a half-space rasteriser written for this contract (row bands on
every core, bilinear sampling + colour matrix + source-over fused per
pixel), the default because it is the fastest and matches the contract
exactly; ``tiny-skia``, one non-anti-aliased ``Pattern`` fill per triangle;
and ``wgpu`` in builds with that cargo feature. ``backend="native"`` means
the native default.

:func:`bench_compose` times them on a synthetic face (``pyengine bench
compose``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .errors import PyengineError
from .render import Layer, composite_reference

#: Backend names accepted besides the native module's own.
NATIVE = "native"
REFERENCE = "reference"


def _native():
    try:
        from . import _native as mod
    except ImportError as e:  # a source checkout that was never built
        raise PyengineError(
            f"the native compositor is not built ({e}); run `pip install -e .` or use the reference compositor"
        ) from e
    return mod


def native_backends() -> list[str]:
    """Rasterisers compiled into ``pyengine._native`` (empty when it is not built)."""
    try:
        return list(_native().backends())
    except PyengineError:
        return []


def default_native_backend() -> str:
    return str(_native().DEFAULT_BACKEND)


def backends() -> list[str]:
    """Every value :func:`composite` accepts for ``backend``."""
    return [NATIVE, *native_backends(), REFERENCE]


def native_layers(layers: list[Layer]) -> list[tuple]:
    """Layers as the ``(texture, src, dst, triangles, color)`` tuples that
    ``pyengine._native.composite`` takes (no copies)."""
    return [(ly.texture, ly.src, ly.dst, ly.triangles, ly.color) for ly in layers]


def composite(frame: np.ndarray, layers: list[Layer], backend: str = NATIVE, threads: int = 0) -> None:
    """Draw ``layers`` in order into ``frame`` ((H, W, 4) uint8 RGBA, C-contiguous), in place.

    ``backend``: ``"native"`` (the native default), a name from
    :func:`native_backends`, or ``"reference"``. ``threads`` (native only):
    0 = one per core. Bad arguments raise ``ValueError``.
    """
    if backend == REFERENCE:
        composite_reference(frame, layers)
        return
    mod = _native()
    name = None if backend == NATIVE else backend
    if name is not None and name not in mod.backends():
        raise ValueError(f"unknown compositor backend {backend!r} (choose from {', '.join(backends())})")
    mod.composite(frame, native_layers(layers), name, int(threads))


# ---------------------------------------------------------------- benchmark
def _smooth_texture(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """(h, w, 3) float RGB: gradients plus a few sinusoids (bilinear matters)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rgb = np.empty((h, w, 3))
    for c in range(3):
        f = rng.uniform(0.02, 0.15, size=2)
        ph = rng.uniform(0, 2 * np.pi, size=2)
        rgb[..., c] = 128 + 60 * np.sin(f[0] * x + ph[0]) * np.cos(f[1] * y + ph[1]) + 40 * (x / w - y / h)
    return np.clip(rgb, 0, 255)


def _premul(rgb: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    out = np.empty(alpha.shape + (4,), dtype=np.uint8)
    out[..., :3] = np.rint(rgb * alpha[..., None])
    out[..., 3] = np.rint(alpha * 255)
    return out


def bench_scene(
    frame_shape: tuple[int, int] = (480, 640), face_size: tuple[int, int] = (220, 320), seed: int = 0
) -> tuple[np.ndarray, list[Layer]]:
    """A synthetic frame and the layers of one face composite (DESIGN §6):
    the bare face on the canonical grid (the template's 111 triangles,
    feathered alpha), the four inner components (their own textures, a
    colour matrix each, alpha = a soft component mask), and the
    missing-texture layer (mouth and eye holes, sampled from the frame
    itself). The face's destination mesh spans ``face_size = (w, h)`` pixels,
    slightly rotated and deformed, in a ``frame_shape = (H, W)`` frame.
    """
    from .landmarks import canonical_template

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


def bench_compose(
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
        "threads": int(threads) if threads else _cpu_count(),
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
        if name != "wgpu" and out["threads"] > 1:  # the GPU backend has no CPU threads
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


def format_bench(result: dict) -> str:
    """Human-readable lines for :func:`bench_compose`'s result."""
    lines = [
        f"compose: {result['face_px'][0]}x{result['face_px'][1]} px face, {result['layers']} layers, "
        f"{result['triangles']} triangles ({result['face_triangles']} in the face mesh), "
        f"{result['frame'][1]}x{result['frame'][0]} frame, {result['threads']} thread(s)"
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


if __name__ == "__main__":  # python -m pyengine.compose [--json]
    import json
    import sys

    res = bench_compose()
    print(json.dumps(res) if "--json" in sys.argv[1:] else format_bench(res))
