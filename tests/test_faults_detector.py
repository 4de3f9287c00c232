"""Kill the detector (real processes under the launcher: router, sim rendering the camera, the
detector, the executor and coordinator with a mission loaded, the ground station): the launcher restarts it, the
restarted detector processes frames again and re-confirms the person under a new id (its state
is in memory only, see services/detector/service.py), and no confirmed person is lost where it
matters: the vehicle's executor still has it, once (it merges persons by position, so the
re-confirmation is not a second person), and the ground station still lists it.

Small and fast: the sim's camera renders from the `state` this test publishes (sim.link
camera_only: no physics, no gateway, no controller), a 40 x 40 m world with one lying person,
and the vehicle "hovering" 15 m above that person, so every frame shows it."""
from __future__ import annotations

import math
import threading
import time

import httpx

from conftest import bus_config, free_port, wait_until
from sar_app.bench.gs_harness import gs_config
from services.common import messages as m
from services.common import topics as tp
from support.fault_stack import SIGKILL, Chain
from support.planner_procs import SMALL_AREA
import pytest

# processes: starts OS processes (tests/conftest.py checks); serial: its faults are timed
# against leases and failsafe timeouts, so `make test` runs it after the others, one
# flight-chain test at a time (lane "chain", tests/conftest.py SERIAL_LANES)
pytestmark = [pytest.mark.processes, pytest.mark.serial("chain")]

SERVICES = ("sim", "detector", "executor", "coordinator", "ground_station")
OP = {"Authorization": "Bearer dev-operator"}
ALT_M = 15.0


def _config(tmp_path):
    cfg = bus_config(f"tcp/127.0.0.1:{free_port()}", **{
        "run.speed": 1.0, "run.epoch": time.time(), "run.seed": 3,
        "sim.link": '"camera_only"', "sim.camera.rate_hz": 2.0, "sim.camera.trigger": '"interval"',
        "sim.world.size_m": "[40.0, 40.0]", "sim.world.origin_m": "[-20.0, -20.0]",
        "sim.world.scatter_area_m": "[-4.0, -4.0, 4.0, 4.0]", "sim.world.n_persons": 1,
        "sim.world.person_pose_weights": "[0.0, 0.0, 1.0]", "sim.world.n_distractors": 0,
        "sim.world.trees_per_ha": 0.0, "sim.world.n_paths": 0})
    return gs_config(cfg, tmp_path / "gs.sqlite3")


class Hover(threading.Thread):
    """Publishes the vehicle's `state`: level, 15 m above (x, y), at 20 Hz wall."""

    def __init__(self, bus, clock, xy):
        super().__init__(daemon=True)
        self.bus, self.clock, self.xy, self.stop = bus, clock, xy, threading.Event()

    def run(self):
        pub = self.bus.publisher("state", vehicle="v0")
        while not self.stop.wait(0.05):
            pub.put(m.VehicleStateMsg(stamp=self.clock.now(), pos=[*self.xy, ALT_M],
                                      armed=True, landed=False, source="sim"),
                    stamp=self.clock.now())


def _world_persons(bus) -> list:
    for reply in bus.session.get(tp.TOPICS["world/truth"].key(), timeout=2.0):
        if reply.ok is not None:
            return m.WorldTruthMsg.decode(reply.ok.payload.to_bytes()).persons
    return []


def _gs_persons(url: str) -> list[dict]:
    try:
        return httpx.get(url + "/api/v1/persons", headers=OP, timeout=5).json()
    except httpx.HTTPError:     # not answering yet (a loaded machine): nothing listed
        return []


def _gs_person_ids(url: str) -> set[str]:
    return {p["person_id"] for p in _gs_persons(url)}


