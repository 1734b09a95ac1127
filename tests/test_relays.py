"""Tests of uav_agent.relays: relay placement, the relay count, the relay role in the allocation and planner."""

from __future__ import annotations

import numpy as np
import pytest

from cotrack.aircraft import AircraftState, step_aircraft, turn_radius
from cotrack.channel import best_paths, path_probability_batch
from cotrack.config import load_scenario
from cotrack.mavlink.codec import RELAY_CLUSTER
from cotrack.world import build_city
from uav_agent.allocation import assign_team
from uav_agent.planner import OwnState, Planner, TargetBelief
from uav_agent.relays import _delivering, _grid_scorer, place_relays, plan_relays, relay_context

SC = load_scenario("urban-5x9")
CTX = relay_context(SC)


def _ned(ne, alt=CTX.alt_m if CTX is not None else 0.0):
    ne = np.atleast_2d(np.asarray(ne, dtype=float))
    return np.column_stack([ne, np.full(ne.shape[0], -alt)])


def _delivering_ref(trackers_ne, relays_ne):
    """The trackers' summed best-path probability by networkx-equivalent Dijkstra (channel.best_paths)."""
    nodes = np.vstack([CTX.gs_ned, _ned(trackers_ne), _ned(relays_ne)]) if len(relays_ne) else \
        np.vstack([CTX.gs_ned, _ned(trackers_ne)])
    prob, _ = best_paths(nodes, CTX.channel, gs_index=0)
    return float(prob[1:1 + len(trackers_ne)].sum())


def test_context_only_with_comm_awareness_j2_and_a_lossy_radio():
    assert CTX is not None
    assert relay_context(load_scenario("urban-2x3")) is None                       # lossless (Scenario I)
    assert relay_context(SC.replace(**{"planner.comm_aware": False})) is None       # the thesis' baseline
    assert relay_context(SC.replace(**{"planner.objective": "j1"})) is None         # the drive is J2
    assert relay_context(SC.replace(**{"planner.relays_max": 0})) is None
    # candidate points keep a turn radius inside the keep-in box, so a relay can orbit there
    n0, n1, e0, e1 = SC.keep_in_box()
    r_turn = float(turn_radius(SC.uavs.speed_mps, SC.uavs.roll_limit_rad))
    g = CTX.grid_ne
    assert g[:, 0].min() >= n0 + r_turn - 1e-9 and g[:, 0].max() <= n1 - r_turn + 1e-9
    assert g[:, 1].min() >= e0 + r_turn - 1e-9 and g[:, 1].max() <= e1 - r_turn + 1e-9


@pytest.mark.parametrize("gs_north", [-275.0, -3000.0])
def test_the_grid_scores_equal_a_search_per_candidate(gs_north):
    """Each relay's candidates scored from the base graph's closure (_grid_scorer) against the search per
    candidate it replaced (_delivering of the relays plus each grid point), with 0-3 relays already placed,
    near and far ground stations: every score to 1e-12 (a base graph assembled wrongly, e.g. the relays'
    links among themselves left out, changed 43 of 270 placements and passed the other tests; review)."""
    sc = SC.replace(**{"ground_station.position_m": (gs_north, 250.0)})
    ctx = relay_context(sc)
    rng = np.random.default_rng(3)
    grid = ctx.grid_ned
    for _ in range(12):
        k = int(rng.integers(1, 8))
        trk = _ned(rng.uniform([-100.0, 0.0], [600.0, 500.0], (k, 2)), ctx.alt_m)
        score = _grid_scorer(trk, ctx)
        for r in range(4):
            others = [int(i) for i in rng.choice(grid.shape[0], r, replace=False)]
            sets = np.concatenate([np.broadcast_to(grid[others], (grid.shape[0], r, 3)), grid[:, None]], axis=1)
            ref = _delivering(trk, sets, ctx)
            got = score(others)
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-300)
            assert np.argmax(got) == np.argmax(ref) or np.isclose(got[np.argmax(ref)], got.max(), rtol=1e-12)


