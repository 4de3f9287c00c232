"""The zenohd router files of the deployment and the development credentials, generated from
the security profiles (services/common/security.py), the topic catalog's publisher column and
the launcher's service list: `sar security router-config`, `sar certs` (docs/DEPLOYMENT.md).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

from services.common.config import BusConfig, tx_queue_sizes
from services.common.security import OPERATOR_USER, PROFILES, SecurityConfig, identity


# ------------------------------------------------------------------------------ ACL
# The compose file's fleet (v0, v1, v2): what the shipped router files allow.
COMPOSE_VEHICLES = 3
OBSERVE = ["declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber"]


def _services():
    from sar_app.launcher import SERVICES
    return list(SERVICES)


def _service_names() -> list[str]:
    return [s.name for s in _services()]


def identities(vehicles: list[str]) -> list[tuple[str, str, str]]:
    """(identity, service, vehicle) of every service process of a fleet: per-vehicle services
    once per vehicle, fleet-level ones once."""
    from services.common import topics as tp
    out = []
    for spec in _services():
        for v in (vehicles if spec.per_vehicle else [tp.FLEET]):
            out.append((identity(spec.name, v), spec.name, v))
    return out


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


def own_keys(service: str, vehicle: str) -> list[str]:
    """The keys one service process may put on: the catalog's topics it publishes, for its own
    vehicle (a fleet-level service: for every vehicle), and its own health key."""
    from services.common import topics as tp
    keys, pubs = [], publishers_by_key()
    for t in tp.TOPICS.values():
        if service not in pubs[t.wildcard()]:
            continue
        keys.append(t.key() if t.scope == tp.FLEET else
                    t.wildcard() if vehicle == tp.FLEET else t.key(vehicle))
    keys.append(tp.health_key(vehicle, service))
    return sorted(set(keys))


def acl_rules(default_permission: str = "deny", vehicles: list[str] | None = None,
              by: str = "usernames") -> dict:
    """The router's access_control section (zenoh 1.x: rules, subjects, policies), one
    subject per identity of a fleet of `vehicles` (default v0..v2), matched by login name
    (`usernames`) or by certificate common name (`cert_common_names`, under mtls-acl).

    Every identity may observe (subscribe, query, look up liveliness) under sar/** and is
    delivered what it observes. What it may *say* is its own: puts and deletes on own_keys(),
    its own liveliness token, queryables and replies on own_keys() only."""
    from services.common import topics as tp
    if by not in ("usernames", "cert_common_names"):
        raise ValueError(f"acl subjects by usernames or cert_common_names, not {by!r}")
    vehicles = vehicles if vehicles is not None else tp.vehicle_ids(COMPOSE_VEHICLES)
    # zenoh.ext's durable topics (topics.py `cache`) keep their own state under verbatim @adv
    # chunks of the topic's key, which sar/** does not match: the publisher's liveliness token,
    # cache queryable and heartbeat under <key>/@adv/pub/**, a subscriber's token under
    # <key>/@adv/sub/**
    adv = "sar/**/@adv/**"
    rules = [
        {"id": "observe", "permission": "allow", "flows": ["ingress"], "messages": OBSERVE,
         "key_exprs": ["sar/**", adv]},
        # what the router hands on to a session: deliveries, queries to its queryables,
        # replies to its queries, liveliness declarations it watches
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "query", "reply", "declare_subscriber",
                      "declare_queryable", "liveliness_token", "liveliness_query",
                      "declare_liveliness_subscriber"],
         "key_exprs": ["sar/**", adv]},
        {"id": "watched", "permission": "allow", "flows": ["ingress"],
         "messages": ["liveliness_token"], "key_exprs": ["sar/**/@adv/sub/**"]},
    ]
    subjects = [{"id": OPERATOR_USER, by: [OPERATOR_USER]}]
    policies = [{"id": "operator-observes", "rules": ["observe", "deliver", "watched"],
                 "subjects": [OPERATOR_USER]}]
    durable = {t.key() if t.scope == tp.FLEET else t.wildcard()
               for t in tp.TOPICS.values() if t.cache}
    for ident, svc, vehicle in identities(vehicles):
        keys = own_keys(svc, vehicle)
        adv_keys = [f"{k}/@adv/pub/**" for k in keys if _durable(k, durable)]
        rules.append({"id": f"say-{ident}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete", "declare_queryable", "reply"],
                      "key_exprs": keys + adv_keys})
        rules.append({"id": f"alive-{ident}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [tp.alive_key(vehicle, svc), *adv_keys]})
        subjects.append({"id": ident, by: [ident]})
        policies.append({"id": f"{ident}-policy",
                         "rules": ["observe", "deliver", "watched", f"say-{ident}",
                                   f"alive-{ident}"],
                         "subjects": [ident]})
    return {"enabled": True, "default_permission": default_permission, "rules": rules,
            "subjects": subjects, "policies": policies}


def _durable(key: str, durable: set[str]) -> bool:
    """Whether an own key (sar/v0/persons, sar/*/persons, sar/fleet/events) is a durable
    topic's (its wildcard form in `durable`)."""
    parts = key.split("/")
    return key in durable or (len(parts) > 2 and "/".join(["sar", "*", *parts[2:]]) in durable)


