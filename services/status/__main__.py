import tyro

from common.lifecycle import bounded_exit
from services.status import StatusConfig, run

if __name__ == "__main__":
    with bounded_exit():
        run(tyro.cli(StatusConfig))
