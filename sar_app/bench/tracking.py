"""`sar bench tracking`: every law flies the same reference under the same seeds, in process,
lockstep (as fast as the CPU allows). Laws see the simulator's measured state; metrics use truth.

Vehicle: services.sim (6-DOF, PX4-like inner loop, seeded disturbances). If the simulator
package is not importable, the bench falls back to the laws' own point-mass stand-in
(services.controller.plant) and says so on stderr.
"""
from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np

from sar_app.bench.harness import progress, register

from services.controller.config import ControllerConfig
from services.controller.laws import LAW_NAMES, make_law
from services.controller.metrics import log_metrics, mean_metrics, rdp
from services.controller.sfthosmc import eq17_bound
from services.controller.trajectories import (SORTIE_CONTROL_HZ, SORTIE_SETTLE_S,
                                              bench_trajectory)

SCENARIOS = ("nominal", "outdoor")
AIRFRAMES = ("f450_jetson", "px4_sih_quadx")


def sim_available() -> bool:
    try:
        return all(importlib.util.find_spec(m) is not None for m in
                   ("services.sim.quadrotor", "services.sim.closed_loop", "services.shared.airframes"))
    except ModuleNotFoundError:
        return False


def _log_to_dict(log) -> dict[str, np.ndarray]:
    """The sim's FlightLog (or a dict) -> the bench's field names."""
    if isinstance(log, dict):
        return log
    names = {"t": ("t",), "pos": ("pos", "true_pos", "pos_true"), "vel": ("vel", "true_vel", "vel_true"),
             "ref_pos": ("ref_pos",), "ref_vel": ("ref_vel",), "ref_acc": ("ref_acc",),
             "thrust": ("thrust", "thrust_n"), "acc_cmd": ("acc_cmd",), "saturated": ("saturated",)}
    out = {}
    for key, cands in names.items():
        for c in cands:
            if hasattr(log, c):
                out[key] = np.asarray(getattr(log, c))
                break
    missing = {"t", "pos", "ref_pos", "acc_cmd", "saturated"} - set(out)
    if missing:
        raise ValueError(f"simulator FlightLog lacks fields {sorted(missing)}")
    return out


def fly_one(law_name: str, scenario: str, seed: int, airframe: str, cfg: ControllerConfig,
            reference, duration_s: float) -> dict[str, np.ndarray]:
    if sim_available():
        from services.shared import airframes as af_mod
        from services.sim.closed_loop import simulate
        from services.sim.quadrotor import Quadrotor
        af = getattr(af_mod, airframe)()
        quad = Quadrotor(af, seed=seed, disturbances=scenario)
        r0 = reference(0.0)
        quad.reset(r0.pos, r0.yaw)   # the bench reference starts on the ground at the origin
        law = make_law(law_name, quad.limits, cfg)  # the NOMINAL airframe's limits
        log = _log_to_dict(simulate(quad, law, reference, duration_s, control_hz=cfg.control_hz))
        if hasattr(law, "binding"):
            log["binding"] = law.binding()
        return log
    from services.controller.plant import PointMassParams, PointMassQuad, fly
    rng = np.random.default_rng(seed)
    if scenario == "outdoor":
        speed, heading = rng.uniform(3.0, 5.0), rng.uniform(0, 2 * math.pi)
        params = PointMassParams(wind_mps=(speed * math.cos(heading), speed * math.sin(heading), 0.0),
                                 mass_factor=1.15)
    else:
        params = PointMassParams()
    v = PointMassQuad(params)
    return fly(v, make_law(law_name, v.limits, cfg), reference, duration_s, cfg.control_hz)


