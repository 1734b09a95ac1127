"""Planner benchmark: wall time of one receding-horizon plan (thesis ch. 4) on synthetic urban states.

``run("urban-5x9")`` times :meth:`uav_agent.planner.Planner.plan` for one UAV
on random urban-5x9 situations (5 UAVs spread over the city, 9 targets on
roads with random covariances, the other UAVs' plans as forecasts, the
team allocation) through the code path the agent uses: line of sight
against the buildings and beta over the relay network on, nothing cached
between plans (each situation is new).  It reports the median and 95th
percentile per plan, the peak memory of one plan, and how the time grows
with the number of UAVs, targets and the horizon.  ``gimbal_comparison``
measures what the greedy gimbal choice costs against the exhaustive
search.

The situation generation (city, targets, peers' forecasts, allocation) is
outside the timed region; the peers' forecast time is reported apart
(``forecast_ms``), since the agent computes it once per period as well.
"""

from __future__ import annotations

import math
import os
import resource
import time
import tracemalloc
from dataclasses import dataclass

import numpy as np

from cotrack.config import Scenario, load_scenario
from cotrack.world import City, build_city
from uav_agent.allocation import Assignment, assign_team
from uav_agent.peers import PeerForecast, PeerPlan, PeerTable
from uav_agent.planner import OwnState, Planner, TargetBelief

__all__ = ["Situation", "make_situation", "run", "gimbal_comparison"]


@dataclass
class Situation:
    """One planning situation for UAV 1."""

    t: float
    own: OwnState
    peers: list[PeerForecast]
    belief: TargetBelief
    assignment: Assignment
    forecast_s: float


