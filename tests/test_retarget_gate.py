"""The keypoint gate on constructed frames: stamps, human speed bounds, persistent jumps."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import FutureStampError, OutOfOrderError, StaleStampError
from common.messages import KeypointFrame
from services.retarget.gate import GateConfig, KeypointGate, KeypointJumpError

T0 = 1_800_000_000 * 10**9  # the receiver's clock at the first frame [ns]
DT = 11_111_111  # 90 Hz [ns]
POS = np.array([[0, 0, 1.0], [0, 0.1, 0.05], [0, -0.1, 0.05], [0.3, 0.2, 1.0], [0.3, -0.2, 1.0]])
QUAT = np.tile([1.0, 0, 0, 0], (5, 1))


def frame(pos=POS, stamp_ns=T0) -> KeypointFrame:
    return KeypointFrame(stamp_ns=stamp_ns, pos_m=pos, quat=QUAT, valid=np.ones(5, bool))


def test_human_motion_passes_and_a_5m_glitch_is_a_jump():
    gate = KeypointGate(GateConfig(), 5)
    assert gate.check(frame(), T0) is False
    moving = POS.copy()
    moving[3, 0] += 0.08  # a hand at 7 m/s for one frame: human
    assert gate.check(frame(moving, T0 + DT), T0 + DT) is False
    with pytest.raises(KeypointJumpError, match="moved 5.00 m"):
        gate.check(frame(moving + [5.0, 0, 0], T0 + 2 * DT), T0 + 2 * DT)
    hand = moving.copy()
    hand[1, 2] += 0.2  # a foot 0.2 m in 11 ms: 18 m/s
    with pytest.raises(KeypointJumpError, match="left_foot"):
        gate.check(frame(hand, T0 + 3 * DT), T0 + 3 * DT)
    # The next good frame is measured against the last accepted one, not against the glitch.
    assert gate.check(frame(moving, T0 + 4 * DT), T0 + 4 * DT) is False
    assert gate.segments == 0


def test_a_skewed_stamp_neither_shrinks_nor_stretches_the_time_base():
    cfg = GateConfig()
    gate = KeypointGate(cfg, 5)
    gate.check(
        frame(stamp_ns=T0 - 900_000_000), T0
    )  # a sender clock 0.9 s behind (inside max_age_s)
    # The next frame is stamped on time, 0.91 s "later" by the stamps, but was received one
    # frame later: dt is capped at the receive-time step plus the stamp tolerance.
    far = POS + [3 * (DT * 1e-9 + cfg.future_tolerance_s) + cfg.slack_m + 0.05, 0, 0]
    with pytest.raises(KeypointJumpError, match="pelvis"):
        gate.check(frame(far, T0 + DT), T0 + DT)
    # Stamped 1 µs after the last accepted but received one frame later: dt is the
    # receive-time step, so a 3 cm move (2.7 m/s) is a human's.
    assert gate.check(frame(POS + [0.03, 0, 0], T0 - 900_000_000 + 1000), T0 + 2 * DT) is False
    with pytest.raises(KeypointJumpError):  # ... and 0.3 m over the same stamps is not
        gate.check(frame(POS + [0.33, 0, 0], T0 - 900_000_000 + 2000), T0 + 3 * DT)


def test_a_persistent_jump_is_a_new_segment_after_the_confirmation():
    cfg = GateConfig()
    gate = KeypointGate(cfg, 5)
    gate.check(frame(), T0)
    moved = POS + [2.0, 0, 0]  # the tracker re-centred 2 m away and stays there
    n_confirm = int(np.ceil(cfg.confirm_s * 1e9 / DT)) + 1
    rejected = 0
    for i in range(1, 3 * n_confirm):
        t = T0 + i * DT
        try:
            if gate.check(frame(moved, t), t):
                break
        except KeypointJumpError:
            rejected += 1
    assert gate.segments == 1
    assert max(cfg.confirm_frames, n_confirm) - 1 <= rejected <= n_confirm
    t += DT
    assert gate.check(frame(moved, t), t) is False  # the new place is the track now


def test_interleaved_glitches_never_confirm_a_segment():
    """10 glitch frames/s at one far place agree with each other; good frames break every run."""
    gate = KeypointGate(GateConfig(), 5)
    jumps = 0
    for i in range(900):  # 10 s at 90 Hz
        t = T0 + i * DT
        glitch = i % 9 == 4
        try:
            gate.check(frame(POS + [5.0, 0, 0] if glitch else POS, t), t)
        except KeypointJumpError:
            jumps += 1
    assert jumps == 100 and gate.segments == 0


def test_future_stale_and_out_of_order_stamps_are_rejected():
    cfg = GateConfig()
    gate = KeypointGate(cfg, 5)
    with pytest.raises(FutureStampError, match="ahead"):
        gate.check(frame(stamp_ns=T0 + 3600 * 10**9), T0)  # a laptop clock an hour ahead
    with pytest.raises(StaleStampError):
        gate.check(frame(stamp_ns=T0 - 1200 * 10**9), T0)  # a 20-minute-old replay
    assert gate.check(frame(stamp_ns=T0 + int(0.5 * cfg.future_tolerance_s * 1e9)), T0) is False
    with pytest.raises(OutOfOrderError):
        gate.check(frame(stamp_ns=T0), T0 + DT)
    with pytest.raises(KeypointJumpError):  # out of order and 5 m away: a glitch, counted as such
        gate.check(frame(POS + [5.0, 0, 0], stamp_ns=T0), T0 + DT)
    # None of the rejected frames moved the track: the next in-order frame passes.
    t = T0 + int(cfg.future_tolerance_s * 1e9)
    assert gate.check(frame(stamp_ns=t), t) is False
