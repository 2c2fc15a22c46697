"""check_bounds on the configs that use it: every failing field is named with its value,
NaN and infinity fail, the defaults pass."""

from __future__ import annotations

import dataclasses
import math

import pytest

from common.bounds import Positive, check_bounds
from common.errors import ConfigError
from services.controller.config import DriftConfig
from services.retarget.gate import GateConfig
from services.robot.guard import GuardConfig
from tracking.reference import ReferenceLimits


def test_defaults_pass():
    for cls in (DriftConfig, GateConfig, GuardConfig, ReferenceLimits):
        cls()


@pytest.mark.parametrize("bad", [-0.1, math.nan, math.inf])
def test_a_bad_value_is_named_with_its_bound(bad):
    with pytest.raises(
        ConfigError, match=rf"GateConfig: slack_m = {bad!r} must be finite and >= 0"
    ):
        GateConfig(slack_m=bad)
    with pytest.raises(ConfigError, match=r"max_age_s = .* must be finite and > 0"):
        GuardConfig(max_age_s=bad)


def test_zero_passes_nonnegative_and_fails_positive():
    assert ReferenceLimits(max_age_s=0.0).max_age_s == 0.0
    with pytest.raises(ConfigError, match="gate_speed_m_s = 0.0 must be finite and > 0"):
        DriftConfig(gate_speed_m_s=0.0)


def test_every_failing_field_is_named_and_sequences_are_checked_per_element():
    kp = (1.0,) * 28 + (-1.0,)
    with pytest.raises(ConfigError) as err:
        GuardConfig(kp_max=kp, contest_s=0.0)
    assert "contest_s = 0.0" in str(err.value) and "kp_max = " in str(err.value)


def test_a_value_that_is_not_a_number_fails():
    @dataclasses.dataclass(frozen=True)
    class Cfg:
        rate_hz: Positive[float] = "fast"  # type: ignore[assignment]

    with pytest.raises(ConfigError, match="Cfg: rate_hz = 'fast' must be finite and > 0"):
        check_bounds(Cfg())
