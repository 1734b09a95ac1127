"""Benchmark of the target estimator (thesis ch. 3, eqs 7-9, 34-48).

Three parts, one JSON object:

* **Chapter 3 reproduction** (thesis Figures 5-8): one UAV circling at
  constant altitude above a stationary target (preset ``ekf-static``) and a
  target moving north-east (``ekf-moving``).  The UAV flies
  :func:`cotrack.aircraft.step_aircraft` with the constant roll of the circle
  through its start about the target's start, the gimbal tracks the true
  target (:func:`cotrack.aircraft.gimbal_command`,
  :func:`cotrack.aircraft.step_gimbal`), and every frame goes through the
  camera model: :func:`cotrack.camera.project`, noisy pixels,
  :func:`cotrack.camera.pixels_to_az_el` with the UAV's telemetry.  The
  filter runs at ``estimator.step_s`` and fuses the frames at
  ``camera.rate_hz``.  With ``figures=DIR`` it writes
  ``fig5_static_tracks.png``, ``fig6_static_errors.png``,
  ``fig7_moving_tracks.png`` and ``fig8_moving_errors.png``.
* **Monte Carlo consistency**: ``runs`` runs whose truth is drawn from the
  filter's own motion model (prior, then white-noise acceleration with the
  same ``q``), the UAV circling as in ``ekf-moving``; NEES, its chi-square
  band, position RMSE against the posterior Cramer-Rao bound.
* **Timing** of the hot paths: one bearing update, a 9-target prediction, the
  planner's batched information (5 UAVs x 9 targets x 500 candidates).

``q_study`` runs the filter on road-bound targets of
:class:`cotrack.world.RoadTargets` for several process noise densities, the
evidence behind the chosen ``estimator.process_noise_q``; ``road_study``
compares the road-aware filter with it (continuous and intermittent
observation), the evidence behind ``estimator.road_process_noise_q``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from cotrack import camera
from cotrack.aircraft import AircraftState, GimbalState, gimbal_command, step_aircraft, step_gimbal
from cotrack.config import EstimatorConfig, Scenario, load_scenario
from cotrack.estimation import (
    Bearing,
    TrackEstimator,
    pcrlb,
    position_information,
    predict_arrays,
    predict_roads,
    predicted_information,
    process_noise,
    transition,
)
from cotrack.files import write_atomic

__all__ = ["run", "chapter3", "consistency", "timing", "q_study", "road_study"]

G = 9.80665


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


# ------------------------------------------------------------------ flight


def _altitude(s: Scenario) -> float:
    if isinstance(s.uavs.altitude_m, list):
        return float(s.uavs.altitude_m[0])
    return s.map.building_height_m[1] + s.uavs.altitude_clearance_m


def _circle_roll(s: Scenario, centre: Sequence[float]) -> tuple[AircraftState, float]:
    """Initial state and constant roll of the circle through the UAV's start about ``centre``."""
    if not isinstance(s.uavs.start, list):
        raise ValueError("the chapter-3 benchmark needs a fixed uavs.start")
    n0, e0, hdg_deg = s.uavs.start[0]
    hdg = math.radians(hdg_deg)
    cn, ce = centre[0] - n0, centre[1] - e0
    radius = math.hypot(cn, ce)
    # turn toward the centre: left (negative roll) when the centre is left of the heading
    side = math.copysign(1.0, math.cos(hdg) * ce - math.sin(hdg) * cn)
    roll = side * math.atan(s.uavs.speed_mps ** 2 / (G * radius))
    roll = max(-s.uavs.roll_limit_rad, min(s.uavs.roll_limit_rad, roll))
    state = AircraftState(n=[n0], e=[e0], chi=[hdg], roll=[roll], alt=[_altitude(s)])
    return state, roll


def _fly(s: Scenario, centre: Sequence[float], steps: int, dt: float) -> dict[str, np.ndarray]:
    """UAV positions, roll and course at ``k dt``, ``k = 0..steps-1``, circling with a constant roll."""
    state, roll_cmd = _circle_roll(s, centre)
    p, roll, chi = np.empty((steps, 3)), np.empty(steps), np.empty(steps)
    for k in range(steps):
        p[k], roll[k], chi[k] = state.p_ned[0], state.roll[0], state.chi[0]
        state = step_aircraft(state, [roll_cmd], dt, speed=s.uavs.speed_mps,
                              roll_gain=s.uavs.roll_gain, roll_limit=s.uavs.roll_limit_rad)
    return {"p": p, "roll": roll, "chi": chi}


