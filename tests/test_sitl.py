"""The multi-process SITL: real processes over loopback UDP (missions/sitl.py, cotrack/service.py, the runners).

One short urban-2x3 mission (24 s simulated at up to 8x in lockstep, free
ports) runs once for the module, with two common-dialect pymavlink clients on
the vehicle ports (as MAVProxy would connect) and a pymavlink udpin on the
gcs's telemetry forward; the tests then check what those clients saw, the
tlogs, the truth trace and the summary, and that it is the in-process
mission. Lockstep makes the mission independent of the machine's load: a
chaotic closed loop (one roll command a frame late changes which target is
seen when) would otherwise make the tracking figures a draw. A real-time run
(no lockstep) checks that the services keep up, and short runs check SIGTERM,
a dying child, the start-up timeout and a port in use.
"""

from __future__ import annotations

import functools
import json
import math
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import load_scenario
from cotrack.mavlink.transport import port_is_free
from cotrack import service as svc
from missions.sitl import _control_deadlines, merge_summary, pid_alive, sustained_speedup

SCENARIO = "urban-2x3"
DURATION = 24.0
#: The lockstep mission's maximum speedup (COTRACK_TEST_SITL_SPEEDUP: lower on a machine busy with other work).
SPEEDUP = float(os.environ.get("COTRACK_TEST_SITL_SPEEDUP", "8"))
SEED = 7  # in-process RMSE 11.2 m at 24 s
REALTIME_SPEEDUP = 5.0
N_UAV = load_scenario(SCENARIO).uavs.count
CLIENT_SYSID = 250  # clear of the services (1..99, 101..199, 200, 210) and MAVProxy's 255


def _launch(out: Path, base: int, *extra: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "missions.sitl", SCENARIO, "--out", str(out), "--base-port", str(base),
           "--log-level", "INFO", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parent.parent)


def _mission_with(out: Path, base: int, during: Any, *extra: str, timeout: float = 60.0) -> tuple[Any, str, dict]:
    """A SITL launched into ``out``; once its clock runs, ``during(pids)`` (a fault); then its end.

    Returns the launcher, its stderr and the children's pids. A failing ``during`` leaves no stopped or
    running process behind.
    """
    launcher = _launch(out, base, *extra)
    pids: dict[str, int] = {}
    try:
        _wait_clock(out, launcher)
        pids = json.loads((out / "processes.json").read_text())["children"]
        during(pids)
        _out, err = launcher.communicate(timeout=timeout)
    finally:
        if launcher.poll() is None:
            for pid in pids.values():
                if pid_alive(pid):
                    os.kill(pid, signal.SIGCONT)
            launcher.kill()
    return launcher, err, pids


def _wait_clock(out: Path, launcher: subprocess.Popen[str], timeout: float = 45.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if json.loads((out / "sim_bridge.status.json").read_text()).get("clock_started"):
                return
        except (OSError, ValueError):
            pass
        assert launcher.poll() is None, launcher.communicate()
        time.sleep(0.05)
    raise AssertionError("mission clock did not start")


def _read_tlog(path: Path, types: list[str]) -> list:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = conn.recv_match(type=types)
        if m is None:
            break
        out.append(m)
    conn.close()
    return out


def _roll_of_q(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    from pymavlink import mavutil

    out = tmp_path_factory.mktemp("sitl")
    base = svc.free_base_port(N_UAV)
    fwd_port = base + 50  # inside the block free_base_port checked the ends of
    assert port_is_free(fwd_port)
    forward = mavutil.mavlink_connection(f"udpin:127.0.0.1:{fwd_port}", dialect="common",
                                         source_system=CLIENT_SYSID + 1)
    clients = {n: mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + n}", dialect="common",
                                             source_system=CLIENT_SYSID) for n in range(1, N_UAV + 1)}
    for n, c in clients.items():  # targets set explicitly: wait_heartbeat would lock onto any vehicle
        c.target_system, c.target_component = n, 1
    monitor = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + svc.MONITOR_OFFSET}", dialect="common",
                                         source_system=CLIENT_SYSID + 2)
    seen: dict[str, list] = {"hb": [], "pos": [], "att": [], "param": [], "fwd_hb": [], "fwd_param": [],
                             "fwd_ack": [], "fwd_home": [], "fwd_att": [], "fwd_pos": [], "monitor": []}
    launcher = _launch(out, base, "--duration", str(DURATION), "--speedup", str(SPEEDUP), "--seed", str(SEED),
                       "--lockstep", "--forward", f"127.0.0.1:{fwd_port}", "--quiet")
    asked = False
    asked_fwd = False
    next_hb = 0.0
    t_end = time.monotonic() + 120.0
    try:
        while launcher.poll() is None and time.monotonic() < t_end:
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 0.5
                for c in (*clients.values(), monitor):
                    c.mav.heartbeat_send(6, 8, 0, 0, 4)
            for n, c in clients.items():
                while (m := c.recv_match(blocking=False)) is not None:
                    if m.get_srcSystem() != n:
                        continue
                    kind = m.get_type()
                    if kind == "HEARTBEAT":
                        seen["hb"].append((n, m.get_srcComponent(), m.type, m.autopilot, m.system_status))
                        if not asked:
                            asked = True
                            for k, cc in clients.items():
                                cc.mav.param_request_read_send(k, 1, b"SYSID_THISMAV", -1)
                    elif kind == "LOCAL_POSITION_NED":
                        seen["pos"].append((n, m.time_boot_ms, m.x, m.y, m.z))
                    elif kind == "ATTITUDE":
                        seen["att"].append((n, m.time_boot_ms, m.roll))
                    elif kind == "PARAM_VALUE":
                        seen["param"].append((n, m.param_id, m.param_value))
            while (m := forward.recv_match(blocking=False)) is not None:
                src = m.get_srcSystem()
                if m.get_type() == "HEARTBEAT":
                    seen["fwd_hb"].append((src, m.type))
                    if not asked_fwd and src == 2:
                        asked_fwd = True
                        forward.mav.srcSystem = CLIENT_SYSID + 1
                        forward.mav.param_request_read_send(2, 1, b"ROLL_LIMIT_DEG", -1)
                        forward.mav.command_long_send(2, 1, 410, 0, 0, 0, 0, 0, 0, 0, 0)  # GET_HOME_POSITION
                elif m.get_type() == "PARAM_VALUE":
                    seen["fwd_param"].append((src, m.param_id, m.param_value))
                elif m.get_type() == "COMMAND_ACK":
                    seen["fwd_ack"].append((src, m.command, m.result))
                elif m.get_type() == "HOME_POSITION":
                    seen["fwd_home"].append(src)
                elif m.get_type() == "ATTITUDE":
                    seen["fwd_att"].append((src, m.time_boot_ms))
                elif m.get_type() == "LOCAL_POSITION_NED":
                    seen["fwd_pos"].append((src, m.get_srcComponent(), m.time_boot_ms))
            while (m := monitor.recv_match(blocking=False)) is not None:
                # pymavlink leaves the header of an unknown message empty: read the frame's system id.
                seen["monitor"].append((m.get_msgbuf()[5], m.get_type()))
            # Sleep until a client socket has data (a busy loop would steal the services' CPU).
            select.select([c.port for c in (*clients.values(), forward, monitor)], [], [], 0.05)
        stdout, stderr = launcher.communicate(timeout=30)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        for c in [*clients.values(), forward, monitor]:
            c.close()
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    stats = {}
    for p in out.glob("*.stats.json"):
        stats[p.name.removesuffix(".stats.json")] = json.loads(p.read_text())
    return {"out": out, "base": base, "rc": launcher.returncode, "stdout": stdout, "stderr": stderr,
            "seen": seen, "summary": summary, "stats": stats}


