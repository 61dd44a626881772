"""Errors a user can act on.

Every error that reaches the command line is a :class:`PyengineError` (or a
subclass): the CLI prints its one-line message and exits with its
``exit_code``; it never shows a traceback for these.
"""

from __future__ import annotations

import os


class PyengineError(Exception):
    """Base class: a clear message for the user and a distinct exit code."""

    exit_code = 1

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        self.message = message
        super().__init__(f"{self.path}: {message}" if self.path else message)


class UsageError(PyengineError):
    """Bad arguments on the command line."""

    exit_code = 2


class InputFileError(PyengineError):
    """A file is missing or unreadable."""

    exit_code = 3


class LandmarkFileError(PyengineError):
    """A malformed .pts / .ljson file; the message names the file and line."""

    exit_code = 4

    def __init__(self, message: str, path=None, line: int | None = None):
        self.line = line
        where = f" (line {line})" if line is not None else ""
        super().__init__(message + where, path)


class TrainingError(PyengineError):
    """The training set cannot produce a model (too few images, bad markup)."""

    exit_code = 5


class ModelFileError(PyengineError):
    """A model file is truncated, tampered with, or of the wrong version."""

    exit_code = 6


# --- video input/output (io.py, pipeline.py) --------------------------------


class VideoError(PyengineError):
    """Base class of video input/output problems."""

    exit_code = 10


class NotAVideoError(VideoError):
    """The input cannot be opened as a media container."""

    exit_code = 11


class NoVideoStreamError(VideoError):
    """The container has no video stream."""

    exit_code = 12


class CorruptVideoError(VideoError):
    """The input is truncated or damaged; frames before the damage were processed."""

    exit_code = 13


class EmptyVideoError(VideoError):
    """The video stream holds no frames."""

    exit_code = 14


class UnsupportedVideoError(VideoError):
    """Frame size or format the encoder cannot take (above --max-pixels, or a size the codec refuses)."""

    exit_code = 15


class CodecError(VideoError):
    """Unknown or unusable codec / container format name."""

    exit_code = 16


class AvatarSpecError(PyengineError):
    """An avatar spec (``face=ogre,mouth=goblin,...``) names an unknown component or subject."""

    exit_code = 7


class ColourReferenceError(PyengineError):
    """A user-given colour reference (a mean+covariance JSON or a sample image) is unusable."""

    exit_code = 8


# --- OpenCL (opencl.py, fit.py) ----------------------------------------------


class OpenCLDeviceError(PyengineError):
    """``--device`` / ``PYENGINE_OPENCL`` names no available OpenCL device."""

    exit_code = 17


class KernelBuildError(PyengineError):
    """An OpenCL kernel failed to build; the message carries the compiler log."""

    exit_code = 18


class NoFaceError(PyengineError):
    """The face detector found no face where one was needed (``pyengine fit`` without ``--init``)."""

    exit_code = 19


# --- annotation (annotate.py) --------------------------------------------------


class MissingExtraError(PyengineError):
    """An optional extra (e.g. the landmark detector of ``pyengine[annotate]``) is not installed."""

    exit_code = 20


class AnnotateError(PyengineError):
    """A clip cannot be annotated automatically (no usable face in enough frames)."""

    exit_code = 21


# --- batches on Ray (batch.py) -------------------------------------------------


class BatchError(PyengineError):
    """A batch cannot run (Ray unreachable), or some of its jobs failed (the summary names them)."""

    exit_code = 22


class ManifestError(BatchError):
    """A malformed batch manifest; the message names the file and line."""

    exit_code = 23

    def __init__(self, message: str, path=None, line: int | None = None):
        self.line = line
        where = f" (line {line})" if line is not None else ""
        super().__init__(message + where, path)


class SheetError(PyengineError):
    """A contact sheet cannot be made from these inputs (no landmarks, too few frames)."""

    exit_code = 24
