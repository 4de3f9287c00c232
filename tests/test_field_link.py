"""The field topology on real hosts: a vehicle host and a ground host, each a Linux network
namespace with its own zenoh router and services (`sar up --role vehicle|ground`), the
vehicle's router linked to the ground's over a veth link rate-limited to 1 Mbit/s (tc tbf).
The vehicle flies the real chain (sim with its PX4-like autopilot, MAVLink gateway, SFTHOSMC
controller, mission executor); the ground runs the coordinator and the ground station. The link
is cut mid-search (ip link set down) for longer than every lease and timeout on it.

It shows: the vehicle flies on through the outage with its setpoint stream unbroken (no
"controller silent", no failsafe); the persons confirmed on board during the outage, and the
executor's events, reach the ground station's store once the link is back, each exactly once;
the ground station reports the link lost and back; a command sent during the outage is carried
out after it; the mission completes."""
from __future__ import annotations

import time

import pytest

from conftest import wait_until
from sar_app.config import load_config
from sar_app.bench import netns

# processes: starts OS processes (tests/conftest.py checks); long: minutes, started first when
# the tests run side by side
pytestmark = [pytest.mark.processes, pytest.mark.long]

WHY = netns.unavailable()
AREA = {"type": "Polygon", "frame": "enu",
        "coordinates": [[[0, 0], [60, 0], [60, 40], [0, 40], [0, 0]]]}
# longer than the link's lease (1 s) and the executor's ground-link timeout (5 s); shorter
# than what is left of the search after its first lane (~25 s wall at x2)
OUTAGE_S = 15.0
PORT = 7447


def host_config(tmp_path, role: str, epoch: float) -> str:
    sets = ['run.clock="wall"', "run.speed=2.0", f"run.epoch={epoch}", "run.vehicles=1",
            f'run.log_dir="{tmp_path / role}"', f'bus.connect=["tcp/127.0.0.1:{PORT}"]',
            "sim.camera_enabled=false",
            # inspections from straight above, briefly: this test is about the link, and the
            # oblique views around each of its three finds would add a minute to it
            "planner.inspect_views=0", "planner.inspect_hover_s=1.0",
            "planner.preflight_timeout_s=600.0",
            f'planner.service.state_dir="{tmp_path / role / "executor"}"',
            f'ground_station.db_path="{tmp_path / "gs.sqlite3"}"',
            "ground_station.mosaic.enabled=false", "ground_station.mission_resend_after_s=3.0"]
    # the ground's router takes the vehicles' links on its veth addresses too
    sets.append(f'bus.router_listen=["tcp/{"0.0.0.0" if role == "ground" else "127.0.0.1"}:'
                f'{PORT}"]')
    return load_config(overrides=sets, env={}).model_dump_json()


def _up(hosts, ns, cfg_json, log, *args):
    return hosts.popen(ns, ["-m", "sar_app.cli", "up", *args], log,
                       {"SAR_CONFIG_JSON": cfg_json})


