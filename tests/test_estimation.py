"""Tests of cotrack.estimation (thesis ch. 3, eqs 7-9, 34-48)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from cotrack import camera
from cotrack import estimation as est_mod
from cotrack.aircraft import gimbal_command
from cotrack.config import CameraConfig, EstimatorConfig, GimbalConfig, load_scenario
from cotrack.estimation import (
    Bearing,
    RoadGrid,
    TraceStart,
    TrackEstimator,
    bearing_jacobian,
    bearing_model,
    bearing_noise_cov,
    latest_updates,
    pcrlb,
    position_information,
    predict_arrays,
    predict_roads,
    predicted_information,
    process_noise,
    propagate_information,
    replay,
    road_constrain,
    road_grid,
    road_posterior_crossing,
    transition,
)
from cotrack.geometry import az_el_to_unit, los_az_el
from cotrack.world import RoadTargets, build_city

SIGMA = math.radians(5.0)


def _random_spd(rng: np.random.Generator, n: int = 4, scale: float = 10.0) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T + n * np.eye(n))


def _circle(t: np.ndarray, radius: float = 100.0, alt: float = 100.0, speed: float = 15.0) -> np.ndarray:
    """UAV positions on a circle about the origin, starting at [0, radius] heading north."""
    w = speed / radius
    return np.stack([radius * np.sin(w * t), radius * np.cos(w * t), np.full_like(t, -alt)], axis=-1)


def _bearing(x_true: np.ndarray, p: np.ndarray, rng: np.random.Generator, t: float,
             uav: int = 0, tid: int = 1, sigma: float = SIGMA) -> Bearing:
    """A bearing with the camera's noise model (two perpendicular angular errors)."""
    los = np.array([x_true[0], x_true[2], 0.0]) - p
    u = camera.noisy_los(los / np.linalg.norm(los), sigma, rng)
    az, el = los_az_el(np.zeros(3), u)
    return Bearing(t, uav, p, float(az), float(el), sigma, tid)


def _close(a, b, tol: float = 1e-9) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return bool(np.all(np.abs(a - b) <= tol * (1.0 + np.abs(b))))


# ------------------------------------------------------------------ motion model


def test_process_noise_is_additive_over_substeps():
    """Q(a + b) = F(a) Q(b) F(a)^T + Q(a): 0.1 s filter and 2 s planner steps agree (eq 7 erratum)."""
    q = 2.5
    a, b = 0.1, 1.9
    lhs = process_noise(a + b, q)
    rhs = transition(a) @ process_noise(b, q) @ transition(a).T + process_noise(a, q)
    assert np.allclose(lhs, rhs, rtol=1e-12, atol=1e-14)
    assert np.allclose(transition(a) @ transition(b), transition(a + b))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(9, 4))
    P = np.stack([_random_spd(rng) for _ in range(9)])
    x1, P1 = x, P
    for _ in range(20):
        x1, P1 = predict_arrays(x1, P1, 0.1, q)
    x2, P2 = predict_arrays(x, P, 2.0, q)
    assert _close(x1, x2, 1e-12) and _close(P1, P2, 1e-12)


def test_predict_arrays_equals_textbook_form():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(9, 4))
    P = np.stack([_random_spd(rng) for _ in range(9)])
    for dt in (0.0, 0.1, 0.37, 2.0):
        F, Q = transition(dt), process_noise(dt, 2.5)
        xp, Pp = predict_arrays(x, P, dt, 2.5)
        assert _close(xp, x @ F.T, 1e-13)
        assert _close(Pp, F @ P @ F.T + Q, 1e-13)


# -------------------------------------------------------------- bearing model


def _random_geometry(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.column_stack([rng.uniform(-300, 300, n), rng.normal(0, 3, n),
                         rng.uniform(-300, 300, n), rng.normal(0, 3, n)])
    p = np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), -rng.uniform(50, 200, n)])
    return x, p


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(2)
    x, p = _random_geometry(rng, 200)
    H = bearing_jacobian(x, p)
    assert H.shape == (200, 2, 4)
    eps = 1e-4
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        az1, el1 = bearing_model(x + d, p)
        az0, el0 = bearing_model(x - d, p)
        num = np.stack([np.angle(np.exp(1j * (az1 - az0))), el1 - el0], axis=-1) / (2 * eps)
        scale = np.abs(H).max(axis=(-1, -2))[:, None]
        assert np.all(np.abs(H[:, :, j] - num) <= 1e-6 * scale), j
    assert np.all(H[..., [1, 3]] == 0.0)  # bearings carry no velocity information directly


def test_position_information_equals_full_fisher_block():
    rng = np.random.default_rng(3)
    x, p = _random_geometry(rng, 300)
    H = bearing_jacobian(x, p)
    _, el = bearing_model(x, p)
    R = bearing_noise_cov(SIGMA, el)
    I4 = np.swapaxes(H, -1, -2) @ np.linalg.inv(R) @ H
    I2 = position_information(x[:, ::2], p, SIGMA)
    assert _close(I4[:, ::2, ::2], I2, 1e-9)
    assert np.all(I4[:, 1::2, :] == 0.0)
    # finite at nadir: (I - u_h u_h^T) / (sigma r)^2 with u_h = 0
    top = position_information(np.array([10.0, 20.0]), np.array([10.0, 20.0, -100.0]), SIGMA)
    assert np.allclose(top, np.eye(2) / (SIGMA * 100.0) ** 2)


def test_azimuth_noise_model_matches_camera_noise():
    """Two perpendicular errors of sigma give azimuth std sigma/cos(el) and elevation std sigma.

    A first-order model: it holds while the ray stays well away from nadir
    (measured: +3 % at 70 deg, +21 % at 80 deg for sigma = 5 deg).
    """
    rng = np.random.default_rng(4)
    n = 40000
    for el_deg in (20.0, 45.0, 70.0):
        el0 = math.radians(el_deg)
        u = np.array([math.cos(el0) * math.cos(0.3), math.cos(el0) * math.sin(0.3), math.sin(el0)])
        noisy = camera.noisy_los(np.broadcast_to(u, (n, 3)), SIGMA, rng)
        az, el = los_az_el(np.zeros(3), noisy)
        std = np.array([np.std(np.angle(np.exp(1j * (az - 0.3)))), np.std(el - el0)])
        model = np.sqrt(np.diag(bearing_noise_cov(SIGMA, el0)))
        # within 5 % (sampling error ~0.4 %)
        assert np.all(np.abs(std / model - 1.0) < 0.05), (el_deg, std, model)


def test_bearing_model_is_camera_inverse_of_noiseless_pixels():
    rng = np.random.default_rng(5)
    cam, gim = CameraConfig(range_m=2000.0), GimbalConfig()
    n = 200
    x, p = _random_geometry(rng, n)
    roll = rng.uniform(-0.5, 0.5, n)
    pitch = rng.uniform(-0.1, 0.1, n)
    yaw = rng.uniform(-math.pi, math.pi, n)
    aim = np.column_stack([x[:, 0], x[:, 2], np.zeros(n)]) + rng.normal(0, 10, (n, 3)) * [1, 1, 0]
    g_az, g_el = gimbal_command(p, roll, pitch, yaw, aim, gim)
    tgt = np.column_stack([x[:, 0], x[:, 2], np.zeros(n)])
    px, vis = camera.project(p, roll, pitch, yaw, g_az, g_el, tgt, cam)
    assert vis.mean() > 0.9
    az_c, el_c = camera.pixels_to_az_el(px[vis], roll[vis], pitch[vis], yaw[vis], g_az[vis], g_el[vis], cam)
    az_h, el_h = bearing_model(x[vis], p[vis])
    assert np.all(np.abs(np.angle(np.exp(1j * (az_c - az_h)))) < 1e-9)
    assert np.all(np.abs(el_c - el_h) < 1e-9)
    assert np.all(el_h > 0)  # ground seen from above: below the horizon


