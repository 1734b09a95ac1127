"""Shared runner machinery of the three SITL services (``python -m sim_bridge | uav_agent | gcs``).

Each service process is a sans-I/O core (:mod:`cotrack.nodes`) plus a thin
runner built from this module: argument parsing, the port plan, logging,
MAVLink-over-UDP links (:mod:`cotrack.mavlink.transport`), the simulated
clock taken from the simulator's stamps, HEARTBEAT keep-alives to the peers
with a MAV_STATE that says how the service is doing, a status file for the
launcher, per-process statistics and clean shutdown on SIGTERM / SIGINT.

Port plan (one base port ``B``, default 14600)
----------------------------------------------
=====================  ======================================================
``B``                  gcs, udpin: the radio port. Agents send their radio
                       traffic here and get the radio's deliveries back; the
                       sim_bridge sends its truth feed and vehicle telemetry
                       here (udpout) and hears the gcs's HEARTBEAT on that
                       socket.
``B + N``              sim_bridge, udpin: vehicle ``N``'s link (1 <= N <= 98).
                       Agent ``N`` connects as udpout; so can MAVProxy
                       (``mavproxy.py --master udpout:127.0.0.1:B+N``) or any
                       common-dialect client.
``B + 99``             gcs, udpin: reserved for the monitor; everything the
                       gcs sends to ``ground`` goes to every peer heard here.
``--forward H:P``      gcs, udpout (default 127.0.0.1:14550): vehicle
                       telemetry and the station's reports (messages the gcs
                       core addresses to ``ground``) for an external ground
                       station; commands coming back with ``target_system N``
                       are relayed, as received, to the vehicle port ``B + N``.
=====================  ======================================================

Runner-level messages
---------------------
Three kinds of message belong to the runners and are never handed to a
core, so the in-process and UDP paths give the cores the same traffic:

* HEARTBEATs between the services (agents 100 + N as
  MAV_TYPE_ONBOARD_CONTROLLER, gcs 200 as MAV_TYPE_GCS, 1 Hz wall and at
  every state change): keep-alives whose ``system_status`` is
  MAV_STATE_BOOT while the service waits for its peers, MAV_STATE_STANDBY
  once it has heard them (ready), MAV_STATE_ACTIVE while the mission clock
  runs and MAV_STATE_CRITICAL when the simulator has been silent for
  ``--peer-timeout`` seconds of wall time (it keeps running). The
  simulator starts the mission clock once every agent and the gcs report
  ready.
* SYSTEM_TIME from an agent (to the simulator and the gcs) or the gcs (to
  the simulator) after each tick, ``time_boot_ms`` the simulated time
  ticked: how far each service trails the simulator, and the pacing of
  ``--lockstep``.
* The simulator's STATUSTEXT "mission complete" (system 210) at the end.

Failures
--------
* A lost simulator: MAV_STATE_CRITICAL after ``--peer-timeout`` (a log
  line), and with ``--sim-timeout S`` a clean exit (statistics written, tlog
  closed, exit code :data:`EXIT_PEER_LOST`) once it has been silent for
  ``S`` wall seconds; without it the service waits for it. A simulator
  never heard is silent since the service started: after
  ``--peer-timeout`` the service logs once "waiting for the simulator
  (nothing heard yet ...)", stays MAV_STATE_BOOT (not CRITICAL, which the
  simulator would take for ready) and with ``--sim-timeout S`` exits the
  same way ``S`` wall seconds after its start, or ``--sim-start-timeout T``
  seconds (``cotrack sitl`` passes its start-up time-out)
  (:meth:`Service.watch_simulator`).
* An output that cannot be written (full disk, read-only place): at start
  one line on stderr and exit code 2, for every output path of the command
  line (``--tlog``, ``--stats``, ``--status`` and the service's own:
  :meth:`Service.output_paths`), checked before any socket is bound or file
  opened; while running a log line naming the file and the error, then a
  clean stop with exit code 1. Every file keeps
  what was written up to the error, cut at its last whole record
  (:class:`~cotrack.mavlink.transport.TlogWriter`).
* ``--append`` (agents and gcs): the tlog (and the gcs's journal) are
  continued, not replaced: a restarted service resumes its record. The
  simulator has none: it owns the clock, and started again it starts the
  mission again (the others log the stamps going back: :func:`warn_rewind`).

Hostile input
-------------
Listeners take as peers only senders of valid frames, a service's udpout
links read only their remote's datagrams, and with ``--signing-key`` (or
the scenario's ``mission.signing_key_file``) every link drops unsigned,
badly signed and replayed frames (per-link counters in
the statistics and the status file, see :meth:`Service.link_drops`).
"""

from __future__ import annotations

import argparse
import errno
import gc
import logging
import os
import resource
import signal
import socket
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.argtypes import path_arg, positive_float
from cotrack.config import ConfigError, Scenario, config_sha256, load_scenario
from cotrack.files import output_dir_refusal, usable_output_dir, write_json, written_in_place  # write_json re-exported
from cotrack.mavlink import codec
from cotrack.mavlink.transport import (DEFAULT_HOST, RX_TAG, EndpointPool, FrameRecorder, MavLink, Poller,
                                       PortInUseError, TlogWriter, UdpListener, UdpSender, port_is_free, send_to_all,
                                       udp_socket_drops)
from cotrack.nodes import Outgoing

__all__ = [
    "mark_incomplete",
    "DEFAULT_BASE_PORT", "DEFAULT_FORWARD", "MONITOR_OFFSET", "MAX_SITL_UAVS", "PEER_TIMEOUT_S",
    "HEARTBEAT_PERIOD_S", "MISSION_COMPLETE", "EXIT_OK", "EXIT_ERROR", "EXIT_USAGE",
    "PortPlan", "free_base_port", "parse_hostport", "service_parser", "scenario_from_args", "setup_logging",
    "READY_STATES", "sim_stamp", "is_sim_source", "is_mission_complete", "Series", "StampClock", "Service", "run_main",
    "write_json", "SUMMARY_SCHEMA", "EXIT_PEER_LOST", "SIM_LOST", "Deadline", "PROCESS_STAT_KEYS",
    "OutputRefused", "OutputPath", "output_refusal", "refuse_outputs", "OUTPUT_DIR", "OUTPUT_WHOLE", "OUTPUT_RECORD",
]

