"""OpenCL plumbing: device selection by name, program builds, the PoCL cache.

* :func:`get_context` picks a platform/device by name (``--device`` or the
  ``PYENGINE_OPENCL`` environment variable; case-insensitive substrings of the
  platform or device name, ``PLATFORM:DEVICE`` to name both, or indices such
  as ``0:1``). With no usable OpenCL device at all (pyopencl missing, no
  platform, platforms without devices, a context that cannot be created) it
  says so once on stderr and returns ``None`` (``--backend auto``: callers
  then use their numpy backend), or, with ``required=True`` (``--backend
  opencl``), raises :class:`~pyengine.errors.OpenCLDeviceError` (exit 17). A
  name that matches none of the devices that exist raises it either way,
  listing what is available.
* :func:`build_program` builds a kernel source (``kernels/*.cl`` shipped in
  the package) once per context and caches it; a build failure raises
  :class:`~pyengine.errors.KernelBuildError` carrying the compiler log.
* :func:`gil_free_launcher` launches kernels through ctypes' ``clEnqueueNDRangeKernel``,
  which releases the GIL for the call (pyopencl's ``enqueue_nd_range_kernel`` holds it, and
  PoCL's CPU device runs a kernel inside that call); ``PYENGINE_GIL_FREE_LAUNCH=0`` turns it off.
* ``POCL_CACHE_DIR`` defaults to ``$PYENGINE_CACHE/pocl`` or
  ``~/.cache/pyengine/pocl`` (``$XDG_CACHE_HOME`` respected), so PoCL's
  compiled kernels survive between runs (~1 s cold build, ~60 ms warm).
"""

from __future__ import annotations

import os
import sys
import threading
from importlib import resources

from ..errors import KernelBuildError, OpenCLDeviceError

ENV_DEVICE = "PYENGINE_OPENCL"


def cache_dir() -> str:
    """The pyengine cache directory (``$PYENGINE_CACHE`` or the user's cache dir)."""
    env = os.environ.get("PYENGINE_CACHE")
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "pyengine")


def _set_pocl_cache() -> None:
    if "POCL_CACHE_DIR" not in os.environ:
        d = os.path.join(cache_dir(), "pocl")
        try:
            os.makedirs(d, exist_ok=True)
            os.environ["POCL_CACHE_DIR"] = d
        except OSError:
            pass  # PoCL falls back to its own default


_lock = threading.RLock()
_warned = False
_contexts: dict[str, object] = {}  # spec -> (context, queue) or None
_unusable: dict[str, str] = {}  # spec -> why there is no usable device
_programs: dict[tuple, object] = {}


def _cl():
    """Import pyopencl (after setting the PoCL cache); ``None`` if it is not installed."""
    _set_pocl_cache()
    try:
        import pyopencl as cl
    except ImportError:
        return None
    return cl


def list_devices() -> list[tuple[str, str]]:
    """``(platform name, device name)`` of every OpenCL device; empty if there is no platform."""
    cl = _cl()
    if cl is None:
        return []
    try:
        plats = cl.get_platforms()
    except cl.Error:
        return []
    out = []
    for p in plats:
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        out.extend((p.name.strip(), d.name.strip()) for d in devs)
    return out


def _matches(spec: str, pi: int, di: int, pname: str, dname: str) -> bool:
    s = spec.strip().lower()
    if ":" in s:
        ps, ds = (t.strip() for t in s.split(":", 1))
        pok = (ps == str(pi)) if ps.isdigit() else (ps in pname.lower())
        dok = (ds == str(di)) if ds.isdigit() else (ds in dname.lower())
        return (not ps or pok) and (not ds or dok)
    if s.isdigit():
        return int(s) == pi
    return s in pname.lower() or s in dname.lower()


def _say_once(msg: str) -> None:
    global _warned
    if not _warned:
        _warned = True
        print(f"pyengine: {msg}", file=sys.stderr)


