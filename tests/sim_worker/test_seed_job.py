"""Seeding jobs on the pool (`sim_worker.seed_job`): the successes become the object's
primitives and queue its training in one transaction; bad jobs fail for good with the reason;
a stopping worker gives the job back. Real database, real trials (small budgets)."""

from __future__ import annotations

import sqlite3
import time
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from db import queue
from db.engine import SQLITE_BUSY_TIMEOUT_S, make_engine, session_factory
from db.lease import HEARTBEAT_LOCK_WAIT_S, JobHeartbeat
from db.models import Candidate, Job, JobKind, Outcome, Primitive
from db.queue import claim_jobs, complete_job, enqueue_job
from sim_worker.pool import PoolSettings, SimWorker, StopFlag
from sim_worker.seed_job import SEEDED_TRAIN_CONFIG, SeedJobs
from tests.faults.factories import OBJECT_ID, add_demo_object
from tests.sim_worker.conftest import seconds_to_stop_while_locked
from training.outcomes import labelled_from_database

SMALL_SEEDING = {"batch_size": 16, "max_trials": 64, "time_budget_s": 120.0}


def settings(url: str, **overrides: Any) -> PoolSettings:
    values: dict[str, Any] = dict(
        database_url=url, workers=1, lease_s=10.0, poll_s=0.1, seed_processes=1,
        seed_overrides=SMALL_SEEDING,
    )
    values.update(overrides)
    return PoolSettings(**values)


@pytest.fixture
def sessions(sqlite_database_url: str) -> Iterator[Any]:
    engine = make_engine(sqlite_database_url)
    factory = session_factory(engine)
    with factory.begin() as session:
        add_demo_object(session)
    yield factory
    engine.dispose()


def _queue(sessions: Any, payload: dict[str, Any]) -> str:
    with sessions.begin() as session:
        return str(enqueue_job(session, JobKind.SEED, OBJECT_ID, payload).id)


def _job(session: Session, job_id: str) -> Job:
    job = session.get(Job, job_id)
    assert job is not None
    return job


