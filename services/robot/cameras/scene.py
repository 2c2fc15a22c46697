"""The scene the simulated wrist cameras see: the G1 in the shared room (:mod:`world`).

A render-only copy of the robot: its joints and free base are set from each RobotState
(no physics runs here), so the images show the pose the simulator reported. The floor and
table are the simulator's (:func:`world.add_room`, :class:`~services.robot.mujoco_sim.SimConfig`
defaults), props included. Each wrist yaw link carries a camera looking
along the gripper (the link's +x axis), lifted above the hand and pitched down so the
hand and what it reaches for are in view, as a wrist camera on a G1 is mounted.

Rendering needs an OpenGL context; headless machines need ``MUJOCO_GL=egl`` before
MuJoCo is first imported (:func:`ensure_gl`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError
from common.g1 import JOINT_NAMES, NUM_JOINTS

__all__ = ["SIDES", "SceneConfig", "WristCameraScene", "ensure_gl"]

SIDES = ("left", "right")


def ensure_gl() -> None:
    """Select EGL (headless) rendering unless the user chose a backend."""
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass(frozen=True)
class SceneConfig:
    """What the wrist cameras see and how they are mounted.

    Attributes:
        mjcf_path: Robot MJCF; None means the cached mjlab G1 (``common.assets``).
        table: Put the table and its props in the scene.
        table_pos_m: Centre of the table top (x, y, z of the top surface) [m]; the
            simulator's default, so that the cameras see the table the physics has.
        table_size_m: Full extent of the table top (x, y) [m].
        camera_pos_m: Camera position in the wrist yaw link frame [m] (x along the hand,
            z the back of the hand).
        camera_pitch_deg: Downward tilt of the view from the link's +x axis [deg].
        fovy_deg: Vertical field of view [deg] (wide, as the G1's wrist fisheyes).
        size_px: Image width and height [px] (the policy's 224).
        mesh_cell_m: Simplify the robot's meshes by vertex clustering on a grid of this
            cell [m] (0 keeps them): the G1's 393k mesh faces dominate a software-GL
            frame; 5 mm keeps about a fifth of them and looks the same at 224 px.
    """

    mjcf_path: str | None = None
    table: bool = True
    table_pos_m: tuple[float, float, float] = (3.0, 0.0, 0.75)
    table_size_m: tuple[float, float] = (0.6, 1.0)
    camera_pos_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    camera_pitch_deg: float = -35.0
    fovy_deg: float = 100.0
    size_px: int = 224
    mesh_cell_m: float = 0.005

    def __post_init__(self) -> None:
        if not 16 <= self.size_px <= 2048:
            raise ConfigError(f"size_px must be in [16, 2048], got {self.size_px}")
        if not 10 <= self.fovy_deg <= 170:
            raise ConfigError(f"fovy_deg must be in [10, 170], got {self.fovy_deg}")


def _camera_quat(pitch_deg: float) -> list[float]:
    """Orientation (w, x, y, z) of a camera looking along the link's +x, tilted down by pitch.

    A MuJoCo camera looks along its own -z with +y up in the image: columns of the
    rotation are the camera's x (image right), y (image up) and z axes in the link frame.
    """
    p = np.radians(pitch_deg)
    forward = np.array([np.cos(p), 0.0, -np.sin(p)])  # +x, tilted towards -z (the palm side)
    up = np.array([np.sin(p), 0.0, np.cos(p)])
    right = np.cross(forward, up)
    rot = np.column_stack([right, up, -forward])
    from common.geometry import quat_from_mat

    return [float(v) for v in quat_from_mat(rot)]


def _cluster_vertices(
    vert: np.ndarray, face: np.ndarray, cell_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: vertices in one grid cell merge at their mean; collapsed faces go."""
    _, inv = np.unique(np.floor(vert / cell_m).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.ravel()
    n = int(inv.max()) + 1
    merged = np.zeros((n, 3))
    np.add.at(merged, inv, vert)
    merged /= np.bincount(inv, minlength=n)[:, None]
    f = inv[face]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return merged, np.unique(f[keep], axis=0)


def _simplify_meshes(spec, path: Path, cell_m: float) -> None:
    """Replace every mesh of ``spec`` by its vertex-clustered copy (in the asset's own frame)."""
    import mujoco

    from common.geometry import mat_from_quat

    ref = mujoco.MjSpec.from_file(str(path)).compile()  # the meshes as MuJoCo loads them
    for mesh in spec.meshes:
        i = ref.mesh(mesh.name).id
        va, vn, fa, fn = (
            ref.mesh_vertadr[i],
            ref.mesh_vertnum[i],
            ref.mesh_faceadr[i],
            ref.mesh_facenum[i],
        )
        # The compiler re-centres vertices on the mesh's inertial frame; undo it so the
        # simplified mesh is re-centred the same way and lands where the original was.
        vert = (
            ref.mesh_vert[va : va + vn].astype(float) @ mat_from_quat(ref.mesh_quat[i]).T
            + ref.mesh_pos[i]
        )
        vert, face = _cluster_vertices(vert, ref.mesh_face[fa : fa + fn], cell_m)
        mesh.file = ""
        mesh.uservert = vert.ravel().tolist()
        mesh.userface = face.ravel().tolist()
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # visual only: no volume needed


def build_scene(cfg: SceneConfig):
    """Compile the render-only scene (MjSpec): robot, floor, table and objects, two cameras."""
    import mujoco

    from common.assets import g1_mjcf_path
    from world import Table, add_room, configure_rendering

    path = Path(cfg.mjcf_path) if cfg.mjcf_path else g1_mjcf_path()
    spec = mujoco.MjSpec.from_file(str(path))
    if cfg.mesh_cell_m > 0:
        _simplify_meshes(spec, path, cfg.mesh_cell_m)
    configure_rendering(spec, cfg.size_px)
    bodies = {b.name: b for b in spec.bodies}
    for side in SIDES:
        link = bodies.get(f"{side}_wrist_yaw_link")
        if link is None:
            raise ConfigError(
                f"MJCF {path} has no body {side}_wrist_yaw_link; it must be a 29-DoF G1"
            )
        link.add_camera(
            name=f"{side}_wrist",
            pos=list(cfg.camera_pos_m),
            quat=_camera_quat(cfg.camera_pitch_deg),
            fovy=cfg.fovy_deg,
        )
    add_room(spec, Table(pos_m=cfg.table_pos_m, size_m=cfg.table_size_m) if cfg.table else None)
    return spec.compile()


class WristCameraScene:
    """The render-only G1 scene; :meth:`set_state` poses it, :meth:`render` draws one camera.

    Args:
        cfg: Scene settings.
    """

    def __init__(self, cfg: SceneConfig = SceneConfig()):
        ensure_gl()
        import mujoco

        self._mj = mujoco
        self.cfg = cfg
        self.model = build_scene(cfg)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self._base_adr = int(m.jnt_qposadr[free[0]]) if free else None
        self._renderer = mujoco.Renderer(m, height=cfg.size_px, width=cfg.size_px)
        self._opt = mujoco.MjvOption()
        if self._base_adr is not None:
            self.data.qpos[self._base_adr + 2] = 0.79  # standing height until the first state
        mujoco.mj_kinematics(m, self.data)

    def set_state(
        self, q: np.ndarray, base_pos_m: np.ndarray | None, base_quat: np.ndarray | None
    ) -> None:
        """Pose the robot: 29 joints (SDK order) [rad] and the base pose in the world (w, x, y, z).

        Without a base pose (a real robot's state) the base stays where it last was.
        """
        q = np.asarray(q, float)
        if q.shape != (NUM_JOINTS,):
            raise ConfigError(f"set_state needs {NUM_JOINTS} joint angles, got shape {q.shape}")
        d = self.data
        d.qpos[self._qadr] = q
        if self._base_adr is not None and base_pos_m is not None and base_quat is not None:
            d.qpos[self._base_adr : self._base_adr + 3] = base_pos_m
            d.qpos[self._base_adr + 3 : self._base_adr + 7] = base_quat
        self._mj.mj_kinematics(self.model, d)
        self._mj.mj_camlight(self.model, d)

    def render(self, side: str) -> np.ndarray:
        """RGB image (size, size, 3) uint8 of the ``side`` wrist camera at the current pose."""
        if side not in SIDES:
            raise ConfigError(
                f"camera side {side!r} does not exist; valid sides: {', '.join(SIDES)}"
            )
        self._renderer.update_scene(self.data, camera=f"{side}_wrist", scene_option=self._opt)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
