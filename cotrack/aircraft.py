"""Fixed-wing UAV kinematics and the pan-tilt gimbal.

Implements J. Oh, master's thesis, 2021, eqs 1-6 (coordinated turn at
constant speed and altitude, first-order roll response, roll limit) with the
erratum of eq 3 corrected (``chi_dot = g / V tan(roll)``), and eqs 19-27
(gimbal servo and pointing command) with eqs 21-25 corrected: the desired
line of sight is normalised and rotated into the body frame, and eqs 24-25
are angles, not rates.

Integration (instead of the Euler step of eq 6)
-----------------------------------------------
Over an interval with the roll command held, eq 4 is linear, so the roll is
integrated exactly: ``roll(t) = u + (roll0 - u) exp(-k t)``.  The course
increment of each sub-step (eq 3) is the integral of ``g / V tan(roll(t))``
by 3-point Gauss-Legendre quadrature on that exact roll, and the position
(eqs 1-2) advances along the chord of the turn: length
``V h sinc(dchi / 2)``, direction the start course plus the *mean* course
offset over the sub-step (from the same quadrature).  For a constant roll
this is the exact circular arc, so steady turns have exactly the radius
``V^2 / (g tan(roll))`` whatever the step; during a roll transient the
error is third order in the sub-step.  :func:`step_aircraft` and
:func:`predict_positions` share this one integrator.

Conventions: course ``chi`` 0 north, pi/2 east, wrapped to (-pi, pi]; roll
positive right wing down (a positive roll turns right, ``chi`` increasing);
altitude positive up; yaw equals course and pitch is 0 (no wind).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.camera import body_from_ned_matrix
from cotrack.config import GimbalConfig
from cotrack.geometry import wrap_angle

__all__ = [
    "G",
    "AircraftState",
    "step_aircraft",
    "turn_radius",
    "HorizonPrediction",
    "predict_positions",
    "GimbalState",
    "step_gimbal",
    "gimbal_command",
]

#: Standard gravity [m/s^2].
G = 9.80665

#: Longest internal sub-step of :func:`step_aircraft` [s].
MAX_SUBSTEP_S = 0.1

#: Default integration sub-step of :func:`predict_positions` [s].
PREDICT_DT_S = 0.5

# 3-point Gauss-Legendre nodes and weights on [0, 1] (exact for degree 5).
_GL_X = 0.5 * (1.0 + np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)]))
_GL_W = np.array([5.0, 8.0, 5.0]) / 18.0


def _f(a: ArrayLike) -> NDArray[np.float64]:
    return np.array(a, dtype=float)


@dataclass
class AircraftState:
    """Kinematic state of the UAVs (thesis eqs 1-4), arrays over UAVs.

    Attributes
    ----------
    n, e : ndarray
        North and east position [m].
    chi : ndarray
        Course [rad], 0 north, pi/2 east, in (-pi, pi].
    roll : ndarray
        Roll [rad], positive right wing down.
    alt : ndarray
        Altitude [m], positive up (``down = -alt``).
    """

    n: NDArray[np.float64]
    e: NDArray[np.float64]
    chi: NDArray[np.float64]
    roll: NDArray[np.float64]
    alt: NDArray[np.float64]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, _f(getattr(self, f.name)))

    @property
    def p_ned(self) -> NDArray[np.float64]:
        """Positions ``[n, e, -alt]``, shape ``(U, 3)``."""
        n, e, alt = self.n, self.e, self.alt
        if not (n.shape == e.shape == alt.shape):
            n, e, alt = np.broadcast_arrays(n, e, alt)
        return np.stack([n, e, -alt], axis=-1)

    def copy(self) -> "AircraftState":
        """Deep copy (the arrays are copied)."""
        return AircraftState(*(getattr(self, f.name).copy() for f in dataclasses.fields(self)))


def turn_radius(speed: ArrayLike, roll: ArrayLike) -> NDArray[np.float64]:
    """Radius of the coordinated turn, ``V^2 / (g tan(roll))`` (eq 3 corrected).

    Signed like the roll (negative for a left turn); infinite at zero roll.
    """
    t = np.tan(_f(roll))
    with np.errstate(divide="ignore"):
        return np.where(t == 0.0, np.inf, _f(speed) ** 2 / (G * np.where(t == 0.0, 1.0, t)))


#: Quadrature weights of the mean course offset over a sub-step (see _propagate).
_GL_W_MEAN = _GL_W * (1.0 - _GL_X)


@functools.lru_cache(maxsize=64)
def _decay(duration: float, n_sub: int, roll_gain: float,
           ) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Sub-step ``h`` and the roll response's ``exp(-k t)`` at the quadrature nodes and sub-step ends.

    They depend only on the step and the gain, and the simulator and the
    planner integrate with a handful of (duration, sub-steps) pairs, so they
    are computed once (the same expressions, so the same numbers).
    """
    h = duration / n_sub
    t0 = h * np.arange(n_sub)                        # sub-step start times
    s = t0[:, None] + h * _GL_X[None, :]             # (n_sub, 3) quadrature times
    nodes = np.exp(-roll_gain * s)
    end = np.exp(-roll_gain * (t0 + h))
    nodes.setflags(write=False)
    end.setflags(write=False)
    return h, nodes, end


