"""Headers every answer carries unless its route set them: `X-Content-Type-Options: nosniff`
(a mesh download or a JSON body is never sniffed into a page), `Cache-Control: no-store`
(answers carry tokens, `POST /tokens`, and data a cell's token was checked for: no shared or
browser cache keeps them; the viewer's files and the docs set their own), and a
`frame-ancestors 'none'` policy (no page of another site frames `/docs` or the viewer).
A pure ASGI middleware: two header lookups a response, nothing on the body."""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

DEFAULT_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"cache-control", b"no-store"),
    (b"content-security-policy", b"frame-ancestors 'none'"),
)


class DefaultHeadersMiddleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_defaults(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                present = {name.lower() for name, _ in headers}
                headers.extend(h for h in DEFAULT_HEADERS if h[0] not in present)
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_defaults)
