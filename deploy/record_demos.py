"""Training recordings without the stack: task demonstrations retargeted and recorded in
lockstep, one mcap file per seed.

``python -m deploy.record_demos --task pick_place --seeds 0-99 --out recordings/offline``
writes, for each seed, the file the recorder writes of ``python -m deploy.demo --task
pick_place --seed N --no-replay`` as far as the policy's training data
(:mod:`services.policy.dataset`) reads it, with no bus, no process and no robot, as fast
as the CPU allows (about 40-60 s per live episode becomes a few seconds):

- **Capture.** The robot-free demonstrator is the capture's own ``source:task``
  (:class:`services.capture.task.TaskSource`, with ``deploy.bridge.LEAD_IN_S`` of lead-in
  as the demo runs it), polled at the capture's ``rate_hz`` (90 Hz) on a simulated clock
  ``t_i = t_0 + i / rate_hz`` instead of the wall clock: its keypoint frames, measured
  gripper widths and wrist images (rendered by its :class:`world.camera.WristCamera`, JPEG,
  at ``camera_hz`` on the capture clock, as live) with the same stamps the live capture
  gives them, on the same keys.
- **Retarget.** Each keypoint frame goes through the retarget service's collection path
  with the bridge's settings (:func:`deploy.bridge.retarget_config` of the demonstration's
  first frame, ``skr_arm`` by default): :func:`~services.retarget.base.validate_keypoints`,
  the :class:`~services.retarget.gate.KeypointGate` (receive time = the stamp), the real
  retargeter (:func:`~services.retarget.base.make_retargeter`), published as the service
  publishes it: :func:`~services.retarget.service.reference_of` on ``retarget/reference``
  and the solve's q_low on ``retarget/q_low``, both with the frame's stamp; each gripper
  state becomes the service's :class:`~common.messages.GripperCommand`
  (:func:`~services.retarget.service.squeezed_widths`) on ``retarget/gripper``. The first
  frame starts the demonstration at the retargeter's nominal pose (no robot state: the G1
  of the task worlds starts at the origin, heading 0).
- **Recorder.** The messages go into the recorder's own file writer
  (:class:`services.recorder.mcap_file.McapFile`) as the recorder writes what it
  receives: one channel per key with the sender's name, ``log_time`` = receive time (here
  the stamp: no transport), ``publish_time`` = ``stamp_ns``, ``sequence`` = the sender's
  ``seq`` (1, 2, ... per key); the part opens with the ``bifrost.episode`` record the
  capture's ``start`` command gives (task, seed, layout, operator ``scripted``) and closes
  with ``bifrost.episode_end`` carrying the demonstrator's ``demo_success``
  (:func:`services.recorder.service.episode_metadata`,
  :func:`~services.recorder.service.episode_end_metadata`).

What a live recording holds beyond these (robot states, controller commands, heartbeats)
needs the robot and is not made. A file is written as ``<name>.mcap.part`` and renamed
once finalized; the file of a seed already recorded is kept unless ``--overwrite``.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # the demonstrator's wrist cameras, headless

import tyro  # noqa: E402

from common.bounds import NonNegative, Positive, check_bounds  # noqa: E402
from common.errors import BifrostError, ConfigError  # noqa: E402
from common.messages import (  # noqa: E402
    GripperCommand,
    GripperState,
    KeypointFrame,
    LowerBody,
    Message,
    encode,
)
from common.topics import GRIPPER_COMMAND, LOWER_BODY, REFERENCE, Topic  # noqa: E402
from deploy.bridge import LEAD_IN_S, check_task_and_bridge, retarget_config  # noqa: E402

__all__ = ["EpisodeResult", "RecordConfig", "main", "parse_seeds", "record_episode"]

_CAPTURE, _RETARGET = "capture", "retarget"  # the senders' service names (the live bus's)


@dataclass(frozen=True)
class RecordConfig:
    """Settings of the offline recording.

    Attributes:
        task: The task demonstrated (``world.tasks.available_tasks()``).
        seeds: Instances to record: ``A-B`` (inclusive), ``N``, or a comma list of both
            (``0-9,20,30-31``).
        out: Directory of the mcap files (``<task>_seed<NNNN>_000.mcap``).
        image_size: Wrist image side [px] the demonstrator renders (the live capture's is
            224; the export resizes to its own ``--image-size``, so rendering at that size
            directly is faster).
        bridge: The retargeter's settings (:mod:`deploy.bridge`), the demo's ``skr_arm``.
        rate_hz: The capture loop's (keypoint and gripper) rate [Hz].
        camera_hz: Wrist image rate per camera [Hz].
        jpeg_quality: JPEG quality of the wrist images (0-100).
        lead_in_s: The demonstrator stands in its first pose this long before it starts
            [s] (the demo's ``deploy.bridge.LEAD_IN_S``).
        recovery_m: Each reach first ends up to this far beside its pre-grasp point and
            corrects to it before the descent, DART-style recovery data
            (:mod:`services.capture.task_scripts`) [m]; 0: straight.
        robot_id: Robot id of the keys (``bifrost/<robot_id>/...``).
        overwrite: Record a seed whose file already exists again (else it is skipped).
        progress: Show the progress bar.
    """

    task: str = "pick_place"
    seeds: str = "0-99"
    out: str = "recordings/offline"
    image_size: int = 224
    bridge: str = "skr_arm"
    rate_hz: Positive[float] = 90.0
    camera_hz: Positive[float] = 30.0
    jpeg_quality: int = 90
    lead_in_s: NonNegative[float] = LEAD_IN_S
    recovery_m: NonNegative[float] = 0.0
    robot_id: str = "g1"
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        check_task_and_bridge(self.task, self.bridge)
        check_bounds(self)
        if self.image_size < 8:
            raise ConfigError(f"image_size must be at least 8 px, got {self.image_size}")
        parse_seeds(self.seeds)


def parse_seeds(text: str) -> list[int]:
    """The seeds of ``A-B`` (inclusive), ``N`` or a comma list of both, in order, once each.

    Raises:
        ConfigError: a part that is no seed or range, a negative seed, or a range whose end
            is below its start.
    """
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ConfigError(
                f"seed range {part!r} (in {text!r}) is not valid; write A-B, N or a comma list"
                " of them (0-99, 7, 0-9,20)"
            ) from None
        if a < 0 or b < a:
            raise ConfigError(
                f"seed range {part!r} is empty or negative; write A-B with 0 <= A <= B"
            )
        seeds += [s for s in range(a, b + 1) if s not in seeds]
    return seeds


@dataclass
class EpisodeResult:
    """What one recorded seed gave.

    Attributes:
        seed: The instance.
        path: The finalized mcap file.
        demo_success: The demonstrator's task predicate at the script's end.
        frames: Keypoint frames recorded.
        images: Wrist image pairs recorded.
        duration_s: Demonstration time covered, lead-in included [s].
        wall_s: Time the recording took [s].
        errors: Frames the retarget path dropped, by error class.
        flagged: References published flagged (residuals beyond SKR's bounds).
    """

    seed: int
    path: Path
    demo_success: bool
    frames: int
    images: int
    duration_s: float
    wall_s: float
    errors: dict[str, int] = field(default_factory=dict)
    flagged: int = 0


class _Writer:
    """Messages into a part file as the recorder writes those it receives (module docstring)."""

    def __init__(self, path: Path, robot_id: str):
        from services.recorder.mcap_file import McapFile

        self.file = McapFile(path)
        self.robot_id = robot_id
        self.seq: dict[str, int] = {}

    def put(self, topic: Topic, msg: Message, source: str, **fields: str) -> None:
        key = topic.key(self.robot_id, **fields)
        seq = self.seq[key] = self.seq.get(key, 0) + 1
        self.file.write(
            self.file.channel(key, msg.SCHEMA, {"source": source}),
            encode(msg, seq=seq, source=source),
            log_time_ns=msg.stamp_ns,
            publish_time_ns=msg.stamp_ns,
            sequence=seq,
        )


def record_episode(
    cfg: RecordConfig, seed: int, path: Path, t0_ns: int | None = None
) -> EpisodeResult:
    """Record ``seed`` into ``path`` (module docstring); returns its :class:`EpisodeResult`.

    Args:
        t0_ns: Stamp of the first capture poll [ns] (default: the wall clock now, as a
            live recording's).

    Raises:
        ConfigError: the demonstrator cannot be built (task layout, no GL for the cameras).
        BifrostError: the demonstration did not end within its script's time plus 1 s.
    """
    import numpy as np

    from services.capture.task import TaskConfig, TaskSource
    from services.recorder.service import (
        EPISODE,
        EPISODE_END,
        episode_end_metadata,
        episode_metadata,
        software_version,
    )
    from services.retarget.base import make_retargeter, validate_keypoints
    from services.retarget.gate import KeypointGate
    from services.retarget.service import reference_of, squeezed_widths

    wall0 = time.perf_counter()
    source = TaskSource(
        TaskConfig(
            task=cfg.task,
            seed=seed,
            cameras=True,
            camera_hz=cfg.camera_hz,
            image_size=cfg.image_size,
            jpeg_quality=cfg.jpeg_quality,
            lead_in_s=cfg.lead_in_s,
            record=True,
            recovery_m=cfg.recovery_m,
        )
    )
    source.connect()
    try:
        assert source.demo is not None  # connected
        rc = retarget_config(cfg.bridge, source.demo.pose_at(0.0).keypoint_frame(0))
        retargeter = make_retargeter(rc.retargeter)
        gate = KeypointGate(rc.gate, rc.num_keypoints)
        episode_id = path.name.removesuffix(".mcap").removesuffix("_000")
        t0 = time.time_ns() if t0_ns is None else t0_ns
        out = _Writer(path, cfg.robot_id)
        out.file.metadata(
            EPISODE,
            {
                **episode_metadata(
                    episode_id,
                    source.episode() or {},
                    operator="",
                    software_version=software_version(),
                    robot_id=cfg.robot_id,
                    started_ns=t0,
                ),
                "part": "0",
            },
        )
        errors: dict[str, int] = {}
        flagged = frames = images = 0
        started = False
        n_max = int(np.ceil((cfg.lead_in_s + source.demo.duration_s + 1.0) * cfg.rate_hz))
        outcome = None
        for i in range(n_max):
            now = t0 + int(round(i * 1e9 / cfg.rate_hz))
            for em in source.poll(now):
                out.put(em.topic, em.msg, _CAPTURE, **em.fields)
                msg = em.msg
                if isinstance(msg, KeypointFrame):
                    frames += 1
                    try:
                        if not started:  # a new demonstration: the nominal pose (no robot)
                            retargeter.reset()
                            started = True
                        validate_keypoints(msg, gate.keypoints)
                        if rc.gate.enabled and gate.check(msg, msg.stamp_ns):
                            retargeter.reset()  # a persistent jump: a new segment
                        result = retargeter.retarget(msg)
                    except BifrostError as err:
                        errors[type(err).__name__] = errors.get(type(err).__name__, 0) + 1
                        continue
                    out.put(REFERENCE, reference_of(msg.stamp_ns, result), _RETARGET)
                    out.put(
                        LOWER_BODY,
                        LowerBody(stamp_ns=msg.stamp_ns, joint_pos=result.q_low),
                        _RETARGET,
                    )
                    flagged += not result.ok
                elif isinstance(msg, GripperState):
                    width = squeezed_widths(
                        np.asarray(msg.width_m), rc.grip_held_below_m, rc.grip_squeeze_m
                    )
                    out.put(
                        GRIPPER_COMMAND,
                        GripperCommand(stamp_ns=msg.stamp_ns, width_m=width),
                        _RETARGET,
                    )
                elif em.fields.get("side") == "right":
                    images += 1
            outcome = source.outcome()
            if outcome is not None:
                break
        if outcome is None:
            out.file.close()
            raise BifrostError(
                f"{cfg.task} seed {seed}: the demonstration did not end within"
                f" {n_max / cfg.rate_hz:.1f} s of polls"
            )
        success = bool(outcome["demo_success"])
        out.file.metadata(
            EPISODE_END,
            episode_end_metadata(
                episode_id,
                0,
                "stop",
                stopped_ns=now,
                messages=out.file.messages,
                errors={},
                seq_gaps={},
                unwritten=0,
                demo_success=success,
            ),
        )
        final = out.file.close()
    finally:
        source.disconnect()
    return EpisodeResult(
        seed=seed,
        path=final,
        demo_success=success,
        frames=frames,
        images=images,
        duration_s=(now - t0) * 1e-9,
        wall_s=time.perf_counter() - wall0,
        errors=errors,
        flagged=flagged,
    )


def main(cfg: RecordConfig) -> int:
    """Record every seed of ``cfg``; 0 when every file was written (module docstring)."""
    from tqdm import tqdm

    seeds = parse_seeds(cfg.seeds)
    out_dir = Path(cfg.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    results: list[EpisodeResult] = []
    skipped: list[Path] = []
    bar = tqdm(seeds, desc=f"record {cfg.task}", unit="episode", disable=not cfg.progress)
    for seed in bar:
        path = out_dir / f"{cfg.task}_seed{seed:04d}_000.mcap"
        if path.exists() and not cfg.overwrite:
            skipped.append(path)
            continue
        r = record_episode(cfg, seed, path)
        results.append(r)
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(r.errors.items())) or "none"
        bar.write(
            f"seed {seed}: demo {'SUCCESS' if r.demo_success else 'not done'},"
            f" {r.frames} keypoint frames, {r.images} image pairs, {r.duration_s:.1f} s"
            f" demonstrated in {r.wall_s:.1f} s; flagged {r.flagged}, dropped {dropped}"
            f" -> {r.path}"
        )
    ok = sum(r.demo_success for r in results)
    wall = sum(r.wall_s for r in results)
    print(
        f"recorded {len(results)} episodes of {cfg.task} into {out_dir}/"
        f" ({ok} demo successes, {len(results) - ok} failures; the export leaves failures out)"
        + (f", {wall / len(results):.1f} s per episode" if results else "")
        + (
            f"; kept {len(skipped)} existing files (--overwrite records them again)"
            if skipped
            else ""
        )
    )
    from world.tasks import make_task

    k7 = make_task(cfg.task).num_keypoints == 7  # SKR leaves K7's knees ~8 cm off (README)
    print(
        "export them with: .venv/bin/python -m services.policy.dataset --recordings"
        f" {out_dir}/{cfg.task}_seed*.mcap --out data/policy_store --image-size 96"
        + (" --num-keypoints 7" if k7 else "")
        + " --validity-bounds max_limit_fraction 1.0"
        + (" max_residual_fraction 1.0" if k7 else "")
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(RecordConfig, description=__doc__)))
    except BifrostError as err:
        sys.exit(f"error: {type(err).__name__}: {err}")
