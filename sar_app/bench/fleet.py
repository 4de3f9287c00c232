"""`sar bench fleet`: how many vehicles this machine flies in real time.

For each N (default 1, 2, 4, 8) the launcher starts a router and, per vehicle, the sim (PX4-like
autopilot behind MAVLink/UDP), the MAVLink gateway and the controller, each its own process, with
the camera at a reduced rate. The bench plays a minimal planner: it streams an idle reference,
asks each gateway for OFFBOARD and arm (PX4's order: stream first), then a hover reference 2 m
above each vehicle's start. Once every vehicle is armed (or the warm-up ends), it measures over
a window:
  rtf                  sim seconds per wall second inside the window, the slowest vehicle's
                       (from the sim_t and cumulative rtf its health reports; None: fewer than
                       two health messages seen)
  control_hz           setpoints the controllers published per sim second, mean over vehicles
                       (controller health `publish_hz`); control_hz_min is the worst vehicle
  msgs_per_s           every publication on the bus per second (sum of all services' tx rates
                       from their health messages, health itself included)
  cpu_pct_per_vehicle  CPU time of the router and every child process over the window, % of
                       one core, divided by N (from /proc)
Figures: {"fleet": {"1": {...}, "2": {...}, ...}, "run": {speed, camera_hz, window_s, ...}}.
"""
from __future__ import annotations

import tempfile
import threading
import time

from sar_app.bench.harness import comma_ints, cpu_seconds, progress, register
from sar_app.launcher import free_port
from services.common import topics as tp
from services.common.messages import (AutopilotCommandMsg, AutopilotStatusMsg,
                                      ReferenceMsg, ServiceHealthMsg)

BENCH_SERVICES = ("sim", "mavlink_gateway", "controller")


class _MiniPlanner(threading.Thread):
    """Idle stream -> OFFBOARD -> arm -> hover at start + 2 m, for every vehicle."""

    def __init__(self, bus, cfg, vehicles: list[str], hover_alt_m: float = 2.0):
        super().__init__(daemon=True, name="bench-fleet-planner")
        from services.sim.sim_runtime import start_position, vehicle_index
        self.bus, self.vehicles = bus, vehicles
        self.start_pos = {v: start_position(cfg.sim, vehicle_index(v)).tolist() for v in vehicles}
        self.hover_alt_m = hover_alt_m
        self.status: dict[str, AutopilotStatusMsg] = {}
        self.stop_ev = threading.Event()
        for v in vehicles:
            bus.subscribe_topic("autopilot/status", self._on_status, vehicle=v)

    def _on_status(self, key: str, msg: AutopilotStatusMsg) -> None:
        self.status[key.split("/")[1]] = msg

    def armed(self) -> list[str]:
        return [v for v in self.vehicles if (s := self.status.get(v)) and s.armed
                and "OFFBOARD" in s.mode.upper()]

    def run(self) -> None:
        t0 = time.monotonic()
        last_cmd: dict[str, float] = {}
        n = 0
        while not self.stop_ev.wait(0.02):
            now = time.monotonic()
            for v in self.vehicles:
                s = self.status.get(v)
                ready = s is not None and s.armed and "OFFBOARD" in s.mode.upper()
                p = list(self.start_pos[v])
                if ready:
                    p[2] += self.hover_alt_m
                self.bus.publish("reference", ReferenceMsg(pos=p, mode="track" if ready else "idle"),
                                 vehicle=v)
                if ready or s is None or not s.connected or now - t0 < 2.0:
                    continue
                if now - last_cmd.get(v, 0.0) > 1.5:  # resend until the status says so
                    last_cmd[v] = now
                    n += 1
                    cmd = "offboard" if "OFFBOARD" not in s.mode.upper() else "arm"
                    self.bus.publish("autopilot/command", AutopilotCommandMsg(
                        command=cmd, command_id=f"bench-{v}-{cmd}-{n}", issued_by="bench"),
                        vehicle=v)