# ------------------------------------------------------------------ estimator


def _cfg(**kw) -> EstimatorConfig:
    return dataclasses.replace(EstimatorConfig(), **kw)


def _cov_form_ekf(x: np.ndarray, P: np.ndarray, bearings: list[Bearing]) -> tuple[np.ndarray, np.ndarray]:
    """Independent textbook covariance-form EKF update with the stacked bearings of one time.

    Each bearing is measured as the rotation from the predicted line of sight
    to the measured one in the predicted one's tangent plane (``theta /
    sin(theta) E^T u`` with ``E = [e_az, e_el]`` at the prediction): the
    prediction is 0, the Jacobian ``diag(cos el, 1) H`` (eq 44's rows
    scaled), the noise ``sigma^2 I``.
    """
    H = np.zeros((2 * len(bearings), 4))
    R = np.zeros((2 * len(bearings),) * 2)
    nu = np.zeros(2 * len(bearings))
    for i, b in enumerate(bearings):
        az, el = bearing_model(x, b.p_uav_ned)
        H[2 * i:2 * i + 2] = np.diag([math.cos(el), 1.0]) @ bearing_jacobian(x, b.p_uav_ned)
        e_az = np.array([-math.sin(az), math.cos(az), 0.0])
        e_el = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
        u = az_el_to_unit(b.az, b.el)
        R[2 * i:2 * i + 2, 2 * i:2 * i + 2] = b.sigma ** 2 * np.eye(2)
        u_hat = az_el_to_unit(az, el)
        tangent = np.array([u @ e_az, u @ e_el])
        theta = math.atan2(float(np.linalg.norm(np.cross(u, u_hat))), float(u @ u_hat))
        norm = float(np.linalg.norm(tangent))
        nu[2 * i:2 * i + 2] = tangent * theta / norm if norm > 1e-15 else tangent
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return x + K @ nu, P - K @ S @ K.T


def test_same_time_fusion_is_additive_and_equals_covariance_form():
    rng = np.random.default_rng(6)
    x_true = np.array([0.0, 2.0, 0.0, 1.0])
    x0 = np.array([15.0, 0.0, -10.0, 0.0])
    P0 = np.diag([400.0, 4.0, 400.0, 4.0])
    t = 0.5
    bs = [_bearing(x_true + [t * 2, 0, t, 0], np.array(p), rng, t, uav=u)
          for u, p in enumerate(([100.0, 50.0, -100.0], [-80.0, 120.0, -110.0]))]
    results = []
    for split in ([bs], [bs[:1], bs[1:]], [bs[::-1]]):
        est = TrackEstimator(_cfg(), 0.0)
        est.add_target(1, x0, P0, 0.0)
        assert sum(est.ingest(part) for part in split) == 2
        results.append(est.estimate()[1])
    xp, Pp = predict_arrays(x0[None], P0[None], t, EstimatorConfig().process_noise_q)
    ref = _cov_form_ekf(xp[0], Pp[0], bs)
    for x, P in results:
        assert _close(x, ref[0], 1e-9) and _close(P, ref[1], 1e-9)
    assert not np.allclose(results[0][0], xp[0])  # the bearings did move the estimate


def _two_uav_stream(rng: np.random.Generator, duration: float = 4.0, rate: float = 10.0):
    x0 = np.array([5.0, 1.5, -5.0, 1.0])
    bs = []
    for k in range(int(duration * rate)):
        t = (k + 1) / rate
        xt = transition(t) @ x0
        bs.append(_bearing(xt, _circle(np.array(t))[()], rng, t, uav=0))
        # the second UAV's camera is offset by 0.05 s
        p2 = _circle(np.array(t + 0.05), radius=150.0, alt=120.0)[()]
        bs.append(_bearing(transition(t + 0.05) @ x0, p2, rng, t + 0.05, uav=1))
    return bs


def _run(bs_chunks, cfg=None, record=False):
    est = TrackEstimator(cfg or _cfg(), 0.0, record=record)
    est.add_target(1, [0.0, 0.0, 0.0, 0.0], np.diag([900.0, 9.0, 900.0, 9.0]), 0.0)
    n = sum(est.ingest(c) for c in bs_chunks)
    return est, n


def test_late_bearings_equal_time_ordered_fusion():
    rng = np.random.default_rng(7)
    bs = _two_uav_stream(rng)
    ref, n_ref = _run([[b] for b in bs])
    # UAV 1's bearings arrive 0.7 s late, in bursts; UAV 0's on time
    arrivals = sorted(bs, key=lambda b: b.t + (0.7 if b.uav_id == 1 else 0.0))
    late, n_late = _run([[b] for b in arrivals])
    # and a random shuffle within 1 s
    keys = np.array([b.t for b in bs]) + rng.uniform(0, 1.0, len(bs))
    shuffled, n_sh = _run([[bs[i]] for i in np.argsort(keys)])
    assert n_ref == n_late == n_sh == len(bs)
    assert late.rejected == ref.rejected == shuffled.rejected == {}
    for est in (late, shuffled):
        x, P = est.estimate()[1]
        xr, Pr = ref.estimate()[1]
        assert _close(x, xr, 1e-9) and _close(P, Pr, 1e-9)
        # the kept history agrees too
        t_mid = est.time - 1.0
        assert _close(est.estimate(t_mid)[1][0], ref.estimate(t_mid)[1][0], 1e-9)


def test_too_late_bearing_is_dropped_and_counted():
    rng = np.random.default_rng(8)
    bs = _two_uav_stream(rng, duration=6.0)
    est, n = _run([[b] for b in bs], cfg=_cfg(late_window_s=1.0))
    before = est.estimate()[1]
    old = dataclasses.replace(bs[0])
    assert est.ingest([old]) == 0
    assert est.rejected["too_late"] == 1
    after = est.estimate()[1]
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
    # just inside the window is still accepted
    inside = Bearing(est.time - 0.9, 0, [100.0, 0.0, -100.0], math.pi, 0.78, SIGMA, 1)
    assert est.ingest([inside]) == 1


def test_bad_bearings_are_rejected_counted_and_never_raise():
    rng = np.random.default_rng(9)
    est, _ = _run([[b] for b in _two_uav_stream(rng, duration=1.0)])
    ok = Bearing(est.time, 0, [100.0, 0.0, -100.0], math.pi, 0.78, SIGMA, 1)
    bad = [
        dataclasses.replace(ok, az=float("nan")),
        dataclasses.replace(ok, el=float("inf")),
        dataclasses.replace(ok, p_uav_ned=[np.inf, 0.0, -100.0]),
        dataclasses.replace(ok, t=float("nan")),
        dataclasses.replace(ok, target_id=99),
        dataclasses.replace(ok, target_id=None),
        dataclasses.replace(ok, sigma=0.0),
        dataclasses.replace(ok, sigma=-0.1),
        dataclasses.replace(ok, sigma=float("nan")),
        dataclasses.replace(ok, p_uav_ned=[1.0, 2.0]),
        dataclasses.replace(ok, el=2.0),
        # claims 1e-100 rad precision: information beyond double precision
        dataclasses.replace(ok, sigma=1e-100),
        None,
    ]
    snap = est.estimate()[1]
    assert est.ingest(bad) == 0
    r = est.rejected
    assert r["nonfinite"] == 4 and r["unknown_target"] == 2 and r["bad_sigma"] == 3
    assert r["malformed"] == 3 and r["non_pd"] == 1
    assert sum(r.values()) == len(bad)
    after = est.estimate()[1]
    assert np.array_equal(snap[0], after[0]) and np.array_equal(snap[1], after[1])
    # a good bearing in the same call still goes through
    assert est.ingest(bad[:3] + [ok]) == 1
    np.linalg.cholesky(est.estimate()[1][1])


