"""`sar bench mavlink` and the MAVLink fuzzer.

Bench: the real chain on one machine: the sim's PX4-like endpoint (this process, real time,
telemetry flooded to ~400 msg/s) -> UDP -> the gateway SERVICE (its own process) -> Zenoh router
(its own process) -> a stand-in controller (this process: answers each state with a hover
setpoint carrying ref_stamp) -> Zenoh -> gateway -> SET_ATTITUDE_TARGET -> endpoint. Measured at
the autopilot side: setpoint rate and gaps between arrivals; loop latency = arrival of the first
setpoint answering a state - the moment that LOCAL_POSITION_NED left the endpoint (the gateway
carries the state's time_boot_ms in the setpoint, see gateway._setpoint_message).

Fuzzer: random datagrams, valid frames with random field values, and valid frames mutated (bit
flips, truncation, splices, extra bytes), sent to a UDP MAVLink port.
"""
from __future__ import annotations

import argparse
import random
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from sar_app.bench.harness import REPO, child_env, register
from sar_app.launcher import RouterProcess, free_port, stop_process
from services.shared.mavlink.link import mavlink, new_parser

FLOOD_RATES = {"ATTITUDE_QUATERNION": 100, "LOCAL_POSITION_NED": 100, "ATTITUDE": 100,
               "GLOBAL_POSITION_INT": 50, "SYS_STATUS": 20, "BATTERY_STATUS": 10,
               "EXTENDED_SYS_STATE": 10, "HOME_POSITION": 5, "SYSTEM_TIME": 5}   # 400 msg/s


# --------------------------------------------------------------------------- fuzzing

def _random_message(rng: random.Random):
    """A well-formed message of a type the endpoint / gateway handle, with hostile values."""
    f = lambda: rng.choice([0.0, 1.0, -1.0, float("nan"), float("inf"), 1e30, rng.uniform(-1e4, 1e4)])
    i8 = lambda: rng.randrange(256)
    kind = rng.randrange(9)
    if kind == 0:
        return mavlink.MAVLink_set_attitude_target_message(rng.randrange(2 ** 32), i8(), i8(), i8(),
                                                           [f(), f(), f(), f()], f(), f(), f(), f())
    if kind == 1:
        return mavlink.MAVLink_set_position_target_local_ned_message(
            rng.randrange(2 ** 32), i8(), i8(), i8(), rng.randrange(65536), *[f() for _ in range(11)])
    if kind == 2:
        return mavlink.MAVLink_command_long_message(i8(), i8(), rng.choice(
            [400, 22, 21, 20, 176, 511, 512, 520, rng.randrange(65536)]), i8(), *[f() for _ in range(7)])
    if kind == 3:
        return mavlink.MAVLink_param_request_read_message(i8(), i8(), bytes(rng.randrange(32, 127) for _ in range(rng.randrange(17))), rng.randrange(-1, 40))
    if kind == 4:
        return mavlink.MAVLink_heartbeat_message(i8(), i8(), i8(), rng.randrange(2 ** 32), i8(), 3)
    if kind == 5:
        return mavlink.MAVLink_timesync_message(rng.randrange(-2 ** 63, 2 ** 63), rng.randrange(-2 ** 63, 2 ** 63))
    if kind == 6:
        return mavlink.MAVLink_local_position_ned_message(rng.randrange(2 ** 32), *[f() for _ in range(6)])
    if kind == 7:
        return mavlink.MAVLink_command_ack_message(rng.randrange(65536), i8(), i8(), 0, i8(), i8())
    return mavlink.MAVLink_statustext_message(i8(), bytes(rng.randrange(256) for _ in range(50)))