def _frames(s: Scenario, fl: dict[str, np.ndarray], truth_ne: np.ndarray, dt: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera bearings along a flight, vectorised over runs.

    Parameters
    ----------
    truth_ne : ndarray, shape (R, K, 2)
        True target positions of ``R`` runs at the ``K`` filter steps.

    Returns
    -------
    frame : ndarray of bool, shape (K,)
        Steps with a camera frame.
    az, el : ndarray, shape (K, R)
        Measured bearings (NaN where the target is not visible or no frame).
    """
    R, K, _ = truth_ne.shape
    every = max(1, round(1.0 / (s.camera.rate_hz * dt)))
    frame = (np.arange(K) % every) == 0
    tgt = np.concatenate([truth_ne, np.zeros((R, K, 1))], axis=-1)
    az_m = np.full((K, R), np.nan)
    el_m = np.full((K, R), np.nan)
    p, roll, chi = fl["p"], fl["roll"], fl["chi"]
    az_c, el_c = gimbal_command(p[0], roll[0], 0.0, chi[0], tgt[:, 0], s.gimbal)
    gim = GimbalState(az_c, el_c)  # pointing at the target from the start
    for k in range(K):
        if frame[k]:
            px, vis = camera.project(p[k], roll[k], 0.0, chi[k], gim.az, gim.el, tgt[:, k], s.camera)
            if vis.any():
                noisy = camera.noisy_pixels(px[vis], s.camera, rng)
                a, e = camera.pixels_to_az_el(noisy, roll[k], 0.0, chi[k], gim.az[vis], gim.el[vis], s.camera)
                ok = np.isfinite(a)
                idx = np.flatnonzero(vis)[ok]
                az_m[k, idx], el_m[k, idx] = a[ok], e[ok]
        if k + 1 < K:
            az_c, el_c = gimbal_command(p[k + 1], roll[k + 1], 0.0, chi[k + 1], tgt[:, k + 1], s.gimbal)
            gim = step_gimbal(gim, az_c, el_c, dt, s.gimbal)
    return frame, az_m, el_m


# ------------------------------------------------------------ chapter 3


@dataclass
class _Case:
    t: np.ndarray          # (K,)
    p_uav: np.ndarray      # (K, 3)
    truth: np.ndarray      # (K, 4)
    x: np.ndarray          # (K, 4) estimates (NaN before the first detection)
    P: np.ndarray          # (K, 4, 4)
    info_cum: np.ndarray   # (K, 2) cumulative measurement information, N and E
    n_bearings: int


def _truth_from_config(s: Scenario, t: np.ndarray) -> np.ndarray:
    """``[n, v_n, e, v_e]`` of target 0 (static or straight) at times ``t``."""
    n0, e0 = s.targets.start[0]
    if s.targets.motion == "static":
        v = np.zeros(2)
    elif s.targets.motion == "straight":
        hd = math.radians(s.targets.heading_deg[0])
        speed = 0.5 * (s.targets.speed_mps[0] + s.targets.speed_mps[1])
        v = speed * np.array([math.cos(hd), math.sin(hd)])
    else:
        raise ValueError("chapter 3 needs a static or straight target")
    return np.column_stack([n0 + v[0] * t, np.full_like(t, v[0]), e0 + v[1] * t, np.full_like(t, v[1])])


def chapter3(s: Scenario, rng: np.random.Generator) -> _Case:
    """One chapter-3 run: circling UAV, camera bearings, EKF initialised from the first bearing."""
    dt = s.estimator.step_s
    K = int(round(s.mission.duration_s / dt)) + 1
    t = dt * np.arange(K)
    truth = _truth_from_config(s, t)
    fl = _fly(s, s.targets.start[0], K, dt)
    frame, az, el = _frames(s, fl, truth[None, :, ::2], dt, rng)
    sigma = s.camera.noise_rad
    est = TrackEstimator(s.estimator, 0.0)
    xs, Ps = np.full((K, 4), np.nan), np.full((K, 4, 4), np.nan)
    info = np.zeros((K, 2))
    acc = np.zeros(2)
    n_b = 0
    for k in range(K):
        if np.isfinite(az[k, 0]):
            b = Bearing(t[k], 0, fl["p"][k], float(az[k, 0]), float(el[k, 0]), sigma, 0)
            if not est.ids:
                est.init_from_bearing(b)
            else:
                # information the filter takes in, at its linearisation point (the prediction to t)
                x_lin = est.estimate(t[k])[0][0]
                acc += np.diag(position_information(x_lin[::2], fl["p"][k], sigma))
                n_b += est.ingest([b])
        info[k] = acc
        if est.ids:
            xs[k], Ps[k] = est.estimate(t[k])[0]
    return _Case(t, fl["p"], truth, xs, Ps, info, n_b)


def _case_summary(c: _Case, settle_s: float = 10.0) -> dict:
    e = c.x - c.truth
    sd = np.sqrt(np.diagonal(c.P, axis1=1, axis2=2))
    ok = np.isfinite(e[:, 0])
    late = ok & (c.t >= settle_s)
    within = (np.abs(e[late]) <= 3.0 * sd[late]).mean(axis=0)
    pos = np.hypot(e[:, 0], e[:, 2])
    return {
        "bearings": int(c.n_bearings),
        "final_pos_error_m": float(pos[-1]),
        "final_pos_sigma_m": float(np.sqrt(c.P[-1, 0, 0] + c.P[-1, 2, 2])),
        "rmse_pos_after_%ds_m" % settle_s: float(np.sqrt(np.mean(pos[late] ** 2))),
        "within_3sigma_after_%ds" % settle_s: dict(zip(("n", "vn", "e", "ve"), map(float, within))),
        "info_cum_final_ne": [float(v) for v in c.info_cum[-1]],
        "min_slant_range_m": float(np.min(np.linalg.norm(
            c.p_uav - np.column_stack([c.truth[:, 0], c.truth[:, 2], np.zeros(len(c.t))]), axis=1))),
        "max_slant_range_m": float(np.max(np.linalg.norm(
            c.p_uav - np.column_stack([c.truth[:, 0], c.truth[:, 2], np.zeros(len(c.t))]), axis=1))),
    }


def _figures(c: _Case, title: str, tracks_png: Path, errors_png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(c.p_uav[:, 1], c.p_uav[:, 0], -c.p_uav[:, 2], "k-", lw=0.8, label="UAV")
    ax.plot([c.p_uav[0, 1]], [c.p_uav[0, 0]], [-c.p_uav[0, 2]], "ro", label="UAV start")
    ax.plot(c.truth[:, 2], c.truth[:, 0], 0 * c.t, "b-", lw=2, label="true target")
    ax.plot([c.truth[0, 2]], [c.truth[0, 0]], [0], "b*", ms=12)
    ax.plot(c.x[:, 2], c.x[:, 0], 0 * c.t, "c-", lw=1, label="estimate")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("altitude [m]")
    ax.set_title(f"(a) {title}: UAV and target, 3-D view")
    ax.legend(loc="upper left", fontsize=8)
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.plot(c.t, c.info_cum[:, 0], "b-", label="N (cumulative bearing information)")
    ax2.plot(c.t, c.info_cum[:, 1], "r-", label="E (cumulative bearing information)")
    with np.errstate(invalid="ignore", divide="ignore"):
        Y = np.linalg.inv(np.where(np.isfinite(c.P), c.P, np.eye(4)))
    ok = np.isfinite(c.x[:, 0])
    ax2.plot(c.t[ok], Y[ok, 0, 0], "b:", lw=0.8, label="N (filter $P^{-1}$)")
    ax2.plot(c.t[ok], Y[ok, 2, 2], "r:", lw=0.8, label="E (filter $P^{-1}$)")
    ax2.set_yscale("log")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("Fisher information [1/m$^2$]")
    ax2.set_title("(b) Fisher information")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    write_atomic(tracks_png, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)

    fig, axs = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    names = ("north [m]", "v north [m/s]", "east [m]", "v east [m/s]")
    e = c.x - c.truth
    sd = np.sqrt(np.diagonal(c.P, axis1=1, axis2=2))
    for i, ax in enumerate(axs.T.ravel()):
        ax.plot(c.t, e[:, i], "b-", lw=0.8, label="error")
        ax.plot(c.t, 3 * sd[:, i], "r-", lw=0.8, label=r"$\pm 3\sigma$")
        ax.plot(c.t, -3 * sd[:, i], "r-", lw=0.8)
        lim = np.nanpercentile(3 * sd[:, i], 90) * 1.5
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(names[i])
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8)
    for ax in axs[1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"{title}: state estimation errors and 3-sigma bounds")
    fig.tight_layout()
    write_atomic(errors_png, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


# ------------------------------------------------------------ consistency


MC_PRIOR = (20.0, 1.0)
"""Prior stds (position m, velocity m/s) of the Monte Carlo: an established track.

The consistency test checks the filter's model (``q``, ``R``); with this
prior the first linearisation is within ~15 % of the range.  The scenario's
``init_sigma_*`` ("high", 100 m at ~140 m range) is run as well and reported
under ``consistency_config_prior``: its first bearings are in the EKF's
non-linear regime."""


def consistency(s: Scenario, runs: int, seed: int,
                sigma0: tuple[float, float] | None = MC_PRIOR) -> dict:
    """NEES and RMSE / PCRLB over ``runs`` runs with truth from the filter's own model.

    The truth starts from the filter's prior (``x0 ~ N(x_hat0, P0)``: the
    scenario target's start and velocity, stds ``sigma0`` or the scenario's
    ``estimator.init_sigma_*`` when None) and moves with white-noise
    acceleration of the filter's ``q``; the UAV circles as in the scenario;
    bearings come from the camera model (gimbal on the true target).

    The bound is :func:`cotrack.estimation.pcrlb` along each run's true
    trajectory (the frames in which the camera saw the target), averaged over
    the runs; ``rmse_over_pcrlb_unconditional`` uses instead the expected
    bearing information over the runs in one recursion (the unconditional
    PCRLB of Tichavsky et al., computed with a relative-geometry trick: each
    run is a virtual observer at ``p_uav - p_target`` seen from a target at
    the origin, weighted ``1 / runs``).
    """
    cfg = s.estimator
    dt, q = cfg.step_s, cfg.process_noise_q
    K = int(round(s.mission.duration_s / dt)) + 1
    t = dt * np.arange(K)
    ss = np.random.SeedSequence(seed)
    rng_truth, rng_noise = (np.random.default_rng(c) for c in ss.spawn(2))
    x_hat0 = _truth_from_config(s, np.zeros(1))[0]
    sp, sv = (cfg.init_sigma_pos_m, cfg.init_sigma_vel_mps) if sigma0 is None else sigma0
    P0 = np.diag([sp * sp, sv * sv, sp * sp, sv * sv])
    F, Lq = transition(dt), np.linalg.cholesky(process_noise(dt, q))
    X = np.empty((runs, K, 4))
    X[:, 0] = x_hat0 + rng_truth.standard_normal((runs, 4)) @ np.linalg.cholesky(P0).T
    for k in range(1, K):
        X[:, k] = X[:, k - 1] @ F.T + rng_truth.standard_normal((runs, 4)) @ Lq.T
    fl = _fly(s, s.targets.start[0], K, dt)
    frame, az, el = _frames(s, fl, X[:, :, ::2], dt, rng_noise)
    sigma = s.camera.noise_rad
    xs = np.empty((runs, K, 4))
    Ps = np.empty((runs, K, 4, 4))
    for r in range(runs):
        est = TrackEstimator(cfg, 0.0)
        est.add_target(0, x_hat0, P0, 0.0)
        for k in range(K):
            if np.isfinite(az[k, r]):
                est.ingest((Bearing(t[k], 0, fl["p"][k], float(az[k, r]), float(el[k, r]), sigma, 0),))
            _, x, P = est.estimate_arrays(t[k])
            xs[r, k], Ps[r, k] = x[0], P[0]
    err = xs - X
    nees = np.einsum("rki,rkij,rkj->rk", err, np.linalg.inv(Ps), err)
    nees_run_avg = nees.mean(axis=0)
    band = chi2.ppf([0.025, 0.975], 4 * runs) / runs
    in_band = (nees_run_avg >= band[0]) & (nees_run_avg <= band[1])
    seen = np.isfinite(az)                                    # (K, R)
    J0 = np.linalg.inv(P0)
    bound = np.mean([pcrlb(X[r], fl["p"], seen[:, r], dt, q, sigma, J0) for r in range(runs)], axis=0)
    p_rel = fl["p"][:, None, :] - np.concatenate([X[:, :, ::2], np.zeros((runs, K, 1))], axis=-1).transpose(1, 0, 2)
    bound_u = pcrlb(np.zeros((K, 4)), p_rel, seen / runs, dt, q, sigma, J0)
    rmse = np.sqrt((err[:, :, ::2] ** 2).sum(axis=-1).mean(axis=0))
    crlb = np.sqrt(bound[:, 0, 0] + bound[:, 2, 2])
    crlb_u = np.sqrt(bound_u[:, 0, 0] + bound_u[:, 2, 2])
    late = t >= 20.0
    ratio = rmse / crlb
    return {
        "nees_mean": float(nees_run_avg.mean()),
        "nees_band": [float(band[0]), float(band[1])],
        "nees_steps_in_band": float(in_band.mean()),
        "nees_mean_after_20s": float(nees_run_avg[late].mean()),
        "nees_steps_in_band_after_20s": float(in_band[late].mean()),
        "nees_max": float(nees_run_avg.max()),
        "nees_max_at_s": float(t[np.argmax(nees_run_avg)]),
        "rmse_over_pcrlb": float(ratio[late].mean()),
        "rmse_over_pcrlb_unconditional": float((rmse / crlb_u)[late].mean()),
        "filter_sigma_over_pcrlb": float((np.sqrt((Ps[:, :, 0, 0] + Ps[:, :, 2, 2]).mean(axis=0)) / crlb)[late].mean()),
        "rmse_pos_m_after_20s": float(np.sqrt(np.mean(rmse[late] ** 2))),
        "pcrlb_pos_m_after_20s": float(np.sqrt(np.mean(crlb[late] ** 2))),
        "frames_seen_fraction": float(seen[frame].mean()),
        "prior_sigma_pos_m": float(sp),
        "prior_sigma_vel_mps": float(sv),
        "runs": runs,
        "steps": K,
        "_series": {"t": t, "nees": nees_run_avg, "ratio": ratio},
    }


# ------------------------------------------------------------------ timing


def _median_us(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def timing(cfg: EstimatorConfig, seed: int, repeats: int = 2000) -> dict:
    """Medians of the hot paths (microseconds; ``fim_eval_ms`` in milliseconds)."""
    rng = np.random.default_rng(seed)
    est = TrackEstimator(cfg, 0.0)
    for i in range(9):
        est.init_from_prior(i, rng.uniform(0, 500, 2), 30.0, 3.0)
    p = np.array([250.0, 250.0, -100.0])
    sigma = math.radians(5.0)
    clock = [0.0]

    def one_update() -> None:
        # a bearing at the newest epoch: the fusion alone (information, posterior, Cholesky test)
        est.ingest((Bearing(est.time, 0, p, rng.uniform(-3, 3), 0.6, sigma, int(rng.integers(9))),))

    def one_ingest() -> None:
        # a bearing at a new time: predict all 9 targets to it, then fuse
        clock[0] += 0.1
        est.ingest((Bearing(clock[0], 0, p, rng.uniform(-3, 3), 0.6, sigma, int(rng.integers(9))),))

    update_us = _median_us(one_update, repeats)
    ingest_us = _median_us(one_ingest, repeats)
    _, x, P = est.estimate_arrays()
    predict_us = _median_us(lambda: predict_arrays(x, P, 0.1, cfg.process_noise_q), repeats)

    def predict_to() -> None:
        clock[0] += 0.1
        est.predict_to(clock[0])

    predict_to_us = _median_us(predict_to, repeats)
    estimate_us = _median_us(lambda: est.estimate_arrays(clock[0] + 0.05), repeats)
    xt = np.column_stack([rng.uniform(0, 500, 9), rng.normal(0, 3, 9), rng.uniform(0, 500, 9), rng.normal(0, 3, 9)])
    pu = np.concatenate([rng.uniform(-100, 600, (500, 5, 2)), -rng.uniform(100, 150, (500, 5, 1))], axis=-1)
    alpha = rng.random((500, 5, 9)) < 0.5
    beta = rng.random((500, 5))
    fim_us = _median_us(lambda: predicted_information(xt, pu, alpha, beta, sigma), max(20, repeats // 20))
    return {
        "update_us": update_us,
        "ingest_us": ingest_us,
        "predict_us": predict_us,
        "predict_to_us": predict_to_us,
        "estimate_us": estimate_us,
        "fim_eval_ms": fim_us / 1000.0,
        "timing_repeats": repeats,
    }


# ------------------------------------------------------------------ q study


def _road_truths(s: Any, ss: np.random.SeedSequence, runs: int, K: int, dt: float) -> list[np.ndarray]:
    """``runs`` truths ``(K, T, 4)`` of :class:`cotrack.world.RoadTargets`, each in its own random city."""
    from cotrack.world import RoadTargets, build_city

    truths = []
    for child in ss.spawn(runs):
        rng = np.random.default_rng(child)
        city = build_city(s.map, rng)
        tg = RoadTargets.from_config(city, s.targets, rng)
        traj = np.empty((K, len(tg), 4))
        for k in range(K):
            traj[k, :, 0::2], traj[k, :, 1::2] = tg.pos, tg.vel
            tg.step(dt, rng)
        truths.append(traj)
    return truths


def _circling_bearings(x: np.ndarray, phase: float, sigma: float, rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy bearings of targets ``x (T, 4)``, each from an observer circling it 100 m out at 100 m.

    Returns the observers' positions ``(T, 3)`` (NED), azimuths and
    elevations ``(T,)``, with the camera's two-perpendicular-errors noise.
    """
    from cotrack.geometry import los_az_el

    T = x.shape[0]
    ph = phase + 2 * np.pi * np.arange(T) / T
    p = np.column_stack([x[:, 0] + 100 * np.cos(ph), x[:, 2] + 100 * np.sin(ph), np.full(T, -100.0)])
    los = np.column_stack([x[:, 0], x[:, 2], np.zeros(T)]) - p
    u = camera.noisy_los(los / np.linalg.norm(los, axis=1, keepdims=True), sigma, rng)
    az, el = los_az_el(np.zeros(3), u)
    return p, az, el