DEFAULT_BASE_PORT = 14600
DEFAULT_FORWARD = ("127.0.0.1", 14550)
#: The monitor's port is ``B + MONITOR_OFFSET``.
MONITOR_OFFSET = 99
#: Vehicle ports ``B + 1 .. B + 98`` stay below the monitor's.
MAX_SITL_UAVS = MONITOR_OFFSET - 1
PEER_TIMEOUT_S = 3.0
HEARTBEAT_PERIOD_S = 1.0
#: STATUSTEXT the simulator (system 210) sends to everyone when the mission ends.
MISSION_COMPLETE = "mission complete"
EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2
#: A service stopped because the simulator was silent for ``--sim-timeout``.
EXIT_PEER_LOST = 3

#: Keys of ``cotrack run``'s summary.json (missions.runner.SUMMARY_KEYS plus the
#: extras it writes), which the SITL summary reproduces (tested against the runner).
SUMMARY_SCHEMA = ("scenario", "seed", "success", "failure_time_s", "uncertainty_definition",
                  "max_uncertainty_m", "per_target", "rmse_m", "nees_mean", "agents", "link_probability",
                  "delivery_ratio", "fim_trace_cumulative", "planner_ms", "sim_s", "wall_s", "config_sha256",
                  "objective", "comm_aware", "failsafe_entries", "component_s", "rejected")

# MAV_STATE and MAV_TYPE literals (common.xml), so building a heartbeat needs no lookup.
MAV_STATE_BOOT, MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_POWEROFF = 1, 3, 4, 5, 7
MAV_TYPE_FIXED_WING, MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER = 1, 6, 18
MAV_AUTOPILOT_GENERIC, MAV_AUTOPILOT_INVALID = 0, 8
READY_STATES = frozenset({MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL})


# --------------------------------------------------------------------------
# Port plan
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class PortPlan:
    """The SITL's UDP ports for base ``base`` and UAVs ``uav_ids`` (see the module docstring)."""

    base: int
    uav_ids: tuple[int, ...]
    host: str = DEFAULT_HOST
    forward: tuple[str, int] | None = DEFAULT_FORWARD

    def __post_init__(self) -> None:
        if not 1 <= self.base <= 65535 - MONITOR_OFFSET:
            raise ValueError(f"base port must be in 1..{65535 - MONITOR_OFFSET} (got {self.base})")
        bad = [u for u in self.uav_ids if not 1 <= u <= MAX_SITL_UAVS]
        if bad:
            raise ValueError(f"SITL vehicle ports fit UAVs 1..{MAX_SITL_UAVS} (got {bad})")

    @property
    def radio(self) -> int:
        """The gcs's radio port ``B``."""
        return self.base

    def vehicle(self, n: int) -> int:
        """Vehicle ``n``'s port ``B + n`` on the sim_bridge."""
        return self.base + int(n)

    @property
    def monitor(self) -> int:
        """The gcs's monitor port ``B + 99``."""
        return self.base + MONITOR_OFFSET

    def bound_ports(self) -> list[int]:
        """Every port a SITL binds (the forward target is the external station's)."""
        return [self.radio, *(self.vehicle(n) for n in self.uav_ids), self.monitor]

    def lines(self, *, forward: bool = True) -> list[str]:
        """Human-readable plan, one line per port (``forward``: include the gcs's forward target)."""
        h = self.host
        out = [f"port plan (base {self.base}):",
               f"  {h}:{self.radio:<5d}  gcs radio port (udpin): agents' radio traffic, the sim's truth feed"]
        for n in self.uav_ids:
            out.append(f"  {h}:{self.vehicle(n):<5d}  sim_bridge vehicle {n} (udpin): agent {n}; "
                       f"mavproxy.py --master udpout:{h}:{self.vehicle(n)}")
        out.append(f"  {h}:{self.monitor:<5d}  gcs monitor port (udpin, reserved for the monitor)")
        if not forward:
            pass
        elif self.forward is not None:
            out.append(f"  {self.forward[0]}:{self.forward[1]:<5d}  gcs telemetry forward (udpout): "
                       f"mavproxy.py --master udpin:{self.forward[0]}:{self.forward[1]}")
        else:
            out.append("  (telemetry forward off)")
        return out


def free_base_port(n_uavs: int, host: str = DEFAULT_HOST, *, lo: int = 20000, hi: int = 32600,
                   start: int | None = None) -> int:
    """A base port ``B`` whose whole block (``B``, ``B+1..B+n``, ``B+99``) is free now.

    The scan stays below Linux's ephemeral range (32768-60999), so the
    services' own udpout sockets never take a planned port; it starts at an
    offset derived from the process id, so concurrent launchers (parallel
    tests) try different blocks first. There is a window between this check
    and the services binding; a service that then finds its port taken
    exits with code 2 naming the port.
    """
    span = 100
    slots = (hi - lo) // span
    first = (os.getpid() * 7919 if start is None else int(start)) % slots
    for i in range(slots):
        base = lo + ((first + i) % slots) * span
        ports = [base, *(base + k for k in range(1, n_uavs + 1)), base + MONITOR_OFFSET]
        if all(port_is_free(p, host) for p in ports):
            return base
    raise OSError(f"no free block of UDP ports in {lo}..{hi} on {host}")


def parse_hostport(text: str) -> tuple[str, int]:
    """``"127.0.0.1:14550"`` or ``"14550"`` -> ``("127.0.0.1", 14550)``; ValueError otherwise.

    The host must resolve (IPv4, as every socket here): a name that does not, or ``999.1.1.1``, made every
    send of a whole mission fail with nothing said but a count (QA, session 13).
    """
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = DEFAULT_HOST, text
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"expected HOST:PORT (got {text!r})") from None
    if not 1 <= p <= 65535:
        raise ValueError(f"port must be in 1..65535 (got {p})")
    host = host or DEFAULT_HOST
    _resolve(host, p)
    return host, p


def _resolve(host: str, port: int = 0) -> None:
    """ValueError naming ``host`` unless it resolves to an IPv4 address (every socket here is IPv4)."""
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as exc:
        raise ValueError(f"cannot resolve the host {host!r} ({getattr(exc, 'strerror', None) or exc})") from None


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def _port(text: str) -> int:
    v = int(text)
    # 1, not 0: only the launcher picks a free block (`cotrack sitl --base-port 0`); a lone service cannot
    # know its peers' (the range said 0.. and 0 was then refused as outside 1..: QA, session 14)
    if not 1 <= v <= 65535 - MONITOR_OFFSET:
        raise argparse.ArgumentTypeError(f"must be in 1..{65535 - MONITOR_OFFSET} (got {text})")
    return v


