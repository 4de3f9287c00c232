"""The ground station's store, persons: one entry per person however many times (and by whom)
it is reported. A restarted detector re-confirms a person under a new id, and the neighbour
vehicle may confirm it from the next lane: within the merge radius both are one person."""
from __future__ import annotations

from services.common.messages import ConfirmedPersonMsg
from ground_station.store import Store


def _p(pid, x, y, n=3, score=0.8, crop=b"", verified=False):
    return ConfirmedPersonMsg(person_id=pid, world_pos=[x, y, 0.0], n_detections=n, n_frames=2,
                              score=score, crop_jpeg=crop, first_seen=1.0, verified=verified)


def test_persons_merge_by_position_and_keep_the_best_report(tmp_path):
    st = Store(str(tmp_path / "gs.sqlite3"))
    assert st.upsert_person("v0", _p("a", 10.0, 10.0, n=3, score=0.75, crop=b"A")) == "v0/a"
    # same id again: updated in place
    assert st.upsert_person("v0", _p("a", 10.2, 10.1, n=5, score=0.8)) == "v0/a"
    # a new id 1.5 m away (restarted detector), and one from another vehicle 2.5 m away
    assert not st.list_persons()[0]["verified"]        # a candidate so far
    assert st.upsert_person("v0", _p("b", 11.0, 11.1, n=2, score=0.9, crop=b"B",
                                     verified=True)) == "v0/a"
    assert st.upsert_person("v1", _p("c", 12.0, 11.5, n=9, score=0.7)) == "v0/a"
    # 40 m away: another person
    assert st.upsert_person("v1", _p("d", 50.0, 10.0)) == "v1/d"
    persons = st.list_persons()
    assert [(q["vehicle"], q["person_id"]) for q in persons] == [("v0", "a"), ("v1", "d")]
    a = persons[0]
    assert a["merged"] == ["v0/b", "v1/c"] and persons[1]["merged"] == []
    # position and counts of the report with the most detections (c: 9), the best score (b)
    assert a["world_pos"][:2] == [12.0, 11.5] and a["n_detections"] == 9
    assert a["score"] == 0.9 and a["verified"]      # verified by the merged report b
    # the crop of the best-scored report, reachable under every id it was reported as
    assert st.person_crop("v0", "a") == b"B" == st.person_crop("v1", "c")
    # an alias reporting again goes to the same person, never a new row
    assert st.upsert_person("v0", _p("b", 11.0, 11.0, n=4, score=0.95)) == "v0/a"
    assert st.count("persons") == 2
    # a person far from both, then one between two stored persons goes to the nearer
    assert st.upsert_person("v0", _p("e", 30.0, 10.0)) == "v0/e"
    assert st.upsert_person("v0", _p("f", 31.0, 10.0)) == "v0/e"
    st.close()
    # persisted: a reopened store still merges into the same rows
    st = Store(str(tmp_path / "gs.sqlite3"))
    assert st.upsert_person("v2", _p("g", 49.0, 10.5)) == "v1/d"
    assert st.count("persons") == 3
    st.close()


def test_merge_radius_zero_keeps_every_report(tmp_path):
    st = Store(str(tmp_path / "gs.sqlite3"))
    st.upsert_person("v0", _p("a", 10.0, 10.0), merge_radius_m=0.0)
    st.upsert_person("v0", _p("b", 10.5, 10.0), merge_radius_m=0.0)
    assert st.count("persons") == 2
    st.close()


def test_database_from_before_verification_gets_the_column(tmp_path):
    import sqlite3
    path = str(tmp_path / "old.sqlite3")
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE persons (key TEXT PRIMARY KEY, person_id TEXT NOT NULL, vehicle "
               "TEXT NOT NULL, x REAL, y REAL, z REAL, cov TEXT, lat REAL, lon REAL, "
               "n_detections INTEGER, n_frames INTEGER, score REAL, first_seen REAL, "
               "received REAL NOT NULL, crop BLOB)")
    db.execute("INSERT INTO persons (key, person_id, vehicle, x, y, received) VALUES "
               "('v0/old', 'old', 'v0', 1.0, 2.0, 0.0)")
    db.commit()
    db.close()
    st = Store(path)
    assert [(q["person_id"], q["verified"]) for q in st.list_persons()] == [("old", False)]
    st.upsert_person("v0", _p("new", 40.0, 40.0, verified=True))
    assert [q["verified"] for q in st.list_persons()] == [False, True]
    st.close()
