"""`sar bench mavlink` (setpoint stream under a telemetry flood), `sar mavlink fuzz` and
`sar mavlink setup-signing`."""
from __future__ import annotations

import argparse
import json


def _fuzz(args: argparse.Namespace) -> int:
    """Fuzz the sim endpoint and a gateway (in this process) and report what they counted."""
    import time

    from sar_app.config import load_config
    from sar_app.bench.mavlink import fuzz_udp
    from sar_app.launcher import free_udp_port
    from services.mavlink_gateway.gateway import Gateway
    from services.sim.px4_runner import EndpointRunner
    ports = [free_udp_port() for _ in range(4)]
    cfg = load_config(overrides=[
        f"mavlink_gateway.gateway_port={ports[0]}", f"mavlink_gateway.autopilot_port={ports[1]}",
        f"mavlink_gateway.gcs_port={ports[2]}", f"mavlink_gateway.gcs_bind_port={ports[3]}"], env={})
    runner = EndpointRunner(cfg, gcs_link=False).start()
    gw = Gateway(cfg.mavlink_gateway, 0).start()
    try:
        if not gw.wait_connected(10):
            raise RuntimeError("gateway did not connect to the sim endpoint")
        g = cfg.mavlink_gateway
        t0 = time.monotonic()
        fuzz_udp((g.host, g.autopilot_port), args.frames, seed=args.seed)
        fuzz_udp((g.host, g.gateway_port), args.frames, seed=args.seed + 1)
        time.sleep(0.5)
        alive = gw.connected and runner.error is None and all(t.is_alive() for t in gw._threads)
        res = {"frames_each": args.frames, "wall_s": round(time.monotonic() - t0, 1),
               "endpoint": runner.ep.stats.snapshot(), "gateway": gw.stats.snapshot(),
               "endpoint_handler_errors": runner.ep.counters["handler_errors"],
               "still_linked": alive}
    finally:
        gw.close()
        runner.stop()
    print(json.dumps(res))
    return 0 if res["still_linked"] else 1


def _setup_signing(args: argparse.Namespace) -> int:
    """Provision (or turn off) the autopilot's signing key; exit 0 only when its HEARTBEAT
    proves it took (services.shared.mavlink.provision)."""
    import os

    from services.shared.mavlink.link import load_signing_key_file, write_signing_key_file
    from services.shared.mavlink.provision import provision_signing
    if not args.disable and not args.key_file:
        raise ValueError("--key-file is needed (with --new-key to make one)")
    if args.disable:
        key = None
    elif args.new_key:
        key = os.urandom(32)
        write_signing_key_file(args.key_file, key, force=args.force)
    else:
        key = load_signing_key_file(args.key_file)
    current = load_signing_key_file(args.current_key_file) if args.current_key_file else None
    if args.disable and current is None:
        raise ValueError("--disable needs --current-key-file: turning signing off must be "
                         "signed with the key in force")
    res = provision_signing(args.connection, key, current, args.target_system, args.timeout)
    out = res.as_dict()
    out["key_file"] = None if args.disable else args.key_file
    print(json.dumps(out))
    return 0 if res.ok else 1


def add_commands(sub, bench) -> None:

    m = sub.add_parser("mavlink", help="MAVLink tools")
    msub = m.add_subparsers(dest="mavlink_cmd", required=True)
    f = msub.add_parser("fuzz", help="random and mutated MAVLink frames into the sim endpoint "
                                     "and the gateway; prints the bad-frame counts")
    f.add_argument("--frames", type=int, default=100_000)
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=_fuzz)
    s = msub.add_parser("setup-signing", help="provision the autopilot's MAVLink 2 signing key "
                        "(SETUP_SIGNING) and check that it took")
    s.add_argument("--connection", default="udpin:127.0.0.1:14550",
                   help="pymavlink connection to the autopilot, over a private link (default "
                        "%(default)s: PX4 SITL's / the sim's ground link)")
    s.add_argument("--key-file", help="the key (64 hex digits or 32 bytes, mode 0600)")
    s.add_argument("--new-key", action="store_true", help="make a random key into --key-file")
    s.add_argument("--force", action="store_true", help="with --new-key: replace the file")
    s.add_argument("--current-key-file", help="the key in force on the autopilot, if any")
    s.add_argument("--disable", action="store_true", help="turn signing off (all-zero key)")
    s.add_argument("--target-system", type=int, default=0, help="autopilot system id (0: the "
                   "first heard)")
    s.add_argument("--timeout", type=float, default=15.0, help="seconds, all tries together")
    s.set_defaults(func=_setup_signing)
