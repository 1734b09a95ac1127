"""Real MAVProxy against the multi-process SITL (``python -m missions.sitl``).

MAVProxy (the test extra's ``mavproxy.py``, ArduPilot dialect, driven
through its stdin as an operator would type) connects straight to vehicle
1's port ``B + 1``. It must detect the vehicle and its mode from the
HEARTBEAT, show its position, switch it to LOITER with ``mode loiter`` and
back to GUIDED with ``mode guided``.
Two independent common-dialect pymavlink clients on ``B + 1`` and ``B + 2``
(targets set explicitly) check what MAVProxy printed: its
GLOBAL_POSITION_INT is the very message the vehicle sent, vehicle 1's
HEARTBEAT reports custom mode 12 (LOITER) after the command, and vehicle 2
stays in GUIDED (15). Everything is bounded by one deadline and every
process group started here is stopped in a ``finally``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import load_scenario
from cotrack.worldgen import initial_conditions
from cotrack import service as svc
from missions.sitl import pid_alive

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = "demo"
SPEEDUP = 2.0
DURATION = 80.0  # 40 s of wall time after the clock starts: the test stops the SITL long before
DEADLINE_S = 55.0
GUIDED, LOITER = 15, 12
CLIENT_SYSID = 246  # clear of the services (1..99, 101..199, 200, 210) and MAVProxy's 255


def _mavproxy() -> list[str]:
    """The test extra's ``mavproxy.py``, run with this interpreter."""
    here = Path(sys.executable).parent / "mavproxy.py"
    path = here if here.exists() else shutil.which("mavproxy.py")
    assert path, "mavproxy.py not found: install the test extra (pip install '.[test]')"
    return [sys.executable, str(path)]


class _Output:
    """MAVProxy's merged stdout/stderr, read by a thread; its prompt ("GUIDED> ") ends no line."""

    def __init__(self, stream) -> None:
        self.text = ""
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for chunk in iter(lambda: stream.read1(4096), b""):
            with self._lock:
                self.text += chunk.decode("utf-8", "replace")

    def since(self, pos: int) -> str:
        with self._lock:
            return self.text[pos:]


class _Clients:
    """Common-dialect pymavlink clients on the vehicle ports, pumped while the test waits."""

    def __init__(self, base: int, uavs: list[int]) -> None:
        from pymavlink import mavutil

        self.conns = {}
        for n in uavs:
            c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{base + n}", dialect="common",
                                           source_system=CLIENT_SYSID)
            c.target_system, c.target_component = n, 1  # never locked onto another system
            self.conns[n] = c
        self.heartbeats: dict[int, list[tuple[float, int]]] = {n: [] for n in uavs}  # (wall time, custom_mode)
        self.positions: dict[int, dict[int, object]] = {n: {} for n in uavs}  # time_boot_ms -> message
        self._next_hb = 0.0

    def pump(self) -> None:
        t = time.monotonic()
        if t >= self._next_hb:  # the vehicle port sends to the peers it has heard
            for c in self.conns.values():
                c.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            self._next_hb = t + 1.0
        for n, c in self.conns.items():
            while (m := c.recv_match(blocking=False)) is not None:
                if m.get_srcSystem() != n:
                    continue
                if m.get_type() == "HEARTBEAT":
                    self.heartbeats[n].append((time.monotonic(), int(m.custom_mode)))
                elif m.get_type() == "GLOBAL_POSITION_INT":
                    self.positions[n][int(m.time_boot_ms)] = m

    def close(self) -> None:
        for c in self.conns.values():
            c.close()


