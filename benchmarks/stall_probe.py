"""How often this machine fails to run a thread that is due: a stall probe per CPU.

One single-threaded process per CPU, pinned to it, wakes every millisecond on an
absolute deadline (SCHED_FIFO 99 when permitted, so no process of ours can delay it)
and logs every wake-up later than ``--threshold-ms`` as a stall: (start, end) on the wall
clock [ns], comparable with the recorder's ``log_time``. What it catches is the
machine's, not a program's: the vCPU not being run by the hypervisor (steal),
interrupts, or, without SCHED_FIFO, other processes on that CPU.

``python -m benchmarks.stall_probe --duration-s 30`` prints the stalls of a quiet
machine (the floor any timing figure here stands on) and ends with one JSON line;
:class:`StallProbe` runs the probes beside another benchmark.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.lifecycle import stop_on_signals
from common.realtime import Ticker

ROOT = Path(__file__).resolve().parents[1]
_PERIOD_S = 0.001


def probe(cpu: int, out: str, threshold_ms: float) -> None:
    """Run on ``cpu`` until SIGTERM; write stalls to ``out`` (.npy, int64 ns)."""
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    except OSError:
        pass  # normal priority: stalls then include other processes on this CPU
    stop = stop_on_signals()
    stalls: list[tuple[float, float]] = []  # (due, woke) on time.perf_counter() [s]
    wall_minus_perf_ns = time.time_ns() - time.perf_counter_ns()
    threshold_s = threshold_ms * 1e-3
    # Slept, never spun (a spin would hide the OS's late wake-ups); a loop further behind
    # than the threshold skips ahead: one stall, not a burst of catch-up wake-ups.
    ticker = Ticker(_PERIOD_S, max_lag_s=threshold_s, spin_s=0.0)
    while ticker.wait(stop):
        if ticker.woke - ticker.next > threshold_s:
            stalls.append((ticker.next, ticker.woke))
    wall_ns = (np.asarray(stalls, dtype=float).reshape(-1, 2) * 1e9).astype(np.int64)
    np.save(out, wall_ns + wall_minus_perf_ns)


class StallProbe:
    """Probes on every CPU for the life of a ``with`` block; ``stalls`` afterwards."""

    def __init__(self, threshold_ms: float = 1.5):
        self.threshold_ms = threshold_ms
        self.stalls = np.zeros((0, 2), dtype=np.int64)  # (start, end) wall clock [ns]
        self.rt = False
        self._dir = tempfile.mkdtemp(prefix="bifrost_stall_probe_")
        self._procs: list[tuple[subprocess.Popen, str]] = []  # (probe, its output file)

    def __enter__(self) -> StallProbe:
        for cpu in sorted(os.sched_getaffinity(0)):
            out = os.path.join(self._dir, f"cpu{cpu}.npy")
            self._procs.append(
                (
                    subprocess.Popen(
                        [
                            sys.executable,
                            "-m",
                            "benchmarks.stall_probe",
                            "--child-cpu",
                            str(cpu),
                            "--child-out",
                            out,
                            "--threshold-ms",
                            str(self.threshold_ms),
                        ],
                        cwd=ROOT,
                    ),
                    out,
                )
            )
        time.sleep(0.2)  # started and pinned before the measured work begins
        try:
            self.rt = os.sched_getscheduler(self._procs[0][0].pid) == os.SCHED_FIFO
        except OSError:
            self.rt = False
        return self

    def __exit__(self, *exc) -> None:
        for p, _ in self._procs:
            p.terminate()
        found = []
        for p, out in self._procs:
            p.wait(timeout=10)
            if os.path.exists(out):
                found.append(np.load(out))
        shutil.rmtree(self._dir, ignore_errors=True)
        if found:
            all_stalls = np.concatenate(found)
            self.stalls = all_stalls[np.argsort(all_stalls[:, 0])]

    def overlaps(
        self, start_ns: np.ndarray, end_ns: np.ndarray, slack_ns: int = 500_000
    ) -> np.ndarray:
        """For each window [start, end], whether a stall overlapped it (± ``slack_ns``)."""
        if len(self.stalls) == 0:
            return np.zeros(len(start_ns), dtype=bool)
        s, e = self.stalls[:, 0], self.stalls[:, 1]
        # Stalls sorted by start: the candidates start before the window's end.
        idx = np.searchsorted(s, np.asarray(end_ns) + slack_ns, side="right")
        longest_end = np.maximum.accumulate(e)
        hit = np.zeros(len(start_ns), dtype=bool)
        has = idx > 0
        hit[has] = longest_end[idx[has] - 1] >= np.asarray(start_ns)[has] - slack_ns
        return hit

    def summary(self) -> dict:
        ms = (self.stalls[:, 1] - self.stalls[:, 0]) * 1e-6 if len(self.stalls) else np.zeros(0)
        return {
            "stalls": int(len(ms)),
            "stalls_over_5ms": int((ms > 5).sum()),
            "stall_ms_max": round(float(ms.max()), 3) if len(ms) else 0.0,
            "rt": self.rt,
            "threshold_ms": self.threshold_ms,
        }


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--duration-s", type=float, default=30.0, help="how long to watch [s]")
    ap.add_argument(
        "--threshold-ms", type=float, default=1.5, help="a wake-up this late is a stall [ms]"
    )
    ap.add_argument("--child-cpu", type=int, default=-1, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_cpu >= 0:
        probe(args.child_cpu, args.child_out, args.threshold_ms)
        return
    with StallProbe(args.threshold_ms) as sp:
        time.sleep(args.duration_s)
    ms = (sp.stalls[:, 1] - sp.stalls[:, 0]) * 1e-6
    print(
        f"{len(ms)} stalls over {args.threshold_ms} ms in {args.duration_s:.0f} s on"
        f" {len(os.sched_getaffinity(0))} CPUs (SCHED_FIFO 99: {sp.rt}); longest"
        f" {ms.max() if len(ms) else 0:.2f} ms; {(ms > 5).sum()} over 5 ms",
        flush=True,
    )
    print(
        json.dumps(
            {
                "bench": "stall_probe",
                "duration_s": args.duration_s,
                **sp.summary(),
                "loadavg_1m": round(os.getloadavg()[0], 2),
            }
        ),
        flush=True,
    )


if __name__ == "__main__":
    main()
