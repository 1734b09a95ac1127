"""The fuzzer (missions/fuzz.py): short, seeded, bounded sessions on the cores in-process and on real services.

* The cores take thousands of hostile decoded messages without raising,
  every invalid frame is counted by the decoder under its reason, the
  simulated vehicles stay finite and within their limits, and no single
  ``handle`` outlasts a camera frame.
* Each hostile field of each message type the services act on is refused
  and counted under its reason (a table of cases through the wire format).
* A signed simulator under fuzz (real processes) stays up, keeps its
  deadlines, keeps the vehicles within limits and counts the drops by reason.
* A flood of the radio port at ten times its normal datagram rate, at
  speedup 5, costs no agent a control period.

Slow (``pytest -m slow tests/test_fuzz.py``): 30 s soaks of every target,
and the 10-UAV / 20-target load scenario in the SITL, plain and flooded.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import math

import numpy as np
import pytest

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import load_scenario
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from missions import fuzz as fz

SCENARIO = "urban-2x3"


@pytest.fixture(autouse=True)
def _slow_only_when_asked(request):
    """The soak and load runs (minutes) only with ``-m slow``: a plain ``pytest`` stays fast."""
    if request.node.get_closest_marker("slow") and "slow" not in (request.config.getoption("markexpr") or ""):
        pytest.skip("slow: run with `pytest -m slow tests/test_fuzz.py`")


@pytest.fixture(scope="module")
def cores_run():
    return fz.fuzz_cores(SCENARIO, seconds=3.0, seed=0, per_frame=40)


def test_cores_never_raise_and_every_invalid_frame_is_counted(cores_run):
    r = cores_run
    assert r["raised"] == {}
    assert all(h["raised"] == 0 for h in r["handled"].values())
    p = r["packets"]
    # The session is bounded in wall time: the count depends on the machine's load (3000+ when idle).
    assert p["tried"] > 1000 and p["valid_share"] >= 0.5
    kinds = set(fz.INVALID_KINDS) | set(fz.VALID_KINDS)
    assert kinds <= set(p["by_kind"])
    # Each invalid frame raised its expected reason (or, for random bytes and oversized frames, some reason).
    assert r["decoder"]["missed"] == {}
    for kind, reason in fz.INVALID_KINDS.items():
        if reason is not None:
            assert r["decoder"]["rejected"][reason] >= p["by_kind"][kind], kind
    # The hostile messages reached every message type the services act on.
    for t in ("SET_ATTITUDE_TARGET", "GIMBAL_MANAGER_SET_PITCHYAW", "SET_MODE", "COMMAND_LONG", "PARAM_SET",
              "COTRACK_BEARING", "COTRACK_PLAN", "COTRACK_TARGET_DETECTION", "LOCAL_POSITION_NED", "BAD_DATA"):
        assert p["by_type"].get(t, 0) > 0, t
    # And most of them were refused, by reason, in every core.
    for name, h in r["handled"].items():
        assert h["rejected"] > h["accepted"] / 2, name
        assert r["rejected"][name], name


def test_cores_keep_the_vehicles_within_limits_and_handle_within_a_frame(cores_run):
    r = cores_run
    vehicle = {k: v for k, v in r["state"]["violations"].items() if "filter" not in k and "station" not in k}
    assert vehicle == {}
    assert r["state"]["frames"] > 20
    for name, d in r["deadline"].items():
        assert d["misses"] == 0, (name, d)  # no handle() or tick() costing more CPU than one camera frame
    c = r["sim_counters"]
    # Valid hostile commands were acted on, clamped where they asked for too much.
    assert c["attitude_commands"] > 0 and c["gimbal_commands"] > 0 and c["roll_clamped"] > 0


def test_hostile_time_stamps_cannot_stop_the_agents(cores_run):
    r = cores_run
    assert not any("filter" in k or "station" in k for k in r["state"]["violations"])
    assert all(d.get("missed_periods", 0) == 0 for d in r["deadline"].values())


def test_with_signing_every_unsigned_forged_and_replayed_frame_is_counted_exactly():
    """The cores behind a signed link: each signing attack is one drop under its own reason, none gets through."""
    r = fz.fuzz_cores(SCENARIO, seconds=2.0, seed=4, per_frame=40, signing_key=bytes(range(32)))
    assert r["raised"] == {} and r["decoder"]["missed"] == {}
    sent, dropped = r["packets"]["by_kind"], r["decoder"]["rejected"]
    for kind, reason in fz.SIGNING_KINDS.items():
        assert sent[kind] > 50 and dropped[reason] == sent[kind], kind


def test_the_fuzzer_is_seeded_and_bounded():
    a = fz.fuzz_cores(SCENARIO, seconds=30.0, seed=5, per_frame=20, max_packets=300)
    b = fz.fuzz_cores(SCENARIO, seconds=30.0, seed=5, per_frame=20, max_packets=300)
    c = fz.fuzz_cores(SCENARIO, seconds=30.0, seed=6, per_frame=20, max_packets=300)
    assert 300 <= a["packets"]["tried"] < 400  # bounded (a flood case may overshoot by one burst)
    for key in ("by_kind", "by_type"):
        assert a["packets"][key] == b["packets"][key]
    assert a["decoder"] == b["decoder"] and a["rejected"] == b["rejected"]
    assert a["packets"]["by_type"] != c["packets"]["by_type"]


def _wire(d, msg, sysid: int, compid: int):
    """``msg`` as a core receives it: encoded by its sender, decoded from the datagram."""
    frame = codec.MavEndpoint(sysid, compid, dialect=d).encode(msg)
    got = codec.Decoder(dialect=d).feed(frame)
    assert len(got) == 1
    return got[0]


def test_each_hostile_field_is_refused_and_counted_by_reason():
    from missions.runner import Mission

    d = load_dialect()
    s = load_scenario(SCENARIO)
    m = Mission(s, record=False)
    for k in range(3):  # a few frames, so every core has a state
        m.step(k * 0.1)
    now = 0.2
    nan, big = math.nan, 3.4e38
    q_roll = lambda r: [math.cos(r / 2), math.sin(r / 2), 0.0, 0.0]  # noqa: E731
    sat = d.MAVLink_set_attitude_target_message
    sim_cases = [
        (sat(0, 1, 1, 0, [nan, 0, 0, 0], 0, 0, 0, 0), "nan"),
        (sat(0, 1, 1, 0, [0.0, 0.0, 0.0, 0.0], 0, 0, 0, 0), "bad_quaternion"),
        (sat(0, 1, 1, 128, q_roll(0.1), 0, 0, 0, 0), "attitude_ignored"),
        (sat(0, 0, 1, 0, q_roll(0.1), 0, 0, 0, 0), "broadcast_setpoint"),
        (sat(0, 77, 1, 0, q_roll(0.1), 0, 0, 0, 0), "other_system"),
        (d.MAVLink_gimbal_manager_set_pitchyaw_message(1, 1, 16, 0, nan, 0.0, nan, nan), "nan"),
        (d.MAVLink_gimbal_manager_set_pitchyaw_message(1, 1, 16, 0, 0.0, math.inf, nan, nan), "nan"),
        (d.MAVLink_command_long_message(1, 1, 176, 0, 1.0, nan, 0, 0, 0, 0, 0), "nan"),
        (d.MAVLink_set_mode_message(1, 1, 99), "unsupported_mode"),
        (d.MAVLink_param_set_message(1, 1, b"FS_CMD_TMO", nan, 9), "nan"),
        (d.MAVLink_param_set_message(1, 1, b"FS_CMD_TMO", big, 9), "param_out_of_range"),
        (d.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9), "unknown_param"),
        (d.MAVLink_param_request_read_message(1, 1, b"", 999), "unknown_param"),
    ]
    acted = m.sim.counters()["attitude_commands"], m.sim.counters()["gimbal_commands"]
    for msg, reason in sim_cases:
        before = m.sim.rejected[reason]
        m.sim.handle(_wire(d, msg, 255, 190), now)
        assert m.sim.rejected[reason] == before + 1, (msg.get_type(), reason)
    assert (m.sim.counters()["attitude_commands"], m.sim.counters()["gimbal_commands"]) == acted  # none acted

    agent = m.agents[1]
    lim = s.uavs.roll_limit_rad
    plan = lambda **kw: codec.plan_message(d, kw.get("t", 200_000), 2, kw.get("period", 2.0),  # noqa: E731
                                           [0, 0, 0, 0, 100], kw.get("rolls", [0.0, 0.1, 0.2]))
    peer_cases = [(plan(rolls=[nan, 0.0, 0.0]), "non_finite"), (plan(rolls=[2 * lim, 0.0, 0.0]), "roll_limit"),
                  (plan(t=60_000_000), "future"), (plan(period=-1.0), "malformed")]
    for msg, reason in peer_cases:
        before = agent.peers.rejected[reason]
        agent.handle(_wire(d, msg, 102, 191), now)
        assert agent.peers.rejected[reason] == before + 1, reason
    bearing = lambda **kw: codec.bearing_messages(d, 200_000, 2, [0, 0, -100], kw.get("sigma", 0.08),  # noqa: E731
                                                  [kw.get("tid", 1)], [kw.get("az", 0.1)], [0.5])[0]
    est_cases = [(bearing(az=nan), "nonfinite"), (bearing(sigma=-1.0), "bad_sigma"), (bearing(tid=999), "unknown_target")]
    for msg, reason in est_cases:
        before = agent.estimator.rejected[reason]
        agent.handle(_wire(d, msg, 102, 191), now)
        assert agent.estimator.rejected[reason] == before + 1, reason  # (reading .estimator fuses the pending)
    before = agent.rejected["non_finite"]
    agent.handle(_wire(d, d.MAVLink_local_position_ned_message(200, nan, 0, -100, 15, 0, 0), 1, 1), now)
    assert agent.rejected["non_finite"] == before + 1
    det = codec.detection_messages(d, 200_000, 3, [nan, 0, -100, 0, 0, 0, 0, 1.5], [1], [[0.0, 0.0]])[0]
    agent.handle(_wire(d, det, 1, 1), now)
    assert agent.rejected["non_finite"] == before + 2
    before = agent.rejected["unknown_source"]
    agent.handle(_wire(d, bearing(), 150, 191), now)
    assert agent.rejected["unknown_source"] == before + 1

    g = m.gcs
    gcs_cases = [(d.MAVLink_local_position_ned_message(200, nan, 0, -100, 15, 0, 0), 1, 1, "bad_position"),
                 (bearing(), 250, 1, "unknown_source"), (bearing(), 77, 1, "unknown_uav"),
                 (bearing(), 109, 191, "unknown_uav")]
    for msg, sysid, compid, reason in gcs_cases:
        before = g.rejected[reason]
        g.handle(_wire(d, msg, sysid, compid), now)
        assert g.rejected[reason] == before + 1, reason
    # Nothing hostile moved a vehicle: still finite and within its limits.
    snap = m.sim.truth_snapshot()
    assert np.all(np.isfinite(snap["uav_roll"])) and np.all(np.abs(snap["roll_cmd"]) <= lim)


# --------------------------------------------------------------------------
# Real processes
# --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def signed_sim_fuzz(tmp_path_factory):
    key = codec.write_signing_key(tmp_path_factory.mktemp("fuzzkey") / "key")
    return fz.fuzz_service("sim_bridge", SCENARIO, seconds=4.0, seed=1, rate_hz=400.0, signing_key_path=str(key),
                           speedup=2.0, out=tmp_path_factory.mktemp("fuzz-sim"))


def test_fuzzed_signed_simulator_stays_up_within_limits_and_on_time(signed_sim_fuzz):
    r = signed_sim_fuzz
    assert r["signing"] is True
    assert all(r["alive"].values()), r["alive"]
    assert r["deadline_misses"] == 0, r["deadline"]
    assert r["deadline"]["frames_missed"] <= 0.05 * r["deadline"]["frames"]
    assert r["telemetry"]["attitude_samples"] > 50 and r["telemetry"]["violations"] == {}
    assert r["trace"]["rows"] > 50 and r["trace"]["violations"] == []
    assert r["packets"]["valid_share"] >= 0.5 and r["packets"]["tried"] > 1000


def test_fuzzed_signed_simulator_counts_every_drop_by_reason(signed_sim_fuzz):
    r = signed_sim_fuzz
    drops = {}
    for key, v in r["rejected"]["sim_bridge"].items():
        link, _, reason = key.partition(":")
        if link.startswith("vehicle"):
            drops[reason] = drops.get(reason, 0) + v
    sent = r["packets"]["by_kind"]
    for kind, reason in {**fz.INVALID_KINDS, **fz.SIGNING_KINDS}.items():
        if reason is not None:
            assert drops.get(reason, 0) >= sent.get(kind, 0) > 0, (kind, drops)
    # The signed valid frames got through the codec and were refused (or clamped) by the core, by reason.
    core = {k.split(":", 1)[1]: v for k, v in r["rejected"]["sim_bridge"].items() if k.startswith("core:")}
    assert sum(core.values()) > 100
    assert r["rejected"]["sim_bridge"].get("runner:foreign_agent", 0) > 0  # impostors of the real agent


def test_radio_flood_at_ten_times_the_normal_rate_costs_no_control_period(tmp_path):
    r = fz.flood(SCENARIO, factor=10.0, seconds=4.0, speedup=5.0, seed=2, out=tmp_path, settle_s=1.0, measure_s=1.5)
    print(json.dumps({k: r[k] for k in ("normal_radio_rate_hz", "rate_hz", "agents_missed_periods", "gcs_tick_lag",
                                        "frames_missed")}))
    assert r["rate_hz"] >= 8.0 * r["normal_radio_rate_hz"] > 0  # about ten times (the sender is paced)
    assert r["agents_missed_periods"] == 0, r["agents"]
    assert all(r["alive"].values()), r["alive"]
    assert sum(r["rejected"]["gcs"].values()) > 0.5 * r["packets"]["tried"]


# --------------------------------------------------------------------------
# Soak and load (slow)
# --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("target", ["sim_bridge", "gcs", "uav_agent"])
def test_soak_every_service(target, tmp_path):
    r = fz.fuzz_service(target, SCENARIO, seconds=30.0, seed=11, rate_hz=800.0, out=tmp_path)
    assert all(r["alive"].values()) and r["telemetry"]["violations"] == {} and r["trace"]["violations"] == []
    assert r["deadline_misses"] == 0, r["deadline"]


@pytest.mark.slow
def test_soak_cores():
    r = fz.fuzz_cores(SCENARIO, seconds=30.0, seed=11)
    assert r["raised"] == {} and r["decoder"]["missed"] == {}


@pytest.mark.slow
def test_load_10x20_runs_in_sitl(tmp_path):
    """The load scenario in real time at speedup 5: agents on time; the figures printed for the record."""
    from missions.sitl import run_sitl

    s = run_sitl("load-10x20", speedup=5.0, duration=30.0, out=tmp_path, base_port=0, forward=None, figures=False,
                 log_level="WARNING", startup_timeout=180.0)
    sim = json.loads((tmp_path / "sim_bridge.stats.json").read_text())
    d = sim["deadline"]
    print(json.dumps({"achieved_speedup": s["sitl"]["achieved_speedup"], "frames_missed": d["frames_missed"],
                      "frames": d["frames"], "commands": d["commands"], "ticks": d["ticks"], "rmse_m": s["rmse_m"]}))
    assert s["sitl"]["complete"] is True
    assert all(v["missed_periods"] == 0 for v in d["commands"].values())
    assert all(v["missed_periods"] == 0 for k, v in d["ticks"].items() if k.startswith("agent"))
    # Twenty targets: the truth feed is two COTRACK_TARGET_TRUTH per frame, and every target got truth.
    assert set(s["per_target"]) == {str(t) for t in range(1, 21)}


@pytest.mark.slow
def test_load_10x20_flood(tmp_path):
    r = fz.flood("load-10x20", factor=10.0, seconds=10.0, speedup=5.0, seed=3, out=tmp_path, settle_s=4.0)
    print(json.dumps({k: r[k] for k in ("normal_radio_rate_hz", "rate_hz", "agents_missed_periods", "gcs_tick_lag",
                                        "frames_missed")}))
    assert r["agents_missed_periods"] == 0, r["agents"]


@pytest.mark.parametrize("argv, says", [
    (["cores", "--seconds", "2", "--per-frame", "0"], "--per-frame must be a positive whole number"),
    (["cores", "--seconds", "2", "--max-packets", "-3"], "--max-packets must be a positive whole number"),
    (["gcs", "--seconds", "2", "--flood", "0"], "--flood must be positive and finite"),
    (["gcs", "--seconds", "2", "--rate", "inf"], "--rate must be positive and finite"),
    (["sim_bridge", "--seconds", "2", "--flood", "5"], "--flood goes with the gcs target (got sim_bridge)"),
])
def test_fuzz_refuses_values_it_cannot_use_before_starting(argv, says, capsys):
    """One line naming the option, exit 2, and no fuzzing run (these return at once)."""
    import argparse

    p = argparse.ArgumentParser()
    fz.register(p.add_subparsers(dest="command"))
    args = p.parse_args(["fuzz", *argv])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1


def test_connect_without_a_sitl_and_options_the_target_cannot_use_are_refused(tmp_path):
    """--connect to a port block where nothing answers: one line and exit 2 (it fuzzed blind and reported every
    service dead); --connect, --sitl-dir or --out with the in-process cores, and --sitl-dir without
    --connect, are refused before anything starts."""
    from cotrack import service as svc

    base = svc.free_base_port(2, start=os.getpid() * 7919 + 53)
    cases = [(["gcs", "--connect", str(base)], f"no SITL answered at base port {base}"),
             (["gcs", "--connect", str(base), "--sitl-dir", str(tmp_path)], "no SITL output there"),
             (["cores", "--connect", str(base)], "--connect goes with the service targets"),
             (["cores", "--out", str(tmp_path)], "--out goes with the service targets"),
             (["gcs", "--sitl-dir", str(tmp_path)], "--sitl-dir goes with --connect")]
    for argv, why in cases:
        r = subprocess.run([sys.executable, "-m", "missions.cli", "fuzz", *argv, "--seconds", "1"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and why in r.stderr and r.stderr.count("\n") == 1, (argv, r.stderr)
