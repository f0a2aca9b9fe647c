"""`/objects/{id}/models`: the trained model versions of an object, and activation (which is
also how to roll back)."""

from __future__ import annotations

import contextlib
import logging
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query

from db.model_versions import UnknownModelVersionError, activate, list_versions, refused_by_gates
from db.models import ModelVersion
from service import catalog
from service.deps import CellRole, DatabaseDep, ObjectIdPath, OperatorRole, RegistryDep
from service.errors import AUTH_PROBLEMS, ModelUnloadable, UnknownModelVersion, problem_responses
from service.registry import ModelLoadError, ModelRegistry
from service.schemas import ModelList, ModelOut

log = logging.getLogger(__name__)
router = APIRouter(tags=["models"])

ModelKindQuery = Annotated[Literal["decoder", "evaluator"], Query(description="model kind")]
VersionPath = Annotated[int, Path(ge=1, le=2**31 - 1, description="model version")]


def model_out(row: ModelVersion, registry: ModelRegistry) -> ModelOut:
    serving = registry.get(row.object_id, row.kind)
    return ModelOut(
        version=row.version,
        kind=row.kind,
        active=row.active,
        metrics=row.metrics,
        created_at=row.created_at,
        sha256=row.sha256,
        notes=row.notes,
        primitives_sha256=row.primitives_sha256,
        training_job_id=row.training_job_id,
        serving=serving is not None and serving.version == row.version,
        # On every listing of an active version its gates refused, not on the activation's
        # answer alone (the list said null right after it).
        warning=(
            f"{row.object_id} {row.kind} version {row.version} is active as asked, but its "
            f"gates refused it when it was trained ({row.notes})"
            if row.active and refused_by_gates(row)
            else None
        ),
    )


@router.get(
    "/objects/{object_id}/models",
    response_model=ModelList,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def list_models(
    object_id: ObjectIdPath,
    _: CellRole,
    db: DatabaseDep,
    registry: RegistryDep,
    kind: ModelKindQuery = "decoder",
) -> ModelList:
    """The object's model versions, newest first, with metrics and which one is active."""
    with db.read() as session:
        catalog.get_object(session, object_id)
        rows = list_versions(session, object_id, kind)
        return ModelList(object_id=object_id, models=[model_out(r, registry) for r in rows])


@router.post(
    "/objects/{object_id}/models/{version}/activate",
    response_model=ModelOut,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 409, 422),
)
def activate_model(
    object_id: ObjectIdPath,
    version: VersionPath,
    _: OperatorRole,
    db: DatabaseDep,
    registry: RegistryDep,
    kind: ModelKindQuery = "decoder",
) -> ModelOut:
    """Make a version the active one (roll forward or back); this process swaps at once.

    A version this service cannot load (corrupt or foreign ONNX bytes) is refused with a
    409 before anything changes: activating it would leave this replica serving the old
    version and every replica started later serving none. A version its gates refused when
    it was trained is activated (an operator may know better), with a `warning` saying what
    they refused."""
    with db.read() as session:
        catalog.get_object(session, object_id)
    try:
        registry.try_load(object_id, kind, version)
    except ModelLoadError as exc:
        raise ModelUnloadable(
            f"{object_id} {kind} version {version} cannot be served: {exc}", field="version"
        ) from None
    with db.write() as session:
        try:
            row = activate(session, object_id, kind, version)
        except UnknownModelVersionError as exc:
            raise UnknownModelVersion(str(exc), field="version") from None
    # Load it now rather than at the next periodic refresh, so that this response tells
    # whether it serves; other replicas follow within HGG_MODEL_REFRESH_S. A failed refresh
    # is logged by the registry; the activation itself is committed either way.
    with contextlib.suppress(Exception):
        registry.refresh()
    out = model_out(row, registry)
    if out.warning is not None:
        log.warning("%s", out.warning, extra={"object_id": object_id, "version": version})
    return out