def test_update_failing_cholesky_is_rejected():
    """A bearing claiming 1e-12 rad: P - P H^T S^-1 H P cancels to a matrix without a Cholesky factor."""
    est = TrackEstimator(_cfg(), 0.0)
    est.add_target(1, [0.0, 0.0, 0.0, 0.0], np.diag([1e4, 25.0, 1e4, 25.0]), 0.0)
    b = Bearing(0.0, 0, [100.0, 0.0, -100.0], math.pi, 0.78, 1e-12, 1)
    good = dataclasses.replace(b, uav_id=1, sigma=SIGMA)
    x_h, P_h = est.estimate()[1]
    # the same update without the guard (the filter's own closed form, unchecked) is not PD
    from cotrack.estimation import _chol_ok, _contribution, _posterior_row
    c = _contribution(0.0, 0.0, b.p_uav_ned, az_el_to_unit(b.az, b.el).tolist(), b.sigma)
    assert not _chol_ok(_posterior_row(x_h.tolist(), P_h.tolist(), c)[1])
    assert est.ingest([b, good]) == 1  # the good bearing of the same epoch survives
    assert est.rejected == {"non_pd": 1}
    ref = TrackEstimator(_cfg(), 0.0)
    ref.add_target(1, [0.0, 0.0, 0.0, 0.0], np.diag([1e4, 25.0, 1e4, 25.0]), 0.0)
    ref.ingest([good])
    assert _close(est.estimate()[1][1], ref.estimate()[1][1], 1e-12)


def test_bearing_before_birth_and_at_nadir():
    est = TrackEstimator(_cfg(), 0.0)
    est.predict_to(1.0)
    est.add_target(3, [0.0, 0.0, 0.0, 0.0], np.diag([100.0, 1.0, 100.0, 1.0]), 0.5)
    assert est.ingest([Bearing(0.8, 0, [0.0, 50.0, -100.0], 0.0, 1.0, SIGMA, 3)]) == 0
    assert est.rejected["before_init"] == 1
    # straight overhead the update stays finite and informative in both axes
    assert est.ingest([Bearing(1.1, 0, [0.0, 0.0, -100.0], 0.3, math.pi / 2, SIGMA, 3)]) == 1
    x, P = est.estimate()[3]
    assert np.all(np.isfinite(x)) and P[0, 0] < 100.0 and P[2, 2] < 100.0


def test_azimuth_wrap_target_due_south():
    """A target due south of the UAV: bearings flip between +pi and -pi; innovations stay small."""
    rng = np.random.default_rng(10)
    x_true = np.array([0.0, 0.0, 0.0, 0.0])
    est = TrackEstimator(_cfg(process_noise_q=0.01), 0.0)
    est.add_target(1, [5.0, 0.0, 3.0, 0.0], np.diag([100.0, 0.01, 100.0, 0.01]), 0.0)
    xs, signs = [], []
    for k in range(1, 101):
        t = 0.1 * k
        p = np.array([120.0 + 2.0 * math.sin(t), 0.0, -100.0])  # due north of the target
        b = _bearing(x_true, p, rng, t, sigma=math.radians(1.0))
        signs.append(np.sign(b.az))
        az_hat, _ = bearing_model(est.estimate(t)[1][0], p)
        assert abs(np.angle(np.exp(1j * (b.az - az_hat)))) < 0.2  # small innovation
        est.ingest([b])
        xs.append(est.estimate()[1][0])
    xs = np.array(xs)
    assert min(signs) < 0 < max(signs)  # the raw azimuth did wrap
    assert np.max(np.abs(np.diff(xs[:, [0, 2]], axis=0))) < 5.0  # no jump
    assert np.hypot(xs[-1, 0], xs[-1, 2]) < 5.0


def test_estimate_does_not_mutate_and_predicts():
    rng = np.random.default_rng(11)
    est, _ = _run([[b] for b in _two_uav_stream(rng, duration=2.0)])
    t = est.time
    x, P = est.estimate()[1]
    xf, Pf = est.estimate(t + 5.0)[1]
    xp, Pp = predict_arrays(x[None], P[None], 5.0, est.q)
    assert _close(xf, xp[0], 1e-12) and _close(Pf, Pp[0], 1e-12)
    assert est.time == t and _close(est.estimate()[1][1], P, 0.0)
    Y = est.information(t + 5.0)[1]
    assert _close(Y @ Pf, np.eye(4), 1e-8)
    est.predict_to(t + 5.0)
    assert est.time == t + 5.0 and _close(est.estimate()[1][1], Pf, 1e-12)
    with pytest.raises(ValueError):
        est.estimate(-100.0)


def test_many_targets_batched_equal_single():
    rng = np.random.default_rng(12)
    truths = [np.array([rng.uniform(-50, 50), rng.normal(), rng.uniform(-50, 50), rng.normal()]) for _ in range(9)]
    multi = TrackEstimator(_cfg(), 0.0)
    singles = [TrackEstimator(_cfg(), 0.0) for _ in truths]
    for i, xt in enumerate(truths):
        multi.add_target(i, xt + [10, 0, -10, 0], np.diag([400.0, 4.0, 400.0, 4.0]), 0.0)
        singles[i].add_target(i, xt + [10, 0, -10, 0], np.diag([400.0, 4.0, 400.0, 4.0]), 0.0)
    for k in range(1, 21):
        t = 0.2 * k
        p = _circle(np.array(t))[()]
        bs = [_bearing(transition(t) @ xt, p, rng, t, tid=i) for i, xt in enumerate(truths) if (i + k) % 3]
        assert multi.ingest(bs) == len(bs)
        for b in bs:
            singles[b.target_id].ingest([b])
    est = multi.estimate(4.5)
    for i, s in enumerate(singles):
        x, P = s.estimate(4.5)[i]
        assert _close(est[i][0], x, 1e-9) and _close(est[i][1], P, 1e-9)


def test_late_bearings_re_run_only_their_targets():
    # targets are independent rows: a late bearing re-runs its own target's history,
    # leaves every other target's exactly as it was, and the result equals time order
    rng = np.random.default_rng(31)
    truths = [np.array([rng.uniform(-50, 50), rng.normal(), rng.uniform(-50, 50), rng.normal()]) for _ in range(5)]
    stream = []
    for k in range(1, 31):
        for u in (0, 1):
            t = 0.1 * k + 0.03 * u
            p = _circle(np.array(t))[()] * (1.0 + 0.5 * u)
            stream += [_bearing(transition(t) @ xt, p, rng, t, uav=u, tid=i)
                       for i, xt in enumerate(truths) if (i + k + u) % 3]

    def run(batches, predict_every=None):
        est = TrackEstimator(_cfg(late_window_s=2.0), 0.0)
        for i, xt in enumerate(truths):
            est.add_target(i, xt + [10, 0, -10, 0], np.diag([400.0, 4.0, 400.0, 4.0]), 0.0)
        for bs in batches:
            if predict_every is not None:
                est.predict_to(math.floor(max(b.t for b in bs) / predict_every) * predict_every)
            assert est.ingest(bs) == len(bs)
        return est

    ref = run([[b] for b in stream])
    # UAV 1's bearings of even targets arrive 0.45 s late, in per-frame batches, between empty epochs
    late_key = [b.t + (0.45 if b.uav_id == 1 and b.target_id % 2 == 0 else 0.0) for b in stream]
    order = np.argsort(late_key, kind="stable")
    batches = [[stream[i]] for i in order]
    est = run(batches, predict_every=0.1)
    for t in (est.time - 1.5, est.time - 0.55, est.time, est.time + 5.0):
        got, want = est.estimate(t), ref.estimate(t)
        for i in range(len(truths)):
            assert _close(got[i][0], want[i][0], 1e-9) and _close(got[i][1], want[i][1], 1e-9)
    # one more late bearing of target 0 (at a new time: an inserted epoch) and one at an existing time
    times = list(est._times)
    before = {t: est.estimate(t) for t in times}
    t_new, t_old = times[-5] + 0.01, times[-3]
    p = _circle(np.array(t_new))[()]
    assert est.ingest([_bearing(transition(t_new) @ truths[0], p, rng, t_new, uav=2, tid=0),
                       _bearing(transition(t_old) @ truths[0], p, rng, t_old, uav=2, tid=0)]) == 2
    for t in times:
        after = est.estimate(t)
        for i in range(1, len(truths)):
            assert np.array_equal(after[i][0], before[t][i][0]) and np.array_equal(after[i][1], before[t][i][1])
        if t > t_new:
            assert not np.array_equal(after[0][0], before[t][0][0])


