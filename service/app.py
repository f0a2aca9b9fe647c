"""The FastAPI application: `create_app(settings)`.

Nothing happens at import. `create_app` wires routes, error handlers and middleware; the
lifespan opens the database engine, decides open mode (`service.auth.check_startup`),
loads the active models (`service.registry`), starts the refresh task, and puts it all on
`app.state`, where `service.deps` finds it. The database must be migrated already
(`python -m service` does it; tests use migrated copies).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from http import HTTPStatus
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from prometheus_client.core import GaugeMetricFamily, Metric

from db.engine import DatabaseFileGone, make_engine, session_factory, sqlite_file
from db.models import Candidate, Job, ModelVersion
from db.outage import OutageLog
from db.queue import queue_counts, queue_health
from service import errors
from service.auth import AuthState, check_startup
from service.deps import Database, Service
from service.gate import GateMiddleware
from service.head import HeadAsGetMiddleware
from service.headers import DefaultHeadersMiddleware
from service.limits import BodyLimitMiddleware
from service.metrics import Metrics, MetricsMiddleware
from service.query import QueryMiddleware
from service.registry import ModelRegistry
from service.routes import (
    docs,
    grasps,
    health,
    jobs,
    models,
    objects,
    primitives,
    seed,
    tokens,
    viewer,
)
from service.sampler import SamplerConfig
from service.settings import Settings

log = logging.getLogger(__name__)

API_TITLE = "HGG grasp service"
API_DESCRIPTION = (
    "Grasps for a three-fingered underactuated gripper, sampled from a per-object "
    "conditional VAE (the HGG) and validated in simulation. Everything is in the object "
    "frame: metres, radians, quaternions [qx, qy, qz, qw], table planes [a, b, c, d]. "
    "Errors are RFC 9457 application/problem+json."
)


def _package_version() -> str:
    try:
        return version("hgg-grasp-service")
    except PackageNotFoundError:
        return "0.0.0"


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API for `settings` (from the environment when None)."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # A request's wait for a lock is bounded on both backends: a transaction holding an
        # object's row (a hung trainer, a lost client) held every request about it on
        # Postgres for ever, and clients retrying them took the API's whole pool. And on
        # Postgres a replica stopped inside a transaction (hung, paused) has it ended by
        # the server after as long: it held the object's writes on every replica, and the
        # trainer's, until it was killed. The API's transactions never sit idle for seconds.
        engine = make_engine(
            settings.database_url,
            sqlite_busy_timeout_s=settings.sqlite_busy_timeout_s,
            postgres_lock_timeout_s=settings.sqlite_busy_timeout_s,
            postgres_idle_transaction_timeout_s=settings.sqlite_busy_timeout_s,
        )
        try:
            open_mode = await asyncio.to_thread(
                check_startup, engine, settings.host, settings.loopback
            )
            registry = ModelRegistry(engine)
            with contextlib.suppress(Exception):  # logged; /readyz reports it
                await asyncio.to_thread(registry.refresh)
            auth = AuthState(engine, loopback=settings.loopback, open_mode=open_mode)
            app.state.database = Database(
                engine, session_factory(engine), session_factory(engine, read_only=True)
            )
            app.state.registry = registry
            app.state.auth = auth
            app.state.service = Service(
                settings=settings,
                database=app.state.database,
                registry=registry,
                metrics=metrics,
                sampler_config=app.state.sampler_config,
            )
            task = asyncio.create_task(_refresh_forever(registry, auth, settings.model_refresh_s))
            try:
                yield
            finally:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        finally:
            engine.dispose()

    app = FastAPI(
        title=API_TITLE,
        description=API_DESCRIPTION,
        version=_package_version(),
        lifespan=lifespan,
        # `/docs` is `service.routes.docs` (Swagger UI served from here, not a CDN); no
        # ReDoc page, which would load from one.
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.sampler_config = SamplerConfig(
        oversample=settings.oversample,
        anchored_oversample=settings.anchored_oversample,
        max_rounds=settings.max_sample_rounds,
        rank_oversample=settings.rank_oversample,
        min_distance_m=settings.rank_min_distance_m,
        min_angle_deg=settings.rank_min_angle_deg,
        anchor_share=settings.anchor_share,
        anchor_sigma=settings.anchor_sigma,
        spread_min_score=settings.rank_spread_min_score if settings.rank_spread else None,
        distinct_min_score=settings.rank_distinct_min_score,
    )
    metrics.add_callback(lambda: _state_metrics(app))
    errors.install(app)
    routers = [m.router for m in (objects, primitives, seed, grasps, models, jobs, tokens,
                                  health, viewer, docs)]
    for router in routers:
        app.include_router(router)  # no prefix: the gate matches the routers' own paths
    routes = [r for router in routers for r in router.routes]
    # Outermost last: metrics see every response, 413s of the body limit and the gate's
    # 401s included, and HEAD requests as HEAD (they become GETs innermost). The gate
    # answers from the headers, so it comes before anything that reads the body.
    app.add_middleware(errors.UnhandledErrorMiddleware)
    app.add_middleware(HeadAsGetMiddleware)
    app.add_middleware(QueryMiddleware, routes=routes)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_upload_bytes)
    app.add_middleware(GateMiddleware, state=app.state, routes=routes)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_middleware(DefaultHeadersMiddleware)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            schema = _with_gate_problems(_with_model_examples(schema))
            app.openapi_schema = _with_bearer_auth(_problems_as_problem_json(schema))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


async def _refresh_forever(registry: ModelRegistry, auth: AuthState, period_s: float) -> None:
    """The background task: newly active models and the open/closed auth state."""
    outage = OutageLog(log, "auth refresh")
    while True:
        await asyncio.sleep(period_s)
        with contextlib.suppress(Exception):  # the registry logs its own failures
            await asyncio.to_thread(registry.refresh)
        try:
            await asyncio.to_thread(auth.refresh)
        except Exception as exc:
            outage.failed(str(exc).splitlines()[0] if str(exc) else repr(exc))
        else:
            outage.succeeded()


def _state_metrics(app: FastAPI) -> Iterator[Metric]:
    """Scrape-time gauges from the running app's state (none before its lifespan starts)."""
    registry: ModelRegistry | None = getattr(app.state, "registry", None)
    database: Database | None = getattr(app.state, "database", None)
    if registry is None or database is None:
        return
    serving = GaugeMetricFamily(
        "hgg_model_version_serving",
        "The model version this process serves, per object and kind.",
        labels=["object_id", "kind"],
    )
    for (object_id, kind), model in sorted(registry.serving().items()):
        serving.add_metric([object_id, kind], model.version)
    yield serving
    up = GaugeMetricFamily("hgg_database_up", "1 when the database answered this scrape.")
    depth = GaugeMetricFamily(
        "hgg_queue_items", "Queue rows per table and status.", labels=["table", "status"]
    )
    waiting = GaugeMetricFamily(
        "hgg_queue_oldest_ready_seconds",
        "Age of the oldest pending row due to run, per table (0: none): it grows while no "
        "worker or trainer claims.",
        labels=["table"],
    )
    expired = GaugeMetricFamily(
        "hgg_queue_expired_leases",
        "Running rows whose lease expired (their worker is gone), per table.",
        labels=["table"],
    )
    latest = GaugeMetricFamily(
        "hgg_model_version_latest",
        "The newest stored model version, per object and kind, activated or not: above "
        "hgg_model_version_serving, the newer versions were refused by their gates (or are "
        "not loaded yet).",
        labels=["object_id", "kind"],
    )
    tables: dict[str, type[Candidate] | type[Job]] = {"candidates": Candidate, "jobs": Job}
    file = sqlite_file(database.engine.url)
    try:
        if file is not None and not file.is_file():  # readable, but no write would last
            raise DatabaseFileGone(str(file))
        with database.read() as session:
            counts = {name: queue_counts(session, model) for name, model in tables.items()}
            health = {name: queue_health(session, model) for name, model in tables.items()}
            newest = session.execute(
                sa.select(ModelVersion.object_id, ModelVersion.kind, sa.func.max(
                    ModelVersion.version
                )).group_by(ModelVersion.object_id, ModelVersion.kind)
            ).all()  # fmt: skip
    except Exception:
        up.add_metric([], 0)
        yield up
        return
    up.add_metric([], 1)
    for table, by_status in counts.items():
        for status, count in sorted(by_status.items()):
            depth.add_metric([table, status], count)
        waiting.add_metric([table], round(health[table].oldest_ready_s, 3))
        expired.add_metric([table], health[table].expired_leases)
    for object_id, kind, newest_version in sorted(newest):
        latest.add_metric([object_id, kind], newest_version)
    yield up
    yield depth
    yield waiting
    yield expired
    yield latest