def acl_for(sec, vehicles: list[str] | None = None) -> dict | None:
    """The ACL a router under this security config enforces (None without one)."""
    if not sec.uses_acl:
        return None
    by = "cert_common_names" if sec.profile == "mtls-acl" else "usernames"
    return acl_rules(sec.acl_default, vehicles, by)


# ------------------------------------------------------------------------------ zenohd files
CONTAINER_CERTS = "/certs"
# the router's container mounts only its bundle, <identities_dir>/router, here
CONTAINER_SECRETS = f"{CONTAINER_CERTS}/users.txt"
ROUTER_HEALTH_HTTP = "127.0.0.1:8000"  # REST plugin inside the router container only


def router_config(profile: str, listen_port: int = 7447) -> dict:
    """A zenohd config (JSON5-compatible JSON) for the compose router with this profile, with
    the container paths docker-compose.yml mounts (the router's bundle at /certs)."""
    if profile not in PROFILES:
        raise ValueError(f"unknown security profile {profile!r}: one of {', '.join(PROFILES)}")
    sec = SecurityConfig(profile=profile)
    proto = "tls" if sec.uses_tls else "tcp"
    conf: dict = {
        "mode": "router",
        "listen": {"endpoints": [f"{proto}/[::]:{listen_port}"]},
        "scouting": {"multicast": {"enabled": False}},
        # the queue per link and lane that `sar router` has (bus.router_tx_queue_batches)
        "transport": {"link": {"tx": {"lease": 1000, "keep_alive": 4, "queue": {
            "size": tx_queue_sizes(BusConfig().router_tx_queue_batches)}}},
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
        if sec.uses_mtls:
            link["tls"]["enable_mtls"] = True
    if sec.uses_login:
        conf["transport"]["auth"] = {"usrpwd": {"dictionary_file": CONTAINER_SECRETS}}
    acl = acl_for(sec)
    if acl is not None:
        conf["access_control"] = acl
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
    """A `user:password` dictionary with a random password for every identity of the compose
    fleet and the operator (development only)."""
    import secrets
    p = Path(path)
    if p.exists() and not force:
        raise ValueError(f"{p} exists: use --force to replace it")
    from services.common import topics as tp
    users = users or [*(i for i, _, _ in identities(tp.vehicle_ids(COMPOSE_VEHICLES))),
                      OPERATOR_USER]
    from sar_app.certs import write_private
    creds = {u: secrets.token_urlsafe(18) for u in users}
    p.parent.mkdir(parents=True, exist_ok=True)
    # zenoh's dictionary format has no comments: user:password lines only
    write_private(p, "".join(f"{u}:{pw}\n" for u, pw in creds.items()))
    return creds
