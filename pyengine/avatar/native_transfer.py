"""Clone-mode texture synthesis in Rust (``pyengine._native.CloneSynth``).

The streaming transfer's per-frame arithmetic for clone mode (Eq. 14–15:
sample the source at the probe pixels, ``λ_I = A_Iᵀ (t − ā_I)``,
``λ_O = (A_Oᵀ A_I) λ_I``, ``a_O = ā_O + A_O λ_O`` on each component's box,
clipped, premultiplied by the layer's alpha) for all five components in one
native call with the GIL released. The matrices are the fast path's own
(:class:`pyengine.avatar.transfer._CloneBases`, float32), registered once
per :class:`~pyengine.avatar.transfer.Avatar` by :func:`clone_synth`.

The numpy fast path (``Avatar._fast`` without the native module, or with
``Avatar.native_synthesis = False``) stays the reference the native one is
held to (``tests/test_rust_transfer.py``); they differ in sampling (exact
bilinear here, OpenCV's 1/32-pixel ``remap`` there) and summation order.
"""

from __future__ import annotations

import numpy as np

from ..aam.landmarks import COMPONENT_NAMES, N_POINTS
from ..native import native_function


def available() -> bool:
    return native_function("CloneSynth") is not None


def _probe_rows(list_map, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``n`` rows of a CSR position map (at most three barycentric weights per row,
    fewer where a weight of exactly 0 was dropped; the missing ones index 0 with weight 0) as
    (n, 3) landmark indices and weights. Vectorised: the grid maps have ~70 000 rows, most with
    fewer than three entries (a loop over them cost ~0.4 s once per process, on the first frame)."""
    csr = list_map.tocsr()
    indptr = np.asarray(csr.indptr[: n + 1], dtype=np.int64)
    counts = np.diff(indptr)
    if counts.size and counts.max() > 3:
        raise ValueError(f"a position map row has {int(counts.max())} entries, expected at most 3")
    verts = np.zeros((n, 3), dtype=np.int32)
    weights = np.zeros((n, 3), dtype=np.float32)
    end = int(indptr[-1]) if n else 0
    if np.all(counts == 3):
        verts[:] = csr.indices[:end].reshape(n, 3)
        weights[:] = csr.data[:end].reshape(n, 3)
        return verts, weights
    rows = np.repeat(np.arange(n), counts)  # each stored entry's row, and its place in that row
    col = np.arange(end) - np.repeat(indptr[:-1], counts)
    verts[rows, col] = csr.indices[:end]
    weights[rows, col] = csr.data[:end]
    return verts, weights


def _probe_rows_reference(list_map, n: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_probe_rows` row by row (the reference it is held to, ``tests/test_transfer_gil.py``)."""
    csr = list_map.tocsr()
    verts = np.zeros((n, 3), dtype=np.int32)
    weights = np.zeros((n, 3), dtype=np.float32)
    for j in range(n):
        a, b = csr.indptr[j], csr.indptr[j + 1]
        verts[j, : b - a] = csr.indices[a:b]
        weights[j, : b - a] = csr.data[a:b]
    return verts, weights


def clone_synth(avatar, quantize: bool = True):
    """The native synthesis of ``avatar``'s five components (in
    ``COMPONENT_NAMES`` order), or None without the native module.
    ``quantize`` (default): the eigentexture rows are kept as int16 with a scale
    per row (``engine_rs::synth::CloneComponent::pack``; ``tests/test_hd_synth.py``
    holds them to the float32 ones within their steps), else float32."""
    if not available():
        return None
    from .. import _native

    comps = clone_components(avatar)
    # (quantize is the default: an extension built before it takes the float32 matrices as they are)
    return _native.CloneSynth(comps, N_POINTS) if quantize else _native.CloneSynth(comps, N_POINTS, quantize=False)


def clone_components(avatar) -> list[tuple]:
    """:func:`clone_synth`'s registration tuples, one per component (``COMPONENT_NAMES`` order):
    ``(h, w, vertices, weights, project, offset, texture_map, rows, rebuild, alpha_hard,
    alpha_blend)``, the float32 matrices as the fast path has them."""
    from .transfer import _part

    comps = []
    # the blended alpha of each component: Eq. 17's, or the wider ramp of a component from another subject
    blended = {c: avatar._alpha_key(c, "clone", True) for c in COMPONENT_NAMES}
    for c in COMPONENT_NAMES:
        part = _part(c)
        b = avatar._clone(c)
        verts, weights = _probe_rows(part.list_map, len(part.probe))
        k1 = b.rebuild.rows
        full = np.concatenate(b.rebuild.blocks, axis=1).reshape(k1, part.h * part.w, 4)
        rows = np.unique(np.asarray(part.source_rows, dtype=np.int64))
        # the layout Rust relies on: RGB only on the textured pixels, alpha 255 in the mean row alone
        others = np.ones(part.h * part.w, dtype=bool)
        others[rows] = False
        if np.any(full[:, others, :3]) or np.any(full[:-1, :, 3]) or np.any(full[-1, :, 3] != 255.0):
            raise AssertionError(f"component {c!r}: the rebuild matrix's layout is not the one CloneSynth takes")
        compact = np.ascontiguousarray(full[:, rows, :3].reshape(k1, -1), dtype=np.float32)
        comps.append(
            (
                part.h,
                part.w,
                verts,
                weights,
                np.ascontiguousarray(np.concatenate(b.project.blocks, axis=1), dtype=np.float32),
                np.ascontiguousarray(b.offset, dtype=np.float64),
                np.ascontiguousarray(b.texture_map, dtype=np.float64),
                rows.astype(np.int32),
                compact,
                np.ascontiguousarray(part.alpha4[False].reshape(-1), dtype=np.float32),
                np.ascontiguousarray(part.alpha4[blended[c]].reshape(-1), dtype=np.float32),
            )
        )
    return comps


def run(synth, frame_rgb: np.ndarray, image_points: np.ndarray, blend: bool) -> dict:
    """``component -> (texture (h, w, 4) uint8, box (h*w, 4) float32, samples (Np*3,) float32, λ_I)``."""
    frame = np.asarray(frame_rgb)
    if frame.dtype != np.uint8 or not frame.flags.c_contiguous:
        frame = np.ascontiguousarray(np.clip(np.rint(frame[..., :3]), 0, 255).astype(np.uint8))
    pts = np.ascontiguousarray(image_points, dtype=np.float64)
    return dict(zip(COMPONENT_NAMES, synth.run(frame, pts, bool(blend))))


_INSIDE: dict = {}


def inside_outline_native(part):
    """The registered native keep mask of ``part``'s box (``pyengine._native.InsideOutline``:
    the person's outline blurred on cells of a third of the soft edge, at any frame size),
    or None without the native module."""
    try:
        from .. import _native
    except ImportError:
        return None
    if not hasattr(_native, "InsideOutline"):
        return None
    key = (part.name, part.h, part.w)
    if key not in _INSIDE:
        n = part.h * part.w
        verts, weights = _probe_rows(part.grid_map, n)
        has = np.diff(part.grid_map.tocsr().indptr)[:n] > 0
        _INSIDE[key] = _native.InsideOutline(part.h, part.w, verts, weights, np.ascontiguousarray(has), N_POINTS)
    return _INSIDE[key]


def robust_plan(groups: list) -> tuple[list, list]:
    """What :func:`robust_distributions` hands Rust for ``groups`` that do not change from frame to
    frame (the boxes' names in order, and each group's box index, rows int64 and weights float64
    or None): made once per avatar and colour plan, not per frame."""
    names = list(dict.fromkeys(b for b, _, _ in groups))
    index = {b: k for k, b in enumerate(names)}
    spec = [
        (index[b], np.asarray(rows, dtype=np.int64), None if w is None else np.asarray(w, dtype=np.float64))
        for b, rows, w in groups
    ]
    return names, spec


def robust_distributions(boxes: dict, groups: list, plan: tuple | None = None) -> list | None:
    """:func:`pyengine.avatar.colour.robust_distributions` in Rust (``pyengine._native``, the
    GIL released) of ``groups``, each ``(box name, rows, weights or None)``: the rows of
    ``boxes[name]`` ((n, 4) float32, RGB clipped below at 0), gathered in Rust. ``plan``: the
    groups' :func:`robust_plan`, made beforehand. None without the native module or when a box
    is not float32 (the caller then takes the numpy path)."""
    fn = native_function("robust_distributions")
    if fn is None:
        return None
    from .colour import ColourDistribution

    names, spec = robust_plan(groups) if plan is None else plan
    arrays = [boxes[b] for b in names]
    if any(a.dtype != np.float32 or a.ndim != 2 or not a.flags.c_contiguous for a in arrays):
        return None
    means, covs = fn(arrays, spec)
    return [ColourDistribution(mean=m, cov=c) for m, c in zip(means, covs)]


def channel_medians(groups: list, wide=False) -> list | None:
    """Per-channel medians (RGB, clipped below at 0) of each ``(values, rows or None)`` in
    ``groups`` (``values`` (n, C) float32, RGB first) in Rust (``pyengine._native``, the GIL
    released), all in one call: numpy's ``np.median`` of those pixels, the two middle values
    averaged in float32 (``wide``: in float64, as ``np.median`` does on a float64 copy; one
    flag for all groups or one per group). None without the native module or when a
    ``values`` is not float32 (the caller then takes the numpy path)."""
    fn = native_function("channel_middles")
    if fn is None:
        return None
    spec = []
    for values, rows in groups:
        v = np.asarray(values)
        if v.dtype != np.float32 or v.ndim != 2 or not v.flags.c_contiguous:
            return None
        spec.append((v, None if rows is None else np.asarray(rows, dtype=np.int64)))
    mid = fn(spec)
    lo, hi = mid[..., 0], mid[..., 1]
    wides = [bool(wide)] * len(spec) if isinstance(wide, bool) else [bool(w) for w in wide]
    if len(wides) != len(spec):
        raise ValueError(f"channel_medians: {len(wides)} wide flags for {len(spec)} groups")
    narrow = ((lo + hi) / np.float32(2.0)).astype(np.float64)
    if any(wides):
        both = (lo.astype(np.float64) + hi.astype(np.float64)) / 2.0
        return [both[k] if w else narrow[k] for k, w in enumerate(wides)]
    return list(narrow)
