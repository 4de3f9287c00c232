"""The ground station's API against the attacks of a neighbour that can reach it: development
tokens off loopback, expired and revoked tokens, a refused client hammering the API, plain HTTP
where HTTPS is due. In-process (TestClient, real app, real store) except the HTTPS checks, which
start a real ground-station process with a real uvicorn."""
from __future__ import annotations

import os
import ssl
import subprocess
import sys
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from conftest import REPO, free_port, wait_until
from ground_station.api import create_app
from ground_station.auth import TokenAuth, digest, revoke_in_file
from ground_station.config import GroundStationConfig
from ground_station.station import GroundStation
from sar_app.config import load_config
from services.common.bus import Bus, open_session


def make_station(db_path, *sets) -> GroundStation:
    cfg = load_config(env={}, overrides=['run.clock="wall"', f'ground_station.db_path="{db_path}"',
                                         *sets])
    session = open_session(cfg.bus, mode="peer", listen=[], connect=[])
    return GroundStation(cfg, Bus(cfg, "ground_station", "fleet", session=session))


@pytest.fixture
def open_station(tmp_path):
    made = []

    def make(*sets):
        st = make_station(tmp_path / f"gs{len(made)}.sqlite3", *sets)
        made.append(st)
        return st
    yield make
    for st in made:
        st.close()
        st.bus.close()
        st.bus.session.close()


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def refused_events(client, token: str) -> list[dict]:
    r = client.get("/api/v1/events", params={"limit": 500}, headers=bearer(token))
    assert r.status_code == 200, r.text
    return [e for e in r.json() if e["action"] == "auth.refused"]


def test_dev_tokens_refused_off_loopback_and_the_refusal_audited(open_station, tmp_path):
    tokens = tmp_path / "tokens.txt"
    tokens.write_text(f"operator carol sha256:{digest('carol-secret-1')}\n")
    # a ground station bound to every interface (as in a container), dev tokens left on
    st = open_station('ground_station.host="0.0.0.0"', f'ground_station.tokens_file="{tokens}"',
                      "ground_station.refusal_audit_interval_s=0.001")
    with TestClient(create_app(st)) as c:
        r = c.get("/api/v1/whoami", headers=bearer("dev-operator"))
        assert r.status_code == 401
        assert "development tokens are refused" in r.json()["detail"]
        r = c.post("/api/v1/commands", json={"command": "rtl"}, headers=bearer("dev-operator"))
        assert r.status_code == 401
        assert c.get("/api/v1/whoami", headers=bearer("carol-secret-1")).json()["subject"] \
            == "carol"
        events = refused_events(c, "carol-secret-1")
        assert {e["detail"]["reason"] for e in events} == {"dev-token-off-loopback"}
        assert {e["detail"]["path"] for e in events} == {"/api/v1/whoami", "/api/v1/commands"}
        assert all(e["level"] == "warning" and e["accepted"] is False for e in events)
    # the same on loopback: the development tokens are honoured
    st = open_station()
    with TestClient(create_app(st)) as c:
        assert c.get("/api/v1/whoami", headers=bearer("dev-operator")).json()["role"] \
            == "operator"


def test_refusals_are_rate_limited_per_client_and_reason(open_station):
    st = open_station("ground_station.refusal_audit_interval_s=60")
    with TestClient(create_app(st)) as c:
        # the stream refuses like the API, audited too
        with pytest.raises(Exception):
            with c.websocket_connect("/api/v1/stream?token=guess-001") as ws:
                ws.receive_json()
        for _ in range(50):   # the same client and reason: folded into that entry
            assert c.get("/api/v1/whoami", headers=bearer("guess-000")).status_code == 401
        assert c.get("/api/v1/whoami").status_code == 401                 # another reason
        assert c.post("/api/v1/commands", json={"command": "rtl"},
                      headers=bearer("dev-viewer")).status_code == 403    # a viewer commanding
        events = refused_events(c, "dev-viewer")
        assert sorted(e["detail"]["reason"] for e in events) == ["forbidden", "missing",
                                                                  "unknown"]
        by_reason = {e["detail"]["reason"]: e for e in events}
        assert by_reason["unknown"]["detail"]["method"] == "WEBSOCKET"
        assert by_reason["forbidden"]["actor"] == "dev-viewer"


def test_expired_tokens_are_refused():
    now = [1_000_000.0]
    cfg = GroundStationConfig(dev_tokens=False, tokens=[
        {"token": "short-lived-1", "role": "operator", "subject": "dave",
         "expires": "1970-01-12T13:46:50Z"}])          # epoch 1_000_010
    auth = TokenAuth(cfg, clock=lambda: now[0])
    assert auth.check("short-lived-1").principal.subject == "dave"
    now[0] += 10
    v = auth.check("short-lived-1")
    assert v.principal is None and v.reason == "expired"
    with pytest.raises(ValueError, match="ISO 8601"):
        GroundStationConfig(tokens=[{"token": "x" * 8, "subject": "e", "expires": "soon"}])


