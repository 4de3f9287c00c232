"""The bench harness: one registration, one `--json`, one result record for every `sar bench`.

A bench is a function `run(args, cfg) -> figures` (a JSON-able dict; cfg is the run's SarConfig
from --config/--set/..., None for a bench registered with run_args=False) registered once:

    def add_commands(sub, bench) -> None:
        p = register(bench, "coverage", run_coverage, help="...", text=format_coverage,
                     headline={"coverage (rectangle, parallel)": "areas.rectangle_200x150..."})
        p.add_argument("--frames", type=int, default=40)       # the bench's own flags

The harness adds `--json`, `--note`, `--record-dir` and (unless run_args=False) the run-like
flags (`--config`, `--set`, `--vehicles`, `--speed`, `--seed`); runs the bench; writes one
record (figures, machine, commit, seeds, config, date, duration) to runs/bench/NAME-DATE.json;
prints the record (`--json`) or the bench's text. `sar bench report` (sar_app/bench/report.py)
renders docs/MEASURED.md from the records committed under docs/results/.

Argument errors are ValueErrors (`sar: error: ...`, exit 2); a RuntimeError from a bench (what
it measures did not come up) is one line on stderr and exit 1.
"""
from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
RECORD_DIR = Path("runs/bench")
SCHEMA = 1
# flags the harness owns: not part of a bench's own arguments in the record
_HARNESS_DESTS = {"json", "note", "record_dir", "func", "command", "bench"}
_RUN_ARG_DESTS = {"config", "set", "vehicles", "speed", "seed"}


@dataclass(frozen=True)
class Bench:
    name: str
    run: Callable[[argparse.Namespace, object], dict]
    text: Callable[[dict], str] | None = None
    seeds: Callable[[argparse.Namespace, object], list[int]] | None = None
    headline: dict[str, str] = field(default_factory=dict)
    run_args: bool = True
    parser: argparse.ArgumentParser | None = None


def register(bench_sub, name: str, run: Callable[[argparse.Namespace, object], dict], *, help: str,
             text: Callable[[dict], str] | None = None,
             seeds: Callable[[argparse.Namespace, object], list[int]] | None = None,
             headline: dict[str, str] | None = None, run_args: bool = True,
             description: str | None = None) -> argparse.ArgumentParser:
    """Add `sar bench NAME`. run(args, cfg) returns the figures; text(figures) is what a person
    reads (default: the figures as indented JSON); seeds(args, cfg) the seeds the run used
    (default: cfg.run.seed when run_args, else none); headline: label -> dotted path into the
    figures, the few that docs/MEASURED.md's headline table shows. Returns the parser, for
    the bench's own flags."""
    p = bench_sub.add_parser(name, help=help, description=description or help)
    p.add_argument("--json", action="store_true", help="print the result record as one JSON "
                   "object (figures, machine, commit, seeds, config, date, duration)")
    p.add_argument("--note", default="", help="a line kept in the record (what the run is for)")
    p.add_argument("--record-dir", default=str(RECORD_DIR), metavar="DIR",
                   help="where the record is written (default %(default)s; '' for nowhere)")
    if run_args:
        from sar_app.cli import add_common_run_args
        add_common_run_args(p)
    b = Bench(name, run, text, seeds, dict(headline or {}), run_args, p)
    p.set_defaults(func=lambda args: execute(b, args))
    return p


def execute(bench: Bench, args: argparse.Namespace) -> int:
    """Run one bench: the figures, then the record, then the output."""
    cfg = None
    if bench.run_args:
        from sar_app.cli import config_from_args
        cfg = config_from_args(args)   # a bad --set fails here, before anything starts
    # what the run was asked for, taken before it runs (a bench may change args as it goes)
    record = run_context(bench, args, cfg)
    started = time.perf_counter()
    try:
        figures = bench.run(args, cfg)
    except RuntimeError as exc:   # what the bench measures did not come up: say so, no traceback
        print(f"sar bench {bench.name}: {exc}", file=sys.stderr)
        return 1
    record["duration_s"] = round(time.perf_counter() - started, 1)
    record["commit"] = git_commit()
    record["headline"] = {label: lookup(figures, path) for label, path in bench.headline.items()}
    record["figures"] = figures
    path = write_record(record, args.record_dir) if args.record_dir else None
    if args.json:
        print(json.dumps(record))
    else:
        print(bench.text(figures) if bench.text else json.dumps(figures, indent=1))
        if path:
            print(f"record: {path}", file=sys.stderr)
    return 0


# --------------------------------------------------------------------------- the record

def run_context(bench: Bench, args: argparse.Namespace, cfg) -> dict:
    """The record's fields known before the run (all but duration, commit, headline, figures)."""
    seeds = bench.seeds(args, cfg) if bench.seeds else (
        [int(cfg.run.seed)] if cfg is not None else [])
    return {
        "schema": SCHEMA,
        "bench": bench.name,
        "command": command_line(bench, args),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
                  .replace("+00:00", "Z"),
        "duration_s": None,
        "commit": None,      # after the run: a run that fails starts no git process
        "machine": machine(),
        "seeds": [int(s) for s in seeds],
        "config": config_record(args, cfg),
        "args": bench_args(args),
        "note": args.note or "",
    }


