"""Bearer-token auth, the request body limit, and redaction of secrets from logs.

Both checks are one pure-ASGI middleware in front of the app, so a refused request costs no
routing, no parsing and no pydantic: 401 or 413 with a JSON body, before anything else runs.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
from collections.abc import Iterable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

OPEN_PATHS = frozenset({"/healthz", "/readyz"})
_BEARER_RE = re.compile(r"(?i)(bearer\s+)[^\s\"',]+")
_REDACTED = "[redacted]"


async def _send_json(send: Send, status: int, body: dict, headers: Iterable[tuple[bytes, bytes]] = ()) -> None:
    data = json.dumps(body).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": data})


class GuardMiddleware:
    """401 without a valid bearer token (when tokens are set), 413 for a body over the limit."""

    def __init__(self, app: ASGIApp, *, tokens: Iterable[str], max_body_bytes: int, open_paths: Iterable[str] = OPEN_PATHS) -> None:
        self.app = app
        self.open_paths = frozenset(open_paths)
        self.tokens = [t.encode() for t in tokens]
        self.max_body_bytes = max_body_bytes

    def _open(self, path: str) -> bool:
        return path in self.open_paths

    def _authorized(self, scope: Scope) -> bool:
        for name, value in scope["headers"]:
            if name == b"authorization":
                scheme, _, token = value.partition(b" ")
                if scheme.lower() != b"bearer":
                    return False
                token = token.strip()
                # compare against every token, in constant time, so timing tells nothing
                return any([hmac.compare_digest(token, t) for t in self.tokens])
        return False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.tokens and not self._open(scope["path"]) and not self._authorized(scope):
            await _send_json(
                send,
                401,
                {"error": "unauthorized", "detail": "this planner needs 'Authorization: Bearer <token>' (one of its auth tokens)"},
                [(b"www-authenticate", b"Bearer")],
            )
            return
        length = next((v for k, v in scope["headers"] if k == b"content-length"), None)
        if length is not None:
            if not length.isdigit():
                await _send_json(send, 400, {"error": "bad request", "detail": "Content-Length is not a number"})
                return
            if int(length) > self.max_body_bytes:
                await self._too_large(send)
                return
            await self.app(scope, receive, send)
            return
        if scope["method"] in ("POST", "PUT", "PATCH"):
            # chunked body: read it here, up to the limit, then hand it on
            chunks, size = [], 0
            while True:
                message = await receive()
                if message["type"] == "http.disconnect":
                    return
                chunk = message.get("body", b"")
                size += len(chunk)
                if size > self.max_body_bytes:
                    await self._too_large(send)
                    return
                chunks.append(chunk)
                if not message.get("more_body", False):
                    break
            body = b"".join(chunks)
            replayed = False

            async def replay() -> Message:
                nonlocal replayed
                if not replayed:
                    replayed = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            await self.app(scope, replay, send)
            return
        await self.app(scope, receive, send)

    async def _too_large(self, send: Send) -> None:
        await _send_json(
            send,
            413,
            {"error": "request body too large", "detail": f"the limit is {self.max_body_bytes} bytes; send smaller batches"},
        )


class RedactingFilter(logging.Filter):
    """Masks bearer tokens and known secret values in every log record that passes."""

    def __init__(self, secrets: Iterable[str]) -> None:
        super().__init__()
        self.secrets = sorted({s for s in secrets if s}, key=len, reverse=True)

    def redact(self, text: str) -> str:
        for secret in self.secrets:
            text = text.replace(secret, _REDACTED)
        return _BEARER_RE.sub(r"\1" + _REDACTED, text)

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        clean = self.redact(message)
        if clean != message:
            record.msg, record.args = clean, None
        return True


def install_redaction(secrets: Iterable[str]) -> RedactingFilter:
    """Attach one RedactingFilter to every handler of the root and uvicorn loggers."""
    redactor = RedactingFilter(secrets)
    for name in ("", "uvicorn", "uvicorn.error", "uvicorn.access", "httpx"):
        logger = logging.getLogger(name)
        for handler in logger.handlers:
            if not any(isinstance(f, RedactingFilter) for f in handler.filters):
                handler.addFilter(redactor)
    return redactor