def test_mission_completes_and_every_process_exits(mission):
    assert mission["rc"] == 0, mission["stderr"]
    procs = mission["summary"]["processes"]
    assert set(procs) == {"sim_bridge", "gcs", *(f"uav_agent.{n}" for n in range(1, N_UAV + 1))}
    for name, p in procs.items():
        assert p["exit_code"] == 0, name
        assert p["packets_in"] > 0 and p["packets_out"] > 0, name
        assert p["dropped_total"] == 0, (name, p["dropped"])
        assert 0 < p["cpu_s"] < 60 and 20 < p["peak_rss_mb"] < 2000, name
        # the mission's CPU is counted from the first tick after 0: part of the total, over the mission's frames
        assert 0 < p["mission_cpu_s"] < p["cpu_s"], name
        assert DURATION - 0.5 <= p["mission_sim_s"] <= DURATION, name  # the first tick past 0 to the last
        assert p["cpu_ms_per_sim_s"] == pytest.approx(1e3 * p["mission_cpu_s"] / p["mission_sim_s"], rel=0.01), name
        # single-threaded: at most one core's second of CPU per wall second of the mission
        assert 1.0 < p["cpu_ms_per_sim_s"] * mission["summary"]["sitl"]["achieved_speedup"] < 1.1e3, name
        assert not pid_alive(p["pid"]), name
    assert mission["summary"]["sitl"]["complete"] is True
    assert mission["summary"]["sim_s"] == pytest.approx(DURATION)
    # The ports are free again: bind every one of the plan.
    plan = svc.PortPlan(mission["base"], tuple(range(1, N_UAV + 1)))
    assert all(port_is_free(p) for p in plan.bound_ports())


def test_outputs_written(mission):
    out = mission["out"]
    for name in mission["summary"]["processes"]:
        assert (out / f"{name}.tlog").stat().st_size > 1000
        assert (out / f"{name}.log").exists()
    for f in ("map.png", "uncertainty.png", "links.png", "w2.png", "bearings.csv", "sim_trace.csv",
              "processes.json"):
        assert (out / f).exists(), f
    from missions.replay import replay_dir

    replay = replay_dir(out)  # `cotrack replay` re-runs the gcs's filter from its record
    assert replay["match"] and replay["bearings"] > 50


def test_common_dialect_client_sees_fixed_wing_vehicles_at_the_truth_positions(mission):
    seen = mission["seen"]
    for n in range(1, N_UAV + 1):
        hbs = [h for h in seen["hb"] if h[0] == n]
        assert len(hbs) >= DURATION / 2, n  # 1 Hz simulated at 8x, plus the wait phase
        assert {(c, t, a) for _, c, t, a, _s in hbs} == {(1, 1, 3)}  # autopilot comp, FIXED_WING, ArduPilot
    # Vehicle telemetry equals the truth feed the gcs got (same simulated time, float32 on both).
    truth = {(m.get_srcSystem(), m.time_boot_ms): (m.x, m.y, m.z)
             for m in _read_tlog(mission["out"] / "gcs.tlog", ["LOCAL_POSITION_NED"])}
    pos = seen["pos"]
    assert len(pos) >= 0.8 * N_UAV * DURATION * 10
    matched = [(truth[(n, t)], (x, y, z)) for n, t, x, y, z in pos if (n, t) in truth]
    assert len(matched) >= 0.95 * len(pos)
    assert all(a == b for a, b in matched)
    # ... and the simulator's own truth trace (float64, so float32 rounding apart).
    trace = np.genfromtxt(mission["out"] / "sim_trace.csv", delimiter=",", names=True, dtype=None, encoding="ascii")
    by_t = {round(float(t) * 1000): i for i, t in enumerate(trace["t"])}
    for n, t, x, y, z in pos[::7]:
        i = by_t[t]
        assert (x, y, -z) == pytest.approx((trace[f"uav{n}_n"][i], trace[f"uav{n}_e"][i], trace[f"uav{n}_alt"][i]),
                                           abs=1e-3)


def test_vehicle_answers_on_its_port_and_through_the_forward(mission):
    seen = mission["seen"]
    got = {(n, pid, v) for n, pid, v in seen["param"]}
    assert {(n, "SYSID_THISMAV", float(n)) for n in range(1, N_UAV + 1)} <= got
    # `ground` means every external station: the reply to the forward's request reaches this port too.
    assert got - {(n, "SYSID_THISMAV", float(n)) for n in range(1, N_UAV + 1)} <= {(2, "ROLL_LIMIT_DEG", 30.0)}
    s = load_scenario(SCENARIO)
    assert any(
        src == 2 and pid == "ROLL_LIMIT_DEG" and v == pytest.approx(s.uavs.roll_limit_deg)
        for src, pid, v in seen["fwd_param"])
    assert {src for src, t in seen["fwd_hb"] if t == 1} == set(range(1, N_UAV + 1))
    assert mission["stats"]["gcs"]["events"].get("relayed_commands", 0) >= 1
    # What one drain of the radio port brings (a simulator frame's telemetry of every vehicle) is
    # forwarded as one datagram, not one per message.
    fwd = mission["stats"]["gcs"]["links"]["forward"]
    assert fwd["datagrams_out"] * 3 < fwd["messages_out"], fwd  # about 6 (before: 1.06)
    # The monitor port gets the same `ground` traffic: vehicle telemetry and the station's
    # COTRACK_LINK_STATUS (58005) and estimates (58003), unknown to the common dialect.
    mon = seen["monitor"]
    assert {src for src, kind in mon if kind == "HEARTBEAT"} >= set(range(1, N_UAV + 1))
    kinds = {(src, kind) for src, kind in mon}
    assert (200, "UNKNOWN_58005") in kinds and (200, "UNKNOWN_58003") in kinds


def test_forwarded_commands_are_answered_once_and_no_vehicle_port_streams_to_the_gcs(mission):
    """What a MAVProxy behind the forward expects: each reply once, each telemetry message once.

    The gcs relays the forward's commands from its radio port, which the
    simulator's vehicle ports never take as a peer: the replies reach the
    forward once, through the simulator's own link to the gcs, and no vehicle
    port streams its telemetry to a gcs socket nobody reads.
    """
    from collections import Counter

    seen, stats = mission["seen"], mission["stats"]
    assert set(Counter(seen["fwd_param"]).values()) == {1}, seen["fwd_param"]
    assert (2, "ROLL_LIMIT_DEG", pytest.approx(30.0)) in seen["fwd_param"]
    assert seen["fwd_ack"] == [(2, 410, 0)]  # GET_HOME_POSITION: MAV_RESULT_ACCEPTED, once
    assert seen["fwd_home"] == [2]
    assert seen["fwd_att"] and len(set(seen["fwd_att"])) == len(seen["fwd_att"])
    # Every vehicle's LOCAL_POSITION_NED too, once each, with its ATTITUDE (QA: none reached the forward),
    # from the autopilot component: the truth feed (the simulator's component) is never forwarded.
    assert {comp for _src, comp, _t in seen["fwd_pos"]} == {1}
    assert len(set(seen["fwd_pos"])) == len(seen["fwd_pos"])
    for n in range(1, N_UAV + 1):
        assert {t for src, _c, t in seen["fwd_pos"] if src == n} == {t for src, t in seen["fwd_att"] if src == n}, n
    assert stats["gcs"]["events"]["relayed_commands"] == 2
    # Each vehicle port streams to its agent and the test's client only (not to a relay socket of the gcs).
    for n in range(1, N_UAV + 1):
        assert stats["sim_bridge"]["links"][f"vehicle{n}"]["peers"] == 2, n
    assert set(stats["gcs"]["links"]) == {"radio", "monitor", "forward"}
    assert not any(k.startswith("dropped:foreign") for k in stats["gcs"]["events"])


