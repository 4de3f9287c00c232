"""Property-based fuzzing of the ground station's REST API from its own OpenAPI spec
(schemathesis): generated valid and invalid requests, with an operator token, against the real
server on a real bus; no response may be a 5xx. Bounded to ~30 s (examples per operation)."""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, settings

from conftest import RouterProcess, bus_config
from sar_app.bench.gs_harness import GroundStationProcess, fake_vehicle, gs_config

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

schemathesis = pytest.importorskip("schemathesis", reason="pip install schemathesis (dev deps)")

EXAMPLES_PER_OPERATION = 10


@pytest.fixture(scope="module")
def gs_server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gs_fuzz")
    router = RouterProcess().start()
    cfg = gs_config(bus_config(router.endpoint), tmp / "gs.sqlite3")
    gs = GroundStationProcess(cfg, log_path=tmp / "gs.log").start()
    veh = fake_vehicle(cfg, "v0", rate=20, det_period=0.5, log_path=tmp / "v0.log")
    yield gs
    veh.stop()
    gs.stop()
    router.stop()


def test_no_server_errors(gs_server):
    from hypothesis import given
    from hypothesis.errors import Unsatisfiable
    schema = schemathesis.openapi.from_url(gs_server.url + "/api/v1/openapi.json")
    auth = {"Authorization": "Bearer dev-operator"}
    failures, calls = [], {"n": 0}
    operations = [r.ok() for r in schema.get_all_operations()]
    # the SSE stream never ends by design: it is tested in test_ground_station_api
    operations = [op for op in operations if not op.path.endswith("/stream/sse")]
    assert len(operations) >= 20
    for op in operations:
        for mode in schemathesis.GenerationMode:
            @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, derandomize=True,
                      suppress_health_check=list(HealthCheck), database=None)
            @given(case=op.as_strategy(generation_mode=mode))
            def run(case):
                response = case.call(headers=auth, timeout=10)
                calls["n"] += 1
                if response.status_code >= 500:
                    failures.append(f"{case.method} {case.formatted_path} {mode.value}: "
                                    f"{response.status_code} {response.text[:200]}")
            try:
                run()
            except Unsatisfiable:
                # nothing to make invalid (an operation without parameters or body)
                assert mode is schemathesis.GenerationMode.NEGATIVE, op.label
    assert calls["n"] > 100
    assert not failures, "\n".join(failures[:20])
    assert gs_server.alive()
