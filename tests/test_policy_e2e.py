"""Deployment end to end on a real Zenoh router (loopback, multicast off), every service a process.

router (this process) ← robot sim (``python -m services.robot``) → robot state →
wrist cameras (``python -m services.robot.cameras``) → robot/camera/{left,right} →
policy (``python -m services.policy``, a tiny CNN checkpoint written with the policy's own
API) → action chunks → retarget (``--mode deployment``, SKR) → references → controller
(TWIST2) → joint commands → robot sim.

Asserted: chunks are published; the references the retarget service publishes carry the
chunks' step stamps; the controller consumes them and leaves damping; once the cameras
process stops, the policy refuses the stale observation and says why in its heartbeat.
The checkpoint's action normalizer spans ±5 mm and pins the relative rotations to
identity, so the untrained policy's chunks stay within millimetres of the robot's pose.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from common.bus import Bus, BusConfig
from common.messages import ActionChunk, Heartbeat, now_ns
from common.topics import ACTION_CHUNK, HEARTBEAT, REFERENCE, ROBOT_CAMERA
from tests.samples import TINY_POLICY

ROOT = Path(__file__).resolve().parents[1]
START_S = 60.0  # generous: five Python processes import torch/mujoco/pinocchio on 2 cores


def write_gentle_checkpoint(
    path: Path, span_m: float = 0.01, keypoint_box: np.ndarray | None = None
) -> Path:
    """A loadable policy checkpoint (``services.policy.train`` format) whose chunks are gentle.

    Random weights; the action normalizer is fitted (pinned narrow) on chunks that move
    each keypoint by at most ``span_m / 2`` with identity rotations, so a prediction clipped
    to [-1, 1] decodes to within millimetres of the query-time keypoints. ``keypoint_box``
    (K, 2, 3): where its training chunks put each keypoint (default: ±5 m, no bound).
    """
    from services.policy.action import encode_chunk
    from services.policy.config import TrainConfig
    from services.policy.diffusion import EMA, DiffusionPolicy
    from services.policy.normalizer import Normalizer
    from services.policy.train import CKPT_FORMAT

    pcfg = TINY_POLICY
    rng = np.random.default_rng(0)
    k, h = pcfg.num_keypoints, pcfg.horizon
    query = np.tile(np.eye(4), (k, 1, 1))
    chunks = []
    for _ in range(16):
        future = np.tile(np.eye(4), (h, k, 1, 1))
        future[..., :3, 3] = rng.uniform(-span_m / 2, span_m / 2, (h, k, 3))
        chunks.append(encode_chunk(query, future, rng.uniform(0.03, 0.07, (h, 2)), np.eye(3)))
    action_norm = Normalizer.fit(
        np.stack(chunks), range_eps=1e-3, pin_narrow=True
    )  # every dim, rotations pinned
    torch.manual_seed(0)
    model = DiffusionPolicy(pcfg, action_norm, Normalizer.identity(15))
    state = {
        "format": CKPT_FORMAT,
        "config": dataclasses.asdict(TrainConfig(policy=pcfg)),
        "step": 0,
        "model": model.state_dict(),
        "ema": EMA(model).state_dict(),
        "optimizer": {},
        "normalizers": {
            "action": action_norm.state_dict(),
            "q_low": Normalizer.identity(15).state_dict(),
        },
        "keypoint_box": torch.from_numpy(
            np.tile([[-5.0], [5.0]], (k, 1, 3)) if keypoint_box is None else keypoint_box
        ),
    }
    torch.save(state, path)
    return path


class Observer:
    """Everything the test reads from the bus, collected from Zenoh's threads."""

    def __init__(self, bus_config: BusConfig):
        self.bus = Bus(bus_config, "e2e_observer")
        self.lock = threading.Lock()
        self.chunks: list[tuple[int, ActionChunk]] = []  # (receive ns, chunk)
        self.references: list[tuple[int, int]] = []  # (receive ns, stamp ns)
        self.frames: list[tuple[int, int]] = []  # (receive ns, stamp ns), left camera
        self.beats: dict[str, list[Heartbeat]] = defaultdict(list)
        self.bus.subscriber(ACTION_CHUNK, callback=lambda m: self._add(self.chunks, (now_ns(), m)))
        self.bus.subscriber(
            REFERENCE, callback=lambda m: self._add(self.references, (now_ns(), m.stamp_ns))
        )
        self.bus.subscriber(
            ROBOT_CAMERA,
            side="left",
            callback=lambda m: self._add(self.frames, (now_ns(), m.stamp_ns)),
        )
        for service in ("robot", "cameras", "policy", "retarget", "controller"):
            self.bus.subscriber(
                HEARTBEAT, service=service, callback=lambda m: self._add(self.beats[m.service], m)
            )

    def _add(self, where: list, item) -> None:
        with self.lock:
            where.append(item)

    def last_beat(self, service: str) -> Heartbeat | None:
        with self.lock:
            beats = self.beats.get(service)
            return beats[-1] if beats else None

    def wait(self, pred, timeout_s: float, period_s: float = 0.1) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if pred():
                    return True
            time.sleep(period_s)
        with self.lock:
            return bool(pred())

    def close(self) -> None:
        self.bus.close()


