"""A Zenoh router from the eclipse-zenoh package (PyPI ships no ``zenohd`` binary).

Single host: services are clients of a router on loopback. Multi host: the router runs
next to the robot and remote services (the policy on a GPU host) connect to it.

    python -m common.router --listen tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse

from common.bus import DEFAULT_ENDPOINT, BusConfig, open_session
from common.lifecycle import bounded_exit, stop_on_signals
from common.realtime import set_rt_priority

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Run a Zenoh router for the bifrost bus.")
    parser.add_argument(
        "--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})"
    )
    parser.add_argument(
        "--connect", action="append", default=[], help="another router to connect to"
    )
    parser.add_argument("--config", help="Zenoh JSON5 profile (deploy/zenoh/*.json5)")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority (1-99) for the router; 0 keeps normal scheduling",
    )
    args = parser.parse_args(argv)
    cfg = BusConfig(
        mode="router",
        listen=tuple(args.listen or [DEFAULT_ENDPOINT]),
        connect=tuple(args.connect),
        config_file=args.config,
    )
    set_rt_priority(args.rt_priority, "router")  # before Zenoh starts its threads: they inherit it
    stop = stop_on_signals()
    session = open_session(cfg)
    print(f"zenoh router {session.zid()} listening on {', '.join(cfg.listen)}", flush=True)
    # Never an unbounded wait: a process-directed SIGTERM may be delivered to one of Zenoh's
    # threads, and then only a main thread that returns to the interpreter runs the handler
    # (seen: a router blocked in stop.wait() ignored SIGTERM after a SIGSTOP/SIGCONT).
    while not stop.wait(0.2):
        pass
    session.close()


if __name__ == "__main__":
    with bounded_exit():
        main()