def run_tracking_bench(scenario: str = "outdoor", seeds: int = 5, airframe: str = "f450_jetson",
                       cfg: ControllerConfig | None = None, plots_dir: str | None = None,
                       laws: tuple[str, ...] = LAW_NAMES, duration_s: float | None = None,
                       first_seed: int = 0) -> dict:
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    if airframe not in AIRFRAMES:
        raise ValueError(f"unknown airframe {airframe!r}; choose one of {', '.join(AIRFRAMES)}")
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"--seeds must be an integer >= 1, got {seeds!r}")
    for name in laws:
        if name not in LAW_NAMES:
            raise ValueError(f"unknown law {name!r}; choose from {', '.join(LAW_NAMES)}")
    cfg = cfg or ControllerConfig()
    if not sim_available():
        print("sar bench tracking: services.sim not importable, flying the point-mass stand-in "
              "(services.controller.plant)", file=sys.stderr)
    ref = bench_trajectory()
    duration = ref.duration if duration_s is None else float(duration_s)
    acc_ref_max = ref.acc_max()
    bound = eq17_bound(cfg.sfthosmc, acc_ref_max)
    per_law: dict[str, dict] = {}
    first_logs: dict[str, dict] = {}
    for name in laws:
        runs, binds = [], []
        for seed in range(first_seed, first_seed + seeds):
            log = fly_one(name, scenario, seed, airframe, cfg, ref, duration)
            if seed == first_seed:
                first_logs[name] = log
            if "binding" in log:
                binds.append(log.pop("binding"))
            runs.append(log_metrics(log))
        m = mean_metrics(runs)
        # how often each saturation level bound (mean over seeds, per axis): what the
        # saturations do; eq. 17 below holds by construction (a sum of the law's own limits)
        m["sat_binding"] = ({k: np.mean([b[k] for b in binds], axis=0).round(4).tolist()
                             for k in binds[0]} if binds else None)
        # u_max: worst over seeds (a bound must hold on every run, not on the mean).
        m["u_max"] = float(max(r["u_max"] for r in runs))
        m["u_max_axis"] = np.max([r["u_max_axis"] for r in runs], axis=0).tolist()
        # eq. 17 is SFTHOSMC's theorem; the other laws have no such bound (null).
        m["u_bound"] = float(np.max(bound)) if name == "sfthosmc" else None
        if name == "sfthosmc":
            m["u_bound_axis"] = bound.tolist()
        per_law[name] = m
    out = {"scenario": scenario, "seeds": seeds, "first_seed": first_seed,
           "laws": {k: {f: v[f] for f in ("rmse", "ise", "max_err", "iadu", "sat_frac", "u_max",
                                          "u_bound", "sat_binding")}
                    for k, v in per_law.items()}}
    if "pid" in per_law and "sfthosmc" in per_law:
        out["rdp_rmse"] = rdp(per_law["pid"]["rmse"], per_law["sfthosmc"]["rmse"])
        out["rdp_ise"] = rdp(per_law["pid"]["ise"], per_law["sfthosmc"]["ise"])
    out["_detail"] = per_law  # stripped before printing JSON; used by tests and the table
    if plots_dir:
        write_plots(first_logs, Path(plots_dir), scenario)
    return out