def _tlog_counts(path: Path) -> dict[tuple[int, int], int]:
    """Records of a tlog per (system id, message id), from the raw frames (any dialect)."""
    from collections import Counter

    from cotrack.mavlink.transport import TlogWriter

    raw = path.read_bytes()
    out: Counter[tuple[int, int]] = Counter()
    pos = 0
    while pos < len(raw):
        end = TlogWriter.record_end(raw, pos)
        assert end is not None, path
        f = raw[pos + 8:end]
        out[(f[5], f[7] | f[8] << 8 | f[9] << 16)] += 1
        pos = end
    return out


def test_tlogs_hold_each_frame_once(mission):
    """A frame sent to several places, or received and sent on, is one record (as in MAVProxy's tlogs):
    mavlogdump counts and plots of a service's tlog are not doubled."""
    attitude, heartbeat, system_time, bearing, link_status = 30, 0, 2, 58001, 58005
    stats = {k: v["links"] for k, v in mission["stats"].items()}
    out = mission["out"]
    # The simulator: each vehicle's telemetry goes to its port and to the gcs.
    sim = _tlog_counts(out / "sim_bridge.tlog")
    for n in range(1, N_UAV + 1):
        assert sim[(n, attitude)] == stats["sim_bridge"][f"vehicle{n}"]["by_type_out"]["ATTITUDE"] > 100, n
    assert sum(sim[(n, attitude)] for n in range(1, N_UAV + 1)) == stats["sim_bridge"]["gcs"]["by_type_out"]["ATTITUDE"]
    # The gcs: telemetry received once and forwarded to the forward and the monitor; the agents' bearings
    # received once and delivered to the other agent; its own reports sent to the forward and the monitor.
    gcs = _tlog_counts(out / "gcs.tlog")
    received = {k: sum(link["by_type_in"].get(k, 0) for link in stats["gcs"].values())
                for k in ("ATTITUDE", "COTRACK_BEARING")}
    assert sum(gcs[(n, attitude)] for n in range(1, N_UAV + 1)) == received["ATTITUDE"] > 100
    assert sum(gcs[(100 + n, bearing)] for n in range(1, N_UAV + 1)) == received["COTRACK_BEARING"] > 10
    reports = stats["gcs"]["forward"]["by_type_out"]["COTRACK_LINK_STATUS"]
    assert gcs[(200, link_status)] == reports == stats["gcs"]["monitor"]["by_type_out"]["COTRACK_LINK_STATUS"] > 10
    # An agent: its keep-alives and tick reports go to its vehicle and to the radio.
    for n in range(1, N_UAV + 1):
        agent = _tlog_counts(out / f"uav_agent.{n}.tlog")
        links = stats[f"uav_agent.{n}"]
        for mid, name in ((heartbeat, "HEARTBEAT"), (system_time, "SYSTEM_TIME")):
            assert agent[(100 + n, mid)] == links["vehicle"]["by_type_out"][name] == \
                links["radio"]["by_type_out"][name] > 5, (n, name)


def test_roll_tracks_the_agents_commands_and_no_failsafe(mission):
    s = load_scenario(SCENARIO)
    lim = s.uavs.roll_limit_rad
    att = mission["seen"]["att"]
    settled_total = 0
    for n in range(1, N_UAV + 1):
        cmds = sorted((m.time_boot_ms / 1e3, _roll_of_q(m.q)) for m in
                      _read_tlog(mission["out"] / f"uav_agent.{n}.tlog", ["SET_ATTITUDE_TARGET"])
                      if m.get_srcSystem() == 100 + n)
        assert len(cmds) >= DURATION / 0.5 * 0.8, n  # re-sent every 0.5 s
        t_c = np.array([c[0] for c in cmds])
        v_c = np.array([c[1] for c in cmds])
        for _n, t_ms, roll in (a for a in att if a[0] == n):
            t = t_ms / 1e3
            k = np.searchsorted(t_c, t, side="right")  # commands stamped up to t
            j = np.searchsorted(t_c, t - 2.0, side="right") - 1  # the one in force 2 s earlier
            if j < 0 or k == 0:
                continue
            window = v_c[j:k]
            if np.ptp(window) > 1e-6:
                continue  # the command changed within the last 2 s: not settled
            settled_total += 1
            target = float(np.clip(window[-1], -lim, lim))
            assert abs(roll - target) < math.radians(2.0), (n, t, roll, target)
    assert settled_total >= 20
    sim = mission["stats"]["sim_bridge"]
    assert sim["failsafe_entries"] == 0 and mission["summary"]["failsafe_entries"] == 0
    assert all(st != svc.MAV_STATE_CRITICAL for *_x, st in mission["seen"]["hb"])
    # Every command the simulator applied came from the agent (same value, through float32),
    # apart from the level flight it starts with.
    trace = np.genfromtxt(mission["out"] / "sim_trace.csv", delimiter=",", names=True, dtype=None, encoding="ascii")
    for n in range(1, N_UAV + 1):
        sent = np.array([0.0] + [_roll_of_q(m.q) for m in _read_tlog(mission["out"] / f"uav_agent.{n}.tlog",
                                                                      ["SET_ATTITUDE_TARGET"])])
        applied = np.unique(np.round(trace[f"uav{n}_roll_cmd"], 6))
        assert np.all(np.min(np.abs(applied[:, None] - np.clip(sent, -lim, lim)[None, :]), axis=1) < 1e-5)
        assert not np.any(trace[f"uav{n}_failsafe"])


def test_targets_tracked(mission):
    s = mission["summary"]
    threshold = load_scenario(SCENARIO).mission.failure_uncertainty_m
    assert s["success"] is True and s["failure_time_s"] is None
    assert s["max_uncertainty_m"] < threshold
    assert s["rmse_m"] < 20.0
    assert s["planner_ms"]["median"] is not None and s["planner_ms"]["median"] > 0


class _Wire:
    """A core behind a codec round trip: what it sends is encoded and decoded, as on the UDP path."""

    def __init__(self, core, pool, decoder) -> None:
        self.core, self.pool, self.decoder = core, pool, decoder

    def _wire(self, outs):
        from cotrack.nodes import Outgoing

        return [Outgoing(o.dest, self.decoder.feed(self.pool.frame(o.msg))[0]) for o in outs]

    def handle(self, msg, now):
        return self._wire(self.core.handle(msg, now))

    def tick(self, now):
        return self._wire(self.core.tick(now))


def _wire_reference(scenario):
    """The in-process mission with every message through the codec (float32 fields), and its summary."""
    import missions.runner as runner
    from cotrack.mavlink.codec import Decoder
    from cotrack.mavlink.transport import EndpointPool

    m = runner.Mission(scenario, record=False)
    pool, dec = EndpointPool(), Decoder()
    m.bus.routes = {k: _Wire(c, pool, dec) for k, c in m.bus.routes.items()}
    for k in range(int(round(scenario.mission.duration_s / m.dt)) + 1):
        m.step(k * m.dt)
    return runner._summary(m, scenario, time.perf_counter()), m.sim.counters()


def test_lockstep_sitl_is_the_in_process_mission(mission):
    """Same cores, same event order: the in-process mission with float32 on the wire, up to radio jitter order.

    (Against the plain in-process run the closed loop is chaotic: float32
    rounding of the wire format alone changes which frames see a target.)
    """
    s = mission["summary"]
    ref, counters = _wire_reference(load_scenario(SCENARIO, {"mission.duration_s": DURATION, "mission.seed": SEED}))
    assert s["sitl"]["lockstep"] is True and s["sitl"]["lockstep_timeouts"] == 0
    sim = mission["stats"]["sim_bridge"]["core"]["counters"]
    for k in ("frames", "physics_steps", "attitude_commands", "gimbal_commands"):
        assert sim[k] == counters[k], k
    assert sim["detections"] == pytest.approx(counters["detections"], rel=0.05)
    for tid, v in ref["per_target"].items():
        got = s["per_target"][str(tid)]
        assert got["rmse_m"] == pytest.approx(v["rmse_m"], abs=1.0), tid
        assert got["max_uncertainty_m"] == pytest.approx(v["max_uncertainty_m"], rel=0.05), tid
    assert s["success"] == ref["success"]
    assert s["failsafe_entries"] == ref["failsafe_entries"] == 0
    assert s["fim_trace_cumulative"] == pytest.approx(ref["fim_trace_cumulative"], rel=0.05)


