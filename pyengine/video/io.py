"""Video in and out with PyAV (stage "io" of DESIGN §1, §8).

:class:`Reader` opens a file, a URL or ``-`` (stdin) and yields, in demux
order, decoded video frames and the packets of every other stream (audio,
subtitles) untouched. :class:`Writer` encodes frames with the input's
timestamps and time base, remuxes the other streams' packets without
re-encoding, and writes to a temporary name that is renamed on success, so a
failure never leaves a half file under the output's name.

Every problem a user can act on becomes a :mod:`pyengine.errors` exception
naming the file.
"""

from __future__ import annotations

import bisect
import os
import sys
from collections import deque
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import av.error
import numpy as np

from ..errors import (
    CodecError,
    CorruptVideoError,
    EmptyVideoError,
    InputFileError,
    NotAVideoError,
    NoVideoStreamError,
    UnsupportedVideoError,
    VideoError,
)
from .live import output_target

#: Largest frame the engine takes by default (pixels): 1080p. Larger frames
#: (4K) are refused with a clear message unless ``--max-pixels`` allows them:
#: a face fitted at 1080p is already far above the models' resolution, and
#: 4K frames cost 4x the codec and compositing time for nothing.
DEFAULT_MAX_PIXELS = 1920 * 1080

#: Container formats for ``-o -`` (stdout) and their PyAV names.
STREAM_FORMATS = {"mpegts": "mpegts", "matroska": "matroska", "mkv": "matroska", "mp4": "mp4", "flv": "flv"}

_EXT_FORMATS = {".ts": "mpegts", ".mkv": "matroska", ".mp4": "mp4", ".mov": "mov", ".webm": "webm"}


#: How many decoded frames are held to put their timestamps back in order
#: (packed B-frames displace a timestamp by one frame).
_REORDER_DEPTH = 4


def _label(src) -> str:
    return "<stdin>" if src == "-" else os.fspath(src)


def _note(notes: list, label: str, text: str) -> None:
    if text not in notes:
        notes.append(text)
        print(f"pyengine: note: {label}: {text}", file=sys.stderr)


#: Encoders that need even sizes for 4:2:0 (and an even width for 4:2:2).
_EVEN_SIZE_CODECS = ("libx264", "libx264rgb", "libx265", "h264_", "hevc_")


def _describe(pix_fmt: str | None) -> tuple[str, int]:
    """(chroma "420"/"422"/"444", bits per sample) of a pixel format; grey,
    palette and unknown formats count as 8-bit 4:2:0 (the avatar adds colour)."""
    try:
        fm = av.VideoFormat(pix_fmt or "yuv420p")
    except (ValueError, av.error.FFmpegError, TypeError):
        return "420", 8
    comps = fm.components
    if len(comps) < 3 or fm.has_palette:
        return "420", 8
    bits = max(c.bits for c in comps)
    sub_x, sub_y = fm.chroma_width(64) < 64, fm.chroma_height(64) < 64
    return ("420" if sub_x and sub_y else "422" if sub_x else "444"), bits


def choose_pix_fmt(codec: str, supported: list[str], in_fmt: str | None, width: int, height: int):
    """``(pix_fmt, note)``: the output pixel format for an input's, and why it
    differs (``None`` when the input's chroma and bit depth are kept).

    The input's chroma subsampling (4:2:0, 4:2:2, 4:4:4) and bit depth (8,
    10) are kept where the encoder takes them; an odd width or height, which
    H.264/HEVC code in 4:2:0 only at even sizes, is written at its own size
    as 4:2:2 (odd height) or 4:4:4 (odd width).
    """
    chroma, bits = _describe(in_fmt)
    want, reason = chroma, None
    even = codec.startswith(_EVEN_SIZE_CODECS)
    if even and width % 2 and want != "444":
        want, reason = "444", f"odd frame size {width}x{height}: {codec} codes an odd width only in 4:4:4"
    elif even and height % 2 and want == "420":
        want, reason = "422", f"odd frame size {width}x{height}: {codec} codes 4:2:0 only at even sizes"
    deep = "10le" if bits > 8 else ""
    names = [f"yuv{want}p{deep}"]
    if (in_fmt or "").startswith("yuvj") and not deep:
        names.insert(0, f"yuvj{want}p")  # full range kept
    if deep:
        names.append(f"yuv{want}p")
    if want == "420" or not even:
        names.append("yuv420p")
    names += ["yuv444p", "yuv422p"] if want == "444" else ["yuv422p", "yuv444p"]
    out = next((n for n in names if n in supported), supported[0]) if supported else names[0]
    got = _describe(out)
    if reason is None and (got[0] != chroma or got[1] < min(bits, 10)):
        reason = f"{codec} cannot write {names[0]}"
    if reason is None and bits > 10:
        reason = f"{codec} writes at most 10 bits here"
    return out, (None if reason is None else f"pixel format {in_fmt or 'unknown'} written as {out} ({reason})")


