"""``cotrack sitl SCENARIO``: the multi-process SITL launcher.

Starts the three services as separate OS processes talking MAVLink 2 over
loopback UDP (port plan in :mod:`cotrack.service`): ``python -m sim_bridge``,
``python -m gcs`` and one ``python -m uav_agent --id N`` per UAV, each with
its log, tlog, statistics and status file in the output directory::

    DIR/<service>.log          stdout and stderr of the process
    DIR/<service>.tlog         every MAVLink frame it sent and received
    DIR/<service>.stats.json   packets in/out/dropped, CPU time, peak memory
    DIR/<service>.status.json  state and simulated time while it runs
    DIR/processes.json         the children's process ids (written at start)
    DIR/sim_trace.csv          the simulator's truth per frame
    DIR/station_journal.csv    the station's 1 Hz estimates (survives a crash of the gcs)
    DIR/summary.json           the gcs's mission summary (schema of ``cotrack run``),
                               completed with the agents' and simulator's figures
                               and ``processes`` (per-process statistics and exit
                               codes), also when the run is stopped
    DIR/*.png, bearings.csv... the figures and filter record, as ``cotrack run``

It waits until every service is up and the mission clock has started
(``--startup-timeout``, naming who did not come up), shows the simulated
time, and stops everything cleanly on Ctrl-C or SIGTERM (SIGTERM to each
child's process group, SIGKILL after a grace period, so no orphan remains).
A child that dies is reported with its exit code and the tail of its log,
and the launcher exits non-zero. A stopped run (signal, death, time-out)
still gets its summary: the gcs's partial one (``sitl.complete`` false) or,
without one, what the launcher knows, merged with every child's exit code
and statistics like a finished run's, ``sitl.stopped`` saying why. With
``--restart`` a dead agent or gcs is
started again (``--restart-delay`` wall seconds later, at most
``--max-restarts`` times each), appending to its log, tlog and journal, and
the mission goes on (``summary["restarts"]`` lists them). With
``--sim-timeout S`` the agents and the gcs leave by themselves (exit code 3)
``S`` wall seconds after the simulator fell silent; if the simulator died,
the launcher waits for that before reporting. An output directory that
cannot be created is one line and exit code 2; a child stopped by a full
disk is reported with the free space left.

``register(subparsers)`` adds the ``sitl`` subcommand to the ``cotrack``
CLI; ``python -m missions.sitl`` runs it standalone.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cotrack import service as svc
from cotrack.argtypes import path_arg
from cotrack.files import RUN_OUTPUTS, claim_output_dir, folder_in_the_way, os_error_text, output_dir_refusal
from cotrack.nodes import merge_rejections
from missions.interrupts import exit_code, signal_number
from missions.text import PRIORS_ONLY, plural, simulated_time_bar

__all__ = ["SitlError", "Child", "run_sitl", "merge_summary", "register", "build_parser", "main", "benchmark",
           "BENCH_SPEEDUPS", "EXIT_CHILD_FAILED", "pid_alive"]

#: A child died, or a service did not come up in time.
EXIT_CHILD_FAILED = 1
_LOG_TAIL_LINES = 25
#: A log line of a service's at ERROR or CRITICAL (``HH:MM:SS.mmm name LEVEL message``): group 1 the message.
_LOG_ERROR = re.compile(r"^\S+ \S+ (?:ERROR|CRITICAL) (.*)$")
#: A service's start-up refusal on stderr (``cotrack.service.run_main``): group 1 the message.
_USAGE_ERROR = re.compile(r"^\S+: error: (.*)$")
#: Free space below which a child's death report says the disk is full.
_LOW_DISK_BYTES = 64 * 1024
_PROJECT_ROOT = Path(__file__).resolve().parent.parent


class SitlError(Exception):
    """A SITL failure, printed as one paragraph; ``code`` is the exit status (2: the user can fix it)."""

    def __init__(self, message: str, code: int = EXIT_CHILD_FAILED) -> None:
        super().__init__(message)
        self.code = code


class _LateExit(SitlError):
    """Services still running after the mission ended: the mission itself ran its course."""


@dataclass
class Child:
    """One service process of the SITL."""

    name: str
    argv: list[str]
    out: Path
    proc: subprocess.Popen[bytes] | None = None
    returncode: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    #: earlier runs that ended early: exit code, simulated and wall time of the exit
    restarts: list[dict[str, Any]] = field(default_factory=list)
    #: monotonic time at which a dead child is started again (``--restart``)
    restart_at: float | None = None
    #: size of the log when the latest run started (a restart appends to it)
    log_start: int = 0

    def start(self, env: dict[str, str], *, append: bool = False) -> None:
        """Start (or restart: ``append`` continues the log, tlog and journal) the process."""
        argv = self.argv + (["--append"] if append else [])
        with self.log.open("ab" if append else "wb") as logf:
            self.log_start = logf.tell()
            # Own session and process group: a terminal's Ctrl-C reaches only the
            # launcher, which stops the children in order, and killpg reaches all.
            self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
                                         env=env, start_new_session=True)
        self.returncode = None

    @property
    def log(self) -> Path:
        return self.out / f"{self.name}.log"

    @property
    def tlog(self) -> Path:
        return self.out / f"{self.name}.tlog"

    @property
    def stats(self) -> Path:
        return self.out / f"{self.name}.stats.json"

    @property
    def status_path(self) -> Path:
        return self.out / f"{self.name}.status.json"

    def status(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.status_path.read_text())
        except (OSError, ValueError):
            return None

    def poll(self) -> int | None:
        if self.proc is not None and self.returncode is None:
            self.returncode = self.proc.poll()
        return self.returncode

    def exit_reason(self) -> str | None:
        """Why the latest run of the child stopped, from its log (that run's part), or None.

        In order: its one-line stop (``Service.fail``: ``... ERROR <why>: stopping``),
        a start-up refusal (``uav_agent: error: ...``, exit 2), the exception of its last
        traceback, its last ERROR line. The first ERROR line was often not the cause (a
        planner failure it flew on, the first run of a restarted child: review, session 14).
        """
        try:
            with self.log.open("rb") as f:
                f.seek(self.log_start)
                lines = f.read().decode(errors="replace").splitlines()
        except OSError:
            return None
        stop = usage = last_error = exc = None
        in_traceback = False
        for line in lines:
            m = _LOG_ERROR.match(line)
            if m:
                last_error = m.group(1).strip()
                if last_error.endswith(": stopping"):
                    stop = last_error[: -len(": stopping")]
            elif (u := _USAGE_ERROR.match(line)) is not None:
                usage = u.group(1).strip()
            if line.startswith("Traceback (most recent call last)"):
                in_traceback = True
            elif in_traceback and line and not line[0].isspace():
                exc, in_traceback = line.strip(), False  # "ValueError: ..." ends the traceback
        return stop or usage or exc or last_error

    def log_tail(self, n: int = _LOG_TAIL_LINES) -> str:
        try:
            lines = self.log.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join("    " + line for line in lines[-n:])


def _child_argv(module: str, scenario: str, common: list[str], extra: list[str], c_out: Path, name: str) -> list[str]:
    return [sys.executable, "-m", module, scenario, *common,
            "--tlog", str(c_out / f"{name}.tlog"), "--stats", str(c_out / f"{name}.stats.json"),
            "--status", str(c_out / f"{name}.status.json"), "--exit-with-parent", *extra]


def _same_host(a: str, b: str) -> bool:
    """Whether a datagram to host ``a`` reaches a socket bound to host ``b`` (both resolvable IPv4 names).

    The same address, or ``a`` unspecified (0.0.0.0 is this machine), or both on the loopback network
    (127.1 and localhost are 127.0.0.1's; the check compared the strings and let them through: review).
    """
    try:
        ia, ib = (ipaddress.ip_address(socket.gethostbyname(h)) for h in (a, b))
    except (OSError, ValueError):
        return False
    return ia == ib or ia.is_unspecified or (ia.is_loopback and ib.is_loopback)


def plan_children(scenario: str, n_uavs: int, out: Path, *, base_port: int, speedup: float, seed: int | None,
                  duration: float | None, forward: tuple[str, int] | None, log_level: str,
                  signing_key: str | None = None, figures: bool = True, lockstep: bool = False,
                  sim_timeout: float | None = None, external_agents: Sequence[int] = (),
                  plan_inline: bool = False, startup_timeout: float | None = None) -> list[Child]:
    """The command lines of the SITL's processes: sim_bridge, gcs, then the agents (but ``external_agents``)."""
    common = ["--base-port", str(base_port), "--speedup", repr(float(speedup)), "--log-level", log_level]
    if seed is not None:
        common += ["--seed", str(int(seed))]
    if duration is not None:
        common += ["--duration", repr(float(duration))]
    if signing_key:
        common += ["--signing-key", str(signing_key)]
    sim_extra = ["--trace", str(out / "sim_trace.csv")] + (["--lockstep"] if lockstep else [])
    children = [Child("sim_bridge", _child_argv("sim_bridge", scenario, common, sim_extra, out, "sim_bridge"), out)]
    gcs_extra = ["--out", str(out), "--journal", str(out / "station_journal.csv")] + \
        (["--forward", f"{forward[0]}:{forward[1]}"] if forward else ["--no-forward"])
    if lockstep:
        gcs_extra.append("--lockstep")
    if not figures:
        gcs_extra.append("--no-figures")
    # the children start beside the simulator: until they first hear it they wait the launcher's start-up
    # time, not S (with a short S they left before a loaded machine had started the simulator)
    lost: list[str] = []
    if sim_timeout is not None:
        lost += ["--sim-timeout", repr(float(sim_timeout))]
        if startup_timeout:
            lost += ["--sim-start-timeout", repr(float(max(startup_timeout, sim_timeout)))]
    children.append(Child("gcs", _child_argv("gcs", scenario, common, gcs_extra + lost, out, "gcs"), out))
    for n in range(1, n_uavs + 1):
        if n in external_agents:
            continue
        name = f"uav_agent.{n}"
        agent_extra = ["--id", str(n), *lost] + (["--plan-inline"] if plan_inline else [])
        children.append(Child(name, _child_argv("uav_agent", scenario, common, agent_extra, out, name),
                              out, extra={"uav_id": n}))
    return children


# --------------------------------------------------------------------------
# Summary
# --------------------------------------------------------------------------

#: Per-process fields copied into ``summary["processes"]``: the service's own, with its exit code after the pid.
PROCESS_FIELDS = (svc.PROCESS_STAT_KEYS[0], "exit_code", *svc.PROCESS_STAT_KEYS[1:])


def merge_summary(gcs_summary: dict[str, Any], stats: dict[str, dict[str, Any]], *,
                  exit_codes: dict[str, int | None] | None = None, wall_s: float | None = None) -> dict[str, Any]:
    """Complete the gcs's summary with what only the other processes know.

    ``planner_ms`` from every agent's planner samples (the same median and
    95th percentile as the in-process runner), ``failsafe_entries`` and the
    simulator's rejections from its statistics, each agent's rejections, the
    component seconds (``sim``: the simulator's ticks; ``planning``: the
    planner samples, CPU seconds of the planner thread or wall seconds
    inline; ``estimation``: the rest of the agents' ticks, without the
    planning done in them and their waits for the planner thread;
    ``routing``: the gcs's ticks), and ``processes``: per-process packets,
    drops, CPU time and peak memory.
    """
    out = dict(gcs_summary)
    agents = {name: st for name, st in stats.items() if name.startswith("uav_agent.")}
    sim = stats.get("sim_bridge", {})
    samples = np.concatenate([np.asarray(st.get("planner_s", []), dtype=float) for st in agents.values()]) \
        if agents else np.zeros(0)
    ms = samples * 1e3
    out["planner_ms"] = {"median": float(np.median(ms)) if ms.size else None,
                         "p95": float(np.percentile(ms, 95)) if ms.size else None}
    if "failsafe_entries" in sim:
        out["failsafe_entries"] = int(sim["failsafe_entries"])
    rejected = dict(out.get("rejected", {}))
    if sim:
        rejected["sim"] = dict(sim.get("core", {}).get("rejected", {}))
    for name, st in agents.items():
        if not st:  # a killed agent left no statistics: nothing to say (its exit code is in `processes`)
            continue
        core = st.get("core", {})
        rejected[f"agent{name.split('.', 1)[1]}"] = merge_rejections(core.get("rejected", {}),
                                                                filter=core.get("estimator_rejected"),
                                                                peers=core.get("peers_rejected"))
    out["rejected"] = rejected
    comp = dict(out.get("component_s", {}))
    planning = float(samples.sum()) if samples.size else 0.0
    # an agent's own split of its ticks (a statistics file without it: all its planning was inline)
    estimation = sum(float(st["estimation_s"]) if "estimation_s" in st
                     else max(float(st.get("busy_s", 0.0)) - float(np.sum(st.get("planner_s", []))), 0.0)
                     for st in agents.values())
    if sim:
        comp["sim"] = round(float(sim.get("busy_s", 0.0)), 6)
    if agents:
        comp["planning"] = round(planning, 6)
        comp["estimation"] = round(estimation, 6)
    out["component_s"] = comp
    if wall_s is not None:
        out["wall_s"] = round(float(wall_s), 3)
    procs = {}
    for name, st in stats.items():
        row = {k: st.get(k) for k in PROCESS_FIELDS if k in st}
        if exit_codes is not None:
            row["exit_code"] = exit_codes.get(name)
        procs[name] = row
    out["processes"] = procs
    sitl = dict(out.get("sitl", {}))
    if sim:
        sitl.update({k: sim.get(k) for k in ("achieved_speedup", "lockstep", "lockstep_timeouts",
                                              "frame_lateness_ms", "tick_lag_s", "command_lag_s")})
        dl = sim.get("deadline") or {}
        sitl["deadline"] = {k: dl.get(k) for k in ("frames", "frames_missed", "stalls", "stall_wall_s")}
    out["sitl"] = sitl
    return out


# --------------------------------------------------------------------------
# The launcher
# --------------------------------------------------------------------------


def _format_plan_error(children: list[Child], timeout: float) -> str:
    lines = [f"SITL services not up after {timeout:g} s:"]
    for c in children:
        st = c.status()
        code = c.poll()
        if code is not None:
            lines.append(f"  {c.name}: exited with {_exit_text(code)}")
        elif st is None:
            lines.append(f"  {c.name}: not started yet (no status; see {c.log})")
        elif st.get("state") in ("waiting", "starting"):
            missing = st.get("missing") or []
            lines.append(f"  {c.name}: waiting" + (f" for {', '.join(missing)}" if missing else ""))
    return "\n".join(lines)


class _Stop(Exception):
    """SIGINT or SIGTERM reached the launcher."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _terminate(children: list[Child], grace_s: float) -> None:
    """SIGTERM every child's process group, then SIGKILL what is left after ``grace_s``; reap all."""
    live = [c for c in children if c.proc is not None and c.poll() is None]
    for c in live:
        try:
            os.killpg(c.proc.pid, signal.SIGTERM)  # type: ignore[union-attr]
        except (ProcessLookupError, PermissionError):
            pass
    deadline = time.monotonic() + grace_s
    for c in live:
        try:
            c.proc.wait(max(0.0, deadline - time.monotonic()))  # type: ignore[union-attr]
        except subprocess.TimeoutExpired:
            pass
    for c in live:
        if c.poll() is None:
            try:
                os.killpg(c.proc.pid, signal.SIGKILL)  # type: ignore[union-attr]
            except (ProcessLookupError, PermissionError):
                pass
            c.proc.wait()  # type: ignore[union-attr]
            c.returncode = c.proc.returncode  # type: ignore[union-attr]
    for c in children:
        c.poll()


def run_sitl(scenario: str, *, speedup: float = 1.0, duration: float | None = None, out: str | Path | None = None,
             seed: int | None = None, base_port: int = svc.DEFAULT_BASE_PORT,
             forward: tuple[str, int] | None = svc.DEFAULT_FORWARD, startup_timeout: float = 60.0,
             finish_timeout: float = 60.0, grace_s: float = 5.0, log_level: str = "INFO",
             signing_key: str | None = None, figures: bool = True, lockstep: bool = False,
             progress: bool = False, echo: Any = None, restart: bool = False, max_restarts: int = 3,
             restart_delay: float = 0.0, sim_timeout: float | None = None,
             external_agents: Sequence[int] = (), plan_inline: bool = False) -> dict[str, Any]:
    """Run one SITL mission and return its merged summary (also in ``DIR/summary.json``).

    Parameters
    ----------
    scenario : str
        Preset name or scenario file, passed to every service.
    speedup : float
        Simulated seconds per wall second.
    duration, seed : optional
        Overrides of ``mission.duration_s`` and ``mission.seed``.
    out : path, optional
        Output directory (default ``out/<scenario name>-sitl``).
    base_port : int
        Base of the port plan; 0 picks a free block.
    forward : (host, port) or None
        The gcs's telemetry forward (None: off).
    startup_timeout, finish_timeout : float
        Wall seconds for every service to come up and the clock to start,
        and for the services to finish after the simulator did.
    grace_s : float
        Wall seconds between SIGTERM and SIGKILL when stopping.
    lockstep : bool
        The simulator holds each frame until every service has ticked the
        previous one: deterministic like ``cotrack run``, ``speedup`` a maximum.
    signing_key : path, optional
        MAVLink 2 signing key file for every link (default: the scenario's
        ``mission.signing_key_file``; neither: unsigned).
    progress : bool
        Show the simulated time with a rich progress bar on stderr.
    echo : callable, optional
        Called with one-line progress messages (default: nothing).
    restart : bool
        Start a dead agent or gcs again (not the simulator, which owns the
        clock) instead of stopping the mission.
    max_restarts : int
        Restarts allowed per child.
    restart_delay : float
        Wall seconds between a child's death and its restart.
    plan_inline : bool
        The agents compute their plans inside their ticks (``uav_agent
        --plan-inline``) instead of on their planner threads.
    sim_timeout : float, optional
        The agents and the gcs exit (code 3) after this many wall seconds
        without the simulator; the launcher waits for that when the
        simulator dies, then reports.
    external_agents : sequence of int
        UAVs whose agent is not started: another process plays it (a
        hand-written agent, the fuzzer); the mission clock waits for its
        HEARTBEAT on the vehicle port and the radio port like any agent's.

    Raises
    ------
    SitlError
        A port in use or a bad scenario (code 2), a service that did not come
        up or died (code 1).
    KeyboardInterrupt
        After SIGINT or SIGTERM, once every child is stopped (``args[0]`` is
        the signal number).

    Once children ran, both are raised after ``DIR/summary.json`` holds the
    summary so far (:func:`_write_stopped_summary`).
    """
    from cotrack.config import ConfigError, flag_message, load_scenario
    from cotrack.mavlink.transport import port_is_free

    say = echo if echo is not None else (lambda _msg: None)
    over: dict[str, Any] = {}
    if seed is not None:
        over["mission.seed"] = seed
    if duration is not None:
        over["mission.duration_s"] = duration
    try:
        s = load_scenario(scenario, over or None)
    except ConfigError as exc:  # the overrides come from --seed and --duration: name the flag
        raise SitlError(flag_message(exc, {"mission.seed": "--seed", "mission.duration_s": "--duration"}),
                        2) from None
    except FileNotFoundError as exc:
        raise SitlError(str(exc), 2) from None
    n = s.uavs.count
    bad = [u for u in external_agents if not 1 <= int(u) <= n]
    if bad:
        raise SitlError(f"--external-agent must name UAVs of the scenario, 1..{n} (got {bad})", 2)
    if n > svc.MAX_SITL_UAVS:
        raise SitlError(f"the SITL port plan fits {svc.MAX_SITL_UAVS} UAVs (scenario has {n})", 2)
    if base_port == 0:
        try:
            base_port = svc.free_base_port(n)
        except OSError as exc:
            raise SitlError(str(exc), 2) from None
    plan = svc.PortPlan(base_port, tuple(range(1, n + 1)), forward=forward)
    if forward is not None and forward[1] in plan.bound_ports() and _same_host(forward[0], plan.host):
        # the gcs would send its forward into its own radio, a vehicle's or the monitor's port (QA: a vehicle
        # counted 988 unexpected messages and nothing said why)
        raise SitlError(f"--forward {forward[0]}:{forward[1]} is a port of this SITL (base {base_port}: "
                        f"{plan.radio}, {plan.vehicle(1)}-{plan.vehicle(n)} and {plan.monitor} are bound); "
                        f"forward to a ground station's port, e.g. 14550", 2)
    for p in plan.bound_ports():
        if not port_is_free(p, plan.host):
            raise SitlError(f"UDP port {p} on {plan.host} is already in use (port plan base {base_port}; "
                            f"--base-port 0 picks a free block)", 2)
    out_dir = Path(out) if out is not None else default_out_dir(scenario)
    why = output_dir_refusal(out_dir, files=RUN_OUTPUTS)  # a folder where summary.json goes: now, before the claim
    if why:
        raise SitlError(why, 2)
    try:
        lock = claim_output_dir(out_dir, "cotrack sitl")
    except OSError as exc:  # another launcher writes there (its logs and tlogs would be overwritten)
        raise SitlError(os_error_text(exc), 2) from None
    with lock:
        key_source = "--signing-key"
        if not signing_key and s.mission.signing_key_file:
            signing_key, key_source = s.mission.signing_key_file, f"{scenario}: mission.signing_key_file"
        if signing_key:
            from cotrack.mavlink.codec import signing_key_problem

            why = signing_key_problem(signing_key)
            if why:
                raise SitlError(f"{key_source} {signing_key}: {why}", 2)
            signing_key = str(Path(signing_key).resolve())
        scen_arg = str(Path(scenario).resolve()) if Path(scenario).is_file() else scenario
        children = plan_children(scen_arg, n, out_dir, base_port=base_port, speedup=speedup, seed=seed,
                                 duration=duration, forward=forward, log_level=log_level, signing_key=signing_key,
                                 figures=figures, lockstep=lockstep, sim_timeout=sim_timeout,
                                 external_agents=tuple(int(u) for u in external_agents), plan_inline=plan_inline,
                                 startup_timeout=startup_timeout)
        # A folder where one of the launcher's or the children's files goes failed with a traceback
        # (unlinking it) or in a child's start: refused now, naming it (review, session 13).
        own = tuple(p.name for c in children for p in (c.log, c.tlog, c.status_path, c.stats))
        why = folder_in_the_way(out_dir, (*own, "station_journal.csv", "processes.json"))
        if why:
            raise SitlError(why, 2)
        for c in children:
            for p in (c.status_path, c.stats):
                p.unlink(missing_ok=True)
        (out_dir / "station_journal.csv").unlink(missing_ok=True)  # a new mission starts a new record
        # (cotrack.files, not missions.runner: an import here would grow every child's reported peak
        # memory, which Linux carries from the forking launcher into the exec'd child)
        for name in RUN_OUTPUTS:  # an earlier run's summary, record and figures must not pass for this one's
            (out_dir / name).unlink(missing_ok=True)
        policy = _RestartPolicy(restart, max_restarts, restart_delay) if restart else None

        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env["PYTHONPATH"] = os.pathsep.join([str(_PROJECT_ROOT), *filter(None, [env.get("PYTHONPATH")])])

        def on_signal(signum: int, frame: Any) -> None:
            raise _Stop(signum)

        # SIGINT ignored at start stays ignored, as for `cotrack run` (a script's `cotrack sitl ... &` job
        # has SIGINT ignored, so a Ctrl-C meant for the script's foreground command does not stop it);
        # SIGTERM always stops it cleanly, as it stops `cotrack run`
        old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)
               if sig == signal.SIGTERM or signal.getsignal(sig) is not signal.SIG_IGN}
        wall0 = time.monotonic()
        bar = None
        try:
            for line in plan.lines():
                say(line)
            for c in children:
                c.start(env)
            _write_processes(out_dir, base_port, children)
            sim = children[0]
            deadline = time.monotonic() + startup_timeout
            while True:
                _check_children(children, allow_done=False)
                st = sim.status()
                if st is not None and st.get("clock_started"):
                    break
                if time.monotonic() > deadline:
                    raise SitlError(_format_plan_error(children, startup_timeout))
                time.sleep(0.05)
            say(f"mission clock started ({time.monotonic() - wall0:.1f} s after launch); "
                f"{s.mission.duration_s:g} s simulated at {speedup:g}x")
            if progress:
                bar, task = simulated_time_bar(f"SITL {s.name}", s.mission.duration_s,
                                               "{task.completed:.1f}/{task.total:.0f} s simulated")
            # Running: until the simulator has finished the mission.
            while sim.poll() is None:
                if _supervise(children, policy, env, say) and policy is not None:
                    _write_processes(out_dir, base_port, children)
                if bar is not None:
                    st = sim.status() or {}
                    bar.update(task, completed=float(st.get("sim_t", 0.0)))
                time.sleep(0.1)
            st = sim.status() or {}
            if sim.returncode != 0 or st.get("state") != "done":
                raise SitlError(_sim_death(children, sim_timeout, grace_s, say))
            if bar is not None:
                bar.update(task, completed=s.mission.duration_s)
                bar.stop()
                bar = None
            # Finishing: the agents stop on "mission complete", the gcs writes the summary.
            deadline = time.monotonic() + finish_timeout
            while any(c.poll() is None for c in children):
                _check_children(children, allow_done=True)
                if time.monotonic() > deadline:
                    late = [c.name for c in children if c.poll() is None]
                    raise _LateExit(f"services still running {finish_timeout:g} s after the mission ended: "
                                    f"{', '.join(late)}")
                time.sleep(0.05)
            _check_children(children, allow_done=True)
        except _Stop as stop:
            _quiet_signals()
            if bar is not None:
                bar.stop()
            say(f"{stop}: stopping the SITL")
            _terminate(children, grace_s)
            _write_stopped_summary(out_dir, children, s, base_port, speedup, wall0, say, stop.args[0])
            raise KeyboardInterrupt(stop.signum) from None
        except BaseException as exc:
            _quiet_signals()  # a second Ctrl-C must not interrupt the clean-up
            if bar is not None:
                bar.stop()
            _terminate(children, grace_s)
            _write_stopped_summary(out_dir, children, s, base_port, speedup, wall0, say, _stop_text(exc),
                                   ran_its_course=isinstance(exc, _LateExit))
            raise
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

        try:
            gcs_summary = json.loads((out_dir / "summary.json").read_text())
        except (OSError, ValueError) as exc:
            raise SitlError(f"the gcs wrote no summary ({exc}); see {children[1].log}") from None
        summary = _completed_summary(gcs_summary, children, wall0, say)
        try:
            svc.write_json(out_dir / "summary.json", summary)
        except OSError as exc:
            raise SitlError(f"cannot write {out_dir / 'summary.json'}: {exc.strerror or exc}") from None
        return summary


