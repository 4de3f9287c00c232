"""The bench harness (sar_app/bench/harness.py) and `sar bench report` (sar_app/bench/report.py):
one registration gives every bench the same flags and the same record; docs/MEASURED.md is
what the committed records under docs/results/ render."""
from __future__ import annotations

import argparse
import json

import pytest

from sar_app.bench import harness, report
from sar_app.cli import build_parser, main


def _toy_parser(run, **kw):
    parser = argparse.ArgumentParser(prog="sar")
    sub = parser.add_subparsers(dest="command")
    bench = sub.add_parser("bench").add_subparsers(dest="bench")
    p = harness.register(bench, "toy", run, help="a toy bench", **kw)
    p.add_argument("--frames", type=int, default=3)
    return parser


def _toy_run(args, cfg):
    return {"frames": args.frames, "speed_ms": {"median": 1.25, "p99": 2.5},
            "per_axis": [0.1, 0.2, 0.3], "seed": cfg.run.seed}


@pytest.mark.processes   # the record's commit comes from `git`
def test_a_registered_bench_prints_and_writes_one_record(tmp_path, capsys):
    parser = _toy_parser(_toy_run, headline={"toy speed, median [ms]": "speed_ms.median",
                                             "missing": "no.such.path"})
    args = parser.parse_args(["bench", "toy", "--frames", "7", "--seed", "4", "--json",
                              "--set", "run.vehicles=2", "--note", "a check",
                              "--record-dir", str(tmp_path)])
    assert args.func(args) == 0
    record = json.loads(capsys.readouterr().out)
    files = list(tmp_path.glob("toy-*.json"))
    assert len(files) == 1 and json.loads(files[0].read_text()) == record
    assert record["bench"] == "toy" and record["schema"] == harness.SCHEMA
    assert record["figures"] == {"frames": 7, "speed_ms": {"median": 1.25, "p99": 2.5},
                                 "per_axis": [0.1, 0.2, 0.3], "seed": 4}
    assert record["seeds"] == [4]
    assert record["args"] == {"frames": 7}
    assert record["config"]["set"] == ["run.vehicles=2"]
    assert record["config"]["run"]["vehicles"] == 2 and record["config"]["run"]["seed"] == 4
    assert len(record["config"]["sha256"]) == 16
    assert record["command"] == "sar bench toy --set run.vehicles=2 --seed 4 --frames 7"
    assert record["headline"] == {"toy speed, median [ms]": 1.25, "missing": None}
    assert record["note"] == "a check"
    assert record["duration_s"] >= 0 and record["date"].endswith("Z")
    assert set(record["machine"]) >= {"cpu", "cpus", "python", "memory_gib", "os"}
    assert len(record["commit"]["sha"]) == 40 and isinstance(record["commit"]["dirty"], bool)


