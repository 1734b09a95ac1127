"""The UAV agent's sans-I/O core: one UAV's estimator, allocation and planner.

It turns its vehicle's camera detections into bearings with the vehicle state
recorded at exposure (thesis eqs 16-18), fuses its own and the bearings other
UAVs share over the radio in an information-form EKF (eqs 34-44), and every
control period (staggered across the team) clusters the targets, allocates
the team (Algorithms 1-2) and plans roll and gimbal inputs over a receding
horizon (eqs 46-52). Each period's plan is computed ``planner.lead_frames``
camera frames before the period starts, from the state predicted to its
start, and flown from the start, so the planner's computing time
(milliseconds of CPU, more under load) delays none of its commands. It
sends the first roll input to its vehicle (SET_ATTITUDE_TARGET) and keeps
the gimbal on the planned target (GIMBAL_MANAGER_SET_PITCHYAW, earth-frame
yaw lock); it broadcasts its bearings, its plan and its estimates to the
team and the ground station.

Messages it acts on (anything else is counted in :attr:`AgentCore.rejected`):

==========================  =====================  ============================
message                     from                   effect
==========================  =====================  ============================
HEARTBEAT                   own vehicle            vehicle mode, alive
LOCAL_POSITION_NED          own vehicle            own position and course
ATTITUDE                    own vehicle            own roll
COTRACK_TARGET_DETECTION    own vehicle            bearings: fuse and share
COTRACK_BEARING             another agent (radio)  fuse
COTRACK_PLAN                another agent (radio)  peer table (distributed plan)
==========================  =====================  ============================
"""

from __future__ import annotations

import functools
import math
import time
from collections import Counter
from concurrent.futures import Executor, Future
from typing import Any, NamedTuple

import numpy as np

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack import camera
from cotrack.aircraft import AircraftState, step_aircraft
from cotrack.config import COMMAND_RESEND_S, Scenario
from cotrack.estimation import Bearing, TrackEstimator, road_grid
from cotrack.geometry import los_az_el
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from cotrack.nodes import GCS, Outgoing, merge_rejections, stamp, vehicle
from cotrack.worldgen import Initial, initial_conditions
from uav_agent.allocation import Assignment, assign_team
from uav_agent.peers import PeerPlan, PeerTable
from uav_agent.planner import OwnState, Plan, Planner, TargetBelief
from uav_agent.relays import relay_context

__all__ = ["AgentCore"]

#: The roll command is sent again this often (at its next camera frame), so the vehicle's command time-out
#: (failsafe) never fires while the agent is alive [s]; the configuration checks the time-out against it.
ROLL_RESEND_S = COMMAND_RESEND_S
#: Estimates are shared with the ground station this often [s].
ESTIMATE_PERIOD_S = 1.0
#: A peer bearing stamped more than this after the agent's clock is refused [s].
FUTURE_TOLERANCE_S = 0.5


class _PendingPlan(NamedTuple):
    """A plan computed ahead of its control period (:attr:`AgentCore.lead_s`)."""

    t_start: float
    own: OwnState  # this UAV's state predicted to t_start, as planned from
    plan: Plan
    assignment: Assignment  # the team allocation it was planned with
    peers: tuple[int, ...]  # the active peers it was planned with (their forecasts)


class _PlanInputs(NamedTuple):
    """Everything one plan is computed from, taken at the tick that starts it (a snapshot).

    Fresh objects only (the filter's arrays are copies, the forecasts new), so
    a plan computed from them on another thread sees no later change.
    """

    t_start: float
    own: OwnState
    belief: TargetBelief
    forecasts: list[Any]
    previous: Assignment  # the allocation being flown (hysteresis)


class _PlanJob(NamedTuple):
    """A plan being computed on the agent's plan executor."""

    t_start: float
    future: Future[_PendingPlan]


