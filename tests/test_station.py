"""Tests of the ground station (gcs/station.py) and the gcs service core (gcs/core.py)."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
from scipy import stats

from cotrack import nodes, worldgen
from cotrack.config import load_scenario
from cotrack.estimation import Bearing, TrackEstimator, predict_arrays, predict_roads, road_grid
from cotrack.geometry import los_az_el
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from gcs.core import GcsCore
from sim_bridge.__main__ import SimService
from gcs.radio import STATION
from gcs.station import (
    FIM_DEFINITION,
    UNCERTAINTY_DEFINITION,
    Station,
    _predict_each,
    nees,
    position_information_trace,
    uncertainty_m,
)

D = load_dialect()
SIGMA = math.radians(5.0)
VEL = np.array([2.0, 1.0])  # every target's true velocity [v_n, v_e]


def _scenario(**changes):
    return load_scenario("urban-2x3").replace(**changes)


def _truth(initial, t: float) -> np.ndarray:
    """True ``(T, 4)`` states ``[n, v_n, e, v_e]``: straight lines from the initial positions."""
    p = np.asarray(initial.targets.pos) + VEL * t
    return np.column_stack([p[:, 0], np.full(len(p), VEL[0]), p[:, 1], np.full(len(p), VEL[1])])


def _uav_pos(u: int, t: float) -> np.ndarray:
    """UAV ``u`` circling the city centre (radius 200 m, 15 m/s) at its own altitude."""
    w = 15.0 / 200.0
    a = w * t + u * math.pi
    return np.array([250.0 + 200.0 * math.cos(a), 250.0 + 200.0 * math.sin(a), -100.0 - 10.0 * u])


def _frames(initial, t_end: float, rng, uavs=(1, 2), rate_hz: float = 10.0):
    """Per frame ``(t, uav, p, ids, az, el)`` of noisy bearings to every target."""
    out = []
    ids = np.asarray(initial.target_ids)
    for k in range(1, int(round(t_end * rate_hz)) + 1):
        t = k / rate_hz
        x = _truth(initial, t)
        tgt = np.column_stack([x[:, 0], x[:, 2], np.zeros(len(x))])
        for u in uavs:
            p = _uav_pos(u, t)
            az, el = los_az_el(p, tgt)
            out.append((t, u, p, ids, az + rng.normal(0, SIGMA, az.shape), el + rng.normal(0, SIGMA, el.shape)))
    return out


def _bearing_msgs(frame):
    t, u, p, ids, az, el = frame
    msgs = codec.bearing_messages(D, int(round(t * 1e6)), codec.VEHICLE_SYSID(u), p, SIGMA, ids, az, el)
    return [nodes.stamp(m, codec.AGENT_SYSID(u), codec.AGENT_COMPID) for m in msgs]


def _direct(scenario, initial, frames) -> TrackEstimator:
    """A TrackEstimator fed every bearing in time order, initialised as the agents do."""
    est = TrackEstimator(scenario.estimator, 0.0, roads=road_grid(scenario))
    for tid, ne in zip(initial.target_ids, initial.targets.pos):
        est.init_from_prior(int(tid), ne, t=0.0)
    for t, u, p, ids, az, el in frames:
        est.ingest([Bearing(t, u, p, float(a), float(e), SIGMA, int(i)) for i, a, e in zip(ids, az, el)])
    return est


def _truth_msg(initial, t: float):
    x = _truth(initial, t)
    msgs = codec.truth_messages(D, int(round(t * 1e6)), initial.target_ids, x[:, ::2], x[:, 1::2])
    return [nodes.stamp(m, codec.SIM_SYSID, codec.SIM_COMPID) for m in msgs]


def _position_msg(u: int, t: float, compid: int = codec.SIM_COMPID):
    """UAV ``u``'s position at ``t``: the truth feed's (the simulator's component), or its telemetry (``compid`` 1)."""
    p = _uav_pos(u, t)
    m = D.MAVLink_local_position_ned_message(int(t * 1000), p[0], p[1], p[2], 0.0, 0.0, 0.0)
    return nodes.stamp(m, codec.VEHICLE_SYSID(u), compid)


def _assert_same_estimates(a: dict, b: dict, t: float) -> None:
    assert set(a) == set(b)
    for tid in a:
        np.testing.assert_allclose(a[tid][0], b[tid][0], rtol=1e-7, atol=1e-6, err_msg=f"x of {tid} at {t}")
        np.testing.assert_allclose(a[tid][1], b[tid][1], rtol=1e-7, atol=1e-6, err_msg=f"P of {tid} at {t}")


# ---------------------------------------------------------------- definitions


def test_uncertainty_is_sqrt_of_largest_position_eigenvalue():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(200, 4, 4))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(4)
    want = np.sqrt(np.linalg.eigvalsh(P[:, ::2, ::2])[:, -1])
    np.testing.assert_allclose(uncertainty_m(P), want, rtol=1e-10)
    # velocity entries do not matter; a diagonal position block gives its largest std
    Q = np.diag([9.0, 1e6, 16.0, 1e6])
    assert uncertainty_m(Q) == pytest.approx(4.0)
    assert "largest eigenvalue" in UNCERTAINTY_DEFINITION and "2x2" in UNCERTAINTY_DEFINITION


