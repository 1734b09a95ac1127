"""``python -m gcs SCENARIO``: the radio emulation and ground station as a SITL process.

The runner around :class:`gcs.core.GcsCore` (system 200):

* radio port ``B`` (udpin): the agents' radio traffic in, the radio's
  deliveries out to the addressed agent (its address is learnt from the
  frames it sends); the sim_bridge's truth feed and vehicle telemetry in.
* monitor port ``B + 99`` (udpin, reserved for the monitor): what the core
  addresses to ``ground`` goes to every peer heard there.
* forward (udpout, ``--forward HOST:PORT``, default 127.0.0.1:14550; off
  with ``--no-forward``): what the core addresses to ``ground`` (vehicle
  telemetry as received, the station's COTRACK_LINK_STATUS and estimates);
  commands coming back with ``target_system N`` are relayed unchanged to
  the simulator's vehicle port ``B + N`` (``0``: every vehicle), from the
  radio port, which a vehicle port never streams to: the replies come back
  on the simulator's own link and reach the forward once, like the
  telemetry.

The tlog records each frame once: received, or sent (to however many
places); a frame sent on (relays, deliveries, the forward) was recorded when
it came in. Every output path (``--out`` included) is checked at start.

"now" is the newest stamp of the simulator's messages (vehicles and the
truth source 210). On the simulator's "mission complete" the gcs keeps
draining for ``--drain`` wall seconds (late radio traffic of the last
frame), ticks the core once more and, with ``--out DIR``, writes
``DIR/summary.json`` (the schema of ``cotrack run``; the agents' and the
simulator's own figures are filled in by ``cotrack sitl``), the filter
record for ``cotrack replay DIR`` and the figures.

Sources on the radio port: the simulator's address is the first one its
messages came from, each agent's the first one its messages came from; the
same identities from another address are dropped and counted
(``dropped:foreign_sim``, ``dropped:foreign_agent``) unless the known
address has been silent for ``--peer-timeout`` (the simulator) or
:data:`AGENT_MOVE_QUIET_S` (an agent): a restarted process is accepted, a
second sender impersonating a live one is not.

``--journal FILE`` keeps the station's 1 Hz estimates as CSV lines
(``t, session, target_id, north, v_north, east, v_east, uncertainty_m``;
``session`` is the process id), written in whole lines every second, so a
killed gcs leaves a readable record; with ``--append`` a restarted gcs adds
its session to it. ``--sim-timeout S``: exit cleanly (code 3) after ``S``
wall seconds without the simulator, counted from the start when it was
never heard (:meth:`cotrack.service.Service.watch_simulator`); a simulator
not heard within ``--peer-timeout`` of the start is said once ("waiting for
the simulator (nothing heard yet ...)"), the HEARTBEAT staying
MAV_STATE_BOOT.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.argtypes import non_negative_float, path_arg, positive_float
from cotrack.config import Scenario, config_sha256
from cotrack.mavlink import codec
from cotrack.mavlink.transport import LineWriter, MavLink
from cotrack.nodes import parse_address
from gcs.core import is_truth_position
from gcs.monitor import MonitorServer, VehicleTap, monitor_snapshot
from gcs.station import mission_summary_head
from cotrack import service as svc

__all__ = ["GcsService", "build_parser", "main", "sitl_summary", "figure_data", "JOURNAL_COLUMNS",
           "AGENT_MOVE_QUIET_S"]

#: Columns of ``--journal``.
JOURNAL_COLUMNS = ("t", "session", "target_id", "north", "v_north", "east", "v_east", "uncertainty_m")
#: Wall seconds an agent's known radio address must be silent before another address may speak for it
#: (a live agent sends every frame; a restarted one needs seconds to start).
AGENT_MOVE_QUIET_S = 1.0


class GcsService(svc.Service):
    """Radio and ground station behind UDP (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario) -> None:
        try:
            args.forward_addr = None if args.no_forward else svc.parse_hostport(args.forward)
        except ValueError as exc:  # name the option: "cannot resolve the host" alone did not say which
            raise ValueError(f"--forward {args.forward}: {exc}") from None
        super().__init__("gcs", args, scenario, sysid=codec.GCS_SYSID, compid=codec.GCS_COMPID,
                         mav_type=svc.MAV_TYPE_GCS)
        from cotrack.worldgen import initial_conditions, rng_streams
        from gcs.core import GcsCore

        self.initial = initial_conditions(scenario)
        self.core = GcsCore(scenario, self.initial, rng_streams(scenario.mission.seed)["radio"],
                            record=bool(args.out))
        self.radio = self.listen("radio", self.plan.radio)
        # B + 99 serves both: MAVLink peers get the `ground` traffic, a b"snapshot" datagram gets the
        # monitor's JSON (answered inside the link's receive; a snapshot client never becomes a peer).
        self.vehicle_tap = VehicleTap()
        self.monitor_server = MonitorServer(self.plan.monitor, lambda: monitor_snapshot(
            self.core, self.clock.now, speedup=self.speedup, scenario=self.s, vehicles=self.vehicle_tap),
            host=self.plan.host, peers_on_valid=True)
        self.monitor = MavLink(self.monitor_server, self.pool, "monitor", tlog=self.tlog,
                               signing_key=self.signing_key, logger=self.log)
        self.links["monitor"] = self.monitor
        self.poller.register(self.monitor)
        self.forward = self.connect("forward", *args.forward_addr) if args.forward_addr else None
        self.agent_addr: dict[int, tuple[str, int]] = {}   # agent UAV n -> its radio socket address
        self.agent_heard: dict[int, float] = {}
        self._agents_silent: set[int] = set()  # agents reported silent and not heard since
        self.sim_addrs: set[tuple[str, int]] = set()
        # What the core answered to the radio messages of one drain, routed together (_flush): the
        # simulator's telemetry of one frame then goes to the forward as one datagram, not one per message.
        self._out: list[Any] = []
        self.heard_sim: float | None = None
        self.clock = svc.StampClock()
        self.agent_synced: dict[int, float] = {}
        self._pending_since: float | None = None
        self.lost = False
        self.complete = False
        self.tick_wall = svc.Series()
        #: identity ("sim" or UAV n) -> [address, wall time last heard]: who may speak for it
        self.pins: dict[Any, list[Any]] = {}
        # Every row written at once (a few lines a second): a kill loses nothing of the record.
        self.journal = (LineWriter(args.journal, header=",".join(JOURNAL_COLUMNS), append=args.append,
                                   flush_interval_s=0.0)
                        if args.journal else None)
        if self.journal is not None:
            self.outputs.append(self.journal)
        # Truth tracks for the map figure, one row per truth-feed time.
        self._uav_pos: dict[int, tuple[float, float]] = {}
        self._uav_rows: list[tuple[float, list[tuple[float, float]]]] = []
        self._target_rows: list[tuple[float, dict[int, tuple[float, float]]]] = []

    def output_paths(self) -> list[svc.OutputPath]:
        """The common outputs, the journal and the ``--out`` folder of the summary, record and figures."""
        out = super().output_paths()
        if self.args.journal:
            out.append(svc.OutputPath("--journal", str(self.args.journal), svc.OUTPUT_RECORD))
        if self.args.out:
            out.append(svc.OutputPath("--out", str(self.args.out), svc.OUTPUT_DIR))
        return out

    # ------------------------------------------------------------ routing

    def destinations(self, dest: str) -> list[tuple[MavLink, Any]]:
        kind, num = parse_address(dest)
        if kind == "agent" and num is not None:
            addr = self.agent_addr.get(num)
            return [(self.radio, addr)] if addr is not None else []
        if kind == "ground":
            out: list[tuple[MavLink, Any]] = []
            if self.forward is not None:
                out.append((self.forward, None))
            out.extend((self.monitor, a) for a in self.monitor.sock.live_peers())  # silent ones expire
            if not out:
                self.counts["ground_no_listener"] += 1
            return out if out else [(_NullLink, None)]
        return []

    def heartbeat_links(self) -> list[tuple[MavLink, Any]]:
        return [(self.radio, None)]  # every agent and the simulator

    def _relay(self, msg: Any, origin: str) -> None:
        """A command from an external station: to the vehicle(s) it names, as received.

        Sent from the radio port, the one address the simulator's vehicle
        ports never stream to (it gets the vehicles' telemetry and the
        replies on the simulator's own link, and forwards them to ``ground``
        once): from a socket of its own the relay would be subscribed to all
        of the vehicle's traffic, which nobody reads. The frame was recorded
        in the tlog when it came in.
        """
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            self.counts[f"external_heartbeat:{origin}"] += 1
            return
        target = getattr(msg, "target_system", None)
        if target is None:
            self.counts["external_untargeted"] += 1
            return
        target = int(target)
        if target == 0:
            vehicles = list(self.uav_ids)
        elif target in self.uav_ids:
            vehicles = [target]
        else:
            self.counts["external_other_target"] += 1
            return
        frame = bytes(msg.get_msgbuf())
        self.send_to_all([(self.radio, (self.plan.host, self.plan.vehicle(n))) for n in vehicles], frame,
                         received=True)
        self.counts["relayed_commands"] += len(vehicles)

    # ------------------------------------------------------------ loop

    def _may_tick(self, t: float) -> bool:
        """``--lockstep``: tick ``t`` only once every agent has reported ticking it (the in-process order:
        the agents tick before the radio), or after ``--lockstep-timeout`` wall seconds."""
        if not self.args.lockstep:
            return True
        if all(self.agent_synced.get(n, -1.0) >= t - 1e-6 for n in self.uav_ids):
            return True
        wall = time.monotonic()
        if self._pending_since is None:
            self._pending_since = wall
        elif wall - self._pending_since > self.args.lockstep_timeout:
            self.counts["lockstep_timeouts"] += 1
            self.log.warning("lockstep: agents silent at t=%.3f s for %.1f s: ticking", t,
                             self.args.lockstep_timeout)
            return True
        return False

    def _flush(self) -> None:
        """Route what the core answered since the last flush, in the order it answered."""
        if self._out:
            out, self._out = self._out, []
            self.route(out)

    def _tick(self, now: float) -> None:
        self._flush()  # the answers to earlier messages leave before the tick's
        self._pending_since = None
        t0 = time.perf_counter()
        out = self.core.tick(now)
        self.route(out)
        self.tick_wall.add(time.perf_counter() - t0)
        self.note_tick(now)
        self.clock.ticked = now
        frame = self.time_report(now)
        if frame is not None:
            self.send_to_all([(self.radio, addr) for addr in self.sim_addrs], frame)
        if self.journal is not None:
            self._journal(out)

    def _journal(self, out: Sequence[Any]) -> None:
        """The station's estimates among the tick's reports to ``ground``, one CSV line per target."""
        from gcs.station import uncertainty_m

        for o in out:
            m = o.msg
            if m.get_type() != "COTRACK_TARGET_ESTIMATE" or m.get_srcSystem() != codec.GCS_SYSID:
                continue
            e = codec.estimate_from_message(m)
            unc = float(uncertainty_m(e.P))
            self.journal.write_row([f"{e.time_usec / 1e6:.6f}", os.getpid(), e.target_id,
                                    *(f"{float(v):.9g}" for v in e.x), f"{unc:.6g}"])

    def _pin(self, key: Any, addr: tuple[str, int], quiet_s: float, what: str) -> bool:
        """True when ``addr`` may speak for ``key``: its first address, or a new one after ``quiet_s`` of silence."""
        t = time.monotonic()
        pin = self.pins.get(key)
        if pin is None or pin[0] == addr:
            if pin is None:
                self.pins[key] = [addr, t]
            else:
                pin[1] = t
            return True
        if t - pin[1] > quiet_s:
            self.log.info("%s now at %s:%d (silent at %s:%d for %.1f s)", what, addr[0], addr[1], pin[0][0],
                          pin[0][1], t - pin[1])
            self.pins[key] = [addr, t]
            return True
        return False

    def _record_truth(self, msg: Any, mtype: str, src: int) -> None:
        if src in self.uav_ids and is_truth_position(msg):  # not the vehicle's telemetry copy (forwarded)
            t = svc.sim_stamp(msg)
            self._uav_pos[src] = (float(msg.x), float(msg.y))
            if len(self._uav_pos) == len(self.uav_ids) and t is not None:
                if not self._uav_rows or self._uav_rows[-1][0] != t:
                    self._uav_rows.append((t, [self._uav_pos[u] for u in self.uav_ids]))
        elif mtype == "COTRACK_TARGET_TRUTH":
            t = svc.sim_stamp(msg)
            rows = {i: (n, e) for i, n, e, _vn, _ve in codec.truth_from_message(msg)}
            if self._target_rows and self._target_rows[-1][0] == t:
                self._target_rows[-1][1].update(rows)
            elif t is not None:
                self._target_rows.append((t, rows))

    def _on_radio(self, msg: Any, addr: tuple[str, int]) -> None:
        src = msg.get_srcSystem()
        mtype = msg.get_type()
        if 101 <= src <= 100 + codec.MAX_UAVS:
            n = src - 100
            if n in self.uav_ids:
                if not self._pin(n, addr, AGENT_MOVE_QUIET_S, f"agent {n}"):
                    self.counts["dropped:foreign_agent"] += 1  # a second sender claiming a live agent's id
                    return
                if self.agent_addr.get(n) != addr:
                    if n in self.agent_addr:
                        self.log.info("agent %d moved to %s:%d", n, *addr)
                    self.agent_addr[n] = addr
                self.agent_heard[n] = time.monotonic()
            if mtype == "HEARTBEAT":
                return  # keep-alive
            if mtype == "SYSTEM_TIME":  # the agent has ticked this time (runner-level)
                self.agent_synced[n] = max(self.agent_synced.get(n, -1.0), int(msg.time_boot_ms) / 1e3)
                return
            self.counts[f"from_agent:{n}"] += 1
            self._out.extend(self.core.handle(msg, self.clock.now))
            return
        if svc.is_sim_source(src, self.uav_ids):
            if not self._pin("sim", addr, self.args.peer_timeout, "simulator"):
                self.counts["dropped:foreign_sim"] += 1  # the clock and the truth come from one address
                return
            self.sim_addrs = {addr}
            self.heard_sim = time.monotonic()
            if self.check_sim_config(msg):  # the simulator's configuration: the same as ours?
                return
            if svc.is_mission_complete(msg):
                self.complete = True
                return
            rewinds = self.clock.rewinds
            due = self.clock.observe(msg)
            svc.warn_rewind(self.clock, rewinds, self.log)
            if due is not None:
                self._tick(due)
            self._record_truth(msg, mtype, src)
            self.vehicle_tap.observe(msg)  # mode and roll for the monitor (the core keeps neither)
        self._out.extend(self.core.handle(msg, self.clock.now))

    def _ready(self) -> tuple[bool, list[str]]:
        missing = [f"agent {n}" for n in self.uav_ids if n not in self.agent_addr]
        if self.heard_sim is None:
            missing.append("sim_bridge")
        return not missing, missing

    def _housekeeping(self) -> None:
        t = time.monotonic()
        self.check_parent()
        ready, missing = self._ready()
        if self.peer_silent("sim", self.heard_sim, self.args.peer_timeout, t):
            if not self.lost:
                self.lost = True
                self.log.warning("no message from the simulator for %.1f s (wall): MAV_STATE_CRITICAL",
                                 self.args.peer_timeout)
                if self.config_confirmed:  # every ready state waits for it: the simulator counts CRITICAL too
                    self.set_mav_state(svc.MAV_STATE_CRITICAL)
        else:
            if self.lost:
                self.lost = False
                self.log.info("simulator heard again")
            if ready and self.config_confirmed:  # the simulator's mission is known to be ours
                self.set_mav_state(svc.MAV_STATE_ACTIVE if self.clock.seen else svc.MAV_STATE_STANDBY)
        self.watch_simulator(self.heard_sim, self.lost, t, f"on the radio port {self.plan.host}:{self.plan.radio}")
        for n, heard in self.agent_heard.items():
            if self.peer_silent(f"agent{n}", heard, self.args.peer_timeout, t):
                self.counts[f"agent_silent:{n}"] += 1  # housekeeping rounds it was silent in
                if n not in self._agents_silent:  # said at each loss, and at each return below
                    self._agents_silent.add(n)
                    self.log.warning("no message from agent %d for %.1f s (wall)", n, self.args.peer_timeout)
            elif n in self._agents_silent:
                self._agents_silent.discard(n)
                self.log.info("agent %d heard again", n)
        self.send_heartbeat(now_wall=t)
        state = "running" if self.clock.seen else ("ready" if ready else "waiting")
        self.write_status(state, sim_t=round(self.clock.now, 3), missing=missing)

    def run(self) -> int:
        self.log.info("gcs (system 200): radio port %d, monitor port %d, forward %s", self.plan.radio,
                      self.plan.monitor, "%s:%d" % self.args.forward_addr if self.args.forward_addr else "off")
        wall0 = time.perf_counter()
        self.write_status("waiting", force=True, sim_t=0.0, missing=[])
        while self.stop_reason is None and not self.complete:
            self._poll(0.1)
            self._housekeeping()
        end_reason = "mission complete" if self.complete else self.stop_reason
        if self.complete:
            self.log.info("mission complete at t=%.3f s: draining %.2f s", self.clock.now, self.args.drain)
            self.write_status("finishing", force=True)
            t_end = time.monotonic() + self.args.drain
            while self.stop_reason is None and time.monotonic() < t_end:
                self._poll(max(0.0, min(0.05, t_end - time.monotonic())))
        else:
            self.log.info("stopping (%s) at t=%.3f s", self.stop_reason, self.clock.now)
        due = self.clock.due()  # the last frame's tick, if the drain brought it
        if due is not None:
            self._tick(due)
        stats = self.write_stats(self._extra_stats(end_reason))
        if self.args.out:
            self._write_outputs(Path(self.args.out), wall0, stats, complete=self.complete)
        if self.complete:
            self.write_status("done", force=True)
        if self.stop_reason == svc.CONFIG_MISMATCH:
            return svc.EXIT_USAGE
        return svc.EXIT_PEER_LOST if self.stop_reason == svc.SIM_LOST else svc.EXIT_OK

    def status_extra(self) -> dict[str, Any]:
        return {"rejected": dict(self.core.rejected), "agents_heard": sorted(self.agent_addr),
                "foreign": {k.split(":", 1)[1]: v for k, v in self.counts.items() if k.startswith("dropped:foreign")}}

    def _poll(self, timeout: float) -> None:
        for link in self.poller.wait(timeout):
            if link is self.radio:
                for msg, addr in link.poll():
                    self._on_radio(msg, addr)
                self._flush()
            elif link is self.forward or link is self.monitor:
                for msg, _addr in link.poll():
                    self._relay(msg, link.name)
        due = self.clock.due()
        if due is not None and self._may_tick(due):
            self._tick(due)

    # ------------------------------------------------------------ results

    def _extra_stats(self, reason: str | None) -> dict[str, Any]:
        return {
            "exit_reason": reason,
            "sim_t": self.clock.now,
            "core": {"rejected": dict(self.core.rejected), "forwarded": self.core.forwarded,
                     "radio": self.core.radio.counters(), "in_flight": self.core.radio.in_flight},
            "tick_wall_ms": self.tick_wall.summary(1e3, 3),
            "busy_s": round(math.fsum(self.tick_wall.values), 6),
            "agents_heard": sorted(self.agent_addr),
        }

    def _write_outputs(self, out: Path, wall0: float, stats: dict[str, Any], *, complete: bool) -> None:
        try:
            self._write_outputs_or_raise(out, wall0, stats, complete=complete)
        except OSError as exc:  # full disk, read-only place: one line, exit 1, what was written stays
            self.fail(f"cannot write the mission outputs in {out}: {exc.strerror or exc}")

    def _write_outputs_or_raise(self, out: Path, wall0: float, stats: dict[str, Any], *, complete: bool) -> None:
        out.mkdir(parents=True, exist_ok=True)
        summary = sitl_summary(self.core, self.s, sim_s=self.clock.now, wall_s=time.perf_counter() - wall0,
                               routing_s=stats["busy_s"], complete=complete, base_port=self.plan.base,
                               speedup=self.speedup)
        summary["processes"] = {self.name: {k: stats[k] for k in svc.PROCESS_STAT_KEYS}}
        svc.write_json(out / "summary.json", summary)
        if not complete:  # stopped early (SIGTERM): the summary so far, and out quickly
            self.log.info("partial summary written to %s", out / "summary.json")
            return
        try:
            from missions.replay import write_estimator_trace

            write_estimator_trace(self.core.station.estimator, out)
        except Exception:  # noqa: BLE001 - the summary is written; a replay record is a bonus
            self.log.exception("could not write the filter record")
        if self.args.figures:
            try:
                from missions.figures import write_all

                write_all(out, figure_data(self.core, self.s, self.initial, self._uav_rows, self._target_rows))
            except Exception:  # noqa: BLE001
                self.log.exception("could not write the figures")
        self.log.info("summary written to %s", out / "summary.json")