def fuzz_frames(n: int, seed: int = 0, sysid: int = 1):
    """Yield n datagrams: a third random bytes, a third valid hostile frames, a third mutated."""
    rng = random.Random(seed)
    mav = new_parser(sysid, 190)
    for k in range(n):
        mode = k % 3
        if mode == 0:
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280)))
            continue
        mav.srcSystem = rng.choice([sysid, rng.randrange(256)])
        buf = bytearray(_random_message(rng).pack(mav))
        if mode == 2:
            how = rng.randrange(4)
            if how == 0:
                for _ in range(rng.randrange(1, 4)):
                    buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
            elif how == 1:
                buf = buf[:rng.randrange(1, len(buf))]
            elif how == 2:
                buf += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
            else:
                other = _random_message(rng).pack(mav)
                buf = buf[:rng.randrange(len(buf))] + other[rng.randrange(len(other)):]
        yield bytes(buf)


def fuzz_udp(addr: tuple[str, int], n: int, seed: int = 0, sysid: int = 1,
             rate_hz: float = 20000.0) -> int:
    """Send n fuzz datagrams to addr (paced so a receiver on this machine can keep up)."""
    sent = 0
    period = 1.0 / rate_hz
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        t_next = time.monotonic()
        for data in fuzz_frames(n, seed, sysid):
            try:
                s.sendto(data, addr)
                sent += 1
            except OSError:
                pass
            t_next += period
            d = t_next - time.monotonic()
            if d > 0:
                time.sleep(d)
    return sent


# --------------------------------------------------------------------------- bench

