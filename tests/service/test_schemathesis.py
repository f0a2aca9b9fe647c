"""Schemathesis against `/openapi.json`: for every operation, generated requests (valid and
invalid) never get a 5xx, and every response conforms to the documented schema, status
codes and content types. Bounded: a few dozen examples per operation, no shrinking.

The operations are driven with Hypothesis directly (`operation.as_strategy()`): the
`schema.parametrize()` pytest integration of schemathesis 4.32 reads a pytest-internal
attribute that pytest 9 no longer has.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import negative_data_rejection, positive_data_acceptance
from sqlalchemy.engine import Engine

from db.engine import make_engine, session_factory
from db.migrate import upgrade
from db.tokens import create_token
from service.app import create_app
from service.settings import Settings
from tests.service.factories import add_decoder, add_object

SCALE = float(os.environ.get("HGG_SCHEMATHESIS_SCALE", "1"))
"""A longer campaign on demand: `HGG_SCHEMATHESIS_SCALE=60` runs 1,800 valid and 1,200 invalid
examples per operation (4.6 min here; a run of 2,000 and 1,500 found the table plane at the
float limit that `test_a_table_plane_at_the_float_limit_is_normalised_not_a_500` covers)."""

EXAMPLES = {
    GenerationMode.POSITIVE: max(1, round(30 * SCALE)),
    GenerationMode.NEGATIVE: max(1, round(20 * SCALE)),
}
"""Examples per operation and mode (30 and 20 in the suite)."""

EXCLUDED_CHECKS = {
    GenerationMode.POSITIVE: [positive_data_acceptance],
    GenerationMode.NEGATIVE: [negative_data_rejection],
}
"""Checks that do not apply. Positive: schema-valid is not valid (a mesh that is not a solid,
a stable pose the object lacks, a quaternion that is not unit are 422 problems by design,
and schemathesis cannot generate the semantics). Negative: this test always sends the
Authorization header (so "missing header" cases are not missing), and unknown query
parameters are ignored, as HTTP APIs commonly do. Every other check stays: no 5xx, and
documented status codes, content types, headers and bodies, for valid and invalid input."""

TIME_CAP_S = 120.0 * max(1.0, SCALE)
"""Stop starting new operations after this long (the suite's budget), and say so."""


@pytest.fixture(scope="module")
def running_app(
    tmp_path_factory: pytest.TempPathFactory, decoders: tuple[bytes, bytes]
) -> Iterator[tuple[Any, str]]:
    url = f"sqlite:///{tmp_path_factory.mktemp('schemathesis') / 'hgg.db'}"
    upgrade(url)
    engine: Engine = make_engine(url)
    add_object(engine)
    add_decoder(engine, decoders[0])
    add_decoder(engine, decoders[1], activate=False)
    with session_factory(engine).begin() as session:
        token = create_token(session, "admin", "schemathesis")
    engine.dispose()
    # A small upload limit keeps generated multipart bodies cheap; 413 is documented.
    app = create_app(Settings(database_url=url, max_upload_bytes=256 * 1024))
    yield app, token  # schemathesis starts the app's lifespan once, on its first request
    asgi.shutdown_lifespans()


def conformance_run(
    operation: Any, mode: GenerationMode, examples: int, headers: dict[str, str]
) -> Callable[[], None]:
    """A Hypothesis test of one operation in one generation mode."""
    excluded = EXCLUDED_CHECKS[mode]

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=examples,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def run(case: Any) -> None:
        case.call_and_validate(headers=headers, excluded_checks=excluded)

    return run


@pytest.mark.timeout(max(600.0, TIME_CAP_S + 300.0))  # a longer campaign outlasts the default
def test_every_operation_conforms_to_the_schema(running_app: tuple[Any, str]) -> None:
    app, token = running_app
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operations = [result.ok() for result in schema.get_all_operations()]  # type: ignore[union-attr]
    assert len(operations) >= 18
    headers = {"Authorization": f"Bearer {token}"}
    failures: list[str] = []
    started = time.monotonic()
    skipped: list[str] = []
    for operation in operations:
        for mode, examples in EXAMPLES.items():
            if time.monotonic() - started > TIME_CAP_S:
                skipped.append(f"{operation.label} ({mode})")
                continue

            run = conformance_run(operation, mode, examples, headers)
            try:
                run()
            except Unsatisfiable:
                # An operation without parameters or body has no invalid request to make.
                assert mode == GenerationMode.NEGATIVE, operation.label
            except (Exception, BaseExceptionGroup) as exc:  # report every operation's failure
                failures.append(f"{operation.label} [{mode}]: {str(exc)[:1500]}")
    assert not failures, "\n\n".join(failures)
    assert not skipped, f"time cap reached before: {', '.join(skipped)}"