def _host(text: str) -> str:
    """``--host``: an address that resolves, or argparse's one-line error naming it.

    Checked while parsing: ``999.1.1.1`` failed later, when the first socket
    was bound, as ``error: [Errno -2] Name or service not known``, naming
    neither the option nor the value (QA); an agent, which binds nothing
    there, would have sent into the void for the whole mission.
    """
    try:
        _resolve(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def service_parser(prog: str, description: str, *, epilog: str | None = None) -> argparse.ArgumentParser:
    """The options every service shares (scenario, clock, ports, logs, statistics), worded for ``prog``.

    ``prog`` is ``"sim_bridge"``, ``"uav_agent"`` or ``"gcs"``: the simulator
    owns the clock and watches its clients, the others follow its stamps and
    watch it, so the same option reads differently in each ``--help``.
    """
    is_sim = prog == "sim_bridge"
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", help="preset name (`cotrack scenarios`) or path of a scenario .toml file; "
                                    "every service of one SITL must get the same scenario and seed")
    p.add_argument("--speedup", type=positive_float, default=1.0,
                   help="simulated seconds per wall-clock second: the pace of the physics (default 1)" if is_sim
                   else "the SITL's speedup, as given to the sim_bridge: this service takes its time from the "
                        "simulator's stamps and uses the speedup for its wall-clock budgets only (default 1)")
    p.add_argument("--base-port", type=_port, default=DEFAULT_BASE_PORT, metavar="B",
                   help=f"base UDP port of the port plan (default {DEFAULT_BASE_PORT}): gcs radio B, "
                        f"vehicle N at B+N, monitor B+{MONITOR_OFFSET}")
    p.add_argument("--host", default=DEFAULT_HOST, type=_host,
                   help="address of the SITL's sockets (default loopback)")
    p.add_argument("--seed", type=int, help="mission seed (default: the scenario's)")
    p.add_argument("--duration", type=positive_float, help="mission length in simulated seconds (default: the "
                                                      "scenario's)")
    p.add_argument("--tlog", metavar="FILE", type=path_arg,
                   help="write every MAVLink frame sent and received to FILE (MAVProxy .tlog format, readable "
                        "by mavlogdump.py)")
    p.add_argument("--stats", metavar="FILE", type=path_arg,
                   help="write this process's statistics (packets, drops, CPU, peak memory) as JSON to FILE on exit")
    p.add_argument("--status", metavar="FILE", type=path_arg,
                   help="keep a small JSON status (state, simulated time, peers) in FILE, rewritten about 4 times "
                        "a second")
    p.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="logging level (default INFO)")
    p.add_argument("--peer-timeout", type=positive_float, default=PEER_TIMEOUT_S, metavar="S",
                   help=(f"wall seconds without a HEARTBEAT from an agent or the gcs before that peer is "
                         f"reported lost (default {PEER_TIMEOUT_S:g})" if is_sim else
                         f"wall seconds without the simulator{' or an agent' if prog == 'gcs' else ''} before "
                         f"{'that peer is' if prog == 'gcs' else 'it is'} reported lost and MAV_STATE_CRITICAL "
                         f"(default {PEER_TIMEOUT_S:g})"))
    p.add_argument("--signing-key", type=path_arg, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex digits or a passphrase); every service of "
                        "the SITL must use the same one (default: the scenario's mission.signing_key_file)")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop cleanly when the parent process (the launcher) goes away")
    if not is_sim:  # the simulator owns the clock: started again it starts the mission again, at t = 0
        records = "--tlog and --journal files" if prog == "gcs" else "--tlog file"
        p.add_argument("--append", action="store_true",
                       help=f"continue the {records} instead of replacing {'them' if prog == 'gcs' else 'it'}: "
                            "a restarted service resumes its record (a torn last record is cut first)")
        p.add_argument("--sim-timeout", type=positive_float, metavar="S",
                       help="exit cleanly (code 3) when the simulator has been silent for S wall seconds, "
                            "counted from the start while it was never heard (default: report it, "
                            "MAV_STATE_CRITICAL, and wait for it)")
        p.add_argument("--sim-start-timeout", type=positive_float, metavar="T",
                       help="while the simulator was never heard, exit cleanly (code 3) T wall seconds after "
                            "the start (default: --sim-timeout's S; cotrack sitl passes its --startup-timeout, "
                            "as the simulator starts beside this service and may take seconds to answer)")
    return p


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario named on the command line with ``--seed`` and ``--duration`` applied."""
    over: dict[str, Any] = {}
    if args.seed is not None:
        over["mission.seed"] = args.seed
    if args.duration is not None:
        over["mission.duration_s"] = args.duration
    return load_scenario(args.scenario, over or None)


def setup_logging(name: str, level: str) -> logging.Logger:
    """Log records to stderr, one line each, wall-clock stamped (the launcher redirects to a file)."""
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s", "%H:%M:%S"))
    root.addHandler(h)
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
    return logging.getLogger(name)


# --------------------------------------------------------------------------
# Output paths, checked at start
# --------------------------------------------------------------------------

#: Kinds of output path: a folder files are written into (``--out``); a file written whole at once
#: (temporary file beside it, renamed over it: ``--stats``, ``--status``); a file of records opened at
#: start and written in place (``--tlog``, ``--journal``, ``--trace``).
OUTPUT_DIR, OUTPUT_WHOLE, OUTPUT_RECORD = "directory", "whole file", "record file"


class OutputRefused(ValueError):
    """An output path no file can be written to: one line for the user, exit code 2 (:func:`run_main`)."""


@dataclass(frozen=True)
class OutputPath:
    """One output path of a service's command line: its option, the path and its kind (``OUTPUT_*``)."""

    flag: str
    path: str
    kind: str


def output_refusal(out: OutputPath) -> str | None:
    """Why ``out`` cannot be written, in one line, or None (missing folders are created, as writing would).

    A folder, and the folder of a file written whole, must take a new file
    (:func:`cotrack.files.usable_output_dir`); a file must not be a folder;
    a record file that exists, a device or FIFO of any kind and the file
    stdout goes to (``/dev/stdout``) must be writable (each is opened in
    place, ``/dev/full`` included), else its folder must take it.
    """
    p = Path(out.path)
    if out.kind == OUTPUT_DIR:
        return output_dir_refusal(p, f"{out.flag} directory")
    # the verb says what fails: a record file is opened now, a whole file written later
    what = f"cannot {'open' if out.kind == OUTPUT_RECORD else 'write'} the {out.flag} file {p}"
    if p.is_dir():
        return f"{what}: {os.strerror(errno.EISDIR)}"
    if (out.kind == OUTPUT_RECORD and p.exists()) or written_in_place(p):  # opened in place (a device too)
        return None if os.access(p, os.W_OK) else f"{what}: {os.strerror(errno.EACCES)}"
    try:
        usable_output_dir(p.parent)
    except OSError as exc:
        return f"{what}: {exc.strerror or exc}"
    return None


