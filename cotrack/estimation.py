"""Bearing-only target estimation: information-form EKF, Fisher information, PCRLB.

Implements J. Oh, master's thesis, 2021, chapter 3 (eqs 7-9, 34-48) with the
errata of ``THESIS-NOTES.md`` resolved:

* eq 7: the process noise is the continuous white-noise-acceleration model,
  ``Q(dt) = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` per axis, so a 0.1 s filter
  step and a 2 s planner step describe the same motion
  (``Q(a + b) = F(a) Q(b) F(a)^T + Q(a)`` exactly);
* eq 36: the prediction carries no noise sample, ``x_pred = F x``;
* eqs 42-43: the measurement model is the camera inverse, eq 18, i.e.
  :func:`cotrack.geometry.los_az_el` with the line of sight
  ``target - uav`` (the printed ``uav - target`` differs by pi in azimuth and
  in the sign of elevation);
* eq 44: the Jacobian is derived again from that ``h`` (see
  :func:`bearing_jacobian`);
* eq 41: the posterior mean is ``x = P_{k|k} y``.

Target state ``[north, v_north, east, v_east]`` (eqs 8-9); ground targets
have ``down = 0``.

Measurement noise (camera model of the project): two independent angular
errors of standard deviation ``sigma`` perpendicular to the line of sight.
To first order the elevation error is ``sigma`` and the azimuth error is
``sigma / cos(el)`` (a perpendicular error of ``sigma`` sweeps an azimuth arc
of ``sigma / cos(el)`` on a cone of half-angle ``90 deg - el``), so
``R = diag(sigma^2 / cos^2 el, sigma^2)`` evaluated at the linearisation
point.  The filter uses the whitened product ``R^-1/2 H`` in closed form,
whose azimuth row is ``[-sin az, 0, cos az, 0] / (r sigma)`` (``cos(el) / rho
= 1 / r``): it stays finite at nadir, so the filter needs no cap.  Only the
explicit ``R`` of :func:`bearing_noise_cov` caps ``cos(el)`` at
:data:`COS_EL_MIN` to stay finite.

The position block of one bearing's Fisher information is
``(I_2 - u_h u_h^T) / (sigma r)^2`` where ``u_h`` is the horizontal part of the
unit line of sight: the 3-D information of two perpendicular errors,
``(I_3 - u u^T) / (sigma r)^2``, restricted to the ground plane.
"""

from __future__ import annotations

import bisect
import collections
import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.config import EstimatorConfig
from cotrack.geometry import az_el_to_unit, los_az_el, wrap_angle

__all__ = [
    "COS_EL_MIN",
    "TIME_TOL_S",
    "transition",
    "process_noise",
    "predict_arrays",
    "bearing_model",
    "bearing_jacobian",
    "bearing_noise_cov",
    "bearing_noise",
    "position_information",
    "Bearing",
    "TraceStart",
    "TraceInit",
    "TraceBearing",
    "TraceUpdate",
    "TraceUnfuse",
    "TrackEstimator",
    "replay",
    "latest_updates",
    "predicted_information",
    "propagate_information",
    "pcrlb",
]

COS_EL_MIN: float = 1e-3
"""Floor on ``cos(el)`` in :func:`bearing_noise_cov` (el within 0.057 deg of
nadir): keeps ``R`` finite, azimuth std at most ``1000 sigma``.  The filter,
:func:`position_information` and :func:`pcrlb` use the exact product
``cos(el) / rho = 1 / r`` and never need it."""

TIME_TOL_S: float = 1e-6
"""Bearings whose times differ by at most this are fused as one time stamp."""

_RHO2_MIN: float = 1e-18  # m^2; floor on the horizontal range^2 in the explicit Jacobian
_R_MIN: float = 1e-6  # m; a bearing from (almost) the target's own position is degenerate

_F64 = NDArray[np.float64]


# ------------------------------------------------------------------ motion model


def transition(dt: float) -> _F64:
    """Constant-velocity transition matrix ``F(dt)`` (thesis eq 8), shape (4, 4).

    State order ``[n, v_n, e, v_e]``.
    """
    return np.array([[1.0, dt, 0.0, 0.0],
                     [0.0, 1.0, 0.0, 0.0],
                     [0.0, 0.0, 1.0, dt],
                     [0.0, 0.0, 0.0, 1.0]])


def process_noise(dt: float, q: float) -> _F64:
    """Continuous white-noise-acceleration process noise ``Q(dt)``, shape (4, 4).

    Thesis eq 7 as corrected in the errata: ``G w`` with ``w`` a 2-vector of
    white accelerations of spectral density ``q`` [m^2/s^3] per axis gives
    ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` on each of the (n, v_n) and
    (e, v_e) blocks.  Exactly additive over sub-steps, so filter steps of
    0.1 s and planner steps of 2 s agree.
    """
    a = q * dt ** 3 / 3.0
    b = q * dt ** 2 / 2.0
    c = q * dt
    return np.array([[a, b, 0.0, 0.0],
                     [b, c, 0.0, 0.0],
                     [0.0, 0.0, a, b],
                     [0.0, 0.0, b, c]])


@functools.lru_cache(maxsize=32)
def _predict_coeffs(q: float) -> _F64:
    """Constant stack ``C`` (4, 288) with ``[1, dt, dt^2, dt^3] @ C = [(F (x) F)^T, Q, F^T]`` flattened.

    ``F = I + dt S`` gives ``F (x) F = I + dt (S (x) I + I (x) S) + dt^2 S (x) S``
    and ``Q = q (dt Q1 + dt^2/2 Q2 + dt^3/3 Q3)``, so one small dot product
    builds the whole prediction map for any ``dt``, with the entries of
    ``F (x) F`` exact.
    """
    S = np.zeros((4, 4))
    S[0, 1] = S[2, 3] = 1.0
    I4 = np.eye(4)
    Q1 = np.diag([0.0, 1.0, 0.0, 1.0])
    Q2 = S + S.T
    Q3 = np.diag([1.0, 0.0, 1.0, 0.0])
    C = np.zeros((4, 288))
    C[0, :256] = np.eye(16).ravel()
    C[1, :256] = (np.kron(S, I4) + np.kron(I4, S)).T.ravel()
    C[2, :256] = np.kron(S, S).T.ravel()
    C[1, 256:272] = q * Q1.ravel()
    C[2, 256:272] = 0.5 * q * Q2.ravel()
    C[3, 256:272] = q / 3.0 * Q3.ravel()
    C[0, 272:] = I4.ravel()
    C[1, 272:] = S.T.ravel()
    C.setflags(write=False)
    return C


