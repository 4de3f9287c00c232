"""Deployment commands: `sar certs` (development certificates and credentials),
`sar security router-config` (zenohd configs of the security profiles) and
`sar health-check SERVICE` (the docker-compose healthcheck: is the service's liveliness token
visible through the router?).

`sar certs`: development certificates for Zenoh TLS / mutual TLS.

Makes one self-signed CA and, signed by it, a router (server) certificate and a client
certificate, each with subject-alternative names for 127.0.0.1, ::1, localhost and the compose
router's host name `zenoh` (zenoh's TLS clients verify the router's name against these SANs).
Keys are EC P-256 (what rustls, zenoh's TLS library, handles everywhere).

Files written to --out (default deploy/certs): ca.pem, ca-key.pem, router.pem, router-key.pem,
client.pem, client-key.pem. Private keys are written 0600. These are for development and
testing only: for a field deployment use your own PKI (see docs/DEPLOYMENT.md).
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import os
from pathlib import Path

DEFAULT_HOSTS = ("127.0.0.1", "::1", "localhost", "zenoh")
FILES = ("ca.pem", "ca-key.pem", "router.pem", "router-key.pem", "client.pem", "client-key.pem")


def _san(hosts):
    from cryptography import x509
    names = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "sar-stack dev"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key) -> None:
    from cryptography.hazmat.primitives import serialization
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_dev_certs(out_dir: str | os.PathLike, hosts: list[str] | tuple[str, ...] = DEFAULT_HOSTS,
                   days: int = 365, client_cn: str = "sar-client", force: bool = False) -> dict:
    """Write CA, router and client certificates into out_dir; returns {name: path}.
    Refuses to overwrite existing files unless force (a CA swapped under a running
    deployment locks every service out)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    if days < 1:
        raise ValueError(f"certificate validity must be at least 1 day, not {days}")
    if not hosts:
        raise ValueError("at least one host name or IP address is needed for the SANs")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    existing = [f for f in FILES if (out / f).exists()]
    if existing and not force:
        raise ValueError(f"{out} already holds {', '.join(existing)}: use --force to replace")
    now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)  # tolerate clock skew
    until = now + dt.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("sar-stack dev CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
          .sign(ca_key, hashes.SHA256()))

    def leaf(cn: str, usage):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False,
                                             content_commitment=False, data_encipherment=False,
                                             key_agreement=True, key_cert_sign=False,
                                             crl_sign=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
                .add_extension(_san(hosts), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                    ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        return key, cert

    router_key, router_cert = leaf("zenoh", [ExtendedKeyUsageOID.SERVER_AUTH])
    client_key, client_cert = leaf(client_cn, [ExtendedKeyUsageOID.CLIENT_AUTH])
    paths = {name: out / name for name in FILES}
    _write_cert(paths["ca.pem"], ca)
    _write_key(paths["ca-key.pem"], ca_key)
    _write_cert(paths["router.pem"], router_cert)
    _write_key(paths["router-key.pem"], router_key)
    _write_cert(paths["client.pem"], client_cert)
    _write_key(paths["client-key.pem"], client_key)
    return {k: str(v) for k, v in paths.items()}


def cmd_certs(args) -> int:
    import json
    from sar_app.router_configs import make_dev_credentials
    hosts = list(DEFAULT_HOSTS) + [h for h in (args.host or []) if h not in DEFAULT_HOSTS]
    paths = make_dev_certs(args.out, hosts, args.days, force=args.force)
    report = {"out": args.out, "hosts": hosts, "files": paths}
    if args.credentials:
        users = make_dev_credentials(args.credentials, force=args.force)
        report["credentials"] = {"file": args.credentials, "users": sorted(users)}
    print(json.dumps(report, indent=1))
    return 0


def cmd_router_config(args) -> int:
    from sar_app.router_configs import PROFILES, router_config_text, write_router_configs
    if args.out:
        for p in write_router_configs(args.out):
            print(p)
        return 0
    if args.profile not in PROFILES:
        raise ValueError(f"unknown profile {args.profile!r}: one of {', '.join(PROFILES)}")
    print(router_config_text(args.profile), end="")
    return 0


def health_check(cfg, service: str, vehicle: str, timeout_s: float = 2.0) -> dict:
    """Ask the router for the service's liveliness token (a real query through the bus)."""
    import time
    from services.common import topics as tp
    from services.common.bus import open_session
    key = tp.alive_key(vehicle, service)
    t0 = time.monotonic()
    session = open_session(cfg.bus, mode="client", user=service)
    try:
        replies = list(session.liveliness().get(key, timeout=timeout_s))
    finally:
        session.close()
    alive = any(r.ok is not None and str(r.ok.key_expr) == key for r in replies)
    return {"service": service, "vehicle": vehicle, "key": key, "alive": alive,
            "router": cfg.bus.connect, "elapsed_s": round(time.monotonic() - t0, 3)}


def cmd_health_check(args) -> int:
    import json
    import sys
    from services.common import topics as tp
    from sar_app.cli import config_from_args
    from sar_app.launcher import SERVICES
    spec = {s.name: s for s in SERVICES}.get(args.service)
    if spec is None:
        raise ValueError(f"unknown service {args.service!r}: one of "
                         f"{', '.join(s.name for s in SERVICES)}")
    import os
    vehicle = (args.vehicle or os.environ.get("SAR_VEHICLE") or "v0") if spec.per_vehicle \
        else tp.FLEET
    cfg = config_from_args(args)
    try:
        result = health_check(cfg, args.service, vehicle, args.timeout)
    except ConnectionError as exc:
        print(json.dumps({"service": args.service, "alive": False, "error": str(exc)}))
        return 3
    print(json.dumps(result), file=sys.stdout)
    return 0 if result["alive"] else 1


def add_commands(sub, bench) -> None:
    p = sub.add_parser("certs", help="make development TLS certificates (CA, router, client)")
    p.add_argument("--out", default="deploy/certs", help="directory to write (default %(default)s)")
    p.add_argument("--host", action="append",
                   help="extra host name or IP for the SANs (repeatable; 127.0.0.1, ::1, "
                        "localhost and zenoh are always included)")
    p.add_argument("--days", type=int, default=365, help="validity in days")
    p.add_argument("--force", action="store_true", help="replace existing files")
    p.add_argument("--credentials", default="deploy/secrets/users.txt",
                   help="also write random dev passwords for every service and `operator` "
                        "here (user:password lines; '' to skip; default %(default)s)")
    p.set_defaults(func=cmd_certs)

    p = sub.add_parser("security", help="zenoh security profiles")
    ssub = p.add_subparsers(dest="security_cmd", required=True)
    q = ssub.add_parser("router-config", help="print the zenohd config of a profile, or write "
                        "all of them with --out")
    q.add_argument("--profile", default="acl", help="none | tls | mtls | userpass | acl")
    q.add_argument("--out", help="write router-<profile>.json5 for every profile here")
    q.set_defaults(func=cmd_router_config)

    from sar_app.cli import add_common_run_args
    p = sub.add_parser("health-check", help="exit 0 when SERVICE's liveliness token is "
                       "visible through the router (docker-compose healthcheck)")
    p.add_argument("service")
    p.add_argument("--vehicle", default=None, help="vehicle id of a per-vehicle service "
                   "(default $SAR_VEHICLE or v0)")
    p.add_argument("--timeout", type=float, default=2.0, help="liveliness query timeout, s")
    add_common_run_args(p)
    p.set_defaults(func=cmd_health_check)
