"""Relay roles: spare UAVs fly to points that hold the team's link to the ground station.

The thesis weighs each UAV's information by the probability ``beta`` that it
reaches the ground station (eq 47), over a receding horizon of a few
seconds.  A relay position several hundred metres away pays off only after
tens of seconds, so that term alone rarely moves a UAV into a relay chain
(measured: Scenario II case 3 lifts the mean link probability from 53 % to
60 %, the thesis reports about 85 %).  This module adds the long-range part
as an explicit role, computed by every UAV from the team state it holds,
as the cluster allocation is (no negotiation: UAVs whose estimates differ
may differ on the roles for a period, as they may on the clusters):

1. the trackers are modelled as spread evenly over the clusters: with
   ``K`` trackers and ``C`` clusters each cluster centre holds ``K / C`` of
   them, so the expected number of trackers whose bearings reach the
   ground station is ``K / C`` times the sum over the centres of their
   best-path probability (eqs 30-33) -- a proxy for the information
   delivered, since every tracker gathers about the same.  (Not the
   allocation's top-``K`` clusters: their order by uncertainty reshuffles
   from period to period and the relay points jumped with it.)
2. relay points are placed on a grid over the keep-in box to maximise that
   sum, greedily one relay at a time, then refined by coordinate ascent
   (:func:`place_relays`);
3. a UAV turned relay is a tracker less (``K = U - R``), so a further
   relay is added only while the expected number still grows by at least
   ``planner.relay_min_gain``, up to ``planner.relays_max``
   (:func:`plan_relays`).  Maximising the team's mean link probability
   instead (the thesis' Figure 24 metric, relays counted) takes two relays
   out of five UAVs and loses ground-station information (measured, see
   docs/architecture.md);
4. the UAVs nearest the relay points take them (least total distance).

Each step is computed afresh every control period, but from the previous
period's relays where there were some (hysteresis, so that roles do not
flap while cluster priorities and centres shift): a relay is kept while it
helps at all (a new one must pay ``min_gain``), the points move only when
that gains more than :data:`MOVE_TOL`, and a UAV that is a relay counts its
distance to a relay point at :data:`HOLD_FACTOR` of its length.

A relay has no cluster; the planner drives it to its point with the J2
term (eq 51, the point instead of a target) and weight ``w2_max``, and its
J1 still counts whatever its camera sees on the way.  The role is off
without communication awareness and on a lossless radio (Scenario I), so
those runs are the thesis' method unchanged.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from cotrack.aircraft import turn_radius
from cotrack.channel import link_costs, path_costs_each_added, path_probability_batch
from cotrack.config import ChannelConfig, Scenario
from cotrack.worldgen import uav_altitudes

__all__ = ["RelayContext", "relay_context", "place_relays", "plan_relays", "assign_relays", "MOVE_TOL",
           "HOLD_FACTOR"]

_F64 = NDArray[np.float64]

#: Coordinate-ascent passes over the relays after the greedy placement (two settle a chain of two).
REFINE_PASSES = 2
#: A kept relay point moves only when that adds more than this to the trackers' summed link probability.
MOVE_TOL = 0.02
#: A UAV already relaying counts its distance to a relay point at this fraction (it keeps the role).
HOLD_FACTOR = 0.5
#: Most candidate relay points: the grid is coarsened beyond it (a distant ground station makes the keep-in
#: box, and a grid at ``relay_grid_m``, large: 366,000 points and 3.4 s per plan at 30 km; QA, session 12).
GRID_MAX_POINTS = 1000


@dataclass(frozen=True)
class RelayContext:
    """What the relay placement needs from the scenario.

    Attributes
    ----------
    gs_ned : ndarray, shape (3,)
        Ground station, NED metres.
    grid_ne : ndarray, shape (G, 2)
        Candidate relay points ``[north, east]``: the keep-in box shrunk by
        one turn radius (a relay orbits its point), every ``relay_grid_m`` (coarser if that makes more
        than :data:`GRID_MAX_POINTS`).
    alt_m : float
        Altitude (positive up) of every UAV in the link model: the mean of
        the team's altitudes, so every UAV places the same relay points.
    channel : ChannelConfig
        The radio (eqs 28-30).
    max_relays : int
        ``planner.relays_max``.
    min_gain : float
        ``planner.relay_min_gain``: what a new relay must add to the
        trackers' summed best-path probability.
    """

    gs_ned: _F64
    grid_ne: _F64
    alt_m: float
    channel: ChannelConfig
    max_relays: int
    min_gain: float

    @functools.cached_property
    def grid_ned(self) -> _F64:
        """``grid_ne`` at the link model's altitude, NED metres, shape (G, 3) (built once)."""
        return _at_altitude(self.grid_ne, self.alt_m)

    @functools.cached_property
    def grid_cost(self) -> _F64:
        """Link costs ``-ln P`` between every two grid points, shape (G, G) (built once; at most 8 MB:
        ``G <= GRID_MAX_POINTS``)."""
        return link_costs(self.grid_ned, self.grid_ned, self.channel)


