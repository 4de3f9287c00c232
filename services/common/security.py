"""Zenoh security profiles: TLS, mutual TLS, user/password authentication, access control.

One `[bus.security]` table (SecurityConfig) selects a profile; `apply_security()` turns it into
zenoh config keys for a client/peer session or for the router (services.common.bus calls it for
every session it opens); sar_app/router_configs.py writes the same settings as a zenohd JSON5
file for the docker-compose router (deploy/zenoh/router-<profile>.json5, kept equal by a test)
and generates the ACL.

Profiles (zenoh 1.x keys in brackets):
  none      plain TCP, no authentication (a single trusted machine, `sar up`).
  tls       TLS links; clients verify the router's certificate against the CA
            [transport/link/tls/root_ca_certificate, listen_certificate, listen_private_key].
  mtls      TLS both ways: the router also demands a client certificate signed by the CA
            [transport/link/tls/enable_mtls, connect_certificate, connect_private_key].
  userpass  user/password login: the router holds a `user:password` dictionary, each client
            logs in with its own name (the service name unless `user` is set)
            [transport/auth/usrpwd/user, password, dictionary_file].
  acl       userpass plus the router's access control, deny by default, allow rules generated
            from the topic catalog (services.common.topics): each service may put only the keys
            it is the catalog's publisher of (plus its own health key and fleet events); every
            authenticated service may subscribe, query and hold liveliness tokens under sar/**.
            So the detector publishes detections but never mission commands; only the ground
            station (and the planner, for autopilot commands) publish commands [access_control].
`tls = true` adds TLS links to userpass/acl (credentials are challenge-response, never sent in
clear, but data is: use it on any shared radio link).

Zenoh reports a refused login or a refused certificate only as a connect timeout; bus.open_session
turns that into "authentication failed or router unreachable" naming the endpoint.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

PROFILES = ("none", "tls", "mtls", "userpass", "acl")
# Who uses the CLI tools (sar status/echo/record) under acl: may read everything, publish nothing.
OPERATOR_USER = "operator"


class SecurityConfig(BaseModel):
    """How sessions authenticate and encrypt (`[bus.security]`, SAR_BUS__SECURITY__<FIELD>)."""
    model_config = ConfigDict(extra="forbid")
    profile: Literal["none", "tls", "mtls", "userpass", "acl"] = "none"
    tls: bool = Field(False, description="also use TLS links with userpass/acl (implied by "
                      "tls/mtls)")
    certs_dir: str = Field("deploy/certs", description="where `sar certs` wrote the files below")
    ca_file: str = Field("", description="CA certificate (default <certs_dir>/ca.pem)")
    cert_file: str = Field("", description="this process's certificate (default router.pem "
                           "for the router, client.pem otherwise)")
    key_file: str = Field("", description="its private key (default router-key.pem / "
                          "client-key.pem)")
    verify_name: bool = Field(True, description="clients check the router's name against its "
                              "certificate's SANs")
    user: str = Field("", description="login name (default: the service's name, `operator` "
                      "for CLI tools)")
    password: str = Field("", description="login password (default: looked up for the user "
                          "in credentials_file)")
    credentials_file: str = Field("deploy/secrets/users.txt", description="`user:password` "
                                  "lines: the router's dictionary, and where clients look up "
                                  "their password when `password` is empty")
    acl_default: Literal["deny", "allow"] = "deny"

    @property
    def uses_tls(self) -> bool:
        return self.profile in ("tls", "mtls") or (self.tls and self.profile != "none")

    @property
    def uses_login(self) -> bool:
        return self.profile in ("userpass", "acl")


def _path(sec: SecurityConfig, explicit: str, default_name: str) -> str:
    return explicit or str(Path(sec.certs_dir) / default_name)


def read_credentials(path: str | Path) -> dict[str, str]:
    """Parse a zenoh usrpwd dictionary (`user:password` per line; zenoh allows no comments)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"credentials file not found: {p} (make one with `sar certs`)")
    out: dict[str, str] = {}
    for n, line in enumerate(p.read_text().splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw:
            raise ValueError(f"{p}:{n}: expected user:password")
        out[user] = pw
    return out


def _require_file(path: str, what: str) -> str:
    if not Path(path).is_file():
        raise ValueError(f"security: {what} {path} not found (make development certificates "
                         f"with `sar certs --out {Path(path).parent}`)")
    return str(Path(path).resolve())


def check_endpoints(sec: SecurityConfig, endpoints: list[str], role: str) -> None:
    """TLS profiles need tls/ endpoints (and non-TLS ones must not be tls/): say so plainly
    rather than let zenoh time out."""
    for ep in endpoints:
        proto = ep.split("/", 1)[0]
        if sec.uses_tls and proto != "tls":
            raise ValueError(f"security profile {sec.profile!r} uses TLS but {role} endpoint "
                             f"{ep!r} is not tls/HOST:PORT")
        if not sec.uses_tls and proto == "tls":
            raise ValueError(f"{role} endpoint {ep!r} is TLS but security profile "
                             f"{sec.profile!r} has no certificates (use profile tls or mtls, "
                             f"or set bus.security.tls=true)")


def security_settings(sec: SecurityConfig, mode: str, user: str | None = None,
                      access_control: dict | None = None) -> dict:
    """zenoh config key -> value for this profile and session mode. A router under the acl
    profile takes its `access_control` rules from the caller (sar_app.router_configs.acl_rules,
    generated from the topic catalog and the launcher's services)."""
    out: dict = {}
    if sec.profile == "none":
        return out
    router = mode == "router"
    if sec.uses_tls:
        t = "transport/link/tls/"
        out[t + "root_ca_certificate"] = _require_file(_path(sec, sec.ca_file, "ca.pem"), "CA")
        if router:
            out[t + "listen_certificate"] = _require_file(
                _path(sec, sec.cert_file, "router.pem"), "router certificate")
            out[t + "listen_private_key"] = _require_file(
                _path(sec, sec.key_file, "router-key.pem"), "router key")
        else:
            out[t + "verify_name_on_connect"] = bool(sec.verify_name)
        if sec.profile == "mtls":
            out[t + "enable_mtls"] = True
            if not router:  # a connecting side presents its certificate only with mTLS on
                out[t + "connect_certificate"] = _require_file(
                    _path(sec, sec.cert_file, "client.pem"), "client certificate")
                out[t + "connect_private_key"] = _require_file(
                    _path(sec, sec.key_file, "client-key.pem"), "client key")
    if sec.uses_login:
        a = "transport/auth/usrpwd/"
        if router:
            out[a + "dictionary_file"] = _require_file(sec.credentials_file, "credentials file")
        else:
            name = sec.user or user or OPERATOR_USER
            pw = sec.password
            if not pw:
                pw = read_credentials(sec.credentials_file).get(name, "")
                if not pw:
                    raise ValueError(f"security: no password for user {name!r} (set "
                                     f"bus.security.password or add it to "
                                     f"{sec.credentials_file})")
            out[a + "user"] = name
            out[a + "password"] = pw
    if sec.profile == "acl" and router:
        if access_control is None:
            raise ValueError("security: a router under the acl profile needs its access_control "
                             "rules (sar_app.router_configs.acl_rules)")
        out["access_control"] = access_control
    return out


def apply_security(conf, sec: SecurityConfig, mode: str, user: str | None = None,
                   access_control: dict | None = None) -> None:
    """Insert the profile's keys into a zenoh.Config."""
    for key, value in security_settings(sec, mode, user, access_control).items():
        conf.insert_json5(key, json.dumps(value))
