"""Benchmark of the channel's routing (thesis eqs 31-33).

``routing_us``: one :func:`cotrack.channel.best_paths` call on 10 nodes (the
ground station and 9 UAVs), what the radio does every time step.
``beta_batch_us``: one :func:`cotrack.channel.path_probability_batch` call on
``(500, 3, 6, 3)`` positions (500 plan candidates, a 3-period horizon, 5 UAVs
and the ground station), what a planner does every control period.
Both are medians over ``repeats`` calls on fresh random node sets drawn in
the scenario's keep-in box at the UAVs' altitude band.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from cotrack.channel import best_paths, path_probability_batch
from cotrack.config import Scenario, load_scenario

__all__ = ["run"]


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _random_positions(scenario: Scenario, shape: tuple[int, ...], n: int,
                      rng: np.random.Generator) -> np.ndarray:
    """``shape + (n, 3)`` positions: node 0 the ground station, the others in the keep-in box."""
    n0, n1, e0, e1 = scenario.keep_in_box()
    p = np.empty(shape + (n, 3))
    p[..., 0] = rng.uniform(n0, n1, shape + (n,))
    p[..., 1] = rng.uniform(e0, e1, shape + (n,))
    top = scenario.map.building_height_m[1] + scenario.uavs.altitude_clearance_m
    p[..., 2] = -rng.uniform(top, top + scenario.uavs.altitude_step_m * n, shape + (n,))
    gn, ge = scenario.ground_station.position_m
    p[..., 0, :] = [gn, ge, -scenario.ground_station.altitude_m]
    return p


def _median_us(fn: Callable[[np.ndarray], object], inputs: list[np.ndarray]) -> float:
    fn(inputs[0])  # warm-up: imports, caches
    times = np.empty(len(inputs))
    for i, x in enumerate(inputs):
        t0 = time.perf_counter()
        fn(x)
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def run(scenario: str | None = None, repeats: int = 200, seed: int = 0) -> dict:
    """Time the per-step routing and the planner's batched beta.

    Parameters
    ----------
    scenario : str, optional
        Preset name or TOML path whose channel constants and geometry are
        used; the default scenario when None.
    repeats : int
        Timed calls per figure (median reported).
    seed : int
        Seed of the random node sets.

    Returns
    -------
    dict
        ``routing_us``, ``beta_batch_us`` (medians, microseconds),
        ``routing_nodes``, ``beta_batch_shape``, ``repeats``, ``lossless``,
        ``scenario``, ``cores``.
    """
    s = load_scenario(scenario) if scenario is not None else Scenario()
    cfg = s.channel
    rng = np.random.default_rng(seed)
    n_route = 10
    batch_shape = (500, 3)
    n_batch = 6
    route_inputs = [_random_positions(s, (), n_route, rng) for _ in range(repeats)]
    # fewer distinct batches than repeats keeps memory small; the work per call is the same
    batch_inputs = [_random_positions(s, batch_shape, n_batch, rng) for _ in range(min(repeats, 20))]
    batch_inputs = [batch_inputs[i % len(batch_inputs)] for i in range(repeats)]
    return {
        "routing_us": _median_us(lambda p: best_paths(p, cfg, gs_index=0), route_inputs),
        "beta_batch_us": _median_us(lambda p: path_probability_batch(p, cfg, gs_index=0), batch_inputs),
        "routing_nodes": n_route,
        "beta_batch_shape": [*batch_shape, n_batch, 3],
        "repeats": repeats,
        "lossless": cfg.lossless,
        "scenario": s.name,
        "cores": _cores(),
    }