def test_init_from_bearing_hits_the_ground_point():
    est = TrackEstimator(_cfg(), 0.0)
    p = np.array([0.0, 100.0, -100.0])
    tgt = np.array([40.0, 20.0, 0.0])
    az, el = los_az_el(p, tgt)
    assert est.init_from_bearing(Bearing(0.0, 0, p, float(az), float(el), SIGMA, 7), sigma_range=80.0)
    x, P = est.estimate()[7]
    assert np.allclose(x[[0, 2]], tgt[:2], atol=1e-9) and np.allclose(x[[1, 3]], 0.0)
    u = np.array([math.cos(az), math.sin(az)])
    w = np.linalg.eigvalsh(P[::2, ::2])
    assert math.isclose(u @ P[::2, ::2] @ u, 80.0 ** 2, rel_tol=1e-9)  # large along the ray
    r = np.linalg.norm(tgt - p)
    assert math.isclose(w[0], (r * SIGMA) ** 2, rel_tol=1e-9)  # r sigma across it
    assert not est.init_from_bearing(Bearing(0.0, 0, p, 0.0, -0.1, SIGMA, 8))  # above the horizon
    assert not est.init_from_bearing(Bearing(0.0, 0, p, 0.0, 0.5, SIGMA, 7))  # already tracked
    assert est.rejected["no_ground_intersection"] == 1 and est.rejected["duplicate_init"] == 1


def test_trace_replay_reproduces_estimates():
    rng = np.random.default_rng(13)
    bs = _two_uav_stream(rng, duration=3.0)
    arrivals = sorted(bs, key=lambda b: b.t + (0.4 if b.uav_id == 1 else 0.0))
    est, _ = _run([[b] for b in arrivals], record=True)
    est.ingest([dataclasses.replace(bs[-1], az=float("nan"))])  # rejected: not in the replay
    est.add_target(2, [50.0, 0.0, 50.0, 0.0], np.eye(4) * 100.0, est.time - 0.5)
    est.ingest([_bearing(np.array([50.0, 0, 50.0, 0]), np.array([0.0, 0, -100]), rng, est.time + 0.1, tid=2)])
    rebuilt = replay(est.trace)
    orig, new = latest_updates(est.trace), latest_updates(rebuilt.trace)
    assert orig.keys() == new.keys() and len(orig) > 60
    for k in orig:
        assert _close(orig[k][0], new[k][0], 1e-9) and _close(orig[k][1], new[k][1], 1e-9)
    for tid in (1, 2):
        assert _close(est.estimate()[tid][1], rebuilt.estimate(est.time)[tid][1], 1e-9)


# ------------------------------------------------------- planning information


def test_predicted_information_sums_weighted_bearings():
    rng = np.random.default_rng(14)
    T, U, C = 4, 3, 5
    xt = rng.normal(0, 100, (T, 4))
    p = np.concatenate([rng.normal(0, 150, (C, U, 2)), -rng.uniform(80, 150, (C, U, 1))], axis=-1)
    alpha = rng.random((C, U, T)) < 0.6
    beta = rng.random((C, U))
    out = predicted_information(xt, p, alpha, beta, SIGMA)
    assert out.shape == (C, T, 2, 2)
    ref = np.zeros((C, T, 2, 2))
    for c in range(C):
        for u in range(U):
            for t in range(T):
                ref[c, t] += alpha[c, u, t] * beta[c, u] * position_information(xt[t, ::2], p[c, u], SIGMA)
    assert _close(out, ref, 1e-12)


def test_propagate_information_matches_covariance_prediction():
    rng = np.random.default_rng(15)
    F, Q = transition(2.0), process_noise(2.0, 2.5)
    Y = np.stack([np.linalg.inv(_random_spd(rng)) for _ in range(6)])
    ref = np.linalg.inv(F @ np.linalg.inv(Y) @ F.T + Q)
    assert _close(propagate_information(Y, F, Q), ref, 1e-8)
    assert np.allclose(propagate_information(np.zeros((4, 4)), F, Q), 0.0)  # no information stays none


# ------------------------------------------------------------------------ PCRLB


def test_pcrlb_one_step_by_hand():
    x = np.array([[0.0, 1.0, 0.0, 2.0], [1.0, 1.0, 2.0, 2.0]])
    p = np.array([[100.0, 0.0, -100.0], [90.0, 40.0, -100.0]])
    J0 = np.diag([1e-2, 1.0, 1e-2, 1.0])
    out = pcrlb(x, p, np.array([False, True]), 1.0, 2.5, SIGMA, J0)
    H = bearing_jacobian(x[1], p[1])
    R = bearing_noise_cov(SIGMA, bearing_model(x[1], p[1])[1])
    J1 = np.linalg.inv(process_noise(1.0, 2.5) + transition(1.0) @ np.linalg.inv(J0) @ transition(1.0).T)
    J1 = J1 + H.T @ np.linalg.inv(R) @ H
    assert _close(out[0], np.linalg.inv(J0), 1e-12)
    assert _close(out[1], np.linalg.inv(J1), 1e-9)


def _monte_carlo(runs: int, steps: int, dt: float, q: float, seed: int, sigma0=(20.0, 2.0)):
    """Truth from the filter's own motion model; one UAV circling; returns errors, P, PCRLB."""
    ss = np.random.SeedSequence(seed)
    cfg = _cfg(process_noise_q=q)
    P0 = np.diag([sigma0[0] ** 2, sigma0[1] ** 2] * 2)
    L0 = np.linalg.cholesky(P0)
    times = dt * np.arange(1, steps + 1)
    p_uav = _circle(times)
    errs = np.zeros((runs, steps, 4))
    Ps = np.zeros((runs, steps, 4, 4))
    bounds = np.zeros((runs, steps, 4, 4))
    Lq = np.linalg.cholesky(process_noise(dt, q))
    F = transition(dt)
    for r, child in enumerate(ss.spawn(runs)):
        rng = np.random.default_rng(child)
        x_hat0 = np.array([0.0, 1.0, 0.0, 1.0])
        x = x_hat0 + L0 @ rng.standard_normal(4)
        est = TrackEstimator(cfg, 0.0)
        est.add_target(1, x_hat0, P0, 0.0)
        truth = np.zeros((steps, 4))
        for k in range(steps):
            x = F @ x + Lq @ rng.standard_normal(4)
            truth[k] = x
            est.ingest([_bearing(x, p_uav[k], rng, times[k])])
            xe, P = est.estimate()[1]
            errs[r, k], Ps[r, k] = xe - x, P
        J0 = np.linalg.inv(process_noise(dt, q) + F @ P0 @ F.T)  # prior predicted to the first step
        bounds[r] = pcrlb(truth, p_uav, np.ones(steps, bool), dt, q, SIGMA, J0)
    return errs, Ps, bounds