def run_fleet(n: int, base_cfg, warmup_s: float, window_s: float, camera_hz: float,
              log=lambda s: None) -> dict:
    from services.common.bus import Bus
    from sar_app.launcher import SERVICES, Launcher
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = base_cfg.model_copy(deep=True)
    cfg.run.vehicles = n
    cfg.run.clock = "wall"   # what it measures: how many vehicles keep real time
    cfg.run.epoch = time.time()
    cfg.bus.connect, cfg.bus.router_listen = [ep], [ep]
    cfg.sim.camera.rate_hz = camera_hz
    cfg.sim.camera.trigger = "interval"   # no planner here to command it
    # each vehicle its own block of MAVLink UDP ports (+ index), clear of a running `sar up`
    gw = cfg.mavlink_gateway
    base = 20000 + (port % 1000) * 20
    gw.gateway_port, gw.autopilot_port = base, base + 200
    gw.gcs_port, gw.gcs_bind_port = base + 400, base + 600
    services = [s for s in SERVICES if s.name in BENCH_SERVICES]
    logdir = tempfile.mkdtemp(prefix="sar-bench-fleet-")
    launcher = Launcher(cfg, services=services, log_dir=logdir, console=lambda s: None)
    vehicles = tp.vehicle_ids(n)
    health: dict[tuple[str, str], ServiceHealthMsg] = {}
    sim_t: dict[str, list[tuple[float, float]]] = {}  # vehicle -> [(sim wall, sim_t)] in window
    lock = threading.Lock()
    launcher.start()
    bus = Bus(cfg, "bench_fleet", tp.FLEET, liveliness=False, health=False)

    def on_health(key: str, h: ServiceHealthMsg) -> None:
        with lock:
            health[(h.vehicle, h.service)] = h
            rtf_since_start = h.info.get("rtf") if h.service == "sim" else None
            if rtf_since_start and "sim_t" in h.info:
                # the sim's own wall clock: rtf = sim_t / wall since its start, both taken at
                # the same instant (receipt time would add up to a health period of jitter)
                sim_t.setdefault(h.vehicle, []).append(
                    (h.info["sim_t"] / rtf_since_start, h.info["sim_t"]))

    bus.subscribe(tp.HEALTH_WILDCARD, ServiceHealthMsg, on_health)   # undeclared by bus.close()
    planner = _MiniPlanner(bus, cfg, vehicles)
    planner.start()
    try:
        deadline = time.monotonic() + warmup_s
        while time.monotonic() < deadline and len(planner.armed()) < n:
            launcher.poll()
            time.sleep(0.25)
        time.sleep(min(3.0, warmup_s / 4))  # climb to the hover before measuring
        armed_at_start = len(planner.armed())
        log(f"N={n}: {armed_at_start}/{n} armed in OFFBOARD; measuring {window_s:g} s")
        pids = [c.proc.pid for c in launcher.children if c.proc]
        c0, w0 = cpu_seconds(pids), time.monotonic()
        with lock:
            health.clear()
            sim_t.clear()
        time.sleep(window_s)
        c1, w1 = cpu_seconds(pids), time.monotonic()
        with lock:
            snap = dict(health)
            sim_samples = {v: list(x) for v, x in sim_t.items()}
        restarts = sum(c.restarts for c in launcher.children)
        armed_at_end = len(planner.armed())
    finally:
        planner.stop_ev.set()
        planner.join(timeout=2)
        bus.close()
        launcher.stop()
    # sim seconds advanced per wall second inside the window (first to last sim health)
    rtf = []
    for v in vehicles:
        xs = sim_samples.get(v, [])
        if len(xs) >= 2 and xs[-1][0] > xs[0][0]:
            rtf.append((xs[-1][1] - xs[0][1]) / (xs[-1][0] - xs[0][0]))
        else:
            rtf.append(None)
    ctl = [snap[(v, "controller")].info.get("publish_hz", 0.0) for v in vehicles
           if (v, "controller") in snap]
    msgs = sum(sum(h.tx_hz.values()) for h in snap.values()) + len(snap) / cfg.bus.health_period_s
    missing = [f"{s}[{v}]" for v in vehicles for s in BENCH_SERVICES if (v, s) not in snap]
    cpu_pct = (c1 - c0) / (w1 - w0) * 100.0
    return {
        "rtf": round(min(r for r in rtf if r is not None), 3) if any(r is not None for r in rtf)
        else None,
        "control_hz": round(sum(ctl) / n, 1),
        "control_hz_min": round(min(ctl), 1) if len(ctl) == n else 0.0,
        "msgs_per_s": round(msgs, 1),
        "cpu_pct_per_vehicle": round(cpu_pct / n, 1),
        "cpu_pct_total": round(cpu_pct, 1),
        "armed": armed_at_end,
        "armed_at_window_start": armed_at_start,
        "restarts": restarts,
        "missing_health": missing,
    }


def run_fleet_bench(args, base) -> dict:
    counts = comma_ints(args.vehicles_list, "--n", 1, 32, "vehicle counts")
    if args.window <= 0 or args.warmup <= 0:
        raise ValueError("--window and --warmup must be > 0 seconds")
    say = progress(args)
    out: dict = {"fleet": {}}
    for n in counts:
        out["fleet"][str(n)] = run_fleet(n, base, args.warmup, args.window, args.camera_hz, say)
        say(f"{n}: {out['fleet'][str(n)]}")
    out["run"] = {"speed": base.run.speed, "camera_hz": args.camera_hz, "window_s": args.window,
                  "control_target_hz": base.controller.control_hz}
    return out


def add_commands(sub, bench) -> None:
    p = register(bench, "fleet", run_fleet_bench,
                 help="N vehicles (sim + gateway + controller each): real-time factor, control "
                      "rate, bus messages/s, CPU per vehicle",
                 headline={"fleet of 2 on this machine: slowest real-time factor": "fleet.2.rtf",
                           "fleet of 2: control rate, worst vehicle [Hz]": "fleet.2.control_hz_min",
                           "fleet of 4: slowest real-time factor": "fleet.4.rtf"})
    p.add_argument("--n", dest="vehicles_list", default="1,2,4,8",
                   help="vehicle counts to run, comma-separated (default %(default)s)")
    p.add_argument("--window", type=float, default=10.0, help="measurement window, wall s")
    p.add_argument("--warmup", type=float, default=40.0,
                   help="at most this long for every vehicle to arm in OFFBOARD, wall s")
    p.add_argument("--camera-hz", type=float, default=2.0, help="camera rate (reduced)")
