"""The request body size limit (`HGG_MAX_UPLOAD_BYTES`), for every route.

A declared `Content-Length` over the limit is answered 413 before the body is read. A body
without one (chunked) is counted as it streams in; the chunk that crosses the limit raises
`PayloadTooLarge` inside the request's handling, which the one error handler turns into the
same 413 problem document. Nothing of an oversized body is parsed or stored.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import PayloadTooLarge, problem_response


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    def _error(self, size: str) -> PayloadTooLarge:
        return PayloadTooLarge(
            f"the request body is {size}, more than the {self.max_bytes} bytes this service "
            "accepts (HGG_MAX_UPLOAD_BYTES)",
            field="body",
            max_bytes=self.max_bytes,
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = None
        for key, value in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
                break
        if declared is not None and declared > self.max_bytes:
            error = self._error(f"{declared} bytes")
            response = problem_response(error.problem(scope.get("path")))
            await response(scope, receive, send)
            return
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise self._error(f"over {received} bytes")
            return message

        await self.app(scope, counting_receive, send)
