"""The ground station's core over the in-memory bus (ground_station/bus_port.py): no zenoh, a
real store. What comes in on the bus is in the live picture and the store; an operator command
is audited, then published; a detection and a person reach a stream client once stored."""
from __future__ import annotations

import asyncio
import json
import time

import pytest

from ground_station.bus_port import InMemoryBus, key_matches
from ground_station.station import GroundStation
from sar_app.config import load_config
from services.common import messages as m


def wait_until(pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.fixture
def station(tmp_path):
    cfg = load_config(env={}, overrides=['run.clock="wall"', "run.vehicles=2",
                                         f'ground_station.db_path="{tmp_path / "gs.sqlite3"}"',
                                         "ground_station.mosaic.enabled=false"])
    st = GroundStation(cfg, InMemoryBus())
    yield st
    st.close()


def test_key_expressions():
    assert key_matches("sar/*/state", "sar/v0/state")
    assert not key_matches("sar/*/state", "sar/v0/downlink/state")
    assert key_matches("sar/**", "sar/v0/health/detector")
    assert key_matches("sar/*/health/**", "sar/v1/health/sim")
    assert not key_matches("sar/fleet/mission/command", "sar/v0/mission/command")


def test_state_and_status_make_the_live_picture(station):
    bus = station.bus
    bus.publish("state", m.VehicleStateMsg(stamp=3.0, pos=[10.0, 5.0, 15.0], armed=True,
                                           landed=False), vehicle="v1")
    bus.publish("autopilot/status", m.AutopilotStatusMsg(stamp=3.0, connected=True,
                                                         mode="OFFBOARD", home_lat=47.0,
                                                         home_lon=8.0, home_alt=400.0),
                vehicle="v1")
    snap = station.snapshot()
    v1 = next(v for v in snap["vehicles"] if v["vehicle"] == "v1")
    assert v1["telemetry"]["pos"] == [10.0, 5.0, 15.0] and v1["telemetry"]["armed"]
    assert "footprint" in v1["telemetry"]                          # 15 m up: the camera's
    assert v1["link"]["autopilot_connected"] and v1["link"]["mode"] == "OFFBOARD"
    assert snap["home"] == {"lat": 47.0, "lon": 8.0, "alt": 400.0}
    # a key that names no vehicle is not a vehicle
    bus.put("sar/not-a-vehicle!/state", m.VehicleStateMsg(stamp=4.0))
    assert sorted(station.vehicles) == ["v0", "v1"]


def test_detections_persons_and_events_are_stored_then_streamed(station):
    loop = asyncio.new_event_loop()
    try:
        station.attach_loop(loop)
        client = station.add_client("test")
        bus = station.bus
        bus.publish("detections", m.DetectionBatchMsg(stamp=5.0, frame_id=7, detections=[
            m.DetectionMsg(frame_id=7, score=0.8, world_pos=[1.0, 2.0, 0.0])]), vehicle="v0")
        bus.publish("persons", m.ConfirmedPersonMsg(stamp=6.0, person_id="p1",
                                                    world_pos=[1.0, 2.0, 0.0], n_detections=3,
                                                    n_frames=2, score=0.8), vehicle="v0")
        bus.publish("events", m.EventMsg(stamp=6.5, level="warning", source="executor/v0",
                                         text="a test event"), vehicle="v0")
        assert wait_until(lambda: station.store.count("detections") == 1
                          and len(station.store.list_persons()) == 1
                          and any(e["text"] == "a test event"
                                  for e in station.store.list_events()))
        loop.run_until_complete(asyncio.sleep(0.05))   # the fan-out runs on the loop
        sent = [json.loads(t) for t in loop.run_until_complete(client.next_batch())]
        kinds = [s["type"] for s in sent]
        assert kinds[0] == "snapshot"
        assert {"detection", "person", "event"} <= set(kinds), kinds
        det = next(s for s in sent if s["type"] == "detection")
        assert det["persisted"] and det["frame_id"] == 7
    finally:
        station.remove_client(client)
        loop.close()


def test_an_operator_command_is_audited_then_published(station):
    out = station.mission_command("operator", "start", "m1")
    sent = [(k, msg) for k, msg in station.bus.published if k == "sar/fleet/mission/command"]
    assert len(sent) == 1 and sent[0][1].command == "start"
    assert sent[0][1].command_id == out["command_id"] and sent[0][1].issued_by == "operator"
    state = station.command_state(out["command_id"])
    assert state["state"] == "pending" and state["sent"]["actor"] == "operator"
    hold = station.autopilot_command("operator", "hold")
    assert hold["targets"] == ["v0", "v1"]
    assert {k for k, _ in station.bus.published} >= {"sar/v0/autopilot/command",
                                                      "sar/v1/autopilot/command"}
    with pytest.raises(ValueError, match="unknown mission command"):
        station.mission_command("operator", "fly-away")
