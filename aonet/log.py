"""Logging for the command line: `aonet.*` records go to stderr through tqdm, so they never break a progress bar."""

from __future__ import annotations

import logging
import sys


class _TqdmHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm

        tqdm.write(self.format(record), file=sys.stderr)


def setup_logging(level: int = logging.INFO) -> None:
    """Route the `aonet` logger through tqdm at `level` (idempotent)."""
    root = logging.getLogger("aonet")
    if not any(isinstance(h, _TqdmHandler) for h in root.handlers):
        handler = _TqdmHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(handler)
    root.setLevel(level)
