"""Loss and delay on the MAVLink link, through a lossy/delaying UDP relay the test puts between
the sim's endpoint and the gateway (real chain, mission flying): the gateway's link health
flags it (latency from TIMESYNC; receive-side loss from MAVLink sequence numbers), and the
autopilot's offboard-loss failsafe fires when the setpoints stop for COM_OF_LOSS_T, not before
(a shorter gap, a delay or a 20 % loss do not trip it); after the gap the mission resumes."""
from __future__ import annotations

import time

from conftest import free_udp_port, wait_until
from services.common.messages import ServiceHealthMsg
from support.fault_relay import UdpRelay
from support.fault_stack import Chain, chain_config
import pytest


SPEED = 2.0


def _failsafes(rec, since: float) -> list:
    return [a for a in rec.ap_since(since) if a.failsafe]


def _first_time(pred, timeout: float, step: float = 0.01) -> float | None:
    """time.monotonic() when pred() first held, None if not within timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return time.monotonic()
        time.sleep(step)
    return None


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
@pytest.mark.serial("chain")   # timed against link timeouts (tests/conftest.py SERIAL_LANES)
def test_mavlink_loss_delay_flagged_and_failsafe_at_threshold(tmp_path):
    gw_port = free_udp_port()
    # COM_OF_LOSS_T 2 s sim (PX4's default is 1 s): 1 s wall at x2. With 1 s (0.5 s wall, the
    # half-threshold cut 0.25 s) a stall of a quarter second anywhere in the chain on a loaded
    # machine (relay, gateway, controller) added to the test's own cuts and tripped the failsafe
    # where the test says it must not; the threshold is what is tested, not its value.
    # Wall clock: a lossy, delayed link is a real autopilot's radio (in lockstep the sim would
    # stand still through the cuts and ask again, and no loss would ever reach the failsafe).
    cfg = chain_config(speed=SPEED, **{"mavlink_gateway.connection": f"udpin:127.0.0.1:{gw_port}",
                                       "sim.failsafe.loss_timeout_s": 2.0,
                                       "run.clock": '"wall"'})
    ap = cfg.mavlink_gateway
    relay = UdpRelay((ap.host, ap.autopilot_port), ("127.0.0.1", gw_port), seed=1)
    cfg.mavlink_gateway.gateway_port = relay.listen_port     # the sim sends to the relay
    loss_t_wall = cfg.sim.failsafe.loss_timeout_s / SPEED    # COM_OF_LOSS_T in wall seconds
    relay.start()
    try:
        with Chain(cfg, tmp_path) as ch:
            rec = ch.rec
            health: list = []
            rec.bus.subscribe("sar/v0/health/mavlink_gateway", ServiceHealthMsg,
                              lambda k, m: health.append(m.info))
            ch.start_mission()
            ch.wait_search()
            # 1. delay: 60 ms each way shows as link latency; no failsafe
            t0 = time.monotonic()
            relay.set(delay_s=0.06)
            assert wait_until(lambda: (a := rec.last_ap()) is not None and a.latency_ms > 45,
                              8), rec.last_ap()
            relay.set(delay_s=0.0)
            # 2. 20 % loss both ways: counted on the gateway's side from sequence gaps
            assert wait_until(lambda: health and "rx_lost" in health[-1], 5), health[-1:]
            h0 = health[-1]
            relay.set(loss=0.2)
            time.sleep(4.0)
            relay.set(loss=0.0)
            assert wait_until(lambda: len(health) >= 2 and health[-1] is not h0, 3)
            h1 = health[-1]
            lost = h1["rx_lost"] - h0["rx_lost"]
            got = h1["messages"] - h0["messages"]
            # generous: the relay and the sequence-gap count see 20 % +- a loaded machine
            assert lost > 0 and 0.1 < lost / (lost + got) < 0.5, (h0, h1)
            # 3. setpoints cut for half COM_OF_LOSS_T: no failsafe
            time.sleep(0.5)
            relay.blackout(0.5 * loss_t_wall, "up")
            time.sleep(0.5 * loss_t_wall + 1.5)
            assert not _failsafes(rec, t0), (_failsafes(rec, t0)[:1], relay.max_stall_s)
            assert not rec.has_text("Failsafe"), (rec.texts(), relay.max_stall_s)
            # 4. setpoints cut for 4 x COM_OF_LOSS_T: the failsafe fires at the threshold. Seen
            # from the autopilot's STATUSTEXT, or its status (mode, failsafe flag: at 2 Hz, but
            # repeated) should that one datagram be lost.
            t_cut = relay.blackout(4 * loss_t_wall, "up")
            fired = _first_time(lambda: rec.has_text("Failsafe: offboard lost")
                                or bool(_failsafes(rec, t_cut)), 10)
            assert fired is not None, (rec.texts(), relay.max_stall_s)
            after = fired - t_cut
            # Not before: the autopilot times the loss on the physics' clock, which may run up
            # to sim.max_lag_s behind the run's clock and catch up (services/sim/service.py), so
            # on the wall clock it can fire that much early; later by the status' period.
            early = cfg.sim.max_lag_s / SPEED + 0.05
            assert loss_t_wall - early <= after <= loss_t_wall + 1.5, \
                (after, loss_t_wall, relay.max_stall_s)
            assert wait_until(lambda: rec.has_text("holding until the controller streams"), 5)
            # 5. the link back: the autopilot takes the setpoints again, the mission goes on
            assert wait_until(lambda: rec.has_text("controller streaming again"), 30), rec.texts()
            assert wait_until(lambda: (s := rec.last_status("v0")) is not None
                              and s.state in ("RESUME", "SEARCH"), 10), rec.states_seen("v0")
    finally:
        relay.close()
    assert relay.counts["dropped_up"] > 0 and relay.counts["dropped_down"] > 0, relay.counts
