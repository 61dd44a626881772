"""GStreamer element ``pyengine``: puts an avatar's face on the person in each frame.

Loaded by gst-python's plugin loader from ``GST_PLUGIN_PATH=<checkout>/pyengine/gst``::

    gst-launch-1.0 filesrc location=in.mp4 ! decodebin ! videoconvert ! video/x-raw,format=RGBA \\
        ! pyengine source=alice.npz avatar=face=ogre,mouth=goblin options='{"smoothing": 0.5}' \\
        ! videoconvert ! x264enc ! mp4mux ! filesink location=out.mp4

RGBA in, RGBA out (same size, same timestamps, one buffer out for each in).
The frames go through a :class:`pyengine.embed.FrameStream`: the chain
function feeds it (waiting when its bounded queues are full, so upstream is
paced by the engine), the engine's steps run in threads of their own (track ∥
transfer ∥ composite), and a thread of the element pushes the processed
buffers downstream, then the EOS behind the last one. An error in the engine
is posted as an element error (the pipeline stops with it).

Properties: ``source`` (the source person's model, ``.npz``), ``avatar``
(an avatar spec, names resolved in ``subject-dir``, default the model's
directory), ``options`` (the transfer options as a JSON object, the batch
manifest's keys), ``backend`` (the fitter's: auto, numpy, opencl),
``queue-size`` (frames per queue between the threads).
"""

from __future__ import annotations

import json
import os
import site
import sys
import threading
import traceback
from pathlib import Path


def _add_venv() -> None:
    """Make pyengine importable: this checkout's ``.venv`` (or ``$PYENGINE_VENV``)
    site-packages, ahead of the system's (its .pth files, the editable
    install's included)."""
    try:
        import pyengine  # noqa: F401

        return
    except ImportError:
        pass
    venv = Path(os.environ.get("PYENGINE_VENV") or Path(__file__).resolve().parents[3] / ".venv")
    sp = venv / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    if not sp.is_dir():
        raise ImportError(
            f"pyengine element: pyengine is not importable by GStreamer's Python {sys.version.split()[0]}, "
            f"and {sp} does not exist (set PYENGINE_VENV to a Python "
            f"{sys.version_info[0]}.{sys.version_info[1]} virtual environment with pyengine installed)"
        )
    before = list(sys.path)
    site.addsitedir(str(sp))
    added = [p for p in sys.path if p not in before]
    sys.path[:] = added + before


_add_venv()

import gi  # noqa: E402

gi.require_version("Gst", "1.0")
gi.require_version("GstVideo", "1.0")
import numpy as np  # noqa: E402
from gi.repository import GLib, GObject, Gst, GstVideo  # noqa: E402

from pyengine.engine import Engine  # noqa: E402
from pyengine.options import TransferOptions, option_names  # noqa: E402

_CAPS = Gst.Caps.from_string("video/x-raw,format=RGBA")
_RW = GObject.ParamFlags.READWRITE


