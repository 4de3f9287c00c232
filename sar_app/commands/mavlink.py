"""`sar bench mavlink` (setpoint stream under a telemetry flood) and `sar mavlink fuzz`."""
from __future__ import annotations

import argparse
import json


def _bench(args: argparse.Namespace) -> int:
    from sar_app.bench.cpu_hog import cpu_hog
    from sar_app.bench.mavlink import run_bench
    runs = {"quiet": run_bench(duration_s=args.duration, fuzz=args.fuzz)}
    if args.hog:
        # side by side in one run: the same chain beside `--hog` busy-loop processes
        with cpu_hog(args.hog):
            runs[f"hog{args.hog}"] = run_bench(duration_s=args.duration, fuzz=args.fuzz)
    res = runs["quiet"] if not args.hog else dict(runs, hog_processes=args.hog)
    if args.json:
        print(json.dumps(res))
        return 0
    for name, r in runs.items():
        g, lat = r["gap_ms"], r["loop_latency_ms"]
        print(f"{name}: setpoints {r['setpoint_hz']} Hz at the autopilot under "
              f"{r['telemetry_msg_s']} telemetry msg/s; gaps median {g['median']} / p99 {g['p99']}"
              f" / max {g['max']} ms (silent after {r['controller_timeout_ms']} ms: "
              f"{r['gaps_over_timeout']} times); state->setpoint loop median {lat['median']} / "
              f"p99 {lat['p99']} ms")
    return 0


def _fuzz(args: argparse.Namespace) -> int:
    """Fuzz the sim endpoint and a gateway (in this process) and report what they counted."""
    import time

    from sar_app.config import load_config
    from sar_app.bench.mavlink import _free_port, fuzz_udp
    from services.mavlink_gateway.gateway import Gateway
    from services.sim.px4_runner import EndpointRunner
    ports = [_free_port() for _ in range(4)]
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
    p = bench.add_parser("mavlink", help="setpoint rate / gaps at the autopilot and the "
                                         "state->setpoint loop latency under a 400 msg/s telemetry flood")
    p.add_argument("--duration", type=float, default=10.0, help="measured wall seconds")
    p.add_argument("--fuzz", type=int, default=0, metavar="N",
                   help="also fire N fuzz frames at the gateway during the measurement")
    p.add_argument("--hog", type=int, default=0, metavar="N",
                   help="measure again beside N busy-loop processes (side by side in one run)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)

    m = sub.add_parser("mavlink", help="MAVLink tools")
    msub = m.add_subparsers(dest="mavlink_cmd", required=True)
    f = msub.add_parser("fuzz", help="random and mutated MAVLink frames into the sim endpoint "
                                     "and the gateway; prints the bad-frame counts")
    f.add_argument("--frames", type=int, default=100_000)
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=_fuzz)
