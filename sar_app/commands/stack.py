"""Foundation subcommands: up, router, status, echo, record, replay, topics, config."""
from __future__ import annotations

import json
import sys
import threading
import time

from sar_app.cli import add_common_run_args, config_from_args


def _bus_args(p, run_flags: bool = True) -> None:
    if run_flags:
        add_common_run_args(p)
    else:
        p.add_argument("--config", help="TOML config file")
        p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--connect", action="append",
                   help="router/peer endpoint to connect to (default: bus.connect)")


def _client_session(args):
    from services.common.bus import open_session
    cfg = config_from_args(args)
    return cfg, open_session(cfg.bus, mode="client", connect=args.connect or cfg.bus.connect)


def _wait_for_signal() -> threading.Event:
    from services.common.service import stop_on_signals
    stop = threading.Event()
    stop_on_signals(stop)
    return stop


# ------------------------------------------------------------------------------------ up
def up_launcher(args):
    """The Launcher `sar up` runs for its arguments (role, vehicle, ground). Raises ValueError
    naming a bad combination."""
    from services.common import topics as tp
    from sar_app.launcher import Launcher, role_services, stack_services
    if args.autopilot:
        # fly a real PX4 (SITL or hardware): the gateway talks to it, the sim only renders the
        # camera from the gateway's state
        args.set = list(args.set or []) + [f'mavlink_gateway.connection="{args.autopilot}"',
                                           'sim.link="camera_only"', 'run.clock="wall"']
    role = args.role
    if role != "all" and not any(x.startswith("run.ground_link") for x in args.set or []):
        # hosts of their own talk over a radio link: the ground takes the thinned downlink
        args.set = list(args.set or []) + ['run.ground_link="field"']
    cfg = config_from_args(args)
    if role == "vehicle" and not (args.vehicle and args.ground):
        raise ValueError("--role vehicle needs --vehicle ID and --ground ENDPOINT (the ground "
                         "host's router, e.g. tcp/192.168.1.10:7447)")
    if role != "vehicle" and (args.vehicle or args.ground):
        raise ValueError("--vehicle and --ground are for --role vehicle")
    if role != "all" and cfg.run.clock == "lockstep":
        # one clock owner cannot pace hosts across a lossy radio link: hosts keep wall time,
        # as a real vehicle does
        raise ValueError("a vehicle or ground host runs on the wall clock: add "
                         "--set run.clock=\"wall\" (lockstep is for one machine)")
    only = [x for x in (args.only or "").split(",") if x]
    services = role_services(stack_services(cfg, only or None), role)
    vehicles = [tp.check_vehicle_id(args.vehicle)] if role == "vehicle" else None
    return cfg, Launcher(cfg, services=services, vehicles=vehicles,
                         router_connect=[args.ground] if args.ground else None)


def cmd_up(args) -> int:
    try:
        cfg, launcher = up_launcher(args)
    except ValueError as exc:
        print(f"sar up: {exc}", file=sys.stderr)
        return 2
    stop = _wait_for_signal()
    names = ", ".join(s.name for s in launcher.services) or "none yet"
    where = {"all": "", "ground": " (ground host)",
             "vehicle": f" (vehicle host {args.vehicle}, ground {args.ground})"}[args.role]
    print(f"sar up{where}: {cfg.run.vehicles} vehicle(s), speed x{cfg.run.speed:g}, seed "
          f"{cfg.run.seed}; services: {names}", flush=True)
    try:
        launcher.start()
    except RuntimeError as exc:
        print(f"sar up: {exc}", file=sys.stderr)
        return 1
    if any(s.name == "ground_station" for s in launcher.services):
        gs = cfg.ground_station
        print(f"ground station: {gs.url}", flush=True)
    try:
        launcher.run(stop if args.duration is None else _timer(stop, args.duration))
    finally:
        launcher.stop()
    return 0


def _timer(stop: threading.Event, seconds: float) -> threading.Event:
    threading.Timer(seconds, stop.set).start()
    return stop


