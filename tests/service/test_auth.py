"""Bearer tokens and roles, open mode on loopback, refusal on a public interface."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Callable

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.engine import Engine, make_url

from db.engine import make_engine, session_factory
from db.tokens import create_token, list_tokens, revoke_token
from service.app import create_app
from service.auth import StartupRefused
from service.settings import Settings
from tests.service.factories import add_decoder, add_object, assert_problem, row_counts


def tokens(engine: Engine) -> dict[str, str]:
    with session_factory(engine).begin() as session:
        return {role: create_token(session, role, f"test-{role}") for role in
                ("cell", "operator", "admin")}


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_roles_decide_what_a_token_may_do(
    pulley_db: Engine, make_client: Callable[..., TestClient]
) -> None:
    raw = tokens(pulley_db)
    api = make_client()
    sample = {"stable_pose": 0, "n": 2}

    missing = assert_problem(api.post("/objects/pulley/grasps", json=sample), 401, "Authorization")
    assert missing["type"] == "/problems/not-authenticated"
    assert api.post("/objects/pulley/grasps", json=sample).headers["www-authenticate"] == "Bearer"
    assert_problem(api.get("/objects", headers=bearer("not-a-token")), 401, "Authorization")
    assert_problem(api.get("/objects", headers={"Authorization": "Basic dXNlcjpwdw=="}), 401)

    cell = bearer(raw["cell"])
    assert api.post("/objects/pulley/grasps", json=sample, headers=cell).status_code == 200
    assert api.get("/objects/pulley", headers=cell).status_code == 200
    assert api.get("/objects/pulley/models", headers=cell).status_code == 200
    before = row_counts(pulley_db)
    forbidden = assert_problem(
        api.post("/objects", json={"asset": "cinder_block"}, headers=cell), 403, "Authorization"
    )
    assert "operator" in forbidden["detail"]
    assert_problem(api.post("/objects/pulley/seed", json={"count": 5}, headers=cell), 403)
    assert_problem(api.post("/objects/pulley/models/2/activate", headers=cell), 403)
    assert_problem(api.post("/tokens", json={"role": "cell", "name": "x"}, headers=cell), 403)
    assert row_counts(pulley_db) == before

    operator = bearer(raw["operator"])
    assert api.post("/objects", json={"asset": "cinder_block"}, headers=operator).status_code == 201
    assert api.post("/objects/pulley/models/2/activate", headers=operator).status_code == 200
    assert_problem(api.get("/tokens", headers=operator), 403)

    admin = bearer(raw["admin"])
    created = api.post("/tokens", json={"role": "cell", "name": "cell-9"}, headers=admin)
    assert created.status_code == 201
    new = created.json()
    assert new["role"] == "cell"
    assert new["token"] not in api.get("/tokens", headers=admin).text
    assert api.get("/objects", headers=bearer(new["token"])).status_code == 200
    assert api.delete(f"/tokens/{new['id']}", headers=admin).status_code == 204
    assert_problem(api.get("/objects", headers=bearer(new["token"])), 401)
    assert_problem(api.delete(f"/tokens/{new['id']}", headers=admin), 404, "token_id")

    # Probes and the schema stay open.
    assert api.get("/healthz").status_code == 200
    assert api.get("/readyz").json()["auth"] == "tokens"
    assert api.get("/openapi.json").status_code == 200


def test_open_mode_on_loopback_until_the_first_token(
    pulley_db: Engine, make_client: Callable[..., TestClient], caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("WARNING", logger="service.auth"):
        api = make_client(model_refresh_s=0.05)
    assert any("OPEN MODE" in r.getMessage() for r in caplog.records)
    assert api.get("/readyz").json()["auth"] == "open"
    assert api.post("/objects", json={"asset": "cinder_block"}).status_code == 201
    assert_problem(api.get("/objects", headers=bearer("bogus")), 401)  # a wrong token is wrong

    raw = tokens(pulley_db)["cell"]
    api.app.state.auth.refresh()  # type: ignore[attr-defined]  # the refresh task's step
    assert_problem(api.get("/objects"), 401)
    assert api.get("/objects", headers=bearer(raw)).status_code == 200


def test_a_public_interface_without_tokens_refuses_to_start(
    pulley_db: Engine, make_client: Callable[..., TestClient]
) -> None:
    with pytest.raises(StartupRefused, match="without API tokens"):
        make_client(host="0.0.0.0")
    tokens(pulley_db)
    api = make_client(host="0.0.0.0")
    assert_problem(api.get("/objects"), 401)


def test_a_write_locked_database_does_not_hold_up_sampling(
    sqlite_database_url: str, decoders: tuple[bytes, bytes], caplog: pytest.LogCaptureFixture
) -> None:
    """Recording a token's use (`last_used_at`, due for a token never used) is bookkeeping:
    while another writer holds the SQLite lock (longer than anything here takes), sampling
    with that token answers at once and the skipped write is logged; a revoked token is
    still refused at once. (The write waited the busy timeout, 30 s, then failed the
    request with a 503.)"""
    engine = make_engine(sqlite_database_url)
    add_object(engine)
    add_decoder(engine, decoders[0], activate=True)
    with session_factory(engine).begin() as session:
        fresh = create_token(session, "cell", "cell-fresh")
        gone = create_token(session, "cell", "cell-gone")
    with session_factory(engine).begin() as session:
        (gone_id,) = [t.id for t in list_tokens(session) if t.name == "cell-gone"]
        assert revoke_token(session, gone_id)
    path = make_url(sqlite_database_url).database
    assert path
    sample = {"stable_pose": 0, "n": 4, "seed": 1}
    settings = Settings(database_url=sqlite_database_url)
    try:
        with TestClient(create_app(settings), raise_server_exceptions=False) as api:
            holder = sqlite3.connect(path, timeout=30, isolation_level=None)
            try:
                holder.execute("BEGIN EXCLUSIVE")
                with caplog.at_level("WARNING", logger="service.auth"):
                    started = time.monotonic()
                    answer = api.post("/objects/pulley/grasps", json=sample,
                                      headers=bearer(fresh))
                    sampled_s = time.monotonic() - started
                    started = time.monotonic()
                    refused = api.post("/objects/pulley/grasps", json=sample,
                                       headers=bearer(gone))
                    refused_s = time.monotonic() - started
                    again = api.post("/objects/pulley/grasps", json=sample,
                                     headers=bearer(fresh))
            finally:
                holder.execute("ROLLBACK")
                holder.close()
    finally:
        engine.dispose()
    assert answer.status_code == 200, answer.text
    assert len(answer.json()["grasps"]) == 4
    assert sampled_s < 10.0, sampled_s  # 30.4 s (and a 503) when the write waited
    assert_problem(refused, 401, "Authorization")
    assert refused_s < 10.0, refused_s
    assert again.status_code == 200
    skipped = [r for r in caplog.records if "last_used_at not recorded" in r.getMessage()]
    assert len(skipped) == 1, [r.getMessage() for r in caplog.records]  # not once a request
    assert "cell-fresh" in skipped[0].getMessage()
