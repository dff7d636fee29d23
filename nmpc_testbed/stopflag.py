"""A flag SIGTERM and SIGINT set: how every process of the tool learns to end cleanly.

Its loops poll it (none blocks for long), so a process finishes what it must on the way
out (the plant stops the robot, logs are written) instead of dying mid-write.
"""

from __future__ import annotations

import signal
from typing import Any


class StopFlag:
    """Installs the handlers; truthy once asked to stop (``signal`` says by which)."""

    def __init__(self, signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)) -> None:
        self.requested = False
        self.signal: int | None = None
        for sig in signals:
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, _frame: Any) -> None:
        self.requested = True
        self.signal = signum

    def __call__(self) -> bool:
        return self.requested
