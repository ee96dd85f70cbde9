"""What runs before a route: the request id (``X-Request-ID``) and the body size limit of
``POST /v1/localize`` (:class:`BodyLimit`, a ``413`` before anything parses the body)."""
from __future__ import annotations

import uuid

from fastapi.responses import JSONResponse

from .inputs import BadRequest, parse_id

LOCALIZE_PATH = "/v1/localize"
DRAIN_FACTOR = 4  # an over-limit body is read (and dropped) up to this many limits, so the client sees the 413

__all__ = ["BodyLimit", "LOCALIZE_PATH", "request_id_from_scope"]


def request_id_from_scope(scope) -> str:
    """The request's id: the client's valid ``X-Request-ID``, else a new random one (an
    invalid header is noted in ``scope["state"]["request_id_error"]`` for a 400)."""
    state = scope.setdefault("state", {})
    if "request_id" not in state:
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1").strip()
        try:
            state["request_id"] = parse_id(given, "X-Request-ID") or uuid.uuid4().hex[:16]
        except BadRequest:
            state["request_id"] = uuid.uuid4().hex[:16]
            state["request_id_error"] = f"invalid X-Request-ID header {given[:40]!r} (1-128 of A-Z a-z 0-9 . _ : -)"
    return state["request_id"]


class BodyLimit:
    """ASGI middleware: the body of ``POST /v1/localize`` is read here, up to
    ``max_bytes``; a larger one (by Content-Length, or counted while it arrives) is
    answered ``413`` before anything parses it. ``on_reject(status, message, rid)``
    counts and logs each refusal."""

    def __init__(self, app, max_bytes: int, on_reject):
        self.app, self.max_bytes, self.on_reject = app, int(max_bytes), on_reject

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] != LOCALIZE_PATH or scope.get("method") != "POST":
            return await self.app(scope, receive, send)
        cl = dict(scope.get("headers") or []).get(b"content-length")
        too_large = False
        if cl is not None:
            try:
                too_large = int(cl) > self.max_bytes
            except ValueError:
                return await self._reply(scope, receive, send, 400, "invalid Content-Length header")
        chunks = None if too_large else await self._read(receive)
        if chunks is False:  # the client went away
            return
        if chunks is None:
            await self._drain(receive)
            return await self._reply(scope, receive, send, 413,
                                     f"request body larger than {self.max_bytes / (1 << 20):.1f} MB "
                                     "(the image limit, --max-image-mb, plus 1 MB for the fields)")
        body, sent = b"".join(chunks), False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _read(self, receive):
        """The body's chunks; None once more than ``max_bytes`` arrived, False on a disconnect."""
        chunks, total = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return False
            body = msg.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                return None
            chunks.append(body)
            if not msg.get("more_body", False):
                return chunks

    async def _drain(self, receive) -> None:
        """Read and drop what the client still sends, up to a bound, so that it sees the answer."""
        drained = 0
        while drained < DRAIN_FACTOR * self.max_bytes:
            msg = await receive()
            if msg["type"] == "http.disconnect" or not msg.get("more_body", False):
                break
            drained += len(msg.get("body", b""))

    async def _reply(self, scope, receive, send, status: int, message: str):
        rid = request_id_from_scope(scope)
        self.on_reject(status, message, rid)
        resp = JSONResponse({"error": message, "id": rid}, status_code=status,
                            headers={"X-Request-ID": rid, "Connection": "close"})
        await resp(scope, receive, send)
