"""Grasps: sample from the active decoder (`POST /objects/{id}/grasps`), and follow the
ones queued for validation (`GET /grasps/{id}`, `GET /objects/{id}/grasps`)."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
import orjson
from fastapi import APIRouter, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from db.models import ModelKind, Role
from grasp.plane import closest_plane
from service import candidates, catalog
from service.deps import (
    DEFAULT_LIMIT,
    CellRole,
    Cursor,
    Database,
    DatabaseDep,
    Limit,
    ObjectIdPath,
    authorize,
    json_body,
    json_request_body,
    service_of,
)
from service.errors import (
    AUTH_PROBLEMS,
    JSON_BODY_PROBLEMS,
    BadPlane,
    InvalidInput,
    NoActiveModel,
    problem_responses,
)
from service.metrics import Metrics
from service.registry import LoadedModel, ModelRegistry
from service.sampler import SampleResult, TablePlane, resolve_table, sample
from service.schemas import (
    MAX_SAMPLE_REQUEST_BYTES,
    GraspRecord,
    GraspRecordList,
    Label,
    QueueState,
    SampleRequest,
    SampleResponse,
)

router = APIRouter(tags=["grasps"])
EVALUATOR = ModelKind.EVALUATOR.value

EVENT_LOOP_MAX_N = 64
"""Sample requests of at most this many grasps run on the event loop (n = 32: about 0.7 ms
of work against some 0.1 ms to hand it to a thread and back); larger ones in a thread."""


def _missing_model(db: Database, registry: ModelRegistry, object_id: str) -> NoActiveModel:
    """The error for an object the registry does not serve (raises `UnknownObject` when
    there is no such object at all)."""
    with db.read() as session:
        catalog.get_object(session, object_id)
    failed = registry.failure(object_id)
    if failed is not None:
        version, error = failed
        return NoActiveModel(
            f"object {object_id!r}: its active decoder, version {version}, does not load in "
            f"this service ({error}); activate another version "
            f"(GET /objects/{object_id}/models)",
            field="object_id",
        )
    return NoActiveModel(
        f"object {object_id!r} has no active decoder yet: add primitives "
        f"(POST /objects/{object_id}/primitives) or seed them, wait for the training job, "
        f"or activate a version (GET /objects/{object_id}/models)",
        field="object_id",
    )


def _unsimulated_plane(model: LoadedModel, table: TablePlane) -> BadPlane:
    """The error for `validate` on a plane of no stable pose: the sim workers rest the part
    in its stable poses, so its outcome would be of another table (the nearest pose's)."""
    poses = sorted(model.planes)
    nearest = poses[closest_plane([model.planes[k] for k in poses], table.plane)]
    pose_plane = model.planes[nearest]
    angle_deg = float(np.degrees(np.arccos(np.clip(pose_plane[:3] @ table.plane[:3], -1, 1))))
    offset_mm = 1000 * abs(float(pose_plane[3] - table.plane[3]))
    return BadPlane(
        f"table_plane {np.round(table.plane, 4).tolist()} is none of the object's stable poses "
        f"(nearest: pose {nearest}, {angle_deg:.1f} deg and {offset_mm:.1f} mm off), and the sim "
        "workers validate grasps of the part resting in one of them: sample it without "
        "validate, or ask with stable_pose",
        field="table_plane",
    )


def _body(
    object_id: str,
    model_version: int,
    evaluator: LoadedModel | None,
    result: SampleResult,
    ids: list[str] | None,
    batch_id: str | None,
) -> dict[str, Any]:
    """The `SampleResponse` document, built from plain lists: one `tolist()` of the result's
    rows, then slices (each numpy slice or scalar would cost more than the float it holds)."""
    rows = result.rows.tolist()
    scores = result.scores.tolist() if result.scores is not None else [None] * len(rows)
    grasps = [
        {
            "position": row[0:3],
            "quaternion": row[3:7],
            "spread": row[7],
            "pre_grasp_position": row[8:11],
            "approach": row[11:14],
            "score": score,
        }
        for row, score in zip(rows, scores, strict=True)
    ]
    if ids is not None:
        for item, grasp_id in zip(grasps, ids, strict=True):
            item["id"] = grasp_id
    return {
        "object_id": object_id,
        "model_version": model_version,
        "evaluator_version": evaluator.version if result.ranked and evaluator else None,
        "ranked": result.ranked,
        "stable_pose": result.table.stable_pose,
        "table_plane": result.table.plane.tolist(),
        "requested": result.requested,
        "complete": result.complete,
        "detail": result.detail,
        "batch_id": batch_id,
        "grasps": grasps,
    }


@router.post(
    "/objects/{object_id}/grasps",
    response_model=SampleResponse,
    responses=problem_responses(*AUTH_PROBLEMS, *JSON_BODY_PROBLEMS, 404, 409, 429),
    openapi_extra={
        **json_request_body(SampleRequest),
        "parameters": [
            {
                "name": "Idempotency-Key",
                "in": "header",
                "required": False,
                "description": "with validate: a retry with the same key answers the batch "
                "the first request stored, and stores nothing more",
                "schema": {
                    "type": "string",
                    "minLength": 1,
                    "maxLength": candidates.MAX_IDEMPOTENCY_KEY_LENGTH,
                    "pattern": candidates.IDEMPOTENCY_KEY_PATTERN,
                },
            }
        ],
    },
)
async def sample_grasps(object_id: ObjectIdPath, request: Request) -> Response:
    """Sample n grasps of the object on a table from its active decoder."""
    # The hot path: the checks other routes get from dependencies (role, 415, body) are
    # made here by the same functions, in the same order, because FastAPI's injection of
    # three dependencies and a body costs more than decoding and filtering the grasps. The
    # path stays on the event loop and off the database: the registry holds the model and
    # the object's planes.
    await authorize(request, Role.CELL.value)
    body = await json_body(request, SampleRequest, MAX_SAMPLE_REQUEST_BYTES)
    service = service_of(request)
    db, config, metrics = service.database, service.sampler_config, service.metrics
    model = service.registry.get(object_id)
    if model is None:
        raise await run_in_threadpool(_missing_model, db, service.registry, object_id)
    if body.n > service.settings.max_grasps:
        raise InvalidInput(
            f"n is {body.n}; this service returns at most {service.settings.max_grasps} "
            "grasps a request (HGG_MAX_GRASPS)",
            field="n",
        )
    table = resolve_table(
        object_id, model.planes, body.stable_pose, body.table_plane, support=model.support
    )
    if body.validate_ and table.stable_pose is None:
        raise _unsimulated_plane(model, table)
    evaluator = service.registry.get(object_id, EVALUATOR)
    key = request.headers.get("idempotency-key")
    batch = None if key is None else candidates.idempotent_batch_id(object_id, key)
    cap = service.settings.max_pending_validations
    if body.validate_:
        # Before any drawing: a retry answers its stored batch as it is, and a full queue
        # refuses at once (n = 1024 took 0.35 s of sampling to be refused).

        def precheck() -> candidates.ValidationBatch | None:
            with db.read() as session:
                return candidates.precheck_validation(
                    session, object_id, table, body.n, max_pending=cap, batch_id=batch
                )

        stored = await run_in_threadpool(precheck)
        if stored is not None:
            return _answer(metrics, object_id, model, evaluator, stored)

    def draw() -> SampleResult:
        return sample(
            model,
            table,
            body.n,
            seed=body.seed,
            config=config,
            scorer=evaluator.scorer if evaluator is not None else None,
            min_score=body.min_score,
        )

    # A large request decodes and ranks thousands of candidates (n = 1024: about 0.35 s),
    # which on the event loop would hold up every other request; a small one costs less
    # than the hand-off to a thread.
    result = await run_in_threadpool(draw) if body.n > EVENT_LOOP_MAX_N else draw()
    if not body.validate_:
        return _answer(metrics, object_id, model, evaluator, result)

    def queue() -> candidates.ValidationBatch | None:
        with db.write() as session:
            return candidates.queue_validation(
                session, object_id, model.version, result, max_pending=cap, batch_id=batch
            )

    queued = await run_in_threadpool(queue)
    # None: nothing to validate, and no batch either (an id no grasp belongs to).
    return _answer(metrics, object_id, model, evaluator, queued or result, validated=True)


def _answer(
    metrics: Metrics,
    object_id: str,
    model: LoadedModel,
    evaluator: LoadedModel | None,
    answered: SampleResult | candidates.ValidationBatch,
    *,
    validated: bool = False,
) -> Response:
    """The response of `sample_grasps` for a fresh draw or a stored batch, counted in the
    metrics. A batch answered again (`replayed`: its first request's, or one stored under
    the same key while this one sampled) names the decoder version that drew it and no
    evaluator (which one ranked it is not stored)."""
    model_version, batch_id = model.version, None
    ids: list[str] | None = [] if validated else None
    if isinstance(answered, candidates.ValidationBatch):
        batch_id, ids, result = answered.batch_id, answered.ids, answered.result
        if answered.replayed:
            model_version, evaluator = answered.model_version or model.version, None
    else:
        result = answered
    metrics.observe_sample(
        object_id, result.requested, len(result.grasps), result.decoded, len(ids or ())
    )
    # orjson: the standard encoder spends ~0.5 us on each float's repr, 300 us for n = 32.
    document = _body(object_id, model_version, evaluator, result, ids, batch_id)
    return Response(orjson.dumps(document), media_type="application/json")


GraspIdPath = Annotated[Label, Path(min_length=1, max_length=64, description="grasp id")]


@router.get(
    "/grasps/{grasp_id}",
    response_model=GraspRecord,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def get_grasp(grasp_id: GraspIdPath, _: CellRole, db: DatabaseDep) -> GraspRecord:
    """A grasp queued for validation: its status and, once done, its trial outcome."""
    with db.read() as session:
        return candidates.get_record(session, grasp_id)


BATCH_ID_PATTERN = r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$"
"""A batch id is a UUID as the service writes it (lower-case hex)."""


@router.get(
    "/objects/{object_id}/grasps",
    response_model=GraspRecordList,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def list_grasps(
    object_id: ObjectIdPath,
    _: CellRole,
    db: DatabaseDep,
    status: Annotated[QueueState | None, Query(description="only grasps in this state")] = None,
    batch_id: Annotated[
        str | None,
        Query(
            pattern=BATCH_ID_PATTERN,
            description="only the grasps of one validating answer (its `batch_id`): how a "
            "cell waits for a batch, a page of up to 500 a request instead of one a grasp",
        ),
    ] = None,
    cursor: Cursor = None,
    limit: Limit = DEFAULT_LIMIT,
) -> GraspRecordList:
    """The object's validated (or queued) grasps, oldest first, a page at a time."""
    with db.read() as session:
        catalog.get_object(session, object_id)
        page, next_cursor = candidates.list_records(
            session, object_id, status, cursor, limit, batch_id=batch_id
        )
    return GraspRecordList(object_id=object_id, grasps=page, next_cursor=next_cursor)
