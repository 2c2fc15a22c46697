"""Operator view: the G1 with its meshes, the task's objects, the keypoints and both wrist images.

``python -m services.capture.viewer [--port 8090] [--sim.task pick_place --sim.task-seed 3]``
then open ``http://127.0.0.1:8090``. The page is viser's (a 3-D web viewer that streams
meshes and images over a websocket; orbit with the mouse): the robot simulator's scene
(:class:`~services.robot.cameras.scene.SimScene`, built from the same
:class:`~world.g1_sim.SimConfig` as the robot bridge's, so the G1 with its
grippers, the task's tables, fixtures and objects) posed by the newest
:class:`~common.messages.RobotState` (``sim_qpos``, the whole simulator state with every free
object; a state without it, a real robot's, poses the G1 from its base pose and joints), the
newest keypoint frame (orange; a lost keypoint is left out), the robot keypoints of the
newest SKR reference (blue), and the two wrist camera images (``cameras``: the robot's or
the handheld grippers'). A status panel gives each stream's age, the SKR residual and the
lost keypoints; a stream older than ``max_age_s`` is marked STALE there (its element has the
``stale`` class), its keypoints are hidden and its wrist image is dimmed, rather than shown
as if live.

Geoms drawn are MuJoCo's default-visible groups 0–2 (the G1's visual meshes, grippers,
tables, objects); the floor plane is viser's grid.
"""

from __future__ import annotations

import html
import threading
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import tyro
import viser

from common.bus import Bus, BusConfig
from common.errors import ConfigError, MessageError, StaleError
from common.g1 import JOINT_NAMES, K7, layout
from common.lifecycle import stop_on_signals
from common.messages import CameraFrame, RobotState
from common.realtime import Ticker
from common.topics import KEYPOINTS, REFERENCE, ROBOT_CAMERA, ROBOT_STATE, WRIST_CAMERA
from world.g1_sim import SimConfig, SimScene
from world.mount import SIDES

__all__ = ["OperatorView", "ViewerConfig", "geom_mesh", "human_edges", "run"]

SERVICE = "viewer"
STREAMS = ("keypoints", "reference", "robot_state", "left_camera", "right_camera")
_HUMAN_RGB = (255, 150, 50)
_ROBOT_KP_RGB = (60, 160, 255)
_POSE_TOL = 5e-4  # a body's pose is re-sent once it moved this much: [m] and quaternion units


@dataclass(frozen=True)
class ViewerConfig:
    """Operator view settings.

    Attributes:
        bus: How to reach the bus.
        host: Address the viewer's HTTP/websocket server binds.
        port: Its port.
        rate_hz: Scene and panel updates per second [Hz].
        max_age_s: A stream older than this is shown as stale [s].
        sim: The robot bridge's simulator settings (``robot:mujoco``; task and seed
            included): the scene drawn is their model, whose ``sim_qpos`` the states carry.
        cameras: Whose wrist images to show: the robot's (``robot/camera/{side}``) or the
            handheld grippers' (``capture/camera/{side}``).
    """

    bus: BusConfig = field(default_factory=BusConfig)
    host: str = "127.0.0.1"
    port: int = 8090
    rate_hz: float = 30.0
    max_age_s: float = 0.5
    sim: SimConfig = field(default_factory=SimConfig)
    cameras: Literal["robot", "capture"] = "robot"

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 120:
            raise ConfigError(f"rate_hz must be in (0, 120], got {self.rate_hz}")
        if self.max_age_s <= 0:
            raise ConfigError(f"max_age_s must be positive, got {self.max_age_s}")


def human_edges(names: list[str]) -> list[tuple[int, int]]:
    """Skeleton edges between keypoints of a layout (by index)."""
    idx = {n: i for i, n in enumerate(names)}
    pairs = [("pelvis", "left_tcp"), ("pelvis", "right_tcp")]
    for side in ("left", "right"):
        if f"{side}_knee" in idx:
            pairs += [("pelvis", f"{side}_knee"), (f"{side}_knee", f"{side}_foot")]
        else:
            pairs.append(("pelvis", f"{side}_foot"))
    return [(idx[a], idx[b]) for a, b in pairs if a in idx and b in idx]


