"""MAVLink 2 signing over real UDP: the key file's permissions, SETUP_SIGNING provisioning of the
sim's PX4-like autopilot through the real `sar mavlink setup-signing` CLI (and what it must
refuse), replayed signed frames dropped by the sim endpoint, and the gateway against pymavlink's
own mavutil connection as a peer that signs and checks for itself."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from conftest import REPO, free_udp_port, wait_until
from sar_app.config import load_config
from services.common.clock import WallClock
from services.mavlink_gateway.gateway import Gateway
from services.shared.airframes import get_airframe
from services.shared.mavlink.link import (FrameStats, load_signing_key_file, mavlink, new_parser,
                                           resolve_signing_key, setup_signing,
                                           write_signing_key_file)
from services.sim.px4_runner import EndpointRunner


def link_cfg(*sets):
    ports = [free_udp_port() for _ in range(4)]
    return load_config(env={}, overrides=[
        f"mavlink_gateway.gateway_port={ports[0]}", f"mavlink_gateway.autopilot_port={ports[1]}",
        f"mavlink_gateway.gcs_port={ports[2]}", f"mavlink_gateway.gcs_bind_port={ports[3]}",
        'run.clock="wall"', "mavlink_gateway.command_timeout_s=0.5", *sets])


def make_gateway(cfg):
    return Gateway(cfg.mavlink_gateway, 0, clock=WallClock(1.0),
                   mass_kg=get_airframe(cfg.sim.airframe).mass_kg).start()


def setup_signing_cli(*args) -> tuple[int, dict, str]:
    r = subprocess.run([sys.executable, "-m", "sar_app.cli", "mavlink", "setup-signing", *args],
                       cwd=REPO, capture_output=True, text=True, timeout=90)
    out = json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else {}
    return r.returncode, out, r.stderr


def test_key_file_must_be_private_and_well_formed(tmp_path):
    key = os.urandom(32)
    f = tmp_path / "k.key"
    write_signing_key_file(f, key)
    assert f.stat().st_mode & 0o777 == 0o600
    assert load_signing_key_file(f) == key
    with pytest.raises(ValueError, match="exists"):
        write_signing_key_file(f, key)
    f.chmod(0o644)
    with pytest.raises(ValueError, match=r"readable by others \(mode 644\): chmod 600"):
        load_signing_key_file(f)
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    raw.chmod(0o600)
    assert load_signing_key_file(raw) == key
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    bad.chmod(0o600)
    with pytest.raises(ValueError, match="32-byte key"):
        load_signing_key_file(bad)
    with pytest.raises(ValueError, match="not found.*setup-signing --new-key"):
        load_signing_key_file(tmp_path / "missing.key")
    with pytest.raises(ValueError, match="not both"):
        resolve_signing_key("passphrase", str(raw))
    with pytest.raises(ValueError, match="not both"):
        link_cfg('mavlink_gateway.signing_key="x"', f'mavlink_gateway.signing_key_file="{raw}"')


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
def test_setup_signing_provisions_the_autopilot_and_refuses_takeovers(tmp_path):
    store = tmp_path / "sd" / "mavlink-signing.key"
    cfg = link_cfg(f'sim.px4.signing_key_store="{store}"')
    g = cfg.mavlink_gateway
    key_file = tmp_path / "gw.key"
    runner = EndpointRunner(cfg).start()
    gw = None
    try:
        code, out, err = setup_signing_cli("--connection", f"udpin:127.0.0.1:{g.gcs_port}",
                                           "--new-key", "--key-file", str(key_file),
                                           "--timeout", "20")
        assert code == 0 and out["ok"], (out, err)
        assert "signed with the new key" in out["detail"] and out["autopilot_system"] == 1
        key = load_signing_key_file(key_file)
        assert load_signing_key_file(store) == key             # the autopilot's store, 0600
        assert runner.ep.counters["signing_setups"] == 1

        # a gateway with the key file links and commands; an unsigned command is refused
        signed_cfg = cfg.model_copy(deep=True)
        signed_cfg.mavlink_gateway.signing_key_file = str(key_file)
        gw = make_gateway(signed_cfg)
        assert gw.wait_connected(10)
        assert wait_until(lambda: "MPC_THR_HOVER" in gw.params, 10)   # answered: admitted
        rejected = runner.ep.stats.unsigned_rejected
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        intruder.sendto(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(
            new_parser(1, 190)), (g.host, g.autopilot_port))
        intruder.close()
        assert wait_until(lambda: runner.ep.stats.unsigned_rejected > rejected, 3)
        assert not runner.ep.ap.armed

        # takeover: an unsigned SETUP_SIGNING with an attacker's key is refused; so is one
        # through the CLI that does not know the key in force
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mav = new_parser(255, 190)
        attacker.sendto(mavlink.MAVLink_setup_signing_message(
            1, 1, list(os.urandom(32)), 1).pack(mav), (g.host, g.gcs_bind_port))
        attacker.close()
        other = tmp_path / "attacker.key"
        code, out, _ = setup_signing_cli("--connection", f"udpin:127.0.0.1:{g.gcs_port}",
                                         "--new-key", "--key-file", str(other), "--timeout", "4")
        assert code == 1 and not out["ok"]
        assert runner.ep.counters["signing_setups"] == 1
        assert load_signing_key_file(store) == key
        assert gw.wait_connected(1) and gw.connected

        # turning signing off needs the key in force
        code, out, _ = setup_signing_cli("--connection", f"udpin:127.0.0.1:{g.gcs_port}",
                                         "--disable", "--current-key-file", str(key_file),
                                         "--timeout", "20")
        assert code == 0 and "unsigned" in out["detail"], out
        assert runner.ep.counters["signing_disabled"] == 1 and not store.exists()
    finally:
        if gw is not None:
            gw.close()
        runner.stop()


def test_a_stored_key_survives_an_autopilot_restart(tmp_path):
    store = tmp_path / "mavlink-signing.key"
    key = os.urandom(32)
    write_signing_key_file(store, key)
    cfg = link_cfg(f'sim.px4.signing_key_store="{store}"')
    runner = EndpointRunner(cfg, gcs_link=False)
    try:
        assert runner.ep.links[0].mav.signing.secret_key == key
    finally:
        runner.ep.close()


def test_replayed_signed_frames_are_dropped_by_the_endpoint():
    key = os.urandom(32)
    cfg = link_cfg(f'mavlink_gateway.signing_key="{key.hex()}"')
    g = cfg.mavlink_gateway
    runner = EndpointRunner(cfg, gcs_link=False).start()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        mav = new_parser(1, 190)
        setup_signing(mav, key, 3, FrameStats())
        frame = mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(mav)
        s.sendto(frame, (g.host, g.autopilot_port))
        assert wait_until(lambda: runner.ep.counters["commands"] == 1, 3)
        bad = runner.ep.stats.snapshot()["bad_reasons"].get("signature", 0)
        for _ in range(5):                       # the same bytes again: a replay
            s.sendto(frame, (g.host, g.autopilot_port))
        assert wait_until(lambda: runner.ep.stats.snapshot()["bad_reasons"].get(
            "signature", 0) >= bad + 5, 3)
        # a fresh frame from the same sender is still admitted
        s.sendto(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(mav),
            (g.host, g.autopilot_port))
        assert wait_until(lambda: runner.ep.counters["commands"] == 2, 3)
    finally:
        s.close()
        runner.stop()


def test_gateway_against_a_pymavlink_peer_that_checks_signatures(tmp_path):
    """pymavlink's mavutil plays the autopilot with signing set up its own way (MAVLink.signing,
    mavutil's setup_signing): it must see the gateway's frames signed with the key, refuse a
    replay of them, and the gateway must refuse a replay of the peer's frames."""
    from pymavlink import mavutil
    key = os.urandom(32)
    key_file = tmp_path / "k.key"
    write_signing_key_file(key_file, key)
    cfg = link_cfg(f'mavlink_gateway.signing_key_file="{key_file}"')
    g = cfg.mavlink_gateway
    peer = mavutil.mavlink_connection(f"udpout:{g.host}:{g.gateway_port}", source_system=1,
                                      source_component=1, dialect="common")
    peer.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False,
                       link_id=0)
    gw = make_gateway(cfg)
    captured = []
    try:
        got = {"signed": 0, "unsigned": 0}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and got["signed"] < 3:
            peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                    0, 0, mavlink.MAV_STATE_STANDBY)
            m = peer.recv_match(blocking=True, timeout=0.3)
            if m is not None and m.get_type() != "BAD_DATA":
                got["signed" if m.get_signed() else "unsigned"] += 1
                captured.append(bytes(m.get_msgbuf()))
        assert got["signed"] >= 3 and got["unsigned"] == 0, got
        assert gw.wait_connected(5)
        # a replay of the gateway's own frame into the peer: pymavlink refuses it
        before = peer.mav.signing.badsig_count
        replay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        replay.bind((g.host, 0))
        peer_addr = peer.port.getsockname()
        replay.sendto(captured[0], ("127.0.0.1", peer_addr[1]))
        assert wait_until(lambda: (peer.recv_match(blocking=False),
                                   peer.mav.signing.badsig_count > before)[1], 3)
        # a replay of the peer's HEARTBEAT into the gateway: dropped and counted
        hb = peer.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                       0, 0, mavlink.MAV_STATE_STANDBY).pack(peer.mav)
        replay.sendto(hb, (g.host, g.gateway_port))
        sig_before = gw.stats.snapshot()["bad_reasons"].get("signature", 0)
        for _ in range(3):
            replay.sendto(hb, (g.host, g.gateway_port))
        assert wait_until(lambda: gw.stats.snapshot()["bad_reasons"].get(
            "signature", 0) >= sig_before + 3, 3)
        replay.close()
    finally:
        gw.close()
        peer.close()
