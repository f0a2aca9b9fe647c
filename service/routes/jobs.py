"""`/jobs/{id}` and `/objects/{id}/jobs`: training, seeding and evaluator jobs."""

from __future__ import annotations

from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Path, Query

from db.models import Job
from service import catalog
from service.deps import DEFAULT_LIMIT, CellRole, Cursor, DatabaseDep, Limit, ObjectIdPath
from service.errors import AUTH_PROBLEMS, UnknownJob, problem_responses
from service.pagination import decode_time_cursor, encode_cursor
from service.schemas import JobKindName, JobList, JobOut, Label, QueueState

router = APIRouter(tags=["jobs"])

JobIdPath = Annotated[Label, Path(min_length=1, max_length=64, description="job id")]


@router.get(
    "/jobs/{job_id}",
    response_model=JobOut,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def get_job(job_id: JobIdPath, _: CellRole, db: DatabaseDep) -> JobOut:
    """A job's state, progress, result or error."""
    with db.read() as session:
        job = session.get(Job, job_id)
        if job is None:
            raise UnknownJob(f"no job {job_id!r}", field="job_id")
        return JobOut.model_validate(job, from_attributes=True)


@router.get(
    "/objects/{object_id}/jobs",
    response_model=JobList,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def list_jobs(
    object_id: ObjectIdPath,
    _: CellRole,
    db: DatabaseDep,
    kind: Annotated[JobKindName | None, Query(description="only jobs of this kind")] = None,
    status: Annotated[QueueState | None, Query(description="only jobs in this state")] = None,
    cursor: Cursor = None,
    limit: Limit = DEFAULT_LIMIT,
) -> JobList:
    """The object's jobs, newest first, a page at a time: its training jobs (one per upload
    of primitives, at most one pending), seeding jobs and the evaluator refits the trainer
    queues itself, which no response names."""
    listing = f"jobs:{object_id}"
    with db.read() as session:
        catalog.get_object(session, object_id)
        query = sa.select(Job).where(Job.object_id == object_id)
        if kind is not None:
            query = query.where(Job.kind == kind)
        if status is not None:
            query = query.where(Job.status == status)
        if cursor is not None:
            created_at, before = decode_time_cursor(cursor, listing)
            query = query.where(
                sa.or_(
                    Job.created_at < created_at,
                    sa.and_(Job.created_at == created_at, Job.id < before),
                )
            )
        rows = list(
            session.scalars(query.order_by(Job.created_at.desc(), Job.id.desc()).limit(limit + 1))
        )
        page = [JobOut.model_validate(row, from_attributes=True) for row in rows[:limit]]
    last = rows[limit - 1] if len(rows) > limit else None
    next_cursor = (
        None if last is None else encode_cursor(listing, last.created_at.isoformat(), last.id)
    )
    return JobList(object_id=object_id, jobs=page, next_cursor=next_cursor)