def predict_arrays(x: _F64, P: _F64, dt: float, q: float) -> tuple[_F64, _F64]:
    """Batched prediction of stacked targets (thesis eq 36 corrected, eq 38).

    ``x_pred = F x`` (no noise sample, eq 36 erratum) and ``P_pred = F P F^T
    + Q(dt)``, computed as ``vec(P) (F (x) F)^T + vec(Q)``: two matrix
    products for all targets at once.

    Parameters
    ----------
    x : ndarray, shape (T, 4)
    P : ndarray, shape (T, 4, 4)
    dt : float
        Seconds to predict ahead (may be 0).
    q : float
        Process noise spectral density [m^2/s^3].

    Returns
    -------
    x_pred : ndarray, shape (T, 4)
    P_pred : ndarray, shape (T, 4, 4)
        Symmetric up to rounding (the two triangles sum the same products in
        a different order); :class:`TrackEstimator` reads one triangle and
        symmetrises what it returns.
    """
    m = np.array([1.0, dt, dt * dt, dt * dt * dt]) @ _predict_coeffs(float(q))
    T = x.shape[0]
    xp = x @ m[272:].reshape(4, 4)
    Pp = P.reshape(T, 16) @ m[:256].reshape(16, 16)
    Pp += m[256:272]
    return xp, Pp.reshape(T, 4, 4)


# -------------------------------------------------------------- bearing model


def _target_ned(x: ArrayLike) -> _F64:
    x = np.asarray(x, dtype=float)
    return np.stack([x[..., 0], x[..., 2], np.zeros_like(x[..., 0])], axis=-1)


def bearing_model(x: ArrayLike, p_uav_ned: ArrayLike) -> tuple[_F64, _F64]:
    """Predicted bearing ``h(x)`` of a ground target: the camera inverse (thesis eq 18).

    The same function as :func:`cotrack.geometry.los_az_el` with the line of
    sight ``target - uav`` (not eqs 42-43, which use ``uav - target``).

    Parameters
    ----------
    x : array_like, shape (..., 4)
        Target states ``[n, v_n, e, v_e]`` (``down = 0``).
    p_uav_ned : array_like, shape (..., 3)
        Observer positions, NED.

    Returns
    -------
    az, el : ndarray, shape (...)
        Radians; ``el`` positive below the horizon.
    """
    return los_az_el(p_uav_ned, _target_ned(x))


def bearing_jacobian(x: ArrayLike, p_uav_ned: ArrayLike) -> _F64:
    """Jacobian ``dh/dx`` of :func:`bearing_model`, shape (..., 2, 4) (thesis eq 44, re-derived).

    With ``l = target - uav``, ``rho^2 = l_N^2 + l_E^2``, ``r^2 = rho^2 + l_D^2``
    and the target's ``down`` fixed at 0::

        d az / d n = -l_E / rho^2        d az / d e =  l_N / rho^2
        d el / d n = -l_D l_N / (r^2 rho) d el / d e = -l_D l_E / (r^2 rho)

    and zero velocity columns.  ``rho^2`` is floored at 1e-18 m^2 so the
    function stays finite exactly at nadir, where azimuth has no derivative.
    """
    x = np.asarray(x, dtype=float)
    p = np.asarray(p_uav_ned, dtype=float)
    lN = x[..., 0] - p[..., 0]
    lE = x[..., 2] - p[..., 1]
    lD = -p[..., 2]
    rho2 = np.maximum(lN * lN + lE * lE, _RHO2_MIN)
    rho = np.sqrt(rho2)
    r2 = rho2 + lD * lD
    shape = np.broadcast_shapes(lN.shape, lD.shape)
    H = np.zeros(shape + (2, 4))
    H[..., 0, 0] = -lE / rho2
    H[..., 0, 2] = lN / rho2
    k = -lD / (r2 * rho)
    H[..., 1, 0] = k * lN
    H[..., 1, 2] = k * lE
    return H


def bearing_noise_cov(sigma: ArrayLike, el: ArrayLike) -> _F64:
    """Bearing noise covariance ``R``, shape (..., 2, 2).

    A fixed angular error ``sigma`` perpendicular to the line of sight gives
    an azimuth error ``sigma / cos(el)`` (it grows toward nadir) and an
    elevation error ``sigma``; ``cos(el)`` is floored at :data:`COS_EL_MIN`.

    Parameters
    ----------
    sigma : array_like
        Angular standard deviation of each perpendicular error [rad].
    el : array_like
        Elevation of the line of sight [rad], at the linearisation point.
    """
    sigma = np.asarray(sigma, dtype=float)
    c = np.maximum(np.abs(np.cos(np.asarray(el, dtype=float))), COS_EL_MIN)
    s2 = np.broadcast_to(sigma * sigma, np.broadcast_shapes(sigma.shape, c.shape))
    R = np.zeros(s2.shape + (2, 2))
    R[..., 0, 0] = s2 / (c * c)
    R[..., 1, 1] = s2
    return R


bearing_noise = bearing_noise_cov  # the name used in docs/architecture.md


