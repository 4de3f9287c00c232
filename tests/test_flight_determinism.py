"""Lockstep determinism: the same seed flies the same mission whatever else the machine does.

A short full mission (the demo's whole stack as processes, 30 x 24 m, one hidden person) is flown
twice with the same seed: once alone and once beside a busy-loop process taking a core, with its
mission posted 3 s (wall) later. Sim time is the lockstep clock, so neither may change the
flight, only slow it down: the person found, where it was reported, the coverage, the lanes,
the frames, every frame detection and the true tracks must be the same.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port, free_udp_port
from sar_app.bench.cpu_hog import cpu_hog
from sar_app.demo import demo_config, run_mission

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

AREA_M = (30.0, 24.0)


def _mission(tmp: Path, name: str, post_delay_s: float = 0.0) -> tuple[dict, dict, list]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    sets = [f'bus.connect=["{ep}"]', f'bus.router_listen=["{ep}"]',
            f"ground_station.port={free_port()}",
            f'ground_station.db_path="{tmp / name / "gs.sqlite3"}"',
            f'run.log_dir="{tmp / name / "logs"}"', "sim.world.n_persons=1",
            "sim.world.n_distractors=4"]
    sets += [f"mavlink_gateway.{k}={free_udp_port()}"
             for k in ("gateway_port", "autopilot_port", "gcs_port", "gcs_bind_port")]
    args = argparse.Namespace(config=None, set=sets, vehicles=1, speed=4.0, seed=1,
                              realtime=False, area=f"{AREA_M[0]:g},{AREA_M[1]:g}")
    cfg = demo_config(args)
    out = tmp / name / "report"
    s = run_mission(cfg, out, timeout_s=600.0, quiet=True, say=lambda *_: None, area_m=AREA_M,
                    post_delay_s=post_delay_s)
    track = json.loads((out / "track.json").read_text())["v0"]
    detections = json.loads((out / "detections.json").read_text())
    return s, {round(r[0], 2): r[1:] for r in track}, detections


# slow (make test-all): ~2 minutes
@pytest.mark.slow
def test_same_seed_same_mission_alone_and_beside_a_busy_loop(tmp_path):
    quiet, quiet_track, quiet_dets = _mission(tmp_path, "quiet")
    with cpu_hog(1):
        loaded, loaded_track, loaded_dets = _mission(tmp_path, "hog", post_delay_s=3.0)
    for s in (quiet, loaded):
        assert s["success"] and not s["timed_out"], s
        assert all(d["frames_dropped_queue"] == 0 for d in s["detector"].values()), s["detector"]
        assert s["lockstep"]["v0"]["lockstep_stalls"] == 0, s["lockstep"]
        assert s["controller_silent_events"] == 0
    assert loaded["found"] == quiet["found"] == quiet["persons"]
    for a, b in zip(quiet["per_person"], loaded["per_person"]):
        assert a["found"] == b["found"]
        assert a["reported_xy"] == b["reported_xy"], (a, b)
    assert loaded["coverage_pct"] == quiet["coverage_pct"]
    assert loaded["states"] == quiet["states"]
    assert loaded["false_alarms"] == quiet["false_alarms"]
    assert loaded["lockstep"]["v0"]["frames_triggered"] == quiet["lockstep"]["v0"]["frames_triggered"]
    assert loaded_dets == quiet_dets            # every frame detection: stamp, ground point, score
    # the true track at the sim times both reports kept (the monitor samples what it hears)
    common = sorted(set(quiet_track) & set(loaded_track))
    assert len(common) > 0.8 * min(len(quiet_track), len(loaded_track)), len(common)
    a = np.array([quiet_track[t] for t in common])
    b = np.array([loaded_track[t] for t in common])
    assert np.abs(a - b).max() < 1e-6, float(np.abs(a - b).max())
