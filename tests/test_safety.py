"""The safety state machine: transitions, and a property test on garbage input."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.g1 import DEFAULT_JOINT_POS, NUM_JOINTS, POS_LOWER, POS_UPPER
from services.controller.safety import Fault, Mode, SafetyConfig, SafetyOutput, SafetySupervisor
from tracking.twist2 import TWIST2_KD, TWIST2_KP

Q0 = np.asarray(DEFAULT_JOINT_POS)


def _run(
    sup: SafetySupervisor, n: int, faults: set[Fault] | frozenset[Fault] = frozenset(), q=Q0
) -> SafetyOutput:
    out = None
    for _ in range(n):
        out = sup.update(faults, q, Q0, TWIST2_KP, TWIST2_KD)
    assert out is not None  # n >= 1
    return out


def test_start_ramp_active_hold_damping():
    sup = SafetySupervisor(SafetyConfig(ramp_s=0.2, hold_timeout_s=0.1, start_ticks=3), dt_s=0.02)
    out = sup.update({Fault.REFERENCE_STALE}, None, Q0, TWIST2_KP, TWIST2_KD, inputs_ready=False)
    assert out.mode is Mode.DAMPING and out.q_des is None  # nothing sent before the first ramp
    out = _run(sup, 2)
    assert (
        out.mode is Mode.DAMPING and out.q_des is None
    )  # inputs fresh, but not for start_ticks yet
    out = _run(sup, 1)
    assert out.mode is Mode.RAMP
    out = _run(sup, 10)
    assert out.mode is Mode.ACTIVE
    out = _run(sup, 1, {Fault.FALL})
    assert out.mode is Mode.HOLD
    out = _run(sup, 5)
    assert out.mode is Mode.DAMPING and np.all(out.kp == 0) and np.all(out.kd > 0)
    assert _run(sup, 20).mode is Mode.DAMPING  # latched
    sup.rearm()
    assert _run(sup, 3).mode is Mode.RAMP


def test_start_needs_consecutive_ready_ticks():
    sup = SafetySupervisor(SafetyConfig(start_ticks=4), dt_s=0.02)
    for _ in range(5):  # a flickering stream never starts the robot
        _run(sup, 3)
        _run(sup, 1, {Fault.STATE_STALE})
    assert sup.mode is Mode.DAMPING and not sup.started
    _run(sup, 4)
    assert sup.mode is Mode.RAMP


def test_transient_stale_state_during_ramp_recovers():
    """Measured on the bus: a 60-80 ms stall of state and reference mid-ramp used to be
    read as a non-finite tracker output (the tracker could not run), latched, and the G1
    collapsed in damping. A stale input is recoverable; the held pose is the last command."""
    sup = SafetySupervisor(
        SafetyConfig(ramp_s=1.0, hold_timeout_s=2.0, start_ticks=1, recover_ticks=3), dt_s=0.02
    )
    _run(sup, 10)
    assert sup.mode is Mode.RAMP
    assert sup.last_q_des is not None
    held = sup.last_q_des.copy()
    for _ in range(4):  # the tracker cannot run: no state, no reference
        out = sup.update(
            {Fault.STATE_STALE, Fault.REFERENCE_STALE},
            None,
            None,
            TWIST2_KP,
            TWIST2_KD,
            inputs_ready=False,
        )
        assert out.mode is Mode.HOLD
        np.testing.assert_array_equal(out.q_des, held)
        assert np.all(out.kp > 0)  # held stiffly, not damped
    assert Fault.NONFINITE not in sup.hold_faults
    _run(sup, 3)
    assert sup.mode is Mode.RAMP and sup.transitions[-1][3] == "recovered"
    _run(sup, int(SafetyConfig().recover_ramp_s / 0.02))
    assert sup.mode is Mode.ACTIVE and not sup.latched


def test_tracker_without_output_and_without_cause_is_a_fault():
    sup = SafetySupervisor(SafetyConfig(ramp_s=0.02, start_ticks=1), dt_s=0.02)
    _run(sup, 3)
    assert sup.mode is Mode.ACTIVE
    sup.update(set(), None, Q0, TWIST2_KP, TWIST2_KD)
    assert sup.mode is Mode.HOLD and Fault.NONFINITE in sup.hold_faults


def test_stale_reference_recovers_other_faults_do_not():
    sup = SafetySupervisor(
        SafetyConfig(ramp_s=0.02, hold_timeout_s=10, recover_ticks=3, start_ticks=1), dt_s=0.02
    )
    _run(sup, 3)
    assert sup.mode is Mode.ACTIVE
    _run(sup, 1, {Fault.REFERENCE_STALE})
    assert sup.mode is Mode.HOLD
    _run(sup, 4)
    assert sup.mode in (Mode.RAMP, Mode.ACTIVE)
    _run(sup, 3)
    _run(sup, 1, {Fault.JOINT_LIMIT})
    _run(sup, 20)
    assert sup.mode is Mode.HOLD


def test_a_balanced_hold_on_a_stale_reference_does_not_time_out():
    """Only the reference stale and the tracker running on a fresh state: the hold outlasts
    its timeout; a stale state (the tracker cannot run) damps after the timeout, counted
    from its first unbalanced tick."""
    sup = SafetySupervisor(
        SafetyConfig(ramp_s=0.02, hold_timeout_s=0.1, recover_ticks=3, start_ticks=1), dt_s=0.02
    )
    _run(sup, 3)
    assert sup.mode is Mode.ACTIVE
    _run(sup, 50, {Fault.REFERENCE_STALE})  # 1 s, ten timeouts
    assert sup.mode is Mode.HOLD and not sup.latched
    for _ in range(4):  # 80 ms without a state: still inside the 0.1 s
        out = sup.update({Fault.STATE_STALE}, None, None, TWIST2_KP, TWIST2_KD, False)
    assert out.mode is Mode.HOLD
    _run(sup, 2, {Fault.REFERENCE_STALE})  # balanced again: the count starts over
    for _ in range(4):
        out = sup.update({Fault.STATE_STALE}, None, None, TWIST2_KP, TWIST2_KD, False)
    assert out.mode is Mode.HOLD
    out = sup.update({Fault.STATE_STALE}, None, None, TWIST2_KP, TWIST2_KD, False)
    assert out.mode is Mode.DAMPING and sup.latched
    assert sup.transitions[-1][3] == "hold timeout"


def test_ramp_is_gradual_and_step_bounded():
    cfg = SafetyConfig(ramp_s=1.0, max_step_rad=0.05, start_ticks=1)
    sup = SafetySupervisor(cfg, dt_s=0.02)
    start = Q0.copy()
    target = np.clip(Q0 + 0.5, POS_LOWER, POS_UPPER)
    prev = start
    for _ in range(60):
        out = sup.update(set(), target, start, TWIST2_KP, TWIST2_KD)
        assert out.q_des is not None
        assert np.all(np.abs(out.q_des - prev) <= cfg.max_step_rad + 1e-12)
        prev = out.q_des
    np.testing.assert_allclose(prev, target, atol=1e-9)


garbage = st.one_of(
    st.none(),
    st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=64),
        min_size=NUM_JOINTS,
        max_size=NUM_JOINTS,
    ),
    st.lists(st.floats(-1e6, 1e6), min_size=0, max_size=40),
)
faults = st.sets(st.sampled_from(list(Fault)), max_size=3)


@settings(max_examples=150, deadline=None)
@given(
    steps=st.lists(st.tuples(garbage, faults), min_size=1, max_size=60),
    max_step=st.floats(0.01, 1.0),
)
def test_every_command_inside_limits_and_step_bounds(steps, max_step):
    sup = SafetySupervisor(
        SafetyConfig(
            ramp_s=0.1, hold_timeout_s=0.2, max_step_rad=max_step, publish_before_start=True
        ),
        dt_s=0.02,
    )
    prev = None
    for q_raw, fs in steps:
        q = None if q_raw is None else np.asarray(q_raw, dtype=float)
        out = sup.update(fs, q, Q0, TWIST2_KP, TWIST2_KD)
        if out.q_des is None:
            continue
        assert out.q_des.shape == (NUM_JOINTS,) and np.all(np.isfinite(out.q_des))
        assert np.all(out.q_des >= POS_LOWER - 1e-12) and np.all(out.q_des <= POS_UPPER + 1e-12)
        assert np.all(out.kp >= 0) and np.all(out.kd >= 0)
        if prev is not None:
            assert np.all(np.abs(out.q_des - prev) <= max_step + 1e-9)
        prev = out.q_des