def _read_stats(children: Sequence[Child]) -> dict[str, dict[str, Any]]:
    """Each child's statistics file, {} for one that left none (killed before writing it)."""
    return {c.name: _read_json(c.stats) for c in children}


def _completed_summary(gcs_summary: dict[str, Any], children: list[Child], wall0: float,
                       say: Any) -> dict[str, Any]:
    """The gcs's summary merged with every child's statistics and exit code, and the restarts."""
    summary = merge_summary(gcs_summary, _read_stats(children),
                            exit_codes={c.name: c.returncode for c in children}, wall_s=time.monotonic() - wall0)
    summary["restarts"] = {c.name: c.restarts for c in children if c.restarts}
    gcs_restarts = [r["sim_t"] for r in children[1].restarts]
    if gcs_restarts:
        # A restarted gcs starts its station afresh: the station's figures (success, uncertainty, RMSE,
        # FIM, link series) cover the mission from its last restart only; say so, not "the mission".
        # From the restarted station's own first sample (the launcher's restart time is when it saw the
        # old gcs die: the new one was up, and scoring, seconds later; QA).
        since = summary["sitl"].get("station_first_sample_s")
        if since is None:
            since = max((t for t in gcs_restarts if t is not None), default=None)
        since = None if since is None else round(float(since), 3)  # a sum of frames: 12.399999999999999
        summary["sitl"]["station_from_s"] = since
        at = "" if since is None else f" (last at t={since:g} s)"
        say(f"the gcs was restarted{at}: the station's figures cover the mission from there on")
    return summary