@pytest.mark.processes   # the record's commit comes from `git`
def test_text_output_and_no_record(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = _toy_parser(_toy_run, text=lambda f: f"frames {f['frames']}")
    args = parser.parse_args(["bench", "toy", "--record-dir", ""])
    assert args.func(args) == 0
    captured = capsys.readouterr()
    assert captured.out == "frames 3\n" and "record:" not in captured.err
    assert not list(tmp_path.rglob("*.json"))


def test_a_bench_that_cannot_start_exits_1_with_one_line(tmp_path, capsys):
    def broken(args, cfg):
        raise RuntimeError("the router did not listen")
    args = _toy_parser(broken).parse_args(["bench", "toy", "--record-dir", str(tmp_path)])
    assert args.func(args) == 1
    assert capsys.readouterr().err.strip() == "sar bench toy: the router did not listen"
    assert not list(tmp_path.iterdir())


def test_bad_config_is_a_clear_error_before_the_bench_runs(capsys, tmp_path):
    ran = []
    parser = _toy_parser(lambda a, c: ran.append(1) or {})
    args = parser.parse_args(["bench", "toy", "--set", "run.nosuchfield=1",
                              "--record-dir", str(tmp_path)])
    with pytest.raises(ValueError):
        args.func(args)
    assert not ran


def test_every_bench_of_the_cli_shares_the_harness_flags():
    """Every bench but `report` is on the harness: the one --json / --note / --record-dir,
    and the harness's run of it (no bench of its own printing its JSON)."""
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    bench = next(a for a in sub.choices["bench"]._actions
                 if isinstance(a, argparse._SubParsersAction))
    names = set(bench.choices) - {"report"}
    assert {"bus", "sim", "tracking", "control-rate", "distributed", "coverage", "mavlink",
            "camera", "gs", "fleet", "mission", "detector", "detector-latency",
            "detector-real", "detector-pool", "gs-page"} <= names
    for name in names:
        p = bench.choices[name]
        dests = {a.dest for a in p._actions}
        assert {"json", "note", "record_dir"} <= dests, name
        json_flags = [a for a in p._actions if a.dest == "json"]
        assert len(json_flags) == 1 and json_flags[0].help.startswith("print the result record")
        assert p.get_default("func").__code__ is _harness_func_code(), name


def _harness_func_code():
    """The code of the func that harness.register sets (every registered bench shares it)."""
    parser = _toy_parser(_toy_run)
    return parser.parse_args(["bench", "toy"]).func.__code__


def test_helpers():
    assert harness.comma_ints("1, 2,4", "--n", 1, 8, "counts") == [1, 2, 4]
    with pytest.raises(ValueError, match="--n must be comma-separated counts in 1..8"):
        harness.comma_ints("1,9", "--n", 1, 8, "counts")
    assert harness.percentile([0.001, 0.002, 0.003], 50, scale=1e3) == 2.0
    assert harness.percentile([], 50) is None
    s = harness.spread([3.0, float("nan"), 1.0, 2.0])
    assert s == {"median": 2.0, "p99": 3.0, "n": 3}
    assert harness.lookup({"a": {"b": [5, 6]}}, "a.b.1") == 6
    assert harness.lookup({"a": 1}, "a.b") is None


def _record(bench="toy", date="2026-12-24T08:00:00Z", **fig):
    return {"schema": 1, "bench": bench, "command": f"sar bench {bench}", "date": date,
            "duration_s": 1.5, "commit": {"sha": "a" * 40, "dirty": False},
            "machine": {"cpu": "CPU", "cpus": 2, "cpus_usable": 2, "memory_gib": 24,
                        "python": "3.11", "load_1m": 0.5},
            "seeds": [0, 1], "config": {"file": None, "set": ["x.y=1"], "sha256": "0" * 16},
            "args": {}, "note": "n", "headline": {"toy [ms]": 1.0, "not made": None},
            "figures": fig or {"a": {"b": 1, "c": [1, 2]}, "rows": [{"k": 1}]}}


def test_report_renders_every_figure_of_every_record(tmp_path):
    (tmp_path / "toy-1.json").write_text(json.dumps(_record()))
    (tmp_path / "toy-2.json").write_text(json.dumps(_record(date="2026-12-25T08:00:00Z", z=3.14159)))
    (tmp_path / "intro.md").write_text("Hand-written intro.\n")
    page = report.render_dir(tmp_path)
    assert page.startswith("# Measured\n") and "Hand-written intro." in page
    # the headline shows each bench's newest record only
    assert "| toy [ms] | 1.0 | `sar bench toy` | 2026-12-25 |" in page
    assert "| toy [ms] | 1.0 | `sar bench toy` | 2026-12-24 |" not in page
    assert "not made" not in page
    assert "| a.b | 1 |" in page and "| a.c | [1, 2] |" in page and "| rows.0.k | 1 |" in page
    assert "| z | 3.142 |" in page      # floats to 4 significant digits
    assert page.index("2026-12-25T08") < page.index("2026-12-24T08")   # newest first
    assert "- seeds: 0, 1" in page and "--set x.y=1" in page
    assert page == report.render_dir(tmp_path)   # deterministic


def test_report_rejects_a_file_that_is_not_a_record(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps({"figures": {}}))
    with pytest.raises(ValueError, match="not a bench record"):
        report.load_records(tmp_path)


def test_report_check(tmp_path, capsys):
    results, out = tmp_path / "results", tmp_path / "MEASURED.md"
    results.mkdir()
    (results / "toy-1.json").write_text(json.dumps(_record()))
    argv = ["bench", "report", "--results", str(results), "--out", str(out)]
    assert main([*argv, "--check"]) == 1
    assert main(argv) == 0
    assert main([*argv, "--check"]) == 0
    out.write_text(out.read_text() + "typed by hand\n")
    assert main([*argv, "--check"]) == 1


def test_docs_measured_md_is_what_the_committed_records_render():
    """Regenerate and compare: a figure on the page that no record holds, or a record that the
    page does not show, fails here (run `sar bench report`)."""
    assert report.MEASURED_MD.read_text() == report.render_dir(report.RESULTS_DIR)


@pytest.mark.processes   # the record's commit comes from `git`
def test_a_migrated_bench_through_the_cli_writes_its_record(tmp_path, capsys):
    assert main(["bench", "control-rate", "--json", "--record-dir", str(tmp_path)]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["bench"] == "control-rate" and record["command"] == "sar bench control-rate"
    assert set(record["figures"]) == {"sfthosmc", "pid", "smc"}
    assert record["figures"]["sfthosmc"]["update_us"] > 0
    assert record["headline"]["SFTHOSMC law update [us]"] == \
        record["figures"]["sfthosmc"]["update_us"]
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].name.startswith("control-rate-")
    assert json.loads(files[0].read_text()) == record
