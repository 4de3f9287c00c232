"""Zenoh security profiles with real sessions over loopback: TLS with `sar certs` certificates,
mutual TLS, user/password login, and the catalog-derived ACL shipped in deploy/zenoh/.

Each refused connection costs bus.connect_timeout_ms (set to 1.5 s here): zenoh reports a
refused login or certificate only as a connect timeout.
"""
from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest
from cryptography import x509

from conftest import REPO, free_port, wait_until
from sar_app import router_configs
from services.common import security
from services.common.bus import Bus, open_session
from sar_app.certs import make_dev_certs
from sar_app.config import load_config
from services.common.messages import DetectionBatchMsg, MissionCommandMsg

pytestmark = pytest.mark.processes  # starts OS processes (tests/conftest.py checks)

TIMEOUT_MS = 1500


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    make_dev_certs(out)
    return out


@pytest.fixture(scope="module")
def creds(tmp_path_factory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("secrets") / "users.txt"
    users = router_configs.make_dev_credentials(path)
    return path, users


def sec_config(endpoint: str, profile: str, certs_dir: Path | None = None,
               credentials: Path | None = None, **sec):
    sets = [f'bus.connect=["{endpoint}"]', f'bus.router_listen=["{endpoint}"]',
            f"bus.connect_timeout_ms={TIMEOUT_MS}", f'bus.security.profile="{profile}"']
    if certs_dir:
        sets.append(f'bus.security.certs_dir="{certs_dir}"')
    if credentials:
        sets.append(f'bus.security.credentials_file="{credentials}"')
    sets += [f'bus.security.{k}={json.dumps(v)}' for k, v in sec.items()]
    return load_config(overrides=sets, env={})


def open_router(cfg):
    """A router session as sar_app.router opens one (with the generated ACL under acl)."""
    return open_session(cfg.bus, mode="router", listen=cfg.bus.router_listen, connect=[],
                        access_control=router_configs.acl_for(cfg.bus.security))


def pubsub_works(a, b, key="sar/v0/probe") -> bool:
    got = []
    sub = b.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    time.sleep(0.2)
    ok = wait_until(lambda: (a.put(key, b"x"), bool(got))[1], timeout=3, step=0.1)
    sub.undeclare()
    return ok


# ------------------------------------------------------------------------------ certificates
def test_dev_certs_chain_and_names(certs, tmp_path):
    ca = x509.load_pem_x509_certificate((certs / "ca.pem").read_bytes())
    for name in ("router.pem", "client.pem"):
        leaf = x509.load_pem_x509_certificate((certs / name).read_bytes())
        leaf.verify_directly_issued_by(ca)  # raises if not signed by the CA
        san = leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "zenoh" in san.get_values_for_type(x509.DNSName)
        assert "localhost" in san.get_values_for_type(x509.DNSName)
        assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1"}
    assert (certs / "router-key.pem").stat().st_mode & 0o077 == 0  # keys private to the owner
    with pytest.raises(ValueError, match="already holds"):
        make_dev_certs(certs)
    with pytest.raises(ValueError, match="at least 1 day"):
        make_dev_certs(tmp_path, days=0)


def test_sar_certs_command(tmp_path):
    from sar_app.cli import main
    out, cred, ids = tmp_path / "c", tmp_path / "s" / "users.txt", tmp_path / "ids"
    assert main(["certs", "--out", str(out), "--credentials", str(cred),
                 "--identities", str(ids), "--vehicles", "2"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["ca.pem", "ca-key.pem", "router.pem", "router-key.pem", "client.pem", "client-key.pem"])
    users = security.read_credentials(cred)
    assert {"detector.v0", "detector.v1", "sim.v1", "coordinator", "ground_station",
            "operator"} <= set(users)
    assert "detector.v2" not in users and "detector" not in users
    assert len(set(users.values())) == len(users)  # every identity has its own password
    # one bundle per identity: its own certificate (CN = identity), the CA, its own login
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    for ident in ("detector.v0", "sim.v1", "coordinator", "operator"):
        d = ids / ident
        assert sorted(p.name for p in d.iterdir()) == [
            "ca.pem", "client-key.pem", "client.pem", "credentials.txt"]
        leaf = x509.load_pem_x509_certificate((d / "client.pem").read_bytes())
        leaf.verify_directly_issued_by(ca)
        cn = leaf.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
        assert cn == ident
        assert security.read_credentials(d / "credentials.txt") == {ident: users[ident]}
        for secret in ("client-key.pem", "credentials.txt"):
            assert (d / secret).stat().st_mode & 0o077 == 0
    gs = ids / "ground_station"   # also the API's HTTPS certificate and its tokens file
    assert {"https.pem", "https-key.pem", "tokens.txt"} <= {p.name for p in gs.iterdir()}
    https = x509.load_pem_x509_certificate((gs / "https.pem").read_bytes())
    assert x509.oid.ExtendedKeyUsageOID.SERVER_AUTH in https.extensions.get_extension_for_class(
        x509.ExtendedKeyUsage).value
    router = ids / "router"
    assert sorted(p.name for p in router.iterdir()) == [
        "ca.pem", "router-key.pem", "router.pem", "users.txt"]
    assert security.read_credentials(router / "users.txt") == users
    assert not list(ids.rglob("ca-key.pem"))  # the CA key is mounted nowhere
    with pytest.raises(ValueError, match="already holds"):
        make_dev_certs(out, identities_dir=ids, identities=["x.v0"])


# ------------------------------------------------------------------------------ TLS / mTLS
def test_tls_with_generated_certificates(certs):
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = sec_config(ep, "tls", certs)
    router = open_router(cfg)
    try:
        a = open_session(cfg.bus, mode="client")
        b = open_session(cfg.bus, mode="client")
        assert pubsub_works(a, b)
        # a client that does not trust the CA (another CA) is refused, with the project's error
        other = certs.parent / "other-ca"
        make_dev_certs(other)
        bad = sec_config(ep, "tls", other)
        t0 = time.monotonic()
        with pytest.raises(ConnectionError, match=re.escape(ep) + ".*authentication failed or "
                           "router unreachable"):
            open_session(bad.bus, mode="client")
        assert time.monotonic() - t0 < TIMEOUT_MS / 1000 + 3
        a.close()
        b.close()
    finally:
        router.close()


def test_mtls_rejects_client_without_certificate(certs):
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = sec_config(ep, "mtls", certs)
    router = open_router(cfg)
    try:
        a = open_session(cfg.bus, mode="client")
        b = open_session(cfg.bus, mode="client")
        assert pubsub_works(a, b)
        a.close()
        b.close()
        no_cert = sec_config(ep, "tls", certs)  # trusts the router but presents no certificate
        with pytest.raises(ConnectionError, match="authentication failed or router unreachable"):
            open_session(no_cert.bus, mode="client")
    finally:
        router.close()


def test_tls_profile_needs_tls_endpoints(certs):
    cfg = sec_config("tcp/127.0.0.1:7447", "tls", certs)
    with pytest.raises(ValueError, match="is not tls/HOST:PORT"):
        open_session(cfg.bus, mode="client")
    cfg = sec_config("tls/127.0.0.1:7447", "tls", certs / "missing",
                     identities_dir=str(certs / "missing-identities"))
    with pytest.raises(ValueError, match="CA .* not found.*sar certs"):
        open_session(cfg.bus, mode="client")


# ------------------------------------------------------------------------------ user/password
def test_userpass_refuses_client_without_credentials(creds, tmp_path):
    path, users = creds
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(sec_config(ep, "userpass", credentials=path))
    try:
        ok = Bus(sec_config(ep, "userpass", credentials=path), "coordinator", health=False)
        ok.close()
        # no credentials at all: a session without the profile
        plain = load_config(overrides=[f'bus.connect=["{ep}"]',
                                       f"bus.connect_timeout_ms={TIMEOUT_MS}"], env={})
        t0 = time.monotonic()
        with pytest.raises(ConnectionError) as err:
            open_session(plain.bus, mode="client")
        assert "authentication failed or router unreachable" in str(err.value)
        assert ep in str(err.value)
        assert time.monotonic() - t0 < TIMEOUT_MS / 1000 + 3  # ends, does not retry forever
        # a wrong password
        wrong = sec_config(ep, "userpass", credentials=path, user="coordinator", password="nope")
        with pytest.raises(ConnectionError, match="authentication failed"):
            open_session(wrong.bus, mode="client")
        # a user the dictionary does not know is caught before connecting
        with pytest.raises(ValueError, match="no password for user 'stranger'"):
            open_session(sec_config(ep, "userpass", credentials=path, user="stranger").bus,
                         mode="client")
    finally:
        router.close()


def test_service_exits_with_auth_error_message(creds):
    """A real service process given no password exits (code 3) and logs the project's error."""
    import os
    import subprocess
    import sys
    path, _ = creds
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(sec_config(ep, "userpass", credentials=path))
    try:
        child_cfg = load_config(overrides=[f'bus.connect=["{ep}"]',
                                           f"bus.connect_timeout_ms={TIMEOUT_MS}"], env={})
        code = ("import sys; from sar_app.service import service_main; "
                "sys.exit(service_main('tests.support.probe_service', ['--vehicle', 'v0']))")
        env = {k: v for k, v in os.environ.items() if not k.startswith("SAR_")}
        env["SAR_CONFIG_JSON"] = child_cfg.model_dump_json()
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode == 3, proc.stderr
        assert "authentication failed or router unreachable" in proc.stderr
        assert ep in proc.stderr
        assert time.monotonic() - t0 < 15
    finally:
        router.close()


# ------------------------------------------------------------------------------ ACL
def shipped_router_config(profile: str, certs: Path | None, credentials: Path | None,
                          endpoint: str) -> dict:
    """deploy/zenoh/router-<profile>.json5 (what zenohd runs in docker-compose) with its
    container paths pointed at this test's files and its listen endpoint at a free port."""
    text = (REPO / "deploy" / "zenoh" / f"router-{profile}.json5").read_text()
    conf = json.loads("\n".join(line for line in text.splitlines()
                                if not line.lstrip().startswith("//")))
    conf["listen"]["endpoints"] = [endpoint]
    conf.pop("plugins", None)  # the REST plugin is zenohd's (container healthcheck)
    tr = conf["transport"]
    if credentials and "auth" in tr:
        tr["auth"]["usrpwd"]["dictionary_file"] = str(credentials)
    if certs and "tls" in tr["link"]:
        for k, v in tr["link"]["tls"].items():
            if isinstance(v, str):
                tr["link"]["tls"][k] = v.replace(router_configs.CONTAINER_CERTS, str(certs))
    return conf


def open_router_from(conf: dict):
    import zenoh
    c = zenoh.Config()
    for key, value in conf.items():
        c.insert_json5(key, json.dumps(value))
    c.insert_json5("connect/endpoints", "[]")
    return zenoh.open(c)


def refused_attacks(cfg) -> None:
    """The attacks a compromised vehicle service could try through the router, each beside
    the allowed action that proves the path works. `cfg`: the security profile under test,
    with every identity able to log in."""
    from sar_app.certs import health_check
    buses = []
    try:
        detector = Bus(cfg, "detector", "v0")
        planner = Bus(cfg, "coordinator", "fleet")
        gs = Bus(cfg, "ground_station", "fleet")
        buses += [detector, planner, gs]
        got: dict[str, list] = {"detections": [], "commands": []}
        gs.subscribe_topic("detections", lambda k, m: got["detections"].append(k))
        planner.subscribe_topic("mission/command", lambda k, m: got["commands"].append(m))
        time.sleep(0.3)

        # allowed: v0's detector publishes v0's detections (catalog publisher, own vehicle)
        assert wait_until(lambda: (detector.publish("detections", DetectionBatchMsg(frame_id=7)),
                                   bool(got["detections"]))[1], timeout=3, step=0.1)
        # denied: v0's detector publishing as v1, and a mission command
        got["detections"].clear()
        for _ in range(10):
            detector.publish("detections", DetectionBatchMsg(frame_id=8), vehicle="v1")
            detector.publish("mission/command", MissionCommandMsg(command="abort",
                                                                  issued_by="detector"))
        detector.publish("detections", DetectionBatchMsg(frame_id=9))  # a marker after them
        assert wait_until(lambda: "sar/v0/detections" in got["detections"], timeout=3)
        assert "sar/v1/detections" not in got["detections"]
        assert got["commands"] == []
        # allowed: the ground station's command
        gs.publish("mission/command", MissionCommandMsg(command="start", issued_by="gs"))
        assert wait_until(lambda: bool(got["commands"]), timeout=3)
        assert [c.issued_by for c in got["commands"]] == ["gs"]

        # presence: the detector's own token is seen, a token it fakes for v1 is not
        fake = detector.session.liveliness().declare_token("sar/v1/alive/detector")
        time.sleep(0.3)
        assert health_check(cfg, "detector", "v0")["alive"] is True
        assert health_check(cfg, "detector", "v1")["alive"] is False
        assert health_check(cfg, "controller", "v0")["alive"] is False
        fake.undeclare()

        # answering for another service: a queryable on the sim's world truth stays silent
        forged = detector.session.declare_queryable(
            "sar/fleet/world/truth", lambda q: q.reply("sar/fleet/world/truth", b"forged"))
        time.sleep(0.3)
        replies = [r for r in planner.session.get("sar/fleet/world/truth", timeout=1.0)
                   if r.ok is not None]
        assert replies == []
        forged.undeclare()
    finally:
        for b in buses:
            b.close()


def test_acl_refuses_cross_vehicle_and_command_attacks(creds):
    path, _ = creds
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router_from(shipped_router_config("acl", None, path, ep))
    try:
        refused_attacks(sec_config(ep, "acl", credentials=path))
    finally:
        router.close()


@pytest.fixture(scope="module")
def identities(tmp_path_factory, creds) -> tuple[Path, Path]:
    """`sar certs` output with one bundle per identity of vehicles v0, v1."""
    from services.common.topics import vehicle_ids
    certs_dir = tmp_path_factory.mktemp("id-certs")
    ids = certs_dir / "identities"
    names = [i for i, _, _ in router_configs.identities(vehicle_ids(2))] + ["operator"]
    make_dev_certs(certs_dir, identities_dir=ids, identities=names, credentials=creds[1])
    return certs_dir, ids


def test_mtls_acl_names_sessions_by_certificate(identities):
    """mtls-acl (the shipped zenohd file): the router knows each session by its certificate's
    common name; the same attacks are refused; the shared operator certificate may not speak
    as a detector; a client without a certificate does not get in."""
    certs_dir, ids = identities
    ep = f"tls/127.0.0.1:{free_port()}"
    router = open_router_from(shipped_router_config("mtls-acl", ids / "router", None, ep))
    try:
        cfg = sec_config(ep, "mtls-acl", certs_dir, identities_dir=str(ids))
        refused_attacks(cfg)
        # a session with another identity's certificate is that identity, whatever it says:
        # operator's certificate publishing "its" detections is refused
        op = sec_config(ep, "mtls-acl", certs_dir, identities_dir=str(ids), user="operator")
        watcher = Bus(cfg, "ground_station", "fleet", health=False)
        seen = []
        watcher.session.declare_subscriber("sar/v0/detections", lambda smp: seen.append(1))
        impostor = open_session(op.bus, mode="client")
        for _ in range(10):
            impostor.put("sar/v0/detections", b"x")
        time.sleep(0.8)
        assert seen == []
        impostor.close()
        watcher.close()
        # a missing identity bundle is a clear error, not a silent fall-back to client.pem
        with pytest.raises(ValueError, match="client certificate of 'detector.v7'"):
            Bus(cfg, "detector", "v7")
        with pytest.raises(ConnectionError, match="authentication failed"):
            open_session(sec_config(ep, "tls", certs_dir).bus, mode="client")
    finally:
        router.close()


def test_acl_rules_follow_the_catalog():
    acl = router_configs.acl_rules()
    rules = {r["id"]: r for r in acl["rules"]}
    assert "sar/fleet/mission/command" in rules["say-ground_station"]["key_exprs"]
    assert "sar/v1/autopilot/command" in rules["say-executor.v1"]["key_exprs"]
    assert "sar/v1/reference" in rules["say-executor.v1"]["key_exprs"]
    assert "sar/v1/detections" in rules["say-detector.v1"]["key_exprs"]
    # the ground is in no vehicle's control path: neither the coordinator nor the ground
    # station may put a reference; the coordinator orders executors, nothing faster
    for ground in ("coordinator", "ground_station"):
        keys = rules[f"say-{ground}"]["key_exprs"]
        assert not any(k.endswith("/reference") or "setpoint" in k for k in keys), keys
    assert "sar/*/executor/command" in rules["say-coordinator"]["key_exprs"]
    for svc in ("sim", "mavlink_gateway", "controller", "detector", "executor"):
        for v in ("v0", "v1", "v2"):
            keys = rules[f"say-{svc}.{v}"]["key_exprs"]
            assert not any("mission/command" in k for k in keys)
            if svc != "executor":
                assert not any("autopilot/command" in k for k in keys)
            # its own vehicle only: no wildcard, no other vehicle
            assert all(k.startswith((f"sar/{v}/", "sar/fleet/")) for k in keys), keys
            alive = rules[f"alive-{svc}.{v}"]["key_exprs"]
            # its token, and its durable publishers' (zenoh.ext) under its own keys
            assert alive[0] == f"sar/{v}/alive/{svc}", alive
            assert all(k.endswith("/@adv/pub/**") and k.startswith((f"sar/{v}/", "sar/fleet/"))
                       for k in alive[1:]), alive
    assert acl["default_permission"] == "deny"
    by_cn = router_configs.acl_for(security.SecurityConfig(profile="mtls-acl"))
    assert {"id": "detector.v0", "cert_common_names": ["detector.v0"]} in by_cn["subjects"]


def test_shipped_router_configs_match_generator():
    for profile in security.PROFILES:
        shipped = (REPO / "deploy" / "zenoh" / f"router-{profile}.json5").read_text()
        assert shipped == router_configs.router_config_text(profile), (
            f"deploy/zenoh/router-{profile}.json5 is stale: run "
            f"`sar security router-config --out deploy/zenoh`")


def test_client_reconnects_after_router_restart():
    """The bounded first-connect timeout must not cost reconnection to a restarted router."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(overrides=[f'bus.connect=["{ep}"]', f'bus.router_listen=["{ep}"]',
                                 f"bus.connect_timeout_ms={TIMEOUT_MS}"], env={})
    router = open_router(cfg)
    a = open_session(cfg.bus, mode="client")
    b = open_session(cfg.bus, mode="client")
    try:
        assert pubsub_works(a, b)
        router.close()
        time.sleep(TIMEOUT_MS / 1000 + 1.0)  # longer than the first-connect timeout
        router = open_router(cfg)
        got = []
        b.declare_subscriber("sar/v0/after", lambda s: got.append(1))
        assert wait_until(lambda: (a.put("sar/v0/after", b"x"), bool(got))[1], timeout=12,
                          step=0.2)
    finally:
        a.close()
        b.close()
        router.close()


def test_userpass_over_tls(certs, creds):
    path, _ = creds
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = sec_config(ep, "userpass", certs, path, tls=True)
    router = open_router(cfg)
    try:
        a = Bus(cfg, "coordinator", health=False, liveliness=False)
        b = Bus(cfg, "ground_station", health=False, liveliness=False)
        assert pubsub_works(a.session, b.session)
        a.close()
        b.close()
        tls_only = sec_config(ep, "tls", certs)  # right CA, no login
        with pytest.raises(ConnectionError, match="authentication failed"):
            open_session(tls_only.bus, mode="client")
    finally:
        router.close()
