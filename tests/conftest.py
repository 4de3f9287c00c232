"""Shared test fixtures: free loopback ports, a real Zenoh router process, configs pointing at it.

Every test that opens sockets gets its own ports (bound and released by the OS), so tests never
clash with each other or with a `sar up` running on the same machine.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sar_app.config import SarConfig, load_config  # noqa: E402
from sar_app.launcher import (RouterProcess, free_port, free_udp_port, stop_process,  # noqa: E402,F401
                              wait_port)  # tests import these from here


def bus_config(endpoint: str, **overrides) -> SarConfig:
    """A config whose services connect to (and whose router listens on) `endpoint`. Sim time
    on the wall clock unless the overrides say run.clock: the tests of the bus, launcher and
    ground station run no clock owner; the ones that fly the sim ask for lockstep."""
    sets = [f'bus.connect=["{endpoint}"]', f'bus.router_listen=["{endpoint}"]']
    if "run.clock" not in overrides:
        sets.append('run.clock="wall"')
    sets += [f"{k}={v}" for k, v in overrides.items()]
    return load_config(overrides=sets, env={})


@pytest.fixture
def router():
    r = RouterProcess().start()
    yield r
    r.stop()


@pytest.fixture
def cfg(router) -> SarConfig:
    return bus_config(router.endpoint)


def wait_until(pred, timeout: float = 5.0, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


# ---------------------------------------------------------------- tests that start processes
# Every test that starts an OS process (a router, a service, a browser, a bench's children)
# carries the `processes` marker (`pytestmark = pytest.mark.processes` in its module), so that
# `pytest -m "not processes"` is the in-process suite and `--durations` shows what they cost.
# A test that spawns without the marker fails here.
_SPAWNED = [0]
# matplotlib builds its font cache on first import on a machine (a fresh CI host), running
# fc-list: done here, before counting, so that it is charged to no test.
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.font_manager  # noqa: E402,F401

_popen_init = subprocess.Popen.__init__


def _counting_popen_init(self, *args, **kwargs):
    _SPAWNED[0] += 1
    _popen_init(self, *args, **kwargs)


subprocess.Popen.__init__ = _counting_popen_init


@pytest.fixture(autouse=True)
def _processes_are_marked(request):
    n0 = _SPAWNED[0]
    yield
    if _SPAWNED[0] > n0 and request.node.get_closest_marker("processes") is None:
        pytest.fail(f"{request.node.nodeid} started {_SPAWNED[0] - n0} OS process(es) without "
                    f"the `processes` marker (pytestmark = pytest.mark.processes)", pytrace=False)


# ---------------------------------------------------------------- order, when run side by side
# The serial tests' lanes: "chain", the flight chain in lockstep under a fault (its waits on
# leases and failsafes in sim time, a loaded machine would stretch its wall-clock ones); "link",
# one rate-limited radio link between network namespaces, timing a stream in wall time. One of
# each at a time: a chain holds about one core, a link test a fraction of one, on a 2-core machine.
SERIAL_LANES = ("chain", "link")


def serial_group(marker_args: tuple) -> str:
    """The pytest-xdist group of a `serial(lane)` marker; a lane must be named, and known."""
    if len(marker_args) != 1 or marker_args[0] not in SERIAL_LANES:
        raise ValueError(f"serial marker {marker_args!r}: expected serial(lane) with lane one "
                         f"of {', '.join(SERIAL_LANES)}")
    return f"serial-{marker_args[0]}"


def pytest_collection_modifyitems(config, items):
    """The `long` tests first (a stable sort: the rest keep their order), so that under
    `pytest -n` (make test) a test of minutes starts while the short ones fill the other
    workers, instead of being the last one left running."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)
    # a `serial` test's lane (its marker's argument) is its pytest-xdist group: `make test`
    # runs the serial pass on one worker per lane, so that a test waits only for those of its
    # own lane and never shares the machine with another of its kind
    for item in items:
        serial = item.get_closest_marker("serial")
        if serial is not None:
            try:
                group = serial_group(serial.args)
            except ValueError as exc:
                raise pytest.UsageError(f"{item.nodeid}: {exc}") from None
            item.add_marker(pytest.mark.xdist_group(group))