def test_one_relay_is_the_best_grid_point_between_tracker_and_ground_station():
    tracker = np.array([[450.0, 250.0]])
    pts, value = place_relays(_ned(tracker), 1, CTX)
    # exhaustive check over every grid point with the independent Dijkstra
    ref = np.array([_delivering_ref(tracker, [p]) for p in CTX.grid_ne])
    assert value == pytest.approx(ref.max(), rel=1e-9)
    assert value == pytest.approx(_delivering_ref(tracker, pts), rel=1e-9)
    # on the line from the ground station to the tracker, near its middle
    gs = CTX.gs_ned[:2]
    assert abs(pts[0, 1] - 250.0) <= 50.0
    assert gs[0] + 0.3 * (tracker[0, 0] - gs[0]) < pts[0, 0] < gs[0] + 0.7 * (tracker[0, 0] - gs[0])
    assert value > _delivering_ref(tracker, []) + 0.3


def test_two_relays_are_near_the_best_pair():
    trackers = np.array([[450.0, 100.0], [470.0, 400.0], [430.0, 250.0]])
    pts, value = place_relays(_ned(trackers), 2, CTX)
    assert value == pytest.approx(_delivering_ref(trackers, pts), rel=1e-9)
    # every pair of a coarser grid (every other point), all at once
    sub = CTX.grid_ne[::2]
    i, j = np.triu_indices(sub.shape[0], k=1)
    k = i.size
    nodes = np.empty((k, 1 + 3 + 2, 3))
    nodes[:, 0] = CTX.gs_ned
    nodes[:, 1:4] = _ned(trackers)
    nodes[:, 4] = _ned(sub[i])
    nodes[:, 5] = _ned(sub[j])
    best_pair = path_probability_batch(nodes, CTX.channel)[:, 1:4].sum(axis=1).max()
    assert value >= 0.99 * best_pair
    one, v1 = place_relays(_ned(trackers), 1, CTX)
    assert value > v1


def test_relays_only_while_they_pay():
    # clusters close to the ground station: every UAV's direct link is good, no relay
    near = np.array([[-150.0, 250.0], [-100.0, 200.0], [-120.0, 300.0]])
    assert plan_relays(5, near, CTX).shape == (0, 2)
    # no cluster yet, or a lone UAV: nothing to relay for
    assert plan_relays(5, np.zeros((0, 2)), CTX).shape == (0, 2)
    assert plan_relays(1, near, CTX).shape == (0, 2)
    # clusters on the far side: relays; the value of R relays is (U - R) / C times the centres' summed
    # link probability (the trackers spread over the clusters), by the independent Dijkstra
    far = np.array([[470.0, 100.0], [480.0, 400.0], [450.0, 250.0]])
    pts = plan_relays(5, far, CTX)
    r = pts.shape[0]
    assert 1 <= r <= min(CTX.max_relays, 4)

    def value(k_relays, relays):
        return (5 - k_relays) / far.shape[0] * _delivering_ref(far, relays)

    v = value(r, pts)
    for fewer in range(r):
        best_fewer = place_relays(_ned(far), fewer, CTX)[0] if fewer else []
        assert v >= value(fewer, best_fewer) + CTX.min_gain - 1e-9     # each accepted relay paid its way
    if r < min(CTX.max_relays, 4):                                     # and one more would not have
        more, _ = place_relays(_ned(far), r + 1, CTX)
        assert value(r + 1, more) < v + CTX.min_gain
    # relays_max caps them, and so does the team: never all of it
    capped = relay_context(SC.replace(**{"planner.relays_max": 1}))
    assert plan_relays(5, far, capped).shape[0] <= 1
    many = relay_context(SC.replace(**{"planner.relays_max": 10, "planner.relay_min_gain": 0.0}))
    assert plan_relays(2, far[:1], many).shape[0] <= 1
    # the cluster order does not matter (no priority in the model)
    assert np.array_equal(plan_relays(5, far[::-1], CTX), pts)