# ------------------------------------------------------------------------------------ status
def collect_status(session, wait_s: float = 1.2) -> list[dict]:
    """Live services (liveliness) joined with their latest health messages."""
    from services.common import topics as tp
    from services.common.messages import DecodeError, ServiceHealthMsg

    health: dict[tuple[str, str], ServiceHealthMsg] = {}
    lock = threading.Lock()

    def on_health(sample):
        try:
            h = ServiceHealthMsg.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with lock:
            health[(h.vehicle, h.service)] = h

    sub = session.declare_subscriber(tp.HEALTH_WILDCARD, on_health)
    time.sleep(wait_s)
    alive = set()
    for reply in session.liveliness().get(tp.ALIVE_WILDCARD, timeout=2.0):
        if reply.ok is not None:
            _, vehicle, _, service = str(reply.ok.key_expr).split("/", 3)
            alive.add((vehicle, service))
    sub.undeclare()
    rows = []
    for vehicle, service in sorted(alive):
        h = health.get((vehicle, service))
        rows.append({"vehicle": vehicle, "service": service, "pid": h.pid if h else None,
                     "uptime_s": round(h.uptime_s, 1) if h else None,
                     "rx_hz": h.rx_hz if h else {}, "tx_hz": h.tx_hz if h else {},
                     "drops": h.drops if h else {}, "info": h.info if h else {}})
    return rows


def cmd_status(args) -> int:
    _, session = _client_session(args)
    try:
        rows = collect_status(session, args.wait)
    finally:
        session.close()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if not rows:
        print("no live services (is `sar up` running? bus.connect?)")
        return 1
    print(f"{'vehicle':8} {'service':16} {'pid':>7} {'up s':>7}  rates (msg/s) / drops")
    for r in rows:
        rates = ", ".join(f"rx {k.split('/', 2)[-1]} {v:g}" for k, v in sorted(r["rx_hz"].items()))
        rates += "".join(f", tx {k.split('/', 2)[-1]} {v:g}" for k, v in sorted(r["tx_hz"].items()))
        drops = sum(r["drops"].values())
        print(f"{r['vehicle']:8} {r['service']:16} {r['pid'] or '-':>7} "
              f"{r['uptime_s'] if r['uptime_s'] is not None else '-':>7}  {rates.lstrip(', ')}"
              f"{f'  DROPS {drops}' if drops else ''}")
    return 0


# ------------------------------------------------------------------------------------ echo
def _printable(msg) -> dict:
    out = {"_type": msg.TYPE}
    for name in ("stamp", "seq", *msg._fields):
        v = getattr(msg, name)
        if isinstance(v, bytes):
            v = f"<{len(v)} bytes>"
        elif isinstance(v, list) and v and hasattr(v[0], "_fields"):
            v = [_printable(x) for x in v]
        out[name] = v
    return out


def cmd_echo(args) -> int:
    from services.common.messages import DecodeError, decode_any
    _, session = _client_session(args)
    stop = _wait_for_signal()
    count = [0]
    window: dict[str, int] = {}
    lock = threading.Lock()

    def on_sample(sample):
        key = str(sample.key_expr)
        with lock:
            count[0] += 1
            window[key] = window.get(key, 0) + 1
            if args.count and count[0] >= args.count:
                stop.set()
        if args.hz:
            return
        try:
            msg = decode_any(sample.payload.to_bytes())
            print(json.dumps({"key": key, **_printable(msg)}, default=str), flush=True)
        except DecodeError as exc:
            print(json.dumps({"key": key, "error": str(exc)}), flush=True)

    sub = session.declare_subscriber(args.key, on_sample)
    t_last = time.monotonic()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    while not stop.wait(1.0 if args.hz else 0.1):
        if deadline and time.monotonic() > deadline:
            break
        if args.hz and time.monotonic() - t_last >= 1.0:
            now = time.monotonic()
            with lock:
                rates = {k: round(v / (now - t_last), 2) for k, v in window.items()}
                window.clear()
            t_last = now
            print(json.dumps(rates), flush=True)
    sub.undeclare()
    session.close()
    return 0


