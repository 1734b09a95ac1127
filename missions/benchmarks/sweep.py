"""Benchmark of a Monte Carlo sweep end to end (thesis Figure 16's Scenario I by default).

Runs :func:`missions.sweep.run_sweep` into a fresh directory on a local
process pool and reports its throughput. The full Scenario I sweep is 8
cases x 70 environments = 560 missions of 180 s simulated; the target is
under 15 minutes on a 2-core machine. A subset (fewer ``runs``, some
``cases`` or a shorter ``duration``) is timed the same way and projected
to the full sweep at the measured throughput (``projected_full_s``), which
is exact for the full-length missions up to worker start-up.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from missions.executors import available_cores
from missions.sweep import RUNS_FILE, SWEEPS, SweepError, run_sweep, sweep_names

__all__ = ["run", "TARGET_S"]

#: The performance target for the full Scenario I sweep (560 missions) on 2 cores [s].
TARGET_S = 15 * 60.0


def run(scenario: str | None = None, runs: int = 70, workers: int | None = None,
        duration: float | None = None, cases: Sequence[str] | None = None,
        figures: str | None = None) -> dict[str, Any]:
    """Time a sweep (default: the full Scenario I sweep) and report runs per minute per worker.

    Parameters
    ----------
    scenario : str, optional
        Sweep name (``scenario-1`` default, or ``scenario-2``).
    runs : int
        Environments per case.
    workers : int, optional
        Local worker processes (default: the core count).
    duration : float, optional
        Mission length in simulated seconds (default: the preset's, 180 s).
    cases : sequence of str, optional
        A subset of the sweep's case ids.
    figures : str, optional
        Keep the sweep's outputs (table, figures, report) in this directory,
        which must hold no sweep's ``runs.jsonl`` (the benchmark times a whole
        sweep, never a resumed one); by default (also for an empty string)
        they go to a temporary directory that is removed.

    Returns
    -------
    dict
        ``sweep``, ``cases``, ``runs_per_case``, ``missions``, ``duration_s``,
        ``workers``, ``cores``, ``wall_s``, ``runs_per_min_per_worker``,
        ``mission_wall_s_median`` (one mission in a worker),
        ``full_sweep_missions``, ``projected_full_s`` (the full sweep of
        this name at 70 runs and full length at the measured throughput,
        only when ``duration`` is the preset's), ``target_s`` and
        ``meets_target`` (Scenario I), ``errors``.

    Raises
    ------
    SweepError
        ``scenario`` names no sweep, ``figures`` holds a sweep's runs, or a
        value :func:`~missions.sweep.run_sweep` refuses (``cotrack bench``: one line, exit 2).
    """
    name = scenario or "scenario-1"
    if name not in SWEEPS:  # a preset (urban-2x3) is a natural guess for --scenario: say what it takes
        raise SweepError(f"--scenario: unknown sweep {name!r} (the sweep benchmark runs a sweep: "
                         f"{', '.join(sweep_names())})")
    if figures is not None and (Path(figures) / RUNS_FILE).exists():
        raise SweepError(f"--figures {figures} already holds a sweep's runs ({Path(figures) / RUNS_FILE}): "
                         f"the benchmark times a fresh sweep; choose an empty or new folder")
    tmp = None
    if not figures:
        tmp = tempfile.mkdtemp(prefix="cotrack-bench-sweep-")
        out = Path(tmp) / "sweep"
    else:
        out = Path(figures)
    try:
        table = run_sweep(name, runs=runs, workers=workers, out=out, duration=duration, cases=cases,
                          figures=bool(figures))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    full = len(SWEEPS[name].cases) * 70
    per_s = table["missions_run"] / table["wall_s"] if table["wall_s"] > 0 else None
    projected = round(full / per_s, 1) if per_s and duration is None else None
    result = {
        "sweep": name,
        "cases": [c["case"] for c in table["cases"]],
        "runs_per_case": runs,
        "missions": table["missions_run"],
        "duration_s": table["duration_s"],
        "workers": table["workers"],
        "cores": available_cores(),
        "wall_s": table["wall_s"],
        "runs_per_min_per_worker": table["runs_per_min_per_worker"],
        "mission_wall_s_median": table["mission_wall_s_median"],
        "full_sweep_missions": full,
        "projected_full_s": projected,
        "errors": table["errors"],
    }
    if name == "scenario-1":
        result["target_s"] = TARGET_S
        result["meets_target"] = None if projected is None else bool(projected <= TARGET_S)
    return result
