"""Foundation: typed messages across real processes, through the router and peer to peer; every
kind of bad payload dropped and counted while the receiver keeps working; catalog invariants."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import msgpack
import pytest

from conftest import REPO, bus_config, free_port, wait_until
from services.common import messages as m
from services.common import topics as tp
from services.common.bus import Bus, open_session

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

PUBLISHER = textwrap.dedent("""
    import sys, time
    from sar_app.config import load_config
    from services.common.bus import Bus, open_session
    from services.common.messages import VehicleStateMsg
    mode, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    cfg = load_config(overrides=[f'bus.connect=["{endpoint}"]', 'run.clock="wall"'], env={})
    if mode == "peer":
        session = open_session(cfg.bus, mode="peer", listen=[endpoint], connect=[])
        bus = Bus(cfg, "sim", "v0", session=session)
    else:
        bus = Bus(cfg, "sim", "v0")
    # publish once the test's subscriber is there (a fixed delay lost the first messages on a
    # loaded machine), at least argv[4] s after the start
    probe = bus.session.declare_publisher("sar/v0/state")
    t0 = time.monotonic()
    while not probe.matching_status.matching and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    time.sleep(max(0.0, float(sys.argv[4]) - (time.monotonic() - t0)))
    for i in range(n):
        bus.publish("state", VehicleStateMsg(pos=[float(i), 2.0, 15.0], armed=True))
        time.sleep(0.005)
    time.sleep(0.5)
    bus.close()
