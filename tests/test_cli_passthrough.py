"""Commands that pass their arguments on (`sar router`, `sar service`, `sar gs serve|fake-vehicle`)
take the other program's options as typed; argparse alone refused `sar router --listen ...`."""
from __future__ import annotations

import pytest

from sar_app.cli import _parse


def test_router_options_pass_through():
    args = _parse(["router", "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/10.0.0.1:7447"])
    assert args.command == "router"
    assert args.rest == ["--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/10.0.0.1:7447"]
    assert _parse(["router"]).rest == []


def test_service_keeps_its_name_and_passes_the_rest():
    args = _parse(["service", "detector", "--vehicle", "v1", "--set", "run.seed=3"])
    assert args.name == "detector" and args.rest == ["--vehicle", "v1", "--set", "run.seed=3"]
    assert _parse(["gs", "serve", "--set", "run.seed=1"]).rest == ["--set", "run.seed=1"]


def test_other_commands_still_refuse_unknown_options(capsys):
    with pytest.raises(SystemExit):
        _parse(["status", "--listen", "x"])
    assert "unrecognized arguments: --listen" in capsys.readouterr().err
