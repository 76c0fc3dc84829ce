"""API tokens: random secrets shown once, stored as SHA-256 hashes, looked up with a cache."""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Literal

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db.models import ApiToken

Role = Literal["admin", "agent", "viewer"]
TOKEN_PREFIX = "vlp_"


@dataclass(frozen=True)
class Principal:
    role: Role
    agent_id: int | None = None
    token_id: int | None = None

    @property
    def actor(self) -> str:
        """Who, for the audit log: the bootstrap admin or a token id."""
        if self.token_id is None:
            return self.role
        return f"{self.role}:token-{self.token_id}"


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def new_secret() -> str:
    """A prefixed random token (32 random bytes, URL-safe)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def issue_token(session: Session, role: Role, agent_id: int | None = None) -> tuple[ApiToken, str]:
    """Create a token row (hash only) and return it with the secret, which is never stored."""
    secret = new_secret()
    row = ApiToken(
        role=role,
        agent_id=agent_id,
        token_hash=hash_token(secret),
        prefix=secret[len(TOKEN_PREFIX) :][:8],
    )
    session.add(row)
    session.flush()
    return row, secret


class TokenVerifier:
    """Resolves a bearer token to a principal; caches DB look-ups for ``cache_s`` seconds."""

    def __init__(self, admin_token: str, cache_s: float = 5.0) -> None:
        self._admin_hash = hash_token(admin_token)
        self._cache_s = cache_s
        self._cache: dict[str, tuple[Principal | None, float]] = {}

    def cached(self, token: str) -> tuple[bool, Principal | None]:
        """(hit, principal) from the admin secret or the cache, without touching the DB."""
        digest = hash_token(token)
        if hmac.compare_digest(digest, self._admin_hash):
            return True, Principal(role="admin")
        entry = self._cache.get(digest)
        if entry is not None and entry[1] > time.monotonic():
            return True, entry[0]
        return False, None

    def lookup(self, session: Session, token: str) -> Principal | None:
        hit, principal = self.cached(token)
        if hit:
            return principal
        digest = hash_token(token)
        row = session.scalar(select(ApiToken).where(ApiToken.token_hash == digest))
        found = None
        ttl = self._cache_s
        if row is not None and row.revoked_at is None:
            remaining = (
                None
                if row.expires_at is None
                else (row.expires_at - datetime.now(UTC)).total_seconds()
            )
            if remaining is None or remaining > 0:
                found = Principal(role=row.role, agent_id=row.agent_id, token_id=row.id)  # type: ignore[arg-type]
                if remaining is not None:
                    ttl = min(ttl, remaining)
        if len(self._cache) > 10_000:
            self._cache.clear()
        self._cache[digest] = (found, time.monotonic() + ttl)
        return found

    def invalidate(self) -> None:
        self._cache.clear()


def list_tokens(session: Session) -> list[ApiToken]:
    return list(session.scalars(select(ApiToken).order_by(ApiToken.id)))


def get_token(session: Session, token_id: int) -> ApiToken:
    from app.services.errors import NotFound

    row = session.get(ApiToken, token_id)
    if row is None:
        raise NotFound(f"token {token_id} not found")
    return row


def revoke_token(session: Session, token_id: int) -> ApiToken:
    row = get_token(session, token_id)
    if row.revoked_at is None:
        row.revoked_at = datetime.now(UTC)
        session.commit()
    return row


def rotate_token(session: Session, token_id: int, overlap_s: float) -> tuple[ApiToken, str]:
    """A new token with the same role and agent; the old one keeps working ``overlap_s``."""
    from app.services.errors import Conflict

    old = get_token(session, token_id)
    now = datetime.now(UTC)
    if old.revoked_at is not None or (old.expires_at is not None and old.expires_at <= now):
        raise Conflict(f"token {token_id} is no longer valid; issue a new one instead")
    until = now + timedelta(seconds=overlap_s)
    if old.expires_at is None or old.expires_at > until:
        old.expires_at = until
    row, secret = issue_token(session, old.role, old.agent_id)  # type: ignore[arg-type]
    session.commit()
    return row, secret
