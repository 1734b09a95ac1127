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
point (the predicted elevation, like ``H``, so that the filter, the
planner's predicted information and the PCRLB use one function of the
geometry).  The first-order model holds while the ray is well away from
nadir: for sigma = 5 deg the sampled azimuth std exceeds it by 3 % at
el = 70 deg and by 21 % at 80 deg.  The filter uses the whitened product ``R^-1/2 H`` in closed form,
whose azimuth row is ``[-sin az, 0, cos az, 0] / (r sigma)`` (``cos(el) / rho
= 1 / r``): it stays finite at nadir, so the filter needs no cap.  Only the
explicit ``R`` of :func:`bearing_noise_cov` caps ``cos(el)`` at
:data:`COS_EL_MIN` to stay finite.  Nor is the innovation the azimuth and
elevation differences, whose chart is singular at nadir (biased
there, and turning a bearing from almost overhead the wrong way), but the
rotation from the predicted ray to the measured one in the predicted
ray's tangent plane (:func:`_innovation`): the same to first order, with
``W`` its Jacobian at zero innovation (up to sign), and isotropic with std
``sigma`` at any elevation.

The position block of one bearing's Fisher information is
``(I_2 - u_h u_h^T) / (sigma r)^2`` where ``u_h`` is the horizontal part of the
unit line of sight: the north-east block of the 3-D information of two
perpendicular errors, ``(I_3 - u u^T) / (sigma r)^2`` (the target's ``down``
is known).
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
from cotrack.geometry import az_el_to_unit, los_az_el

