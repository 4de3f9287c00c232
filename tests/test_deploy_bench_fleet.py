"""`sar bench fleet`: argument errors are clear; one real vehicle (slow) yields sane figures."""
from __future__ import annotations

import pytest

from sar_app.cli import main


@pytest.mark.parametrize("argv", [["--n", "0"], ["--n", "1,x"], ["--n", "1", "--window", "0"]])
def test_bench_fleet_rejects_bad_arguments(argv, capsys):
    assert main(["bench", "fleet", *argv]) == 2
    assert "sar: error:" in capsys.readouterr().err


@pytest.mark.processes   # starts OS processes (tests/conftest.py checks)
@pytest.mark.slow
def test_bench_fleet_one_vehicle_flies_in_real_time():
    from sar_app.bench.fleet import run_fleet
    from sar_app.config import load_config
    r = run_fleet(1, load_config(env={}), warmup_s=40, window_s=4, camera_hz=2.0)
    assert r["armed"] == 1 and r["restarts"] == 0 and not r["missing_health"], r
    assert 0.85 <= r["rtf"] <= 1.15, r
    assert r["control_hz"] >= 80, r
    assert r["msgs_per_s"] > 100 and 0 < r["cpu_pct_per_vehicle"] < 200, r