def test_position_information_trace_is_marginal_information():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(50, 4, 4))
    P = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(4)
    want = np.trace(np.linalg.inv(P[:, ::2, ::2]), axis1=1, axis2=2)
    np.testing.assert_allclose(position_information_trace(P), want, rtol=1e-9)
    assert "position covariance" in FIM_DEFINITION


def test_nees_of_consistent_errors_is_chi2_with_4_dof():
    rng = np.random.default_rng(2)
    n = 20000
    A = rng.normal(size=(n, 4, 4))
    P = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(4)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.normal(size=(n, 4)))
    v = nees(e, P, np.zeros((n, 4)))
    assert abs(v.mean() - 4.0) <= 4.0 * math.sqrt(2 * 4 / n)
    assert stats.kstest(v, stats.chi2(4).cdf).pvalue > 1e-3
    assert np.isnan(nees(np.full(4, np.nan), np.eye(4), np.zeros(4)))


def test_predict_each_matches_predict_arrays():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 4, 4))
    P = A @ A.transpose(0, 2, 1) + np.eye(4)
    x = rng.normal(size=(6, 4))
    dt = np.array([0.0, 0.1, 0.5, 1.0, 2.0, 7.3])
    xp, Pp = _predict_each(x, P, dt, 2.5)
    for k in range(6):
        xa, Pa = predict_arrays(x[k:k + 1], P[k:k + 1], dt[k], 2.5)
        np.testing.assert_allclose(xp[k], xa[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Pp[k], Pa[0], rtol=1e-12, atol=1e-9)


# --------------------------------------------------------------------- fusion


def test_station_with_every_bearing_reproduces_a_direct_estimator():
    s = _scenario()
    initial = worldgen.initial_conditions(s)
    frames = _frames(initial, 12.0, np.random.default_rng(4))
    station = Station(s, initial)
    msgs = [m for f in frames for m in _bearing_msgs(f)]
    # Out of order by up to ~0.5 s (inside the 3 s late window): the history re-run absorbs it.
    rng = np.random.default_rng(5)
    order = np.argsort(np.arange(len(msgs)) + rng.uniform(0, 10, len(msgs)))
    now = 0.0  # the station's clock: the newest stamp heard so far (a bearing from the future is refused)
    for k in order:
        now = max(now, msgs[k].time_usec * 1e-6)
        station.deliver(msgs[k], now)
    direct = _direct(s, initial, frames)
    assert station.estimator.accepted == direct.accepted == sum(len(f[3]) for f in frames)
    for t in (10.0, 12.0, 15.0):
        _assert_same_estimates(station.estimate(t), direct.estimate(t), t)
    # and the filter has learned something: well below the 100 m prior
    assert max(uncertainty_m(P) for _, P in station.estimate(12.0).values()) < 30.0


def test_failure_detected_when_no_bearing_arrives():
    # the constant-velocity model's closed form below: the road-aware prediction off
    s = _scenario(**{"mission.failure_uncertainty_m": 110.0, "mission.duration_s": 15.0,
                     "estimator.road_aware": False})
    initial = worldgen.initial_conditions(s)
    station = Station(s, initial)
    times = np.round(np.arange(1, 151) * 0.1, 10)
    for t in times:
        for m in _truth_msg(initial, t):
            station.observe(m, t)
        station.tick(t)
    # Prediction only: P_pos(t) = s0^2 + sv^2 t^2 + q t^3 / 3 on each axis (eqs 7-8, no bearing).
    e = s.estimator
    var = e.init_sigma_pos_m ** 2 + e.init_sigma_vel_mps ** 2 * times ** 2 + e.process_noise_q * times ** 3 / 3
    expect = times[np.argmax(np.sqrt(var) > 110.0)]
    summary = station.summary()
    assert summary["success"] is False
    assert summary["failure_time_s"] == pytest.approx(expect)
    assert summary["max_uncertainty_m"] == pytest.approx(math.sqrt(var[-1]), rel=1e-9)
    ts = station.time_series()
    assert np.all(np.diff(ts["uncertainty_m"], axis=0) > 0)  # only grows without bearings
    # the same mission with a generous threshold succeeds
    ok = Station(s.replace(**{"mission.failure_uncertainty_m": 500.0}), initial)
    for t in times:
        for m in _truth_msg(initial, t):
            ok.observe(m, t)
    assert ok.summary()["success"] is True and ok.summary()["failure_time_s"] is None


def test_cumulative_fim_is_monotone_and_sums_position_information():
    s = _scenario()
    initial = worldgen.initial_conditions(s)
    frames = _frames(initial, 10.0, np.random.default_rng(6))
    station = Station(s, initial)
    by_t: dict[float, list] = {}
    for f in frames:
        by_t.setdefault(f[0], []).extend(_bearing_msgs(f))
    fim_no_bearing = Station(s, initial)
    for t in sorted(by_t):
        for m in by_t[t]:
            station.deliver(m, t)
        station.tick(t)
        fim_no_bearing.tick(t)
    ts = station.time_series()
    fim = ts["fim_trace_cumulative"]
    period = s.planner.period_s
    np.testing.assert_allclose(ts["fim_t"], period * np.arange(1, len(fim) + 1))
    assert len(fim) == 5 and np.all(np.diff(fim) >= 0.0)
    # the last increment is sum over targets of trace(P_pos^-1) of the estimate at t = 10 s
    want = sum(np.trace(np.linalg.inv(P[::2, ::2])) for _, P in station.estimate(10.0).values())
    assert fim[-1] - fim[-2] == pytest.approx(want, rel=1e-9)
    # bearings add information: far more than prediction alone
    assert station.fim_trace_cumulative > 10.0 * fim_no_bearing.fim_trace_cumulative


def test_summary_keys_and_json():
    s = _scenario()
    initial = worldgen.initial_conditions(s)
    station = Station(s, initial)
    empty = station.summary()  # nothing happened yet: still JSON-safe
    json.dumps(empty, allow_nan=False)
    frames = _frames(initial, 4.0, np.random.default_rng(7))
    for f in frames:
        for m in _bearing_msgs(f):
            station.deliver(m, f[0])
    for k in range(1, 41):
        t = 0.1 * k
        for m in _truth_msg(initial, t):
            station.observe(m, t)
        station.tick(t)
        station.record_links(t, {1: 0.5, 2: 0.25}, {1: 0.5, 2: None})
    # one agent's own estimate, equal to the truth: zero error for the agents
    x = _truth(initial, 4.0)
    for j, tid in enumerate(initial.target_ids):
        msg = codec.estimate_message(D, 4_000_000, codec.AGENT_SYSID(1), int(tid), x[j], np.eye(4), 1)
        assert station.observe(msg, 4.0)
    for m in _truth_msg(initial, 4.0):
        station.observe(m, 4.0)
    summ = station.summary()
    for key in ("success", "failure_time_s", "uncertainty_definition", "max_uncertainty_m", "per_target",
                "rmse_m", "nees_mean", "agents", "link_probability", "delivery_ratio",
                "fim_trace_cumulative"):
        assert key in summ
    for key in ("success", "failure_time_s", "max_uncertainty_m", "per_target", "rmse_m", "nees_mean"):
        assert key in summ["agents"]
    assert set(summ["per_target"]) == {int(i) for i in initial.target_ids}
    for v in summ["per_target"].values():
        assert set(v) == {"max_uncertainty_m", "final_uncertainty_m", "rmse_m"}
    assert summ["uncertainty_definition"] == UNCERTAINTY_DEFINITION
    assert summ["link_probability"] == {1: 0.5, 2: 0.25}
    assert summ["delivery_ratio"] == {1: 0.5, 2: None}
    assert summ["agents"]["rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert summ["agents"]["max_uncertainty_m"] == pytest.approx(1.0)
    assert summ["success"] is True and summ["fim_trace_cumulative"] > 0
    json.dumps(summ, allow_nan=False)


# ------------------------------------------------------------------ GcsCore


def _core(**changes):
    s = _scenario(**{"channel.lossless": True, **changes})
    initial = worldgen.initial_conditions(s)
    return s, initial, GcsCore(s, initial, np.random.default_rng(8))


def test_core_relays_an_agent_bearing_to_the_others_and_the_station_never_back():
    s, initial, core = _core()
    core.tick(0.0)
    for u in (1, 2):
        assert core.handle(_position_msg(u, 0.1), 0.1) == []
    frame = _frames(initial, 0.1, np.random.default_rng(9), uavs=(1,))[0]
    (msg,) = _bearing_msgs(frame)
    assert core.handle(msg, 0.1) == []  # the radio holds it for its latency
    out = core.tick(0.5)
    relayed = [o for o in out if o.msg is msg]
    assert [o.dest for o in relayed] == [nodes.agent(2)]
    assert relayed[0].msg.get_srcSystem() == codec.AGENT_SYSID(1)  # the sender's header is kept
    assert core.station.received["COTRACK_BEARING"] == 1
    assert core.station.estimator.accepted == len(frame[3])
    # delivered once: later ticks hand it to nobody, and never to its sender
    assert all(o.msg is not msg for o in core.tick(1.0) + core.tick(5.0))
    assert core.radio.flow_counts.get((1, 1)) is None


def test_core_station_matches_direct_estimator_over_a_lossless_radio():
    s, initial, core = _core(**{"channel.jitter_s": 0.05})
    frames = _frames(initial, 8.0, np.random.default_rng(10))
    by_t: dict[float, list] = {}
    for f in frames:
        by_t.setdefault(f[0], []).extend(_bearing_msgs(f))
    dests: Counter = Counter()
    status: list = []
    for t in sorted(by_t):
        for u in (1, 2):
            core.handle(_position_msg(u, t), t)
        for m in _truth_msg(initial, t):
            core.handle(m, t)
        for m in by_t[t]:
            core.handle(m, t)
        for o in core.tick(t):
            dests[o.dest] += 1
            if o.dest == nodes.GROUND and o.msg.get_type() == "COTRACK_LINK_STATUS":
                status.append(o.msg)
    for o in core.tick(10.0):
        dests[o.dest] += 1
    n_msgs = sum(len(v) for v in by_t.values())
    # each agent receives every message of the other one, exactly once
    assert dests[nodes.agent(1)] == dests[nodes.agent(2)] == n_msgs // 2
    direct = _direct(s, initial, frames)
    _assert_same_estimates(core.station.estimate(8.0), direct.estimate(8.0), 8.0)
    # 1 Hz link reports, stamped by the ground station, lossless: P = 1, everything delivered
    assert len(status) == 2 * 8
    assert all(m.get_srcSystem() == codec.GCS_SYSID for m in status)
    assert all(m.link_probability == 1.0 for m in status)
    summ = core.summary()
    assert summ["delivery_ratio"] == {1: 1.0, 2: 1.0}
    assert summ["link_probability"] == {1: 1.0, 2: 1.0}
    json.dumps(summ, allow_nan=False)
    assert not core.rejected


def test_core_lossy_radio_drops_far_uav_packets_at_the_path_rate():
    s, initial, core = _core(**{"channel.lossless": False})
    far = {1: np.array([480.0, 250.0, -100.0]), 2: np.array([490.0, 400.0, -110.0])}
    for u, p in far.items():
        m = D.MAVLink_local_position_ned_message(0, *p, 0.0, 0.0, 0.0)
        core.handle(nodes.stamp(m, u, codec.SIM_COMPID), 0.0)
    frame = _frames(initial, 0.1, np.random.default_rng(11), uavs=(1,))[0]
    n = 1500
    for k in range(n):
        (msg,) = _bearing_msgs(frame)
        core.handle(msg, 0.0)
    core.tick(1.0)
    p = core.radio.link_probability(1)
    got = core.station.received["COTRACK_BEARING"]
    assert abs(got / n - p) <= 4.0 * math.sqrt(p * (1 - p) / n)
    assert core.radio.path_to_station(1)[-1] == STATION


def test_core_counts_malformed_input_and_never_raises():
    s, initial, core = _core()
    bad_data = D.MAVLink_bad_data(b"\x00\x01", "invalid MAVLink CRC")
    broken = _bearing_msgs(_frames(initial, 0.1, np.random.default_rng(12), uavs=(1,))[0])[0]
    broken.count = "many"  # unreadable field
    no_header = D.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)  # source system 0
    stranger = nodes.stamp(D.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)
    ghost_agent = nodes.stamp(D.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), codec.AGENT_SYSID(7), 191)
    nan_pos = nodes.stamp(D.MAVLink_local_position_ned_message(0, math.nan, 0, 0, 0, 0, 0), 1, 1)
    for u in (1, 2):
        core.handle(_position_msg(u, 0.1), 0.1)
    for m in (None, object(), "text", bad_data, no_header, stranger, ghost_agent, nan_pos):
        assert core.handle(m, 0.1) == []
    assert core.handle(broken, 0.1) == []  # relayed as is: the radio does not read payloads
    out = core.tick(1.0)
    assert [o.dest for o in out if o.msg is broken] == [nodes.agent(2)]
    assert core.rejected == Counter({"malformed": 3, "unknown_source": 2, "bad_data": 1,
                                     "unknown_uav": 1, "bad_position": 1})
    # the station refuses the unreadable bearing batch without fusing any of it
    assert core.station.rejected["malformed_bearing"] == 1 and core.station.estimator.accepted == 0
    assert core.tick("not a time") == [] and core.rejected["internal"] == 1