__all__ = [
    "COS_EL_MIN",
    "TIME_TOL_S",
    "transition",
    "process_noise",
    "predict_arrays",
    "RoadGrid",
    "road_grid",
    "predict_roads",
    "road_constrain",
    "road_posterior_crossing",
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


# ------------------------------------------------------------ road-grid motion

_ROAD_TOL_M: float = 1e-7
"""A grid line closer than this ahead of the mean counts as already reached (m)."""
_ROAD_HEADING_TAN: float = math.tan(math.radians(30.0))
"""The mean velocity must point within 30 deg of the road for the estimate to branch."""
_ROAD_MAX_EVENTS: int = 64
"""Safety bound on intersection and boundary events within one prediction."""
_ITERATE_MIN_M: float = 1.0
"""An update moving the mean by at most this is never iterated (:meth:`TrackEstimator._iterate_row`) [m]."""
_ITERATE_REL: float = 0.05
"""An update is iterated only if it moves the mean by more than this fraction of the horizontal range
to the nearest of its sensors: the bearing Jacobian's direction turns by about that many radians
over the move, so below it one pass is the linearised answer to within a few percent."""
_ITERATE_MAX: int = 10
"""At most this many re-linearised passes per update."""
_ROAD_LATERAL_SPEED_SIGMA: float = 0.2
"""Std of the road pseudo-measurement "no speed across the road" [m/s]."""


@dataclass(frozen=True)
class RoadGrid:
    """The city's known road grid, for road-aware prediction (thesis section 2.1: the map is known).

    Road centre lines every ``spacing_m`` in north and east inside
    ``[0, size_m]^2`` (:func:`cotrack.world.build_city`), roads
    ``2 half_width_m`` wide.  Road targets (:class:`cotrack.world.RoadTargets`)
    drive on the centre lines and, at each intersection, go forward, left or
    right with equal probability among the ways that stay on the map.

    Attributes
    ----------
    size_m, spacing_m, half_width_m : float
    gate_sigma : float
        ``k`` of the branching gate (:attr:`EstimatorConfig.road_gate_sigma`).
    """

    size_m: float
    spacing_m: float
    half_width_m: float = 0.0
    gate_sigma: float = 2.0

    def __post_init__(self) -> None:
        if not (self.size_m > 0.0 and self.spacing_m > 0.0 and self.half_width_m >= 0.0
                and self.gate_sigma >= 0.0 and math.isfinite(self.size_m)):
            raise ValueError(f"invalid road grid {self}")
        n = self.size_m / self.spacing_m
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError("spacing_m must divide size_m")

    @property
    def n_blocks(self) -> int:
        """Blocks per side (road lines per side minus one)."""
        return int(round(self.size_m / self.spacing_m))

    @classmethod
    def from_scenario(cls, s: Any) -> "RoadGrid":
        """The grid of ``s.map`` with the gate of ``s.estimator``."""
        return cls(float(s.map.size_m), float(s.map.road_spacing_m), float(s.map.road_half_width_m),
                   float(s.estimator.road_gate_sigma))


def road_grid(s: Any) -> RoadGrid | None:
    """The :class:`RoadGrid` a scenario's filters should use, or None for plain constant velocity.

    On when ``s.estimator.road_aware`` and the targets are road targets
    (``s.targets.motion == "roads"``): the filter's motion model follows the
    declared target class, as the thesis' known map and ground vehicles.
    Callers: ``TrackEstimator(s.estimator, t0, roads=road_grid(s))``.
    """
    if s.estimator.road_aware and s.targets.motion == "roads":
        return RoadGrid.from_scenario(s)
    return None


def _cv_row(x: _F64, P: _F64, dt: float, q: float) -> tuple[_F64, _F64]:
    """Constant-velocity prediction of one target (eqs 36, 38)."""
    if dt <= 0.0:
        return x, P
    F = transition(dt)
    return F @ x, F @ P @ F.T + process_noise(dt, q)


def _project_on_map(x: _F64, size: float) -> None:
    """Estimate projection onto the map, in place: targets never leave the city.

    Each position component is clamped to ``[0, size]``; a mean on the
    boundary moving outward has that velocity component set to 0 (a road
    target on the edge road moves along it or turns inward).  The covariance
    is kept (projection of the mean only, identity weighting).
    """
    for ip, iv in ((0, 1), (2, 3)):
        if x[ip] <= 0.0:
            x[ip] = 0.0
            if x[iv] < 0.0:
                x[iv] = 0.0
        elif x[ip] >= size:
            x[ip] = size
            if x[iv] > 0.0:
                x[iv] = 0.0


def _next_road_event(x: _F64, r: float, g: RoadGrid) -> tuple[float, int, int, float] | None:
    """The first event of the mean's straight motion within ``r`` seconds.

    ``(t, kind, axis, line)``: kind 0 the mean reaches the next road line
    across its dominant direction of motion (a candidate intersection), kind
    1 it reaches the map boundary moving outward.  A line less than
    :data:`_ROAD_TOL_M` ahead counts as passed, one within ``_ROAD_TOL_M``
    beyond the end of the interval as reached: every line is met exactly
    once whatever the partition of time into steps.  Ties go to kind 0.
    """
    sp, size, tol = g.spacing_m, g.size_m, _ROAD_TOL_M
    best: tuple[float, int, int, float] | None = None
    a = 0 if abs(x[1]) >= abs(x[3]) else 1
    v = x[2 * a + 1]
    if v != 0.0:
        s = x[2 * a]
        k = math.floor((s + tol) / sp) + 1 if v > 0.0 else math.ceil((s - tol) / sp) - 1
        if 0 <= k <= g.n_blocks:
            line = k * sp
            dist = abs(line - s)
            if dist <= abs(v) * r + tol:
                best = (min(dist / abs(v), r), 0, a, line)
    for b in (0, 1):
        vb = x[2 * b + 1]
        if vb == 0.0:
            continue
        bound = size if vb > 0.0 else 0.0
        dist = max(abs(bound - x[2 * b]), 0.0)  # the mean is on the map (projected), moving toward bound
        if dist <= abs(vb) * r + tol:
            t = min(dist / abs(vb), r)
            if best is None or t < best[0]:
                best = (t, 1, b, bound)
    return best


def _rotation_jacobian(R: _F64) -> _F64:
    """The 4x4 map rotating both the position and the velocity pair by the 2x2 ``R``."""
    J = np.zeros((4, 4))
    J[0::2, 0::2] = R
    J[1::2, 1::2] = R
    return J


_ROT_POS90 = np.array([[0.0, -1.0], [1.0, 0.0]])   # [n, e]: north -> east, east -> -north
_ROT_NEG90 = np.array([[0.0, 1.0], [-1.0, 0.0]])   # north -> west, east -> north
_J_POS90 = _rotation_jacobian(_ROT_POS90)
_J_NEG90 = _rotation_jacobian(_ROT_NEG90)


def _road_gate(x: Sequence[float], P: Sequence[Sequence[float]], a: int, g: RoadGrid) -> int | None:
    """Road index across the motion if the estimate is confidently on a road moving along it, else None.

    At the moment the mean reaches a road line across its direction of motion
    (axis ``a``): the mean velocity points within 30 deg of the road
    (``|v_b| <= tan(30 deg) |v_a|``), the speed along it exceeds ``k`` of its
    stds (``|v_a| >= k sqrt(P_va)``: it is moving this way, not at rest or
    on the crossing road), and its position across the road is within the
    road's half width plus ``k`` stds of the nearest parallel centre line,
    with ``k`` stds under half a block (the road is identified).
    """
    b = 1 - a
    va, vb = x[2 * a + 1], x[2 * b + 1]
    k = g.gate_sigma
    if not abs(vb) <= _ROAD_HEADING_TAN * abs(va):
        return None
    # P[i][j]: lists (the update's posteriors, converted to nothing) or arrays (the prediction's) alike
    if not abs(va) >= k * math.sqrt(max(P[2 * a + 1][2 * a + 1], 0.0)):
        return None
    sb = math.sqrt(max(P[2 * b][2 * b], 0.0))
    j = min(max(round(x[2 * b] / g.spacing_m), 0), g.n_blocks)
    off = abs(x[2 * b] - j * g.spacing_m)
    if not (off <= g.half_width_m + k * sb and k * sb < 0.5 * g.spacing_m):
        return None
    return j


def _scalar_update(x: list[float], P: list[list[float]], i: int, z: float,
                   r: float) -> tuple[list[float], list[list[float]]]:
    """Kalman update of ``x, P`` (lists) by a direct measurement ``z`` of component ``i`` with variance ``r``.

    The result is exactly symmetric (upper triangle computed, mirrored).
    """
    s = P[i][i] + r
    Pi = P[i]
    K = [P[m][i] / s for m in range(4)]
    nu = z - x[i]
    xn = [x[m] + K[m] * nu for m in range(4)]
    Pn = [[0.0] * 4 for _ in range(4)]
    for m in range(4):
        for n in range(m, 4):
            Pn[m][n] = Pn[n][m] = P[m][n] - K[m] * Pi[n]
    return xn, Pn


def road_constrain(x: Sequence[float], P: Sequence[Sequence[float]],
                   grid: RoadGrid) -> tuple[list[float], list[list[float]]]:
    """Road pseudo-measurements on a posterior that is confidently on a road segment (soft constraint).

    A road target drives along the centre line of its road: no speed across
    it and its position across it at the centre line.  When the estimate is
    confidently on a road moving along it (the tests of :func:`_road_gate`,
    and in addition the speed across the road known to within ``|v_a| / k``:
    the branch taken at the last intersection is resolved), these facts are
    fused as two scalar pseudo-measurements (Simon, *Kalman filtering with
    state constraints*, IET CTA 2010, soft constraints): ``v_b = 0`` with
    std :data:`_ROAD_LATERAL_SPEED_SIGMA` and ``p_b = j spacing`` with the
    std ``w / sqrt(3)`` of a position uniform across the road's width ``2 w``
    (at least 1 m).  Otherwise the state is returned unchanged.  Applied to
    every posterior (after the bearings of a time stamp), never in the
    prediction, so empty time stamps change nothing and the late-bearing
    re-run stays exact.  Each application fuses the two facts again as if
    new, so over many time stamps on one road the constraint hardens: the
    across-road position std falls from ``w / sqrt(3)`` towards 0 (measured
    on a 5 m half width: 2.08, 0.87 and 0.29 m after 1, 10 and 100
    applications), i.e. the target is held to the centre line, which is
    where the simulated targets drive; a target driving off the centre
    line would be estimated over-confidently across the road.

    Parameters
    ----------
    x : sequence, shape (4,)
    P : sequence, shape (4, 4)
    grid : RoadGrid

    Returns
    -------
    x, P : lists
    """
    x = [float(v) for v in x]
    P = [[float(v) for v in row] for row in P]
    a = 0 if abs(x[1]) >= abs(x[3]) else 1
    b = 1 - a
    j = _road_gate(x, P, a, grid)
    if j is None:
        return x, P
    k = grid.gate_sigma
    if not k * math.sqrt(max(P[2 * b + 1][2 * b + 1], 0.0)) <= abs(x[2 * a + 1]):
        return x, P
    # mid-block only: near an intersection the target may be turning onto the crossing road
    sa = x[2 * a]
    d = abs(sa - round(sa / grid.spacing_m) * grid.spacing_m)
    if not d > grid.half_width_m + k * math.sqrt(max(P[2 * a][2 * a], 0.0)):
        return x, P
    x, P = _scalar_update(x, P, 2 * b + 1, 0.0, _ROAD_LATERAL_SPEED_SIGMA ** 2)
    sp = max(grid.half_width_m / math.sqrt(3.0), 1.0)
    return _scalar_update(x, P, 2 * b, j * grid.spacing_m, sp * sp)


def _branch_at_intersection(x: _F64, P: _F64, a: int, line: float, j: int,
                            g: RoadGrid) -> tuple[_F64, _F64]:
    """Moment-matched Gaussian of the forward / left / right branches at an intersection.

    The mean is projected onto road ``j`` (its position across the road set
    to the centre line); branch ``k`` rotates the state about the
    intersection ``c`` (``line`` along axis ``a``, road ``j`` across) by
    ``R_k`` (0, +90 or -90 deg; position offset, position error and velocity
    alike, which is exact for a target on the road: an along-track error
    becomes an along-track error of the new road), ``x_k = [c + R_k (p -
    c), R_k v]``, ``P_k = J_k P J_k^T``.  In the prediction the mean is on
    the line (``p = c``); a posterior that jumped past the line is ``p - c``
    along the road beyond it.  Only the ways that stay on the map take part, with equal
    weights (the truth's rule, :class:`cotrack.world.RoadTargets`); the
    result is the mixture's mean and covariance, ``sum w_k (P_k + (x_k -
    x_bar)(x_k - x_bar)^T)``.  Rotations commute with the constant-velocity
    prediction and leave the isotropic ``Q`` unchanged, so branching at the
    crossing time and predicting on equals predicting the branches.
    """
    b = 1 - a
    n = g.n_blocks
    sa = 1 if x[2 * a + 1] > 0.0 else -1
    i = int(round(line / g.spacing_m))
    c = x.copy()
    c[2 * a] = line
    c[2 * b] = j * g.spacing_m
    Js: list[_F64] = []
    if 0 <= i + sa <= n:
        Js.append(np.eye(4))
    # +90 deg maps the motion sa e_a to s90 e_b (north -> east, east -> -north)
    s90 = sa if a == 0 else -sa
    for tb in (1, -1):
        if 0 <= j + tb <= n:
            Js.append(_J_POS90 if tb == s90 else _J_NEG90)
    off = np.zeros(2)
    off[a] = x[2 * a] - line  # the projected mean's offset from c, along the road

    def branch_mean(J: _F64) -> _F64:
        R = J[1::2, 1::2]
        xk = c.copy()  # the rotation is about c
        xk[0::2] = c[0::2] + R @ off
        xk[1::2] = R @ c[1::2]
        return xk

    if len(Js) == 1:
        J = Js[0]
        return branch_mean(J), _sym(J @ P @ J.T)
    xs = np.stack([branch_mean(J) for J in Js])
    Ps = np.stack([J @ P @ J.T for J in Js])
    xm = xs.mean(axis=0)
    d = xs - xm
    Pm = Ps.mean(axis=0) + np.einsum("ki,kj->ij", d, d) / len(Js)
    return xm, _sym(Pm)


def road_posterior_crossing(x0: Sequence[float], x: Sequence[float], P: Sequence[Sequence[float]],
                            grid: RoadGrid) -> tuple[list[float], list[list[float]]]:
    """Branch a posterior whose update carried the mean across an intersection line.

    The prediction branches when the mean's motion reaches a road line
    (:func:`predict_roads`); a bearing update can also move the mean from
    before a line (prior ``x0``) to beyond it (posterior ``x``) in the
    direction of travel, and that intersection must not be skipped.  Then,
    if the mean is still within the road's half width plus ``k`` stds of
    the intersection along the road (further on, the bearings themselves
    exclude the turns) and the posterior passes :func:`_road_gate`, it is
    replaced by the moment-matched branches about that intersection
    (:func:`_branch_at_intersection`), its offset past the line carried
    along each branch.  Otherwise ``x, P`` are returned unchanged (as lists).
    """
    x = [float(v) for v in x]
    P = [[float(v) for v in row] for row in P]
    a = 0 if abs(x[1]) >= abs(x[3]) else 1
    v = x[2 * a + 1]
    if v == 0.0:
        return x, P
    sp, tol = grid.spacing_m, _ROAD_TOL_M
    s0, s1 = float(x0[2 * a]), x[2 * a]
    k = math.floor((s1 + tol) / sp) if v > 0.0 else math.ceil((s1 - tol) / sp)
    line = k * sp
    if not (0 <= k <= grid.n_blocks and (line - s0) * v > tol * abs(v) and (s1 - line) * v >= -tol * abs(v)):
        return x, P
    # only a mean still at the intersection within its uncertainty: a posterior placed well beyond
    # it (a target seen again after a gap) is on the forward road, the turns are excluded by the bearings
    if not abs(s1 - line) <= grid.half_width_m + grid.gate_sigma * math.sqrt(max(P[2 * a][2 * a], 0.0)):
        return x, P
    j = _road_gate(x, P, a, grid)
    if j is None:
        return x, P
    xb, Pb = _branch_at_intersection(np.array(x), np.array(P), a, line, j, grid)
    return xb.tolist(), Pb.tolist()


def _road_predict_row(x: _F64, P: _F64, dt: float, q: float, g: RoadGrid) -> tuple[_F64, _F64] | None:
    """Road-aware prediction of one target over ``dt`` (event-driven, continuous time).

    None when nothing happens (no event, no projection): the constant-velocity
    prediction stands.
    """
    x = np.array(x, dtype=float)
    x_in = x.copy()
    P = np.array(P, dtype=float)
    _project_on_map(x, g.size_m)
    r = float(dt)
    ev = _next_road_event(x, r, g)
    if ev is None and np.array_equal(x, x_in):
        return None
    for _ in range(_ROAD_MAX_EVENTS):
        if ev is None:
            break
        t, kind, axis, line = ev
        x, P = _cv_row(x, P, t, q)
        r = max(r - t, 0.0)
        x[2 * axis] = line  # exactly on the line: rounding never re-meets it
        if kind == 0:
            j = _road_gate(x, P, axis, g)
            if j is not None:
                x, P = _branch_at_intersection(x, P, axis, line, j, g)
        elif x[2 * axis + 1] * (1.0 if line > 0.0 else -1.0) > 0.0:
            x[2 * axis + 1] = 0.0  # on the boundary, moving outward: stop that component
        ev = _next_road_event(x, r, g)
    return _cv_row(x, P, r, q)


def _touches_line(a: float, b: float, sp: float) -> bool:
    """Whether ``[min(a, b), max(a, b)]`` (widened by :data:`_ROAD_TOL_M`) touches a multiple of ``sp``.

    ``ceil(lo / sp) <= floor(hi / sp)`` as numpy evaluates it: False when
    either end is NaN, infinite ends compared as they are.
    """
    lo = (a if a < b else b) - _ROAD_TOL_M
    hi = (b if a < b else a) + _ROAD_TOL_M
    if lo != lo or hi != hi:  # a NaN end makes one of them NaN
        return False
    u, v = lo / sp, hi / sp
    cu = float(math.ceil(u)) if math.isfinite(u) else u
    fv = float(math.floor(v)) if math.isfinite(v) else v
    return cu <= fv


def _rows_near_roads(x: list[list[float]], xp: list[list[float]], sp: float, size: float) -> list[int]:
    """Rows whose straight prediction may meet a road event.

    That is a moving axis whose swept interval touches a road line (the map
    boundaries are road lines), or a mean off the map.  Plain floats: for
    the few targets of a filter this is several times cheaper than the
    dozen numpy calls of the same test.
    """
    rows = []
    for i, (r0, r1) in enumerate(zip(x, xp)):
        n0, vn, e0, ve = r0
        if (n0 < 0.0 or e0 < 0.0 or n0 > size or e0 > size
                or (vn != 0.0 and _touches_line(n0, r1[0], sp))
                or (ve != 0.0 and _touches_line(e0, r1[2], sp))):
            rows.append(i)
    return rows


def predict_roads(x: _F64, P: _F64, dt: float, q: float, grid: RoadGrid) -> tuple[_F64, _F64]:
    """Batched road-aware prediction: constant velocity between road events (eqs 36, 38 extended).

    The thesis' constant-velocity model (eq 8) keeps extrapolating a target
    straight through the intersections where road targets turn, and off the
    map; the thesis names a road-constrained or IMM filter as future work.
    This is a one-Gaussian relative of both: between events the prediction
    is :func:`predict_arrays`; when the mean's straight motion reaches a road
    line across its direction of travel while the estimate is confidently on
    a road moving along it (:func:`_road_gate`), the state is replaced by the
    moment-matched Gaussian of the forward / left / right branches
    (:func:`_branch_at_intersection`): the mean slows down (to a third of the
    speed inside the city) and the covariance spreads along the roads the
    target may have taken.  When the mean reaches the map boundary moving
    outward, that velocity component stops (:func:`_project_on_map`).

    Events are found in continuous time (at the crossing instant, not at
    step ends), so predicting ``a + b`` in one step or two gives the same
    result to rounding, like :func:`predict_arrays`; rows with no road line
    within reach are predicted in the batch without any extra work.

    Parameters
    ----------
    x : ndarray, shape (T, 4)
    P : ndarray, shape (T, 4, 4)
    dt : float
        Seconds ahead; 0 returns the inputs unchanged (no projection).
    q : float
    grid : RoadGrid

    Returns
    -------
    x_pred : ndarray, shape (T, 4)
    P_pred : ndarray, shape (T, 4, 4)
    """
    xp, Pp = predict_arrays(x, P, dt, q)
    if not dt > 0.0 or x.shape[0] == 0:
        return xp, Pp
    for i in _rows_near_roads(x.tolist(), xp.tolist(), grid.spacing_m, grid.size_m):
        out = _road_predict_row(x[i], P[i], dt, q, grid)
        if out is not None:
            xp[i], Pp[i] = out
    return xp, Pp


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


def _line_of_sight(xn: float, xe: float,
                   p: Sequence[float]) -> tuple[float, float, float, float, float] | None:
    """``(l_N, l_E, l_D, rho, r)`` from the sensor at ``p`` (NED) to the ground point ``(xn, xe)``.

    ``rho`` the horizontal and ``r`` the slant range; None when the sensor is
    within :data:`_R_MIN` of the point (degenerate geometry).
    """
    lN = xn - p[0]
    lE = xe - p[1]
    lD = -p[2]
    rho2 = lN * lN + lE * lE
    r2 = rho2 + lD * lD
    if not r2 > _R_MIN * _R_MIN:
        return None
    return lN, lE, lD, math.sqrt(rho2), math.sqrt(r2)


def _contribution(xn: float, xe: float, p: Sequence[float], u: Sequence[float],
                  sigma: float) -> tuple[float, float, float, float, float] | None:
    """One bearing's information contribution at the linearisation point (eqs 39-40).

    Returns ``(A_nn, A_ne, A_ee, a_n, a_e)`` with ``A = W^T W`` and
    ``a = W^T nu_w`` on the position components, where ``W = R^-1/2 H`` and
    ``nu_w`` the whitened innovation of :func:`_innovation` (the rotation
    from the predicted unit line of sight to the measured one, ``u``).
    ``None`` when the geometry is degenerate (observer on the target).

    Scalar ``math`` on purpose: one bearing costs ~2 us this way, ~15 us as
    numpy calls on length-1 arrays.
    """
    los = _line_of_sight(xn, xe, p)
    if los is None:
        return None
    lN, lE, lD, rho, r = los
    ca, sa, se, ce = _los_angles(lN, lE, lD, rho, r)
    inv = 1.0 / (r * sigma)
    # whitened Jacobian rows (position columns): az row (1/(r s))[-sa, ca]; el row -(se/(r s))[ca, sa]
    w00, w01 = -sa * inv, ca * inv
    w10, w11 = -se * ca * inv, -se * sa * inv
    nu0, nu1 = _innovation(u, ca, sa, se, ce, sigma)
    return (w00 * w00 + w10 * w10, w00 * w01 + w10 * w11, w01 * w01 + w11 * w11,
            w00 * nu0 + w10 * nu1, w01 * nu0 + w11 * nu1)


def _los_angles(lN: float, lE: float, lD: float, rho: float, r: float) -> tuple[float, float, float, float]:
    """``(cos az, sin az, sin el, cos el)`` of the line of sight ``(lN, lE, lD)``.

    Exactly at nadir (``rho = 0``) the azimuth takes the ``atan2(0, 0) = 0``
    convention: any orthonormal tangent basis serves, the information stays
    ``I / (r sigma)^2``.
    """
    if rho > 0.0:
        return lN / rho, lE / rho, lD / r, rho / r
    return 1.0, 0.0, lD / r, rho / r


def _innovation(u: Sequence[float], ca: float, sa: float, se: float, ce: float,
                sigma: float) -> tuple[float, float]:
    """Whitened innovation of a bearing: the measured unit line of sight ``u`` seen from the predicted one.

    The rotation from the predicted line of sight ``u_hat`` to ``u`` in the
    tangent basis ``e_az = (-sin az, cos az, 0)``, ``e_el = (-sin el cos az,
    -sin el sin az, cos el)`` at the predicted azimuth and elevation: the
    angle ``theta`` between the two rays along the direction of ``[u . e_az,
    u . e_el]`` (whose length is ``sin theta``), over ``sigma``.  The
    camera's two perpendicular errors of ``sigma`` are exactly such
    rotations, isotropic and zero mean whatever the elevation.  To first
    order this is the azimuth/elevation innovation ``R^-1/2 (z - h(x))`` of
    eqs 42-43 (``[cos(el) wrap(az - az_hat), el - el_hat] / sigma``), whose
    chart is singular at nadir: there the elevation error is biased (its
    mean -0.27 sigma at 80 deg, -0.55 sigma at 85 deg) and a bearing from
    almost overhead moved the estimate the wrong way.  ``-W`` (``W`` the
    Jacobian of eq 44, whitened) is this residual's Jacobian at zero
    innovation, and everywhere ``W^T nu = -grad |nu|^2 / 2`` exactly (the
    tangent basis turning with the predicted ray moves ``nu`` only across
    itself), so the update is a Gauss-Newton step on ``|nu|^2`` and the
    information ``A`` is unchanged.  The angle, not its sine, so a far
    prior (rays tens of degrees apart) is pulled as far as by the angle
    differences, not less.
    """
    un, ue, ud = u
    t0 = ca * ue - sa * un
    t1 = ce * ud - se * (ca * un + sa * ue)
    s = math.sqrt(t0 * t0 + t1 * t1)  # sin(theta)
    if s < 1e-12:
        return t0 / sigma, t1 / sigma  # theta ~ sin(theta) (or the rays opposite: no direction to turn)
    k = math.atan2(s, ce * (ca * un + sa * ue) + se * ud) / (s * sigma)  # theta / sin(theta) / sigma
    return t0 * k, t1 * k


def _residual2(xn: float, xe: float, p: Sequence[float], u: Sequence[float], sigma: float) -> float | None:
    """``|nu_w|^2`` of one bearing at the target position ``(xn, xe)`` (eqs 18, 42-43).

    The innovation of :func:`_contribution` (:func:`_innovation`); None when
    the geometry is degenerate.
    """
    los = _line_of_sight(xn, xe, p)
    if los is None:
        return None
    nu0, nu1 = _innovation(u, *_los_angles(*los), sigma)
    return nu0 * nu0 + nu1 * nu1


def _ray_ground(f: Any) -> _F64 | None:
    """``[n, e]`` where the bearing's ray meets the ground, or None (ray not pointing down)."""
    if not (f.el > 1e-3 and f.p[2] < 0.0):
        return None
    u = az_el_to_unit(f.az, f.el)
    s = -f.p[2] / u[2]
    return np.array([f.p[0] + s * u[0], f.p[1] + s * u[1]])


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
    p_uav_ned: NDArray[np.float64]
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
    """Trace record: the estimator was created at ``t0`` with ``cfg`` (and road grid ``roads``)."""
    t0: float
    cfg: EstimatorConfig
    roads: RoadGrid | None = None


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
    """A validated bearing held in the history, with its target row.

    The measurement is unpacked to Python floats once (scalar arithmetic on
    floats is several times faster than on numpy scalars).  ``alive`` turns
    False when the bearing is rejected; ``committed`` once the ingest call
    that accepted it has returned (a later removal then un-counts it);
    ``c`` caches its information contribution at the current linearisation.
    """
    __slots__ = ("row", "b", "t", "p", "az", "el", "u", "sigma", "alive", "committed", "c")

    def __init__(self, row: int, b: Bearing, t: float, p: tuple[float, float, float],
                 az: float, el: float, sigma: float) -> None:
        self.row = row
        self.b = b
        self.t = t
        self.p = p
        self.az = az
        self.el = el
        ce = math.cos(el)
        self.u = (ce * math.cos(az), ce * math.sin(az), math.sin(el))  # unit line of sight, NED
        self.sigma = sigma
        self.alive = True
        self.committed = False
        self.c: tuple[float, float, float, float, float] | None = None


class _Epoch:
    """One fused time stamp: prior, bearings, accumulated information, posterior."""
    __slots__ = ("t", "x0", "P0", "x", "P", "fused", "pending", "acc", "stale")

    def __init__(self, t: float, x0: _F64, P0: _F64, stale: bool) -> None:
        self.t = t
        self.x0 = x0            # (T, 4) prior at t
        self.P0 = P0            # (T, 4, 4)
        self.x = x0             # posterior; the prior itself until a bearing is fused
        self.P = P0
        self.fused: list[_Fused] = []    # in acc
        self.pending: list[_Fused] = []  # accepted, not yet in acc
        self.acc: dict[int, list[float]] = {}  # row -> [A_nn, A_ne, A_ee, a_n, a_e]
        self.stale = stale      # prior must be (re)computed and acc rebuilt


def _sound(post: tuple[list[float], list[list[float]]] | None) -> bool:
    """A posterior to keep: computed, its covariance positive definite, its mean finite."""
    return post is not None and _chol_ok(post[1]) and all(map(math.isfinite, post[0]))


def _posterior_row(x: Sequence[float], P: Sequence[Sequence[float]],
                   acc: Sequence[float]) -> tuple[list[float], list[list[float]]] | None:
    """Information-form update of one target (thesis eqs 39-41, eq 41 corrected).

    ``Y = P0^-1 + E^T A E`` and ``y = Y x0 + E^T a`` (``E`` picks the position
    components ``n, e``) solved as ``x = P y = x0 + P0 E^T (I + A M)^-1 a``
    and ``P = Y^-1 = P0 - P0 E^T (I + A M)^-1 A E P0`` with ``M = E P0 E^T``
    (matrix inversion lemma): a closed-form 2x2 solve instead of two 4x4
    inversions, exact when ``A = 0``.  Unrolled scalar code: ~2 us, against
    ~30 us for the same in numpy calls on one 4x4 matrix.  Reads the upper
    triangle of ``P`` and returns an exactly symmetric matrix; None when
    ``det(I + A M)`` (>= 1 in exact arithmetic) is not finite or has
    collapsed, i.e. the information overwhelms double precision.
    """
    Ann, Ane, Aee, an, ae = acc
    P0r, P1r, P2r, P3r = P
    p00, p01, p02, p03 = P0r
    p11, p12, p13 = P1r[1], P1r[2], P1r[3]
    p22, p23 = P2r[2], P2r[3]
    p33 = P3r[3]
    g00 = 1.0 + Ann * p00 + Ane * p02   # G = I + A M
    g01 = Ann * p02 + Ane * p22
    g10 = Ane * p00 + Aee * p02
    g11 = 1.0 + Ane * p02 + Aee * p22
    det = g00 * g11 - g01 * g10
    if not 0.5 < det < math.inf:  # det(I + A M) >= 1 in exact arithmetic
        return None
    idet = 1.0 / det
    i00, i01, i10, i11 = g11 * idet, -g01 * idet, -g10 * idet, g00 * idet
    s00, s01, s02 = i00 * Ann + i01 * Ane, i00 * Ane + i01 * Aee, i00 * an + i01 * ae
    s10, s11, s12 = i10 * Ann + i11 * Ane, i10 * Ane + i11 * Aee, i10 * an + i11 * ae
    # rows of P0 E^T = columns n, e of P0
    u0, v0, u1, v1, u2, v2, u3, v3 = p00, p02, p01, p12, p02, p22, p03, p23
    k00, k01 = u0 * s00 + v0 * s10, u0 * s01 + v0 * s11
    k10, k11 = u1 * s00 + v1 * s10, u1 * s01 + v1 * s11
    k20, k21 = u2 * s00 + v2 * s10, u2 * s01 + v2 * s11
    k30, k31 = u3 * s00 + v3 * s10, u3 * s01 + v3 * s11
    xn = [x[0] + u0 * s02 + v0 * s12, x[1] + u1 * s02 + v1 * s12,
          x[2] + u2 * s02 + v2 * s12, x[3] + u3 * s02 + v3 * s12]
    q00 = p00 - (k00 * u0 + k01 * v0)
    q01 = p01 - (k00 * u1 + k01 * v1)
    q02 = p02 - (k00 * u2 + k01 * v2)
    q03 = p03 - (k00 * u3 + k01 * v3)
    q11 = p11 - (k10 * u1 + k11 * v1)
    q12 = p12 - (k10 * u2 + k11 * v2)
    q13 = p13 - (k10 * u3 + k11 * v3)
    q22 = p22 - (k20 * u2 + k21 * v2)
    q23 = p23 - (k20 * u3 + k21 * v3)
    q33 = p33 - (k30 * u3 + k31 * v3)
    return xn, [[q00, q01, q02, q03], [q01, q11, q12, q13],
                [q02, q12, q22, q23], [q03, q13, q23, q33]]


def _chol_ok(P: Sequence[Sequence[float]]) -> bool:
    """Whether a symmetric 4x4 (lower triangle read) has a Cholesky factor; False on NaN/inf.

    Unrolled: ~0.6 us against ~7 us for ``numpy.linalg.cholesky`` with its
    error handling.
    """
    a00, (a10, a11), (a20, a21, a22), (a30, a31, a32, a33) = P[0][0], P[1][:2], P[2][:3], P[3]
    if not a00 > 0.0:
        return False
    l00 = math.sqrt(a00)
    l10, l20, l30 = a10 / l00, a20 / l00, a30 / l00
    d = a11 - l10 * l10
    if not d > 0.0:
        return False
    l11 = math.sqrt(d)
    l21, l31 = (a21 - l20 * l10) / l11, (a31 - l30 * l10) / l11
    d = a22 - l20 * l20 - l21 * l21
    if not d > 0.0:
        return False
    l22 = math.sqrt(d)
    l32 = (a32 - l30 * l20 - l31 * l21) / l22
    d = a33 - l30 * l30 - l31 * l31 - l32 * l32
    return 0.0 < d < math.inf


def _sym(P: _F64) -> _F64:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


# ------------------------------------------------------------------ estimator


class TrackEstimator:
    """Information-form EKF for many ground targets with late-bearing re-runs (thesis ch. 3).

    Targets are rows of stacked arrays ``(T, 4)`` / ``(T, 4, 4)`` on one
    common time grid, so predicting nine targets is one batched operation
    (:func:`predict_arrays`).  Every distinct bearing time is an *epoch* of
    the history: its prior (the previous epoch's posterior predicted to it),
    the bearings fused there and its posterior.  All bearings of one epoch
    are linearised at that epoch's prior and fused by adding their
    information (eqs 39-40); the result does not depend on their order or on
    how they were split over calls.

    A late bearing (older than the newest epoch by at most
    ``cfg.late_window_s``) is fused at its own time: it joins (or creates)
    its epoch and every later epoch is re-run from there, with its stored
    bearings re-linearised at the new priors, which is exactly what fusing
    everything in time order gives; only the late bearings' targets are
    re-run (the rows are independent), the others keep their history.
    Older bearings are dropped (``rejected['too_late']``).  Extra empty
    epochs change nothing beyond rounding because ``F(a) F(b) = F(a + b)``
    and ``Q`` is additive.

    :meth:`estimate` predicts from the history without mutating it;
    :meth:`predict_to` appends an empty epoch (mutating forward only, which
    also moves the late window).

    Parameters
    ----------
    cfg : EstimatorConfig
        ``process_noise_q``, ``late_window_s`` and the default prior stds.
    t0 : float
        Start time: the first (empty) epoch.
    record : bool
        Keep :attr:`trace`, a list of :class:`TraceStart`,
        :class:`TraceInit`, :class:`TraceBearing`, :class:`TraceUpdate` and
        :class:`TraceUnfuse` records from which :func:`replay` rebuilds the
        estimates.
    roads : RoadGrid, optional
        Predict with :func:`predict_roads` on this grid (road targets on the
        known map; :func:`road_grid` gives the scenario's); None: constant
        velocity (:func:`predict_arrays`).  Either way every prediction is
        independent of how time is split into steps, so the late-bearing
        re-run stays exact.

    Attributes
    ----------
    rejected : collections.Counter
        Rejected bearings by reason: ``malformed``, ``nonfinite``,
        ``bad_sigma``, ``unknown_target``, ``before_init``, ``too_late``,
        ``degenerate`` (observer on the estimated target), ``non_pd`` (the
        update fails the Cholesky test); :meth:`init_from_bearing` adds
        ``duplicate_init`` and ``no_ground_intersection``.
    accepted : int
        Bearings fused so far (net of later ``non_pd`` removals).
    trace : list or None
    """

    def __init__(self, cfg: EstimatorConfig, t0: float, *, record: bool = False,
                 roads: RoadGrid | None = None) -> None:
        self.cfg = cfg
        # with the road model the turns are explained: its own, smaller, white acceleration
        self.q = float(cfg.process_noise_q if roads is None else cfg.road_process_noise_q)
        self.window = float(cfg.late_window_s)
        self.roads = roads
        self.iterate = roads is not None and bool(cfg.road_iterated_update)
        self.rejected: collections.Counter[str] = collections.Counter()
        self.accepted = 0
        self.trace: list[Any] | None = [TraceStart(float(t0), cfg, roads)] if record else None
        self._ids: list[int] = []
        self._row: dict[int, int] = {}
        self._birth_t: list[float] = []
        self._birth: list[tuple[_F64, _F64]] = []
        self._last_birth_t = -math.inf
        self._epochs: list[_Epoch] = [_Epoch(float(t0), np.zeros((0, 4)), np.zeros((0, 4, 4)), False)]
        self._times: list[float] = [float(t0)]

    def _predict(self, x: _F64, P: _F64, dt: float) -> tuple[_F64, _F64]:
        """The motion model: :func:`predict_roads` with a road grid, else :func:`predict_arrays`."""
        if self.roads is None:
            return predict_arrays(x, P, dt, self.q)
        return predict_roads(x, P, dt, self.q, self.roads)

    # ------------------------------------------------------------ properties

    @property
    def ids(self) -> list[int]:
        """Target ids, in row order."""
        return list(self._ids)

    @property
    def time(self) -> float:
        """Time of the newest epoch (newest fused or predicted-to time)."""
        return self._times[-1]

    @property
    def oldest_time(self) -> float:
        """Oldest epoch kept in the history (the re-run anchor)."""
        return self._times[0]

    # -------------------------------------------------------------- targets

    def add_target(self, target_id: int, x0: ArrayLike, P0: ArrayLike, t: float) -> None:
        """Start tracking ``target_id`` with prior ``N(x0, P0)`` valid at ``t``.

        A prior older than the newest epoch is predicted to it and the target
        is born there; a newer one first advances the estimator to ``t``
        (:meth:`predict_to`).  Bearings older than the birth are rejected
        (``before_init``).

        Raises
        ------
        ValueError
            Duplicate id, wrong shape, non-finite values or ``P0`` not
            positive definite (programming errors, unlike bad bearings).
        """
        x0 = np.array(x0, dtype=float).reshape(4)
        P0 = _sym(np.array(P0, dtype=float).reshape(4, 4))
        if target_id in self._row:
            raise ValueError(f"target {target_id} already tracked")
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(P0)) and math.isfinite(t)):
            raise ValueError("prior must be finite")
        if not _chol_ok(P0.tolist()):
            raise ValueError("P0 must be positive definite")
        if t > self.time + TIME_TOL_S:
            self.predict_to(t)
        elif t < self.time:
            xs, Ps = self._predict(x0[None], P0[None], self.time - t)
            x0, P0 = xs[0], _sym(Ps[0])
        t_b = self.time
        self._row[target_id] = len(self._ids)
        self._ids.append(target_id)
        self._birth_t.append(t_b)
        self._last_birth_t = max(self._last_birth_t, t_b)
        self._birth.append((x0, P0))
        # Every kept epoch gains a row; before the birth it is an inert placeholder
        # that the re-run overwrites at the birth epoch.
        ph = (np.zeros((1, 4)), np.eye(4)[None])
        last = self._epochs[-1]
        for ep in self._epochs:
            bx, bP = (x0[None], P0[None]) if ep is last else ph
            has_post = ep.x is not ep.x0
            ep.x0 = np.concatenate([ep.x0, bx])
            ep.P0 = np.concatenate([ep.P0, bP])
            if has_post:
                ep.x = np.concatenate([ep.x, bx])
                ep.P = np.concatenate([ep.P, bP])
            else:
                ep.x, ep.P = ep.x0, ep.P0
        if self.trace is not None:
            self.trace.append(TraceInit(t_b, target_id, x0.copy(), P0.copy()))

    def init_from_prior(self, target_id: int, ne: ArrayLike, sigma_pos: float | None = None,
                        sigma_vel: float | None = None, t: float | None = None) -> None:
        """Add a target at ``ne = [north, east]``, at rest, with independent stds.

        Defaults: ``cfg.init_sigma_pos_m``, ``cfg.init_sigma_vel_mps`` and
        the newest epoch's time.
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

        Position covariance: std ``max(sigma_range, s sigma / sin(el))``
        along the ray's horizontal direction (``s`` the slant range; the
        second term is the ground-range error an elevation error ``sigma``
        causes) and ``s sigma`` across it; velocity at rest with
        ``sigma_vel``.  Defaults ``cfg.init_sigma_pos_m`` and
        ``cfg.init_sigma_vel_mps``.  The bearing itself is not fused: it
        placed the prior.

        Returns
        -------
        bool
            False, counted in :attr:`rejected`, if the bearing is invalid,
            its id is already tracked, or its ray is within ``min_el`` of the
            horizon or starts below the ground.
        """
        reason = self._validate(b, known=False)
        if isinstance(reason, str):
            self.rejected[reason] += 1
            return False
        if b.target_id in self._row:
            self.rejected["duplicate_init"] += 1
            return False
        if not (b.el > min_el and b.p_uav_ned[2] < 0.0):
            self.rejected["no_ground_intersection"] += 1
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
        P0 = np.zeros((4, 4))
        P0[::2, ::2] = s_par ** 2 * np.outer(ur, ur) + s_perp ** 2 * np.outer(up, up)
        P0[1, 1] = P0[3, 3] = sv * sv
        self.add_target(b.target_id, [g[0], 0.0, g[1], 0.0], P0, float(b.t))
        return True

    # -------------------------------------------------------------- ingest

    def _validate(self, b: Any, known: bool = True) -> str | _Fused:
        """A :class:`_Fused` for a valid bearing, else the reason to reject it."""
        try:
            t, az, el, sigma = float(b.t), float(b.az), float(b.el), float(b.sigma)
            p = b.p_uav_ned
            if not (isinstance(p, np.ndarray) and p.shape == (3,)):
                return "malformed"
            pn, pe, pd = float(p[0]), float(p[1]), float(p[2])
        except (TypeError, ValueError, AttributeError):
            return "malformed"
        if not (math.isfinite(t) and math.isfinite(az) and math.isfinite(el)
                and math.isfinite(pn) and math.isfinite(pe) and math.isfinite(pd)):
            return "nonfinite"
        if not (sigma > 0.0 and sigma < math.inf):
            return "bad_sigma"
        if abs(el) > 0.5 * math.pi:
            return "malformed"
        row = -1
        if known:
            try:
                row = self._row.get(b.target_id, -1)
            except TypeError:  # unhashable id
                return "unknown_target"
            if row < 0:
                return "unknown_target"
            if t < self._birth_t[row] - TIME_TOL_S:
                return "before_init"
        return _Fused(row, b, t, (pn, pe, pd), az, el, sigma)

    def ingest(self, bearings: Iterable[Bearing]) -> int:
        """Fuse bearings, each at its own time; returns how many were accepted.

        Rejected (counted in :attr:`rejected`, never fused, never raised):
        malformed or non-finite values, ``sigma <= 0``, an unknown target id,
        a time before the target's birth, a time more than
        ``cfg.late_window_s`` behind the newest epoch at the start of the
        call, a degenerate geometry, and a bearing whose update fails the
        Cholesky test of the posterior covariance.  The rest are grouped by
        time (within :data:`TIME_TOL_S`) and fused (thesis eqs 39-41).
        """
        t_min = self.time - self.window - TIME_TOL_S
        new: list[_Fused] = []
        for b in bearings:
            f = self._validate(b)
            if isinstance(f, str):
                self.rejected[f] += 1
            elif f.t < t_min:
                self.rejected["too_late"] += 1
            else:
                new.append(f)
        if not new:
            return 0
        start = len(self._epochs)
        rows: set[int] = set()
        for f in new:
            k = self._epoch_index(f.t)
            if k is None:
                f.alive = False
                self.rejected["too_late"] += 1
                continue
            self._epochs[k].pending.append(f)
            rows.add(f.row)
            if k < start:
                start = k
        if start < len(self._epochs):
            self._rerun(start, rows)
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
        """Index of the epoch at ``t`` (within TIME_TOL_S), inserting a stale one if needed.

        None if ``t`` precedes the oldest kept epoch (no state to re-run
        from); the late-window and birth checks make that unreachable, this
        is the last guard.
        """
        times = self._times
        n = len(times)
        if t > times[-1] + TIME_TOL_S:  # the common case: a new newest epoch
            k = n
        else:
            k = bisect.bisect_left(times, t - TIME_TOL_S)
            if k < n and abs(times[k] - t) <= TIME_TOL_S:
                return k
            if k == 0:
                return None
        prev = self._epochs[k - 1]
        self._epochs.insert(k, _Epoch(t, prev.x, prev.P, True))
        times.insert(k, t)
        return k

    def _rerun(self, start: int, rows: set[int]) -> None:
        """Bring epochs ``start..`` up to date in time order (predict, re-linearise, fuse).

        Targets are independent rows (block-diagonal covariance), so after
        the epoch where new bearings joined only their ``rows`` change: the
        later epochs re-predict and re-fuse those rows and keep every other
        row as it was.  A stale (newly inserted) epoch needs every row's
        prior and is computed whole.
        """
        eps = self._epochs
        idx = sorted(rows)
        for k in range(start, len(eps)):
            ep = eps[k]
            prev = eps[k - 1] if k > 0 else ep
            if ep.stale:
                ep.x0, ep.P0 = self._predict(prev.x, prev.P, ep.t - prev.t)
                self._set_births(ep, range(len(self._ids)))
                ep.pending = [f for f in ep.fused if f.alive] + ep.pending
                ep.fused = []
                ep.acc = {}
                ep.x, ep.P = ep.x0, ep.P0
                ep.stale = False
            elif k > start:
                xs, Ps = self._predict(prev.x[idx], prev.P[idx], ep.t - prev.t)
                had_post = ep.x is not ep.x0
                ep.x0, ep.P0 = ep.x0.copy(), ep.P0.copy()
                ep.x0[idx], ep.P0[idx] = xs, Ps
                self._set_births(ep, idx)
                if had_post:  # the other rows keep their posteriors; these restart from the prior
                    ep.x, ep.P = ep.x.copy(), ep.P.copy()
                    ep.x[idx], ep.P[idx] = ep.x0[idx], ep.P0[idx]
                else:
                    ep.x, ep.P = ep.x0, ep.P0
                redo = [f for f in ep.fused if f.alive and f.row in rows]
                if redo:
                    ep.fused = [f for f in ep.fused if f.alive and f.row not in rows]
                    for r in idx:
                        ep.acc.pop(r, None)
                    ep.pending = redo + ep.pending
            if ep.pending:
                self._fuse(ep)

    def _set_births(self, ep: _Epoch, rows: Iterable[int]) -> None:
        """Put the birth prior into the rows of targets born at ``ep``'s time."""
        if self._last_birth_t >= ep.t - TIME_TOL_S:  # a target may be born here
            for row in rows:
                if abs(self._birth_t[row] - ep.t) <= TIME_TOL_S:
                    ep.x0[row], ep.P0[row] = self._birth[row]

    def _fuse(self, ep: _Epoch) -> None:
        """Add the pending bearings' information and update the rows they touch."""
        x0l: dict[int, list[float]] = {}
        acc = ep.acc
        dirty: list[int] = []
        for f in ep.pending:
            row = f.row
            xr = x0l.get(row)
            if xr is None:
                xr = x0l[row] = ep.x0[row].tolist()
            c = _contribution(xr[0], xr[2], f.p, f.u, f.sigma)
            if c is None:
                self._reject_fused(f, "degenerate")
                continue
            f.c = c
            a = acc.get(row)
            if a is None:
                acc[row] = list(c)
            else:
                for i in range(5):
                    a[i] += c[i]
            if row not in dirty:
                dirty.append(row)
            ep.fused.append(f)
        ep.pending = []
        if not dirty:
            return
        if ep.x is ep.x0:
            ep.x, ep.P = ep.x0.copy(), ep.P0.copy()
        for row in dirty:
            P0r = ep.P0[row].tolist()
            post = _posterior_row(x0l[row], P0r, acc[row])
            if not _sound(post):
                post = self._rebuild_row(ep, row, x0l[row], P0r)
            xn, Pn = post
            if self.iterate:
                xn, Pn = self._iterate_row(ep, row, x0l[row], P0r, xn, Pn)
            if self.roads is not None:
                xn, Pn = road_posterior_crossing(x0l[row], xn, Pn, self.roads)
                xn, Pn = road_constrain(xn, Pn, self.roads)
            ep.x[row] = xn
            ep.P[row] = Pn
            if self.trace is not None:
                self.trace.append(TraceUpdate(ep.t, self._ids[row], np.array(xn), np.array(Pn)))

    def _iterate_row(self, ep: _Epoch, row: int, x0r: list[float], P0r: list[list[float]],
                     xn: list[float], Pn: list[list[float]]) -> tuple[list[float], list[list[float]]]:
        """Iterated EKF update of one row: the MAP estimate by damped Gauss-Newton.

        The EKF update is one Gauss-Newton step on the MAP cost ``J(x) =
        (x - x0)^T P0^-1 (x - x0) + sum_b |nu_b(x)|^2`` (``nu_b`` the whitened
        innovation of :func:`_innovation`, evaluated at ``x``) from the
        prior mean (Bell and Cathey, IEEE TAC 1993).  Re-acquiring a target
        after a long gap (a prior of tens of metres, bearings from a UAV
        almost overhead) is far outside the linear regime, and the plain
        iteration can overshoot and diverge (measured: off the map).  So:
        the iteration starts from the best of the EKF posterior and the
        conditional mean given the ground point of the steepest bearing's ray;
        at each iterate ``x_i`` every bearing's information is taken at
        ``x_i`` with the innovation ``z - h(x_i) - H_i (x0 - x_i)`` (``a_i +
        A_i (x_i - x0)`` in :func:`_contribution`'s terms) and the closed-form
        update redone from the prior; the step is halved until ``J``
        decreases.  Only when the EKF update moved the mean by more than
        :data:`_ITERATE_MIN_M` and by more than :data:`_ITERATE_REL` of the
        horizontal range from the posterior to the nearest of the time
        stamp's sensors: below that the line of sight to the nearest sensor
        turns by at most asin(0.05) over the move, and the pass skipped
        would shift the mean by under a tenth of its std (seeded geometries,
        ``tests/test_estimation.py``), while with the camera's 5 deg noise
        most frame-to-frame updates move the mean by metres.  At most
        :data:`_ITERATE_MAX` steps, stopping below 1 mm.  The
        covariance is the update's at the final point (its Laplace
        approximation).  A deterministic function of the time stamp's set of
        bearings, so order and splitting still do not matter.
        """
        moved = math.hypot(xn[0] - x0r[0], xn[2] - x0r[2])
        if moved <= _ITERATE_MIN_M:
            return xn, Pn
        fs = [f for f in ep.fused if f.row == row and f.alive]
        if not fs:
            return xn, Pn
        rho = min(math.hypot(xn[0] - f.p[0], xn[2] - f.p[1]) for f in fs)
        if moved <= _ITERATE_REL * rho:
            return xn, Pn
        x0a = np.array(x0r)
        P0a = np.array(P0r)
        try:
            Y0 = np.linalg.inv(P0a)
        except np.linalg.LinAlgError:
            return xn, Pn

        def cost(x: _F64) -> float:
            d = x - x0a
            total = float(d @ Y0 @ d)
            for f in fs:
                r2 = _residual2(x[0], x[2], f.p, f.u, f.sigma)
                if r2 is None:
                    return math.inf
                total += r2
            return total

        def gauss_newton(x: _F64) -> tuple[list[float], list[list[float]]] | None:
            dn, de = x[0] - x0r[0], x[2] - x0r[2]
            acc = [0.0] * 5
            for f in fs:
                c = _contribution(x[0], x[2], f.p, f.u, f.sigma)
                if c is None:
                    return None
                acc[0] += c[0]
                acc[1] += c[1]
                acc[2] += c[2]
                acc[3] += c[3] + c[0] * dn + c[1] * de
                acc[4] += c[4] + c[1] * dn + c[2] * de
            post = _posterior_row(x0r, P0r, acc)
            return post if _sound(post) else None

        starts = [np.array(xn)]
        g = _ray_ground(max(fs, key=lambda f: f.el))
        if g is not None:
            K = P0a[:, 0::2] @ np.linalg.inv(P0a[0::2, 0::2])
            starts.append(x0a + K @ (g - x0a[0::2]))
        costs = [cost(x) for x in starts]
        k = int(np.argmin(costs))
        xi, Ji = starts[k], costs[k]
        if not math.isfinite(Ji):
            return xn, Pn
        for _ in range(_ITERATE_MAX):
            post = gauss_newton(xi)
            if post is None:
                break
            step = np.array(post[0]) - xi
            t = 1.0
            while True:
                xt = xi + t * step
                Jt = cost(xt)
                if Jt <= Ji or t < 1.0 / 64.0:
                    break
                t *= 0.5
            if not Jt <= Ji:
                break
            moved = t * math.hypot(step[0], step[2])
            xi, Ji = xt, Jt
            if moved < 1e-3:
                break
        post = gauss_newton(xi)
        if post is None:
            return xn, Pn
        return xi.tolist(), post[1]

    def _rebuild_row(self, ep: _Epoch, row: int, x0r: list[float],
                     P0r: list[list[float]]) -> tuple[list[float], list[list[float]]]:
        """Refuse, in fusion order, each bearing of ``row`` whose addition fails the Cholesky test
        or makes the mean non-finite (:func:`_sound`)."""
        a = [0.0] * 5
        xn, Pn = x0r, P0r
        for f in ep.fused:
            if f.row != row or not f.alive:
                continue
            trial = [a[i] + f.c[i] for i in range(5)]
            post = _posterior_row(x0r, P0r, trial)
            if _sound(post):
                a, (xn, Pn) = trial, post
            else:
                self._reject_fused(f, "non_pd")
        ep.acc[row] = a
        ep.fused = [f for f in ep.fused if f.alive]
        return xn, Pn

    def _reject_fused(self, f: _Fused, reason: str) -> None:
        f.alive = False
        self.rejected[reason] += 1
        if f.committed:  # accepted by an earlier call, removed by this call's re-run
            self.accepted -= 1
            if self.trace is not None:
                self.trace.append(TraceUnfuse(f.b, reason))

    def _trim(self) -> None:
        """Drop epochs no late bearing can reach: keep those within the window plus one anchor."""
        times = self._times
        t_keep = times[-1] - self.window - TIME_TOL_S
        if times[0] >= t_keep or (len(times) > 1 and times[1] >= t_keep):
            return
        k = bisect.bisect_left(times, t_keep) - 1  # the anchor: newest epoch older than the window
        del self._epochs[:k]
        del times[:k]

    # -------------------------------------------------------------- queries

    def predict_to(self, t: float) -> None:
        """Append an empty epoch at ``t`` (no-op unless ``t`` is newer than :attr:`time`).

        Mutates forward only: fused epochs are kept, and the late window
        now ends at ``t``.
        """
        if not (math.isfinite(t) and t > self.time + TIME_TOL_S):
            return
        last = self._epochs[-1]
        x0, P0 = self._predict(last.x, last.P, t - last.t)
        self._epochs.append(_Epoch(t, x0, P0, False))
        self._times.append(t)
        self._trim()

    def estimate_arrays(self, t: float | None = None) -> tuple[list[int], _F64, _F64]:
        """Stacked ``(ids, x (T, 4), P (T, 4, 4))`` predicted to ``t`` (default: newest epoch).

        Does not mutate the history.  ``t`` may lie inside the kept history
        (the posterior of the last epoch at or before ``t``, predicted).
        Only targets born by ``t`` are returned; ``P`` is symmetrised.

        Raises
        ------
        ValueError
            ``t`` older than :attr:`oldest_time`, or not finite.
        """
        if t is None:
            ep = self._epochs[-1]
            t = ep.t
            x, P = ep.x, ep.P
        else:
            t = float(t)
            if not math.isfinite(t):  # inf predicted every estimate to NaN, silently
                raise ValueError(f"t={t} is not a time")
            if not t >= self._times[0] - TIME_TOL_S:
                raise ValueError(f"t={t} is older than the kept history (from {self._times[0]})")
            ep = self._epochs[bisect.bisect_right(self._times, t + TIME_TOL_S) - 1]
            x, P = self._predict(ep.x, ep.P, max(t - ep.t, 0.0))
        idx = [i for i, tb in enumerate(self._birth_t) if tb <= t + TIME_TOL_S]
        return [self._ids[i] for i in idx], x[idx], _sym(P[idx])

    def estimate(self, t: float | None = None) -> dict[int, tuple[_F64, _F64]]:
        """``{target_id: (x (4,), P (4, 4))}`` predicted to ``t`` without mutating the history."""
        ids, x, P = self.estimate_arrays(t)
        return {i: (x[k], P[k]) for k, i in enumerate(ids)}

    def information(self, t: float | None = None) -> dict[int, _F64]:
        """``{target_id: Y (4, 4)}``, the filter's information matrix ``P^-1`` at ``t``.

        The EKF's stand-in for the Fisher information (thesis eq 45 bounds
        it: ``P^-1 <= Y``, with equality for a linear-Gaussian model).
        """
        ids, _, P = self.estimate_arrays(t)
        if not ids:
            return {}
        Y = _sym(np.linalg.inv(P))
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
        Default to the :class:`TraceStart` record's.  The road grid is
        always the :class:`TraceStart` record's (None without one).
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
    est = TrackEstimator(cfg, t0, record=True, roads=start.roads if start is not None else None)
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
    This is the bound along the one given trajectory (the information
    conditioned on it), not Tichavsky's expectation over trajectories; for
    the process noise averaged out, average the bounds of many runs.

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