def test_detector_sigkill_restarted_and_no_confirmed_person_lost(tmp_path):
    cfg = _config(tmp_path)
    gs_url = f"http://{cfg.ground_station.host}:{cfg.ground_station.port}"
    with Chain(cfg, tmp_path, services=SERVICES) as ch:
        rec = ch.rec
        persons: list = []            # (monotonic, msg) of every `persons` message of v0
        health: list = []             # the detector's health messages
        rec.bus.subscribe_topic("persons", lambda k, p: persons.append((time.monotonic(), p)),
                                "v0")
        rec.bus.subscribe(tp.health_key("v0", "detector"), m.ServiceHealthMsg,
                          lambda k, h: health.append(h))
        truth: list = []
        assert wait_until(lambda: bool(truth.extend(_world_persons(rec.bus)) or truth), 60,
                          0.5), ch.console
        px, py = truth[0][:2]
        hover = Hover(rec.bus, rec.bus.clock, (px, py))
        hover.start()
        try:
            # the executor has a mission loaded, so it keeps the persons reported for it
            ans = rec.answer(rec.send("load", area=SMALL_AREA, crs_enu=True), 30)
            assert ans is not None and ans.accepted, rec.texts()
            # the first detector confirms the person (the executor announces it: it has it)
            near = lambda p: math.dist(p.world_pos[:2], (px, py)) < 2.0  # noqa: E731
            assert wait_until(lambda: any(near(p) for _, p in persons), 90, 0.1), \
                ([p for _, p in persons], truth, ch.console)
            first = next(p for _, p in persons if near(p))
            assert wait_until(lambda: rec.has_text(f"v0: person {first.person_id} found"),
                              10, 0.1), rec.texts()
            assert wait_until(lambda: first.person_id in _gs_person_ids(gs_url), 30, 0.2)

            # kill -9 the detector: the launcher restarts it
            pid0 = ch.pid("detector")
            ch.signal("detector", SIGKILL)
            t_kill = time.monotonic()
            assert wait_until(lambda: any("detector[v0] exited (signal 9)" in c
                                          for c in ch.console), 15), ch.console
            assert wait_until(lambda: ch.pid("detector") != pid0, 20), ch.console
            pid1 = ch.pid("detector")
            # the restarted detector processes frames again...
            assert wait_until(lambda: any(h.pid == pid1 and h.info.get("frames_processed", 0)
                                          >= 2 for h in health), 60, 0.2), \
                (health[-1:], ch.console)
            # ...and re-confirms the person: a new id (its state was in memory) at that place
            def again():
                return next((p for t, p in persons if t > t_kill and near(p)
                             and p.person_id != first.person_id), None)
            assert wait_until(lambda: again() is not None, 60, 0.2), \
                ([p for _, p in persons], ch.console)
            p2 = again()
            # the executor takes a report at its next tick (50 Hz) and says what it holds in
            # its 2 Hz status: one stamped after the re-confirmation has seen it
            assert wait_until(lambda: (s := rec.last_status("v0")) is not None
                              and s.stamp > p2.stamp + 0.6, 30, 0.2), rec.last_status("v0")

            # nothing lost: the executor still has the person, once (merged by position)...
            found = [t for t in rec.texts() if t.startswith("v0: person") and " found " in t]
            assert any(f"person {first.person_id} found" in t for t in found), found
            assert not any(f"person {p2.person_id} found" in t for t in found), found
            assert wait_until(lambda: (s := rec.last_status("v0")) is not None
                              and s.persons_found == len(found), 5), (rec.last_status("v0"),
                                                                      found)
            # ...and the ground station still lists it, once: the re-confirmation under the
            # new id is merged into the stored person by position
            def gs_merged():
                ps = _gs_persons(gs_url)
                return (len(ps) == 1 and ps[0]["person_id"] == first.person_id
                        and f"v0/{p2.person_id}" in ps[0]["merged"])
            assert wait_until(gs_merged, 10, 0.2), _gs_persons(gs_url)
        finally:
            hover.stop.set()
        assert ch.launcher.child("detector", "v0").restarts == 1
