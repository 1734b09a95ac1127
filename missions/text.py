"""Wording shared by the commands' messages, reports and figure titles."""

from __future__ import annotations

__all__ = ["plural"]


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
