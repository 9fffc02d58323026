"""Child processes of the tools and servers: started so that a SIGTERM cannot orphan them, and
stopped with SIGTERM, then SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import threading
from typing import Any


def stop_process(proc: subprocess.Popen, grace_s: float) -> None:
    """SIGTERM, then SIGKILL if it is still running after grace_s; nothing if it has exited."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def spawn(cmd: list[str], **popen: Any) -> subprocess.Popen:
    """subprocess.Popen with SIGTERM held off until the child is ours. A tool that turns SIGTERM
    into an exception (the trainer tools' stopping.py) would otherwise have it raised inside
    Popen after the fork, and the child would run on with nobody holding its pid to stop it. A
    SIGTERM that came meanwhile stops the new child, then goes to the tool's handler."""
    handler = signal.getsignal(signal.SIGTERM)
    if not callable(handler) or threading.current_thread() is not threading.main_thread():
        return subprocess.Popen(cmd, **popen)  # nothing raises here (default action, or no handler in this thread)
    came: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, frame: came.append(signum))
    proc = None
    try:
        proc = subprocess.Popen(cmd, **popen)
    finally:
        signal.signal(signal.SIGTERM, handler)
        if came:
            if proc is not None:
                stop_process(proc, grace_s=5.0)
            handler(came[0], None)
    return proc


def run_child(cmd: list[str], **popen: Any) -> None:
    """subprocess.run(check=True) on `spawn`: the child is stopped if this process is
    interrupted while it runs, and a non-zero exit raises CalledProcessError."""
    proc = spawn(cmd, **popen)
    try:
        returncode = proc.wait()
    except BaseException:
        stop_process(proc, grace_s=5.0)
        raise
    if returncode:
        raise subprocess.CalledProcessError(returncode, cmd)