def _propagate(n: NDArray[np.float64], e: NDArray[np.float64], chi: NDArray[np.float64],
               roll: NDArray[np.float64], u: NDArray[np.float64], duration: float, n_sub: int,
               speed: float, roll_gain: float, roll_limit: float,
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Integrate eqs 1-4 over ``duration`` with the command ``u`` held.

    All state arguments broadcast together (shape ``(...)``); ``u`` and
    ``roll`` must already lie within the limit.  Returns the state at the
    end of each of the ``n_sub`` equal sub-steps, shape ``(..., n_sub)``;
    the course is not wrapped.
    """
    n, e, chi, roll, u = (np.asarray(a) for a in (n, e, chi, roll, u))
    if not (n.shape == e.shape == chi.shape == roll.shape == u.shape):  # usually they agree already
        n, e, chi, roll, u = np.broadcast_arrays(n, e, chi, roll, u)
    h, decay_nodes, decay_end = _decay(float(duration), int(n_sub), float(roll_gain))
    du = (roll - u)[..., None, None]
    r_nodes = u[..., None, None] + du * decay_nodes
    rate = (G / speed) * np.tan(r_nodes)             # eq 3 corrected at the nodes
    dchi = h * (rate @ _GL_W)                        # course increment per sub-step
    # Mean course offset over the sub-step, (1/h) int_0^h (h - s) chi_dot(s) ds:
    # the chord direction of a turn whose rate varies (dchi / 2 if constant).
    moff = h * (rate @ _GL_W_MEAN)
    chi_start = chi[..., None] + np.cumsum(dchi, axis=-1) - dchi
    chord = speed * h * np.sinc(dchi / (2.0 * np.pi))  # np.sinc(x) = sin(pi x) / (pi x)
    heading = chi_start + moff
    n_s = n[..., None] + np.cumsum(chord * np.cos(heading), axis=-1)
    e_s = e[..., None] + np.cumsum(chord * np.sin(heading), axis=-1)
    roll_s = u[..., None] + (roll - u)[..., None] * decay_end
    # A convex combination of in-limit values; the clip only removes rounding.
    roll_s = np.clip(roll_s, -roll_limit, roll_limit)
    return n_s, e_s, chi_start + dchi, roll_s


def step_aircraft(state: AircraftState, roll_cmd: ArrayLike, dt: float, *,
                  speed: float, roll_gain: float, roll_limit: float) -> AircraftState:
    """Advance the UAVs by ``dt`` with the roll command held (eqs 1-5).

    Parameters
    ----------
    state : AircraftState
    roll_cmd : array_like, shape (U,)
        Desired roll ``u_1`` [rad]; clamped to ``+-roll_limit`` (eq 5).
    dt : float
        Time step [s]; split internally into sub-steps of at most
        ``MAX_SUBSTEP_S``.
    speed : float
        Constant ground speed ``V_g`` [m/s].
    roll_gain : float
        ``k_roll`` of eq 4 [1/s] (time constant ``1 / k_roll``).
    roll_limit : float
        ``phi_max`` of eq 5 [rad]; the roll never exceeds it.

    Returns
    -------
    AircraftState
        New state (the input is not modified); altitude unchanged.
    """
    if dt <= 0.0:
        return state.copy()
    n_sub = max(1, math.ceil(dt / MAX_SUBSTEP_S - 1e-9))
    cmd = _f(roll_cmd)
    if n_sub == 1 and _few(state, cmd):
        return _step_aircraft_few(state, cmd, float(dt), float(speed), float(roll_gain), float(roll_limit))
    u = np.clip(cmd, -roll_limit, roll_limit)
    roll0 = np.clip(state.roll, -roll_limit, roll_limit)
    n_s, e_s, chi_s, roll_s = _propagate(state.n, state.e, state.chi, roll0, u, dt, n_sub,
                                         speed, roll_gain, roll_limit)
    shape = np.broadcast_shapes(state.n.shape, state.e.shape, state.chi.shape, roll0.shape, u.shape)
    return AircraftState(n=n_s[..., -1], e=e_s[..., -1], chi=wrap_angle(chi_s[..., -1]),
                         roll=roll_s[..., -1], alt=np.broadcast_to(state.alt, shape).copy())


class HorizonPrediction(NamedTuple):
    """Output of :func:`predict_positions` (unpacks as a 4-tuple).

    Attributes
    ----------
    positions : ndarray, shape (..., m, 2)
        ``[n, e]`` at the end of each control period.
    courses : ndarray, shape (..., m)
        Course at the end of each period, wrapped to (-pi, pi].
    rolls : ndarray, shape (..., m)
        Roll at the end of each period.
    sub_positions : ndarray, shape (..., m, S, 2), or None
        ``[n, e]`` at times ``(j + 1) / S`` of each period, ``j = 0..S-1``
        (the last equals ``positions``), so ``reshape(..., m * S, 2)`` is a
        uniform time grid over the horizon; None when ``substeps == 0``.
    """

    positions: NDArray[np.float64]
    courses: NDArray[np.float64]
    rolls: NDArray[np.float64]
    sub_positions: NDArray[np.float64] | None


def predict_positions(n: ArrayLike, e: ArrayLike, chi: ArrayLike, roll: ArrayLike,
                      roll_cmds: ArrayLike, period: float, dt: float | None = None, *,
                      speed: float, roll_gain: float, roll_limit: float,
                      substeps: int = 0) -> HorizonPrediction:
    """Predict a UAV's path for many candidate roll sequences (planner horizon).

    The dynamics and integrator of :func:`step_aircraft` (eqs 1-5), each
    command held for one control period, vectorised over the candidates; the
    only Python loop is over the ``m`` periods.

    Parameters
    ----------
    n, e, chi, roll : array_like
        Initial state; broadcasts with ``roll_cmds[..., 0]`` (one UAV, or one
        per leading index).
    roll_cmds : array_like, shape (..., m)
        Candidate roll commands per period [rad], e.g. ``(C, m)``; clamped
        to ``+-roll_limit``.
    period : float
        Control period [s] (thesis: 2 s).
    dt : float, optional
        Integration sub-step [s] (default ``PREDICT_DT_S``); rounded so a
        period holds a whole number of sub-steps, a multiple of ``substeps``.
    speed, roll_gain, roll_limit : float
        As in :func:`step_aircraft`.
    substeps : int
        ``S`` sample points per period for keep-in checks (0: none).

    Returns
    -------
    HorizonPrediction
        ``(positions (..., m, 2), courses (..., m), rolls (..., m),
        sub_positions (..., m, S, 2) or None)``.
    """
    cmds = np.clip(_f(roll_cmds), -roll_limit, roll_limit)
    if cmds.ndim == 0:
        raise ValueError("roll_cmds must have a last axis of periods, shape (..., m)")
    m = cmds.shape[-1]
    step = PREDICT_DT_S if dt is None else float(dt)
    n_int = max(1, math.ceil(period / step - 1e-9))
    if substeps > 0:
        n_int = substeps * math.ceil(n_int / substeps)
    lead = np.broadcast_shapes(np.shape(n), np.shape(e), np.shape(chi), np.shape(roll), cmds.shape[:-1])
    cn, ce, cchi = (np.broadcast_to(_f(a), lead) for a in (n, e, chi))
    croll = np.broadcast_to(np.clip(_f(roll), -roll_limit, roll_limit), lead)
    pos = np.empty(lead + (m, 2))
    courses = np.empty(lead + (m,))
    rolls = np.empty(lead + (m,))
    sub = np.empty(lead + (m, substeps, 2)) if substeps > 0 else None
    every = n_int // substeps if substeps > 0 else 0
    for p in range(m):
        n_s, e_s, chi_s, roll_s = _propagate(cn, ce, cchi, croll, np.broadcast_to(cmds[..., p], lead),
                                             period, n_int, speed, roll_gain, roll_limit)
        cn, ce, cchi, croll = n_s[..., -1], e_s[..., -1], chi_s[..., -1], roll_s[..., -1]
        pos[..., p, 0], pos[..., p, 1] = cn, ce
        courses[..., p] = wrap_angle(cchi)
        rolls[..., p] = croll
        if sub is not None:
            sub[..., p, :, 0] = n_s[..., every - 1::every]
            sub[..., p, :, 1] = e_s[..., every - 1::every]
    return HorizonPrediction(pos, courses, rolls, sub)


# ------------------------------------------------------------------ gimbal


@dataclass
class GimbalState:
    """Pan-tilt gimbal angles (thesis eqs 19-20), arrays over UAVs.

    Attributes
    ----------
    az : ndarray
        Azimuth from the nose, positive right [rad].
    el : ndarray
        Elevation, positive toward the body's down axis [rad] (pi/2 looks
        straight down).
    """

    az: NDArray[np.float64]
    el: NDArray[np.float64]

    def __post_init__(self) -> None:
        self.az = _f(self.az)
        self.el = _f(self.el)

    def copy(self) -> "GimbalState":
        return GimbalState(self.az.copy(), self.el.copy())


def _full_circle(cfg: GimbalConfig) -> bool:
    """True when the azimuth can turn all the way round (no wrap-around stop)."""
    return cfg.az_limit_rad >= math.pi - 1e-12


def _clamp_command(az: NDArray[np.float64], el: NDArray[np.float64],
                   cfg: GimbalConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    lo, hi = cfg.el_limits_rad
    if _full_circle(cfg):
        az = wrap_angle(az)
    else:
        az = np.clip(az, -cfg.az_limit_rad, cfg.az_limit_rad)
    return az, np.clip(el, lo, hi)


def _servo(err: NDArray[np.float64], dt: float, gain: float, rate: float) -> NDArray[np.float64]:
    """Exact displacement over ``dt`` of ``x_dot = sat(k (cmd - x), rate)`` (eqs 26-27).

    ``err`` is ``cmd - x`` at the start.  While ``|k err| > rate`` the axis
    slews at the rate limit; once inside, the error decays exponentially.
    """
    a = np.abs(err)
    band = rate / gain                      # error at which the servo leaves saturation
    t_sat = np.maximum(a - band, 0.0) / rate  # time spent slewing
    slew = np.minimum(t_sat, dt) * rate
    rest = np.maximum(dt - t_sat, 0.0)
    left = a - slew                         # error when the exponential phase starts
    return np.sign(err) * (slew + left * (1.0 - np.exp(-gain * rest)))


def step_gimbal(state: GimbalState, az_cmd: ArrayLike, el_cmd: ArrayLike, dt: float,
                cfg: GimbalConfig) -> GimbalState:
    """Advance the gimbal by ``dt`` toward held angle commands (eqs 19-20, 26-27).

    First-order servo ``u = k (cmd - angle)`` with ``k = cfg.gain``, each
    axis rate-limited to ``cfg.rate_limit_rps``, integrated exactly over the
    step.  Commands are clamped to the angle limits (``|az| <= az_limit``,
    ``el`` in ``cfg.el_limits_rad``).  With a 180 deg azimuth limit the
    azimuth error is wrapped, so the gimbal turns the short way round and the
    azimuth stays in (-pi, pi]; with a smaller limit it moves inside the
    limits (the long way if it must).

    Returns
    -------
    GimbalState
        New angles (the input is not modified).
    """
    az_cmd, el_cmd = _f(az_cmd), _f(el_cmd)
    if dt > 0.0 and _few(state, az_cmd, el_cmd):
        return _step_gimbal_few(state, az_cmd, el_cmd, float(dt), cfg)
    az_c, el_c = _clamp_command(az_cmd, el_cmd, cfg)
    if dt <= 0.0:
        return state.copy()
    k, rate = cfg.gain, cfg.rate_limit_rps
    lo, hi = cfg.el_limits_rad
    if _full_circle(cfg):
        az = wrap_angle(state.az + _servo(wrap_angle(az_c - state.az), dt, k, rate))
    else:
        az0 = np.clip(state.az, -cfg.az_limit_rad, cfg.az_limit_rad)
        az = np.clip(az0 + _servo(az_c - az0, dt, k, rate), -cfg.az_limit_rad, cfg.az_limit_rad)
    el0 = np.clip(state.el, lo, hi)
    el = np.clip(el0 + _servo(el_c - el0, dt, k, rate), lo, hi)
    return GimbalState(az, el)


def gimbal_command(p_uav_ned: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
                   p_target_ned: ArrayLike, cfg: GimbalConfig,
                   ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Gimbal angles that put the optical axis on a point (eqs 21-25 corrected).

    The desired line of sight ``p_target - p_uav`` (eq 21) is normalised and
    rotated into the body frame with eq 12 (corrected); then
    ``az_c = atan2(l_y, l_x)`` and ``el_c = asin(l_z)`` (elevation positive
    toward the body's down axis), the inverse of the optical-axis direction
    of :func:`cotrack.camera.R_gimbal_from_body`.  The angles are clamped to
    the gimbal limits.

    Parameters
    ----------
    p_uav_ned, p_target_ned : array_like, shape (..., 3)
    roll, pitch, yaw : array_like, shape (...)
        UAV attitude [rad] (yaw = course, pitch = 0 in this project).
    cfg : GimbalConfig

    Returns
    -------
    az_c, el_c : ndarray, shape (...)
        Commanded angles [rad].  A target at the UAV's own position (no
        direction) commands straight down.
    """
    p_t, p_u = _f(p_target_ned), _f(p_uav_ned)
    if p_t.shape == p_u.shape and p_t.ndim == 2 and p_t.shape[0] <= _FEW_UAVS and p_t.shape[1] == 3:
        angles = [_f(a) for a in (roll, pitch, yaw)]
        if all(a.shape in ((), p_t.shape[:1]) for a in angles):
            return _gimbal_command_few(p_u, p_t, *angles, cfg)
    l = p_t - p_u
    norm = np.linalg.norm(l, axis=-1, keepdims=True)
    down = np.array([0.0, 0.0, 1.0])
    l = np.where(norm > 0.0, l / np.where(norm > 0.0, norm, 1.0), down)
    l_b = np.einsum("...ij,...j->...i", body_from_ned_matrix(roll, pitch, yaw), l)
    az = np.arctan2(l_b[..., 1], l_b[..., 0])
    el = np.arcsin(np.clip(l_b[..., 2], -1.0, 1.0))
    return _clamp_command(az, el, cfg)


