"""Bearer-token authentication and roles (design.md section 9).

Roles are ordered: `cell` (sample grasps, read everything), `operator` (+ register objects,
add primitives, seed, activate models), `admin` (+ manage tokens). Tokens are stored as their
SHA-256 only (`db.tokens`).

Open mode: with no live token in the database and the service bound to loopback, every
request is allowed (as `admin`) and the start-up log says so loudly. Bound to any other
interface the service refuses to start without a token (`check_startup`). Open mode is
re-evaluated by the registry's refresh loop (`AuthState.refresh`), so creating the first
token closes it within `HGG_MODEL_REFRESH_S` without a restart.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy.engine import Engine

from db.engine import session_factory
from db.models import Role, utcnow
from db.tokens import LAST_USED_RESOLUTION_S, has_tokens, lookup_token
from service.errors import Forbidden, NotAuthenticated

log = logging.getLogger(__name__)

ROLE_RANK = {Role.CELL.value: 0, Role.OPERATOR.value: 1, Role.ADMIN.value: 2}


class StartupRefused(RuntimeError):
    """The configuration is unsafe to serve (a public interface without any token)."""


@dataclass(frozen=True)
class Principal:
    """Who is calling: a token's name and role, or the open-mode caller."""

    name: str
    role: str
    token_id: int | None

    def allows(self, role: str) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


OPEN_PRINCIPAL = Principal(name="open-mode", role=Role.ADMIN.value, token_id=None)


def check_startup(engine: Engine, host: str, loopback: bool, *, announce: bool = True) -> bool:
    """Whether the service runs open; raises `StartupRefused` for a public bind without
    tokens. With `announce`, logs the mode (open mode loudly)."""
    with session_factory(engine, read_only=True)() as session:
        tokens = has_tokens(session)
    if tokens:
        if announce:
            log.info("authentication: bearer tokens required")
        return False
    if not loopback:
        raise StartupRefused(
            f"refusing to serve on {host} without API tokens: create one with "
            "`python -m service token create --role admin`, or bind to 127.0.0.1"
        )
    if announce:
        log.warning(
            "OPEN MODE: no API token exists, so every request on %s is allowed without "
            "authentication. Create a token (`python -m service token create --role admin`) "
            "to require them.",
            host,
        )
    return True


class AuthState:
    """Whether the service is open, kept current by `refresh` (called periodically)."""

    def __init__(self, engine: Engine, *, loopback: bool, open_mode: bool) -> None:
        self._read = session_factory(engine, read_only=True)
        self._write = session_factory(engine)
        self.loopback = loopback
        self.open_mode = open_mode and loopback

    def refresh(self) -> None:
        with self._read() as session:
            tokens = has_tokens(session)
        now_open = self.loopback and not tokens
        if now_open != self.open_mode:
            if now_open:
                log.warning("OPEN MODE: the last API token was revoked; requests are open")
            else:
                log.info("authentication: a token exists now; bearer tokens required")
        self.open_mode = now_open

    def authenticate(self, authorization: str | None) -> Principal:
        """The caller of a request with this `Authorization` header (blocking: one query)."""
        if authorization is None or not authorization.strip():
            if self.open_mode:
                return OPEN_PRINCIPAL
            raise NotAuthenticated(
                "this operation needs a bearer token: send 'Authorization: Bearer <token>'",
                field="Authorization",
                headers={"WWW-Authenticate": "Bearer"},
            )
        scheme, _, raw = authorization.strip().partition(" ")
        if scheme.lower() != "bearer" or not raw.strip():
            raise NotAuthenticated(
                "the Authorization header must be 'Bearer <token>'",
                field="Authorization",
                headers={"WWW-Authenticate": "Bearer"},
            )
        with self._read() as session:
            token = lookup_token(session, raw.strip(), touch=False)
            stale = token is not None and (
                token.last_used_at is None
                or utcnow() - token.last_used_at > timedelta(seconds=LAST_USED_RESOLUTION_S)
            )
            principal = None if token is None else Principal(token.name, token.role, token.id)
        if stale:
            # A write at most once a minute per token: on SQLite every write takes the lock.
            with self._write.begin() as session:
                lookup_token(session, raw.strip(), touch=True)
        if principal is None:
            raise NotAuthenticated(
                "unknown or revoked token",
                field="Authorization",
                headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
            )
        return principal


def require(principal: Principal, role: str, action: str) -> Principal:
    if not principal.allows(role):
        raise Forbidden(
            f"{action} needs the {role} role; token {principal.name!r} has {principal.role}",
            field="Authorization",
        )
    return principal
