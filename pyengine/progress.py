"""Progress bars for long runs (frames, fps, ETA, tracked %)."""

from __future__ import annotations

import sys
import time


class Progress:
    """A one-line progress bar on stderr (frames, fps, ETA, tracked %)."""

    def __init__(self, total: int, enabled: bool, label: str = ""):
        self.total = total
        self.enabled = enabled
        self.label = f"{label}: " if label else ""
        self.t0 = time.perf_counter()
        self.last = 0.0

    def update(self, done: int, tracked: int | None = None, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last < 0.25:
            return
        self.last = now
        el = max(now - self.t0, 1e-9)
        fps = done / el
        parts = [f"{done}" + (f"/{self.total}" if self.total else "") + " frames", f"{fps:6.1f} fps"]
        if self.total and fps > 0:
            parts.append(f"ETA {max(self.total - done, 0) / fps:5.1f} s")
        if tracked is not None and done:
            parts.append(f"tracked {100.0 * tracked / done:5.1f}%")
        bar = ""
        if self.total:
            n = int(30 * min(done / self.total, 1.0))
            bar = "[" + "#" * n + "." * (30 - n) + "] "
        sys.stderr.write("\r" + self.label + bar + "  ".join(parts) + "  ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
