"""`/tokens`: API tokens (admin only). A new token is shown once, in the create response."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response

from db.models import Token
from db.tokens import create_token, list_tokens, lookup_token, revoke_token
from service.deps import AdminRole, DatabaseDep, JsonBody
from service.errors import AUTH_PROBLEMS, JSON_BODY_PROBLEMS, UnknownToken, problem_responses
from service.schemas import TokenCreate, TokenCreated, TokenList, TokenOut

router = APIRouter(tags=["tokens"])

TokenIdPath = Annotated[int, Path(ge=1, le=2**31 - 1, description="token id")]


def token_out(token: Token) -> TokenOut:
    return TokenOut(
        id=token.id,
        name=token.name,
        role=token.role,
        created_at=token.created_at,
        last_used_at=token.last_used_at,
    )


@router.post(
    "/tokens",
    status_code=201,
    response_model=TokenCreated,
    dependencies=[JsonBody],
    responses=problem_responses(*AUTH_PROBLEMS, *JSON_BODY_PROBLEMS),
)
def new_token(body: TokenCreate, _: AdminRole, db: DatabaseDep) -> TokenCreated:
    """Create a token; the response is the only place its value appears."""
    with db.write() as session:
        raw = create_token(session, body.role, body.name)
        token = lookup_token(session, raw, touch=False)
        assert token is not None
        return TokenCreated(**token_out(token).model_dump(), token=raw)


@router.get("/tokens", response_model=TokenList, responses=problem_responses(*AUTH_PROBLEMS))
def get_tokens(_: AdminRole, db: DatabaseDep) -> TokenList:
    """Live tokens (their values are never shown again)."""
    with db.read() as session:
        return TokenList(tokens=[token_out(t) for t in list_tokens(session)])


@router.delete(
    "/tokens/{token_id}",
    status_code=204,
    response_class=Response,
    responses=problem_responses(*AUTH_PROBLEMS, 404, 422),
)
def delete_token(token_id: TokenIdPath, _: AdminRole, db: DatabaseDep) -> Response:
    """Revoke a token."""
    with db.write() as session:
        if not revoke_token(session, token_id):
            raise UnknownToken(f"no live token {token_id}", field="token_id")
    return Response(status_code=204)
