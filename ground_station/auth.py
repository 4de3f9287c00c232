"""Bearer tokens with roles. viewer: read everything; operator: also command and edit.

A token is kept as its SHA-256 only (a tokens file written by `sar gs token` never holds the
secret); lookup compares digests in constant time.

Tokens file lines: `role subject token-or-sha256:<hex> [expires=<ISO 8601 UTC>]`. The file is
re-read when it changes (checked at most once a second), so a token is revoked by deleting its
line (`sar gs token revoke`) and a new one works without a restart. A file that no longer
parses keeps the previous set of tokens in force and logs an error once per change: a typo
must not lock the coordinator out mid-mission.

Development tokens (`dev-viewer`, `dev-operator`) are honoured only while the ground station is
bound to a loopback address: anything that can reach a non-loopback bind (another container, a
laptop on the same radio network) knows them.
"""
from __future__ import annotations

import collections
import datetime as dt
import hashlib
import hmac
import ipaddress
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ground_station.config import DEV_TOKENS, GroundStationConfig

log = logging.getLogger("sar.ground_station.auth")
ROLES = ("viewer", "operator")
RANK = {r: i for i, r in enumerate(ROLES)}
RELOAD_CHECK_S = 1.0


@dataclass(frozen=True)
class Principal:
    subject: str
    role: str

    def has(self, role: str) -> bool:
        return RANK[self.role] >= RANK[role]


@dataclass(frozen=True)
class Grant:
    principal: Principal
    expires: float | None = None   # epoch seconds; None: does not expire
    dev: bool = False


@dataclass(frozen=True)
class Verdict:
    """What a presented token is worth: a principal, or why not."""
    principal: Principal | None
    reason: str = ""               # missing | unknown | expired | dev-token-off-loopback


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _normalise(token: str) -> str:
    return token[len("sha256:"):].lower() if token.startswith("sha256:") else digest(token)


def mint_token() -> str:
    return "sar_" + secrets.token_urlsafe(24)


def is_loopback_host(host: str) -> bool:
    if host.strip("[]").lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost: may resolve anywhere


def parse_expiry(text: str) -> float:
    """ISO 8601 (`2026-12-19T08:00:00Z`; no zone = UTC) -> epoch seconds."""
    try:
        when = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"expires={text!r} is not an ISO 8601 time") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.timezone.utc)
    return when.timestamp()


