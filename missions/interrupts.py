"""SIGTERM handled like Ctrl-C by the long-running in-process commands (``cotrack run``, ``sweep``).

A batch system, ``timeout`` or a supervisor stops a job with SIGTERM; by
default Python then dies at once, mid-write. While :func:`sigterm_as_interrupt`
is active SIGTERM raises ``KeyboardInterrupt`` instead, so the command's
clean-up runs as for Ctrl-C: a mission's trace is flushed to its last whole
row, a sweep cancels its workers and keeps ``runs.jsonl``, and the command
exits with the shell's code for the signal (:func:`exit_code`: 143 for
SIGTERM, 130 for Ctrl-C), saying what stopped it (:func:`stopped_by`).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["exit_code", "signal_number", "sigterm_as_interrupt", "stopped_by"]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises ``KeyboardInterrupt`` (off the main thread: no change)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(signum)  # the signal number rides along, for the exit code

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def signal_number(exc: KeyboardInterrupt) -> int:
    """The signal behind ``exc``: the number :func:`sigterm_as_interrupt` gave it, else SIGINT (Ctrl-C)."""
    return exc.args[0] if exc.args and isinstance(exc.args[0], int) else int(signal.SIGINT)


def exit_code(exc: KeyboardInterrupt) -> int:
    """``128 + signal number``, as a shell reports a process the signal stopped (130 Ctrl-C, 143 SIGTERM)."""
    return 128 + signal_number(exc)


def stopped_by(exc: KeyboardInterrupt) -> str:
    """``"interrupted"`` for Ctrl-C, ``"stopped by SIGTERM"`` for a SIGTERM."""
    n = signal_number(exc)
    return "interrupted" if n == signal.SIGINT else f"stopped by {signal.Signals(n).name}"
