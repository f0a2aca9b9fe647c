"""A job's checkpoint: what an interrupted attempt had done, for the next to go on from.

Revision ID: 0003_job_checkpoint
Revises: 0002_one_active_seed_job
Create Date: 2026-12-15

A seeding job stopped between its batches of trials (a worker's SIGTERM, a restart) was
given back and its next attempt ran every trial again (720 trials in one audit). The job now
keeps the trials it has run in `jobs.checkpoint` (JSON, NULL when there is none) and the next
attempt replays them instead of running them.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003_job_checkpoint"
down_revision: str | None = "0002_one_active_seed_job"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("checkpoint", sa.JSON(none_as_null=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("checkpoint")
