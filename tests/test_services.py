"""The services' command lines and their watch of the simulator (cotrack/service.py and the three runners).

Without a SITL: the shared :class:`cotrack.service.Service` driven with made-up wall times, the parsers
themselves, and single services started alone (no simulator anywhere) on free ports of 24000-24999.
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from cotrack import service as svc
from cotrack.config import load_scenario

SCENARIO = "urban-2x3"
ROOT = Path(__file__).resolve().parent.parent


def _agent_args(*extra: str):
    from uav_agent.__main__ import build_parser

    return build_parser().parse_args([SCENARIO, "--id", "1", *extra])


@pytest.fixture
def service(request):
    """A bare Service (no socket bound) with the agent's command line plus ``request.param``."""
    s = svc.Service("probe", _agent_args(*getattr(request, "param", ())), load_scenario(SCENARIO), sysid=101,
                    compid=191, mav_type=svc.MAV_TYPE_ONBOARD_CONTROLLER)
    yield s
    s.close()


def _lines(caplog, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if text in r.getMessage()]


# ------------------------------------------------------------------ a simulator never heard


@pytest.mark.parametrize("service", [("--sim-timeout", "5")], indirect=True)
def test_a_simulator_never_heard_is_silent_since_the_start(service, caplog):
    """Nothing heard counts from the service's start (QA: a gcs or agent without a simulator said nothing
    and never left): said once after --peer-timeout (3 s), stopped at --sim-timeout (5 s), still BOOT."""
    caplog.set_level(logging.INFO)
    t0 = service.t_start
    service.watch_simulator(None, False, t0 + 2.9, "on the radio port")
    assert not _lines(caplog, "waiting for the simulator") and service.stop_reason is None
    for dt in (3.1, 3.5, 4.9):
        service.watch_simulator(None, False, t0 + dt, "on the radio port")
    said = _lines(caplog, "waiting for the simulator")
    assert said == ["waiting for the simulator (nothing heard yet on the radio port): stopping 5 s after the "
                    "start (--sim-timeout)"]
    assert service.stop_reason is None
    service.watch_simulator(None, False, t0 + 5.1, "on the radio port")
    assert service.stop_reason == svc.SIM_LOST
    assert _lines(caplog, "nothing heard from the simulator on the radio port in 5.0 s")
    assert service.mav_state == svc.MAV_STATE_BOOT  # not CRITICAL: the simulator counts that as ready
    assert svc.MAV_STATE_BOOT not in svc.READY_STATES


@pytest.mark.parametrize("service", [("--sim-timeout", "2", "--sim-start-timeout", "30")], indirect=True)
def test_a_start_timeout_gives_a_simulator_starting_beside_it_longer(service, caplog):
    """cotrack sitl starts every service beside the simulator: never heard, they wait --sim-start-timeout
    (its --startup-timeout), not S (with a short S they left before a loaded machine had started it);
    once heard, S."""
    caplog.set_level(logging.INFO)
    t0 = service.t_start
    for dt in (3.5, 10.0, 29.9):
        service.watch_simulator(None, False, t0 + dt, "on the radio port")
    assert service.stop_reason is None
    assert _lines(caplog, "waiting for the simulator") == [
        "waiting for the simulator (nothing heard yet on the radio port): stopping 30 s after the start "
        "(--sim-start-timeout)"]
    service.watch_simulator(t0 + 20.0, True, t0 + 22.1, "on the radio port")
    assert service.stop_reason == svc.SIM_LOST


@pytest.mark.parametrize("service", [("--sim-start-timeout", "4")], indirect=True)
def test_a_start_timeout_alone_bounds_the_wait_for_a_simulator_never_heard(service, caplog):
    """--sim-start-timeout without --sim-timeout was accepted and did nothing (review): it bounds the wait
    at the start; a simulator heard and then silent is waited for, as without --sim-timeout."""
    caplog.set_level(logging.INFO)
    t0 = service.t_start
    service.watch_simulator(None, False, t0 + 3.9, "on the radio port")
    assert service.stop_reason is None
    service.watch_simulator(None, False, t0 + 4.1, "on the radio port")
    assert service.stop_reason == svc.SIM_LOST
    service.stop_reason = None
    service.watch_simulator(t0 + 5.0, True, t0 + 600.0, "on the radio port")
    assert service.stop_reason is None


