"""Deployment commands: `sar certs` (development certificates and credentials),
`sar security router-config` (zenohd configs of the security profiles) and
`sar health-check SERVICE` (the docker-compose healthcheck: is the service's liveliness token
visible through the router?).

`sar certs`: development certificates for Zenoh TLS / mutual TLS.

Makes one self-signed CA and, signed by it, a router (server) certificate and client
certificates, each with subject-alternative names for 127.0.0.1, ::1, localhost and the compose
router's host name `zenoh` (zenoh's TLS clients verify the router's name against these SANs).
Keys are EC P-256 (what rustls, zenoh's TLS library, handles everywhere).

Files written to --out (default deploy/certs): ca.pem, ca-key.pem, router.pem, router-key.pem,
client.pem, client-key.pem (the shared client, CN `operator`). With --identities (default
deploy/identities) also one bundle per identity of a fleet of --vehicles (services.common.security
`identity`): <identity>/ca.pem, client.pem + client-key.pem (CN = the identity: what the
mtls-acl router's rules name), credentials.txt (its own login line), for the ground station
also https.pem + https-key.pem (its HTTPS server certificate) and an empty tokens.txt (the
API's tokens: `sar gs token --file`); and router/ with the
router's certificate and the whole dictionary. The CA key goes into no bundle. Private keys and
credentials are written 0600. These are for development and testing only: for a field
deployment use your own PKI (see docs/DEPLOYMENT.md).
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


def write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)


class _Authority:
    """A development CA that signs leaf certificates."""

    def __init__(self, days: int):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        self.now = dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=5)  # clock skew
        self.until = self.now + dt.timedelta(days=days)
        self.key = ec.generate_private_key(ec.SECP256R1())
        self.name = _name("sar-stack dev CA")
        self.cert = (
            x509.CertificateBuilder().subject_name(self.name).issuer_name(self.name)
            .public_key(self.key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(self.now).not_valid_after(self.until)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(self.key.public_key()),
                           False)
            .sign(self.key, hashes.SHA256()))

    def leaf(self, cn: str, server: bool, hosts):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID
        usage = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(self.name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(self.now).not_valid_after(self.until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False,
                                             content_commitment=False, data_encipherment=False,
                                             key_agreement=True, key_cert_sign=False,
                                             crl_sign=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
                .add_extension(_san(hosts), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                    self.key.public_key()), critical=False)
                .sign(self.key, hashes.SHA256()))
        return key, cert


def make_dev_certs(out_dir: str | os.PathLike, hosts: list[str] | tuple[str, ...] = DEFAULT_HOSTS,
                   days: int = 365, client_cn: str = "operator", force: bool = False,
                   identities_dir: str | os.PathLike | None = None,
                   identities: list[str] | None = None,
                   credentials: dict[str, str] | None = None) -> dict:
    """Write CA, router and client certificates into out_dir, and with identities_dir one
    bundle per identity (see the module docstring); returns {name: path}. Refuses to overwrite
    existing files unless force (a CA swapped under a running deployment locks every service
    out)."""
    from services.common.security import ROUTER_IDENTITY
    if days < 1:
        raise ValueError(f"certificate validity must be at least 1 day, not {days}")
    if not hosts:
        raise ValueError("at least one host name or IP address is needed for the SANs")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    existing = [f for f in FILES if (out / f).exists()]
    if identities_dir is not None and Path(identities_dir).exists() and any(
            Path(identities_dir).iterdir()):
        existing.append(str(identities_dir))
    if existing and not force:
        raise ValueError(f"{out} already holds {', '.join(existing)}: use --force to replace")
    ca = _Authority(days)
    router_key, router_cert = ca.leaf("zenoh", True, hosts)
    client_key, client_cert = ca.leaf(client_cn, False, hosts)
    paths = {name: out / name for name in FILES}
    _write_cert(paths["ca.pem"], ca.cert)
    _write_key(paths["ca-key.pem"], ca.key)
    _write_cert(paths["router.pem"], router_cert)
    _write_key(paths["router-key.pem"], router_key)
    _write_cert(paths["client.pem"], client_cert)
    _write_key(paths["client-key.pem"], client_key)
    result = {k: str(v) for k, v in paths.items()}
    if identities_dir is None:
        return result
    root = Path(identities_dir)
    root.mkdir(parents=True, exist_ok=True)
    credentials = credentials or {}

    def bundle(name: str) -> Path:
        d = root / name
        d.mkdir(mode=0o700, exist_ok=True)
        _write_cert(d / "ca.pem", ca.cert)
        return d

    d = bundle(ROUTER_IDENTITY)
    _write_cert(d / "router.pem", router_cert)
    _write_key(d / "router-key.pem", router_key)
    write_private(d / "users.txt", "".join(f"{u}:{pw}\n" for u, pw in credentials.items()))
    for ident in identities or []:
        d = bundle(ident)
        key, cert = ca.leaf(ident, False, hosts)
        _write_cert(d / "client.pem", cert)
        _write_key(d / "client-key.pem", key)
        if ident in credentials:
            write_private(d / "credentials.txt", f"{ident}:{credentials[ident]}\n")
        if ident == "ground_station":  # its HTTPS server certificate (ground_station.https)
            key, cert = ca.leaf(ident, True, hosts)
            _write_cert(d / "https.pem", cert)
            _write_key(d / "https-key.pem", key)
            # the API's tokens: empty until `sar gs token --file <this>` (re-read on change)
            write_private(d / "tokens.txt", "# role subject sha256:<digest> [expires=...]\n")
        result[f"identity:{ident}"] = str(d)
    return result


def cmd_certs(args) -> int:
    import json
    from services.common import topics as tp
    from services.common.security import OPERATOR_USER
    from sar_app.router_configs import identities, make_dev_credentials
    hosts = list(DEFAULT_HOSTS) + [h for h in (args.host or []) if h not in DEFAULT_HOSTS]
    if args.vehicles < 1:
        raise ValueError(f"--vehicles must be at least 1, not {args.vehicles}")
    names = [i for i, _, _ in identities(tp.vehicle_ids(args.vehicles))] + [OPERATOR_USER]
    users = (make_dev_credentials(args.credentials, names, force=args.force)
             if args.credentials else {})
    paths = make_dev_certs(args.out, hosts, args.days, force=args.force,
                           identities_dir=args.identities or None, identities=names,
                           credentials=users)
    report = {"out": args.out, "hosts": hosts,
              "files": {k: v for k, v in paths.items() if not k.startswith("identity:")}}
    if args.identities:
        report["identities"] = {"dir": args.identities, "names": names}
    if args.credentials:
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
    from services.common.security import identity
    session = open_session(cfg.bus, mode="client", user=identity(service, vehicle))
    try:
        replies = list(session.liveliness().get(key, timeout=timeout_s))
    finally:
        session.close()
    alive = any(r.ok is not None and str(r.ok.key_expr) == key for r in replies)
    return {"service": service, "vehicle": vehicle, "key": key, "alive": alive,
            "router": cfg.bus.connect, "elapsed_s": round(time.monotonic() - t0, 3)}


def router_check(cfg) -> dict:
    """The router's healthcheck: a client session opened through bus.connect sees a router."""
    import time
    from services.common.bus import open_session
    t0 = time.monotonic()
    try:
        session = open_session(cfg.bus, mode="client")
    except ConnectionError as exc:
        return {"service": "router", "alive": False, "error": str(exc)}
    try:
        routers = [str(z) for z in session.info.routers_zid()]
    finally:
        session.close()
    return {"service": "router", "alive": bool(routers), "routers": routers,
            "router": cfg.bus.connect, "elapsed_s": round(time.monotonic() - t0, 3)}