def q_study(q_values: Sequence[float], runs: int = 20, duration_s: float = 120.0, seed: int = 0,
            scenario: str = "urban-2x3") -> dict:
    """Filter consistency on road-bound targets for several process noise densities.

    Truth: :class:`cotrack.world.RoadTargets` (constant 2-5 m/s, forward /
    left / right at each intersection) in the scenario's city; the observer
    circles each target at 100 m radius and 100 m altitude so the geometry
    stays good and only the motion model is under test; 10 Hz bearings
    with the camera's two-perpendicular-errors noise.  Reports, per q, the
    time-averaged NEES (4 = consistent) over all targets and runs after a
    20 s settling time, its 99th percentile, and the position RMSE.
    """
    s = load_scenario(scenario)
    dt = 0.1
    K = int(round(duration_s / dt))
    sigma = s.camera.noise_rad
    ss = np.random.SeedSequence(seed)
    out = {}
    truths = _road_truths(s, ss, runs, K, dt)
    noise_rng = np.random.default_rng(ss.spawn(1)[0])
    w = s.uavs.speed_mps / 100.0
    for q in q_values:
        cfg = EstimatorConfig(process_noise_q=float(q))
        nees_all, se_all = [], []
        for traj in truths:
            T = traj.shape[1]
            est = TrackEstimator(cfg, 0.0)
            for i in range(T):
                est.add_target(i, traj[0, i], np.diag([100.0, 4.0, 100.0, 4.0]), 0.0)
            for k in range(1, K):
                tk = k * dt
                p, az, el = _circling_bearings(traj[k], w * tk, sigma, noise_rng)
                est.ingest(Bearing(tk, i, p[i], float(az[i]), float(el[i]), sigma, i) for i in range(T))
                if tk >= 20.0:
                    _, x, P = est.estimate_arrays()
                    e = x - traj[k]
                    nees_all.append(np.einsum("ti,tij,tj->t", e, np.linalg.inv(P), e))
                    se_all.append(e[:, 0] ** 2 + e[:, 2] ** 2)
        nees = np.concatenate(nees_all)
        out[str(q)] = {"nees_mean": float(nees.mean()), "nees_p99": float(np.percentile(nees, 99)),
                       "frac_nees_above_chi2_99": float(np.mean(nees > chi2.ppf(0.99, 4))),
                       "rmse_pos_m": float(np.sqrt(np.mean(np.concatenate(se_all))))}
    return {"scenario": scenario, "runs": runs, "duration_s": duration_s, "per_q": out}


