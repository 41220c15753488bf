"""I-VT's adaptive (noise-based) threshold: head-worn 200 Hz noise, clean data untouched, real Neon data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gazeserve.pipelines.fixations.base import FixationEvent
from gazeserve.pipelines.fixations.batch import detect
from gazeserve.pipelines.fixations.ivt import IVTDetector, IVTParams

from gazeserve.recordings import read_gaze_recording, read_neon_fixations

RATE = 200.0
SIGMA_POS = 0.55  # ° per axis: at 200 Hz the 5-sample slope turns this into ~35 °/s of velocity noise


def noisy_trace(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """Six 500 ms fixations joined by 30 ms, 15° saccades, at 200 Hz with head-worn-like jitter."""
    rng = np.random.default_rng(seed)
    xs: list[float] = []
    fixes: list[tuple[int, int]] = []
    cx = 0.0
    for k in range(6):
        if k:
            nx = cx + (15.0 if k % 2 else -15.0)
            xs += [cx + (nx - cx) * j / 7 for j in range(1, 7)]
            cx = nx
        fixes.append((len(xs), len(xs) + 99))
        xs += [cx] * 100
    x = np.array(xs) + rng.normal(0, SIGMA_POS, len(xs))
    y = rng.normal(0, SIGMA_POS, len(xs))
    return np.arange(len(xs)) / RATE, x, y, fixes


def stream(det: IVTDetector, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> list[FixationEvent]:
    out: list[FixationEvent] = []
    for i in range(len(t)):
        out += det.update(float(t[i]), float(x[i]), float(y[i]))
    return out + det.flush()


def closed(evs: list[FixationEvent]) -> list[FixationEvent]:
    return [e for e in evs if e.kind == "close"]


def test_fixed_threshold_misses_noisy_fixations_adaptive_finds_them() -> None:
    t, x, y, fixes = noisy_trace()
    assert closed(stream(IVTDetector(IVTParams(adaptive=False)), t, x, y)) == []
    det = IVTDetector()
    fx = closed(stream(det, t, x, y))
    assert det.noise_sigma == pytest.approx(35.0, rel=0.25)
    assert det.scale > 3.0
    # the first 0.25 s run on the floor threshold, so the first fixation may be lost; all others are found
    assert len(fx) >= 5
    for a, b in fixes[1:]:
        f = next(f for f in fx if f.start_t * RATE <= b and f.end_t * RATE >= a)
        # edges blur by half the velocity window (2 samples); onsets may wait out the 20 ms PSO window
        assert a - 2 <= round(f.start_t * RATE) <= a + 6
        assert b - 4 <= round(f.end_t * RATE) <= b + 2


def test_adaptive_streaming_equals_batch() -> None:
    t, x, y, _ = noisy_trace(seed=2)
    x[300:310] = np.nan  # a dropout
    s = stream(IVTDetector(), t, x, y)
    b = IVTDetector().run_arrays(t, x, y)
    assert [(e.kind, e.id, e.start_t, e.end_t, e.n_samples) for e in s] == [
        (e.kind, e.id, e.start_t, e.end_t, e.n_samples) for e in b
    ]
    assert len(closed(s)) >= 4


def test_clean_data_keeps_the_floor_threshold() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(3000) / 1000.0
    x = np.where(t < 1.5, 0.0, 10.0) + rng.normal(0, 0.005, t.size)
    y = rng.normal(0, 0.005, t.size)
    det = IVTDetector()
    fx = closed(stream(det, t, x, y))
    assert det.noise_sigma is not None and det.scale == 1.0
    assert len(fx) == 2


def test_neon_default_ivt_matches_neons_fixations(shared_data: Path) -> None:
    folder = shared_data / "neon_demo_recording"
    neon = read_neon_fixations(folder)
    ours = detect(read_gaze_recording(folder))  # shipped defaults: I-VT
    matched = sum(
        any(min(f.end_s, e) > max(f.start_s, s) for f in ours) for s, e in zip(neon.start_s, neon.end_s, strict=True)
    )
    assert matched / len(neon) >= 0.85
    assert len(ours) <= 1.3 * len(neon)  # not by merging or shattering
