"""The demo's scoring of a flown mission against the sim's ground truth: persons matched one to
one within MATCH_RADIUS_M, false alarms, time to find, tracking RMSE, and the run's summary."""
from __future__ import annotations

import math

import numpy as np

from sar_app.demo_monitor import MissionObservations

MATCH_RADIUS_M = 3.0


def match_persons(truth: list, reported: list, radius_m: float = MATCH_RADIUS_M
                  ) -> tuple[list[tuple[int, int, float]], list[int]]:
    """Reported positions matched to true ones (x, y), greedy nearest, one to one, within
    radius_m: the matches (truth index, report index, distance) and the reports that are false
    alarms (near no person at all; a second report of a found person is a duplicate, not a
    false alarm)."""
    pairs = sorted((math.dist(t[:2], f[:2]), i, j) for i, t in enumerate(truth)
                   for j, f in enumerate(reported))
    used_t, used_f, matches = set(), set(), []
    for d, i, j in pairs:
        if d <= radius_m and i not in used_t and j not in used_f:
            used_t.add(i)
            used_f.add(j)
            matches.append((i, j, d))
    false_alarms = [j for j, f in enumerate(reported) if j not in used_f and
                    all(math.dist(t[:2], f[:2]) > radius_m for t in truth)]
    return matches, false_alarms


def score(rec: MissionObservations, radius_m: float = MATCH_RADIUS_M) -> dict:
    """Match confirmed persons to ground truth (greedy nearest, one-to-one, within radius)."""
    truth = [tuple(p[:2]) for p in (rec.world.persons if rec.world else [])]
    # what the stack reports as found: verified persons (a candidate the inspection did not
    # verify is listed apart, neither found nor a false alarm)
    found = [p for p in rec.persons.values() if p.verified]
    candidates = [p for p in rec.persons.values() if not p.verified]
    matches, false_alarms = match_persons(truth, [f.world_pos for f in found], radius_m)
    t0 = min(rec.search_started.values()) if rec.search_started else 0.0
    per_person = []
    for i, t in enumerate(truth):
        match = next(((j, d) for ii, j, d in matches if ii == i), None)
        per_person.append({
            "truth_xy": [round(t[0], 2), round(t[1], 2)],
            "found": match is not None,
            "error_m": round(match[1], 2) if match else None,
            "time_to_find_s": round(found[match[0]].first_seen - t0, 1) if match else None,
            "reported_xy": [round(x, 2) for x in found[match[0]].world_pos[:2]] if match else None,
            # what the detector saw of this person frame by frame (found or not: says whether
            # a miss was the detector's or the confirmation's)
            "detections_within_radius": sum(1 for d in rec.detection_points
                                            if math.dist(t, d[1:3]) <= radius_m),
        })
    return {"persons": len(truth), "found": len(matches), "per_person": per_person,
            "false_alarms": len(false_alarms), "confirmed_reports": len(found),
            "unverified_candidates": [
                {"reported_xy": [round(x, 2) for x in c.world_pos[:2]],
                 "best_score": round(c.score, 2),
                 "near_a_person": any(math.dist(t, c.world_pos[:2]) <= radius_m for t in truth)}
                for c in candidates],
            "geo_err_m": [round(d, 2) for _, _, d in matches]}


def tracking_rmse(rec: MissionObservations) -> list[float] | None:
    """Per-axis RMSE of the true position against the reference while tracking (all vehicles)."""
    errs = []
    for v, tr in rec.truth.items():
        ref = [r for r in rec.reference.get(v, []) if r[4] == "track"]
        if len(ref) < 2 or not tr:
            continue
        rt = np.array([r[0] for r in ref])
        rp = np.array([r[1:4] for r in ref], dtype=float)
        for t, x, y, z in tr:
            k = np.searchsorted(rt, t)
            if 0 < k < len(rt) and rt[k] - rt[k - 1] < 0.5:  # inside a tracking stretch
                a = (t - rt[k - 1]) / max(rt[k] - rt[k - 1], 1e-9)
                errs.append(np.array([x, y, z]) - (rp[k - 1] + a * (rp[k] - rp[k - 1])))
    if not errs:
        return None
    e = np.array(errs)
    return [round(float(x), 3) for x in np.sqrt((e ** 2).mean(axis=0))]


def mission_summary(rec: MissionObservations, cfg, timed_out: bool, wall_s: float, logs: str,
                    cpu_s: dict) -> dict:
    """The demo's summary of a flown mission: the score against the ground truth, the run
    (vehicles, seed, speed, wall time, CPU), coverage, mission time, the detector's and the
    lockstep's figures, tracking RMSE, and success (every person found, not timed out)."""
    summary = score(rec)
    final = list(rec.status.values())
    summary.update({
        "vehicles": cfg.run.vehicles, "seed": cfg.run.seed, "speed": cfg.run.speed,
        "timed_out": timed_out,
        "states": {v: s.state for v, s in rec.status.items()},
        # the fleet's (the coordinator adds every vehicle's imaged cells up)
        "coverage_pct": round(100 * (rec.fleet.coverage if rec.fleet and rec.fleet.mission_id
                                     else max((s.coverage for s in final), default=0.0)), 1),
        # from the first SEARCH to the last vehicle DONE (else the last status heard)
        "mission_time_s": round(max(rec.done_at.values(), default=max(
            (s.stamp for s in final), default=0.0))
                                - min(rec.search_started.values(), default=0.0), 1),
        "wall_s": wall_s,
        "detector": {v: {k: i.get(k) for k in ("frames_processed", "frames_dropped_queue",
                                                  "frames_rejected", "last_frame_ms", "fps",
                                                  "cpu_s")}
                     for v, i in rec.detector_info.items()},
        "lockstep": {v: {k: i.get(k) for k in ("clock", "lockstep_waited_s", "lockstep_stalls",
                                                 "frames_triggered", "late_ticks", "rtf")}
                     for v, i in rec.sim_info.items()},
        "rmse_m": tracking_rmse(rec), "detections": rec.n_detections,
        # the gateway stops streaming when the controller's setpoints stop: it must not happen
        "controller_silent_events": sum(1 for e in rec.events
                                        if e.text.startswith("controller silent")),
        "logs": logs,
        "cpu_s": cpu_s,
    })
    summary["success"] = (not timed_out and summary["persons"] > 0
                          and summary["found"] == summary["persons"])
    return summary
