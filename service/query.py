"""Query parameters given with no value are absent (design.md section 9 writes the listing as
`GET /objects/{id}/grasps?status=&cursor=&limit=`): a client that fills in only some of them
sent `status=` and got a 422 for "" not being a status."""

from __future__ import annotations

from urllib.parse import parse_qsl, urlencode

from starlette.types import ASGIApp, Receive, Scope, Send


def _has_empty_value(query: bytes) -> bool:
    return query.endswith(b"=") or b"=&" in query or b"&&" in query or query.startswith(b"&")


class EmptyQueryValuesMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        query: bytes = scope.get("query_string", b"") if scope["type"] == "http" else b""
        if query and _has_empty_value(query):
            kept = parse_qsl(query.decode("latin-1"), keep_blank_values=False)
            scope = {**scope, "query_string": urlencode(kept).encode("latin-1")}
        await self.app(scope, receive, send)
