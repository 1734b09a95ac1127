"""Ground-station fusion and mission metrics (thesis sections 5.1-5.2, Figures 20, 24, 25).

The :class:`Station` fuses the bearings that reach the ground station over
the lossy radio in its own :class:`~cotrack.estimation.TrackEstimator`,
initialised exactly as the agents initialise theirs (the known initial
target positions at ``t = 0`` with ``estimator.init_sigma_pos_m`` and
``init_sigma_vel_mps``), so that with a lossless radio its estimate equals
the agents' fused one. It scores what an operator sees against the
simulator's truth and reports the agents' own estimates beside.

Two inputs, kept apart on purpose:

* :meth:`Station.deliver`: what the radio delivered to the station
  (COTRACK_BEARING is fused; anything else is only counted);
* :meth:`Station.observe`: the metric taps the emulator sees at their source,
  never fused: the simulator's COTRACK_TARGET_TRUTH, and each agent's own
  COTRACK_TARGET_ESTIMATE and COTRACK_PLAN as the agent transmitted them
  (before the channel), so the agents' figures measure what the agents
  know, not what the radio let through.

Definitions (one everywhere, see :data:`UNCERTAINTY_DEFINITION` and
:data:`FIM_DEFINITION`):

* uncertainty of a target = ``sqrt(lambda_max(P_pos))``, the largest
  standard deviation of the 2x2 ``[north, east]`` block of its covariance,
  in metres; sampled at every truth message; the mission fails at the first
  sample where any target exceeds ``mission.failure_uncertainty_m``;
* cumulative Fisher information: every control period (``planner.period_s``,
  at ``t = k period``, ``k >= 1``) the station adds ``sum over targets of
  trace(P_pos^-1)``, the trace of the Fisher information about each
  target's position (velocity marginalised, units 1/m^2) of its current
  estimate (thesis Figures 20 and 25);
* NEES = ``e^T P^-1 e`` of the full 4-state error ``e = x_hat - x_true``
  (4 degrees of freedom: mean 4 for a consistent filter), averaged over
  samples and targets;
* RMSE = root mean square of the horizontal position error over samples
  (per target, and over all targets and samples).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.config import Scenario
from cotrack.estimation import Bearing, RoadGrid, TrackEstimator, predict_roads, road_grid
from cotrack.mavlink import codec

__all__ = [
    "UNCERTAINTY_DEFINITION",
    "FIM_DEFINITION",
    "NEES_DEFINITION",
    "uncertainty_m",
    "position_information_trace",
    "nees",
    "bearings_from_msg",
    "Station",
]

#: The station's figures that open every mission summary (``cotrack run``, ``cotrack sitl``), in order.
SUMMARY_FIELDS = ("success", "failure_time_s", "uncertainty_definition", "max_uncertainty_m", "per_target",
                  "rmse_m", "nees_mean", "bearings_fused", "agents", "link_probability", "delivery_ratio",
                  "fim_trace_cumulative")


def mission_summary_head(scenario: Any, station_summary: dict[str, Any]) -> dict[str, Any]:
    """``scenario``, ``seed`` and :data:`SUMMARY_FIELDS` of a station summary: the shared head of summary.json."""
    return {"scenario": scenario.name, "seed": scenario.mission.seed,
            **{k: station_summary[k] for k in SUMMARY_FIELDS}}


#: A bearing stamped more than this after the receiver's clock is refused [s].
FUTURE_TOLERANCE_S = 0.5

UNCERTAINTY_DEFINITION = (
    "sqrt of the largest eigenvalue of the 2x2 [north, east] position covariance (m), "
    "sampled at every truth message; failure when any target exceeds mission.failure_uncertainty_m"
)
FIM_DEFINITION = (
    "cumulative sum, every control period (t = k * planner.period_s, k >= 1), over targets of "
    "trace(inverse of the 2x2 position covariance) of the ground station's estimate (1/m^2)"
)
NEES_DEFINITION = "mean over samples and targets of e^T P^-1 e, 4-state error e = x_hat - x_true (4 dof)"

_F64 = NDArray[np.float64]
#: Truth accepted up to this long after the mission's end [s] (the simulator's last frame).
_TRUTH_LATE_S = 1.0
#: Largest truth position or velocity component taken as real [m, m/s]: 10,000 km.
_TRUTH_MAX = 1e7


# ------------------------------------------------------------------ metrics


def uncertainty_m(P: ArrayLike) -> _F64:
    """Position uncertainty ``sqrt(lambda_max)`` of the ``[north, east]`` block (see module docstring).

    Parameters
    ----------
    P : array_like, shape (..., 4, 4)
        Covariances in the state order ``[n, v_n, e, v_e]`` (thesis eqs 8-9).

    Returns
    -------
    ndarray, shape (...)
        Metres; closed-form largest eigenvalue of the symmetric 2x2 block.
    """
    P = np.asarray(P, dtype=float)
    a, b, c = P[..., 0, 0], 0.5 * (P[..., 0, 2] + P[..., 2, 0]), P[..., 2, 2]
    lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    return np.sqrt(np.maximum(lam, 0.0))


def position_information_trace(P: ArrayLike) -> _F64:
    """``trace(P_pos^-1)``: the Fisher information about the position, velocity marginalised.

    Parameters
    ----------
    P : array_like, shape (..., 4, 4)

    Returns
    -------
    ndarray, shape (...)
        1/m^2; ``(a + c) / (a c - b^2)`` for the block ``[[a, b], [b, c]]``
        (0 where the block is singular or non-finite).
    """
    P = np.asarray(P, dtype=float)
    a, b, c = P[..., 0, 0], 0.5 * (P[..., 0, 2] + P[..., 2, 0]), P[..., 2, 2]
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (a + c) / det
    return np.where(np.isfinite(out) & (det > 0.0), out, 0.0)


def nees(x_hat: ArrayLike, P: ArrayLike, x_true: ArrayLike) -> _F64:
    """Normalised estimation error squared ``e^T P^-1 e`` of the 4-state error (4 dof).

    Parameters
    ----------
    x_hat, x_true : array_like, shape (..., 4)
    P : array_like, shape (..., 4, 4)

    Returns
    -------
    ndarray, shape (...)
        NaN where ``P`` is singular or an input is not finite.
    """
    e = np.asarray(x_hat, dtype=float) - np.asarray(x_true, dtype=float)
    P = np.asarray(P, dtype=float)
    out = np.full(e.shape[:-1], np.nan)
    ok = np.all(np.isfinite(e), axis=-1) & np.all(np.isfinite(P), axis=(-2, -1))
    if not ok.any():
        return out
    eo, Po = e[ok], P[ok]
    try:
        sol = np.linalg.solve(Po, eo[..., None])[..., 0]
        out[ok] = np.einsum("...i,...i->...", eo, sol)
    except np.linalg.LinAlgError:
        for k, idx in enumerate(zip(*np.nonzero(ok))):
            try:
                out[idx] = float(eo[k] @ np.linalg.solve(Po[k], eo[k]))
            except np.linalg.LinAlgError:
                pass
    return out


def _predict_each(x: _F64, P: _F64, dt: _F64, q: float) -> tuple[_F64, _F64]:
    """Predict stacked estimates, each by its own ``dt >= 0`` (eqs 36 corrected, 38)."""
    n = dt.shape[0]
    F = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    F[:, 0, 1] = dt
    F[:, 2, 3] = dt
    a, b, c = q * dt ** 3 / 3.0, q * dt ** 2 / 2.0, q * dt
    Q = np.zeros((n, 4, 4))
    for i in (0, 2):
        Q[:, i, i], Q[:, i, i + 1], Q[:, i + 1, i], Q[:, i + 1, i + 1] = a, b, b, c
    xp = np.einsum("nij,nj->ni", F, x)
    Pp = F @ P @ F.transpose(0, 2, 1) + Q
    return xp, 0.5 * (Pp + Pp.transpose(0, 2, 1))


def _predict_roads_each(x: _F64, P: _F64, dt: _F64, q: float, roads: RoadGrid) -> tuple[_F64, _F64]:
    """:func:`cotrack.estimation.predict_roads` of stacked estimates, each by its own ``dt >= 0``."""
    xp, Pp = x.copy(), P.copy()
    for d in np.unique(dt):
        sel = dt == d
        xp[sel], Pp[sel] = predict_roads(x[sel], P[sel], float(d), q, roads)
    return xp, Pp


def _finite(x: Any) -> float | None:
    """A JSON-facing float: ``None`` for missing, NaN or infinite values."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def bearings_from_msg(msg: Any) -> list[Bearing]:
    """The :class:`~cotrack.estimation.Bearing` objects of one COTRACK_BEARING message."""
    t = int(msg.time_usec) * 1e-6
    p = np.array([msg.p_north, msg.p_east, msg.p_down], dtype=float)
    uav, sigma = int(msg.source_sysid), float(msg.sigma)
    return [Bearing(t=t, uav_id=uav, p_uav_ned=p, az=az, el=el, sigma=sigma, target_id=tid)
            for tid, az, el in codec.bearings_from_message(msg)]


