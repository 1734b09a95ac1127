"""Properties of the UAV kinematics and the gimbal (thesis eqs 1-6, 19-27)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cotrack.aircraft import (
    G,
    AircraftState,
    GimbalState,
    gimbal_command,
    predict_positions,
    step_aircraft,
    step_gimbal,
    turn_radius,
)
from cotrack.camera import cam_from_ned_matrix
from cotrack.config import GimbalConfig
from cotrack.geometry import wrap_angle

V = 15.0
K = 2.0
LIM = math.radians(35.0)
DYN = dict(speed=V, roll_gain=K, roll_limit=LIM)


def _state(n, e, chi, roll, alt=100.0) -> AircraftState:
    n = np.atleast_1d(np.asarray(n, dtype=float))
    full = lambda a: np.broadcast_to(np.asarray(a, dtype=float), n.shape).copy()  # noqa: E731
    return AircraftState(n=n, e=full(e), chi=full(chi), roll=full(roll), alt=full(alt))


def _fly(state: AircraftState, cmds, dt: float, steps: int):
    """Repeated step_aircraft; returns the list of states after each step."""
    out = []
    for _ in range(steps):
        state = step_aircraft(state, cmds, dt, **DYN)
        out.append(state)
    return out


def _fit_circle(n: np.ndarray, e: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) least-squares circle fit: centre and radius."""
    a = np.column_stack([2 * n, 2 * e, np.ones_like(n)])
    (cn, ce, c), *_ = np.linalg.lstsq(a, n**2 + e**2, rcond=None)
    return cn, ce, math.sqrt(c + cn**2 + ce**2)


def _rk4_reference(x: np.ndarray, u: np.ndarray, t_end: float, h: float = 1e-3) -> np.ndarray:
    """Independent fine RK4 integration of eqs 1-4; ``x`` rows n, e, chi, roll (over UAVs)."""
    def f(x):
        return np.array([V * np.cos(x[2]), V * np.sin(x[2]), G / V * np.tan(x[3]), K * (u - x[3])])

    for _ in range(int(round(t_end / h))):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


# ------------------------------------------------------------------ aircraft


@pytest.mark.parametrize("dt", [0.1, 0.02])
@pytest.mark.parametrize("roll_deg", [-30.0, -15.0, -5.0, 5.0, 15.0, 30.0])
def test_steady_turn_radius_matches_coordinated_turn(dt: float, roll_deg: float) -> None:
    roll = math.radians(roll_deg)
    s = _state(0.0, 0.0, 0.3, 0.0)
    # Settle the roll (24 time constants), then record a little over one circle.
    s = _fly(s, [roll], dt, int(round(12.0 / dt)))[-1]
    r_expected = V**2 / (G * math.tan(abs(roll)))
    period = 2 * math.pi * r_expected / V
    traj = _fly(s, [roll], dt, int(period * 1.1 / dt))
    n = np.array([x.n[0] for x in traj])
    e = np.array([x.e[0] for x in traj])
    _, _, r = _fit_circle(n, e)
    assert r == pytest.approx(r_expected, rel=0.01)
    assert abs(turn_radius(V, roll)) == pytest.approx(r_expected, rel=1e-12)
    # Positive roll turns right (course increasing), negative left.
    dchi = wrap_angle(traj[1].chi[0] - traj[0].chi[0])
    assert np.sign(dchi) == np.sign(roll)
    assert dchi == pytest.approx(G / V * math.tan(roll) * dt, rel=1e-9)


def test_turn_radius_is_infinite_at_zero_roll_and_signed() -> None:
    r = turn_radius(V, np.array([0.0, 0.2, -0.2]))
    assert np.isinf(r[0]) and r[1] > 0 > r[2] and r[1] == pytest.approx(-r[2])


@pytest.mark.parametrize("gain", [0.5, 2.0, 8.0])
def test_roll_reaches_63_percent_after_one_time_constant(gain: float) -> None:
    cmd = math.radians(20.0)
    tau = 1.0 / gain
    dyn = dict(speed=V, roll_gain=gain, roll_limit=LIM)
    dt = tau / 25
    s = _state(0.0, 0.0, 0.0, 0.0)
    for _ in range(25):
        s = step_aircraft(s, [cmd], dt, **dyn)
    assert s.roll[0] / cmd == pytest.approx(1 - math.exp(-1), abs=1e-9)
    # A single step of one time constant gives the same (exact exponential).
    s1 = step_aircraft(_state(0.0, 0.0, 0.0, 0.0), [cmd], tau, **dyn)
    assert s1.roll[0] == pytest.approx(s.roll[0], abs=1e-12)


