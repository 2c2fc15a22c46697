"""Record → replay → record again, on real Zenoh sessions and real files."""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.harness import replay_cli, wait_until
from common.bus import Bus, BusConfig
from common.errors import ConfigError
from common.messages import (
    CameraFrame,
    Heartbeat,
    JointCommand,
    LowerBody,
    decode,
    now_ns,
)
from common.topics import (
    GRIPPER,
    HEARTBEAT,
    JOINT_COMMAND,
    KEYPOINTS,
    LOWER_BODY,
    REFERENCE,
    ROBOT_STATE,
    WRIST_CAMERA,
)
from services.recorder.background import RecorderThread
from services.recorder.reader import Recording, read_recording
from services.recorder.replay import ReplayConfig, ReplayResult, replay
from services.recorder.service import RecorderConfig
from tests.samples import grippers, joint_command, keypoints, reference, robot_state, write_message


def record_some(bus_config, out_dir: Path, n: int = 90) -> Path:
    with (
        RecorderThread(
            RecorderConfig(bus=bus_config, out_dir=str(out_dir), autostart=True, task="orig")
        ) as rt,
        Bus(bus_config, "capture") as bus,
    ):
        kp, gr, cam = (
            bus.publisher(KEYPOINTS),
            bus.publisher(GRIPPER),
            bus.publisher(WRIST_CAMERA, side="left"),
        )
        for i in range(n):
            kp.put(keypoints(now_ns(), pos_m=0.01 * i))
            gr.put(grippers(now_ns()))
            if i % 3 == 0:
                cam.put(CameraFrame(stamp_ns=now_ns(), side="left", data=bytes([i % 256]) * 3000))
            time.sleep(1 / 90)
        wait_written(rt, n * 2 + n // 3)
    (path,) = rt.files
    return path


def wait_written(rt: RecorderThread, n: int, timeout_s: float = 5.0) -> None:
    """Until the recorder has written ``n`` messages, for at most ``timeout_s`` [s]."""
    wait_until(lambda: rt.recorder.written >= n, timeout_s, period_s=0.01)


def replay_file(
    path, bus: BusConfig, stop: threading.Event | None = None, **options
) -> ReplayResult:
    """``replay`` of the file at ``path`` onto ``bus``, without a progress bar."""
    return replay(ReplayConfig(file=str(path), bus=bus, progress=False, **options), stop=stop)


def rerecord(bus_config, out_dir: Path, path, **options) -> tuple[ReplayResult, Recording]:
    """:func:`replay_file` into a recorder writing to ``out_dir``: the result, the new recording."""
    with RecorderThread(
        RecorderConfig(bus=bus_config, out_dir=str(out_dir), autostart=True, task="replayed")
    ) as rt:
        time.sleep(0.3)
        result = replay_file(path, bus_config, **options)
        wait_written(rt, result.published)
    return result, read_recording(rt.files[0])


def data_topics(rec):
    return [m for m in rec.messages if "/heartbeat/" not in m.topic]


def test_record_replay_record_gives_the_same_messages(bus_config, tmp_path):
    original = read_recording(record_some(bus_config, tmp_path / "a"))
    result, again = rerecord(bus_config, tmp_path / "b", original.path)
    a, b = data_topics(original), data_topics(again)
    assert result.published == len(a)
    assert len(a) == len(b)
    for (
        topic
    ) in original.topics():  # each key in order; across keys the bus's priorities may reorder
        if "/heartbeat/" in topic:
            continue
        ka, kb = original.by_topic(topic), again.by_topic(topic)
        assert [m.data for m in ka] == [m.data for m in kb], topic  # payloads (stamps, seq) equal
        assert [m.publish_time_ns for m in ka] == [m.publish_time_ns for m in kb]
        assert [m.sequence for m in ka] == [m.sequence for m in kb]


def test_replay_filters_offsets_and_speed(bus_config, tmp_path):
    original = read_recording(record_some(bus_config, tmp_path / "a", n=60))
    result, again = rerecord(
        bus_config,
        tmp_path / "b",
        original.path,
        speed=4.0,
        keys=("bifrost/test/capture/keypoints",),
        start_offset_s=0.3,
    )
    kp = original.by_topic(KEYPOINTS.key("test"))
    t0 = data_topics(original)[0].log_time_ns
    want = [m.data for m in kp if m.log_time_ns - t0 >= 0.3e9]
    assert 0 < len(want) < len(kp)
    assert [m.data for m in data_topics(again)] == want
    assert result.duration_s < (kp[-1].log_time_ns - t0) * 1e-9  # 4x faster than recorded


def test_replay_cli_and_errors(bus_config, router_endpoint, tmp_path):
    path = record_some(bus_config, tmp_path, n=20)
    out = replay_cli(path, router_endpoint, "test", "--speed", "10", timeout_s=60)
    assert out.returncode == 0, out.stderr
    assert "replayed" in out.stdout and "replay" in out.stderr  # the tqdm bar goes to stderr
    with pytest.raises(ConfigError, match="does not exist"):
        ReplayConfig(file=str(tmp_path / "nope.mcap"))
    with pytest.raises(ConfigError, match="speed"):
        ReplayConfig(file=str(path), speed=0)


def test_control_topics_replay_lossless_with_a_small_lookahead_and_loop(bus_config, tmp_path):
    # References travel best effort / drop-on-congestion live; a replay must not lose them.
    with (
        RecorderThread(
            RecorderConfig(bus=bus_config, out_dir=str(tmp_path / "a"), autostart=True)
        ) as rt,
        Bus(bus_config, "retarget") as bus,
    ):
        ref = bus.publisher(REFERENCE)
        for i in range(40):
            ref.put(reference(now_ns(), joint_pos=0.01 * i))
            time.sleep(1 / 90)
        wait_written(rt, 40)
    original = read_recording(rt.files[0])
    want = [m.data for m in original.by_topic(REFERENCE.key("test"))]
    assert len(want) == 40
    result, again = rerecord(
        bus_config,
        tmp_path / "b",
        original.path,
        lookahead_s=0.05,
        speed=4.0,
        loop=True,
        max_passes=2,
        keys=(REFERENCE.key("test"),),
        control=True,
        force=True,
    )
    assert result.qos == "lossless" and result.passes == 2 and result.published == 80
    got = [m.data for m in again.by_topic(REFERENCE.key("test"))]
    assert got == want + want  # two passes, in order, nothing dropped


def test_replay_config_names_valid_choices(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"")
    with pytest.raises(ConfigError, match="valid: lossless, topic"):
        ReplayConfig(file=str(path), qos="fast")  # pyright: ignore[reportArgumentType]
    with pytest.raises(ConfigError, match="rt_priority"):
        ReplayConfig(file=str(path), rt_priority=100)
    with pytest.raises(ConfigError, match="lookahead_s"):
        ReplayConfig(file=str(path), lookahead_s=0.0)


def test_stop_ends_a_replay_inside_a_long_pause(bus_config, tmp_path):
    from services.recorder.mcap_file import McapFile

    f = McapFile(tmp_path / "pause.mcap")
    t0 = now_ns()
    for i, dt_s in enumerate((0.0, 60.0)):  # two frames a minute apart
        write_message(
            f,
            KEYPOINTS.key("test"),
            keypoints(t0),
            seq=i + 1,
            source="capture",
            log_time_ns=t0 + int(dt_s * 1e9),
        )
    path = f.close()

    stop, out = threading.Event(), {}
    th = threading.Thread(target=lambda: out.update(r=replay_file(path, bus_config, stop=stop)))
    with Bus(bus_config, "rx") as bus:
        first = threading.Event()
        bus.subscriber(KEYPOINTS, callback=lambda _msg: first.set())
        time.sleep(0.3)  # the subscription reaches the router
        th.start()
        assert first.wait(30), "the first frame was never replayed"
        time.sleep(0.3)  # the replay is inside the minute-long pause
        stop.set()
        th.join(timeout=10)
    assert not th.is_alive() and out["r"].published == 1


def test_replay_sends_in_receive_time_order_and_logs_each_send(bus_config, tmp_path):
    # The file holds messages in arrival order, which the bus's priorities reorder by up to a
    # millisecond; the replay goes by log_time, and every key keeps its own order.
    from services.recorder.mcap_file import McapFile

    f = McapFile(tmp_path / "shuffled.mcap")
    t0 = now_ns()
    kp, gr = (KEYPOINTS.key("test"), keypoints(t0)), (GRIPPER.key("test"), grippers(t0))
    rows = [(kp, 1, 0.000), (kp, 2, 0.020), (gr, 1, 0.010), (gr, 2, 0.030), (kp, 3, 0.025)]
    for (key, msg), seq, at_s in rows:  # file order: kp1 kp2 gr1 gr2 kp3; time: kp1 gr1 kp2 kp3 gr2
        write_message(f, key, msg, seq=seq, source="capture", log_time_ns=t0 + int(at_s * 1e9))
    path = f.close()
    got = []
    with Bus(bus_config, "listener") as bus:
        sub = bus.session.declare_subscriber(
            "bifrost/test/capture/*",
            lambda s: got.append((str(s.key_expr).rsplit("/", 1)[-1], s.payload.to_bytes())),
        )
        time.sleep(0.3)
        log = tmp_path / "sends.npz"
        result = replay_file(path, bus_config, send_log=str(log))
        wait_until(lambda: len(got) >= 5, 5.0, period_s=0.01)
        sub.undeclare()

    order = [(key, decode(data).seq) for key, data in got]
    assert result.published == 5
    assert order == [
        ("keypoints", 1),
        ("gripper", 1),
        ("keypoints", 2),
        ("keypoints", 3),
        ("gripper", 2),
    ]
    with np.load(log) as z:
        due, start, end = z["due_ns"], z["put_start_ns"], z["put_end_ns"]
        assert len(due) == 5 and np.all(start <= end) and np.all(np.diff(due) >= 0)
        assert np.allclose((due - due[0]) * 1e-9, [0.0, 0.010, 0.020, 0.025, 0.030], atol=1e-6)
        assert (
            abs(int(z["wall_minus_perf_counter_ns"]) + time.perf_counter_ns() - time.time_ns())
            < 50_000_000
        )


def mixed_recording(path: Path, robot_id: str = "test", n: int = 10) -> tuple[Path, dict[str, int]]:
    """An mcap holding capture, q_low, reference, joint command, robot state and a heartbeat; key →
    count."""
    from services.recorder.mcap_file import McapFile

    f = McapFile(path)
    messages = {
        KEYPOINTS.key(robot_id): keypoints(),
        GRIPPER.key(robot_id): grippers(),
        WRIST_CAMERA.key(robot_id, side="left"): CameraFrame(
            stamp_ns=0, side="left", data=b"x" * 100
        ),
        LOWER_BODY.key(robot_id): LowerBody(stamp_ns=0, joint_pos=np.zeros(15)),
        REFERENCE.key(robot_id): reference(),
        JOINT_COMMAND.key(robot_id): joint_command(),
        ROBOT_STATE.key(robot_id): robot_state(),
        HEARTBEAT.key(robot_id, service="controller"): Heartbeat(
            stamp_ns=0, service="controller", state="active"
        ),
    }
    t0 = now_ns() - 600 * 10**9  # recorded ten minutes ago
    for i in range(n):
        for j, (key, msg) in enumerate(messages.items()):
            t = t0 + i * 10_000_000 + j * 1000
            msg_t = dataclasses.replace(msg, stamp_ns=t)
            write_message(f, key, msg_t, seq=i + 1, source="recorded", log_time_ns=t)
    return f.close(), {key: n for key in messages}


def listen(bus_config, key_expr: str, got: list):
    bus = Bus(bus_config, "listener")
    bus.session.declare_subscriber(key_expr, lambda s: got.append(str(s.key_expr)))
    time.sleep(0.3)
    return bus


def wait_count(got: list, n: int, timeout_s: float = 5.0) -> None:
    wait_until(lambda: len(got) >= n, timeout_s, period_s=0.01)
    time.sleep(0.2)  # anything beyond n would arrive now


def test_default_replay_sends_only_capture_and_q_low(bus_config, tmp_path):
    path, counts = mixed_recording(tmp_path / "mixed.mcap")
    replayed = {
        KEYPOINTS.key("test"),
        GRIPPER.key("test"),
        WRIST_CAMERA.key("test", side="left"),
        LOWER_BODY.key("test"),
    }
    got: list[str] = []
    with listen(bus_config, "bifrost/test/**", got):
        result = replay_file(path, bus_config, speed=5.0)
        wait_count(got, sum(counts[k] for k in replayed))
    data = [
        k for k in got if "/heartbeat/replay" not in k
    ]  # the replay's own heartbeat is live, not recorded
    assert set(data) == replayed and len(data) == sum(counts[k] for k in replayed)
    assert result.published == len(data)
    assert result.skipped_by_topic == {
        "reference": 10,
        "joint_command": 10,
        "robot_state": 10,
        "heartbeat": 10,
    }
    assert result.skipped == 40

    # --keys still narrows (intersection): control keys stay out even when they match.
    got.clear()
    with listen(bus_config, "bifrost/test/**", got):
        result = replay_file(path, bus_config, speed=5.0, keys=("bifrost/test/retarget/**",))
        wait_count(got, 10)
    assert [k for k in got if "/heartbeat/" not in k] == [LOWER_BODY.key("test")] * 10
    assert result.skipped_by_topic["reference"] == 10 and result.skipped_by_topic["keys"] == 30


def test_control_replay_needs_another_robot_id_or_force(bus_config, router_endpoint, tmp_path):
    path, counts = mixed_recording(tmp_path / "mixed.mcap")
    with pytest.raises(ConfigError, match="--remap-robot-id.*--force"):
        replay_file(path, bus_config, control=True)
    with pytest.raises(ConfigError, match="force only applies with control"):
        ReplayConfig(file=str(path), force=True)
    # --keys that select no control key: nothing lands on the robot, nothing to refuse.
    result = replay_file(
        path, bus_config, speed=5.0, control=True, keys=("bifrost/test/capture/**",)
    )
    assert result.published == 30 and result.skipped_by_topic == {"keys": 50}
    out = replay_cli(path, router_endpoint, "test", "--control", "--no-progress", timeout_s=60)
    assert out.returncode != 0 and "--force" in out.stderr and "Traceback" not in out.stderr

    # Onto another robot id: everything goes out there, nothing on the recorded id.
    other = dataclasses.replace(bus_config, robot_id="bench")
    got: list[str] = []
    with listen(bus_config, "bifrost/*/**", got):
        result = replay_file(path, other, speed=5.0, control=True, remap_robot_id=True)
        wait_count(got, sum(counts.values()))
    data = [k for k in got if "/heartbeat/replay" not in k]
    assert len(data) == sum(counts.values()) and all(k.startswith("bifrost/bench/") for k in data)
    assert result.skipped == 0 and result.published == len(data)


def test_control_force_replays_onto_the_recorded_robot(bus_config, tmp_path):
    path, counts = mixed_recording(tmp_path / "mixed.mcap")
    got: list[bytes] = []
    with Bus(bus_config, "listener") as bus:
        bus.session.declare_subscriber(
            JOINT_COMMAND.key("test"), lambda s: got.append(s.payload.to_bytes())
        )
        time.sleep(0.3)
        result = replay_file(path, bus_config, speed=5.0, control=True, force=True)
        wait_count(got, counts[JOINT_COMMAND.key("test")])
    commands = [decode(b, JointCommand) for b in got]
    assert len(commands) == 10 and {c.source for c in commands} == {"recorded"}
    assert [c.seq for c in commands] == list(range(1, 11))
    assert result.published == sum(counts.values()) and result.skipped == 0


def test_replay_onto_a_live_robot_bridge(bus_config, tmp_path):
    """A live MuJoCo bridge: a default replay delivers none of the recorded commands or states;
    forced,
    the bridge's guard rejects every recorded command (ten minutes old, from a foreign source)."""

    from common.messages import Heartbeat as Beat
    from services.robot.service import RobotServiceConfig
    from services.robot.service import run as run_robot
    from world.g1_sim import SimConfig

    path, counts = mixed_recording(tmp_path / "mixed.mcap")
    stop = threading.Event()
    robot = threading.Thread(
        target=run_robot,
        args=(
            RobotServiceConfig(bus=bus_config, robot=SimConfig(mode="realtime", table=False)),
            stop,
        ),
    )
    beats: list[Beat] = []
    control: list[tuple[str, str]] = []  # (key, source) of every command and state delivered
    with Bus(bus_config, "listener") as bus:
        bus.session.declare_subscriber(
            HEARTBEAT.key("test", service="robot"),
            lambda s: beats.append(decode(s.payload.to_bytes(), Beat)),
        )
        for key in (JOINT_COMMAND.key("test"), ROBOT_STATE.key("test"), REFERENCE.key("test")):
            bus.session.declare_subscriber(
                key,
                lambda s: control.append((str(s.key_expr), decode(s.payload.to_bytes()).source)),
            )
        robot.start()
        try:
            assert wait_until(lambda: beats, 60), "the robot bridge sent no heartbeat"

            def next_beat() -> Beat:  # one sent after now (the bridge beats every 0.5 s)
                n = len(beats)
                wait_until(lambda: len(beats) >= n + 2, 5)
                return beats[-1]

            replay_file(path, bus_config, speed=5.0)
            after = next_beat()
            assert after.info["commands"] == 0, "a replayed command reached the bridge"
            assert {src for _, src in control} == {"robot"}, (
                "only the live bridge's states are on the bus"
            )
            assert any(key == ROBOT_STATE.key("test") for key, _ in control)

            replay_file(path, bus_config, speed=5.0, control=True, force=True)
            forced = next_beat()
            assert (
                sum(
                    1
                    for key, src in control
                    if key == JOINT_COMMAND.key("test") and src == "recorded"
                )
                == 10
            )
            if "guard_rejected" not in forced.info:
                pytest.skip(
                    "this robot bridge has no command guard yet (no info.guard_rejected in its"
                    " heartbeat)"
                )
            assert forced.info["guard_rejected"] - after.info.get("guard_rejected", 0) == 10
            assert forced.info.get("command_source") != "recorded", "no replayed command is applied"
        finally:
            stop.set()
            robot.join(20)