def _score(t: _F64, unc: _F64, err2: _F64, nees_v: _F64, threshold: float,
           ids: Sequence[int]) -> dict[str, Any]:
    """Mission figures of one estimate source from per-sample arrays ``(K, T)``."""
    with np.errstate(invalid="ignore"):
        bad = np.any(unc > threshold, axis=1) | np.any(np.isinf(unc), axis=1)
    k_fail = int(np.argmax(bad)) if bad.any() else None
    per_target: dict[int, dict[str, float | None]] = {}
    for j, tid in enumerate(ids):
        u = unc[:, j]
        ok = ~np.isnan(u)
        e2 = err2[:, j][~np.isnan(err2[:, j])]
        per_target[int(tid)] = {
            "max_uncertainty_m": _finite(u[ok].max()) if ok.any() else None,
            "final_uncertainty_m": _finite(u[ok][-1]) if ok.any() else None,
            "rmse_m": _finite(math.sqrt(e2.mean())) if e2.size else None,
        }
    all_u = unc[~np.isnan(unc)]
    all_e2 = err2[~np.isnan(err2)]
    all_n = nees_v[np.isfinite(nees_v)]
    return {
        "success": k_fail is None,
        "failure_time_s": None if k_fail is None else round(float(t[k_fail]), 9),  # 6.4, not 6.3999999999999995
        "max_uncertainty_m": _finite(all_u.max()) if all_u.size else None,
        "per_target": per_target,
        "rmse_m": _finite(math.sqrt(all_e2.mean())) if all_e2.size else None,
        "nees_mean": _finite(all_n.mean()) if all_n.size else None,
        "samples": int(t.size),
    }