@dataclass(frozen=True)
class VideoInfo:
    """What the output must keep of the input's video stream."""

    width: int
    height: int
    time_base: Fraction
    rate: Fraction | None  # average frame rate, if known
    frames: int  # declared frame count, 0 when unknown
    codec: str
    container: str
    pix_fmt: str | None = None  # the decoder's pixel format (None: unknown, written as yuv420p)


class Reader:
    """Demux and decode a video; yields ``("video", av.VideoFrame)`` and
    ``("packet", av.Packet)`` items in stream order (see :meth:`items`)."""

    def __init__(
        self,
        src: str | os.PathLike,
        format: str | None = None,
        max_pixels: int = DEFAULT_MAX_PIXELS,
        options: dict | None = None,
        timeout: float | tuple | None = None,
    ):
        self.src = src if src == "-" else os.fspath(src)
        self.label = _label(self.src)
        if self.src != "-" and "://" not in self.src:
            p = Path(self.src)
            if not p.exists():
                raise InputFileError("no such file", self.label)
            if p.is_dir():
                raise InputFileError("is a directory, not a video", self.label)
            if not os.access(p, os.R_OK):
                raise InputFileError("permission denied", self.label)
            if p.stat().st_size == 0:
                raise NotAVideoError("empty file, not a video", self.label)
        try:
            target = sys.stdin.buffer if self.src == "-" else self.src
            # options/timeout: a live input's probe size and read timeout (video/live.py)
            self.container = av.open(target, mode="r", format=format, options=options or {}, timeout=timeout)
        except av.error.FileNotFoundError:
            raise InputFileError("no such file", self.label) from None
        except (av.error.InvalidDataError, av.error.EOFError):
            # a short or damaged start the probe does not recognise: the
            # extension's format, as `ffmpeg -f` would
            hint = None if format or self.src == "-" else _EXT_FORMATS.get(Path(self.src).suffix.lower())
            try:
                if hint is None:
                    raise av.error.InvalidDataError(0, "no format")
                self.container = av.open(self.src, mode="r", format=hint, options=options or {}, timeout=timeout)
            except (av.error.FFmpegError, ValueError):
                raise NotAVideoError("not a video (no container format recognised)", self.label) from None
        except av.error.FFmpegError as e:
            raise NotAVideoError(f"cannot open: {e.strerror or e}", self.label) from None
        except ValueError as e:  # e.g. unknown format name, or a damaged header's metadata
            if format is None or isinstance(e, UnicodeDecodeError):
                raise NotAVideoError(f"cannot open: {e}", self.label) from None
            raise CodecError(f"cannot open with format {format!r}: {e}", self.label) from None
        if not self.container.streams.video:
            self.container.close()
            raise NoVideoStreamError("has no video stream", self.label)
        self.video = self.container.streams.video[0]
        # slice threads, not frame threads: a frame-threaded decoder loses the
        # frames in flight at a damaged packet (and adds a frame of latency per thread)
        self.video.thread_type = "SLICE"
        cc = self.video.codec_context
        if cc is None:  # a codec FFmpeg does not know (e.g. a damaged codec tag)
            self.container.close()
            raise NotAVideoError("video stream of an unknown codec (undecodable stream)", self.label)
        w, h = int(cc.width or 0), int(cc.height or 0)
        if w <= 0 or h <= 0:
            self.container.close()
            raise NotAVideoError("video stream has no frame size (undecodable stream)", self.label)
        if w * h > max_pixels:
            self.container.close()
            raise UnsupportedVideoError(
                f"frame size {w}x{h} is over the limit of {max_pixels} pixels (raise it with --max-pixels)",
                self.label,
            )
        self.others = [
            s for s in self.container.streams if s.index != self.video.index and s.type in ("audio", "subtitle")
        ]
        self.info = VideoInfo(
            width=w,
            height=h,
            time_base=self.video.time_base or Fraction(1, 90000),
            rate=self.video.average_rate or self.video.guessed_rate,
            frames=int(self.video.frames or 0),
            codec=cc.name,
            container=self.container.format.name,
            pix_fmt=cc.pix_fmt,
        )
        self.frames_decoded = 0
        #: frames whose timestamp was missing, out of order or repeated and was replaced
        self.timestamps_fixed = 0
        #: decoded frames held back to sort their timestamps (latency; 0: none,
        #: out-of-order timestamps are then only pushed forward)
        self.reorder_depth = _REORDER_DEPTH
        #: True/False once the first frame is decoded (interlaced = its fields are woven)
        self.interlaced: bool | None = None
        #: what was done about unusual input, one line each (printed once on stderr, in --stats)
        self.notes: list[str] = []

    def note(self, text: str) -> None:
        """Print ``text`` once on stderr and keep it for ``--stats``."""
        _note(self.notes, self.label, text)

    def _retime(self, held: deque, known: list, last: list, step: int, flush: bool):
        """Yield the held frames that are ready (all with ``flush``), each with
        a strictly increasing pts: the smallest timestamp still held (the
        decoder gives frames in display order; a demuxer that lost the
        reordering -- packed B-frames in AVI -- gives their timestamps out of
        order), or the last one plus a frame's duration when it is missing or
        not after the last (as ffmpeg's best-effort timestamps)."""
        while held and (flush or len(held) > self.reorder_depth):
            frame, ts = held.popleft()
            if ts is not None:
                ts = known.pop(0)
            if ts is None or (last[0] is not None and ts <= last[0]):
                ts = 0 if last[0] is None else last[0] + step
            if ts != frame.pts:
                self.timestamps_fixed += 1
                if self.timestamps_fixed == 1:
                    self.note(
                        f"video timestamps out of order or missing (from frame {self.frames_decoded - len(held) - 1}): "
                        "best-effort timestamps used, every frame kept"
                    )
            frame.pts = ts
            last[0] = ts
            yield frame

    def items(self):
        """Yield ``("video", frame)`` / ``("packet", packet)`` in demux order.

        A decoding error ends the stream with :class:`CorruptVideoError`
        after every frame before the damage has been yielded; a stream that
        decodes no frame at all raises :class:`EmptyVideoError`.
        """
        streams = [self.video] + self.others
        held: deque = deque()  # decoded frames not yet given out, with their timestamps
        known: list = []  # the held frames' timestamps, sorted
        last: list = [None]  # the last timestamp given out
        tb, rate = self.info.time_base, self.info.rate
        step = max(1, round(1 / (rate * tb))) if rate and tb else 1
        damage = None
        skipped: list = []  # (frames before the first damaged packet, its error), then one None per packet

        def take(frame):
            self.frames_decoded += 1
            if self.interlaced is None:
                self.interlaced = bool(frame.interlaced_frame)
            ts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
            held.append((frame, ts))
            if ts is not None:
                bisect.insort(known, ts)

        try:
            for packet in self.container.demux(streams):
                if packet.stream.index == self.video.index:
                    try:
                        frames = packet.decode()
                    except av.error.FFmpegError as e:
                        # a damaged packet is skipped, as ffmpeg does: the decoder
                        # goes on from the next one (the stream ends with an error)
                        if not skipped:
                            skipped.append((self.frames_decoded, e))
                        skipped.append(None)
                        continue
                    for frame in frames:
                        take(frame)
                        for f in self._retime(held, known, last, step, flush=False):
                            yield "video", f
                elif packet.dts is not None:
                    yield "packet", packet
        except av.error.FFmpegError as e:
            damage = e
            try:  # the frames the decoder still holds (B-frame and threading delay)
                for frame in self.video.codec_context.decode(None):
                    take(frame)
            except av.error.FFmpegError:
                pass
        # the frames before the damage (or the end) are given out before the error
        for f in self._retime(held, known, last, step, flush=True):
            yield "video", f
        if damage is not None:
            raise CorruptVideoError(
                f"damaged after {self.frames_decoded} frames ({damage.strerror or damage}); "
                "the frames before were processed",
                self.label,
            )
        truncated = self.info.frames and self.frames_decoded < self.info.frames and self.src != "-"
        if skipped and not (truncated and self.frames_decoded):
            n, e = skipped[0]
            raise CorruptVideoError(
                f"damaged: {len(skipped) - 1} video packet(s) could not be decoded and were skipped (the first "
                f"after {n} frames: {e.strerror or e}); the other {self.frames_decoded} frames were processed",
                self.label,
            )
        if self.frames_decoded == 0:
            raise EmptyVideoError("the video stream holds no frames", self.label)
        if truncated:
            also = f" ({len(skipped) - 1} damaged packet(s) skipped)" if skipped else ""
            raise CorruptVideoError(
                f"truncated: {self.frames_decoded} of {self.info.frames} frames decoded{also}; "
                "the frames before were processed",
                self.label,
            )

    def frames(self):
        """Yield only the decoded video frames (``items`` without the packets)."""
        for kind, obj in self.items():
            if kind == "video":
                yield obj

    def close(self):
        self.container.close()


