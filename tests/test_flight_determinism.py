"""Lockstep determinism: the same seed flies the same mission whatever else the machine does.

A short full mission (the demo's whole stack as processes, 30 x 24 m, one hidden person) is flown
twice with the same seed: once alone and once beside a busy-loop process taking a core. Sim time
is the lockstep clock, so the busy loop may only slow the run down: the person found, where it
was reported (to 0.05 m), the coverage, the lanes and the frames must match, and the true tracks
agree to 0.05 m where both runs took the same path. Not bit for bit: a planner command (the
camera trigger) is carried out at the sim tick it reaches the sim, which may be one tick apart
between runs (README "Known gaps").
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import free_port, free_udp_port
from sar_app.bench.cpu_hog import cpu_hog
from sar_app.demo import demo_config, run_mission

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

AREA_M = (30.0, 24.0)


def _mission(tmp: Path, name: str) -> tuple[dict, dict]:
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
    s = run_mission(cfg, out, timeout_s=600.0, quiet=True, say=lambda *_: None, area_m=AREA_M)
    track = json.loads((out / "track.json").read_text())["v0"]
    events = json.loads((out / "events.json").read_text())
    s["inspect_at"] = min((e[0] for e in events if "-> INSPECT" in e[3]), default=math.inf)
    return s, {round(r[0], 2): r[1:] for r in track}


# slow (make test-all): ~2 minutes, and not yet reliable in a fresh clone beside a busy loop:
# one run had the controller held 2 s wall at arming (a lockstep stall: the hog run then flew
# 2 s of sim later), another confirmed the person 0.2 s later (README "Known gaps")
@pytest.mark.slow
def test_same_seed_same_mission_alone_and_beside_a_busy_loop(tmp_path):
    quiet, quiet_track = _mission(tmp_path, "quiet")
    with cpu_hog(1):
        loaded, loaded_track = _mission(tmp_path, "hog")
    for s in (quiet, loaded):
        assert s["success"] and not s["timed_out"], s
        assert all(d["frames_dropped_queue"] == 0 for d in s["detector"].values()), s["detector"]
        assert s["lockstep"]["v0"]["lockstep_stalls"] == 0, s["lockstep"]
        assert s["controller_silent_events"] == 0
    assert loaded["found"] == quiet["found"] == quiet["persons"]
    for a, b in zip(quiet["per_person"], loaded["per_person"]):
        assert a["found"] == b["found"]
        assert np.allclose(a["reported_xy"], b["reported_xy"], atol=0.05), (a, b)
    assert loaded["coverage_pct"] == quiet["coverage_pct"]
    assert loaded["states"] == quiet["states"]
    assert loaded["false_alarms"] == quiet["false_alarms"]
    fq = quiet["lockstep"]["v0"]["frames_triggered"]
    assert abs(loaded["lockstep"]["v0"]["frames_triggered"] - fq) <= 2, (loaded["lockstep"], fq)
    # the true track at the sim times both reports kept (the monitor samples what it hears),
    # up to the inspection (whose start may differ by a frame, see the module's docstring)
    t_inspect = min(quiet["inspect_at"], loaded["inspect_at"])
    common = sorted(set(quiet_track) & set(loaded_track))
    assert len(common) > 0.8 * min(len(quiet_track), len(loaded_track)), len(common)
    before = [t for t in common if t < t_inspect]
    a = np.array([quiet_track[t] for t in before])
    b = np.array([loaded_track[t] for t in before])
    assert len(before) > 100 and np.abs(a - b).max() < 0.05, float(np.abs(a - b).max())