def test_core_takes_truth_from_the_simulator_only_and_refuses_absurd_truth():
    """The mission's score rests on the truth: one forged COTRACK_TARGET_TRUTH (another system id, a time
    of 2**63 us, NaN or 1e30 positions) changes no sample and is counted by reason."""
    s, initial, core = _core()
    good = _truth_msg(initial, 1.0)
    for m in good:
        core.handle(m, 1.0)
    before = core.station.summary()

    def forged(t_us, value, src=codec.SIM_SYSID):
        m = D.MAVLink_cotrack_target_truth_message(t_us, 1, [1] + [0] * 12, [value] + [0.0] * 12, [0.0] * 13,
                                                   [0.0] * 13, [0.0] * 13)
        return nodes.stamp(m, src, codec.SIM_COMPID)

    for src in (250, 0, 99, codec.VEHICLE_SYSID(1), codec.AGENT_SYSID(1)):
        core.handle(forged(1_100_000, 1e30, src), 1.1)
    core.handle(forged(2**63, 1.0), 1.1)          # far beyond the mission
    core.handle(forged(-5, 1.0), 1.1)             # before it
    core.handle(forged(1_200_000, math.nan), 1.2)
    core.handle(forged(1_200_000, 1e30), 1.2)
    assert core.rejected["truth_from_unknown_source"] == 5
    assert core.station.rejected["truth_time"] == 2 and core.station.rejected["nonfinite_truth"] == 2
    after = core.station.summary()
    assert after["max_uncertainty_m"] == before["max_uncertainty_m"] and after["rmse_m"] == before["rmse_m"]
    assert after["success"] and after["samples"] == before["samples"] == 1