def test_real_time_mission_keeps_up(tmp_path):
    """Without lockstep: paced by the wall clock, every service ticks within a frame of the simulator."""
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 13)
    launcher = _launch(tmp_path, base, "--duration", "20", "--speedup", str(REALTIME_SPEEDUP), "--seed", str(SEED),
                       "--no-forward", "--no-figures", "--quiet")
    _out, err = launcher.communicate(timeout=90)
    assert launcher.returncode == 0, err
    s = json.loads((tmp_path / "summary.json").read_text())
    sitl = s["sitl"]
    frame = 1.0 / load_scenario(SCENARIO).camera.rate_hz
    assert sitl["lockstep"] is False
    assert sitl["achieved_speedup"] == pytest.approx(REALTIME_SPEEDUP, rel=0.05)
    assert sitl["frame_lateness_ms"]["p95"] < 1e3 * frame / REALTIME_SPEEDUP
    assert set(sitl["tick_lag_s"]) == {"gcs", *(f"agent{n}" for n in range(1, N_UAV + 1))}
    for name, lag in sitl["tick_lag_s"].items():
        assert lag["count"] >= 200 and lag["p95"] <= frame + 1e-9, name
    assert s["success"] is True and s["failsafe_entries"] == 0
    assert all(p["dropped_total"] == 0 and p["exit_code"] == 0 for p in s["processes"].values())
    # what `cotrack bench sitl` judges: no control period missed, commands within a camera frame
    missed, latency = _control_deadlines(tmp_path, load_scenario(SCENARIO))
    assert missed == 0 and set(latency["per_uav"]) == {str(n) for n in range(1, N_UAV + 1)}
    assert 0.0 <= latency["median"] <= latency["p95"] <= 1e3 * frame


def test_control_deadlines_count_every_kind_of_missed_period(tmp_path):
    s = load_scenario(SCENARIO)  # 2 UAVs, 2 s periods
    sim = {"deadline": {"commands": {"1": {"missed_periods": 1}, "2": {"missed_periods": 0}}},
           "command_lag_s": {"1": {"median": 0.0, "p95": 0.1}, "2": {"median": 0.1, "p95": 0.3}}}
    (tmp_path / "sim_bridge.stats.json").write_text(json.dumps(sim))
    (tmp_path / "uav_agent.1.stats.json").write_text(json.dumps({"sim_t": 20.0, "control": {"plans": 10}}))
    (tmp_path / "uav_agent.2.stats.json").write_text(
        json.dumps({"sim_t": 20.0, "control": {"plans": 8, "plans_over_budget": 2}}))
    missed, latency = _control_deadlines(tmp_path, s)
    # a late command; UAV 1 plans at 0, 2, ..., 20 s (11 periods, 10 plans); UAV 2 at 1, 3, ..., 19 s
    # (10 periods, 8 plans) and two plans over budget
    assert missed == 1 + 1 + (2 + 2)
    assert _control_deadlines(tmp_path, s, lockstep=True)[0] == 1 + 1 + 2  # no wall budget in lockstep
    assert latency["median"] == pytest.approx(50.0) and latency["p95"] == pytest.approx(300.0)
    (tmp_path / "uav_agent.2.stats.json").unlink()  # a killed agent: every period of the mission missed
    periods = int(s.mission.duration_s / s.planner.period_s)
    assert _control_deadlines(tmp_path, s)[0] == 1 + 1 + periods


def test_radio_counters_conserved(mission):
    s, stats = mission["summary"], mission["stats"]
    radio = s["radio"]
    for key, c in radio["links"].items():
        assert c["sent"] == c["delivered"] + c["dropped"], key
    for key, c in radio["flows"].items():
        assert c["sent"] == c["delivered"] + c["dropped"] + c["in_flight"], key
    gcs = stats["gcs"]
    for n in range(1, N_UAV + 1):
        agent = stats[f"uav_agent.{n}"]
        radio_link = agent["links"]["radio"]
        sent_by_agent = radio_link["messages_out"] - _runner_messages_sent(agent)
        heard_by_gcs = gcs["events"][f"from_agent:{n}"]
        assert sent_by_agent == heard_by_gcs, n  # no loss on loopback
        # Every message is broadcast (one copy per other agent and one for the station) but the agent's
        # COTRACK_TARGET_ESTIMATE, its report to the station only.
        copies = sum(c["sent"] for k, c in radio["flows"].items() if k.split("->")[0] == str(n))
        estimates = radio_link["by_type_out"].get("COTRACK_TARGET_ESTIMATE", 0)
        assert estimates > 0 and copies == heard_by_gcs * N_UAV - estimates * (N_UAV - 1)
        delivered_to_n = sum(c["delivered"] for k, c in radio["flows"].items() if k.split("->")[1] == str(n))
        got = radio_link["messages_in"] - radio_link["by_type_in"].get("HEARTBEAT", 0)
        assert got == delivered_to_n, n


def _runner_messages_sent(agent_stats: dict) -> int:
    """The agent runner's own messages on the radio link (keep-alives and tick reports), not core traffic."""
    out = agent_stats["links"]["radio"]["by_type_out"]
    return out.get("HEARTBEAT", 0) + out.get("SYSTEM_TIME", 0)


def test_summary_has_the_schema_of_cotrack_run(mission):
    from missions.runner import SUMMARY_KEYS, run_mission

    s = mission["summary"]
    assert set(SUMMARY_KEYS) <= set(s) and set(svc.SUMMARY_SCHEMA) <= set(s)
    ref = run_mission(load_scenario(SCENARIO, {"mission.duration_s": 2.0}), None, figures=False)
    assert set(ref) <= set(s)
    for k in ("per_target", "agents", "planner_ms", "component_s", "link_probability"):
        assert set(map(str, ref[k])) == set(map(str, s[k])), k
    assert set(ref["rejected"]) == set(s["rejected"])


def test_sigterm_stops_everything_without_orphans(tmp_path):
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 37)
    launcher = _launch(tmp_path, base, "--duration", "600", "--speedup", "2", "--no-forward", "--no-figures",
                       "--quiet")
    try:
        _wait_clock(tmp_path, launcher)
        pids = json.loads((tmp_path / "processes.json").read_text())["children"]
        assert all(pid_alive(p) for p in pids.values())
        # Each child leads its own process group (and session), apart from the launcher's.
        assert all(os.getpgid(p) == p != os.getpgid(launcher.pid) for p in pids.values())
        launcher.send_signal(signal.SIGTERM)
        _stdout, stderr = launcher.communicate(timeout=30)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 128 + signal.SIGTERM
    assert "SIGTERM" in stderr
    t_end = time.monotonic() + 5
    while any(pid_alive(p) for p in pids.values()) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not any(pid_alive(p) for p in pids.values())
    plan = svc.PortPlan(base, tuple(range(1, N_UAV + 1)))
    assert all(port_is_free(p) for p in plan.bound_ports())
    # Each child stopped cleanly: its statistics written and its tlog flushed.
    for name in pids:
        st = json.loads((tmp_path / f"{name}.stats.json").read_text())
        assert st["exit_reason"] == "SIGTERM", name
        assert (tmp_path / f"{name}.tlog").stat().st_size > 0
    # The summary so far holds every process's exit code and statistics, as a finished run's does.
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["sitl"]["complete"] is False and s["sitl"]["stopped"] == "SIGTERM"
    assert s["sitl"]["base_port"] == base and "frame_lateness_ms" in s["sitl"]  # the simulator's figures too
    assert set(s["processes"]) == set(pids)
    for name, row in s["processes"].items():
        assert row["exit_code"] == 0 and row["pid"] == pids[name] and row["packets_in"] > 0, name