def _at_altitude(points_ne: _F64, alt_m: float) -> _F64:
    """``[north, east]`` points as NED positions at altitude ``alt_m`` (positive up)."""
    return np.concatenate([points_ne, np.full((points_ne.shape[0], 1), -alt_m)], axis=1)


def _requested(scenario: Scenario) -> bool:
    """Whether the scenario asks for relay roles (see :func:`relay_context` for when it does not)."""
    pc = scenario.planner
    return (pc.relays_max > 0 and pc.comm_aware and pc.objective == "j1+j2" and pc.w2_max > 0.0
            and not scenario.channel.lossless)


def relay_context(scenario: Scenario) -> RelayContext | None:
    """The scenario's relay setting, or None when relays are off.

    Parameters
    ----------
    scenario : Scenario
        Uses ``planner`` (``relays_max``, ``relay_min_gain``,
        ``relay_grid_m``, ``comm_aware``, ``objective``, ``w2_max``),
        ``uavs``, ``channel``, ``ground_station`` and ``keep_in_box()``.

    Returns
    -------
    RelayContext or None
        None when ``planner.relays_max`` is 0, without communication
        awareness (the thesis' baseline), without J2 or with ``w2_max = 0``
        (the relay's drive is the J2 term), on a lossless radio (nothing to
        relay) and when the keep-in box is too small for an orbit.
    """
    if not _requested(scenario):
        return None
    pc = scenario.planner
    uc = scenario.uavs
    r_turn = float(turn_radius(uc.speed_mps, uc.roll_limit_rad))
    n0, n1, e0, e1 = scenario.keep_in_box()
    step = float(pc.relay_grid_m)
    ln, le = max(n1 - n0 - 2 * r_turn, 0.0), max(e1 - e0 - 2 * r_turn, 0.0)

    def points(h: float) -> int:
        return (math.floor(ln / h + 1e-9) + 1) * (math.floor(le / h + 1e-9) + 1)

    if points(step) > GRID_MAX_POINTS:  # coarser, so the search stays a fraction of a period
        step = max(math.sqrt(ln * le / GRID_MAX_POINTS), step)
        while points(step) > GRID_MAX_POINTS:  # the area's count misses the edge rows (review)
            step *= 1.02
    ns = np.arange(n0 + r_turn, n1 - r_turn + 1e-9, step)
    es = np.arange(e0 + r_turn, e1 - r_turn + 1e-9, step)
    if ns.size == 0 or es.size == 0:
        return None
    grid = np.stack(np.meshgrid(ns, es, indexing="ij"), axis=-1).reshape(-1, 2)
    gn, ge = scenario.ground_station.position_m
    gs = np.array([gn, ge, -scenario.ground_station.altitude_m], dtype=float)
    return RelayContext(gs, grid, float(np.mean(uav_altitudes(scenario))), scenario.channel,
                        int(pc.relays_max), float(pc.relay_min_gain))


def _delivering(trackers_ned: _F64, relays_ned: _F64, ctx: RelayContext) -> _F64:
    """Summed best-path probability of the ``trackers`` nodes (thesis, eqs 30-33), per relay set.

    ``relays_ned`` has shape ``(B, R, 3)``: ``B`` alternative relay sets.
    """
    b, r = relays_ned.shape[:2]
    k = trackers_ned.shape[0]
    nodes = np.empty((b, 1 + k + r, 3))
    nodes[:, 0] = ctx.gs_ned
    nodes[:, 1:k + 1] = trackers_ned[None]
    nodes[:, k + 1:] = relays_ned
    return path_probability_batch(nodes, ctx.channel, gs_index=0)[:, 1:k + 1].sum(axis=1)


def _grid_scorer(trk: _F64, ctx: RelayContext) -> Callable[[list[int]], _F64]:
    """``values(others)``: the trackers' summed best-path probability with relays at the grid points
    ``others`` and each grid point added (shape (G,)), as :func:`_delivering` of every such set.

    Costs among the ground station and the trackers and from every grid point to them are computed once
    here; each call closes the base graph [ground station, trackers, relays] and adds the grid points one
    at a time (:func:`cotrack.channel.path_costs_each_added`).
    """
    k = trk.shape[0]
    f = k + 1
    fixed = np.concatenate([ctx.gs_ned[None], trk])
    fixed_cost = link_costs(fixed, fixed, ctx.channel)
    fixed_grid = link_costs(fixed, ctx.grid_ned, ctx.channel)              # (1 + K, G)

    def values(others: list[int]) -> _F64:
        rg = ctx.grid_cost[others]                                         # (R, G): the relays to the grid
        base = np.empty((f + len(others),) * 2)                           # [gs, trackers, relays]
        base[:f, :f] = fixed_cost
        base[:f, f:] = fixed_grid[:, others]
        base[f:, :f] = base[:f, f:].T
        base[f:, f:] = rg[:, others]
        cost = path_costs_each_added(base, np.concatenate([fixed_grid, rg]), rows=slice(1, f))
        return np.exp(-cost).sum(axis=0)

    return values


