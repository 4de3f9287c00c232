"""Issue 3's distributed check: the sim and controller SERVICES as separate processes over a real
Zenoh router give the same tracking RMSE as the in-process lockstep flight on the same seed
(within 20 % per axis). `sar bench distributed` prints the figures."""
import json

import pytest

from sar_app.config import SarConfig
from sar_app.bench.distributed import run_distributed_bench

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def _check(res):
    assert res["distributed"]["coverage"] > 0.9, res["distributed"]
    for a, b in zip(res["in_process"]["rmse"], res["distributed"]["rmse"]):
        assert b == pytest.approx(a, rel=0.2), res
    assert res["within_20pct"]
    assert res["distributed"]["controller"]["law"] == "sfthosmc"


@pytest.mark.slow   # a wall-clock comparison at 4x (`sar bench distributed` reports it): 33 s of
# make test's ten minutes; make test keeps the services over zenoh (test_flight_services_zenoh,
# the fault tests)
def test_distributed_matches_in_process_at_4x():
    # 20 s of the bench trajectory (climb, hover, start of the figure-8) in the outdoor
    # scenario (wind, gusts, sensor noise, +15 % mass) at 4x real time. A wall-clock bench:
    # its services must be up before sim time 0, which took over 10 s on a loaded machine.
    res = run_distributed_bench(SarConfig(), "sfthosmc", "outdoor", seed=1, duration_s=20.0,
                                speed=4.0, lead_s=25.0)
    _check(res)
    json.dumps(res)


@pytest.mark.slow
def test_distributed_matches_in_process_in_real_time():
    res = run_distributed_bench(SarConfig(), "sfthosmc", "outdoor", seed=0, duration_s=40.0,
                                speed=1.0)
    _check(res)


def test_distributed_bench_rejects_bad_arguments():
    with pytest.raises(ValueError, match="law"):
        run_distributed_bench(SarConfig(), "lqr")
    with pytest.raises(ValueError, match="scenario"):
        run_distributed_bench(SarConfig(), "pid", "storm")
    with pytest.raises(ValueError, match="duration"):
        run_distributed_bench(SarConfig(), "pid", "outdoor", duration_s=1e4)
