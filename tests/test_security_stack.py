"""The launcher's stack under the `acl` profile, with real processes: the router (sar router,
ACL generated from the catalog), the sim and the controller log in with their own names and
fly; a session logged in as the detector cannot inject references."""
from __future__ import annotations

import time

import numpy as np

from conftest import free_port, wait_until
from sar_app import router_configs
from services.common.security import OPERATOR_USER
from services.common.bus import Bus
from sar_app.config import load_config
from sar_app.launcher import SERVICES, Launcher
from services.common.messages import ReferenceMsg
import pytest

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def test_sim_and_controller_fly_under_acl(tmp_path):
    creds = tmp_path / "users.txt"
    router_configs.make_dev_credentials(creds)
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(overrides=[
        f'bus.connect=["{ep}"]', f'bus.router_listen=["{ep}"]', 'bus.security.profile="acl"',
        f'bus.security.credentials_file="{creds}"', 'sim.link="zenoh"', "run.speed=2.0",
        "sim.camera_enabled=false", f'run.log_dir="{tmp_path}"'], env={})
    launcher = Launcher(cfg, services=[s for s in SERVICES if s.name in ("sim", "controller")],
                        console=lambda s: None)
    launcher.start()
    cfg = launcher.cfg  # with the run's epoch
    planner = operator = intruder = None
    try:
        planner = Bus(cfg, "executor", "v0", liveliness=False, health=False)
        intruder = Bus(cfg, "detector", "v0", liveliness=False, health=False)
        for b in (planner, intruder):    # references stamped in the sim's (lockstep) time
            b.clock.attach(b)
        op_cfg = cfg.model_copy(deep=True)
        op_cfg.bus.security.user = OPERATOR_USER
        operator = Bus(op_cfg, "status", "fleet", liveliness=False, health=False)
        truth = operator.latest("truth", "v0")
        refs: list[ReferenceMsg] = []
        operator.subscribe_topic("reference", lambda k, m: refs.append(m), "v0")
        setpoints = operator.latest("setpoint/attitude", "v0")
        target = [0.0, 0.0, 1.5]

        def fly() -> bool:
            planner.publish("reference", ReferenceMsg(pos=target, mode="track"), vehicle="v0")
            m = truth.get()
            return m is not None and abs(m.pos[2] - target[2]) < 0.2
        assert wait_until(fly, timeout=40, step=0.02), (truth.get(), launcher.log_dir)
        assert setpoints.get() is not None  # the controller's stream reached the operator
        assert all(r.mode == "track" for r in refs)
        # the detector may not publish references: its "land" never arrives, the hover holds
        n_before = len(refs)
        # for 5 s of sim time (the step's overshoot settles meanwhile)
        t_end, wall_end = truth.get().stamp + 5.0, time.monotonic() + 60.0
        while truth.get().stamp < t_end and time.monotonic() < wall_end:
            intruder.publish("reference", ReferenceMsg(pos=[0.0, 0.0, 0.0], mode="idle"),
                             vehicle="v0")
            planner.publish("reference", ReferenceMsg(pos=target, mode="track"), vehicle="v0")
            time.sleep(0.02)
        assert len(refs) > n_before and all(r.mode == "track" for r in refs)
        assert np.isclose(truth.get().pos[2], target[2], atol=0.3), (truth.get(), launcher.log_dir)
        assert sum(c.restarts for c in launcher.children) == 0
    finally:
        for b in (planner, intruder, operator):
            if b is not None:
                b.close()
        launcher.stop()