def test_a_kept_relay_holds_its_point_and_role_while_clusters_shift():
    """Hysteresis: with the last period's relays as start, the role stays and the point rarely moves.

    (Without ``previous`` the same perturbations move the point in 7 of the 20 periods, with it in 1.)
    """
    ids, x, P = _far_targets()
    uav_ne = np.array([[450.0, 100.0], [460.0, 300.0], [60.0, 250.0], [430.0, 450.0], [420.0, 200.0]])
    a = assign_team(np.arange(1, 6), uav_ne, ids, x, P, SC.planner, relay=CTX)
    relay = a.relay_mask
    assert relay.sum() == 1
    rng = np.random.default_rng(5)
    moved = {True: 0, False: 0}
    prev = {True: a, False: a}
    for _ in range(20):
        x2 = x.copy()
        x2[:, [0, 2]] += rng.normal(0.0, 20.0, (x.shape[0], 2))       # estimates wander
        P2 = P * rng.uniform(0.5, 2.0, (x.shape[0], 1, 1))             # priorities reshuffle
        une2 = uav_ne + rng.normal(0.0, 60.0, uav_ne.shape)            # everyone flies on
        for keep in (True, False):
            b = assign_team(np.arange(1, 6), une2, ids, x2, P2, SC.planner, relay=CTX,
                            previous=prev[keep] if keep else None)
            if keep:
                assert np.array_equal(np.isfinite(b.uav_relay_ne[:, 0]), relay)   # the role never moves
            moved[keep] += not np.allclose(b.uav_relay_ne[relay], prev[keep].uav_relay_ne[relay])
            prev[keep] = b
    assert moved[False] >= 5 and moved[True] <= moved[False] // 3, moved


def test_assign_team_with_relays_is_order_free_and_skips_lost_uavs():
    ids, x, P = _far_targets()
    uav_ne = np.array([[450.0, 100.0], [460.0, 300.0], [60.0, 250.0], [430.0, 450.0], [420.0, 200.0]])
    a = assign_team(np.arange(1, 6), uav_ne, ids, x, P, SC.planner, relay=CTX)
    perm = np.array([3, 0, 4, 2, 1])
    tperm = np.random.default_rng(1).permutation(ids.size)
    b = assign_team(np.arange(1, 6)[perm], uav_ne[perm], ids[tperm], x[tperm], P[tperm], SC.planner, relay=CTX)
    assert np.array_equal(a.uav_ids, b.uav_ids) and np.array_equal(a.uav_cluster, b.uav_cluster)
    assert np.array_equal(a.uav_relay_ne, b.uav_relay_ne, equal_nan=True)
    # a UAV without a finite position neither relays nor tracks; the others still get the role
    bad = uav_ne.copy()
    bad[2] = np.nan
    c = assign_team(np.arange(1, 6), bad, ids, x, P, SC.planner, relay=CTX)
    assert c.relay_point(3) is None and c.uav_cluster[2] == -1
    assert np.isfinite(c.uav_relay_ne).all(axis=1).sum() == np.isfinite(a.uav_relay_ne).all(axis=1).sum()


def _far_targets(n=9, seed=3):
    rng = np.random.default_rng(seed)
    ne = np.column_stack([rng.uniform(380.0, 500.0, n), rng.uniform(0.0, 500.0, n)])
    x = np.zeros((n, 4))
    x[:, 0], x[:, 2] = ne[:, 0], ne[:, 1]
    P = np.tile(np.diag([400.0, 1.0, 400.0, 1.0]), (n, 1, 1))
    return np.arange(n), x, P


def test_assign_team_gives_the_relay_role_to_the_nearest_uavs():
    ids, x, P = _far_targets()
    uav_ne = np.array([[450.0, 100.0], [460.0, 300.0], [60.0, 250.0], [430.0, 450.0], [420.0, 200.0]])
    a = assign_team(np.arange(1, 6), uav_ne, ids, x, P, SC.planner, relay=CTX)
    relay = a.relay_mask
    assert relay.any() and relay[2]                       # the southern UAV relays
    assert np.all(a.uav_cluster[relay] == -1) and np.all(a.uav_focus[relay] == -1)
    assert np.all(a.uav_w2[relay] == SC.planner.w2_max)
    assert np.all(a.uav_cluster[~relay] >= 0)             # the others all track
    assert np.allclose(a.relay_point(3), a.uav_relay_ne[2]) and a.relay_point(1) is None
    # the relay roles go to the UAVs of least total distance to the points
    pts = a.uav_relay_ne[relay]
    d_given = np.hypot(*(uav_ne[relay] - pts).T).sum()
    for other in np.flatnonzero(~relay):
        swapped = relay.copy()
        swapped[other], swapped[np.flatnonzero(relay)[0]] = True, False
        d_other = min(np.hypot(*(uav_ne[swapped] - q).T).sum() for q in (pts, pts[::-1]))
        assert d_given <= d_other + 1e-9
    # without the context: the thesis' allocation, nobody relays
    b = assign_team(np.arange(1, 6), uav_ne, ids, x, P, SC.planner)
    assert not np.isfinite(b.uav_relay_ne).any() and np.all(b.uav_cluster >= 0)


