"""Fixtures of the planner tests: a real `lgrl-planner serve` on 127.0.0.1 (a subprocess with a
free port and a tmp data dir, its log captured), and a scripted OpenAI-compatible LLM server
(uvicorn in a thread) that counts the calls it gets and answers after a delay."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI, Request

from lgrl_planner.backends.rule import rule_plan
from lgrl_shared.schemas import WorldState

WORLDS_PATH = Path(__file__).resolve().parents[1] / "fixtures" / "worlds.json"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def load_worlds() -> list[dict[str, Any]]:
    return json.loads(WORLDS_PATH.read_text())["worlds"]


@pytest.fixture(scope="session")
def worlds() -> list[dict[str, Any]]:
    return load_worlds()


def plan_body(world: dict[str, Any], *, run_id: str = "run-a", episode_id: str = "ep-0", history: list | None = None, **extra: Any) -> dict[str, Any]:
    return {"run_id": run_id, "episode_id": episode_id, "world": world, "history": history or [], **extra}


class PlannerServer:
    """`lgrl-planner serve` in a subprocess; start/stop/restart keep the port and the data dir."""

    def __init__(self, data_dir: Path, *, port: int | None = None, args: list[str] | None = None, env: dict[str, str] | None = None) -> None:
        self.data_dir = data_dir
        self.port = port or free_port()
        self.args = args or []
        self.env = env or {}
        self.log_path = data_dir.parent / f"planner-{self.port}.log"
        self.proc: subprocess.Popen | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 30.0) -> PlannerServer:
        env = {k: v for k, v in os.environ.items() if not k.startswith("LGRL_PLANNER_")}
        env.update(self.env)
        cmd = [sys.executable, "-m", "lgrl_planner.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--data-dir", str(self.data_dir), *self.args]  # fmt: skip
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"planner exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.url + "/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"planner did not come up in {timeout_s}s:\n{self.log()}")

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0, **kwargs)


@pytest.fixture
def start_planner(tmp_path: Path) -> Iterator[Any]:
    """Factory: start_planner(args=[...], env={...}) -> a running PlannerServer, stopped at teardown."""
    servers: list[PlannerServer] = []

    def start(*, args: list[str] | None = None, env: dict[str, str] | None = None, name: str = "data") -> PlannerServer:
        server = PlannerServer(tmp_path / name, args=args, env=env)
        servers.append(server)
        return server.start()

    yield start
    for server in servers:
        server.stop()


@pytest.fixture(scope="module")
def planner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PlannerServer]:
    """One default planner (rule backend) shared by a module's read-mostly tests."""
    server = PlannerServer(tmp_path_factory.mktemp("planner") / "data").start()
    yield server
    server.stop()


class ScriptedLLM:
    """An OpenAI-compatible chat-completions server that answers every call with `answer`
    after `delay_s`, and counts the calls (and keeps the Authorization headers it saw)."""

    def __init__(self, answer: str, *, delay_s: float = 0.3) -> None:
        self.answer = answer
        self.delay_s = delay_s
        self.calls = 0
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/v1"
        app = FastAPI()

        @app.post("/v1/chat/completions")
        async def complete(request: Request) -> dict[str, Any]:
            self.calls += 1
            body = await request.json()
            await asyncio.sleep(self.delay_s)
            return {
                "id": f"cmpl-{self.calls}",
                "object": "chat.completion",
                "model": body.get("model", "scripted"),
                "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": self.answer}}],
                "usage": {"prompt_tokens": 100, "completion_tokens": 20, "total_tokens": 120},
            }

        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ScriptedLLM:
        self.thread.start()
        deadline = time.monotonic() + 10
        while not self.server.started:
            if time.monotonic() > deadline:
                raise RuntimeError("scripted LLM did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


def first_rule_subgoal(world: dict[str, Any]) -> str:
    return rule_plan(WorldState.model_validate(world), [])[0].text


def llm_answer_for(world: dict[str, Any]) -> str:
    return f"The agent should act on the nearest relevant object first.\nSubgoal: {first_rule_subgoal(world)}"


# Helpers reach the tests as fixtures: other test folders have conftest modules of their own,
# so `from conftest import ...` could pick up the wrong one.
@pytest.fixture
def body() -> Any:
    return plan_body


@pytest.fixture
def scripted_llm() -> Iterator[Any]:
    """Factory: scripted_llm(answer, delay_s=...) -> a running ScriptedLLM, stopped at teardown."""
    started: list[ScriptedLLM] = []

    def start(answer: str, *, delay_s: float = 0.3) -> ScriptedLLM:
        llm = ScriptedLLM(answer, delay_s=delay_s).__enter__()
        started.append(llm)
        return llm

    yield start
    for llm in started:
        llm.__exit__(None, None, None)


@pytest.fixture
def answer_for() -> Any:
    return llm_answer_for
