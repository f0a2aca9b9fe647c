"""Storage: SQLAlchemy models, engines, Alembic migrations and the database work queue.

Imports `grasp/` only (never service/, training/, sim_worker/, torch or mujoco). See
`db/README.md`."""

import logging as _logging

# Alembic logs each of its built-in plugins at INFO as `db.migrate` imports it: seven lines
# of noise in every command that logs at INFO and checks the schema.
_logging.getLogger("alembic.runtime.plugins").setLevel(_logging.WARNING)
