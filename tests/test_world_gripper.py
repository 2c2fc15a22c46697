"""The UMI-style gripper asset and its fisheye wrist camera, in real MuJoCo."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from common.errors import ConfigError  # noqa: E402
from world import ObjectSpec, add_floor, add_lights, add_object, configure_grasping  # noqa: E402
from world.camera import WristCamera  # noqa: E402
from world.fisheye import FisheyeLens  # noqa: E402
from world.gripper import STROKE_M, Gripper, add_gripper  # noqa: E402
from world.tasks import available_tasks, make_task  # noqa: E402

#: The gripper pointing down: its x (approach) along the world's -z, jaws along y.
DOWN = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)


def _free_gripper_scene(obj: ObjectSpec | None = None, tcp_z_m: float = 0.5):
    spec = mujoco.MjSpec()
    configure_grasping(spec)
    add_lights(spec)
    add_floor(spec)
    add_gripper(spec.worldbody, spec, "right", (0.0, 0.0, tcp_z_m), DOWN, free=True)
    if obj is not None:
        add_object(spec.worldbody, obj, (0.0, 0.0, obj.half_height_m))
    m = spec.compile()
    return m, mujoco.MjData(m)


@pytest.mark.parametrize("width", [0.0, 0.02, 0.055, STROKE_M, 0.12])
def test_width_command_sets_the_fingers(width):
    m, d = _free_gripper_scene()
    g = Gripper(m, "right")
    g.command(d, width)
    mujoco.mj_step(m, d, nstep=1000)
    mujoco.mj_forward(m, d)
    want = min(width, STROKE_M)
    assert g.width_m(d) == pytest.approx(want, abs=1e-3)
    qa, qb = (
        d.qpos[m.jnt_qposadr[m.joint("right_finger_a").id]],
        d.qpos[m.jnt_qposadr[m.joint("right_finger_b").id]],
    )
    assert qa == pytest.approx(qb, abs=1e-4)  # the coupling
    tip_a = d.site_xpos[m.site("right_fingertip_a").id]
    tip_b = d.site_xpos[m.site("right_fingertip_b").id]
    body = m.body("right_gripper").id
    jaw_axis = d.xmat[body].reshape(3, 3)[:, 1]  # the gripper's y
    np.testing.assert_allclose(tip_a - tip_b, jaw_axis * g.width_m(d), atol=1e-6)
    np.testing.assert_allclose(g.fingertip_midpoint_m(d), d.xpos[body], atol=1e-9)  # TCP
    np.testing.assert_allclose(d.xpos[body], [0.0, 0.0, 0.5], atol=1e-4)  # held by the weld


def test_set_width_places_the_fingers_without_physics():
    m, d = _free_gripper_scene()
    g = Gripper(m, "right")
    g.set_width(d, 0.07)
    assert g.width_m(d) == pytest.approx(0.07) and d.ctrl[m.actuator("right_gripper").id] == 0.07
    with pytest.raises(ConfigError, match="valid sides"):
        add_gripper(mujoco.MjSpec().worldbody, mujoco.MjSpec(), "middle")
    with pytest.raises(ConfigError, match="no left gripper"):
        Gripper(m, "left")


def hold_trial(obj: ObjectSpec, lift_m: float = 0.2, hold_s: float = 5.0) -> tuple[float, float]:
    """Grasp ``obj`` from above with the free gripper, lift it, hold it.

    Returns:
        (how far the object rose [m], its slip relative to the TCP during lift and hold [m]).
    """
    tcp_z = max(obj.half_height_m, 0.025)  # the pad tips, 2 cm beyond the TCP, clear the floor
    m, d = _free_gripper_scene(obj, tcp_z)
    g = Gripper(m, "right")
    body, mocap = m.body(obj.name).id, g.mocap_id
    g.set_width(d, STROKE_M)
    mujoco.mj_forward(m, d)
    mujoco.mj_step(m, d, nstep=int(0.3 / m.opt.timestep))  # settle open
    g.command(d, 0.0)
    mujoco.mj_step(m, d, nstep=int(0.7 / m.opt.timestep))  # squeeze
    z0 = float(d.xpos[body][2])
    rel0 = d.xpos[body] - g.fingertip_midpoint_m(d)
    n = int(1.0 / m.opt.timestep)
    for k in range(n):  # lift in 1 s, minimum jerk
        s = (k + 1) / n
        d.mocap_pos[mocap][2] = tcp_z + lift_m * (10 * s**3 - 15 * s**4 + 6 * s**5)
        mujoco.mj_step(m, d)
    mujoco.mj_step(m, d, nstep=int(hold_s / m.opt.timestep))
    rel1 = d.xpos[body] - g.fingertip_midpoint_m(d)
    return float(d.xpos[body][2] - z0), float(np.linalg.norm(rel1 - rel0))


_PRIMITIVES = (
    ObjectSpec("block", "box", (0.03, 0.025, 0.03), (0.8, 0.2, 0.2, 1), mass_kg=0.2),
    ObjectSpec("can", "cylinder", (0.03, 0.05), (0.2, 0.2, 0.8, 1), mass_kg=0.3),
    ObjectSpec("ball", "sphere", (0.035,), (0.2, 0.8, 0.2, 1), mass_kg=0.1),
)
_TASK_OBJECTS = tuple(dict.fromkeys(o for t in available_tasks() for o in make_task(t).objects))


@pytest.mark.parametrize("obj", _PRIMITIVES + _TASK_OBJECTS, ids=lambda o: o.name)
def test_free_gripper_lifts_and_holds(obj):
    """Every free object of every task, and one of each primitive shape."""
    rose, slip = hold_trial(obj)
    assert rose > 0.19 and slip < 0.01, f"{obj.name}: rose {rose:.3f} m, slipped {slip:.4f} m"


def test_free_gripper_without_squeeze_lifts_nothing():
    """The hold comes from the grip: an open gripper leaves the object on the floor."""
    obj = ObjectSpec("block", "box", (0.03, 0.025, 0.03), (0.8, 0.2, 0.2, 1), mass_kg=0.2)
    m, d = _free_gripper_scene(obj, 0.03)
    g = Gripper(m, "right")
    g.set_width(d, STROKE_M)
    for k in range(500):
        d.mocap_pos[g.mocap_id][2] = 0.03 + 0.2 * (k + 1) / 500
        mujoco.mj_step(m, d)
    assert d.xpos[m.body("block").id][2] < 0.04


def _marker_pixel(img: np.ndarray) -> np.ndarray:
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.sum() > 3, "marker not in view"
    v, u = np.nonzero(red)
    return np.array([u.mean() + 0.5, v.mean() + 0.5])


@pytest.mark.parametrize("off_axis_deg", [0.0, 30.0, 60.0])
def test_fisheye_image_follows_the_equidistant_model(off_axis_deg):
    """A marker at a known direction lands where cv2.fisheye (K, D = 0) projects it."""
    import cv2

    spec = mujoco.MjSpec()
    add_gripper(spec.worldbody, spec, "left", (0.0, 0.0, 1.0), free=True)
    m0 = spec.compile()
    d0 = mujoco.MjData(m0)
    mujoco.mj_forward(m0, d0)
    cam = m0.camera("left_wrist").id
    cam_pos, cam_rot = d0.cam_xpos[cam].copy(), d0.cam_xmat[cam].reshape(3, 3).copy()
    a = np.radians(off_axis_deg)  # off axis towards the image's upper right
    ray_cam = np.array([np.sin(a) * np.cos(0.6), np.sin(a) * np.sin(0.6), -np.cos(a)])
    target = cam_pos + cam_rot @ ray_cam * 0.5
    spec.add_material(name="glow", rgba=[1, 0, 0, 1], emission=1.0)
    spec.worldbody.add_geom(
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[0.012, 0, 0],
        pos=list(target),
        material="glow",
        contype=0,
        conaffinity=0,
    )
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    lens = FisheyeLens()
    camera = WristCamera(m, lens)
    try:
        img = camera.render(d, "left")
    finally:
        camera.close()
    assert img.shape == (224, 224, 3)
    p_cv = ray_cam * np.array([1.0, -1.0, -1.0])  # OpenCV camera axes: x right, y down, z ahead
    proj, _ = cv2.fisheye.projectPoints(
        p_cv.reshape(1, 1, 3), np.zeros(3), np.zeros(3), lens.camera_matrix, np.zeros(4)
    )
    np.testing.assert_allclose(_marker_pixel(img), proj.reshape(2), atol=1.5)


def test_lens_rejects_a_field_of_view_wider_than_its_render():
    with pytest.raises(ConfigError, match="exceeds"):
        FisheyeLens(fov_deg=160.0, render_fovy_deg=140.0)
