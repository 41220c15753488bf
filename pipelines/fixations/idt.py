"""I-DT: dispersion-threshold fixation detection, streaming (Salvucci & Goldberg; Pupil's angular form).

A window of consecutive valid samples is a fixation while its dispersion stays at or below
``threshold`` and it lasts at least ``min_duration_ms``. Dispersion is either Salvucci's
``(max x − min x) + (max y − min y)`` in the detection space's units (``dispersion="salvucci"``) or
the largest angle between gaze directions in degrees, as Pupil Capture computes it
(``dispersion="angular"``; positions become directions through ``geometry``).

Streaming: each sample is tested against the current window in O(1) amortised work (monotonic
deques of the extremes). While the window is shorter than the minimum, a sample that would break the
threshold slides it (oldest samples dropped, as in Salvucci's moving window); once it is a fixation,
such a sample closes it and starts the next window. No lag: a fixation closes on the first sample
that leaves it. Missing samples follow the gap rule of :mod:`.quality`.
"""

from __future__ import annotations

import math

from gazeserve.pipelines.fixations.base import (
    Columns,
    DetectorParams,
    FixationEvent,
    RunningFixation,
    StreamingDetector,
)
from gazeserve.pipelines.fixations.velocity import StreamingSmoother, batch_smooth, window_samples
from pydantic import Field

__all__ = ["IDTDetector", "IDTParams"]


class IDTParams(DetectorParams):
    """I-DT settings: ``threshold`` in space units (salvucci) or degrees (angular)."""

    threshold: float = Field(default=0.6, gt=0, description="largest dispersion of a fixation")
    smoothing_ms: float = Field(
        default=15.0,
        ge=0,
        description="Savitzky–Golay smoothing of positions first (0: none; adds half a window of lag)",
    )


class IDTDetector(StreamingDetector):
    """Streaming I-DT (see module docstring)."""

    method = "idt"
    params: IDTParams

    def __init__(self, params: IDTParams | None = None, space: str = "visual_deg") -> None:
        super().__init__(params or IDTParams(), space)
        self._thr = self.params.threshold
        self._cur: RunningFixation | None = None
        self._in_gap = False
        self._smooth: StreamingSmoother | None = None
        self._ring: list[tuple[float, bool, float, float | None, float | None]] = []

    def _smoothing_window(self) -> int:
        if self.params.smoothing_ms <= 0.0:
            return 0
        return window_samples(self.params.smoothing_ms, 1.0 / (self.dt or 0.001))

    def _start(self) -> None:
        super()._start()
        n = self._smoothing_window()
        if n:
            self._smooth = StreamingSmoother(n, self.dt or 0.001)
            self._ring = [(0.0, False, 0.0, None, None)] * n

    def _ingest(
        self, t: float, x: float, y: float, valid: bool, conf: float, px: float | None, py: float | None
    ) -> list[FixationEvent]:
        i = self._i
        self._i += 1
        sm = self._smooth
        if sm is None:
            return self._segment(i, t, x, y, valid, conf, px, py)
        self._ring[i % sm.n] = (t, valid, conf, px, py)
        r = sm.push(t, x, y, valid)
        if r is None:
            return []
        j, xs, ys = r
        s = self._ring[j % sm.n]
        return self._segment(j, s[0], xs, ys, s[1], s[2], s[3], s[4])

    def _run_batch(self, cols: Columns) -> list[FixationEvent]:
        """Batch: positions smoothed at once (same numbers as streaming), then the same segmentation."""
        n = self._smoothing_window()
        if n:
            cols.x, cols.y = batch_smooth(cols.t, cols.x, cols.y, cols.valid, n, self.dt or 0.001)
        out = self._run_rows(self._segment, cols.rows())
        self._end(self._cur, out)
        self._cur = None
        return out

    def _segment(
        self, i: int, t: float, x: float, y: float, valid: bool, conf: float, px: float | None, py: float | None
    ) -> list[FixationEvent]:
        """One (smoothed) sample through the dispersion window."""
        out: list[FixationEvent] = []
        cur = self._cur
        if not valid:
            if cur is not None:
                if self._max_gap_s <= 0.0 or t - cur.end_t > self._max_gap_s:
                    self._end(cur, out)
                    self._cur = None
                    self._in_gap = False
                else:
                    self._in_gap = True
            return out
        if cur is not None and self._in_gap:
            self._in_gap = False
            if math.hypot(x - cur.cx, y - cur.cy) > self._bridge:
                self._end(cur, out)
                cur = self._cur = None
        if cur is None:
            cur = self._cur = self._new_running()
            cur.add(i, t, x, y, conf, px, py)
            self._after_add(cur, out)
            return out
        thr = self._thr
        if cur.disp.value_with(x, y) <= thr:
            cur.add(i, t, x, y, conf, px, py)
            self._after_add(cur, out)
            if cur.announced and self._too_long(cur):
                self._end(cur, out)
                self._cur = None
            return out
        if cur.announced:
            self._end(cur, out)
            cur = self._cur = self._new_running()
        else:
            while cur.n > 0 and cur.disp.value_with(x, y) > thr:
                cur.drop_oldest()
            if cur.n == 0:
                cur = self._cur = self._new_running()
        cur.add(i, t, x, y, conf, px, py)
        self._after_add(cur, out)
        return out

    def _finish(self) -> list[FixationEvent]:
        out: list[FixationEvent] = []
        sm = self._smooth
        if sm is not None:
            for j, xs, ys in sm.tail():
                s = self._ring[j % sm.n]
                out += self._segment(j, s[0], xs, ys, s[1], s[2], s[3], s[4])
        self._end(self._cur, out)
        self._cur = None
        return out
