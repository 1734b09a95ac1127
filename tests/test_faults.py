"""Faults, with real processes on loopback (missions/sitl.py, cotrack/service.py, the runners, transport).

* An agent killed mid-mission (after the plan time-out): its vehicle enters
  the failsafe orbit within the command time-out, the other agent finds its
  plans missing (peer inactive), takes over its cluster, and with
  ``--restart`` the launcher reports the death and starts it again; it
  rejoins with a filter re-initialised from what it hears, and the other
  UAV is never disturbed.
* The gcs killed and restarted: its tlog and journal up to the kill are
  whole and readable (pymavlink reads the tlog to its end); the restarted
  station appends to both and its estimates re-converge.
* The simulator killed: agents and gcs report it (log line,
  MAV_STATE_CRITICAL) and wait, then leave cleanly at ``--sim-timeout``.
* Unwritable and full outputs: one clear error, a clean stop, and whatever
  was written stays readable.

The scenario (a TOML file written by the tests): two UAVs, each over one of
two static targets 420 m apart (two clusters), lossless radio.
"""

from __future__ import annotations

import csv
import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import load_scenario
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from cotrack.mavlink.transport import LineWriter, TlogWriter
from cotrack import service as svc
from missions.sitl import pid_alive

ROOT = Path(__file__).resolve().parent.parent
SPEEDUP = 4.0

SCENARIO_TOML = """\
base = "urban-2x3"
name = "faults-2x2"
description = "two UAVs, each over one of two static targets far apart (two clusters)"

[uavs]
count = 2
start = [[100.0, 100.0, 0.0], [400.0, 400.0, 180.0]]

[targets]
count = 2
motion = "static"
start = [[100.0, 100.0], [400.0, 400.0]]

[mission]
duration_s = 60.0
seed = 3
"""


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("scen") / "faults.toml"
    p.write_text(SCENARIO_TOML)
    return p