def refuse_outputs(outputs: Iterable[OutputPath]) -> None:
    """Raise :class:`OutputRefused` for the first output that cannot be written (before anything is opened)."""
    for out in outputs:
        why = output_refusal(out)
        if why is not None:
            raise OutputRefused(why)


# --------------------------------------------------------------------------
# Simulated time from the simulator's stamps
# --------------------------------------------------------------------------


def sim_stamp(msg: Any) -> float | None:
    """Simulated seconds a message is stamped with: ``time_usec`` or ``time_boot_ms``, else None.

    Division by the exact power of ten, so ``300000 us`` and ``300 ms`` give
    the same float.
    """
    t = getattr(msg, "time_usec", None)
    if t is not None:
        return int(t) / 1e6
    t = getattr(msg, "time_boot_ms", None)
    if t is not None:
        return int(t) / 1e3
    return None


def is_sim_source(sysid: int, uav_ids: Iterable[int]) -> bool:
    """True for the simulator's identities: a vehicle of the scenario or the truth source 210."""
    return sysid == codec.SIM_SYSID or sysid in set(uav_ids)


#: The simulator's STATUSTEXT naming its configuration: this prefix and :func:`config_id`.
CONFIG_ANNOUNCE = "cotrack config "
#: ``stop_reason`` of an agent or gcs whose configuration is not the simulator's.
CONFIG_MISMATCH = "configuration differs from the simulator's"
#: ``stop_reason`` of an agent or gcs that stopped at ``--sim-timeout`` (exit code :data:`EXIT_PEER_LOST`).
SIM_LOST = "simulator lost"


def config_id(s: Scenario) -> str:
    """The first 16 hex digits of the resolved configuration's hash (scenario, seed, duration, ...)."""
    return config_sha256(s)[:16]


def _statustext(msg: Any) -> str | None:
    """The text of the simulator's STATUSTEXT, or None for any other message."""
    if msg.get_type() != "STATUSTEXT" or msg.get_srcSystem() != codec.SIM_SYSID:
        return None
    text = msg.text
    if isinstance(text, (bytes, bytearray)):
        text = text.decode("utf-8", "replace")
    return str(text).rstrip("\x00")


def announced_config(msg: Any) -> str | None:
    """The :func:`config_id` a simulator's configuration STATUSTEXT carries, or None."""
    text = _statustext(msg)
    return text[len(CONFIG_ANNOUNCE):].strip() if text is not None and text.startswith(CONFIG_ANNOUNCE) else None


def is_mission_complete(msg: Any) -> bool:
    """The simulator's end-of-mission STATUSTEXT."""
    text = _statustext(msg)
    return text is not None and text.startswith(MISSION_COMPLETE)


class Series:
    """Samples of one quantity; summarised as count, median, p95 and max."""

    def __init__(self) -> None:
        self.values: list[float] = []

    def add(self, v: float) -> None:
        self.values.append(float(v))

    def summary(self, scale: float = 1.0, digits: int = 6) -> dict[str, float | int | None]:
        """``count``, ``median``, ``p95``, ``max`` (scaled), and ``zero``: the share of samples that are 0."""
        a = np.asarray(self.values, dtype=float) * scale
        if a.size == 0:
            return {"count": 0, "median": None, "p95": None, "max": None, "zero": None}
        return {"count": int(a.size), "median": round(float(np.median(a)), digits),
                "p95": round(float(np.percentile(a, 95)), digits), "max": round(float(a.max()), digits),
                "zero": round(float(np.mean(np.abs(a) < 1e-9)), 4)}


class Deadline:
    """How often a control loop missed its deadlines, from lag samples (simulated seconds late).

    ``late_frames``: samples more than one frame late (the vehicle flew at
    least a frame on an older command, or the service's tick trailed the
    simulator by more than the frame it belongs to); ``missed_periods``:
    samples a whole control period (``planner.period_s``) late or more, so
    that period's plan came too late to be flown. Counted as the samples
    arrive (cheap enough for the status file).
    """

    def __init__(self, frame_s: float, period_s: float) -> None:
        self.frame_s = float(frame_s)
        self.period_s = float(period_s)
        self.samples = 0
        self.late_frames = 0
        self.missed_periods = 0
        self.max_lag_s = 0.0

    def add(self, lag: float) -> None:
        eps = 1e-6
        self.samples += 1
        if lag > self.frame_s + eps:
            self.late_frames += 1
        if lag >= self.period_s - eps:
            self.missed_periods += 1
        if lag > self.max_lag_s:
            self.max_lag_s = float(lag)

    def summary(self) -> dict[str, Any]:
        return {"samples": self.samples, "late_frames": self.late_frames, "missed_periods": self.missed_periods,
                "max_lag_s": round(self.max_lag_s, 6) if self.samples else None}


class StampClock:
    """The agent's and gcs's "now": the newest simulator stamp seen, never the wall clock.

    Feed every simulator message to :meth:`observe` *before* handling it;
    it returns True when the clock is about to advance past a time that was
    not yet ticked, so the caller ticks the core at the old time first. With
    a backlog (a slow receiver) every frame is still ticked, in order, and
    each message is handled at the time of the frame it belongs to.
    """

    #: A stamp this far behind "now" is not a late message but a simulator whose clock went back [s].
    REWIND_S = 1.0

    def __init__(self) -> None:
        self.now = 0.0
        self.seen = False  # a stamped simulator message has arrived
        self.ticked: float | None = None
        #: stamps more than REWIND_S behind now (a restarted simulator): kept out of the clock, counted
        self.rewinds = 0
        self.rewound_to: float | None = None  # the first such stamp

    def observe(self, msg: Any) -> float | None:
        """Returns the time to tick *before* adopting the message's newer stamp, or None."""
        t = sim_stamp(msg)
        if t is None:
            return None
        due = None
        if not self.seen:
            self.seen = True
            self.now = t
            return None
        if t > self.now:
            if self.ticked is None or self.now > self.ticked:
                due = self.now
            self.now = t
        elif t < self.now - self.REWIND_S:
            if not self.rewinds:
                self.rewound_to = t
            self.rewinds += 1
        return due

    def due(self) -> float | None:
        """The time to tick after a drain (None when already ticked or no stamp yet)."""
        if self.seen and (self.ticked is None or self.now > self.ticked):
            return self.now
        return None