@pytest.fixture(scope="module")
def mc():
    return _monte_carlo(runs=50, steps=100, dt=0.2, q=EstimatorConfig().process_noise_q, seed=2021)


def test_nees_inside_chi_square_band(mc):
    errs, Ps, _ = mc
    runs = errs.shape[0]
    nees = np.einsum("rki,rkij,rkj->rk", errs, np.linalg.inv(Ps), errs).mean(axis=0)
    lo, hi = chi2.ppf([0.005, 0.995], 4 * runs) / runs
    for k in (24, 49, 99):  # 5 s, 10 s, 20 s: far enough apart to be nearly independent
        assert lo <= nees[k] <= hi, (k, nees[k], lo, hi)
    lo95, hi95 = chi2.ppf([0.025, 0.975], 4 * runs) / runs
    assert np.mean((nees >= lo95) & (nees <= hi95)) >= 0.85


def test_innovation_is_the_angle_between_rays_and_descends_its_cost():
    """``|nu| sigma`` is the angle between the predicted and the measured ray; to first order it is the
    azimuth/elevation difference (eqs 42-43); and ``W^T nu = -grad |nu|^2 / 2`` (finite differences), so an
    update and the iterated update's cost agree, also near nadir."""
    from cotrack.estimation import _contribution, _innovation, _line_of_sight, _los_angles, _residual2

    rng = np.random.default_rng(17)
    for k in range(300):
        p = [float(v) for v in rng.uniform(-200, 200, 2)] + [-float(rng.uniform(50, 150))]
        # targets anywhere, a third of them within 5 m of the nadir point
        xn, xe = (np.array(p[:2]) + (rng.uniform(-5, 5, 2) if k % 3 == 0 else rng.uniform(-300, 300, 2))).tolist()
        los = np.array([xn - p[0], xe - p[1], -p[2]])
        u_hat = los / np.linalg.norm(los)
        u = camera.noisy_los(u_hat, 0.1, rng)
        nu = np.array(_innovation(u.tolist(), *_los_angles(*_line_of_sight(xn, xe, p)), SIGMA))
        assert np.linalg.norm(nu) * SIGMA == pytest.approx(math.acos(min(1.0, float(u @ u_hat))), abs=1e-7)
        # first order: a 1e-5 rad error is the az/el difference, azimuth weighted by cos(el)
        az0, el0 = los_az_el(np.array(p), np.array([xn, xe, 0.0]))
        small = az_el_to_unit(az0 + 1e-5, el0 - 2e-5)
        ref = np.array([math.cos(el0) * 1e-5, -2e-5]) / SIGMA
        got = np.array(_innovation(small.tolist(), *_los_angles(*_line_of_sight(xn, xe, p)), SIGMA))
        assert np.allclose(got, ref, rtol=1e-3, atol=1e-8)  # second-order terms ~ (2e-5)^2 / sigma
        # W^T nu (the contribution's a) against the gradient of |nu|^2 in (n, e)
        c = _contribution(xn, xe, p, u.tolist(), SIGMA)
        h = 1e-4
        grad = [(_residual2(xn + h, xe, p, u.tolist(), SIGMA) - _residual2(xn - h, xe, p, u.tolist(), SIGMA)) / (2 * h),
                (_residual2(xn, xe + h, p, u.tolist(), SIGMA) - _residual2(xn, xe - h, p, u.tolist(), SIGMA)) / (2 * h)]
        assert np.allclose(c[3:], -0.5 * np.array(grad), rtol=1e-5, atol=1e-6), (k, c[3:], grad)


def test_a_bearing_from_almost_overhead_moves_the_estimate_towards_the_target():
    """Prior under the UAV, target 8 m east, 100 m below: the update goes east (the az/el chart went north)."""
    est = TrackEstimator(_cfg(), 0.0)
    est.add_target(1, [0.0, 0.0, 0.0, 0.0], np.diag([100.0, 1.0, 100.0, 1.0]), 0.0)
    p = np.array([0.0, 0.0, -100.0])
    az, el = los_az_el(p, np.array([0.0, 8.0, 0.0]))
    assert est.ingest([Bearing(0.0, 0, p, float(az), float(el), SIGMA, 1)]) == 1
    x = est.estimate()[1][0]
    assert x[2] > 4.0 and abs(x[0]) < 1e-9  # the direction of the target, and only it


def test_nees_inside_chi_square_band_near_nadir():
    """A static target seen from 79-84 deg of elevation (a 10-20 m circle at 100 m): still consistent.

    The azimuth/elevation innovation is biased there (mean elevation error
    -0.55 sigma at 85 deg): its position NEES on the 10 m circle (84 deg)
    was 19.5 against a bound of 3.2; the 20 m circle (79 deg) passed with
    it too (2.1).  The rotation between rays is isotropic at any elevation.
    """
    runs, steps = 48, 300
    P0 = np.diag([25.0, 1e-6, 25.0, 1e-6])
    cfg = _cfg(process_noise_q=1e-9)
    for radius in (10.0, 20.0):
        nees = []
        for child in np.random.SeedSequence(84).spawn(runs):
            rng = np.random.default_rng(child)
            x = np.array([0.0, 0.0, 0.0, 0.0]) + np.sqrt(np.diag(P0)) * rng.standard_normal(4) * [1, 0, 1, 0]
            est = TrackEstimator(cfg, 0.0)
            est.add_target(1, [0.0, 0.0, 0.0, 0.0], P0, 0.0)
            for k in range(1, steps + 1):
                t = 0.1 * k
                p = np.array([radius * math.cos(0.15 * t * 10), radius * math.sin(0.15 * t * 10), -100.0])
                est.ingest([_bearing(x, p, rng, t)])
            xe, P = est.estimate()[1]
            e = (xe - x)[::2]
            nees.append(float(e @ np.linalg.solve(P[::2, ::2], e)))
        lo, hi = chi2.ppf([0.005, 0.995], 2 * runs) / runs
        assert lo <= np.mean(nees) <= hi, (radius, np.mean(nees), lo, hi)


def test_pcrlb_bounds_filter_covariance_on_average(mc):
    errs, Ps, bounds = mc
    late = slice(50, None)
    tr_p = np.trace(Ps[:, late, ::2, ::2], axis1=-2, axis2=-1).mean()
    tr_b = np.trace(bounds[:, late, ::2, ::2], axis1=-2, axis2=-1).mean()
    mse = (errs[:, late, ::2] ** 2).sum(axis=-1).mean()
    # the filter is not better than the bound and, at this signal-to-noise ratio, close to it
    assert 0.97 * tr_b <= tr_p <= 1.3 * tr_b
    assert mse >= 0.8 * tr_b  # sampling error of 50 runs x ~10 independent stretches


# ------------------------------------------------------------------ road-aware filter

GRID = RoadGrid(500.0, 100.0, 10.0, 2.0)


def _road_cfg(**kw) -> EstimatorConfig:
    return _cfg(**kw)


