"""The 50 Hz whole-body controller: trackers (TWIST2, mjlab ONNX, PD), safety, loop.

``python -m services.controller`` runs it as a bus service. Nothing heavy at import time.
"""

from services.controller.config import ControllerConfig, DriftConfig, TrackerConfig
from services.controller.safety import Fault, Mode, SafetyConfig, SafetySupervisor
from tracking.tracker import Tracker, available_trackers, make_tracker, register_tracker

__all__ = [
    "ControllerConfig",
    "DriftConfig",
    "Fault",
    "Mode",
    "SafetyConfig",
    "SafetySupervisor",
    "TrackerConfig",
    "Tracker",
    "available_trackers",
    "make_tracker",
    "register_tracker",
]