@dataclass
class _Series:
    """Per-sample rows of one estimate source (appended at each truth time)."""

    x: list[_F64] = field(default_factory=list)   # (T, 4) each
    P: list[_F64] = field(default_factory=list)   # (T, 4, 4)

    def arrays(self, n_t: int) -> tuple[_F64, _F64]:
        if not self.x:
            return np.zeros((0, n_t, 4)), np.zeros((0, n_t, 4, 4))
        return np.stack(self.x), np.stack(self.P)


class Station:
    """Ground-station fusion and mission metrics.

    Parameters
    ----------
    scenario : Scenario
        Uses ``estimator`` (filter and prior), ``planner.period_s`` (FIM
        sampling), ``mission.failure_uncertainty_m``.
    initial : cotrack.worldgen.Initial
        ``target_ids``, ``targets.pos`` (the known initial target
        positions, the prior at ``t = 0``) and ``uav_ids``.
    record : bool
        Keep the estimator's trace (:attr:`TrackEstimator.trace`).

    Attributes
    ----------
    estimator : TrackEstimator
        The station's filter.
    rejected : collections.Counter
        Station-level refusals by reason (``malformed_bearing``,
        ``malformed_truth``, ``unknown_target``, ``estimate_error``...);
        the filter's own are in ``estimator.rejected``.
    received : collections.Counter
        Messages delivered by the radio, by MAVLink type.
    """

    def __init__(self, scenario: Scenario, initial: Any, *, record: bool = False) -> None:
        self.scenario = scenario
        self.period_s = float(scenario.planner.period_s)
        self.threshold_m = float(scenario.mission.failure_uncertainty_m)
        self.target_ids: list[int] = [int(i) for i in np.asarray(initial.target_ids).reshape(-1)]
        self.uav_ids: list[int] = [int(u) for u in np.asarray(initial.uav_ids).reshape(-1)]
        self._col = {tid: j for j, tid in enumerate(self.target_ids)}
        self._uav_row = {u: i for i, u in enumerate(self.uav_ids)}
        # The same prior as every agent: known start positions, at rest, t = 0.
        self.estimator = TrackEstimator(scenario.estimator, 0.0, record=record, roads=road_grid(scenario))
        pos0 = np.array(initial.targets.pos, dtype=float).reshape(-1, 2)
        for tid, ne in zip(self.target_ids, pos0):
            self.estimator.init_from_prior(tid, ne, t=0.0)
        self.rejected: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        n_t, n_u = len(self.target_ids), len(self.uav_ids)
        # Truth and per-sample rows.
        self._truth = np.full((n_t, 4), np.nan)
        self._truth_t = np.full(n_t, np.nan)
        self._t: list[float] = []
        self._truth_rows: list[_F64] = []
        self._station = _Series()
        # Per sample, the agents' latest own estimates (time (U, T), x (U, T, 4),
        # P (U, T, 4, 4)) as they stood: one shared snapshot until one changes.
        self._ag_rows: list[tuple[_F64, _F64, _F64]] = []
        self._ag_snapshot: tuple[_F64, _F64, _F64] | None = None
        self._rows_version = 0
        self._ag_cache: tuple[int, dict[str, _F64]] | None = None
        # Agents' latest own estimates (metric tap): time, state, covariance per (uav, target).
        self._ag_t = np.full((n_u, n_t), np.nan)
        self._ag_x = np.zeros((n_u, n_t, 4))
        self._ag_P = np.broadcast_to(np.eye(4), (n_u, n_t, 4, 4)).copy()
        self._plans: dict[int, list[tuple[float, int, float]]] = {u: [] for u in self.uav_ids}
        # Cumulative Fisher information.
        self._fim_total = 0.0
        self._fim_t: list[float] = []
        self._fim: list[float] = []
        self._next_fim_t = self.period_s
        # Link samples from the radio.
        self._link_t: list[float] = []
        self._link_p: list[_F64] = []
        self._link_r: list[_F64] = []
        self.delivery_ratio: dict[int, float | None] = {u: None for u in self.uav_ids}
        self.bearings_received = 0

    # -------------------------------------------------------------- inputs

    def deliver(self, msg: Any, now: float) -> int:
        """A message the radio delivered to the station; bearings are fused.

        Returns
        -------
        int
            Bearings accepted by the filter (0 for other messages).
        """
        kind = msg.get_type()
        self.received[kind] += 1
        if kind != "COTRACK_BEARING":
            return 0
        try:
            bearings = bearings_from_msg(msg)
        except (TypeError, ValueError, AttributeError, OverflowError):
            self.rejected["malformed_bearing"] += 1
            return 0
        # A bearing from the future (a hostile or broken clock) would move the
        # filter's clock ahead and freeze every later update: refuse it.
        if msg.time_usec * 1e-6 > now + FUTURE_TOLERANCE_S:
            self.rejected["bearing_from_future"] += 1
            return 0
        return self.ingest(bearings)

    def ingest(self, bearings: Iterable[Bearing]) -> int:
        """Fuse bearings in the station's filter (thesis eqs 34-41); returns how many were accepted."""
        bearings = list(bearings)
        self.bearings_received += len(bearings)
        return self.estimator.ingest(bearings)

    def observe(self, msg: Any, now: float) -> bool:
        """Metric tap: truth, and an agent's own estimate or plan at its source (never fused).

        Returns
        -------
        bool
            True when the message was recorded.
        """
        kind = msg.get_type()
        try:
            if kind == "COTRACK_TARGET_TRUTH":
                rows = codec.truth_from_message(msg)
                self.record_truth(int(msg.time_usec) * 1e-6, rows)
                return True
            if kind == "COTRACK_TARGET_ESTIMATE":
                d = codec.estimate_from_message(msg)
                self.record_agent_estimate(codec.uav_number(d.source_sysid), d.target_id,
                                           d.time_usec * 1e-6, d.x, d.P)
                return True
            if kind == "COTRACK_PLAN":
                p = codec.plan_from_message(msg)
                self.record_plan(p.uav_sysid, p.time_usec * 1e-6, p.cluster_id, p.w2)
                return True
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError):
            self.rejected[f"malformed_{kind.lower()}"] += 1
        return False

    def record_agent_estimate(self, uav: int, target_id: int, t: float, x: ArrayLike, P: ArrayLike) -> None:
        """Keep agent ``uav``'s latest own estimate of ``target_id`` (its time, state, covariance)."""
        i, j = self._uav_row.get(int(uav)), self._col.get(int(target_id))
        if i is None or j is None:
            self.rejected["unknown_uav" if i is None else "unknown_target"] += 1
            return
        x = np.asarray(x, dtype=float).reshape(4)
        P = np.asarray(P, dtype=float).reshape(4, 4)
        if not (math.isfinite(t) and np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            self.rejected["nonfinite_estimate"] += 1
            return
        if not np.isnan(self._ag_t[i, j]) and t < self._ag_t[i, j]:
            self.rejected["stale_estimate"] += 1
            return
        self._ag_t[i, j], self._ag_x[i, j], self._ag_P[i, j] = t, x, P
        self._ag_snapshot = None  # the next sample keeps a new copy

    def record_plan(self, uav: int, t: float, cluster_id: int, w2: float) -> None:
        """Keep agent ``uav``'s plan summary: its cluster and J2 weight (eq 53) at ``t``."""
        if int(uav) not in self._plans:
            self.rejected["unknown_uav"] += 1
            return
        self._plans[int(uav)].append((float(t), int(cluster_id), float(w2)))

    def record_links(self, t: float, probabilities: Mapping[int, float],
                     delivery_ratios: Mapping[int, float | None]) -> None:
        """One sample of the radio's per-UAV ground-station link state (thesis Figure 24).

        ``probabilities``: best-path probability to the station (eq 31);
        ``delivery_ratios``: measured delivered / sent so far (``None``
        before a first packet).
        """
        p = np.array([float(probabilities.get(u, 0.0)) for u in self.uav_ids])
        r = np.array([np.nan if delivery_ratios.get(u) is None else float(delivery_ratios[u])
                      for u in self.uav_ids])
        self._link_t.append(float(t))
        self._link_p.append(p)
        self._link_r.append(r)
        self.delivery_ratio = {u: delivery_ratios.get(u) for u in self.uav_ids}

    def update_delivery_ratios(self, delivery_ratios: Mapping[int, float | None]) -> None:
        """Refresh the measured delivered / sent per UAV (between link samples, e.g. at the end)."""
        self.delivery_ratio = {u: delivery_ratios.get(u) for u in self.uav_ids}

    def record_truth(self, t: float, rows: Iterable[tuple[int, float, float, float, float]]) -> None:
        """Record truth ``(target_id, n, e, v_n, v_e)`` at ``t`` and score the estimates there.

        A sample row is added per distinct truth time; a batch split over
        several messages of one time fills the same row.  Refused and counted
        in :attr:`rejected`: a time outside ``[0, duration + 1 s]``
        (``truth_time``), a row with a non-finite or absurd (above 1e7)
        value (``nonfinite_truth``), an unknown target.
        """
        if not (math.isfinite(t) and t >= 0.0 and t <= self.scenario.mission.duration_s + _TRUTH_LATE_S):
            self.rejected["truth_time"] += 1  # outside the mission: no sample row at a time no one flew
            return
        cols = []
        for tid, n, e, vn, ve in rows:
            j = self._col.get(int(tid))
            if j is None:
                self.rejected["unknown_truth_target"] += 1
                continue
            if not all(math.isfinite(v) and abs(v) <= _TRUTH_MAX for v in (n, e, vn, ve)):
                self.rejected["nonfinite_truth"] += 1
                continue
            self._truth[j] = [n, vn, e, ve]
            self._truth_t[j] = t
            cols.append(j)
        if not cols:
            return
        self._sample(float(t))

    # --------------------------------------------------------------- scoring

    def _station_estimate(self, t: float) -> tuple[_F64, _F64]:
        n_t = len(self.target_ids)
        x = np.full((n_t, 4), np.nan)
        P = np.full((n_t, 4, 4), np.nan)
        try:
            ids, xs, Ps = self.estimator.estimate_arrays(t)
        except ValueError:  # t older than the kept history
            self.rejected["estimate_error"] += 1
            return x, P
        for k, tid in enumerate(ids):
            j = self._col.get(int(tid))
            if j is not None:
                x[j], P[j] = xs[k], Ps[k]
        return x, P

    def _sample(self, t: float) -> None:
        """One sample row at truth time ``t``: the truth, the station's estimate, the agents' estimates.

        The station's estimate is taken now (its filter moves on); the
        agents' latest own estimates are kept as they stand (the arrays are
        shared between samples until one changes) and predicted to their
        sample times and scored in one batch when the series are read
        (:meth:`_agents_series`): the same numbers as scoring them here,
        without ~30 small numpy calls per frame.
        """
        truth = self._truth.copy()
        x, P = self._station_estimate(t)
        if self._ag_snapshot is None:
            self._ag_snapshot = (self._ag_t.copy(), self._ag_x.copy(), self._ag_P.copy())
        if self._t and self._t[-1] == t:  # the same truth time split over messages: overwrite the row
            self._pop_row()
        self._t.append(t)
        self._truth_rows.append(truth)
        self._station.x.append(x)
        self._station.P.append(P)
        self._ag_rows.append(self._ag_snapshot)
        self._rows_version += 1

    def _pop_row(self) -> None:
        for lst in (self._t, self._truth_rows, self._station.x, self._station.P, self._ag_rows):
            lst.pop()
        self._rows_version += 1

    def _agents_series(self) -> dict[str, _F64]:
        """The agents' figures at every sample (cached until a sample is added).

        Per sample ``k`` and (agent, target): the agent's latest own estimate
        at the sample, predicted to ``t_k`` (never backwards), its
        uncertainty ``(K, U, T)``, squared horizontal error and NEES against
        the truth; and per target the estimate of the agent with the
        smallest uncertainty (``x_agents (K, T, 4)``, ``P_agents``; NaN
        where no agent has one).
        """
        if self._ag_cache is not None and self._ag_cache[0] == self._rows_version:
            return self._ag_cache[1]
        n_t, n_u = len(self.target_ids), len(self.uav_ids)
        k = len(self._t)
        x = np.full((k, n_u, n_t, 4), np.nan)
        P = np.full((k, n_u, n_t, 4, 4), np.nan)
        truth = np.stack(self._truth_rows) if k else np.zeros((0, n_t, 4))
        if k:
            ag_t = np.stack([r[0] for r in self._ag_rows])
            have = ~np.isnan(ag_t)
            if have.any():
                # An estimate newer than the truth sample is used as is (no backward prediction).
                dt = np.maximum(np.array(self._t, dtype=float)[:, None, None] - ag_t, 0.0)[have]
                ag_x = np.stack([r[1] for r in self._ag_rows])[have]
                ag_P = np.stack([r[2] for r in self._ag_rows])[have]
                x[have], P[have] = self._predict_agents(ag_x, ag_P, dt)
        ua = uncertainty_m(P)  # (K, U, T), NaN where an agent has no estimate
        # The fleet's best knowledge of each target: the agent with the smallest
        # uncertainty (numpy.nanargmin over the agents is argmin with NaN read as
        # +inf; a target no agent has an estimate of stays NaN).
        missing = np.isnan(ua)
        best = np.argmin(np.where(missing, np.inf, ua), axis=1)  # (K, T)
        xb = np.take_along_axis(x, best[:, None, :, None], axis=1)[:, 0]
        Pb = np.take_along_axis(P, best[:, None, :, None, None], axis=1)[:, 0]
        none = missing.all(axis=1)
        if none.any():
            xb[none], Pb[none] = np.nan, np.nan
        err2 = (x[..., 0] - truth[:, None, :, 0]) ** 2 + (x[..., 2] - truth[:, None, :, 2]) ** 2
        out = {"x_agents": xb, "P_agents": Pb, "u_each": ua, "e2_each": err2,
               "n_each": nees(x, P, np.broadcast_to(truth[:, None], x.shape))}
        self._ag_cache = (self._rows_version, out)
        return out

    def tick(self, now: float) -> None:
        """Advance to ``now``: add the Fisher information of every control period passed (Figure 25)."""
        while now >= self._next_fim_t - 1e-9:
            t = self._next_fim_t
            _, P = self._station_estimate(t)
            self._fim_total += float(position_information_trace(P[~np.isnan(P[:, 0, 0])]).sum())
            self._fim_t.append(t)
            self._fim.append(self._fim_total)
            self._next_fim_t += self.period_s

    # --------------------------------------------------------------- queries

    def estimate(self, t: float | None = None) -> dict[int, tuple[_F64, _F64]]:
        """The station's fused estimate ``{target_id: (x, P)}`` at ``t`` (default: newest)."""
        return self.estimator.estimate(t)

    @property
    def first_sample_s(self) -> float | None:
        """Truth time of the station's first scored sample (None before any): where its figures begin."""
        return self._t[0] if self._t else None

    @property
    def fim_trace_cumulative(self) -> float:
        """Current value of the cumulative Fisher information (see :data:`FIM_DEFINITION`)."""
        return self._fim_total

    def _predict_agents(self, x: _F64, P: _F64, dt: _F64) -> tuple[_F64, _F64]:
        """The agents' reported estimates, each predicted by its ``dt`` with the filters' own motion model."""
        est = self.estimator
        if est.roads is None:
            return _predict_each(x, P, dt, est.q)
        return _predict_roads_each(x, P, dt, est.q, est.roads)

    def _arrays(self) -> dict[str, _F64]:
        n_t = len(self.target_ids)
        t = np.array(self._t, dtype=float)
        x, P = self._station.arrays(n_t)
        truth = np.stack(self._truth_rows) if self._truth_rows else np.zeros((0, n_t, 4))
        return {"t": t, "x": x, "P": P, "truth": truth, **self._agents_series()}

    def time_series(self) -> dict[str, Any]:
        """Per-step arrays for the trace.

        Returns
        -------
        dict
            ``t (K,)`` truth sample times; ``target_ids``; ``x (K, T, 4)``,
            ``P (K, T, 4, 4)``, ``uncertainty_m (K, T)`` of the station;
            ``truth (K, T, 4)``; ``agents_x``, ``agents_P``,
            ``agents_uncertainty_m`` of the best agent per target;
            ``agents_uncertainty_each_m (K, U, T)``; ``fim_t (F,)``,
            ``fim_trace_cumulative (F,)``; ``uav_ids``, ``link_t (L,)``,
            ``link_probability (L, U)``, ``delivery_ratio (L, U)``; ``plans``
            ``{uav: {t, cluster_id, w2}}``. Missing values are NaN.
        """
        a = self._arrays()
        n_u = len(self.uav_ids)
        plans = {}
        for u, rows in self._plans.items():
            arr = np.array(rows, dtype=float).reshape(-1, 3)
            plans[u] = {"t": arr[:, 0], "cluster_id": arr[:, 1].astype(int), "w2": arr[:, 2]}
        return {
            "t": a["t"],
            "target_ids": list(self.target_ids),
            "x": a["x"],
            "P": a["P"],
            "uncertainty_m": uncertainty_m(a["P"]),
            "truth": a["truth"],
            "agents_x": a["x_agents"],
            "agents_P": a["P_agents"],
            "agents_uncertainty_m": uncertainty_m(a["P_agents"]),
            "agents_uncertainty_each_m": a["u_each"],
            "fim_t": np.array(self._fim_t, dtype=float),
            "fim_trace_cumulative": np.array(self._fim, dtype=float),
            "uav_ids": list(self.uav_ids),
            "link_t": np.array(self._link_t, dtype=float),
            "link_probability": np.stack(self._link_p) if self._link_p else np.zeros((0, n_u)),
            "delivery_ratio": np.stack(self._link_r) if self._link_r else np.zeros((0, n_u)),
            "plans": plans,
        }

    def summary(self) -> dict[str, Any]:
        """Mission figures, JSON-ready (every float finite or ``None``).

        Keys: ``success``, ``failure_time_s``, ``uncertainty_definition``,
        ``max_uncertainty_m``, ``per_target {id: {max_uncertainty_m,
        final_uncertainty_m, rmse_m}}``, ``rmse_m``, ``nees_mean``,
        ``agents`` (the same figures on the best agent estimate per target,
        plus ``per_uav``), ``link_probability {uav: time-averaged P to the
        ground station}``, ``delivery_ratio {uav: delivered / sent}``,
        ``fim_trace_cumulative``, and the definitions and counters.
        """
        a = self._arrays()
        t = a["t"]
        truth = a["truth"]

        def err2(x: _F64) -> _F64:
            return (x[..., 0] - truth[..., 0]) ** 2 + (x[..., 2] - truth[..., 2]) ** 2

        out = _score(t, uncertainty_m(a["P"]), err2(a["x"]), nees(a["x"], a["P"], truth),
                     self.threshold_m, self.target_ids)
        agents = _score(t, uncertainty_m(a["P_agents"]), err2(a["x_agents"]),
                        nees(a["x_agents"], a["P_agents"], truth), self.threshold_m, self.target_ids)
        per_uav = {}
        for i, u in enumerate(self.uav_ids):
            s = _score(t, a["u_each"][:, i], a["e2_each"][:, i], a["n_each"][:, i],
                       self.threshold_m, self.target_ids)
            per_uav[u] = {k: s[k] for k in ("success", "failure_time_s", "max_uncertainty_m", "rmse_m",
                                            "nees_mean")}
        agents["per_uav"] = per_uav
        lp = np.stack(self._link_p) if self._link_p else np.zeros((0, len(self.uav_ids)))
        summary: dict[str, Any] = {
            "success": out["success"],
            "failure_time_s": out["failure_time_s"],
            "uncertainty_definition": UNCERTAINTY_DEFINITION,
            "failure_uncertainty_m": self.threshold_m,
            "max_uncertainty_m": out["max_uncertainty_m"],
            "per_target": out["per_target"],
            "rmse_m": out["rmse_m"],
            "nees_mean": out["nees_mean"],
            "nees_definition": NEES_DEFINITION,
            "samples": out["samples"],
            "agents": agents,
            "link_probability": {u: _finite(lp[:, i].mean()) if lp.shape[0] else None
                                 for i, u in enumerate(self.uav_ids)},
            "delivery_ratio": {u: _finite(self.delivery_ratio.get(u)) for u in self.uav_ids},
            "fim_trace_cumulative": _finite(self._fim_total),
            "fim_definition": FIM_DEFINITION,
            "bearings_received": int(self.bearings_received),
            "bearings_fused": int(self.estimator.accepted),
            "bearings_rejected": {k: int(v) for k, v in sorted(self.estimator.rejected.items())},
            "rejected": {k: int(v) for k, v in sorted(self.rejected.items())},
            "plans": {u: {"count": len(rows),
                          "last_cluster_id": rows[-1][1] if rows else None,
                          "w2_mean": _finite(np.mean([r[2] for r in rows])) if rows else None}
                      for u, rows in self._plans.items()},
        }
        return summary
