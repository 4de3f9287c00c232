"""Foundation: liveliness and `sar status`, the launcher's supervision and clean stop, record and
replay, config precedence. Real processes and real Zenoh sessions throughout."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO, bus_config, free_port, wait_until
from services.common import messages as m
from services.common.bus import Bus, open_session
from sar_app.commands.stack import collect_status
from sar_app.config import load_config
from sar_app.launcher import Launcher, ServiceSpec
from services.common.recording import Recorder, read_recording, replay

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

SUPPORT = str(REPO / "tests" / "support")


def _env(cfg) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env["SAR_CONFIG_JSON"] = cfg.model_dump_json()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), SUPPORT])
    return env


def _live(session) -> set[tuple[str, str]]:
    return {(r["vehicle"], r["service"]) for r in collect_status(session, wait_s=0.1)}


def test_status_sees_sigkill_within_2s(cfg):
    proc = subprocess.Popen([sys.executable, "-m", "sar_app.service", "probe_service", "--vehicle", "v1"],
                            cwd=REPO, env=_env(cfg))
    session = open_session(cfg.bus, mode="client")
    try:
        assert wait_until(lambda: ("v1", "probe") in _live(session), 15, 0.1)
        rows = collect_status(session, wait_s=1.3)  # health arrives once a second
        row = next(r for r in rows if r["service"] == "probe")
        assert row["pid"] == proc.pid
        proc.kill()
        t_kill = time.monotonic()
        assert wait_until(lambda: ("v1", "probe") not in _live(session), 2.0, 0.05)
        assert time.monotonic() - t_kill < 2.0
    finally:
        proc.kill()
        session.close()


def test_status_sees_sigstop_within_lease(cfg):
    """A stopped (not dead) process keeps its TCP link open: only the lease expires it."""
    proc = subprocess.Popen([sys.executable, "-m", "sar_app.service", "probe_service", "--vehicle", "v2"],
                            cwd=REPO, env=_env(cfg))
    session = open_session(cfg.bus, mode="client")
    try:
        assert wait_until(lambda: ("v2", "probe") in _live(session), 15, 0.1)
        os.kill(proc.pid, signal.SIGSTOP)
        assert wait_until(lambda: ("v2", "probe") not in _live(session), 4.0, 0.1)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
        session.close()


def test_status_reports_drop_counters(cfg):
    proc = subprocess.Popen([sys.executable, "-m", "sar_app.service", "probe_service", "--vehicle", "v0"],
                            cwd=REPO, env=_env(cfg))
    session = open_session(cfg.bus, mode="client")
    try:
        assert wait_until(lambda: ("v0", "probe") in _live(session), 15, 0.1)
        time.sleep(0.3)
        for _ in range(4):
            session.put("sar/v0/state", b"garbage")
        session.put("sar/v0/state", m.VehicleStateMsg().encode())

        def drops():
            rows = collect_status(session, wait_s=1.2)
            row = next((r for r in rows if r["service"] == "probe"), None)
            return row and row["drops"].get("sar/v0/state") == 4 and row["info"].get("states_seen") == 1

        assert wait_until(drops, 8, 0.1)
    finally:
        proc.kill()
        session.close()


def test_launcher_restarts_a_crashed_service_and_stops_cleanly(cfg, tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(REPO), SUPPORT]))
    monkeypatch.syspath_prepend(SUPPORT)
    lines: list[str] = []
    cfg = cfg.model_copy(deep=True)
    cfg.launcher.restart_backoff_s = [0.2, 0.4]
    launcher = Launcher(cfg, services=[ServiceSpec("probe", "probe_service", True)],
                        log_dir=tmp_path, console=lines.append, with_router=False,
                        extra_args={"probe": ["--crash-after", "1.0"]})
    launcher.start()
    try:
        child = launcher.child("probe", "v0")
        first_pid = child.proc.pid
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and child.restarts < 2:
            launcher.poll()
            time.sleep(0.05)
        assert child.restarts >= 2
        assert child.proc.pid != first_pid
        text = "\n".join(lines)
        assert "probe[v0] exited (code 7); restarting in 0.2s" in text
        assert "restarting in 0.4s" in text  # exponential backoff
        assert "crashing on purpose" in text  # child errors reach the console
        assert (tmp_path / launcher.log_dir.name / "probe-v0.log").read_text().count("up (pid") >= 2
    finally:
        launcher.stop()
    pids = [c.proc.pid for c in launcher.children]
    assert all(c.proc.poll() is not None for c in launcher.children)
    for pid in pids:
        assert not os.path.exists(f"/proc/{pid}") or _is_zombie_free(pid)


def _is_zombie_free(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().split()[2] not in "RSD"
    except FileNotFoundError:
        return True


def _shm_in_use() -> set[str]:
    used = set()
    for fd_dir in [f"/proc/{p}/fd" for p in os.listdir("/proc") if p.isdigit()]:
        try:
            for fd in os.listdir(fd_dir):
                target = os.readlink(f"{fd_dir}/{fd}")
                if target.startswith("/dev/shm/"):
                    used.add(os.path.basename(target))
        except OSError:
            continue
    return used


def test_sar_up_ctrl_c_leaves_no_child(tmp_path):
    shm_before = set(os.listdir("/dev/shm"))
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), SUPPORT])
    cmd = [sys.executable, "-m", "sar_app.cli", "up", "--only", "probe", "--vehicles", "2",
           "--set", f'bus.router_listen=["tcp/127.0.0.1:{port}"]',
           "--set", f'bus.connect=["tcp/127.0.0.1:{port}"]',
           "--set", 'launcher.extra_services=["probe=probe_service"]',
           "--set", f'run.log_dir="{tmp_path}"']
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    out = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        out.append(line)
        if "logs in" in line:
            break
    pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", "".join(out))]
    assert len(pids) == 3, out  # router + probe[v0] + probe[v1]
    cfg = bus_config(f"tcp/127.0.0.1:{port}")
    session = open_session(cfg.bus, mode="client")
    assert wait_until(lambda: {("v0", "probe"), ("v1", "probe")} <= _live(session), 15, 0.1)
    session.close()
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0
    assert "all services stopped" in rest
    for pid in pids:
        assert wait_until(lambda: not os.path.exists(f"/proc/{pid}"), 5), f"pid {pid} left behind"
    # no shared-memory segment of ours is left (other processes on this machine may own some)
    leftovers = set(os.listdir("/dev/shm")) - shm_before - _shm_in_use()
    assert not leftovers


def test_record_then_replay_reproduces_the_sequence(cfg, tmp_path):
    path = tmp_path / "flight.sarrec"
    with Bus(cfg, "sim", "v0") as tx:
        rec_session = open_session(cfg.bus, mode="client")
        rec = Recorder(rec_session, path, "sar/v0/**")
        time.sleep(0.4)
        for i in range(20):
            tx.publish("state", m.VehicleStateMsg(pos=[float(i), 0, 15]))
            if i % 5 == 0:
                tx.publish("detections", m.DetectionBatchMsg(frame_id=i))
            time.sleep(0.01)
        time.sleep(0.5)
        rec.close()
        rec_session.close()
    header, records = read_recording(path)
    recorded = [(k, p) for _, k, p in records if "/health/" not in k]
    assert len(recorded) == 24
    # replay to a fresh subscriber and compare key + payload sequences exactly
    got = []
    sub_session = open_session(cfg.bus, mode="client")
    sub = sub_session.declare_subscriber(
        "sar/v0/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    pub_session = open_session(cfg.bus, mode="client")
    time.sleep(0.4)
    n = replay(pub_session, path, speed=4.0)
    assert wait_until(lambda: len([g for g in got if "/health/" not in g[0]]) >= 24, 5)
    sub.undeclare()
    sub_session.close()
    pub_session.close()
    assert n >= 24
    # per key, the same payloads in the same order; across keys the catalog's priorities
    # apply on the way (a state may overtake a detection batch), as they did when recorded
    replayed = [g for g in got if "/health/" not in g[0]]
    for key in {k for k, _ in recorded}:
        assert [p for k, p in replayed if k == key] == [p for k, p in recorded if k == key]
    assert len(replayed) == len(recorded)
    decoded = [m.decode_any(p) for k, p in recorded if k.endswith("/state")]
    assert [d.pos[0] for d in decoded] == [float(i) for i in range(20)]


def test_recording_tolerates_truncated_tail_and_rejects_garbage(tmp_path):
    good = tmp_path / "a.sarrec"
    import msgpack
    with good.open("wb") as f:
        f.write(msgpack.packb({"format": "sar-rec", "version": 1, "started_wall": 0, "keys": "x"}))
        for i in range(3):
            f.write(msgpack.packb([float(i), "sar/v0/state", b"p"], use_bin_type=True))
        f.write(msgpack.packb([9.0, "sar/v0/state", b"cut"], use_bin_type=True)[:-2])
    _, records = read_recording(good)
    assert len(list(records)) == 3
    bad = tmp_path / "b.sarrec"
    bad.write_bytes(b"hello world")
    with pytest.raises(ValueError, match="not a sar recording"):
        read_recording(bad)


def test_config_precedence_and_errors(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[run]\nspeed = 3.0\nseed = 5\n[bus]\nlease_ms = 2000\n")
    cfg = load_config(f, overrides=["run.seed=9"], env={"SAR_BUS__LEASE_MS": "1500"})
    assert (cfg.run.speed, cfg.run.seed, cfg.bus.lease_ms) == (3.0, 9, 1500)
    with pytest.raises(ValueError, match="speed"):
        load_config(overrides=["run.speed=-1"], env={})
    with pytest.raises(ValueError, match="nosuch"):
        load_config(overrides=["run.nosuch=1"], env={})
    with pytest.raises(ValueError, match="not found"):
        load_config(tmp_path / "missing.toml", env={})
    # the launcher's merged config reaches a child verbatim
    child = load_config(env={"SAR_CONFIG_JSON": cfg.model_dump_json()})
    assert child == cfg


def test_cli_status_and_echo_against_a_live_bus(cfg):
    env = _env(cfg)
    env.pop("SAR_CONFIG_JSON")
    connect = cfg.bus.connect[0]
    with Bus(cfg, "sim", "v0") as tx:
        echo = subprocess.Popen([sys.executable, "-m", "sar_app.cli", "echo", "sar/v0/state",
                                 "--count", "3", "--connect", connect, "--duration", "20"],
                                cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
        # publish until the echo has its 3 and exits: a fixed 2 s head start was not enough for
        # it to start and subscribe on a loaded machine (it missed the 5 sent and timed out)
        deadline = time.monotonic() + 30
        i = 0
        while echo.poll() is None and time.monotonic() < deadline:
            tx.publish("state", m.VehicleStateMsg(pos=[float(i), 0, 0]))
            i += 1
            time.sleep(0.05)
        out, _ = echo.communicate(timeout=30)
        lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
        assert len(lines) >= 3 and lines[0]["_type"] == "VehicleState"
        status = subprocess.run([sys.executable, "-m", "sar_app.cli", "status", "--json",
                                 "--connect", connect], cwd=REPO, env=env, capture_output=True,
                                text=True, timeout=30)
        rows = json.loads(status.stdout)
        assert any(r["service"] == "sim" and r["vehicle"] == "v0" for r in rows)


def test_detector_instances_per_vehicle_or_shared_pool(tmp_path):
    from sar_app.launcher import SERVICES
    cfg = load_config(overrides=["run.vehicles=5"], env={})
    spec = {s.name: s for s in SERVICES}
    lau = Launcher(cfg, log_dir=tmp_path)
    assert lau.instances(spec["detector"]) == [(f"v{i}", []) for i in range(5)]
    assert lau.instances(spec["coordinator"]) == [("fleet", [])]
    assert lau.instances(spec["executor"]) == [(f"v{i}", []) for i in range(5)]
    cfg.detector.pool_workers = 2
    lau = Launcher(cfg, log_dir=tmp_path)
    assert lau.instances(spec["detector"]) == [("pool0", ["--serve", "v0,v2,v4"]),
                                              ("pool1", ["--serve", "v1,v3"])]
    assert lau.instances(spec["controller"]) == [(f"v{i}", []) for i in range(5)]
    cfg.detector.pool_workers = 9          # more workers than vehicles: one each
    assert Launcher(cfg, log_dir=tmp_path).instances(spec["detector"]) == [
        (f"pool{i}", ["--serve", f"v{i}"]) for i in range(5)]


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs Linux /proc")
def test_process_cpu_seconds_tells_a_busy_child_from_a_sleeping_one():
    from sar_app.launcher import process_cpu_s
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert wait_until(lambda: (process_cpu_s(busy.pid) or 0.0) >= 0.5, 30)
        assert process_cpu_s(idle.pid) < 0.5
    finally:
        for p in (busy, idle):
            p.kill()
            p.wait()
    assert process_cpu_s(busy.pid) is None    # gone: nothing to read


def test_sar_up_roles_split_the_services_between_vehicle_and_ground_hosts(tmp_path):
    import argparse
    from sar_app.commands.stack import add_commands, up_launcher
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    add_commands(sub, sub.add_parser("bench").add_subparsers())

    def up(*argv):
        return up_launcher(parser.parse_args(["up", *argv, "--set",
                                              f'run.log_dir="{tmp_path}"']))
    wall = ["--set", 'run.clock="wall"', "--vehicles", "3"]
    cfg, lau = up("--role", "vehicle", "--vehicle", "v2", "--ground", "tcp/10.0.0.1:7447", *wall)
    names = {s.name for s in lau.services}
    assert names == {"sim", "mavlink_gateway", "controller", "detector", "executor", "downlink"}
    assert lau.vehicles == ["v2"] and lau.router_connect == ["tcp/10.0.0.1:7447"]
    assert all(lau.instances(s) == [("v2", [])] for s in lau.services)
    assert cfg.run.ground_link == "field"          # a radio link by default
    cfg, lau = up("--role", "ground", *wall)
    assert {s.name for s in lau.services} == {"coordinator", "ground_station"}
    assert lau.router_connect == [] and cfg.run.ground_link == "field"
    cfg, lau = up(*wall)                           # one machine: everything, full link
    assert {s.name for s in lau.services} >= {"executor", "coordinator", "ground_station"}
    assert cfg.run.ground_link == "full"
    for bad, why in ((["--role", "vehicle", *wall], "needs --vehicle"),
                     (["--role", "ground"], "wall clock"),
                     (["--vehicle", "v0", *wall], "for --role vehicle"),
                     (["--role", "vehicle", "--vehicle", "V0", "--ground", "tcp/x:1", *wall],
                      "bad vehicle id")):
        with pytest.raises(ValueError, match=why):
            up(*bad)
