"""Fixtures of the fault tests: a database (SQLite and Postgres) holding the demo object, and
queries that tell what happened to the queue."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import sqlalchemy as sa
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from db.engine import make_engine, session_factory
from db.models import Candidate, Outcome
from grasp.objects import ObjectModel
from tests.faults.factories import add_candidate_rows, add_demo_object, demo_object


@dataclass
class QueueDatabase:
    """A migrated database with the demo object, and what the fault tests ask of it."""

    url: str
    backend: str
    engine: Engine
    sessions: sessionmaker[Session]
    obj: ObjectModel

    def add_candidates(self, n: int, seed: int = 0) -> list[str]:
        with self.sessions.begin() as session:
            return add_candidate_rows(session, self.obj, n, seed)

    def status_counts(self) -> dict[str, int]:
        with self.sessions() as session:
            rows = session.execute(
                sa.select(Candidate.status, sa.func.count()).group_by(Candidate.status)
            )
            return {status: int(n) for status, n in rows}

    def outcome_counts(self) -> dict[str, int]:
        """Outcomes per candidate id (the primary key makes more than one impossible; this
        also proves none is missing)."""
        with self.sessions() as session:
            rows = session.execute(
                sa.select(Outcome.candidate_id, sa.func.count()).group_by(Outcome.candidate_id)
            )
            return {cid: int(n) for cid, n in rows}

    def running_by_worker(self) -> dict[str, int]:
        with self.sessions() as session:
            rows = session.execute(
                sa.select(Candidate.claimed_by, sa.func.count())
                .where(Candidate.status == "running")
                .group_by(Candidate.claimed_by)
            )
            return {str(w): int(n) for w, n in rows}

    def done_by_worker(self) -> dict[str, int]:
        with self.sessions() as session:
            rows = session.execute(
                sa.select(Candidate.claimed_by, sa.func.count())
                .where(Candidate.status == "done")
                .group_by(Candidate.claimed_by)
            )
            return {str(w): int(n) for w, n in rows}

    def all_done(self, n: int) -> bool:
        try:
            return self.status_counts().get("done", 0) == n
        except sa.exc.OperationalError:  # the database is away in an outage test
            return False


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def queue_db(
    request: pytest.FixtureRequest, fresh_database_url: Callable[[str], str]
) -> Iterator[QueueDatabase]:
    url = fresh_database_url(request.param)
    engine = make_engine(url)
    sessions = session_factory(engine)
    obj = demo_object()
    with sessions.begin() as session:
        add_demo_object(session, obj)
    yield QueueDatabase(url, request.param, engine, sessions, obj)
    engine.dispose()
