"""Bench reference, metrics and `sar bench tracking` (short runs)."""
import json
import math

import numpy as np
import pytest

from sar_app.bench.tracking import run_tracking_bench
from services.controller.config import ControllerConfig
from services.controller.metrics import rdp, tracking_metrics
from services.controller.trajectories import (FigureEight, autopilot_trajectories,
                                               bench_trajectory)


def test_bench_trajectory_shape_and_smoothness():
    tr = bench_trajectory()
    s = tr.sample(0.002)
    np.testing.assert_allclose(s["pos"][0], [0, 0, 0], atol=1e-12)
    assert tr(10.0).pos[2] == pytest.approx(15.0)                      # climbed to 15 m
    np.testing.assert_allclose(s["pos"][-1], [30.0, 16.0, 15.0], atol=1e-9)
    # analytic derivatives agree with finite differences; acceleration continuous
    dt = 0.002
    np.testing.assert_allclose(np.diff(s["pos"], axis=0) / dt, (s["vel"][1:] + s["vel"][:-1]) / 2, atol=5e-3)
    np.testing.assert_allclose(np.diff(s["vel"], axis=0) / dt, (s["acc"][1:] + s["acc"][:-1]) / 2, atol=5e-3)
    assert np.max(np.abs(np.diff(s["acc"], axis=0))) < 0.01
    fig = np.array([tr.segment_at(t) == "figure8" for t in s["t"]])
    zf = s["pos"][fig, 2]
    assert zf.max() - zf.min() > 5.0                                    # altitude variation
    f8 = FigureEight()
    cruise = (s["t"] >= 12.0 + f8.ramp_s) & (s["t"] <= 12.0 + f8.ramp_s + f8.cruise_s)
    speed = np.linalg.norm(s["vel"][cruise], axis=1)
    assert 3.0 < speed.mean() < 4.5 and speed.max() < 5.5
    lawn = np.array([tr.segment_at(t) == "lawnmower" for t in s["t"]])
    np.testing.assert_allclose(s["pos"][lawn, 2], 15.0)
    with pytest.raises(ValueError):
        bench_trajectory(legs=0)
    with pytest.raises(ValueError, match="finite"):
        tr(math.nan)
    assert FigureEight().phase(FigureEight().duration)[0] == pytest.approx(2 * math.pi)


def test_metrics_on_known_signals():
    t = np.arange(0, 10, 0.01)
    ref = np.zeros((len(t), 3))
    pos = np.tile([0.1, -0.2, 0.0], (len(t), 1))
    u = np.zeros((len(t), 3))
    u[::2, 0] = 1.0                                    # square wave of amplitude 1 every step
    sat = np.zeros(len(t), bool)
    sat[:100] = True
    m = tracking_metrics(t, pos, ref, u, sat)
    np.testing.assert_allclose(m["rmse"], [0.1, 0.2, 0.0])
    np.testing.assert_allclose(m["ise"], [0.01 * 10, 0.04 * 10, 0.0])
    np.testing.assert_allclose(m["max_err"], [0.1, 0.2, 0.0])
    assert m["iadu"][0] == pytest.approx(len(t) - 1) and m["iadu"][1] == 0.0
    assert m["sat_frac"] == pytest.approx(0.1) and m["u_max"] == 1.0
    assert rdp([0.447, 0.307, 2.332], [0.136, 0.109, 0.970]) == pytest.approx([69.57, 64.50, 58.40], abs=0.02)
    with pytest.raises(ValueError, match="matching shapes"):
        tracking_metrics(t, pos[:-1], ref, u, sat)


def test_bench_json_shape_and_eq17_on_every_run():
    # the paper's printed gains (time_scale 1, which limit-cycles on the sim): eq. 17 must hold
    # on every run whatever the tracking does
    cfg = ControllerConfig()
    cfg.sfthosmc.time_scale = 1.0
    res = run_tracking_bench("outdoor", seeds=1, duration_s=40.0, cfg=cfg)
    for name in ("sfthosmc", "pid", "smc"):
        assert set(res["laws"][name]) == {"rmse", "ise", "max_err", "iadu", "sat_frac", "u_max",
                                          "u_bound", "sat_binding"}
    d = res["_detail"]["sfthosmc"]
    assert np.all(np.array(d["u_max_axis"]) <= np.array(d["u_bound_axis"]))


