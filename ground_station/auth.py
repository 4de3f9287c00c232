"""Bearer tokens with roles. viewer: read everything; operator: also command and edit.

A token is kept as its SHA-256 only (a tokens file written by `sar gs token` never holds the
secret); lookup compares digests in constant time.
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from dataclasses import dataclass
from pathlib import Path

from ground_station.config import DEV_TOKENS, GroundStationConfig

log = logging.getLogger("sar.ground_station.auth")
ROLES = ("viewer", "operator")
RANK = {r: i for i, r in enumerate(ROLES)}


@dataclass(frozen=True)
class Principal:
    subject: str
    role: str

    def has(self, role: str) -> bool:
        return RANK[self.role] >= RANK[role]


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _normalise(token: str) -> str:
    return token[len("sha256:"):].lower() if token.startswith("sha256:") else digest(token)


def mint_token() -> str:
    return "sar_" + secrets.token_urlsafe(24)


def parse_tokens_file(path: str | Path) -> list[tuple[str, str, str]]:
    """Lines `role subject token-or-sha256:<hex>`; # comments and blank lines ignored."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 3 or parts[0] not in ROLES:
            raise ValueError(f"{path}:{n}: expected 'viewer|operator subject token', got {line!r}")
        out.append((parts[0], parts[1], parts[2]))
    return out


class TokenAuth:
    def __init__(self, cfg: GroundStationConfig):
        self._by_digest: dict[str, Principal] = {}
        for e in cfg.tokens:
            self._by_digest[_normalise(e.token)] = Principal(e.subject, e.role)
        if cfg.tokens_file:
            if not Path(cfg.tokens_file).is_file():
                raise ValueError(f"ground_station.tokens_file {cfg.tokens_file} not found")
            for role, subject, token in parse_tokens_file(cfg.tokens_file):
                self._by_digest[_normalise(token)] = Principal(subject, role)
        if cfg.dev_tokens:
            for token, (role, subject) in DEV_TOKENS.items():
                self._by_digest.setdefault(digest(token), Principal(subject, role))
            log.warning("dev tokens enabled (dev-viewer, dev-operator): set "
                        "ground_station.dev_tokens=false on a shared network")
        if not self._by_digest:
            log.warning("no tokens configured: every request will get 401")

    def lookup(self, token: str | None) -> Principal | None:
        if not token:
            return None
        d = digest(token)
        for known, principal in self._by_digest.items():
            if hmac.compare_digest(known, d):
                return principal
        return None
