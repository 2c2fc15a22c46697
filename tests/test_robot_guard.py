"""The robot bridge's command guard: unit tests on constructed commands, then the bridge
on a real bus with the simulated G1 and the live controller while a second publisher
sends bad commands, and the e-stop latch."""

from __future__ import annotations

import time

import numpy as np
import pytest

from benchmarks.bridge_guard import Rig, counters, delta, modes
from common.errors import ConfigError
from common.g1 import DEFAULT_JOINT_POS, NUM_JOINTS, POS_LOWER, POS_UPPER
from common.messages import JointCommand, SafetyCommand, now_ns
from services.controller import SafetyConfig
from services.robot.guard import CommandGuard, GuardConfig
from tests.samples import joint_command
from tracking.twist2 import TWIST2_KD, TWIST2_KP
from world.g1_sim import SimConfig

MS = 1_000_000


def cmd(
    seq: int,
    stamp_ns: int,
    q=DEFAULT_JOINT_POS,
    kp=TWIST2_KP,
    kd=TWIST2_KD,
    source: str = "controller",
) -> JointCommand:
    return joint_command(stamp_ns, q, kp, kd, seq=seq, source=source)


def step_1rad(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q moved by 1 rad on every joint whose limits leave room for it (and that mask)."""
    up, down = q + 1.0 < POS_UPPER, q - 1.0 > POS_LOWER
    return np.where(up, q + 1.0, np.where(down, q - 1.0, q)), up | down


# ============================================================================ unit tests


def test_legitimate_commands_pass_unchanged():
    guard = CommandGuard()
    t = 10**18
    damping = cmd(1, t, kp=np.zeros(NUM_JOINTS), kd=np.full(NUM_JOINTS, SafetyConfig().damping_kd))
    assert guard.check(damping, t) is damping
    for k in range(2, 6):  # tracker gains, moving 0.05 rad per command
        c = cmd(k, t + k * 20 * MS, q=DEFAULT_JOINT_POS + 0.05 * k)
        assert guard.check(c, t + k * 20 * MS + 3 * MS) is c
    assert guard.accepted == 5 and not guard.rejected and guard.clamped == 0
    # The caps sit above every gain a legitimate controller sends (TWIST2, the sim's hold gains).
    cfg = GuardConfig()
    assert np.all(np.asarray(cfg.kp_max) >= 1.5 * TWIST2_KP)
    assert np.all(np.asarray(cfg.kd_max) >= np.maximum(1.5 * TWIST2_KD, SafetyConfig().damping_kd))
    assert np.all(np.asarray(cfg.kp_max) >= SimConfig().hold_kp) and np.all(
        np.asarray(cfg.kd_max) >= SimConfig().hold_kd
    )


@pytest.mark.parametrize(
    "reason, make",
    [
        ("stale", lambda t: cmd(2, t - 51 * MS)),
        ("stale", lambda t: cmd(2, t - 20 * 60 * 1000 * MS)),  # a 20-minute-old replayed command
        ("future", lambda t: cmd(2, t + 21 * MS)),
        ("future", lambda t: cmd(2, t + 3600 * 1000 * MS)),  # a laptop clock an hour ahead
        ("foreign", lambda t: cmd(2, t, source="replay")),
        ("foreign", lambda t: cmd(2, t, source="")),
        ("sequence", lambda t: cmd(1, t)),
        ("sequence", lambda t: cmd(0, t)),
    ],
)
def test_each_rejection_is_counted_and_not_applied(reason, make):
    guard = CommandGuard()
    t = 10**18
    first = cmd(1, t - 10 * MS)
    assert guard.check(first, t - 5 * MS) is first
    assert guard.check(make(t), t) is None
    assert dict(guard.rejected) == {reason: 1} and guard.accepted == 1
    if reason == "sequence":  # two senders claim the controller: neither is trusted for contest_s
        assert (
            guard.contested(t + 21 * MS) and guard.check(cmd(2, t + 20 * MS), t + 21 * MS) is None
        )
        assert guard.rejected["contested"] == 1
        t += int(GuardConfig().contest_s * 1e9)
    nxt = cmd(2, t + 20 * MS)  # the guard's state was not moved by the rejected command
    assert guard.check(nxt, t + 21 * MS) is nxt


def test_estop_refuses_everything_until_cleared():
    guard = CommandGuard()
    t = 10**18
    guard.estop = True
    assert guard.check(cmd(1, t), t) is None and guard.check(cmd(2, t, source="x"), t) is None
    assert dict(guard.rejected) == {"estop": 2}
    guard.estop = False
    assert guard.check(cmd(3, t), t) is not None


def test_sequence_restart_only_after_a_quiet_gap():
    cfg = GuardConfig(seq_reset_s=0.5)
    guard = CommandGuard(cfg)
    t = 10**18
    for k in range(1, 101):
        assert guard.check(cmd(k, t + k * 20 * MS), t + k * 20 * MS) is not None
    t_last = t + 100 * 20 * MS
    # A seq 1 while the stream is live is a second sender: refused, the identity contested ...
    assert guard.check(cmd(1, t_last + 400 * MS), t_last + 400 * MS) is None
    assert guard.rejected["sequence"] == 1
    assert guard.check(cmd(1, t_last + 510 * MS), t_last + 510 * MS) is None
    assert guard.rejected["contested"] == 1
    # ... and, with commands still arriving through the contest, a lower seq after it is
    # contested again: an interleaving spoofer never looks like a restart.
    t_c, contest_end = t_last + 510 * MS, t_last + 400 * MS + int(cfg.contest_s * 1e9)
    while t_c + 20 * MS < contest_end:
        t_c += 20 * MS
        assert guard.check(cmd(101, t_c), t_c) is None
    t_c = contest_end + 10 * MS
    assert guard.check(cmd(50, t_c), t_c) is None and guard.rejected["sequence"] == 2
    # A restarted controller (seq 1 after the stream was quiet for seq_reset_s) is taken; its
    # seq then counts from there.
    t_r = t_c + int(cfg.contest_s * 1e9) + 510 * MS
    assert guard.check(cmd(1, t_r), t_r) is not None
    assert guard.check(cmd(2, t_r + 20 * MS), t_r + 20 * MS) is not None
    assert guard.check(cmd(100, t_r + 30 * MS), t_r + 30 * MS) is not None
    assert guard.check(cmd(3, t_r + 50 * MS), t_r + 50 * MS) is None


def test_clamps_limits_gains_and_step():
    cfg = GuardConfig(max_step_rad=0.25)
    guard = CommandGuard(cfg)
    t = 10**18
    q0 = np.array(DEFAULT_JOINT_POS)
    guard.set_reference(q0)
    # Out of the joint limits on every joint: into the limits, then at most one step from q0.
    out = guard.check(cmd(1, t, q=POS_UPPER + 1.0), t)
    assert out is not None and guard.clamps["q_limit"] == 1 and guard.clamps["step"] == 1
    np.testing.assert_allclose(out.q_des, np.minimum(POS_UPPER, q0 + 0.25))
    assert np.all(out.q_des <= POS_UPPER) and np.all(np.abs(out.q_des - q0) <= 0.25 + 1e-12)
    # 10x gains: capped per joint.
    q1 = out.q_des
    out = guard.check(cmd(2, t, q=q1, kp=10 * TWIST2_KP, kd=10 * TWIST2_KD), t)
    assert out is not None
    np.testing.assert_array_equal(out.kp, cfg.kp_max)
    np.testing.assert_array_equal(out.kd, np.minimum(10 * TWIST2_KD, cfg.kd_max))
    assert np.all(out.kp < 10 * TWIST2_KP) and guard.clamps["kp"] == 1 and guard.clamps["kd"] == 1
    np.testing.assert_array_equal(out.q_des, q1)
    # A 1 rad step from the last applied q_des on every joint with room for it: 0.25 rad of it.
    q_step, room = step_1rad(q1)
    assert room.sum() >= 20
    out = guard.check(cmd(3, t, q=q_step), t)
    assert out is not None
    np.testing.assert_allclose(np.abs(out.q_des - q1), np.where(room, 0.25, 0.0))
    assert guard.clamps["step"] == 2 and guard.clamped == 3
    assert guard.clamps_text() == "q_limit=1,kp=1,kd=1,step=2"
    assert not guard.rejected


def test_bad_config_is_a_clear_error():
    with pytest.raises(ConfigError, match="kp_max"):
        GuardConfig(kp_max=(1.0,) * 3)
    with pytest.raises(ConfigError, match="damping_kd"):
        GuardConfig(damping_kd=50.0)
    with pytest.raises(ConfigError, match="max_age_s"):
        GuardConfig(max_age_s=0)


# ============================================================================ on the bus


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """Bridge (sim) + TWIST2 controller + standing reference, active, and a monitor."""
    rig = Rig(tmp_path_factory.mktemp("guard"))
    try:
        rig.wait_active()
        yield rig
    finally:
        rig.close()


def test_second_publisher_is_never_applied_as_sent(live):
    """Acceptance 1: stale, future and foreign commands are rejected by reason while the live
    controller's commands keep being applied; a second sender on the controller's identity
    (a seq behind it, or out-of-limit, 10x-gain and 1 rad-step commands spoofing its next
    seq) gets at most its first command applied, clamped, then the identity is contested:
    both refused, the standby holds the robot, and the live controller is applied again
    once the spoofer has been quiet for contest_s."""
    n = 5
    t0 = time.perf_counter()
    c0 = counters(live.beat("robot", after=t0))
    for kind in ("stale", "future", "foreign"):
        live.send_bad(kind, n, rate_hz=10.0)
    t1 = time.perf_counter()
    beat = live.beat("robot", after=t1 + 0.05)
    d = delta(c0, counters(beat))
    assert d["rejected_foreign"] == n and d["rejected_future"] == n and d["rejected_stale"] >= n
    assert "rejected_sequence" not in d and "rejected_contested" not in d and "clamped" not in d
    assert beat["info"]["command_source"] == "controller" and beat["rates_hz"]["command"] > 40
    # The controller's own faults on a loaded 2-core host (a late state or reference) may
    # hold it for a few ticks; what the rogue commands must never do is stop it.
    m = modes(live.ticks(), t0, t1)
    assert m.get("active", 0.0) >= 0.8 and "damping" not in m, m

    for kind in ("sequence", "limit", "gains", "step"):
        c1 = counters(live.beat("robot", after=time.perf_counter()))
        t2 = time.perf_counter()
        live.send_bad(kind, n, rate_hz=10.0)
        t3 = time.perf_counter()
        d = delta(c1, counters(live.beat("robot", after=t3 + 0.05)))
        assert d.get("rejected_sequence", 0) >= 1 and d.get("rejected_contested", 0) >= n - 1, (
            kind,
            d,
        )
        assert d.get("clamped", 0) <= 2, (
            kind,
            d,
        )  # the spoofs before the first repeated seq, each clamped
        assert d.get("standby_takeovers", 0) >= 1, (kind, d)
        time.sleep(GuardConfig().contest_s + 0.5)
        after = live.beat("robot", after=time.perf_counter())
        assert after["info"]["command_source"] == "controller" and not after["info"]["standby"], (
            kind,
            after,
        )
        assert live.min_z(t2, time.perf_counter()) > 0.5, kind
    assert live.beat("controller")["state"] == "active"
    assert not beat["info"]["estop"] and not beat["info"]["damping"]


def test_estop_latches_damping_and_refuses_commands_until_rearm(live):
    t0 = time.perf_counter()
    live.safety.put(SafetyCommand(stamp_ns=now_ns(), action="estop", reason="test"))
    first = live.beat("robot", after=t0 + 0.05)
    later = live.beat("robot", after=time.perf_counter() + 0.3)
    assert (
        first["info"]["estop"] and first["info"]["damping"] and "estop_latency_ms" in first["info"]
    )
    assert later["info"]["commands"] == first["info"]["commands"]  # nothing applied while latched
    assert later["errors"]["guard_estop"] > first["errors"].get(
        "guard_estop", 0
    )  # the live commands refused
    t1 = time.perf_counter()
    live.safety.put(SafetyCommand(stamp_ns=now_ns(), action="rearm", reason="test"))
    after = live.beat("robot", after=t1 + 0.3)
    assert not after["info"]["estop"] and not after["info"]["damping"]
    assert after["info"]["commands"] > later["info"]["commands"]
