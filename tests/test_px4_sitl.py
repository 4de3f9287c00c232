"""Against a real PX4 (SIH SITL built from the user's PX4 tree with `sar px4 build`, found
through PX4_DIR): a whole mission as a user flies it, `sar up --autopilot` and the ground
station's API. Skipped, saying why, where there is no PX4 build (CI cannot download PX4)."""
from __future__ import annotations

import pytest

from sar_app.px4_sitl import Px4NotFound, board_edits, find_binary, fly_mission

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def _px4():
    try:
        return find_binary()
    except Px4NotFound as exc:
        pytest.skip(f"no PX4 SITL: {exc}")


def test_board_edits_switch_the_unused_modules_off_once():
    text = "CONFIG_MODULES_GYRO_FFT=y\nCONFIG_MODULES_SIH=y\nCONFIG_MODULES_UXRCE_DDS_CLIENT=y\n"
    out = board_edits(text)
    assert out == "CONFIG_MODULES_GYRO_FFT=n\nCONFIG_MODULES_SIH=y\n" \
                  "CONFIG_MODULES_UXRCE_DDS_CLIENT=n\n"
    assert board_edits(out) == out


# slow (make test-all): about 200 s of real time; PX4 SIH runs at x1
@pytest.mark.slow
def test_mission_on_px4_sitl_lands_disarms_and_completes(tmp_path):
    r = fly_mission(_px4(), tmp_path, (40.0, 30.0), timeout_s=600.0, say=lambda *_: None)
    texts = [e[2] for e in r["events"]]
    assert r["complete"], (r["states"], texts[-30:])
    for s in ("PREFLIGHT", "TAKEOFF", "SEARCH", "RTL", "LAND", "DONE"):
        assert s in r["states"], r["states"]
    assert r["armed"] is False and r["px4_disarmed"]
    assert r["home_to_disarmed_s"] is not None and r["home_to_disarmed_s"] <= 60.0, r
    assert r["controller_silent"] == 0, [t for t in texts if "controller silent" in t]
    assert r["persons_found"] >= 1, texts
    assert not any("landing not complete" in t for t in texts), texts


# slow (make test-all): about 130 s of real time
@pytest.mark.slow
def test_tracking_through_px4_sfthosmc_beats_px4s_own_position_controller(tmp_path):
    from sar_app.bench import tracking_autopilot as ta
    from sar_app.px4_sitl import OFFBOARD_CONNECTION, Px4Sitl
    with Px4Sitl(_px4(), log_path=tmp_path / "px4.log"):
        # the median of three flights: PX4's estimator makes flights of one trajectory differ
        res = ta.run(OFFBOARD_CONNECTION, controllers=("sfthosmc", "px4"),
                     trajectories=["circle"], say=lambda *_: None, repeats=3)
    circle = res["trajectories"]["circle"]
    assert res["landed_disarmed"], res
    for c in ("sfthosmc", "px4"):
        assert circle[c]["samples"] > 500 and circle[c]["rate_hz"] > 40, circle[c]
    assert len(circle["sfthosmc"]["runs"]) == 3, circle
    assert circle["sfthosmc"]["rmse_3d"] <= 0.3, circle
    assert circle["sfthosmc"]["rmse_3d"] < circle["px4"]["rmse_3d"], circle
