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
            from the topic catalog (services.common.topics) per identity: each service of each
            vehicle may put only the keys it is the catalog's publisher of *for its own vehicle*
            (fleet services: their fleet topics and every vehicle's), plus its own health key,
            and may hold only its own liveliness token and answer queries only on its own keys;
            every authenticated identity may subscribe and query under sar/**. So v0's detector
            publishes sar/v0/detections but neither sar/v1/detections, nor mission commands, nor
            v1's presence [access_control].
  mtls-acl  the same rules with mutual TLS instead of passwords: the router names each session
            by its certificate's common name (the identity), one certificate per service and
            vehicle from `sar certs` [access_control subjects cert_common_names].
`tls = true` adds TLS links to userpass/acl (credentials are challenge-response, never sent in
clear, but data is: use it on any shared radio link).

Identities: a per-vehicle service authenticates as `<service>.<vehicle>` (`detector.v0`), a
fleet-level one as `<service>` (`planner`), the CLI tools as `operator`. `sar certs` writes one
bundle per identity, `<identities_dir>/<identity>/` = ca.pem, client.pem + client-key.pem (CN =
the identity), credentials.txt (its own `user:password` line only), and the router's bundle
`<identities_dir>/router/` (router certificate and the whole dictionary). A container mounts
only its own bundle (docker-compose.yml).

Zenoh reports a refused login or a refused certificate only as a connect timeout; bus.open_session
turns that into "authentication failed or router unreachable" naming the endpoint.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

PROFILES = ("none", "tls", "mtls", "userpass", "acl", "mtls-acl")
# Who uses the CLI tools (sar status/echo/record) under acl: may read everything, publish nothing.
OPERATOR_USER = "operator"
ROUTER_IDENTITY = "router"


def identity(service: str, vehicle: str) -> str:
    """The name a service process authenticates as (login name, certificate common name)."""
    return service if not vehicle or vehicle == "fleet" else f"{service}.{vehicle}"


class SecurityConfig(BaseModel):
    """How sessions authenticate and encrypt (`[bus.security]`, SAR_BUS__SECURITY__<FIELD>)."""
    model_config = ConfigDict(extra="forbid")
    profile: Literal["none", "tls", "mtls", "userpass", "acl", "mtls-acl"] = "none"
    tls: bool = Field(False, description="also use TLS links with userpass/acl (implied by "
                      "tls/mtls)")
    certs_dir: str = Field("deploy/certs", description="where `sar certs` wrote the CA, the "
                           "router's and the shared client's certificates")
    identities_dir: str = Field("deploy/identities", description="one bundle per identity "
                                "from `sar certs`: <identity>/ca.pem, client.pem, "
                                "client-key.pem, credentials.txt")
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
        return self.profile in ("tls", "mtls", "mtls-acl") or (self.tls and self.profile != "none")

    @property
    def uses_mtls(self) -> bool:
        return self.profile in ("mtls", "mtls-acl")

    @property
    def uses_login(self) -> bool:
        return self.profile in ("userpass", "acl")

    @property
    def uses_acl(self) -> bool:
        return self.profile in ("acl", "mtls-acl")


def _path(sec: SecurityConfig, explicit: str, default_name: str, who: str | None = None,
          own: bool = False) -> list[str]:
    """Where a file may be, in order: explicit; <certs_dir>/<name> (not when `own`: the file
    must be the identity's own); the identity's bundle <identities_dir>/<who>/<name>."""
    if explicit:
        return [explicit]
    out = [] if own and who else [str(Path(sec.certs_dir) / default_name)]
    if who:
        out.append(str(Path(sec.identities_dir) / who / default_name))
    return out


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


def lookup_password(sec: SecurityConfig, who: str) -> str:
    """`who`'s password from credentials_file (the whole dictionary, on a machine that runs
    every service), else from its own bundle's credentials.txt (a container)."""
    places = [Path(sec.credentials_file), Path(sec.identities_dir) / who / "credentials.txt"]
    for place in places:
        if place.is_file():
            pw = read_credentials(place).get(who, "")
            if pw:
                return pw
    raise ValueError(f"security: no password for user {who!r} (set bus.security.password or "
                     f"add it to {' or '.join(map(str, places))}; `sar certs` writes both)")


def _require_file(candidates: list[str] | str, what: str) -> str:
    candidates = [candidates] if isinstance(candidates, str) else candidates
    for path in candidates:
        if Path(path).is_file():
            return str(Path(path).resolve())
    raise ValueError(f"security: {what} {' or '.join(candidates)} not found (make development "
                     f"certificates with `sar certs --out {Path(candidates[0]).parent}`)")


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
    who = ROUTER_IDENTITY if router else (sec.user or user or OPERATOR_USER)
    if sec.uses_tls:
        t = "transport/link/tls/"
        out[t + "root_ca_certificate"] = _require_file(_path(sec, sec.ca_file, "ca.pem", who),
                                                       "CA")
        if router:
            out[t + "listen_certificate"] = _require_file(
                _path(sec, sec.cert_file, "router.pem", who), "router certificate")
            out[t + "listen_private_key"] = _require_file(
                _path(sec, sec.key_file, "router-key.pem", who), "router key")
        else:
            out[t + "verify_name_on_connect"] = bool(sec.verify_name)
        if sec.uses_mtls:
            out[t + "enable_mtls"] = True
            if not router:  # a connecting side presents its certificate only with mTLS on
                # under mtls-acl the certificate names the identity: never the shared one
                own = sec.profile == "mtls-acl"
                out[t + "connect_certificate"] = _require_file(
                    _path(sec, sec.cert_file, "client.pem", who, own),
                    f"client certificate of {who!r}")
                out[t + "connect_private_key"] = _require_file(
                    _path(sec, sec.key_file, "client-key.pem", who, own),
                    f"client key of {who!r}")
    if sec.uses_login:
        a = "transport/auth/usrpwd/"
        if router:
            # the router's container has only its own bundle
            out[a + "dictionary_file"] = _require_file(
                [sec.credentials_file, str(Path(sec.identities_dir) / who / "users.txt")],
                "credentials file")
        else:
            pw = sec.password or lookup_password(sec, who)
            out[a + "user"] = who
            out[a + "password"] = pw
    if sec.uses_acl and router:
        if access_control is None:
            raise ValueError("security: a router under an acl profile needs its access_control "
                             "rules (sar_app.router_configs.acl_rules)")
        out["access_control"] = access_control
    return out


def apply_security(conf, sec: SecurityConfig, mode: str, user: str | None = None,
                   access_control: dict | None = None) -> None:
    """Insert the profile's keys into a zenoh.Config."""
    for key, value in security_settings(sec, mode, user, access_control).items():
        conf.insert_json5(key, json.dumps(value))