def format_expiry(epoch: float) -> str:
    return dt.datetime.fromtimestamp(epoch, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_duration(text: str) -> float:
    """`90s`, `30m`, `12h`, `7d` -> seconds."""
    units = {"s": 1, "m": 60, "h": 3600, "d": 86400}
    t = text.strip().lower()
    unit = units.get(t[-1:])
    try:
        seconds = float(t[:-1] if unit else t) * (unit or 1)
    except ValueError:
        raise ValueError(f"duration {text!r}: expected a number with s, m, h or d") from None
    if not seconds > 0:
        raise ValueError(f"duration {text!r} must be positive")
    return seconds


def parse_tokens_file(path: str | Path) -> list[tuple[str, str, str, float | None]]:
    """(role, subject, token-or-digest, expires) per line; # comments and blank lines ignored."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        expires = None
        if len(parts) == 4 and parts[3].startswith("expires="):
            try:
                expires = parse_expiry(parts[3][len("expires="):])
            except ValueError as exc:
                raise ValueError(f"{path}:{n}: {exc}") from None
            parts = parts[:3]
        if len(parts) != 3 or parts[0] not in ROLES:
            raise ValueError(f"{path}:{n}: expected 'viewer|operator subject token "
                             f"[expires=ISO8601]', got {line!r}")
        out.append((parts[0], parts[1], parts[2], expires))
    return out


def revoke_in_file(path: str | Path, subject: str = "", token: str = "") -> int:
    """Delete the lines of `subject` (or of one token / sha256 digest) from a tokens file,
    atomically; returns how many went. The ground station stops honouring them within a
    second (it re-reads the file when it changes)."""
    if not subject and not token:
        raise ValueError("revoke what? give a subject or a token")
    p = Path(path)
    want = _normalise(token) if token else None
    keep, gone = [], 0
    for line in p.read_text().splitlines(keepends=True):
        parts = line.split("#", 1)[0].split()
        if len(parts) >= 3 and ((subject and parts[1] == subject)
                                or (want and _normalise(parts[2]) == want)):
            gone += 1
            continue
        keep.append(line)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text("".join(keep))
    tmp.chmod(0o600)
    tmp.replace(p)
    return gone


class TokenAuth:
    def __init__(self, cfg: GroundStationConfig, clock=time.time):
        self._clock = clock
        self._lock = threading.Lock()
        self._fixed: dict[str, Grant] = {}
        for e in cfg.tokens:
            self._fixed[_normalise(e.token)] = Grant(Principal(e.subject, e.role),
                                                     parse_expiry(e.expires) if e.expires
                                                     else None)
        self.loopback = is_loopback_host(cfg.host)
        self.dev_active = bool(cfg.dev_tokens and self.loopback)
        self._dev: dict[str, Grant] = {}
        if cfg.dev_tokens:
            self._dev = {digest(t): Grant(Principal(subject, role), dev=True)
                         for t, (role, subject) in DEV_TOKENS.items()}
            if self.loopback:
                log.warning("dev tokens enabled (dev-viewer, dev-operator): acceptable only "
                            "because the ground station is bound to %s", cfg.host)
            else:
                log.warning("dev tokens refused: the ground station is bound to %s, not "
                            "loopback (mint tokens with `sar gs token`)", cfg.host)
        self._file = Path(cfg.tokens_file) if cfg.tokens_file else None
        self._file_grants: dict[str, Grant] = {}
        self._file_sig = None
        self._next_check = 0.0
        if self._file is not None:
            if not self._file.is_file():
                raise ValueError(f"ground_station.tokens_file {cfg.tokens_file} not found")
            self._load(strict=True)
        if not self._fixed and not self._file_grants and not (self._dev and self.loopback):
            log.warning("no tokens configured: every request will get 401")

    # ---------------------------------------------------------------- tokens file
    def _signature(self):
        st = self._file.stat()
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def _load(self, strict: bool = False) -> None:
        try:
            sig = self._signature()
            rows = parse_tokens_file(self._file)
        except (OSError, ValueError) as exc:
            if strict:
                raise ValueError(str(exc)) from None
            log.error("tokens file not reloaded, the previous tokens stay in force: %s", exc)
            self._file_sig = self._file_sig_try()  # say it once per change of the file
            return
        self._file_grants = {_normalise(tok): Grant(Principal(subject, role), expires)
                             for role, subject, tok, expires in rows}
        self._file_sig = sig
        if not strict:
            log.info("tokens file %s reloaded: %d tokens", self._file, len(rows))

    def _file_sig_try(self):
        try:
            return self._signature()
        except OSError:
            return None

    def _maybe_reload(self) -> None:
        if self._file is None:
            return
        now = time.monotonic()
        if now < self._next_check:
            return
        self._next_check = now + RELOAD_CHECK_S
        if self._file_sig_try() != self._file_sig:
            self._load()

    # ---------------------------------------------------------------- lookup
    def check(self, token: str | None) -> Verdict:
        if not token:
            return Verdict(None, "missing")
        d = digest(token)
        with self._lock:
            self._maybe_reload()
            tables = (self._fixed, self._file_grants, self._dev)
            grant = None
            for table in tables:
                for known, g in table.items():
                    if hmac.compare_digest(known, d):
                        grant = grant or g
        if grant is None:
            return Verdict(None, "unknown")
        if grant.dev and not self.loopback:
            return Verdict(None, "dev-token-off-loopback")
        if grant.expires is not None and self._clock() >= grant.expires:
            return Verdict(None, "expired")
        return Verdict(grant.principal)

    def lookup(self, token: str | None) -> Principal | None:
        return self.check(token).principal


REFUSAL_TEXT = {
    "missing": "missing bearer token (Authorization: Bearer <token>)",
    "unknown": "unknown or revoked token",
    "expired": "token expired (mint a new one with `sar gs token`)",
    "dev-token-off-loopback": "development tokens are refused: this ground station is not "
                              "bound to loopback (mint a token with `sar gs token`)",
    "forbidden": "this needs the operator role",
}


class RefusalLimiter:
    """Refused requests go to the audit log, but a client hammering the API must not fill the
    database: at most one entry per (client, reason) per `interval_s`; the next entry says how
    many were folded into it."""

    def __init__(self, interval_s: float = 10.0, clock=time.monotonic, max_keys: int = 4096):
        self.interval_s, self._clock, self._max = interval_s, clock, max_keys
        self._last: dict[tuple, float] = {}
        self._folded: collections.Counter = collections.Counter()
        self._lock = threading.Lock()

    def admit(self, key: tuple) -> int | None:
        """None: fold this one; otherwise the number folded since the last admitted one."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._folded[key] += 1
                return None
            if len(self._last) >= self._max:  # forget the oldest half, never grow unbounded
                for k, _ in sorted(self._last.items(), key=lambda kv: kv[1])[:self._max // 2]:
                    self._last.pop(k, None)
                    self._folded.pop(k, None)
            self._last[key] = now
            return self._folded.pop(key, 0)