def mark_incomplete(summary: dict[str, Any]) -> dict[str, Any]:
    """Mark a SITL ``summary`` as of a mission that did not run its course (in place; returned).

    ``sitl.complete`` false, and no ``success`` true for the station's figures nor the agents' (team
    and per UAV): no failure so far is not a success, a later target could still have been lost.
    """
    summary.setdefault("sitl", {})["complete"] = False
    agents = summary.get("agents") or {}
    for figures in (summary, agents, *(agents.get("per_uav") or {}).values()):
        if isinstance(figures, dict) and figures.get("success"):
            figures["success"] = None
    return summary


def warn_rewind(clock: StampClock, before: int, log: logging.Logger) -> None:
    """Log once that the simulator's stamps went back (``clock.rewinds`` was ``before`` until now).

    A simulator started again mid-mission starts again at t = 0; the agents
    and the gcs keep their own time (the clock never goes back), so the two
    halves of such a mission do not fit together.
    """
    if before == 0 and clock.rewinds:
        log.warning("the simulator's clock went back from t=%.1f s to t=%.1f s (a restarted sim_bridge?): its "
                    "messages are handled at this service's time; start the whole mission again",
                    clock.now, clock.rewound_to)


# --------------------------------------------------------------------------
# The service base
# --------------------------------------------------------------------------


#: The fields of :meth:`Service.process_stats` that make a process's row in a mission summary's
#: ``processes`` table (the gcs's own summary and the launcher's, which adds ``exit_code``).
PROCESS_STAT_KEYS = ("pid", "packets_in", "packets_out", "dropped", "dropped_total", "cpu_s", "cpu_user_s",
                     "cpu_system_s", "mission_cpu_s", "mission_sim_s", "cpu_ms_per_sim_s", "peak_rss_mb",
                     "wall_s")