def _problems_as_problem_json(schema: dict[str, Any]) -> dict[str, Any]:
    """File every documented error response under `application/problem+json` (what the
    handlers send), instead of FastAPI's `application/json`."""
    for path in schema.get("paths", {}).values():
        for operation in path.values():
            for status, response in operation.get("responses", {}).items():
                if str(status)[:1] not in ("4", "5"):
                    continue
                content = response.get("content", {})
                if "application/json" in content:
                    content[errors.PROBLEM_JSON] = content.pop("application/json")
    return schema


BEARER_SCHEME = "bearer"


def _with_gate_problems(schema: dict[str, Any]) -> dict[str, Any]:
    """Every operation behind the gate (those answering 401) can also answer 421 (open mode,
    a request of another name or interface) and 503 (the database away, busy or not
    writable, the models not loaded): documented where they happen, not on `/readyz`
    alone."""
    problem = {"schema": {"$ref": "#/components/schemas/Problem"}}
    for path in schema.get("paths", {}).values():
        for operation in path.values():
            responses = operation.get("responses", {})
            if "401" in responses:
                for status in (421, 503):
                    responses.setdefault(str(status), {
                        "description": HTTPStatus(status).phrase,
                        "content": {errors.PROBLEM_JSON: problem},
                    })  # fmt: skip
    return schema


def _with_model_examples(schema: dict[str, Any]) -> dict[str, Any]:
    """The component schemas' examples as `service.schemas` writes them: FastAPI drops every
    null from the document, and an example's nulls with it, so `SampleResponse`'s example
    lacked the `detail`, `batch_id` and `score` its own schema requires."""
    from service import schemas

    for name, component in schema.get("components", {}).get("schemas", {}).items():
        model = getattr(schemas, name, None)
        extra = getattr(model, "model_config", {}).get("json_schema_extra")
        if isinstance(extra, dict) and "examples" in extra:
            component["examples"] = extra["examples"]
    return schema


def _with_bearer_auth(schema: dict[str, Any]) -> dict[str, Any]:
    """Declare the bearer token scheme, and require it on every operation that can answer
    401 (the routes with a role dependency, `service.deps`)."""
    components = schema.setdefault("components", {})
    components.setdefault("securitySchemes", {})[BEARER_SCHEME] = {
        "type": "http",
        "scheme": "bearer",
        "description": "an API token (`python -m service token create`); not needed in open "
        "mode (no token exists and the service listens on loopback only)",
    }
    for path in schema.get("paths", {}).values():
        for operation in path.values():
            if "401" in operation.get("responses", {}):
                operation["security"] = [{BEARER_SCHEME: []}]
    return schema