class _NullLinkType:
    """Destination for ``ground`` traffic with nobody listening: not an error, just nowhere to go."""

    name = "nowhere"

    tlog = None

    def send_frame(self, frame: bytes, addr: Any = None, *, recorder: Any = None) -> int:
        return 0

    def send_frames(self, frames: Any, addr: Any = None, *, recorder: Any = None) -> int:
        return 0


_NullLink: Any = _NullLinkType()

def _finite(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def sitl_summary(core: Any, s: Scenario, *, sim_s: float, wall_s: float, routing_s: float, complete: bool,
                 base_port: int, speedup: float) -> dict[str, Any]:
    """The mission summary a SITL gcs can give, in the schema of ``cotrack run`` (:data:`svc.SUMMARY_SCHEMA`).

    The station's figures are exactly those of the in-process runner
    (``GcsCore.station.summary()``); the figures only other processes know
    (``planner_ms``, ``failsafe_entries``, the agents' and the simulator's
    ``rejected`` and ``component_s``) are None or empty here and filled in
    by :func:`missions.sitl.merge_summary`.
    """
    st = core.station.summary()
    out: dict[str, Any] = {
        **mission_summary_head(s, st),
        "planner_ms": {"median": None, "p95": None},
        "sim_s": round(float(sim_s), 6),
        "wall_s": round(float(wall_s), 3),
        "config_sha256": config_sha256(s),
        "objective": s.planner.objective,
        "comm_aware": s.planner.comm_aware,
        "failsafe_entries": None,
        "component_s": {"sim": None, "estimation": None, "planning": None, "routing": round(float(routing_s), 6)},
        "rejected": {"sim": {}, "gcs": core.rejections()},
        "radio": core.radio.counters(),
        "sitl": {"complete": bool(complete), "base_port": int(base_port), "speedup": float(speedup),
                 "station_first_sample_s": core.station.first_sample_s},
    }
    if not complete:  # stopped early: the station's figures and the agents' alike (the agents' said true
        svc.mark_incomplete(out)  # after a Ctrl-C; QA)
    return out


def figure_data(core: Any, s: Scenario, initial: Any, uav_rows: list[tuple[float, list[tuple[float, float]]]],
                target_rows: list[tuple[float, dict[int, tuple[float, float]]]]) -> dict[str, Any]:
    """The trace dictionary of :func:`missions.figures.write_all` from what the gcs saw.

    Same content as the in-process runner's (:meth:`gcs.core.GcsCore.figure_data`),
    with the truth tracks taken from the truth feed (the vehicles'
    LOCAL_POSITION_NED and COTRACK_TARGET_TRUTH) and w2 from the plans the
    station recorded.
    """
    from missions.figures import mission_title

    tids = [int(t) for t in initial.target_ids]
    n_uav = len(core.uav_ids)
    uav_ne = np.array([row for _t, row in uav_rows], dtype=float).reshape(-1, n_uav, 2)
    target_ne = np.array([[rows.get(t, (np.nan, np.nan)) for t in tids] for _t, rows in target_rows],
                         dtype=float).reshape(-1, len(tids), 2)
    return core.figure_data(uav_ne, target_ne, mission_title(s, " (SITL)"))


def build_parser() -> argparse.ArgumentParser:
    p = svc.service_parser(
        "gcs",
        "Run the radio emulation and the ground station (fusion, mission metrics) as a SITL process over "
        "MAVLink 2 / UDP.",
        epilog="Vehicle telemetry and the station's reports go to --forward (MAVProxy: "
               "`mavproxy.py --master udpin:127.0.0.1:14550`); commands from there reach the vehicles.")
    p.add_argument("--forward", default="%s:%d" % svc.DEFAULT_FORWARD, metavar="HOST:PORT",
                   help="udpout target for the telemetry forward (default %(default)s)")
    p.add_argument("--no-forward", action="store_true", help="do not forward telemetry")
    p.add_argument("--out", metavar="DIR", type=path_arg,
                   help="write summary.json, the filter record and figures into DIR")
    p.add_argument("--figures", action=argparse.BooleanOptionalAction, default=True,
                   help="write the PNG figures into --out (default on)")
    p.add_argument("--drain", type=non_negative_float, default=0.5, metavar="S",
                   help="wall seconds to keep receiving after the mission ends (default 0.5)")
    p.add_argument("--lockstep", action="store_true",
                   help="tick each frame only after every agent has reported ticking it (with the "
                        "sim_bridge's --lockstep: the in-process order of events)")
    p.add_argument("--lockstep-timeout", type=positive_float, default=5.0, metavar="S",
                   help="wall seconds a lockstep tick waits for silent agents (default 5)")
    p.add_argument("--journal", metavar="FILE", type=path_arg,
                   help="write the station's 1 Hz estimates to FILE as whole CSV lines, flushed every second "
                        "(a record a crash keeps); replaced at start, continued with --append")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return svc.run_main(GcsService, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
