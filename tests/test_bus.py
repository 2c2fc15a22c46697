"""The bus on real Zenoh sessions over loopback (explicit endpoints, multicast off)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from common.bus import Bus, BusConfig, zenoh_config
from common.errors import ConfigError, StaleError
from common.messages import Heartbeat, KeypointFrame, Reference, decode, now_ns
from common.topics import HEARTBEAT, KEYPOINTS, REFERENCE, TOPICS, alive_key, topic_for_key

IDENT = np.array([1.0, 0.0, 0.0, 0.0])


def reference(z: float = 0.79) -> Reference:
    return Reference(
        stamp_ns=now_ns(), root_pos_m=np.array([0, 0, z]), root_quat=IDENT, joint_pos=np.zeros(29)
    )


def settle(sub, n, timeout=2.0):
    deadline = time.monotonic() + timeout
    while sub.received < n and time.monotonic() < deadline:
        time.sleep(0.005)


def test_config_has_multicast_off_and_explicit_endpoints():
    conf = zenoh_config(BusConfig(connect=("tcp/127.0.0.1:7999",)))
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert "tcp/127.0.0.1:7999" in conf.get_json("connect/endpoints")
    with pytest.raises(ConfigError, match="valid modes"):
        zenoh_config(BusConfig(mode="satellite"))


def test_shared_memory_setting_reaches_zenoh():
    default = zenoh_config(BusConfig())
    assert (
        default.get_json("transport/shared_memory/mode") == '"lazy"'
    )  # Zenoh's own default is kept
    init = zenoh_config(BusConfig(shared_memory="init"))
    assert init.get_json("transport/shared_memory/mode") == '"init"'
    assert init.get_json("transport/shared_memory/enabled") == "true"
    assert (
        zenoh_config(BusConfig(shared_memory="off")).get_json("transport/shared_memory/enabled")
        == "false"
    )
    with pytest.raises(ConfigError, match="valid: lazy, init, off"):
        zenoh_config(BusConfig(shared_memory="eager"))


def test_control_topic_keeps_newest_and_reports_staleness(bus_config):
    with Bus(bus_config, "pub") as a, Bus(bus_config, "sub") as b:
        sub = b.subscriber(REFERENCE)
        pub = a.publisher(REFERENCE)
        with pytest.raises(StaleError):
            sub.latest(max_age_s=1.0)
        time.sleep(0.2)
        for i in range(5):
            pub.put(reference(0.70 + i * 0.01))
        settle(sub, 5)
        newest = sub.latest(max_age_s=1.0)
        assert newest.seq == 5 and newest.source == "pub"
        assert newest.root_pos_m[2] == pytest.approx(0.74)
        time.sleep(0.15)
        with pytest.raises(StaleError, match="stale"):
            sub.latest(max_age_s=0.1)


def test_recording_topic_queues_every_message_in_order(bus_config):
    with Bus(bus_config, "pub") as a, Bus(bus_config, "sub") as b:
        sub = b.subscriber(KEYPOINTS)
        pub = a.publisher(KEYPOINTS)
        time.sleep(0.2)
        sent = []
        for _ in range(200):
            frame = KeypointFrame(
                stamp_ns=now_ns(),
                pos_m=np.random.rand(5, 3),
                quat=np.tile(IDENT, (5, 1)),
                valid=np.ones(5, bool),
            )
            sent.append(pub.put(frame))
        settle(sub, 200)
        got = sub.drain()
        assert [m.seq for m in got] == list(range(1, 201))
        assert decode(sent[-1]).pos_m.tolist() == got[-1].pos_m.tolist()


def test_garbage_is_counted_not_raised(bus_config):
    with Bus(bus_config, "pub") as a, Bus(bus_config, "sub") as b:
        sub = b.subscriber(REFERENCE)
        time.sleep(0.2)
        a.session.put(b.key(REFERENCE), b"\x93garbage")
        a.session.put(
            b.key(REFERENCE), Heartbeat(stamp_ns=1, service="x").__class__.__name__.encode()
        )
        pub = a.publisher(REFERENCE)
        time.sleep(0.1)
        pub.put(reference())
        settle(sub, 1)
        assert sub.latest(1.0).seq == 1
        assert sum(b.errors.snapshot().values()) == 2
        assert b.errors.last


def test_publisher_refuses_the_wrong_type(bus_config):
    with Bus(bus_config, "pub") as a:
        with pytest.raises(ConfigError, match="carries Reference"):
            a.publisher(REFERENCE).put(Heartbeat(stamp_ns=1, service="x"))  # pyright: ignore[reportArgumentType]


def test_liveliness_and_heartbeat(bus_config):
    with Bus(bus_config, "watcher") as w:
        seen = []
        w.session.liveliness().declare_subscriber(alive_key("test", "*"), seen.append, history=True)
        beats = w.subscriber(HEARTBEAT, service="svc")
        svc = Bus(bus_config, "svc")
        time.sleep(0.3)
        assert svc.heartbeat_due()  # none sent yet
        assert svc.heartbeat("running", rates_hz={"x": 1.0}, force=True)
        assert not svc.heartbeat_due() and not svc.heartbeat("running")  # rate-limited
        assert svc.heartbeat_due(period_s=0.0)
        settle(beats, 1)
        beat = beats.drain()[0]
        assert beat.service == "svc" and beat.state == "running" and beat.pid > 0
        svc.close()
        time.sleep(0.3)
        kinds = [(str(s.key_expr), s.kind) for s in seen]
        assert (alive_key("test", "svc"), zenoh.SampleKind.PUT) in kinds
        assert (alive_key("test", "svc"), zenoh.SampleKind.DELETE) in kinds


def test_topic_table_is_consistent():
    keys = {t.suffix for t in TOPICS}
    assert len(keys) == len(TOPICS)
    wrist = topic_for_key("g1", "bifrost/g1/capture/camera/left")
    assert wrist is not None and wrist.name == "wrist_camera"
    assert topic_for_key("g1", "bifrost/g1/nowhere") is None
    assert all(
        t.newest_only == (t.qos.congestion_control == zenoh.CongestionControl.DROP) for t in TOPICS
    )
    with pytest.raises(ConfigError, match="side"):
        TOPICS[2].key("g1")


def test_newest_only_reader_of_a_recording_topic_keeps_no_queue(bus_config):
    with Bus(bus_config, "pub") as a, Bus(bus_config, "sub") as b:
        sub = b.subscriber(KEYPOINTS, newest_only=True, maxlen=2)
        pub = a.publisher(KEYPOINTS)
        time.sleep(0.2)
        for _ in range(10):
            pub.put(
                KeypointFrame(
                    stamp_ns=now_ns(),
                    pos_m=np.zeros((5, 3)),
                    quat=np.tile(IDENT, (5, 1)),
                    valid=np.ones(5, bool),
                )
            )
        settle(sub, 10)
        assert sub.latest(max_age_s=1.0).seq == 10
        assert sub.drain() == [] and b.errors.snapshot() == {}
