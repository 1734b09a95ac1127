"""Benchmark of the world model's hot paths: line of sight and routing.

``los_us``: one vectorised :func:`cotrack.world.line_of_sight` call from
``(100, 5, 1, 3)`` UAV positions (100 plan candidates for each of 5 UAVs) to
``(1, 1, 9, 3)`` ground targets, i.e. 4500 segments against the city's 25
buildings, what the planner's visibility term (thesis eq 47, alpha) costs.
``los_pairs_per_s`` is the same figure as a throughput.  ``los_planner_us``
is the planner-sized call ``(500, m, 1, 3)`` against ``(1, 1, 9, 3)``
(500 candidates of one UAV at the end of each of the scenario's ``m``
horizon periods, 9 targets: 13 500 segments for ``m = 3``).
``routing_us``: one :func:`cotrack.channel.best_paths` call on 10 nodes
(the ground station and 9 UAVs, thesis eqs 31-33).

Geometry is the scenario's: its city (seeded), road targets placed and moved
for a while, UAVs at the scenario's altitudes near the targets, candidates
within the distance a UAV flies in one planning horizon.  Every figure is a
median over ``repeats`` calls on fresh inputs, timed with
``time.perf_counter``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence

import numpy as np

from cotrack.channel import best_paths
from cotrack.config import Scenario, TargetConfig, load_scenario
from cotrack.world import City, RoadTargets, build_city, line_of_sight

__all__ = ["run"]

_DEFAULT_SCENARIO = "urban-5x9"


def _cores() -> int:
    return os.cpu_count() or 1


def _median_us(fn: Callable[..., object], inputs: Sequence[tuple]) -> float:
    fn(*inputs[0])  # warm-up: imports, scratch buffers
    times = np.empty(len(inputs))
    for i, args in enumerate(inputs):
        t0 = time.perf_counter()
        fn(*args)
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def _uav_altitudes(s: Scenario, city: City, n: int) -> np.ndarray:
    """Altitudes of ``n`` UAVs: the scenario's list, or 'auto' stacked above the tallest roof."""
    if isinstance(s.uavs.altitude_m, list) and len(s.uavs.altitude_m) >= n:
        return np.asarray(s.uavs.altitude_m[:n], dtype=float)
    base = city.max_height + s.uavs.altitude_clearance_m
    return base + s.uavs.altitude_step_m * np.arange(n)


def _targets(s: Scenario, city: City, n_tgt: int, rng: np.random.Generator) -> np.ndarray:
    """``(n_tgt, 2)`` road targets placed by the scenario's rules and moved off the intersections."""
    tcfg = TargetConfig(count=n_tgt, motion="roads", speed_mps=s.targets.speed_mps, start="random")
    targets = RoadTargets.from_config(city, tcfg, rng)
    targets.step(float(rng.uniform(0.0, 60.0)), rng)
    return targets.pos


