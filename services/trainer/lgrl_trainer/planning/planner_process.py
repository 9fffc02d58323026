"""A local planner for the trainer's own tools: `lgrl-planner serve` on a free loopback port.

The demo, the experiment drivers and the benchmark all start one the same way: the real CLI,
a data dir of their own, ready once `/readyz` answers 200, stopped with SIGTERM (then SIGKILL).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

from lgrl_shared.processes import spawn, stop_process


class PlannerStartError(RuntimeError):
    """The planner exited or did not become ready; the message names its log."""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def console_script(name: str) -> str:
    """The console script beside this interpreter (the venv's), else the one on PATH."""
    beside = Path(sys.executable).with_name(name)
    if beside.exists():
        return str(beside)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"{name} is not installed: run `make install`")
    return found


def _ready(url: str, path: str = "/readyz") -> bool:
    try:
        with urllib.request.urlopen(f"{url}{path}", timeout=2) as resp:
            return resp.status == 200
    except OSError:
        return False


class PlannerProcess:
    """`with PlannerProcess(data_dir) as planner: ... planner.url ...`

    `env` adds LGRL_PLANNER_* settings for this planner only; its output goes to `log_path`
    (default `data_dir/planner.log`), which error messages point at. `preexec_fn` runs in the
    child before the planner starts (resource limits, dropped capabilities: fault tests), and
    `ready_path` is the route that must answer 200 first (`/healthz` for a planner meant to start
    unready).
    """

    def __init__(
        self,
        data_dir: Path,
        *,
        port: int | None = None,
        backend: str = "rule",
        env: dict[str, str] | None = None,
        log_level: str = "WARNING",
        ready_timeout_s: float = 90.0,
        log_path: Path | None = None,
        preexec_fn: Callable[[], None] | None = None,
        ready_path: str = "/readyz",
    ) -> None:
        self.data_dir = Path(data_dir)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.backend = backend
        self.env = env or {}
        self.log_level = log_level
        self.ready_timeout_s = ready_timeout_s
        self.log_path = Path(log_path) if log_path is not None else self.data_dir / "planner.log"
        self.preexec_fn = preexec_fn
        self.ready_path = ready_path
        self.proc: subprocess.Popen | None = None

    def start(self) -> PlannerProcess:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        cmd = [console_script("lgrl-planner"), "serve", "--host", "127.0.0.1", "--port", str(self.port),
               "--backend", self.backend, "--data-dir", str(self.data_dir), "--log-level", self.log_level]
        with open(self.log_path, "ab") as out:
            self.proc = spawn(cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, **self.env},
                              start_new_session=True, preexec_fn=self.preexec_fn)
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise PlannerStartError(f"the planner exited with code {self.proc.returncode}; see {self.log_path}")
            if _ready(self.url, self.ready_path):
                return self
            time.sleep(0.2)
        self.stop()
        raise PlannerStartError(f"the planner at {self.url} was not ready after {self.ready_timeout_s:.0f} s; see {self.log_path}")

    def rss_mib(self) -> float:
        """Resident memory of the planner process now (Linux /proc), 0 if it is not running."""
        return self._status_kib("VmRSS:") / 1024

    def peak_rss_mib(self) -> float:
        """Peak resident memory of the planner process so far (VmHWM), 0 if it is not running."""
        return self._status_kib("VmHWM:") / 1024

    def _status_kib(self, field: str) -> int:
        if self.proc is None or self.proc.poll() is not None:
            return 0
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith(field):
                    return int(line.split()[1])
        except OSError:
            pass
        return 0

    def stop(self, grace_s: float = 15.0) -> None:
        if self.proc is not None:
            stop_process(self.proc, grace_s)

    def __enter__(self) -> PlannerProcess:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()