def launcher_summary_head(s: Any, base_port: int, speedup: float) -> dict[str, Any]:
    """What the launcher itself knows of a mission whose gcs wrote no summary (it died, or never came up).

    ``success`` is None (nothing was judged) and ``sitl.complete`` False;
    the station's figures are absent, not made up.
    """
    return {"scenario": s.name, "seed": int(s.mission.seed), "success": None,
            "sitl": {"complete": False, "base_port": int(base_port), "speedup": float(speedup)}}


#: Between a dead child's exit and the tail of its log in the launcher's report.
_LOG_TAIL_SEP = "; last lines of "


def _stop_text(exc: BaseException) -> str:
    """Why the launcher stopped the mission, in one line (the first of a SitlError's report)."""
    if isinstance(exc, KeyboardInterrupt):
        return "SIGINT"
    text = str(exc).strip()
    # the first line, without the pointer to the log tail that follows it in the report
    return text.splitlines()[0].split(_LOG_TAIL_SEP)[0] if text else type(exc).__name__


def _write_stopped_summary(out_dir: Path, children: list[Child], s: Any, base_port: int, speedup: float,
                           wall0: float, say: Any, reason: str, ran_its_course: bool = False) -> None:
    """After Ctrl-C, SIGTERM or a child's death, once every child is reaped: the summary so far.

    The gcs wrote its partial one on SIGTERM (``sitl.complete`` false); it
    is merged with the statistics every child wrote and every exit code,
    exactly as on success, plus ``sitl.stopped`` (why). Never raises: the
    launcher's exit code stays the stop's, a failed write is one warning.
    """
    if not any(c.proc is not None for c in children):
        return  # nothing ran: nothing to summarise
    try:
        gcs_summary = json.loads((out_dir / "summary.json").read_text())
    except (OSError, ValueError):  # the gcs died (or never got that far): what the launcher knows
        gcs_summary = launcher_summary_head(s, base_port, speedup)
    try:
        summary = _completed_summary(gcs_summary, children, wall0, say)
        # The gcs may have finished its summary of a whole mission while a child lay dead (a restart
        # not yet due at the end): the stop makes it incomplete all the same (QA, session 13), unless
        # the mission ran its course and only a service's exit came late (``ran_its_course``).
        if not ran_its_course:
            svc.mark_incomplete(summary)
        summary["sitl"]["stopped"] = reason
        svc.write_json(out_dir / "summary.json", summary)
    except Exception as exc:  # noqa: BLE001 - the stop's own report and exit code come first
        print(f"cotrack sitl: warning: cannot write {out_dir / 'summary.json'}: "
              f"{getattr(exc, 'strerror', None) or exc}", file=sys.stderr)


