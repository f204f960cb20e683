"""Graceful stops for training loops: SIGINT / SIGTERM ask for a checkpoint, a second SIGINT aborts."""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any


class StopRequest:
    """Catches SIGINT / SIGTERM while installed; truthy once one arrived.

    The first signal only sets the flag (the loop checkpoints and stops at a safe point); a second SIGINT
    raises KeyboardInterrupt at once. Installed only in the main thread (Python delivers signals there),
    so a loop run from a worker thread keeps the default handlers.
    """

    def __init__(self, message: str | None = None) -> None:
        #: Printed to stderr when the first signal arrives.
        self.message = message
        self.signal = 0
        self._previous: dict[int, Any] = {}

    def install(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signum
        if self.message:
            print(self.message, file=sys.stderr, flush=True)

    def __enter__(self) -> StopRequest:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()

    def __bool__(self) -> bool:
        return self.signal != 0


__all__ = ["StopRequest"]
