"""Stream load (sar_app.bench.ground_station, the code behind `sar bench gs`): 20 WebSocket clients
plus one that completes the handshake and never reads, on a real ground station with a fake
vehicle at 50 Hz. The fast clients keep fresh telemetry at the stream rate; the stalled one is
dropped (keepalive pings shortened here so that happens within the test)."""
from __future__ import annotations

from sar_app.bench.ground_station import run_bench
import pytest

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def test_twenty_clients_fresh_while_one_never_reads(tmp_path):
    res = run_bench(clients=20, stalled=1, vehicles=1, duration_s=6.0, rate_hz=50.0,
                    workdir=str(tmp_path), ws_ping_interval_s=1.0, ws_ping_timeout_s=1.0)
    print("sar bench gs figures:", res)
    rate = res["telemetry_rate_per_vehicle_hz"]
    assert rate["min"] >= 7.0, rate          # stream_rate_hz = 10
    st = res["staleness_ms"]
    # generous bound for a loaded 2-core CI machine; typical p95 here is ~25 ms
    assert st["worst_client_p95"] is not None and st["worst_client_p95"] < 500, st
    assert res["ground_station"]["max_clients"] == 21
    assert res["ground_station"]["clients_dropped"] >= 1, "the never-reading client was kept"
    assert res["stalled_dropped_after_s"] is not None