@pytest.mark.processes
def test_minted_expiry_revocation_and_reload_without_restart(tmp_path):
    f = tmp_path / "tokens.txt"

    def sar(*args) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "sar_app.cli", "gs", *args], cwd=REPO,
                              capture_output=True, text=True, timeout=60)

    alice = sar("token", "--role", "operator", "--subject", "alice", "--file", str(f)).stdout.strip()
    brief = sar("token", "--subject", "bob", "--file", str(f), "--expires", "1h")
    assert brief.returncode == 0, brief.stderr
    bob = brief.stdout.strip()
    assert "expires=" in f.read_text()
    auth = TokenAuth(GroundStationConfig(tokens_file=str(f), dev_tokens=False))
    assert auth.lookup(alice).subject == "alice" and auth.lookup(bob).subject == "bob"
    expiry = auth._file_grants[digest(bob)].expires
    assert 3500 < expiry - time.time() <= 3600

    # revoked in the file: refused within seconds, no restart
    r = sar("revoke", "--file", str(f), "--subject", "alice")
    assert r.returncode == 0 and "revoked 1" in r.stderr
    assert wait_until(lambda: auth.check(alice).reason == "unknown", timeout=5)
    assert auth.lookup(bob).subject == "bob"
    # a token minted meanwhile works without a restart
    carol = sar("token", "--subject", "carol", "--file", str(f)).stdout.strip()
    assert wait_until(lambda: auth.lookup(carol) is not None, timeout=5)
    # a file broken by an edit keeps the last good set (and says so in the log)
    with f.open("a") as fh:
        fh.write("admin mallory abc\n")
    time.sleep(1.2)
    assert auth.lookup(carol).subject == "carol" and auth.check(alice).reason == "unknown"
    assert sar("revoke", "--file", str(f), "--subject", "nobody").returncode == 1
    assert revoke_in_file(f, token=bob) == 1


# ------------------------------------------------------------------------------ HTTPS
def start_gs(tmp_path, *sets) -> tuple[subprocess.Popen, int]:
    port = free_port()
    cfg = load_config(env={}, overrides=[
        'run.clock="wall"', 'bus.mode="peer"', "bus.connect=[]", "bus.listen=[]",
        f'ground_station.db_path="{tmp_path / "gs.sqlite3"}"', f"ground_station.port={port}",
        *sets])
    env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
    env["SAR_CONFIG_JSON"] = cfg.model_dump_json()
    proc = subprocess.Popen([sys.executable, "-m", "sar_app.service", "ground_station.service",
                             "--vehicle", "fleet"], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return proc, port


def stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        _, err = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return err


@pytest.mark.processes
def test_https_with_sar_certs_and_no_plain_http(tmp_path):
    from sar_app.certs import make_dev_certs
    ids = tmp_path / "identities"
    make_dev_certs(tmp_path / "certs", identities_dir=ids, identities=["ground_station"])
    bundle = ids / "ground_station"
    proc, port = start_gs(tmp_path, 'ground_station.https="on"',
                          f'ground_station.tls_cert_file="{bundle / "https.pem"}"',
                          f'ground_station.tls_key_file="{bundle / "https-key.pem"}"')
    try:
        url = f"https://127.0.0.1:{port}/api/v1/health"
        trust = ssl.create_default_context(cafile=str(bundle / "ca.pem"))

        def up() -> bool:
            try:
                return httpx.get(url, verify=trust, timeout=2).status_code == 200
            except httpx.HTTPError:
                assert proc.poll() is None, stop(proc)
                return False
        assert wait_until(up, timeout=60, step=0.3)
        # the certificate is checked: a client that does not trust the CA is refused
        with pytest.raises(httpx.ConnectError):
            httpx.get(url, timeout=5)
        # and nothing answers in clear text
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=5)
    finally:
        stop(proc)


@pytest.mark.processes
def test_off_loopback_without_certificates_refuses_to_start(tmp_path):
    proc, _ = start_gs(tmp_path, 'ground_station.host="0.0.0.0"',
                       f'ground_station.tls_cert_file="{tmp_path / "none.pem"}"')
    proc.wait(timeout=60)
    err = stop(proc)
    assert proc.returncode == 2, err
    assert "serves HTTPS because it is bound to 0.0.0.0" in err and "sar certs" in err
