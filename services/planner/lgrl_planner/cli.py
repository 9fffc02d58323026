"""`lgrl-planner`: `serve` runs the planner service, `bench` measures it on loopback, `llm-serve`
runs the local llama.cpp server of the `local` backend.

Flags override LGRL_PLANNER_* variables, which override the defaults; API keys come only from
the environment (DEEPSEEK_API_KEY, OPENAI_API_KEY, LGRL_PLANNER_API_KEY).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from typing import Any

from pydantic import ValidationError

from lgrl_planner.metrics import prepare_multiprocess_dir
from lgrl_planner.settings import BACKEND_NAMES, ENV_PREFIX, Settings

log = logging.getLogger("lgrl_planner")
KEEP_ALIVE_S = 75
"""seconds an idle keep-alive connection stays open on the server (longer than the clients keep one)."""


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    # Every default is None, so only the flags given override the environment.
    p.add_argument("--host", default=None, help="interface (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument("--backend", choices=BACKEND_NAMES, default=None, help="first backend of the chain (default rule)")
    p.add_argument("--fallbacks", default=None, help="comma-separated backends tried after it (default rule)")
    p.add_argument("--data-dir", dest="data_dir", default=None, help="cache and traces live here (default ./data/planner)")
    p.add_argument("--workers", type=int, default=None, help="uvicorn worker processes (default 1)")
    p.add_argument("--auth-tokens", dest="auth_tokens", default=None, help="comma-separated bearer tokens (prefer LGRL_PLANNER_AUTH_TOKENS)")
    p.add_argument("--log-level", dest="log_level", default=None, help="logging level (default INFO)")
    p.add_argument("--structured-output", dest="structured_output", choices=("auto", "json_schema", "json_object", "off"),
                   default=None, help="response_format sent to LLM backends (default auto)")
    p.add_argument("--prompt-version", dest="prompt_version", default=None,
                   help="prompt template version (default: the backend's own; compact for local)")


def settings_from_args(args: argparse.Namespace) -> tuple[Settings, dict[str, Any]]:
    overrides = {k: getattr(args, k) for k in ("host", "port", "backend", "fallbacks", "data_dir", "workers", "auth_tokens", "log_level",
                                          "structured_output", "prompt_version")}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return Settings(**overrides), overrides


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from lgrl_planner.app import configure_logging, create_app

    try:
        settings, overrides = settings_from_args(args)
    except ValidationError as exc:
        for e in exc.errors(include_url=False, include_input=False):
            print(f"lgrl-planner serve: {'.'.join(map(str, e['loc']))}: {e['msg']}", file=sys.stderr)
        return 2
    configure_logging(settings)
    log.info("settings: %s", json.dumps(settings.public_dict()))
    # Keep idle connections longer than clients do (HttpPlanner: 60 s), so that the server is not
    # the side that closes one while a request is on its way (uvicorn's default is 5 s).
    common = dict(host=settings.host, port=settings.port, log_config=None, access_log=False, timeout_graceful_shutdown=10,
                  timeout_keep_alive=KEEP_ALIVE_S)
    if settings.workers == 1:
        uvicorn.run(create_app(settings), **common)
        return 0
    # Worker processes build their own app from the environment: hand them the flags there.
    for name, value in overrides.items():
        os.environ[ENV_PREFIX + name.upper()] = value if isinstance(value, str) else json.dumps(value)
    metrics_dir = prepare_multiprocess_dir(settings.data_dir / "metrics")
    log.info("%d workers; /metrics sums their counts, kept in %s", settings.workers, metrics_dir)
    uvicorn.run("lgrl_planner.app:create_app", factory=True, workers=settings.workers, **common)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lgrl-planner", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("serve", help="run the planner service", description="run the planner service (uvicorn)")
    add_serve_arguments(p)
    p.set_defaults(_run=serve)
    from lgrl_planner import bench

    b = sub.add_parser("bench", help="throughput and latency on loopback", description=bench.__doc__.split("\n")[0])
    bench.add_arguments(b)
    b.set_defaults(_run=bench.run)
    from lgrl_planner import llm_server

    m = sub.add_parser("llm-serve", help="the local llama.cpp server (backend `local`)", description=llm_server.__doc__.split("\n")[0])
    llm_server.add_arguments(m)
    m.set_defaults(_run=llm_server.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
