"""The recorder on real Zenoh sessions over loopback, writing real mcap files.

Files are read back by the project's reader and by an independent one (``@mcap/core``
from npm, run by node), which must agree message for message.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from benchmarks.harness import wait_until
from common.bus import Bus
from common.messages import CameraFrame, GripperState, KeypointFrame, encode, now_ns
from common.recording import RecorderUnreachableError
from common.topics import GRIPPER, KEYPOINTS, WRIST_CAMERA, recorder_control_key
from services.recorder.background import RecorderThread
from services.recorder.control import STOP_WAIT_S, RecorderCommandError, recorder_command
from services.recorder.mcap_file import McapFile
from services.recorder.reader import read_recording
from services.recorder.recovery import find_unfinished, recover
from services.recorder.service import Recorder, RecorderConfig

ROOT = Path(__file__).resolve().parents[1]
IDENT = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))


# ---------------------------------------------------------------------------- helpers


@pytest.fixture(scope="session")
def mcap_js():
    """Run ``tests/js/read_mcap.cjs`` on a file; installs ``@mcap/core`` via npm if absent."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed; the independent @mcap/core reader needs node >= 18")
    if not (ROOT / "node_modules" / "@mcap" / "core").is_dir():
        npm = shutil.which("npm")
        if npm is None:
            pytest.skip("npm is not installed; cannot fetch @mcap/core")
        proc = subprocess.run(
            [npm, "install", "--no-audit", "--no-fund"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        if proc.returncode != 0:
            pytest.skip(f"npm registry unreachable, @mcap/core not installed: {proc.stderr[-300:]}")

    def read(path: Path) -> dict:
        out = subprocess.run(
            [node, str(ROOT / "tests" / "js" / "read_mcap.cjs"), str(path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            check=True,
        )
        return json.loads(out.stdout)

    return read


def keypoints(i: int = 0) -> KeypointFrame:
    pos = np.zeros((5, 3))
    pos[0, 2] = 0.95 + 0.001 * i
    return KeypointFrame(stamp_ns=now_ns(), pos_m=pos, quat=IDENT, valid=np.ones(5, bool))


def sha1(data: bytes) -> str:
    import hashlib

    return hashlib.sha1(data).hexdigest()


# ---------------------------------------------------------------------------- tests


def test_episode_roundtrip_byte_identical_in_order(bus_config, tmp_path, mcap_js):
    cfg = RecorderConfig(bus=bus_config, out_dir=str(tmp_path))
    sent: dict[str, list[bytes]] = {}
    with RecorderThread(cfg) as rt, Bus(bus_config, "capture") as bus:
        reply = recorder_command(
            bus.session,
            "test",
            "start",
            task="pick bread",
            operator="ana",
            layout="K5",
            calibration={"camera_latency_s": 0.09},
        )
        assert reply["ok"] and reply["episode"].endswith("pick-bread")
        pubs = {
            "kp": bus.publisher(KEYPOINTS),
            "gr": bus.publisher(GRIPPER),
            "cam": bus.publisher(WRIST_CAMERA, side="left"),
        }
        for i in range(60):
            sent.setdefault(pubs["kp"].key, []).append(pubs["kp"].put(keypoints(i)))
            sent.setdefault(pubs["gr"].key, []).append(
                pubs["gr"].put(
                    GripperState(
                        stamp_ns=now_ns(),
                        width_m=np.array([0.01 * (i % 8), 0.05]),
                        valid=np.array([True, True]),
                    )
                )
            )
            if i % 3 == 0:
                sent.setdefault(pubs["cam"].key, []).append(
                    pubs["cam"].put(
                        CameraFrame(stamp_ns=now_ns(), side="left", data=bytes([i]) * 5000)
                    )
                )
            time.sleep(0.002)
        n_sent = sum(len(v) for v in sent.values())
        assert wait_until(lambda: rt.recorder.written >= n_sent, 5.0)
        status = recorder_command(bus.session, "test", "status")
        assert status["recording"]
        stop = recorder_command(bus.session, "test", "stop")
        with pytest.raises(RecorderCommandError, match="no episode"):
            recorder_command(bus.session, "test", "stop")
    (path,) = [Path(p) for p in stop["files"]]
    rec = read_recording(path)
    assert rec.finalized and not path.with_name(path.name + ".part").exists()
    for key, payloads in sent.items():
        got = rec.by_topic(key)
        assert [m.data for m in got] == payloads  # every message, in order, byte-identical
        seqs = [m.sequence for m in got]
        assert seqs == list(range(1, len(payloads) + 1))  # no seq gaps
        assert all(m.schema.startswith("bifrost.") for m in got)
        stamps = [msgpack.unpackb(p)["stamp_ns"] for p in payloads]
        assert [m.publish_time_ns for m in got] == stamps
        assert all(m.log_time_ns >= m.publish_time_ns for m in got)
    ep = rec.episode()
    assert ep["task"] == "pick bread" and ep["operator"] == "ana" and ep["layout"] == "K5"
    assert ep["calibration"] == {"camera_latency_s": 0.09} and ep["software_version"]
    assert rec.metadata_named("bifrost.episode_end")[0]["reason"] == "stop"
    schema = json.loads(
        next(s for s in rec.schemas.values() if s.name == "bifrost.KeypointFrame").data
    )
    assert schema["fields"]["pos_m"]["shape"] == ["K", 3]

    js = mcap_js(path)
    assert js["done"] and js["error"] is None
    ours = [(m.topic, m.sequence, str(m.log_time_ns), sha1(m.data)) for m in rec.messages]
    theirs = [(m["topic"], m["sequence"], m["logTime"], m["sha1"]) for m in js["messages"]]
    assert ours == theirs
    assert {m["encoding"] for m in js["messages"]} == {"msgpack"}


def test_stop_with_last_seq_waits_for_samples_still_in_flight(bus_config, tmp_path):
    """A ``stop`` that names the sender's last seq closes the episode only once that sample is
    in; one that names a seq never sent closes it after ``STOP_WAIT_S`` and says what is
    missing."""
    cfg = RecorderConfig(bus=bus_config, out_dir=str(tmp_path))
    with RecorderThread(cfg) as rt, Bus(bus_config, "capture") as bus:
        recorder_command(bus.session, "test", "start")
        pub = bus.publisher(KEYPOINTS)
        for i in range(5):
            pub.put(keypoints(i))
        late = threading.Timer(0.3, lambda: [pub.put(keypoints(i)) for i in range(5, 10)])
        late.start()
        t0 = time.monotonic()
        stop = recorder_command(bus.session, "test", "stop", last_seq={pub.key: 10})
        late.join()
        assert "not_received" not in stop
        assert 0.25 < time.monotonic() - t0 < STOP_WAIT_S + 1.0
        (path,) = stop["files"]
        assert [m.sequence for m in read_recording(path).by_topic(pub.key)] == list(range(1, 11))

        recorder_command(bus.session, "test", "start")
        pub.put(keypoints(10))
        t0 = time.monotonic()
        stop = recorder_command(bus.session, "test", "stop", last_seq={pub.key: 13})
        assert time.monotonic() - t0 >= STOP_WAIT_S
        assert stop["not_received"] == {pub.key: 2}
        assert not rt.recorder.recording


def test_garbage_and_unknown_schemas_are_counted_and_kept_raw(bus_config, tmp_path):
    cfg = RecorderConfig(bus=bus_config, out_dir=str(tmp_path), autostart=True, task="garbage")
    key = KEYPOINTS.key("test")
    unknown = msgpack.packb(
        {"schema": "bifrost.Nope", "v": 1, "stamp_ns": 1, "seq": 1, "source": "x"}
    )
    wrong = msgpack.packb(
        {
            "schema": "bifrost.GripperState",
            "v": 1,
            "stamp_ns": 1,
            "seq": 1,
            "source": "x",
            "width_m": {"dtype": "<f8", "shape": [2], "data": b"\0" * 16},
            "valid": {"dtype": "|b1", "shape": [2], "data": b"\1\1"},
        }
    )
    with RecorderThread(cfg) as rt, Bus(bus_config, "capture") as bus:
        pub = bus.publisher(KEYPOINTS)
        good = [pub.put(keypoints(0))]
        for bad in (b"\xc1garbage", b"", unknown, wrong):
            bus.session.put(key, bad)
        good.append(pub.put(keypoints(1)))  # still recording after the garbage
        assert wait_until(lambda: rt.recorder.written >= 2 and rt.recorder.rejected >= 4, 5.0)
        errors = rt.recorder.errors.snapshot()
    assert errors["DecodeError"] == 2 and errors["SchemaError"] == 2
    (path,) = rt.files
    rec = read_recording(path)
    assert [m.data for m in rec.by_topic(key)] == good
    raw = rec.by_topic("_rejected/" + key)
    assert [m.data for m in raw] == [b"\xc1garbage", b"", unknown, wrong]
    assert all(m.schema == "" for m in raw)


def test_an_idle_recorder_drops_samples_unread_and_counts_gaps_only_within_episodes(
    bus_config, tmp_path
):
    """Samples between episodes are dropped without being decoded (garbage then is not a
    rejection), and the seq run they skip is not a gap of the next episode; a gap inside an
    episode is."""
    cfg = RecorderConfig(bus=bus_config, out_dir=str(tmp_path))
    with RecorderThread(cfg) as rt, Bus(bus_config, "capture") as bus:
        pub = bus.publisher(KEYPOINTS)
        recorder_command(bus.session, "test", "start", task="first")
        for i in range(3):
            pub.put(keypoints(i))  # seq 1-3
        assert wait_until(lambda: rt.recorder.written >= 3, 5.0)
        recorder_command(bus.session, "test", "stop")
        for i in range(3):
            pub.put(keypoints(i))  # seq 4-6, idle
        bus.session.put(pub.key, b"\xc1garbage")
        assert wait_until(lambda: rt.recorder.idle_dropped >= 4, 5.0)
        assert rt.recorder.rejected == 0
        recorder_command(bus.session, "test", "start", task="second")
        pub.put(keypoints(0))  # seq 7
        pub.seq += 1  # seq 8 is lost on the way
        pub.put(keypoints(1))  # seq 9
        assert wait_until(lambda: rt.recorder.written >= 5, 5.0)
        stop = recorder_command(bus.session, "test", "stop")
    (path,) = stop["files"]
    rec = read_recording(path)
    assert [m.sequence for m in rec.by_topic(pub.key)] == [7, 9]
    end = rec.metadata_named("bifrost.episode_end")[0]
    assert json.loads(end["seq_gaps"]) == {pub.key: 1}


def test_rotation_by_size_keeps_every_message(bus_config, tmp_path):
    cfg = RecorderConfig(
        bus=bus_config,
        out_dir=str(tmp_path),
        autostart=True,
        task="rot",
        rotate_size_mb=0.05,
        flush_period_s=0.05,
    )
    with RecorderThread(cfg) as rt, Bus(bus_config, "capture") as bus:
        pub = bus.publisher(WRIST_CAMERA, side="right")
        sent = [
            pub.put(CameraFrame(stamp_ns=now_ns(), side="right", data=os.urandom(8000)))
            for _ in range(40)
        ]
        for _ in range(40):
            time.sleep(0.005)
        assert wait_until(lambda: rt.recorder.written >= 40, 5.0)
    assert len(rt.files) >= 3
    got = []
    for path in rt.files:
        rec = read_recording(path)
        assert rec.finalized
        assert rec.episode()["part"] == path.stem.rsplit("_", 1)[1].lstrip("0") or "0"
        got += [m.data for m in rec.by_topic(pub.key)]
    assert got == sent


@pytest.mark.parametrize("drain_s, written", [(0.0, 0), (10.0, 200)])
def test_shutdown_drains_the_backlog_within_its_budget_and_counts_the_rest(
    bus_config, tmp_path, drain_s, written
):
    """A backlog at shutdown (the loop never ran): what the drain budget does not write is
    counted in the end record, and the file is finalized either way."""
    cfg = RecorderConfig(
        bus=bus_config, out_dir=str(tmp_path), autostart=True, shutdown_drain_s=drain_s
    )
    rec = Recorder(cfg)
    try:
        with Bus(bus_config, "capture") as bus:
            pub = bus.publisher(KEYPOINTS)
            for i in range(200):
                pub.put(keypoints(i))
            assert wait_until(lambda: rec._queue.qsize() >= 200, 5.0)
    finally:
        rec.close()
    (path,) = tmp_path.glob("*.mcap")
    got = read_recording(path)
    assert got.finalized
    end = got.metadata_named("bifrost.episode_end")[0]
    assert end["reason"] == "shutdown"
    assert len(got.by_topic(pub.key)) == written
    assert (int(end["unwritten"]) >= 200) == (written == 0)
    assert written == 0 or end["unwritten"] == "0"


def test_bad_commands_get_clear_errors(bus_config, tmp_path):
    with (
        RecorderThread(RecorderConfig(bus=bus_config, out_dir=str(tmp_path))),
        Bus(bus_config, "op") as bus,
    ):
        with pytest.raises(RecorderCommandError, match="valid commands: start, stop, status"):
            recorder_command(bus.session, "test", "pause")
        with pytest.raises(RecorderCommandError, match="valid layouts: K5, K7"):
            recorder_command(bus.session, "test", "start", layout="K9")
        assert recorder_command(bus.session, "test", "status")["recording"] is False
    with (
        Bus(bus_config, "op") as bus,
        pytest.raises(RecorderCommandError, match="no recorder answered"),
    ):
        recorder_command(bus.session, "test", "status", timeout_s=0.5)


def test_a_busy_recorder_is_waited_for_not_taken_for_an_error(bus_config):
    """Zenoh answers a query that outlives its timeout with an error reply of its own: that is
    no answer (RecorderUnreachableError), and a slower answer within the timeout is taken."""
    delay_s = 1.5

    def answer_late(query) -> None:
        def reply() -> None:
            time.sleep(delay_s)
            query.reply(recorder_control_key("test"), json.dumps({"ok": True, "late": True}))
            query.drop()

        threading.Thread(target=reply, daemon=True).start()

    with Bus(bus_config, "busy") as rec, Bus(bus_config, "op") as bus:
        queryable = rec.session.declare_queryable(recorder_control_key("test"), answer_late)
        try:
            with pytest.raises(RecorderUnreachableError, match="no recorder answered"):
                recorder_command(bus.session, "test", "status", timeout_s=0.5)
            assert recorder_command(bus.session, "test", "status", timeout_s=delay_s + 3.0)["late"]
        finally:
            queryable.undeclare()


def test_recover_rewrites_truncated_file(tmp_path, mcap_js):
    f = McapFile(tmp_path / "ep_000.mcap", chunk_size=1 << 20)
    f.metadata("bifrost.episode", {"episode": "ep", "task": "t"})
    cid = f.channel(KEYPOINTS.key("g1"), "bifrost.KeypointFrame")
    payloads = [encode(keypoints(i), seq=i) for i in range(1, 31)]
    for i, p in enumerate(payloads[:20], start=1):
        f.write(cid, p, log_time_ns=i, publish_time_ns=i, sequence=i)
    f.flush()
    part = f.part_path
    first = part.stat().st_size
    for i, p in enumerate(payloads[20:], start=21):
        f.write(cid, p, log_time_ns=i, publish_time_ns=i, sequence=i)
    f.flush()  # a second chunk ...
    os.truncate(part, (first + part.stat().st_size) // 2)  # ... torn by the crash
    torn = read_recording(part)
    assert not torn.finalized and "cut off" in torn.stop_reason
    assert [m.data for m in torn.messages] == payloads[:20]
    js = mcap_js(part)
    assert not js["done"] and [m["sequence"] for m in js["messages"]] == list(range(1, 21))
    assert find_unfinished(tmp_path) == [part]
    final = recover(part)
    rec = read_recording(final)
    assert rec.finalized and [m.data for m in rec.messages] == payloads[:20]
    assert (
        rec.episode()["task"] == "t"
        and rec.metadata_named("bifrost.recovered")[0]["messages"] == "20"
    )
    assert mcap_js(final)["done"] and not part.exists()


def test_sigkill_loses_at_most_a_second_and_restart_recovers(
    bus_config, router_endpoint, tmp_path, mcap_js
):
    """Acceptance 3: SIGKILL mid-episode; the file reads to ≤ 1 s before it; restart recovers."""
    cmd = [
        sys.executable,
        "-m",
        "services.recorder",
        "--bus.robot-id",
        "test",
        "--bus.connect",
        router_endpoint,
        "--out-dir",
        str(tmp_path),
        "--autostart",
        "--task",
        "kill",
    ]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        assert proc.stdout is not None
        assert "listening" in proc.stdout.readline()
        sent: list[tuple[float, bytes]] = []
        with Bus(bus_config, "capture") as bus:
            pub = bus.publisher(KEYPOINTS)
            t_next = time.monotonic()
            while time.monotonic() - t_next < 3.0 or len(sent) < 200:
                sent.append((time.monotonic(), pub.put(keypoints(len(sent)))))
                time.sleep(1 / 90)
                if len(sent) >= 270:
                    break
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    (part,) = find_unfinished(tmp_path)
    key = KEYPOINTS.key("test")
    torn = read_recording(part)
    got = [m.data for m in torn.by_topic(key)]
    assert got == [p for _, p in sent[: len(got)]]  # a prefix, in order, byte-identical
    lost_window_s = t_kill - sent[len(got)][0] if len(got) < len(sent) else 0.0
    assert lost_window_s <= 1.0, f"SIGKILL lost {lost_window_s:.2f} s"
    js = mcap_js(part)
    assert js["error"] is None and not js["done"]
    assert [m["sha1"] for m in js["messages"] if m["topic"] == key] == [sha1(p) for p in got]

    restart = subprocess.run(
        cmd[:-3] + ["--duration-s", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert restart.returncode == 0, restart.stdout + restart.stderr
    assert "recovered" in restart.stdout
    assert not find_unfinished(tmp_path)
    recovered = read_recording(part.with_name(part.name.removesuffix(".part")))
    assert recovered.finalized and [m.data for m in recovered.by_topic(key)] == got