# ----------------------------------------------------------------- road study


def road_study(road_q_values: Sequence[float] = (0.05, 0.1, 0.25), runs: int = 10, duration_s: float = 120.0,
               seed: int = 0, scenario: str = "urban-2x3", gaps: Sequence[tuple[float, float]] = (
                   (0.0, 0.0), (10.0, 20.0), (10.0, 40.0))) -> dict:
    """The road-aware filter (:func:`cotrack.estimation.predict_roads`) against constant velocity.

    Truth as in :func:`q_study` (:class:`cotrack.world.RoadTargets` of the
    scenario's city, the observer circling each target 100 m out at 100 m);
    besides continuous observation, each target is seen for ``on`` seconds
    in every ``on + off`` after the first 20 s (phases staggered over the
    targets), so the prediction through intersections is tested too.  For
    the constant-velocity filter (``process_noise_q`` of the scenario) and the
    road-aware one at each ``road_process_noise_q``: time-averaged NEES (4
    dof; 4 = consistent), its fraction beyond the chi-square 99 % point (1 %
    when consistent), the 2-dof NEES of the along-road and across-road
    components (taken about the truth's road; 2 = consistent), and the
    position RMSE overall, while seen and while not.
    """
    from cotrack.estimation import RoadGrid, road_grid

    s = load_scenario(scenario)
    grid = road_grid(s) or RoadGrid.from_scenario(s)
    dt = 0.1
    K = int(round(duration_s / dt))
    sigma = s.camera.noise_rad
    ss = np.random.SeedSequence([seed, 7])
    truths = _road_truths(s, ss, runs, K, dt)
    w = s.uavs.speed_mps / 100.0
    filters = [("cv", float(s.estimator.process_noise_q), None)]
    filters += [(f"road_q{q:g}", float(q), grid) for q in road_q_values]
    out: dict = {}
    for on, off in gaps:
        key = "continuous" if off == 0.0 else f"seen_{on:g}s_of_{on + off:g}s"
        out[key] = {}
        for name, q, roads in filters:
            cfg = dataclasses.replace(s.estimator, process_noise_q=q, road_process_noise_q=q)
            noise_rng = np.random.default_rng(ss.spawn(1)[0])
            nees, along, across, se, seen_flags = [], [], [], [], []
            for traj in truths:
                T = traj.shape[1]
                est = TrackEstimator(cfg, 0.0, roads=roads)
                for i in range(T):
                    est.add_target(i, traj[0, i], np.diag([100.0, 4.0, 100.0, 4.0]), 0.0)
                phase = np.arange(T) * (on + off) / max(T, 1)
                for k in range(1, K):
                    tk = k * dt
                    seen = np.ones(T, dtype=bool) if off == 0.0 else (
                        (tk < 20.0) | (((tk - 20.0 + phase) % (on + off)) < on))
                    p, az, el = _circling_bearings(traj[k], w * tk, sigma, noise_rng)
                    est.ingest(Bearing(tk, i, p[i], float(az[i]), float(el[i]), sigma, i)
                               for i in range(T) if seen[i])
                    if tk >= 20.0 and k % 5 == 0:
                        _, x, P = est.estimate_arrays()
                        e = x - traj[k]
                        nees.append(np.einsum("ti,tij,tj->t", e, np.linalg.inv(P), e))
                        se.append(e[:, 0] ** 2 + e[:, 2] ** 2)
                        seen_flags.append(seen.copy())
                        for i in range(T):
                            a = 0 if abs(traj[k, i, 1]) >= abs(traj[k, i, 3]) else 1
                            for idx, acc in (([2 * a, 2 * a + 1], along), ([2 - 2 * a, 3 - 2 * a], across)):
                                Pi = P[i][np.ix_(idx, idx)]
                                acc.append(float(e[i, idx] @ np.linalg.solve(Pi, e[i, idx])))
            n = np.concatenate(nees)
            e2 = np.concatenate(se)
            sf = np.concatenate(seen_flags)
            row = {"q": q, "nees_mean": float(n.mean()), "nees_median": float(np.median(n)),
                   "frac_nees_above_chi2_99": float(np.mean(n > chi2.ppf(0.99, 4))),
                   "nees_along_road_2dof": float(np.mean(along)),
                   "nees_across_road_2dof": float(np.mean(across)),
                   "rmse_pos_m": float(np.sqrt(e2.mean())), "rmse_seen_m": float(np.sqrt(e2[sf].mean()))}
            if (~sf).any():
                row["rmse_unseen_m"] = float(np.sqrt(e2[~sf].mean()))
            out[key][name] = row
    # timing of the road-aware hot paths (9 targets on roads, one crossing an intersection now and then)
    rng = np.random.default_rng(seed)
    est = TrackEstimator(s.estimator, 0.0, roads=grid)
    for i in range(9):
        a = i % 2
        ne = np.zeros(2)
        ne[a], ne[1 - a] = rng.uniform(0, 500), 100.0 * rng.integers(0, 6)
        x0 = np.array([ne[0], 0.0, ne[1], 0.0])
        x0[2 * a + 1] = rng.uniform(2, 5) * rng.choice([-1, 1])
        est.add_target(i, x0, np.diag([9.0, 0.1, 9.0, 0.1]), 0.0)
    _, x, P = est.estimate_arrays()
    clock = [0.0]
    p_uav = np.array([250.0, 250.0, -100.0])

    def one_ingest() -> None:
        clock[0] += 0.1
        est.ingest((Bearing(clock[0], 0, p_uav, rng.uniform(-3, 3), 0.6, sigma, int(rng.integers(9))),))

    out["timing"] = {
        "predict_roads_us": _median_us(lambda: predict_roads(x, P, 0.1, est.q, grid), 2000),
        "predict_arrays_us": _median_us(lambda: predict_arrays(x, P, 0.1, est.q), 2000),
        "ingest_road_us": _median_us(one_ingest, 2000),
    }
    return {"scenario": scenario, "runs": runs, "duration_s": duration_s, "grid": dataclasses.asdict(grid),
            "per_observation": out}