def get_context(device: str | None = None, required: bool = False):
    """``(context, queue)`` for the device named by ``device`` / ``$PYENGINE_OPENCL``.

    With no usable OpenCL device (pyopencl not installed, no platform, no
    device on any platform, or the context cannot be created): returns
    ``None`` after saying so once on stderr, or raises
    :class:`OpenCLDeviceError` when ``required`` (an explicit ``opencl``
    backend: no silent fallback). Raises :class:`OpenCLDeviceError` when a
    name matches none of the devices that exist. Contexts are created once
    per name and reused.
    """
    spec = device if device else os.environ.get(ENV_DEVICE, "")
    with _lock:
        if spec in _contexts:
            cq = _contexts[spec]
            if cq is None:
                _no_device(_unusable.get(spec, "no usable OpenCL device"), spec, device, required)
            return cq
        cl = _cl()
        plats = []
        why = "pyopencl is not installed" if cl is None else "no OpenCL platform found"
        if cl is not None:
            try:
                plats = cl.get_platforms()
            except cl.Error:
                plats = []
        found = []
        for pi, p in enumerate(plats):
            try:
                devs = p.get_devices()
            except cl.Error:
                devs = []
            for di, d in enumerate(devs):
                found.append((pi, di, p, d))
        if plats and not found:
            why = "no device on any OpenCL platform"
        chosen = None
        if found:
            for pi, di, p, d in found:
                if not spec or _matches(spec, pi, di, p.name, d.name):
                    chosen = d
                    break
            if chosen is None:
                avail = "; ".join(f"{pi}:{di} {p.name.strip()} / {d.name.strip()}" for pi, di, p, d in found)
                source = "--device" if device else ENV_DEVICE
                raise OpenCLDeviceError(f"no OpenCL device matches {spec!r} ({source}); available: {avail}")
            try:
                ctx = cl.Context([chosen])
                queue = cl.CommandQueue(ctx)
            except cl.Error as e:
                if spec:  # the device the user named exists but does not work
                    raise OpenCLDeviceError(
                        f"cannot open OpenCL device {chosen.name.strip()!r}: {' '.join(str(e).split())}"
                    ) from None
                why = f"cannot open OpenCL device {chosen.name.strip()!r} ({' '.join(str(e).split())})"
            else:
                _contexts[spec] = (ctx, queue)
                return ctx, queue
        _contexts[spec] = None
        _unusable[spec] = why
        _no_device(why, spec, device, required)
        return None


def _no_device(why: str, spec: str, device: str | None, required: bool) -> None:
    """No usable device: raise (``required``) or say once that numpy it is."""
    if required:
        asked = f" ({'--device' if device else ENV_DEVICE}={spec!r})" if spec else ""
        raise OpenCLDeviceError(
            f"the opencl backend needs an OpenCL device: {why}{asked}; install an OpenCL driver "
            "(PoCL for CPUs: pip install 'pyopencl[pocl]') or use --backend auto or numpy"
        )
    asked = f" (asked for {spec!r})" if spec else ""
    _say_once(f"{why}{asked}; using the numpy backend")


def kernel_source(name: str) -> str:
    """The text of ``kernels/<name>`` shipped inside the package."""
    return resources.files("pyengine").joinpath("kernels", name).read_text(encoding="utf-8")


def build_program(ctx, name: str, source: str | None = None, options: tuple[str, ...] = ()):
    """Build ``kernels/<name>`` (or ``source``) for ``ctx`` once and cache it.

    A failed build raises :class:`KernelBuildError` with the compiler log.
    """
    cl = _cl()
    src = kernel_source(name) if source is None else source
    key = (ctx.int_ptr, name, hash(src), tuple(options))
    with _lock:
        prg = _programs.get(key)
        if prg is not None:
            return prg
        prg = cl.Program(ctx, src)
        try:
            prg.build(options=list(options))
        except cl.Error as e:
            logs = []
            for dev in ctx.devices:
                try:
                    log = prg.get_build_info(dev, cl.program_build_info.LOG)
                except cl.Error:
                    log = ""
                if log and log.strip():
                    logs.append(f"[{dev.name.strip()}]\n{log.strip()}")
            log_text = "\n".join(logs) or str(e)
            raise KernelBuildError(f"OpenCL build of {name} failed:\n{log_text}") from None
        _programs[key] = prg
        return prg


# --------------------------------------------------------------------------
# kernel launches without the GIL

_launcher_state: list = []  # [launcher or None] once looked up


def _opencl_library() -> str | None:
    """The OpenCL ICD loader pyopencl itself loaded (its wheel bundles one), else the system's."""
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            for line in f:
                path = line.split()[-1] if line.strip() else ""
                if "libOpenCL" in os.path.basename(path) and os.path.isfile(path):
                    return path
    except OSError:
        pass
    import ctypes.util

    return ctypes.util.find_library("OpenCL")


