"""Provisioning an autopilot's MAVLink 2 signing key with SETUP_SIGNING (`sar mavlink
setup-signing`), and checking that it took.

MAVLink gives SETUP_SIGNING no answer; PX4 neither. What proves the key took is the autopilot's
own traffic: after the message, its HEARTBEATs arrive signed with the new key (or, when signing
is turned off, unsigned). So: wait for the autopilot's HEARTBEAT, send SETUP_SIGNING (signed with
the key in force, if any), then listen with only the new key admitted; resend until the deadline.

The key travels in clear inside SETUP_SIGNING: do this over a link nobody else can hear (USB,
the companion computer's loopback), as the MAVLink guide says.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

from services.shared.mavlink.link import FrameStats, mavlink, setup_signing, signing_timestamp_now

GCS_SYSTEM, GCS_COMPONENT = 255, mavlink.MAV_COMP_ID_MISSIONPLANNER


@dataclass
class ProvisionResult:
    ok: bool
    autopilot: int = 0
    tries: int = 0
    detail: str = ""

    def as_dict(self) -> dict:
        return {"ok": self.ok, "autopilot_system": self.autopilot, "tries": self.tries,
                "detail": self.detail}


def _wait_heartbeat(conn, target_system: int, deadline: float, want_signed: bool | None):
    """The next HEARTBEAT from the autopilot (signed / unsigned as asked), or None."""
    while time.monotonic() < deadline:
        m = conn.recv_match(type="HEARTBEAT", blocking=True,
                            timeout=max(0.05, min(0.5, deadline - time.monotonic())))
        if m is None:
            continue
        if m.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
            continue
        if target_system and m.get_srcSystem() != target_system:
            continue
        if want_signed is not None and m.get_signed() != want_signed:
            continue
        return m
    return None


def provision_signing(connection: str, key: bytes | None, current_key: bytes | None = None,
                      target_system: int = 0, timeout_s: float = 15.0,
                      link_id: int = 2) -> ProvisionResult:
    """Set `key` on the autopilot reached by `connection` (a pymavlink connection string, e.g.
    udpin:127.0.0.1:14550 for its ground link); key None turns signing off. `current_key`: the
    key in force on the autopilot, if any (SETUP_SIGNING must then be signed with it)."""
    from pymavlink import mavutil
    if key is not None and len(key) != 32:
        raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
    conn = mavutil.mavlink_connection(connection, source_system=GCS_SYSTEM,
                                      source_component=GCS_COMPONENT, dialect="common")
    stats = FrameStats()
    deadline = time.monotonic() + timeout_s
    try:
        setup_signing(conn.mav, current_key, link_id, stats)
        hb = _wait_heartbeat(conn, target_system, deadline, None)
        if hb is None:
            return ProvisionResult(False, detail=f"no HEARTBEAT from the autopilot on "
                                   f"{connection} within {timeout_s:g} s"
                                   + (" (is current_key right?)" if current_key else ""))
        sysid = hb.get_srcSystem()
        secret = list(key) if key is not None else [0] * 32
        stamp = signing_timestamp_now() if key is not None else 0
        tries = 0
        while time.monotonic() < deadline:
            tries += 1
            setup_signing(conn.mav, current_key, link_id, stats)
            conn.mav.send(mavlink.MAVLink_setup_signing_message(
                sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, secret, stamp))
            # listen as the link will be from now on: the new key only (or unsigned)
            setup_signing(conn.mav, key, link_id, stats)
            window = min(deadline, time.monotonic() + 2.5)   # HEARTBEAT is 1 Hz
            if _wait_heartbeat(conn, sysid, window, key is not None) is not None:
                what = "signed with the new key" if key is not None else "unsigned"
                return ProvisionResult(True, sysid, tries,
                                       f"the autopilot's HEARTBEAT now arrives {what}")
        return ProvisionResult(False, sysid, tries,
                               "SETUP_SIGNING sent, but the autopilot's HEARTBEAT never arrived "
                               + ("signed with the new key" if key is not None else "unsigned")
                               + (": does it support signing, and was current_key right?"))
    finally:
        conn.close()
