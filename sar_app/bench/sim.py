"""`sar bench sim`: real-time factor of one simulated vehicle in process (lockstep).

    sar bench sim [--json] [--duration 60] [--law sfthosmc|pid|smc|internal]
                  [--profile nominal|outdoor] [--airframe f450_jetson]

Flies a take-off to 10 m, then a horizontal figure-8 (radius 10 m, ~3 m/s) with 500 Hz
physics, the 250 Hz inner loop and 100 Hz position control (the config's rates), and prints
rtf = simulated seconds / wall seconds, the law's compute included. The law is the project's
SFTHOSMC (services.controller.laws.make_law) when that package is importable, else the
simulator's own HoldLandLaw ("internal").
"""
from __future__ import annotations

import math
import time

import numpy as np

from sar_app.bench.harness import register
from services.common.flight import Reference


def figure_eight_reference(t: float, climb_s: float = 5.0, alt: float = 10.0,
                           radius: float = 10.0, speed: float = 3.0) -> Reference:
    """Climb to alt in climb_s (smooth), then a figure-8 x = r sin(wt), y = r sin(wt) cos(wt)."""
    if t < climb_s:
        s = t / climb_s
        z = alt * (3 * s * s - 2 * s ** 3)
        vz = alt * (6 * s - 6 * s * s) / climb_s
        az = alt * (6 - 12 * s) / climb_s ** 2
        return Reference(t=t, pos=np.array([0.0, 0.0, z]), vel=np.array([0.0, 0.0, vz]),
                         acc=np.array([0.0, 0.0, az]))
    w = speed / radius
    tau = t - climb_s
    a = w * tau
    pos = np.array([radius * math.sin(a), 0.5 * radius * math.sin(2 * a), alt])
    vel = np.array([radius * w * math.cos(a), radius * w * math.cos(2 * a), 0.0])
    acc = np.array([-radius * w * w * math.sin(a), -2 * radius * w * w * math.sin(2 * a), 0.0])
    # the velocity at tau = 0 jumps from 0: ramp the figure in over 2 s
    ramp = min(1.0, tau / 2.0)
    return Reference(t=t, pos=pos * np.array([ramp, ramp, 1.0]) + np.array([0, 0, 0]),
                     vel=vel * ramp, acc=acc * ramp)


def _make_law(name: str, limits, cfg):
    if name == "internal":
        from services.sim.failsafe import HoldLandLaw
        return HoldLandLaw(limits), "internal"
    try:
        from services.controller.laws import make_law
    except ImportError:
        if name != "sfthosmc":
            raise ValueError(f"law {name!r} needs services.controller, which is not importable")
        from services.sim.failsafe import HoldLandLaw
        return HoldLandLaw(limits), "internal"
    ctrl_cfg = getattr(cfg, "controller", None)
    return make_law(name, limits, ctrl_cfg), name


def bench_sim(duration_s: float = 60.0, law_name: str = "sfthosmc", profile: str = "nominal",
              airframe: str | None = None, cfg=None, seed: int = 0) -> dict:
    from services.sim.config import SimConfig
    from services.sim.closed_loop import simulate
    from services.sim.quadrotor import Quadrotor
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"--duration must be > 0, got {duration_s}")
    sim_cfg = cfg.sim if cfg is not None else SimConfig()
    quad = Quadrotor(airframe or sim_cfg.airframe, sim_cfg, seed=seed, disturbances=profile)
    law, used = _make_law(law_name, quad.limits, cfg)
    # warm-up: JIT compile / load caches, outside the timing
    quad.reset()
    simulate(quad, law, figure_eight_reference, 0.5, control_hz=sim_cfg.control_hz)
    quad.reset()
    t0 = time.perf_counter()
    log = simulate(quad, law, figure_eight_reference, duration_s, control_hz=sim_cfg.control_hz)
    wall = time.perf_counter() - t0
    err = log.err[log.t > 8.0]
    return {"rtf": round(duration_s / wall, 1), "sim_s": duration_s, "wall_s": round(wall, 3),
            "law": used, "profile": profile, "airframe": quad.airframe.name,
            "physics_hz": quad.physics_hz, "rate_loop_hz": sim_cfg.rate_loop_hz,
            "control_hz": sim_cfg.control_hz,
            "rmse_m": [round(float(v), 3) for v in np.sqrt(np.mean(err ** 2, axis=0))]
            if len(err) else None}


def run_sim(args, cfg) -> dict:
    return bench_sim(args.duration, args.law, args.profile or cfg.sim.disturbances,
                     args.airframe, cfg, seed=cfg.run.seed)


def format_sim(res: dict) -> str:
    return "\n".join(f"{k:>13}: {v}" for k, v in res.items())


def add_commands(sub, bench) -> None:
    p = register(bench, "sim", run_sim, text=format_sim,
                 help="simulator real-time factor, one vehicle, in process",
                 headline={"simulator real-time factor, one vehicle, lockstep": "rtf"})
    p.add_argument("--duration", type=float, default=60.0, help="sim seconds to fly")
    p.add_argument("--law", default="sfthosmc", choices=["sfthosmc", "pid", "smc", "internal"])
    p.add_argument("--profile", default=None, help="disturbance profile (default: config's)")
    p.add_argument("--airframe", default=None)
