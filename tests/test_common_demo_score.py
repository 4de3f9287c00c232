"""The mission report's scoring: persons found = verified reports matched one-to-one within
3 m; a verified report near no person is a false alarm; a candidate the inspection never
verified is listed apart, neither found nor a false alarm; a second report of a found person
is a duplicate."""
import pytest

from services.common import messages as m
from sar_app.demo_monitor import MissionObservations
from sar_app.demo_scoring import score


def _p(pid, x, y, score_, verified, first_seen=10.0):
    return m.ConfirmedPersonMsg(person_id=pid, world_pos=[x, y, 0.0], score=score_,
                                verified=verified, first_seen=first_seen)


def test_score_counts_verified_reports_only():
    rec = MissionObservations()
    rec.world = m.WorldTruthMsg(persons=[[10.0, 10.0, 0.0, 0.0], [50.0, 50.0, 0.0, 0.0],
                                         [90.0, 90.0, 0.0, 0.0]])
    rec.search_started = {"v0": 5.0}
    rec.persons = {
        "v0/a": _p("a", 10.5, 10.0, 0.95, True, 25.0),      # found, 0.5 m
        "v0/a2": _p("a2", 11.0, 10.5, 0.9, True),           # duplicate of a: not a false alarm
        "v0/b": _p("b", 50.0, 51.0, 0.8, False),            # candidate near a person: not found
        "v0/r": _p("r", 130.0, 20.0, 0.78, False),          # rocks, not verified: not an FA
        "v0/f": _p("f", 130.0, 60.0, 0.9, True),            # verified far from anyone: FA
    }
    s = score(rec)
    assert s["found"] == 1 and s["false_alarms"] == 1 and s["confirmed_reports"] == 3
    assert [p["found"] for p in s["per_person"]] == [True, False, False]
    assert s["per_person"][0]["error_m"] == 0.5 and s["per_person"][0]["time_to_find_s"] == 20.0
    cands = s["unverified_candidates"]
    assert [(c["reported_xy"], c["near_a_person"]) for c in cands] == [
        ([50.0, 51.0], True), ([130.0, 20.0], False)]


def test_mission_bench_says_what_differs_between_two_runs_of_a_seed():
    from sar_app.bench.mission import differences

    def run(found=(True, True), xy=((1.0, 2.0), (5.0, 6.0)), cov=100.0, state="DONE", fa=0):
        return {"per_person": [{"found": f, "reported_xy": list(p) if f else None}
                               for f, p in zip(found, xy)],
                "coverage_pct": cov, "states": {"v0": state}, "false_alarms": fa}

    a = run()
    assert differences(a, run()) == []
    assert differences(a, run(xy=((1.04, 2.0), (5.0, 5.97)))) == []        # within 0.05 m
    assert differences(a, run(xy=((1.0, 2.0), (5.0, 6.2)))) == \
        ["person 1 reported at [5.0, 6.0] vs [5.0, 6.2]"]
    assert differences(a, run(found=(True, False))) == ["person 1 found True vs False"]
    d = differences(a, run(cov=97.5, state="RTL", fa=1))
    assert len(d) == 3 and "coverage" in d[0] and "states" in d[1] and "false alarms" in d[2]
    # another fleet size: only the persons found count
    assert differences(a, run(xy=((3.0, 2.0), (5.0, 6.0)), cov=99.0, state="RTL"),
                       same_fleet=False) == []
    assert differences(a, run(found=(False, True)), same_fleet=False) == \
        ["person 0 found True vs False"]


def test_mission_bench_compares_every_ceiling_with_the_first_on_each_seed():
    from sar_app.bench.mission import across_ceilings

    def run(found):
        return {"per_person": [{"found": found, "reported_xy": [1.0, 2.0] if found else None}],
                "coverage_pct": 100.0, "states": {"v0": "DONE"}, "false_alarms": 0}

    runs = {(1, 1.0, 3): run(True), (1, 2.5, 3): run(False), (1, 0.0, 3): run(True),
            (1, 1.0, 4): run(True), (1, 2.5, 4): run(True), (1, 0.0, 4): run(True)}
    got = across_ceilings(runs, 1, [3, 4], [1.0, 2.5, 0.0])
    # the x2.5 difference on seed 3 is kept beside the x0 "same" of the same seed
    assert got == {"seed 3, x2.5 vs x1": ["person 0 found True vs False"],
                   "seed 3, x0 vs x1": "same", "seed 4, x2.5 vs x1": "same",
                   "seed 4, x0 vs x1": "same"}


def test_mission_bench_compares_cameras_over_the_same_seeds():
    from sar_app.bench.mission import across_cameras, camera_sets

    def run(found, frames, cpu):
        return {"per_person": [{"found": f, "reported_xy": [1.0, 2.0] if f else None}
                               for f in found],
                "found": sum(found), "persons": len(found), "coverage_pct": 100.0,
                "states": {"v0": "DONE"}, "false_alarms": 0,
                "detector": {"v0": {"frames_processed": frames, "cpu_s": cpu}}}

    runs = {("commanded", 1): run((True, True), 300, 60.0),
            ("commanded", 2): run((True, False), 200, 40.0),
            ("10", 1): run((True, True), 2400, 480.0),
            ("10", 2): run((False, True), 1800, 330.0)}
    got = across_cameras(runs, [1, 2], ["commanded", "10"])
    assert got["commanded"]["p_find"] == 0.75 and got["10"]["p_find"] == 0.75
    assert "persons_found_vs_first" not in got["commanded"]
    # the same P(find) can hide different persons: seed by seed says which
    assert got["10"]["persons_found_vs_first"] == {
        "seed 1": "same", "seed 2": ["person 0 found True vs False",
                                     "person 1 found False vs True"]}
    assert got["10"]["frames_per_mission"] == 2100 and got["commanded"]["frames_per_mission"] == 250
    assert got["10"]["frames_ratio_to_first"] == 8.4
    assert got["10"]["detector_cpu_ratio_to_first"] == 8.1
    assert camera_sets("commanded") == ['sim.camera.trigger="commanded"']
    assert camera_sets("10") == ['sim.camera.trigger="interval"', "sim.camera.rate_hz=10"]
    for bad in ("fast", "0", "500"):
        with pytest.raises(ValueError, match="--cameras"):
            camera_sets(bad)