@dataclass(frozen=True)
class _RestartPolicy:
    enabled: bool
    max_restarts: int
    delay_s: float
    started: float = field(default_factory=time.monotonic)  # the launch, for restarts' wall_s


def _write_processes(out_dir: Path, base_port: int, children: list[Child]) -> None:
    try:
        svc.write_json(out_dir / "processes.json",
                       {"launcher": os.getpid(), "base_port": base_port,
                        "children": {c.name: c.proc.pid for c in children if c.proc is not None},
                        "restarts": {c.name: len(c.restarts) for c in children if c.restarts}})
    except OSError as exc:  # a full disk: the children keep running, the table is only for tools
        print(f"cotrack sitl: warning: cannot write {out_dir / 'processes.json'}: {exc.strerror or exc}",
              file=sys.stderr)


def _supervise(children: list[Child], policy: _RestartPolicy | None, env: dict[str, str], say: Any) -> bool:
    """While the mission runs: restart dead agents and the gcs (``--restart``), else raise for a death.

    Returns True when a child was (re)started (the process table changed).
    """
    if policy is None:
        _check_children(children[1:], allow_done=False)  # the simulator's end is the caller's (_sim_death)
        return False
    changed = False
    now = time.monotonic()
    sim_status = children[0].status() or {}
    sim_t = sim_status.get("sim_t")
    if sim_status.get("state") == "done":
        # the mission is over: a service started now would wait for a simulator that is leaving (and exit 3
        # at its start time-out, reported as a death; review); its exit is the end's to report
        return False
    for c in children:
        if c.name == "sim_bridge":
            continue
        if c.restart_at is not None:
            if now >= c.restart_at:
                c.restart_at = None
                c.start(env, append=True)
                changed = True
                say(f"{c.name} restarted (pid {c.proc.pid}, restart {len(c.restarts)} of {policy.max_restarts})")
            continue
        code = c.poll()
        if code is None:
            continue
        if code == 0 and (c.status() or {}).get("state") == "done":
            continue
        if len(c.restarts) >= policy.max_restarts:
            raise SitlError(_death_report(c, f"after {len(c.restarts)} restarts (--max-restarts)"))
        c.restarts.append({"exit_code": code, "sim_t": sim_t, "wall_s": round(now - policy.started, 3)})
        c.restart_at = now + policy.delay_s
        say(f"{c.name} exited with {_exit_text(code)} at t={sim_t} s (simulated); restarting it in "
            f"{policy.delay_s:g} s ({len(c.restarts)} of {policy.max_restarts})")
    return changed


