"""Logging of every lbdsil process: one stderr handler, lines named by command and pid."""

from __future__ import annotations

import logging
import os

LOG_LEVEL_ENV = "LBDSIL_LOG"
"""debug, info, warning (the default) or error: the log level of every lbdsil process (a launcher's
children inherit it); debug keeps the tracebacks of what the processes count and drop."""


def configure_logging(command: str) -> None:
    """One stderr handler per process, its lines named by command and pid."""
    level = os.environ.get(LOG_LEVEL_ENV, "warning").upper()
    if level not in ("DEBUG", "INFO", "WARNING", "ERROR"):
        raise SystemExit(f"lbdsil: {LOG_LEVEL_ENV}={os.environ[LOG_LEVEL_ENV]!r}: use debug, info, warning or error")
    logging.basicConfig(level="WARNING", format=f"%(asctime)s lbdsil {command}[%(process)d] %(name)s %(levelname)s: %(message)s")
    for package in ("world_model", "planning", "wire", "policy_runtime", "evaluation", "sil", "training", "lbdsil"):
        logging.getLogger(package).setLevel(level)  # ours only: numba's and the others' debug stays quiet
