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
from sar_app.bench.mavlink import fuzz_frames, fuzz_udp
from services.shared.mavlink.link import FrameStats, mavlink, new_parser, parse_datagram
from services.sim.px4_runner import EndpointRunner

from support.mavlink_rig import link_cfg, make_gateway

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
    """Seeded fuzz into both ends, then what must hold whatever the fuzz changed (it may switch
    modes, arm, change message rates; it sends no PARAM_SET, so parameters keep their values):
    neither end crashed, every datagram taken off a socket was parsed or counted as bad, the
    link is up (HEARTBEAT cannot be switched off), a parameter reads and a command is answered.
    The counts are of what each end received: how many datagrams the kernel delivers at 5 kHz
    depends on the machine, not on the code."""
    cfg = link_cfg()
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(5)
        g = cfg.mavlink_gateway
        before = [runner.ep.stats.snapshot(), gw.stats.snapshot()]
        fuzz_udp((g.host, g.autopilot_port), 3000, seed=1, rate_hz=5000)
        fuzz_udp((g.host, g.gateway_port), 3000, seed=2, rate_hz=5000)
        assert runner.error is None and all(t.is_alive() for t in gw._threads)
        for stats, b in zip((runner.ep.stats, gw.stats), before):
            assert wait_until(lambda: stats.snapshot()["datagrams"] - b["datagrams"] >= 500, 5)
            snap = stats.snapshot()
            got = snap["datagrams"] - b["datagrams"]
            # a third is random bytes, most mutated frames break: at least a third is bad
            assert snap["bad_frames"] - b["bad_frames"] >= got / 3 - 50, snap
        assert wait_until(lambda: gw.connected, 5)
        assert gw.read_params(["MPC_THR_HOVER"], 10).get("MPC_THR_HOVER", 0) > 0
        ack = gw.command("land")                 # accepted, or refused with a reason
        assert ack.result and not ack.result.startswith("TIMEOUT"), ack.result
    finally:
        gw.close()
        runner.stop()


def test_heartbeat_interval_cannot_be_switched_off():
    """A SET_MESSAGE_INTERVAL for HEARTBEAT (a fuzzed or hostile one) is denied: the link's
    presence rests on it."""
    cfg = link_cfg()
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = make_gateway(cfg)
    try:
        assert gw.wait_connected(5)
        # the gateway's own stream set-up sends SET_MESSAGE_INTERVAL too (acks carry no id)
        assert gw.configured.wait(20)
        res, _ = gw._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                  [mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1])
        assert res == mavlink.MAV_RESULT_DENIED
        res, _ = gw._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                  [mavlink.MAVLINK_MSG_ID_ATTITUDE, float("nan")])
        assert res == mavlink.MAV_RESULT_DENIED
        t0 = gw.tel.last_heartbeat
        assert wait_until(lambda: gw.tel.last_heartbeat > t0, 3)
    finally:
        gw.close()
        runner.stop()


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
@pytest.mark.slow
def test_fuzz_100k_frames_cli():
    out = subprocess.run([sys.executable, "-m", "sar_app.cli", "mavlink", "fuzz",
                          "--frames", "100000"], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["still_linked"]
    assert res["endpoint"]["bad_frames"] > 30000 and res["gateway"]["bad_frames"] > 30000


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
def test_service_chain_over_zenoh():
    """The gateway SERVICE (own process) between the sim endpoint and a controller on Zenoh:
    states go out as VehicleState, setpoints come back as SET_ATTITUDE_TARGET (the bench's
    chain, briefly; figures are checked by `sar bench mavlink`, not here)."""
    from sar_app.bench.mavlink import run_bench
    res = run_bench(duration_s=2.0, warmup_s=0.5)
    assert res["setpoint_hz"] > 20
    assert res["loop_latency_ms"]["median"] is not None and res["loop_latency_ms"]["median"] > 0
    assert res["telemetry_msg_s"] > 300


def test_sar_mavlink_fuzz_command_reports_and_stays_linked(capsys):
    """`sar mavlink fuzz` end to end in this process (its imports broke unseen once)."""
    from sar_app.cli import main
    assert main(["mavlink", "fuzz", "--frames", "300", "--seed", "3"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["still_linked"] and out["frames_each"] == 300
    assert out["endpoint"]["bad_frames"] > 0 and out["gateway"]["bad_frames"] > 0
