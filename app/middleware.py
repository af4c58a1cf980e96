"""ASGI middleware: a hard limit on request bodies, and headers every response carries."""

from __future__ import annotations

import json
import re
from http.cookies import CookieError, SimpleCookie

from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    # The study link carries the participant's id: never pass it on to another site.
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy",
     b"default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
     b"frame-ancestors 'none'; form-action 'self'; base-uri 'none'"),
]


class BodyLimit:
    """Refuse oversized requests before any handler sees them: a body over `limit` bytes (413),
    headers over `max_header_bytes` in all (431), a query string over `max_query_bytes` (414).

    The body is read here (bounded) and handed on whole, so a chunked upload that grows past
    the limit is refused too, not only one that declares its length. `larger` gives one route
    (a path pattern with {params}) a larger limit, only for a request whose named cookie
    `verify(secret)` accepts (a live researcher session; checked in a thread, off the loop), so
    a forged cookie does not open the larger limit."""

    def __init__(self, app: ASGIApp, limit: int, larger: dict | None = None, max_header_bytes: int = 16_384,
                 max_query_bytes: int = 4096):
        self.app, self.limit = app, limit
        self.max_header_bytes, self.max_query_bytes = max_header_bytes, max_query_bytes
        self.larger = None
        if larger:
            pattern = re.sub(r"\\\{[a-z_]+\\\}", "[^/]+", re.escape(larger["pattern"]))
            self.larger = (re.compile(f"^{pattern}$"), int(larger["limit"]), larger["cookie"], larger.get("verify"))

    async def _limit(self, scope: Scope) -> int:
        if self.larger is not None and self.larger[0].match(scope.get("path", "")):
            jar = SimpleCookie()
            try:
                jar.load(dict(scope["headers"]).get(b"cookie", b"").decode("latin-1"))
            except CookieError:
                return self.limit
            morsel = jar.get(self.larger[2])
            if morsel is not None and morsel.value:
                verify = self.larger[3]
                if verify is None or await run_in_threadpool(verify, morsel.value):
                    return self.larger[1]
        return self.limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if len(scope.get("query_string", b"")) > self.max_query_bytes:
            return await self._refuse(send, 414, "too_long", f"query string over {self.max_query_bytes} bytes")
        if sum(len(k) + len(v) for k, v in scope["headers"]) > self.max_header_bytes:
            return await self._refuse(send, 431, "headers_too_large",
                                      f"request headers over {self.max_header_bytes} bytes")
        limit = await self._limit(scope)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > limit):
            return await self._refuse(send, 413, "too_large", f"request body over {limit} bytes")
        chunks, size = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            size += len(chunks[-1])
            if size > limit:
                return await self._refuse(send, 413, "too_large", f"request body over {limit} bytes")
            if not msg.get("more_body", False):
                break
        body, sent = b"".join(chunks), False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Send, status: int, code: str, detail: str) -> None:
        body = json.dumps({"error": code, "detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()), *SECURITY_HEADERS]})
        await send({"type": "http.response.body", "body": body})


class SecurityHeaders:
    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")

        async def send_with_headers(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                headers = list(msg.get("headers", []))
                names = {k.lower() for k, _ in headers}
                headers += [h for h in SECURITY_HEADERS if h[0] not in names]
                if b"cache-control" not in names and not path.startswith("/static/"):
                    headers.append((b"cache-control", b"no-store"))
                msg = {**msg, "headers": headers}
            await send(msg)

        await self.app(scope, receive, send_with_headers)
