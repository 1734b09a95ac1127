"""Benchmark of a whole in-process mission (``cotrack bench mission --json``).

Runs the scenario (default urban-5x9: 5 UAVs, 9 targets, lossy relays) in one
process over the in-memory bus and reports how fast simulated time passes:
``realtime_factor`` (simulated seconds per wall second, one core),
``cpu_realtime_factor`` (per CPU second of this process: what the code
costs, whatever else the machine is running), ``component_s`` (wall seconds
inside the simulator, the agents' estimation and planning, and the gcs'
radio and station), ``peak_mb`` (the process's peak resident memory),
``cores`` and ``load_avg`` (the machine's 1-minute load when the run ended:
wall figures are only comparable at similar loads).  With ``runs > 1`` the
mission is repeated and the fastest run reported (the least disturbed by
other processes).  The target is at least 50 times real time on one core.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from typing import Any

from cotrack.config import load_scenario

__all__ = ["run"]


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (ru_maxrss is KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024


def run(scenario: str | None = None, duration: float | None = None, seed: int | None = None,
        runs: int = 1) -> dict[str, Any]:
    """Run one mission (the fastest of ``runs``) and return its speed figures."""
    from missions.runner import run_mission

    over: dict[str, Any] = {}
    if duration is not None:
        over["mission.duration_s"] = duration
    if seed is not None:
        over["mission.seed"] = seed
    s = load_scenario(scenario or "urban-5x9", over)
    best: tuple[float, float, dict[str, Any]] | None = None
    for _ in range(max(1, int(runs))):
        t0 = time.perf_counter()
        cpu0 = time.process_time()
        summary = run_mission(s, None)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - cpu0
        if best is None or wall < best[0]:
            best = (wall, cpu, summary)
    wall, cpu, summary = best
    return {
        "scenario": s.name,
        "uavs": s.uavs.count,
        "targets": s.targets.count,
        "sim_s": s.mission.duration_s,
        "runs": max(1, int(runs)),
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "realtime_factor": round(s.mission.duration_s / wall, 2),
        "cpu_realtime_factor": round(s.mission.duration_s / cpu, 2) if cpu > 0 else None,
        "component_s": summary["component_s"],
        "planner_ms": summary["planner_ms"],
        "success": summary["success"],
        "peak_mb": round(peak_rss_mb(), 1),
        "cores": os.cpu_count() or 1,
        "load_avg": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
