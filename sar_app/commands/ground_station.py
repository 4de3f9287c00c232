"""`sar gs ...` helpers and `sar bench gs`.

  sar gs token --role operator --subject alice [--file tokens.txt]
      mint a token; with --file, append `role subject sha256:<digest>` to that tokens file
      (point ground_station.tokens_file at it); the secret itself is printed once, never stored
  sar gs serve            the service in the foreground (same as python -m sar_app.service ground_station.service)
  sar gs fake-vehicle     a stand-in vehicle publishing state/detections/persons on the bus
  sar bench gs [--json]   stream load: 20 clients + 1 that never reads; staleness figures
"""
from __future__ import annotations

import sys
from pathlib import Path


def cmd_token(args) -> int:
    from ground_station.auth import digest, mint_token
    if not args.subject or any(c.isspace() for c in args.subject):
        raise ValueError("--subject must be one word (it names the person in the audit log)")
    token = mint_token()
    if args.file:
        p = Path(args.file)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("a") as f:
            f.write(f"{args.role} {args.subject} sha256:{digest(token)}\n")
        p.chmod(0o600)
        print(f"# appended {args.role} {args.subject} to {p}; set ground_station.tokens_file={p}",
              file=sys.stderr)
    print(token)
    return 0


def cmd_serve(args) -> int:
    from sar_app.service import service_main
    return service_main("ground_station.service", args.rest)


def cmd_fake_vehicle(args) -> int:
    from sar_app.bench.fake_vehicle import main
    return main(args.rest)


def add_commands(sub, bench) -> None:
    p = sub.add_parser("gs", help="ground station helpers")
    gsub = p.add_subparsers(dest="gs_command", required=True)
    t = gsub.add_parser("token", help="mint a bearer token (viewer or operator)")
    t.add_argument("--role", choices=["viewer", "operator"], default="viewer")
    t.add_argument("--subject", required=True, help="who holds it (shown in the audit log)")
    t.add_argument("--file", help="append its digest to this tokens file")
    t.set_defaults(func=cmd_token)
    s = gsub.add_parser("serve", help="run the ground station service in the foreground")
    s.add_argument("rest", nargs="*", help="service arguments (--config, --set ...)")
    s.set_defaults(func=cmd_serve)
    f = gsub.add_parser("fake-vehicle", help="publish a stand-in vehicle on the bus")
    f.add_argument("rest", nargs="*", help="fake vehicle arguments (--vehicle, --rate, ...)")
    f.set_defaults(func=cmd_fake_vehicle)