# --------------------------------------------------------------------- run


Q_VALUES = (0.25, 0.5, 1.0, 2.5)
"""Process noise densities of the default :func:`q_study` [m^2/s^3]."""


def run(scenario: str | None = None, runs: int = 100, figures: str | None = None, seed: int = 0,
        q_values: Sequence[float] | None = Q_VALUES, q_runs: int = 10,
        timing_repeats: int = 2000) -> dict:
    """Chapter-3 reproduction, Monte Carlo consistency and timing of the estimator.

    Parameters
    ----------
    scenario : str, optional
        Preset or TOML path for the moving case and the Monte Carlo
        (default ``ekf-moving``); the static case always uses ``ekf-static``
        with the same estimator and camera settings.
    runs : int
        Monte Carlo runs.
    figures : str, optional
        Directory for the PNGs of thesis Figures 5-8.
    seed : int
    q_values : sequence of float, optional
        Run :func:`q_study` on road targets for these ``q`` (None or empty: skip).
    q_runs : int
        Runs of the q study, and of :func:`road_study` (run with it); at most
        ``runs`` (``cotrack bench estimator --runs 3`` is a quick look, and
        the studies' 10 runs of 120 s took a minute of it: QA, session 14).
    timing_repeats : int

    Returns
    -------
    dict
        ``nees_mean``, ``nees_band``, ``nees_steps_in_band``,
        ``rmse_over_pcrlb``, ``update_us``, ``predict_us``, ``fim_eval_ms``,
        ``cores``, plus ``chapter3`` summaries, further timings and details.
    """
    moving = load_scenario(scenario if scenario is not None else "ekf-moving")
    static = load_scenario("ekf-static").replace(**{
        "estimator.process_noise_q": moving.estimator.process_noise_q,
        "camera.noise_deg": moving.camera.noise_deg, "camera.rate_hz": moving.camera.rate_hz})
    ss = np.random.SeedSequence(seed)
    r_static, r_moving, r_mc, r_time = (int(c.generate_state(1)[0]) for c in ss.spawn(4))
    t0 = time.perf_counter()
    c_static = chapter3(static, np.random.default_rng(r_static))
    c_moving = chapter3(moving, np.random.default_rng(r_moving))
    if figures is not None:
        d = Path(figures)
        d.mkdir(parents=True, exist_ok=True)
        _figures(c_static, "stationary target", d / "fig5_static_tracks.png", d / "fig6_static_errors.png")
        _figures(c_moving, "moving target", d / "fig7_moving_tracks.png", d / "fig8_moving_errors.png")
    mc = consistency(moving, runs, r_mc)
    series = mc.pop("_series")
    mc_cfg = consistency(moving, runs, r_mc, sigma0=None)
    mc_cfg.pop("_series")
    if figures is not None:
        _consistency_figure(series, mc, Path(figures) / "nees_pcrlb.png")
    out = {k: mc[k] for k in ("nees_mean", "nees_band", "nees_steps_in_band", "rmse_over_pcrlb")}
    out.update(timing(moving.estimator, r_time, timing_repeats))
    out["cores"] = _cores()
    out["process_noise_q"] = moving.estimator.process_noise_q
    out["consistency"] = mc
    out["consistency_config_prior"] = mc_cfg
    out["chapter3"] = {"static": _case_summary(c_static), "moving": _case_summary(c_moving)}
    if q_values:
        q_runs = min(q_runs, runs)
        out["q_study"] = q_study(q_values, runs=q_runs, seed=seed)
        out["road_study"] = road_study(runs=q_runs, seed=seed)
    out["scenario"] = moving.name
    out["wall_s"] = time.perf_counter() - t0
    return out


def _consistency_figure(series: dict, mc: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    a1.plot(series["t"], series["nees"], "b-", lw=0.8, label=f"NEES, mean over {mc['runs']} runs")
    for v in mc["nees_band"]:
        a1.axhline(v, color="r", lw=0.8)
    a1.set_ylabel("NEES (4 dof)")
    a1.legend(fontsize=8)
    a2.plot(series["t"], series["ratio"], "k-", lw=0.8)
    a2.axhline(1.0, color="r", lw=0.8)
    a2.set_ylabel("RMSE / sqrt(PCRLB)")
    a2.set_xlabel("time [s]")
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