def geom_mesh(model, geom: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Triangle mesh of one MuJoCo geom in its own frame: (vertices (V, 3) [m], faces (F, 3)).

    Meshes are the model's (compiled vertices are in the geom frame); spheres, capsules,
    cylinders, ellipsoids and boxes are tessellated from ``geom_size`` (MuJoCo's half-sizes;
    capsules and cylinders along z). Planes and height fields give None.
    """
    import mujoco
    import trimesh

    t = mujoco.mjtGeom
    kind, size = int(model.geom_type[geom]), model.geom_size[geom]
    if kind == t.mjGEOM_MESH:
        m = int(model.geom_dataid[geom])
        v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        return model.mesh_vert[v0 : v0 + nv].copy(), model.mesh_face[f0 : f0 + nf].copy()
    if kind == t.mjGEOM_SPHERE:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif kind == t.mjGEOM_ELLIPSOID:
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.vertices *= size[:3]
    elif kind == t.mjGEOM_CAPSULE:
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=(12, 12))
    elif kind == t.mjGEOM_CYLINDER:
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif kind == t.mjGEOM_BOX:
        mesh = trimesh.creation.box(extents=2 * size[:3])
    else:
        return None
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _rgba(model, geom: int) -> np.ndarray:
    mat = int(model.geom_matid[geom])
    return model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[geom]


class OperatorView:
    """The bus side and the viser scene of the view; :meth:`update` draws the newest state.

    Args:
        cfg: Viewer settings.
    """

    def __init__(self, cfg: ViewerConfig):
        from common.kinematics import G1Kinematics

        self.cfg = cfg
        self.scene = SimScene(cfg.sim)
        self.kin = G1Kinematics()
        self.bus = Bus(cfg.bus, SERVICE)
        try:
            camera = ROBOT_CAMERA if cfg.cameras == "robot" else WRIST_CAMERA
            self.subs = {
                "keypoints": self.bus.subscriber(KEYPOINTS, newest_only=True),
                "reference": self.bus.subscriber(REFERENCE),
                "robot_state": self.bus.subscriber(ROBOT_STATE),
                **{
                    f"{side}_camera": self.bus.subscriber(camera, newest_only=True, side=side)
                    for side in SIDES
                },
            }
            self.server = viser.ViserServer(host=cfg.host, port=cfg.port, verbose=False)
        except Exception:
            self.bus.close()
            raise
        self.updates = 0
        self.errors: dict[str, int] = {}
        self._seen: dict[str, tuple[int, int]] = {}
        self._images: dict[str, np.ndarray] = {}
        self._dimmed: dict[str, bool] = {}
        self._status = ""
        self._build()

    # ------------------------------------------------------------------ scene
    def _build(self) -> None:
        m, sc = self.scene.model, self.server.scene
        sc.set_up_direction("+z")
        cam = self.server.initial_camera  # in front of the G1, to its left, the table in view
        cam.position, cam.look_at = (2.2, 1.6, 1.6), (0.3, 0.0, 0.7)
        sc.add_grid("/floor", width=10.0, height=10.0, cell_size=0.5, plane="xy")
        pelvis_root = int(m.body_rootid[m.body("pelvis").id])
        self._robot_bodies: list[int] = []
        self.frames: dict[int, viser.FrameHandle] = {}
        for g in range(m.ngeom):
            if m.geom_group[g] > 2 or _rgba(m, g)[3] == 0:
                continue
            tri = geom_mesh(m, g)
            if tri is None:
                continue
            b = int(m.geom_bodyid[g])
            if b not in self.frames:
                group = "robot" if m.body_rootid[b] == pelvis_root else "world"
                name = m.body(b).name or f"body{b}"
                self.frames[b] = sc.add_frame(f"/{group}/{name}", show_axes=False)
                if group == "robot":
                    self._robot_bodies.append(b)
            rgba = _rgba(m, g)
            sc.add_mesh_simple(
                f"{self.frames[b].name}/geom{g}",
                tri[0],
                tri[1],
                color=np.round(rgba[:3] * 255).astype(np.uint8),
                opacity=float(rgba[3]) if rgba[3] < 1 else None,
                position=m.geom_pos[g],
                wxyz=m.geom_quat[g],
            )
        self._sent = np.full((m.nbody, 7), np.inf)  # last pose sent per body: xpos, xquat
        self._pose_frames(list(self.frames))  # the model at qpos0 until the first state
        self._base_qpos = int(m.jnt_qposadr[m.body("pelvis").jntadr[0]])
        self._joint_qpos = np.array([m.joint(n).qposadr[0] for n in JOINT_NAMES])
        self.human = self._keypoints("/human/keypoints", _HUMAN_RGB, 0.05)
        self.bones = sc.add_line_segments(
            "/human/bones", np.zeros((1, 2, 3)), colors=_HUMAN_RGB, thickness=0.01, visible=False
        )
        self.targets = self._keypoints("/reference/keypoints", _ROBOT_KP_RGB, 0.04)
        gui = self.server.gui
        self.panel = gui.add_html(self._status_html({}))
        blank = np.full((224, 224, 3), 40, np.uint8)
        self.image_handles = {
            side: gui.add_image(blank, label=f"{side} wrist ({self.cfg.cameras})") for side in SIDES
        }

    def _keypoints(
        self, name: str, rgb: tuple[int, int, int], size_m: float
    ) -> viser.PointCloudHandle:
        """A hidden point cloud of keypoints (round points ``size_m`` across [m])."""
        return self.server.scene.add_point_cloud(
            name,
            np.zeros((1, 3)),
            colors=rgb,
            point_size=size_m,
            point_shape="circle",
            precision="float32",
            visible=False,
        )

    def _pose_frames(self, bodies: list[int]) -> None:
        """Send the pose of each of ``bodies`` that moved more than :data:`_POSE_TOL` since
        it was last sent (a sent pose is re-checked by viser, which costs more than this)."""
        d = self.scene.data
        idx = np.asarray(bodies)
        pos, quat = d.xpos[idx], d.xquat[idx]
        moved = (np.abs(pos - self._sent[idx, :3]).max(axis=1) > _POSE_TOL) | (
            np.abs(quat - self._sent[idx, 3:]).max(axis=1) > _POSE_TOL
        )
        for k in np.flatnonzero(moved):
            b = int(idx[k])
            self.frames[b].position, self.frames[b].wxyz = pos[k], quat[k]
            self._sent[b] = np.concatenate([pos[k], quat[k]])

    def _set_robot_state(self, state: RobotState) -> None:
        """Pose the scene from a state: its ``sim_qpos``, else its base pose and joints."""
        if state.sim_qpos is not None:
            self.scene.set_state(state)  # ConfigError for another model's state
            self._pose_frames(list(self.frames))  # objects move too
            return
        import mujoco

        d = self.scene.data
        if state.base_pos_m is not None:
            d.qpos[self._base_qpos : self._base_qpos + 3] = state.base_pos_m
        quat = state.base_quat if state.base_quat is not None else state.imu_quat
        d.qpos[self._base_qpos + 3 : self._base_qpos + 7] = quat
        d.qpos[self._joint_qpos] = state.q
        mujoco.mj_kinematics(self.scene.model, d)
        self._pose_frames(self._robot_bodies)

    # ------------------------------------------------------------------ updates
    def _fresh(self, name: str):
        """The newest message of a stream and whether it is new; None when stale."""
        sub = self.subs[name]
        try:
            msg = sub.latest(self.cfg.max_age_s)
        except StaleError:
            return None, False
        key = (msg.seq, msg.stamp_ns)
        new = self._seen.get(name) != key
        self._seen[name] = key
        return msg, new

    def _count(self, err: Exception) -> None:
        name = type(err).__name__
        self.errors[name] = self.errors.get(name, 0) + 1

    def update(self) -> dict:
        """Draw the newest state of every stream; returns each stream's line of the panel."""
        lines: dict[str, str] = {}
        with self.server.atomic():
            kp, new = self._fresh("keypoints")
            self.human.visible = self.bones.visible = kp is not None
            if kp is not None:
                names = [k.value for k in layout(len(kp.pos_m))]
                if new:
                    self.human.points = kp.pos_m[kp.valid].astype(np.float32)
                    edges = [(a, b) for a, b in human_edges(names) if kp.valid[a] and kp.valid[b]]
                    self.bones.points = (
                        kp.pos_m[np.array(edges)].astype(np.float32)
                        if edges
                        else np.zeros((1, 2, 3), np.float32)
                    )
                lost = [n for n, v in zip(names, kp.valid, strict=True) if not v]
                lines["keypoints"] = f"lost: {', '.join(lost) or 'none'}"
            ref, new = self._fresh("reference")
            self.targets.visible = ref is not None
            if ref is not None:
                if new:
                    self.targets.points = self.kin.keypoint_poses(ref.as_vector(), K7)[
                        :, :3, 3
                    ].astype(np.float32)
                lines["reference"] = f"SKR residual max {ref.residual_m.max() * 100:.1f} cm" + (
                    "" if ref.converged else ", NOT CONVERGED"
                )
            state, new = self._fresh("robot_state")
            if state is not None:
                if new:
                    try:
                        self._set_robot_state(state)
                    except ConfigError as err:
                        self._count(err)
                lines["robot_state"] = f"source {state.source}" + (
                    "" if state.sim_qpos is not None else ", no objects"
                )
            for side in SIDES:
                name = f"{side}_camera"
                frame, new = self._fresh(name)
                if frame is not None and new:
                    try:
                        self._images[side] = _decode(frame)
                    except MessageError as err:
                        self._count(err)
                dim = frame is None  # re-sent only when new or when it turns stale or live
                if side in self._images and (new or self._dimmed.get(side) != dim):
                    img = self._images[side]
                    self.image_handles[side].image = img // 3 if dim else img
                    self._dimmed[side] = dim
                if frame is not None:
                    lines[name] = f"{frame.width}x{frame.height}"
            html_text = self._status_html(lines)
            if html_text != self._status:
                self.panel.content = self._status = html_text
        self.updates += 1
        return lines

    def _status_html(self, lines: dict[str, str]) -> str:
        rows = []
        for name in STREAMS:
            label = name.replace("_", " ")
            if name in lines:
                age_ms = self.subs[name].age_s() * 1e3
                text, cls, style = f"{label}: {age_ms:.0f} ms, {lines[name]}", "live", "#283"
            else:
                text, cls, style = f"{label}: STALE", "stale", "#d22"
            rows.append(
                f'<div class="stream {cls}" data-stream="{name}" style="color:{style}">'
                f"{html.escape(text)}</div>"
            )
        return (
            f'<div id="bifrost-status" style="font:12px monospace;padding:0 8px">'
            f"<b>robot {html.escape(self.cfg.bus.robot_id)}</b>{''.join(rows)}</div>"
        )

    def heartbeat(self) -> None:
        stale = [n for n, s in self.subs.items() if s.age_s() > self.cfg.max_age_s]
        self.bus.heartbeat(
            "running" if not stale else "waiting",
            rates_hz={n: s.rate.rate_hz() for n, s in self.subs.items()},
            info={
                "clients": len(self.server.get_clients()),
                "stale": stale,
                "updates": self.updates,
            },
            errors=dict(self.errors),
        )

    def close(self) -> None:
        self.server.stop()
        self.bus.close()


def _decode(frame: CameraFrame) -> np.ndarray:
    """RGB image (H, W, 3) uint8 of a camera frame; MessageError if it does not decode."""
    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise MessageError(f"{frame.side} camera frame ({frame.encoding}) does not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def run(cfg: ViewerConfig, stop: threading.Event | None = None) -> None:
    """Serve the view and update it at ``rate_hz`` until ``stop`` is set or a signal arrives."""
    stop = stop_on_signals(stop)
    view = OperatorView(cfg)
    try:
        print(
            f"bifrost operator view on http://{cfg.host}:{view.server.get_port()} "
            f"(robot {cfg.bus.robot_id})",
            flush=True,
        )
        ticker = Ticker(1.0 / cfg.rate_hz, spin_s=0.0)
        while ticker.wait(stop):
            view.update()
            if view.bus.heartbeat_due():
                view.heartbeat()
    finally:
        view.close()


if __name__ == "__main__":
    run(tyro.cli(ViewerConfig))