def position_information(p_target_ne: ArrayLike, p_uav_ned: ArrayLike, sigma: ArrayLike) -> _F64:
    """Position block of one bearing's Fisher information ``H^T R^-1 H``, shape (..., 2, 2).

    Closed form ``(r^2 I_2 - l_h l_h^T) / (sigma^2 r^4)`` with ``l = target -
    uav`` and ``l_h = [l_N, l_E]``: the information of two perpendicular
    angular errors, ``(I_3 - u u^T) / (sigma r)^2``, on the ground plane.  It
    equals the position block of ``H^T R^-1 H`` built from
    :func:`bearing_jacobian` and :func:`bearing_noise_cov` (the velocity
    columns of ``H`` are zero) and is finite at nadir.  Thesis eqs 44, 47.

    Parameters
    ----------
    p_target_ne : array_like, shape (..., 2)
        Target ``[north, east]`` (``down = 0``).
    p_uav_ned : array_like, shape (..., 3)
    sigma : array_like, broadcastable to (...)
        Angular noise [rad].
    """
    t = np.asarray(p_target_ne, dtype=float)
    p = np.asarray(p_uav_ned, dtype=float)
    lN = t[..., 0] - p[..., 0]
    lE = t[..., 1] - p[..., 1]
    lD = p[..., 2]  # sign irrelevant: enters squared
    r2 = lN * lN + lE * lE + lD * lD
    s = np.asarray(sigma, dtype=float)
    w = 1.0 / (s * s * r2 * r2)
    out = np.empty(np.broadcast_shapes(lN.shape, w.shape) + (2, 2))
    off = -w * lN * lE
    out[..., 0, 0] = w * (r2 - lN * lN)
    out[..., 0, 1] = off
    out[..., 1, 0] = off
    out[..., 1, 1] = w * (r2 - lE * lE)
    return out


def _contribution(xn: float, xe: float, p: Sequence[float], az: float, el: float,
                  sigma: float) -> tuple[float, float, float, float, float] | None:
    """One bearing's information contribution at the linearisation point (eqs 39-40).

    Returns ``(A_nn, A_ne, A_ee, a_n, a_e)`` with ``A = W^T W`` and
    ``a = W^T nu_w`` on the position components, where ``W = R^-1/2 H`` and
    ``nu_w = R^-1/2 (z - h(x))`` (azimuth innovation wrapped to (-pi, pi]).
    ``None`` when the geometry is degenerate (observer on the target).

    Scalar ``math`` on purpose: one bearing costs ~2 us this way, ~15 us as
    numpy calls on length-1 arrays.
    """
    lN = xn - p[0]
    lE = xe - p[1]
    lD = -p[2]
    rho2 = lN * lN + lE * lE
    r2 = rho2 + lD * lD
    if not r2 > _R_MIN * _R_MIN:
        return None
    r = math.sqrt(r2)
    rho = math.sqrt(rho2)
    if rho > 0.0:
        ca, sa = lN / rho, lE / rho
    else:  # exactly at nadir: atan2(0, 0) = 0 convention; the azimuth row is weighted by cos(el) = 0
        ca, sa = 1.0, 0.0
    az_hat = math.atan2(lE, lN)
    el_hat = math.atan2(lD, rho)
    inv = 1.0 / (r * sigma)
    se = lD / r
    # whitened Jacobian rows (position columns): az row (1/(r s))[-sa, ca]; el row -(se/(r s))[ca, sa]
    w00, w01 = -sa * inv, ca * inv
    w10, w11 = -se * ca * inv, -se * sa * inv
    d_az = math.remainder(az - az_hat, 2.0 * math.pi)  # wrap to [-pi, pi]
    nu0 = d_az * (rho / r) / sigma  # cos(el_hat) / sigma
    nu1 = (el - el_hat) / sigma
    return (w00 * w00 + w10 * w10, w00 * w01 + w10 * w11, w01 * w01 + w11 * w11,
            w00 * nu0 + w10 * nu1, w01 * nu0 + w11 * nu1)


# --------------------------------------------------------------- data records


@dataclass(frozen=True, eq=False)
class Bearing:
    """One camera bearing to one target (thesis eq 18).

    Attributes
    ----------
    t : float
        Frame time [s].
    uav_id : int
    p_uav_ned : ndarray, shape (3,)
        Observer position (telemetry) at ``t``.
    az, el : float
        Measured azimuth and elevation [rad], :mod:`cotrack.geometry` convention.
    sigma : float
        Angular noise std [rad] of each perpendicular error.
    target_id : int
    """

    t: float
    uav_id: int
    p_uav_ned: Any
    az: float
    el: float
    sigma: float
    target_id: int

    def __post_init__(self) -> None:
        # Stored as a read-only float copy; a malformed value is kept as given
        # and rejected by TrackEstimator.ingest rather than raising here.
        try:
            p = np.array(self.p_uav_ned, dtype=float)
            p.setflags(write=False)
            object.__setattr__(self, "p_uav_ned", p)
        except (TypeError, ValueError):
            pass


@dataclass(frozen=True, eq=False)
class TraceStart:
    """Trace record: the estimator was created at ``t0`` with ``cfg``."""
    t0: float
    cfg: EstimatorConfig


@dataclass(frozen=True, eq=False)
class TraceInit:
    """Trace record: target ``target_id`` born at ``t`` with prior ``(x, P)``."""
    t: float
    target_id: int
    x: _F64
    P: _F64


@dataclass(frozen=True, eq=False)
class TraceBearing:
    """Trace record: ``bearing`` was accepted and fused at its own time."""
    bearing: Bearing


@dataclass(frozen=True, eq=False)
class TraceUpdate:
    """Trace record: posterior ``(x, P)`` of ``target_id`` at ``t`` after fusing its bearings there.

    A late bearing re-runs the history; the re-run posteriors are recorded
    again, and the last record for a ``(t, target_id)`` is the valid one.
    """
    t: float
    target_id: int
    x: _F64
    P: _F64


@dataclass(frozen=True, eq=False)
class TraceUnfuse:
    """Trace record: a previously fused bearing was removed during a re-run (``reason``)."""
    bearing: Bearing
    reason: str


