"""The compositing stage: draw :class:`~pyengine.avatar.render.Layer` s into a frame.

:func:`composite` uses the Rust compositor (``pyengine._native``) by default
and the numpy reference (:func:`pyengine.avatar.render.composite_reference`) when
asked (``backend="reference"``, the pipeline's ``--compositor reference``).
Both implement the contract in :mod:`pyengine.avatar.render`.

The native module has several rasterisers (``native_backends()``):
``fused``, a half-space rasteriser written for this contract (row bands on
every core, bilinear sampling + colour matrix + source-over fused per
pixel), the default because it is the fastest and matches the contract
exactly; ``tiny-skia``, one non-anti-aliased ``Pattern`` fill per triangle
(colour matrix and keep mask baked into a copy of the texture, so they act
per texel, not per sample);
and ``wgpu`` in builds with that cargo feature. ``backend="native"`` means
the native default.

:func:`pyengine.tools.bench.compose_timings` times them on a synthetic
face (``pyengine bench compose``).
"""

from __future__ import annotations

import numpy as np

from ..errors import PyengineError
from .render import Layer, composite_reference

#: Backend names accepted besides the native module's own.
NATIVE = "native"
REFERENCE = "reference"


def _native():
    try:
        from .. import _native as mod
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
    """Layers as the ``(texture, src, dst, triangles, color, keep)`` tuples that
    ``pyengine._native.composite`` takes (no copies)."""
    return [(ly.texture, ly.src, ly.dst, ly.triangles, ly.color, ly.keep) for ly in layers]


def composite(frame: np.ndarray, layers: list[Layer], backend: str = NATIVE, threads: int = 0) -> None:
    """Draw ``layers`` in order into ``frame`` ((H, W, 4) uint8 RGBA, C-contiguous), in place.

    ``backend``: ``"native"`` (the native default), a name from
    :func:`native_backends`, or ``"reference"``. ``threads`` (native only):
    0 = automatic (the fused backend: a thread per 150k shaded pixels, at
    most one per core). Bad arguments raise ``ValueError``.
    """
    if backend == REFERENCE:
        composite_reference(frame, layers)
        return
    mod = _native()
    name = None if backend == NATIVE else backend
    if name is not None and name not in mod.backends():
        raise ValueError(f"unknown compositor backend {backend!r} (choose from {', '.join(backends())})")
    mod.composite(frame, native_layers(layers), name, int(threads))