def _launch(scen: Path | str, out: Path, *extra: str, offset: int = 0) -> subprocess.Popen[str]:
    base = svc.free_base_port(2, start=os.getpid() * 7919 + offset)
    cmd = [sys.executable, "-m", "missions.sitl", str(scen), "--out", str(out), "--base-port", str(base),
           "--speedup", str(SPEEDUP), "--no-forward", "--no-figures", "--log-level", "INFO", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _status(out: Path, name: str) -> dict:
    try:
        return json.loads((out / f"{name}.status.json").read_text())
    except (OSError, ValueError):
        return {}


def _wait_sim_t(out: Path, launcher: subprocess.Popen, t: float, timeout: float = 60.0) -> float:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        st = _status(out, "sim_bridge")
        if st.get("clock_started") and st.get("sim_t", 0.0) >= t:
            return float(st["sim_t"])
        assert launcher.poll() is None, launcher.communicate()
        time.sleep(0.02)
    raise AssertionError(f"simulated time {t} s not reached")


def _pid(out: Path, name: str) -> int:
    return int(json.loads((out / "processes.json").read_text())["children"][name])


def _tlog_records(path: Path) -> int:
    """Whole records in a tlog (TlogWriter's framing); asserts there is no torn tail."""
    raw = path.read_bytes()
    pos = n = 0
    while pos < len(raw):
        end = TlogWriter.record_end(raw, pos)
        assert end is not None, f"{path}: torn record at byte {pos} of {len(raw)}"
        pos, n = end, n + 1
    return n


def _pymavlink_count(path: Path) -> int:
    """Messages pymavlink reads from a tlog to its end (the cotrack ones as UNKNOWN_*): must equal the records."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    n = 0
    while conn.recv_match() is not None:
        n += 1
    conn.close()
    return n


def _tlog_messages(path: Path, key: bytes | None = None) -> list:
    """Every message of a tlog decoded with the cotrack dialect."""
    raw = path.read_bytes()
    dec = codec.Decoder(key)
    out, pos = [], 0
    while pos < len(raw):
        end = TlogWriter.record_end(raw, pos)
        out.extend(dec.feed(raw[pos + 8:end]))
        pos = end
    return out


def _trace(out: Path) -> list[dict[str, str]]:
    with (out / "sim_trace.csv").open() as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------
# An agent dies
# --------------------------------------------------------------------------


class _Run:
    """One SITL of the fault tests and what the driver recorded of it."""

    def __init__(self, scen: Path, out: Path, extra: list[str], offset: int) -> None:
        self.out = out
        self.launcher = _launch(scen, out, *extra, offset=offset)
        self.rec: dict = {"out": out}
        self.started = False

    def sim_t(self) -> float | None:
        st = _status(self.out, "sim_bridge")
        return float(st["sim_t"]) if st.get("clock_started") else None

    def finish(self) -> None:
        _stdout, stderr = self.launcher.communicate(timeout=120)
        self.rec.update(code=self.launcher.returncode, stderr=stderr)


#: Simulated seconds each killing mission runs on after the restarted process is back (then it is stopped).
AFTER_RESTART_S = 30.0


def _journal_rows(path: Path) -> list[dict[str, str]]:
    try:
        text = path.read_text()
    except OSError:
        return []
    return list(csv.DictReader(text[:text.rfind("\n") + 1].splitlines()))


def _drive(tmp_path_factory, scenario_file, which: tuple[str, ...]) -> dict[str, dict]:
    """Run the killing missions named in ``which`` at once (each its own port block and directory).

    * ``agent``: agent 2 SIGKILLed after the plan time-out, restarted 2 s later (so its vehicle flies
      the failsafe orbit for several seconds even when the new process starts fast; with 1 s a fresh
      CI clone once saw only 4.5 s of orbit); stopped (SIGTERM) :data:`AFTER_RESTART_S` after agent 1
      hears it again;
    * ``gcs``: the gcs SIGKILLed at 10 s, its files copied as the kill left them, restarted 1 s later;
      stopped :data:`AFTER_RESTART_S` after the restarted station's first journal line;
    * ``sim``: the simulator SIGKILLed at 6 s; the others, with ``--sim-timeout 5``, are watched.

    The missions are long (a loaded machine may take many seconds to start a process, which the
    simulation does not wait for) and end when what the tests look at has happened.
    """
    s = load_scenario(scenario_file)
    timeout = s.planner.plan_timeout_periods * s.planner.period_s
    options = {"agent": (["--duration", "400", "--restart", "--restart-delay", "2"], 11),
               "gcs": (["--duration", "400", "--restart", "--restart-delay", "1"], 23),
               "sim": (["--duration", "60", "--sim-timeout", "5"], 37)}
    runs = {k: _Run(scenario_file, tmp_path_factory.mktemp(f"{k}-kill"), *options[k]) for k in which}
    a, g, m = ({} if k not in runs else runs[k].rec for k in ("agent", "gcs", "sim"))
    a.update(scenario=s, timeout=timeout, allocations=[], t_kill=None, t_rejoin=None)
    g.update(scenario=s, snap=tmp_path_factory.mktemp("gcs-kill-snapshot"), t_kill=None, t_restart=None)
    m.update(t_kill=None, states={}, alive_critical=set())

    def stop(r: _Run, rec: dict) -> None:
        if r.launcher.poll() is None and "stopped_at" not in rec:
            rec["stopped_at"] = r.sim_t()
            rec["alive_at_stop"] = {n: pid_alive(p) for n, p in
                                    json.loads((r.out / "processes.json").read_text())["children"].items()}
            r.launcher.send_signal(signal.SIGTERM)

    t_end = time.monotonic() + 300.0
    try:
        while any(r.launcher.poll() is None for r in runs.values()) and time.monotonic() < t_end:
            r = runs.get("agent")
            t = r.sim_t() if r is not None else None
            if t is not None and r.launcher.poll() is None:
                st = _status(r.out, "uav_agent.1")
                if st.get("allocation"):  # (sim t, active peers, team, focus) as agent 1 plans with them
                    a["allocations"].append((t, st["peers_active"], st["allocation"]["team"],
                                             st["allocation"]["focus"]))
                if a["t_kill"] is None and t >= timeout + 2.0:  # every agent heard for longer than the time-out
                    os.kill(_pid(r.out, "uav_agent.2"), signal.SIGKILL)
                    a["t_kill"] = t
                elif a["t_kill"] is not None and st.get("peers_active") == [] and t > a["t_kill"]:
                    a["seen_alone"] = True  # agent 1 has planned without the dead peer
                elif a.get("seen_alone") and a["t_rejoin"] is None and st.get("peers_active") == [2]:
                    a["t_rejoin"] = t  # (a status written before agent 1's first plan alone is not a rejoin)
                elif a["t_rejoin"] is not None and t >= a["t_rejoin"] + AFTER_RESTART_S:
                    stop(r, a)
            r = runs.get("gcs")
            t = r.sim_t() if r is not None else None
            if t is not None and g["t_kill"] is None and t >= 10.0:
                pid = _pid(r.out, "gcs")
                os.kill(pid, signal.SIGKILL)
                g["t_kill"] = t
                while pid_alive(pid):
                    time.sleep(0.01)
                for name in ("gcs.tlog", "station_journal.csv"):  # before the restart touches them
                    shutil.copy(r.out / name, g["snap"] / name)
            elif t is not None and g["t_kill"] is not None:
                if g["t_restart"] is None:
                    rows = _journal_rows(r.out / "station_journal.csv")
                    if len({x["session"] for x in rows}) == 2:
                        g["t_restart"] = float(rows[-1]["t"])
                elif t >= g["t_restart"] + AFTER_RESTART_S:
                    stop(r, g)
            r = runs.get("sim")
            t = r.sim_t() if r is not None else None
            if t is not None and m["t_kill"] is None and t >= 6.0:
                m["pids"] = json.loads((r.out / "processes.json").read_text())["children"]
                os.kill(m["pids"]["sim_bridge"], signal.SIGKILL)
                m["t_kill"] = t
                m["wall_kill"] = time.monotonic()
            if r is not None and m["t_kill"] is not None and time.monotonic() - m["wall_kill"] < 4.5:
                # After the 3 s peer timeout and before the 5 s sim timeout: CRITICAL, and still running.
                for name in ("gcs", "uav_agent.1", "uav_agent.2"):
                    st = _status(r.out, name)
                    m["states"].setdefault(name, set()).add(st.get("mav_state"))
                    if st.get("mav_state") == svc.MAV_STATE_CRITICAL and pid_alive(m["pids"][name]):
                        m["alive_critical"].add(name)
            time.sleep(0.03)
        for r in runs.values():
            r.finish()
    finally:
        for r in runs.values():
            if r.launcher.poll() is None:
                r.launcher.kill()
    return {k: r.rec for k, r in runs.items()}


@pytest.fixture(scope="module")
def faults(tmp_path_factory, scenario_file):
    """The three killing missions, at once."""
    return _drive(tmp_path_factory, scenario_file, ("agent", "gcs", "sim"))


@pytest.fixture(scope="module")
def sim_killed(faults):
    return faults["sim"]


@pytest.fixture(scope="module")
def agent_killed(faults):
    return faults["agent"]


@pytest.fixture(scope="module")
def gcs_killed(faults):
    return faults["gcs"]


def test_killed_agent_is_reported_and_restarted_and_every_process_stays_up(agent_killed):
    r = agent_killed
    assert r["t_rejoin"] is not None, r["stderr"]
    assert r["code"] == 128 + signal.SIGTERM  # stopped by the test once the rejoin was seen
    assert "uav_agent.2 exited with signal SIGKILL" in r["stderr"] and "restarting it" in r["stderr"]
    assert "uav_agent.2 restarted" in r["stderr"]
    assert all(r["alive_at_stop"].values()), r["alive_at_stop"]
    assert json.loads((r["out"] / "processes.json").read_text())["restarts"] == {"uav_agent.2": 1}
    log = (r["out"] / "uav_agent.2.log").read_text()
    assert log.count("agent of UAV 2 (system 102)") == 2  # appended, the first run's log kept
    for name in ("sim_bridge", "gcs", "uav_agent.1", "uav_agent.2"):  # each stopped cleanly on SIGTERM
        assert json.loads((r["out"] / f"{name}.stats.json").read_text())["exit_reason"] == "SIGTERM", name


def test_its_vehicle_enters_the_failsafe_orbit_within_the_command_timeout(agent_killed):
    r = agent_killed
    rows = _trace(r["out"])
    cmd_timeout = r["scenario"].mission.command_timeout_s
    entry = next(float(x["t"]) for x in rows if float(x["t"]) > r["t_kill"] and x["uav2_failsafe"] == "1")
    # The kill is read from a status file refreshed 4 times a second (1 s simulated at 4x): allow that.
    assert r["t_kill"] + cmd_timeout - 0.6 <= entry <= r["t_kill"] + cmd_timeout + 1.2
    # In the orbit the roll command is the orbit guidance's, within the limit, and the orbit is flown.
    orbit = [x for x in rows if x["uav2_failsafe"] == "1"]
    assert len(orbit) > 50
    lim = r["scenario"].uavs.roll_limit_rad + 1e-9
    assert all(abs(float(x["uav2_roll_cmd"])) <= lim for x in orbit)
    # It leaves the orbit once the restarted agent commands it again.
    exit_t = next(float(x["t"]) for x in rows if float(x["t"]) > entry and x["uav2_failsafe"] == "0")
    assert exit_t <= r["t_rejoin"] + 1.0
    log = (r["out"] / "sim_bridge.log").read_text()  # both said in the simulator's log, with their times
    assert f"vehicle 2: no command for {cmd_timeout:.1f} s: failsafe orbit at t={entry:.1f} s" in log
    assert f"vehicle 2: commanded again, failsafe orbit left at t={exit_t:.1f} s" in log


def test_the_other_agent_notices_and_covers_the_dead_agents_cluster(agent_killed):
    r = agent_killed
    log = (r["out"] / "uav_agent.1.log").read_text()
    assert "peer 2 inactive" in log and "peer 2 active" in log
    al = r["allocations"]
    before = [a for a in al if a[0] < r["t_kill"] and 2 in a[1]]
    alone = [a for a in al if 2 not in a[1] and a[0] > r["t_kill"]]
    after = [a for a in al if 2 in a[1] and a[0] > r["t_kill"] + r["timeout"]]
    assert before and alone and after
    # Before: each UAV on its own target's cluster; alone: UAV 1 plans for itself only and turns to the
    # dead UAV's target (its cluster's uncertainty grows unobserved); after the rejoin: the two UAVs on
    # the two clusters again (which on which depends on where UAV 1 is by then).
    assert before[-1][3] == {"1": 1, "2": 2}
    assert all(a[2] == [1] for a in alone)
    assert any(a[3] == {"1": 2} for a in alone)
    assert after[-1][2] == [1, 2] and set(after[-1][3].values()) == {1, 2}


def test_the_other_uav_is_never_disturbed(agent_killed):
    r = agent_killed
    rows = _trace(r["out"])
    assert all(x["uav1_failsafe"] == "0" for x in rows)
    sim = json.loads((r["out"] / "sim_bridge.stats.json").read_text())
    d1 = sim["deadline"]["commands"]["1"]
    assert d1["missed_periods"] == 0 and d1["samples"] > 50
    a1 = json.loads((r["out"] / "uav_agent.1.stats.json").read_text())
    p = r["scenario"].planner.period_s
    assert a1["control"]["plans"] >= math.floor(a1["sim_t"] / p)  # one plan every period, throughout
    assert a1["control"]["plans_over_budget"] == 0


#: Bearings of a target in the gcs's tlog after the restart that count as "seen again" (at most a second
#: of one camera's frames; fewer if the tlog holds a relayed copy beside the original).
SEEN_AGAIN = 10


def test_the_restarted_agent_rejoins_with_a_fresh_filter_that_reconverges(agent_killed):
    """Its filter starts again from the prior predicted to its first frame and, for each target seen again
    (by itself or its peer: SEEN_AGAIN bearings) early enough to judge, comes back to the old track's
    level within seconds."""
    r = agent_killed
    from gcs.station import uncertainty_m

    msgs = _tlog_messages(r["out"] / "gcs.tlog")
    mine = [m for m in msgs if m.get_type() == "COTRACK_TARGET_ESTIMATE" and m.source_sysid == 102]
    t_back = min(m.time_usec / 1e6 for m in mine if m.time_usec / 1e6 > r["t_kill"])
    # target -> when it had been seen again: its SEEN_AGAIN-th bearing (either UAV) after the restarted
    # agent is back (a glimpse of a frame or two narrows a fresh prior to ~20 m, not to the old track's level)
    count: dict[int, int] = {}
    seen: dict[int, float] = {}
    for m in msgs:
        if m.get_type() == "COTRACK_BEARING" and m.time_usec / 1e6 >= t_back:
            for tid, _az, _el in codec.bearings_from_message(m):
                count[tid] = count.get(tid, 0) + 1
                if count[tid] == SEEN_AGAIN:
                    seen[tid] = m.time_usec / 1e6
    checked = 0
    for tid in (1, 2):
        series = sorted({(m.time_usec / 1e6, float(uncertainty_m(codec.unpack_cov4(m.covariance))))
                         for m in mine if m.target_id == tid})
        before = [u for t, u in series if t <= r["t_kill"]]
        restart = [(t, u) for t, u in series if t > r["t_kill"]]
        assert before and len(restart) >= 10, tid
        # a fresh filter, not the old track: its first 1 Hz report may already hold up to a second of
        # bearings, which narrow the 100 m prior to ~15-20 m (seen: 17.5 m against a 3.9 m track), while
        # a kept filter would report the old track's level (ratio ~1)
        assert restart[0][1] > 3 * before[-1], tid
        if tid in seen and seen[tid] + 10.0 <= restart[-1][0]:
            # within 10 s of being seen again the fresh track is back near the old one's level (it may
            # lose the target again afterwards: which UAV looks where is the planner's choice)
            after = [u for t, u in restart if seen[tid] <= t <= seen[tid] + 10.0]
            level = max(float(np.median(before[1:] or before)), 5.0)  # the old track's typical level
            assert min(after) < min(20.0, 3.0 * level), (tid, restart, before)
            checked += 1
    assert checked >= 1


# --------------------------------------------------------------------------
# The gcs dies
# --------------------------------------------------------------------------


def test_killed_gcs_left_a_whole_tlog_and_journal(gcs_killed):
    snap = gcs_killed["snap"]
    n = _tlog_records(snap / "gcs.tlog")
    assert n > 1000
    assert _pymavlink_count(snap / "gcs.tlog") == n  # pymavlink reads it to its end, nothing garbled
    text = (snap / "station_journal.csv").read_text()
    assert text.endswith("\n")
    rows = list(csv.DictReader(text.splitlines()))
    assert rows and max(float(x["t"]) for x in rows) >= gcs_killed["t_kill"] - 1.5  # written every second


def test_restarted_gcs_appends_to_its_record(gcs_killed):
    r = gcs_killed
    assert r["t_restart"] is not None, r["stderr"]
    assert r["code"] == 128 + signal.SIGTERM  # stopped by the test once the restarted station had run
    assert "gcs exited with signal SIGKILL" in r["stderr"] and "gcs restarted" in r["stderr"]
    assert all(r["alive_at_stop"].values()), r["alive_at_stop"]
    for name in ("gcs.tlog", "station_journal.csv"):
        old, new = (r["snap"] / name).read_bytes(), (r["out"] / name).read_bytes()
        assert len(new) > len(old) and new.startswith(old), name  # appended, never overwritten
    n = _tlog_records(r["out"] / "gcs.tlog")
    assert _pymavlink_count(r["out"] / "gcs.tlog") == n
    rows = list(csv.DictReader((r["out"] / "station_journal.csv").read_text().splitlines()))
    sessions = list(dict.fromkeys(x["session"] for x in rows))
    assert len(sessions) == 2
    assert json.loads((r["out"] / "processes.json").read_text())["restarts"] == {"gcs": 1}
    s = json.loads((r["out"] / "summary.json").read_text())  # the restarted gcs's, written at its stop
    assert s["sitl"]["complete"] is False and s["sim_s"] >= r["t_restart"] + AFTER_RESTART_S - 1.0


def test_the_summary_says_where_the_restarted_stations_figures_begin(gcs_killed):
    """``sitl.station_from_s`` is the restarted station's first sample (its journal's first row), not the
    time the launcher saw the old gcs die (2.5 s earlier in a QA run)."""
    r = gcs_killed
    rows = list(csv.DictReader((r["out"] / "station_journal.csv").read_text().splitlines()))
    sessions = list(dict.fromkeys(x["session"] for x in rows))
    t0 = min(float(x["t"]) for x in rows if x["session"] == sessions[-1])
    summary = json.loads((r["out"] / "summary.json").read_text())
    restart_t = json.loads((r["out"] / "processes.json").read_text())
    since = summary["sitl"]["station_from_s"]
    assert since is not None and since > r["t_kill"] and abs(since - t0) <= 1.0, (since, t0, restart_t)


def test_restarted_station_reconverges(gcs_killed):
    """From the prior predicted to the restart, each target the agents see again comes back to the first
    station's level within seconds of its first bearing (a target nobody sees meanwhile cannot)."""
    r = gcs_killed
    rows = list(csv.DictReader((r["out"] / "station_journal.csv").read_text().splitlines()))
    sessions = list(dict.fromkeys(x["session"] for x in rows))
    first = [x for x in rows if x["session"] == sessions[0]]
    second = [x for x in rows if x["session"] == sessions[1]]
    t0 = min(float(x["t"]) for x in second)
    seen: dict[int, float] = {}  # target -> first bearing the restarted gcs received of it
    for m in _tlog_messages(r["out"] / "gcs.tlog"):
        if m.get_type() == "COTRACK_BEARING" and m.time_usec / 1e6 >= t0:
            for tid, _az, _el in codec.bearings_from_message(m):
                seen.setdefault(tid, m.time_usec / 1e6)
    assert seen, "no bearing reached the restarted station"
    checked = 0
    for tid in (1, 2):
        u1 = [float(x["uncertainty_m"]) for x in first if int(x["target_id"]) == tid]
        u2 = [(float(x["t"]), float(x["uncertainty_m"])) for x in second if int(x["target_id"]) == tid]
        assert len(u2) >= AFTER_RESTART_S - 2  # one line a second of its session
        assert u2[0][1] > 50.0  # the prior, predicted to the restart
        if tid in seen and seen[tid] + 10.0 <= u2[-1][0]:  # seen early enough to judge
            after = [u for t, u in u2 if t >= seen[tid] + 5.0]
            assert min(after) < 2.0 * max(float(np.median(u1[1:])), 5.0), (tid, u2, u1)
            checked += 1
    assert checked >= 1