def test_dead_child_is_reported_and_the_rest_stopped(tmp_path):
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 61)
    launcher, stderr, pids = _mission_with(tmp_path, base, lambda pids: os.kill(pids["uav_agent.2"], signal.SIGKILL),
                                           "--duration", "600", "--speedup", "2", "--no-forward", "--no-figures",
                                           "--quiet", timeout=30)
    assert launcher.returncode == 1
    assert "uav_agent.2 exited with signal SIGKILL" in stderr
    assert "agent of UAV 2" in stderr  # the tail of its log
    assert not any(pid_alive(p) for p in pids.values())
    # The summary names every process with its exit code (the killed one's signal as a negative code,
    # as on success) and the statistics each of the others wrote.
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["sitl"]["complete"] is False and s["success"] is not True
    # nor the agents' figures: no failure so far is not a success (they said true; QA)
    assert s["agents"]["success"] is not True
    assert all(v["success"] is not True for v in s["agents"]["per_uav"].values())
    assert s["sitl"]["stopped"] == "uav_agent.2 exited with signal SIGKILL"  # (was cut after "last lines of")
    assert set(s["processes"]) == set(pids)
    assert s["processes"]["uav_agent.2"] == {"exit_code": -signal.SIGKILL}  # killed: no statistics
    for name in ("sim_bridge", "gcs", "uav_agent.1"):
        row = s["processes"][name]
        assert row["exit_code"] == 0 and row["pid"] == pids[name] and row["cpu_s"] > 0, name
    assert s["rejected"]["agent1"] is not None and "achieved_speedup" in s["sitl"]
    assert set(s["rejected"]) == {"sim", "gcs", "agent1"}  # the killed agent left none (was "agentNone")


def test_services_report_a_silent_simulator_and_recover(tmp_path):
    """SIGSTOP the simulator: after 3 s wall the agents and the gcs warn and go MAV_STATE_CRITICAL, keep
    running, and become ACTIVE again when it resumes; the mission then completes."""
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 29)
    launcher = _launch(tmp_path, base, "--duration", "12", "--speedup", "4", "--no-forward", "--no-figures",
                       "--quiet")
    states: dict[str, set] = {}
    try:
        _wait_clock(tmp_path, launcher)
        pids = json.loads((tmp_path / "processes.json").read_text())["children"]
        os.kill(pids["sim_bridge"], signal.SIGSTOP)
        t_end = time.monotonic() + 4.5
        while time.monotonic() < t_end:
            for name in pids:
                try:
                    states.setdefault(name, set()).add(
                        json.loads((tmp_path / f"{name}.status.json").read_text())["mav_state"])
                except (OSError, ValueError, KeyError):
                    pass
            time.sleep(0.1)
        assert all(pid_alive(p) for p in pids.values())
        os.kill(pids["sim_bridge"], signal.SIGCONT)
        _out, err = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            os.kill(pids["sim_bridge"], signal.SIGCONT)
            launcher.kill()
    assert launcher.returncode == 0, err
    for name in ("gcs", *(f"uav_agent.{n}" for n in range(1, N_UAV + 1))):
        assert svc.MAV_STATE_CRITICAL in states[name], name
        log = (tmp_path / f"{name}.log").read_text()
        assert "MAV_STATE_CRITICAL" in log and "heard again" in log, name
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["sitl"]["complete"] is True
    # Resumed, the simulator restarts its schedule instead of running the missed frames back to back
    # (which the agents could not follow: 22 missed periods after an 8 s stop, before; QA).
    assert summary["sitl"]["deadline"]["stalls"] == 1 and summary["sitl"]["deadline"]["stall_wall_s"] > 3.0
    assert "behind its schedule" in (tmp_path / "sim_bridge.log").read_text()
    sim = json.loads((tmp_path / "sim_bridge.stats.json").read_text())
    assert all(c["missed_periods"] == 0 for c in sim["deadline"]["commands"].values()), sim["deadline"]


def test_a_resumed_agent_reads_its_backlog_before_calling_its_vehicle_silent(tmp_path):
    """SIGSTOP an agent, SIGCONT it: its vehicle's frames wait in its socket, so it reads them before it judges
    the silence (it warned "no message from vehicle" and "heard again" 0.1 s later; QA)."""
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 31)

    def stop_and_resume(pids):
        os.kill(pids["uav_agent.1"], signal.SIGSTOP)
        time.sleep(4.0)  # longer than --peer-timeout (3 s)
        os.kill(pids["uav_agent.1"], signal.SIGCONT)

    launcher, err, _pids = _mission_with(tmp_path, base, stop_and_resume, "--duration", "12", "--speedup", "2",
                                         "--no-forward", "--no-figures", "--quiet")
    assert launcher.returncode == 0, err
    log = (tmp_path / "uav_agent.1.log").read_text()
    assert "no message from vehicle" not in log and "heard again" not in log, log[-2000:]


