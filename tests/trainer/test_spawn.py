"""`spawn`: a SIGTERM that arrives while a tool is starting a child never leaves the child running.

Each case runs in a Python of its own, because it sends SIGTERM to itself. The child's
preexec_fn sleeps before exec, which holds the parent inside Popen (it waits for the exec) long
enough for a timer to send the signal there, the window where plain Popen loses the child.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SCRIPT = textwrap.dedent("""
    import json, os, signal, subprocess, sys, threading, time
    from lgrl_shared.processes import spawn
    from lgrl_trainer.tools.stopping import unwind_on_sigterm

    def alive(pid):
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except OSError:
            return False
        return state != "Z"

    unwind_on_sigterm("test")
    pid_file = sys.argv[2]
    start = spawn if sys.argv[1] == "spawn" else subprocess.Popen
    threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGTERM)).start()
    try:  # the child writes its own pid: a Popen that raises returns none
        start(["sh", "-c", f"echo $$ > {pid_file}; exec sleep 30"], preexec_fn=lambda: time.sleep(1.0))
        outcome = "returned"
    except SystemExit as exc:
        outcome = f"SystemExit {exc.code}"
    time.sleep(1.5)  # the child has written its pid by now, if it runs at all
    started = [int(open(pid_file).read())] if os.path.exists(pid_file) else []
    print(json.dumps({"outcome": outcome, "started": bool(started), "child_alive": any(alive(p) for p in started)}))
    for pid in started:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
""")


def _run(start: str, tmp_path: Path) -> dict:
    cmd = [sys.executable, "-c", SCRIPT, start, str(tmp_path / "child.pid")]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("start", ["spawn", "popen"])
def test_sigterm_during_the_start_of_a_child(start: str, tmp_path: Path) -> None:
    got = _run(start, tmp_path)
    assert got["outcome"] == "SystemExit 143"  # the tool unwinds either way
    if start == "popen":
        assert got["started"]  # else the check below would say nothing (spawn may stop its child before the echo)
    # spawn stops the child it started; plain Popen (the reason for spawn) leaves it running
    assert got["child_alive"] is (start == "popen")
