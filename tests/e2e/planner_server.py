"""A real planner process for end-to-end tests: `lgrl-planner serve` on 127.0.0.1, a free
port and a temporary data dir, stopped (and its output shown on failure) at the end."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from lgrl_trainer.planning.planner_process import console_script, free_port  # noqa: F401  (re-exported to the tests)


@dataclass
class PlannerProcess:
    url: str
    port: int
    data_dir: Path
    log_path: Path

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


def wait_ready(url: str, proc: subprocess.Popen, log_path: Path, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"planner exited with {proc.returncode}:\n{log_path.read_text(errors='replace')}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"planner at {url} not ready after {timeout_s}s:\n{log_path.read_text(errors='replace')}")


@contextmanager
def running_planner(
    tmp_path: Path,
    argv: Sequence[str] | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[PlannerProcess]:
    """Start `lgrl-planner serve` (or `argv`, whose {port} and {data_dir} are filled in)."""
    port = free_port()
    data_dir = tmp_path / "planner-data"
    log_path = tmp_path / "planner.log"
    if argv is None:
        argv = ["lgrl-planner", "serve", "--host", "127.0.0.1", "--port", "{port}", "--data-dir", "{data_dir}"]
    cmd = [a.format(port=port, data_dir=data_dir) for a in argv]
    cmd[0] = console_script(cmd[0])
    full_env = {**os.environ, **(env or {})}
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=full_env, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, log_path)
        yield PlannerProcess(url=url, port=port, data_dir=data_dir, log_path=log_path)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
