"""`sar gs ...` helpers and `sar bench gs`.

  sar gs token --role operator --subject alice [--file tokens.txt] [--expires 12h]
      mint a token; with --file, append `role subject sha256:<digest> [expires=...]` to that
      tokens file (point ground_station.tokens_file at it); the secret itself is printed once,
      never stored
  sar gs revoke --file tokens.txt (--subject alice | --token TOKEN)
      delete those lines; a running ground station stops honouring them within a second
  sar gs serve            the service in the foreground (same as python -m sar_app.service ground_station.service)
  sar gs fake-vehicle     a stand-in vehicle publishing state/detections/persons on the bus
  sar bench gs [--json]   stream load: 20 clients + 1 that never reads; staleness figures
"""
from __future__ import annotations

import sys
from pathlib import Path


def cmd_token(args) -> int:
    import time
    from ground_station.auth import digest, format_expiry, mint_token, parse_duration
    if not args.subject or any(c.isspace() for c in args.subject):
        raise ValueError("--subject must be one word (it names the person in the audit log)")
    expires = (f" expires={format_expiry(time.time() + parse_duration(args.expires))}"
               if args.expires else "")
    if expires and not args.file:
        raise ValueError("--expires needs --file (the expiry is kept in the tokens file)")
    token = mint_token()
    if args.file:
        p = Path(args.file)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("a") as f:
            f.write(f"{args.role} {args.subject} sha256:{digest(token)}{expires}\n")
        p.chmod(0o600)
        print(f"# appended {args.role} {args.subject} to {p}; set ground_station.tokens_file={p}",
              file=sys.stderr)
    print(token)
    return 0


def cmd_revoke(args) -> int:
    from ground_station.auth import revoke_in_file
    n = revoke_in_file(args.file, subject=args.subject or "", token=args.token or "")
    print(f"revoked {n} token(s) in {args.file}", file=sys.stderr)
    return 0 if n else 1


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
    t.add_argument("--expires", help="valid for this long: 90s, 30m, 12h, 7d (default: until "
                   "revoked)")
    t.set_defaults(func=cmd_token)
    r = gsub.add_parser("revoke", help="revoke tokens in a tokens file (by subject or token)")
    r.add_argument("--file", required=True, help="the tokens file")
    who = r.add_mutually_exclusive_group(required=True)
    who.add_argument("--subject", help="every token of this subject")
    who.add_argument("--token", help="this token (or sha256:<digest>)")
    r.set_defaults(func=cmd_revoke)
    s = gsub.add_parser("serve", help="run the ground station service in the foreground")
    s.add_argument("rest", nargs="*", help="service arguments (--config, --set ...)")
    s.set_defaults(func=cmd_serve)
    f = gsub.add_parser("fake-vehicle", help="publish a stand-in vehicle on the bus")
    f.add_argument("rest", nargs="*", help="fake vehicle arguments (--vehicle, --rate, ...)")
    f.set_defaults(func=cmd_fake_vehicle)
