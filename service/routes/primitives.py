"""`/objects/{id}/primitives`: add primitive grasps (queues training), list them, and
remove a range of them (queues training too)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from db.models import PrimitiveSource
from service import catalog
from service.deps import (
    DEFAULT_LIMIT,
    CellRole,
    Cursor,
    DatabaseDep,
    JsonBody,
    Limit,
    ObjectIdPath,
    OperatorRole,
)
from service.errors import AUTH_PROBLEMS, JSON_BODY_PROBLEMS, InvalidInput, problem_responses
from service.schemas import (
    PrimitiveList,
    PrimitivesAccepted,
    PrimitivesRemoved,
    PrimitivesRequest,
)

router = APIRouter(tags=["primitives"])


@router.post(
    "/objects/{object_id}/primitives",
    status_code=202,
    response_model=PrimitivesAccepted,
    dependencies=[JsonBody],
    responses=problem_responses(*AUTH_PROBLEMS, *JSON_BODY_PROBLEMS, 404),
)
def add_primitives(
    object_id: ObjectIdPath, body: PrimitivesRequest, _: OperatorRole, db: DatabaseDep
) -> PrimitivesAccepted:
    """Store primitive grasps and queue the object's training (one pending job at most)."""
    with db.read() as session:  # checked before the write lock: 10,000 take seconds
        row = catalog.get_object(session, object_id)
        rows = catalog.validate_primitives(
            object_id, catalog.planes_of(row), body.primitives, catalog.part_bounds(row)
        )
    with db.write() as session:
        added = catalog.add_primitives(session, object_id, rows, source=PrimitiveSource.API)
    assert added.training_job is not None
    return PrimitivesAccepted(
        stored=added.stored, duplicates=added.duplicates, training_job=added.training_job
    )


@router.get(
    "/objects/{object_id}/primitives",
    response_model=PrimitiveList,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def list_primitives(
    object_id: ObjectIdPath,
    _: CellRole,
    db: DatabaseDep,
    cursor: Cursor = None,
    limit: Limit = DEFAULT_LIMIT,
) -> PrimitiveList:
    """The object's primitives, oldest first, a page at a time."""
    with db.read() as session:
        catalog.get_object(session, object_id)
        page, next_cursor = catalog.list_primitives(session, object_id, cursor, limit)
    return PrimitiveList(object_id=object_id, primitives=page, next_cursor=next_cursor)


PrimitiveIdQuery = Annotated[int, Query(ge=1, le=2**31 - 1, description="a primitive's id")]


@router.delete(
    "/objects/{object_id}/primitives",
    response_model=PrimitivesRemoved,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 409, 422),
)
def remove_primitives(
    object_id: ObjectIdPath,
    _: OperatorRole,
    db: DatabaseDep,
    from_id: PrimitiveIdQuery,
    to_id: PrimitiveIdQuery,
) -> PrimitivesRemoved:
    """Remove the primitives with ids from `from_id` to `to_id` (one upload's are consecutive:
    the listing shows them) and queue training on the rest: how a bad upload is taken back
    (its rows had every later retrain refused). The active version keeps serving until a
    new one passes its gates."""
    if to_id < from_id:
        raise InvalidInput(f"to_id {to_id} is below from_id {from_id}", field="to_id")
    with db.write() as session:
        catalog.get_object(session, object_id)
        removed, remaining, job = catalog.remove_primitives(session, object_id, from_id, to_id)
    return PrimitivesRemoved(removed=removed, remaining=remaining, training_job=job)
