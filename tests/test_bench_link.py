"""sar bench link's comparison of two runs (pure): by the world's persons found, not by the
persons' ids, which carry the time they were confirmed."""
from __future__ import annotations

from sar_app.bench.link import found_reports, truth_found

LOG_A = """\
12:46:44 WARNING executor[v0] sar.executor: v0: person v0-E6N9-T23.4 found at ENU (5.5, 9.1) m (47.397824, 8.545667), 3 detections in 3 frames, score 0.92
12:46:44 INFO executor[v0] sar.executor: v0: SEARCH -> INSPECT (confirmed person)
12:48:31 WARNING executor[v1] sar.executor: v1: person v1-E47N8-T27.1 found at ENU (47.0, 8.0) m (47.397814, 8.546257), 12 detections in 12 frames, score 0.81
12:49:18 WARNING executor[v0] sar.executor: v0: person v0-E35N12-T100.6 found at ENU (35.1, -11.5) m (47.3, 8.5), 3 detections in 3 frames, score 1.00
"""
# the same persons found later, by other vehicles, under other ids; one report twice
LOG_B = """\
12:56:01 WARNING executor[v1] sar.executor: v1: person v1-E6N9-T31.0 found at ENU (6.1, 8.7) m (47.3, 8.5), 4 detections in 4 frames, score 0.90
12:57:10 WARNING executor[v0] sar.executor: v0: person v0-E47N8-T80.2 found at ENU (46.6, 8.4) m (47.3, 8.5), 3 detections in 3 frames, score 0.85
12:57:40 WARNING executor[v0] sar.executor: v0: person v0-E47N8-T81.0 found at ENU (46.9, 8.1) m (47.3, 8.5), 3 detections in 3 frames, score 0.85
12:58:00 WARNING executor[v1] sar.executor: v1: person v1-E35N12-T90.0 found at ENU (35.0, -11.9) m (47.3, 8.5), 3 detections in 3 frames, score 0.99
"""
TRUTH = [(5.6, 9.0), (35.0, -11.6), (47.1, 8.0), (20.0, 30.0)]


def test_reports_are_parsed_with_their_positions():
    got = found_reports([LOG_A])
    assert got == {"v0/v0-E35N12-T100.6": (35.1, -11.5), "v0/v0-E6N9-T23.4": (5.5, 9.1),
                   "v1/v1-E47N8-T27.1": (47.0, 8.0)}


def test_two_runs_that_found_the_same_persons_compare_equal_whatever_their_ids():
    a, b = truth_found(TRUTH, found_reports([LOG_A])), truth_found(TRUTH, found_reports([LOG_B]))
    assert a["found"] == b["found"] == [0, 1, 2] and a["persons"] == 4
    assert a["false_alarms"] == b["false_alarms"] == 0     # a second report is no false alarm
    assert set(found_reports([LOG_A])) != set(found_reports([LOG_B]))
    # and it can tell them apart: without the person at (47, 8) the sets differ
    fewer = {k: xy for k, xy in found_reports([LOG_B]).items() if "E47N8" not in k}
    assert truth_found(TRUTH, fewer)["found"] == [0, 1]
    far = {**fewer, "v0/x": (90.0, 90.0)}
    assert truth_found(TRUTH, far)["false_alarms"] == 1


def test_an_out_folder_holding_an_earlier_run_is_refused(tmp_path):
    """A flight's ground-station and executor stores live under --out: a second run into the
    same folder would take the first one's over (and count its persons)."""
    import argparse

    import pytest

    from sar_app.bench.link import run_link
    (tmp_path / "seed1-baseline" / "ground").mkdir(parents=True)
    (tmp_path / "seed1-baseline" / "gs-ground.sqlite3").write_bytes(b"")
    args = argparse.Namespace(out=str(tmp_path), outage=60.0, seeds_list=[1])
    with pytest.raises(ValueError, match="earlier run.*seed1-baseline"):
        run_link(args, None)
