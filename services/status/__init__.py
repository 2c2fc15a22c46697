"""REST status service: what runs, what is stale and why.

python -m services.status --port 8080 --expected retarget controller
"""

from services.status.app import create_app
from services.status.config import COLLECTION_INPUTS, StatusConfig
from services.status.monitor import Monitor
from services.status.service import run

__all__ = ["COLLECTION_INPUTS", "Monitor", "StatusConfig", "create_app", "run"]