class _Fused:
    """A bearing held in the history with its target row.

    ``alive`` turns False when it is rejected; ``committed`` once the ingest
    call that accepted it has returned (a later removal then un-counts it).
    """
    __slots__ = ("row", "b", "alive", "committed")

    def __init__(self, row: int, b: Bearing) -> None:
        self.row = row
        self.b = b
        self.alive = True
        self.committed = False


class _Epoch:
    """One fused time stamp: prior, bearings, accumulated information, posterior."""
    __slots__ = ("t", "x0", "P0", "fused", "acc", "x", "P", "stale", "pending")

    def __init__(self, t: float, x0: _F64, P0: _F64) -> None:
        self.t = t
        self.x0 = x0            # (T, 4) prior at t
        self.P0 = P0            # (T, 4, 4)
        self.fused: list[_Fused] = []
        self.acc = np.zeros((x0.shape[0], 5))  # [A_nn, A_ne, A_ee, a_n, a_e] per row
        self.x = x0             # posterior (the prior until bearings are fused)
        self.P = P0
        self.stale = True       # prior changed since acc was built: rebuild from all bearings
        self.pending: list[_Fused] = []  # accepted but not yet in acc


def _posterior(x0: _F64, P0: _F64, acc: _F64) -> tuple[_F64, _F64]:
    """Information-form update of stacked targets (thesis eqs 39-41 corrected).

    ``Y = P0^-1 + E^T A E`` and ``y = Y x0 + E^T a`` (``E`` picks the position
    components), solved as ``x = P y = x0 + P0 E^T (I + A M)^-1 a`` and
    ``P = Y^-1 = P0 - P0 E^T (I + A M)^-1 A E P0`` with ``M = E P0 E^T``
    (matrix inversion lemma): one batched 2x2 solve instead of two 4x4
    inversions, and exact for rows with no information (``A = 0``).
    """
    T = acc.shape[0]
    A = np.empty((T, 2, 3))
    A[:, 0, 0] = acc[:, 0]
    A[:, 0, 1] = acc[:, 1]
    A[:, 1, 0] = acc[:, 1]
    A[:, 1, 1] = acc[:, 2]
    A[:, :, 2] = acc[:, 3:5]
    PEt = P0[:, :, ::2]                      # (T, 4, 2) = P0 E^T
    G = A[:, :, :2] @ P0[:, ::2, ::2]        # A M
    G[:, 0, 0] += 1.0
    G[:, 1, 1] += 1.0
    S = np.linalg.solve(G, A)                # [(I + AM)^-1 A, (I + AM)^-1 a]
    K = PEt @ S                              # (T, 4, 3)
    P = P0 - K[:, :, :2] @ PEt.transpose(0, 2, 1)
    P = 0.5 * (P + P.transpose(0, 2, 1))
    x = x0 + K[:, :, 2]
    return x, P


def _is_pd(P: _F64) -> bool:
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(np.isfinite(P)))


# ------------------------------------------------------------------ estimator