def _sim_death(children: list[Child], sim_timeout: float | None, grace_s: float, say: Any) -> str:
    """The report of a simulator that died; with ``sim_timeout`` the others are first given time to leave."""
    sim = children[0]
    msg = _death_report(sim, "before the mission was complete")
    if sim_timeout is None:
        return msg
    say(f"sim_bridge exited with {_exit_text(sim.returncode)}: waiting up to {sim_timeout + grace_s:g} s for the "
        f"services to stop (--sim-timeout {sim_timeout:g})")
    deadline = time.monotonic() + sim_timeout + grace_s + svc.PEER_TIMEOUT_S
    rest = children[1:]
    while any(c.poll() is None for c in rest) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = [f"{c.name} (code {c.poll()})" for c in rest]
    return msg + "\nafter the simulator's loss: " + ", ".join(left)


def _quiet_signals() -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def _exit_text(code: int | None) -> str:
    """``code 2``, or ``signal SIGKILL`` for a process a signal ended (Popen's negative code)."""
    if code is not None and code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"code {code}"


def _death_report(c: Child, when: str) -> str:
    # the child's own reason on the first line: a full disk was named only inside the log tail (QA, session 14);
    # not for a signal, which came from outside (an earlier, unrelated ERROR line would be taken for its cause)
    why = c.exit_reason() if (c.returncode or 0) > 0 else None
    msg = (f"{c.name} exited with {_exit_text(c.returncode)}{' ' + when if when else ''}"
           f"{f' ({why})' if why else ''}{_LOG_TAIL_SEP}{c.log}:\n{c.log_tail()}")
    try:
        free = shutil.disk_usage(c.out).free
    except OSError:
        free = None
    if free is not None and free < _LOW_DISK_BYTES:
        msg += f"\n(the file system of {c.out} is full: {free} bytes free)"
    return msg


