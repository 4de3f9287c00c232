"""The package layering (docs/ARCHITECTURE.md "Package map"): pyproject's import-linter contract
(applications > deployables > shared libraries > common; deployables independent of each other)
and the rule that only the bus adapters reach zenoh. Both fail on a deliberately wrong import."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

from conftest import REPO

pytestmark = pytest.mark.processes   # lint-imports runs as its own process

ROOTS = ("sar_app", "services", "ground_station")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

# The modules that hold a zenoh session or speak zenoh's types: the bus and what runs a service
# on it, each deployable's bus adapter (`service.py`, `service_*.py`) and the ground station's
# HTTP app (ground_station/api/). Everything else in services/ and ground_station/ is a pure
# library, importable and testable without zenoh (the ground station's core, station.py, too:
# it speaks to a bus port, ground_station/bus_port.py).
BUS_ADAPTERS = {"services.common.bus", "services.common.recording", "services.common.service"}


def is_bus_adapter(module: str) -> bool:
    leaf = module.rsplit(".", 1)[-1]
    return (module in BUS_ADAPTERS or leaf == "service" or leaf.startswith("service_")
            or module == "ground_station.api" or module.startswith("ground_station.api."))


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(root)   # the tree under test before the installed (editable) one
    return subprocess.run([str(LINT_IMPORTS), "--no-cache", "--config", str(root / "pyproject.toml")],
                          cwd=root, env=env, capture_output=True, text=True, timeout=120)


def copy_tree(dst: Path) -> Path:
    for name in ROOTS:
        shutil.copytree(REPO / name, dst / name, ignore=shutil.ignore_patterns(
            "__pycache__", "*.pt", "*.onnx", "web", "weights"))
    shutil.copy(REPO / "pyproject.toml", dst / "pyproject.toml")
    return dst


def zenoh_reachers(graph) -> dict[str, tuple]:
    """Pure-library modules with an import chain to zenoh, and the chain."""
    out = {}
    for mod in sorted(graph.modules):
        if mod.split(".")[0] not in ("services", "ground_station") or is_bus_adapter(mod):
            continue
        chain = graph.find_shortest_chain(mod, "zenoh")
        if chain:
            out[mod] = chain
    return out


def test_layering_contract_holds():
    proc = lint_imports(REPO)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 kept, 0 broken" in proc.stdout


def test_layering_contract_fails_on_wrong_imports(tmp_path):
    root = copy_tree(tmp_path)
    # common reaching up into a service, and one deployable importing another
    with open(root / "services/common/frames.py", "a") as f:
        f.write("\nfrom services.sim import dynamics  # noqa: deliberately wrong\n")
    with open(root / "services/controller/sfthosmc.py", "a") as f:
        f.write("\nfrom services.detector import boxes  # noqa: deliberately wrong\n")
    proc = lint_imports(root)
    assert proc.returncode != 0
    assert "BROKEN" in proc.stdout
    assert "services.common.frames -> services.sim.dynamics" in proc.stdout, proc.stdout
    assert "services.controller.sfthosmc -> services.detector.boxes" in proc.stdout, proc.stdout


def test_pure_libraries_reach_no_zenoh():
    graph = grimp.build_graph(*ROOTS, include_external_packages=True)
    bad = zenoh_reachers(graph)
    assert not bad, "\n".join(" -> ".join(chain) for chain in bad.values())
    # the rule sees what it should: the adapters do reach zenoh
    assert graph.find_shortest_chain("services.controller.service", "zenoh")


def test_zenoh_rule_fails_on_a_library_that_imports_the_bus():
    graph = grimp.build_graph(*ROOTS, include_external_packages=True)
    graph.add_import(importer="services.shared.planning.plan", imported="services.common.bus")
    bad = zenoh_reachers(graph)
    assert bad["services.shared.planning.plan"] == ("services.shared.planning.plan",
                                                     "services.common.bus", "zenoh")