class Chain:
    """The deployment services as subprocesses on one router; logs under ``workdir``."""

    def __init__(
        self,
        bus_config: BusConfig,
        workdir: Path,
        checkpoint: Path,
        camera_rate_hz: float = 15.0,
        executed_steps: int = 16,
        max_obs_age_s: float = 0.5,
    ):
        bus = ["--bus.connect", *bus_config.connect, "--bus.robot-id", bus_config.robot_id]
        py = [sys.executable, "-m"]
        self.commands = {
            "robot": py + ["services.robot", *bus],
            "cameras": py + ["services.robot.cameras", *bus, "--rate-hz", str(camera_rate_hz)],
            "controller": py + ["services.controller", *bus],
            "retarget": py + ["services.retarget", *bus, "--mode", "deployment"],
            "policy": py
            + [
                "services.policy",
                *bus,
                "--checkpoint",
                str(checkpoint),
                "--device",
                "cpu",
                "--num-threads",
                "1",
                "--executed-steps",
                str(executed_steps),
                "--max-obs-age-s",
                str(max_obs_age_s),
            ],
        }
        self.workdir = workdir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
        for name, cmd in self.commands.items():
            log = open(self.workdir / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
            self.procs[name] = subprocess.Popen(
                cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
            )
            log.close()

    def stop(self, name: str, timeout_s: float = 10.0) -> int | None:
        proc = self.procs[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        return proc.returncode

    def close(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def log_tail(self, name: str, n: int = 15) -> str:
        path = self.workdir / f"{name}.log"
        return (
            "\n".join(path.read_text(errors="replace").splitlines()[-n:]) if path.exists() else ""
        )

    def logs(self) -> str:
        return "\n".join(
            f"--- {n} (rc {p.poll()}):\n{self.log_tail(n)}" for n, p in self.procs.items()
        )


def step_stamp_match(obs: Observer) -> tuple[int, int]:
    """References whose stamp is one of the received chunks' step stamps, of all references."""
    stamps = set()
    for _, chunk in obs.chunks:
        stamps.update(int(s) for s in chunk.step_stamps_ns)
    return sum(s in stamps for _, s in obs.references), len(obs.references)


def test_policy_drives_sim_through_skr_and_controller_then_refuses_stale(bus_config, tmp_path):
    t0 = time.monotonic()
    ckpt = write_gentle_checkpoint(tmp_path / "gentle.pt")
    obs = Observer(bus_config)
    chain = Chain(bus_config, tmp_path, ckpt)
    chain.start()
    try:
        # 1. The cameras render the simulated robot and the policy publishes chunks.
        assert obs.wait(lambda: len(obs.chunks) >= 3 or chain.dead(), START_S), (
            "no chunks: policy"
            f" {getattr(obs.last_beat('policy'), 'last_error', None)!r}\n{chain.logs()}"
        )
        assert not chain.dead(), chain.logs()
        assert obs.frames, "no camera frames"
        chunk = obs.chunks[-1][1]
        n = chunk.pos_m.shape[0]
        assert (
            chunk.pos_m.shape == (n, 5, 3)
            and chunk.step_stamps_ns.shape == (n,)
            and np.isfinite(chunk.pos_m).all()
        )
        # Chunks are decoded against the simulated robot: targets near its standing keypoints.
        assert 0.7 < float(chunk.pelvis_pos_m[2]) < 0.9, chunk.pelvis_pos_m
        assert np.all(np.abs(chunk.pos_m[:, 0]) < 0.02), (
            "pelvis target far from the query-time pelvis"
        )

        # 2. SKR turns chunk steps into references stamped with the steps' stamps, and the
        # controller consumes them: its reference counter rises and it leaves damping.
        def controller_engaged() -> bool:
            beats = obs.beats.get("controller", [])
            return (
                bool(beats)
                and beats[-1].info.get("references", 0) >= 30
                and any(b.state in ("ramp", "active") for b in beats)
            )

        assert obs.wait(controller_engaged, 30.0), (
            "controller:"
            f" {[(b.state, b.info.get('references')) for b in obs.beats.get('controller', [])][-5:]}"  # noqa: E501
            "\nretarget:"
            f" {getattr(obs.last_beat('retarget'), 'last_error', None)!r}\n{chain.logs()}"
        )
        with obs.lock:
            matched, total = step_stamp_match(obs)
            modes = [b.state for b in obs.beats["controller"]]
            ref_rate = obs.beats["controller"][-1].rates_hz.get("reference", 0.0)
        assert total >= 30 and matched >= 0.9 * total, (
            f"{matched} of {total} reference stamps are chunk step stamps"
        )
        assert not chain.dead(), chain.logs()
        cams = obs.last_beat("cameras")
        assert cams is not None, "no heartbeat from the cameras"
        print(
            f"\nchunks {len(obs.chunks)}, references {total} ({matched} on step stamps), "
            f"controller reference rate {ref_rate:.1f} Hz, modes seen {sorted(set(modes))}, "
            f"camera pairs {cams.info.get('pairs')} at {cams.rates_hz.get('pairs', 0):.1f} Hz"
        )

        # 3. Cameras gone: the policy refuses the stale observation, with the reason.
        assert chain.stop("cameras") == 0, chain.log_tail("cameras")

        def refused() -> bool:
            b = obs.beats.get("policy", [])
            return bool(b) and b[-1].state == "stale" and "robot_camera" in b[-1].last_error

        assert obs.wait(refused, 10.0), (
            f"policy: {[(b.state, b.last_error) for b in obs.beats['policy']][-3:]}"
        )
        beat = obs.last_beat("policy")
        assert beat is not None  # refused() saw it
        assert beat.last_error.startswith("observation refused") and "stale" in beat.last_error
        assert beat.errors.get("StaleError", 0) >= 1 and beat.info["refused"] >= 1
        chunks_before = len(obs.chunks)  # since the refusal (a slow policy was still in flight)
        time.sleep(1.0)
        assert len(obs.chunks) <= chunks_before + 1, "chunks kept coming without camera frames"
        print(f"policy after the cameras stopped: {beat.state}: {beat.last_error}")
    finally:
        chain.close()
        obs.close()
    print(f"test took {time.monotonic() - t0:.1f} s")