class AgentCore:
    """One UAV's agent (system id ``100 + uav_id``), driven by messages and time.

    Parameters
    ----------
    scenario : Scenario
    uav_id : int
        UAV number ``n`` (1-based); its vehicle has system id ``n``.
    initial : Initial, optional
        The scenario's initial conditions (built from the scenario when not
        given): the known city and the known initial target positions, which
        seed the filter with the scenario's prior uncertainty.
    plan_executor : concurrent.futures.Executor, optional
        Where plans are computed. None (the in-process runner): inside the
        tick that is due, so the mission is a function of the simulated clock
        alone. A single-thread executor (the SITL agent): the tick takes the
        plan's inputs and submits it, and the tick that starts the period
        takes the result (waiting for it if it is not ready), so the frames
        in between keep their commands on time while the planner runs. The
        plan is the same either way: it is computed from the same snapshot
        (:class:`_PlanInputs`), and nothing else touches the planner.
    """

    def __init__(self, scenario: Scenario, uav_id: int, initial: Initial | None = None, *,
                 plan_executor: Executor | None = None) -> None:
        self.s = scenario
        self.uav_id = int(uav_id)
        self.d = load_dialect()
        initial = initial if initial is not None else initial_conditions(scenario)
        self.team_ids = [int(u) for u in initial.uav_ids]
        if self.uav_id not in self.team_ids:
            raise ValueError(f"UAV {uav_id} is not in the scenario (UAVs {self.team_ids})")
        self.sysid = codec.AGENT_SYSID(self.uav_id)
        self.compid = codec.AGENT_COMPID
        self._peer_sysids = frozenset(codec.AGENT_SYSID(u) for u in self.team_ids if u != self.uav_id)
        self.vehicle_addr = vehicle(self.uav_id)

        self._estimator = TrackEstimator(scenario.estimator, t0=0.0, roads=road_grid(scenario))
        for tid, ne in zip(initial.target_ids, np.asarray(initial.targets.pos, dtype=float)):
            self._estimator.init_from_prior(int(tid), ne, t=0.0)
        # Peer bearings delivered since the filter was last used, fused in one
        # ingest call (see the ``estimator`` property).
        self._peer_pending: list[Bearing] = []
        self.sigma = scenario.camera.bearing_sigma_rad

        p = scenario.planner
        self.period = p.period_s
        self.peers = PeerTable(self.uav_id, self.team_ids, p.plan_timeout_periods * p.period_s,
                               roll_limit=scenario.uavs.roll_limit_rad)
        self.planner = Planner(scenario, initial.city, self.uav_id)
        self.relay = relay_context(scenario)
        k = self.team_ids.index(self.uav_id)
        # Staggered control periods: UAV k plans at k * period / U into each period.
        self.next_plan_t = (k * self.period / len(self.team_ids)) if p.stagger else 0.0
        #: one camera frame: the ticks' spacing [s]
        self.frame_s = 1.0 / scenario.camera.rate_hz
        #: how long before a period starts its plan is computed (planner.lead_frames camera frames)
        self.lead_s = p.lead_frames * self.frame_s
        #: a plan computed ahead (or being computed on the executor), applied when its period starts
        self._pending: _PendingPlan | _PlanJob | None = None
        self.plan_executor = plan_executor
        #: wall seconds the ticks that start a period waited for their plan's computation (executor only)
        self.plan_wait_s: list[float] = []
        #: seconds of planning done inside ticks (all of it without an executor)
        self.plan_inline_s = 0.0

        self.own: OwnState | None = None
        self._roll: float = 0.0
        self._have_attitude = False
        self.vehicle_mode: int | None = None
        self.plan: Plan | None = None
        self.plan_t: float = -math.inf
        self.roll_cmd: float = 0.0
        self._last_roll_sent = -math.inf
        self._last_estimate_sent = -math.inf
        self._last_gimbal_sent = -math.inf
        self.assignment: Assignment = Assignment.empty(self.team_ids)
        #: the active peers the flown plan was made with (their forecasts), sorted by id
        self.plan_peers: list[int] = []

        self.rejected: Counter[str] = Counter()
        self._counts: Counter[str] = Counter()
        self.planner_s: list[float] = []
        #: per plan: (t, roll_cmd, w2, cluster, focus target, j1, j2)
        self.plan_log: list[tuple[float, float, float, int, int, float, float]] = []

    # ------------------------------------------------------------ messages

    def handle(self, msg: Any, now: float) -> list[Outgoing]:
        """Act on one received message; never raises (bad input is counted)."""
        try:
            return self._dispatch(msg, now)
        except Exception as exc:  # a service never crashes on a packet
            self.rejected[f"error:{type(exc).__name__}"] += 1
            return []

    def _dispatch(self, msg: Any, now: float) -> list[Outgoing]:
        mtype = msg.get_type()
        src = msg.get_srcSystem()
        if src == self.uav_id:  # own vehicle, on the on-board wire
            if mtype == "COTRACK_TARGET_DETECTION":
                return self._on_detection(msg, now)
            if mtype == "LOCAL_POSITION_NED":
                self._on_position(msg)
            elif mtype == "ATTITUDE":
                if math.isfinite(msg.roll):
                    self._roll = float(msg.roll)
                    self._have_attitude = True
            elif mtype == "HEARTBEAT":
                self.vehicle_mode = int(msg.custom_mode)
            else:
                self._counts[_ignored_key(mtype)] += 1
            return []
        if src in self._peer_sysids:
            if mtype == "COTRACK_BEARING":
                self._on_bearings(msg, now)
            elif mtype == "COTRACK_PLAN":
                self._on_plan(msg, now)
            else:
                self._counts[_ignored_key(mtype)] += 1
            return []
        self.rejected["unknown_source"] += 1
        return []

    def _on_position(self, msg: Any) -> None:
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy)
        if not all(math.isfinite(v) for v in vals):
            self.rejected["non_finite"] += 1
            return
        chi = math.atan2(msg.vy, msg.vx)
        self.own = OwnState(n=float(msg.x), e=float(msg.y), chi=chi, roll=self._roll, alt=-float(msg.z))

    def _on_detection(self, msg: Any, now: float) -> list[Outgoing]:
        state = codec.detection_state(msg)
        rows = codec.detections_from_message(msg)
        self._counts["frames"] += 1
        if not np.all(np.isfinite(state)):
            self.rejected["non_finite"] += 1
            return []
        if msg.time_usec * 1e-6 > now + FUTURE_TOLERANCE_S:  # a broken or hostile clock
            self.rejected["detection_from_future"] += 1
            return []
        if not rows:
            return []
        ids = np.array([r[0] for r in rows])
        px = np.array([[r[1], r[2]] for r in rows])
        n, e, dn, roll, pitch, yaw, gaz, gel = state
        az, el = camera.pixels_to_az_el(px, roll, pitch, yaw, gaz, gel, self.s.camera)
        t = msg.time_usec * 1e-6
        p = np.array([n, e, dn])
        ok = np.isfinite(az) & np.isfinite(el)
        if not ok.all():
            self.rejected["bad_pixels"] += int((~ok).sum())
        ids, az, el = ids[ok], az[ok], el[ok]
        bearings = [Bearing(t, self.uav_id, p, float(a), float(b), self.sigma, int(i))
                    for i, a, b in zip(ids, az, el)]
        self.estimator.ingest(bearings)
        self._counts["own_bearings"] += len(bearings)
        out = codec.bearing_messages(self.d, msg.time_usec, self.uav_id, p, self.sigma, ids, az, el)
        return [self._to(GCS, m) for m in out]

    def _on_bearings(self, msg: Any, now: float) -> None:
        src_uav = int(msg.source_sysid)
        if src_uav == self.uav_id or src_uav not in self.team_ids:
            self.rejected["bearing_source"] += 1
            return
        t = msg.time_usec * 1e-6
        # A bearing from the future (a hostile or broken clock) would move the
        # filter's clock ahead and freeze every later update: refuse it.
        if t > now + FUTURE_TOLERANCE_S:
            self.rejected["bearing_from_future"] += 1
            return
        p = np.array([msg.p_north, msg.p_east, msg.p_down])
        self._peer_pending.extend(Bearing(t, src_uav, p, a, e, float(msg.sigma), i)
                                  for i, a, e in codec.bearings_from_message(msg))

    @property
    def estimator(self) -> TrackEstimator:
        """The agent's filter, with every peer bearing delivered so far fused.

        The radio delivers the peers' COTRACK_BEARING one message at a time,
        a frame after the agent has already predicted its filter to the new
        frame, so each message alone would make the filter re-run its newest
        time stamp (re-predict and re-fuse the own bearings).  The agent
        keeps them and fuses them in one ``ingest`` call, in arrival order,
        the first time the filter is used again (its own next detection, its
        tick, or any reader of this attribute).  Nothing reads the filter in
        between, and an ingest of several messages gives what ingesting them
        one by one gives (each time stamp's information is summed in the same
        order from the same prior, the late-window reference is the same
        newest time stamp): the same estimates, with one re-run per frame
        instead of one per peer message.
        """
        if self._peer_pending:
            bearings, self._peer_pending = self._peer_pending, []
            self._counts["peer_bearings"] += self._estimator.ingest(bearings)
        return self._estimator

    @property
    def counts(self) -> Counter[str]:
        """Event counts (``frames``, ``own_bearings``, ``peer_bearings``, ``plans``, ``ignored:<type>``),
        with the pending peer bearings fused first (see :attr:`estimator`)."""
        if self._peer_pending:
            self.estimator  # noqa: B018 - fuses the pending bearings
        return self._counts

    def _on_plan(self, msg: Any, now: float) -> None:
        d = codec.plan_from_message(msg)
        plan = PeerPlan(uav_id=d.uav_sysid, t_start=d.time_usec * 1e-6, period_s=d.period_s,
                        n=float(d.state[0]), e=float(d.state[1]), chi=float(d.state[2]),
                        roll=float(d.state[3]), alt=float(d.state[4]), roll_cmds=d.roll_cmd,
                        gimbal_targets=d.gimbal_target, cluster=d.cluster_id, w2=d.w2)
        self.peers.update(plan, now)

    # ------------------------------------------------------------ time

    def tick(self, now: float) -> list[Outgoing]:
        """Plan when a control period is due, keep commands and estimates flowing."""
        try:
            return self._tick(now)
        except Exception as exc:  # never let one bad state stop the agent
            self.rejected[f"tick_error:{type(exc).__name__}"] += 1
            return []

    def _tick(self, now: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        self.estimator.predict_to(now)
        if self.own is None:
            return out  # no telemetry yet: nothing to plan from
        if self._pending is None and now + 1e-9 >= self.next_plan_t - self.lead_s:
            t_start = self._apply_time(now)
            if self.plan_executor is None or t_start <= now:  # inline (or needed now: no time to gain)
                try:
                    self._pending = self._compute_plan(now, t_start)
                except Exception:
                    # Like a plan failing on the thread: that period is not flown (nor retried every
                    # tick), the next one is planned as usual; the tick counts the error.
                    while self.next_plan_t <= t_start + 1e-9:
                        self.next_plan_t += self.period
                    raise
            else:
                job = self.plan_executor.submit(self._plan_from, self._plan_inputs(now, t_start), True)
                self._pending = _PlanJob(t_start, job)
        if self._pending is not None and now + 1e-9 >= self._pending.t_start:
            job, self._pending = self._pending, None
            try:
                p = self._plan_result(job)
                if now - p.t_start > 0.5 * self.frame_s:
                    # the tick it was computed for never came (a SITL backlog): plan for now instead
                    p = self._compute_plan(now, now)
                out += self._apply_plan(p, now)
            finally:  # a failing plan is not retried on every tick: the next period plans afresh
                while self.next_plan_t <= now + 1e-9:
                    self.next_plan_t += self.period
        if now - self._last_roll_sent >= ROLL_RESEND_S - 1e-9:
            out.append(self._roll_command(now))
        if now - self._last_gimbal_sent >= self.frame_s - 1e-9:
            g = self._gimbal_command(now)
            if g is not None:
                out.append(g)
        if now - self._last_estimate_sent >= ESTIMATE_PERIOD_S - 1e-9:
            out += self._estimates(now)
        return out

    def _estimate_arrays(self, now: float) -> tuple[list[int], np.ndarray, np.ndarray]:
        """``estimator.estimate_arrays(now)``; at the newest epoch's own time without the prediction.

        ``tick`` has just called ``predict_to(now)``, so ``now`` is usually
        the newest epoch: a prediction by 0 s multiplies by the identity and
        adds zeros, which changes no bit, and skipping it saves the matrix
        products on every frame.
        """
        est = self.estimator
        if now == est.time:
            return est.estimate_arrays()
        return est.estimate_arrays(now)

    def belief(self, now: float) -> TargetBelief:
        ids, x, P = self._estimate_arrays(now)
        return TargetBelief(ids=np.asarray(ids, dtype=np.int64), x=x, P=P)

    def _apply_time(self, now: float) -> float:
        """The tick at which the plan computed at ``now`` starts: the first frame at or after ``next_plan_t``.

        Ticks come once per camera frame, so that is ``now`` plus whole frames;
        a period start on a frame (every shipped preset: 1, 2, 5 or 10 UAVs
        staggered over 2 s at 10 Hz) is used as it is, so lead 0 plans at
        ``now`` exactly as before.
        """
        ahead = self.next_plan_t - now
        if ahead <= 1e-9:
            return now
        t = now + math.ceil(ahead / self.frame_s - 1e-6) * self.frame_s
        return self.next_plan_t if abs(t - self.next_plan_t) <= 1e-6 else t

    def _own_at(self, now: float, t: float) -> OwnState:
        """This UAV's state predicted from ``now`` to ``t`` with the roll command it flies (eqs 1-5)."""
        own = self.own
        assert own is not None
        if t <= now:
            return own
        u = self.s.uavs
        st = step_aircraft(AircraftState(n=[own.n], e=[own.e], chi=[own.chi], roll=[own.roll], alt=[own.alt]),
                           [self.roll_cmd], t - now, speed=u.speed_mps, roll_gain=u.roll_gain,
                           roll_limit=u.roll_limit_rad)
        return OwnState(n=float(st.n[0]), e=float(st.e[0]), chi=float(st.chi[0]), roll=float(st.roll[0]),
                        alt=own.alt)

    def _compute_plan(self, now: float, t_start: float) -> _PendingPlan:
        """Allocate and plan the control period starting at ``t_start`` (>= ``now``), from predictions to it.

        The own state is predicted with the roll command being flown, the
        targets with the filter's motion model and the peers from their plans,
        so planning one frame ahead loses only that frame's bearings.
        """
        return self._plan_from(self._plan_inputs(now, t_start))

    def _plan_inputs(self, now: float, t_start: float) -> _PlanInputs:
        """The snapshot a plan for ``t_start`` is computed from (cheap: predictions, no search)."""
        s = self.s
        return _PlanInputs(t_start, self._own_at(now, t_start), self.belief(t_start),
                           self.peers.forecast(t_start, s.planner.horizon, self.period, s.uavs.speed_mps,
                                               s.uavs.roll_gain, s.uavs.roll_limit_rad),
                           self.assignment)

    def _plan_from(self, inputs: _PlanInputs, on_executor: bool = False) -> _PendingPlan:
        """Allocation (Algorithms 1-2) and plan (eqs 46-52) from a snapshot; reads no other agent state.

        May run on the plan executor's thread (``on_executor``): it uses only
        ``inputs``, the scenario, the relay context and the planner (which
        nothing else uses).
        """
        own, belief, forecasts = inputs.own, inputs.belief, inputs.forecasts
        # Allocation over the UAVs this one hears (a silent peer leaves it, section 4.3).
        ids = [self.uav_id] + [f.uav_id for f in forecasts]
        ne_now = np.array([[own.n, own.e]] + [f.position_now[:2] for f in forecasts], dtype=float)
        # On the planner thread the wall clock would count the waits for the main thread's GIL
        # turns: its own CPU time is the computation's cost (inline both are the same).
        clock = time.thread_time if on_executor else time.perf_counter
        t0 = clock()
        # `previous` is the allocation being flown (hysteresis); this one is flown from t_start
        assignment = assign_team(ids, ne_now, belief.ids, belief.x, belief.P, self.s.planner, relay=self.relay,
                                 previous=inputs.previous)
        plan = self.planner.plan(inputs.t_start, own, forecasts, belief, assignment)
        dt = clock() - t0
        self.planner_s.append(dt)  # list.append is atomic: safe from the thread
        if not on_executor:
            self.plan_inline_s += dt
        return _PendingPlan(inputs.t_start, own, plan, assignment, tuple(ids[1:]))

    def _plan_result(self, job: _PendingPlan | _PlanJob) -> _PendingPlan:
        """The computed plan of ``job``, waiting for the executor if it is still running."""
        if isinstance(job, _PendingPlan):
            return job
        t0 = time.perf_counter()
        p = job.future.result()  # re-raises the planner's exception, if any
        self.plan_wait_s.append(time.perf_counter() - t0)
        return p

    def close(self) -> None:
        """Finish or cancel the plan being computed (before reading :meth:`stats`)."""
        job, self._pending = self._pending, None
        if isinstance(job, _PlanJob) and not job.future.cancel():
            try:
                job.future.result()
            except Exception:  # a failed plan that will never be flown: nothing to report beyond the count
                self.rejected["plan_error_at_close"] += 1

    def _apply_plan(self, p: _PendingPlan, now: float) -> list[Outgoing]:
        """Fly a computed plan from now: its roll command, gimbal command and COTRACK_PLAN to the team."""
        plan = p.plan
        self.plan, self.plan_t = plan, p.t_start
        self.assignment, self.plan_peers = p.assignment, sorted(p.peers)
        self.roll_cmd = float(plan.roll_cmds[0])
        self.plan_log.append((p.t_start, self.roll_cmd, float(plan.w2), int(plan.cluster),
                              int(p.assignment.for_uav(self.uav_id)[2]), float(plan.j1), float(plan.j2)))
        self._counts["plans"] += 1
        own = p.own
        state = [own.n, own.e, own.chi, own.roll, own.alt]
        out = [self._roll_command(now)]
        if self.vehicle_mode in (None, codec.MODE_GUIDED):
            msg = codec.plan_message(self.d, int(round(p.t_start * 1e6)), self.uav_id, self.period, state,
                                     plan.roll_cmds, plan.gimbal_targets, int(plan.cluster), float(plan.w2))
            out.insert(0, self._to(GCS, msg))
        else:
            # Its vehicle flies a ground station's mode (LOITER, RTL), not this plan: the team would plan
            # around a UAV that is not coming. Without its plans the peers drop it after
            # planner.plan_timeout_periods and share its targets out (QA, session 13); its bearings still go.
            self._counts["plans_withheld_not_guided"] += 1
        g = self._gimbal_command(now)
        if g is not None:
            out.append(g)
        return out

    def _roll_command(self, now: float) -> Outgoing:
        self._last_roll_sent = now
        yaw = self.own.chi if self.own is not None else 0.0
        q = _quaternion(self.roll_cmd, 0.0, yaw)
        # Attitude only: ignore body rates (bits 0-2) and throttle (bit 6).
        mask = 0b0100_0111
        msg = self.d.MAVLink_set_attitude_target_message(
            int(round(now * 1e3)) & 0xFFFFFFFF, self.uav_id, codec.VEHICLE_COMPID, mask, q, 0.0, 0.0, 0.0, 0.0)
        return self._to(self.vehicle_addr, msg)

    def gimbal_point(self, now: float) -> np.ndarray | None:
        """Ground point ``[n, e, 0]`` the gimbal should look at now (the plan's first step)."""
        plan = self.plan
        if plan is None:
            return None
        tid = int(plan.gimbal_targets[0])
        if tid >= 0:
            ids, x, _ = self._estimate_arrays(now)
            if tid in ids:
                row = x[ids.index(tid)]
                return np.array([row[0], row[2], 0.0])
        pt = np.asarray(plan.gimbal_points_ne[0], dtype=float)
        if not np.all(np.isfinite(pt)):
            return None
        return np.array([pt[0], pt[1], 0.0])

    def _gimbal_command(self, now: float) -> Outgoing | None:
        own = self.own
        point = self.gimbal_point(now)
        if own is None or point is None:
            return None
        self._last_gimbal_sent = now
        az, el = los_az_el(np.array([own.n, own.e, -own.alt]), point)
        flags = self.d.GIMBAL_MANAGER_FLAGS_YAW_LOCK  # yaw in the earth frame
        # MAVLink pitch is positive up; our elevation is positive below the horizon.
        msg = self.d.MAVLink_gimbal_manager_set_pitchyaw_message(
            self.uav_id, codec.VEHICLE_COMPID, flags, 0, -float(el), float(az), math.nan, math.nan)
        return self._to(self.vehicle_addr, msg)

    def _estimates(self, now: float) -> list[Outgoing]:
        self._last_estimate_sent = now
        usec = int(round(now * 1e6))
        ids, xs, Ps = self._estimate_arrays(now)
        return [self._to(GCS, codec.estimate_message(self.d, usec, self.sysid, tid, xs[k], Ps[k]))
                for k, tid in enumerate(ids)]

    def _to(self, dest: str, msg: Any) -> Outgoing:
        return Outgoing(dest, stamp(msg, self.sysid, self.compid))

    # ------------------------------------------------------------ reporting

    def rejections(self) -> dict[str, int]:
        """Everything this agent refused: its own counters, its filter's (``filter:``), its peer table's
        (``peers:``)."""
        return merge_rejections(self.rejected, filter=self._estimator.rejected, peers=self.peers.rejected)

    def stats(self) -> dict[str, Any]:
        ms = np.array(self.planner_s) * 1e3
        return {
            "uav_id": self.uav_id,
            "plans": int(self.counts["plans"]),
            "planner_ms_median": float(np.median(ms)) if ms.size else None,
            "planner_ms_p95": float(np.percentile(ms, 95)) if ms.size else None,
            "rejected": dict(self.rejected),
            "estimator_rejected": dict(self.estimator.rejected),
            "peers_rejected": dict(self.peers.rejected),
            "counts": dict(self.counts),
        }


@functools.lru_cache(maxsize=None)
def _ignored_key(mtype: str) -> str:
    """Counter key of a message type the agent ignores (built once per type, not per message)."""
    return f"ignored:{mtype}"


def _quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """``[w, x, y, z]`` of a 3-2-1 (yaw, pitch, roll) attitude, as MAVLink carries it."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]
