"""The robot-free demonstrator per task: its success, and valid demonstrations per 10 minutes
(the paper's Table I measure).

For each task and seed, one physical demonstration (:class:`services.capture.task.TaskDemo`:
the scripted human's grippers acting in the demonstrator's world), run in lockstep (as fast
as the CPU allows, no bus: the physics is the one a ``source:task`` capture runs in real
time). Per task:

- ``demo_success``: fraction of seeds whose final state satisfies the task's predicate;
- ``valid_per_10min``: successful demonstrations per 600 s of demonstrator time, the
  demonstrations' own durations summed (a scripted demonstrator resets its scene at
  once: no reset time is counted);
- ``demo_s``: one demonstration's duration [s]; ``wall_s``: lockstep cost per demonstration;
  ``failed``: the failing seeds.

Print the load with the figures: the machine is shared.

    .venv/bin/python -m benchmarks.task_demos [--seeds 50] [--tasks pick_place deliver]

Last line: one JSON object, per task ``demo_success`` and ``valid_per_10min`` (and the rest).
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported


def measure(task: str, seeds: int) -> dict:
    """Run ``seeds`` demonstrations (seeds 0 … seeds-1) of ``task`` in lockstep."""
    from services.capture.task import TaskConfig, TaskDemo

    k = TaskConfig(task=task).layout_size
    ok, demo_s, failed = 0, 0.0, []
    t0 = time.perf_counter()
    for seed in range(seeds):
        demo = TaskDemo(task, seed, k)
        if demo.run():
            ok += 1
        else:
            failed.append(seed)
        demo_s += demo.duration_s
    wall = time.perf_counter() - t0
    return {
        "demo_success": ok / seeds,
        "valid_per_10min": round(600.0 * ok / demo_s, 2),
        "demo_s": round(demo_s / seeds, 2),
        "wall_s": round(wall / seeds, 2),
        "n": seeds,
        "failed": failed,
    }


def per_task(
    ap: argparse.ArgumentParser, measure_task, line, tasks: list[str] | None = None
) -> None:
    """The task benchmarks' main: ``--tasks`` added to ``ap`` (default ``tasks``, None:
    every task); per task, ``measure_task(task, args)`` gives its figures (a dict) and
    ``line(task, figures, args)`` the line printed; then one JSON line, the figures by task
    and the load average."""
    from world.tasks import available_tasks

    ap.add_argument("--tasks", nargs="+", default=tasks or list(available_tasks()))
    a = ap.parse_args()
    out = {}
    for task in a.tasks:
        out[task] = r = measure_task(task, a)
        print(line(task, r, a), flush=True)
    out["loadavg"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description="task demonstrator success")
    ap.add_argument("--seeds", type=int, default=50, help="seeds per task (0 … N-1)")
    per_task(
        ap,
        lambda task, a: measure(task, a.seeds),
        lambda task, r, a: (
            f"{task:12s} success {r['demo_success']:.0%} ({a.seeds} seeds), "
            f"{r['valid_per_10min']:.1f} valid per 10 min, {r['demo_s']:.1f} s per "
            f"demonstration, lockstep {r['wall_s']:.2f} s each, failed seeds {r['failed']}"
        ),
    )


if __name__ == "__main__":
    main()
