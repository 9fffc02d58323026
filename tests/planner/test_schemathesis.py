"""Hostile input (issue 8): schemathesis generates requests from the planner's own OpenAPI
schema, valid and invalid, and sends them to a real `lgrl-planner serve` on 127.0.0.1. No
request may get a 5xx, and every response must fit the schema: its status code documented for
the route, its content type, and its body.

What is left out and why: `positive_data_acceptance`, because the schema cannot say everything
the service checks (an agent position inside the grid, a mission the rule planner can parse), so
some schema-valid worlds are rightly a 422. Found and fixed by this run: 405 answers lacked the
`Allow` header.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import PlannerServer  # tests/planner/conftest.py

MAX_EXAMPLES = 25  # per operation and generation mode


def _schemathesis() -> str:
    path = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    if path is None:
        pytest.fail("schemathesis is not installed: `make install` installs requirements-dev.txt")
    return path


@pytest.fixture(scope="module")
def planner_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    server = PlannerServer(Path(tmp_path_factory.mktemp("fuzz")) / "data").start()
    try:
        yield server.url
    finally:
        server.stop()


def test_schemathesis_finds_no_5xx_and_no_response_outside_the_schema(planner_url: str, tmp_path: Path) -> None:
    report = tmp_path / "schemathesis.json"
    cmd = [_schemathesis(), "run", f"{planner_url}/openapi.json", "--mode", "all", "--max-examples", str(MAX_EXAMPLES),
           "--seed", "8", "--exclude-checks", "positive_data_acceptance", "--request-timeout", "30",
           "--report", "ndjson", "--report-ndjson-path", str(report), "--warnings", "off"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)  # its .schemathesis/ goes there
    out = done.stdout + done.stderr
    assert done.returncode == 0, out[-6000:]
    # The run must have exercised every route, the plan routes first of all, not passed on an
    # empty schema: the NDJSON report names each operation it tested.
    tested = report.read_text()
    for label in ("POST /v1/plan", "POST /v1/plan/batch", "GET /v1/traces", "GET /v1/traces/{trace_id}", "GET /v1/runs"):
        assert f'"{label}"' in tested, f"schemathesis did not test {label}:\n{out[-3000:]}"
