"""Relay roles: spare UAVs fly to points that hold the team's link to the ground station.

The thesis weighs each UAV's information by the probability ``beta`` that it
reaches the ground station (eq 47), over a receding horizon of a few
seconds.  A relay position several hundred metres away pays off only after
tens of seconds, so that term alone rarely moves a UAV into a relay chain
(measured: Scenario II case 3 lifts the mean link probability from 53 % to
60 %, the thesis reports about 85 %).  This module adds the long-range part
as an explicit role, computed by every UAV from the same team state as the
cluster allocation (so no negotiation):

1. the trackers are modelled at the centres of the clusters they will fly
   to (:func:`tracker_points`);
2. relay points are placed on a grid over the keep-in box to maximise the
   trackers' summed best-path probability to the ground station (eqs
   30-33): the expected number of trackers whose bearings arrive, a proxy
   for the information delivered, since every tracker gathers about the
   same.  Greedily one relay at a time, then refined by coordinate ascent
   (:func:`place_relays`);
3. a UAV turned relay is a tracker less, so a further relay is added only
   while that expected number still grows by at least
   ``planner.relay_min_gain``, up to ``planner.relays_max``
   (:func:`plan_relays`).  Maximising the team's mean link probability
   instead (the thesis' Figure 24 metric, relays counted) takes two relays
   out of five UAVs and loses ground-station information (measured in
   docs/results/scenario-2);
4. the UAVs nearest the relay points take them (least total distance).

A relay has no cluster; the planner drives it to its point with the J2
term (eq 51, the point instead of a target) and weight ``w2_max``, and its
J1 still counts whatever its camera sees on the way.  The role is off
without communication awareness and on a lossless radio (Scenario I), so
those runs are the thesis' method unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.aircraft import G
from cotrack.channel import path_probability_batch
from cotrack.config import ChannelConfig, Scenario
from cotrack.mavlink.codec import RELAY_CLUSTER
from cotrack.worldgen import uav_altitudes

__all__ = ["RELAY_CLUSTER", "RelayContext", "relay_context", "tracker_points", "place_relays", "plan_relays"]

_F64 = NDArray[np.float64]

#: Coordinate-ascent passes over the relays after the greedy placement (two settle a chain of two).
REFINE_PASSES = 2


@dataclass(frozen=True)
class RelayContext:
    """What the relay placement needs from the scenario.

    Attributes
    ----------
    gs_ned : ndarray, shape (3,)
        Ground station, NED metres.
    grid_ne : ndarray, shape (G, 2)
        Candidate relay points ``[north, east]``: the keep-in box shrunk by
        one turn radius (a relay orbits its point), every ``relay_grid_m``.
    alt_m : float
        Altitude (positive up) of every UAV in the link model: the mean of
        the team's altitudes, so every UAV places the same relay points.
    channel : ChannelConfig
    max_relays : int
    min_gain : float
    """

    gs_ned: _F64
    grid_ne: _F64
    alt_m: float
    channel: ChannelConfig
    max_relays: int
    min_gain: float


def relay_context(scenario: Scenario) -> RelayContext | None:
    """The scenario's relay setting, or None when relays are off.

    Off when ``planner.relays_max`` is 0, without communication awareness
    (the thesis' baseline), without J2 (the relay's drive is the J2 term)
    and on a lossless radio (nothing to relay).
    """
    pc = scenario.planner
    if pc.relays_max <= 0 or not pc.comm_aware or pc.objective != "j1+j2" or scenario.channel.lossless:
        return None
    uc = scenario.uavs
    r_turn = uc.speed_mps ** 2 / (G * np.tan(uc.roll_limit_rad))
    n0, n1, e0, e1 = scenario.keep_in_box()
    step = float(pc.relay_grid_m)
    ns = np.arange(n0 + r_turn, n1 - r_turn + 1e-9, step)
    es = np.arange(e0 + r_turn, e1 - r_turn + 1e-9, step)
    if ns.size == 0 or es.size == 0:
        return None
    grid = np.stack(np.meshgrid(ns, es, indexing="ij"), axis=-1).reshape(-1, 2)
    gn, ge = scenario.ground_station.position_m
    gs = np.array([gn, ge, -scenario.ground_station.altitude_m], dtype=float)
    return RelayContext(gs, grid, float(np.mean(uav_altitudes(scenario))), scenario.channel,
                        int(pc.relays_max), float(pc.relay_min_gain))


def tracker_points(centres: ArrayLike, priority: ArrayLike, n_trackers: int) -> _F64:
    """Where ``n_trackers`` trackers will be: cluster centres in priority order, cycling.

    Parameters
    ----------
    centres : array_like, shape (C, 2)
    priority : array_like of int, shape (C,)
        Cluster indices, most uncertain first (the allocation's order).
    n_trackers : int

    Returns
    -------
    ndarray, shape (n_trackers, 2)
        Empty when there is no cluster.
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    order = np.asarray(priority, dtype=np.int64).reshape(-1)
    if c.shape[0] == 0 or n_trackers <= 0:
        return np.zeros((0, 2))
    return c[order[np.arange(n_trackers) % order.size]]


def _delivering(trackers_ned: _F64, relays_ned: _F64, ctx: RelayContext) -> _F64:
    """Summed best-path probability of the trackers (eqs 31-33), per relay set.

    ``relays_ned`` has shape ``(B, R, 3)``: ``B`` alternative relay sets.
    """
    b, r = relays_ned.shape[:2]
    k = trackers_ned.shape[0]
    nodes = np.empty((b, 1 + k + r, 3))
    nodes[:, 0] = ctx.gs_ned
    nodes[:, 1:k + 1] = trackers_ned[None]
    nodes[:, k + 1:] = relays_ned
    return path_probability_batch(nodes, ctx.channel, gs_index=0)[:, 1:k + 1].sum(axis=1)


def place_relays(trackers_ned: ArrayLike, n_relays: int, ctx: RelayContext) -> tuple[_F64, float]:
    """Relay points maximising the team's mean link probability (thesis, eqs 30-33).

    Parameters
    ----------
    trackers_ned : array_like, shape (K, 3)
        The trackers' (modelled) positions.
    n_relays : int
    ctx : RelayContext

    Returns
    -------
    points : ndarray, shape (n_relays, 2)
        ``[north, east]``; ties go to the first grid point.
    delivering : float
        The trackers' summed best-path probability with those relays.
    """
    trk = np.asarray(trackers_ned, dtype=float).reshape(-1, 3)
    grid = np.concatenate([ctx.grid_ne, np.full((ctx.grid_ne.shape[0], 1), -ctx.alt_m)], axis=1)
    g = grid.shape[0]

    def best_with(others: list[int]) -> int:
        sets = np.concatenate([np.broadcast_to(grid[others], (g, len(others), 3)), grid[:, None]], axis=1)
        return int(np.argmax(_delivering(trk, sets, ctx)))

    chosen: list[int] = []
    for _ in range(n_relays):                          # greedy: one relay at a time
        chosen.append(best_with(chosen))
    for _ in range(REFINE_PASSES if n_relays > 1 else 0):   # coordinate ascent: each given the others
        for i in range(n_relays):
            chosen[i] = best_with(chosen[:i] + chosen[i + 1:])
    pts = grid[chosen]
    return pts[:, :2].copy(), float(_delivering(trk, pts[None], ctx)[0])


def plan_relays(n_uavs: int, centres: ArrayLike, priority: ArrayLike, ctx: RelayContext) -> _F64:
    """Relay points for a team of ``n_uavs``: as many as pay their ``min_gain`` (see module text).

    Parameters
    ----------
    n_uavs : int
    centres : array_like, shape (C, 2)
        Cluster centres.
    priority : array_like of int, shape (C,)
        Clusters most uncertain first.
    ctx : RelayContext

    Returns
    -------
    ndarray, shape (R, 2)
        ``0 <= R <= min(max_relays, n_uavs - 1)``; no relay without a cluster
        (nothing to relay yet).
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    if c.shape[0] == 0 or n_uavs < 2:
        return np.zeros((0, 2))

    def trackers(k: int) -> _F64:
        pts = tracker_points(c, priority, k)
        return np.concatenate([pts, np.full((k, 1), -ctx.alt_m)], axis=1)

    best_pts = np.zeros((0, 2))
    best = float(_delivering(trackers(n_uavs), np.zeros((1, 0, 3)), ctx)[0])
    for r in range(1, min(ctx.max_relays, n_uavs - 1) + 1):
        pts, mean = place_relays(trackers(n_uavs - r), r, ctx)
        if mean < best + ctx.min_gain:
            break
        best_pts, best = pts, mean
    return best_pts