def test_relay_closes_on_its_point_and_then_orbits_near_it():
    """Closed loop: the relay flies its first planned roll each period (eqs 1-5), the point fixed."""
    city = build_city(SC.map, np.random.default_rng(0))
    pl = Planner(SC, city, 3)
    ids, x, P = _far_targets()
    belief = TargetBelief(ids, x, P)
    uav_ne = np.array([[450.0, 100.0], [460.0, 300.0], [300.0, 250.0], [430.0, 450.0], [420.0, 200.0]])
    a = assign_team(np.arange(1, 6), uav_ne, ids, x, P, SC.planner, relay=CTX)
    point = a.relay_point(3)
    assert point is not None
    alt = 120.0
    st = AircraftState(n=[300.0], e=[250.0], chi=[0.0], roll=[0.0], alt=[alt])   # heading north, away
    kw = dict(speed=SC.uavs.speed_mps, roll_gain=SC.uavs.roll_gain, roll_limit=SC.uavs.roll_limit_rad)
    d0 = float(np.hypot(300.0 - point[0], 250.0 - point[1]))
    dist = []
    for k in range(60):
        own = OwnState(float(st.n[0]), float(st.e[0]), float(st.chi[0]), float(st.roll[0]), alt)
        plan = pl.plan(2.0 * k, own, [], belief, a)
        assert plan.cluster == RELAY_CLUSTER and plan.w2 == pytest.approx(SC.planner.w2_max)
        for _ in range(20):
            st = step_aircraft(st, [plan.roll_cmds[0]], 0.1, **kw)
        dist.append(float(np.hypot(st.n[0] - point[0], st.e[0] - point[1])))
    r_turn = float(turn_radius(SC.uavs.speed_mps, SC.uavs.roll_limit_rad))
    # there in about the straight-line time plus a turn, then never more than a few turn radii away
    arrive = int(np.argmax(np.array(dist) <= 3.0 * r_turn))
    assert dist[arrive] <= 3.0 * r_turn and 2.0 * arrive <= d0 / SC.uavs.speed_mps + 30.0
    assert max(dist[arrive:]) <= 4.0 * r_turn, (arrive, r_turn, dist)


def test_a_distant_ground_station_coarsens_the_relay_grid_instead_of_growing_it():
    """The grid covers the keep-in box, which holds the ground station: 1e5 m away it had 366,000 points per
    plan at 30 km (3.4 s per plan, 2.6 GB). Beyond GRID_MAX_POINTS it is coarsened; the presets keep theirs."""
    from uav_agent.relays import GRID_MAX_POINTS, relay_context

    assert relay_context(load_scenario("urban-5x9", {"planner.comm_aware": True})).grid_ne.shape == (300, 2)
    far = load_scenario("urban-2x3", {"channel.lossless": False, "planner.comm_aware": True,
                                      "ground_station.position_m": [1e5, 1e5]})
    grid = relay_context(far).grid_ne
    n0, n1, e0, e1 = far.keep_in_box()
    assert 0.9 * GRID_MAX_POINTS <= len(grid) <= GRID_MAX_POINTS  # at most: it had 1,035-2,208 (review)
    assert grid[:, 0].max() - grid[:, 0].min() > 0.9 * (n1 - n0)
    assert grid[:, 1].max() - grid[:, 1].min() > 0.9 * (e1 - e0)
