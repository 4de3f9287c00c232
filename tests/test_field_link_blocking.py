"""Head-of-line blocking over a radio link, on real hosts (network namespaces joined by a veth
link rate-limited to 1 Mbit/s, a zenoh router in each): vehicle services send the ground more
events than the link takes at once, while one of them publishes its state at 100 Hz (heard on
board) and its status at 10 Hz (heard by the ground). The state stream must not stop:
- a router stops reading a session while one of its BLOCK messages waits for room on the
  congested link: over the field link the Bus sends BLOCK topics from a session of its own
  (on one machine, "full", one session: the routers' queue takes a burst of 800 kB);
- several services waiting at once (a vehicle whose link came back, every cache answering the
  ground's catch-up: mode "history") block as many of the router's reading threads: our
  routers have 16 (bus.router_rx_threads), zenoh's 2;
- a message that finds its lane (priority) to the link full holds the lane for every sender
  of that priority while it waits: our routers queue 16 batches per lane
  (bus.router_tx_queue_batches), zenoh 2, and no DROP topic shares a lane with BLOCK ones or
  with zenoh's replies (services/common/topics.py);
- zenoh writes every link on one thread: the task writing to the congested link holds it and
  the router's local links (the state to the session that listens on board) wait behind it:
  our routers have 8 (bus.router_tx_threads).
A stream that stops and never comes back within the window counts as a gap to its end. The
control case runs the routers as zenoh sets them up: the stream stalls, so the measure
can fail."""
from __future__ import annotations

import json

import pytest

from conftest import wait_until
from sar_app.bench import netns
from sar_app.config import load_config

# processes: starts OS processes (tests/conftest.py checks); serial, lane "link": it times a
# 100 Hz stream against the gateway's 300 ms silent-controller timeout, so `make test` runs it
# after the others, beside at most one flight-chain test (tests/conftest.py SERIAL_LANES)
pytestmark = [pytest.mark.processes, pytest.mark.serial("link")]

WHY = netns.unavailable()
PORT = 7447
SILENT_MS = 300.0      # the gateway's silent-controller timeout: a gap the control loop notices


def _subscribed(log) -> bool:
    return log.is_file() and "subscribed" in log.read_text()


GROUND_LISTENER = """
import sys, time
from sar_app.config import load_config
from services.common.bus import Bus
cfg = load_config(overrides=[], env={"SAR_CONFIG_JSON": sys.argv[1]})
n = [0]
with Bus(cfg, "ground_station") as b:
    b.subscribe_topic("events", lambda k, m: n.__setitem__(0, n[0] + 1))
    # the status crosses the link only while the ground listens: what shares its lane
    b.subscribe_topic("autopilot/status", lambda k, m: None, vehicle="v0")
    print("subscribed", flush=True)
    while True:
        time.sleep(1)
        print("events", n[0], flush=True)
"""


# the routers as zenoh sets them up (2 reading threads, 1 writing, 2 batches per lane): the
# control case
ZENOH_ROUTER = ["bus.router_rx_threads=2", "bus.router_tx_threads=1",
                "bus.router_tx_queue_batches=2"]


def _config(port: int, ground_link: str, router: str):
    return load_config(overrides=[f'bus.connect=["tcp/127.0.0.1:{port}"]',
                                  f'run.ground_link="{ground_link}"', 'run.clock="wall"',
                                  *(ZENOH_ROUTER if router == "zenoh" else [])], env={})


@pytest.mark.skipif(bool(WHY), reason=WHY or "-")
@pytest.mark.parametrize("ground_link,senders,mode,router", [
    ("field", 4, "live", "ours"), ("field", 4, "history", "ours"), ("full", 1, "live", "ours"),
    ("field", 4, "history", "zenoh")])
def test_a_burst_for_the_ground_does_not_stall_the_state_stream(tmp_path, ground_link, senders,
                                                                mode, router):
    hosts = netns.Hosts()
    procs = []
    try:
        lk = hosts.add_vehicle("v0")
        lk.rate_limit("1mbit")
        cfg = _config(PORT, ground_link, router)
        env = {"SAR_CONFIG_JSON": cfg.model_dump_json()}
        procs.append(hosts.popen(hosts.ground, ["-m", "sar_app.router", "--listen",
                                                f"tcp/0.0.0.0:{PORT}"], tmp_path / "rg.log", env))
        procs.append(hosts.popen(hosts.vehicles["v0"], [
            "-m", "sar_app.router", "--listen", f"tcp/127.0.0.1:{PORT}", "--connect",
            f"tcp/{lk.ground_ip}:{PORT}"], tmp_path / "rv.log", env))
        ground_sub = tmp_path / "sub.log"

        def listen():
            procs.append(hosts.popen(hosts.ground, ["-c", GROUND_LISTENER, cfg.model_dump_json()],
                                     ground_sub))
            assert wait_until(lambda: _subscribed(ground_sub), 60), ground_sub.read_text()

        if mode == "live":
            listen()
        out = tmp_path / "burst.log"
        go = tmp_path / "go"
        burst = hosts.popen(hosts.vehicles["v0"], ["-m", "tests.support.radio_burst",
                                                   str(senders), mode, str(go)], out,
                            {"SAR_CONFIG_JSON": cfg.model_dump_json()})
        procs.append(burst)
        if mode == "history":     # the ground joins once the caches hold the events
            assert wait_until(lambda: "cached" in out.read_text(), 60), out.read_text()
            listen()
            go.touch()            # the window starts with the ground's catch-up
        assert burst.wait(120) == 0, out.read_text()[-3000:]
        got = json.loads(out.read_text().strip().splitlines()[-1])
        print(ground_link, router, got)

        def heard() -> list:
            return [x.split() for x in ground_sub.read_text().splitlines()
                    if x.startswith("events")]

        # the burst did go to the ground (the history may still be on its way)
        assert wait_until(lambda: heard() and int(heard()[-1][1]) > 0, 60), heard()
        if mode == "live":
            assert got["max_gap_before_ms"] < SILENT_MS, got
        if router == "ours":
            assert got["max_gap_burst_ms"] < SILENT_MS, got
        else:
            assert got["max_gap_burst_ms"] >= SILENT_MS, got   # zenoh's router: stalled
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(10)
        hosts.close()
