"""A real OpenAI-compatible chat-completions server for tests: FastAPI under uvicorn on 127.0.0.1.

Each request takes the next scripted Reply from a queue (`FakeOpenAI.script(...)`); when the queue
is empty it answers `default` if one is set (a server that always answers the same), else 500
"no scripted reply", so a test that asks more than it scripted fails loudly. The server
records every request (body and headers) and behaves like the real APIs where tests rely on it:
- with `expected_key` set, a missing or wrong bearer token is 401;
- a message that carries `reasoning_content` is 400, as DeepSeek answers when a client sends a
  reasoner's reasoning back.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response


@dataclass(frozen=True)
class Reply:
    """One scripted answer: a completion, or an HTTP error, possibly late."""

    content: str | None = None
    reasoning_content: str | None = None
    finish_reason: str = "stop"
    status: int = 200
    headers: dict[str, str] = field(default_factory=dict)
    error: str = "scripted error"
    delay_s: float = 0.0
    raw_body: str | None = None  # sent as it is (a broken 200, say)
    drop_mid_body: bool = False  # 200 headers and half the body, then the connection is closed
    prompt_tokens: int = 50
    completion_tokens: int = 20


# The faults and answers the tests script, by name.
def answer(content: str, **kw: Any) -> Reply:
    return Reply(content=content, **kw)


def json_answer(subgoal: str, plan: list[str] | None = None, reasoning: str = "the key opens the door") -> Reply:
    body = {"reasoning": reasoning, "subgoal": subgoal}
    if plan is not None:
        body["plan"] = plan
    return Reply(content=json.dumps(body))


def truncated(content: str = "Let me think. First the agent needs to") -> Reply:
    return Reply(content=content, finish_reason="length")


def http_error(status: int, retry_after: str | None = None, error: str = "scripted error") -> Reply:
    return Reply(status=status, headers={"Retry-After": retry_after} if retry_after else {}, error=error)


def slow(delay_s: float, content: str = "Subgoal: pick up the purple key") -> Reply:
    return Reply(content=content, delay_s=delay_s)


def dropped(content: str = "Subgoal: pick up the purple key") -> Reply:
    return Reply(content=content, drop_mid_body=True)


def reasoner(reasoning: str, content: str) -> Reply:
    return Reply(content=content, reasoning_content=reasoning)


class FakeOpenAI:
    """The server's state: the script, what it received, and the key it expects."""

    def __init__(self) -> None:
        self.replies: deque[Reply] = deque()
        self.requests: list[dict[str, Any]] = []
        self.expected_key: str | None = None
        self.default: Reply | None = None
        self.base_url = ""
        self._lock = threading.Lock()

    def script(self, *replies: Reply) -> None:
        with self._lock:
            self.replies.extend(replies)

    def reset(self) -> None:
        with self._lock:
            self.replies.clear()
            self.requests.clear()
            self.expected_key = None
            self.default = None

    def _next(self) -> Reply | None:
        with self._lock:
            return self.replies.popleft() if self.replies else self.default

    @property
    def bodies(self) -> list[dict[str, Any]]:
        return [r["body"] for r in self.requests]

    def app(self) -> FastAPI:
        app = FastAPI()

        async def completions(request: Request) -> Response:
            body = await request.json()
            auth = request.headers.get("authorization")
            client_port = request.client.port if request.client else None
            self.requests.append({"body": body, "authorization": auth, "client_port": client_port, "time": time.monotonic()})
            if self.expected_key is not None and auth != f"Bearer {self.expected_key}":
                return _error(401, "Incorrect API key provided")
            if any("reasoning_content" in m for m in body.get("messages", [])):
                return _error(400, "reasoning_content must not be sent back in input messages")
            reply = self._next()
            if reply is None:
                return _error(500, "no scripted reply left")
            if reply.delay_s:
                await asyncio.sleep(reply.delay_s)
            if reply.raw_body is not None:
                return Response(reply.raw_body, status_code=reply.status, media_type="application/json")
            if reply.status != 200:
                return _error(reply.status, reply.error, reply.headers)
            message: dict[str, Any] = {"role": "assistant", "content": reply.content}
            if reply.reasoning_content is not None:
                message["reasoning_content"] = reply.reasoning_content
            return (_HalfResponse if reply.drop_mid_body else JSONResponse)(
                {
                    "id": f"chatcmpl-{len(self.requests)}",
                    "object": "chat.completion",
                    "created": int(time.time()),
                    "model": body.get("model"),
                    "choices": [{"index": 0, "message": message, "finish_reason": reply.finish_reason}],
                    "usage": {
                        "prompt_tokens": reply.prompt_tokens,
                        "completion_tokens": reply.completion_tokens,
                        "total_tokens": reply.prompt_tokens + reply.completion_tokens,
                    },
                }
            )

        app.add_api_route("/v1/chat/completions", completions, methods=["POST"])
        app.add_api_route("/chat/completions", completions, methods=["POST"])
        return app


class _HalfResponse(JSONResponse):
    """Announces the whole body's Content-Length, sends half of it, and returns: uvicorn then
    closes the connection, as a server that dies mid-answer would."""

    async def __call__(self, scope, receive, send) -> None:
        await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
        await send({"type": "http.response.body", "body": self.body[: len(self.body) // 2], "more_body": True})


def _error(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"message": message, "type": "scripted", "code": status}}, status_code=status, headers=headers)


class RunningServer:
    """uvicorn serving a FakeOpenAI on 127.0.0.1 in a thread of its own."""

    def __init__(self, fake: FakeOpenAI) -> None:
        self.fake = fake
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))  # a free port, chosen by the OS
        port = self._sock.getsockname()[1]
        fake.base_url = f"http://127.0.0.1:{port}/v1"
        config = uvicorn.Config(fake.app(), log_level="warning", lifespan="off", timeout_graceful_shutdown=1)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]}, daemon=True)

    def start(self, timeout_s: float = 10.0) -> None:
        self._thread.start()
        end = time.monotonic() + timeout_s
        while not self._server.started:
            if time.monotonic() > end or not self._thread.is_alive():
                raise RuntimeError("the fake OpenAI server did not start")
            time.sleep(0.01)

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=10)
        self._sock.close()
