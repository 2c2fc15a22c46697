import tyro

from services.status import StatusConfig, run

if __name__ == "__main__":
    run(tyro.cli(StatusConfig))
