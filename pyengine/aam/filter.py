"""The One Euro filter (Casiez, Roussel & Vogel, CHI 2012) on groups of parameters.

A first-order low-pass filter whose cutoff rises with the signal's speed:
still signals are smoothed hard (little jitter), fast ones barely (little
lag). Per sample, with ``Te`` the sampling period and
``α(fc) = 1 / (1 + τ/Te)``, ``τ = 1 / (2π fc)`` (the paper's Eq. 1–2, 4–5):

* ``dx = (x − x̂_prev) / Te``, smoothed at the fixed cutoff ``d_cutoff``:
  ``d̂x = α(d_cutoff) dx + (1 − α(d_cutoff)) d̂x_prev``;
* ``fc = min_cutoff + β |d̂x|``;
* ``x̂ = α(fc) x + (1 − α(fc)) x̂_prev``.

The paper filters each coordinate on its own. Here the state is a vector
split into **groups** (the tracker: the 4 similarity parameters and the
shape parameters of an orthonormal basis, DESIGN §10), and ``|d̂x|`` is the
Euclidean norm of the group's smoothed velocity divided by ``scale`` (the
face size), so one group shares one cutoff: the filtered vector is a linear
combination of the inputs, hence a valid model instance, and a rotation of
the basis does not change the filter. With one group of size one it is the
paper's filter exactly (``tests/test_filter.py`` checks that against the
paper's equations written out).
"""

from __future__ import annotations

import math

import numpy as np


def alpha(cutoff: float, period: float) -> float:
    """The smoothing factor of a first-order low-pass at ``cutoff`` Hz sampled every ``period`` s."""
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / period)


def cutoff_for_alpha(a: float, period: float) -> float:
    """The cutoff (Hz) whose :func:`alpha` is ``a`` (0 < a < 1)."""
    return a / ((1.0 - a) * 2.0 * math.pi * period)


class OneEuroFilter:
    """One Euro filter of a vector whose entries form ``groups``.

    ``groups``: a list of index arrays (or slices) covering the vector; each
    group gets its own adaptive cutoff from the norm of its velocity.
    ``min_cutoff`` (Hz) sets the smoothing at rest, ``beta`` (per unit of
    speed, speed in ``scale`` units per second; one value, or one per group) how fast the cutoff rises,
    ``d_cutoff`` (Hz) the velocity's own smoothing, ``rate`` the sampling
    rate (Hz). :meth:`reset` forgets the past (the next sample passes
    through unchanged).
    """

    def __init__(self, groups, min_cutoff: float = 1.0, beta=0.0, d_cutoff: float = 1.0,
                 rate: float = 30.0):  # fmt: skip
        self.groups = [np.arange(g.start, g.stop) if isinstance(g, slice) else np.asarray(g, dtype=np.intp)
                       for g in groups]  # fmt: skip
        # a group of consecutive indices is read and written as a slice (a view: no fancy-index copies)
        self._index = [slice(int(g[0]), int(g[-1]) + 1) if len(g) and np.array_equal(g, np.arange(g[0], g[-1] + 1))
                       else g for g in self.groups]  # fmt: skip
        betas = np.broadcast_to(np.asarray(beta, dtype=np.float64), (len(self.groups),))
        if min_cutoff <= 0 or d_cutoff <= 0 or rate <= 0 or np.any(betas < 0):
            raise ValueError("min_cutoff, d_cutoff and rate must be > 0 and beta >= 0")
        self.min_cutoff = float(min_cutoff)
        self.beta = [float(b) for b in betas]
        self.d_cutoff = float(d_cutoff)
        self.period = 1.0 / float(rate)
        self._a_d = alpha(self.d_cutoff, self.period)
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None  # last filtered value
        self.dx: np.ndarray | None = None  # last smoothed velocity
        self.last_alpha: np.ndarray | None = None  # per group, the α of the last sample

    def __call__(self, x: np.ndarray, scale: float = 1.0) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.x is None:
            self.x = x.copy()
            self.dx = np.zeros_like(x)
            self.last_alpha = np.ones(len(self.groups))
            return self.x.copy()
        raw_dx = (x - self.x) / self.period
        self.dx = self._a_d * raw_dx + (1.0 - self._a_d) * self.dx
        out = self.x.copy()
        s = max(float(scale), 1e-12)
        for gi, g in enumerate(self._index):
            v = self.dx[g]
            speed = math.sqrt(float(np.dot(v, v))) / s  # (np.linalg.norm's own formula for a vector)
            a = alpha(self.min_cutoff + self.beta[gi] * speed, self.period)
            out[g] = a * x[g] + (1.0 - a) * self.x[g]
            self.last_alpha[gi] = a
        self.x = out
        return out.copy()
