"""`/jobs/{id}`: training and seeding jobs."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from db.models import Job
from service.deps import CellRole, DatabaseDep
from service.errors import AUTH_PROBLEMS, UnknownJob, problem_responses
from service.schemas import JobOut

router = APIRouter(tags=["jobs"])

JobIdPath = Annotated[str, Path(min_length=1, max_length=64, description="job id")]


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