def test_the_launcher_gives_its_services_its_start_up_time_before_the_simulator_is_heard(tmp_path):
    from missions.sitl import plan_children

    kids = plan_children(SCENARIO, 2, tmp_path, base_port=24000, speedup=1.0, seed=None, duration=None,
                         forward=None, log_level="INFO", sim_timeout=2.0, startup_timeout=60.0)
    for c in kids[1:]:  # the gcs and the agents
        argv = " ".join(c.argv)
        assert "--sim-timeout 2.0 --sim-start-timeout 60.0" in argv, argv
    assert "--sim-timeout" not in " ".join(kids[0].argv)  # the simulator itself
    kids = plan_children(SCENARIO, 2, tmp_path, base_port=24000, speedup=1.0, seed=None, duration=None,
                         forward=None, log_level="INFO", startup_timeout=60.0)
    assert not any("--sim-start-timeout" in " ".join(c.argv) for c in kids)


def test_without_sim_timeout_a_service_waits_for_the_simulator(service, caplog):
    """The default (no --sim-timeout) is to wait for ever: said once, never stopped."""
    caplog.set_level(logging.INFO)
    for dt in (3.5, 60.0, 3600.0):
        service.watch_simulator(None, False, service.t_start + dt, "on the radio port")
    assert _lines(caplog, "waiting for the simulator") == [
        "waiting for the simulator (nothing heard yet on the radio port)"]
    assert service.stop_reason is None


@pytest.mark.parametrize("service", [("--sim-timeout", "5")], indirect=True)
def test_a_simulator_heard_then_silent_stops_the_service_once_its_loss_was_reported(service, caplog):
    caplog.set_level(logging.INFO)
    heard = service.t_start + 10.0
    service.watch_simulator(heard, False, heard + 6.0, "on the radio port")  # loss not reported yet
    assert service.stop_reason is None
    service.watch_simulator(heard, True, heard + 4.9, "on the radio port")
    assert service.stop_reason is None
    service.watch_simulator(heard, True, heard + 5.1, "on the radio port")
    assert service.stop_reason == svc.SIM_LOST
    assert not _lines(caplog, "waiting for the simulator")  # it was heard


