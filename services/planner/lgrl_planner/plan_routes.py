"""PlanRoutes: POST /v1/plan and /v1/plan/batch served as pure ASGI, in front of FastAPI.

The plan routes carry nearly all of the planner's traffic, and FastAPI's per-request machinery
(routing, dependency solving, the Request object, its exception and exit-stack middlewares)
costs more than a cached decision itself. This middleware answers those two paths directly with
the same handlers the FastAPI routes call (api.plan_body, api.plan_batch_body), so answers are
the same byte for byte; the FastAPI routes stay for the OpenAPI schema and the docs. It sits
inside the guard and the metrics middlewares, so auth, the body limit and the request metrics
apply as before (it sets scope["route"] to the FastAPI route, whose path labels the metrics);
an exception still reaches Starlette's ServerErrorMiddleware and the app's 500 handler.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send

from lgrl_planner.api import PLAN_HANDLERS


class PlanRoutes:
    def __init__(self, app: ASGIApp, *, routes: Mapping[str, Any]) -> None:
        self.app = app
        self.routes = dict(routes)  # path -> the FastAPI route object of that path

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        handler = PLAN_HANDLERS.get(scope["path"]) if scope["type"] == "http" and scope["method"] == "POST" else None
        if handler is None:
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        scope["route"] = self.routes.get(scope["path"])
        status, content = await handler(scope["app"].state.service, b"".join(chunks))
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [(b"content-length", str(len(content)).encode()), (b"content-type", b"application/json")],
            }
        )
        await send({"type": "http.response.body", "body": content})
