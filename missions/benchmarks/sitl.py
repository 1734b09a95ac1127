"""SITL benchmark (``cotrack bench sitl --json``): the highest speedup the multi-process SITL keeps up with.

Runs the scenario (default urban-5x9: sim_bridge, gcs and 5 agent processes)
once per speedup in real time with :func:`missions.sitl.benchmark` and
reports ``max_speedup`` (the highest speedup at and below which every tried
speedup kept up: the simulator met its frame schedule, every service's tick
trailed it by at most one frame, no datagram was lost, no control period
was missed and the attitude commands reached their vehicles within one
camera frame; a pass above a failure is listed in
``passed_above_first_failure``, not counted), at that speedup
``missed_periods`` and ``command_latency_ms`` (median and p95, simulated
time) and ``process_peak_mb`` (peak resident memory of each process), and
``cores``, with ``first_failing`` (the next speedup tried and its figures)
and the per-speedup runs beside.  Each run also gives ``cpu_cores_busy``:
the processes' CPU per simulated second between their first tick past 0
and their last (start-up and end-of-run outputs excluded) times the
achieved speedup, i.e. how many of the machine's cores the SITL kept busy;
where it nears ``cores`` the services queue for the CPU and trail the
simulator.
"""

from __future__ import annotations

from typing import Any

from missions.sitl import BENCH_SPEEDUPS, benchmark

__all__ = ["run"]


def run(scenario: str | None = None, duration: float = 30.0,
        speedups: tuple[float, ...] = BENCH_SPEEDUPS, plan_inline: bool = False) -> dict[str, Any]:
    result = benchmark(scenario or "urban-5x9", speedups=speedups, duration=duration, plan_inline=plan_inline)
    result["planning"] = "inline" if plan_inline else "thread"
    best = result["max_speedup_keeping_up"]
    at_best = next((r for r in result["runs"] if r["speedup"] == best), None)
    result["max_speedup"] = best
    result["process_peak_mb"] = ({k: v["peak_rss_mb"] for k, v in at_best["processes"].items()}
                                 if at_best else None)
    result["missed_periods"] = at_best["missed_periods"] if at_best else None
    result["command_latency_ms"] = ({k: at_best["command_latency_ms"][k] for k in ("median", "p95")}
                                    if at_best else None)
    # where it stops keeping up, and by how much (at max_speedup both figures are 0 / within a frame)
    fail = next((r for r in result["runs"] if not r["keeps_up"] and (best is None or r["speedup"] > best)), None)
    result["first_failing"] = ({"speedup": fail["speedup"], "missed_periods": fail["missed_periods"],
                                "command_latency_ms": {k: fail["command_latency_ms"][k] for k in ("median", "p95")},
                                "tick_lag_p95_s": fail["tick_lag_p95_s"], "cpu_cores_busy": fail["cpu_cores_busy"]}
                               if fail else None)
    return result
