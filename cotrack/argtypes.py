"""``argparse`` value types shared by the ``cotrack`` commands and the services (no heavy imports)."""

from __future__ import annotations

import argparse
import math

__all__ = ["positive_float", "non_negative_float", "positive_int", "path_arg"]


def positive_float(text: str) -> float:
    """A finite number above 0 (durations, speedups, intervals), or argparse's one-line error."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number (got {text})") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a positive finite number (got {text})")
    return v


def non_negative_float(text: str) -> float:
    """A finite number of at least 0 (a wait where 0 means none), or argparse's one-line error.

    ``inf`` and ``nan`` are refused: a wait of either never ends (``--drain inf``
    kept a gcs from ever leaving after the mission; QA).
    """
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number (got {text})") from None
    if not (v >= 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a finite number of at least 0 (got {text})")
    return v


def positive_int(text: str) -> int:
    """A whole number of at least 1 (counts), or argparse's one-line error."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number (got {text})") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1 (got {text})")
    return v


def path_arg(text: str) -> str:
    """A file or folder path that names something: the empty string is refused.

    ``--out ""`` (typically an unset shell variable, ``--out "$OUT"``) would
    otherwise stand for the working directory or the default folder and
    write over what is there.
    """
    if text == "":
        raise argparse.ArgumentTypeError("an empty path names no file or folder")
    return text