def _on_road_state(rng: np.random.Generator, n: int, confident: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """States on random roads of GRID moving along them at 2-5 m/s, with small (or large) covariances."""
    x = np.zeros((n, 4))
    P = np.zeros((n, 4, 4))
    for i in range(n):
        a = int(rng.integers(2))
        speed = rng.uniform(2.0, 5.0) * rng.choice([-1.0, 1.0])
        x[i, 2 * a] = rng.uniform(5.0, 495.0)
        x[i, 2 * (1 - a)] = np.clip(100.0 * rng.integers(0, 6) + rng.normal(0.0, 1.0), 0.0, 500.0)
        x[i, 2 * a + 1] = speed
        x[i, 2 * (1 - a) + 1] = rng.normal(0.0, 0.1)
        s_p, s_v = (rng.uniform(1.0, 5.0), rng.uniform(0.1, 0.5)) if confident else (30.0, 4.0)
        A = rng.normal(size=(4, 4)) * 0.1
        P[i] = np.diag([s_p ** 2, s_v ** 2, s_p ** 2, s_v ** 2]) + A @ A.T
    return x, P


def test_road_grid_validation_and_scenario_switch():
    with pytest.raises(ValueError):
        RoadGrid(500.0, 300.0)
    with pytest.raises(ValueError):
        RoadGrid(-1.0, 100.0)
    urban = load_scenario("urban-2x3")
    g = road_grid(urban)
    assert g == RoadGrid(urban.map.size_m, urban.map.road_spacing_m, urban.map.road_half_width_m,
                         urban.estimator.road_gate_sigma) and g.n_blocks == 5
    assert road_grid(urban.replace(**{"estimator.road_aware": False})) is None
    assert road_grid(load_scenario("j2-single")) is None  # a static target: constant velocity
    assert road_grid(load_scenario("relay-2x1")) is None  # a straight target: constant velocity
    est = TrackEstimator(urban.estimator, 0.0, roads=g)
    assert est.q == urban.estimator.road_process_noise_q and est.iterate
    assert TrackEstimator(urban.estimator, 0.0).q == urban.estimator.process_noise_q


def test_predict_roads_is_constant_velocity_away_from_road_lines():
    rng = np.random.default_rng(21)
    x, P = _on_road_state(rng, 40)
    for i in range(40):  # keep every target mid-block: 20-80 m past a line along its road
        a = 0 if abs(x[i, 1]) > abs(x[i, 3]) else 1
        x[i, 2 * a] = 100.0 * rng.integers(1, 4) + rng.uniform(20.0, 80.0)
    xr, Pr = predict_roads(x, P, 3.0, 0.1, GRID)
    xc, Pc = predict_arrays(x, P, 3.0, 0.1)
    assert np.array_equal(xr, xc) and np.array_equal(Pr, Pc)
    # at rest exactly on an intersection (the scenario's prior): nothing moves, plain CV
    x0 = np.array([[200.0, 0.0, 300.0, 0.0]])
    P0 = np.diag([1e4, 25.0, 1e4, 25.0])[None]
    assert np.array_equal(predict_roads(x0, P0, 5.0, 0.1, GRID)[0], predict_arrays(x0, P0, 5.0, 0.1)[0])


def test_rows_near_roads_equals_its_array_definition():
    """The plain-float pre-test of predict_roads selects exactly the rows of its numpy definition.

    Definition: a moving axis whose swept interval, widened by the road
    tolerance, contains a multiple of the spacing, or a mean off the map;
    checked on random states with values on lines, at the map edge, NaN and
    infinities mixed in.
    """
    sp, size, tol = GRID.spacing_m, GRID.size_m, est_mod._ROAD_TOL_M
    rng = np.random.default_rng(23)
    special = np.array([0.0, sp, 2 * sp, size, -1e-12, size + 1e-9, np.nan, np.inf, -np.inf, 0.0])
    for _ in range(300):
        n = int(rng.integers(1, 12))
        x = rng.uniform(-50.0, size + 50.0, (n, 4))
        x[:, 1::2] = rng.choice([0.0, 1.0, -3.0, 12.0], (n, 2)) * rng.uniform(0.5, 1.5, (n, 2))
        xp = x + rng.uniform(-30.0, 30.0, (n, 4))
        for arr in (x, xp):
            mask = rng.random((n, 4)) < 0.15
            arr[mask] = rng.choice(special, int(mask.sum()))
        p0, p1 = x[:, 0::2], xp[:, 0::2]
        with np.errstate(invalid="ignore"):
            lo, hi = np.minimum(p0, p1) - tol, np.maximum(p0, p1) + tol
            touch = (x[:, 1::2] != 0.0) & (np.ceil(lo / sp) <= np.floor(hi / sp))
        want = np.flatnonzero(touch.any(axis=1) | (p0 < 0.0).any(axis=1) | (p0 > size).any(axis=1))
        assert est_mod._rows_near_roads(x.tolist(), xp.tolist(), sp, size) == want.tolist()


def test_predict_roads_is_independent_of_the_partition_of_time():
    """Intersection and boundary events are found in continuous time: one step equals many (1e-9)."""
    rng = np.random.default_rng(22)
    x, P = _on_road_state(rng, 30)
    one = predict_roads(x, P, 40.0, 0.1, GRID)
    xs, Ps = x, P
    for _ in range(400):
        xs, Ps = predict_roads(xs, Ps, 0.1, 0.1, GRID)
    xr, Pr = x, P
    cuts = np.sort(rng.uniform(0.0, 40.0, 25))
    for dt in np.diff(np.concatenate([[0.0], cuts, [40.0]])):
        xr, Pr = predict_roads(xr, Pr, float(dt), 0.1, GRID)
    for xa, Pa in ((xs, Ps), (xr, Pr)):
        assert _close(xa, one[0], 1e-9) and _close(Pa, one[1], 1e-9)
    # something did happen: most of them went through intersections
    xc = predict_arrays(x, P, 40.0, 0.1)[0]
    assert np.mean(np.abs(one[0] - xc).max(axis=1) > 1.0) > 0.5


def _branch_monte_carlo(x, P, t_cross, dt, ways, q, rng, n=200_000):
    """Samples of the exact branch model: predict to the crossing, turn each sample about the
    intersection along a uniformly chosen way (projected on the road), predict the rest."""
    F1, F2 = transition(t_cross), transition(dt - t_cross)
    L1 = np.linalg.cholesky(P)
    s = (x + rng.standard_normal((n, 4)) @ L1.T) @ F1.T
    s += rng.standard_normal((n, 4)) @ np.linalg.cholesky(process_noise(t_cross, q)).T
    xm = F1 @ x
    c = np.array([round(xm[0] / 100.0) * 100.0, round(xm[2] / 100.0) * 100.0])
    s[:, [0, 2]] -= np.array([xm[0], xm[2]]) - c  # project the mean on the intersection
    k = rng.integers(len(ways), size=n)
    out = np.empty_like(s)
    for j, R in enumerate(ways):
        sel = k == j
        rp = (s[sel][:, [0, 2]] - c) @ R.T + c     # position offset and error turned about c
        rv = s[sel][:, [1, 3]] @ R.T                # velocity turned
        out[sel] = np.column_stack([rp[:, 0], rv[:, 0], rp[:, 1], rv[:, 1]])
    out = out @ F2.T + rng.standard_normal((n, 4)) @ np.linalg.cholesky(process_noise(dt - t_cross, q)).T
    return out.mean(axis=0), np.cov(out.T)


@pytest.mark.parametrize("start, vel, ways", [
    # interior intersection (200, 200) reached moving north: forward, east, west
    ([190.0, 0.0, 200.0, 0.0], [4.0, 0.0], "fwd east west"),
    # on the east edge (300, 500) moving north: forward or west
    ([290.0, 0.0, 500.0, 0.0], [4.0, 0.0], "fwd west"),
    # corner (500, 0) reached moving north along the west edge: east only (deterministic)
    ([490.0, 0.0, 0.0, 0.0], [4.0, 0.0], "east"),
])
def test_intersection_branches_are_moment_matched(start, vel, ways):
    x = np.array(start)
    x[1], x[3] = vel
    P = np.diag([4.0, 0.04, 4.0, 0.04])
    R = {"fwd": np.eye(2), "east": np.array([[0.0, -1.0], [1.0, 0.0]]), "west": np.array([[0.0, 1.0], [-1.0, 0.0]])}
    t_cross, dt, q = 10.0 / 4.0, 6.0, 0.1
    xr, Pr = predict_roads(x[None], P[None], dt, q, GRID)
    m, C = _branch_monte_carlo(x, P, t_cross, dt, [R[w] for w in ways.split()], q, np.random.default_rng(23))
    n = 200_000
    sd = np.sqrt(np.diag(C))
    assert np.all(np.abs(xr[0] - m) <= 5.0 * sd / math.sqrt(n)), (xr[0], m)
    se = np.sqrt((np.outer(np.diag(C), np.diag(C)) + C ** 2) / n)  # sampling std of each covariance entry
    assert np.all(np.abs(Pr[0] - C) <= 5.0 * se), (Pr[0], C)
    if ways == "east":  # one way: an exact turn, the speed kept
        assert xr[0, 1] == pytest.approx(0.0, abs=1e-12) and xr[0, 3] == pytest.approx(4.0)
    if ways == "fwd east west":  # the mean slows to a third along the old road
        assert xr[0, 1] == pytest.approx(4.0 / 3.0) and xr[0, 3] == pytest.approx(0.0, abs=1e-12)


def test_predict_roads_keeps_estimates_on_the_map():
    rng = np.random.default_rng(24)
    x = np.column_stack([rng.uniform(0, 500, 200), rng.normal(0, 4, 200), rng.uniform(0, 500, 200),
                         rng.normal(0, 4, 200)])
    P = np.broadcast_to(np.diag([100.0, 16.0, 100.0, 16.0]), (200, 4, 4)).copy()
    xs, Ps = x, P
    for _ in range(10):
        xs, Ps = predict_roads(xs, Ps, 12.0, 0.1, GRID)
        assert np.all((xs[:, 0::2] >= 0.0) & (xs[:, 0::2] <= 500.0))
        assert np.all(np.linalg.eigvalsh(Ps) > 0.0)
    # heading off the east edge: stops on it, no velocity outward
    xe, _ = predict_roads(np.array([[250.0, 0.0, 480.0, 4.0]]), np.diag([400.0, 9.0, 400.0, 9.0])[None],
                          30.0, 0.1, GRID)
    assert xe[0, 2] == 500.0 and xe[0, 3] <= 0.0


def test_uncertain_direction_is_not_branched():
    """The gate: an estimate whose speed along the road is within k stds of 0 is predicted straight."""
    x = np.array([[190.0, 4.0, 200.0, 0.0]])
    P = np.diag([4.0, 9.0, 4.0, 9.0])[None]  # 3 m/s std: 4 m/s is not 2 stds
    assert np.array_equal(predict_roads(x, P, 6.0, 0.1, GRID)[0], predict_arrays(x, P, 6.0, 0.1)[0])
    P = np.diag([4.0, 0.25, 400.0 ** 2, 0.25])[None]  # across the road: 400 m std, not on a known road
    assert np.array_equal(predict_roads(x, P, 6.0, 0.1, GRID)[0], predict_arrays(x, P, 6.0, 0.1)[0])
    x2 = np.array([[190.0, 4.0, 200.0, 3.0]])  # 37 deg off the road
    P = np.diag([4.0, 0.04, 4.0, 0.04])[None]
    assert np.array_equal(predict_roads(x2, P, 6.0, 0.1, GRID)[0], predict_arrays(x2, P, 6.0, 0.1)[0])


def test_road_constraint_mid_block_only():
    x = [150.0, 3.0, 204.0, 0.4]
    P = np.diag([9.0, 0.09, 9.0, 0.09]).tolist()
    xn, Pn = road_constrain(x, P, GRID)
    # moved toward the centre line e = 200, speed across the road toward 0, its variance down
    assert abs(xn[2] - 200.0) < 4.0 and abs(xn[3]) < 0.4 and Pn[3][3] < P[3][3] and Pn[2][2] < P[2][2]
    assert xn[1] == pytest.approx(3.0, abs=0.05) and np.all(np.linalg.eigvalsh(np.array(Pn)) > 0)
    assert np.array_equal(np.array(Pn), np.array(Pn).T)
    near = [195.0, 3.0, 204.0, 0.4]  # 5 m before an intersection: may be turning, untouched
    assert road_constrain(near, P, GRID) == (near, P)
    vague = [150.0, 3.0, 204.0, 0.4]
    Pv = np.diag([9.0, 0.09, 9.0, 9.0]).tolist()  # speed across the road unknown: branch not resolved
    assert road_constrain(vague, Pv, GRID) == (vague, Pv)


def test_posterior_jumping_past_an_intersection_is_branched():
    P = np.diag([4.0, 0.04, 4.0, 0.04]).tolist()
    x0 = [197.0, 4.0, 200.0, 0.0]
    x1 = [203.0, 4.0, 200.0, 0.0]  # an update moved it past the line n = 200
    xb, Pb = road_posterior_crossing(x0, x1, P, GRID)
    assert xb[1] == pytest.approx(4.0 / 3.0) and Pb[3][3] > 4.0  # forward / east / west
    # the forward branch keeps the 3 m past the line, the turns carry it along the crossing road
    assert xb[0] == pytest.approx(200.0 + 3.0 / 3.0) and xb[2] == pytest.approx(200.0)
    assert road_posterior_crossing(x1, [206.0, 4.0, 200.0, 0.0], P, GRID)[0] == [206.0, 4.0, 200.0, 0.0]


def _road_truth(duration: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One road target of urban-2x3's city (RoadTargets), sampled at 10 Hz: times, states (K, 4)."""
    s = load_scenario("urban-2x3")
    city = build_city(s.map, rng)
    tg = RoadTargets.from_config(city, dataclasses.replace(s.targets, count=1), rng)
    t = 0.1 * np.arange(1, int(round(duration * 10)) + 1)
    traj = np.empty((t.size, 4))
    for k in range(t.size):
        tg.step(0.1, rng)
        traj[k, 0::2], traj[k, 1::2] = tg.pos[0], tg.vel[0]
    return t, traj


def _road_stream(rng: np.random.Generator, duration: float = 40.0):
    """Bearings of one road target from two UAVs circling it 100 m out (UAV 1's camera 0.05 s later)."""
    t, traj = _road_truth(duration, rng)
    bs = []
    for k in range(t.size):
        for u, (off, r, alt) in enumerate(((0.0, 100.0, 100.0), (0.05, 150.0, 120.0))):
            ph = 0.15 * (t[k] + off) + 2.0 * u
            xt = traj[k] + off * np.array([traj[k, 1], 0.0, traj[k, 3], 0.0])  # 0.05 s on
            p = np.array([xt[0] + r * math.cos(ph), xt[2] + r * math.sin(ph), -alt])
            bs.append(_bearing(xt, p, rng, t[k] + off, uav=u))
    x0 = traj[0].copy()
    return bs, x0


def _road_run(chunks, record=True, predict_every=None):
    est = TrackEstimator(_road_cfg(), 0.0, record=record, roads=GRID)
    est.add_target(1, chunks[0][0][1], np.diag([100.0, 4.0, 100.0, 4.0]), 0.0)
    n = 0
    for c in chunks[1:]:
        if predict_every is not None and c:
            est.predict_to(math.floor(max(b.t for b in c) / predict_every) * predict_every)
        n += est.ingest(c)
    return est, n


def test_road_filter_late_bearings_empty_epochs_and_replay_are_exact():
    rng = np.random.default_rng(25)
    bs, x0 = _road_stream(rng)
    head = [[(None, x0)]]
    ref, n_ref = _road_run(head + [[b] for b in bs])
    late, n_late = _road_run(head + [[b] for b in sorted(bs, key=lambda b: b.t + (0.7 if b.uav_id else 0.0))],
                             record=True)
    agent, n_ag = _road_run(head + [[b] for b in bs], predict_every=0.1)  # empty epochs between bearings
    assert n_ref == n_late == n_ag == len(bs) and ref.rejected == late.rejected == {}
    want = latest_updates(ref.trace)
    for est in (late, agent):  # every posterior of the history, and predictions past it
        got = latest_updates(est.trace)
        assert got.keys() == want.keys()
        for k in want:
            assert _close(got[k][0], want[k][0], 1e-9) and _close(got[k][1], want[k][1], 1e-9)
        for t in (est.time - 2.0, est.time, est.time + 15.0):
            assert _close(est.estimate(t)[1][0], ref.estimate(t)[1][0], 1e-9)
            assert _close(est.estimate(t)[1][1], ref.estimate(t)[1][1], 1e-9)
    assert isinstance(late.trace[0], TraceStart) and late.trace[0].roads == GRID
    rebuilt = replay(late.trace)
    orig, new = latest_updates(late.trace), latest_updates(rebuilt.trace)
    assert orig.keys() == new.keys() and len(orig) > 300
    for k in orig:
        assert _close(orig[k][0], new[k][0], 1e-9) and _close(orig[k][1], new[k][1], 1e-9)


def test_iterated_update_reacquires_a_far_prior():
    """A lost target seen again from almost overhead: the one-step EKF overshoots, the iterated update does not."""
    truth = np.array([100.0, 0.0, 190.0, 4.5])
    p = np.array([60.0, 180.0, -110.0])
    az, el = los_az_el(p, np.array([truth[0], truth[2], 0.0]))
    x0 = np.array([71.0, -1.6, 61.0, -2.1])
    P0 = np.array([[2200.0, 128.0, -132.0, -7.2], [128.0, 8.0, -7.1, -0.4],
                   [-132.0, -7.1, 4170.0, 239.0], [-7.2, -0.4, 239.0, 14.3]])
    out = {}
    for it in (False, True):
        est = TrackEstimator(_road_cfg(road_iterated_update=it), 0.0, roads=GRID)
        est.add_target(1, x0, P0, 0.0)
        est.ingest([Bearing(0.0, 0, p, float(az), float(el), SIGMA, 1)])
        out[it] = est.estimate()[1]
    err = {k: math.hypot(v[0][0] - truth[0], v[0][2] - truth[2]) for k, v in out.items()}
    assert err[True] < 5.0 and err[False] > 15.0  # measured: 3.7 and 17.5 m
    P = out[True][1]
    assert np.all(np.linalg.eigvalsh(P) > 0.0)
    # the answer lies on the bearing's ray: the measured direction, reproduced to its noise
    az_hat, el_hat = bearing_model(out[True][0], p)
    assert abs(az_hat - az) < SIGMA and abs(el_hat - el) < SIGMA


def test_an_update_small_against_its_range_is_not_iterated_and_loses_little(monkeypatch):
    """Seeded geometries: an update moving the mean by at most _ITERATE_REL of the nearest sensor's
    horizontal range is the one-pass EKF's, bit for bit, and the iteration it skips would have moved
    the mean by under a tenth of its std and changed no position variance by a quarter."""
    rule = est_mod._ITERATE_REL
    worst = [0.0, 0.0]
    rng = np.random.default_rng(3)
    skipped = 0
    for _ in range(200):
        p = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), -100.0])
        truth = np.array([rng.uniform(60, 200), 0.0, rng.uniform(-100, 100), 0.0])
        s0 = rng.uniform(3, 40)
        x0 = truth + np.array([rng.normal(0, s0), 0.0, rng.normal(0, s0), 0.0])
        P0 = np.diag([s0 ** 2, 4.0, s0 ** 2, 4.0])
        bs = [_bearing(truth, p, rng, 0.0) for _ in range(int(rng.integers(1, 6)))]
        out = {}
        for mode, rel in (("rule", rule), ("always", 0.0), ("never", None)):
            monkeypatch.setattr(est_mod, "_ITERATE_REL", 0.0 if rel is None else rel)
            est = TrackEstimator(_cfg(), 0.0)
            est.iterate = rel is not None
            est.add_target(1, x0, P0, 0.0)
            est.ingest(bs)
            out[mode] = est.estimate()[1]
        x, P = out["never"]  # the one-pass posterior, which the rule measures the move by
        moved = math.hypot(x[0] - x0[0], x[2] - x0[2])
        if not 1.0 < moved <= rule * math.hypot(x[0] - p[0], x[2] - p[1]):
            continue
        skipped += 1
        assert np.array_equal(out["rule"][0], x) and np.array_equal(out["rule"][1], P)
        xi, Pi = out["always"]
        shift = math.hypot(x[0] - xi[0], x[2] - xi[2]) / math.sqrt(np.linalg.eigvalsh(Pi[::2, ::2]).max())
        ratio = np.linalg.eigvals(np.linalg.solve(Pi[::2, ::2], P[::2, ::2])).real
        worst = [max(worst[0], shift), max(worst[1], float(np.abs(ratio - 1.0).max()))]
    assert skipped >= 30 and worst[0] < 0.1 and worst[1] < 0.25, (skipped, worst)


