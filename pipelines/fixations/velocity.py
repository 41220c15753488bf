"""Gaze velocity by a Savitzky–Golay derivative, streaming (fixed lag) and batch (identical numbers).

The derivative of a least-squares polynomial (order 2) fitted over ``n`` samples centred on sample
``i`` gives the velocity at ``i``; the streaming estimator therefore reports sample ``i`` once sample
``i + (n-1)/2`` has arrived — a fixed lag of half a window. Velocity is the speed ``hypot(dx, dy)/dt``
in the units of the input per second (°/s for ``visual_deg``), where ``dt`` is the mean sample interval
inside the window. A window with a missing sample or a time gap (span above twice its nominal span)
gives NaN: no velocity is invented across a dropout.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["StreamingVelocity", "batch_velocity", "savgol_derivative_coeffs", "window_samples"]


def window_samples(window_ms: float, rate_hz: float, polyorder: int = 2) -> int:
    """An odd window length in samples covering ``window_ms`` at ``rate_hz`` (at least 3)."""
    n = round(window_ms * rate_hz / 1000.0)
    n = max(n, polyorder + 1, 3)
    return n if n % 2 == 1 else n + 1


def savgol_derivative_coeffs(n: int, polyorder: int = 2) -> np.ndarray:
    """First-derivative Savitzky–Golay coefficients (unit sample spacing), oldest sample first."""
    if n < 3 or n % 2 == 0:
        raise ValueError(f"window must be odd and >= 3 samples, got {n}")
    polyorder = min(polyorder, n - 1)
    h = (n - 1) // 2
    k = np.arange(-h, h + 1, dtype=np.float64)
    a = np.vander(k, polyorder + 1, increasing=True)  # columns 1, k, k^2, ...
    # Least-squares fit: coefficient of k^1 is row 1 of pinv(a).
    return np.linalg.pinv(a)[1].astype(np.float64)


class StreamingVelocity:
    """Ring buffer of the last ``n`` samples; ``push`` returns the velocity of the centre sample.

    Fixed work per sample (one dot product of length ``n``). ``push`` returns ``None`` until the
    window is full, then ``(index, v)`` for the sample ``(n-1)/2`` pushes ago (``index`` counts
    pushes from 0), with ``v`` NaN when the window holds a missing sample or a time gap.
    """

    def __init__(self, n: int, dt_nominal_s: float, polyorder: int = 2) -> None:
        self.n = n
        self.h = (n - 1) // 2
        self.coeffs = [float(c) for c in savgol_derivative_coeffs(n, polyorder)]
        self.max_span = 2.0 * (n - 1) * dt_nominal_s
        self._t = [0.0] * n
        self._x = [0.0] * n
        self._y = [0.0] * n
        self._ok = [False] * n
        self._pos = 0  # where the next sample goes
        self._count = 0

    def push(self, t: float, x: float, y: float, ok: bool) -> tuple[int, float] | None:
        n = self.n
        p = self._pos
        self._t[p] = t
        self._x[p] = x
        self._y[p] = y
        self._ok[p] = ok
        self._pos = p + 1 if p + 1 < n else 0
        self._count += 1
        if self._count < n:
            return None
        idx = self._count - 1 - self.h
        oldest = self._pos  # the ring's oldest slot is where the next write goes
        if not all(self._ok):
            return idx, math.nan
        span = t - self._t[oldest]
        if span <= 0.0 or span > self.max_span:
            return idx, math.nan
        c = self.coeffs
        xs, ys = self._x, self._y
        dx = 0.0
        dy = 0.0
        j = oldest
        for k in range(n):
            dx += c[k] * xs[j]
            dy += c[k] * ys[j]
            j = j + 1 if j + 1 < n else 0
        dt = span / (n - 1)
        return idx, math.hypot(dx, dy) / dt


def batch_velocity(
    t: np.ndarray, x: np.ndarray, y: np.ndarray, ok: np.ndarray, n: int, dt_nominal_s: float, polyorder: int = 2
) -> np.ndarray:
    """The same velocities as :class:`StreamingVelocity` for a whole recording at once (NaN at the edges)."""
    m = t.shape[0]
    v = np.full(m, np.nan)
    if m < n:
        return v
    h = (n - 1) // 2
    c = savgol_derivative_coeffs(n, polyorder)
    xs = np.where(ok, x, 0.0)
    ys = np.where(ok, y, 0.0)
    # correlate: sum_k c[k] * x[i - h + k]
    dx = np.correlate(xs, c, mode="valid")
    dy = np.correlate(ys, c, mode="valid")
    span = t[n - 1 :] - t[: m - n + 1]
    bad = np.convolve((~ok).astype(np.int64), np.ones(n, dtype=np.int64), mode="valid") > 0
    bad |= (span <= 0) | (span > 2.0 * (n - 1) * dt_nominal_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        vv = np.hypot(dx, dy) / (span / (n - 1))
    vv[bad] = np.nan
    v[h : m - h] = vv
    return v
