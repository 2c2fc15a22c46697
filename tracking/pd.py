"""Joint-space PD pass-through of the reference: the honest baseline.

q_des is the reference's joint angles, with TWIST2's gains. No balance, no use of the
root reference: it shows what a learned tracker adds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.g1 import DEFAULT_JOINT_POS
from common.messages import RobotState
from tracking.reference import ReferenceTarget
from tracking.tracker import Tracker, register_tracker
from tracking.twist2 import TWIST2_KD, TWIST2_KP

__all__ = ["PassThroughConfig", "PassThroughTracker"]


@dataclass(frozen=True)
class PassThroughConfig:
    """The joint-space PD pass-through of the reference (no settings: TWIST2's gains)."""


@register_tracker("pd", PassThroughConfig)
class PassThroughTracker(Tracker):
    """q_des = reference joints; gains default to TWIST2's."""

    def __init__(
        self,
        config: PassThroughConfig | None = None,
        kp: np.ndarray | None = None,
        kd: np.ndarray | None = None,
        control_dt_s: float = 0.02,
    ):
        self.default_joint_pos = DEFAULT_JOINT_POS.copy()
        self.kp = np.array(TWIST2_KP if kp is None else kp, dtype=float)
        self.kd = np.array(TWIST2_KD if kd is None else kd, dtype=float)
        self.control_dt_s = control_dt_s

    def reset(self) -> None:
        pass

    def step(self, state: RobotState, target: ReferenceTarget) -> np.ndarray:
        return np.array(target.joint_pos, dtype=float)