def _around(center: np.ndarray, radius: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniform points in discs of ``radius`` around ``center`` (broadcast), ``(..., 2)``."""
    shape = np.broadcast_shapes(center.shape[:-1], np.shape(radius))
    ang = rng.uniform(0.0, 2.0 * np.pi, shape)
    rad = radius * np.sqrt(rng.random(shape))
    return center + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def _los_inputs(s: Scenario, city: City, n_cand: int, n_uav: int, n_tgt: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(n_cand, n_uav, 1, 3)`` candidate positions of ``n_uav`` UAVs, ``(1, 1, n_tgt, 3)`` targets.

    Each UAV starts within ``start_spread_m`` of a target (the scenario's
    rule); its candidates lie within the distance flown in one planning
    horizon, at its altitude.
    """
    tgt = _targets(s, city, n_tgt, rng)
    reach = s.uavs.speed_mps * s.planner.period_s * s.planner.horizon
    base = _around(tgt[rng.integers(n_tgt, size=n_uav)], np.full(n_uav, s.uavs.start_spread_m), rng)
    ne = _around(base[None], np.full((n_cand, n_uav), reach), rng)
    alt = np.broadcast_to(_uav_altitudes(s, city, n_uav), (n_cand, n_uav))
    uav = np.concatenate([ne, -alt[..., None]], axis=-1)
    return uav.reshape(n_cand, n_uav, 1, 3), np.column_stack([tgt, np.zeros(n_tgt)]).reshape(1, 1, n_tgt, 3)


def _planner_inputs(s: Scenario, city: City, n_cand: int, n_tgt: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(n_cand, m, 1, 3)``: one UAV's candidates at the end of each of ``m`` periods; targets."""
    m = s.planner.horizon
    tgt = _targets(s, city, n_tgt, rng)
    base = _around(tgt[rng.integers(n_tgt)], np.asarray(s.uavs.start_spread_m), rng)
    step = s.uavs.speed_mps * s.planner.period_s
    ne = _around(base, np.broadcast_to(step * np.arange(1, m + 1), (n_cand, m)), rng)
    alt = _uav_altitudes(s, city, 1)[0]
    uav = np.concatenate([ne, np.full((n_cand, m, 1), -alt)], axis=-1)
    return uav.reshape(n_cand, m, 1, 3), np.column_stack([tgt, np.zeros(n_tgt)]).reshape(1, 1, n_tgt, 3)


def _route_inputs(s: Scenario, city: City, n_nodes: int, rng: np.random.Generator) -> np.ndarray:
    """``(n_nodes, 3)``: node 0 the ground station, the UAVs in the keep-in box at their altitudes."""
    n0, n1, e0, e1 = s.keep_in_box()
    p = np.empty((n_nodes, 3))
    p[1:, 0] = rng.uniform(n0, n1, n_nodes - 1)
    p[1:, 1] = rng.uniform(e0, e1, n_nodes - 1)
    p[1:, 2] = -_uav_altitudes(s, city, n_nodes - 1)
    gn, ge = s.ground_station.position_m
    p[0] = [gn, ge, -s.ground_station.altitude_m]
    return p


def run(scenario: str | None = None, repeats: int = 200, seed: int = 0) -> dict:
    """Time line of sight and routing on a scenario's city.

    Parameters
    ----------
    scenario : str, optional
        Preset name or TOML path; ``urban-5x9`` (5 UAVs, 9 targets) when
        None.  Its map, UAV, planner, ground-station and channel settings
        shape the inputs.
    repeats : int
        Timed calls per figure (the median is reported).
    seed : int
        Seed of the city and of the random inputs.

    Returns
    -------
    dict
        ``los_us``, ``los_pairs_per_s``, ``los_shape``, ``los_planner_us``,
        ``los_planner_shape``, ``los_visible_fraction``, ``routing_us``,
        ``routing_nodes``, ``buildings``, ``repeats``, ``scenario``,
        ``cores``.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1 (got {repeats})")
    s = load_scenario(scenario if scenario is not None else _DEFAULT_SCENARIO)
    ss = np.random.SeedSequence(seed)
    city_rng, los_rng, plan_rng, route_rng = (np.random.default_rng(c) for c in ss.spawn(4))
    city = build_city(s.map, city_rng)

    # A pool of distinct input sets, cycled: fresh geometry without holding
    # `repeats` copies of the larger arrays.
    pool = min(repeats, 20)
    los_in = [_los_inputs(s, city, 100, 5, 9, los_rng) for _ in range(pool)]
    plan_in = [_planner_inputs(s, city, 500, 9, plan_rng) for _ in range(pool)]
    los_calls = [los_in[i % pool] for i in range(repeats)]
    plan_calls = [plan_in[i % pool] for i in range(repeats)]
    route_calls = [(_route_inputs(s, city, 10, route_rng),) for _ in range(repeats)]

    def los(u: np.ndarray, t: np.ndarray) -> np.ndarray:
        return line_of_sight(city, u, t)

    los_us = _median_us(los, los_calls)
    planner_us = _median_us(los, plan_calls)
    routing_us = _median_us(lambda p: best_paths(p, s.channel, gs_index=0), route_calls)
    n_pairs = 100 * 5 * 9
    visible = float(np.mean([los(u, t).mean() for u, t in los_in]))
    return {
        "los_us": los_us,
        "los_pairs_per_s": n_pairs / (los_us * 1e-6),
        "los_shape": [[100, 5, 1, 3], [1, 1, 9, 3]],
        "los_planner_us": planner_us,
        "los_planner_shape": [[500, s.planner.horizon, 1, 3], [1, 1, 9, 3]],
        "los_visible_fraction": visible,
        "routing_us": routing_us,
        "routing_nodes": 10,
        "buildings": int(len(city.buildings)),
        "repeats": repeats,
        "scenario": s.name,
        "cores": _cores(),
    }