def run_trajectory_bench(trajectories=None, laws: tuple[str, ...] = ("sfthosmc", "pid"),
                         scenario: str = "nominal", airframe: str = "px4_sih_quadx",
                         seeds: int = 1, cfg: ControllerConfig | None = None,
                         control_hz: float = SORTIE_CONTROL_HZ, first_seed: int = 0) -> dict:
    """The trajectories `sar bench tracking --autopilot` flies through PX4, flown on the sim the
    same way: from a hover at the first point (SORTIE_SETTLE_S), at the sortie's setpoint rate,
    RMSE over the same constant-speed segments (services.controller.metrics.segment_rmse) of the
    position the law saw (on PX4, its estimate; `truth` beside). On the sim, PX4's own position
    controller is the PID replica: the sim's PX4-like autopilot flies the same code."""
    from services.controller.trajectories import autopilot_trajectories
    from services.controller.metrics import segment_rmse
    from services.shared import airframes as af_mod
    from services.sim.closed_loop import simulate
    from services.sim.quadrotor import Quadrotor
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    if airframe not in AIRFRAMES:
        raise ValueError(f"unknown airframe {airframe!r}; choose one of {', '.join(AIRFRAMES)}")
    cfg = cfg or ControllerConfig()
    trajs = autopilot_trajectories()
    names = list(trajectories or trajs)
    for n in names:
        if n not in trajs:
            raise ValueError(f"unknown trajectory {n!r}; choose from {', '.join(trajs)}")
    for name in laws:
        if name not in LAW_NAMES:
            raise ValueError(f"unknown law {name!r}; choose from {', '.join(LAW_NAMES)}")
    out: dict = {"scenario": scenario, "airframe": airframe, "seeds": seeds,
                 "first_seed": first_seed,
                 "control_hz": control_hz, "trajectories": {}}
    for tname in names:
        traj, scored = trajs[tname]

        def reference(t, traj=traj):
            return traj(max(t - SORTIE_SETTLE_S, 0.0))
        res = {}
        for law_name in laws:
            runs = []
            for seed in range(first_seed, first_seed + seeds):
                quad = Quadrotor(getattr(af_mod, airframe)(), seed=seed, disturbances=scenario)
                quad.reset(traj(0.0).pos, traj(0.0).yaw, airborne=True)
                law = make_law(law_name, quad.limits, cfg)
                log = simulate(quad, law, reference, SORTIE_SETTLE_S + traj.duration,
                               control_hz=control_hz)
                tl = log.t - log.t[0] - SORTIE_SETTLE_S
                flying = tl >= 0.0
                est = segment_rmse(tl[flying], log.ref_pos[flying], log.meas_pos[flying], traj,
                                   scored)
                est["truth"] = segment_rmse(tl[flying], log.ref_pos[flying], log.pos[flying],
                                            traj, scored)
                runs.append(est)
            res[law_name] = runs[0] if seeds == 1 else {
                "rmse_3d": round(float(np.mean([r["rmse_3d"] for r in runs])), 3),
                "rmse_xyz": np.round(np.mean([r["rmse_xyz"] for r in runs], axis=0), 3).tolist(),
                "truth_rmse_3d": round(float(np.mean([r["truth"]["rmse_3d"] for r in runs])), 3),
                "per_seed": [r["rmse_3d"] for r in runs]}
        out["trajectories"][tname] = res
    return out


def fidelity(sitl: dict, sim: dict) -> dict:
    """Per trajectory: the sim's figure over PX4 SITL's. `pid_vs_px4`: the PID replica on the
    sim against PX4's own position controller on SITL (the issue's 20 % target); `pid`,
    `sfthosmc`: each law on the sim against the same law flown through PX4."""
    out = {}
    for tname, s in sim["trajectories"].items():
        p = sitl["trajectories"].get(tname, {})
        r = {}
        if "pid" in s and "rmse_3d" in p.get("px4", {}):
            r["pid_vs_px4"] = round(s["pid"]["rmse_3d"] / p["px4"]["rmse_3d"], 3)
        for law in ("pid", "sfthosmc", "smc"):
            if law in s and "rmse_3d" in p.get(law, {}):
                r[law] = round(s[law]["rmse_3d"] / p[law]["rmse_3d"], 3)
        out[tname] = r
    return out


def format_table(res: dict) -> str:
    lines = [f"tracking bench: scenario={res['scenario']} seeds={res['seeds']} (means over seeds; "
             "metrics on true position)"]
    hdr = f"{'law':9s} {'RMSE x/y/z [m]':>22s} {'ISE x/y/z [m2 s]':>24s} {'max|e| x/y/z [m]':>20s} " \
          f"{'IADU x/y/z [m/s2]':>26s} {'sat':>6s} {'u_max':>7s} {'eq17':>7s}"
    lines.append(hdr)
    for name, m in res["laws"].items():
        f3 = lambda v, p: "/".join(f"{x:.{p}f}" for x in v)  # noqa: E731
        ub = "-" if m["u_bound"] is None else f"{m['u_bound']:.1f}"
        lines.append(f"{name:9s} {f3(m['rmse'], 3):>22s} {f3(m['ise'], 2):>24s} {f3(m['max_err'], 2):>20s} "
                     f"{f3(m['iadu'], 0):>26s} {m['sat_frac']:6.3f} {m['u_max']:7.2f} {ub:>7s}")
    if "rdp_rmse" in res:
        lines.append("RDP sfthosmc vs pid [%]: RMSE " + " / ".join(f"{x:.1f}" for x in res["rdp_rmse"])
                     + "   ISE " + " / ".join(f"{x:.1f}" for x in res["rdp_ise"]))
    return "\n".join(lines)