# --------------------------------------------------------------------------
# The simulator dies
# --------------------------------------------------------------------------


def test_a_dead_simulator_is_reported_then_the_services_leave_after_the_timeout(sim_killed):
    r = sim_killed
    out = r["out"]
    assert r["t_kill"] is not None
    # Reported and waited for: CRITICAL while still running ...
    assert r["alive_critical"] == {"gcs", "uav_agent.1", "uav_agent.2"}, r["states"]
    assert "no message from the simulator" in (out / "gcs.log").read_text()
    for n in (1, 2):
        assert f"no message from vehicle {n}" in (out / f"uav_agent.{n}.log").read_text()
    # ... then a clean exit: code 3, statistics written, tlogs whole.
    assert r["code"] == 1
    assert "sim_bridge exited with signal SIGKILL" in r["stderr"]
    for name in ("gcs", "uav_agent.1", "uav_agent.2"):
        assert f"{name} (code {svc.EXIT_PEER_LOST})" in r["stderr"]
        st = json.loads((out / f"{name}.stats.json").read_text())
        assert st["exit_reason"] == "simulator lost"
        n = _tlog_records(out / f"{name}.tlog")
        assert n > 100 and _pymavlink_count(out / f"{name}.tlog") == n
    # The killed simulator's own record: whole rows and whole tlog records only.
    text = (out / "sim_trace.csv").read_text()
    assert text.endswith("\n") and len(text.splitlines()) > 30
    assert _tlog_records(out / "sim_bridge.tlog") > 100
    assert not any(pid_alive(p) for p in r["pids"].values())