# ------------------------------------------------------------------------------------ record
def cmd_record(args) -> int:
    from services.common.recording import Recorder
    _, session = _client_session(args)
    stop = _wait_for_signal()
    rec = Recorder(session, args.file, args.keys)
    print(f"recording {args.keys} to {args.file} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    stop.wait(args.duration)
    rec.close()
    session.close()
    print(f"recorded {rec.count} samples", file=sys.stderr)
    return 0


def cmd_replay(args) -> int:
    from services.common.recording import read_recording, replay
    read_recording(args.file)  # fail fast on a bad file, before opening a session
    _, session = _client_session(args)
    stop = _wait_for_signal()
    time.sleep(0.3)  # let subscribers' interests propagate before the first sample
    n = replay(session, args.file, args.replay_speed, stop)
    time.sleep(0.2)
    session.close()
    print(f"replayed {n} samples", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ misc
def cmd_topics(args) -> int:
    from services.common import topics as tp
    if args.markdown:
        print(tp.markdown_table())
    else:
        for t in tp.TOPICS.values():
            print(f"{t.wildcard():28} {t.msg.TYPE:18} {t.qos.describe()}")
    return 0


def cmd_config(args) -> int:
    cfg = config_from_args(args)
    import tomli_w  # TOML has no null: unset optional values are left out
    print(tomli_w.dumps(cfg.model_dump(mode="json", exclude_none=True)))
    return 0


def cmd_service(args) -> int:
    from sar_app.launcher import SERVICES
    from sar_app.service import service_main
    spec = {s.name: s for s in SERVICES}.get(args.name)
    if spec is None:
        print(f"unknown service {args.name!r}; known: {sorted(s.name for s in SERVICES)}",
              file=sys.stderr)
        return 2
    return service_main(spec.module, args.rest)


def add_commands(sub, bench) -> None:
    p = sub.add_parser("up", help="start the router and every service; supervise them")
    add_common_run_args(p)
    p.add_argument("--duration", type=float, help="stop after this many wall seconds")
    p.add_argument("--only", help="comma-separated services to start (default: all)")
    p.add_argument("--autopilot", metavar="CONNECTION",
                   help="pymavlink connection of a real PX4, e.g. udpin:0.0.0.0:14540")
    p.add_argument("--role", choices=("all", "vehicle", "ground"), default="all",
                   help="this host's part: all (one machine, the default), vehicle (one "
                   "vehicle's services and its own router, linked to the ground's) or ground "
                   "(coordinator, ground station and the router the vehicles link to)")
    p.add_argument("--vehicle", help="--role vehicle: this host's vehicle id (v0, ...)")
    p.add_argument("--ground", metavar="ENDPOINT",
                   help="--role vehicle: the ground router, e.g. tcp/192.168.1.10:7447")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("router", help="run a zenoh router (what `sar up` starts first)")
    p.set_defaults(func=lambda a: __import__("sar_app.router", fromlist=["main"]).main(
        a.rest))
    p.add_argument("rest", nargs="*")

    p = sub.add_parser("service", help="run one service in the foreground")
    p.add_argument("name")
    p.add_argument("rest", nargs="*")
    p.set_defaults(func=cmd_service)

    p = sub.add_parser("status", help="live services, their message rates and drop counters")
    _bus_args(p)
    p.add_argument("--wait", type=float, default=1.2, help="seconds to collect health")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("echo", help="print decoded messages on KEY (like ros2 topic echo)")
    _bus_args(p)
    p.add_argument("key")
    p.add_argument("--hz", action="store_true", help="print message rates instead")
    p.add_argument("--count", type=int, help="exit after this many messages")
    p.add_argument("--duration", type=float)
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("record", help="record every bus message to FILE")
    _bus_args(p)
    p.add_argument("file")
    p.add_argument("--keys", default="sar/**")
    p.add_argument("--duration", type=float)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="republish a recording")
    _bus_args(p, run_flags=False)
    p.add_argument("file")
    p.add_argument("--speed", dest="replay_speed", type=float, default=1.0,
                   help="replay speed factor: 2 replays twice as fast as recorded")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("topics", help="the topic catalog")
    p.add_argument("--markdown", action="store_true")
    p.set_defaults(func=cmd_topics)

    p = sub.add_parser("config", help="print the effective config as TOML")
    add_common_run_args(p)
    p.set_defaults(func=cmd_config)
