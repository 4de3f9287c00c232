"""Fuzzing: random, hostile and mutated MAVLink frames into the gateway and the sim's endpoint.
Neither crashes, bad frames are counted, and the link still works afterwards. (`sar mavlink fuzz`
fires 100k frames at each; the slow test below runs it.)"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import wait_until
from services.mavlink_gateway.bench import fuzz_frames, fuzz_udp
from services.mavlink_gateway.link import FrameStats, new_parser, parse_datagram
from services.sim.px4_runner import EndpointRunner

from test_mavlink_link import link_cfg, make_gateway

REPO = Path(__file__).resolve().parents[1]


def test_parser_counts_bad_frames_and_never_raises():
    stats = FrameStats()
    mav = new_parser(2, 191)
    good = 0
    for data in fuzz_frames(3000, seed=7):
        good += len(parse_datagram(mav, data, stats))
    snap = stats.snapshot()
    assert snap["bad_frames"] > 1000          # the random third and most mutations
    assert 300 < good < 3000                  # the valid hostile third parses
    assert snap["messages"] == good


def test_fuzz_endpoint_and_gateway_over_udp():
    cfg = link_cfg()
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(5)
        g = cfg.mavlink_gateway
        fuzz_udp((g.host, g.autopilot_port), 3000, seed=1, rate_hz=5000)
        fuzz_udp((g.host, g.gateway_port), 3000, seed=2, rate_hz=5000)
        assert runner.error is None and all(t.is_alive() for t in gw._threads)
        assert runner.ep.stats.bad_frames > 1000 and gw.stats.bad_frames > 1000
        # both ends still work: the fuzzer's hostile commands may have changed the mode; the
        # link, parameters and commands still answer
        # (a fuzzed HEARTBEAT may have drawn the endpoint's stream away: the gateway's next
        # 1 Hz HEARTBEAT draws it back)
        assert wait_until(lambda: gw.read_params(["MPC_THR_HOVER"], 0.2).get("MPC_THR_HOVER", 0) > 0, 5)
        assert wait_until(lambda: gw.connected, 3)
        assert gw.command("land").accepted
    finally:
        gw.close()
        runner.stop()


@pytest.mark.slow
def test_fuzz_100k_frames_cli():
    out = subprocess.run([sys.executable, "-m", "services.common.cli", "mavlink", "fuzz",
                          "--frames", "100000"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["still_linked"]
    assert res["endpoint"]["bad_frames"] > 30000 and res["gateway"]["bad_frames"] > 30000


def test_service_chain_over_zenoh():
    """The gateway SERVICE (own process) between the sim endpoint and a controller on Zenoh:
    states go out as VehicleState, setpoints come back as SET_ATTITUDE_TARGET (the bench's
    chain, briefly; figures are checked by `sar bench mavlink`, not here)."""
    from services.mavlink_gateway.bench import run_bench
    res = run_bench(duration_s=2.0, warmup_s=0.5)
    assert res["setpoint_hz"] > 20
    assert res["loop_latency_ms"]["median"] is not None and res["loop_latency_ms"]["median"] > 0
    assert res["telemetry_msg_s"] > 300