def test_core_forwards_vehicle_telemetry_to_ground_but_not_the_truth_feed():
    s, initial, core = _core()
    att = nodes.stamp(D.MAVLink_attitude_message(0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0), 1, 1)
    assert [o.dest for o in core.handle(att, 0.0)] == [nodes.GROUND]
    # The vehicle's own LOCAL_POSITION_NED (its autopilot's component) is telemetry like ATTITUDE: forwarded,
    # and it places no radio (QA: it never reached a station behind the forward).
    telemetry = _position_msg(1, 0.0, compid=codec.VEHICLE_COMPID)
    assert [(o.dest, o.msg) for o in core.handle(telemetry, 0.0)] == [(nodes.GROUND, telemetry)]
    assert core.radio.position(1) is None and core.radio.positions_time is None
    # The truth feed (the simulator's component of the vehicle) places it and goes nowhere.
    assert core.handle(_position_msg(1, 0.0), 0.0) == []
    assert core.radio.position(1) is not None
    assert core.forwarded == 2 and not core.rejected


class _SimRoutes:
    """The sim_bridge runner's routing rule (``SimService.targets_for``) without its sockets: links by name."""

    destinations = SimService.destinations
    targets_for = SimService.targets_for

    def __init__(self, uav_ids) -> None:
        self.vehicle_links = {int(u): f"vehicle{int(u)}" for u in uav_ids}
        self.gcs_link = "gcs"