def _check_children(children: list[Child], *, allow_done: bool) -> None:
    """Raise SitlError for a child that died (non-zero), or ended early (zero before the mission ended)."""
    for c in children:
        code = c.poll()
        if code is None:
            continue
        if code != 0:
            raise SitlError(_death_report(c, ""))
        if not allow_done and c.name != "sim_bridge":
            st = c.status() or {}
            if st.get("state") != "done":
                raise SitlError(_death_report(c, "before the mission was complete"))


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="preset name (`cotrack scenarios`) or path of a scenario .toml file")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--duration", type=float, help="mission length in simulated seconds (default: the scenario's)")
    p.add_argument("--seed", type=int, help="mission seed (default: the scenario's)")
    p.add_argument("--out", metavar="DIR", type=path_arg, help="output directory (default out/<scenario>-sitl)")
    p.add_argument("--base-port", type=int, default=svc.DEFAULT_BASE_PORT, metavar="B",
                   help=f"base UDP port (default {svc.DEFAULT_BASE_PORT}): gcs radio B, vehicle N at B+N, "
                        f"monitor B+{svc.MONITOR_OFFSET}; 0 picks a free block")
    p.add_argument("--forward", default="%s:%d" % svc.DEFAULT_FORWARD, metavar="HOST:PORT",
                   help="where the gcs forwards vehicle telemetry (default %(default)s; MAVProxy: "
                        "mavproxy.py --master udpin:127.0.0.1:14550)")
    p.add_argument("--no-forward", action="store_true", help="no telemetry forward")
    p.add_argument("--signing-key", type=path_arg, metavar="FILE", help="sign every link with this MAVLink 2 key file "
                   "(default: the scenario's mission.signing_key_file; none: unsigned)")
    p.add_argument("--lockstep", action="store_true",
                   help="hold each simulator frame until every service has ticked the previous one: the same "
                        "mission whatever the machine's speed (--speedup becomes a maximum); it equals "
                        "`cotrack run` up to the float32 of the wire and the radio's draw order, which the "
                        "chaotic closed loop can amplify")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                   help="wall seconds for every service to come up (default 60)")
    p.add_argument("--restart", action="store_true",
                   help="start a dead uav_agent or gcs again (appending to its log, tlog and journal) instead of "
                        "stopping the mission; the simulator owns the clock and is never restarted")
    p.add_argument("--max-restarts", type=int, default=None, metavar="N",
                   help="with --restart: restarts allowed per process (default 3)")
    p.add_argument("--restart-delay", type=float, default=None, metavar="S",
                   help="with --restart: wall seconds between a death and the restart (default 0)")
    p.add_argument("--external-agent", type=int, action="append", default=[], metavar="N",
                   help="do not start UAV N's agent: another process plays it (repeatable)")
    p.add_argument("--plan-inline", action="store_true",
                   help="the agents compute each plan inside their tick (default: on a planner thread, so the "
                        "frames until the plan's period keep their commands on time)")
    p.add_argument("--sim-timeout", type=float, metavar="S",
                   help="agents and gcs exit cleanly (code 3) S wall seconds after the simulator fell silent "
                        "(default: they report it and wait)")
    p.add_argument("--log-level", default="INFO", type=str.upper, choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="the services' log level (default INFO)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress, print nothing on success")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def cmd_sitl(args: argparse.Namespace) -> int:
    """Run ``cotrack sitl`` from parsed arguments; returns the exit code."""
    prog = "cotrack sitl"
    try:
        forward = None if args.no_forward else svc.parse_hostport(args.forward)
    except ValueError as exc:
        print(f"{prog}: error: --forward: {exc}", file=sys.stderr)
        return svc.EXIT_USAGE
    # Checked here, before any service starts (a child would refuse them only after the launch).
    for flag, value in (("--speedup", args.speedup), ("--startup-timeout", args.startup_timeout),
                        ("--sim-timeout", args.sim_timeout)):
        if value is not None and not (math.isfinite(value) and value > 0):
            print(f"{prog}: error: {flag} must be positive and finite (got {value})", file=sys.stderr)
            return svc.EXIT_USAGE
    if not args.restart and (args.max_restarts is not None or args.restart_delay is not None):
        # without --restart they change nothing: a forgotten --restart would go unnoticed (QA)
        given = " and ".join(f for f, v in (("--max-restarts", args.max_restarts),
                                             ("--restart-delay", args.restart_delay)) if v is not None)
        print(f"{prog}: error: {given} go{'es' if ' and ' not in given else ''} with --restart", file=sys.stderr)
        return svc.EXIT_USAGE
    args.max_restarts = 3 if args.max_restarts is None else args.max_restarts
    args.restart_delay = 0.0 if args.restart_delay is None else args.restart_delay
    if args.max_restarts < 0:
        print(f"{prog}: error: --max-restarts must not be negative (got {args.max_restarts})", file=sys.stderr)
        return svc.EXIT_USAGE
    if not (math.isfinite(args.restart_delay) and args.restart_delay >= 0):  # nan: a restart never came
        print(f"{prog}: error: --restart-delay must be finite and not negative (got {args.restart_delay})",
              file=sys.stderr)
        return svc.EXIT_USAGE
    if not 0 <= args.base_port <= 65535 - svc.MONITOR_OFFSET:
        print(f"{prog}: error: --base-port must be in 0..{65535 - svc.MONITOR_OFFSET} (got {args.base_port})",
              file=sys.stderr)
        return svc.EXIT_USAGE
    quiet = args.quiet or args.json
    echo = None if quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    try:
        summary = run_sitl(args.scenario, speedup=args.speedup, duration=args.duration, out=args.out, seed=args.seed,
                           base_port=args.base_port, forward=forward, startup_timeout=args.startup_timeout,
                           log_level=args.log_level, signing_key=args.signing_key, figures=not args.no_figures,
                           lockstep=args.lockstep,
                           progress=not quiet and sys.stderr.isatty(), echo=echo, restart=args.restart,
                           max_restarts=args.max_restarts, restart_delay=args.restart_delay,
                           sim_timeout=args.sim_timeout, external_agents=args.external_agent,
                           plan_inline=args.plan_inline)
    except SitlError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt as exc:
        out = args.out or default_out_dir(args.scenario)
        print(f"{prog}: stopped by {signal.Signals(signal_number(exc)).name}; the summary so far "
              f"(sitl.complete false) and the logs are in {out}/", file=sys.stderr)
        return exit_code(exc)
    if args.json:
        print(json.dumps(summary, indent=2))
    elif not args.quiet:
        _print_summary(summary, args.out or default_out_dir(args.scenario), figures=not args.no_figures)
    return 0