@pytest.mark.skipif(bool(WHY), reason=WHY or "-")
def test_vehicle_flies_on_through_a_ground_link_outage_and_nothing_found_is_lost(tmp_path):
    epoch = time.time()
    hosts = netns.Hosts()
    procs, probes = [], []
    try:
        link = hosts.add_vehicle("v0")
        link.rate_limit("1mbit")
        vcfg, gcfg = host_config(tmp_path, "vehicle", epoch), host_config(tmp_path, "ground", epoch)
        for d in ("vehicle", "ground"):
            (tmp_path / d).mkdir()
        # the vehicle first: its router waits for the ground's
        procs.append(_up(hosts, hosts.vehicles["v0"], vcfg, tmp_path / "up-vehicle.log",
                         "--role", "vehicle", "--vehicle", "v0", "--ground",
                         f"tcp/{link.ground_ip}:{PORT}",
                         "--only", "sim,mavlink_gateway,controller,executor,downlink"))
        procs.append(_up(hosts, hosts.ground, gcfg, tmp_path / "up-ground.log",
                         "--role", "ground"))
        gp = netns.Probe(hosts, hosts.ground, ["ground"], gcfg, tmp_path / "probe-ground.log")
        vp = netns.Probe(hosts, hosts.vehicles["v0"], ["vehicle", "v0"], vcfg,
                   tmp_path / "probe-vehicle.log")
        probes += [gp, vp]
        gp.wait_ready()
        vp.wait_ready()

        def logs() -> str:
            return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                             for p in sorted(tmp_path.rglob("*.log")))

        def status():
            return gp.ask(op="status").get("v0") or {}

        def fleet():
            return gp.ask(op="fleet") or {}

        def gs_link():
            r = gp.ask(op="http", method="GET", path="/api/v1/vehicles/v0")
            return ((r.get("body") or {}).get("link") or {}).get("ground_link", {}).get("link") \
                if r.get("status") == 200 else None

        # the ground station up, the vehicle's status heard across the link
        assert wait_until(lambda: gp.ask(op="http", method="GET",
                                         path="/api/v1/health").get("status") == 200, 120), logs()
        assert wait_until(lambda: bool(status()) and fleet().get("vehicles", {}).get(
            "v0", {}).get("link") == "up", 120), logs()
        r = gp.ask(op="http", method="POST", path="/api/v1/missions",
                   json={"name": "field", "area": AREA, "altitude_m": 15.0, "vehicles": ["v0"]})
        assert r["status"] < 300, r
        mission_id = r["body"]["id"]
        r = gp.ask(op="http", method="POST", path=f"/api/v1/missions/{mission_id}/start")
        assert r["status"] < 300, r
        assert wait_until(lambda: status().get("state") == "SEARCH"
                          and status().get("lanes_done", 0) >= 1, 240), (status(), logs())
        vp.ask(op="person", person_id="p1", world_pos=[20.0, 10.0, 0.0])

        # ---- the outage: the vehicle flies on; finds and events wait on board
        before = link.tx_bytes()
        link.set_up(False)
        t_cut = time.monotonic()
        # the ground station shows it (the coordinator: no status for link_lost_after_wall_s)
        assert wait_until(lambda: gs_link() == "lost", 10), fleet()
        t_lost_seen = time.monotonic() - t_cut
        vp.ask(op="person", person_id="p2", world_pos=[50.0, 30.0, 0.0])
        vp.ask(op="person", person_id="p3", world_pos=[55.0, 5.0, 0.0])
        # the operator's hold through the ground station: pending while the link is down
        r = gp.ask(op="http", method="POST", path=f"/api/v1/missions/{mission_id}/pause")
        assert r["status"] < 300, r
        hold = r["body"]["command_id"]

        def hold_state():
            return (gp.ask(op="http", method="GET", path=f"/api/v1/commands/{hold}")
                    .get("body") or {}).get("state")
        assert hold_state() == "pending"
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - t_cut)))   # the outage's length
        during = status()
        assert hold_state() == "pending"
        link.set_up(True)
        # ---- back: the hold is carried out, the finds and events arrive, the mission ends
        assert wait_until(lambda: status().get("state") == "HOLD", 30), (status(), logs())
        assert wait_until(lambda: gs_link() == "up", 30), fleet()
        assert wait_until(lambda: hold_state() == "done", 30), hold_state()
        r = gp.ask(op="http", method="POST", path=f"/api/v1/missions/{mission_id}/resume")
        assert r["status"] < 300, r
        assert wait_until(lambda: status().get("finished") and status().get("state") == "DONE",
                          400), (status(), logs())
        assert wait_until(lambda: fleet().get("state") == "COMPLETE", 30), fleet()
        persons = gp.ask(op="http", method="GET", path="/api/v1/persons")["body"]
        events = gp.ask(op="http", method="GET", path="/api/v1/events?limit=1000")["body"]
        link_bytes = link.tx_bytes() - before
    finally:
        for p in probes:
            p.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except Exception:
                p.kill()
        hosts.close()
    texts = [e["text"] for e in events]
    # every person confirmed on board reached the store, once each
    ids = sorted(p.get("person_id") for p in persons)
    assert ids == ["p1", "p2", "p3"], persons
    # the ground station reported the link lost and back (the coordinator's events)
    assert any("v0: ground link lost" in t for t in texts), texts
    assert any("v0: ground link back" in t for t in texts), texts
    # the executor's events made during the outage arrived once each, in order
    run_logs = {p.name: p.read_text(errors="replace") for p in tmp_path.rglob("*.log")}
    ex_log = next(v for k, v in run_logs.items() if k.startswith("executor-v0"))
    found = [t for t in texts if t.startswith("v0: person p") and " found at " in t]
    assert sorted(found) == sorted(set(found)) and len(found) == 3, found
    assert any("ground link lost: continue" in t for t in texts), texts
    for t in found:
        assert t.split(" found at ")[0] in ex_log
    # the hold sent during the outage: answered after it, carried out
    answer = [e for e in events if e.get("command_id") == hold and e["source"] == "coordinator"]
    assert len(answer) == 1 and answer[0]["accepted"], answer
    # the control path never noticed the outage
    gw = next(v for k, v in run_logs.items() if k.startswith("mavlink_gateway-v0"))
    sim = next(v for k, v in run_logs.items() if k.startswith("sim-v0"))
    assert "controller silent" not in gw and "Failsafe" not in sim and "Failsafe" not in gw
    assert during.get("state") in ("SEARCH", "INSPECT", "RESUME", "TRANSIT"), during
    print(f"field link: link lost seen after {t_lost_seen:.1f} s; the vehicle tx "
          f"{link_bytes / 1e3:.0f} kB over the flight; persons {ids}")