# ------------------------------------------- the simulator's few UAVs, in floats
#
# The simulator steps a handful of UAVs every 0.1 s, where numpy's per-call
# overhead (~35 calls per step_aircraft, ~25 per step_gimbal) costs far more
# than the arithmetic.  These paths carry out the same IEEE operations in the
# same order on Python floats and leave to numpy only what Python's math
# module does not compute identically (tan, exp, arctan2, arcsin) and the
# reductions whose summation order numpy chooses (the quadrature matmuls):
# the results are the array code's (tested to 1e-12, and bit for bit in the
# mission comparisons of docs/architecture.md, Performance).

#: Up to this many UAVs the per-step functions take the float paths.
_FEW_UAVS = 8


def _few(state: "AircraftState | GimbalState", *cmds: NDArray[np.float64]) -> bool:
    """True for a state of 1-D arrays of one length ``<= _FEW_UAVS`` and commands of that shape or scalar."""
    arrays = [getattr(state, f.name) for f in dataclasses.fields(state)]
    shape = arrays[0].shape
    if len(shape) != 1 or shape[0] > _FEW_UAVS or any(a.shape != shape for a in arrays):
        return False
    return all(c.shape == shape or c.shape == () for c in cmds)


def _np_max(x: float, y: float) -> float:
    """``numpy.maximum`` (and the lower bound of ``numpy.clip``): a NaN ``x`` propagates."""
    return x if (x != x or x > y) else y


