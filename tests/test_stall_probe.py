"""The stall probe that benchmarks/record_replay.py uses to tell the machine's stalls from the
code's."""

from __future__ import annotations

import time

import numpy as np

from benchmarks.stall_probe import StallProbe


def test_overlap_finds_windows_that_met_a_stall():
    probe = StallProbe()
    ms = 1_000_000
    probe.stalls = np.array(
        [[10 * ms, 16 * ms], [11 * ms, 12 * ms], [40 * ms, 42 * ms]], dtype=np.int64
    )
    start = np.array([0, 15 * ms, 17 * ms, 30 * ms, 41 * ms, 50 * ms])
    end = np.array([9 * ms, 15 * ms + 1, 20 * ms, 39 * ms, 41 * ms, 60 * ms])
    # 0-9 no; 15 inside the long stall; 17-20 after it (beyond the 0.5 ms slack); 30-39 no;
    # 41 inside the third; 50-60 no.
    assert probe.overlaps(start, end).tolist() == [False, True, False, False, True, False]
    assert probe.overlaps(np.array([16 * ms + 400_000]), np.array([17 * ms])).tolist() == [
        True
    ]  # slack
    assert StallProbe().overlaps(start, end).tolist() == [False] * 6


def test_probe_runs_on_every_cpu_and_reports_wall_clock_stalls():
    t0 = time.time_ns()
    with StallProbe(threshold_ms=0.05) as probe:  # a threshold every wake-up beats now and then
        time.sleep(1.0)
    assert probe.stalls.ndim == 2 and probe.stalls.shape[1] == 2
    assert len(probe.stalls) > 0
    assert np.all(probe.stalls[:, 1] > probe.stalls[:, 0])
    assert np.all(probe.stalls[:, 0] > t0) and np.all(probe.stalls[:, 1] < time.time_ns())
    assert probe.summary()["stalls"] == len(probe.stalls)