def place_relays(trackers_ned: ArrayLike, n_relays: int, ctx: RelayContext,
                 start: ArrayLike | None = None) -> tuple[_F64, float]:
    """Relay points maximising the trackers' summed best-path probability (thesis, eqs 30-33).

    Parameters
    ----------
    trackers_ned : array_like, shape (K, 3)
        Where the trackers are modelled (the cluster centres at the team's
        altitude, :func:`plan_relays`).
    n_relays : int
    ctx : RelayContext
    start : array_like, shape (n_relays, 2), optional
        The relays' previous points: the ascent starts from the grid points
        nearest them and a point moves only when that gains more than
        :data:`MOVE_TOL`; without it, greedy placement then ascent.

    Returns
    -------
    points : ndarray, shape (n_relays, 2)
        ``[north, east]``; ties go to the first grid point.
    delivering : float
        The summed best-path probability of the ``trackers_ned`` nodes with
        those relays.
    """
    trk = np.asarray(trackers_ned, dtype=float).reshape(-1, 3)
    grid = ctx.grid_ned
    values_with = _grid_scorer(trk, ctx)

    s = None if start is None else np.asarray(start, dtype=float).reshape(-1, 2)
    if s is not None and s.shape[0] == n_relays:
        chosen = [int(np.argmin(np.hypot(*(ctx.grid_ne - p).T))) for p in s]
        for _ in range(REFINE_PASSES):             # ascent from the previous points, with a dead band
            for i in range(n_relays):
                v = values_with(chosen[:i] + chosen[i + 1:])
                best = int(np.argmax(v))
                if v[best] > v[chosen[i]] + MOVE_TOL:
                    chosen[i] = best
    else:
        chosen = []
        for _ in range(n_relays):                      # greedy: one relay at a time
            chosen.append(int(np.argmax(values_with(chosen))))
        for _ in range(REFINE_PASSES if n_relays > 1 else 0):   # coordinate ascent: each given the others
            for i in range(n_relays):
                chosen[i] = int(np.argmax(values_with(chosen[:i] + chosen[i + 1:])))
    pts = grid[chosen]
    return pts[:, :2].copy(), float(_delivering(trk, pts[None], ctx)[0])


def plan_relays(n_uavs: int, centres: ArrayLike, ctx: RelayContext, previous: ArrayLike | None = None) -> _F64:
    """Relay points for a team of ``n_uavs``: as many as pay their ``min_gain`` (see module text).

    Parameters
    ----------
    n_uavs : int
        UAVs taking part (this one and the peers it hears).
    centres : array_like, shape (C, 2)
        Cluster centres.
    ctx : RelayContext
    previous : array_like, shape (P, 2), optional
        Last period's relay points: up to ``P`` relays are kept while they
        add anything (more must add ``min_gain``), and placed from there.

    Returns
    -------
    ndarray, shape (R, 2)
        ``0 <= R <= min(max_relays, n_uavs - 1)``; no relay without a cluster
        (nothing to relay yet).
    """
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    if c.shape[0] == 0 or n_uavs < 2:
        return np.zeros((0, 2))
    nodes = _at_altitude(c, ctx.alt_m)
    share = 1.0 / c.shape[0]                      # trackers per cluster, per tracker
    prev = np.zeros((0, 2)) if previous is None else np.asarray(previous, dtype=float).reshape(-1, 2)
    best_pts = np.zeros((0, 2))
    best = n_uavs * share * float(_delivering(nodes, np.zeros((1, 0, 3)), ctx)[0])
    for r in range(1, min(ctx.max_relays, n_uavs - 1) + 1):
        pts, total = place_relays(nodes, r, ctx, start=prev if prev.shape[0] == r else None)
        value = (n_uavs - r) * share * total     # expected trackers whose bearings arrive
        need = 0.0 if r <= prev.shape[0] else ctx.min_gain     # hysteresis: keeping is cheaper than adding
        if not value > best + need:
            break
        best_pts, best = pts, value
    return best_pts


def assign_relays(uav_ids: ArrayLike, uav_ne: ArrayLike, points: ArrayLike,
                  holders: ArrayLike = ()) -> NDArray[np.float64]:
    """Give the relay points to the UAVs of least total distance (Hungarian), keeping current relays.

    Parameters
    ----------
    uav_ids : array_like of int, shape (U,)
    uav_ne : array_like, shape (U, 2)
        Finite positions.
    points : array_like, shape (R, 2)
        ``R <= U``.
    holders : array_like of int
        Ids of the UAVs that were relays: their distances count at
        :data:`HOLD_FACTOR`.

    Returns
    -------
    ndarray, shape (U, 2)
        Each UAV's relay point, NaN for the others.
    """
    ids = np.asarray(uav_ids, dtype=np.int64).reshape(-1)
    une = np.asarray(uav_ne, dtype=float).reshape(-1, 2)
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    out = np.full((ids.size, 2), np.nan)
    if pts.shape[0] == 0 or ids.size == 0:
        return out
    d = np.hypot(*(une[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    d *= np.where(np.isin(ids, np.asarray(holders, dtype=np.int64)), HOLD_FACTOR, 1.0)[:, None]
    rows, cols = linear_sum_assignment(d)
    out[rows] = pts[cols]
    return out
