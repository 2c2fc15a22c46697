"""Task definitions: seeded instances, one world for robot and demonstrator, predicates."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.errors import ConfigError
from world.g1_sim import SimConfig, build_model
from world.gripper import STROKE_M, Gripper
from world.scene import demo_scene
from world.tasks import available_tasks, make_task


def _demo(name: str, seed: int):
    task = make_task(name)
    m = demo_scene(task, task.sample(seed)).compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return task, m, d


def _set_free(m, d, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    adr = m.jnt_qposadr[m.body(body).jntadr[0]]
    d.qpos[adr : adr + 3] = pos
    d.qpos[adr + 3 : adr + 7] = quat
    d.qvel[m.jnt_dofadr[m.body(body).jntadr[0]] : m.jnt_dofadr[m.body(body).jntadr[0]] + 6] = 0


def test_registry_lists_tasks_and_rejects_unknown():
    assert "pick_place" in available_tasks()
    with pytest.raises(ConfigError, match="available tasks: .*pick_place"):
        make_task("juggle")


TASKS = ("bimanual", "deliver", "pick_place", "throw", "under_table")


def test_all_five_tasks_are_registered():
    assert available_tasks() == TASKS


@pytest.mark.parametrize("name", TASKS)
def test_same_seed_same_instance_in_both_worlds(name):
    task = make_task(name)
    a, b, c = task.sample(3), task.sample(3), task.sample(4)
    assert a == b and a != c
    assert {p.name for p in a.placements} == {o.name for o in (*task.fixtures, *task.objects)}
    robot = build_model(SimConfig(task=name, task_seed=3))
    rd = mujoco.MjData(robot)
    mujoco.mj_kinematics(robot, rd)
    _, m, d = _demo(name, 3)
    _, m2, d2 = _demo(name, 3)
    np.testing.assert_array_equal(d.qpos, d2.qpos)
    for p in a.placements:  # the same poses in the robot's world and the demonstrator's
        np.testing.assert_allclose(rd.xpos[robot.body(p.name).id], p.pos_m, atol=1e-12)
        np.testing.assert_allclose(d.xpos[m.body(p.name).id], p.pos_m, atol=1e-12)


@pytest.mark.parametrize("name", TASKS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_instance_rests_on_its_table_and_is_not_yet_solved(name, seed):
    task, m, d = _demo(name, seed)
    start = {o.name: d.xpos[m.body(o.name).id].copy() for o in task.objects}
    mujoco.mj_step(m, d, nstep=int(1.0 / m.opt.timestep))
    for name_, p0 in start.items():  # no object starts inside another or in the air
        assert np.linalg.norm(d.xpos[m.body(name_).id] - p0) < 0.01, name_
    assert not task.success(m, d)


def test_sampling_reports_a_region_too_small():
    from world.tasks.base import Region
    from world.tasks.pick_place import PickPlace

    class Crowded(PickPlace):  # everything in one 1 cm square
        regions = {
            o.name: Region("table", (0.4, 0.41), (0.0, 0.01))
            for o in (*PickPlace.fixtures, *PickPlace.objects)
        }

    with pytest.raises(ConfigError, match="no free spot"):
        Crowded().sample(0)


def test_pick_place_predicate_on_constructed_states():
    task, m, d = _demo("pick_place", 0)
    plate = d.xpos[m.body("plate").id].copy()
    bread_h = task.objects[0].half_height_m
    on_plate = plate + [0.0, 0.0, 0.008 + bread_h + 0.002]
    # Placed and released: true once it has settled.
    _set_free(m, d, "bread", on_plate)
    mujoco.mj_step(m, d, nstep=250)
    assert task.success(m, d)
    # Moving fast over the plate: not placed.
    d.qvel[m.jnt_dofadr[m.body("bread").jntadr[0]]] = 0.5
    mujoco.mj_forward(m, d)
    assert not task.success(m, d)
    # Beside the plate on the table: false.
    _set_free(m, d, "bread", plate + [0.0, -0.16, bread_h - 0.008])
    mujoco.mj_step(m, d, nstep=250)
    assert not task.success(m, d)
    # On the plate but still in the closed gripper: false (not released).
    _set_free(m, d, "bread", on_plate)
    g = Gripper(m, "right")
    down = np.array([np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0])  # x down, jaws along y
    g.place(d, on_plate, down)
    g.set_width(d, STROKE_M)
    mujoco.mj_forward(m, d)
    g.command(d, 0.0)
    mujoco.mj_step(m, d, nstep=250)
    bread_w = 2 * task.objects[0].size_m[1]  # across its narrow axis, along the jaws
    assert bread_w - 0.005 < g.width_m(d) < bread_w  # squeezing the bread
    assert not task.success(m, d)
    g.command(d, STROKE_M)  # let go: placed
    mujoco.mj_step(m, d, nstep=250)
    assert task.success(m, d)


def _settle(m, d, body: str, pos, quat=(1.0, 0.0, 0.0, 0.0), seconds: float = 0.6) -> None:
    """Put a free object at a pose, at rest, and let the physics settle it."""
    _set_free(m, d, body, pos, quat)
    mujoco.mj_step(m, d, nstep=int(seconds / m.opt.timestep))


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def _box_frame(task, seed: int = 0):
    """Centre of the task's container's floor (world), its yaw and its rotation, from the
    instance."""
    box = task.container
    p = task.sample(seed).placement(box.name)
    c, s = np.cos(p.yaw_rad), np.sin(p.yaw_rad)
    floor = np.array(p.pos_m) - [0.0, 0.0, box.half_height_m - box.wall_m]
    return floor, p.yaw_rad, np.array([[c, -s], [s, c]])


def test_bimanual_predicate():
    task, m, d = _demo("bimanual", 0)
    floor, yaw, rot = _box_frame(task)
    q = _yaw_quat(yaw)  # the capsules along the basket's x
    _settle(m, d, "eggplant", floor + [*(rot @ [0.0, -0.05]), 0.03], q)
    assert not task.success(m, d)  # the cucumber is still on the table
    _settle(m, d, "cucumber", floor + [*(rot @ [0.0, 0.05]), 0.03], q)
    assert task.success(m, d)
    _settle(m, d, "eggplant", floor + [*(rot @ [0.0, 0.3]), 0.0])  # back on the table
    assert not task.success(m, d)


@pytest.mark.parametrize(
    "name, inside_z_m, outside",
    [
        # Released on the floor beside the target: false.
        ("throw", 0.04, lambda floor: floor + [0.0, 0.4, 0.03]),
        # Still on the table: false.
        ("under_table", 0.035, lambda floor: [0.45, -0.2, 0.72 + 0.031]),
    ],
)
def test_one_object_container_predicate(name, inside_z_m, outside):
    """The task's one object settled on its container's floor: true; ``outside(floor)``: false."""
    task, m, d = _demo(name, 0)
    floor, _, _ = _box_frame(task)
    (obj,) = task.objects
    _settle(m, d, obj.name, floor + [0.0, 0.0, inside_z_m])
    assert task.success(m, d)
    _settle(m, d, obj.name, outside(floor))
    assert not task.success(m, d)


def test_deliver_predicate():
    from world.tasks.deliver import CUP, TABLE_A, TABLE_B

    task, m, d = _demo("deliver", 0)
    x, y, top = TABLE_B.pos_m
    _settle(m, d, "cup", [x, y, top + CUP.half_height_m + 0.002])
    assert task.success(m, d)
    side = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # lying on its side
    _settle(m, d, "cup", [x, y, top + CUP.size_m[0] + 0.002], side)
    assert not task.success(m, d)
    xa, ya, top_a = TABLE_A.pos_m
    _settle(m, d, "cup", [xa, ya, top_a + CUP.half_height_m + 0.002])
    assert not task.success(m, d)
