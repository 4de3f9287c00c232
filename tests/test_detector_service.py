"""The detector service as a real process on a real Zenoh router: rendered camera frames in,
detections + a confirmed person out; a corrupt JPEG and a frame without pose are dropped and
counted in its health; missing weights end it with the set-up command and a non-zero code."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import REPO, wait_until
from services.common import topics as tp
from services.common.bus import Bus
from services.common.messages import ServiceHealthMsg
from services.detector.synth import LabelledFrame, camera_message
from services.shared.camera import CameraRenderer, level_pose
from services.shared.camera_config import CameraConfig, WorldConfig
from services.shared.world import generate_world

import cv2

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def _start(cfg, *args, vehicle="v0"):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env["SAR_CONFIG_JSON"] = cfg.model_dump_json()
    return subprocess.Popen([sys.executable, "-m", "sar_app.service", "services.detector.service", "--vehicle",
                             vehicle, *args],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _frames(n=5):
    world = generate_world(WorldConfig(seed=8, terrain="meadow", origin_m=(-20, -20),
                                       size_m=(60, 60), scatter_area_m=(0, 0, 20, 20),
                                       n_persons=0, n_distractors=5, trees_per_ha=0))
    world.add_person(10.0, 10.0, "lying", 0.4, oid=7)
    world.add_person(13.0, 8.0, "sitting", 2.0, oid=8)
    r = CameraRenderer(CameraConfig(), world, seed=9)
    out = []
    for i in range(n):
        pos, q = level_pose(9.0 + 1.0 * i, 9.5, 15.0, yaw=0.2)
        fr = r.render(pos, q)
        out.append(LabelledFrame(cv2.cvtColor(fr.image, cv2.COLOR_BGR2RGB), 15.0, fr.pose.k, fr,
                                 np.zeros((0, 4)), np.zeros((0, 4)), 0.0))
    return out


def test_service_detects_confirms_and_counts_bad_frames(cfg):
    cfg = cfg.model_copy(deep=True)
    cfg.detector.home_lat, cfg.detector.home_lon = 47.4, 8.5
    frames = _frames()
    proc = _start(cfg)
    try:
        with Bus(cfg, "test", "v0", liveliness=False, health=False) as bus:
            batches, persons, health = [], [], []
            bus.subscribe_topic("detections", lambda k, m: batches.append(m), "v0")
            bus.subscribe_topic("persons", lambda k, m: persons.append(m), "v0")
            bus.subscribe(tp.health_key("v0", "detector"), ServiceHealthMsg,
                          lambda k, m: health.append(m))
            # ready = its loop runs (the info appears once the frame queue is subscribed)
            assert wait_until(lambda: health and "frames_processed" in health[-1].info, 30), \
                "detector never reported ready"
            pub = bus.publisher("camera/frame")
            corrupt = camera_message(frames[0], 100, 0.05)
            corrupt.jpeg = corrupt.jpeg[:200] + b"\x00" * 50
            nopose = camera_message(frames[0], 101, 0.06)
            nopose.cam_q = [0.0, 0.0, 0.0, 0.0]
            for m in (corrupt, nopose):
                pub.put(m, stamp=m.stamp)
                time.sleep(0.3)
            for i, lf in enumerate(frames):
                m = camera_message(lf, i, 0.1 * (i + 1))
                pub.put(m, stamp=m.stamp)
                # one at a time: the service keeps only the newest frames when it is behind
                assert wait_until(lambda: any(b.frame_id == i for b in batches), 20), \
                    f"no detections for frame {i}"
            assert wait_until(lambda: persons, 10), "no confirmed person"
            assert all(b.detections is not None for b in batches)
            assert sum(len(b.detections) for b in batches) >= 3
            d = next(d for b in batches for d in b.detections)
            assert d.crop_jpeg[:2] == b"\xff\xd8" and d.world_pos[2] == 0.0
            p = persons[0]
            assert min(np.hypot(p.world_pos[0] - x, p.world_pos[1] - y)
                       for x, y in ((10, 10), (13, 8))) < 1.5
            assert abs(p.lat - 47.4) < 0.01 and p.n_frames >= 2
            # a late joiner (a ground station restarted from empty) gets it from the
            # publisher's cache: nothing is sent again for it
            late: list = []
            with Bus(cfg, "late", "v0", liveliness=False, health=False) as b2:
                b2.subscribe_topic("persons", lambda k, m: late.append(m), "v0")
                assert wait_until(lambda: any(q.person_id == p.person_id for q in late), 10)

            def counted():
                info = health[-1].info if health else {}
                rej = info.get("frames_rejected", {})
                return (rej.get("corrupt_jpeg") == 1 and rej.get("missing_pose") == 1
                        and info.get("frames_processed") == len(frames))
            assert wait_until(counted, 5), health[-1].info
            assert proc.poll() is None, "the detector died"
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out[-2000:]


def test_service_without_weights_exits_with_setup_command(cfg, tmp_path):
    cfg = cfg.model_copy(deep=True)
    cfg.detector.weights = "pretrained"
    cfg.detector.cache_dir = str(tmp_path / "empty-cache")
    proc = _start(cfg)
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 4, out[-2000:]
    assert "sar detector fetch-weights" in out


def test_pool_worker_serves_each_vehicle_apart(cfg):
    """A shared-pool worker (`pool0 --serve v1,v2`): frames of both vehicles come back as each
    vehicle's detections and persons, with its own confirmation (no cross-vehicle tracks), and
    its health reports each vehicle; a vehicle it does not serve is left alone."""
    frames = _frames(4)
    proc = _start(cfg, "--serve", "v1,v2", vehicle="pool0")
    try:
        with Bus(cfg, "test", "v0", liveliness=False, health=False) as bus:
            batches = {v: [] for v in ("v0", "v1", "v2")}
            persons = {v: [] for v in ("v0", "v1", "v2")}
            health = []
            bus.subscribe_topic("detections", lambda k, m: batches[k.split("/")[1]].append(m))
            bus.subscribe_topic("persons", lambda k, m: persons[k.split("/")[1]].append(m))
            bus.subscribe(tp.health_key("pool0", "detector"), ServiceHealthMsg,
                          lambda k, m: health.append(m))
            assert wait_until(lambda: health and "vehicles" in health[-1].info, 30), \
                "pool worker never reported ready"
            pubs = {v: bus.publisher("camera/frame", v) for v in ("v0", "v1", "v2")}
            # v1 sees the persons; v2 sees the same ground only in its first frame
            for i, lf in enumerate(frames):
                for v in ("v1", "v2", "v0"):
                    if v == "v2" and i > 0:
                        continue
                    m = camera_message(lf, i, 0.1 * (i + 1))
                    pubs[v].put(m, stamp=m.stamp)
                assert wait_until(lambda: any(b.frame_id == i for b in batches["v1"]), 20), \
                    f"no v1 detections for frame {i}"
            assert wait_until(lambda: persons["v1"], 10), "no confirmed person for v1"
            assert len(batches["v2"]) == 1 and not persons["v2"]   # one frame: not confirmed
            assert not batches["v0"] and not persons["v0"]         # not served by this worker

            def counted():
                info = health[-1].info.get("vehicles", {})
                return (set(info) == {"v1", "v2"} and info["v1"]["frames_processed"] == 4
                        and info["v2"]["frames_processed"] == 1)
            assert wait_until(counted, 5), health[-1].info
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out[-2000:]


def test_bench_detector_pool_refuses_bad_modes_before_it_starts(tmp_path, capsys):
    from sar_app.cli import main
    assert main(["bench", "detector-pool", "--modes", "0,99", "--record-dir", str(tmp_path)]) == 2
    assert "--modes must be comma-separated worker counts" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


# slow (make test-all): the pool bench end to end (~20 s); test_pool_worker_serves_each_vehicle_apart
# keeps the pool itself in make test
@pytest.mark.slow
def test_bench_detector_pool_record(tmp_path, capsys):
    """The pool-vs-per-vehicle bench end to end, tiny: both modes, real processes."""
    from sar_app.bench.detector_pool import format_detector_pool
    from support.bench_record import bench_record
    rec = bench_record(capsys, tmp_path, "detector-pool", "--fleet-size", "2", "--modes", "0,1",
                       "--window", "3", "--camera-hz", "2", "--warmup", "60")
    assert rec["args"]["modes"] == "0,1" and rec["args"]["fleet_size"] == 2
    out = rec["figures"]
    assert set(out) == {"detector_pool", "machine"}
    assert out["machine"]["vehicles"] == 2 and out["machine"]["window_s"] == 3.0
    assert set(out["detector_pool"]) == {"per_vehicle", "pool1"}
    assert rec["headline"]["detection in a fleet, one shared worker, frames/s in all"] == \
        out["detector_pool"]["pool1"]["fps_total"]
    assert len(format_detector_pool(out).splitlines()) == 3
    pv, pool = out["detector_pool"]["per_vehicle"], out["detector_pool"]["pool1"]
    assert pv["processes"] == 2 and pool["processes"] == 1
    for r in (pv, pool):
        assert r["fps_per_vehicle"]["min"] > 0 and r["rss_mb"] > 50 and r["restarts"] == 0
        assert r["latency_ms"]["median"] > 0


def test_service_runs_an_ensemble_and_refuses_a_changed_member(cfg, tmp_path):
    import re
    import shutil
    from services.detector.ensemble import write_ensemble
    shipped = REPO / "services" / "detector" / "weights" / "ssdlite_sar_finetuned.pt"
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    shutil.copy(shipped, a)
    shutil.copy(shipped, b)
    ens = write_ensemble(tmp_path / "e.ensemble.json", [a, b])
    cfg = cfg.model_copy(deep=True)
    cfg.detector.weights = str(ens)
    lf = _frames(1)[0]
    proc = _start(cfg)
    try:
        with Bus(cfg, "test", "v0", liveliness=False, health=False) as bus:
            batches, health = [], []
            bus.subscribe_topic("detections", lambda k, m: batches.append(m), "v0")
            bus.subscribe(tp.health_key("v0", "detector"), ServiceHealthMsg,
                          lambda k, m: health.append(m))
            assert wait_until(lambda: health and "frames_processed" in health[-1].info, 60), \
                "detector never reported ready"
            m = camera_message(lf, 0, 0.1)
            bus.publisher("camera/frame").put(m, stamp=m.stamp)
            assert wait_until(lambda: batches, 30), "no detections from the ensemble"
            assert len(batches[0].detections) >= 1     # the two persons under the camera
            assert proc.poll() is None, "the detector died"
    finally:
        proc.terminate()
        out = proc.communicate(timeout=10)[0]
    assert proc.returncode == 0, out[-2000:]
    assert re.search(rf"weights {re.escape(str(ens))}: [^;]+, [^;]+; tiles", out), out[-2000:]
    # a member changed since the file was written: the service says so and ends, code 4
    b.write_bytes(b.read_bytes() + b"x")
    proc = _start(cfg)
    out = proc.communicate(timeout=60)[0]
    assert proc.returncode == 4, out[-2000:]
    assert "member 1" in out and "has sha256" in out
