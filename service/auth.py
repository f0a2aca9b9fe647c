"""Bearer-token authentication and roles (design.md section 9).

Roles are ordered: `cell` (sample grasps, read everything), `operator` (+ register objects,
add primitives, seed, activate models), `admin` (+ manage tokens). Tokens are stored as their
SHA-256 only (`db.tokens`).

Open mode: while no token was ever created in the database and the service is bound to
loopback, every request is allowed (as `admin`) and the start-up log says so loudly. A revoked
token still counts (`db.tokens` marks revoked tokens, it never deletes them): revoking the last
one leaves the service closed, not open to anyone who asks `POST /tokens` for an admin token;
`python -m service token create` is the way back in. Bound to any other interface the service
refuses to start without a live token (`check_startup`). The registry's refresh loop
(`AuthState.refresh`) ends open mode within `HGG_MODEL_REFRESH_S` of the first token, without
a restart, and nothing in a running process opens it again.

`service.gate` authenticates each request from its headers before its body is read, and hands
the caller on in the scope (`PRINCIPAL_SCOPE_KEY`) to the routes' role checks.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from datetime import timedelta

import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from db.engine import brief_lock_wait, session_factory
from db.models import Role, Token, utcnow
from db.tokens import LAST_USED_RESOLUTION_S, has_tokens, lookup_token
from service.errors import Forbidden, NotAuthenticated

log = logging.getLogger(__name__)

ROLE_RANK = {Role.CELL.value: 0, Role.OPERATOR.value: 1, Role.ADMIN.value: 2}

TOUCH_LOCK_WAIT_S = 0.25
"""How long the `last_used_at` bookkeeping write waits for the write lock (SQLite's database
lock, a Postgres row lock) before it is given up. It rides on a request that may write nothing
(sampling): with the engine's busy timeout (30 s) a writer holding the lock held that request
30 s and then failed it with a 503."""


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

PRINCIPAL_SCOPE_KEY = "hgg.principal"
"""The ASGI scope key under which `service.gate` leaves the request's `Principal`."""


def tokens_ever_created(session: Session) -> bool:
    """Whether the tokens table holds any token, revoked ones included: open mode is for a
    database that never had one. (Here rather than in `db.tokens`, whose `has_tokens` counts
    live tokens only.)"""
    return session.scalar(sa.select(Token.id).limit(1)) is not None


def check_startup(engine: Engine, host: str, loopback: bool, *, announce: bool = True) -> bool:
    """Whether the service runs open; raises `StartupRefused` for a public bind without
    tokens. With `announce`, logs the mode (open mode loudly)."""
    with session_factory(engine, read_only=True)() as session:
        live = has_tokens(session)
        ever = live or tokens_ever_created(session)
    if live:
        if announce:
            log.info("authentication: bearer tokens required")
        return False
    if not loopback:
        why = "every API token is revoked" if ever else "no API token exists"
        raise StartupRefused(
            f"refusing to serve on {host} without API tokens ({why}): create one with "
            "`python -m service token create --role admin`, or bind to 127.0.0.1"
        )
    if ever:
        if announce:
            log.warning(
                "authentication: bearer tokens required, and every API token is revoked, so "
                "no request on %s will be allowed: the service runs open only while its "
                "database never held a token. Create one with `python -m service token "
                "create --role admin`.",
                host,
            )
        return False
    if announce:
        log.warning(
            "OPEN MODE: no API token was ever created, so every request on %s is allowed "
            "without authentication (from loopback names and same-origin pages only). Create "
            "a token (`python -m service token create --role admin`) to require them; open "
            "mode then ends for good, revoked tokens included.",
            host,
        )
    return True


class AuthState:
    """Whether the service is open, kept current by `refresh` (called periodically)."""

    def __init__(self, engine: Engine, *, loopback: bool, open_mode: bool) -> None:
        self._engine = engine
        self._read = session_factory(engine, read_only=True)
        self.loopback = loopback
        self.open_mode = open_mode and loopback
        # Monotonic time of each token's last `last_used_at` write attempt in this process:
        # one attempt per token per `LAST_USED_RESOLUTION_S`, so concurrent requests do not
        # all queue for the lock, and a failed attempt is not repeated on every request.
        self._touched: dict[int, float] = {}
        self._touched_lock = threading.Lock()

    def refresh(self) -> None:
        """End open mode once a token exists. Never the other way: a token revoked, or
        deleted by hand, leaves the service closed."""
        if not self.open_mode:
            return
        with self._read() as session:
            ever = tokens_ever_created(session)
        if ever:
            log.info("authentication: a token exists now; bearer tokens required")
            self.open_mode = False

    def authenticate(self, authorization: str | None) -> Principal:
        """The caller of a request with this `Authorization` header (blocking: one query, and
        at most once a minute per token a bookkeeping write that waits `TOUCH_LOCK_WAIT_S`
        at most)."""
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
        if stale and principal is not None and self._touch_due(principal.token_id):
            self._touch(raw.strip(), principal)
        if principal is None:
            raise NotAuthenticated(
                "unknown or revoked token",
                field="Authorization",
                headers={"WWW-Authenticate": 'Bearer error="invalid_token"'},
            )
        return principal

    def _touch_due(self, token_id: int | None) -> bool:
        if token_id is None:
            return False
        now = time.monotonic()
        with self._touched_lock:
            last = self._touched.get(token_id)
            if last is not None and now - last < LAST_USED_RESOLUTION_S:
                return False
            self._touched[token_id] = now
            return True

    def _touch(self, raw: str, principal: Principal) -> None:
        """Record the token's use (`last_used_at`), best effort: a write that cannot take the
        lock within `TOUCH_LOCK_WAIT_S` is logged and skipped, never the request's failure."""
        try:
            with brief_lock_wait(self._engine, TOUCH_LOCK_WAIT_S) as session:
                lookup_token(session, raw, touch=True)
        except SQLAlchemyError as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
            log.warning(
                "token %r: last_used_at not recorded (the database did not take the write "
                "within %.2f s): %s",
                principal.name,
                TOUCH_LOCK_WAIT_S,
                reason,
                extra={"token_id": principal.token_id},
            )


def require(principal: Principal, role: str, action: str) -> Principal:
    if not principal.allows(role):
        raise Forbidden(
            f"{action} needs the {role} role; token {principal.name!r} has {principal.role}",
            field="Authorization",
        )
    return principal
