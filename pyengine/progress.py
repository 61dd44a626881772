"""Progress of long runs: the one implementation every command uses.

:class:`Progress` draws a bar with `tqdm <https://tqdm.github.io>`_ (frames
or steps, rate, ETA, and a status such as the tracked share) when stderr is
a terminal; on a pipe or a log file it writes a plain line now and then
(every :data:`PLAIN_EVERY_S` seconds, and once at the end) instead of
carriage returns; with ``enabled=False`` (``--quiet``) it writes nothing.
:func:`say` prints a message line that does not break a bar being drawn.

tqdm because it is the well-kept standard for this (ETA, rate smoothing,
terminal width, nested writes) and light: one pure-Python wheel.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

PLAIN_EVERY_S = 10.0  # seconds between the plain (non-terminal) lines


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """A progress report on stderr for ``total`` units (0 or None: unknown).

    :meth:`update` sets the absolute count (with an optional tracked count,
    shown as a share); :meth:`step` advances by ``n`` with a status text.
    Use as a context manager or call :meth:`close`.
    """

    def __init__(self, total: int | None, enabled: bool = True, label: str = "", unit: str = "frames", stream=None):
        self.total = int(total) if total else None
        self.enabled = bool(enabled)
        self.label = label
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        self.done = 0
        self.status = ""
        self.t0 = time.perf_counter()
        self._last_plain = self.t0
        self._printed = None  # the (count, status) of the last plain line
        self._bar = None
        self.plain = self.enabled and not _isatty(self.stream)
        if self.enabled and not self.plain:
            self._bar = tqdm(
                total=self.total, desc=label or None, unit=f" {unit}", file=self.stream, dynamic_ncols=True,
                mininterval=0.25, leave=True,
            )  # fmt: skip

    # ---- counting
    def set_total(self, total: int | None) -> None:
        """The total, once known or when it grows (a batch learns its frames job by job)."""
        total = int(total) if total else None
        if total != self.total:
            self.total = total
            if self._bar is not None:
                self._bar.total = total
    def update(self, done: int, tracked: int | None = None, force: bool = False, status: str | None = None) -> None:
        """Set the count to ``done`` (``tracked`` of them tracked)."""
        if tracked is not None and done:
            status = f"tracked {100.0 * tracked / done:5.1f}%" + (f", {status}" if status else "")
        self._set(int(done), status, force)

    def step(self, status: str = "", n: int = 1) -> None:
        """Advance by ``n`` with a status text (e.g. what training does now)."""
        self._set(self.done + int(n), status, False)

    def _set(self, done: int, status: str | None, force: bool) -> None:
        if not self.enabled:
            self.done = done
            return
        if status is not None:
            self.status = status
        if self._bar is not None:
            if status is not None:
                self._bar.set_postfix_str(status, refresh=False)
            self._bar.update(done - self.done)
            if force:
                self._bar.refresh()
        else:
            now = time.perf_counter()
            if force or now - self._last_plain >= PLAIN_EVERY_S:
                self._last_plain = now
                self._line(done)
        self.done = done

    # ---- plain lines
    def _line(self, done: int) -> None:
        if self._printed == (done, self.status):
            return  # the same line again (a forced update, then close)
        self._printed = (done, self.status)
        el = max(time.perf_counter() - self.t0, 1e-9)
        rate = done / el
        parts = [f"{done}" + (f"/{self.total}" if self.total else "") + f" {self.unit}", f"{rate:.1f} {self.unit}/s"]
        if self.total and rate > 0 and done < self.total:
            parts.append(f"ETA {(self.total - done) / rate:.0f} s")
        if self.status:
            parts.append(self.status)
        self.stream.write((f"{self.label}: " if self.label else "") + ", ".join(parts) + "\n")
        self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.plain:
            self._line(self.done)
            self.plain = False  # once

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def say(enabled: bool, msg: str) -> None:
    """One message line on stderr (``enabled`` False: nothing), above any bar being drawn."""
    if enabled:
        tqdm.write(msg, file=sys.stderr)