def test_the_forward_carries_local_position_ned_at_its_rate_and_interval_and_the_radio_the_truth_feed():
    """Everything the simulator's runner sends the gcs, through the gcs core (no sockets): the vehicles'
    LOCAL_POSITION_NED reaches ``ground`` (the forward) at the telemetry rate like ATTITUDE, under a ground
    station's SET_MESSAGE_INTERVAL and REQUEST_MESSAGE; the truth feed is never forwarded, and the radio's
    link samples stay at the truth feed's times (camera 5 Hz here, telemetry 10 Hz: the telemetry copy
    would have doubled them), equal to those of a gcs fed the truth feed alone."""
    from sim_bridge.core import SimBridgeCore

    s = _scenario(**{"channel.lossless": True, "camera.rate_hz": 5.0, "mission.telemetry_hz": 10.0})
    initial = worldgen.initial_conditions(s)
    sim = SimBridgeCore(s, initial)
    routes = _SimRoutes(initial.uav_ids)
    gcs, truth_only = (GcsCore(s, initial, np.random.default_rng(8)) for _ in range(2))

    def command(n, cmd, *params):  # from a ground station behind the forward, relayed to vehicle port n
        m = D.MAVLink_command_long_message(n, 1, cmd, 0, *params, *[0.0] * (7 - len(params)))
        return nodes.stamp(m, 255, 190)

    ground = []

    def to_gcs(outgoing, t):
        sent = set()
        for o in outgoing:
            if id(o.msg) in sent or "gcs" not in [link for link, _ in routes.targets_for(o)]:
                continue
            sent.add(id(o.msg))  # route() sends a message once per link
            ground.extend(x.msg for x in gcs.handle(o.msg, t) if x.dest == nodes.GROUND)
            if o.dest == nodes.GCS:
                truth_only.handle(o.msg, t)

    t_end, n_steps = 6.0, 60
    for k in range(n_steps + 1):
        t = k * 0.1
        to_gcs(sim.tick(t), t)
        if k == 10:  # t = 1 s: vehicle 1's position at 2 Hz to the ground stations; vehicle 2's asked for now
            replies = sim.handle(command(1, 511, 32, 500_000), t, vehicle=1)
            replies += sim.handle(command(2, 512, 32), t, vehicle=2)
            assert [(r.msg.get_type(), getattr(r.msg, "result", None)) for r in replies] == [
                ("COMMAND_ACK", D.MAV_RESULT_ACCEPTED), ("COMMAND_ACK", D.MAV_RESULT_ACCEPTED),
                ("LOCAL_POSITION_NED", None)]
            to_gcs(replies, t)
        for core in (gcs, truth_only):
            core.tick(t)

    def of(kind, n):
        return [m for m in ground if m.get_type() == kind and m.get_srcSystem() == n]

    per_s = s.mission.telemetry_hz
    assert len(of("ATTITUDE", 2)) == len(of("ATTITUDE", 1)) == n_steps + 1
    assert len(of("LOCAL_POSITION_NED", 2)) == n_steps + 1 + 1  # the stream and the one asked for
    assert len(of("LOCAL_POSITION_NED", 1)) == 1.0 * per_s + (t_end - 1.0) * 2 + 1  # 10 Hz, then 2 Hz
    assert len(of("COMMAND_ACK", 1)) == len(of("COMMAND_ACK", 2)) == 1
    # what the forward carries is the vehicles' own (autopilot component), never the truth feed
    assert all(m.get_srcComponent() == codec.VEHICLE_COMPID for m in ground if m.get_srcSystem() in (1, 2))
    # The radio follows the truth feed only: the same link samples, at the camera rate, and positions.
    a, b = gcs.station.time_series(), truth_only.station.time_series()
    np.testing.assert_array_equal(a["link_t"], b["link_t"])
    np.testing.assert_array_equal(a["link_probability"], b["link_probability"])
    assert np.allclose(np.diff(a["link_t"]), 1.0 / s.camera.rate_hz) and len(a["link_t"]) == 31
    for u in (1, 2):
        np.testing.assert_array_equal(gcs.radio.position(u), truth_only.radio.position(u))
    assert not gcs.rejected and gcs.forwarded == len([m for m in ground if m.get_srcSystem() in (1, 2)])