def test_roll_never_exceeds_limit_even_with_huge_commands() -> None:
    rng = np.random.default_rng(1)
    s = _state(np.zeros(8), 0.0, 0.0, rng.uniform(-LIM, LIM, 8))
    peak = 0.0
    for _ in range(40):
        # Saturated commands of random sign, each held for 2 s.
        cmds = rng.choice([-1e3, 1e3, -1e9, 1e9], size=8) * rng.uniform(0.5, 1.5, 8)
        for _ in range(20):
            s = step_aircraft(s, cmds, 0.1, **DYN)
            assert np.all(np.abs(s.roll) <= LIM)
            peak = max(peak, float(np.max(np.abs(s.roll))))
    assert peak == pytest.approx(LIM, rel=1e-3)  # the limit is reached, not undercut
    # A held saturated command settles on the limit itself.
    s = _fly(s, np.full(8, 1e6), 0.1, 100)[-1]
    np.testing.assert_allclose(s.roll, LIM, rtol=1e-7)  # e^-20 after 10 s


def test_straight_flight_moves_v_dt_per_step() -> None:
    chi0 = np.array([0.0, 0.7, -2.0, math.pi])
    s = _state(np.zeros(4), np.zeros(4), chi0, 0.0)
    for _ in range(50):
        prev = s
        s = step_aircraft(s, np.zeros(4), 0.1, **DYN)
        step = np.hypot(s.n - prev.n, s.e - prev.e)
        np.testing.assert_allclose(step, V * 0.1, rtol=1e-12)
    np.testing.assert_allclose(s.n, 50 * V * 0.1 * np.cos(chi0), atol=1e-9)
    np.testing.assert_allclose(s.e, 50 * V * 0.1 * np.sin(chi0), atol=1e-9)
    np.testing.assert_allclose(wrap_angle(s.chi - chi0), 0.0, atol=1e-12)
    np.testing.assert_allclose(s.alt, 100.0)


def test_step_matches_fine_rk4_through_roll_reversals() -> None:
    """The integrator is accurate during transients, not only in steady turns."""
    s0 = _state([10.0, -5.0], [3.0, 7.0], [0.2, -1.0], [-LIM, 0.1])
    cmds = [(LIM, -LIM), (-LIM, 0.0), (0.3, LIM)]
    s = s0
    ref = np.array([s0.n, s0.e, s0.chi, s0.roll])
    for u in cmds:
        s = _fly(s, list(u), 0.1, 20)[-1]
        ref = _rk4_reference(ref, np.array(u), 2.0)
    np.testing.assert_allclose(s.n, ref[0], atol=0.02)
    np.testing.assert_allclose(s.e, ref[1], atol=0.02)
    np.testing.assert_allclose(wrap_angle(s.chi - ref[2]), 0.0, atol=1e-4)
    np.testing.assert_allclose(s.roll, ref[3], atol=1e-9)