def _np_min(x: float, y: float) -> float:
    """``numpy.minimum`` (and the upper bound of ``numpy.clip``): a NaN ``x`` propagates."""
    return x if (x != x or x < y) else y


def _clip_f(x: float, lo: float, hi: float) -> float:
    return _np_min(_np_max(x, lo), hi)


def _wrap_f(a: float) -> float:
    """:func:`cotrack.geometry.wrap_angle` of a float (Python's ``%`` is numpy's ``mod``)."""
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if w == -math.pi else w


def _values(a: NDArray[np.float64], n: int) -> list[float]:
    return a.tolist() if a.shape else [float(a)] * n


def _step_aircraft_few(state: AircraftState, cmd: NDArray[np.float64], dt: float, speed: float,
                       roll_gain: float, roll_limit: float) -> AircraftState:
    """:func:`step_aircraft` for one sub-step: :func:`_propagate` with ``n_sub = 1``, in floats."""
    n = len(state.n)
    lim = roll_limit
    u = [_clip_f(c, -lim, lim) for c in _values(cmd, n)]
    r0 = [_clip_f(r, -lim, lim) for r in state.roll.tolist()]
    h, decay_nodes, decay_end = _decay(dt, 1, roll_gain)
    d0, d1, d2 = decay_nodes[0].tolist()
    de = float(decay_end[0])
    nodes = [(ui + (ri - ui) * d0, ui + (ri - ui) * d1, ui + (ri - ui) * d2) for ui, ri in zip(u, r0)]
    rate = (G / speed) * np.tan(np.array(nodes).reshape(n, 1, 3))  # eq 3 corrected at the nodes
    dchi = (h * (rate @ _GL_W))[:, 0].tolist()
    moff = (h * (rate @ _GL_W_MEAN))[:, 0].tolist()
    chi_start = [(c + dc) - dc for c, dc in zip(state.chi.tolist(), dchi)]  # chi + cumsum(dchi) - dchi
    # numpy.sinc(x) = sin(pi x') / (pi x') with x' = x, or 1e-20 where x == 0.
    y = [math.pi * (x if x != 0 else 1.0e-20) for x in (dc / (2.0 * math.pi) for dc in dchi)]
    heading = [cs + mo for cs, mo in zip(chi_start, moff)]
    sines = np.sin(np.array(y + heading)).tolist()
    cos_h = np.cos(np.array(heading)).tolist()
    sinc = [s / yi for s, yi in zip(sines[:n], y)]
    sin_h = sines[n:]
    out_n, out_e, out_chi, out_roll = [], [], [], []
    for i, (n0, e0) in enumerate(zip(state.n.tolist(), state.e.tolist())):
        chord = speed * h * sinc[i]
        out_n.append(n0 + chord * cos_h[i])
        out_e.append(e0 + chord * sin_h[i])
        out_chi.append(_wrap_f(chi_start[i] + dchi[i]))
        out_roll.append(_clip_f(u[i] + (r0[i] - u[i]) * de, -lim, lim))
    return AircraftState(n=out_n, e=out_e, chi=out_chi, roll=out_roll, alt=state.alt.copy())