def test_road_filter_is_more_consistent_and_accurate_on_road_targets():
    """Seeded Monte Carlo on RoadTargets truth with observation gaps: road-aware against constant velocity."""
    res = {}
    for roads in (None, GRID):
        nees, along, err2 = [], [], []
        rng = np.random.default_rng(26)
        for _ in range(16):
            t, traj = _road_truth(80.0, rng)
            cfg = _road_cfg()
            est = TrackEstimator(cfg, 0.0, roads=roads)
            est.add_target(1, traj[0], np.diag([100.0, 4.0, 100.0, 4.0]), 0.0)
            for k in range(t.size):
                ph = 0.15 * t[k]
                p = np.array([traj[k, 0] + 100 * math.cos(ph), traj[k, 2] + 100 * math.sin(ph), -100.0])
                if t[k] < 20.0 or (t[k] - 20.0) % 25.0 < 10.0:  # seen 10 s in every 25 s
                    est.ingest([_bearing(traj[k], p, rng, t[k])])
                if t[k] >= 20.0 and k % 5 == 0:
                    x, P = est.estimate(t[k])[1]
                    e = x - traj[k]
                    nees.append(float(e @ np.linalg.solve(P, e)))
                    a = [0, 1] if abs(traj[k, 1]) >= abs(traj[k, 3]) else [2, 3]
                    along.append(float(e[a] @ np.linalg.solve(P[np.ix_(a, a)], e[a])))
                    err2.append(e[0] ** 2 + e[2] ** 2)
        res[roads is not None] = (np.array(nees), np.array(along), math.sqrt(np.mean(err2)))
    cv, road = res[False], res[True]
    tail = [float(np.mean(r[0] > chi2.ppf(0.99, 4))) for r in (cv, road)]
    # the constant-velocity filter is over-confident after every turn (several times the 1 % of
    # NEES samples a consistent filter has beyond the chi-square 99 % point); the road model is not
    assert tail[1] < 0.03 and tail[1] < 0.6 * tail[0], tail
    assert 1.5 < road[1].mean() < 3.0     # along-track error: about chi-square with 2 dof
    assert road[2] < 0.8 * cv[2]          # and more accurate


@pytest.mark.parametrize("t", [math.nan, math.inf, -math.inf, 1e200 * 1e200])
def test_an_estimate_at_a_time_that_is_not_one_is_refused(t):
    """inf predicted every estimate to NaN without a word; NaN said 'older than the history'."""
    est = TrackEstimator(load_scenario("urban-2x3").estimator, 0.0)
    est.init_from_prior(1, [100.0, 200.0])
    with pytest.raises(ValueError, match="is not a time"):
        est.estimate_arrays(t)
    ids, x, _P = est.estimate_arrays(0.5)
    assert ids == [1] and np.all(np.isfinite(x))
