"""``python -m uav_agent SCENARIO --id N``: one UAV's agent as a SITL process.

The runner around :class:`uav_agent.core.AgentCore` (system ``100 + N``):

* vehicle link: udpout to the sim_bridge's vehicle port ``B + N`` (the
  on-board wire): telemetry and camera detections in, roll and gimbal
  commands out;
* radio link: udpout to the gcs's radio port ``B``: bearings, plans and
  estimates out, the radio's deliveries from the other agents in.

"now" is the newest stamp (``time_usec`` / ``time_boot_ms``) of the own
vehicle's messages, never the wall clock; the core is ticked whenever it
advances (see :class:`cotrack.service.StampClock`). HEARTBEAT at 1 Hz wall
on both links (MAV_TYPE_ONBOARD_CONTROLLER); MAV_STATE_CRITICAL after
``--peer-timeout`` wall seconds without the vehicle. On the simulator's
"mission complete" the agent keeps receiving for ``--drain`` wall seconds
(the radio's last deliveries), writes its statistics (``--stats``) and
exits 0.

Plans are computed on a planner thread (``--plan-inline``: inside the tick,
as in-process): the tick ``planner.lead_frames`` ahead of a period takes the
plan's inputs and submits it, the frames until the period starts keep their
commands on time, and the tick that starts it flies the result (the same plan
as inline, bit for bit; see ``AgentCore(plan_executor=...)``).

Failures: with ``--sim-timeout S`` the agent exits cleanly (code 3) when its
vehicle has been silent for ``S`` wall seconds, counted from the start when
it was never heard (default: it reports the loss and waits); a vehicle not
heard within ``--peer-timeout`` of the start is said once ("waiting for the
simulator (nothing heard yet ...)"), the HEARTBEAT staying MAV_STATE_BOOT. It
logs every peer whose plans stop (``PeerTable`` inactive after
``planner.plan_timeout_periods`` periods) or resume, and
every change of the team allocation it plans with; the status file shows
the active peers and the allocation (``peers_active``, ``allocation``).
Both links read only the datagrams of their own peer (the simulator's
vehicle port, the gcs's radio port); anything else is dropped and counted
(``foreign_source``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.argtypes import non_negative_float
from cotrack.config import Scenario
from cotrack.mavlink import codec
from cotrack.mavlink.transport import MavLink
from cotrack.nodes import parse_address
from cotrack import service as svc

__all__ = ["AgentService", "build_parser", "main"]

#: The interpreter's thread switch interval with the planner thread on [s].
PLAN_SWITCH_INTERVAL_S = 0.001


def _summary_ms(values: Sequence[float]) -> dict[str, Any]:
    series = svc.Series()
    series.values = [float(v) for v in values]
    return series.summary(1e3, 3)


class AgentService(svc.Service):
    """The agent of UAV ``uav_id`` behind UDP (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario) -> None:
        n = int(args.id)
        if not 1 <= n <= scenario.uavs.count:
            raise ValueError(f"--id must be a UAV of the scenario, 1..{scenario.uavs.count} (got {n})")
        super().__init__(f"uav_agent.{n}", args, scenario, sysid=codec.AGENT_SYSID(n),
                         compid=codec.AGENT_COMPID, mav_type=svc.MAV_TYPE_ONBOARD_CONTROLLER)
        from cotrack.worldgen import initial_conditions
        from uav_agent.core import AgentCore

        self.n = n
        # Plans are computed on a thread of their own (unless --plan-inline), so that the frames
        # between a plan's start and its period keep their commands on time.
        self.plan_executor = (None if args.plan_inline
                              else ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"planner-{n}"))
        if self.plan_executor is not None:
            # The frame's messages wait for the planner's GIL at most this long (default 5 ms,
            # half a frame at 10x): the planner yields it every millisecond.
            sys.setswitchinterval(PLAN_SWITCH_INTERVAL_S)
        self.core = AgentCore(scenario, n, initial_conditions(scenario), plan_executor=self.plan_executor)
        self.vehicle_link = self.connect("vehicle", self.plan.host, self.plan.vehicle(n))
        self.radio_link = self.connect("radio", self.plan.host, self.plan.radio)
        self.clock = svc.StampClock()
        self.heard_vehicle: float | None = None  # monotonic wall time of the last vehicle message
        self._mode_said: int | None = None  # the vehicle's mode last reported (_report_mode)
        self.heard_gcs: float | None = None
        self.lost = False
        self.complete = False
        self.tick_wall = svc.Series()  # wall seconds per core.tick
        self.plan_wall = svc.Series()  # seconds per plan computation: wall inline, the thread's CPU on it
        self._plans_seen = 0  # plan computations already put into plan_wall
        #: plan computations (allocation and planner) longer than a control period of wall time at the
        #: speedup; on the planner thread the nearer deadline is the lead, whose overruns are the waits
        #: of the ticks that start a period (``control.plan_wait_ms``)
        self.plans_over_budget = 0
        self._peers_active: list[int] | None = None
        self._allocation: tuple[Any, ...] | None = None

    def destinations(self, dest: str) -> list[tuple[MavLink, Any]]:
        kind, num = parse_address(dest)
        if kind == "vehicle" and num == self.n:
            return [(self.vehicle_link, None)]
        if kind == "gcs":
            return [(self.radio_link, None)]
        return []

    def heartbeat_links(self) -> list[tuple[MavLink, Any]]:
        return [(self.vehicle_link, None), (self.radio_link, None)]

    # ------------------------------------------------------------ loop

    def _tick(self, now: float) -> None:
        flown = len(self.core.plan_log)
        t0 = time.perf_counter()
        self.route(self.core.tick(now))
        dt = time.perf_counter() - t0
        self.note_tick(now)
        self.tick_wall.add(dt)
        self.clock.ticked = now
        self._note_plans()
        if len(self.core.plan_log) != flown:  # a period started with its plan
            self._report_team(now)
        frame = self.time_report(now)
        if frame is not None:  # to the simulator and to the radio (both pace --lockstep on it)
            self.send_to_all([(self.vehicle_link, None), (self.radio_link, None)], frame)

    def _note_plans(self) -> None:
        """Put the plan computations finished since the last call into ``plan_wall`` and the budget count."""
        samples = self.core.planner_s
        budget = self.s.planner.period_s / self.speedup
        while self._plans_seen < len(samples):
            dt = samples[self._plans_seen]
            self._plans_seen += 1
            self.plan_wall.add(dt)
            if dt > budget:
                self.plans_over_budget += 1

    def _on_message(self, link: MavLink, msg: Any) -> None:
        src = msg.get_srcSystem()
        mtype = msg.get_type()
        if mtype == "HEARTBEAT" and src == codec.GCS_SYSID:
            self.heard_gcs = time.monotonic()  # keep-alive, not core traffic
            return
        if svc.announced_config(msg) is not None or svc.is_mission_complete(msg):
            # the simulator's word only (on the vehicle link, from its system): the radio relays other
            # agents' frames, and a forged announcement or end would stop the agent (review)
            if link is not self.vehicle_link or src != codec.SIM_SYSID:
                self.counts["dropped:sim_text_not_from_simulator"] += 1
            elif not self.check_sim_config(msg):  # the configuration (checked there), else the end
                self.complete = True
            return
        if link is self.vehicle_link and src == self.n:
            self.heard_vehicle = time.monotonic()
            rewinds = self.clock.rewinds
            due = self.clock.observe(msg)
            svc.warn_rewind(self.clock, rewinds, self.log)
            if due is not None:
                self._tick(due)
        self.route(self.core.handle(msg, self.clock.now))
        if link is self.vehicle_link and self.core.vehicle_mode != self._mode_said:
            self._report_mode(self.core.vehicle_mode)

    def _report_mode(self, mode: int | None) -> None:
        """Say when the vehicle leaves GUIDED (a ground station's ``mode loiter``) and when it is back.

        Out of GUIDED the vehicle refuses the agent's roll and gimbal commands (``rejected.not_guided``
        at the simulator); the agent said nothing of it while it planned on (QA, session 13).
        """
        if mode is None:
            return
        name = codec.ARDUPLANE_MODES.get(mode, f"mode {mode}")
        if mode != codec.MODE_GUIDED:
            self.log.warning("vehicle %d is in %s at t=%.1f s: it flies that mode and refuses this agent's "
                             "commands until it is back in GUIDED; its plans are withheld from the team",
                             self.n, name, self.clock.now)
        elif self._mode_said is not None:
            self.log.info("vehicle %d is back in GUIDED at t=%.1f s: flying the plans again", self.n,
                          self.clock.now)
        self._mode_said = mode

    def _report_team(self, now: float) -> None:
        """Log the peers whose plans stopped or resumed, and a new team allocation (when a plan is flown).

        Both as the flown plan was made: its peers and its allocation (computed a frame ahead).
        """
        active = sorted(self.core.plan_peers)
        if self._peers_active is not None:
            timeout = self.core.peers.timeout_s
            for u in sorted(set(self._peers_active) - set(active)):
                self.log.warning("peer %d inactive at t=%.1f s: no plan for %.1f s; planning without it",
                                 u, now, timeout)
            for u in sorted(set(active) - set(self._peers_active)):
                self.log.info("peer %d active at t=%.1f s", u, now)
        self._peers_active = active
        a = self.core.assignment
        relay = a.relay_mask
        key = (tuple(int(u) for u in a.uav_ids), tuple(int(c) for c in a.uav_cluster),
               tuple(int(f) for f in a.uav_focus), tuple(bool(r) for r in relay))
        if key != self._allocation:
            self._allocation = key
            self.log.info("allocation at t=%.1f s: %s", now, ", ".join(
                f"UAV {u} -> relay at [{p[0]:.0f}, {p[1]:.0f}]" if r else f"UAV {u} -> cluster {c} (focus target {f})"
                for u, c, f, r, p in zip(*key, a.uav_relay_ne)) or "none")

    def status_extra(self) -> dict[str, Any]:
        a = self.core.assignment
        clusters: dict[str, list[int]] = {}
        for tid, lab in zip(a.target_ids.tolist(), a.labels.tolist()):
            if lab >= 0:
                clusters.setdefault(str(lab), []).append(int(tid))
        return {"peers_active": self._peers_active or [], "plans": len(self.core.plan_log),
                "plans_over_budget": self.plans_over_budget,
                "allocation": {"team": [int(u) for u in a.uav_ids],
                               "cluster": {str(u): int(c) for u, c in zip(a.uav_ids, a.uav_cluster)},
                               "focus": {str(u): int(f) for u, f in zip(a.uav_ids, a.uav_focus)},
                               "relay": {str(u): [float(p[0]), float(p[1])]
                                         for u, p in zip(a.uav_ids[a.relay_mask], a.uav_relay_ne[a.relay_mask])},
                               "clusters": clusters},
                "rejected": dict(self.core.rejected)}

    def _housekeeping(self) -> None:
        t = time.monotonic()
        self.check_parent()
        if self.peer_silent("vehicle", self.heard_vehicle, self.args.peer_timeout, t):
            if not self.lost:
                self.lost = True
                self.log.warning("no message from vehicle %d for %.1f s (wall): MAV_STATE_CRITICAL",
                                 self.n, self.args.peer_timeout)
                if self.config_confirmed:  # every ready state waits for it: the simulator counts CRITICAL too
                    self.set_mav_state(svc.MAV_STATE_CRITICAL)
        elif self.heard_vehicle is not None:
            if self.lost:
                self.lost = False
                self.log.info("vehicle %d heard again", self.n)
            if self.config_confirmed:  # ready once the simulator's mission is known to be ours
                self.set_mav_state(svc.MAV_STATE_ACTIVE if self.clock.seen else svc.MAV_STATE_STANDBY)
        self.watch_simulator(self.heard_vehicle, self.lost, t,
                             f"on the link to vehicle {self.n}, {self.plan.host}:{self.plan.vehicle(self.n)}")
        self.send_heartbeat(now_wall=t)
        state = "running" if self.clock.seen else ("ready" if self.heard_vehicle else "waiting")
        self.write_status(state, sim_t=round(self.clock.now, 3),
                          missing=[] if self.heard_vehicle else [f"vehicle {self.n}"])

    def run(self) -> int:
        try:
            return self._run()
        finally:  # also when the loop raises: the plan being computed ends before the statistics
            self._stop_planner()

    def _stop_planner(self) -> None:
        self.core.close()
        if self.plan_executor is not None:
            self.plan_executor.shutdown(wait=True)
        self._note_plans()

    def _run(self) -> int:
        self.log.info("agent of UAV %d (system %d): vehicle link -> %s:%d, radio -> %s:%d", self.n, self.sysid,
                      self.plan.host, self.plan.vehicle(self.n), self.plan.host, self.plan.radio)
        self.send_heartbeat(force=True)
        while self.stop_reason is None and not self.complete:
            # The radio's deliveries first: they were released before the frame now waiting on
            # the vehicle link (the order of the in-process bus).
            for link in sorted(self.poller.wait(0.1), key=lambda lk: lk is not self.radio_link):
                for msg, _addr in link.poll():
                    self._on_message(link, msg)
                    if self.complete:
                        break
            due = self.clock.due()
            if due is not None:
                self._tick(due)
            self._housekeeping()
        if self.complete:
            self.log.info("mission complete at t=%.3f s: draining %.2f s", self.clock.now, self.args.drain)
            # The radio's deliveries of the last frame may still be on their way: take them
            # (handled at the final time, no further tick), so nothing sent to us is lost.
            t_end = time.monotonic() + self.args.drain
            while self.stop_reason is None and time.monotonic() < t_end:
                for link in self.poller.wait(max(0.0, min(0.05, t_end - time.monotonic()))):
                    for msg, _addr in link.poll():
                        if (msg.get_type() == "HEARTBEAT" or svc.is_mission_complete(msg)
                                or svc.announced_config(msg) is not None):
                            continue
                        self.route(self.core.handle(msg, self.clock.now))
            self.write_status("done", force=True, sim_t=round(self.clock.now, 3))
        else:
            self.log.info("stopping (%s) at t=%.3f s", self.stop_reason, self.clock.now)
        self._stop_planner()
        self.write_stats(self._extra_stats())
        if self.stop_reason == svc.CONFIG_MISMATCH:
            return svc.EXIT_USAGE
        return svc.EXIT_PEER_LOST if self.stop_reason == svc.SIM_LOST else svc.EXIT_OK

    def _extra_stats(self) -> dict[str, Any]:
        core = self.core.stats()
        return {
            "exit_reason": "mission complete" if self.complete else self.stop_reason,
            "uav_id": self.n,
            "sim_t": self.clock.now,
            "core": core,
            # raw planner samples: the launcher merges them into the mission's planner_ms
            "planner_s": [round(float(v), 7) for v in self.core.planner_s],
            "tick_wall_ms": self.tick_wall.summary(1e3, 3),
            "busy_s": round(math.fsum(self.tick_wall.values), 6),
            # the ticks' time less their planning (inline) and their waits for the planner thread
            "estimation_s": round(max(math.fsum(self.tick_wall.values) - self.core.plan_inline_s
                                      - math.fsum(self.core.plan_wait_s), 0.0), 6),
            # a plan computed for longer than a control period of wall time cannot be flown in time
            "control": {"plans": len(self.core.plan_log), "plan_wall_ms": self.plan_wall.summary(1e3, 3),
                        "budget_ms": round(1e3 * self.s.planner.period_s / self.speedup, 3),
                        "plans_over_budget": self.plans_over_budget,
                        "planning": "inline" if self.plan_executor is None else "thread",
                        # how long the ticks that started a period waited for their plan (thread only)
                        "plan_wait_ms": _summary_ms(self.core.plan_wait_s)},
            "peers_active": self._peers_active or [],
        }


def build_parser() -> argparse.ArgumentParser:
    p = svc.service_parser(
        "uav_agent",
        "Run the agent of one UAV (estimation, allocation, planning) as a SITL process over MAVLink 2 / UDP.",
        epilog="Starts with the other services (see `cotrack sitl`); its clock is the simulator's stamps.")
    p.add_argument("--id", type=int, required=True, metavar="N", help="UAV number N (1-based, system id 100+N)")
    p.add_argument("--drain", type=non_negative_float, default=0.5, metavar="S",
                   help="wall seconds to keep receiving after the mission ends (default 0.5)")
    p.add_argument("--plan-inline", action="store_true",
                   help="compute each plan inside the tick that is due, as the in-process runner does "
                        "(default: on a planner thread, so the frames until the plan's period starts "
                        "keep their commands on time)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return svc.run_main(AgentService, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