def _servo_parts(err: float, dt: float, gain: float, rate: float) -> tuple[float, float, float, float]:
    """:func:`_servo` up to the exponential: ``(sign, slew, left, rest)``."""
    a = abs(err)
    t_sat = _np_max(a - rate / gain, 0.0) / rate
    slew = _np_min(t_sat, dt) * rate
    rest = _np_max(dt - t_sat, 0.0)
    sign = 1.0 if err > 0.0 else (-1.0 if err < 0.0 else (0.0 if err == 0.0 else err))  # numpy.sign
    return sign, slew, a - slew, rest


def _step_gimbal_few(state: GimbalState, az_cmd: NDArray[np.float64], el_cmd: NDArray[np.float64],
                     dt: float, cfg: GimbalConfig) -> GimbalState:
    """:func:`step_gimbal` in floats (one batched ``exp`` for both axes of every gimbal)."""
    n = len(state.az)
    k, rate = cfg.gain, cfg.rate_limit_rps
    lo, hi = cfg.el_limits_rad
    full = _full_circle(cfg)
    lim = cfg.az_limit_rad
    az0, el0 = state.az.tolist(), state.el.tolist()
    az_c = [_wrap_f(a) if full else _clip_f(a, -lim, lim) for a in _values(az_cmd, n)]
    el_c = [_clip_f(e, lo, hi) for e in _values(el_cmd, n)]
    if not full:
        az0 = [_clip_f(a, -lim, lim) for a in az0]
    el0 = [_clip_f(e, lo, hi) for e in el0]
    parts = ([_servo_parts(_wrap_f(c - a) if full else c - a, dt, k, rate) for c, a in zip(az_c, az0)]
             + [_servo_parts(c - e, dt, k, rate) for c, e in zip(el_c, el0)])
    decay = np.exp(-k * np.array([p[3] for p in parts])).tolist()
    moves = [sign * (slew + left * (1.0 - d)) for (sign, slew, left, _), d in zip(parts, decay)]
    if full:
        az = [_wrap_f(a + m) for a, m in zip(az0, moves[:n])]
    else:
        az = [_clip_f(a + m, -lim, lim) for a, m in zip(az0, moves[:n])]
    el = [_clip_f(e + m, lo, hi) for e, m in zip(el0, moves[n:])]
    return GimbalState(az, el)


