"""Storage: SQLAlchemy models, engines, Alembic migrations and the database work queue.

Imports `grasp/` only (never service/, training/, sim_worker/, torch or mujoco). See
`db/README.md`."""