""")


def _spawn_publisher(mode: str, endpoint: str, n: int, delay: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", PUBLISHER, mode, endpoint, str(n), str(delay)],
                            cwd=REPO)


def test_typed_messages_through_router(router):
    cfg = bus_config(router.endpoint)
    got = []
    with Bus(cfg, "controller", "v0") as bus:
        bus.subscribe_topic("state", lambda k, msg: got.append((k, msg)), vehicle="v0")
        proc = _spawn_publisher("client", router.endpoint, 50, 1.0)
        assert proc.wait(30) == 0
        assert wait_until(lambda: len(got) >= 50, 5)
    keys = {k for k, _ in got}
    assert keys == {"sar/v0/state"}
    msgs = [msg for _, msg in got]
    assert [x.seq for x in msgs] == list(range(1, 51))
    assert [x.pos[0] for x in msgs] == [float(i) for i in range(50)]
    assert all(isinstance(x, m.VehicleStateMsg) and x.armed for x in msgs)
    assert all(x.stamp > 0 for x in msgs)  # stamped with sim time by the publisher


def test_typed_messages_peer_to_peer():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = bus_config(endpoint)
    proc = _spawn_publisher("peer", endpoint, 30, 1.5)
    got = []
    try:
        # a peer retries its connect until the publisher listens; the publisher waits for
        # this subscriber before it publishes
        session = open_session(cfg.bus, mode="peer", connect=[endpoint], listen=[])
        with Bus(cfg, "controller", "v0", session=session) as bus:
            bus.subscribe_topic("state", lambda k, msg: got.append(msg), vehicle="v0")
            assert proc.wait(30) == 0
            assert wait_until(lambda: len(got) >= 30, 5)
        session.close()
    finally:
        proc.kill()
    assert [x.seq for x in got] == list(range(1, 31))


def _bad_payloads() -> dict[str, bytes]:
    good = m.VehicleStateMsg(pos=[1.0, 2.0, 3.0]).encode()
    wire = msgpack.unpackb(good)
    wrong_field = list(wire)
    wrong_field[4] = "not a vector"  # pos
    other_version = list(wire)
    other_version[1] = 99
    return {
        "not msgpack": b"\xc1\xc1\xc1 definitely not msgpack",
        "truncated": good[: len(good) // 2],
        "wrong type": m.ReferenceMsg().encode(),
        "other schema version": msgpack.packb(other_version),
        "wrong field type": msgpack.packb(wrong_field),
        "missing fields": msgpack.packb(wire[:5]),
        "not an array": msgpack.packb({"pos": [1, 2, 3]}),
        "empty": b"",
    }


def test_every_kind_of_bad_payload_is_dropped_and_counted(cfg):
    got = []
    bad = _bad_payloads()
    with Bus(cfg, "controller", "v0") as rx, Bus(cfg, "sim", "v0") as tx:
        rx.subscribe_topic("state", lambda k, msg: got.append(msg), vehicle="v0")
        time.sleep(0.3)
        raw = tx.session.declare_publisher("sar/v0/state")
        for i, payload in enumerate(bad.values()):
            raw.put(payload)
            tx.publish("state", m.VehicleStateMsg(pos=[float(i), 0.0, 0.0]))
        assert wait_until(lambda: len(got) == len(bad) and
                          rx.counters.drops["sar/v0/state"] == len(bad), 5)
        # the receiver kept working between and after the bad ones
        assert [x.pos[0] for x in got] == [float(i) for i in range(len(bad))]
        health = rx.health()
        assert health.drops == {"sar/v0/state": len(bad)}


def test_callback_exception_does_not_kill_subscription(cfg):
    calls = []

    def flaky(k, msg):
        calls.append(msg.seq)
        if msg.seq == 1:
            raise RuntimeError("service bug")

    with Bus(cfg, "controller", "v0") as rx, Bus(cfg, "sim", "v0") as tx:
        rx.subscribe_topic("state", flaky, vehicle="v0")
        time.sleep(0.3)
        for _ in range(3):
            tx.publish("state", m.VehicleStateMsg())
        assert wait_until(lambda: len(calls) == 3, 5)


def test_drop_oldest_queue_never_grows(cfg):
    with Bus(cfg, "detector", "v0") as rx, Bus(cfg, "sim", "v0") as tx:
        q = rx.queue("camera/frame", maxlen=3)
        time.sleep(0.3)
        for i in range(10):
            tx.publish("camera/frame", m.CameraFrameMsg(frame_id=i, jpeg=b"x" * 1000))
        assert wait_until(lambda: q.dropped == 7, 5)
        assert len(q) == 3
        assert [q.get(0.1)[1].frame_id for _ in range(3)] == [7, 8, 9]


def test_nested_messages_round_trip():
    batch = m.DetectionBatchMsg(frame_id=4, detections=[
        m.DetectionMsg(score=0.9, box_xyxy_px=[1, 2, 3, 4], crop_jpeg=b"\xff\xd8"),
        m.DetectionMsg(score=0.4)])
    out = m.DetectionBatchMsg.decode(batch.encode())
    assert out.frame_id == 4 and [d.score for d in out.detections] == [0.9, 0.4]
    assert out.detections[0].box_xyxy_px == [1.0, 2.0, 3.0, 4.0]
    assert out.detections[0].crop_jpeg == b"\xff\xd8"
    assert isinstance(m.decode_any(batch.encode()), m.DetectionBatchMsg)


def test_numpy_fields_encode():
    np = pytest.importorskip("numpy")
    msg = m.VehicleStateMsg(pos=np.array([1.0, 2.0, 3.0]), vel=np.zeros(3, dtype=np.float32))
    out = m.VehicleStateMsg.decode(msg.encode())
    assert out.pos == [1.0, 2.0, 3.0] and out.vel == [0.0, 0.0, 0.0]


def test_no_priority_mixes_block_and_drop():
    """zenoh #2584: BLOCK and DROP traffic on one priority can stall each other."""
    by_priority: dict = {}
    for q in [t.qos for t in tp.TOPICS.values()] + [tp.HEALTH]:
        by_priority.setdefault(q.priority, set()).add(q.congestion)
    assert all(len(modes) == 1 for modes in by_priority.values()), by_priority
    # zenoh's queries and their replies (the caches' catch-up) wait as BLOCK on their lane
    assert "DROP" not in by_priority.get(tp.ZENOH_QUERY_PRIORITY, set()), by_priority
    assert tp.TOPICS["setpoint/attitude"].qos.priority == tp.CONTROL.priority
    assert tp.TOPICS["camera/frame"].qos.priority != tp.TOPICS["state"].qos.priority


def test_catalog_qos_names_are_zenoh_members():
    import zenoh
    from services.common.bus import qos_kwargs
    for t in tp.TOPICS.values():
        kw = qos_kwargs(t.qos)
        assert isinstance(kw["priority"], zenoh.Priority)
        assert isinstance(kw["congestion_control"], zenoh.CongestionControl)
    with pytest.raises(ValueError, match="priority one of"):
        tp.QoS("URGENT", "DROP")


def test_architecture_topic_table_is_current():
    doc = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    assert tp.markdown_table() in doc, "regenerate with `sar topics --markdown`"


def test_keys_and_vehicle_ids():
    assert tp.TOPICS["state"].key("v3") == "sar/v3/state"
    assert tp.TOPICS["mission/command"].key() == "sar/fleet/mission/command"
    for bad in ["fleet", "V0", "", "a/b", "v*"]:
        with pytest.raises(ValueError):
            tp.check_vehicle_id(bad)
    assert tp.topic_for_key("sar/v0/camera/frame").msg is m.CameraFrameMsg
    assert tp.topic_for_key("sar/fleet/state") is None


def test_publisher_refuses_wrong_type(cfg):
    with Bus(cfg, "sim", "v0", liveliness=False, health=False) as bus:
        with pytest.raises(TypeError):
            bus.publisher("state").put(m.ReferenceMsg())
