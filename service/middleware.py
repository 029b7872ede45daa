"""Pure-ASGI middleware: the request body limit (413 before the body is read when Content-Length says
it is too big, and while reading when a chunked body grows past the limit), and HEAD answered as GET."""
from __future__ import annotations

import json

from starlette.exceptions import HTTPException


def _message(limit: int) -> str:
    return f"request body too large: the limit is max_body_bytes={limit} bytes"


class BodyLimitMiddleware:
    def __init__(self, app, max_bytes: int):
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope.get("headers") or ():
            if name == b"content-length":
                try:
                    n = int(value)
                except ValueError:
                    return await self._reply(send, 400, "invalid Content-Length header")
                if n > self.max_bytes:
                    return await self._reply(send, 413, _message(self.max_bytes))
        seen = 0
        limit = self.max_bytes

        async def limited_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise HTTPException(status_code=413, detail=_message(limit))
            return msg

        return await self.app(scope, limited_receive, send)

    @staticmethod
    async def _reply(send, status: int, detail: str):
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


#: set in a HEAD request's scope by HeadMiddleware (the route sees GET): a handler may skip building a body
HEAD = "sphcore.head"


class HeadMiddleware:
    """HEAD is answered as GET with the headers only (RFC 9110 9.3.2): FastAPI's routes answered 405, so
    ``curl -I`` and ``wget --spider`` could not ask a result's size and date.  The routes see GET (and the
    OpenAPI schema lists GET alone); ``scope[HEAD]`` says it was a HEAD, and every body message is
    replaced by one empty message, keeping GET's Content-Length."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "HEAD":
            return await self.app(scope, receive, send)
        ended = False

        async def headers_only(msg):
            nonlocal ended
            if msg["type"] == "http.response.body":
                if ended:
                    return
                msg, ended = {"type": "http.response.body", "body": b"", "more_body": False}, True
            await send(msg)

        await self.app({**scope, "method": "GET", HEAD: True}, receive, headers_only)
