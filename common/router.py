"""A Zenoh router from the eclipse-zenoh package (PyPI ships no ``zenohd`` binary).

Single host: services are clients of a router on loopback. Multi host: the router runs
next to the robot and remote services (the policy on a GPU host) connect to it.

    python -m common.router --listen tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import threading

from common.bus import DEFAULT_ENDPOINT, BusConfig, open_session
from common.lifecycle import bounded_exit, stop_on_signals
from common.realtime import set_rt_priority

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Run a Zenoh router for the bifrost bus.")
    parser.add_argument("--listen", action="append", help=f"endpoint to listen on (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=[], help="another router to connect to")
    parser.add_argument("--config", help="Zenoh JSON5 profile (deploy/zenoh/*.json5)")
    parser.add_argument("--rt-priority", type=int, default=0,
                        help="SCHED_FIFO priority (1-99) for the router; 0 keeps normal scheduling")
    args = parser.parse_args(argv)
    cfg = BusConfig(mode="router", listen=tuple(args.listen or [DEFAULT_ENDPOINT]),
                    connect=tuple(args.connect), config_file=args.config)
    set_rt_priority(args.rt_priority, "router")  # before Zenoh starts its threads: they inherit it
    stop = stop_on_signals()
    session = open_session(cfg)
    print(f"zenoh router {session.zid()} listening on {', '.join(cfg.listen)}", flush=True)
    stop.wait()
    # A router's close waits on its links; after a SIGSTOP its clients may be mid-reconnect and
    # Zenoh drags the close out for seconds (seen: > 10 s once in 2 x 9 stress cycles). The
    # process is ending: give the close a second, then let bounded_exit end it.
    closer = threading.Thread(target=session.close, name="router-close", daemon=True)
    closer.start()
    closer.join(1.0)


if __name__ == "__main__":
    with bounded_exit():
        main()