def check_encoder(codec: str, format: str | None = None) -> None:
    """Raise :class:`CodecError` for an unknown encoder or output format name."""
    try:
        av.codec.Codec(codec, "w")
    except (av.error.FFmpegError, ValueError, av.codec.codec.UnknownCodecError):
        raise CodecError(f"unknown encoder {codec!r} (e.g. libx264, libx265, mpeg4, libvpx-vp9)") from None
    if format is not None and format not in STREAM_FORMATS:
        raise CodecError(f"unknown output format {format!r} (choose from {', '.join(sorted(STREAM_FORMATS))})")


class Writer:
    """Encode video frames (input timestamps kept) and remux other packets.

    ``dst`` is a path or ``-`` (stdout). Files are written under a temporary
    name in the same directory and renamed by :meth:`close` on success.
    """

    def __init__(
        self,
        dst: str | os.PathLike,
        info: VideoInfo,
        copy_streams=(),
        codec: str = "libx264",
        crf: int | None = None,
        preset: str | None = None,
        format: str | None = None,
        threads: int = 0,
        keep_partial: bool = False,
        rotation: float = 0.0,
        encoder_options: dict | None = None,
        interlaced: bool = False,
    ):
        self.dst = dst if dst == "-" else os.fspath(dst)
        self.label = "<stdout>" if self.dst == "-" else self.dst
        self.keep_partial = keep_partial
        check_encoder(codec, format)
        options = {}
        live = None if self.dst == "-" else output_target(self.dst, format)
        if self.dst == "-":
            fmt = STREAM_FORMATS[format or "mpegts"]
            target = sys.stdout.buffer
            self.tmp = None
        elif live is not None:  # a URL (udp, rtmp, ...) or a V4L2 device: written as it goes
            fmt, options = live
            target = self.dst
            self.tmp = None
        else:
            ext = Path(self.dst).suffix.lower()
            fmt = STREAM_FORMATS[format] if format else _EXT_FORMATS.get(ext)
            d = Path(self.dst).resolve().parent
            if not d.is_dir():
                raise InputFileError("output directory does not exist", d)
            self.tmp = str(d / f".{Path(self.dst).name}.partial-{os.getpid()}{ext}")
            target = self.tmp
        if fmt == "mp4" and (self.dst == "-" or keep_partial):
            # fragmented mp4: playable up to the last fragment, streamable to a pipe
            options["movflags"] = "frag_keyframe+empty_moov+default_base_moof"
        try:
            self.container = av.open(target, mode="w", format=fmt, options=options)
        except (av.error.FFmpegError, ValueError) as e:
            raise CodecError(f"cannot create output ({e})", self.label) from None
        rate = info.rate if info.rate else Fraction(30)
        try:
            self.video = self.container.add_stream(codec, rate=rate)
        except (av.error.FFmpegError, ValueError) as e:
            self._abort()
            raise CodecError(f"cannot use encoder {codec!r}: {e}", self.label) from None
        self.video.width, self.video.height = info.width, info.height
        self.video.time_base = info.time_base
        self.video.codec_context.time_base = info.time_base
        pix_fmts = [f.name for f in (self.video.codec.video_formats or [])]
        #: what was done about the input's format, one line each (printed once on stderr)
        self.notes: list[str] = []
        # the input's chroma and bit depth where the encoder takes them (odd sizes too)
        self.pix_fmt, why = choose_pix_fmt(codec, pix_fmts, info.pix_fmt, info.width, info.height)
        self.video.pix_fmt = self.pix_fmt
        if why:
            _note(self.notes, self.label, why)
        in_bits = _describe(info.pix_fmt)[1]
        if in_bits > 8:
            _note(self.notes, self.label, f"{in_bits}-bit input: frames processed at 8 bits per channel")
        if interlaced:
            fl = av.codec.context.Flags
            self.video.codec_context.flags |= int(fl.interlaced_dct | fl.interlaced_me)
            _note(self.notes, self.label, "interlaced input: frames processed as woven fields, written interlaced")
        self.video.thread_type = "AUTO"
        if threads:
            self.video.codec_context.thread_count = threads
        opts = {}
        if crf is not None:
            opts["crf"] = str(crf)
        if preset is not None:
            opts["preset"] = preset
        opts.update(encoder_options or {})
        self.video.options = opts
        self.stream_map = {}
        self.adts: set[int] = set()  # ADTS AAC streams whose config is still unknown
        self.strip: set[int] = set()  # AAC streams whose ADTS headers must go (not into mpegts)
        for s in copy_streams:
            if s.type == "audio" and not (s.codec_context and s.codec_context.sample_rate):
                # (a damaged input's stray stream: the muxer cannot write its header)
                print(f"pyengine: warning: cannot copy audio stream {s.index}: sample rate unknown", file=sys.stderr)
                continue
            try:
                self.stream_map[s.index] = self.container.add_stream_from_template(s)
            except (av.error.FFmpegError, ValueError) as e:
                print(f"pyengine: warning: cannot copy {s.type} stream {s.index} into {fmt}: {e}", file=sys.stderr)
                continue
            if s.codec_context.name == "aac" and fmt != "mpegts":
                self.strip.add(s.index)
                if not s.codec_context.extradata:
                    self.adts.add(s.index)
        # packets held back until every ADTS stream's config is known (the
        # container header needs it)
        self._held: list | None = [] if self.adts else None
        if rotation:
            self.video.set_display_rotation(rotation)
        self.frames_written = 0
        self.packets_dropped = 0  # copied packets the muxer refused
        self._closed = False

    def write(self, frame: av.VideoFrame) -> None:
        """Encode one frame; its ``pts``/``time_base`` must be set."""
        try:
            for p in self.video.encode(frame):
                self._mux(p)
        except av.error.FFmpegError as e:
            raise VideoError(f"encoding failed at frame {self.frames_written}: {e}", self.label) from None
        self.frames_written += 1

    def _mux(self, packet) -> None:
        if self._held is None:
            self._mux_one(packet)
            return
        self._held.append(packet)
        if not self.adts or len(self._held) > 1000:
            held, self._held = self._held, None
            for p in held:
                self._mux_one(p)

    def _mux_one(self, packet) -> None:
        try:
            self.container.mux(packet)
        except av.error.ArgumentError:  # EINVAL
            # a copied packet the muxer refuses (a damaged input's timestamps
            # going backwards): dropped, the video goes on
            if packet.stream.index == self.video.index:
                raise
            self.packets_dropped += 1
            _note(self.notes, self.label, f"{packet.stream.type} packets with damaged timestamps dropped")

    def write_packet(self, packet: av.Packet) -> None:
        idx = packet.stream.index
        out = self.stream_map.get(idx)
        if out is None:
            return
        if self._held is not None and idx in self.adts:
            # ADTS AAC into mp4/matroska: the config (AudioSpecificConfig) from
            # the first frame header goes into the stream's extradata, as
            # ffmpeg's aac_adtstoasc does
            asc = _adts_config(bytes(packet))
            if asc is not None:
                out.codec_context.extradata = asc
                self.adts.discard(idx)
        try:
            self._mux(_strip_adts(packet, out) if idx in self.strip else _restream(packet, out))
        except av.error.FFmpegError as e:
            raise VideoError(f"remuxing {packet.stream.type} failed: {e}", self.label) from None

    def _abort(self):
        try:
            self.container.close()
        except Exception:  # noqa: BLE001 - closing a broken container must not mask the real error
            pass
        if self.tmp and os.path.exists(self.tmp):
            os.unlink(self.tmp)

    def close(self, ok: bool = True) -> None:
        """Finish the file. ``ok=False`` removes it (or, with ``keep_partial``,
        keeps a valid file up to the last frame written)."""
        if self._closed:
            return
        self._closed = True
        if not ok and not self.keep_partial:
            self._abort()
            return
        try:
            for p in self.video.encode():
                self._mux(p)
            if self._held is not None:
                held, self._held = self._held, None
                for p in held:
                    self._mux_one(p)
            self.container.close()
        except av.error.FFmpegError as e:
            self._abort()
            raise VideoError(f"finishing the output failed: {e}", self.label) from None
        if self.tmp:
            if self.frames_written == 0 and not ok:
                os.unlink(self.tmp)
                return
            os.replace(self.tmp, self.dst)


