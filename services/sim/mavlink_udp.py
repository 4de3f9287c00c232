"""A UDP link of the sim's PX4-like MAVLink endpoint (services/sim/mavlink_endpoint.py)."""
from __future__ import annotations

import socket

from services.shared.mavlink.link import (FrameStats, grow_rx_buffer, mavlink, new_parser,
                                           setup_signing)


class UdpLink:
    """One UDP link of the endpoint (onboard or ground): its socket, bound where PX4 SITL binds,
    its MAVLink parser and signing, and where it sends (its configured port, and the last other
    address a HEARTBEAT came from)."""

    def __init__(self, name: str, bind: tuple[str, int], remote: tuple[str, int], sysid: int,
                 key: bytes | None, link_id: int, stats: FrameStats):
        self.name, self.remote = name, remote
        self.peer: tuple[str, int] | None = None   # learned from a HEARTBEAT on another address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except OSError as exc:
            self.sock.close()
            raise OSError(f"sim MAVLink endpoint: cannot bind {name} link to {bind[0]}:{bind[1]}: "
                          f"{exc}") from None
        self.sock.setblocking(False)
        grow_rx_buffer(self.sock)   # a burst (or a stalled sim) must not lose commands
        self.mav = new_parser(sysid, mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.stats, self.link_id = stats, link_id
        setup_signing(self.mav, key, link_id, stats)
        self.send_errors = 0

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        # pack() alone leaves the sequence number as it is (MAVLink.send() would step it): step
        # it, as PX4 does, so the receiver can count lost frames from the gaps
        self.mav.seq = (self.mav.seq + 1) % 256
        for addr in (self.remote, self.peer):
            if addr is None:
                continue
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self.send_errors += 1   # nobody listening (ICMP refused) is normal for UDP
