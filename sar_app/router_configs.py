"""The zenohd router files of the deployment and the development credentials, generated from
the security profiles (services/common/security.py), the topic catalog's publisher column and
the launcher's service list: `sar security router-config`, `sar certs` (docs/DEPLOYMENT.md).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

from services.common.security import OPERATOR_USER, PROFILES, SecurityConfig


# ------------------------------------------------------------------------------ ACL
def _service_names() -> list[str]:
    from sar_app.launcher import SERVICES
    return [s.name for s in SERVICES]


def publishers_by_key() -> dict[str, list[str]]:
    """Catalog key expression -> the services that may put on it (from topics.py's
    publisher column: 'a | b', 'a, b', 'every service')."""
    from services.common import topics as tp
    services = _service_names()
    out: dict[str, list[str]] = {}
    for t in tp.TOPICS.values():
        text = t.publisher.strip()
        names = services if text == "every service" else [
            n.strip() for n in re.split(r"[|,]", text) if n.strip()]
        unknown = [n for n in names if n not in services]
        if unknown:
            raise ValueError(f"topic {t.name}: publisher {unknown} is not a launcher service")
        out[t.wildcard()] = names
    return out


def acl_rules(default_permission: str = "deny") -> dict:
    """The router's access_control section (zenoh 1.x: rules, subjects, policies)."""
    from services.common import topics as tp
    services = _service_names()
    pubs = publishers_by_key()
    rules = [
        # Everyone authenticated may see the bus: subscribe, receive puts, query, reply and
        # hold / look up liveliness tokens. Only ingress puts are restricted per service.
        {"id": "observe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_queryable", "query", "reply",
                      "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
         "key_exprs": ["sar/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ["put"],
         "key_exprs": ["sar/**"]},
    ]
    subjects = [{"id": OPERATOR_USER, "usernames": [OPERATOR_USER]}]
    policies = [{"id": "operator-observes", "rules": ["observe", "deliver"],
                 "subjects": [OPERATOR_USER]}]
    for svc in services:
        keys = sorted(k for k, who in pubs.items() if svc in who)
        keys.append(f"sar/*/health/{svc}")
        rules.append({"id": f"publish-{svc}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": sorted(set(keys))})
        subjects.append({"id": svc, "usernames": [svc]})
        policies.append({"id": f"{svc}-policy", "rules": ["observe", "deliver", f"publish-{svc}"],
                         "subjects": [svc]})
    assert tp.TOPICS  # the catalog is the source of truth for the rules above
    return {"enabled": True, "default_permission": default_permission, "rules": rules,
            "subjects": subjects, "policies": policies}


# ------------------------------------------------------------------------------ zenohd files
CONTAINER_CERTS = "/certs"
CONTAINER_SECRETS = "/secrets/users.txt"
ROUTER_HEALTH_HTTP = "127.0.0.1:8000"  # REST plugin inside the router container only


def router_config(profile: str, listen_port: int = 7447) -> dict:
    """A zenohd config (JSON5-compatible JSON) for the compose router with this profile, with
    the container paths docker-compose.yml mounts (/certs, /secrets/users.txt)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown security profile {profile!r}: one of {', '.join(PROFILES)}")
    sec = SecurityConfig(profile=profile)
    proto = "tls" if sec.uses_tls else "tcp"
    conf: dict = {
        "mode": "router",
        "listen": {"endpoints": [f"{proto}/[::]:{listen_port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4}},
                      # shared memory never crosses containers (see docs/DEPLOYMENT.md)
                      "shared_memory": {"enabled": False}},
        # The healthcheck asks the router's admin space through the REST plugin, bound to the
        # container's loopback: a real zenoh query answered by the router itself.
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
        "plugins": {"rest": {"http_port": ROUTER_HEALTH_HTTP}},
    }
    link = conf["transport"]["link"]
    if sec.uses_tls:
        link["tls"] = {"root_ca_certificate": f"{CONTAINER_CERTS}/ca.pem",
                       "listen_certificate": f"{CONTAINER_CERTS}/router.pem",
                       "listen_private_key": f"{CONTAINER_CERTS}/router-key.pem"}
        if profile == "mtls":
            link["tls"]["enable_mtls"] = True
    if sec.uses_login:
        conf["transport"]["auth"] = {"usrpwd": {"dictionary_file": CONTAINER_SECRETS}}
    if profile == "acl":
        conf["access_control"] = acl_rules()
    return conf


def router_config_text(profile: str) -> str:
    head = (f"// zenohd config, security profile {profile!r}. Generated by "
            f"`sar security router-config --profile {profile}` from sar_app/router_configs.py "
            f"and the topic catalog: do not edit by hand (tests/test_security_profiles.py keeps "
            f"it equal).\n")
    return head + json.dumps(router_config(profile), indent=2) + "\n"


def write_router_configs(out_dir: str | Path = "deploy/zenoh") -> list[str]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for profile in PROFILES:
        p = out / f"router-{profile}.json5"
        p.write_text(router_config_text(profile))
        paths.append(str(p))
    return paths


def make_dev_credentials(path: str | Path, users: list[str] | None = None,
                         force: bool = False) -> dict[str, str]:
    """A `user:password` dictionary with a random password for every service and the
    operator (development only)."""
    import secrets
    p = Path(path)
    if p.exists() and not force:
        raise ValueError(f"{p} exists: use --force to replace it")
    users = users or [*_service_names(), OPERATOR_USER]
    creds = {u: secrets.token_urlsafe(18) for u in users}
    p.parent.mkdir(parents=True, exist_ok=True)
    import os
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        # zenoh's dictionary format has no comments: user:password lines only
        f.writelines(f"{u}:{pw}\n" for u, pw in creds.items())
    return creds