@pytest.mark.parametrize("module, extra", [("gcs", ["--no-forward"]), ("uav_agent", ["--id", "1"])])
def test_a_service_started_without_a_simulator_says_so_and_leaves_at_sim_timeout(tmp_path, module, extra):
    """The QA repro: `python -m uav_agent urban-2x3 --id 1 --sim-timeout 3` (or the gcs) ran until killed,
    without a word. Now: one line after --peer-timeout, exit code 3 after --sim-timeout, the statistics
    written with the reason, the HEARTBEAT's MAV_STATE still BOOT."""
    base = svc.free_base_port(2, lo=24000, hi=25000)
    stats, status = tmp_path / "stats.json", tmp_path / "status.json"
    r = subprocess.run([sys.executable, "-m", module, SCENARIO, "--base-port", str(base), "--peer-timeout", "1",
                        "--sim-timeout", "2", "--stats", str(stats), "--status", str(status), *extra],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == svc.EXIT_PEER_LOST, r.stderr
    assert len([ln for ln in r.stderr.splitlines() if "waiting for the simulator (nothing heard yet" in ln]) == 1
    assert "--sim-timeout): stopping" in r.stderr
    assert json.loads(stats.read_text())["exit_reason"] == svc.SIM_LOST
    assert json.loads(status.read_text())["mav_state"] == svc.MAV_STATE_BOOT


def test_an_agent_ends_its_mission_on_the_simulators_word_only(tmp_path):
    """A "mission complete" STATUSTEXT from the simulator's system id over the radio (which relays any
    agent's frames) ended the agent's mission: only its vehicle link carries the simulator's word (review)."""
    import socket
    import time

    from cotrack.mavlink import codec
    from cotrack.mavlink.dialect import load_dialect

    base = svc.free_base_port(2, lo=24000, hi=25000)
    radio = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    radio.bind(("127.0.0.1", base))  # the gcs's radio port, played by the test
    radio.settimeout(10.0)
    stats = tmp_path / "stats.json"
    agent = subprocess.Popen([sys.executable, "-m", "uav_agent", SCENARIO, "--id", "1", "--base-port", str(base),
                              "--stats", str(stats)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True, cwd=ROOT)
    try:
        _, addr = radio.recvfrom(65536)  # its first heartbeat: where the agent listens
        d = load_dialect()
        forged = d.MAVLink_statustext_message(5, f"{svc.MISSION_COMPLETE} t=1.000".encode("ascii"))
        frame = bytes(forged.pack(d.MAVLink(None, srcSystem=codec.SIM_SYSID, srcComponent=codec.SIM_COMPID)))
        for _ in range(3):
            radio.sendto(frame, addr)
        time.sleep(2.0)
        assert agent.poll() is None  # still waiting for its simulator, not "complete"
    finally:
        agent.terminate()
        _, err = agent.communicate(timeout=30)
        radio.close()
    assert "mission complete" not in err, err
    assert json.loads(stats.read_text())["dropped"].get("dropped:sim_text_not_from_simulator") == 3


# ------------------------------------------------------------------ command lines


def _parser(module: str):
    import importlib

    return importlib.import_module(f"{module}.__main__").build_parser()


_REQUIRED = {"sim_bridge": [], "gcs": [], "uav_agent": ["--id", "1"]}


@pytest.mark.parametrize("module, option, value", [
    ("gcs", "--drain", "inf"),               # never left after the mission (QA)
    ("gcs", "--drain", "nan"),
    ("gcs", "--drain", "-1"),
    ("uav_agent", "--drain", "-5"),          # accepted before (QA)
    ("uav_agent", "--drain", "inf"),
    ("uav_agent", "--drain", "soon"),
    ("sim_bridge", "--lockstep-timeout", "0"),
    ("sim_bridge", "--lockstep-timeout", "nan"),   # a lockstep wait that never timed out
    ("sim_bridge", "--lockstep-timeout", "-2"),
    ("gcs", "--lockstep-timeout", "0"),
    ("gcs", "--lockstep-timeout", "inf"),
    ("sim_bridge", "--host", "999.1.1.1"),   # "error: [Errno -2] Name or service not known" (QA)
    ("gcs", "--host", "nosuchhost.invalid"),
    ("uav_agent", "--host", "999.1.1.1"),    # an agent binds nothing there: it sent into the void
    ("sim_bridge", "--trace", ""),
])
def test_the_parsers_refuse_bad_values_naming_the_option_and_the_value(module, option, value, capsys):
    with pytest.raises(SystemExit) as exc:
        _parser(module).parse_args([SCENARIO, *_REQUIRED[module], option, value])
    assert exc.value.code == svc.EXIT_USAGE
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith(f"{module}: error: argument {option}: ") and (value in line or value == ""), line


@pytest.mark.parametrize("module, option, value, expected", [
    ("gcs", "--drain", "0", 0.0),            # 0 is meaningful: no drain at all
    ("uav_agent", "--drain", "2.5", 2.5),
    ("sim_bridge", "--lockstep-timeout", "0.5", 0.5),
    ("gcs", "--host", "localhost", "localhost"),
    ("sim_bridge", "--host", "127.0.0.1", "127.0.0.1"),
])
def test_the_parsers_take_good_values(module, option, value, expected):
    args = _parser(module).parse_args([SCENARIO, *_REQUIRED[module], option, value])
    assert getattr(args, option.lstrip("-").replace("-", "_")) == expected


def test_non_negative_float():
    import argparse

    from cotrack.argtypes import non_negative_float

    assert non_negative_float("0") == 0.0 and non_negative_float("1e3") == 1000.0
    for bad in ("-0.1", "inf", "-inf", "nan", "", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            non_negative_float(bad)


@pytest.mark.parametrize("argv, expected", [
    # resolves, but no interface has it: the bind failed with "[Errno 99] Cannot assign requested address"
    (["sim_bridge", "--host", "192.0.2.1"], "sim_bridge: error: --host 192.0.2.1: cannot bind UDP port"),
    (["gcs", "--forward", "999.1.1.1:5"], "gcs: error: --forward 999.1.1.1:5: cannot resolve the host '999.1.1.1'"),
])
def test_a_host_no_socket_can_use_is_one_line_naming_the_option(argv, expected):
    base = svc.free_base_port(2, lo=24000, hi=25000)
    module, *rest = argv
    r = subprocess.run([sys.executable, "-m", module, SCENARIO, "--base-port", str(base), *rest],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == svc.EXIT_USAGE, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and errors[0].startswith(expected), r.stderr
