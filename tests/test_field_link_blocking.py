"""Head-of-line blocking over a radio link, on real hosts (network namespaces joined by a veth
link rate-limited to 1 Mbit/s, a zenoh router in each): vehicle services send bursts of events
the link cannot take at once while one of them publishes its state at 100 Hz. A router stops
reading a session while one of its BLOCK messages waits for room on the congested link; with
the field ground link (run.ground_link = "field") the Bus publishes BLOCK topics from a session
of its own, so the state stream goes on. The same burst from one session ("full") stalls it:
the measure can fail. Several services bursting at once (a vehicle whose link came back: every
cache answers the ground's catch-up) block as many of the router's reading threads, so the
router runs with more of them than zenoh's 2 (bus.router_rx_threads): with 2, 4 senders stall
the state stream for seconds."""
from __future__ import annotations

import json

import pytest

from conftest import wait_until
from sar_app.bench import netns
from sar_app.config import load_config

# processes: starts OS processes (tests/conftest.py checks); serial: it times a 100 Hz stream
# against the gateway's 300 ms silent-controller timeout, so `make test` runs it alone
pytestmark = [pytest.mark.processes, pytest.mark.serial]

WHY = netns.unavailable()
PORT = 7447
SILENT_MS = 300.0      # the gateway's silent-controller timeout: a gap the control loop notices


def _subscribed(log) -> bool:
    return log.is_file() and "subscribed" in log.read_text()


@pytest.mark.skipif(bool(WHY), reason=WHY or "-")
@pytest.mark.parametrize("ground_link,senders", [("field", 1), ("field", 4), ("full", 1)])
def test_a_burst_for_the_ground_does_not_stall_the_state_stream(tmp_path, ground_link, senders):
    hosts = netns.Hosts()
    procs = []
    try:
        lk = hosts.add_vehicle("v0")
        lk.rate_limit("1mbit")
        procs.append(hosts.popen(hosts.ground, ["-m", "sar_app.router", "--listen",
                                                f"tcp/0.0.0.0:{PORT}"], tmp_path / "rg.log"))
        procs.append(hosts.popen(hosts.vehicles["v0"], [
            "-m", "sar_app.router", "--listen", f"tcp/127.0.0.1:{PORT}", "--connect",
            f"tcp/{lk.ground_ip}:{PORT}"], tmp_path / "rv.log"))
        ground_sub = tmp_path / "sub.log"
        procs.append(hosts.popen(hosts.ground, ["-c", (
            "import time, zenoh; c = zenoh.Config(); c.insert_json5('mode', '\"client\"'); "
            f"c.insert_json5('connect/endpoints', '[\"tcp/127.0.0.1:{PORT}\"]'); "
            # the router may not listen yet: its client retries
            "c.insert_json5('connect/timeout_ms', '-1'); "
            "s = zenoh.open(c); n = [0]; "
            "sub = s.declare_subscriber('sar/fleet/events', lambda x: n.__setitem__(0, n[0] + 1)); "
            "print('subscribed', flush=True)\n"
            "while True: time.sleep(1); print('events', n[0], flush=True)")], ground_sub))
        assert wait_until(lambda: _subscribed(ground_sub), 30), ground_sub.read_text()
        cfg = load_config(overrides=[f'bus.connect=["tcp/127.0.0.1:{PORT}"]',
                                     f'run.ground_link="{ground_link}"', 'run.clock="wall"'],
                          env={})
        r = hosts.run(hosts.vehicles["v0"], ["-m", "tests.support.radio_burst", str(senders)],
                      timeout=120,
                      env={"SAR_CONFIG_JSON": cfg.model_dump_json()})
        assert r.returncode == 0, r.stderr[-3000:]
        got = json.loads(r.stdout.strip().splitlines()[-1])
        print(ground_link, got)
        heard = [int(x.split()[1]) for x in ground_sub.read_text().splitlines()
                 if x.startswith("events")]
        assert heard and heard[-1] > 0, heard           # the burst did go to the ground
        assert got["max_gap_before_ms"] < SILENT_MS, got
        if ground_link == "field":
            assert got["max_gap_burst_ms"] < SILENT_MS, got
        else:
            assert got["max_gap_burst_ms"] >= SILENT_MS, got   # one session: stalled
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(10)
        hosts.close()