def run_bench(duration_s: float = 10.0, warmup_s: float = 3.0, fuzz: int = 0) -> dict:
    from services.common.bus import Bus
    from sar_app.config import load_config
    from services.common.flight import GRAVITY
    from services.common.messages import AttitudeSetpointMsg
    from services.shared.airframes import get_airframe
    from services.sim.px4_runner import EndpointRunner

    router = RouterProcess()
    endpoint = router.endpoint
    ports = [free_port(socket.SOCK_DGRAM) for _ in range(4)]
    sets = [f'bus.connect=["{endpoint}"]', f'bus.router_listen=["{endpoint}"]',
            f"mavlink_gateway.gateway_port={ports[0]}", f"mavlink_gateway.autopilot_port={ports[1]}",
            f"mavlink_gateway.gcs_port={ports[2]}", f"mavlink_gateway.gcs_bind_port={ports[3]}"]
    sets += [f"mavlink_gateway.rates.{k}={v}" for k, v in FLOOD_RATES.items()]
    sets.append('run.clock="wall"')   # the link in real time, the endpoint on this thread
    cfg = load_config(overrides=sets, env={})
    env = dict(child_env(cfg), SAR_LOG_LEVEL="WARNING")
    procs = []
    runner = bus = None
    try:
        router.env = env
        router.start()
        runner = EndpointRunner(cfg, record_setpoints=True).start()
        procs.append(subprocess.Popen([sys.executable, "-m", "sar_app.service", "services.mavlink_gateway.service",
                                       "--vehicle", "v0"], cwd=REPO, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        bus = Bus(cfg, "bench_controller", "v0", liveliness=False, health=False)
        pub = bus.publisher("setpoint/attitude")
        hover = get_airframe(cfg.sim.airframe).mass_kg * GRAVITY

        closing = threading.Event()

        def on_state(_k, st):   # the stand-in controller: one setpoint per state
            if closing.is_set():
                return
            pub.put(AttitudeSetpointMsg(thrust_n=hover * 0.5, q_d=[1.0, 0.0, 0.0, 0.0],
                                        law="bench", ref_stamp=st.stamp), stamp=st.stamp)
        bus.subscribe_topic("state", on_state, "v0")
        deadline = time.monotonic() + 30
        while runner.ep.counters["attitude_setpoints"] < 50:
            if time.monotonic() > deadline:
                raise RuntimeError("no setpoints reached the autopilot within 30 s")
            time.sleep(0.1)
        time.sleep(warmup_s)
        t0 = time.monotonic()
        sent0 = runner.ep.counters["telemetry_sent"]
        fuzz_th = None
        if fuzz:
            g = cfg.mavlink_gateway
            fuzz_th = threading.Thread(target=fuzz_udp, args=((g.host, g.gateway_port), fuzz),
                                       daemon=True)
            fuzz_th.start()
        time.sleep(duration_s)
        t1 = time.monotonic()
        if fuzz_th:
            fuzz_th.join()
        telemetry_hz = (runner.ep.counters["telemetry_sent"] - sent0) / (t1 - t0)
        log = [(w, tb) for (w, tb) in list(runner.ep.setpoint_log) if t0 <= w <= t1]
        sent = dict(runner.ep.sent_state_wall)
        if len(log) < 3:
            raise RuntimeError("too few setpoints in the window")
        arr = np.array([w for w, _ in log])
        gaps = np.diff(arr) * 1e3
        first: dict[int, float] = {}
        for w, tb in log:
            first.setdefault(tb, w)
        lat = np.array([(w - sent[tb]) * 1e3 for tb, w in first.items() if tb in sent])
        out = {"setpoint_hz": round(float((len(arr) - 1) / (arr[-1] - arr[0])), 1),
               "gap_ms": {"median": round(float(np.median(gaps)), 2),
                          "p99": round(float(np.percentile(gaps, 99)), 2),
                          "max": round(float(gaps.max()), 2)},
               "loop_latency_ms": {"median": round(float(np.median(lat)), 2) if lat.size else None,
                                   "p99": round(float(np.percentile(lat, 99)), 2) if lat.size else None},
               # gaps the gateway would take for a silent controller (it stops streaming)
               "controller_timeout_ms": round(cfg.mavlink_gateway.controller_timeout_s * 1e3),
               "gaps_over_timeout": int((gaps > cfg.mavlink_gateway.controller_timeout_s * 1e3).sum()),
               "telemetry_msg_s": round(telemetry_hz, 1), "duration_s": duration_s,
               "sim_overruns": runner.overruns}
        if fuzz:
            out["fuzz_frames"] = fuzz
        return out
    finally:
        if bus is not None:
            closing.set()
            time.sleep(0.05)
            bus.close()
        for p in reversed(procs):
            stop_process(p)
        router.stop()
        if runner is not None:
            runner.stop()


def run_mavlink(args: argparse.Namespace, _cfg) -> dict:
    from sar_app.bench.cpu_hog import cpu_hog
    runs = {"quiet": run_bench(duration_s=args.duration, fuzz=args.fuzz)}
    if not args.hog:
        return runs["quiet"]
    # side by side in one run: the same chain beside `--hog` busy-loop processes
    with cpu_hog(args.hog):
        runs[f"hog{args.hog}"] = run_bench(duration_s=args.duration, fuzz=args.fuzz)
    return dict(runs, hog_processes=args.hog)


def format_mavlink(res: dict) -> str:
    runs = {k: v for k, v in res.items() if isinstance(v, dict)} if "hog_processes" in res \
        else {"quiet": res}
    lines = []
    for name, r in runs.items():
        g, lat = r["gap_ms"], r["loop_latency_ms"]
        lines.append(f"{name}: setpoints {r['setpoint_hz']} Hz at the autopilot under "
                     f"{r['telemetry_msg_s']} telemetry msg/s; gaps median {g['median']} / p99 "
                     f"{g['p99']} / max {g['max']} ms (silent after {r['controller_timeout_ms']} "
                     f"ms: {r['gaps_over_timeout']} times); state->setpoint loop median "
                     f"{lat['median']} / p99 {lat['p99']} ms")
    return "\n".join(lines)


def add_commands(sub, bench) -> None:
    p = register(bench, "mavlink", run_mavlink, text=format_mavlink, run_args=False,
                 help="setpoint rate / gaps at the autopilot and the state->setpoint loop "
                      "latency under a 400 msg/s telemetry flood",
                 headline={"MAVLink setpoint rate at the autopilot [Hz]": "setpoint_hz",
                           "state -> setpoint loop over MAVLink + Zenoh, median [ms]":
                           "loop_latency_ms.median"})
    p.add_argument("--duration", type=float, default=10.0, help="measured wall seconds")
    p.add_argument("--fuzz", type=int, default=0, metavar="N",
                   help="also fire N fuzz frames at the gateway during the measurement")
    p.add_argument("--hog", type=int, default=0, metavar="N",
                   help="measure again beside N busy-loop processes (side by side in one run)")
