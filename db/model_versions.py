"""Registering and activating trained model versions (one active per object and kind)."""

from __future__ import annotations

import hashlib
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Session, defer

from db.models import ModelKind, ModelVersion, ObjectRecord, utcnow


class UnknownModelVersionError(LookupError):
    """No model version of that object, kind and number."""


PRIMITIVES_UP_TO_METRIC = "primitives_up_to_id"
"""Metric of a decoder version: the id of the newest of its object's primitives it was
trained on (ids only grow). The trainer never lets a version trained on older primitives
replace it, and the service anchors its draws on exactly those primitives, so that a seed
gives the same grasps from a version whatever was posted since."""


QUICK_SIM_METRIC = "quick_sim_success_share"
"""Metric of a trained decoder version: the share of its quick-sim trials that succeed."""

JOB_RESULT_METRICS = (
    "pos_err_m",
    "ori_err_deg",
    "used_latents",
    QUICK_SIM_METRIC,
    "active_quick_sim_success_share",
    "n_primitives",
)
"""The metrics of a decoder version a train job's result repeats (those the version has):
the trainer's jobs and the bootstrap's record of a bundled decoder's training alike."""

REFUSED_NOTE = "not activated"
"""How the notes of a version its gates refused begin (the trainer's decoders and evaluators
alike): activating such a version by hand is allowed, and its answer says what was refused."""


def refused_by_gates(row: ModelVersion) -> bool:
    """Whether `row`'s gates refused it when it was registered (its notes say why)."""
    return row.notes.startswith(REFUSED_NOTE)


def add_model_version(
    session: Session,
    object_id: str,
    onnx: bytes,
    *,
    kind: str = ModelKind.DECODER,
    metrics: dict[str, Any] | None = None,
    notes: str = "",
    primitives_sha256: str | None = None,
    training_job_id: str | None = None,
    activate_it: bool = False,
) -> ModelVersion:
    """Store `onnx` as the next version (1, 2, ...) of `object_id`'s `kind` model.

    The object's row is locked first (`lock_object`), so concurrent registrations get
    distinct numbers. With `activate_it` the new version becomes the active one in the same
    transaction.
    """
    lock_object(session, object_id)
    latest = session.scalar(
        sa.select(sa.func.max(ModelVersion.version)).where(
            ModelVersion.object_id == object_id, ModelVersion.kind == str(kind)
        )
    )
    row = ModelVersion(
        object_id=object_id,
        kind=str(kind),
        version=(latest or 0) + 1,
        onnx=onnx,
        sha256=hashlib.sha256(onnx).hexdigest(),
        metrics=dict(metrics or {}),
        active=False,
        notes=notes,
        primitives_sha256=primitives_sha256,
        training_job_id=training_job_id,
        created_at=utcnow(),
    )
    session.add(row)
    session.flush()
    if activate_it:
        activate(session, object_id, str(kind), row.version)
    return row


def activate(session: Session, object_id: str, kind: str, version: int) -> ModelVersion:
    """Make `version` the active model of (`object_id`, `kind`), atomically.

    The object's row is locked (`lock_object`), the active version is cleared, then the
    chosen one is set, within the caller's transaction: other sessions see the old or the
    new active version, never none or two (the partial unique index guarantees "never two"
    even against code that skips this function). Raises `UnknownModelVersionError`.
    """
    kind = str(kind)
    lock_object(session, object_id)
    rows = session.scalars(
        sa.select(ModelVersion)
        .where(ModelVersion.object_id == object_id, ModelVersion.kind == kind)
        .order_by(ModelVersion.version)
        .execution_options(populate_existing=True)
    ).all()
    target = next((r for r in rows if r.version == version), None)
    if target is None:
        known = ", ".join(str(r.version) for r in sorted(rows, key=lambda r: r.version))
        raise UnknownModelVersionError(
            f"object {object_id!r} has no {kind} version {version} (it has {known or 'none'})"
        )
    for row in rows:
        if row.active and row is not target:
            row.active = False
    # Flush the clear before the set: the unique index is checked row by row.
    session.flush()
    target.active = True
    session.flush()
    return target


def lock_object(session: Session, object_id: str) -> None:
    """Serialise changes of one object's model versions and of its primitives (whose
    duplicates are left out by reading the stored ones first: two posts of the same set at
    once each stored it in full).

    Postgres: `SELECT ... FOR NO KEY UPDATE` on the object's row: ONE lock per object, so
    concurrent activations queue instead of deadlocking on row locks taken in different
    orders, and inserts of candidates (which take `KEY SHARE` on the object for their foreign
    key) are not blocked. SQLite: write transactions are serial already (`BEGIN IMMEDIATE`).
    After the lock, READ COMMITTED reads see the previous holder's commit. Raises
    `UnknownModelVersionError` for an unknown object.
    """
    found = session.execute(
        sa.select(ObjectRecord.id)
        .where(ObjectRecord.id == object_id)
        .with_for_update(key_share=True)
    ).one_or_none()
    if found is None:
        raise UnknownModelVersionError(f"unknown object {object_id!r}")


def active_version(
    session: Session, object_id: str, kind: str = ModelKind.DECODER
) -> ModelVersion | None:
    """The active version of (`object_id`, `kind`), or None."""
    return session.scalars(
        sa.select(ModelVersion).where(
            ModelVersion.object_id == object_id,
            ModelVersion.kind == str(kind),
            ModelVersion.active.is_(True),
        )
    ).one_or_none()


def list_versions(
    session: Session, object_id: str, kind: str = ModelKind.DECODER, *, with_onnx: bool = False
) -> list[ModelVersion]:
    """All versions, newest first. The ONNX bytes are deferred unless `with_onnx`."""
    query = (
        sa.select(ModelVersion)
        .where(ModelVersion.object_id == object_id, ModelVersion.kind == str(kind))
        .order_by(ModelVersion.version.desc())
    )
    if not with_onnx:
        query = query.options(defer(ModelVersion.onnx))
    return list(session.scalars(query))
