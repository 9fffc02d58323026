"""Fixtures and worlds for the backend tests: the fake OpenAI server, started once per session on a
free port of 127.0.0.1 and reset for each test, and small hand-made worlds with a known grid.

Import the fixtures into a test module (`from conftest_fake import openai_server`): this file is a
plain module, so that tests/planner/conftest.py stays the service's.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import SecretStr

sys.path.insert(0, str(Path(__file__).parent))  # fake_openai beside this file, however pytest imports it

from fake_openai import FakeOpenAI, RunningServer  # noqa: E402

from lgrl_planner.backends.openai_compat import ChatConfig  # noqa: E402
from lgrl_shared.schemas import WorldState  # noqa: E402

TEST_KEY = "test-key-not-a-secret-0123"

UNLOCK_CELLS = [
    "###########",
    "#..K.#....#",
    "#....#..B.#",
    "#....D....#",
    "#....#....#",
    "###########",
]


def unlock_world(mission: str = "pick up the purple box", carrying: dict | None = None, door: str = "locked") -> WorldState:
    """UnlockPickup in miniature: the purple key in the left room, the purple box behind the purple door."""
    return WorldState.model_validate(
        {
            "env_id": "MiniGrid-UnlockPickup-v0",
            "mission": mission,
            "step": 0,
            "max_steps": 288,
            "observability": "full",
            "width": 11,
            "height": 6,
            "agent": {"pos": [2, 3], "dir": "east", "carrying": carrying},
            "objects": [
                *([] if carrying else [{"type": "key", "color": "purple", "pos": [3, 1]}]),
                {"type": "door", "color": "purple", "pos": [5, 3], "state": door},
                {"type": "box", "color": "purple", "pos": [8, 2]},
            ],
            "cells": UNLOCK_CELLS if not carrying else [r.replace("K", ".") for r in UNLOCK_CELLS],
        }
    )


DESCRIPTION = "You are at (2, 3) facing east, carrying nothing. Key: purple 1 ahead, 2 left. Door: purple (locked) 3 ahead. Box: purple 6 ahead, 1 left."


@pytest.fixture(scope="session")
def _openai_server_session() -> Iterator[FakeOpenAI]:
    fake = FakeOpenAI()
    server = RunningServer(fake)
    server.start()
    try:
        yield fake
    finally:
        server.stop()


@pytest.fixture
def openai_server(_openai_server_session: FakeOpenAI) -> Iterator[FakeOpenAI]:
    """The running fake server, with an empty script and no recorded requests."""
    _openai_server_session.reset()
    yield _openai_server_session
    _openai_server_session.reset()


def chat_config(server: FakeOpenAI, **overrides: object) -> ChatConfig:
    """A ChatConfig aimed at the fake server, with timings small enough for tests."""
    fields: dict[str, object] = {
        "backend": "openai-compatible",
        "base_url": server.base_url,
        "model": "fake-model",
        "api_key": SecretStr(TEST_KEY),
        "attempt_timeout_s": 2.0,
        "deadline_s": 5.0,
        "max_retries": 2,
        "backoff_base_s": 0.01,
        "backoff_max_s": 0.05,
    }
    fields.update(overrides)
    return ChatConfig(**fields)  # type: ignore[arg-type]
