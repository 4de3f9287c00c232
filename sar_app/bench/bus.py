"""`sar bench bus`: the project's bus layer against raw zenoh-python, side by side.

Two processes on loopback, peer to peer (the echo process listens, the bench connects):
- round trip of a ~200 B telemetry-shaped message (BenchPing): the project path encodes a typed
  message, the echo side decodes it and publishes a typed reply, the bench decodes that. The raw
  baseline is what a hand-written zenoh-python service with msgpack payloads must do at least:
  plain put/subscribe plus msgpack.unpackb / packb of the same payload, no types, validation,
  sequence numbers or counters. A third figure, `bytes_rtt_us`, echoes the bytes untouched (the
  transport floor). Blocks of all three are interleaved so machine noise hits them alike.
- throughput of 100 kB frames (CameraFrame-shaped on the project path, same-size bytes raw),
  counted at the receiver, with the camera topic's QoS for both.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

import msgpack

from sar_app.bench.harness import register, spread
from services.common import topics as tp
from services.common.bus import Bus, open_session, qos_kwargs
from sar_app.config import load_config
from services.common.messages import BenchPingMsg, CameraFrameMsg
from sar_app.launcher import free_port

FRAME_BYTES = 100_000


def _echo_main(endpoint: str) -> int:
    cfg = load_config(env={})
    session = open_session(cfg.bus, mode="peer", listen=[endpoint], connect=[])
    bus = Bus(cfg, "bench_echo", session=session, liveliness=False, health=False)
    raw_pong = session.declare_publisher("bench/raw/pong", **qos_kwargs(tp.STATE))
    session.declare_subscriber("bench/raw/ping", lambda s: raw_pong.put(
        msgpack.packb(msgpack.unpackb(s.payload.to_bytes()), use_bin_type=True)))
    bytes_pong = session.declare_publisher("bench/bytes/pong", **qos_kwargs(tp.STATE))
    session.declare_subscriber("bench/bytes/ping", lambda s: bytes_pong.put(s.payload.to_bytes()))
    sar_pong = bus.publisher(key="bench/sar/pong", msg_type=BenchPingMsg, qos=tp.STATE)
    bus.subscribe("bench/sar/ping", BenchPingMsg, lambda k, m: sar_pong.put(m))
    counts = {"raw": [0, 0.0, 0.0], "sar": [0, 0.0, 0.0]}  # n, first, last

    def count(mode):
        def on(_):
            c = counts[mode]
            now = time.perf_counter()
            if c[0] == 0:
                c[1] = now
            c[0] += 1
            c[2] = now
        return on

    def on_sar_frame(_k, _m):
        count("sar")(None)

    raw_count = count("raw")

    def on_raw_frame(sample):
        msgpack.unpackb(sample.payload.to_bytes())
        raw_count(None)

    session.declare_subscriber("bench/raw/frame", on_raw_frame)
    bus.subscribe("bench/sar/frame", CameraFrameMsg, on_sar_frame)
    result = session.declare_publisher("bench/result", **qos_kwargs(tp.COMMAND))

    def on_done(sample):
        mode = sample.payload.to_bytes().decode()
        n, first, last = counts[mode]
        result.put(json.dumps({"mode": mode, "n": n, "span_s": last - first}).encode())
        counts[mode] = [0, 0.0, 0.0]

    session.declare_subscriber("bench/done", on_done)
    print("ready", flush=True)
    sys.stdin.read()  # the bench closes our stdin when it is done
    bus.close()
    session.close()
    return 0


def run_bench(n_rtt: int = 2000, frame_seconds: float = 2.0) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    echo = subprocess.Popen([sys.executable, "-m", "sar_app.bench.bus", "--echo", endpoint],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if echo.stdout.readline().strip() != "ready":
            raise RuntimeError("bench echo process failed to start")
        cfg = load_config(env={})
        session = open_session(cfg.bus, mode="peer", connect=[endpoint], listen=[])
        bus = Bus(cfg, "bench", session=session, liveliness=False, health=False)
        time.sleep(0.5)  # routes to the echo peer's subscribers
        got = threading.Event()
        def on_raw_pong(sample):
            msgpack.unpackb(sample.payload.to_bytes())
            got.set()

        session.declare_subscriber("bench/raw/pong", on_raw_pong)
        session.declare_subscriber("bench/bytes/pong", lambda s: got.set())
        bytes_ping = session.declare_publisher("bench/bytes/ping", **qos_kwargs(tp.STATE))
        bus.subscribe("bench/sar/pong", BenchPingMsg, lambda k, m: got.set())
        raw_ping = session.declare_publisher("bench/raw/ping", **qos_kwargs(tp.STATE))
        sar_ping = bus.publisher(key="bench/sar/ping", msg_type=BenchPingMsg, qos=tp.STATE)
        ping = BenchPingMsg(pos=[1.5, -2.25, 15.0], vel=[3.0, 0.1, -0.2],
                            q=[0.99, 0.01, -0.02, 0.1], omega=[0.01, 0.02, 0.03], blob=b"x" * 64)
        raw_payload = ping.encode()

        def once(mode: str) -> float:
            got.clear()
            t0 = time.perf_counter()
            if mode == "raw":
                raw_ping.put(raw_payload)
            elif mode == "bytes":
                bytes_ping.put(raw_payload)
            else:
                sar_ping.put(ping, stamp=t0)
            if not got.wait(1.0):
                return float("nan")
            return (time.perf_counter() - t0) * 1e6

        rtts: dict[str, list[float]] = {"raw": [], "sar": [], "bytes": []}
        for mode in ("raw", "sar", "bytes"):
            for _ in range(200):  # warm-up
                once(mode)
        block = 100
        for _ in range(max(1, n_rtt // block)):
            for mode in ("raw", "sar", "bytes"):
                rtts[mode].extend(once(mode) for _ in range(block))

        results: dict[str, dict] = {}
        res_ev = threading.Event()

        def on_result(sample):
            r = json.loads(sample.payload.to_bytes())
            results[r["mode"]] = r
            res_ev.set()

        session.declare_subscriber("bench/result", on_result)
        done = session.declare_publisher("bench/done", **qos_kwargs(tp.COMMAND))
        raw_frame = session.declare_publisher("bench/raw/frame", **qos_kwargs(tp.BULK))
        sar_frame = bus.publisher(key="bench/sar/frame", msg_type=CameraFrameMsg, qos=tp.BULK)
        frame = CameraFrameMsg(frame_id=1, jpeg=os.urandom(FRAME_BYTES - 200), width=1280,
                               height=720, K=[900.0, 0, 640, 0, 900, 360, 0, 0, 1])
        raw_frame_payload = frame.encode()
        fps = {}
        for mode in ("raw", "sar", "raw", "sar"):
            t_end = time.perf_counter() + frame_seconds / 2
            while time.perf_counter() < t_end:
                if mode == "raw":
                    raw_frame.put(raw_frame_payload)
                else:
                    frame.frame_id += 1
                    sar_frame.put(frame)
            time.sleep(0.3)
            res_ev.clear()
            done.put(mode.encode())
            res_ev.wait(3.0)
            r = results.get(mode, {"n": 0, "span_s": 0})
            rate = (r["n"] - 1) / r["span_s"] if r["n"] > 1 and r["span_s"] > 0 else 0.0
            fps.setdefault(mode, []).append(rate)
        bus.close()
        session.close()
    finally:
        echo.stdin.close()
        try:
            echo.wait(timeout=5)
        except subprocess.TimeoutExpired:
            echo.kill()

    sar, raw = spread(rtts["sar"]), spread(rtts["raw"])
    return {"rtt_us": sar, "raw_rtt_us": raw,
            "overhead_ratio": round(sar["median"] / raw["median"], 3),
            "bytes_rtt_us": spread(rtts["bytes"]),
            "frames_per_s": round(statistics.median(fps["sar"]), 1),
            "raw_frames_per_s": round(statistics.median(fps["raw"]), 1),
            "frame_bytes": FRAME_BYTES}


def run_bus(args, cfg) -> dict:
    return run_bench(args.n, args.frame_seconds)


def format_bus(r: dict) -> str:
    return (f"RTT ~200 B: sar median {r['rtt_us']['median']} us p99 {r['rtt_us']['p99']} us;"
            f" raw median {r['raw_rtt_us']['median']} us p99 {r['raw_rtt_us']['p99']} us;"
            f" overhead x{r['overhead_ratio']}\n"
            f"100 kB frames: sar {r['frames_per_s']}/s, raw {r['raw_frames_per_s']}/s")


def add_commands(sub, bench) -> None:
    p = register(bench, "bus", run_bus, text=format_bus, run_args=False,
                 help="project bus vs raw zenoh: RTT and frame throughput",
                 headline={"bus round trip ~200 B, median [us]": "rtt_us.median",
                           "bus RTT over raw zenoh-python + msgpack": "overhead_ratio"})
    p.add_argument("--n", type=int, default=2000, help="round trips per mode")
    p.add_argument("--frame-seconds", type=float, default=2.0)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--echo", required=True)
    sys.exit(_echo_main(ap.parse_args().echo))
