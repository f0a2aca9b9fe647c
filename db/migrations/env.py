"""Alembic environment: migrates the URL given by `db.migrate` (or `HGG_DATABASE_URL`).

`db.migrate.upgrade(url)` passes an open connection in `config.attributes["connection"]`,
made by `db.engine.make_engine`, so migrations run with the same SQLite settings (WAL,
foreign keys, `BEGIN IMMEDIATE`: DDL is transactional) as the application.
"""

from __future__ import annotations

import os

from alembic import context
from sqlalchemy.engine import Connection

from db.engine import check_foreign_keys, foreign_keys_off_for_migration, make_engine
from db.models import Base

config = context.config
target_metadata = Base.metadata


def _configure_and_run(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        compare_type=True,
        # SQLite cannot ALTER most things: later migrations use batch mode (copy and move).
        render_as_batch=connection.dialect.name == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


def run_offline() -> None:
    url = config.get_main_option("sqlalchemy.url") or os.environ.get("HGG_DATABASE_URL")
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure_and_run(connection)
        return
    url = config.get_main_option("sqlalchemy.url") or os.environ.get("HGG_DATABASE_URL")
    engine = make_engine(url)
    try:
        with engine.connect() as conn:  # the `alembic` command (a downgrade, say)
            foreign_keys_off_for_migration(conn)
            _configure_and_run(conn)
            check_foreign_keys(conn)
            conn.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