def test_a_seeding_job_stores_primitives_and_queues_training(
    sqlite_database_url: str, sessions: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    job_id = _queue(sessions, {"count": 6})
    stages: list[str] = []
    set_progress = queue.set_progress

    def recorded(session: Session, job: str, worker: str, value: float, **kwargs: Any) -> bool:
        if kwargs.get("stage") is not None:
            stages.append(kwargs["stage"])
        return set_progress(session, job, worker, value, **kwargs)

    monkeypatch.setattr(queue, "set_progress", recorded)
    worker = SimWorker(settings(sqlite_database_url), 0, StopFlag())
    assert worker.step() is True  # no candidate waiting: the worker ran the seeding job
    assert worker.step() is False  # and nothing is left
    assert stages == ["trials", "storing"]  # what `GET /jobs/{id}` says it is doing
    with sessions() as session:
        job = _job(session, job_id)
        assert job.status == "done" and job.stage is None, job.last_error
        result = job.result or {}
        prims = list(session.scalars(sa.select(Primitive).where(Primitive.object_id == OBJECT_ID)))
        assert result["primitives"] == len(prims) > 0
        assert result["trials"] <= SMALL_SEEDING["max_trials"] and result["seed"] == 0
        assert {p.source for p in prims} == {"seeded"}
        assert all(p.stable_pose is not None and p.grasp_type.startswith("seed_c") for p in prims)
        train = _job(session, result["training_job"])
        assert train.kind == "train" and train.status == "pending"
        assert train.payload["train_config"] == dict(SEEDED_TRAIN_CONFIG)
        # Every trial, failures included, is stored as a labelled outcome of origin `seed`:
        # done at once (the pool never claims them), full profile, the successes holding
        # the primitives.
        seeded = labelled_from_database(session, OBJECT_ID)
        assert result["outcomes"] == result["trials"] == len(seeded) > result["successes"]
        assert set(seeded.origins) == {"seed"}
        assert int(seeded.success.sum()) == result["successes"]
        statuses = set(session.scalars(sa.select(Candidate.status)))
        assert statuses == {"done"}
        for p in prims:
            grasp = np.array([p.x, p.y, p.z, p.qx, p.qy, p.qz, p.qw, p.theta])
            nearest = np.abs(seeded.grasps - grasp).max(axis=1).argmin()
            np.testing.assert_allclose(seeded.grasps[nearest], grasp, atol=1e-9)
            assert seeded.success[nearest]


@pytest.mark.parametrize(
    ("payload", "reason"),
    [({"count": 0}, "payload count must be an integer"), ({"seed": -1}, "payload seed")],
)
def test_a_bad_payload_fails_for_good_without_trials(
    sqlite_database_url: str, sessions: Any, payload: dict[str, Any], reason: str
) -> None:
    job_id = _queue(sessions, payload)
    assert SimWorker(settings(sqlite_database_url), 0, StopFlag()).step() is True
    with sessions() as session:
        job = _job(session, job_id)
        assert job.status == "failed" and job.attempts == 1
        assert reason in (job.error or "")
        assert session.scalar(sa.select(sa.func.count()).select_from(Primitive)) == 0


def test_a_stopping_worker_gives_the_job_back(sqlite_database_url: str, sessions: Any) -> None:
    job_id = _queue(sessions, {"count": 6})
    stop = StopFlag()
    worker = SimWorker(settings(sqlite_database_url), 0, stop)
    stop.set()  # takes effect after the first batch of trials
    assert worker.seed_jobs.step() is True
    with sessions() as session:
        job = _job(session, job_id)
        assert job.status == "pending" and job.attempts == 0  # the attempt given back
        assert session.scalar(sa.select(sa.func.count()).select_from(Primitive)) == 0


def test_a_job_given_back_goes_on_from_its_trials_to_the_uninterrupted_result(
    sqlite_database_url: str, sessions: Any
) -> None:
    """A stopped seeding job used to run every trial again at its next attempt; it now
    replays the trials its checkpoint holds and ends where an uninterrupted run ends."""
    payload = {"count": 6, "seed": 0}
    interrupted = _queue(sessions, payload)
    stopping = SimWorker(settings(sqlite_database_url), 0, StopFlag())
    stopping.stop.set()  # takes effect after the first batch of trials
    assert stopping.seed_jobs.step() is True
    with sessions() as session:
        job = _job(session, interrupted)
        assert job.status == "pending" and job.checkpoint is not None
        assert len(job.checkpoint["trials"]) == SMALL_SEEDING["batch_size"]
    assert SimWorker(settings(sqlite_database_url), 1, StopFlag()).seed_jobs.step() is True
    whole = _queue(sessions, payload)  # the same seeding, never stopped
    assert SimWorker(settings(sqlite_database_url), 2, StopFlag()).seed_jobs.step() is True
    with sessions() as session:
        resumed, reference = _job(session, interrupted), _job(session, whole)
        assert resumed.status == reference.status == "done", resumed.last_error
        assert resumed.checkpoint is None and reference.checkpoint is None  # cleared at the end
        first, second = dict(resumed.result or {}), dict(reference.result or {})
        assert first.pop("replayed") == SMALL_SEEDING["batch_size"] and second.pop("replayed") == 0
        for key in ("trials", "successes", "primitives", "clusters", "per_pose", "stopped"):
            assert first[key] == second[key], key
        # Both runs stored the same trials and the same primitives: each one twice.
        trials = Counter(
            (round(c.x, 9), round(c.y, 9), round(c.z, 9), round(c.theta, 9), o.success)
            for c, o in session.execute(sa.select(Candidate, Outcome).join(Outcome))
        )
        assert sum(trials.values()) == 2 * first["trials"] and set(trials.values()) == {2}
        prims = Counter(
            (round(p.x, 9), round(p.y, 9), round(p.z, 9), p.stable_pose)
            for p in session.scalars(sa.select(Primitive))
        )
        assert set(prims.values()) == {2}


def test_a_stop_the_database_does_not_take_is_reported_as_unsettled(
    sqlite_database_url: str, sessions: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """Stopping while another writer holds the database's lock: the release is not written,
    so the job is left to its lease, and the log says that (not "released")."""
    job_id = _queue(sessions, {"count": 6})
    worker = SimWorker(settings(sqlite_database_url, sqlite_busy_timeout_s=0.2), 0, StopFlag())
    with sessions.begin() as session:
        [row] = claim_jobs(session, worker.worker_id, kinds=[JobKind.SEED], lease_s=60)
    worker.stop.set()  # takes effect after the first batch of trials
    holder = sqlite3.connect(make_url(sqlite_database_url).database or "", isolation_level=None)
    caplog.set_level("INFO")
    try:
        holder.execute("BEGIN IMMEDIATE")
        status = worker.seed_jobs.run(row.id, OBJECT_ID, {"count": 6})
        holder.execute("ROLLBACK")
    finally:
        holder.close()
    assert status == "unsettled"
    [line] = [r.getMessage() for r in caplog.records if f"seed job {job_id} of" in r.getMessage()]
    assert "unsettled (released, not written: it runs again after its lease)" in line
    with sessions() as session:
        job = _job(session, job_id)
        assert job.status == "running" and job.lease_until is not None  # the lease frees it


def test_a_heartbeat_after_the_job_ended_is_not_a_take_over(
    sessions: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A beat landing after the worker completed its job warned "taken over by another
    worker" at the end of a good seeding; a job another worker holds still is one."""
    ended = _queue(sessions, {"count": 6})
    with sessions.begin() as session:
        [row] = claim_jobs(session, "w-1", kinds=[JobKind.SEED], lease_s=60)
        complete_job(session, row.id, "w-1", {"primitives": 6})
    late = JobHeartbeat(sessions, "w-1", ended, lease_s=0.2, what="seed job")
    late.start()
    time.sleep(0.3)
    late.stop()
    assert not late.lost.is_set()
    assert "taken over" not in caplog.text
    with sessions.begin() as session:
        other = enqueue_job(session, JobKind.SEED, OBJECT_ID, {"count": 6})
        claim_jobs(session, "w-3", kinds=[JobKind.SEED], lease_s=60)
    held_elsewhere = JobHeartbeat(sessions, "w-2", other.id, lease_s=0.2, what="seed job")
    held_elsewhere.start()
    assert held_elsewhere.lost.wait(5)
    held_elsewhere.stop()
    assert f"w-2: seed job {other.id} was taken over by another worker" in caplog.text



def test_a_job_beat_waiting_for_a_locked_file_does_not_hold_the_jobs_end(
    sqlite_database_url: str, sessions: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A job's beat in flight while another process holds the SQLite write lock waits
    `HEARTBEAT_LOCK_WAIT_S`, not the 30 s busy timeout: the job's end waits for it (as the
    sim pool's batch heartbeat did, whose stopping worker overran its grace)."""
    job_id = _queue(sessions, {"count": 6})
    with sessions.begin() as session:
        claim_jobs(session, "w-1", kinds=[JobKind.SEED], lease_s=60)
    beat = JobHeartbeat(sessions, "w-1", job_id, lease_s=0.2, what="seed job")
    stopped_s = seconds_to_stop_while_locked(sqlite_database_url, beat)
    assert stopped_s < HEARTBEAT_LOCK_WAIT_S + 3.0 < SQLITE_BUSY_TIMEOUT_S, stopped_s
    assert "w-1: seed job heartbeat failed: " in caplog.text  # and the next beat tries again
    assert not beat.lost.is_set()


def test_unknown_seed_overrides_are_refused_at_start() -> None:
    with pytest.raises(ValueError, match="unknown seed config field 'budget'"):
        settings("sqlite://", seed_overrides={"budget": 3})


def test_a_database_outage_during_a_seeding_job_is_logged_once_and_its_end(
    sqlite_database_url: str, sessions: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A seeding job's writes retried through an outage: one line when it starts and one
    when it ends (it was a line at every retry)."""
    jobs = SeedJobs(settings(sqlite_database_url, db_retry_max_s=0.01), "w-1", sessions,
                    StopFlag())  # fmt: skip
    failures = iter([True] * 6 + [False])

    def write(session: Session) -> int:
        if next(failures):
            raise sa.exc.OperationalError("INSERT", {}, sqlite3.OperationalError("locked"))
        return 7

    with caplog.at_level("WARNING", logger="sim_worker.seed_job"):
        assert jobs._database("store primitives", write) == 7
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    assert "database unavailable (store primitives: " in lines[0]
    assert "works again after 0 s (6 failed attempts)" in lines[1]