class TrackEstimator:
    """Information-form EKF for many ground targets with late-bearing re-runs (thesis ch. 3).

    Targets are rows of stacked arrays ``(T, 4)`` / ``(T, 4, 4)`` on one
    common time grid, so predicting nine targets is one batched operation.
    Every distinct bearing time is an *epoch* of the history: its prior (the
    previous posterior predicted to it), the bearings fused there and its
    posterior.  All bearings of one epoch are linearised at that epoch's
    prior and fused by adding their information (eqs 39-40); the result
    is independent of the order and of how they were split over calls.

    A late bearing (older than the newest epoch by at most
    ``cfg.late_window_s``) is fused at its own time: it joins (or creates)
    its epoch and every later epoch is re-run from there with its stored
    bearings re-linearised, which is exactly what fusing everything in time
    order gives.  Older bearings are dropped (``rejected['too_late']``).
    Intermediate empty epochs do not change a result because
    ``F(a)F(b) = F(a+b)`` and ``Q`` is additive.

    :meth:`estimate` predicts from the history without mutating it;
    :meth:`predict_to` moves the newest epoch forward (which also moves the
    late window).

    Parameters
    ----------
    cfg : EstimatorConfig
    t0 : float
        Start time; the first (empty) epoch.
    record : bool
        Keep :attr:`trace`, a list of :class:`TraceStart`, :class:`TraceInit`,
        :class:`TraceBearing`, :class:`TraceUpdate` and :class:`TraceUnfuse`
        records from which :func:`replay` rebuilds the estimates.

    Attributes
    ----------
    rejected : collections.Counter
        Rejected bearings by reason: ``nonfinite``, ``malformed``,
        ``bad_sigma``, ``unknown_target``, ``before_init``, ``too_late``,
        ``degenerate``, ``non_pd``, ``no_ground_intersection`` (from
        :meth:`init_from_bearing`).
    accepted : int
        Bearings fused so far (net of later ``non_pd`` removals).
    trace : list or None
    """

    def __init__(self, cfg: EstimatorConfig, t0: float, *, record: bool = False) -> None:
        self.cfg = cfg
        self.q = float(cfg.process_noise_q)
        self.window = float(cfg.late_window_s)
        self.rejected: collections.Counter[str] = collections.Counter()
        self.accepted = 0
        self.trace: list | None = [TraceStart(float(t0), cfg)] if record else None
        self._ids: list[int] = []
        self._row: dict[int, int] = {}
        self._birth_t = np.zeros(0)
        self._birth_x = np.zeros((0, 4))
        self._birth_P = np.zeros((0, 4, 4))
        self._epochs: list[_Epoch] = [_Epoch(float(t0), np.zeros((0, 4)), np.zeros((0, 4, 4)))]
        self._epochs[0].stale = False
        self._times: list[float] = [float(t0)]

    # ------------------------------------------------------------ properties

    @property
    def ids(self) -> list[int]:
        """Target ids, in row order."""
        return list(self._ids)

    @property
    def time(self) -> float:
        """Time of the newest epoch (the newest fused or predicted-to time)."""
        return self._times[-1]

    @property
    def oldest_time(self) -> float:
        """Oldest epoch kept in the history (the re-run anchor)."""
        return self._times[0]

    # -------------------------------------------------------------- targets

    def add_target(self, target_id: int, x0: ArrayLike, P0: ArrayLike, t: float) -> None:
        """Start tracking ``target_id`` with prior ``N(x0, P0)`` valid at ``t``.

        A prior older than the newest epoch is predicted to it and the target
        is born there; a newer one first advances the estimator to ``t``.
        Bearings older than the birth are rejected (``before_init``).

        Raises
        ------
        ValueError
            Duplicate id, wrong shapes, non-finite values or ``P0`` not
            positive definite (programming errors, unlike bad bearings).
        """
        x0 = np.array(x0, dtype=float).reshape(4)
        P0 = np.array(P0, dtype=float).reshape(4, 4)
        if target_id in self._row:
            raise ValueError(f"target {target_id} already tracked")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(P0)) and math.isfinite(t)):
            raise ValueError("prior must be finite")
        P0 = 0.5 * (P0 + P0.T)
        if not _is_pd(P0):
            raise ValueError("P0 must be positive definite")
        if t > self.time + TIME_TOL_S:
            self.predict_to(t)
        elif t < self.time:
            xs, Ps = predict_arrays(x0[None], P0[None], self.time - t, self.q)
            x0, P0 = xs[0], Ps[0]
        t_b = self.time
        row = len(self._ids)
        self._ids.append(target_id)
        self._row[target_id] = row
        self._birth_t = np.append(self._birth_t, t_b)
        self._birth_x = np.concatenate([self._birth_x, x0[None]])
        self._birth_P = np.concatenate([self._birth_P, P0[None]])
        # Every kept epoch gains a row; before the birth it is an inert placeholder.
        ph_x, ph_P = np.zeros((1, 4)), np.eye(4)[None]
        for ep in self._epochs:
            born_here = ep is self._epochs[-1]
            bx, bP = (x0[None], P0[None]) if born_here else (ph_x, ph_P)
            ep.x0 = np.concatenate([ep.x0, bx])
            ep.P0 = np.concatenate([ep.P0, bP])
            ep.x = np.concatenate([ep.x, bx])
            ep.P = np.concatenate([ep.P, bP])
            ep.acc = np.concatenate([ep.acc, np.zeros((1, 5))])
        if self.trace is not None:
            self.trace.append(TraceInit(t_b, target_id, x0.copy(), P0.copy()))

    def init_from_prior(self, target_id: int, ne: ArrayLike, sigma_pos: float | None = None,
                        sigma_vel: float | None = None, t: float | None = None) -> None:
        """Add a target at ``ne = [north, east]`` at rest, with independent stds.

        Defaults: ``cfg.init_sigma_pos_m``, ``cfg.init_sigma_vel_mps``, the
        newest epoch's time.
        """
        sp = self.cfg.init_sigma_pos_m if sigma_pos is None else float(sigma_pos)
        sv = self.cfg.init_sigma_vel_mps if sigma_vel is None else float(sigma_vel)
        ne = np.asarray(ne, dtype=float).reshape(2)
        x0 = np.array([ne[0], 0.0, ne[1], 0.0])
        P0 = np.diag([sp * sp, sv * sv, sp * sp, sv * sv])
        self.add_target(target_id, x0, P0, self.time if t is None else float(t))

    def init_from_bearing(self, b: Bearing, sigma_range: float | None = None,
                          sigma_vel: float | None = None, *, min_el: float = math.radians(1.0)) -> bool:
        """Add ``b.target_id`` where the bearing's ray meets the ground (``down = 0``).

        The covariance is large along the ray's horizontal direction:
        ``max(sigma_range, r sigma / sin(el))`` (the second term is the
        ground-range error an elevation error ``sigma`` causes), and
        ``r sigma`` across it; velocity at rest with ``sigma_vel``.  Defaults
        ``cfg.init_sigma_pos_m`` and ``cfg.init_sigma_vel_mps``.  The bearing
        itself is not fused (it placed the prior).

        Returns
        -------
        bool
            False (and counted in :attr:`rejected`) if the bearing is invalid,
            the id is already tracked, or the ray is within ``min_el`` of the
            horizon or does not reach the ground.
        """
        reason = self._validate(b, need_known=False)
        if reason is None and b.target_id in self._row:
            reason = "duplicate_init"
        if reason is None and not (b.el > min_el and b.p_uav_ned[2] < 0.0):
            reason = "no_ground_intersection"
        if reason is not None:
            self.rejected[reason] += 1
            return False
        sr = self.cfg.init_sigma_pos_m if sigma_range is None else float(sigma_range)
        sv = self.cfg.init_sigma_vel_mps if sigma_vel is None else float(sigma_vel)
        u = az_el_to_unit(b.az, b.el)
        s = -b.p_uav_ned[2] / u[2]  # slant range to the ground along the ray
        g = b.p_uav_ned + s * u
        s_perp = s * b.sigma
        s_par = max(sr, s_perp / math.sin(b.el))
        ur = np.array([math.cos(b.az), math.sin(b.az)])
        up = np.array([-ur[1], ur[0]])
        Cpos = s_par ** 2 * np.outer(ur, ur) + s_perp ** 2 * np.outer(up, up)
        P0 = np.zeros((4, 4))
        P0[::2, ::2] = Cpos
        P0[1, 1] = P0[3, 3] = sv * sv
        self.add_target(b.target_id, [g[0], 0.0, g[1], 0.0], P0, b.t)
        return True

    # -------------------------------------------------------------- ingest

    def _validate(self, b: Any, need_known: bool = True) -> str | None:
        """Reason to reject ``b`` before fusion, or None."""
        try:
            t, az, el, sigma = float(b.t), float(b.az), float(b.el), float(b.sigma)
            p = b.p_uav_ned
            if not (isinstance(p, np.ndarray) and p.shape == (3,)):
                return "malformed"
        except (TypeError, ValueError, AttributeError):
            return "malformed"
        if not (math.isfinite(t) and math.isfinite(az) and math.isfinite(el)
                and math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            return "nonfinite"
        if not (sigma > 0.0 and math.isfinite(sigma)):
            return "bad_sigma"
        if abs(el) > 0.5 * math.pi:
            return "malformed"
        if need_known:
            try:
                row = self._row.get(b.target_id)
            except TypeError:  # unhashable id
                return "unknown_target"
            if row is None:
                return "unknown_target"
            if t < self._birth_t[row] - TIME_TOL_S:
                return "before_init"
        return None

    def ingest(self, bearings: Iterable[Bearing]) -> int:
        """Fuse bearings, each at its own time; returns how many were accepted.

        Bearings are validated (non-finite values, ``sigma <= 0``, unknown
        target, before the target's birth, older than ``late_window_s``
        behind the newest epoch at the start of the call), grouped by time
        (within :data:`TIME_TOL_S`) and fused by information addition
        (thesis eqs 39-40).  A bearing whose update would leave a covariance
        that fails a Cholesky test is removed (``non_pd``).  Never raises on
        bad bearings: they are counted in :attr:`rejected`.
        """
        t_min = self.time - self.window - TIME_TOL_S
        new: list[_Fused] = []
        for b in bearings:
            reason = self._validate(b)
            if reason is None and b.t < t_min:
                reason = "too_late"
            if reason is not None:
                self.rejected[reason] += 1
                continue
            new.append(_Fused(self._row[b.target_id], b))
        if not new:
            return 0
        start = len(self._epochs)
        for f in new:
            k = self._epoch_index(float(f.b.t))
            if k is None:
                f.alive = False
                self.rejected["too_late"] += 1
                continue
            self._epochs[k].pending.append(f)
            start = min(start, k)
        if start < len(self._epochs):
            self._rerun(start)
        n_ok = 0
        for f in new:
            if f.alive:
                f.committed = True
                n_ok += 1
        self.accepted += n_ok
        if self.trace is not None:
            self.trace.extend(TraceBearing(f.b) for f in new if f.alive)
        self._trim()
        return n_ok

    def _epoch_index(self, t: float) -> int | None:
        """Index of the epoch at ``t`` (within TIME_TOL_S), inserting an empty one if needed.

        None if ``t`` precedes the oldest kept epoch (no state to re-run
        from); the late-window and birth checks make that unreachable, this
        is the last guard.
        """
        times = self._times
        k = bisect.bisect_left(times, t - TIME_TOL_S)
        if k < len(times) and abs(times[k] - t) <= TIME_TOL_S:
            return k
        if k == 0:
            return None
        prev = self._epochs[k - 1]
        ep = _Epoch(t, prev.x, prev.P)  # prior filled in by _rerun (stale)
        self._epochs.insert(k, ep)
        times.insert(k, t)
        return k

    def _rerun(self, start: int) -> None:
        """Re-run epochs ``start..`` (predict, re-linearise, fuse) in time order."""
        eps = self._epochs
        for k in range(start, len(eps)):
            ep = eps[k]
            if k > start or ep.stale:
                if k > 0:
                    prev = eps[k - 1]
                    ep.x0, ep.P0 = predict_arrays(prev.x, prev.P, ep.t - prev.t, self.q)
                    born = np.abs(self._birth_t - ep.t) <= TIME_TOL_S
                    if born.any():
                        ep.x0[born] = self._birth_x[born]
                        ep.P0[born] = self._birth_P[born]
                ep.fused = [f for f in ep.fused if f.alive]
                ep.pending = ep.fused + ep.pending
                ep.fused = []
                ep.acc = np.zeros((ep.x0.shape[0], 5))
                ep.stale = False
            if ep.pending:
                self._accumulate(ep, ep.pending)
                ep.fused.extend(f for f in ep.pending if f.alive)
                ep.pending = []
            if ep.fused:
                self._finalize(ep)
            else:
                ep.x, ep.P = ep.x0, ep.P0

    def _accumulate(self, ep: _Epoch, items: list[_Fused]) -> None:
        x0 = ep.x0
        acc = ep.acc
        for f in items:
            b = f.b
            c = _contribution(x0[f.row, 0], x0[f.row, 2], b.p_uav_ned, b.az, b.el, b.sigma)
            if c is None:
                self._reject_fused(f, "degenerate")
                continue
            acc[f.row] += c

    def _finalize(self, ep: _Epoch) -> None:
        """Posterior of an epoch; rows failing the Cholesky test are rebuilt bearing by bearing."""
        x, P = _posterior(ep.x0, ep.P0, ep.acc)
        if not _is_pd(P):
            rows = sorted({f.row for f in ep.fused})
            for row in rows:
                if _is_pd(P[row]):
                    continue
                # Greedy in fusion order: keep a bearing only if the row stays PD with it.
                acc_row = np.zeros((1, 5))
                for f in [g for g in ep.fused if g.row == row]:
                    b = f.b
                    c = _contribution(ep.x0[row, 0], ep.x0[row, 2], b.p_uav_ned, b.az, b.el, b.sigma)
                    trial = acc_row + np.asarray(c)
                    xr, Pr = _posterior(ep.x0[row:row + 1], ep.P0[row:row + 1], trial)
                    if _is_pd(Pr[0]):
                        acc_row = trial
                    else:
                        self._reject_fused(f, "non_pd")
                ep.acc[row] = acc_row[0]
                xr, Pr = _posterior(ep.x0[row:row + 1], ep.P0[row:row + 1], acc_row)
                x[row], P[row] = xr[0], Pr[0]
            ep.fused = [f for f in ep.fused if f.alive]
        ep.x, ep.P = x, P
        if self.trace is not None:
            for row in sorted({f.row for f in ep.fused}):
                self.trace.append(TraceUpdate(ep.t, self._ids[row], x[row].copy(), P[row].copy()))

    def _reject_fused(self, f: _Fused, reason: str) -> None:
        f.alive = False
        self.rejected[reason] += 1
        if f.committed:  # accepted by an earlier call, removed by this call's re-run
            self.accepted -= 1
            if self.trace is not None:
                self.trace.append(TraceUnfuse(f.b, reason))

    def _trim(self) -> None:
        """Drop epochs no late bearing can reach: keep those within the window plus one anchor."""
        t_keep = self.time - self.window - TIME_TOL_S
        k = bisect.bisect_left(self._times, t_keep)  # first epoch within the window
        k = max(k - 1, 0)
        if k > 0:
            del self._epochs[:k]
            del self._times[:k]

    # -------------------------------------------------------------- queries

    def predict_to(self, t: float) -> None:
        """Move the newest epoch forward to ``t`` (an empty epoch; no-op if ``t`` is not newer).

        Mutates forward only: fused epochs are kept, and the late window now
        ends at ``t``.
        """
        if not math.isfinite(t) or t <= self.time + TIME_TOL_S:
            return
        last = self._epochs[-1]
        x0, P0 = predict_arrays(last.x, last.P, t - last.t, self.q)
        ep = _Epoch(t, x0, P0)
        ep.stale = False
        self._epochs.append(ep)
        self._times.append(t)
        self._trim()

    def _state_at(self, t: float | None) -> tuple[_F64, _F64, NDArray[np.bool_]]:
        if t is None:
            ep = self._epochs[-1]
            return ep.x, ep.P, self._birth_t <= ep.t + TIME_TOL_S
        t = float(t)
        if t < self._times[0] - TIME_TOL_S:
            raise ValueError(f"t={t} is older than the kept history (from {self._times[0]})")
        k = bisect.bisect_right(self._times, t + TIME_TOL_S) - 1
        ep = self._epochs[k]
        x, P = predict_arrays(ep.x, ep.P, max(t - ep.t, 0.0), self.q)
        return x, P, self._birth_t <= t + TIME_TOL_S

    def estimate_arrays(self, t: float | None = None) -> tuple[list[int], _F64, _F64]:
        """Stacked ``(ids, x (T, 4), P (T, 4, 4))`` predicted to ``t`` (default: newest epoch).

        Does not mutate the history.  ``t`` may lie inside the kept history
        (the posterior of the last epoch at or before ``t``, predicted).
        Only targets born by ``t`` are returned.
        """
        x, P, alive = self._state_at(t)
        idx = np.flatnonzero(alive)
        return [self._ids[i] for i in idx], x[idx].copy(), P[idx].copy()

    def estimate(self, t: float | None = None) -> dict[int, tuple[_F64, _F64]]:
        """``{target_id: (x (4,), P (4, 4))}`` predicted to ``t`` without mutating the history."""
        ids, x, P = self.estimate_arrays(t)
        return {i: (x[k], P[k]) for k, i in enumerate(ids)}

    def information(self, t: float | None = None) -> dict[int, _F64]:
        """``{target_id: Y (4, 4)}``, the Fisher information ``P^-1`` predicted to ``t`` (eq 45)."""
        ids, _, P = self.estimate_arrays(t)
        if not ids:
            return {}
        Y = np.linalg.inv(P)
        Y = 0.5 * (Y + Y.transpose(0, 2, 1))
        return {i: Y[k] for k, i in enumerate(ids)}


# ---------------------------------------------------------------------- replay


def replay(records: Iterable[Any], cfg: EstimatorConfig | None = None,
           t0: float | None = None) -> TrackEstimator:
    """Rebuild an estimator from a :attr:`TrackEstimator.trace`.

    Births and fused bearings (minus any later :class:`TraceUnfuse`) are
    replayed in time order into a fresh recording estimator; its
    :func:`latest_updates` equal the original's to rounding (the history
    re-run makes arrival order irrelevant).

    Parameters
    ----------
    records : iterable
        Trace records.
    cfg, t0 : optional
        Default to the :class:`TraceStart` record's.
    """
    records = list(records)
    start = next((r for r in records if isinstance(r, TraceStart)), None)
    if cfg is None:
        if start is None:
            raise ValueError("no TraceStart record and no cfg given")
        cfg = start.cfg
    inits = [r for r in records if isinstance(r, TraceInit)]
    unfused = {id(r.bearing) for r in records if isinstance(r, TraceUnfuse)}
    bears = [r.bearing for r in records if isinstance(r, TraceBearing) and id(r.bearing) not in unfused]
    if t0 is None:
        times = [r.t for r in inits] + [float(b.t) for b in bears]
        t0 = start.t0 if start is not None else min(times, default=0.0)
    # Everything is replayed in time order, so the late window never bites;
    # a birth sorts just ahead of bearings within TIME_TOL_S of it.
    est = TrackEstimator(cfg, t0, record=True)
    events = sorted([(r.t - 2.0 * TIME_TOL_S, 0, i) for i, r in enumerate(inits)]
                    + [(float(b.t), 1, i) for i, b in enumerate(bears)])
    batch: list[Bearing] = []
    for t, kind, i in events:
        if kind == 0:
            if batch:
                est.ingest(batch)
                batch = []
            r = inits[i]
            est.add_target(r.target_id, r.x, r.P, r.t)
        else:
            if batch and abs(float(batch[0].t) - t) > TIME_TOL_S:
                est.ingest(batch)
                batch = []
            batch.append(bears[i])
    if batch:
        est.ingest(batch)
    return est


def latest_updates(records: Iterable[Any]) -> dict[tuple[float, int], tuple[_F64, _F64]]:
    """The valid posterior per ``(t, target_id)`` of a trace (the last record wins)."""
    out: dict[tuple[float, int], tuple[_F64, _F64]] = {}
    for r in records:
        if isinstance(r, TraceUpdate):
            out[(round(r.t, 6), r.target_id)] = (r.x, r.P)
    return out


# ------------------------------------------------------- planning information


def predicted_information(x_targets: ArrayLike, p_uav_ned: ArrayLike, alpha: ArrayLike,
                          beta: ArrayLike, sigma: ArrayLike) -> _F64:
    """Predicted measurement information per target, position block (thesis eqs 47-48).

    ``I_t = sum_j alpha_jt beta_j H_jt^T R^-1 H_jt`` with ``H`` evaluated at
    the predicted target and UAV positions (eq 48), in the closed form of
    :func:`position_information`.

    Parameters
    ----------
    x_targets : array_like, shape (T, 4) or (..., T, 4)
        Predicted target states.
    p_uav_ned : array_like, shape (..., U, 3)
        Predicted UAV positions (``...`` e.g. plan candidates).
    alpha : array_like, shape (..., U, T)
        Visibility (bool or float): target in the field of view, in range, line of sight clear.
    beta : array_like, shape (..., U)
        Delivery probability to the ground station (1 when not communication aware).
    sigma : array_like
        Angular noise [rad], broadcastable to (..., U, T).

    Returns
    -------
    ndarray, shape (..., T, 2, 2)
    """
    xt = np.asarray(x_targets, dtype=float)
    p = np.asarray(p_uav_ned, dtype=float)
    lN = xt[..., None, :, 0] - p[..., :, None, 0]      # (..., U, T)
    lE = xt[..., None, :, 2] - p[..., :, None, 1]
    lD = p[..., :, None, 2]
    r2 = lN * lN + lE * lE + lD * lD
    s = np.asarray(sigma, dtype=float)
    w = np.asarray(alpha, dtype=float) * np.asarray(beta, dtype=float)[..., :, None] / (s * s * r2 * r2)
    i_ne = -(w * lN * lE).sum(axis=-2)
    wr = w * r2
    i_nn = (wr - w * lN * lN).sum(axis=-2)
    i_ee = (wr - w * lE * lE).sum(axis=-2)
    out = np.empty(i_nn.shape + (2, 2))
    out[..., 0, 0] = i_nn
    out[..., 0, 1] = i_ne
    out[..., 1, 0] = i_ne
    out[..., 1, 1] = i_ee
    return out


def propagate_information(Y: ArrayLike, F: ArrayLike, Q: ArrayLike) -> _F64:
    """Predicted Fisher information ``(F Y^-1 F^T + Q)^-1`` (thesis eq 46, prediction part).

    Computed as ``M - M (M + Q^-1)^-1 M`` with ``M = F^-T Y F^-1`` (matrix
    inversion lemma), which needs ``Q`` invertible but not ``Y``: a target
    with no information (``Y = 0``) stays at 0.  Add the measurement
    information (eq 47, :func:`predicted_information` embedded in the
    position components) to complete eq 46.

    Parameters
    ----------
    Y : array_like, shape (..., 4, 4)
    F, Q : array_like, shape (4, 4)
        :func:`transition` and :func:`process_noise` of the step (``dt > 0``, ``q > 0``).
    """
    Y = np.asarray(Y, dtype=float)
    F = np.asarray(F, dtype=float)
    Fi = np.linalg.inv(F)
    M = Fi.T @ Y @ Fi
    Qi = np.linalg.inv(np.asarray(Q, dtype=float))
    out = M - M @ np.linalg.solve(M + Qi, M)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def pcrlb(x_true_seq: ArrayLike, p_uav_seq: ArrayLike, meas_mask: ArrayLike, dt: ArrayLike,
          q: float, sigma: ArrayLike, J0: ArrayLike) -> _F64:
    """Posterior Cramer-Rao lower bound along a true trajectory (Tichavsky, Muravchik, Nehorai 1998).

    For linear-Gaussian dynamics and additive Gaussian bearing noise the
    information recursion is ``J_k = (Q + F J_{k-1}^-1 F^T)^-1 + sum_u
    m_ku H^T R^-1 H`` with the measurement information evaluated at the
    *true* states (:func:`position_information`), independent of any filter.

    Parameters
    ----------
    x_true_seq : array_like, shape (K, 4)
        True target states at the K time steps.
    p_uav_seq : array_like, shape (K, U, 3) or (K, 3)
        Observer positions at each step.
    meas_mask : array_like, shape (K, U) or (K,)
        Whether each observer measured at each step (bool or a weight).
    dt : float or array_like, shape (K - 1,)
        Step lengths.
    q : float
        Process noise spectral density [m^2/s^3].
    sigma : float or array_like broadcastable to (K, U)
        Angular noise [rad].
    J0 : array_like, shape (4, 4)
        Prior information at step 0 (``P0^-1``); step 0's measurements are added to it.

    Returns
    -------
    ndarray, shape (K, 4, 4)
        The bound ``J_k^-1`` on the error covariance of any unbiased estimator.
    """
    xs = np.asarray(x_true_seq, dtype=float)
    K = xs.shape[0]
    p = np.asarray(p_uav_seq, dtype=float)
    m = np.asarray(meas_mask, dtype=float)
    if p.ndim == 2:
        p = p[:, None, :]
    if m.ndim == 1:
        m = m[:, None]
    s = np.broadcast_to(np.asarray(sigma, dtype=float), m.shape)
    I = position_information(xs[:, None, ::2], p, s)          # (K, U, 2, 2)
    I = np.where(m[..., None, None] > 0, I * m[..., None, None], 0.0).sum(axis=1)
    dts = np.broadcast_to(np.asarray(dt, dtype=float), (max(K - 1, 0),))
    out = np.empty((K, 4, 4))
    J = np.array(J0, dtype=float)
    J[::2, ::2] += I[0]
    C = np.linalg.inv(J)
    out[0] = C
    for k in range(1, K):
        F = transition(dts[k - 1])
        Cp = F @ C @ F.T + process_noise(dts[k - 1], q)
        J = np.linalg.inv(Cp)
        J[::2, ::2] += I[k]
        C = np.linalg.inv(J)
        C = 0.5 * (C + C.T)
        out[k] = C
    return out