def _road_targets(city: City, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` targets at random points on road centre lines, moving along them at 2-5 m/s."""
    size, s = city.size_m, city.road_spacing_m
    lines = np.arange(city.n_lines) * s
    along_n = rng.random(n) < 0.5              # on a north-south road (constant east)
    line = rng.choice(lines, size=n)
    pos_along = rng.uniform(0.0, size, size=n)
    pos = np.where(along_n[:, None], np.column_stack([pos_along, line]), np.column_stack([line, pos_along]))
    speed = rng.uniform(2.0, 5.0, size=n) * rng.choice([-1.0, 1.0], size=n)
    vel = np.where(along_n[:, None], np.column_stack([speed, np.zeros(n)]), np.column_stack([np.zeros(n), speed]))
    return pos, vel


def _random_cov(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random target covariances: position std 3-150 m (log-uniform), correlated, velocity std 0.5-5 m/s."""
    P = np.zeros((n, 4, 4))
    for i in range(n):
        s1, s2 = np.exp(rng.uniform(np.log(3.0), np.log(150.0), size=2))
        th = rng.uniform(0, np.pi)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        Pp = R @ np.diag([s1 ** 2, s2 ** 2]) @ R.T
        sv = rng.uniform(0.5, 5.0)
        P[i][np.ix_([0, 2], [0, 2])] = Pp
        P[i][np.ix_([1, 3], [1, 3])] = np.eye(2) * sv ** 2
        c = 0.3 * np.sqrt(np.diag(Pp)) * sv           # some position-velocity correlation
        P[i, 0, 1] = P[i, 1, 0] = c[0]
        P[i, 2, 3] = P[i, 3, 2] = c[1]
    return P


def make_situation(sc: Scenario, city: City, rng: np.random.Generator, t: float = 100.0,
                   samples: int = 2, target_spread_m: float | None = None) -> Situation:
    """A random situation of ``sc.uavs.count`` UAVs and ``sc.targets.count`` targets over ``city``.

    Targets lie on roads anywhere in the city, or with ``target_spread_m``
    uniformly within that distance of UAV 1 (a dense case for the gimbal
    comparison), moving at 2-5 m/s.
    """
    U, T = sc.uavs.count, sc.targets.count
    period, m = sc.planner.period_s, sc.planner.horizon
    lim, V = sc.uavs.roll_limit_rad, sc.uavs.speed_mps
    alt = city.max_height + sc.uavs.altitude_clearance_m + sc.uavs.altitude_step_m * np.arange(U)
    une = rng.uniform(0.0, city.size_m, size=(U, 2))
    chi = rng.uniform(-np.pi, np.pi, size=U)
    roll = rng.uniform(-lim, lim, size=U)
    own = OwnState(float(une[0, 0]), float(une[0, 1]), float(chi[0]), float(roll[0]), float(alt[0]))
    pos, vel = _road_targets(city, T, rng)
    if target_spread_m is not None:
        rad = target_spread_m * np.sqrt(rng.random(T))
        ang = rng.uniform(-np.pi, np.pi, size=(2, T))
        pos = une[0] + np.column_stack([rad * np.cos(ang[0]), rad * np.sin(ang[0])])
        vel = rng.uniform(2.0, 5.0, size=T)[:, None] * np.column_stack([np.cos(ang[1]), np.sin(ang[1])])
    x = np.column_stack([pos[:, 0], vel[:, 0], pos[:, 1], vel[:, 1]])
    x[:, [0, 2]] += rng.normal(0.0, 5.0, size=(T, 2))       # estimates are off the truth a little
    P = _random_cov(rng, T)
    ids = np.arange(T, dtype=np.int64)
    belief = TargetBelief(ids, x, P)
    assignment = assign_team(np.arange(1, U + 1), une, ids, x, P, sc.planner)
    table = PeerTable(1, range(1, U + 1), sc.planner.plan_timeout_periods * period, roll_limit=lim)
    for j in range(1, U):
        levels = np.linspace(-lim, lim, sc.planner.roll_levels)
        plan = PeerPlan(uav_id=j + 1, t_start=t - rng.uniform(0.0, period), period_s=period,
                        n=float(une[j, 0]), e=float(une[j, 1]), chi=float(chi[j]), roll=float(roll[j]),
                        alt=float(alt[j]), roll_cmds=rng.choice(levels, size=m),
                        gimbal_targets=rng.integers(-1, T, size=m) if T else np.full(m, -1),
                        cluster=int(assignment.uav_cluster[j]), w2=float(assignment.uav_w2[j]))
        table.update(plan, t)
    t0 = time.perf_counter()
    peers = table.forecast(t, m, period, V, sc.uavs.roll_gain, lim, samples=samples)
    return Situation(t, own, peers, belief, assignment, time.perf_counter() - t0)


def _scenario(name: str, uavs: int | None = None, targets: int | None = None,
              horizon: int | None = None) -> Scenario:
    sc = load_scenario(name)
    over = {"planner.comm_aware": True, "channel.lossless": False}
    if uavs is not None:
        over["uavs.count"] = uavs
    if targets is not None:
        over["targets.count"] = targets
    if horizon is not None:
        over["planner.horizon"] = horizon
    return sc.replace(**over)


def _time_plans(sc: Scenario, repeats: int, seed: int) -> dict:
    """Median and p95 wall time of ``repeats`` plans, each on a new situation."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    city = build_city(sc.map, np.random.default_rng(np.random.SeedSequence([seed, 1])))
    planner = Planner(sc, city, own_id=1)
    warm = make_situation(sc, city, rng)
    planner.plan(warm.t, warm.own, warm.peers, warm.belief, warm.assignment)  # imports, first-call costs
    times, cpu, fc, fallbacks = [], [], [], 0
    for _ in range(repeats):
        s = make_situation(sc, city, rng)
        c0, t0 = time.process_time(), time.perf_counter()
        plan = planner.plan(s.t, s.own, s.peers, s.belief, s.assignment)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        fc.append(s.forecast_s)
        fallbacks += plan.gimbal_search == "fallback"
    ms = 1e3 * np.asarray(times)
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "cpu_median_ms": float(1e3 * np.median(cpu)),
            "forecast_ms": float(1e3 * np.median(fc)), "candidates": int(planner.candidates.shape[0]),
            "failures": planner.failures + fallbacks}


def _peak_mb(sc: Scenario, seed: int) -> float:
    """Peak traced Python/numpy allocation of one plan, MB."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    city = build_city(sc.map, np.random.default_rng(np.random.SeedSequence([seed, 1])))
    planner = Planner(sc, city, own_id=1)
    s = make_situation(sc, city, rng)
    planner.plan(s.t, s.own, s.peers, s.belief, s.assignment)
    tracemalloc.start()
    planner.plan(s.t, s.own, s.peers, s.belief, s.assignment)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2 ** 20


def gimbal_comparison(scenario: str = "urban-5x9", repeats: int = 20, seed: int = 0,
                      targets: int = 9, uavs: int = 5, target_spread_m: float | None = None) -> dict:
    """Greedy against exhaustive gimbal search on the same situations.

    Returns the mean and worst relative loss of the chosen plan's score
    (``(J_exh - J_greedy) / |J_exh|``), how often the chosen roll sequence
    differs, the same loss of J1 for every candidate roll sequence (how
    often the greedy pointing is beaten at all, and by how much), and the
    median times of both.  The exhaustive search needs
    ``C G^m T`` below :data:`uav_agent.planner.EXHAUSTIVE_LIMIT`; situations
    above it are skipped and counted.
    """
    sc = _scenario(scenario, uavs=uavs, targets=targets)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    city = build_city(sc.map, np.random.default_rng(np.random.SeedSequence([seed, 1])))
    greedy = Planner(sc, city, own_id=1)
    exh = Planner(sc, city, own_id=1, gimbal_search="exhaustive")
    loss, j1_loss, differ, tg, te, skipped = [], [], 0, [], [], 0
    cand_loss: list[np.ndarray] = []
    for _ in range(repeats):
        s = make_situation(sc, city, rng, target_spread_m=target_spread_m)
        t0 = time.perf_counter()
        pg = greedy.plan(s.t, s.own, s.peers, s.belief, s.assignment)
        t1 = time.perf_counter()
        pe = exh.plan(s.t, s.own, s.peers, s.belief, s.assignment)
        t2 = time.perf_counter()
        if pe.gimbal_search != "exhaustive":
            skipped += 1
            continue
        tg.append(t1 - t0)
        te.append(t2 - t1)
        loss.append((pe.score - pg.score) / max(abs(pe.score), 1e-12))
        j1_loss.append((pe.j1 - pg.j1) / max(abs(pe.j1), 1e-12))
        differ += int(pe.candidate_index != pg.candidate_index)
        sg = greedy.score_candidates(s.own, s.peers, s.belief, s.assignment)
        se = exh.score_candidates(s.own, s.peers, s.belief, s.assignment)
        cand_loss.append((se.j1 - sg.j1) / np.maximum(np.abs(se.j1), 1e-12))
    n = len(loss)
    return {"situations": n, "skipped": skipped, "targets": targets, "target_spread_m": target_spread_m,
            "mean_rel_score_loss": float(np.mean(loss)) if n else math.nan,
            "max_rel_score_loss": float(np.max(loss)) if n else math.nan,
            "min_rel_score_loss": float(np.min(loss)) if n else math.nan,
            "mean_rel_j1_loss": float(np.mean(j1_loss)) if n else math.nan,
            "roll_choice_differs": differ,
            "candidate_j1_beaten_fraction": float(np.mean(np.concatenate(cand_loss) > 1e-9)) if n else math.nan,
            "candidate_j1_mean_rel_loss": float(np.mean(np.concatenate(cand_loss))) if n else math.nan,
            "candidate_j1_max_rel_loss": float(np.max(np.concatenate(cand_loss))) if n else math.nan,
            "greedy_median_ms": float(1e3 * np.median(tg)) if n else math.nan,
            "exhaustive_median_ms": float(1e3 * np.median(te)) if n else math.nan}


def run(scenario: str | None = "urban-5x9", repeats: int = 50, seed: int = 0, scaling: bool = True,
        compare: bool = True, runs: int | None = None) -> dict:
    """Time the planner (see the module docstring) and return the JSON-ready figures.

    Parameters
    ----------
    scenario : str
        Preset (default ``urban-5x9``); comm_aware and the lossy channel are forced on.
    repeats : int
        Plans timed (each on a new random situation).
    seed : int
    scaling : bool
        Also time 1, 3, 5, 8 UAVs; 3, 9, 15 targets; horizon 2, 3, 4
        (``max(20, repeats // 2)`` plans each, same seed).  Wall medians.
    compare : bool
        Also run :func:`gimbal_comparison`: 3 targets and 2 UAVs, the full
        9 targets and 5 UAVs (targets on roads over the whole city), and a
        dense case of 5 targets within 150 m of the planning UAV.
    runs : int, optional
        Alias of ``repeats`` (the CLI's ``--runs``).
    """
    name = scenario or "urban-5x9"
    if runs is not None:
        repeats = int(runs)
    sc = _scenario(name)
    base = _time_plans(sc, repeats, seed)
    out = {
        "scenario": name,
        "median_ms": base["median_ms"],
        "p95_ms": base["p95_ms"],
        "cpu_median_ms": base["cpu_median_ms"],
        "forecast_ms": base["forecast_ms"],
        "candidates": base["candidates"],
        "roll_levels": sc.planner.roll_levels,
        "horizon": sc.planner.horizon,
        "samples_per_period": 2,
        "uavs": sc.uavs.count,
        "targets": sc.targets.count,
        "repeats": repeats,
        "peak_mb": _peak_mb(sc, seed),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "cores": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "failures": base["failures"],
    }
    if scaling:
        r = max(20, repeats // 2)
        out["scaling"] = {
            "uavs": {str(u): _time_plans(_scenario(name, uavs=u), r, seed)["median_ms"] for u in (1, 3, 5, 8)},
            "targets": {str(t): _time_plans(_scenario(name, targets=t), r, seed)["median_ms"] for t in (3, 9, 15)},
            "horizon": {str(h): _time_plans(_scenario(name, horizon=h), r, seed)["median_ms"] for h in (2, 3, 4)},
        }
    if compare:
        out["gimbal_greedy_vs_exhaustive"] = {
            "3_targets": gimbal_comparison(name, repeats=max(10, repeats // 2), seed=seed, targets=3, uavs=2),
            "9_targets": gimbal_comparison(name, repeats=max(5, repeats // 5), seed=seed, targets=9, uavs=5),
            "5_targets_within_150m": gimbal_comparison(name, repeats=max(10, repeats // 2), seed=seed, targets=5,
                                                       uavs=2, target_spread_m=150.0),
        }
    return out


if __name__ == "__main__":  # the same as `cotrack bench planner` (its options and --help)
    import sys

    from missions.cli import main

    raise SystemExit(main(["bench", "planner", *sys.argv[1:]]))
