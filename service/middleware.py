"""Pure-ASGI request body limit: 413 before the body is read when Content-Length says it is too big,
and while reading when a chunked body grows past the limit."""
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