def _stop_group(proc: subprocess.Popen | None, grace: float) -> None:
    """SIGTERM the process group we started, SIGKILL after ``grace`` seconds; reap."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def test_mavproxy_sees_the_vehicle_and_switches_it_to_loiter(tmp_path):
    import pymap3d

    t_end = time.monotonic() + DEADLINE_S
    s = load_scenario(SCENARIO)
    uavs = list(range(1, s.uavs.count + 1))
    base = svc.free_base_port(len(uavs))
    out = tmp_path / "sitl"
    launcher = mavproxy = clients = out_mp = None
    children: dict[str, int] = {}

    def left() -> float:
        r = t_end - time.monotonic()
        assert r > 0, "test deadline passed"
        return r

    def wait(cond, what: str, timeout: float):
        stop = time.monotonic() + min(timeout, left())
        while time.monotonic() < stop:
            clients.pump()
            v = cond()
            if v:
                return v
            assert launcher.poll() is None, f"the SITL launcher exited ({launcher.returncode}): {what}"
            time.sleep(0.05)
        said = out_mp.since(0)[-3000:] if out_mp is not None else "(not started)"
        raise AssertionError(f"timed out waiting for {what}; MAVProxy said:\n{said}")

    try:
        with open(tmp_path / "launcher.log", "wb") as log:
            launcher = subprocess.Popen(
                [sys.executable, "-m", "missions.sitl", SCENARIO, "--speedup", str(SPEEDUP), "--duration",
                 str(DURATION), "--base-port", str(base), "--out", str(out), "--no-forward", "--no-figures",
                 "--log-level", "INFO", "--quiet"],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)
        clients = _Clients(base, uavs)

        def clock_started():
            try:
                return json.loads((out / "sim_bridge.status.json").read_text()).get("clock_started")
            except (OSError, ValueError):
                return False

        stop = time.monotonic() + 30
        while not clock_started():
            assert launcher.poll() is None, (tmp_path / "launcher.log").read_text()
            assert time.monotonic() < stop, "the SITL's mission clock did not start in 30 s"
            clients.pump()
            time.sleep(0.05)
        children = json.loads((out / "processes.json").read_text())["children"]

        env = dict(os.environ, MAVLINK20="1")
        mavproxy = subprocess.Popen(
            [*_mavproxy(), "--master", f"udpout:127.0.0.1:{base + 1}", "--target-system", "1",
             "--target-component", "1", "--no-state"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path, env=env,
            start_new_session=True)
        out_mp = _Output(mavproxy.stdout)

        def say(line: str) -> int:
            pos = len(out_mp.since(0))
            mavproxy.stdin.write(line.encode() + b"\n")
            mavproxy.stdin.flush()
            return pos

        def printed(pattern: str, pos: int = 0):
            return re.search(pattern, out_mp.since(pos))

        # 1. MAVProxy detects vehicle 1 and reads its mode from the HEARTBEAT (ArduPlane numbering).
        wait(lambda: printed(r"Detected vehicle 1:1|online system 1"), "MAVProxy to detect vehicle 1", 25)
        wait(lambda: printed(r"Mode GUIDED"), "MAVProxy to show mode GUIDED", 10)

        # 2. Its position: the GLOBAL_POSITION_INT MAVProxy holds is the one the vehicle sent.  `status`
        # prints only messages MAVProxy has received, and right after the first HEARTBEAT it may have none
        # yet (seen 1 run in 3): ask again every second, as an operator would.
        pattern = (r"GLOBAL_POSITION_INT \{time_boot_ms : (\d+), lat : (-?\d+), lon : (-?\d+), "
                   r"alt : (-?\d+), relative_alt : (-?\d+)")
        pos = say("status GLOBAL_POSITION_INT")
        asked = [time.monotonic()]

        def position_status():
            if time.monotonic() - asked[-1] >= 1.0:
                say("status GLOBAL_POSITION_INT")
                asked.append(time.monotonic())
            return printed(pattern, pos)

        m = wait(position_status, "the position status", 10)
        t_ms, lat, lon, _alt, rel = (int(g) for g in m.groups())
        ref = wait(lambda: clients.positions[1].get(t_ms), f"the client's GLOBAL_POSITION_INT at {t_ms} ms", 5)
        assert (ref.lat, ref.lon, ref.relative_alt) == (lat, lon, rel)
        # In the scenario's frame: inside the keep-in box, at UAV 1's altitude (constant, eq 1-5 model).
        o = s.origin
        n, e, _d = pymap3d.geodetic2ned(lat / 1e7, lon / 1e7, o.altitude_m + rel / 1e3, o.latitude_deg,
                                        o.longitude_deg, o.altitude_m)
        n_lo, n_hi, e_lo, e_hi = s.keep_in_box()
        assert n_lo - 1 <= n <= n_hi + 1 and e_lo - 1 <= e <= e_hi + 1, (n, e)
        assert rel / 1e3 == pytest.approx(float(initial_conditions(s).uavs.alt[0]), abs=0.01)

        # 3. `mode loiter` from MAVProxy: acknowledged, shown, and vehicle 1's HEARTBEAT says LOITER (12).
        t_cmd = time.monotonic()
        pos = say("mode loiter")
        wait(lambda: printed(r"DO_SET_MODE: ACCEPTED|SET_MODE: ACCEPTED", pos), "the mode command's ACK", 10)
        wait(lambda: printed(r"Mode LOITER", pos), "MAVProxy to show mode LOITER", 10)
        wait(lambda: [c for t, c in clients.heartbeats[1] if t > t_cmd and c == LOITER],
             "vehicle 1's HEARTBEAT with custom_mode 12", 10)
        # Vehicle 2 was not addressed: still GUIDED on the heartbeats after the command.
        later = wait(lambda: [c for t, c in clients.heartbeats[2] if t > t_cmd + 1.0], "vehicle 2's heartbeat", 5)
        assert set(later) == {GUIDED}
        later1 = wait(lambda: [c for t, c in clients.heartbeats[1] if t > t_cmd + 1.0], "vehicle 1's heartbeat", 5)
        assert set(later1) == {LOITER}  # and it stays there (the agent cannot command it out of LOITER)

        # 4. `mode guided` hands it back to its agent.
        t_cmd = time.monotonic()
        pos = say("mode guided")
        wait(lambda: printed(r"Mode GUIDED", pos), "MAVProxy to show mode GUIDED again", 10)
        wait(lambda: [c for t, c in clients.heartbeats[1] if t > t_cmd and c == GUIDED],
             "vehicle 1's HEARTBEAT with custom_mode 15 again", 10)
        assert "Traceback" not in out_mp.since(0), out_mp.since(0)[-3000:]
        assert "fence breach" not in out_mp.since(0)  # no geofence, so never "breached" (SYS_STATUS health)
        assert "cotrack config" not in out_mp.since(0)  # the configuration announcement is for the agent only
        assert "vehicle 1: mode GUIDED -> LOITER at t=" in (out / "sim_bridge.log").read_text()
        wait(lambda: "vehicle 1 is back in GUIDED" in (out / "uav_agent.1.log").read_text(),
             "agent 1 to say its vehicle is back in GUIDED", 10)
        agent_log = (out / "uav_agent.1.log").read_text()  # the agent says what its vehicle flies
        assert "vehicle 1 is in LOITER at t=" in agent_log and "refuses this agent's commands" in agent_log
    finally:
        if mavproxy is not None:
            try:
                mavproxy.stdin.close()  # EOF: MAVProxy stops
            except OSError:
                pass
            try:
                mavproxy.wait(3)
            except subprocess.TimeoutExpired:
                pass
            _stop_group(mavproxy, 3)
        if clients is not None:
            clients.close()
        _stop_group(launcher, 15)  # the launcher stops its children (SIGTERM to each group, then SIGKILL)
        for name, pid in children.items():  # the children we started, should the launcher have failed to
            if pid_alive(pid):
                try:
                    os.killpg(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    assert not [name for name, pid in children.items() if pid_alive(pid)]