def cmd_health_check(args) -> int:
    import json
    import sys
    from services.common import topics as tp
    from sar_app.cli import config_from_args
    from sar_app.launcher import SERVICES
    if args.service == "router":
        cfg = config_from_args(args)
        result = router_check(cfg)
        print(json.dumps(result))
        return 0 if result["alive"] else 1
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
                   help="also write random dev passwords for every identity and `operator` "
                        "here (user:password lines; '' to skip; default %(default)s)")
    p.add_argument("--identities", default="deploy/identities",
                   help="write one bundle per identity here (certificate with the identity "
                        "as CN, CA, own credentials; '' to skip; default %(default)s)")
    p.add_argument("--vehicles", type=int, default=3,
                   help="identities for vehicles v0..v<N-1> (default %(default)s, the "
                        "compose fleet)")
    p.set_defaults(func=cmd_certs)

    p = sub.add_parser("security", help="zenoh security profiles")
    ssub = p.add_subparsers(dest="security_cmd", required=True)
    q = ssub.add_parser("router-config", help="print the zenohd config of a profile, or write "
                        "all of them with --out")
    from services.common.security import PROFILES
    q.add_argument("--profile", default="acl", help=" | ".join(PROFILES))
    q.add_argument("--out", help="write router-<profile>.json5 for every profile here")
    q.set_defaults(func=cmd_router_config)

    from sar_app.cli import add_common_run_args
    p = sub.add_parser("health-check", help="exit 0 when SERVICE's liveliness token is "
                       "visible through the router, or (SERVICE router) when a client session "
                       "reaches the router (docker-compose healthcheck)")
    p.add_argument("service")
    p.add_argument("--vehicle", default=None, help="vehicle id of a per-vehicle service "
                   "(default $SAR_VEHICLE or v0)")
    p.add_argument("--timeout", type=float, default=2.0, help="liveliness query timeout, s")
    add_common_run_args(p)
    p.set_defaults(func=cmd_health_check)