def _adts_config(data: bytes) -> bytes | None:
    """The 2-byte AudioSpecificConfig of an ADTS frame header (None if not ADTS)."""
    if len(data) < 7 or data[0] != 0xFF or (data[1] & 0xF0) != 0xF0:
        return None
    profile = (data[2] >> 6) & 3
    freq = (data[2] >> 2) & 15
    chans = ((data[2] & 1) << 2) | (data[3] >> 6)
    return bytes([((profile + 1) << 3) | (freq >> 1), ((freq & 1) << 7) | (chans << 3)])


def _restream(packet: av.Packet, out) -> av.Packet:
    packet.stream = out
    return packet


def _strip_adts(packet: av.Packet, out) -> av.Packet:
    """An AAC packet without its ADTS header (raw AAC passes unchanged)."""
    data = bytes(packet)
    if len(data) < 7 or data[0] != 0xFF or (data[1] & 0xF0) != 0xF0:
        return _restream(packet, out)
    q = av.Packet(data[7 if data[1] & 1 else 9 :])
    q.pts, q.dts, q.time_base, q.duration = packet.pts, packet.dts, packet.time_base, packet.duration
    q.stream = out
    return q


def frame_to_rgb(frame: av.VideoFrame) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a decoded frame."""
    return frame.to_ndarray(format="rgb24")


def frame_to_rgba(frame: av.VideoFrame) -> np.ndarray:
    """(H, W, 4) uint8 RGBA (opaque), C-contiguous and writable, of a decoded
    frame: the layout the compositor draws into in place.

    The frame is converted once (swscale, which runs without the GIL) into a
    new RGBA frame, and the array is a view of that frame's plane, not a copy.
    A copy is made only where a view cannot serve: the plane's rows are padded
    (``line_size`` > 4 W, e.g. 854 pixels wide: FFmpeg aligns rows, and the
    compositor needs C-contiguous rows), or ``frame`` is already RGBA (no
    conversion happens, and its buffer is the decoder's or the caller's).
    """
    rgba = frame.reformat(format="rgba")
    view = rgba.to_ndarray()  # the plane itself (PyAV's view without padding)
    if rgba is frame or not view.flags.c_contiguous:
        return np.array(view, order="C", copy=True)
    return view


def rgba_to_frame(rgba: np.ndarray, like: av.VideoFrame) -> av.VideoFrame:
    """A frame of the (H, W, 4) RGBA array carrying ``like``'s timestamps.

    The frame wraps the array's memory (no copy; the frame keeps the array
    alive), so the array must not be written to while the frame is in use:
    the pipeline hands it to the encoder (which converts it to the codec's
    pixel format) and drops its own reference. Its other properties are a new
    frame's (as ``av.VideoFrame.from_ndarray``'s): ``like``'s picture type,
    colour tags and side data are not carried, so the encoder makes the same
    choices (frame types, RGB -> YUV matrix) as for any RGBA frame.
    """
    if rgba.strides[1:] != (4, 1):  # rows not packed: cannot be wrapped
        rgba = np.ascontiguousarray(rgba)
    out = av.VideoFrame.from_numpy_buffer(rgba, format="rgba")
    out.pts = like.pts
    out.time_base = like.time_base
    return out


def rgb_to_frame(rgb: np.ndarray, like: av.VideoFrame) -> av.VideoFrame:
    """A new frame from ``rgb`` carrying ``like``'s timestamps."""
    out = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb[..., :3]), format="rgb24")
    out.pts = like.pts
    out.time_base = like.time_base
    return out
