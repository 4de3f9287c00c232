"""requirements/lock.txt: every dependency and transitive dependency pinned, and the venv under
test resolved exactly what it names (a fresh `make venv` then installs what CI tested)."""
from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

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


def test_installed_closure_is_exactly_the_lock():
    """Walk the installed requirement graph from pyproject: every distribution reached is
    installed at its locked version (a drifted or hand-installed version fails here)."""
    pins = locked()
    seen: set[str] = set()
    todo = [(r, "pyproject.toml") for r in project_requirements()]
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
        assert name in pins, f"{req.name} {dist.version} (needed by {via}) is not in the lock"
        assert dist.version == pins[name], \
            f"{req.name} installed {dist.version}, locked {pins[name]} (via {via})"
        for sub in dist.requires or []:
            r = Requirement(sub)
            if r.marker is None or any(r.marker.evaluate({"extra": e}) for e in (req.extras or {""})):
                todo.append((r, req.name))
    assert len(seen) > 40
