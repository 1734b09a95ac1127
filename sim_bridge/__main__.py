"""``python -m sim_bridge SCENARIO``: the simulator as a SITL process, the owner of the clock.

The runner around :class:`sim_bridge.core.SimBridgeCore`:

* one udpin vehicle port ``B + N`` per UAV: what the core addresses to
  ``agent:N`` goes to every peer heard there (agent ``N``, and MAVProxy or
  any client connected with ``udpout:127.0.0.1:B+N``); everything received
  there is handed to the core, which acts only on its own target systems;
* one udpout socket to the gcs's radio port ``B``: the truth feed (``gcs``)
  and the vehicle telemetry and replies for external ground stations
  (``ground``), which the gcs forwards. ``ground`` also goes to the
  vehicle's own port (stations connected there). The truth feed's
  LOCAL_POSITION_NED (component ``codec.SIM_COMPID``) and the vehicle's
  own (its autopilot component) both go to the gcs: it places its radio by
  the first and forwards the second, like the rest of the telemetry. The
  gcs relays its ground stations' commands to a vehicle port from its
  radio port, which therefore never becomes a peer of the vehicle port: it
  gets everything on this socket.

The tlog holds each frame once, however many sockets it went to.

Clock: frame ``k`` is at simulated ``t = k / camera.rate_hz``; the runner
sleeps until ``wall0 + t / speedup``, ticks the core and sends (the gcs's
datagram first, then the agents'), and between frames hands every received
message to the core at the current simulated time. Before the mission clock
starts it sends each vehicle's HEARTBEAT at 1 Hz wall (MAV_STATE_STANDBY)
and waits until every agent and the gcs report ready (their HEARTBEAT's
system_status, see :mod:`cotrack.service`); then it logs "mission clock
started". The services' SYSTEM_TIME tick reports give the tick-lag
statistics and, with ``--lockstep``, hold each frame until every service
has ticked the previous one. At ``t >= duration`` it sends the STATUSTEXT
"mission complete" (system 210) to every peer, writes its statistics and
exits 0.

Impostors: agent ``N`` speaks on vehicle port ``B + N`` only, from the address
its frames first came from (another one only after :data:`AGENT_MOVE_QUIET_S`
of silence: a restarted agent); anything else claiming its system id is
dropped and counted (``dropped:foreign_agent``). Other senders (MAVProxy,
any ground station) may command the vehicles, as on a real autopilot; with
``--signing-key`` only holders of the key.

Deadlines (statistics and status file, key ``deadline``): ``frames_missed``
counts frames that started more than one frame period (wall, at the
speedup) after their schedule; ``stalls`` the times the simulator fell
more than :data:`STALL_WALL_S` behind (a suspended or starved process),
after which its schedule restarts from the frame it is at instead of
running the missed frames back to back (which its agents could not follow:
22 missed periods after an 8 s SIGSTOP; QA), with ``stall_wall_s`` their
total; per agent, the lag of its attitude commands
(simulated time between the frame a command was computed for and the frame
it reached the vehicle) and, per service, the lag of its tick reports,
each as :class:`cotrack.service.Deadline` (``late_frames``,
``missed_periods``: a whole ``planner.period_s`` late).
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.argtypes import path_arg, positive_float
from cotrack.config import Scenario
from cotrack.mavlink import codec
from cotrack.mavlink.transport import LineWriter, MavLink
from cotrack.nodes import parse_address, stamp
from cotrack import service as svc

__all__ = ["SimService", "build_parser", "main", "AGENT_MOVE_QUIET_S", "STALL_WALL_S", "PARAM_LIST_REPEAT_S"]

_MAV_SEVERITY_NOTICE = 5
_MAV_SEVERITY_INFO = 6
#: Wall seconds an agent's address must be silent before another address may speak for it
#: (a restarted agent; a live one sends every frame).
AGENT_MOVE_QUIET_S = 1.0
#: Wall seconds behind its schedule after which the simulator restarts the schedule from the frame it is at
#: (see the module's Deadlines): far beyond a loaded machine's backlog, which it still catches up.
STALL_WALL_S = 1.0
#: Wall seconds between two failsafe log lines of a vehicle flapping in and out of it (the changes in between
#: are counted; see SimService._failsafe_change).
FAILSAFE_LOG_S = 5.0
#: A sender's repeated PARAM_REQUEST_LIST for one vehicle is answered once per this much wall time [s].
PARAM_LIST_REPEAT_S = 0.5


class _TraceWriter(LineWriter):
    """``--trace FILE``: the simulator's truth per frame (CSV, whole rows written every second).

    A killed simulator leaves complete rows only (see
    :class:`~cotrack.mavlink.transport.LineWriter`); a write error (full
    disk) stops the file at its last whole row and the service says so.
    """

    def __init__(self, path: Path, uav_ids: Sequence[int], target_ids: Sequence[int], *,
                 append: bool = False) -> None:
        cols = ["t"]
        for u in uav_ids:
            cols += [f"uav{u}_{c}" for c in ("n", "e", "alt", "chi", "roll", "roll_cmd", "failsafe", "mode")]
        for tid in target_ids:
            cols += [f"target{tid}_{c}" for c in ("n", "vn", "e", "ve")]
        super().__init__(path, header=",".join(cols), flush_interval_s=1.0, append=append)

    def write(self, snap: dict[str, Any]) -> None:  # type: ignore[override]
        row: list[Any] = [f"{snap['time']:.6f}"]
        for i in range(len(snap["uav_ids"])):
            row += [f"{float(snap[k][i]):.9g}" for k in ("uav_n", "uav_e", "uav_alt", "uav_chi", "uav_roll",
                                                          "roll_cmd")]
            row += [int(bool(snap["failsafe"][i])), snap["modes"][i]]
        for x in snap["target_truth"]:
            row += [f"{float(v):.9g}" for v in x]
        self.write_row(row)


class SimService(svc.Service):
    """The simulator behind UDP (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario) -> None:
        super().__init__("sim_bridge", args, scenario, sysid=codec.SIM_SYSID, compid=codec.SIM_COMPID,
                         mav_type=svc.MAV_TYPE_FIXED_WING)
        from cotrack.worldgen import initial_conditions
        from sim_bridge.core import SimBridgeCore

        self.initial = initial_conditions(scenario)
        self.core = SimBridgeCore(scenario, self.initial)
        self.gcs_link = self.connect("gcs", self.plan.host, self.plan.radio)
        # The gcs relays its ground stations' commands from its radio port: it gets the replies and the
        # telemetry on gcs_link (and forwards them once), so a vehicle port never streams to it.
        gcs_radio = self.gcs_link.sock.remote_ip
        self.vehicle_links = {n: self.listen(f"vehicle{n}", self.plan.vehicle(n), never_peers=[gcs_radio])
                              for n in self.uav_ids}
        self._link_uav = {id(link): n for n, link in self.vehicle_links.items()}
        self.frame_dt = 1.0 / scenario.camera.rate_hz
        self.n_frames = int(round(scenario.mission.duration_s / self.frame_dt))
        self.duration = self.n_frames * self.frame_dt
        self.now = 0.0
        self.clock_started = False
        self.agent_state: dict[int, int] = {}      # UAV n -> MAV_STATE of its agent's HEARTBEAT
        self.agent_heard: dict[int, float] = {}
        self.gcs_state: int | None = None
        self.gcs_heard: float | None = None
        self._warned: set[str] = set()
        self.agent_pins: dict[int, list[Any]] = {}  # UAV n -> [its agent's address, wall time last heard]
        self.lateness = svc.Series()    # wall seconds a frame started after its schedule
        self.tick_wall = svc.Series()   # wall seconds of core.tick per frame
        self.command_lag = {n: svc.Series() for n in self.uav_ids}  # sim seconds: now - command stamp
        self._second_agent_warned: set[int] = set()  # UAVs whose second agent was reported
        self._next_config_announce = 0.0  # wall time of the next configuration STATUSTEXT
        self._logged_state: tuple[np.ndarray, np.ndarray] | None = None  # modes and failsafe last logged
        self._failsafe_said: dict[int, tuple[bool, float, int]] = {}  # n -> (state said, wall time, unsaid)
        self._failsafe_times: dict[int, collections.deque[float]] = {}  # n -> wall times of its last changes
        self._param_lists: dict[tuple[Any, int, int | None], float] = {}  # (sender, target, port) -> last answered
        period = scenario.planner.period_s
        self.command_deadline = {n: svc.Deadline(self.frame_dt, period) for n in self.uav_ids}
        self.tick_deadline: dict[str, svc.Deadline] = {}
        self.frames_missed = 0  # frames started more than a frame period (wall, at the speedup) late
        self.stalls = 0         # times the schedule fell more than STALL_WALL_S behind and was restarted
        self.stall_wall_s = 0.0
        self.late_commands: list[tuple[float, int, str, float]] = []  # the first few, for diagnosis
        self.synced: dict[str, float] = {}          # service -> latest simulated time it reported ticking
        self.sync_lag: dict[str, svc.Series] = {}   # sim seconds the services' ticks trail the simulator
        self.lockstep = bool(args.lockstep)
        self.lockstep_timeouts = 0
        self.trace = (_TraceWriter(Path(args.trace), self.uav_ids, [int(t) for t in self.initial.target_ids],
                                   append=False) if args.trace else None)
        if self.trace is not None:
            self.outputs.append(self.trace)

    def output_paths(self) -> list[svc.OutputPath]:
        """The common outputs and the truth trace."""
        out = super().output_paths()
        if self.args.trace:
            out.append(svc.OutputPath("--trace", str(self.args.trace), svc.OUTPUT_RECORD))
        return out

    # ------------------------------------------------------------ routing

    def destinations(self, dest: str) -> list[tuple[MavLink, Any]]:
        kind, num = parse_address(dest)
        if kind == "agent" and num in self.vehicle_links:
            return [(self.vehicle_links[num], None)]
        if kind == "gcs":
            return [(self.gcs_link, None)]
        return []

    def targets_for(self, out: Any) -> list[tuple[MavLink, Any]]:
        """``ground`` is every external station: those on the vehicle's own port and those behind the gcs.

        A message the core sends to both ``agent:N`` and ``ground`` (one
        object) therefore goes once to vehicle port ``N``'s peers and once to
        the gcs, LOCAL_POSITION_NED included: the gcs tells it from its truth
        feed by the component (:func:`gcs.core.is_truth_position`). Before,
        it was kept from the gcs, so no station behind the forward ever got a
        LOCAL_POSITION_NED while SET_MESSAGE_INTERVAL and REQUEST_MESSAGE for
        it were ACCEPTED (QA).
        """
        if out.dest != "ground":
            return self.destinations(out.dest)
        targets: list[tuple[MavLink, Any]] = []
        link = self.vehicle_links.get(int(out.msg.get_srcSystem()))
        if link is not None:
            targets.append((link, None))
        targets.append((self.gcs_link, None))
        return targets

    def heartbeat_links(self) -> list[tuple[MavLink, Any]]:
        return []  # the vehicles' own HEARTBEATs stand for the simulator

    def send_order(self, link: MavLink) -> int:
        # The truth feed before the agents' frames: an agent's reply to a frame must
        # never reach the gcs before the frame's own truth feed (its clock).
        return -1 if link is self.gcs_link else 0

    def _vehicle_heartbeats(self) -> None:
        """Each vehicle's HEARTBEAT while the clock waits (the core's own once it runs)."""
        d = self.d
        base = (d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_SAFETY_ARMED
                | d.MAV_MODE_FLAG_GUIDED_ENABLED | d.MAV_MODE_FLAG_STABILIZE_ENABLED)
        for i, n in enumerate(self.uav_ids):
            hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_FIXED_WING, d.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                             int(self.core.mode[i]), svc.MAV_STATE_STANDBY, 3)
            frame = self.pool.frame(stamp(hb, n, codec.VEHICLE_COMPID))
            if frame is not None:
                self.send_to_all([(self.vehicle_links[n], None), (self.gcs_link, None)], frame)

    # ------------------------------------------------------------ input

    def _drain(self, links: Sequence[MavLink]) -> None:
        for link in links:
            for msg, addr in link.poll():
                self._on_message(link, msg, addr)

    def _agent_source_ok(self, link: MavLink, src: int, addr: Any) -> bool:
        """An agent speaks on its own vehicle port from one address (another after it fell silent).

        Frames claiming agent ``n`` on another vehicle's port, or from a
        second address while the first is alive, are impostors: dropped and
        counted (``dropped:foreign_agent``), so neither the clock's readiness
        and lockstep nor the deadline statistics can be forged.
        """
        n = src - 100
        if self._link_uav.get(id(link)) != n:
            self.counts["dropped:foreign_agent"] += 1
            return False
        t = time.monotonic()
        pin = self.agent_pins.get(n)
        if pin is None or pin[0] == addr or t - pin[1] > AGENT_MOVE_QUIET_S:
            if pin is not None and pin[0] != addr:
                self.log.info("agent %d now at %s:%d", n, *addr)
            self.agent_pins[n] = [addr, t]
            return True
        if n not in self._second_agent_warned:  # said once per UAV: a second `uav_agent --id N` running?
            self._second_agent_warned.add(n)
            self.log.warning("agent %d also speaks from %s:%d while %s:%d flies it: a second uav_agent --id %d? "
                             "its frames are dropped (dropped:foreign_agent)", n, *addr, *pin[0], n)
        self.counts["dropped:foreign_agent"] += 1
        return False

    def _on_message(self, link: MavLink, msg: Any, addr: Any = None) -> None:
        src = msg.get_srcSystem()
        mtype = msg.get_type()
        if 101 <= src <= 100 + codec.MAX_UAVS and addr is not None:
            if (src - 100) in self.command_lag:
                if not self._agent_source_ok(link, src, addr):
                    return
            elif mtype in ("HEARTBEAT", "SYSTEM_TIME"):  # the runners' protocol from no agent of the mission
                self.counts["dropped:foreign_agent"] += 1
                return
        # The gcs's own keep-alives and tick reports come on the gcs link only.
        service = (src == codec.GCS_SYSID and link is self.gcs_link) or 101 <= src <= 100 + codec.MAX_UAVS
        if service and mtype == "HEARTBEAT":
            self._on_keepalive(link, msg, src)
            return
        if service and mtype == "SYSTEM_TIME":
            self._on_time_report(msg, src)
            return
        if 101 <= src <= 100 + codec.MAX_UAVS and (src - 100) in self.command_lag:
            t = svc.sim_stamp(msg)
            if t is not None and self.clock_started:
                lag = self.now - t
                self.command_lag[src - 100].add(lag)
                if mtype == "SET_ATTITUDE_TARGET":
                    self.command_deadline[src - 100].add(lag)
                if lag > 1e-9 and len(self.late_commands) < 50:
                    self.late_commands.append((round(self.now, 3), src - 100, mtype, round(lag, 3)))
        if mtype == "PARAM_REQUEST_LIST" and not self._param_list_due(addr, msg.target_system,
                                                                      self._link_uav.get(id(link))):
            self.counts["dropped:param_list_repeat"] += 1
            return
        self.route(self.core.handle(msg, self.now, vehicle=self._link_uav.get(id(link))))

    def _param_list_due(self, addr: Any, target: int, port: int | None = None) -> bool:
        """Whether a PARAM_REQUEST_LIST from ``addr`` for ``target`` on vehicle ``port``'s link is answered: once
        per sender, target, port and :data:`PARAM_LIST_REPEAT_S` of wall time (the gcs relays a broadcast
        request to every vehicle port from its one address: each vehicle answers it).

        Each costs a whole parameter table; three 65 kB datagrams of them (14,000 requests, 125,000 replies)
        stalled the mission clock by 4 s (QA, session 13). A ground station asks once, and again only
        after a time-out of seconds.
        """
        key = (addr, int(target), port)
        t = time.monotonic()
        if t - self._param_lists.get(key, -math.inf) < PARAM_LIST_REPEAT_S:
            return False
        self._param_lists[key] = t
        return True

    def _on_time_report(self, msg: Any, src: int) -> None:
        """A service has ticked up to ``time_boot_ms`` (see :meth:`cotrack.service.Service.time_report`)."""
        t = int(msg.time_boot_ms) / 1e3
        name = "gcs" if src == codec.GCS_SYSID else f"agent{src - 100}"
        if t > self.synced.get(name, -1.0):
            self.synced[name] = t
        if self.clock_started:
            lag = max(0.0, self.now - t)
            self.sync_lag.setdefault(name, svc.Series()).add(lag)
            dl = self.tick_deadline.get(name)
            if dl is None:
                dl = self.tick_deadline[name] = svc.Deadline(self.frame_dt, self.s.planner.period_s)
            dl.add(lag)

    def _in_step(self, t: float) -> bool:
        """Every agent and the gcs have reported ticking ``t`` (lockstep)."""
        eps = 1e-6
        return all(self.synced.get(f"agent{n}", -1.0) >= t - eps for n in self.uav_ids) and \
            self.synced.get("gcs", -1.0) >= t - eps

    def _on_keepalive(self, link: MavLink, msg: Any, src: int) -> None:
        t = time.monotonic()
        if src == codec.GCS_SYSID:
            if self.gcs_heard is None:
                self.log.info("gcs heard")
                self._next_config_announce = 0.0  # it reports ready once it has seen the configuration
            self.gcs_state, self.gcs_heard = int(msg.system_status), t
            return
        n = src - 100
        if self._link_uav.get(id(link)) != n:
            self.counts["agent_on_wrong_port"] += 1
            return
        if n not in self.agent_heard:
            self.log.info("agent %d heard", n)
            self._next_config_announce = 0.0  # it reports ready once it has seen the configuration
            if not self.clock_started:
                self._vehicle_heartbeats()  # answer at once: the agent becomes ready sooner
        self.agent_state[n], self.agent_heard[n] = int(msg.system_status), t

    def _missing(self) -> list[str]:
        missing = [f"uav_agent {n}" for n in self.uav_ids if self.agent_state.get(n) not in svc.READY_STATES]
        if self.gcs_state not in svc.READY_STATES:
            missing.append("gcs")
        return missing

    def _housekeeping(self) -> None:
        t = time.monotonic()
        self.check_parent()
        if t >= self._next_config_announce:  # 1 Hz wall: a service started (or restarted) late hears it too
            self._next_config_announce = t + svc.HEARTBEAT_PERIOD_S
            frame = self._statustext_frame(_MAV_SEVERITY_INFO, f"{svc.CONFIG_ANNOUNCE}{svc.config_id(self.s)}")
            if frame is not None:  # to each vehicle's own agent only: a MAVProxy on the port is not told
                agents = [(link, self.agent_pins[n][0]) for n, link in self.vehicle_links.items()
                          if n in self.agent_pins]
                self.send_to_all([*agents, (self.gcs_link, None)], frame)
        for n in self.uav_ids:
            heard = self.agent_heard.get(n)
            key = f"agent{n}"
            if heard is not None and t - heard > self.args.peer_timeout:
                if key not in self._warned:
                    self._warned.add(key)
                    self.log.warning("no HEARTBEAT from agent %d for %.1f s (wall)", n, self.args.peer_timeout)
            elif key in self._warned and heard is not None:
                self._warned.discard(key)
                self.log.info("agent %d heard again", n)
        if self.gcs_heard is not None and t - self.gcs_heard > self.args.peer_timeout:
            if "gcs" not in self._warned:
                self._warned.add("gcs")
                self.log.warning("no HEARTBEAT from the gcs for %.1f s (wall)", self.args.peer_timeout)
        elif "gcs" in self._warned:
            self._warned.discard("gcs")
            self.log.info("gcs heard again")

    # ------------------------------------------------------------ loop

    def _wait_for_peers(self) -> bool:
        """Heartbeats at 1 Hz wall until every agent and the gcs are ready; False if stopped."""
        self.write_status("waiting", force=True, sim_t=0.0, clock_started=False, missing=self._missing())
        next_hb = 0.0
        last_missing: list[str] | None = None
        t_wait = time.monotonic()
        while self.stop_reason is None:
            t = time.monotonic()
            if t >= next_hb:
                self._vehicle_heartbeats()
                next_hb = t + svc.HEARTBEAT_PERIOD_S
            self._drain(self.poller.wait(min(0.1, max(0.0, next_hb - time.monotonic()))))
            self._housekeeping()
            missing = self._missing()
            if missing != last_missing:
                if missing:
                    self.log.info("waiting for %s", ", ".join(missing))
                last_missing = missing
            if not missing:
                self.log.info("all peers ready after %.2f s", time.monotonic() - t_wait)
                return True
            self.write_status("waiting", sim_t=0.0, clock_started=False, missing=missing)
        return False

    def _wait_in_step(self, t: float) -> None:
        """``--lockstep``: hold the next frame until every service has ticked ``t`` (bounded wait)."""
        limit = time.monotonic() + self.args.lockstep_timeout
        while self.stop_reason is None and not self._in_step(t):
            if time.monotonic() > limit:
                self.lockstep_timeouts += 1
                self.log.warning("lockstep: no tick report for t=%.3f s within %.1f s from %s", t,
                                 self.args.lockstep_timeout,
                                 ", ".join(k for k in [*(f"agent{n}" for n in self.uav_ids), "gcs"]
                                           if self.synced.get(k, -1.0) < t - 1e-6))
                return
            self._drain(self.poller.wait(0.05))

    def _frame(self, k: int) -> None:
        self.now = k * self.frame_dt
        t0 = time.perf_counter()
        self.route(self.core.tick(self.now))
        self.tick_wall.add(time.perf_counter() - t0)
        self.note_tick(self.now)
        self._log_vehicle_changes()
        if self.trace is not None:
            self.trace.write(self.core.truth_snapshot())

    def _log_vehicle_changes(self) -> None:
        """One log line per mode change (MAVProxy's `mode loiter`, ...) and per failsafe entry and exit."""
        core = self.core
        if self._logged_state is not None:
            modes, failsafe = self._logged_state
            for i in np.flatnonzero((core.mode != modes) | (core.failsafe != failsafe)):
                from sim_bridge.core import MODE_NAMES  # (only on a change: this runs every frame)

                n = self.uav_ids[i]
                if core.mode[i] != modes[i]:
                    self.log.info("vehicle %d: mode %s -> %s at t=%.1f s", n, MODE_NAMES.get(int(modes[i]), modes[i]),
                                  MODE_NAMES.get(int(core.mode[i]), core.mode[i]), self.now)
                if core.failsafe[i] != failsafe[i]:
                    self._failsafe_change(i)
        self._logged_state = (core.mode.copy(), core.failsafe.copy())

    def _failsafe_change(self, i: int, *, final: bool = False) -> None:
        """Log vehicle ``i``'s failsafe entry or exit; a vehicle flapping between them, one line per
        :data:`FAILSAFE_LOG_S` of wall time with the changes in between counted; ``final``: at the
        mission's end, the state in force if the last line said otherwise.

        Every entry and exit is said, unless two changes of this vehicle came within the
        :data:`FAILSAFE_LOG_S` before it: an FS_CMD_TMO set (PARAM_SET) below the agent's command
        interval flipped the failsafe twice a second, 83 lines in 40 s (QA, session 13).
        """
        n, on = self.uav_ids[i], bool(self.core.failsafe[i])
        said, last, quiet = self._failsafe_said.get(n, (False, -math.inf, 0))
        t = time.monotonic()
        if final:
            if on == said:
                return
        else:
            recent = self._failsafe_times.setdefault(n, collections.deque(maxlen=2))
            flapping = len(recent) == 2 and t - recent[0] < FAILSAFE_LOG_S
            recent.append(t)
            if flapping and t - last < FAILSAFE_LOG_S:
                self._failsafe_said[n] = (said, last, quiet + 1)
                return
        more = f" ({quiet} change{'' if quiet == 1 else 's'} not logged before)" if quiet else ""
        if on:
            self.log.warning("vehicle %d: no command for %.1f s: failsafe orbit at t=%.1f s%s", n,
                             float(self.core.params[i]["FS_CMD_TMO"]), self.now, more)
        else:
            self.log.info("vehicle %d: commanded again, failsafe orbit left at t=%.1f s%s", n, self.now, more)
        self._failsafe_said[n] = (on, t, 0)

    def run(self) -> int:
        self.log.info("simulator: %d vehicles, %d frames of %.3f s (%.1f s), speedup %g", len(self.uav_ids),
                      self.n_frames, self.frame_dt, self.duration, self.speedup)
        if not self._wait_for_peers():
            self.log.info("stopping (%s) before the mission clock started", self.stop_reason)
            self.write_stats(self._extra_stats(False))
            return svc.EXIT_OK
        self.clock_started = True
        wall0 = wall_start = time.monotonic()  # wall0: the schedule's origin (lockstep moves it)
        self.log.info("mission clock started")
        self.write_status("running", force=True, sim_t=0.0, clock_started=True, wall0_unix=time.time(),
                          duration_s=self.duration, missing=[])
        next_progress = 10.0
        k = 0
        while k <= self.n_frames and self.stop_reason is None:
            due = wall0 + k * self.frame_dt / self.speedup
            # Between frames: commands are handled at the current simulated time.
            while self.stop_reason is None:
                remaining = due - time.monotonic()
                if remaining <= 0:
                    break
                self._drain(self.poller.wait(min(remaining, 0.1)))
            self._drain(self.poller.wait(0.0))
            if self.lockstep and k > 0:
                self._wait_in_step(self.now)
                # The schedule restarts from here: lockstep runs at most `speedup` times wall.
                late = time.monotonic() - due
                if late > 0:
                    wall0 += late
                    due += late
            late = max(0.0, time.monotonic() - due)
            self.lateness.add(late)
            if late > self.frame_dt / self.speedup:
                self.frames_missed += 1
            if late > STALL_WALL_S and not self.lockstep:
                # Suspended or starved: resume the schedule from this frame (the mission runs late by
                # the stall) rather than sprint through the missed frames faster than anyone can follow.
                wall0 += late
                self.stalls += 1
                self.stall_wall_s += late
                self.log.warning("the simulator fell %.1f s (wall) behind its schedule at t=%.1f s (a suspended or "
                                 "starved process): its clock resumes from here instead of running %d frames "
                                 "back to back", late, self.now, int(late * self.speedup / self.frame_dt))
            self._frame(k)
            self._housekeeping()
            self.write_status("running", sim_t=round(self.now, 3))
            if self.now >= next_progress - 1e-9:
                self.log.info("sim time %.1f s of %.1f s (%.2fx wall)", self.now, self.duration,
                              self.now / max(time.monotonic() - wall_start, 1e-9))
                next_progress += 10.0
            k += 1
        wall_run = time.monotonic() - wall_start
        for i in range(len(self.uav_ids)):  # a failsafe state the rate limit left unsaid
            self._failsafe_change(i, final=True)
        complete = k > self.n_frames
        if complete:
            self.log.info("mission complete at t=%.3f s after %.2f s wall (%.2fx)", self.now, wall_run,
                          self.now / max(wall_run, 1e-9))
            self._announce_complete()
            self.write_status("done", force=True, sim_t=round(self.now, 3))
        else:
            self.log.info("stopping (%s) at t=%.3f s", self.stop_reason, self.now)
        self.write_stats(self._extra_stats(complete, wall_run))
        return svc.EXIT_OK

    def _statustext_frame(self, severity: int, text: str) -> bytes | None:
        """The simulator's (system SIM_SYSID) STATUSTEXT ``text``, encoded; None if it cannot be."""
        msg = stamp(self.d.MAVLink_statustext_message(severity, text.encode("ascii")), codec.SIM_SYSID,
                    codec.SIM_COMPID)
        return self.pool.frame(msg)

    def _announce_complete(self) -> None:
        """STATUSTEXT "mission complete" to every peer, three times (UDP; duplicates are harmless)."""
        for _ in range(3):
            frame = self._statustext_frame(_MAV_SEVERITY_NOTICE, f"{svc.MISSION_COMPLETE} t={self.now:.3f}")
            if frame is not None:
                self.send_to_all([(link, None) for link in [*self.vehicle_links.values(), self.gcs_link]], frame)
            t_end = time.monotonic() + 0.05
            while time.monotonic() < t_end:
                self._drain(self.poller.wait(max(0.0, t_end - time.monotonic())))

    def _extra_stats(self, complete: bool, wall_run: float | None = None) -> dict[str, Any]:
        counters = self.core.counters()
        return {
            "exit_reason": "mission complete" if complete else self.stop_reason,
            "sim_t": self.now,
            "duration_s": self.duration,
            "speedup": self.speedup,
            "achieved_speedup": round(self.now / wall_run, 3) if wall_run else None,
            "frame_lateness_ms": self.lateness.summary(1e3, 3),
            "tick_wall_ms": self.tick_wall.summary(1e3, 3),
            "busy_s": round(math.fsum(self.tick_wall.values), 6),
            "command_lag_s": {str(n): s.summary() for n, s in self.command_lag.items()},
            "late_commands": self.late_commands,
            "tick_lag_s": {k: v.summary() for k, v in sorted(self.sync_lag.items())},
            "lockstep": self.lockstep,
            "lockstep_timeouts": self.lockstep_timeouts,
            "core": {"counters": counters, "rejected": dict(self.core.rejected), "ignored": dict(self.core.ignored)},
            "failsafe_entries": int(counters.get("failsafe_entries", 0)),
            "deadline": self.deadline(),
        }

    def deadline(self) -> dict[str, Any]:
        """Frames started late, the agents' command and the services' tick deadlines (module docstring)."""
        return {"frame_s": self.frame_dt, "period_s": self.s.planner.period_s,
                "frames": len(self.lateness.values), "frames_missed": self.frames_missed,
                "stalls": self.stalls, "stall_wall_s": round(self.stall_wall_s, 3),
                "commands": {str(n): d.summary() for n, d in self.command_deadline.items()},
                "ticks": {k: d.summary() for k, d in sorted(self.tick_deadline.items())}}

    def status_extra(self) -> dict[str, Any]:
        out: dict[str, Any] = {"rejected": dict(self.core.rejected), "deadline": self.deadline(),
                               "failsafe": [bool(f) for f in self.core.failsafe],
                               "modes": [int(m) for m in self.core.mode]}
        return out

    def close(self) -> None:
        super().close()  # closes the trace too (one of self.outputs)


def build_parser() -> argparse.ArgumentParser:
    p = svc.service_parser(
        "sim_bridge",
        "Run the simulator (truth, physics, cameras; N fixed-wing MAVLink vehicles) as a SITL process. "
        "It owns the mission clock and starts it once every agent and the gcs are up.",
        epilog="MAVProxy can fly along: mavproxy.py --master udpout:127.0.0.1:<B+N> (vehicle N).")
    p.add_argument("--lockstep", action="store_true",
                   help="hold each frame until every agent and the gcs have reported ticking the previous one "
                        "(the same mission whatever the machine's speed; --speedup becomes a maximum)")
    p.add_argument("--lockstep-timeout", type=positive_float, default=5.0, metavar="S",
                   help="wall seconds a lockstep frame waits for a silent service before going on (default 5)")
    p.add_argument("--trace", metavar="FILE", type=path_arg,
                   help="write the truth of every frame (UAV states, roll commands, failsafe, targets) as CSV")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return svc.run_main(SimService, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