def test_a_service_stops_cleanly_on_sigint(tmp_path):
    """A lone gcs (no peers yet): SIGINT flushes its tlog, writes its statistics, frees its ports, exits 0."""
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 71)
    p = subprocess.Popen([sys.executable, "-m", "gcs", SCENARIO, "--base-port", str(base), "--no-forward",
                          "--tlog", str(tmp_path / "g.tlog"), "--stats", str(tmp_path / "g.json"),
                          "--status", str(tmp_path / "g.status")], stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 30
        while not (tmp_path / "g.status").exists() and time.monotonic() < t_end:
            time.sleep(0.05)
        assert not port_is_free(base) and not port_is_free(base + svc.MONITOR_OFFSET)
        p.send_signal(signal.SIGINT)
        _out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    st = json.loads((tmp_path / "g.json").read_text())
    assert st["exit_reason"] == "SIGINT" and st["peak_rss_mb"] > 0 and st["cpu_s"] > 0
    assert json.loads((tmp_path / "g.status").read_text())["state"] == "stopped"
    assert (tmp_path / "g.tlog").exists() and "port plan (base" in err
    assert port_is_free(base) and port_is_free(base + svc.MONITOR_OFFSET)


def test_a_stopped_run_whose_gcs_left_no_summary_still_has_one(tmp_path):
    """The gcs killed: the launcher writes what it knows, every process's exit code and statistics."""
    from missions.sitl import _write_stopped_summary, plan_children

    s = load_scenario(SCENARIO)
    children = plan_children(SCENARIO, N_UAV, tmp_path, base_port=21000, speedup=2.0, seed=None, duration=None,
                             forward=None, log_level="INFO")
    for c, code in zip(children, (0, -signal.SIGKILL, 0, 0)):
        c.proc, c.returncode = object(), code  # as if started, then reaped  # type: ignore[assignment]
    (tmp_path / "sim_bridge.stats.json").write_text(json.dumps({"pid": 11, "cpu_s": 1.5, "frame_lateness_ms": {}}))
    (tmp_path / "uav_agent.1.stats.json").write_text(json.dumps({"pid": 13, "uav_id": 1, "planner_s": [0.01]}))
    _write_stopped_summary(tmp_path, children, s, 21000, 2.0, time.monotonic(), lambda _m: None,
                           "gcs exited with signal SIGKILL")
    m = json.loads((tmp_path / "summary.json").read_text())
    assert (m["scenario"], m["seed"], m["success"]) == (s.name, s.mission.seed, None)
    assert m["sitl"]["complete"] is False and m["sitl"]["stopped"] == "gcs exited with signal SIGKILL"
    assert m["processes"] == {"sim_bridge": {"pid": 11, "exit_code": 0, "cpu_s": 1.5},
                              "gcs": {"exit_code": -signal.SIGKILL},
                              "uav_agent.1": {"pid": 13, "exit_code": 0}, "uav_agent.2": {"exit_code": 0}}
    assert m["planner_ms"]["median"] == pytest.approx(10.0)


def test_a_run_stopped_after_the_gcs_summed_up_a_whole_mission_is_incomplete(tmp_path):
    """With --restart, a child dead at the end (its restart not yet due) stops the launcher (exit 1) after
    the gcs wrote the summary of a whole mission: it said success, complete, for the agents too (QA)."""
    from missions.sitl import _write_stopped_summary, plan_children

    s = load_scenario(SCENARIO)
    children = plan_children(SCENARIO, N_UAV, tmp_path, base_port=21000, speedup=2.0, seed=None, duration=None,
                             forward=None, log_level="INFO")
    for c, code in zip(children, (0, 0, 0, -signal.SIGKILL)):
        c.proc, c.returncode = object(), code  # type: ignore[assignment]
    whole = {"scenario": s.name, "seed": s.mission.seed, "success": True, "sitl": {"complete": True},
             "agents": {"success": True, "per_uav": {"1": {"success": True}, "2": {"success": False}}}}
    (tmp_path / "summary.json").write_text(json.dumps(whole))
    _write_stopped_summary(tmp_path, children, s, 21000, 2.0, time.monotonic(), lambda _m: None,
                           "uav_agent.2 exited with signal SIGKILL")
    m = json.loads((tmp_path / "summary.json").read_text())
    assert m["success"] is None and m["sitl"]["complete"] is False
    assert m["agents"]["success"] is None and m["agents"]["per_uav"] == {"1": {"success": None},
                                                                          "2": {"success": False}}
    assert m["sitl"]["stopped"] == "uav_agent.2 exited with signal SIGKILL"
    # a mission that ran its course, a service only late to leave: the gcs's word stands
    (tmp_path / "summary.json").write_text(json.dumps(whole))
    _write_stopped_summary(tmp_path, children, s, 21000, 2.0, time.monotonic(), lambda _m: None,
                           "services still running", ran_its_course=True)
    m = json.loads((tmp_path / "summary.json").read_text())
    assert m["success"] is True and m["sitl"]["complete"] is True and m["agents"]["success"] is True


def _service_classes():
    from gcs.__main__ import GcsService, build_parser as gcs_parser
    from sim_bridge.__main__ import SimService, build_parser as sim_parser
    from uav_agent.__main__ import AgentService, build_parser as agent_parser

    return {"gcs": (GcsService, gcs_parser()), "sim_bridge": (SimService, sim_parser()),
            "uav_agent": (AgentService, agent_parser())}


def test_every_output_path_of_every_service_is_checked_at_start(tmp_path):
    """Each FILE or DIR option of a service but the signing key (an input) is one of its checked outputs."""
    for name, (cls, parser) in _service_classes().items():
        flags = [a.option_strings[-1] for a in parser._actions if a.metavar in ("FILE", "DIR")]
        outputs = [f for f in flags if f != "--signing-key"]
        assert {"--tlog", "--stats", "--status"} <= set(outputs), name
        argv = [SCENARIO, *(["--id", "1"] if name == "uav_agent" else [])]
        for f in outputs:
            argv += [f, str(tmp_path / f.strip("-"))]
        service = object.__new__(cls)  # output_paths reads the arguments only
        service.args = parser.parse_args(argv)
        checked = service.output_paths()
        assert sorted(o.flag for o in checked) == sorted(outputs), name
        assert all(svc.output_refusal(o) is None for o in checked), name


@pytest.mark.parametrize("module, flag", [("gcs", "--out"), ("gcs", "--stats"), ("gcs", "--journal"),
                                          ("sim_bridge", "--status"), ("sim_bridge", "--trace"),
                                          ("uav_agent", "--stats")])
def test_a_service_refuses_an_output_under_a_file_at_start(tmp_path, module, flag):
    """An output no file can be made in (here: a folder under a regular file) is one line and exit code 2
    before the mission, not an error after it (the gcs used to fly the whole mission with a bad --out)."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 109)
    argv = [sys.executable, "-m", module, SCENARIO, "--base-port", str(base), flag, str(blocker / "x" / "y")]
    if module == "uav_agent":
        argv += ["--id", "1"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0] and "Not a directory" in lines[0], lines
    assert lines[0].startswith(f"{module}: error: ")


def test_output_refusal_says_why_in_one_line(tmp_path):
    (tmp_path / "f").write_text("")
    (tmp_path / "d").mkdir()
    o = svc.OutputPath
    assert svc.output_refusal(o("--out", str(tmp_path / "new" / "dir"), svc.OUTPUT_DIR)) is None
    assert (tmp_path / "new" / "dir").is_dir()  # created, as the run would
    assert svc.output_refusal(o("--stats", str(tmp_path / "a" / "s.json"), svc.OUTPUT_WHOLE)) is None
    assert svc.output_refusal(o("--tlog", "/dev/full", svc.OUTPUT_RECORD)) is None  # opened in place
    why = svc.output_refusal(o("--out", str(tmp_path / "f"), svc.OUTPUT_DIR))  # a file where the folder goes
    assert why == f"cannot use the --out directory {tmp_path / 'f'}: Not a directory"
    assert "Is a directory" in svc.output_refusal(o("--status", str(tmp_path / "d"), svc.OUTPUT_WHOLE))
    why = svc.output_refusal(o("--journal", str(tmp_path / "f" / "x" / "j.csv"), svc.OUTPUT_RECORD))
    assert why == f"cannot open the --journal file {tmp_path / 'f' / 'x' / 'j.csv'}: Not a directory"
    why = svc.output_refusal(o("--stats", str(tmp_path / "f" / "s.json"), svc.OUTPUT_WHOLE))
    assert why == f"cannot write the --stats file {tmp_path / 'f' / 's.json'}: Not a directory"


def test_every_service_explains_itself():
    for mod, words in (("sim_bridge", "--speedup"), ("uav_agent", "--id"), ("gcs", "--forward"),
                       ("missions.sitl", "--base-port")):
        r = subprocess.run([sys.executable, "-m", mod, "--help"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and words in r.stdout and "--log-level" in r.stdout, mod


def test_startup_timeout_names_who_is_missing(tmp_path):
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 83)
    r = subprocess.run([sys.executable, "-m", "missions.sitl", SCENARIO, "--out", str(tmp_path), "--base-port",
                        str(base), "--startup-timeout", "0.2", "--no-forward", "--quiet"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "not up after 0.2 s" in r.stderr
    assert all(name in r.stderr for name in ("sim_bridge", "gcs", "uav_agent.1", "uav_agent.2"))
    plan = svc.PortPlan(base, tuple(range(1, N_UAV + 1)))
    assert all(port_is_free(p) for p in plan.bound_ports())


def test_launcher_refuses_a_port_in_use(tmp_path):
    from cotrack.mavlink.transport import UdpListener

    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 97)
    blocker = UdpListener(base + 2)
    try:
        r = subprocess.run([sys.executable, "-m", "missions.sitl", SCENARIO, "--out", str(tmp_path),
                            "--base-port", str(base), "--quiet"], capture_output=True, text=True, timeout=60)
    finally:
        blocker.close()
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and str(base + 2) in r.stderr


def test_an_agent_started_with_another_seed_than_the_simulator_stops_saying_so(tmp_path):
    """Started by hand with another seed, an agent would fly a different mission beside the others: the
    simulator announces its configuration (STATUSTEXT, 1 Hz), and the agent stops, exit 2, naming both."""
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 103)
    common = ["--base-port", str(base), "--duration", "5", "--log-level", "INFO"]
    sim = subprocess.Popen([sys.executable, "-m", "sim_bridge", SCENARIO, *common], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        agent = subprocess.run([sys.executable, "-m", "uav_agent", SCENARIO, *common, "--id", "1", "--seed", "8"],
                               capture_output=True, text=True, timeout=60)
    finally:
        sim.terminate()
        sim.communicate(timeout=30)
    assert agent.returncode == 2, agent.stderr
    line = next(ln for ln in agent.stderr.splitlines() if "another configuration" in ln)
    sim_cfg = load_scenario(SCENARIO, {"mission.duration_s": 5.0})
    assert f"config {svc.config_id(sim_cfg)}" in line and "ERROR" in line
    assert f"this service's {svc.config_id(load_scenario(SCENARIO, {'mission.duration_s': 5.0, 'mission.seed': 8}))}" in line


def test_the_clock_does_not_start_with_a_service_that_refuses_the_simulators_configuration(tmp_path):
    """Every service of one SITL but agent 2 (another seed): the simulator used to start its clock as soon as
    agent 2 heartbeated STANDBY, agent 2 then left, and its vehicle flew the failsafe orbit in a mission the
    gcs called a success (QA). A service reports ready only once the announced configuration is its own."""
    base = svc.free_base_port(N_UAV, start=os.getpid() * 7919 + 109)
    common = ["--base-port", str(base), "--duration", "5", "--log-level", "INFO"]
    procs = {name: subprocess.Popen([sys.executable, "-m", module, SCENARIO, *common, *extra],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for name, module, extra in (("sim", "sim_bridge", []), ("gcs", "gcs", ["--no-forward"]),
                                         ("agent1", "uav_agent", ["--id", "1"]),
                                         ("agent2", "uav_agent", ["--id", "2", "--seed", "5"]))}
    try:
        assert procs["agent2"].wait(timeout=60) == 2
        time.sleep(2.0)  # what the simulator does once agent 2 has gone
    finally:
        for p in procs.values():
            p.terminate()
        logs = {name: p.communicate(timeout=30)[1] for name, p in procs.items()}
    assert "another configuration" in logs["agent2"], logs["agent2"]
    assert "all peers ready" not in logs["sim"] and "INFO mission clock started" not in logs["sim"], logs["sim"]
    assert "before the mission clock started" in logs["sim"]


# ------------------------------------------------------------------ pure helpers


def test_port_plan():
    plan = svc.PortPlan(14600, (1, 2, 3))
    assert (plan.radio, plan.vehicle(3), plan.monitor) == (14600, 14603, 14699)
    assert plan.bound_ports() == [14600, 14601, 14602, 14603, 14699]
    text = "\n".join(plan.lines())
    assert "udpout:127.0.0.1:14602" in text and "14550" in text
    with pytest.raises(ValueError):
        svc.PortPlan(14600, (99,))  # would take the monitor's port
    with pytest.raises(ValueError):
        svc.PortPlan(65500, (1,))
    assert svc.parse_hostport("10.0.0.2:14551") == ("10.0.0.2", 14551)
    assert svc.parse_hostport("14551") == ("127.0.0.1", 14551)
    with pytest.raises(ValueError):
        svc.parse_hostport("host:port")
    for bad in ("nosuchhost.invalid:14550", "999.1.1.1:5"):  # every forward would fail, unsaid
        with pytest.raises(ValueError, match="cannot resolve the host"):
            svc.parse_hostport(bad)


def test_free_base_port_block_is_free():
    from cotrack.mavlink.transport import UdpListener

    b = svc.free_base_port(3, start=11)
    assert all(port_is_free(p) for p in (b, b + 1, b + 2, b + 3, b + 99))
    blocker = UdpListener(b + 2)  # a taken port moves the choice to another block
    try:
        b2 = svc.free_base_port(3, start=11)
        assert b2 != b and b2 % 100 == b % 100
    finally:
        blocker.close()


class _Msg:
    def __init__(self, **f):
        self.__dict__.update(f)


def test_stamp_clock_ticks_every_frame_in_order_even_with_a_backlog():
    clock = svc.StampClock()
    ticks = []
    # A backlog of three frames drained at once: 0.0 (two messages), 0.1, 0.2.
    for m in (_Msg(time_boot_ms=0), _Msg(time_usec=0), _Msg(time_boot_ms=100), _Msg(), _Msg(time_usec=200000)):
        due = clock.observe(m)
        if due is not None:
            ticks.append(due)
            clock.ticked = due
    due = clock.due()
    ticks.append(due)
    clock.ticked = due
    assert ticks == [0.0, 0.1, 0.2]
    assert clock.due() is None
    assert clock.observe(_Msg(time_boot_ms=150)) is None and clock.now == 0.2  # late message: now kept
    assert svc.sim_stamp(_Msg(time_usec=300000)) == svc.sim_stamp(_Msg(time_boot_ms=300)) == 0.3


def test_stamp_clock_counts_a_simulator_that_started_again_and_the_service_says_so_once(caplog):
    """A late message is normal; stamps a second or more behind now are a simulator started again at
    t = 0: the clock keeps its time, counts them, and the service logs one warning."""
    import logging

    clock = svc.StampClock()
    log = logging.getLogger("test.rewind")
    for t_ms in (0, 100, 6800, 6700):  # 6.7 s after 6.8 s: late, not a rewind
        clock.observe(_Msg(time_boot_ms=t_ms))
    assert clock.rewinds == 0 and clock.now == 6.8
    with caplog.at_level(logging.WARNING, logger="test.rewind"):
        for t_ms in (0, 100, 200):
            before = clock.rewinds
            clock.observe(_Msg(time_boot_ms=t_ms))
            svc.warn_rewind(clock, before, log)
    assert clock.rewinds == 3 and clock.rewound_to == 0.0 and clock.now == 6.8
    warnings = [r.getMessage() for r in caplog.records if r.name == "test.rewind"]
    assert len(warnings) == 1 and "went back from t=6.8 s to t=0.0 s" in warnings[0]


def test_the_simulator_has_no_append_option():
    """sim_bridge owns the clock: started again it would start the mission again, so it cannot resume."""
    from sim_bridge.__main__ import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--append"])


def test_merge_summary_fills_the_other_processes_figures():
    gcs = {"planner_ms": {"median": None, "p95": None}, "failsafe_entries": None,
           "rejected": {"sim": {}, "gcs": {"x": 1}}, "component_s": {"routing": 0.5}, "sitl": {"complete": True}}
    rng = np.random.default_rng(7)
    samples = [rng.uniform(0.001, 0.02, 40), rng.uniform(0.001, 0.02, 30)]
    stats = {
        "sim_bridge": {"failsafe_entries": 2, "busy_s": 1.5, "core": {"rejected": {"nan": 3}}, "pid": 1,
                       "achieved_speedup": 7.9},
        "uav_agent.1": {"uav_id": 1, "planner_s": list(samples[0]), "busy_s": 2.0, "core": {"rejected": {}}},
        "uav_agent.2": {"uav_id": 2, "planner_s": list(samples[1]), "busy_s": 1.0, "core": {"rejected": {"a": 1}}},
        "gcs": {"pid": 4},
    }
    m = merge_summary(gcs, stats, exit_codes={"sim_bridge": 0}, wall_s=12.3456)
    allms = np.concatenate(samples) * 1e3
    assert m["planner_ms"]["median"] == pytest.approx(np.median(allms))
    assert m["planner_ms"]["p95"] == pytest.approx(np.percentile(allms, 95))
    assert m["failsafe_entries"] == 2
    assert m["rejected"] == {"sim": {"nan": 3}, "gcs": {"x": 1}, "agent1": {}, "agent2": {"a": 1}}
    assert m["component_s"]["planning"] == pytest.approx(allms.sum() / 1e3, abs=1e-6)
    assert m["component_s"]["estimation"] == pytest.approx(3.0 - allms.sum() / 1e3, abs=1e-6)
    assert m["component_s"]["sim"] == 1.5 and m["component_s"]["routing"] == 0.5
    assert m["processes"]["sim_bridge"]["exit_code"] == 0 and m["wall_s"] == 12.346
    # An agent planning on its thread splits its ticks itself (their time less inline planning and
    # the waits for the thread): its estimation_s is taken as it is, not less the thread's planning.
    stats["uav_agent.1"]["estimation_s"] = 1.9
    m = merge_summary(gcs, stats)
    assert m["component_s"]["estimation"] == pytest.approx(1.9 + 1.0 - samples[1].sum(), abs=1e-6)


def test_sustained_speedup_stops_at_the_first_failure():
    def runs(*pairs):
        return [{"speedup": sp, "keeps_up": ok} for sp, ok in pairs]
    # a pass above a failure (noise near the limit) is reported, not counted
    assert sustained_speedup(runs((2, True), (6, True), (7, False), (9, True), (10, False))) == (6, [9])
    assert sustained_speedup(runs((10, False), (2, True), (4, True))) == (4, [])  # any order
    assert sustained_speedup(runs((2, False), (4, True))) == (None, [4])
    assert sustained_speedup(runs((2, True), (4, True))) == (4, [])
    assert sustained_speedup([]) == (None, [])


def test_repeated_parameter_list_requests_are_answered_once_per_half_second(monkeypatch):
    """Each PARAM_REQUEST_LIST costs a parameter table: a flood of them (14,000 in three datagrams) stalled the
    mission clock by 4 s. One per sender and vehicle per PARAM_LIST_REPEAT_S of wall time is answered."""
    from types import SimpleNamespace

    import sim_bridge.__main__ as sim_main

    clock = [100.0]
    monkeypatch.setattr(sim_main.time, "monotonic", lambda: clock[0])
    fake = SimpleNamespace(_param_lists={})
    due = functools.partial(sim_main.SimService._param_list_due, fake)
    gs, other = ("127.0.0.1", 5000), ("127.0.0.1", 5001)
    assert due(gs, 1) and not due(gs, 1) and not due(gs, 1)  # the flood: the first only
    assert due(gs, 2) and due(other, 1)                       # another vehicle, another sender
    assert due(gs, 0, 1) and due(gs, 0, 2) and not due(gs, 0, 2)  # a broadcast the gcs relays to each port
    clock[0] += sim_main.PARAM_LIST_REPEAT_S
    assert due(gs, 1)                                         # a ground station's retry, later


def test_failsafe_lines_are_rate_limited_and_the_final_state_is_always_said(monkeypatch, caplog):
    """FS_CMD_TMO below the agents' command interval flips the failsafe twice a second (83 lines in 40 s): one
    line per vehicle and FAILSAFE_LOG_S, the changes between counted, and at the end the state in force
    whenever the last line said otherwise (it could end on "commanded again" while the vehicle orbited)."""
    import logging
    from types import SimpleNamespace

    import sim_bridge.__main__ as sim_main

    clock = [0.0]
    monkeypatch.setattr(sim_main.time, "monotonic", lambda: clock[0])
    core = SimpleNamespace(failsafe=np.array([False]), params=[{"FS_CMD_TMO": 0.1}])
    fake = SimpleNamespace(uav_ids=[1], core=core, now=0.0, log=logging.getLogger("test.sim"), _failsafe_said={},
                           _failsafe_times={})
    change = functools.partial(sim_main.SimService._failsafe_change, fake)
    caplog.set_level(logging.INFO, logger="test.sim")
    for t, on in ((0.0, True), (0.5, False), (1.0, True), (1.5, False), (2.0, True)):
        clock[0], fake.now, core.failsafe[0] = t, t, on
        change(0)
    # an entry and its exit are both said, however close; flapping after them is counted
    assert [r.getMessage() for r in caplog.records] == [
        "vehicle 1: no command for 0.1 s: failsafe orbit at t=0.0 s",
        "vehicle 1: commanded again, failsafe orbit left at t=0.5 s"]
    change(0, final=True)  # the end: in the orbit, though the last line said it left it
    assert caplog.records[-1].getMessage() == \
        "vehicle 1: no command for 0.1 s: failsafe orbit at t=2.0 s (3 changes not logged before)"
    change(0, final=True)  # said already: nothing more
    clock[0] = fake.now = 3.0
    core.failsafe[0] = False
    change(0)  # flapping, within 5 s of the last line: counted only
    assert len(caplog.records) == 3
    change(0, final=True)
    assert caplog.records[-1].getMessage() == \
        "vehicle 1: commanded again, failsafe orbit left at t=3.0 s (1 change not logged before)"
    clock[0] = fake.now = 30.0  # quiet for long: the next entry and exit are said again
    for t, on in ((30.0, True), (31.0, False)):
        clock[0], fake.now, core.failsafe[0] = t, t, on
        change(0)
    assert [r.getMessage() for r in caplog.records[-2:]] == [
        "vehicle 1: no command for 0.1 s: failsafe orbit at t=30.0 s",
        "vehicle 1: commanded again, failsafe orbit left at t=31.0 s"]


def test_a_dead_childs_reason_is_its_latest_runs_stop_not_its_first_error(tmp_path):
    """The launcher's first line names why the child stopped: its `...: stopping` line, else a start-up
    refusal, else its traceback's exception, else its last ERROR; from its latest run only (a restart appends
    to the log), and never for a signal (review, session 14: a planner failure it flew on was named)."""
    from missions.sitl import Child, _death_report

    c = Child("uav_agent.1", [], tmp_path)
    c.log.write_text("10:00:00.000 uav_agent.1 ERROR old run: stopping\n")
    c.log_start = c.log.stat().st_size  # as start(append=True) records it
    with c.log.open("a") as f:
        f.write("10:00:01.000 uav_agent.1 ERROR planner failed; flying candidate 0\n"
                "Traceback (most recent call last):\n  File \"x.py\", line 1, in f\nValueError: boom\n"
                "10:00:02.000 uav_agent.1 ERROR cannot write /x.tlog: No space left on device: stopping\n"
                "10:00:02.001 uav_agent.1 ERROR cannot write the statistics /x.stats.json\n")
    assert c.exit_reason() == "cannot write /x.tlog: No space left on device"
    c.returncode = 1
    first = _death_report(c, "").splitlines()[0]
    assert first.startswith("uav_agent.1 exited with code 1 (cannot write /x.tlog: No space left on device); "
                            "last lines of ")
    c.returncode = -9
    assert "(" not in _death_report(c, "").splitlines()[0].split("; last lines of")[0]  # a signal: no reason

    c.log.write_text("uav_agent: error: UDP port 14601 on 127.0.0.1 is already in use\n")
    c.log_start = 0
    assert c.exit_reason() == "UDP port 14601 on 127.0.0.1 is already in use"
    c.log.write_text("10:00:00.000 uav_agent.1 ERROR uav_agent.1 failed\nTraceback (most recent call last):\n"
                     "  File \"x.py\", line 1, in f\nKeyError: 'x'\n")
    assert c.exit_reason() == "KeyError: 'x'"
    c.log.write_text("10:00:00.000 uav_agent.1 INFO fine\n")
    assert c.exit_reason() is None