def test_predict_positions_agrees_with_step_aircraft() -> None:
    rng = np.random.default_rng(7)
    c, m, period, dt = 25, 3, 2.0, 0.1
    cmds = rng.uniform(-1.3 * LIM, 1.3 * LIM, (c, m))  # some beyond the limit
    n0, e0, chi0, roll0 = 40.0, -20.0, 2.9, -0.3
    pred = predict_positions(n0, e0, chi0, roll0, cmds, period, speed=V, roll_gain=K,
                             roll_limit=LIM, substeps=4)
    assert pred.positions.shape == (c, m, 2) and pred.sub_positions.shape == (c, m, 4, 2)
    s = _state(np.full(c, n0), e0, chi0, roll0)
    per = int(round(period / dt))
    for p in range(m):
        traj = _fly(s, cmds[:, p], dt, per)
        s = traj[-1]
        err = np.hypot(pred.positions[:, p, 0] - s.n, pred.positions[:, p, 1] - s.e)
        assert err.max() < 0.5
        np.testing.assert_allclose(wrap_angle(pred.courses[:, p] - s.chi), 0.0, atol=2e-3)
        np.testing.assert_allclose(pred.rolls[:, p], s.roll, atol=1e-9)
        for j in range(4):  # sub-samples at (j + 1) / 4 of the period
            sj = traj[(j + 1) * per // 4 - 1]
            err = np.hypot(pred.sub_positions[:, p, j, 0] - sj.n, pred.sub_positions[:, p, j, 1] - sj.e)
            assert err.max() < 0.5
    # With the same sub-step both run the same integrator: agreement to rounding.
    same = predict_positions(n0, e0, chi0, roll0, cmds, period, dt, speed=V, roll_gain=K, roll_limit=LIM)
    np.testing.assert_allclose(same.positions[:, -1, 0], s.n, atol=1e-8)
    np.testing.assert_allclose(same.positions[:, -1, 1], s.e, atol=1e-8)
    assert same.sub_positions is None


def test_predict_positions_broadcasts_over_uavs() -> None:
    cmds = np.array([[0.2, -0.2], [0.0, 0.4]])
    n0 = np.array([[0.0], [100.0]])  # two UAVs x two candidates
    both = predict_positions(n0, 0.0, 0.5, 0.0, cmds[None], 2.0, **DYN)
    assert both.positions.shape == (2, 2, 2, 2)
    one = predict_positions(100.0, 0.0, 0.5, 0.0, cmds, 2.0, **DYN)
    np.testing.assert_allclose(both.positions[1], one.positions)


# ------------------------------------------------------------------ gimbal


def test_gimbal_points_the_optical_axis_at_the_target() -> None:
    rng = np.random.default_rng(3)
    cfg = GimbalConfig()
    u = 200
    roll = rng.uniform(-math.radians(10), math.radians(10), u)
    pitch = rng.uniform(-math.radians(5), math.radians(5), u)
    yaw = rng.uniform(-math.pi, math.pi, u)
    p_uav = np.column_stack([rng.uniform(-200, 200, (u, 2)), -rng.uniform(100, 150, u)])
    p_tgt = np.column_stack([p_uav[:, :2] + rng.uniform(-200, 200, (u, 2)), np.zeros(u)])
    az_c, el_c = gimbal_command(p_uav, roll, pitch, yaw, p_tgt, cfg)
    lo, hi = cfg.el_limits_rad
    g = GimbalState(rng.uniform(-math.pi, math.pi, u), rng.uniform(lo, hi, u))
    for _ in range(100):  # 10 s, many time constants
        g = step_gimbal(g, az_c, el_c, 0.1, cfg)
    m = cam_from_ned_matrix(roll, pitch, yaw, g.az, g.el)
    axis = np.einsum("uji,j->ui", m, [0.0, 0.0, 1.0])  # camera z in NED
    los = p_tgt - p_uav
    los /= np.linalg.norm(los, axis=-1, keepdims=True)
    err = np.degrees(np.arccos(np.clip(np.sum(axis * los, axis=-1), -1, 1)))
    assert err.max() < 0.5


def test_gimbal_command_elevation_sign_and_azimuth() -> None:
    cfg = GimbalConfig()
    p = np.array([0.0, 0.0, -100.0])
    # Level, heading east: a target straight below is el = 90 deg; one ahead
    # and below has az 0; one to the right (south) has az +90 deg.
    az, el = gimbal_command(p, 0.0, 0.0, math.pi / 2, [0.0, 0.0, 0.0], cfg)
    assert el == pytest.approx(math.pi / 2)
    az, el = gimbal_command(p, 0.0, 0.0, math.pi / 2, [0.0, 100.0, 0.0], cfg)
    assert az == pytest.approx(0.0, abs=1e-12) and el == pytest.approx(math.pi / 4)
    az, el = gimbal_command(p, 0.0, 0.0, math.pi / 2, [-100.0, 0.0, 0.0], cfg)
    assert az == pytest.approx(math.pi / 2) and el == pytest.approx(math.pi / 4)
    # A target above the UAV is clamped to the lowest allowed elevation.
    az, el = gimbal_command(p, 0.0, 0.0, 0.0, [100.0, 0.0, -200.0], cfg)
    assert el == pytest.approx(cfg.el_limits_rad[0])


def test_gimbal_respects_rate_and_angle_limits() -> None:
    rng = np.random.default_rng(5)
    cfg = GimbalConfig(az_limit_deg=90.0, el_limits_deg=(10.0, 80.0), gain=20.0, rate_limit_dps=60.0)
    lo, hi = cfg.el_limits_rad
    g = GimbalState(np.zeros(50), np.full(50, math.radians(45)))
    dt = 0.05
    for _ in range(200):
        az_c = rng.uniform(-3 * math.pi, 3 * math.pi, 50)
        el_c = rng.uniform(-math.pi, math.pi, 50)
        new = step_gimbal(g, az_c, el_c, dt, cfg)
        assert np.all(np.abs(new.az - g.az) <= cfg.rate_limit_rps * dt + 1e-12)
        assert np.all(np.abs(new.el - g.el) <= cfg.rate_limit_rps * dt + 1e-12)
        assert np.all(np.abs(new.az) <= cfg.az_limit_rad + 1e-12)
        assert np.all((new.el >= lo - 1e-12) & (new.el <= hi + 1e-12))
        g = new
    # Held commands beyond the limits settle on the limits.
    for _ in range(200):
        g = step_gimbal(g, np.full(50, 3.0), np.full(50, 3.0), dt, cfg)
    np.testing.assert_allclose(g.az, cfg.az_limit_rad, atol=1e-9)
    np.testing.assert_allclose(g.el, hi, atol=1e-9)


def test_gimbal_servo_is_exact_first_order_with_rate_limit() -> None:
    cfg = GimbalConfig(gain=4.0, rate_limit_dps=30.0)
    big, small = math.radians(60.0), math.radians(2.0)
    g0 = GimbalState(np.array([0.0, 0.0]), np.array([0.5, 0.5]))
    cmd_az, cmd_el = np.array([big, small]), np.array([0.5, 0.5])
    one = step_gimbal(g0, cmd_az, cmd_el, 1.5, cfg)
    many = g0
    for _ in range(150):
        many = step_gimbal(many, cmd_az, cmd_el, 0.01, cfg)
    np.testing.assert_allclose(one.az, many.az, atol=1e-12)  # semigroup: exact integration
    # Small error: pure exponential, 63 % after one time constant.
    tau = step_gimbal(g0, cmd_az, cmd_el, 1.0 / cfg.gain, cfg)
    assert tau.az[1] / small == pytest.approx(1 - math.exp(-1), rel=1e-12)
    # Large error: slews at the rate limit first.
    assert one.az[0] == pytest.approx(cfg.rate_limit_rps * 1.5)


def test_gimbal_turns_the_short_way_with_full_azimuth() -> None:
    cfg = GimbalConfig(az_limit_deg=180.0)
    g = GimbalState(np.array([math.radians(170.0)]), np.array([0.5]))
    cmd = np.array([math.radians(-170.0)])
    prev = g
    for _ in range(50):
        g = step_gimbal(g, cmd, np.array([0.5]), 0.1, cfg)
        assert wrap_angle(g.az - prev.az)[0] >= 0.0  # increasing through 180 deg
        assert -math.pi < g.az[0] <= math.pi
        prev = g
    assert wrap_angle(g.az - cmd)[0] == pytest.approx(0.0, abs=1e-6)
    # With a 170 deg limit the same command must go the long way, inside the limits.
    cfg2 = GimbalConfig(az_limit_deg=175.0)
    g = GimbalState(np.array([math.radians(170.0)]), np.array([0.5]))
    g = step_gimbal(g, cmd, np.array([0.5]), 0.1, cfg2)
    assert g.az[0] < math.radians(170.0)


def test_predict_default_substep_is_centimetre_accurate_through_full_reversals() -> None:
    """The mean-course chord keeps coarse planner sub-steps accurate in transients."""
    cmds = np.array([[LIM, -LIM, LIM], [-LIM, LIM, -LIM], [LIM, LIM, -LIM]])
    pred = predict_positions(0.0, 0.0, 1.0, -LIM, cmds, 2.0, speed=V, roll_gain=K, roll_limit=LIM)
    ref = np.array([np.zeros(3), np.zeros(3), np.ones(3), np.full(3, -LIM)])
    for p in range(3):
        ref = _rk4_reference(ref, cmds[:, p], 2.0)
        err = np.hypot(pred.positions[:, p, 0] - ref[0], pred.positions[:, p, 1] - ref[1])
        assert err.max() < 0.02


def test_cached_roll_decay_and_broadcasting_give_the_same_step():
    """The cached exp(-k t) factors are the direct ones; a scalar command broadcasts like a per-UAV one."""
    from cotrack import aircraft

    h, nodes, end = aircraft._decay(2.0, 4, 1.3)
    t0 = 0.5 * np.arange(4)
    np.testing.assert_array_equal(nodes, np.exp(-1.3 * (t0[:, None] + 0.5 * aircraft._GL_X[None, :])))
    np.testing.assert_array_equal(end, np.exp(-1.3 * (t0 + 0.5)))
    assert h == 0.5 and not nodes.flags.writeable and not end.flags.writeable
    st = AircraftState(n=[0.0, 10.0, 20.0], e=[5.0, 0.0, -5.0], chi=[0.1, -2.0, 3.0], roll=[0.2, -0.4, 0.0],
                       alt=[100.0, 110.0, 120.0])
    kw = dict(speed=15.0, roll_gain=1.0, roll_limit=math.radians(30.0))
    a = step_aircraft(st, 0.3, 0.1, **kw)
    b = step_aircraft(st, np.full(3, 0.3), 0.1, **kw)
    for f in ("n", "e", "chi", "roll", "alt"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    np.testing.assert_array_equal(st.p_ned, np.column_stack([st.n, st.e, -st.alt]))


def _array_paths(monkeypatch):
    from cotrack import aircraft

    monkeypatch.setattr(aircraft, "_FEW_UAVS", 0)


@pytest.mark.parametrize("seed", range(3))
def test_float_paths_for_a_few_uavs_equal_the_array_code(seed, monkeypatch):
    """step_aircraft, step_gimbal and gimbal_command on a few UAVs (the simulator's) give the array results."""
    from cotrack.aircraft import GimbalState, gimbal_command, step_gimbal

    rng = np.random.default_rng(seed)
    cfgs = [GimbalConfig(), GimbalConfig(az_limit_deg=120.0), GimbalConfig(el_limits_deg=(-30.0, 90.0))]
    cases = []
    for trial in range(300):
        u = int(rng.integers(1, 9))
        st = AircraftState(n=rng.uniform(-500, 500, u), e=rng.uniform(-500, 500, u), chi=rng.uniform(-4, 4, u),
                           roll=rng.uniform(-0.8, 0.8, u) * (trial % 5 != 0), alt=rng.uniform(50, 150, u))
        cmd = rng.uniform(-0.9, 0.9, u) if trial % 3 else float(rng.uniform(-0.9, 0.9))
        g = GimbalState(rng.uniform(-3.2, 3.2, u), rng.uniform(-0.5, 1.7, u))
        az_c, el_c = (g.az.copy(), g.el.copy()) if trial % 6 == 0 else (rng.uniform(-4, 4, u), rng.uniform(-0.7, 1.8, u))
        p = np.column_stack([st.n, st.e, -st.alt])
        tgt = np.column_stack([rng.uniform(-500, 500, (u, 2)), np.zeros(u)])
        if trial % 9 == 0:
            tgt[0] = p[0]  # no direction: looks down
        dt = (0.1, 1.0 / 30.0)[trial % 2]
        cases.append((st, cmd, g, az_c, el_c, p, tgt, dt, cfgs[trial % 3]))

    def run():
        out = []
        for st, cmd, g, az_c, el_c, p, tgt, dt, cfg in cases:
            a = step_aircraft(st, cmd, dt, **DYN)
            b = step_gimbal(g, az_c, el_c, dt, cfg)
            out.append(([getattr(a, f) for f in ("n", "e", "chi", "roll", "alt")], [b.az, b.el],
                        list(gimbal_command(p, st.roll, 0.0, st.chi, tgt, cfg))))
        return out

    fast = run()
    _array_paths(monkeypatch)
    for (fa, fg, fc), (ra, rg, rc) in zip(fast, run()):
        for x, y in zip(fa + fg, ra + rg):  # the same IEEE operations: equal to the bit
            np.testing.assert_array_equal(x, y)
        for x, y in zip(fc, rc):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)
