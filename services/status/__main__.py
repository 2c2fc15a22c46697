import tyro

from common.lifecycle import bounded_exit, stop_on_signals
from services.status import StatusConfig, run

if __name__ == "__main__":
    with bounded_exit():
        # uvicorn handles SIGTERM/SIGINT itself, then re-raises the signal once it has shut
        # down: with these handlers in place that re-raise no longer kills the process
        # before the monitor's bus is closed.
        stop_on_signals()
        run(tyro.cli(StatusConfig))
