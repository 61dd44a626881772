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