def test_core_taps_agent_plans_and_estimates():
    s, initial, core = _core()
    for u in (1, 2):
        core.handle(_position_msg(u, 2.0), 2.0)
    plan = codec.plan_message(D, 2_000_000, 1, 2.0, [0, 0, 0, 0, 100], [0.1, 0.0, -0.1], [1, 1, 2], 0, 0.45)
    core.handle(nodes.stamp(plan, codec.AGENT_SYSID(1), codec.AGENT_COMPID), 2.0)
    summ = core.station.summary()
    assert summ["plans"][1] == {"count": 1, "last_cluster_id": 0, "w2_mean": pytest.approx(0.45)}
    out = core.tick(3.0)
    assert any(o.dest == nodes.agent(2) and o.msg.get_type() == "COTRACK_PLAN" for o in out)


def test_core_sends_an_agents_estimate_to_the_station_only():
    """An agent's COTRACK_TARGET_ESTIMATE is a report to the ground station: tapped at its source,
    carried to the station over the radio, never to the peers (which fuse bearings, not estimates)."""
    s, initial, core = _core()
    for u in (1, 2):
        core.handle(_position_msg(u, 2.0), 2.0)
    est = codec.estimate_message(D, 2_000_000, codec.AGENT_SYSID(1), 1, [10.0, 1.0, 20.0, 0.0], 25.0 * np.eye(4))
    assert core.handle(nodes.stamp(est, codec.AGENT_SYSID(1), codec.AGENT_COMPID), 2.0) == []
    out = core.tick(3.0)
    assert not any(o.msg is est for o in out)  # no agent receives it
    assert core.radio.flow_counts[(1, STATION)].delivered == 1 and (1, 2) not in core.radio.flow_counts
    assert core.station.received["COTRACK_TARGET_ESTIMATE"] == 1


