"""`/objects/{id}/seed`: let the sim workers find primitives for an object."""

from __future__ import annotations

from fastapi import APIRouter

from db.models import JobKind
from db.queue import enqueue_job
from grasp.primitives import MIN_TRAINING_PRIMITIVES
from service import catalog
from service.deps import DatabaseDep, JsonBody, ObjectIdPath, OperatorRole
from service.errors import (
    AUTH_PROBLEMS,
    JSON_BODY_PROBLEMS,
    InvalidInput,
    SeedingInProgress,
    problem_responses,
)
from service.schemas import SeedAccepted, SeedRequest

router = APIRouter(tags=["primitives"])


@router.post(
    "/objects/{object_id}/seed",
    status_code=202,
    response_model=SeedAccepted,
    dependencies=[JsonBody],
    responses=problem_responses(*AUTH_PROBLEMS, *JSON_BODY_PROBLEMS, 404, 409, 422),
)
def seed_primitives(
    object_id: ObjectIdPath, body: SeedRequest, _: OperatorRole, db: DatabaseDep
) -> SeedAccepted:
    """Queue a seeding job: simulated trials whose successes become primitives."""
    with db.write() as session:
        catalog.get_object(session, object_id)
        have = catalog.primitive_count(session, object_id)
        if have + body.count < MIN_TRAINING_PRIMITIVES:  # its training would fail at once
            raise InvalidInput(
                f"object {object_id!r} has {have} primitives; {body.count} more would leave it "
                f"under the {MIN_TRAINING_PRIMITIVES} its training needs (the seeded ones queue "
                f"it): ask for at least {MIN_TRAINING_PRIMITIVES - have}",
                field="count",
            )
        job = enqueue_job(session, JobKind.SEED, object_id, {"count": body.count})
        # One seeding job at a time per object (`enqueue_job` hands back the one waiting or
        # running): the same request again is that job; another count must wait for it.
        queued = (job.payload or {}).get("count")
        if queued != body.count:
            raise SeedingInProgress(
                f"seeding job {job.id} of {object_id!r} is {job.status} (count {queued}); "
                f"follow GET /jobs/{job.id} and ask for {body.count} once it is done",
                field="count",
                seeding_job=job.id,
            )
        return SeedAccepted(seeding_job=job.id)
