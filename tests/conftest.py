"""Shared fixtures: a real Zenoh router on a free loopback port, multicast scouting off."""

from __future__ import annotations

import os
import socket

# MuJoCo picks its OpenGL backend when it is first imported; headless rendering needs EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from common.bus import BusConfig, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router_endpoint():
    """Endpoint of a router session living for one test."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(BusConfig(mode="router", listen=(endpoint,), connect=()))
    yield endpoint
    router.close()


@pytest.fixture
def bus_config(router_endpoint) -> BusConfig:
    return BusConfig(robot_id="test", connect=(router_endpoint,))
