"""Fixtures of the service tests: tiny trained decoders (once per session), databases holding
the pulley and an active decoder, and in-process clients of `create_app`."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import Engine

from tests.service.factories import (
    add_decoder,
    add_object,
    pulley_planes,
    started_clients,
    tiny_decoder_onnx,
)


@pytest.fixture(scope="session")
def decoders() -> tuple[bytes, bytes]:
    """Two decoders of the pulley (different seeds, so different grasps), ~1.5 s each."""
    planes = pulley_planes()
    return (
        tiny_decoder_onnx("pulley", planes, seed=0, model_version="v1"),
        tiny_decoder_onnx("pulley", planes, seed=1, model_version="v2"),
    )


@pytest.fixture
def make_client(database_url: str) -> Iterator[Callable[..., TestClient]]:
    """`make_client(**settings)`: a started app on `database_url`, closed at teardown."""
    yield from started_clients(database_url)


@pytest.fixture
def pulley_db(engine: Engine, decoders: tuple[bytes, bytes]) -> Engine:
    """The pulley with decoder version 1 active (version 2 stored, inactive)."""
    add_object(engine)
    add_decoder(engine, decoders[0], activate=True)
    add_decoder(engine, decoders[1], activate=False)
    return engine


@pytest.fixture
def api(pulley_db: Engine, make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()