# --------------------------------------------------------------------------
# Outputs that cannot be written
# --------------------------------------------------------------------------


def test_unwritable_output_directory_is_one_line_and_exit_2(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    for out in (blocker / "run", Path("/proc/cotrack-no-such-dir/run")):
        r = subprocess.run([sys.executable, "-m", "missions.sitl", "urban-2x3", "--out", str(out), "--base-port", "0",
                            "--no-forward", "--quiet"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot use the output directory" in lines[0] and "Traceback" not in r.stderr


def test_a_service_refuses_an_unwritable_tlog_in_one_line(tmp_path):
    for tlog in (tmp_path / "file" / "x.tlog", Path("/proc/cotrack/x.tlog")):
        (tmp_path / "file").write_text("")
        base = svc.free_base_port(2, start=os.getpid() * 7919 + 41)
        r = subprocess.run([sys.executable, "-m", "gcs", "urban-2x3", "--base-port", str(base), "--tlog", str(tlog),
                            "--no-forward"], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith("gcs: error: cannot open")


def test_disk_full_emulated_with_dev_full_stops_cleanly(tmp_path):
    """ENOSPC on every write (/dev/full as the tlog): one error line naming the file, exit 1, stats written.

    The simulator alone: it sends its vehicles' heartbeats while it waits for its peers, so its tlog is
    written (and fails) within a second.
    """
    base = svc.free_base_port(2, start=os.getpid() * 7919 + 43)
    r = subprocess.run([sys.executable, "-m", "sim_bridge", "urban-2x3", "--base-port", str(base), "--tlog",
                        "/dev/full", "--stats", str(tmp_path / "sim.stats.json")],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 1, r.stderr
    assert "cannot write /dev/full: No space left on device: stopping" in r.stderr and "Traceback" not in r.stderr
    st = json.loads((tmp_path / "sim.stats.json").read_text())
    assert st["error"].startswith("cannot write /dev/full")


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_the_last_write_failing_is_reported_and_a_device_output_is_never_replaced(tmp_path):
    """A trace whose only write is the final flush (the run stopped before the mission) on /dev/full: one
    error line and exit 1, not a silent 0; statistics given /dev/full stay a write into the device, which
    is still a character device afterwards (the rename of a whole-file write replaced it, as root)."""
    import signal
    import stat

    base = svc.free_base_port(2, start=os.getpid() * 7919 + 47)
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge", "urban-2x3", "--base-port", str(base), "--trace",
                          "/dev/full", "--stats", "/dev/full"], stderr=subprocess.PIPE, text=True, cwd=ROOT)
    lines = []
    for line in p.stderr:  # up and waiting for its peers: the signal handlers are installed
        lines.append(line)
        if "waiting for" in line:
            break
    p.send_signal(signal.SIGINT)
    rest = p.communicate(timeout=60)[1]
    err = "".join(lines) + rest
    assert p.returncode == 1, err
    assert "cannot write /dev/full: No space left on device" in err and "Traceback" not in err
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


def test_full_disk_stops_the_sitl_cleanly_and_keeps_what_was_written(tmp_path):
    """A 300 kB tmpfs as the output directory: it fills within seconds of the clock starting."""
    disk = tmp_path / "small"
    if not _mount_tmpfs(disk, "300k"):
        pytest.skip("cannot mount a tmpfs here (not root?): test_disk_full_emulated_with_dev_full covers ENOSPC")
    try:
        out = disk / "run"
        base = svc.free_base_port(2, start=os.getpid() * 7919 + 53)
        r = subprocess.run([sys.executable, "-m", "missions.sitl", "urban-2x3", "--out", str(out), "--base-port",
                            str(base), "--duration", "120", "--speedup", "4", "--no-forward", "--no-figures",
                            "--quiet"], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 1
        # The child's own error line is in its log tail when the log itself still had room for it,
        # and then also on the report's first line (it was only inside the tail: QA, session 14).
        assert "is full:" in r.stderr and "exited with code" in r.stderr
        first = next(ln for ln in r.stderr.splitlines() if "exited with code" in ln)
        if "No space left on device" in r.stderr.split("last lines of", 1)[-1]:
            assert "No space left on device" in first.split("; last lines of")[0], first
        assert "Traceback" not in r.stderr
        assert not list(out.glob("*.tmp"))  # no half-written JSON left behind
        for tlog in out.glob("*.tlog"):
            n = _tlog_records(tlog)  # whole records only, cut at the last one that fitted
            assert n > 0 and _pymavlink_count(tlog) == n, tlog
        text = (out / "sim_trace.csv").read_text()
        assert text.endswith("\n")
        widths = {len(line.split(",")) for line in text.splitlines()}
        assert len(widths) == 1  # every row whole
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_record_files_cut_back_to_the_last_whole_record(tmp_path):
    """Unit level: a short write (ENOSPC mid-record) leaves the file at its last whole record; append repairs a
    torn tail left by a kill."""
    d = load_dialect()
    from cotrack import nodes
    from cotrack.mavlink.transport import EndpointPool

    pool = EndpointPool()
    frames = [pool.frame(nodes.stamp(d.MAVLink_attitude_message(k, 0.1, 0, 0, 0, 0, 0), 1, 1)) for k in range(20)]
    path = tmp_path / "a.tlog"
    with TlogWriter(path, flush_interval_s=0.0) as w:
        for f in frames[:10]:
            w.write(f)
    raw = path.read_bytes()
    path.write_bytes(raw + raw[:13])  # a torn record, as a kill mid-write would leave
    with TlogWriter(path, append=True, flush_interval_s=0.0) as w:
        assert w.repaired_bytes == 13
        for f in frames[10:]:
            w.write(f)
    assert _tlog_records(path) == 20 and _pymavlink_count(path) == 20
    lines = tmp_path / "j.csv"
    lines.write_text("t,x\n1,2\n3,")  # torn last line
    with LineWriter(lines, header="t,x", append=True, flush_interval_s=0.0) as w:
        w.write_row([5, 6])
    assert lines.read_text() == "t,x\n1,2\n5,6\n"


class _FillingDisk:
    """``os`` for :mod:`cotrack.mavlink.transport`, whose ``write`` stores ``room`` more bytes, then ENOSPC."""

    def __init__(self, room: int) -> None:
        self.room = room

    def __getattr__(self, name: str):
        return getattr(os, name)

    def write(self, fd: int, data) -> int:
        if self.room <= 0:
            del data  # the traceback keeps this frame: it must not keep a view of the writer's buffer
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = os.write(fd, bytes(data[:self.room]))
        self.room -= n
        return n


def test_record_files_keep_the_whole_records_that_fit_when_the_disk_fills_inside_a_write(tmp_path, monkeypatch):
    """A buffered batch that only partly fits keeps its whole records (not none of them), cut at the last."""
    from cotrack.mavlink import transport

    path = tmp_path / "trace.csv"
    w = LineWriter(path, header="t,x", flush_interval_s=1e9)  # every row buffered until close
    for k in range(10):
        w.write_row([k, 10 + k])  # "k,1k\n": 5 bytes each, the header 4
    monkeypatch.setattr(transport, "os", _FillingDisk(4 + 3 * 5 + 2))  # header, 3 rows, 2 bytes of a 4th
    w.close()
    assert path.read_text() == "t,x\n0,10\n1,11\n2,12\n"
    assert isinstance(w.error, OSError) and w.error.errno == errno.ENOSPC
    assert w.records == 4 and w.lost == 7  # header and three rows on disk, seven rows lost
    assert w.bytes == path.stat().st_size


def test_record_file_sync_cuts_what_a_failed_fsync_could_not_confirm(tmp_path, monkeypatch):
    """A file system that reports the full disk only at fsync (NFS): the unconfirmed record goes, the file stops."""
    from cotrack.mavlink import transport

    class FsyncFailsSecondTime:
        calls = 0

        def __getattr__(self, name):
            return getattr(os, name)

        def fsync(self, fd):
            self.calls += 1
            if self.calls == 2:
                raise OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))
            os.fsync(fd)

    path = tmp_path / "runs.jsonl"
    monkeypatch.setattr(transport, "os", FsyncFailsSecondTime())
    w = LineWriter(path, flush_interval_s=0.0)
    w.write_line("one")
    w.sync()
    w.write_line("two")
    w.sync()
    assert path.read_text() == "one\n" and w.error.errno == errno.EDQUOT
    assert (w.records, w.lost, w.bytes) == (1, 1, 4)
    w.write_line("three")  # after the error: counted lost, never written
    w.close()
    assert path.read_text() == "one\n" and w.lost == 2


def test_full_bank_peer_plans_survive_the_wire():
    """A plan at the roll limit, through COTRACK_PLAN (float32), is taken by the peers."""
    from uav_agent.peers import PeerPlan, PeerTable

    s = load_scenario("urban-2x3")
    lim = s.uavs.roll_limit_rad
    d = load_dialect()
    msg = codec.plan_message(d, 2_000_000, 2, 2.0, [0, 0, 0, lim, 100], [lim, -lim, 0.0])
    ep = codec.MavEndpoint(102, 191)
    got = codec.Decoder().feed(ep.encode(msg))[0]
    p = codec.plan_from_message(got)
    table = PeerTable(1, [1, 2], 6.0, roll_limit=lim)
    plan = PeerPlan(uav_id=2, t_start=2.0, period_s=p.period_s, n=0.0, e=0.0, chi=0.0, roll=float(p.state[3]),
                    alt=100.0, roll_cmds=p.roll_cmd, gimbal_targets=p.gimbal_target, cluster=-1, w2=0.0)
    assert table.update(plan, 2.0), dict(table.rejected)
    assert np.all(np.abs(p.roll_cmd[:2]) > lim)  # the reason: float32 rounds the limit up
