"""Objects by name for the offline commands (design.md section 11): `--object NAME` is a
bundled asset or, when `HGG_DATABASE_URL` is set, an object in that database."""

from __future__ import annotations

import os

from db.engine import make_engine, session_factory
from db.models import ObjectRecord
from grasp.objects import ObjectModel, UnknownObjectError, asset_names, load_asset


def database_url_from_env() -> str | None:
    return os.environ.get("HGG_DATABASE_URL") or None


def stored_object(url: str, object_id: str) -> ObjectModel | None:
    """The object `object_id` of the database at `url`, or None."""
    engine = make_engine(url)
    try:
        with session_factory(engine, read_only=True)() as session:
            row = session.get(ObjectRecord, object_id)
            return None if row is None else row.to_model()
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
