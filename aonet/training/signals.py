"""SIGTERM / SIGUSR1 as flags that the training loop checks after every step, instead of dying mid-step."""

from __future__ import annotations

import signal
import threading
from typing import Any

from aonet.errors import EXIT_REQUEUE, EXIT_SIGTERM


class StopSignals:
    """Turns SIGTERM and SIGUSR1 into flags the training loop checks after every step (instead of dying there).

    `install` replaces the handlers only in the main thread (Python allows no other) and `restore` puts the
    previous ones back. DataLoader workers forked meanwhile inherit the flag-setting handler, so a signal sent
    to the whole process group (`timeout`, SLURM) does not kill them mid-batch.
    """

    NAMES = ("SIGTERM", "SIGUSR1")
    EXIT_CODES = {"SIGTERM": EXIT_SIGTERM, "SIGUSR1": EXIT_REQUEUE}
    """Exit code of a run stopped by each signal: 143 (terminated) and 75 (requeue, EX_TEMPFAIL)."""

    def __init__(self) -> None:
        self.received: dict[str, bool] = dict.fromkeys(self.NAMES, False)
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.received[signal.Signals(signum).name] = True

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for name in self.NAMES:
            sig = getattr(signal, name, None)  # no SIGUSR1 on Windows
            if sig is not None:
                self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._previous.clear()

    def flags(self) -> list[float]:
        """[SIGTERM received, SIGUSR1 received] as 0.0 / 1.0."""
        return [float(self.received[name]) for name in self.NAMES]
