"""Fixtures of the end-to-end tests that need more than a planner: a two-node Ray cluster."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from lgrl_trainer.planning.planner_process import console_script, free_port

# Ray replaces 127.0.0.1 by the host's network address; other loopback addresses it keeps, so the
# two nodes talk over loopback only.
HEAD_IP, WORKER_IP = "127.0.0.2", "127.0.0.3"
_RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}
_NODE = ["--num-cpus", "1", "--object-store-memory", str(80 * 1024 * 1024), "--disable-usage-stats"]


def _own_pids(marker: str) -> list[int]:
    """Processes whose command line names this cluster's own temp dir: the ones it started."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if marker in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def _stop(marker: str) -> None:
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        for pid in _own_pids(marker):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while _own_pids(marker) and time.monotonic() < deadline:
            time.sleep(0.2)


@pytest.fixture(scope="module")  # stopped after its module: the nodes hold about 1 GB
def ray_cluster() -> Iterator[str]:
    """`ray start --head` and a second `ray start --address` on loopback, one CPU each; yields the
    address and stops exactly these processes (never `ray stop`, which stops every Ray on the host)."""
    temp = tempfile.mkdtemp(prefix="lgrl-ray-")  # short: Ray puts Unix sockets under it
    port = free_port()
    ray = console_script("ray")
    env = {**os.environ, **_RAY_ENV}
    address = f"{HEAD_IP}:{port}"
    try:
        for argv in (
            [ray, "start", "--head", "--node-ip-address", HEAD_IP, "--port", str(port), "--temp-dir", temp,
             "--include-dashboard", "false", "--dashboard-port", str(free_port()), *_NODE],
            [ray, "start", "--address", address, "--node-ip-address", WORKER_IP, *_NODE],
        ):  # fmt: skip
            # SIGINT ignored, as for `ray start ... &` from a shell: the nodes' workers inherit it.
            out = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=240,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
            assert out.returncode == 0, f"{' '.join(argv[1:3])} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
        yield address
    finally:
        # Ray exits a driver whose cluster is gone (no traceback, exit code 1): were this process
        # still connected, stopping the nodes would end the whole pytest run.
        if "ray" in sys.modules and sys.modules["ray"].is_initialized():
            sys.modules["ray"].shutdown()
        _stop(temp)
        shutil.rmtree(temp, ignore_errors=True)
