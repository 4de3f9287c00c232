"""Tokens: minted by `sar gs token` into a tokens file (digest only), looked up with roles;
dev tokens only when enabled; a malformed tokens file is a clear error."""
from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import REPO
from ground_station.auth import TokenAuth, digest
from ground_station.config import GroundStationConfig

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)


def test_minted_token_in_file_has_role_and_secret_is_not_stored(tmp_path):
    f = tmp_path / "tokens.txt"
    out = subprocess.run([sys.executable, "-m", "sar_app.cli", "gs", "token", "--role",
                          "operator", "--subject", "alice", "--file", str(f)], cwd=REPO,
                         capture_output=True, text=True, check=True)
    token = out.stdout.strip()
    assert token.startswith("sar_") and len(token) > 20
    text = f.read_text()
    assert token not in text and f"operator alice sha256:{digest(token)}" in text
    auth = TokenAuth(GroundStationConfig(tokens_file=str(f), dev_tokens=False))
    p = auth.lookup(token)
    assert p.subject == "alice" and p.has("operator") and p.has("viewer")
    assert auth.lookup("dev-operator") is None      # dev tokens off
    assert auth.lookup(token + "x") is None and auth.lookup("") is None


def test_config_tokens_and_dev_defaults():
    cfg = GroundStationConfig(tokens=[{"token": "viewer-secret-1", "role": "viewer",
                                       "subject": "bob"}])
    auth = TokenAuth(cfg)
    bob = auth.lookup("viewer-secret-1")
    assert bob.subject == "bob" and not bob.has("operator")
    assert auth.lookup("dev-operator").has("operator")
    assert not auth.lookup("dev-viewer").has("operator")


def test_bad_tokens_file_is_a_clear_error(tmp_path):
    f = tmp_path / "tokens.txt"
    f.write_text("admin root abcdef\n")
    with pytest.raises(ValueError, match="tokens.txt:1: expected 'viewer|operator"):
        TokenAuth(GroundStationConfig(tokens_file=str(f)))
    with pytest.raises(ValueError, match="not found"):
        TokenAuth(GroundStationConfig(tokens_file=str(tmp_path / "missing")))
