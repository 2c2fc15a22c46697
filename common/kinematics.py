"""Forward kinematics and Jacobians of the G1 keypoints: the one module that calls Pinocchio.

Configurations at this module's interface follow the project convention (ARCHITECTURE.md):

    q = [root_pos (3) [m], root_quat (w, x, y, z) (4), joints (29) in SDK order]   # 36-D

Pinocchio stores the free-flyer quaternion as (x, y, z, w); the conversion happens only
here (:meth:`G1Kinematics.to_pin` / :meth:`G1Kinematics.from_pin`). The tangent space
(35-D) is Pinocchio's: root linear and angular velocity in the *root (local) frame*,
then the 29 joint velocities in SDK order. The low-level methods used by the IK inner
loop (:meth:`linearize`, :meth:`integrate`, :meth:`difference`) take and return
Pinocchio-ordered configurations so that the loop converts nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from common.assets import g1_mjcf_path
from common.errors import FrameError
from common.g1 import JOINT_NAMES, K7, NUM_JOINTS, POS_LOWER, POS_UPPER, Keypoint, KeypointFrames
from common.geometry import quat_from_mat, transform_inv

__all__ = ["NQ", "NV", "G1Kinematics", "random_stance", "smooth_stance_trajectory"]

NQ = 7 + NUM_JOINTS  #: configuration size (36)
NV = 6 + NUM_JOINTS  #: tangent size (35)

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class G1Kinematics:
    """Keypoint kinematics of the G1 built once from the mjlab MJCF.

    Args:
        frames: Where each keypoint sits on the robot (parent MJCF frame and offset).
        mjcf_path: The MJCF to load; the cached mjlab G1 by default.

    Attributes:
        keypoints: All keypoints this instance knows (the K7 layout).
        lower, upper: Joint position limits [rad], SDK order, from the compiled model.
    """

    def __init__(self, frames: KeypointFrames | None = None, mjcf_path: str | None = None):
        frames = frames or KeypointFrames()
        path = str(mjcf_path or g1_mjcf_path())
        model = pin.buildModelFromMJCF(path)
        names = tuple(model.names[i] for i in range(2, model.njoints))
        if model.nq != NQ or names != JOINT_NAMES:
            raise FrameError(
                f"{path} is not the 29-DoF G1 in SDK order (nq={model.nq}, joints={names})"
            )
        self._frame_ids: dict[Keypoint, int] = {}
        for kp in K7:
            parent_name = frames.parent[kp]
            if not model.existFrame(parent_name):
                available = ", ".join(f.name for f in model.frames)
                raise FrameError(
                    f"keypoint {kp.value!r}: frame {parent_name!r} does not exist; available:"
                    f" {available}"
                )
            parent = model.frames[model.getFrameId(parent_name)]
            offset = pin.SE3(np.eye(3), frames.offset(kp))
            frame = pin.Frame(
                f"kp_{kp.value}",
                parent.parentJoint,
                model.getFrameId(parent_name),
                parent.placement * offset,
                pin.FrameType.OP_FRAME,
            )
            self._frame_ids[kp] = model.addFrame(frame, False)
        self.model = model
        self.data = model.createData()
        self.keypoints: tuple[Keypoint, ...] = K7
        self.lower = np.array(model.lowerPositionLimit[7:])
        self.upper = np.array(model.upperPositionLimit[7:])
        self.mjcf_path = path

    # ------------------------------------------------------------------ conventions
    @staticmethod
    def to_pin(q: np.ndarray) -> np.ndarray:
        """Project convention (wxyz root quaternion) to Pinocchio's (xyzw)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (NQ,):
            raise FrameError(f"a configuration has shape ({NQ},), got {q.shape}")
        out = q.copy()
        out[3:6] = q[4:7]
        out[6] = q[3]
        return out

    @staticmethod
    def from_pin(q_pin: np.ndarray) -> np.ndarray:
        """Pinocchio convention (xyzw root quaternion) to the project's (wxyz)."""
        out = np.array(q_pin, dtype=float)
        out[3] = q_pin[6]
        out[4:7] = q_pin[3:6]
        return out

    def frame_id(self, kp: Keypoint) -> int:
        """Pinocchio frame index of a keypoint's OP_FRAME."""
        try:
            return self._frame_ids[Keypoint(kp)]
        except (KeyError, ValueError):
            raise FrameError(
                f"unknown keypoint {kp!r}; available: {', '.join(k.value for k in K7)}"
            ) from None

    def frame_ids(self, keypoints: Sequence[Keypoint]) -> tuple[int, ...]:
        return tuple(self.frame_id(kp) for kp in keypoints)

    # ------------------------------------------------------------------ forward kinematics
    def keypoint_poses(self, q: np.ndarray, keypoints: Sequence[Keypoint] = K7) -> np.ndarray:
        """World poses (K, 4, 4) of ``keypoints`` for a 36-D configuration ``q`` (wxyz)."""
        q_pin = self.to_pin(q)
        q_pin[3:7] /= np.linalg.norm(q_pin[3:7])
        pin.framesForwardKinematics(self.model, self.data, q_pin)
        return np.stack([self.data.oMf[self.frame_id(kp)].homogeneous for kp in keypoints])

    def keypoint_poses_in_pelvis(
        self, q: np.ndarray, keypoints: Sequence[Keypoint] = K7
    ) -> np.ndarray:
        """Poses (K, 4, 4) of ``keypoints`` in the current pelvis frame (eq. rel_decode's T^pel)."""
        poses = self.keypoint_poses(q, (Keypoint.PELVIS, *keypoints))
        return transform_inv(poses[0]) @ poses[1:]

    def site_positions(self, q: np.ndarray, names: Sequence[str]) -> np.ndarray:
        """World positions (N, 3) of MJCF frames (sites, bodies) by name, for tests."""
        q_pin = self.to_pin(q)
        q_pin[3:7] /= np.linalg.norm(q_pin[3:7])
        pin.framesForwardKinematics(self.model, self.data, q_pin)
        out = []
        for name in names:
            if not self.model.existFrame(name):
                raise FrameError(f"frame {name!r} does not exist")
            out.append(self.data.oMf[self.model.getFrameId(name)].translation.copy())
        return np.array(out)

    # ---------------------------------------------------------- IK inner loop (Pinocchio order)
    def linearize(
        self,
        q_pin: np.ndarray,
        frame_ids: Sequence[int],
        pos_out: np.ndarray,
        rot_out: np.ndarray,
        jac_out: np.ndarray,
    ) -> None:
        """Poses and Jacobians of frames at ``q_pin`` (Pinocchio order), into preallocated arrays.

        Args:
            q_pin: Configuration in Pinocchio order (xyzw root quaternion).
            frame_ids: Frame indices (:meth:`frame_ids`).
            pos_out: (K, 3) world positions [m].
            rot_out: (K, 3, 3) world rotations.
            jac_out: (6K, 35) stacked frame Jacobians, LOCAL_WORLD_ALIGNED: rows 6k..6k+2
                map the tangent to the frame's world linear velocity, rows 6k+3..6k+5 to its
                world angular velocity.
        """
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q_pin)
        pin.updateFramePlacements(model, data)
        oMf = data.oMf
        for k, fid in enumerate(frame_ids):
            m = oMf[fid]
            pos_out[k] = m.translation
            rot_out[k] = m.rotation
            jac_out[6 * k : 6 * k + 6] = pin.getFrameJacobian(model, data, fid, _LWA)

    def forward(
        self, q_pin: np.ndarray, frame_ids: Sequence[int], pos_out: np.ndarray, rot_out: np.ndarray
    ) -> None:
        """Poses of frames at ``q_pin`` (Pinocchio order), no Jacobians."""
        pin.framesForwardKinematics(self.model, self.data, q_pin)
        oMf = self.data.oMf
        for k, fid in enumerate(frame_ids):
            m = oMf[fid]
            pos_out[k] = m.translation
            rot_out[k] = m.rotation

    def integrate(self, q_pin: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """q ⊕ dq on the configuration manifold (Pinocchio order)."""
        return pin.integrate(self.model, q_pin, dq)

    def difference(self, q0_pin: np.ndarray, q1_pin: np.ndarray) -> np.ndarray:
        """Tangent vector dq with q0 ⊕ dq = q1 (Pinocchio order)."""
        return pin.difference(self.model, q0_pin, q1_pin)

    def gravity(self, q_pin: np.ndarray) -> np.ndarray:
        """Generalized gravity g(q) (35-D tangent order) at ``q_pin`` (Pinocchio order): the
        joint torques [N m] (root: wrench) that hold the configuration still."""
        return pin.computeGeneralizedGravity(self.model, self.data, q_pin)

    @staticmethod
    def log3(rot: np.ndarray) -> np.ndarray:
        """Rotation vector [rad] of a rotation matrix."""
        return pin.log3(rot)

    # ------------------------------------------------------------------ configurations
    def configuration(
        self,
        joints: npt.ArrayLike,
        root_pos: npt.ArrayLike = (0.0, 0.0, 0.0),
        root_quat_wxyz: npt.ArrayLike = (1.0, 0.0, 0.0, 0.0),
    ) -> np.ndarray:
        """Assemble a 36-D configuration (project convention)."""
        return np.concatenate(
            [
                np.asarray(root_pos, float),
                np.asarray(root_quat_wxyz, float),
                np.asarray(joints, float),
            ]
        )

    def place_on_floor(self, q: np.ndarray, floor_z_m: float = 0.0) -> np.ndarray:
        """Shift the root vertically so that the lower foot keypoint sits at ``floor_z_m``."""
        feet = self.keypoint_poses(q, (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT))
        out = np.array(q, dtype=float)
        out[2] += floor_z_m - feet[:, 2, 3].min()
        return out

    def standing_configuration(self, knee_rad: float = 0.3) -> np.ndarray:
        """A symmetric standing pose with slightly bent knees, feet flat on z = 0, arms down."""
        j = np.zeros(NUM_JOINTS)
        for side in (0, 6):
            j[side + 0] = -knee_rad / 2  # hip pitch
            j[side + 3] = knee_rad  # knee
            j[side + 4] = -knee_rad / 2  # ankle pitch: foot flat with an upright pelvis
        j[18] = j[25] = 0.3  # elbows
        j[16], j[23] = 0.15, -0.15  # shoulder roll, away from the body
        return self.place_on_floor(self.configuration(j, (0.0, 0.0, 0.8)))

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        j = np.asarray(q)[7:]
        return bool(np.all(j >= POS_LOWER - tol) and np.all(j <= POS_UPPER + tol))


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_stance(
    kin: G1Kinematics, rng: np.random.Generator, crouch: float | None = None, max_tries: int = 50
) -> np.ndarray:
    """A random kinematically feasible G1 configuration with both feet flat on z = 0.

    For tests and benchmarks (no self-collision check). The crouch depth is drawn in
    [0, 1] (0: standing, 1: deep crouch, knee up to ~2.2 rad) unless given. The left leg
    is sampled, the root is rotated so that the left foot is flat (random yaw) and
    translated so that it stands on z = 0, then the right leg is solved (damped Newton
    on its 6 joints) for a flat right foot on z = 0 near where a mirrored leg would put
    it. Waist and arms are uniform in 90 % of their ranges. Draws that hit a limit or do
    not converge are rejected and drawn again.

    Returns:
        The 36-D configuration (project convention, wxyz).
    """
    lo, hi = POS_LOWER, POS_UPPER
    fr = kin.frame_id(Keypoint.RIGHT_FOOT)
    pos = np.zeros((1, 3))
    rot = np.zeros((1, 3, 3))
    jac = np.zeros((6, NV))
    for _ in range(max_tries):
        c = rng.uniform(0.0, 1.0) if crouch is None else crouch
        j = np.zeros(NUM_JOINTS)
        knee = np.clip(2.2 * c + rng.normal(0, 0.1), 0.0, 2.3)
        ankle = np.clip(-0.8 * c + rng.normal(0, 0.1), -0.8, 0.4)
        lean = rng.uniform(-0.3, 0.4)  # root pitch forward
        hip = -(knee + ankle) - lean
        j[0:6] = (
            hip,
            rng.uniform(-0.1, 0.3),
            rng.uniform(-0.3, 0.3),
            knee,
            ankle,
            rng.uniform(-0.15, 0.15),
        )
        j[6:12] = j[0:6] * (1, -1, -1, 1, 1, -1) + rng.normal(0, 0.03, 6)
        mid, half = (lo[12:] + hi[12:]) / 2, (hi[12:] - lo[12:]) / 2
        j[12:] = mid + rng.uniform(-0.9, 0.9, NUM_JOINTS - 12) * half
        j[12:15] *= 0.5  # waist: keep the torso within a plausible lean
        if np.any(j[:12] < lo[:12]) or np.any(j[:12] > hi[:12]):
            continue
        q = kin.configuration(j)
        # Root rotation that makes the left foot flat with a random heading.
        r_foot = kin.keypoint_poses(q, (Keypoint.LEFT_FOOT,))[0][:3, :3]
        r_root = _rotz(rng.uniform(-np.pi, np.pi)) @ r_foot.T
        q[3:7] = quat_from_mat(r_root)
        q = kin.place_on_floor(q)
        left = kin.keypoint_poses(q, (Keypoint.LEFT_FOOT,))[0]
        # Right foot target: flat, same heading, 0.2-0.3 m to the side of the left foot.
        side = -left[:3, 1] * rng.uniform(0.18, 0.3) + left[:3, 0] * rng.uniform(-0.1, 0.1)
        target_p = left[:3, 3] + side
        target_p[2] = left[2, 3]
        target_r = left[:3, :3]
        q_pin = kin.to_pin(q)
        ok = False
        for _it in range(60):
            kin.linearize(q_pin, (fr,), pos, rot, jac)
            err = np.concatenate([target_p - pos[0], kin.log3(target_r @ rot[0].T)])
            if np.linalg.norm(err) < 1e-10:
                ok = True
                break
            jl = jac[:, 12:18]
            step = jl.T @ np.linalg.solve(jl @ jl.T + 1e-6 * np.eye(6), err)
            q_pin[13:19] = np.clip(q_pin[13:19] + step, lo[6:12], hi[6:12])
        q = kin.from_pin(q_pin)
        if not ok or not kin.within_limits(q):
            continue
        feet = kin.keypoint_poses(q, (Keypoint.LEFT_FOOT, Keypoint.RIGHT_FOOT))
        if np.abs(feet[:, 2, 3]).max() > 1e-8 or np.abs(feet[:, 2, 2] - 1.0).max() > 1e-10:
            continue
        if np.linalg.norm(feet[0, :3, 3] - feet[1, :3, 3]) < 0.12:
            continue
        return q
    raise FrameError(f"no feasible stance found in {max_tries} draws")


def smooth_stance_trajectory(
    kin: G1Kinematics, n: int, dt_s: float = 1 / 90, seed: int = 0
) -> np.ndarray:
    """A smooth, kinematically feasible trajectory (n, 36) with both feet flat on z = 0.

    For tests and benchmarks. The legs are mirror-symmetric and move in pitch only (hip,
    knee, ankle), so with the root pitched to keep the feet level both feet stay flat on
    the floor: the robot crouches from standing (knee 0.2 rad) to deep (knee ~1.9 rad) and
    back every 4 s, while the root turns and drifts slowly and the waist and both arms
    follow sums of sinusoids (0.1-0.4 Hz) within 70 % of their ranges. Sampled every
    ``dt_s`` [s].
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt_s
    mid, half = (POS_LOWER + POS_UPPER) / 2, (POS_UPPER - POS_LOWER) / 2
    freq = rng.uniform(0.1, 0.4, (2, NUM_JOINTS))
    phase = rng.uniform(0, 2 * np.pi, (2, NUM_JOINTS))
    out = np.zeros((n, NQ))
    for i, ti in enumerate(t):
        c = 0.5 - 0.5 * np.cos(2 * np.pi * ti / 4.0)  # crouch depth in [0, 1]
        knee = 0.2 + 1.7 * c
        ankle = -0.1 - 0.6 * c
        lean = 0.25 * c
        hip = -(knee + ankle) - lean
        j = mid + 0.7 * half * 0.5 * (
            np.sin(2 * np.pi * freq[0] * ti + phase[0])
            + np.sin(2 * np.pi * freq[1] * ti + phase[1])
        )
        j[12:15] *= 0.5
        j[0:12] = 0.0
        j[[0, 6]] = hip
        j[[3, 9]] = knee
        j[[4, 10]] = ankle
        yaw = 0.3 * np.sin(2 * np.pi * 0.05 * ti)
        r_root = _rotz(yaw) @ np.array(
            [[np.cos(lean), 0, np.sin(lean)], [0, 1, 0], [-np.sin(lean), 0, np.cos(lean)]]
        )
        root = (0.1 * np.sin(2 * np.pi * 0.07 * ti), 0.05 * np.sin(2 * np.pi * 0.05 * ti), 0.8)
        out[i] = kin.place_on_floor(kin.configuration(j, root, quat_from_mat(r_root)))
    return out
