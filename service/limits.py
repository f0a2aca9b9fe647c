"""The request body size limit (`HGG_MAX_UPLOAD_BYTES`) and its content coding, for every
route.

A request with a `Content-Encoding` other than `identity` (gzip, br, ...) is answered 415
naming the header: bodies are read as sent, so a gzip body failed as "malformed JSON" on one
route and as FastAPI's "There was an error parsing the body" on another, and a `br` header on
a plain body passed unnoticed.

A declared `Content-Length` over the limit is answered 413 before the body is read. A body
without one (chunked) is counted as it streams in; the chunk that crosses the limit raises
`PayloadTooLarge` inside the request's handling. Whoever reads the body may not let that
through as it is (FastAPI's own body reader turns any error into a 400 "There was an error
parsing the body"), so once the limit is crossed this middleware answers itself: the response
the app then starts is replaced by the same 413 problem document, with `max_bytes`, on every
route. Nothing of an oversized body is parsed or stored.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import PayloadTooLarge, UnsupportedMediaType, problem_response


def _content_codings(value: bytes) -> list[str]:
    return [c.strip().lower() for c in value.decode("latin-1").split(",") if c.strip()]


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
        codings: list[str] = []
        for key, value in scope.get("headers", ()):
            if key == b"content-length" and declared is None:
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
            elif key == b"content-encoding":
                codings += _content_codings(value)
        if any(c != "identity" for c in codings):
            refused = UnsupportedMediaType(
                f"Content-Encoding {', '.join(codings)}: this service reads request bodies as "
                "they are sent; send the body without a content coding",
                field="Content-Encoding",
            )
            await problem_response(refused.problem(scope.get("path")))(scope, receive, send)
            return
        if declared is not None and declared > self.max_bytes:
            error = self._error(f"{declared} bytes")
            response = problem_response(error.problem(scope.get("path")))
            await response(scope, receive, send)
            return
        received = 0
        exceeded: PayloadTooLarge | None = None  # set once the body crossed the limit
        app_started = False  # whether the app's own response began before that
        answered = False  # whether the 413 went out

        async def counting_receive() -> Message:
            nonlocal received, exceeded
            if exceeded is not None:
                raise exceeded
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    exceeded = self._error(f"at least {received} bytes")
                    raise exceeded
            return message

        async def answer_413() -> None:
            nonlocal answered
            if not answered:
                answered = True
                assert exceeded is not None
                response = problem_response(exceeded.problem(scope.get("path")))
                await response(scope, receive, send)

        async def guarded_send(message: Message) -> None:
            nonlocal app_started
            if exceeded is None or app_started:
                app_started = app_started or message["type"] == "http.response.start"
                await send(message)
            elif message["type"] == "http.response.start":
                await answer_413()  # instead of whatever the app made of the error
            # else: the rest of the replaced response, dropped

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if exceeded is None or app_started:
                raise
            await answer_413()  # the error escaped the app's handlers: same answer
        else:
            if exceeded is not None and not app_started:
                await answer_413()  # the app sent nothing at all
