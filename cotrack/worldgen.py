"""Deterministic initial conditions shared by every process.

The thesis assumes the map and the targets' initial positions are known to
every UAV (with a high initial uncertainty, J. Oh, master's thesis, 2021,
section 5).  The simulator, every agent and the ground station therefore
build the *same* city, targets and UAV starts from the scenario alone, with
this module; nothing about the initial world crosses the radio.

Random streams
--------------
All randomness derives from one integer seed through
:class:`numpy.random.SeedSequence`.  Each named stream is the child
``SeedSequence(seed, spawn_key=(i,))`` where ``i`` is the name's index in
:data:`STREAMS` (``SeedSequence(seed).spawn(n)[i]`` is the same sequence).
The names and their order are fixed::

    0 "map"      building heights (drawn from ``Scenario.map_seed``)
    1 "targets"  target starts, speeds and initial directions
    2 "uavs"     random UAV starts and headings
    3 "motion"   the targets' turns at intersections while the sim runs
    4 "camera"   pixel noise of the simulated camera
    5 "radio"    packet erasure and latency of the emulated radio
    6 "planner"  any randomness of the agents' planners

A new stream is appended at the end, so adding one never changes the
others; a process that needs several independent streams of one kind (one
per UAV, say) asks :func:`rng_stream` for a sub-key, ``spawn_key=(i, k)``,
which is disjoint from every top-level stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cotrack.aircraft import AircraftState, GimbalState
from cotrack.config import Scenario
from cotrack.geometry import wrap_angle
from cotrack.world import City, RoadTargets, build_city

__all__ = ["STREAMS", "rng_stream", "rng_streams", "Initial", "initial_conditions", "uav_altitudes"]

#: Names of the random streams, in their fixed spawn-key order (append only).
STREAMS: tuple[str, ...] = ("map", "targets", "uavs", "motion", "camera", "radio", "planner")

# Candidate draws per UAV for a random start inside the keep-in box; a fixed
# number keeps the stream's consumption independent of how many are rejected.
_START_CANDIDATES = 64


def rng_stream(seed: int, name: str, *sub: int) -> np.random.Generator:
    """One named random stream of ``seed`` (see the module docstring).

    Parameters
    ----------
    seed : int
        Scenario seed (``mission.seed``, or ``Scenario.map_seed`` for "map").
    name : str
        One of :data:`STREAMS`.
    *sub : int
        Optional sub-keys for several independent streams of one kind (e.g.
        the UAV id): ``spawn_key = (index(name), *sub)``.

    Returns
    -------
    numpy.random.Generator
        A fresh PCG64 generator; the same arguments always give the same draws.
    """
    if name not in STREAMS:
        raise ValueError(f"unknown random stream {name!r} (streams: {', '.join(STREAMS)})")
    key = (STREAMS.index(name), *(int(k) for k in sub))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=key)))


def rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """Every named stream of ``seed``, ``{name: Generator}`` in :data:`STREAMS` order."""
    return {name: rng_stream(seed, name) for name in STREAMS}


@dataclass(frozen=True, eq=False)
class Initial:
    """The initial world of a scenario, identical in every process.

    Attributes
    ----------
    city : City
        Buildings and roads (from the "map" stream of ``Scenario.map_seed``).
    targets : RoadTargets
        A fresh target-truth object at the initial positions; the simulator
        steps it in place, so it must not be shared between simulators.
    uavs : AircraftState
        Initial UAV states (roll 0).
    gimbals : GimbalState
        Initial gimbal angles: straight down in the body frame
        (``az = 0``, ``el = pi/2`` clipped to the elevation limits).
    home : ndarray, shape (U, 2)
        ``[north, east]`` home of each UAV (its start point; RTL returns here).
    target_ids : ndarray of int, shape (T,)
        MAVLink target identifiers ``1..T`` (ids, not indices).
    uav_ids : ndarray of int, shape (U,)
        Vehicle system ids ``1..U``.
    """

    city: City
    targets: RoadTargets
    uavs: AircraftState
    gimbals: GimbalState
    home: NDArray[np.float64]
    target_ids: NDArray[np.int64]
    uav_ids: NDArray[np.int64]


def uav_altitudes(s: Scenario) -> NDArray[np.float64]:
    """Flight altitude of each UAV [m].

    ``"auto"``: the configured tallest building (``map.building_height_m[1]``,
    not the drawn one, so it does not depend on the map seed) plus
    ``altitude_clearance_m`` plus ``altitude_step_m * i`` (each UAV at its
    own altitude above the tallest building, thesis section 5).
    """
    u = s.uavs
    if isinstance(u.altitude_m, str):
        return s.map.building_height_m[1] + u.altitude_clearance_m + u.altitude_step_m * np.arange(u.count)
    return np.asarray(u.altitude_m, dtype=float)


def _random_starts(centres: NDArray[np.float64], spread: float, box: tuple[float, float, float, float],
                   rng: np.random.Generator) -> NDArray[np.float64]:
    """Uniform points in discs of radius ``spread`` about ``centres (U, 2)``, inside ``box``.

    Draws ``_START_CANDIDATES`` candidates per UAV at once and keeps the first
    inside the keep-in box; if none is (a disc almost entirely outside the
    box), the centre clipped into the box.
    """
    u = len(centres)
    k = _START_CANDIDATES
    r = spread * np.sqrt(rng.uniform(size=(u, k)))  # sqrt: uniform over the disc's area
    th = rng.uniform(-np.pi, np.pi, size=(u, k))
    cand = centres[:, None, :] + np.stack([r * np.cos(th), r * np.sin(th)], axis=-1)
    n0, n1, e0, e1 = box
    inside = (cand[..., 0] >= n0) & (cand[..., 0] <= n1) & (cand[..., 1] >= e0) & (cand[..., 1] <= e1)
    first = np.argmax(inside, axis=1)
    pick = cand[np.arange(u), first]
    fallback = np.column_stack([np.clip(centres[:, 0], n0, n1), np.clip(centres[:, 1], e0, e1)])
    return np.where(inside.any(axis=1)[:, None], pick, fallback)


def initial_conditions(s: Scenario) -> Initial:
    """Build the scenario's initial world (deterministic in ``s``).

    Draw order: the city from the "map" stream of ``s.map_seed``; the targets
    (:meth:`RoadTargets.from_config`) from the "targets" stream of
    ``s.mission.seed``; for ``uavs.start = "random"`` the start points and
    then the headings from the "uavs" stream.  A random start lies within
    ``uavs.start_spread_m`` of the start of target ``i mod T`` (round robin;
    the map centre without targets) and inside the keep-in box, with a
    uniform heading.  Given starts are ``[north, east, heading_deg]``.

    Returns
    -------
    Initial
    """
    streams = rng_streams(s.mission.seed)
    city = build_city(s.map, rng_stream(s.map_seed, "map"))
    targets = RoadTargets.from_config(city, s.targets, streams["targets"])
    n_uav = s.uavs.count
    if isinstance(s.uavs.start, str):
        if len(targets):
            centres = targets.pos[np.arange(n_uav) % len(targets)]
        else:
            centres = np.full((n_uav, 2), s.map.size_m / 2.0)
        ne = _random_starts(centres, s.uavs.start_spread_m, s.keep_in_box(), streams["uavs"])
        chi = streams["uavs"].uniform(-np.pi, np.pi, size=n_uav)
    else:
        given = np.asarray(s.uavs.start, dtype=float).reshape(n_uav, 3)
        ne = given[:, :2]
        chi = np.radians(given[:, 2])
    uavs = AircraftState(n=ne[:, 0].copy(), e=ne[:, 1].copy(), chi=wrap_angle(chi),
                         roll=np.zeros(n_uav), alt=uav_altitudes(s))
    lo, hi = s.gimbal.el_limits_rad
    gimbals = GimbalState(az=np.zeros(n_uav), el=np.full(n_uav, np.clip(np.pi / 2.0, lo, hi)))
    return Initial(city=city, targets=targets, uavs=uavs, gimbals=gimbals, home=ne.copy(),
                   target_ids=np.arange(1, len(targets) + 1, dtype=np.int64),
                   uav_ids=np.arange(1, n_uav + 1, dtype=np.int64))
