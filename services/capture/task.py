"""``task`` source: the scripted human demonstrating one task instance, physically.

:class:`TaskDemo` is the demonstration: the task's instance (``task``, ``seed``) in the
demonstrator's world (:func:`world.scene.demo_scene`: the task's scene and two free
UMI grippers), the demonstrator's script for it (:mod:`services.capture.task_scripts`),
and the physics that follows: before every physics step each gripper's mocap target is
put at the script's TCP pose of that instant and its servo at the script's width, so the
grippers grasp, carry and release the objects through contacts. The task's predicate,
evaluated at the script's end, is the demonstrator's success.

:class:`TaskSource` runs one demonstration as a capture source at the capture loop's
rate: keypoints from the script, the measured gripper widths (``q_a + q_b``, as the
real grippers' encoders), the wrist images rendered from the grippers' fisheye cameras in
the same physics state (at ``camera_hz``). Its run is one recorded episode: the capture
service starts the recorder's episode with the task, seed and layout, and stops it with
the demonstrator's success once the script is over (:meth:`TaskSource.episode`,
:meth:`TaskSource.outcome`). Physics advances in fixed 2 ms steps up to the
demonstration time of each poll, so a real-time run and a lockstep run
(:meth:`TaskDemo.run`) of one seed are the same physics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.bounds import NonNegative, Positive, check_bounds
from common.errors import ConfigError
from common.topics import WRIST_CAMERA
from common.wrist_camera import jpeg_frame
from services.capture.demonstrator import Demonstrator, Pose, Script, pose_emissions
from services.capture.source import Emission, Source, register_source

__all__ = ["TaskConfig", "TaskDemo", "TaskSource"]

SIDES = ("left", "right")


class TaskDemo:
    """One demonstration of one task instance in the demonstrator's world.

    Args:
        task: Task name (``world.tasks.available_tasks()``).
        seed: Instance seed (:meth:`world.tasks.Task.sample`).
        num_keypoints: 5 (K5) or 7 (K7).
        image_size: Wrist image side that may be rendered [px].
        script: What the demonstrator does (default: the task's script for the instance,
            :func:`~services.capture.task_scripts.script_for`).
        recovery_m: The default script's recovery offset (``script_for``) [m].

    Raises:
        ConfigError: unknown task, or K5 for a task demonstrated in K7
            (:attr:`world.tasks.Task.num_keypoints`; ``under_table``: the knees).
    """

    def __init__(
        self,
        task: str,
        seed: int,
        num_keypoints: int = 5,
        image_size: int = 224,
        script: Script | None = None,
        recovery_m: float = 0.0,
    ):
        import mujoco

        from services.capture.task_scripts import script_for
        from world.gripper import Gripper
        from world.scene import demo_scene
        from world.tasks import make_task

        self._mj = mujoco
        self.task = make_task(task)
        if self.task.num_keypoints == 7 and num_keypoints != 7:
            raise ConfigError(f"task {task!r} is demonstrated in K7 (num_keypoints=7)")
        self.instance = self.task.sample(seed)
        self.demo = Demonstrator(
            num_keypoints,
            script=script or script_for(self.task, self.instance, recovery_m),
            loop=False,
        )
        self.duration_s = self.demo.period_s
        self.model = demo_scene(self.task, self.instance, image_size).compile()
        self.data = mujoco.MjData(self.model)
        self.grippers = {s: Gripper(self.model, s) for s in SIDES}
        pos, quat, width = self.demo.tcp_at(0.0)
        for i, side in enumerate(SIDES):
            self.grippers[side].place(self.data, pos[i], quat[i])
            self.grippers[side].set_width(self.data, float(width[i]))
        mujoco.mj_forward(self.model, self.data)

    @property
    def time_s(self) -> float:
        """Physics time [s] (the demonstration's clock)."""
        return float(self.data.time)

    def pose_at(self, t_s: float) -> Pose:
        """The scripted human's keypoints and commanded widths at ``t_s`` [s]."""
        return self.demo.pose_at(t_s)

    def step_to(self, t_s: float) -> None:
        """Advance physics in fixed steps until its time reaches ``t_s`` [s] (at most the
        script's end); before each step the grippers' targets follow the script."""
        t_end = min(t_s, self.duration_s)
        dt = self.model.opt.timestep
        while self.data.time + 0.5 * dt < t_end:
            pos, quat, width = self.demo.tcp_at(self.data.time)
            for i, side in enumerate(SIDES):
                g = self.grippers[side]
                self.data.mocap_pos[g.mocap_id] = pos[i]
                self.data.mocap_quat[g.mocap_id] = quat[i]
                g.command(self.data, float(width[i]))
            self._mj.mj_step(self.model, self.data)

    @property
    def done(self) -> bool:
        """Whether physics has reached the script's end."""
        return self.data.time + 0.5 * self.model.opt.timestep >= self.duration_s

    def widths_m(self) -> np.ndarray:
        """Measured jaw openings (left, right) [m]."""
        return np.array([self.grippers[s].width_m(self.data) for s in SIDES])

    def success(self) -> bool:
        """The task's predicate on the current physics state."""
        self._mj.mj_forward(self.model, self.data)  # contacts of the current state
        return self.task.success(self.model, self.data)

    def run(self) -> bool:
        """The whole demonstration in lockstep (as fast as the CPU allows); its success."""
        self.step_to(self.duration_s)
        return self.success()


@dataclass(frozen=True)
class TaskConfig:
    """Settings of the task demonstrator.

    Attributes:
        task: Task to demonstrate: pick_place, bimanual, throw, under_table, deliver.
        seed: Instance seed (object and target poses).
        num_keypoints: 5 (K5) or 7 (K7); None: the task's layout
            (:attr:`world.tasks.Task.num_keypoints`: K7 for under_table, K5 otherwise).
        cameras: Render wrist images (off: keypoints and grippers only).
        camera_hz: Image rate per camera [Hz].
        image_size: Image side [px].
        jpeg_quality: JPEG quality (0-100).
        time_scale: Demonstration speed (1: real time).
        lead_in_s: The scripted human stands in the script's first pose this long before
            the demonstration starts (its keypoints and widths stream, physics waits) [s]
            (wall time).
        record: Make the run one recorder episode (started with task, seed and layout,
            stopped with the demonstrator's success); off: the operator starts episodes.
        recovery_m: Each reach first ends up to this far beside its pre-grasp point and
            then corrects to it (:mod:`services.capture.task_scripts`, recovery) [m]; 0:
            straight.
    """

    task: str = "pick_place"
    seed: int = 0
    num_keypoints: int | None = None
    cameras: bool = True
    camera_hz: Positive[float] = 30.0
    image_size: int = 224
    jpeg_quality: int = 90
    time_scale: Positive[float] = 1.0
    lead_in_s: NonNegative[float] = 0.0
    record: bool = True
    recovery_m: NonNegative[float] = 0.0

    def __post_init__(self) -> None:
        from world.tasks import available_tasks

        if self.task not in available_tasks():
            raise ConfigError(
                f"unknown task {self.task!r}; available tasks: {', '.join(available_tasks())}"
            )
        if self.num_keypoints not in (None, 5, 7):
            raise ConfigError(
                f"num_keypoints {self.num_keypoints} is not valid; valid: 5 (K5), 7 (K7)"
            )
        check_bounds(self)

    @property
    def layout_size(self) -> int:
        """The number of keypoints demonstrated."""
        if self.num_keypoints is not None:
            return self.num_keypoints
        from world.tasks import make_task

        return make_task(self.task).num_keypoints


@register_source("task", TaskConfig)
class TaskSource(Source[TaskConfig]):
    """One physical demonstration of one task instance (module docstring)."""

    def __init__(self, cfg: TaskConfig | None = None):
        super().__init__(cfg)
        self.demo: TaskDemo | None = None
        self._camera = None
        self._t0_ns: int | None = None
        self._next_image_s = 0.0
        self._success: bool | None = None
        self.rendered = 0
        self.render_ms = 0.0  # the last image pair's render and encode time [ms]

    def connect(self) -> None:
        if self.demo is not None:
            return
        c = self.cfg
        self.demo = TaskDemo(c.task, c.seed, c.layout_size, c.image_size, recovery_m=c.recovery_m)
        if c.cameras:
            from world.camera import WristCamera
            from world.fisheye import FisheyeLens

            try:
                self._camera = WristCamera(self.demo.model, FisheyeLens(size_px=c.image_size))
            except Exception as err:  # no GL context
                raise ConfigError(
                    f"wrist-camera rendering failed: {type(err).__name__}: {err}; rendering "
                    f"needs MUJOCO_GL=egl (or osmesa) on a headless machine, or cameras=False"
                ) from None
        self.state = "running"

    def disconnect(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
        self.state = "disconnected"

    def episode(self) -> dict[str, Any] | None:
        if not self.cfg.record:
            return None
        return {
            "task": self.cfg.task,
            "seed": self.cfg.seed,
            "layout": f"K{self.cfg.layout_size}",
            "operator": "scripted",
        }

    def outcome(self) -> dict[str, Any] | None:
        if self._success is None or not self.cfg.record:
            return None
        return {"demo_success": self._success}

    def poll(self, now_ns: int) -> list[Emission]:
        demo = self.demo
        if demo is None or self._success is not None:
            return []
        if self._t0_ns is None:
            self._t0_ns = now_ns  # the demonstration starts at the first poll
        t = max((now_ns - self._t0_ns) * 1e-9 - self.cfg.lead_in_s, 0.0) * self.cfg.time_scale
        demo.step_to(t)
        out = pose_emissions(demo.pose_at(demo.time_s), now_ns, demo.widths_m())
        # Images on the capture clock's grid k / camera_hz (the lead-in's too); a late poll
        # takes the next one at the first poll after it, without catching up missed ones.
        elapsed_s = (now_ns - self._t0_ns) * 1e-9
        if self._camera is not None and elapsed_s >= self._next_image_s - 1e-6:
            period_s = 1.0 / self.cfg.camera_hz
            self._next_image_s += period_s
            if self._next_image_s < elapsed_s:
                self._next_image_s = elapsed_s + period_s
            out.extend(self._images(now_ns))
        if demo.done:
            self._success = demo.success()
            self.state = "done"
        return out

    def _images(self, stamp_ns: int) -> list[Emission]:
        import mujoco

        assert self.demo is not None and self._camera is not None  # connected, with cameras
        m, d = self.demo.model, self.demo.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        out = []
        t = time.perf_counter()
        for side in SIDES:
            rgb = self._camera.render(d, side)
            frame = jpeg_frame(rgb, side, stamp_ns, self.cfg.jpeg_quality)
            out.append(Emission(WRIST_CAMERA, frame, {"side": side}))
        self.rendered += 1
        self.render_ms = (time.perf_counter() - t) * 1e3
        return out

    def info(self) -> dict[str, Any]:
        d = self.demo
        return {
            "task": self.cfg.task,
            "seed": self.cfg.seed,
            "t_s": round(d.time_s, 3) if d else 0.0,
            "rendered": self.rendered,
            "render_ms": round(self.render_ms, 2),
        }
