"""Tests of uav_agent.peers: plan validation, time-out, forecasts against the aircraft model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cotrack.aircraft import AircraftState, step_aircraft, turn_radius
from uav_agent.peers import PeerPlan, PeerTable

V, K, LIM = 15.0, 2.0, math.radians(30.0)


def _plan(uid=2, t0=10.0, rolls=(0.0, 0.0, 0.0), gimbal=(3, 4, 5), n=0.0, e=0.0, chi=0.0, roll=0.0,
          period=2.0, **kw):
    return PeerPlan(uid, t0, period, n, e, chi, roll, 100.0, np.array(rolls, float), np.array(gimbal), **kw)


def _table():
    return PeerTable(1, [1, 2, 3], timeout_s=6.0, roll_limit=LIM)


def test_rejections_counted_by_reason():
    t = _table()
    cases = {
        "own_id": _plan(uid=1),
        "unknown_uav": _plan(uid=9),
        "non_finite": _plan(n=np.nan),
        "roll_limit": _plan(rolls=(0.0, 0.6, 0.0)),
        "malformed": _plan(gimbal=(3, 4)),
        "future": _plan(t0=20.0),
        "expired": _plan(t0=0.0),
    }
    for reason, p in cases.items():
        assert not t.update(p, now=10.5), reason
        assert t.rejected[reason] == 1, reason
    assert not t.update(_plan(rolls=(0.0, np.inf, 0.0)), 10.5)
    assert not t.update(_plan(roll=-0.6), 10.5)
    assert not t.update(_plan(rolls=(), gimbal=()), 10.5)
    assert not t.update(_plan(period=0.0), 10.5)
    assert t.rejected["non_finite"] == 2 and t.rejected["roll_limit"] == 2 and t.rejected["malformed"] == 3
    assert t.active(10.5) == [] and t.accepted == 0
    # a valid plan, then an older or equal one is stale, a newer one replaces it
    assert t.update(_plan(t0=10.0), 10.5)
    assert not t.update(_plan(t0=9.0), 10.6) and not t.update(_plan(t0=10.0), 10.6)
    assert t.rejected["stale"] == 2
    assert t.update(_plan(t0=12.0, rolls=(0.1, 0.1, 0.1)), 12.1)
    assert t.plan_of(2).t_start == 12.0 and t.accepted == 2


def test_timeout_and_return():
    t = _table()
    assert t.update(_plan(uid=2, t0=10.0), 10.0)
    assert t.update(_plan(uid=3, t0=13.0), 13.0)
    assert t.active(15.9) == [2, 3]
    assert t.active(16.1) == [3]          # peer 2 unheard for more than 6 s
    assert [f.uav_id for f in t.forecast(16.1, 3, 2.0, V, K, LIM)] == [3]
    assert t.update(_plan(uid=2, t0=17.0), 17.0)
    assert t.active(17.0) == [2, 3]


def test_forecast_straight_line_exact():
    t = _table()
    t.update(_plan(chi=math.pi / 2, n=50.0, e=20.0), 10.0)
    f = t.forecast(11.0, 3, 2.0, V, K, LIM, samples=2)[0]
    # flying east at V: the end of period k is 1 s + 2 (k + 1) s after t_start
    ends = 1.0 + 2.0 * np.arange(1, 4)
    assert np.allclose(f.positions[:, 0], 50.0, atol=1e-9)
    assert np.allclose(f.positions[:, 1], 20.0 + V * ends, atol=1e-6)
    assert np.allclose(f.positions[:, 2], -100.0)
    mids = 1.0 + 2.0 * (np.arange(3)[:, None] + np.array([0.25, 0.75]))
    assert np.allclose(f.sample_positions[..., 1], 20.0 + V * mids, atol=1e-6)
    assert np.allclose(f.position_now, [50.0, 20.0 + V * 1.0, -100.0], atol=1e-6)  # 1 s after t_start


def test_forecast_matches_closed_loop_aircraft_and_holds_last_roll():
    """The forecast equals stepping the aircraft through the plan, then holding its last roll."""
    t = _table()
    rolls = (0.4, -0.2)
    p = _plan(rolls=rolls, gimbal=(4, 6), chi=0.3, roll=0.1, period=2.0)
    t.update(p, 10.0)
    now, m, T = 11.3, 5, 2.0
    f = t.forecast(now, m, T, V, K, LIM, samples=2)[0]
    # reference: step the aircraft model in 0.05 s steps, the plan's roll of each
    # period, and past the plan's end (t_start + 4 s) its last roll held
    s = AircraftState(n=[p.n], e=[p.e], chi=[p.chi], roll=[p.roll], alt=[p.alt])
    dt, steps, want = 0.05, 0, {}
    checks = [round((now - p.t_start + T * (k + 1)) / dt) for k in range(m)]
    while steps < max(checks):
        cmd = rolls[min(int(steps * dt / p.period_s + 1e-9), len(rolls) - 1)]
        s = step_aircraft(s, [cmd], dt, speed=V, roll_gain=K, roll_limit=LIM)
        steps += 1
        if steps in checks:
            want[steps] = (s.n[0], s.e[0])
    assert np.allclose(f.positions[:, :2], [want[c] for c in checks], atol=0.02)
    # and the position now, 1.3 s into the plan
    s0 = AircraftState(n=[p.n], e=[p.e], chi=[p.chi], roll=[p.roll], alt=[p.alt])
    s0 = step_aircraft(s0, [rolls[0]], now - p.t_start, speed=V, roll_gain=K, roll_limit=LIM)
    assert np.allclose(f.position_now, [s0.n[0], s0.e[0], -p.alt], atol=0.02)
    # the last two points (roll settled at -0.2 for > 5 time constants) turn left at the
    # rate g / V tan(-0.2): chord between them of length 2 r sin(V T / (2 r))
    r = abs(float(turn_radius(V, -0.2)))
    chord = np.linalg.norm(f.positions[-1, :2] - f.positions[-2, :2])
    assert chord == pytest.approx(2 * r * np.sin(V * T / (2 * r)), rel=1e-6)
    # planned gimbal targets by period, then the last one held
    assert list(f.gimbal_targets) == [6, 6, 6, 6, 6]  # mid of the first period: 2.3 s after t_start
    assert list(f.sample_gimbal_targets[0]) == [4, 6]  # 1.8 s and 2.8 s after t_start


def test_forecast_of_plan_from_slightly_in_future_is_clamped():
    t = _table()
    assert t.update(_plan(t0=10.3, chi=0.0), 10.0)  # within the 0.5 s tolerance
    f = t.forecast(10.0, 2, 2.0, V, K, LIM)[0]
    assert np.allclose(f.positions[:, 0], V * 2.0 * np.arange(1, 3), atol=1e-6)
