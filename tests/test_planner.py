"""Tests of uav_agent.planner: J1 (eqs 46-48, 50), J2 (eq 51), beta (eqs 31-33), keep-in, robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cotrack.aircraft import AircraftState, predict_positions, step_aircraft
from cotrack.channel import best_paths
from cotrack.config import load_scenario
from cotrack.estimation import position_information, process_noise, transition
from cotrack.geometry import wrap_angle
from cotrack.world import build_city
from uav_agent.allocation import Assignment, assign_team
from uav_agent.peers import PeerForecast
from uav_agent.planner import (
    OwnState,
    Planner,
    TargetBelief,
    _cov_first,
    _inv_trace,
    _pos_inverse,
    _predict_cov,
    _update,
    relay_beta,
    roll_candidates,
)

OPEN_FIELD = {"map.building_height_m": [0.0, 0.0]}


def _planner(preset="j2-single", own_id=1, **over):
    sc = load_scenario(preset).replace(**over)
    city = build_city(sc.map, np.random.default_rng(0))
    return sc, Planner(sc, city, own_id)


def _belief(ne, sigma=100.0, vel=None, ids=None):
    ne = np.atleast_2d(np.asarray(ne, float))
    t = ne.shape[0]
    x = np.zeros((t, 4))
    x[:, 0], x[:, 2] = ne[:, 0], ne[:, 1]
    if vel is not None:
        x[:, 1], x[:, 3] = np.asarray(vel, float).T
    sig = np.broadcast_to(np.asarray(sigma, float), (t,))
    P = np.zeros((t, 4, 4))
    P[:, 0, 0] = P[:, 2, 2] = sig ** 2
    P[:, 1, 1] = P[:, 3, 3] = 1.0
    ids = np.arange(t) if ids is None else np.asarray(ids)
    return TargetBelief(ids.astype(np.int64), x, P)


def _team(sc, belief, uav_ne, uav_ids=(1,)):
    return assign_team(np.asarray(uav_ids), np.atleast_2d(uav_ne), belief.ids, belief.x, belief.P, sc.planner)


def _peer(uid, ne, alt, m, S=2, gimbal=-1):
    """A peer holding position (e.g. a loitering relay) for the whole horizon."""
    p = np.array([ne[0], ne[1], -alt], float)
    return PeerForecast(uav_id=uid, alt=alt, positions=np.tile(p, (m, 1)), sample_positions=np.tile(p, (m, S, 1)),
                        gimbal_targets=np.full(m, gimbal), sample_gimbal_targets=np.full((m, S), gimbal),
                        cluster=-1, w2=0.0)


# ------------------------------------------------------------ closed forms


def test_closed_forms_match_linear_algebra():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 4, 4))
    P = A @ A.transpose(0, 2, 1) * 50 + np.eye(4)
    B = rng.normal(size=(6, 2, 2))
    I2 = B @ B.transpose(0, 2, 1)
    I2[0] = 0.0                                   # no information at all
    F, Q = transition(2.0), process_noise(2.0, 2.5)
    Pc = _cov_first(P)
    got = np.moveaxis(_predict_cov(Pc, F, Q), (0, 1), (-2, -1))
    assert np.allclose(got, F @ P @ F.T + Q, rtol=1e-12, atol=1e-9)
    E = np.zeros((4, 2))
    E[0, 0] = E[2, 1] = 1.0
    post = np.moveaxis(_update(Pc, I2[:, 0, 0], I2[:, 0, 1], I2[:, 1, 1]), (0, 1), (-2, -1))
    ref = np.linalg.inv(np.linalg.inv(P) + E @ I2 @ E.T)   # eq 39
    assert np.allclose(post, ref, rtol=1e-9, atol=1e-9)
    y = _pos_inverse(Pc)
    Ppos = P[:, [0, 2]][:, :, [0, 2]]
    assert np.allclose(np.stack([y[0], y[1], y[2]], -1),
                       np.linalg.inv(Ppos)[:, [0, 0, 1], [0, 1, 1]])
    assert np.allclose(_inv_trace(Ppos[:, 0, 0], Ppos[:, 0, 1], Ppos[:, 1, 1]), np.trace(np.linalg.inv(Ppos), axis1=1, axis2=2))


def test_roll_candidates_order():
    c = roll_candidates(0.5, 5, 3)
    assert c.shape == (125, 3)
    assert np.all(c[0] == -0.5) and np.all(c[-1] == 0.5)
    assert np.all(np.abs(c) <= 0.5)
    assert len({tuple(r) for r in c}) == 125


# ------------------------------------------------------------ (a) Scenario I


def test_j1_only_far_target_every_candidate_equal_first_circles():
    sc, pl = _planner(**{"planner.objective": "j1"})
    bel = _belief([[400.0, 400.0]])
    own = OwnState(0.0, 0.0, 0.0, 0.0, 120.0)
    team = _team(sc, bel, [[0.0, 0.0]])
    s = pl.score_candidates(own, [], bel, team)
    assert s.w2 == 0.0
    assert np.ptp(s.score) <= 1e-12 * abs(s.score[0])   # no candidate ever sees the target
    plan = pl.plan(0.0, own, [], bel, team)
    assert plan.candidate_index == 0
    assert np.all(plan.roll_cmds == -sc.uavs.roll_limit_rad)   # full bank: it circles


@pytest.mark.parametrize("target_e, sign", [(400.0, 1.0), (-400.0, -1.0)])
def test_j1_j2_turns_toward_uncertain_target(target_e, sign):
    sc, pl = _planner(**{"planner.objective": "j1+j2", "keep_in.margin_m": 600.0})
    bel = _belief([[400.0, target_e]])
    own = OwnState(0.0, 0.0, 0.0, 0.0, 120.0)
    team = _team(sc, bel, [[0.0, 0.0]])
    assert team.uav_w2[0] > 0.5                      # sigma 100 m, far above the 30 m threshold
    plan = pl.plan(0.0, own, [], bel, team)
    assert plan.w2 == pytest.approx(team.uav_w2[0])
    assert np.sign(plan.roll_cmds[0]) == sign
    pred = predict_positions(own.n, own.e, own.chi, own.roll, plan.roll_cmds[None], sc.planner.period_s,
                             speed=sc.uavs.speed_mps, roll_gain=sc.uavs.roll_gain,
                             roll_limit=sc.uavs.roll_limit_rad)
    n1, e1 = pred.positions[0, 0]
    err0 = abs(wrap_angle(math.atan2(target_e - own.e, 400.0 - own.n) - own.chi))
    err1 = abs(wrap_angle(math.atan2(target_e - e1, 400.0 - n1) - pred.courses[0, 0]))
    assert err1 < err0                               # the course change reduces the bearing error
    assert plan.j2 > sc.planner.horizon              # closer than now at every step


# ------------------------------------------------------------ (b) beta / relays


def test_comm_aware_prefers_candidate_keeping_relay():
    over = {**OPEN_FIELD, "planner.objective": "j1", "channel.lossless": False}
    sc, pl = _planner("relay-2x1", **over, **{"planner.comm_aware": True})
    _, pl_off = _planner("relay-2x1", **over, **{"planner.comm_aware": False})
    # UAV flying north along e = 250 (the ground station's meridian), a target ahead on
    # that line: the left and right full-bank circles are mirror images...
    own = OwnState(480.0, 250.0, 0.0, 0.0, 100.0)
    bel = _belief([[520.0, 250.0]], sigma=50.0)
    team = Assignment.empty([1])
    # ... except for a relay peer to the south-west
    peers = [_peer(2, (250.0, 100.0), 110.0, sc.planner.horizon)]
    left_right = np.array([pl.candidates[0], pl.candidates[-1]])
    on = pl.score_candidates(own, peers, bel, team, roll_cmds=left_right)
    off = pl_off.score_candidates(own, peers, bel, team, roll_cmds=left_right)
    assert off.score[0] == pytest.approx(off.score[1], rel=1e-9)      # beta off: equal
    assert on.score[0] > on.score[1] + 1e-3 * abs(on.score[1])        # keeps the relay: higher J1
    # without the peer the direct link is all there is, and it is symmetric
    alone = pl.score_candidates(own, [], bel, team, roll_cmds=left_right)
    assert alone.score[0] == pytest.approx(alone.score[1], rel=1e-9)
    assert on.score[0] > alone.score[0]                                # the relay helps


def test_relay_beta_equals_networkx_best_paths():
    sc = load_scenario("urban-5x9")
    cfg = sc.channel
    rng = np.random.default_rng(7)
    gs = np.array([-275.0, 250.0, -2.0])
    for _ in range(40):
        n_p = int(rng.integers(0, 7))
        own = np.concatenate([rng.uniform(-300, 900, 2), [-rng.uniform(80, 150)]])
        peers = np.column_stack([rng.uniform(-300, 900, (n_p, 2)), -rng.uniform(80, 150, n_p)])
        got = relay_beta(own, peers, gs, cfg)
        ref, _ = best_paths(np.vstack([gs, own, peers]), cfg, gs_index=0)
        assert np.allclose(got, ref[1:], rtol=1e-10, atol=1e-300)
    # batched over candidates and steps, as the planner calls it
    own_b = np.column_stack([rng.uniform(0, 600, (5, 3, 2)).reshape(-1, 2), np.full(15, -100.0)]).reshape(5, 3, 3)
    peers_b = np.concatenate([rng.uniform(0, 600, (3, 2, 2)), np.full((3, 2, 1), -110.0)], -1)
    got = relay_beta(own_b, peers_b[None], gs, cfg)
    for c in range(5):
        for k in range(3):
            ref, _ = best_paths(np.vstack([gs, own_b[c, k], peers_b[k]]), cfg)
            assert np.allclose(got[c, k], ref[1:], rtol=1e-10)


# ------------------------------------------------------------ (e) keep-in


def test_keep_in_closed_loop_near_edge():
    sc, pl = _planner("j2-single", **{"planner.objective": "j1+j2"})
    n0, n1, e0, e1 = sc.keep_in_box()
    # heading for the north edge, 110 m away, pulled by a very uncertain target beyond it
    bel = _belief([[n1 + 300.0, 250.0]], sigma=300.0)
    st = AircraftState(n=[n1 - 110.0], e=[250.0], chi=[0.0], roll=[0.0], alt=[120.0])
    kw = dict(speed=sc.uavs.speed_mps, roll_gain=sc.uavs.roll_gain, roll_limit=sc.uavs.roll_limit_rad)
    discarded = 0
    for k in range(12):
        own = OwnState(float(st.n[0]), float(st.e[0]), float(st.chi[0]), float(st.roll[0]), 120.0)
        team = _team(sc, bel, [[own.n, own.e]])
        plan = pl.plan(2.0 * k, own, [], bel, team)
        assert np.all(np.abs(plan.roll_cmds) <= sc.uavs.roll_limit_rad)
        assert plan.n_feasible > 0
        discarded += pl.candidates.shape[0] - plan.n_candidates
        for _ in range(20):
            st = step_aircraft(st, [plan.roll_cmds[0]], 0.1, **kw)
            assert n0 - 1.0 <= st.n[0] <= n1 + 1.0 and e0 - 1.0 <= st.e[0] <= e1 + 1.0
    assert discarded > 0                             # the rule was active


def test_keep_in_all_candidates_leave_turns_back():
    sc, pl = _planner("j2-single", **{"planner.objective": "j1"})
    n0, n1, e0, e1 = sc.keep_in_box()
    own = OwnState(n1 + 20.0, 250.0, 0.0, 0.0, 120.0)   # already outside, heading away
    plan = pl.plan(0.0, own, [], _belief([[0.0, 0.0]]), None)
    assert plan.n_feasible == 0 and np.all(np.abs(plan.roll_cmds) <= sc.uavs.roll_limit_rad)
    pred = predict_positions(own.n, own.e, own.chi, own.roll, pl.candidates, sc.planner.period_s,
                             speed=sc.uavs.speed_mps, roll_gain=sc.uavs.roll_gain,
                             roll_limit=sc.uavs.roll_limit_rad)
    final_out = pred.positions[:, -1, 0] - n1
    assert final_out[plan.candidate_index] <= final_out.min() + 1e-6   # ends least far outside


# ------------------------------------------------------------ (f) J1 sanity, cooperation


def test_j1_pointing_at_target_in_range_beats_pointing_away():
    sc, pl = _planner("j2-single", **OPEN_FIELD, **{"planner.objective": "j1"})
    own = OwnState(100.0, 100.0, 0.0, 0.0, 100.0)
    bel = _belief([[150.0, 120.0], [100.0, 1500.0]], sigma=[60.0, 60.0])
    team = Assignment.empty([1])
    m = sc.planner.horizon
    one = pl.candidates[:1]
    at_a = pl.score_candidates(own, [], bel, team, roll_cmds=one, gimbal=np.zeros((1, m), int))
    at_b = pl.score_candidates(own, [], bel, team, roll_cmds=one, gimbal=np.ones((1, m), int))
    assert at_a.j1[0] > at_b.j1[0] + 0.05
    assert np.all(at_a.j1_steps[0] > at_b.j1_steps[0])
    greedy = pl.score_candidates(own, [], bel, team, roll_cmds=one)
    assert list(greedy.gimbal[0]) == [0] * m and greedy.j1[0] == pytest.approx(at_a.j1[0])
    plan = pl.plan(0.0, own, [], bel, team)
    assert plan.gimbal_targets[0] == 0


def test_peer_watching_a_target_makes_gimbal_look_at_the_other():
    sc, pl = _planner("j2-single", **OPEN_FIELD, **{"planner.objective": "j1"})
    own = OwnState(100.0, 100.0, 0.0, 0.0, 100.0)
    # A (more uncertain) east, B west, too far apart for one field of view
    bel = _belief([[100.0, 180.0], [100.0, 20.0]], sigma=[80.0, 60.0])
    team = Assignment.empty([1])
    one = pl.candidates[:1]
    alone = pl.score_candidates(own, [], bel, team, roll_cmds=one)
    assert alone.gimbal[0, 0] == 0
    peer = _peer(2, (100.0, 200.0), 110.0, sc.planner.horizon, gimbal=0)   # right above A, looking at it
    helped = pl.score_candidates(own, [peer], bel, team, roll_cmds=one)
    assert helped.gimbal[0, 0] == 1
    assert helped.j1[0] > alone.j1[0]


def test_j1_matches_information_form_reference():
    """J1 of one candidate equals eqs 46-47 evaluated with 4x4 inverses (open field, target always in view)."""
    sc, pl = _planner("j2-single", **OPEN_FIELD, **{"planner.objective": "j1"})
    own = OwnState(0.0, 0.0, 0.3, 0.1, 100.0)
    bel = _belief([[60.0, 20.0]], sigma=40.0, vel=[[1.0, -2.0]])
    cand = pl.candidates[[37]]
    s = pl.score_candidates(own, [], bel, Assignment.empty([1]), roll_cmds=cand)
    m, S, T = sc.planner.horizon, pl.S, sc.planner.period_s
    pred = predict_positions(own.n, own.e, own.chi, own.roll, cand, T, T / (2 * S), speed=sc.uavs.speed_mps,
                             roll_gain=sc.uavs.roll_gain, roll_limit=sc.uavs.roll_limit_rad, substeps=2 * S)
    F, Q = transition(T), process_noise(T, sc.estimator.process_noise_q)
    x, P = bel.x[0], bel.P[0]
    E = np.zeros((4, 2))
    E[0, 0] = E[2, 1] = 1.0
    frames = sc.camera.rate_hz * T / S
    ref = []
    for k in range(m):
        P = F @ P @ F.T + Q
        info = np.zeros((2, 2))
        for j in range(S):
            tau = (k + (j + 0.5) / S) * T
            tgt = transition(tau) @ x
            p_uav = np.array([*pred.sub_positions[0, k, 2 * j], -own.alt])
            info += frames * position_information(tgt[[0, 2]], p_uav, sc.camera.noise_rad)
        P = np.linalg.inv(np.linalg.inv(P) + E @ info @ E.T)
        ref.append(-np.trace(P[np.ix_([0, 2], [0, 2])]) / (2 * 40.0 ** 2))
    assert np.allclose(s.j1_steps[0], ref, rtol=1e-9)


def test_exhaustive_gimbal_never_worse_than_greedy():
    sc, pl = _planner("j2-single", **OPEN_FIELD, **{"planner.objective": "j1"})
    own = OwnState(100.0, 100.0, 0.5, 0.0, 100.0)
    bel = _belief([[150.0, 170.0], [60.0, 40.0], [170.0, 60.0], [200.0, 200.0]], sigma=[70.0, 50.0, 40.0, 90.0])
    team = _team(sc, bel, [[own.n, own.e]])
    g = pl.score_candidates(own, [], bel, team)
    e = pl.score_candidates(own, [], bel, team, gimbal_search="exhaustive")
    assert e.gimbal_search == "exhaustive" and g.gimbal_search == "greedy"
    assert np.all(e.j1 >= g.j1 - 1e-12)
    # a fixed sequence equal to the exhaustive choice reproduces its J1
    f = pl.score_candidates(own, [], bel, team, gimbal=e.gimbal)
    assert np.allclose(f.j1, e.j1, rtol=1e-12)


# ------------------------------------------------------------ robustness


def _valid(plan, sc):
    assert plan.roll_cmds.shape == (sc.planner.horizon,)
    assert np.all(np.isfinite(plan.roll_cmds)) and np.all(np.abs(plan.roll_cmds) <= sc.uavs.roll_limit_rad)
    assert plan.gimbal_targets.shape == (sc.planner.horizon,)
    assert plan.gimbal_points_ne.shape == (sc.planner.horizon, 2) and np.all(np.isfinite(plan.gimbal_points_ne))


def test_robust_to_missing_and_bad_inputs():
    sc, pl = _planner("urban-5x9")
    own = OwnState(250.0, 250.0, 1.0, 0.2, 120.0)
    empty = pl.plan(0.0, own, [], TargetBelief.empty(), None)
    _valid(empty, sc)
    assert empty.candidate_index == 0 and empty.j1 == 0.0 and list(empty.gimbal_targets) == [-1] * 3
    nan = _belief([[100.0, 100.0], [300.0, 300.0]])
    nan.x[0, 0] = np.nan
    nan.P[1, 2, 2] = -1.0                      # not positive definite: ignored too
    p = pl.plan(0.0, own, [], nan, _team(sc, nan, [[250, 250]]))
    _valid(p, sc)
    assert p.candidate_index == 0
    bad_len = TargetBelief(np.arange(3), np.zeros((2, 4)), np.zeros((3, 4, 4)))
    _valid(pl.plan(0.0, own, [], bad_len, None), sc)
    for bad_own in (OwnState(np.nan, 0.0, 0.0, 0.0, 100.0), OwnState(0.0, 0.0, 0.0, np.inf, 100.0)):
        fb = pl.plan(0.0, bad_own, [], _belief([[0.0, 0.0]]), None)
        _valid(fb, sc)
        assert fb.gimbal_search == "fallback"
    bad_peer = _peer(2, (np.nan, 0.0), 100.0, 3)
    _valid(pl.plan(0.0, own, [bad_peer], _belief([[260.0, 240.0]]), None), sc)
    assert pl.failures == 0


def test_every_link_down_gives_no_information_and_first_candidate():
    sc, pl = _planner("urban-5x9", **{"channel.tx_power_w": 1e-9, "planner.objective": "j1"})
    own = OwnState(250.0, 250.0, 0.0, 0.0, 120.0)
    bel = _belief([[260.0, 250.0]], sigma=50.0)
    s = pl.score_candidates(own, [], bel, None)
    assert np.ptp(s.score) <= 1e-12 * abs(s.score[0])
    assert pl.plan(0.0, own, [], bel, None).candidate_index == 0


def test_plan_is_deterministic():
    sc, pl = _planner("urban-5x9")
    rng = np.random.default_rng(3)
    bel = _belief(rng.uniform(0, 500, (9, 2)), sigma=rng.uniform(5, 120, 9))
    uav = rng.uniform(0, 500, (5, 2))
    team = _team(sc, bel, uav, uav_ids=range(1, 6))
    peers = [_peer(j + 1, uav[j], 120.0 + 10 * j, 3, gimbal=j) for j in range(1, 5)]
    own = OwnState(float(uav[0, 0]), float(uav[0, 1]), 0.4, 0.0, 110.0)
    a = pl.plan(10.0, own, peers, bel, team)
    b = pl.plan(10.0, own, peers, bel, team)
    assert a.candidate_index == b.candidate_index and a.score == b.score
    assert np.array_equal(a.gimbal_targets, b.gimbal_targets)
    _valid(a, sc)


# ------------------------------------------------------------ consistency of the tree evaluation


def test_scoring_a_subset_equals_scoring_the_full_set():
    """Shared-prefix evaluation (the full candidate tree) equals scoring any subset on its own."""
    sc, pl = _planner("urban-5x9")
    rng = np.random.default_rng(11)
    bel = _belief(250 + rng.uniform(-150, 150, (6, 2)), sigma=rng.uniform(10, 90, 6), vel=rng.normal(0, 2, (6, 2)))
    team = _team(sc, bel, [[250.0, 250.0], [100.0, 400.0]], uav_ids=(1, 2))
    peers = [_peer(2, (100.0, 400.0), 130.0, 3, gimbal=2)]
    own = OwnState(250.0, 250.0, 2.0, -0.1, 120.0)
    full = pl.score_candidates(own, peers, bel, team)
    pick = rng.permutation(pl.candidates.shape[0])[:17]
    part = pl.score_candidates(own, peers, bel, team, roll_cmds=pl.candidates[pick])
    where = {int(c): i for i, c in enumerate(full.index)}
    for i, c in enumerate(pick[part.index]):
        assert part.score[i] == pytest.approx(full.score[where[int(c)]], rel=1e-12, abs=1e-15)
        assert np.array_equal(part.gimbal[i], full.gimbal[where[int(c)]])


def test_peer_forecast_with_other_sampling_is_used():
    sc, pl = _planner("j2-single", **OPEN_FIELD, **{"planner.objective": "j1"})
    own = OwnState(100.0, 100.0, 0.0, 0.0, 100.0)
    bel = _belief([[100.0, 180.0]], sigma=80.0)
    one = pl.candidates[:1]
    base = pl.score_candidates(own, [], bel, None, roll_cmds=one, gimbal=np.ones((1, 3), int))  # no option 1: clipped
    p = _peer(2, (100.0, 200.0), 110.0, 3, S=5, gimbal=0)
    other = pl.score_candidates(own, [p], bel, None, roll_cmds=one)
    assert other.j1[0] > base.j1[0]


# ------------------------------------------------------------ Scenario I closed loop


def _scenario_one(objective: str, periods: int = 30):
    """Scenario I cases 1-2 (thesis, section 5.1) closed loop, covariance only.

    One UAV from [0, 0] heading north, a static target at [400, 400] out of
    sensing range, prior std 100 m.  Each period the UAV flies the first
    planned roll; one bearing per camera frame (10 Hz) is fused in
    information form whenever the target is in slant range and in line of
    sight (the gimbal on the target), between 0.1 s filter predictions.
    """
    sc, pl = _planner("j2-single", **{"planner.objective": objective})
    city = pl.city
    target = np.array([400.0, 400.0])
    x = np.array([target[0], 0.0, target[1], 0.0])
    P = np.diag([1e4, 25.0, 1e4, 25.0])
    alt = city.max_height + sc.uavs.altitude_clearance_m
    st = AircraftState(n=[0.0], e=[0.0], chi=[0.0], roll=[0.0], alt=[alt])
    kw = dict(speed=sc.uavs.speed_mps, roll_gain=sc.uavs.roll_gain, roll_limit=sc.uavs.roll_limit_rad)
    F, Q = transition(0.1), process_noise(0.1, sc.estimator.process_noise_q)
    E = np.zeros((4, 2))
    E[0, 0] = E[2, 1] = 1.0
    from cotrack.world import line_of_sight
    log = []
    for k in range(periods):
        own = OwnState(float(st.n[0]), float(st.e[0]), float(st.chi[0]), float(st.roll[0]), alt)
        bel = TargetBelief(np.array([0]), x[None], P[None])
        team = _team(sc, bel, [[own.n, own.e]])
        plan = pl.plan(2.0 * k, own, [], bel, team)
        seen = 0
        for _ in range(20):
            st = step_aircraft(st, [plan.roll_cmds[0]], 0.1, **kw)
            P = F @ P @ F.T + Q
            p_uav = st.p_ned[0]
            slant = np.linalg.norm(np.append(target, 0.0) - p_uav)
            if slant <= sc.camera.range_m and line_of_sight(city, p_uav, np.append(target, 0.0)):
                I = position_information(target, p_uav, sc.camera.noise_rad)
                P = np.linalg.inv(np.linalg.inv(P) + E @ I @ E.T)
                seen += 1
        d = math.hypot(st.n[0] - target[0], st.e[0] - target[1])
        log.append((plan.candidate_index, plan.w2, d, seen, math.sqrt(math.sqrt(np.linalg.det(P[np.ix_([0, 2], [0, 2])])))))
    return log


def test_scenario_one_j1_circles_j1_j2_reaches_target():
    j1 = _scenario_one("j1")
    assert all(c == 0 for c, *_ in j1)                  # always the first input: it circles
    assert sum(s for *_, s, _ in j1) == 0 and min(d for _, _, d, _, _ in j1) > 300.0
    assert j1[-1][4] > j1[0][4]                          # uncertainty only grows
    j12 = _scenario_one("j1+j2")
    assert j12[0][1] > 0.5                               # w2 high at the start
    first = next(k for k, (*_, s, _) in enumerate(j12) if s > 0)
    assert first * 2.0 < 40.0                            # measurements within 40 s
    assert min(x for *_, x in j12) < 5.0                 # the target is then tracked to a few metres
    assert any(w2 == 0.0 for _, w2, *_ in j12[first + 1:first + 4])  # and w2 falls to 0 (thesis Figure 15)


def test_building_in_the_way_gives_no_information():
    """alpha includes the line of sight: a target in range behind a building adds nothing (eq 47)."""
    tall = {"map.building_height_m": [70.0, 70.0], "planner.objective": "j1"}
    sc, pl = _planner("j2-single", **tall)
    _, open_pl = _planner("j2-single", **OPEN_FIELD, **{"planner.objective": "j1"})
    own = OwnState(150.0, 150.0, math.pi / 2, 0.0, 80.0)       # over a block, 80 m up
    bel = _belief([[200.0, 300.0]], sigma=50.0)                 # an intersection 177 m away, in range
    one = pl.candidates[62:63]                                 # wings level
    S, T = pl.S, sc.planner.period_s
    pred = predict_positions(own.n, own.e, own.chi, own.roll, one, T, T / (2 * S), speed=sc.uavs.speed_mps,
                             roll_gain=sc.uavs.roll_gain, roll_limit=sc.uavs.roll_limit_rad, substeps=2 * S)
    from cotrack.world import line_of_sight
    pts = np.column_stack([pred.sub_positions[0, 0, 0::2], np.full(S, -own.alt)])
    assert np.all(np.linalg.norm(pts - [200.0, 300.0, 0.0], axis=1) <= sc.camera.range_m)
    assert not line_of_sight(pl.city, pts, np.array([200.0, 300.0, 0.0])).any()
    blocked = pl.score_candidates(own, [], bel, None, roll_cmds=one)
    seen = open_pl.score_candidates(own, [], bel, None, roll_cmds=one)
    F, Q = transition(T), process_noise(T, sc.estimator.process_noise_q)
    Pp = F @ bel.P[0] @ F.T + Q
    prior_only = -(Pp[0, 0] + Pp[2, 2]) / (bel.P[0, 0, 0] + bel.P[0, 2, 2])
    assert blocked.j1_steps[0, 0] == pytest.approx(prior_only, rel=1e-12)
    assert seen.j1_steps[0, 0] > 0.5 * prior_only                # in the open it would see it


# ------------------------------------------------------------ road search cells


def test_road_cells_neighbourhood_equals_the_dense_comparison_and_scales_to_a_large_city():
    """The search window's cell pairs come from a k-d tree: the same pairs as comparing every
    distance (500 m city), a column-stochastic one-period motion, and a 5 km city (51,000 cells,
    19 GiB as a dense distance matrix) built as a sparse neighbourhood of a few entries per cell."""
    from uav_agent import planner as P

    c = P._road_cells.__wrapped__(500.0, 100.0, P.SEARCH_CELL_M, P.SEARCH_WINDOW_M)
    d = np.hypot(c.pos[:, None, 0] - c.pos[None, :, 0], c.pos[:, None, 1] - c.pos[None, :, 1])
    dense = d <= P.SEARCH_WINDOW_M
    assert np.array_equal(c.near.toarray() != 0, dense) and c.near.has_sorted_indices
    assert np.allclose(np.asarray(c.advance.sum(axis=0)).ravel(), 1.0)
    big = P._road_cells.__wrapped__(5000.0, 100.0, P.SEARCH_CELL_M, P.SEARCH_WINDOW_M)
    n = big.pos.shape[0]
    assert n == 51_000 and big.near.nnz < 20 * n
    assert big.near.diagonal().all() and (big.near != big.near.T).nnz == 0


def test_road_search_histogram_spreads_like_road_targets_of_unknown_speed(monkeypatch):
    """4,000 road targets (cotrack.world.RoadTargets) leave one intersection in random directions at
    speeds uniform in 2-5 m/s; after 60 s the search histogram started there is their distribution:
    half the L1 distance of one middle speed class, whose walk spreads by its randomness alone and
    piles its mass at 3.5 m/s (more mass at the truths than they have: over-confident)."""
    from scipy.spatial import cKDTree

    from cotrack.estimation import RoadGrid
    from cotrack.world import RoadTargets, build_city
    from uav_agent import planner as P

    s = load_scenario("urban-2x3")
    grid = RoadGrid.from_scenario(s)
    rng = np.random.default_rng(1)
    n, start, T = 4000, np.array([300.0, 300.0]), 60.0
    ways = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])[rng.integers(0, 4, n)]
    truth = RoadTargets(build_city(s.map, np.random.default_rng(0)), "roads", np.repeat(start[None], n, 0),
                        rng.uniform(2.0, 5.0, n), ways)
    for _ in range(int(T / 0.5)):
        truth.step(0.5, rng)
    out = {}
    for k in (1, P.SEARCH_SPEED_CLASSES):
        monkeypatch.setattr(P, "SEARCH_SPEED_CLASSES", k)
        rs = P.RoadSearch(grid, (2.0, 5.0), 2.0)
        c = rs.cells
        assert rs.speeds.size == k
        prob = np.zeros((2 * c.pos.shape[0], k))
        for i in np.flatnonzero(np.hypot(*(c.pos - start).T) < 6.0):  # the cells at the start, leaving it
            prob[2 * i + (0 if c.pos[i, c.axis[i]] > start[c.axis[i]] else 1)] = 1.0
        prob = rs.move(prob / prob.sum(), int(T / 2.0))
        assert prob.sum() == pytest.approx(1.0)
        p = prob.reshape(-1, 2, k).sum(axis=(1, 2))
        at = cKDTree(c.pos).query(truth.pos)[1]
        q = np.bincount(at, minlength=p.size) / n
        out[k] = (np.abs(p - q).sum(), (c.near @ p)[at].mean() / (c.near @ q)[at].mean())
    (l1_one, conf_one), (l1, conf) = out[1], out[P.SEARCH_SPEED_CLASSES]
    assert l1 < 0.4 and l1 < 0.5 * l1_one, out
    assert abs(conf - 1.0) < 0.1 < conf_one - 1.0, out


# ------------------------------------------------------------ eq 49 weights, eq 47 field of view, eq 51 floor


def test_score_weighs_j1_by_one_minus_w2():
    """Eq 49 with w1 = 1 - w2: the candidate order is that of (1 - w2) J1 + w2 J2, which differs from
    J1 + w2 J2 (a mutation the closed-loop tests let through) on this geometry."""
    sc, pl = _planner(**OPEN_FIELD, **{"planner.objective": "j1+j2", "keep_in.margin_m": 600.0})
    bel = _belief([[60.0, 20.0], [400.0, -400.0]], sigma=[40.0, 100.0])
    own = OwnState(0.0, 0.0, 0.0, 0.0, 120.0)
    team = _team(sc, bel, [[0.0, 0.0]])
    s = pl.score_candidates(own, [], bel, team)
    assert 0.0 < s.w2 < 1.0 and np.ptp(s.j1) > 0.0 and np.ptp(s.j2) > 0.0
    assert np.allclose(s.score, (1.0 - s.w2) * s.j1 + s.w2 * s.j2, rtol=1e-12, atol=1e-12)
    assert not np.allclose(s.score, s.j1 + s.w2 * s.j2)


def test_alpha_needs_the_target_inside_the_field_of_view_cone():
    """Eq 47's alpha: a target in range and in line of sight but outside the camera's cone gives no
    information. Gimbal fixed at target 0: target 1, 36 deg off the axis, is outside a 50 deg camera's
    cone (half-angle 25 deg; a cone of twice the angle would hold it) and inside a 170 deg camera's,
    which gains from it."""
    over = {**OPEN_FIELD, "planner.objective": "j1"}
    own = OwnState(0.0, 0.0, 0.0, 0.0, 100.0)
    bel = _belief([[150.0, 0.0], [150.0, 130.0]], sigma=[60.0, 60.0])
    team = Assignment.empty([1])
    out = []
    for fov in (50.0, 170.0):
        _, pl = _planner("j2-single", **over, **{"camera.fov_deg": fov, "camera.range_m": 400.0})
        one = pl.candidates[:1]
        alone = pl.score_candidates(own, [], _belief([[150.0, 0.0]], sigma=60.0), team, roll_cmds=one,
                                    gimbal=np.zeros((1, pl.m), int))
        both = pl.score_candidates(own, [], bel, team, roll_cmds=one, gimbal=np.zeros((1, pl.m), int))
        # J1n is relative to the total uncertainty now, so compare the information gathered on target 0
        out.append((alone, both))
    (a50, b50), (a170, b170) = out
    assert b50.option_targets[0] == 0 and b170.option_targets[0] == 0
    gain_narrow = b50.j1[0] - (-pl.m)  # -m: nothing learnt about either target
    gain_wide = b170.j1[0] - (-pl.m)
    assert gain_wide > gain_narrow * 1.05  # the wide cone also sees target 1


def test_j2_is_floored_at_the_turn_radius():
    """Eq 51 normalised: J2n_k = D0 / max(D_k, r_turn) with D0 = max(D_now, r_turn). Starting on top of
    the goal (D_now = 0), every candidate's J2n_k is at most 1, and equals 1 for a step that ends
    within a turn radius of it: no reward for trying to close in below the tightest turn."""
    sc, pl = _planner(**{"planner.objective": "j1+j2", "keep_in.margin_m": 600.0})
    bel = _belief([[0.0, 0.0]], sigma=100.0)
    own = OwnState(0.0, 0.0, 0.0, 0.0, 120.0)
    team = _team(sc, bel, [[0.0, 0.0]])
    s = pl.score_candidates(own, [], bel, team)
    d = np.hypot(s.ends_ne[..., 0], s.ends_ne[..., 1])
    assert s.w2 > 0.0 and pl.r_turn == pytest.approx(39.7, abs=0.1)
    expected = pl.r_turn / np.maximum(d, pl.r_turn)
    assert np.allclose(s.j2, expected.sum(axis=1), rtol=1e-12)
    assert np.all(s.j2 <= pl.m + 1e-12) and np.isclose(s.j2.max(), expected.sum(axis=1).max())
    assert (d < pl.r_turn).any()  # some steps end inside the floor, where J2n_k is exactly 1
