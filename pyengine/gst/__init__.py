"""The ``pyengine`` GStreamer element (a Python plugin, loaded by gst-python's
plugin loader, Debian's ``gstreamer1.0-python3-plugin-loader``).

GStreamer finds it with ``GST_PLUGIN_PATH`` set to :data:`PLUGIN_PATH` (this
directory: the loader looks for ``python/*.py`` under each plugin path). The
loader runs the system's Python (Debian 12: 3.11, with its PyGObject); the
element file adds this checkout's ``.venv`` (or ``$PYENGINE_VENV``) to its
``sys.path`` to import pyengine, numpy and PyAV, so the venv must be a
Python of the same minor version. See ``python/pyengine_gst.py``.
"""

from pathlib import Path

#: The directory to put on ``GST_PLUGIN_PATH``.
PLUGIN_PATH = Path(__file__).resolve().parent


def launch_env(base=None) -> dict:
    """An environment for running ``gst-launch-1.0`` (or any GStreamer
    program) with the element: ``GST_PLUGIN_PATH`` with :data:`PLUGIN_PATH`,
    ``PYENGINE_VENV`` the running venv, and ``PATH`` without virtual
    environments' ``bin`` directories. (GStreamer's Python loader embeds the
    system's libpython, which takes its ``sys.prefix`` from the first
    ``python3`` on ``PATH``: a venv's there hides the system's PyGObject and
    the loader fails with "pygobject initialization failed".)"""
    import os
    import sys

    env = dict(os.environ if base is None else base)
    for k in ("VIRTUAL_ENV", "PYTHONHOME", "PYTHONPATH"):
        env.pop(k, None)
    env["PATH"] = os.pathsep.join(
        d for d in env.get("PATH", "").split(os.pathsep) if d and not (Path(d).parent / "pyvenv.cfg").exists()
    )
    env["GST_PLUGIN_PATH"] = os.pathsep.join(filter(None, [str(PLUGIN_PATH), env.get("GST_PLUGIN_PATH")]))
    if sys.prefix != sys.base_prefix:
        env.setdefault("PYENGINE_VENV", sys.prefix)
    env.setdefault("LANG", "C.UTF-8")  # the embedded Python's file encoding (no UTF-8 mode there)
    return env