def write_record(record: dict, record_dir: str | Path) -> Path:
    d = Path(record_dir)
    d.mkdir(parents=True, exist_ok=True)
    stamp = record["date"].replace(":", "").replace("-", "")
    path = d / f"{record['bench']}-{stamp}.json"
    k = 1
    while path.exists():
        k += 1
        path = d / f"{record['bench']}-{stamp}-{k}.json"
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def bench_args(args: argparse.Namespace) -> dict:
    """The bench's own flags (JSON-able), without the harness's and the config's."""
    out = {}
    for k, v in vars(args).items():
        if k in _HARNESS_DESTS or k in _RUN_ARG_DESTS or callable(v):
            continue
        out[k] = v if isinstance(v, (str, int, float, bool, type(None), list)) else str(v)
    return out


def command_line(bench: Bench, args: argparse.Namespace) -> str:
    """The `sar bench ...` line that gives this run's arguments (those not at their default)."""
    words = ["sar", "bench", bench.name]
    for action in bench.parser._actions if bench.parser else []:
        if not action.option_strings:
            continue
        dest = action.dest
        if dest in ("help", "json", "record_dir", "note"):
            continue
        value = getattr(args, dest, None)
        if value == action.default or value is None:
            continue
        opt = action.option_strings[-1]
        if isinstance(action, argparse._StoreTrueAction):
            words.append(opt)
        elif isinstance(value, list):
            for v in value:
                words += [opt, str(v)]
        else:
            words += [opt, str(value)]
    return shlex.join(words)


def config_record(args: argparse.Namespace, cfg) -> dict | None:
    """Where the run's config came from and a digest of the whole resolved config."""
    if cfg is None:
        return None
    dump = cfg.model_dump_json()
    return {"file": getattr(args, "config", None), "set": list(getattr(args, "set", []) or []),
            "sha256": hashlib.sha256(dump.encode()).hexdigest()[:16],
            "run": json.loads(cfg.run.model_dump_json())}


def git_commit(repo: Path = REPO) -> dict:
    """The checkout's commit and whether tracked files differ from it (None: not a git tree)."""
    def git(*argv) -> str | None:
        try:
            res = subprocess.run(["git", "-C", str(repo), *argv], capture_output=True,
                                 text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return res.stdout.strip() if res.returncode == 0 else None
    sha = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if sha else None
    return {"sha": sha, "dirty": None if status is None else bool(status)}


def machine() -> dict:
    """What the figures were measured on."""
    # os.uname, not platform.uname: the latter runs `uname -p` in a child process
    un = os.uname()
    cpu = un.machine   # the model name from /proc/cpuinfo where there is one
    mem_gib = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gib = round(int(line.split()[1]) / 2 ** 20, 1)
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {"os": f"{un.sysname}-{un.release}-{un.machine}", "python": platform.python_version(),
            "cpu": cpu, "cpus": os.cpu_count(), "cpus_usable": usable, "memory_gib": mem_gib,
            "load_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def lookup(figures: dict, path: str):
    """figures["a"]["b"] for "a.b" (list items by index); None when absent."""
    cur = figures
    for part in path.split("."):
        if isinstance(cur, dict) and part in cur:
            cur = cur[part]
        elif isinstance(cur, list) and part.isdigit() and int(part) < len(cur):
            cur = cur[int(part)]
        else:
            return None
    return cur


# --------------------------------------------------------------------------- shared helpers

def progress(args: argparse.Namespace) -> Callable[[str], None]:
    """A bench's progress lines: on stderr, silent with --json (stdout is the record)."""
    if getattr(args, "json", False):
        return lambda _text: None
    return lambda text: print(text, file=sys.stderr, flush=True)


def comma_ints(text, flag: str, lo: int, hi: int, what: str) -> list[int]:
    """`1,2,4` -> [1, 2, 4], each in lo..hi, else a ValueError naming the flag."""
    try:
        vals = [int(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        vals = []
    if not vals or any(v < lo or v > hi for v in vals):
        raise ValueError(f"{flag} must be comma-separated {what} in {lo}..{hi}, got {text!r}")
    return vals


def percentile(xs: Iterable[float], q: float, scale: float = 1.0, digits: int = 1) -> float | None:
    """The q-th percentile of xs times scale, rounded (None for no samples)."""
    arr = np.asarray([x for x in xs if x == x], float)
    return round(float(np.percentile(arr, q)) * scale, digits) if arr.size else None


def spread(xs: Iterable[float], digits: int = 1) -> dict:
    """{"median", "p99", "n"} of the finite samples (NaN: a sample that never came back)."""
    vals = sorted(x for x in xs if x == x)
    if not vals:
        return {"median": None, "p99": None, "n": 0}
    return {"median": round(statistics.median(vals), digits),
            "p99": round(vals[min(len(vals) - 1, int(0.99 * len(vals)))], digits),
            "n": len(vals)}


def cpu_seconds(pids: Iterable[int]) -> float:
    """utime + stime of these processes and their waited-for children [s] (from /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += sum(int(x) for x in fields[11:15])  # utime stime cutime cstime
    return total / tick


def child_env(cfg) -> dict[str, str]:
    """The environment for a bench's child process: this one's without SAR_* settings, the
    run's whole config in SAR_CONFIG_JSON, the repository on PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env["SAR_CONFIG_JSON"] = cfg.model_dump_json()
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env
