"""`sar bench distributed`: the tracking bench flown by the sim and controller SERVICES as separate
processes over Zenoh, in real time (or x --speed), against the same flight in process.

    sar bench distributed [--law sfthosmc] [--scenario outdoor] [--seed 0] [--duration 60]
                          [--speed 1] [--json]

1. In process: sar_app.bench.tracking.fly_one (lockstep, the tracking bench's reference,
   seed, scenario and law), RMSE per axis on the true position.
2. Distributed: a router, `services.sim.service` (sim.link = "zenoh", camera off) and
   `services.controller.service --law LAW` as their own processes (sar_app.launcher);
   this process plays the planner, publishing the same reference at 50 Hz sim (the planner's
   rate; the controller extrapolates it to each state's stamp), and records the sim's `truth`
   at 100 Hz. The run's epoch is set a few seconds ahead so that the sim's physics starts at
   sim time 0: its disturbances (wind, gusts, vibration, sensor noise) are then the very same
   realisation as in process.
Prints {"law", "scenario", "seed", "duration_s", "speed", "in_process": {"rmse": [x, y, z]},
"distributed": {"rmse": [..], "samples": N, "coverage": ., "controller": {health info},
"sim": {health info}}, "rmse_ratio": [distributed / in-process per axis], "rmse3_ratio": .,
"within_20pct": bool} (the issue's check: every axis within 20 %).
"""
from __future__ import annotations

import math
import tempfile
import time

import numpy as np

from sar_app.bench.harness import register
from sar_app.launcher import free_port

# wall seconds between launch and sim time 0: the services' imports and numba's cache loading,
# slower on a loaded machine (the bench fails, saying so, when they take longer)
LEAD_S = 12.0


def in_process_rmse(cfg, law: str, scenario: str, seed: int, duration_s: float) -> np.ndarray:
    from sar_app.bench.tracking import fly_one
    from services.controller.trajectories import bench_trajectory
    ref = bench_trajectory()
    log = fly_one(law, scenario, seed, cfg.sim.airframe, cfg.controller, ref, duration_s)
    err = log["pos"] - log["ref_pos"]
    return np.sqrt(np.mean(err ** 2, axis=0))


def distributed_flight(cfg, law: str, scenario: str, seed: int, duration_s: float, speed: float,
                       log_dir: str | None = None, lead_s: float = LEAD_S) -> dict:
    """Fly the services; returns rmse, samples and both services' last health info."""
    from services.common.bus import Bus
    from sar_app.launcher import Launcher, ServiceSpec
    from services.common.messages import ReferenceMsg, ServiceHealthMsg
    from services.controller.trajectories import bench_trajectory

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_cfg = cfg.model_copy(deep=True)
    run_cfg.bus.connect = [endpoint]
    run_cfg.bus.router_listen = [endpoint]
    run_cfg.run.clock = "wall"   # this bench measures the services in real time (x speed)
    run_cfg.run.speed = float(speed)
    run_cfg.run.seed = int(seed)
    run_cfg.run.vehicles = 1
    run_cfg.sim.link = "zenoh"
    run_cfg.sim.disturbances = scenario
    run_cfg.sim.camera_enabled = False
    run_cfg.sim.truth_pub_hz = run_cfg.controller.control_hz
    run_cfg.run.epoch = time.time() + lead_s   # sim time 0 = lead_s from now
    specs = [ServiceSpec("sim", "services.sim.service", True),
             ServiceSpec("controller", "services.controller.service", True)]
    ref = bench_trajectory()
    log_root = log_dir or tempfile.mkdtemp(prefix="sar-bench-distributed-")
    launcher = Launcher(run_cfg, services=specs, log_dir=log_root, console=lambda s: None,
                        extra_args={"controller": ["--law", law]})
    truth: list[tuple[float, list[float]]] = []
    health: dict[str, dict] = {}
    launcher.start()
    bus = None
    try:
        bus = Bus(run_cfg, "bench", "v0", liveliness=False, health=False)
        bus.subscribe_topic("truth", lambda k, m: truth.append((m.stamp, m.pos)), "v0")
        bus.subscribe("sar/v0/health/*", ServiceHealthMsg,
                      lambda k, m: health.__setitem__(m.service, dict(m.info)))
        pub = bus.publisher("reference")
        clock = bus.clock
        period = 1.0 / 50.0   # the planner's reference rate, sim seconds
        k = 0
        while True:   # publish ref(t) at sim times k * period, from t = 0 - a little
            t_k = -0.5 + k * period
            wait = (t_k - clock.now()) / clock.speed
            if wait > 0:
                time.sleep(wait)
            now = clock.now()
            if now > duration_s + 0.5:
                break
            launcher.poll()
            r = ref(min(max(now, 0.0), ref.duration))
            pub.put(ReferenceMsg(pos=r.pos.tolist(), vel=r.vel.tolist(), acc=r.acc.tolist(),
                                 yaw=float(r.yaw), yaw_rate=float(r.yaw_rate), mode="track"),
                    stamp=now)
            k = max(k + 1, int(math.ceil((now + 0.5) / period)))
        time.sleep(1.2 / clock.speed + 1.0)   # one more health report
    finally:
        if bus is not None:
            bus.close()
        launcher.stop()
    t_base = health.get("sim", {}).get("t_base")
    if t_base is None or abs(t_base) > 1e-6:
        raise RuntimeError(f"the sim's physics did not start at sim time 0 (t_base {t_base}): "
                           f"start-up took longer than --lead {lead_s:g} s; raise it (logs in "
                           f"{launcher.log_dir})")
    samples = [(t, p) for t, p in truth if 0.0 <= t < duration_s]
    if len(samples) < 10:
        raise RuntimeError(f"the services produced {len(samples)} truth samples in the bench "
                           f"window; see the logs in {launcher.log_dir}")
    ts = np.array([t for t, _ in samples])
    pos = np.array([p for _, p in samples])
    refs = np.array([ref(t).pos for t in ts])
    rmse = np.sqrt(np.mean((pos - refs) ** 2, axis=0))
    expected = duration_s * run_cfg.sim.truth_pub_hz
    return {"rmse": rmse.tolist(), "samples": len(samples),
            "coverage": round(len(samples) / expected, 3),
            "controller": health.get("controller", {}), "sim": health.get("sim", {}),
            "logs": str(launcher.log_dir), "_series": {"t": ts, "err": pos - refs}}


