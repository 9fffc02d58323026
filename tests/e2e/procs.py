"""Process helpers for the tests that stop a driver and check what it leaves behind (from /proc)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path


def _state_and_parent(stat: Path) -> tuple[str, int] | None:
    try:
        state, ppid = stat.read_text().rsplit(")", 1)[1].split()[:2]
    except (OSError, ValueError):
        return None
    return state, int(ppid)


def children(pid: int) -> set[int]:
    """The live processes whose parent is `pid` (zombies count as gone)."""
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        got = _state_and_parent(stat)
        if got is not None and got[1] == pid and got[0] != "Z":
            found.add(int(stat.parent.name))
    return found


def alive(pid: int) -> bool:
    got = _state_and_parent(Path(f"/proc/{pid}/stat"))
    return got is not None and got[0] != "Z"


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return "?"


def left_running(pids: set[int], grace_s: float = 30.0) -> dict[int, str]:
    """Those of `pids` still alive once `grace_s` has passed (or sooner, once none is), each with
    its command line, which says which child a failure is about."""
    deadline = time.monotonic() + grace_s
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    return {p: cmdline(p) for p in sorted(pids) if alive(p)}


def reap(proc: subprocess.Popen, pids: set[int]) -> None:
    """SIGKILL the driver, its children and any of `pids` still alive: a failed test leaves
    nothing running."""
    pids = pids | children(proc.pid)
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
