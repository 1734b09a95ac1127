"""The other UAVs as this UAV knows them: their latest received plans (thesis, section 4.3).

Planning is distributed (thesis, section 4.3): each UAV optimises its own
inputs and takes the other UAVs' paths and gimbal pointing from the plans
they broadcast, which reach it over the lossy radio (or not).
:class:`PeerTable` keeps the newest valid plan of each peer, refuses
malformed or out-of-order ones (counted by reason), forgets peers it has
not heard for a time-out and turns the held plans into forecasts over this
UAV's horizon (:meth:`PeerTable.forecast`).

What a UAV assumes when a peer's plan is missing or old (an open point of
the thesis):

* a peer whose plan has not arrived within ``timeout_s`` of receipt
  (``PlannerConfig.plan_timeout_periods`` control periods) is left out of
  J1, beta and the allocation until a plan arrives again: its position is
  no longer known well enough to count on its measurements or relaying;
* within the time-out the peer's plan is propagated from its start state
  through its planned rolls with the same aircraft model
  (:func:`cotrack.aircraft.predict_positions`); past the plan's end the
  peer holds its last planned roll (a steady turn) and its last gimbal
  target.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cotrack.aircraft import predict_positions

__all__ = ["PeerPlan", "PeerForecast", "PeerTable", "FORECAST_DT_S", "FUTURE_TOLERANCE_S"]

#: Integration step of a peer's propagation [s]; forecast times are interpolated on this grid.
FORECAST_DT_S = 0.1

#: A plan may start this far after the receiver's clock (clock offsets, rounding) [s].
FUTURE_TOLERANCE_S = 0.5


@dataclass(frozen=True)
class PeerPlan:
    """A plan as a peer broadcasts it.

    Attributes
    ----------
    uav_id : int
    t_start : float
        Time of the state below and start of the first planned period [s].
    period_s : float
        Length of each planned period [s].
    n, e, chi, roll, alt : float
        The peer's state at ``t_start`` (north, east [m], course, roll
        [rad], altitude [m]).
    roll_cmds : ndarray, shape (m,)
        Planned roll command of each period [rad].
    gimbal_targets : ndarray of int, shape (m,)
        Target id the gimbal points at in each period, -1 for none (or a
        cluster centre).
    cluster : int
        Cluster the peer is allocated to (-1: none).
    w2 : float
        Its J2 weight.
    """

    uav_id: int
    t_start: float
    period_s: float
    n: float
    e: float
    chi: float
    roll: float
    alt: float
    roll_cmds: NDArray[np.float64]
    gimbal_targets: NDArray[np.int64]
    cluster: int = -1
    w2: float = 0.0


@dataclass(frozen=True)
class PeerForecast:
    """A peer's predicted path over this UAV's horizon.

    Attributes
    ----------
    uav_id : int
    alt : float
        Altitude [m].
    positions : ndarray, shape (m, 3)
        NED position at the end of each of the next ``m`` periods.
    sample_positions : ndarray, shape (m, S, 3)
        NED positions at ``S`` sample times of each period, at fractions
        ``(j + 0.5) / S`` (midpoints of ``S`` equal sub-intervals), the points
        at which the planner evaluates the measurement stream.
    gimbal_targets : ndarray of int, shape (m,)
        Planned gimbal target id of each period (at its middle), -1 for none.
    sample_gimbal_targets : ndarray of int, shape (m, S)
        The gimbal target at each sample time.
    cluster : int
    w2 : float
    position_now : ndarray, shape (3,)
        NED position at the forecast's ``now`` (the plan propagated to it),
        e.g. for the allocation; always set by :meth:`PeerTable.forecast`.
    """

    uav_id: int
    alt: float
    positions: NDArray[np.float64]
    sample_positions: NDArray[np.float64]
    gimbal_targets: NDArray[np.int64]
    sample_gimbal_targets: NDArray[np.int64]
    cluster: int
    w2: float
    position_now: NDArray[np.float64] | None = None


def _plan_problem(plan: PeerPlan, roll_limit: float) -> str | None:
    """Reason why a plan is malformed, or None."""
    try:
        rc = np.asarray(plan.roll_cmds, dtype=float)
        gt = np.asarray(plan.gimbal_targets)
    except (TypeError, ValueError):
        return "malformed"
    if rc.ndim != 1 or gt.ndim != 1 or rc.size == 0 or rc.size != gt.size:
        return "malformed"
    if gt.dtype.kind not in "iu" and not (gt.dtype.kind == "f" and np.all(np.isfinite(gt))
                                          and np.all(gt == np.round(gt))):
        return "malformed"
    scalars = (plan.t_start, plan.period_s, plan.n, plan.e, plan.chi, plan.roll, plan.alt, plan.w2)
    try:
        vals = np.array(scalars, dtype=float)
        int(plan.cluster)
    except (TypeError, ValueError, OverflowError):
        return "malformed"
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(rc))):
        return "non_finite"
    if plan.period_s <= 0.0:
        return "malformed"
    # Plans cross the air as float32: a full-bank roll comes back up to ~2e-8 rad
    # beyond the limit. 1e-6 rad (0.2 arc-seconds) accepts that and nothing more.
    tol = 1e-6
    if abs(plan.roll) > roll_limit + tol or np.any(np.abs(rc) > roll_limit + tol):
        return "roll_limit"
    return None


class PeerTable:
    """The newest valid plan of each peer (thesis, section 4.3: distributed planning).

    Parameters
    ----------
    own_id : int
        This UAV's id; its own plans (echoed by a relay) are refused.
    known_ids : iterable of int
        Ids of the team; plans from any other id are refused.
    timeout_s : float
        A peer not heard for longer than this is inactive until a plan
        arrives again (``PlannerConfig.plan_timeout_periods * period_s``).
    roll_limit : float, optional
        ``phi_max`` [rad] (``UavConfig.roll_limit_rad``, default the
        config's default 30 deg); a plan with a roll beyond it is refused.
    future_tolerance_s : float, optional
        A plan that starts more than this after ``now`` is refused.

    Attributes
    ----------
    rejected : collections.Counter
        Refused plans by reason: ``unknown_uav``, ``own_id``,
        ``malformed``, ``non_finite``, ``roll_limit``, ``future``, ``stale``
        (not newer than the plan held), ``expired`` (older than the time-out
        on arrival).
    accepted : int
        Plans taken.
    """

    def __init__(self, own_id: int, known_ids: Iterable[int], timeout_s: float, *,
                 roll_limit: float = math.radians(30.0),
                 future_tolerance_s: float = FUTURE_TOLERANCE_S) -> None:
        self.own_id = int(own_id)
        self.known_ids = frozenset(int(i) for i in known_ids)
        self.timeout_s = float(timeout_s)
        self.roll_limit = float(roll_limit)
        self.future_tolerance_s = float(future_tolerance_s)
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self._plans: dict[int, PeerPlan] = {}
        self._heard: dict[int, float] = {}

    def _reject(self, reason: str) -> bool:
        self.rejected[reason] += 1
        return False

    def update(self, plan: PeerPlan, now: float) -> bool:
        """Take a received plan if it is valid and newer than the one held.

        Parameters
        ----------
        plan : PeerPlan
        now : float
            Receiver's clock [s].

        Returns
        -------
        bool
            True if the plan was taken; otherwise the reason is counted in
            :attr:`rejected`.
        """
        try:
            uid = int(plan.uav_id)
        except (TypeError, ValueError):
            return self._reject("malformed")
        if uid == self.own_id:
            return self._reject("own_id")
        if uid not in self.known_ids:
            return self._reject("unknown_uav")
        problem = _plan_problem(plan, self.roll_limit)
        if problem is not None:
            return self._reject(problem)
        t0 = float(plan.t_start)
        if t0 > now + self.future_tolerance_s:
            return self._reject("future")
        held = self._plans.get(uid)
        if held is not None and t0 <= held.t_start:
            return self._reject("stale")
        if t0 < now - self.timeout_s:
            return self._reject("expired")
        self._plans[uid] = PeerPlan(
            uav_id=uid, t_start=t0, period_s=float(plan.period_s), n=float(plan.n), e=float(plan.e),
            chi=float(plan.chi), roll=float(plan.roll), alt=float(plan.alt),
            roll_cmds=np.array(plan.roll_cmds, dtype=float),
            gimbal_targets=np.asarray(plan.gimbal_targets).astype(np.int64),
            cluster=int(plan.cluster), w2=float(plan.w2))
        self._heard[uid] = float(now)
        self.accepted += 1
        return True

    def plan_of(self, uav_id: int) -> PeerPlan | None:
        """The plan held for a peer (active or not)."""
        return self._plans.get(int(uav_id))

    def active(self, now: float) -> list[int]:
        """Ids of the peers heard within ``timeout_s`` of ``now``, sorted."""
        return sorted(u for u, t in self._heard.items() if now - t <= self.timeout_s)

    def forecast(self, now: float, horizon: int, period: float, speed: float, roll_gain: float,
                 roll_limit: float, *, samples: int = 2) -> list[PeerForecast]:
        """Predicted paths of the active peers over the next ``horizon`` periods from ``now``.

        Each peer's plan is propagated from its state at ``t_start`` through
        its planned rolls (one per ``period_s``) with
        :func:`cotrack.aircraft.predict_positions` on a ``FORECAST_DT_S``
        grid; past the plan's last period the last roll command is held.
        Positions at the forecast times are interpolated linearly on that
        grid (chord error below 1 cm at 15 m/s and a 40 m turn radius).

        Parameters
        ----------
        now : float
        horizon : int
            ``m``, this UAV's planning horizon.
        period : float
            This UAV's control period [s].
        speed, roll_gain, roll_limit : float
            Aircraft model parameters (``UavConfig``).
        samples : int
            ``S`` sample times per period for :attr:`PeerForecast.sample_positions`.

        Returns
        -------
        list of PeerForecast
            In increasing id order.
        """
        out: list[PeerForecast] = []
        m, s_n = int(horizon), max(1, int(samples))
        frac = np.concatenate([(np.arange(s_n) + 0.5) / s_n, [1.0]])       # sample fractions, then the end
        rel = (np.arange(m)[:, None] + frac[None, :]) * period               # (m, S+1) times after now
        rel_all = np.append(rel.ravel(), 0.0)                                # ... and now itself
        active = [self._plans[u] for u in self.active(now)]
        # one vectorised propagation per plan period length (normally a single group)
        for period_s in sorted({p.period_s for p in active}):
            group = [p for p in active if p.period_s == period_s]
            elapsed = np.array([max(0.0, now - p.t_start) for p in group])
            times = elapsed[:, None] + rel_all[None]                          # (P, m (S+1) + 1) after t_start
            # whole plan periods on a fine grid whose step divides period_s, so
            # command switches fall on grid points
            per_step = max(1, math.ceil(period_s / FORECAST_DT_S - 1e-9))
            h = period_s / per_step
            n_per = max(1, math.ceil(times.max() / period_s - 1e-9))
            cmds = np.stack([p.roll_cmds[np.minimum(np.arange(n_per), p.roll_cmds.size - 1)] for p in group])
            n0, e0, chi0, roll0 = (np.array([getattr(p, f) for p in group]) for f in ("n", "e", "chi", "roll"))
            pred = predict_positions(n0, e0, chi0, roll0, cmds, period_s, h, speed=speed,
                                     roll_gain=roll_gain, roll_limit=roll_limit, substeps=per_step)
            grid = np.concatenate([np.stack([n0, e0], -1)[:, None],
                                   pred.sub_positions.reshape(len(group), -1, 2)], axis=1)  # (P, K+1, 2), t = i h
            # linear interpolation on the uniform grid
            u = times / h
            i = np.clip(np.floor(u).astype(np.int64), 0, grid.shape[1] - 2)
            f = (u - i)[..., None]
            lo = np.take_along_axis(grid, i[..., None], axis=1)
            hi = np.take_along_axis(grid, i[..., None] + 1, axis=1)
            ne_all = lo + f * (hi - lo)                                       # (P, m (S+1) + 1, 2)
            ne = ne_all[:, :-1].reshape(len(group), m, s_n + 1, 2)
            for j, p in enumerate(group):
                ned = np.concatenate([ne[j], np.full((m, s_n + 1, 1), -p.alt)], axis=-1)
                # gimbal target of the plan period containing each sample time
                last = p.gimbal_targets.size - 1
                gi = np.minimum((times[j, :-1].reshape(m, s_n + 1) / period_s).astype(np.int64), last)
                g_mid = p.gimbal_targets[np.minimum(((elapsed[j] + (np.arange(m) + 0.5) * period) / period_s)
                                                    .astype(np.int64), last)]
                out.append(PeerForecast(uav_id=p.uav_id, alt=p.alt, positions=ned[:, -1],
                                        sample_positions=ned[:, :s_n], gimbal_targets=g_mid.astype(np.int64),
                                        sample_gimbal_targets=p.gimbal_targets[gi[:, :s_n]].astype(np.int64),
                                        cluster=p.cluster, w2=p.w2,
                                        position_now=np.array([*ne_all[j, -1], -p.alt])))
        out.sort(key=lambda f: f.uav_id)
        return out
