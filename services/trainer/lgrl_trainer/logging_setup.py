"""The trainer's log format, for every process it starts (the command, the collector
subprocess, the experiment drivers). Imports nothing from the rest of lgrl_trainer, so any layer
may use it."""

from __future__ import annotations

import logging

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s{process}: %(message)s"


def configure_logging(level: str | int, process: str = "") -> None:
    """The trainer's log format; httpx's one line per request (INFO) only at DEBUG, since the
    planner statistics in every update's log row already count the calls."""
    logging.basicConfig(level=level.upper() if isinstance(level, str) else level,
                        format=LOG_FORMAT.format(process=f"[{process}]" if process else ""))
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        logging.getLogger("httpx").setLevel(logging.WARNING)