def test_agents_figures_scored_in_one_batch_equal_scoring_every_sample():
    """The agents' series (predicted to each truth time, best agent per target, NEES) match a per-sample loop."""
    s = _scenario()
    initial = worldgen.initial_conditions(s)
    st = Station(s, initial)
    rng = np.random.default_rng(8)
    n_u, n_t = len(st.uav_ids), len(st.target_ids)
    ref = {"u_each": [], "e2_each": [], "n_each": [], "x_agents": [], "P_agents": []}
    for k in range(1, 61):
        t = 0.1 * k
        # Agents report now and then, one target at a time, sometimes stale (older than the truth).
        if k % 4 == 1:
            for _ in range(2):
                u, j = st.uav_ids[rng.integers(n_u)], int(rng.integers(n_t))
                A = rng.normal(size=(4, 4))
                x = _truth(initial, t)[j] + rng.normal(0, 5.0, 4)
                st.record_agent_estimate(u, st.target_ids[j], t - rng.uniform(0, 0.3), x, A @ A.T + np.eye(4))
        truth = _truth(initial, t)
        # Reference: the per-sample computation, straight from the definitions.
        have = ~np.isnan(st._ag_t)
        xa, Pa = np.full((n_u, n_t, 4), np.nan), np.full((n_u, n_t, 4, 4), np.nan)
        if have.any():  # one estimate at a time, with the filters' own (road-aware) motion model
            est = st.estimator
            assert est.roads is not None  # urban-2x3: road targets
            rows = [predict_roads(x[None], P[None], float(d), est.q, est.roads)
                    for x, P, d in zip(st._ag_x[have], st._ag_P[have], np.maximum(t - st._ag_t[have], 0.0))]
            xa[have] = np.stack([r[0][0] for r in rows])
            Pa[have] = np.stack([r[1][0] for r in rows])
        ua = uncertainty_m(Pa)
        xb, Pb = np.full((n_t, 4), np.nan), np.full((n_t, 4, 4), np.nan)
        for j in range(n_t):
            if np.any(~np.isnan(ua[:, j])):
                i = int(np.nanargmin(ua[:, j]))
                xb[j], Pb[j] = xa[i, j], Pa[i, j]
        ref["u_each"].append(ua)
        ref["e2_each"].append((xa[..., 0] - truth[None, :, 0]) ** 2 + (xa[..., 2] - truth[None, :, 2]) ** 2)
        ref["n_each"].append(nees(xa, Pa, np.broadcast_to(truth, xa.shape)))
        ref["x_agents"].append(xb)
        ref["P_agents"].append(Pb)
        st.record_truth(t, [(tid, *truth[j, [0, 2, 1, 3]]) for j, tid in enumerate(st.target_ids)])
        if k == 30:  # reading mid-way and sampling on: the cache must follow
            np.testing.assert_array_equal(st._arrays()["u_each"], np.stack(ref["u_each"]))
    got = st._arrays()
    for key, rows in ref.items():
        np.testing.assert_array_equal(got[key], np.stack(rows), err_msg=key)
    assert np.isfinite(got["u_each"]).any() and np.isnan(got["u_each"]).any()
    ts = st.time_series()
    np.testing.assert_array_equal(ts["agents_uncertainty_each_m"], np.stack(ref["u_each"]))
    assert st.summary()["agents"]["samples"] == 60
