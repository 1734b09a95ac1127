"""Wording shared by the commands' messages, reports and figure titles, and their progress bars."""

from __future__ import annotations

from typing import Any

__all__ = ["PRIORS_ONLY", "plural", "simulated_time_bar"]

#: The summary line of a run whose ground station fused no bearing: its scores are the priors' (QA: an
#: "RMSE 0.0 m" of a never-seen target whose prior sat on the truth read as perfect tracking).
PRIORS_ONLY = "  no bearing reached the ground station's filter: its estimates are the targets' priors"


def plural(n: int, noun: str, plural_noun: str | None = None) -> str:
    """``n`` and ``noun`` in the number ``n`` needs: ``1 run``, ``0 runs``, ``2 runs``.

    Parameters
    ----------
    n : int
        The count.
    noun : str
        The singular.
    plural_noun : str, optional
        The plural where it is not ``noun + "s"``.
    """
    return f"{n} {noun if n == 1 else (plural_noun if plural_noun is not None else noun + 's')}"


def simulated_time_bar(label: str, total_s: float, done_format: str = "{task.completed:.0f}/{task.total:.0f} s") -> Any:
    """A started rich progress bar over ``total_s`` simulated seconds (on stderr, gone when stopped).

    Returns ``(bar, task)``: ``bar.update(task, completed=t)`` as the mission goes, ``bar.stop()`` at its end.
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn(label), BarColumn(), TextColumn(done_format), TimeRemainingColumn(), transient=True)
    bar.start()
    return bar, bar.add_task("mission", total=total_s)
