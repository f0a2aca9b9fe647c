"""`/objects/{id}/primitives`: add primitive grasps (queues training) and list them."""

from __future__ import annotations

from fastapi import APIRouter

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
from service.errors import AUTH_PROBLEMS, JSON_BODY_PROBLEMS, problem_responses
from service.schemas import PrimitiveList, PrimitivesAccepted, PrimitivesRequest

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
