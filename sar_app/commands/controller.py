"""`sar bench tracking` (and `sar bench control-rate`): the controller area's commands."""
from __future__ import annotations

import argparse
import json


def _tracking(args: argparse.Namespace) -> int:
    from sar_app.cli import config_from_args
    from sar_app.bench.tracking import format_table, run_tracking_bench
    cfg = config_from_args(args).controller
    res = run_tracking_bench(scenario=args.scenario, seeds=args.seeds, airframe=args.airframe,
                             cfg=cfg, plots_dir=args.plots)
    res.pop("_detail", None)
    print(json.dumps(res) if args.json else format_table(res))
    return 0


def _control_rate(args: argparse.Namespace) -> int:
    """Time one law update (compute must allow >= 1 kHz)."""
    import time

    import numpy as np

    from sar_app.cli import config_from_args
    from services.common.flight import VehicleState
    from services.controller.laws import LAW_NAMES, make_law
    from services.controller.trajectories import bench_trajectory
    cfg = config_from_args(args).controller
    try:
        from services.shared.airframes import f450_jetson
        limits = f450_jetson().limits()
    except ImportError:
        from services.controller.plant import PointMassQuad
        limits = PointMassQuad().limits
    ref = bench_trajectory()
    out = {}
    rng = np.random.default_rng(0)
    for name in LAW_NAMES:
        law = make_law(name, limits, cfg)
        refs = [ref(t) for t in np.linspace(0, ref.duration, 2000)]
        states = [VehicleState(t=r.t, pos=r.pos + rng.normal(0, 0.3, 3), vel=r.vel + rng.normal(0, 0.2, 3))
                  for r in refs]
        t0 = time.perf_counter()
        for s, r in zip(states, refs):
            law.update(s, r, 0.01)
        us = (time.perf_counter() - t0) / len(refs) * 1e6
        out[name] = {"update_us": round(us, 1), "max_rate_hz": round(1e6 / us)}
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v['update_us']} us/update "
                                                       f"(<= {v['max_rate_hz']} Hz)" for k, v in out.items()))
    return 0


def add_commands(sub, bench) -> None:
    from sar_app.cli import add_common_run_args
    p = bench.add_parser("tracking", help="fly sfthosmc / PX4-PID replica / sign SMC on the bench "
                                          "trajectory under identical seeds (Table 1)")
    p.add_argument("--scenario", choices=["nominal", "outdoor"], default="outdoor")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--airframe", choices=["f450_jetson", "px4_sih_quadx"], default="f450_jetson")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--plots", metavar="DIR", help="write PNGs like the paper's Figs. 5-7 here")
    add_common_run_args(p)
    p.set_defaults(func=_tracking)

    p = bench.add_parser("control-rate", help="time one position-law update per law")
    p.add_argument("--json", action="store_true")
    add_common_run_args(p)
    p.set_defaults(func=_control_rate)
