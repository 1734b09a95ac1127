"""SIGTERM handled like Ctrl-C by the long-running in-process commands (``cotrack run``, ``sweep``).

A batch system, ``timeout`` or a supervisor stops a job with SIGTERM; by
default Python then dies at once, mid-write. While :func:`sigterm_as_interrupt`
is active SIGTERM raises ``KeyboardInterrupt`` instead, so the command's
clean-up runs as for Ctrl-C: a mission's trace is flushed to its last whole
row, a sweep cancels its workers and keeps ``runs.jsonl``, and the command
exits 130 saying it was interrupted.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["sigterm_as_interrupt"]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises ``KeyboardInterrupt`` (off the main thread: no change)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
