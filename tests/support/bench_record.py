"""One `sar bench NAME ... --json --record-dir DIR` run through the CLI, its record checked for
the shape the bench harness (sar_app/bench/harness.py) gives every bench."""
from __future__ import annotations

import json
from pathlib import Path

from sar_app.cli import main

RECORD_FIELDS = {"schema", "bench", "command", "date", "duration_s", "commit", "machine",
                 "seeds", "config", "args", "note", "headline", "figures"}


def bench_record(capsys, record_dir: Path, name: str, *argv: str) -> dict:
    """The record the run printed: the same as the one file it wrote to record_dir, with every
    field of a record, and `sar bench report`'s figures under `figures`."""
    assert main(["bench", name, *argv, "--json", "--record-dir", str(record_dir)]) == 0
    record = json.loads(capsys.readouterr().out)
    files = list(Path(record_dir).glob(f"{name}-*.json"))
    assert len(files) == 1, files
    assert json.loads(files[0].read_text()) == record
    assert set(record) == RECORD_FIELDS
    assert record["bench"] == name and record["command"].startswith(f"sar bench {name}")
    assert record["duration_s"] >= 0 and record["date"].endswith("Z")
    assert not {"json", "note", "record_dir"} & set(record["args"])
    assert isinstance(record["figures"], dict) and record["figures"]
    return record
