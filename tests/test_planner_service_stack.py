"""The planner service flying the real chain (slow, `make test-all`): sim (PX4-like autopilot)
<- MAVLink/UDP -> gateway, controller (SFTHOSMC), planner, all as processes under the launcher,
on their own ports. A small mission goes PREFLIGHT -> ... -> DONE, landed and disarmed, with
the area covered."""
from __future__ import annotations

import threading
import time

import pytest

from conftest import bus_config, free_port, free_udp_port, wait_until
from sar_app.launcher import SERVICES, Launcher
from support.planner_procs import SMALL_AREA, Observer

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


@pytest.mark.slow
def test_mission_through_sim_gateway_controller(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = bus_config(ep, **{"run.speed": 2.0, "run.epoch": time.time(),
                            "planner.preflight_timeout_s": 600.0,
                            "sim.camera_enabled": "false",
                            "mavlink_gateway.gateway_port": free_udp_port(),
                            "mavlink_gateway.autopilot_port": free_udp_port(),
                            "mavlink_gateway.gcs_port": free_udp_port(),
                            "mavlink_gateway.gcs_bind_port": free_udp_port()})
    svcs = [s for s in SERVICES if s.name in ("sim", "mavlink_gateway", "controller", "executor", "coordinator")]
    launcher = Launcher(cfg, services=svcs, log_dir=tmp_path, console=lambda s: None)
    launcher.start()
    stop = threading.Event()
    th = threading.Thread(target=launcher.run, args=(stop,), daemon=True)
    th.start()
    obs = Observer(cfg)
    try:
        assert wait_until(lambda: obs.last_status("v0") is not None and obs.fleet, 60)
        ans = obs.answer(obs.send("start", area=SMALL_AREA, crs_enu=True), 30)
        assert ans is not None and ans.accepted, obs.texts()
        assert wait_until(lambda: obs.has_text("mission 'm1' complete"), 300, 0.2), obs.texts()
        # mission/status comes at 2 Hz sim: the one after the event shows DONE
        wait_until(lambda: obs.last_status("v0").state == "DONE", 10, 0.1)
    finally:
        stop.set()
        launcher.stop()
        obs.close()
    final = obs.last_status("v0")
    assert final.state == "DONE" and final.lanes_done == final.lanes_total == 4, final
    assert final.coverage >= 0.95, final
    assert obs.has_text("v0: landed and disarmed")
    assert obs.has_text("offboard (executor): ACCEPTED") and obs.has_text("arm (executor): ACCEPTED")