def _gimbal_command_few(p_uav: NDArray[np.float64], p_target: NDArray[np.float64], roll: NDArray[np.float64],
                        pitch: NDArray[np.float64], yaw: NDArray[np.float64], cfg: GimbalConfig,
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`gimbal_command` for a few ``(U, 3)`` positions: the line of sight in floats.

    The rotation into the body frame stays one ``einsum`` on the same arrays
    (numpy's summation order), and ``arctan2`` / ``arcsin`` numpy's.
    """
    rows = []
    for (un, ue, ud), (tn, te, td) in zip(p_uav.tolist(), p_target.tolist()):
        ln, le, ld = tn - un, te - ue, td - ud
        norm = math.sqrt(ln * ln + le * le + ld * ld)  # numpy.linalg.norm's sum, left to right
        rows.append((ln / norm, le / norm, ld / norm) if norm > 0.0 else (0.0, 0.0, 1.0))  # none: look down
    l_b = np.einsum("...ij,...j->...i", body_from_ned_matrix(roll, pitch, yaw), np.array(rows))
    az = np.arctan2(l_b[..., 1], l_b[..., 0]).tolist()
    el = np.arcsin(np.clip(l_b[..., 2], -1.0, 1.0)).tolist()
    lo, hi = cfg.el_limits_rad
    lim = cfg.az_limit_rad
    full = _full_circle(cfg)
    return (np.array([_wrap_f(a) if full else _clip_f(a, -lim, lim) for a in az]),
            np.array([_clip_f(e, lo, hi) for e in el]))
