"""SIGTERM for the long-running tools: unwind as Ctrl-C does.

Python's default for SIGTERM ends the process at once, without running `finally` or `with`
exits, so whatever a tool started (a llama.cpp server in its own session, a planner, trainers)
would keep running. The tools that own children turn SIGTERM into SystemExit instead and stop
them on the way out.
"""

from __future__ import annotations

import logging
import signal
from typing import Any

log = logging.getLogger(__name__)


def unwind_on_sigterm(message: str) -> None:
    """From now on SIGTERM raises SystemExit(143) in the main thread, after logging `message`."""

    def stop(signum: int, frame: Any) -> None:
        log.warning("SIGTERM: %s", message)
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
