"""Objects by name for the offline commands (design.md section 11): `--object NAME` is a
bundled asset or, when `HGG_DATABASE_URL` is set, an object in that database."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import sqlalchemy as sa
from sqlalchemy.orm import Session

from db.engine import DatabaseURLError, make_engine, redact, session_factory
from db.migrate import SchemaNotReady, require_schema
from db.models import ObjectRecord
from grasp.objects import ObjectModel, UnknownObjectError, asset_names, load_asset


class ObjectDatabaseError(UnknownObjectError):
    """The database of `HGG_DATABASE_URL` cannot be asked for objects: missing, not
    migrated or unreachable. The commands give it as their one-line usage error (exit 2)."""


def database_url_from_env() -> str | None:
    return os.environ.get("HGG_DATABASE_URL") or None


def stored_object(url: str, object_id: str) -> ObjectModel | None:
    """The object `object_id` of the database at `url`, or None (`ObjectDatabaseError`:
    `reading`)."""
    with reading(url) as session:
        row = session.get(ObjectRecord, object_id)
        return None if row is None else row.to_model()


@contextmanager
def reading(url: str) -> Iterator[Session]:
    """A read-only session on the database at `url` for an offline command;
    `ObjectDatabaseError` when it cannot be read: a SQLite path that names no file (not
    created: it is a typo), a database of no or another revision, a server not there."""
    try:
        require_schema(url)
    except (SchemaNotReady, DatabaseURLError) as exc:  # also a URL of no database we serve
        raise ObjectDatabaseError(f"HGG_DATABASE_URL: {exc}") from None
    engine = make_engine(url)
    try:
        with session_factory(engine, read_only=True)() as session:
            yield session
    except sa.exc.SQLAlchemyError as exc:  # unreachable (require_schema lets that pass)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ObjectDatabaseError(
            f"HGG_DATABASE_URL: {redact(url)} cannot be read: {first}"
        ) from None
    finally:
        engine.dispose()


def resolve_object(object_id: str, url: str | None = None) -> ObjectModel:
    """The database's object when `url` is given and holds it (an uploaded part, or a demo
    object as the service stores it), else the bundled asset; `UnknownObjectError` names
    what was looked at."""
    if url:
        found = stored_object(url, object_id)
        if found is not None:
            return found
    if object_id in asset_names():
        return load_asset(object_id)
    bundled = ", ".join(asset_names()) or "none"
    if url:
        raise UnknownObjectError(
            f"unknown object {object_id!r}: neither in HGG_DATABASE_URL nor a bundled asset "
            f"({bundled})"
        )
    raise UnknownObjectError(
        f"unknown object {object_id!r}: not a bundled asset ({bundled}); set "
        "HGG_DATABASE_URL for an object of the service's database"
    )
