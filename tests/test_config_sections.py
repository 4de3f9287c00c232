"""Each service reads its own config sections only (plus run, bus and the shared facts): the
source scan below finds any `<...>cfg.<section>` / `<...>config.<section>` read of another
service's section in a deployable's package and fails, on the tree as it is and on a copy with
deliberately wrong reads; at run time the service's view (ServiceConfig) refuses one."""
from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

from conftest import REPO
from sar_app.config import SarConfig, shared_facts
from sar_app.service import config_sections
from services.common.config import ServiceConfig

# the sections of SarConfig a service may own; run and bus every process reads
SECTIONS = frozenset(SarConfig.model_fields) - {"run", "bus"}
# the deployables of the layer contract (pyproject [tool.importlinter])
DEPLOYABLES = ("services/controller", "services/detector", "services/downlink",
               "services/mavlink_gateway", "services/planner", "services/sim", "ground_station")
# the libraries below them are handed the section they need, and read none themselves
LIBRARIES = ("services/shared", "services/common")


def _literal(tree: ast.Module, name: str):
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name
                                                for t in node.targets):
            return ast.literal_eval(node.value)
    return None


def allowed_sections(package: Path) -> set[str]:
    """The sections a deployable's service modules declare (as sar_app.service reads them)."""
    out: set[str] = set()
    for path in sorted(package.glob("service*.py")):
        tree = ast.parse(path.read_text())
        name = _literal(tree, "NAME")
        if name is None:
            continue
        declared = _literal(tree, "CONFIG_SECTIONS")
        out |= set(declared if declared is not None else ((name,) if name in SECTIONS else ()))
    return out


def _is_config(expr: ast.expr) -> bool:
    text = ast.unparse(expr)
    leaf = text.rsplit(".", 1)[-1].lower()
    return leaf.endswith("cfg") or leaf.endswith("config")


def section_reads(path: Path) -> list[tuple[int, str]]:
    """(line, 'expr.section') for every read of a section attribute off a config object."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Attribute) and node.attr in SECTIONS and _is_config(node.value):
            out.append((node.lineno, f"{ast.unparse(node.value)}.{node.attr}"))
    return out


def foreign_reads(root: Path) -> list[str]:
    found = []
    for rel in DEPLOYABLES + LIBRARIES:
        package = root / rel
        allowed = allowed_sections(package) if rel in DEPLOYABLES else set()
        for path in sorted(package.rglob("*.py")):
            for line, text in section_reads(path):
                if text.rsplit(".", 1)[-1] not in allowed:
                    found.append(f"{path.relative_to(root)}:{line}: {text}")
    return found


def test_services_read_only_their_own_sections():
    assert foreign_reads(REPO) == []


def test_the_scan_sees_the_declared_sections():
    assert allowed_sections(REPO / "services/planner") == {"planner"}
    assert allowed_sections(REPO / "services/sim") == {"sim"}
    assert allowed_sections(REPO / "ground_station") == {"ground_station", "planner"}
    # and it does see the services' reads of their own sections
    assert any(t.endswith("cfg.sim") for _, t in section_reads(REPO / "services/sim/service.py"))


def test_the_scan_fails_on_wrong_reads(tmp_path):
    for rel in DEPLOYABLES + LIBRARIES:
        shutil.copytree(REPO / rel, tmp_path / rel,
                        ignore=shutil.ignore_patterns("__pycache__", "web", "weights", "*.pt"))
    with open(tmp_path / "services/detector/pipeline.py", "a") as f:
        f.write("\n\ndef _wrong(ctx):  # deliberately wrong\n    return ctx.cfg.sim.control_hz\n")
    with open(tmp_path / "services/planner/service_executor.py", "a") as f:
        f.write("\n\ndef _wrong(self):  # deliberately wrong\n"
                "    return self.cfg.controller.law\n")
    with open(tmp_path / "services/shared/planning/fleet.py", "a") as f:
        f.write("\n\ndef _wrong(config):  # deliberately wrong\n    return config.planner\n")
    found = foreign_reads(tmp_path)
    assert len(found) == 3, found
    assert any(f.startswith("services/detector/pipeline.py:") and f.endswith("ctx.cfg.sim")
               for f in found), found
    assert any(f.startswith("services/planner/service_executor.py:")
               and f.endswith("self.cfg.controller") for f in found), found
    assert any(f.startswith("services/shared/planning/fleet.py:") for f in found), found


def test_a_service_view_refuses_another_section():
    import services.planner.service_executor as executor
    cfg = SarConfig()
    view = ServiceConfig.of(cfg, config_sections(executor, cfg))
    assert view.planner is cfg.planner and view.run is cfg.run and view.bus is cfg.bus
    assert view.shared == shared_facts(cfg)
    assert view.shared.control_hz == cfg.sim.control_hz
    assert view.shared.reference_hz == cfg.planner.service.tick_hz
    with pytest.raises(AttributeError, match="'sim' is not this service's.*planner"):
        view.sim  # noqa: B018


def test_every_service_gets_the_sections_it_declares():
    import ground_station.service as gs
    import services.controller.service as controller
    cfg = SarConfig()
    assert config_sections(controller, cfg) == ("controller",)
    assert config_sections(gs, cfg) == ("ground_station", "planner")
