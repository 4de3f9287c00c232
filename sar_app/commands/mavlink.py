"""`sar bench mavlink` (setpoint stream under a telemetry flood) and `sar mavlink fuzz`."""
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


def add_commands(sub, bench) -> None:

    m = sub.add_parser("mavlink", help="MAVLink tools")
    msub = m.add_subparsers(dest="mavlink_cmd", required=True)
    f = msub.add_parser("fuzz", help="random and mutated MAVLink frames into the sim endpoint "
                                     "and the gateway; prints the bad-frame counts")
    f.add_argument("--frames", type=int, default=100_000)
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=_fuzz)
