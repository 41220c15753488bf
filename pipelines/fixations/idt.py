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

from gazeserve.pipelines.fixations.base import DetectorParams, FixationEvent, RunningFixation, StreamingDetector
from pydantic import Field

__all__ = ["IDTDetector", "IDTParams"]


class IDTParams(DetectorParams):
    """I-DT settings: ``threshold`` in space units (salvucci) or degrees (angular)."""

    threshold: float = Field(default=0.75, gt=0, description="largest dispersion of a fixation")


class IDTDetector(StreamingDetector):
    """Streaming I-DT (see module docstring)."""

    method = "idt"
    params: IDTParams

    def __init__(self, params: IDTParams | None = None, space: str = "visual_deg") -> None:
        super().__init__(params or IDTParams(), space)
        self._thr = self.params.threshold
        self._cur: RunningFixation | None = None
        self._in_gap = False

    def _ingest(
        self, t: float, x: float, y: float, valid: bool, conf: float, px: float | None, py: float | None
    ) -> list[FixationEvent]:
        out: list[FixationEvent] = []
        i = self._i
        self._i += 1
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
        self._end(self._cur, out)
        self._cur = None
        return out