def default_out_dir(scenario: str) -> Path:
    """Where ``cotrack sitl`` writes without ``--out``: ``out/<scenario name>-sitl``."""
    from cotrack.config import load_scenario

    return Path("out") / f"{load_scenario(scenario).name}-sitl"


def _print_summary(summary: dict[str, Any], out: str | Path | None, figures: bool = True) -> None:
    ok = "SUCCESS" if summary["success"] else f"FAILURE at {summary['failure_time_s']} s"
    print(f"{summary['scenario']} seed {summary['seed']} (SITL): {ok}")
    if summary.get("rmse_m") is not None:
        print(f"  max uncertainty {summary['max_uncertainty_m']:.1f} m, RMSE {summary['rmse_m']:.1f} m, "
              f"NEES {summary['nees_mean']:.2f}")
        if summary.get("bearings_fused") == 0:
            print(PRIORS_ONLY)
    sitl = summary.get("sitl", {})
    achieved = sitl.get("achieved_speedup")
    # the mission clock's own wall time beside the whole run's: start-up and shutdown are in the latter
    # (QA: "30 s simulated in 11.9 s wall (achieved 4.996x)" read as 2.5x)
    timed = isinstance(achieved, (int, float)) and achieved > 0
    clock = f"at {achieved}x ({summary['sim_s'] / achieved:.1f} s on the mission clock, " if timed else "("
    print(f"  {summary['sim_s']:g} s simulated {clock}{summary['wall_s']:.1f} s wall with "
          f"start-up and shutdown), failsafe entries {summary.get('failsafe_entries')}")
    late = sitl.get("deadline") or {}
    if late.get("frames_missed") or late.get("stalls"):  # the mission did not run on its schedule
        print(f"  frames started late: {late.get('frames_missed')} of {late.get('frames')}"
              + (f"; the simulator stalled {plural(late['stalls'], 'time')} ({late.get('stall_wall_s')} s wall) "
                 "and resumed its schedule" if late.get("stalls") else ""))
    for name, p in summary.get("processes", {}).items():
        print(f"  {name:12s} pid {p.get('pid')}: {p.get('packets_in')} in / {p.get('packets_out')} out, "
              f"{p.get('dropped_total')} dropped, CPU {p.get('cpu_s')} s"
              + (f" ({p['cpu_ms_per_sim_s']:.1f} ms per simulated s in the mission)"
                 if p.get("cpu_ms_per_sim_s") is not None else "")
              + f", peak {p.get('peak_rss_mb')} MB")
    if out:
        print(f"  summary, tlogs, logs{' and figures' if figures else ''} in {out}/")


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``sitl`` subcommand to the ``cotrack`` CLI (``subparsers`` from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "sitl", help="run the multi-process SITL (one process per service, MAVLink 2 over UDP)",
        description="Run the SITL: sim_bridge, gcs and one uav_agent per UAV as separate processes talking "
                    "MAVLink 2 over loopback UDP. Writes logs, tlogs, per-process statistics, summary.json "
                    "and figures into DIR. MAVProxy can join: mavproxy.py --master udpout:127.0.0.1:<B+N>.")
    _add_arguments(p)
    p.set_defaults(func=cmd_sitl)
    return p


def build_parser() -> argparse.ArgumentParser:
    """The standalone parser of ``python -m missions.sitl`` (the options of ``cotrack sitl``)."""
    p = argparse.ArgumentParser(
        prog="python -m missions.sitl",
        description="Run the cotrack multi-process SITL (the same as `cotrack sitl`): sim_bridge, gcs and one "
                    "uav_agent per UAV as separate processes talking MAVLink 2 over loopback UDP.")
    _add_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return cmd_sitl(build_parser().parse_args(argv))