def run_distributed_bench(cfg, law: str = "sfthosmc", scenario: str = "outdoor", seed: int = 0,
                          duration_s: float = 60.0, speed: float = 1.0,
                          lead_s: float = LEAD_S) -> dict:
    from sar_app.bench.tracking import SCENARIOS
    from services.controller.laws import LAW_NAMES
    from services.controller.trajectories import bench_trajectory
    if law not in LAW_NAMES:
        raise ValueError(f"unknown law {law!r}; choose one of {', '.join(LAW_NAMES)}")
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    full = bench_trajectory().duration
    if not (math.isfinite(duration_s) and 1.0 <= duration_s <= full):
        raise ValueError(f"--duration must be within 1..{full:.0f} s (the bench trajectory), "
                         f"got {duration_s}")
    if not (math.isfinite(speed) and 0.1 <= speed <= 20.0):
        raise ValueError(f"--speed must be within 0.1..20, got {speed}")
    rmse_in = in_process_rmse(cfg, law, scenario, seed, duration_s)
    if not (math.isfinite(lead_s) and 1.0 <= lead_s <= 120.0):
        raise ValueError(f"--lead must be within 1..120 s, got {lead_s}")
    dist = distributed_flight(cfg, law, scenario, seed, duration_s, speed, lead_s=lead_s)
    dist.pop("_series")
    rmse_d = np.array(dist["rmse"])
    ratio = rmse_d / rmse_in
    r3 = float(np.linalg.norm(rmse_d) / np.linalg.norm(rmse_in))
    return {"law": law, "scenario": scenario, "seed": seed, "duration_s": duration_s,
            "speed": speed, "in_process": {"rmse": rmse_in.tolist()}, "distributed": dist,
            "rmse_ratio": ratio.tolist(), "rmse3_ratio": r3,
            "within_20pct": bool(np.all(np.abs(ratio - 1.0) <= 0.2))}


def run_distributed(args, cfg) -> dict:
    return run_distributed_bench(cfg, args.law, args.scenario, cfg.run.seed, args.duration,
                                 cfg.run.speed if args.speed is not None else 1.0, args.lead)


def format_distributed(res: dict) -> str:
    f = lambda v: " / ".join(f"{x:.3f}" for x in v)  # noqa: E731
    return "\n".join([
        f"distributed bench: {res['law']} {res['scenario']} seed {res['seed']}, "
        f"{res['duration_s']:g} s at x{res['speed']:g}",
        f"  RMSE x/y/z in process  [m]: {f(res['in_process']['rmse'])}",
        f"  RMSE x/y/z distributed [m]: {f(res['distributed']['rmse'])}  "
        f"({res['distributed']['samples']} samples)",
        f"  ratio: {f(res['rmse_ratio'])}  3-D {res['rmse3_ratio']:.3f}  within 20 %: "
        f"{res['within_20pct']}"])


def add_commands(sub, bench) -> None:
    from services.controller.laws import LAW_NAMES
    # --speed (default 1 = real time) and --seed are the harness's run arguments
    p = register(bench, "distributed", run_distributed, text=format_distributed,
                 help="sim and controller services over Zenoh in real time against the "
                      "in-process flight (RMSE)",
                 headline={"services over Zenoh vs in process, RMSE 3-D ratio": "rmse3_ratio"})
    p.add_argument("--law", choices=LAW_NAMES, default="sfthosmc")
    p.add_argument("--scenario", choices=["nominal", "outdoor"], default="outdoor")
    p.add_argument("--duration", type=float, default=60.0, help="sim seconds of the bench "
                                                                "trajectory to fly")
    p.add_argument("--lead", type=float, default=LEAD_S, help="wall seconds the services get "
                                                              "to start before sim time 0")