class GilFreeLauncher:
    """``clEnqueueNDRangeKernel`` (and ``clEnqueueWriteBuffer`` / ``clEnqueueReadBuffer``:
    :meth:`write`, :meth:`read`) called through :mod:`ctypes`, which releases the GIL for the call.

    pyopencl's ``enqueue_nd_range_kernel`` holds the GIL for the whole OpenCL call, and PoCL's
    CPU device runs a kernel inside that call: a one-face fit held the GIL for its whole kernel
    time (~0.45 ms of a ~1.5 ms fit, measured), stalling every other Python thread of the
    pipeline. The kernel's arguments are those set on the pyopencl kernel object
    (``Kernel.set_args``); the launch makes no event. Objects are passed by their ``int_ptr``
    (ICD handles: any loader dispatches them)."""

    def __init__(self, path: str):
        import ctypes

        self._c = ctypes
        lib = ctypes.CDLL(path)  # CDLL (not PyDLL): the GIL is released during each call
        fn = lib.clEnqueueNDRangeKernel
        fn.restype = ctypes.c_int32
        sz = ctypes.POINTER(ctypes.c_size_t)
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32, sz, sz, sz, ctypes.c_uint32,
                       ctypes.c_void_p, ctypes.c_void_p]  # fmt: skip
        self._fn = fn
        self._sizes: dict = {}
        # clEnqueueWriteBuffer / clEnqueueReadBuffer(queue, mem, blocking, offset, size, ptr, 0, NULL, NULL)
        rw = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_void_p,
              ctypes.c_uint32, ctypes.c_void_p, ctypes.c_void_p]  # fmt: skip
        self._write = lib.clEnqueueWriteBuffer
        self._read = lib.clEnqueueReadBuffer
        for f in (self._write, self._read):
            f.restype = ctypes.c_int32
            f.argtypes = rw

    def __call__(self, queue, kernel, gsize: int, lsize: int) -> None:
        """Launch ``kernel`` (its arguments set) on ``queue`` over ``gsize`` work-items in groups of ``lsize``."""
        s = self._sizes.get((gsize, lsize))
        if s is None:
            s = self._sizes[(gsize, lsize)] = ((self._c.c_size_t * 1)(gsize), (self._c.c_size_t * 1)(lsize))
        err = self._fn(queue.int_ptr, kernel.int_ptr, 1, None, s[0], s[1], 0, None, None)
        if err != 0:
            raise RuntimeError(f"clEnqueueNDRangeKernel failed with OpenCL error {err}")

    def write(self, queue, buf, host, blocking: bool = False) -> None:
        """``clEnqueueWriteBuffer`` of the C-contiguous array ``host`` into the start of ``buf``, no
        event. Non-blocking: ``host`` must stay alive and unchanged until the queue has run the copy
        (the caller's next blocking read on the in-order queue, or ``clFinish``): the OpenCL spec's
        rule for a non-blocking write's ``ptr``. pyopencl's ``enqueue_copy`` returns a "nanny" event
        whose destructor waits for the copy with the GIL held: that wait was ~1 ms of GIL a 480p frame
        (the lead's py-spy profile)."""
        if not host.flags.c_contiguous:
            raise ValueError("a device write needs a C-contiguous array")
        if host.nbytes > buf.size:
            raise ValueError(f"write of {host.nbytes} bytes into a buffer of {buf.size}")
        err = self._write(queue.int_ptr, buf.int_ptr, int(bool(blocking)), 0, host.nbytes, host.ctypes.data, 0,
                          None, None)  # fmt: skip
        if err != 0:
            raise RuntimeError(f"clEnqueueWriteBuffer failed with OpenCL error {err}")

    def read(self, queue, host, buf, blocking: bool = True) -> None:
        """Blocking ``clEnqueueReadBuffer`` of the start of ``buf`` into the C-contiguous writable
        array ``host`` (``host.nbytes`` bytes), the GIL released while it waits (for the copy and
        every command queued before it). ``blocking=False``: only queued (``host`` must stay alive
        and is filled once a later blocking read on the in-order queue, or ``clFinish``, returned)."""
        if not (host.flags.c_contiguous and host.flags.writeable):
            raise ValueError("a device read needs a writable C-contiguous array")
        if host.nbytes > buf.size:
            raise ValueError(f"read of {host.nbytes} bytes from a buffer of {buf.size}")
        err = self._read(queue.int_ptr, buf.int_ptr, int(bool(blocking)), 0, host.nbytes, host.ctypes.data, 0,
                         None, None)  # fmt: skip
        if err != 0:
            raise RuntimeError(f"clEnqueueReadBuffer failed with OpenCL error {err}")


def gil_free_launcher() -> GilFreeLauncher | None:
    """The process's :class:`GilFreeLauncher`, or ``None`` where no OpenCL library can be loaded
    through ctypes (callers then launch through pyopencl, holding the GIL);
    ``PYENGINE_GIL_FREE_LAUNCH=0`` turns it off."""
    with _lock:
        if not _launcher_state:
            launcher = None
            if os.environ.get("PYENGINE_GIL_FREE_LAUNCH", "1") != "0":
                path = _opencl_library()
                if path:
                    try:
                        launcher = GilFreeLauncher(path)
                    except (OSError, AttributeError):
                        launcher = None
            _launcher_state.append(launcher)
        return _launcher_state[0]
