"""requirements/lock.txt: every dependency and transitive dependency pinned, and the venv under
test resolved exactly what it names (a fresh `make venv` then installs what CI tested)."""
from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "requirements" / "lock.txt"


def locked() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9_.\-]+)==([^\s;]+)", line)
        assert m, f"lock line is not an exact pin: {line!r}"
        pins[canonicalize_name(m.group(1))] = m.group(2)
    return pins


def project_requirements() -> list[Requirement]:
    proj = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = list(proj["dependencies"]) + list(proj["optional-dependencies"]["dev"])
    return [Requirement(r) for r in reqs]


def test_lock_pins_every_direct_requirement_within_its_range():
    pins = locked()
    for req in project_requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not in the lock: run make lock"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"lock has {req.name}=={pins[name]}, outside pyproject's {req.specifier}"
    assert {"pip", "setuptools"} <= set(pins)   # the installer and build backend too


def _walk(reqs: list[Requirement]):
    """Each distribution the requirements reach, once: (requirement, who needs it, its
    installed distribution)."""
    seen: set[str] = set()
    todo = [(r, "pyproject.toml") for r in reqs]
    while todo:
        req, via = todo.pop()
        name = canonicalize_name(req.name)
        if name in seen:
            continue
        seen.add(name)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            raise AssertionError(f"{req.name} (needed by {via}) is not installed") from None
        yield req, via, dist
        for sub in dist.requires or []:
            r = Requirement(sub)
            if r.marker is None or any(r.marker.evaluate({"extra": e}) for e in (req.extras or {""})):
                todo.append((r, req.name))


def _closure(reqs: list[Requirement]) -> set[str]:
    return {canonicalize_name(req.name) for req, _, _ in _walk(reqs)}


def test_installed_closure_is_exactly_the_lock():
    """Walk the installed requirement graph from pyproject: every distribution reached is
    installed at its locked version (a drifted or hand-installed version fails here)."""
    pins = locked()
    seen = 0
    for req, via, dist in _walk(project_requirements()):
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} {dist.version} (needed by {via}) is not in the lock"
        assert dist.version == pins[name], \
            f"{req.name} installed {dist.version}, locked {pins[name]} (via {via})"
        seen += 1
    assert seen > 40


@pytest.mark.processes   # a fresh interpreter: the blocked imports must not be cached
def test_cli_and_services_import_without_the_dev_dependencies():
    """The image installs the runtime dependencies only: `sar --help` (which imports every
    command module) and every service module must import with the distributions that only the
    dev extra brings made unimportable (as a missing httpx once broke the image's `sar`)."""
    import json
    import subprocess
    import sys
    proj = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    runtime = _closure([Requirement(r) for r in proj["dependencies"]])
    everything = _closure(project_requirements())
    dev_only = everything - runtime
    assert canonicalize_name("pytest") in dev_only
    tops = {top for top, dists in metadata.packages_distributions().items()
            if top.isidentifier() and {canonicalize_name(d) for d in dists} <= dev_only}
    assert "pytest" in tops and "numpy" not in tops
    from sar_app.launcher import SERVICES
    modules = sorted({s.module for s in SERVICES})
    script = (
        "import sys, importlib, json\n"
        f"blocked = set(json.loads({json.dumps(json.dumps(sorted(tops)))}))\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in blocked:\n"
        "            raise ModuleNotFoundError(f'{name} (a dev-only dependency)', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "from sar_app.cli import build_parser\n"
        "build_parser().format_help()\n"
        "print('imported')\n")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       cwd=REPO, timeout=300)
    assert r.returncode == 0 and "imported" in r.stdout, r.stderr[-3000:]