def test_bench_sfthosmc_smooth_against_sign_smc():
    # the default time_scale 2: the paper's gains slowed to fit PX4's default inner loop (with
    # the printed gains the loop limit-cycles on the simulator's PX4-like attitude loop)
    cfg = ControllerConfig()
    assert cfg.sfthosmc.time_scale == 2.0
    res = run_tracking_bench("outdoor", seeds=1, duration_s=40.0, cfg=cfg)
    assert set(res) >= {"scenario", "seeds", "laws", "rdp_rmse", "rdp_ise"}
    for name in ("sfthosmc", "pid", "smc"):
        m = res["laws"][name]
        assert set(m) == {"rmse", "ise", "max_err", "iadu", "sat_frac", "u_max", "u_bound",
                          "sat_binding"}
        assert len(m["rmse"]) == 3 and all(np.isfinite(m["rmse"]))
    d = res["_detail"]["sfthosmc"]
    # eq. 17 per axis, worst over the seeds
    assert np.all(np.array(d["u_max_axis"]) <= np.array(d["u_bound_axis"]))
    assert res["laws"]["pid"]["u_bound"] is None
    # how often each saturation level binds: reported for SFTHOSMC (fractions per axis)
    b = res["laws"]["sfthosmc"]["sat_binding"]
    assert set(b) == {"e1", "e2", "s", "limiter"} and res["laws"]["pid"]["sat_binding"] is None
    assert all(len(v) == 3 and all(0.0 <= f <= 1.0 for f in v) for v in b.values())
    assert max(max(v) for v in b.values()) > 0.0     # the climb saturates something
    # the sign law chatters: its command's total variation dwarfs SFTHOSMC's
    assert np.all(np.array(res["laws"]["smc"]["iadu"]) > 2 * np.array(res["laws"]["sfthosmc"]["iadu"]))
    json.dumps({k: v for k, v in res.items() if k != "_detail"})


def test_bench_rejects_bad_arguments():
    with pytest.raises(ValueError, match="scenario"):
        run_tracking_bench("storm", seeds=1)
    with pytest.raises(ValueError, match="seeds"):
        run_tracking_bench("nominal", seeds=0)
    with pytest.raises(ValueError, match="airframe"):
        run_tracking_bench("nominal", seeds=1, airframe="x500")


def test_cli_tracking_json(capsys):
    from sar_app.cli import main
    assert main(["bench", "tracking", "--scenario", "nominal", "--seeds", "0"]) == 2
    assert "seeds" in capsys.readouterr().err


@pytest.mark.parametrize("name, speed", [("circle", 3.0), ("lawnmower", 5.0), ("figure8", None),
                                         ("paper", None)])
def test_autopilot_trajectories_are_smooth_with_a_scored_part(name, speed):
    """What `sar bench tracking --autopilot` flies: velocity and acceleration are the derivatives
    of position, the motion starts and ends at rest, and the scored part is flown at the named
    constant speed (the figure-8 at a constant phase rate, 2.9-6.2 m/s)."""
    traj, scored = autopilot_trajectories()[name]
    s = traj.sample(0.005)
    dt = 0.005
    assert np.allclose(np.gradient(s["pos"], dt, axis=0)[2:-2], s["vel"][2:-2], atol=2e-3)
    assert np.allclose(np.gradient(s["vel"], dt, axis=0)[2:-2], s["acc"][2:-2], atol=5e-2)
    assert np.linalg.norm(s["vel"][0]) < 1e-9 and np.linalg.norm(s["vel"][-1]) < 1e-6
    keep = np.array([traj.segment_at(t) in scored for t in s["t"]])
    assert keep.sum() > 0.3 * len(keep)
    v = np.linalg.norm(s["vel"][keep], axis=1)
    if speed is not None:
        assert np.allclose(v, speed, atol=1e-6)
    assert np.all(np.isclose(s["pos"][:, 2], 15.0, atol=3.01))


def test_segment_rmse_scores_only_the_named_segments():
    from services.controller.metrics import segment_rmse
    traj, scored = autopilot_trajectories()["circle"]
    t = np.arange(0.0, traj.duration, 0.02)
    ref = np.array([traj(x).pos for x in t])
    pos = ref.copy()
    ramp = np.array([traj.segment_at(x) not in scored for x in t])
    pos[ramp, 0] += 5.0                       # errors in the ramps are not scored
    pos[~ramp, 1] += 0.3
    r = segment_rmse(t, ref, pos, traj, scored)
    assert r["rmse_xyz"] == [0.0, 0.3, 0.0] and r["rmse_3d"] == 0.3
    assert r["samples"] == int((~ramp).sum())
    with pytest.raises(ValueError, match="no samples"):
        segment_rmse(t, ref, pos, traj, ("nothing",))


def test_trajectory_bench_on_the_sim_and_its_fidelity_ratios():
    from sar_app.bench.tracking import fidelity, run_trajectory_bench
    res = run_trajectory_bench(["circle"], ("sfthosmc", "pid"))
    c = res["trajectories"]["circle"]
    assert c["sfthosmc"]["samples"] > 500 and c["sfthosmc"]["rate_hz"] == pytest.approx(50, abs=1)
    # nominal profile: perfect sensors, the estimate is the truth
    assert c["pid"]["rmse_3d"] == c["pid"]["truth"]["rmse_3d"]
    assert c["sfthosmc"]["rmse_3d"] < c["pid"]["rmse_3d"]
    sitl = {"trajectories": {"circle": {"px4": {"rmse_3d": 2 * c["pid"]["rmse_3d"]},
                                        "pid": {"rmse_3d": c["pid"]["rmse_3d"]},
                                        "sfthosmc": {"error": "did not reach the start point"}}}}
    f = fidelity(sitl, res)["circle"]
    assert f == {"pid_vs_px4": 0.5, "pid": 1.0}
    with pytest.raises(ValueError, match="unknown trajectory"):
        run_trajectory_bench(["spiral"])