class PyengineElement(Gst.Element):
    GST_PLUGIN_NAME = "pyengine"

    __gstmetadata__ = (
        "pyengine avatar replacement",
        "Filter/Effect/Video",
        "Puts an avatar's face on the person in each frame (pyengine.engine.Engine)",
        "pyengine",
    )
    __gsttemplates__ = (
        Gst.PadTemplate.new("sink", Gst.PadDirection.SINK, Gst.PadPresence.ALWAYS, _CAPS),
        Gst.PadTemplate.new("src", Gst.PadDirection.SRC, Gst.PadPresence.ALWAYS, _CAPS),
    )
    __gproperties__ = {
        "source": (str, "source", "the source person's model (.npz)", None, _RW),
        "avatar": (str, "avatar", "the avatar spec (e.g. face=ogre,mouth=goblin)", None, _RW),
        "subject-dir": (str, "subject-dir", "where avatar names resolve (default: the model's directory)", None, _RW),
        "options": (str, "options", 'transfer options as a JSON object, e.g. {"smoothing": 0.5}', "{}", _RW),
        "backend": (str, "backend", "the fitter's backend: auto, numpy or opencl", "auto", _RW),
        "queue-size": (int, "queue-size", "frames per queue between the engine's threads", 1, 256, 8, _RW),
    }

    def __init__(self):
        super().__init__()
        self._props = {"source": None, "avatar": None, "subject-dir": None, "options": "{}", "backend": "auto",
                       "queue-size": 8}  # fmt: skip
        self.sinkpad = Gst.Pad.new_from_template(self.get_pad_template("sink"), "sink")
        self.sinkpad.set_chain_function_full(self._chain)
        self.sinkpad.set_event_function_full(self._sink_event)
        self.add_pad(self.sinkpad)
        self.srcpad = Gst.Pad.new_from_template(self.get_pad_template("src"), "src")
        self.add_pad(self.srcpad)
        self._engine = None
        self._stream = None
        self._pusher: threading.Thread | None = None
        self._flow = Gst.FlowReturn.OK
        self._size: tuple[int, int, int] | None = None  # height, width, stride
        self._eos = False

    def do_get_property(self, prop):
        return self._props[prop.name]

    def do_set_property(self, prop, value):
        self._props[prop.name] = value

    # ---- errors
    def _error(self, e: BaseException) -> None:
        err = GLib.Error.new_literal(Gst.StreamError.quark(), f"pyengine: {e}", int(Gst.StreamError.FAILED))
        debug = "".join(traceback.format_exception(e))
        self.post_message(Gst.Message.new_error(self, err, debug))

    # ---- states: the engine made going to READY, a stream for each PAUSED/PLAYING spell
    def do_change_state(self, transition):
        if transition == Gst.StateChange.NULL_TO_READY:
            try:
                self._engine = self._make_engine()
            except Exception as e:  # noqa: BLE001 - posted on the bus
                self._error(e)
                return Gst.StateChangeReturn.FAILURE
        elif transition == Gst.StateChange.READY_TO_PAUSED:
            self._start()
        elif transition == Gst.StateChange.PAUSED_TO_READY:
            self._stop_stream()
        ret = Gst.Element.do_change_state(self, transition)
        if transition == Gst.StateChange.PAUSED_TO_READY:
            self._join_pusher()
        elif transition == Gst.StateChange.READY_TO_NULL:
            self._engine = None
        return ret

    def _make_engine(self) -> Engine:
        p = self._props
        if not p["source"] or not p["avatar"]:
            raise ValueError("the source and avatar properties are required")
        opts = json.loads(p["options"] or "{}")
        if not isinstance(opts, dict):
            raise ValueError(f"options must be a JSON object, got {p['options']!r}")
        unknown = sorted(set(opts) - set(option_names()))
        if unknown:
            raise ValueError(f"unknown option {unknown[0]!r} (options: {', '.join(option_names())})")
        return Engine(
            p["source"], p["avatar"], subject_dir=p["subject-dir"], options=TransferOptions.from_mapping(opts),
            backend=p["backend"],
        )  # fmt: skip

    def _start(self) -> None:
        self._flow = Gst.FlowReturn.OK
        self._eos = False
        self._stream = stream = self._engine.stream(queue_size=self._props["queue-size"])
        self._pusher = threading.Thread(target=self._push_loop, args=(stream,), name="pyengine-gst-push", daemon=True)
        self._pusher.start()

    def _stop_stream(self) -> None:
        self._flow = Gst.FlowReturn.FLUSHING  # a feed waiting in the chain function returns this
        if self._stream is not None:
            self._stream.abort()

    def _join_pusher(self) -> None:
        if self._pusher is not None:
            self._pusher.join(timeout=10)
        self._pusher = self._stream = None

    # ---- downstream: the processed buffers, then EOS
    def _push_loop(self, stream) -> None:
        try:
            for out, meta in stream.items():
                buf = Gst.Buffer.new_wrapped(np.ascontiguousarray(out).tobytes())
                buf.pts, buf.dts, buf.duration, buf.offset, buf.offset_end = meta
                r = self.srcpad.push(buf)
                if r != Gst.FlowReturn.OK:
                    self._flow = r  # told upstream by the next chain call
                    return
            if self._eos and self._flow == Gst.FlowReturn.OK:
                self.srcpad.push_event(Gst.Event.new_eos())
        except Exception as e:  # noqa: BLE001 - the engine's error, posted on the bus
            self._flow = Gst.FlowReturn.ERROR
            self._error(e)

    # ---- upstream: buffers and events
    def _chain(self, pad, parent, buf):
        if self._flow != Gst.FlowReturn.OK:
            return self._flow
        h, w, stride = self._size
        ok, m = buf.map(Gst.MapFlags.READ)
        if not ok:
            self._error(RuntimeError("could not map an input buffer"))
            return Gst.FlowReturn.ERROR
        try:
            frame = np.ndarray((h, w, 4), np.uint8, buffer=m.data, strides=(stride, 4, 1))
            self._stream.feed(frame, meta=(buf.pts, buf.dts, buf.duration, buf.offset, buf.offset_end))
        except Exception as e:  # noqa: BLE001
            if self._flow == Gst.FlowReturn.OK:  # not already posted by the push thread
                self._flow = Gst.FlowReturn.ERROR
                self._error(e)
            return self._flow
        finally:
            buf.unmap(m)
        return self._flow

    def _sink_event(self, pad, parent, event):
        t = event.type
        if t == Gst.EventType.CAPS:
            info = GstVideo.VideoInfo.new_from_caps(event.parse_caps())
            self._size = (info.height, info.width, info.stride[0])
        elif t == Gst.EventType.EOS:
            # behind the last frame: the push thread sends it on
            self._eos = True
            try:
                self._stream.close()
            except Exception:  # noqa: BLE001 - an error already reported (or a flush)
                pass
            return True
        elif t == Gst.EventType.FLUSH_START:
            self._stop_stream()
            ret = self.srcpad.push_event(event)
            self._join_pusher()
            return ret
        elif t == Gst.EventType.FLUSH_STOP:
            ret = self.srcpad.push_event(event)
            self._start()
            return ret
        return self.srcpad.push_event(event)


GObject.type_register(PyengineElement)
__gstelementfactory__ = (PyengineElement.GST_PLUGIN_NAME, Gst.Rank.NONE, PyengineElement)