class Service:
    """Sockets, tlog, keep-alives, status file, statistics and signals of one service process.

    Subclasses implement :meth:`run` (returning an exit code) and
    :meth:`destinations` (node address -> links).

    Parameters
    ----------
    name : str
        Service name for logs and statistics (``sim_bridge``, ``uav_agent.2``, ``gcs``).
    args : argparse.Namespace
        From :func:`service_parser` (plus the service's own options).
    scenario : Scenario
    sysid, compid : int
        The service's own MAVLink identity (its HEARTBEATs).
    mav_type : int
        MAV_TYPE of its HEARTBEAT.
    """

    def __init__(self, name: str, args: argparse.Namespace, scenario: Scenario, *, sysid: int, compid: int,
                 mav_type: int) -> None:
        self.name = name
        self.args = args
        # Every output path first, before a socket is bound or a file opened: a place that can never be
        # written is one line and exit code 2 now, not an error after the whole mission.
        refuse_outputs(self.output_paths())
        self.s = scenario
        self.log = logging.getLogger(name)
        self.uav_ids = tuple(range(1, scenario.uavs.count + 1))
        forward = getattr(args, "forward_addr", None)
        self.plan = PortPlan(args.base_port, self.uav_ids, args.host, forward)
        self.speedup = float(args.speedup)
        # --signing-key, else the scenario's mission.signing_key_file (both empty: unsigned links)
        key_file = args.signing_key or scenario.mission.signing_key_file
        try:
            self.signing_key = codec.load_signing_key(key_file) if key_file else None
        except ValueError as exc:  # say which key file, and where it came from
            source = "--signing-key" if args.signing_key else "mission.signing_key_file"
            raise ValueError(f"{source} {key_file}: {exc}") from None
        self.pool = EndpointPool(self.signing_key)
        self.d = self.pool.dialect
        self.sysid, self.compid, self.mav_type = int(sysid), int(compid), int(mav_type)
        self.tlog = TlogWriter(args.tlog, append=bool(getattr(args, "append", False))) if args.tlog else None
        self.poller = Poller()
        self.links: dict[str, MavLink] = {}
        #: runner-level events and drops (``no_route:<dest>``, ...)
        self.counts: Counter[str] = Counter()
        self.stop_reason: str | None = None
        self.mav_state = MAV_STATE_BOOT
        self.state = "starting"
        self.t_start = time.monotonic()
        self._next_heartbeat = 0.0
        self._next_status = 0.0
        self._status_extra: dict[str, Any] = {}
        self._parent = os.getppid() if args.exit_with_parent else None
        self._next_parent_check = 0.0
        self._stats_written = False
        self._silence_deferred: set[str] = set()  # peers whose silence verdict waited for a backlog (peer_silent)
        self._said_waiting = False  # "waiting for the simulator (nothing heard yet)" logged (watch_simulator)
        #: The simulator announced this service's own configuration (:meth:`check_sim_config`).
        self.config_confirmed = False
        self._kernel_drops: tuple[float, dict[str, int]] | None = None  # (monotonic time read, table): link_drops
        #: Why the service stopped with an error (an output it could not write), or None.
        self.fatal: str | None = None
        #: Files checked for write errors by :meth:`check_outputs` (the tlog, journals, traces).
        self.outputs: list[Any] = [self.tlog] if self.tlog is not None else []
        #: (CPU seconds, simulated time) at the first tick past 0 and at the last tick (:meth:`note_tick`)
        self._cpu_at_start: tuple[float, float] | None = None
        self._cpu_last: tuple[float, float] | None = None

    def output_paths(self) -> list[OutputPath]:
        """The output paths of this service's command line (subclasses add their own), checked at start."""
        a = self.args
        given = (("--tlog", a.tlog, OUTPUT_RECORD), ("--stats", a.stats, OUTPUT_WHOLE),
                 ("--status", a.status, OUTPUT_WHOLE))
        return [OutputPath(flag, str(path), kind) for flag, path, kind in given if path]

    # ------------------------------------------------------------ sockets

    def listen(self, name: str, port: int, *, never_peers: Iterable[tuple[str, int]] = ()) -> MavLink:
        # Only senders of valid (with signing: correctly signed) frames become peers (never ``never_peers``).
        try:
            sock = UdpListener(port, self.plan.host, peers_on_valid=True, never_peers=never_peers)
        except PortInUseError:
            raise
        except OSError as exc:  # a --host that resolves but is none of this machine's addresses
            if exc.errno != errno.EADDRNOTAVAIL:
                raise
            raise ValueError(f"--host {self.plan.host}: cannot bind UDP port {port} there: "
                             f"{exc.strerror} (not an address of this machine)") from None
        link = MavLink(sock, self.pool, name, tlog=self.tlog, signing_key=self.signing_key, logger=self.log)
        self.links[name] = link
        self.poller.register(link)
        return link

    def connect(self, name: str, host: str, port: int) -> MavLink:
        # A link to one known peer reads only that peer's datagrams (nobody else can inject into it).
        link = MavLink(UdpSender(host, port, only_remote=True), self.pool, name, tlog=self.tlog,
                       signing_key=self.signing_key, logger=self.log)
        self.links[name] = link
        self.poller.register(link)
        return link

    def destinations(self, dest: str) -> list[tuple[MavLink, tuple[str, int] | None]]:
        """Links (and peer address, None for the link's default) that carry messages for node ``dest``."""
        raise NotImplementedError

    def targets_for(self, out: Outgoing) -> list[tuple[MavLink, tuple[str, int] | None]]:
        """Where one outgoing message goes; by default :meth:`destinations` of its address."""
        return self.destinations(out.dest)

    def route(self, outgoing: Sequence[Outgoing]) -> None:
        """Send what a core returned. A message addressed to two nodes that share a link goes once.

        The tlog gets each frame once: a message sent to several links has
        one record, and a received one sent on (a relay, the telemetry
        forward) none beyond its record on arrival, as in MAVProxy's tlogs.
        """
        if not outgoing:
            return
        recorder = FrameRecorder(self.tlog)
        frames: dict[int, bytes | None] = {}
        # One datagram per (link, peer) for the whole batch: a receiver never drains half of it.
        batches: dict[tuple[int, Any], tuple[MavLink, Any, list[bytes], set[int]]] = {}
        for out in outgoing:
            targets = self.targets_for(out)
            if not targets:
                self.counts[f"no_route:{out.dest}"] += 1
                continue
            key = id(out.msg)
            if key not in frames:
                frames[key] = self.pool.frame(out.msg)
                if frames[key] is not None and getattr(out.msg, RX_TAG, False):
                    recorder.mark(frames[key])  # recorded when it arrived
            frame = frames[key]
            if frame is None:
                self.counts["unsendable"] += 1
                continue
            for link, addr in targets:
                b = batches.setdefault((id(link), addr), (link, addr, [], set()))
                if key not in b[3]:
                    b[3].add(key)
                    b[2].append(frame)
        for link, addr, fs, _keys in sorted(batches.values(), key=lambda b: self.send_order(b[0])):
            link.send_frames(fs, addr, recorder=recorder)

    def send_order(self, link: MavLink) -> int:
        """Sort key of a link's datagram within one :meth:`route` call (lower goes first)."""
        return 0

    # ------------------------------------------------------------ keep-alives

    def heartbeat_msg(self) -> Any:
        """This service's HEARTBEAT with its current MAV_STATE."""
        from cotrack.nodes import stamp

        hb = self.d.MAVLink_heartbeat_message(self.mav_type, MAV_AUTOPILOT_INVALID, 0, 0, self.mav_state, 3)
        return stamp(hb, self.sysid, self.compid)

    def heartbeat_links(self) -> list[tuple[MavLink, tuple[str, int] | None]]:
        """Where this service's HEARTBEATs go (subclasses choose)."""
        return []

    def check_sim_config(self, msg: Any) -> bool:
        """Whether ``msg`` is the simulator's configuration announcement (then consumed).

        Services started by hand with another scenario, seed or duration than
        the simulator's would fly a different mission silently: on the first
        announcement that differs from this service's own :func:`config_id`
        the service logs it and stops (:data:`CONFIG_MISMATCH`, exit code 2).
        One that matches sets :attr:`config_confirmed`: the agents and the gcs
        report ready (MAV_STATE_STANDBY) only then, so the simulator never
        starts its clock with a service that is about to refuse its mission
        (QA: it started, and the refusing agent's vehicle flew the failsafe
        orbit in a mission reported a success).
        """
        cid = announced_config(msg)
        if cid is None:
            return False
        mine = config_id(self.s)
        if cid == mine:
            self.config_confirmed = True
        elif self.stop_reason is None:
            self.log.error("the simulator runs another configuration (config %s, this service's %s): every "
                           "service of one SITL needs the same scenario, seed and duration; stopping", cid, mine)
            # POWEROFF (shutting down), not CRITICAL: the simulator counts CRITICAL as ready (a service that
            # lost a peer mid-mission) and started its clock on this heartbeat (QA)
            self.set_mav_state(MAV_STATE_POWEROFF)
            self.stop_reason = CONFIG_MISMATCH
        return True

    def send_heartbeat(self, *, now_wall: float | None = None, force: bool = False) -> None:
        t = time.monotonic() if now_wall is None else now_wall
        if not force and t < self._next_heartbeat:
            return
        self._next_heartbeat = t + HEARTBEAT_PERIOD_S
        hb = self.heartbeat_msg()
        frame = self.pool.frame(hb)
        if frame is None:
            return
        self.send_to_all(self.heartbeat_links(), frame)

    def send_to_all(self, targets: Iterable[tuple[MavLink, tuple[str, int] | None]], frame: bytes, *,
                    received: bool = False) -> int:
        """Send one frame to every ``(link, address)`` of ``targets``; the tlog records it once.

        ``received``: the frame came in (and was recorded then): relayed
        as it is, it gets no second record. Returns the datagrams sent.
        """
        recorder = FrameRecorder(self.tlog, [frame] if received else ())
        return send_to_all(targets, [frame], recorder)

    def time_report(self, t: float) -> bytes | None:
        """SYSTEM_TIME with ``time_boot_ms`` = the simulated time this service has just ticked.

        Sent after every tick, after the tick's own output, to the simulator
        (an agent's also to the gcs): it measures how far behind the service
        runs and paces ``--lockstep``. A runner-level message: the runners
        consume it, no core sees it.
        """
        from cotrack.nodes import stamp

        msg = self.d.MAVLink_system_time_message(int(time.time() * 1e6), int(round(t * 1e3)) & 0xFFFFFFFF)
        return self.pool.frame(stamp(msg, self.sysid, self.compid))

    def set_mav_state(self, state: int) -> None:
        """Change the advertised MAV_STATE and tell the peers at once."""
        if state != self.mav_state:
            self.mav_state = state
            self.send_heartbeat(force=True)

    # ------------------------------------------------------------ status and signals

    def write_status(self, state: str | None = None, *, force: bool = False, **extra: Any) -> None:
        """Rewrite the ``--status`` file (at most 4 times a second unless ``force``)."""
        if state is not None:
            self.state = state
        self._status_extra.update(extra)
        path = self.args.status
        if not path:
            return
        t = time.monotonic()
        if not force and t < self._next_status:
            return
        self._next_status = t + 0.25
        obj = {"service": self.name, "pid": os.getpid(), "state": self.state, "mav_state": self.mav_state,
               "wall_s": round(t - self.t_start, 3), "dropped": self.link_drops(max_age_s=1.0),
               "sockets": {name: link.sock.local_address[1] for name, link in self.links.items()
                           if not link.sock.closed},
               "packets_in": {name: link.sock.datagrams_in for name, link in self.links.items()},
               **self._status_extra, **self.status_extra()}
        try:
            write_json(path, obj)
        except OSError as exc:  # a full disk must not stop the mission
            self.counts["status_write_error"] += 1
            self.log.debug("status file: %s", exc)

    def install_signal_handlers(self) -> None:
        """SIGTERM / SIGINT ask the loop to stop; they also wake a blocked select at once."""
        def handler(signum: int, frame: Any) -> None:
            self.stop_reason = signal.Signals(signum).name

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        try:
            signal.set_wakeup_fd(self.poller.wakeup_fd, warn_on_full_buffer=False)
        except (ValueError, OSError):  # not the main thread (tests driving a service in a thread)
            pass

    def status_extra(self) -> dict[str, Any]:
        """More fields for the status file, computed only when it is written (subclasses)."""
        return {}

    def link_drops(self, max_age_s: float = 0.0) -> dict[str, dict[str, int]]:
        """Input dropped per link and reason: the decoder's (``unsigned``, ``bad_signature``, ``replay``,
        ``bad_crc``, ...), the socket's (``foreign_source``) and the kernel's (``receive_buffer_full``:
        whole datagrams lost before they were read, Linux); links without drops are left out.

        ``max_age_s``: the kernel's counts may be this old (the status file, written 4 times a second,
        reads the system's socket table once a second; the final statistics read it fresh).
        """
        out: dict[str, dict[str, int]] = {}
        t = time.monotonic()
        if self._kernel_drops is None or t - self._kernel_drops[0] > max_age_s:
            self._kernel_drops = (t, udp_socket_drops())  # one read for every link
        table = self._kernel_drops[1]
        for name, link in self.links.items():
            d = {k: int(v) for k, v in link.errors.items() if v}
            d.update({k: int(v) for k, v in link.sock.recv_errors.items() if v})
            lost = link.sock.kernel_drops(table)
            if lost:
                d["receive_buffer_full"] = int(lost)
            if d:
                out[name] = dict(sorted(d.items()))
        return out

    def peer_silent(self, key: str, heard: float | None, timeout: float, now: float) -> bool:
        """Whether the peer ``key``, last heard at wall time ``heard``, has been silent for more than ``timeout``.

        The first time a silence passes the time-out, a datagram waiting on
        any link defers the verdict by one housekeeping round: a process
        resumed after a SIGSTOP of its own has its peers' messages queued in
        its sockets while the wall clock says it heard nothing for the whole
        stop (it warned, then said "heard again" 0.1 s later; QA). Only once
        per silence, so traffic from others cannot hide a dead peer.
        """
        if heard is None or now - heard <= timeout:
            self._silence_deferred.discard(key)
            return False
        if key not in self._silence_deferred:
            self._silence_deferred.add(key)
            if self.poller.wait(0.0):
                return False
        return True

    def watch_simulator(self, heard: float | None, lost: bool, now: float, where: str) -> None:
        """Say that the simulator was never heard, and stop at ``--sim-timeout`` (:data:`SIM_LOST`).

        Parameters
        ----------
        heard : float or None
            Wall time (``time.monotonic``) the simulator was last heard; None: never.
        lost : bool
            The service has reported it silent (MAV_STATE_CRITICAL after ``--peer-timeout``).
        now : float
            Wall time now.
        where : str
            Where this service listens for it, for the log line ("on the radio port 127.0.0.1:14600").

        Never heard counts as silence since this service started: a gcs or an
        agent without a simulator said nothing and never left, ``--sim-timeout``
        or not (``peer_silent`` has no verdict on a peer never heard; QA). Once
        heard, the time-out needs the loss reported first (``lost``), as before.
        """
        limit = self.args.sim_timeout
        given = getattr(self.args, "sim_start_timeout", None)  # before the simulator is first heard; alone too
        start_limit, flag = (given, "--sim-start-timeout") if given is not None else (limit, "--sim-timeout")
        if heard is None and not self._said_waiting and now - self.t_start > self.args.peer_timeout:
            self._said_waiting = True
            self.log.info("waiting for the simulator (nothing heard yet %s)%s", where,
                          f": stopping {start_limit:g} s after the start ({flag})" if start_limit is not None
                          else "")
        if self.stop_reason is not None:
            return
        if heard is None:
            if start_limit is not None and self.peer_silent("simulator at start", self.t_start, start_limit, now):
                self.log.warning("nothing heard from the simulator %s in %.1f s (wall, %s): stopping",
                                 where, start_limit, flag)
                self.stop_reason = SIM_LOST
        elif limit is not None and lost and now - heard > limit:
            self.log.warning("simulator silent %s for %.1f s (wall, --sim-timeout): stopping", where, limit)
            self.stop_reason = SIM_LOST

    def fail(self, reason: str) -> None:
        """Stop with an error (exit code 1): logged once, one line."""
        if self.fatal is None:
            self.fatal = reason
            self.log.error("%s: stopping", reason)
        self.stop_reason = self.stop_reason or "error"

    def check_outputs(self) -> None:
        """Stop cleanly when an output file could not be written (full disk): its error, in one line."""
        for f in self.outputs:
            err = getattr(f, "error", None)
            if err is not None and self.fatal is None:
                self.fail(f"cannot write {f.path}: {err.strerror or err}")

    def check_parent(self) -> None:
        """Periodic chores: flush the tlog when due, stop on an output error; with
        ``--exit-with-parent``, stop when the launcher is gone (we were re-parented)."""
        if self.tlog is not None:
            self.tlog.flush_if_due()
        self.check_outputs()
        if self._parent is None:
            return
        t = time.monotonic()
        if t < self._next_parent_check:
            return
        self._next_parent_check = t + 0.5
        if os.getppid() != self._parent:
            self.log.warning("parent process %d is gone: stopping", self._parent)
            self.stop_reason = "parent exited"

    # ------------------------------------------------------------ statistics

    def note_tick(self, sim_t: float) -> None:
        """Record a tick at ``sim_t``: the CPU of the ticks after the first one past 0 is the mission's.

        Start-up (imports, the world, the dialect) costs a second or more of
        CPU per process, and the outputs written at the end (figures) more;
        CPU per simulated second between the first and the last tick is what
        a speedup needs (``mission_cpu_s`` in :meth:`process_stats`).  Called
        after each tick's work, so the window ``(t_first, t_last]`` holds the
        work of the ticks in it.
        """
        mark = (time.process_time(), float(sim_t))
        if self._cpu_at_start is None and sim_t > 0.0:
            self._cpu_at_start = mark
        self._cpu_last = mark

    def _mission_cpu(self) -> dict[str, float | None]:
        if self._cpu_at_start is None or self._cpu_last is None:
            return {"mission_cpu_s": None, "mission_sim_s": None, "cpu_ms_per_sim_s": None}
        cpu = self._cpu_last[0] - self._cpu_at_start[0]
        sim = self._cpu_last[1] - self._cpu_at_start[1]
        return {"mission_cpu_s": round(cpu, 3), "mission_sim_s": round(sim, 3),
                "cpu_ms_per_sim_s": round(1e3 * cpu / sim, 3) if sim > 0.0 else None}

    def process_stats(self) -> dict[str, Any]:
        """Packets in/out, drops by reason, CPU seconds and peak memory of this process.

        :data:`PROCESS_STAT_KEYS` of it make a process's row in a mission summary.
        """
        ru = resource.getrusage(resource.RUSAGE_SELF)
        links = {name: link.counters() for name, link in self.links.items()}
        dropped: Counter[str] = Counter()
        for link in self.links.values():
            for k, v in link.errors.items():
                dropped[f"decode:{k}"] += v
            for k, v in link.sock.send_errors.items():
                if k != "no_peer":  # nobody listening yet (a heartbeat into the void): not a loss
                    dropped[f"send:{k}"] += v
            for k, v in link.sock.recv_errors.items():
                dropped[f"recv:{k}"] += v
        for k, v in self.pool.errors.items():
            dropped[f"encode:{k}"] += v
        for k, v in self.counts.items():
            if k.startswith(("no_route", "unsendable", "dropped")):
                dropped[k] += v
        peak_kb = ru.ru_maxrss if sys.platform != "darwin" else ru.ru_maxrss / 1024
        return {
            "service": self.name,
            "pid": os.getpid(),
            "packets_in": sum(link.sock.datagrams_in for link in self.links.values()),
            "packets_out": sum(link.sock.datagrams_out for link in self.links.values()),
            "messages_in": sum(link.messages_in for link in self.links.values()),
            "messages_out": sum(link.messages_out for link in self.links.values()),
            "bytes_in": sum(link.sock.bytes_in for link in self.links.values()),
            "bytes_out": sum(link.sock.bytes_out for link in self.links.values()),
            "dropped": dict(sorted(dropped.items())),
            "dropped_total": int(sum(dropped.values())),
            "cpu_user_s": round(ru.ru_utime, 3),
            "cpu_system_s": round(ru.ru_stime, 3),
            "cpu_s": round(ru.ru_utime + ru.ru_stime, 3),
            **self._mission_cpu(),
            "peak_rss_mb": round(peak_kb / 1024.0, 1),
            "wall_s": round(time.monotonic() - self.t_start, 3),
            "links": links,
            "events": dict(sorted(self.counts.items())),
            "tlog": {"path": str(self.tlog.path), "records": self.tlog.records} if self.tlog else None,
        }

    def write_stats(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        st = self.process_stats()
        st["link_drops"] = self.link_drops()
        if self.fatal is not None:
            st["error"] = self.fatal
        if extra:
            st.update(extra)
        self._stats_written = True
        if self.args.stats:
            try:
                write_json(self.args.stats, st)
            except OSError as exc:  # a full disk: say so, never a traceback
                self.log.error("cannot write the statistics %s: %s", self.args.stats, exc.strerror or exc)
        return st

    # ------------------------------------------------------------ lifecycle

    def run(self) -> int:
        raise NotImplementedError

    def close(self) -> None:
        for f in self.outputs:
            f.close()
        for link in self.links.values():
            link.close()
        self.poller.close()

    def main(self) -> int:
        """Run, then always flush the tlog, write the statistics and close the sockets."""
        self.install_signal_handlers()
        code = EXIT_ERROR
        # Everything built at start-up (scenario, world, dialect, cores) is permanent: keep it out of
        # the collector's scans so a garbage collection pause stays short inside the control loop.
        gc.collect()
        gc.freeze()
        try:
            code = self.run()
            for f in self.outputs:  # the last records (a trace's header in a short run) may hit a full disk:
                f.flush()           # written now, checked below, not first at close() after the verdict
            self.check_outputs()
            if self.fatal is not None:
                code = EXIT_ERROR
        except OSError as exc:  # an output that cannot be written: one line, a clean stop
            self.fail(f"{exc.filename or 'output'}: {exc.strerror or exc}")
            code = EXIT_ERROR
        except Exception:  # noqa: BLE001 - log the bug, still leave stats and a flushed tlog behind
            self.log.exception("%s failed", self.name)
            code = EXIT_ERROR
        finally:
            try:
                if not self._stats_written:
                    self.write_stats({"exit_reason": self.stop_reason or "error"})
            except Exception:  # noqa: BLE001
                self.log.exception("could not write statistics")
            self.write_status("stopped" if self.stop_reason else self.state, force=True)
            self.close()
        return code


def run_main(build: Callable[[argparse.Namespace, Scenario], Service], parser: argparse.ArgumentParser,
             argv: Sequence[str] | None = None) -> int:
    """Parse, set up logging, build and run a service; user errors print one line and exit 2."""
    args = parser.parse_args(argv)
    log = setup_logging(parser.prog, args.log_level)
    try:
        scenario = scenario_from_args(args)
        svc = build(args, scenario)
    except (ConfigError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except PortInUseError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # an output that cannot be created (read-only place, a file for a directory)
        what = f"cannot open {exc.filename}: {exc.strerror}" if exc.filename else str(exc)
        print(f"{parser.prog}: error: {what}", file=sys.stderr)
        return EXIT_USAGE
    for line in svc.plan.lines(forward=hasattr(args, "forward_addr")):
        log.info("%s", line)
    return svc.main()