def write_plots(logs: dict[str, dict], out_dir: Path, scenario: str) -> list[Path]:
    """PNGs like the paper's Figs. 5-7 (seed 0): 3-D and 2-D paths, positions, errors, and the
    control signals (acceleration command per axis, thrust)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    any_log = next(iter(logs.values()))
    t, rp = any_log["t"], any_log["ref_pos"]
    paths = []
    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    ax3.plot(rp[:, 0], rp[:, 1], rp[:, 2], "k--", lw=1, label="reference")
    ax2.plot(rp[:, 0], rp[:, 1], "k--", lw=1, label="reference")
    for name, lg in logs.items():
        p = lg["pos"]
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], lw=0.9, label=name)
        ax2.plot(p[:, 0], p[:, 1], lw=0.9, label=name)
    ax3.set_xlabel("x [m]"); ax3.set_ylabel("y [m]"); ax3.set_zlabel("z [m]")
    ax2.set_xlabel("x [m]"); ax2.set_ylabel("y [m]"); ax2.set_aspect("equal"); ax2.legend()
    fig.suptitle(f"3-D and 2-D trajectory tracking ({scenario})")
    paths.append(out_dir / "fig5_paths.png"); fig.savefig(paths[-1], dpi=120); plt.close(fig)

    for fname, title, key in (("fig6_positions.png", "position states", "pos"),
                              ("fig7_errors.png", "position tracking errors e1", "err"),
                              ("controls.png", "acceleration command u = F_d", "acc_cmd")):
        fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
        for i, axn in enumerate("xyz"):
            if key == "pos":
                axes[i].plot(t, rp[:, i], "k--", lw=1, label="reference")
            for name, lg in logs.items():
                y = lg["pos"][:, i] - lg["ref_pos"][:, i] if key == "err" else lg[key][:, i]
                axes[i].plot(lg["t"], y, lw=0.8, label=name)
            axes[i].set_ylabel({"pos": f"{axn} [m]", "err": f"e_{axn} [m]", "acc_cmd": f"u_{axn} [m/s2]"}[key])
            axes[i].grid(alpha=0.3)
        axes[0].legend(loc="upper right"); axes[-1].set_xlabel("t [s]")
        fig.suptitle(f"{title} ({scenario})")
        paths.append(out_dir / fname); fig.savefig(paths[-1], dpi=120); plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 3.5))
    for name, lg in logs.items():
        if "thrust" in lg:
            ax.plot(lg["t"], lg["thrust"], lw=0.8, label=name)
    ax.set_xlabel("t [s]"); ax.set_ylabel("thrust u_z [N]"); ax.legend(); ax.grid(alpha=0.3)
    paths.append(out_dir / "thrust.png"); fig.savefig(paths[-1], dpi=120); plt.close(fig)
    return paths


def run_tracking(args: argparse.Namespace, run_cfg) -> dict:
    trajectories = [t for t in args.trajectories.split(",") if t] or None
    controllers = tuple(c for c in args.controllers.split(",") if c)
    cfg = run_cfg.controller
    if args.autopilot:
        from sar_app.bench import tracking_autopilot as ta
        airframe = args.airframe if args.airframe != "f450_jetson" else "px4_sih_quadx"
        res = ta.run(args.autopilot, controllers=controllers, trajectories=trajectories,
                     airframe=airframe, say=progress(args), repeats=args.repeats, cfg=cfg)
        # the same trajectories on the sim, side by side: how far the sim's PX4 is from this one
        res["sim"] = run_trajectory_bench(trajectories, tuple(c for c in controllers
                                                              if c in LAW_NAMES),
                                          airframe=airframe, cfg=cfg)
        res["fidelity"] = fidelity(res, res["sim"])
        return res
    if trajectories:
        return run_trajectory_bench(trajectories, tuple(c for c in controllers if c != "px4"),
                                    scenario=args.scenario, airframe=args.airframe,
                                    seeds=args.seeds, cfg=cfg, first_seed=args.first_seed)
    res = run_tracking_bench(scenario=args.scenario, seeds=args.seeds, airframe=args.airframe,
                             cfg=cfg, plots_dir=args.plots, first_seed=args.first_seed)
    res.pop("_detail", None)
    return res


def format_tracking(res: dict) -> str:
    """The table of whichever run it was: through an autopilot, the sortie's trajectories on
    the sim, or the Table 1 bench."""
    if "connection" in res:
        from sar_app.bench import tracking_autopilot as ta
        return ta.format_table(res)
    if "trajectories" in res:
        return format_trajectory_table(res)
    return format_table(res)


def tracking_seeds(args: argparse.Namespace, _cfg) -> list[int]:
    return [] if args.autopilot else list(range(args.first_seed, args.first_seed + args.seeds))


def format_trajectory_table(res: dict) -> str:
    laws = sorted({c for r in res["trajectories"].values() for c in r})
    lines = [f"trajectories on the sim ({res['airframe']}, {res['scenario']}, "
             f"{res['control_hz']:g} Hz; RMSE 3D over the constant-speed part, m)",
             f"{'trajectory':10s} " + " ".join(f"{c:>9s}" for c in laws)]
    for name, r in res["trajectories"].items():
        lines.append(f"{name:10s} " + " ".join(f"{r[c]['rmse_3d']:9.3f}" for c in laws))
    return "\n".join(lines)


def run_control_rate(args: argparse.Namespace, run_cfg) -> dict:
    """Time one law update (compute must allow >= 1 kHz)."""
    import time

    from services.common.flight import VehicleState
    cfg = run_cfg.controller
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
    return out


def format_control_rate(out: dict) -> str:
    return "\n".join(f"{k}: {v['update_us']} us/update (<= {v['max_rate_hz']} Hz)"
                     for k, v in out.items())


def add_commands(sub, bench) -> None:
    p = register(bench, "tracking", run_tracking, text=format_tracking, seeds=tracking_seeds,
                 help="fly sfthosmc / PX4-PID replica / sign SMC on the bench trajectory under "
                      "identical seeds (Table 1)",
                 headline={"tracking RMSE x/y/z, SFTHOSMC [m]": "laws.sfthosmc.rmse",
                           "RDP of the RMSE, SFTHOSMC vs PID [%]": "rdp_rmse"})
    p.add_argument("--scenario", choices=["nominal", "outdoor"], default="outdoor")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--first-seed", type=int, default=0,
                   help="seeds first-seed .. first-seed + seeds - 1; Table 1 reports 0-4, gains "
                   "are chosen on 100 and up")
    p.add_argument("--airframe", choices=["f450_jetson", "px4_sih_quadx"], default="f450_jetson")
    p.add_argument("--plots", metavar="DIR", help="write PNGs like the paper's Figs. 5-7 here")
    p.add_argument("--autopilot", metavar="CONNECTION", help="fly through a real PX4 instead "
                   "(e.g. udpin:0.0.0.0:14540 for `sar px4 sitl`): sar_app/bench/"
                   "tracking_autopilot.py; the airframe defaults to px4_sih_quadx")
    p.add_argument("--controllers", default="sfthosmc,pid,px4",
                   help="with --autopilot or --trajectories: laws and/or px4 (PX4's own position "
                   "controller; on the sim that is the PID replica)")
    p.add_argument("--trajectories", default="", help="paper,circle,figure8,lawnmower: the "
                   "sortie --autopilot flies (default there: all); without --autopilot, the same "
                   "trajectories on the sim, scored the same way (try --airframe px4_sih_quadx "
                   "--scenario nominal --seeds 1)")
    p.add_argument("--repeats", type=int, default=1, help="with --autopilot: fly each "
                   "trajectory and controller this many times; the median flight is reported")

    register(bench, "control-rate", run_control_rate, text=format_control_rate,
             seeds=lambda *_: [0], help="time one position-law update per law",
             headline={"SFTHOSMC law update [us]": "sfthosmc.update_us"})
