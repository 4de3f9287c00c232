"""The mission report's scoring: persons found = verified reports matched one-to-one within
3 m; a verified report near no person is a false alarm; a candidate the inspection never
verified is listed apart, neither found nor a false alarm; a second report of a found person
is a duplicate."""
from services.common import messages as m
from sar_app.demo import MissionRecord, score


def _p(pid, x, y, score_, verified, first_seen=10.0):
    return m.ConfirmedPersonMsg(person_id=pid, world_pos=[x, y, 0.0], score=score_,
                                verified=verified, first_seen=first_seen)


def test_score_counts_verified_reports_only():
    rec = MissionRecord()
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
