"""Does a trained policy see where things are? Its chunk ends against the demonstrations'.

For each seed (held out by default), at ``--at-s`` into the seed's demonstration in the
demonstrator's world (:class:`services.capture.task.TaskDemo`): the wrist images its
cameras render there (JPEG round trip, as the cameras send them) and the q_low history of
the demonstration as the bridge retargets it (the training data's), one prediction,
decoded against the demonstration's keypoints at that time (:class:`benchmarks.task_eval
.DemonstrationOracle`). Compared at the chunk's last step: the ``--side`` TCP's predicted
position against the demonstration's.

Per axis (world x, y, z): the spread of the true positions over the seeds, and the slope
of a least-squares line of predicted on true. A policy that reads the object's place from
the images has slope ~1; one that predicts the demonstrations' mean reach whatever it
sees has slope ~0, and its error is then the spread: closed-loop trials of such a policy
end "out of reach" on every seed whose object is not near the mean.

What moves the prediction: each seed is predicted again with the next seed's wrist images
(its own q_low history), and with the next seed's q_low history (its own images). The
medians of how far the chunk end moves, ``image_effect_mm`` and ``q_low_effect_mm``,
against ``true_diff_mm``, how far apart the two seeds' true chunk ends are: a policy that
looks moves by about ``true_diff_mm`` when its images change.

    .venv/bin/python -m benchmarks.policy_grounding --checkpoint runs/p1/last.pt
        [--task pick_place] [--seeds 10] [--first-seed 100] [--at-s 1.0] [--side right]

Last line: JSON with ``slope`` and ``spread_mm`` per axis, ``median_err_mm``,
``image_effect_mm``, ``q_low_effect_mm``, ``true_diff_mm`` and ``n``.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported

import numpy as np  # noqa: E402


@dataclass
class Sample:
    """One seed at ``at_s``: what the policy is given (``images`` (2, 3, S, S) uint8,
    ``q_low`` (T, 15) [rad]), the query-time keypoint poses its chunk decodes against
    (``query`` (K, 4, 4), world frame), and the true ``side`` TCP position at the chunk's
    last step [m]."""

    images: np.ndarray
    q_low: np.ndarray
    query: np.ndarray
    true: np.ndarray


def observe(policy, task: str, seed: int, at_s: float, side: str) -> Sample:
    """The policy's inputs ``at_s`` into the seed's demonstration (module docstring)."""
    import mujoco

    from benchmarks.task_eval import JPEG_QUALITY, DemonstrationOracle
    from benchmarks.task_replay import demonstrate
    from common.g1 import LOWER_BODY_INDICES, Keypoint, layout
    from common.wrist_camera import jpeg_frame
    from services.capture.task import TaskDemo
    from services.policy.dataset import decode_image
    from world.camera import WristCamera
    from world.fisheye import FisheyeLens

    pcfg = policy.cfg
    oracle = DemonstrationOracle(demonstrate(task, seed))
    world = TaskDemo(task, seed, pcfg.num_keypoints, pcfg.image_size)
    world.step_to(at_s)
    mujoco.mj_kinematics(world.model, world.data)
    mujoco.mj_camlight(world.model, world.data)
    camera = WristCamera(world.model, FisheyeLens(size_px=pcfg.image_size))
    size = pcfg.image_size
    try:
        images = []
        for s in ("left", "right"):  # as the service decodes the cameras' JPEG frames
            frame = jpeg_frame(camera.render(world.data, s), s, 0, JPEG_QUALITY)
            images.append(decode_image(frame, size))
    finally:
        camera.close()
    dt = pcfg.step_dt_s
    history = [max(at_s - k * dt, 0.0) for k in range(pcfg.q_low_history - 1, -1, -1)]
    q_low = np.stack([oracle.track.q_at(t)[7:][list(LOWER_BODY_INDICES)] for t in history])
    k = layout(pcfg.num_keypoints).index(Keypoint(f"{side}_tcp"))
    return Sample(
        images=np.ascontiguousarray(np.stack(images).transpose(0, 3, 1, 2)),
        q_low=q_low,
        query=oracle.keypoints_at(at_s),
        true=oracle.keypoints_at(at_s + pcfg.horizon * dt)[k, :3, 3],
    )


def chunk_end(
    policy, images: np.ndarray, q_low: np.ndarray, query: np.ndarray, side: str
) -> np.ndarray:
    """The ``side`` TCP's world position [m] at the last step of the chunk the policy
    predicts from ``images`` and ``q_low``, decoded against ``query``."""
    import torch

    from common.g1 import Keypoint, layout
    from services.policy.action import decode_chunk, in_pelvis_frame

    actions = (
        policy.sample(
            torch.from_numpy(images)[None],
            torch.from_numpy(q_low).float()[None],
            generator=torch.Generator().manual_seed(0),
        )[0]
        .double()
        .numpy()
    )
    pelvis = query[0]
    targets, _ = decode_chunk(
        in_pelvis_frame(query, pelvis), actions, pelvis[:3, :3], policy.cfg.action_frame
    )
    k = layout(policy.cfg.num_keypoints).index(Keypoint(f"{side}_tcp"))
    return (pelvis @ targets[-1, k])[:3, 3]


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="policy checkpoint (last.pt, best.pt)")
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--seeds", type=int, default=10, help="seeds compared")
    ap.add_argument("--first-seed", type=int, default=100, help="seeds first … first + N - 1")
    ap.add_argument("--at-s", type=float, default=1.0, help="time into the demonstration [s]")
    ap.add_argument("--side", default="right", choices=("left", "right"), help="which TCP")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    a = ap.parse_args()
    if a.seeds < 3:
        raise SystemExit("policy_grounding: a slope needs 3 seeds or more")
    import torch

    from services.policy.train import load_policy

    torch.set_num_threads(a.threads)
    policy = load_policy(a.checkpoint, "cpu")
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    samples = [observe(policy, a.task, seed, a.at_s, a.side) for seed in seeds]
    pred, image_effect, q_low_effect, true_diff = [], [], [], []
    for i, (seed, s) in enumerate(zip(seeds, samples, strict=True)):
        j = (i + 1) % len(samples)  # the next seed, the last one's being the first
        other = samples[j]
        p = chunk_end(policy, s.images, s.q_low, s.query, a.side)
        with_images = chunk_end(policy, other.images, s.q_low, s.query, a.side)
        with_q_low = chunk_end(policy, s.images, other.q_low, s.query, a.side)
        pred.append(p)
        image_effect.append(np.linalg.norm(with_images - p))
        q_low_effect.append(np.linalg.norm(with_q_low - p))
        true_diff.append(np.linalg.norm(other.true - s.true))
        err_mm = 1e3 * float(np.linalg.norm(p - s.true))
        print(
            f"seed {seed}: true {np.round(s.true, 3)} predicted {np.round(p, 3)} ({err_mm:.0f} mm);"
            f" with seed {seeds[j]}'s images it moves"
            f" {1e3 * image_effect[-1]:.0f} mm, with its q_low {1e3 * q_low_effect[-1]:.0f} mm"
            f" (their true chunk ends are {1e3 * true_diff[-1]:.0f} mm apart)"
        )
    pred_a, true_a = np.array(pred), np.array([s.true for s in samples])
    out: dict = {"slope": {}, "spread_mm": {}}
    for i, axis in enumerate("xyz"):
        spread = float(true_a[:, i].std())
        slope = float(np.polyfit(true_a[:, i], pred_a[:, i], 1)[0]) if spread > 1e-4 else None
        out["slope"][axis] = None if slope is None else round(slope, 2)
        out["spread_mm"][axis] = round(1e3 * spread, 1)
        shown = "-" if slope is None else f"{slope:.2f}"
        print(f"{axis}: true spread {1e3 * spread:.0f} mm, slope predicted/true {shown}")
    out["median_err_mm"] = round(1e3 * float(np.median(np.linalg.norm(pred_a - true_a, axis=1))), 1)
    for name, values in (
        ("image_effect_mm", image_effect),
        ("q_low_effect_mm", q_low_effect),
        ("true_diff_mm", true_diff),
    ):
        out[name] = round(1e3 * float(np.median(values)), 1)
    print(
        f"the chunk end moves {out['image_effect_mm']:.0f} mm with another seed's images,"
        f" {out['q_low_effect_mm']:.0f} mm with its q_low; true ends differ by"
        f" {out['true_diff_mm']:.0f} mm (medians)"
    )
    out["n"] = a.seeds
    print(json.dumps({a.task: out}))


if __name__ == "__main__":
    main()