# --------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (exists and is not a zombie), from ``/proc/PID/stat`` (Linux)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def _read_json(path: Path) -> dict[str, Any]:
    """A service's statistics file, or {} when it left none (it was killed before writing it)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _control_deadlines(run_dir: Path, s: Any, lockstep: bool = False) -> tuple[int, dict[str, Any]]:
    """Missed control periods and the attitude-command latency of a finished SITL run, from its statistics.

    A period is missed when an agent's plan took longer than the period's
    wall budget (``control.plans_over_budget``; not in lockstep), when a
    command reached its vehicle a whole period late (the simulator's
    ``deadline.commands``), or when an agent planned fewer times than the
    periods it lived through (all of them when it left no statistics).
    The latency is simulated time from the frame a command was computed for
    to the frame it reached the vehicle (:class:`cotrack.service.Deadline`):
    ``median`` of the agents' medians, ``p95`` the largest agent's p95
    (an upper bound of the pooled p95), in ms, and ``per_uav``.
    """
    sim = _read_json(run_dir / "sim_bridge.stats.json")
    missed = sum(int(v.get("missed_periods") or 0) for v in (sim.get("deadline") or {}).get("commands", {}).values())
    period = float(s.planner.period_s)
    n_uav = s.uavs.count
    lags = sim.get("command_lag_s") or {}
    for n in range(1, n_uav + 1):
        st = _read_json(run_dir / f"uav_agent.{n}.stats.json")
        control = st.get("control") or {}
        if not lockstep:  # in lockstep the wall budget (period / speedup) means nothing
            missed += int(control.get("plans_over_budget") or 0)
        # UAV n plans at offset + k period (staggered, uav_agent.core), k = 0, 1, ...; an agent that left
        # no statistics (killed) missed every period of the mission
        offset = (n - 1) * period / n_uav if s.planner.stagger else 0.0
        t_end = st.get("sim_t", sim.get("sim_t", s.mission.duration_s))
        expected = int(math.floor((float(t_end) - offset) / period + 1e-9)) + 1 if float(t_end) >= offset else 0
        missed += max(0, expected - int(control.get("plans") or 0))
    per = {u: {"median_ms": None if v.get("median") is None else round(1e3 * v["median"], 3),
               "p95_ms": None if v.get("p95") is None else round(1e3 * v["p95"], 3)} for u, v in lags.items()}
    med = [v["median_ms"] for v in per.values() if v["median_ms"] is not None]
    p95 = [v["p95_ms"] for v in per.values() if v["p95_ms"] is not None]
    return missed, {"median": float(np.median(med)) if med else None, "p95": max(p95) if p95 else None,
                    "per_uav": per}


#: The speedups ``cotrack bench sitl`` tries by default: steps of one around the 10x target.
BENCH_SPEEDUPS: tuple[float, ...] = (2.0, 4.0, 6.0, 7.0, 8.0, 9.0, 10.0, 12.0, 15.0)


def benchmark(scenario: str | None = None, *, speedups: Sequence[float] = BENCH_SPEEDUPS,
              duration: float = 30.0, out: str | Path | None = None, lockstep_speedup: float | None = 1000.0,
              plan_inline: bool = False) -> dict[str, Any]:
    """How fast the SITL runs on this machine: one real-time mission per speedup, plus one in lockstep.

    A real-time run *keeps up* when the simulator met its wall schedule
    (95th-percentile frame lateness under one frame period of wall time),
    every service's tick trailed the simulator by at most one frame (95th
    percentile of the tick lag, simulated time), no datagram was lost, no
    control period was missed and the attitude commands reached their
    vehicles within one camera frame (p95, :func:`_control_deadlines`).
    ``on_time`` is the share of the services' ticks done within the frame
    (lag 0, as in-process). A lockstep run at ``lockstep_speedup`` measures
    the throughput of the whole pipeline (the SITL's "as fast as possible").

    Returns
    -------
    dict
        ``cores``, ``scenario``, ``duration_s``, ``runs`` (per speedup:
        achieved speedup, frame lateness, tick lag, on-time share, drops,
        per-process CPU seconds and peak RSS, cores kept busy),
        ``max_speedup_keeping_up`` (the highest speedup at and below which
        every tried speedup kept up), ``passed_above_first_failure`` (the
        speedups that kept up above a failed one: the noise near the limit),
        ``lockstep`` (achieved speedup, CPU, memory) when asked.
    """
    import tempfile

    from cotrack.config import load_scenario

    name = scenario or "urban-2x3"
    s = load_scenario(name)
    frame = 1.0 / s.camera.rate_hz

    def one(d: Path, sp: float, lockstep: bool) -> dict[str, Any]:
        summary = run_sitl(name, speedup=sp, duration=duration, out=d, base_port=0, forward=None, figures=False,
                           plan_inline=plan_inline,
                           log_level="WARNING", lockstep=lockstep)
        sitl = summary["sitl"]
        lags = sitl.get("tick_lag_s") or {}
        lag_p95 = max((v["p95"] for v in lags.values() if v["p95"] is not None), default=None)
        on_time = min((v["zero"] for v in lags.values() if v["zero"] is not None), default=None)
        late = sitl["frame_lateness_ms"]["p95"] or 0.0
        drops = sum(p.get("dropped_total") or 0 for p in summary["processes"].values())
        missed, latency = _control_deadlines(d, s, lockstep)
        keeps = (late / 1e3 < frame / sp and lag_p95 is not None and lag_p95 <= frame + 1e-9 and drops == 0
                 and missed == 0 and latency["p95"] is not None and latency["p95"] <= frame * 1e3 + 1e-6)
        # cores the mission kept busy: CPU per simulated second (start-up excluded) times the speedup
        # (None unless every process reported it: a missing one would understate the load)
        per_sim = [v.get("cpu_ms_per_sim_s") for v in summary["processes"].values()]
        achieved = sitl["achieved_speedup"]
        busy = (round(sum(per_sim) / 1e3 * achieved, 2)
                if len(per_sim) == s.uavs.count + 2 and None not in per_sim and achieved is not None else None)
        return {"speedup": sp, "lockstep": lockstep, "achieved_speedup": achieved,
                "frame_lateness_p95_ms": late, "tick_lag_p95_s": lag_p95, "on_time": on_time, "dropped": drops,
                "missed_periods": missed, "command_latency_ms": latency, "cpu_cores_busy": busy,
                "keeps_up": bool(keeps), "rmse_m": summary["rmse_m"],
                "processes": {k: {"cpu_s": v.get("cpu_s"), "cpu_ms_per_sim_s": v.get("cpu_ms_per_sim_s"),
                                  "peak_rss_mb": v.get("peak_rss_mb")}
                              for k, v in summary["processes"].items()}}

    runs = []
    result: dict[str, Any] = {"cores": os.cpu_count(), "scenario": name, "duration_s": duration}
    with tempfile.TemporaryDirectory(prefix="cotrack-sitl-bench-") as tmp:
        root = Path(out) if out is not None else Path(tmp)
        for sp in sorted(speedups):
            runs.append(one(root / f"x{sp:g}", sp, False))
        if lockstep_speedup:
            result["lockstep"] = one(root / "lockstep", lockstep_speedup, True)
    best, above = sustained_speedup(runs)
    result.update({"runs": runs, "max_speedup_keeping_up": best, "passed_above_first_failure": above})
    return result


def sustained_speedup(runs: Sequence[dict[str, Any]]) -> tuple[float | None, list[float]]:
    """The highest speedup at and below which every run kept up, and the passes above the first failure.

    Near the limit a run may pass above one that failed (the p95 command lag
    flips between one frame and two from run to run); a single lucky pass is
    not a speed the SITL keeps.  ``runs``: dicts with ``speedup`` and
    ``keeps_up``, in any order.
    """
    ordered = sorted(runs, key=lambda r: r["speedup"])
    first_fail = next((i for i, r in enumerate(ordered) if not r["keeps_up"]), len(ordered))
    best = ordered[first_fail - 1]["speedup"] if first_fail > 0 else None
    return best, [r["speedup"] for r in ordered[first_fail:] if r["keeps_up"]]


if __name__ == "__main__":
    sys.exit(main())
