"""The 50 Hz whole-body controller: a tracker (the :mod:`tracking` package), safety, loop.

``python -m services.controller`` runs it as a bus service. Nothing heavy at import time.
"""

from services.controller.config import ControllerConfig, DriftConfig, TrackerConfig
from services.controller.safety import Fault, Mode, SafetyConfig, SafetySupervisor

__all__ = [
    "ControllerConfig",
    "DriftConfig",
    "Fault",
    "Mode",
    "SafetyConfig",
    "SafetySupervisor",
    "TrackerConfig",
]
