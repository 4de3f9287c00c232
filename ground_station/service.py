"""The ground station service: `python -m sar_app.service ground_station.service` (fleet-level; the launcher
starts it so). Opens the bus, then serves the API, stream and page with uvicorn in-process on
ground_station.host:port until SIGTERM/SIGINT."""
from __future__ import annotations

import socket
import threading

import uvicorn

from ground_station.api import create_app
from ground_station.station import GroundStation
from services.common.service import ServiceContext



NAME = "ground_station"
# its own section, and the planning library's settings ([planner], services/shared/planning):
# the plan preview plans with the planner's own parse and settings, the map draws its camera
CONFIG_SECTIONS = ("ground_station", "planner")
FLEET_LEVEL = True   # one process for the whole fleet

def listening_socket(gs_cfg) -> socket.socket:
    """The server socket, with the per-connection bounds of the config (see config.py)."""
    family = socket.AF_INET6 if ":" in gs_cfg.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if gs_cfg.socket_sndbuf_bytes:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, gs_cfg.socket_sndbuf_bytes)
    if gs_cfg.tcp_user_timeout_s and hasattr(socket, "TCP_USER_TIMEOUT"):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT,
                        int(gs_cfg.tcp_user_timeout_s * 1000))
    sock.bind((gs_cfg.host, gs_cfg.port))
    sock.set_inheritable(True)
    return sock


def tls_files(gs_cfg) -> tuple[str, str] | None:
    """(certificate, key) when the API is served over HTTPS (config.py: `https`), else None.
    Missing files are a clear error, never a silent fall-back to plain HTTP."""
    from pathlib import Path
    if not gs_cfg.serves_https:
        return None
    missing = [f for f in (gs_cfg.tls_cert_file, gs_cfg.tls_key_file) if not Path(f).is_file()]
    if missing:
        why = ("it is bound to " + gs_cfg.host + ", not loopback" if gs_cfg.https == "auto"
               else "ground_station.https is on")
        raise ValueError(f"the ground station serves HTTPS because {why}, but "
                         f"{' and '.join(missing)} not found: make them with `sar certs` "
                         f"(or set ground_station.tls_cert_file / tls_key_file; "
                         f"ground_station.https=off only behind a TLS proxy)")
    return gs_cfg.tls_cert_file, gs_cfg.tls_key_file


def serve(ctx: ServiceContext) -> None:
    gs_cfg = ctx.cfg.ground_station
    try:
        tls = tls_files(gs_cfg)
    except ValueError as exc:
        ctx.log.error("%s", exc)
        raise SystemExit(2) from None
    try:
        sock = listening_socket(gs_cfg)
    except OSError as exc:
        ctx.log.error("cannot listen on %s:%d: %s", gs_cfg.host, gs_cfg.port, exc)
        raise SystemExit(4) from None
    try:
        station = GroundStation(ctx.cfg, ctx.bus, ctx.clock)
    except ValueError as exc:  # a bad basemap etc.: say so, do not loop
        ctx.log.error("%s", exc)
        raise SystemExit(2) from None
    try:
        app = create_app(station)
    except ValueError as exc:  # bad tokens file etc.: say so, do not loop
        ctx.log.error("%s", exc)
        station.close()
        raise SystemExit(2) from None
    server = uvicorn.Server(uvicorn.Config(app, host=gs_cfg.host, port=gs_cfg.port,
                                           log_level="warning", access_log=False,
                                           lifespan="on", ws="auto",
                                           ws_ping_interval=gs_cfg.ws_ping_interval_s,
                                           ws_ping_timeout=gs_cfg.ws_ping_timeout_s,
                                           ssl_certfile=tls[0] if tls else None,
                                           ssl_keyfile=tls[1] if tls else None))
    # uvicorn in a thread: it installs no signal handlers there, serve()'s own
    # SIGTERM/SIGINT handling sets ctx.stopping and we stop the server from here.
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="uvicorn",
                              daemon=True)
    thread.start()
    while not server.started and thread.is_alive():
        thread.join(0.05)
    if not server.started:
        ctx.log.error("could not serve on %s:%d (port in use?)", gs_cfg.host, gs_cfg.port)
        station.close()
        raise SystemExit(4)
    port = server.servers[0].sockets[0].getsockname()[1] if server.servers else gs_cfg.port
    url = f"{'https' if tls else 'http'}://{gs_cfg.host}:{port}/"
    ctx.bus.info["url"] = url
    ctx.log.info("ground station on %s (db %s)", url, gs_cfg.db_path)
    print(f"GROUND_STATION_URL {url}", flush=True)
    while not ctx.stopping.wait(0.2) and thread.is_alive():
        ctx.bus.info.update(station.stats())
    server.should_exit = True
    thread.join(10)
    station.close()


def run(ctx: ServiceContext) -> None:
    serve(ctx)
