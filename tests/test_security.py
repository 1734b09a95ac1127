"""MAVLink 2 signing end to end, with real processes on loopback (cotrack/service.py, sim_bridge, transport).

A signed ``python -m sim_bridge`` runs alone; the test plays its peers with
the key (two agents on the vehicle ports and the gcs on the radio port) so
the mission clock starts, and flies vehicle 1 as a signed ground station
(system 255, as MAVProxy would: the simulator accepts commands from any
station, so only the signature protects them) with roll +10 deg and gimbal
yaw 0. A hostile process then sends SET_ATTITUDE_TARGET
(roll -25 deg) and GIMBAL_MANAGER_SET_PITCHYAW (yaw 180 deg) to vehicle 1's
port unsigned, signed with another key, altered after signing, and replayed
(earlier genuine signed frames: roll -20 deg, yaw 180 deg). The vehicle
never acts on any of them: its roll, read from signed telemetry and from
the truth trace, stays on the genuine command; the statistics count every
attempt by reason on vehicle 1's link; the hostile socket never gets a
byte of telemetry. A short signed SITL mission (every process with
``--signing-key``) then checks that the genuine traffic loses nothing,
radio reordering included.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from pymavlink.generator import mavcrc

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import load_scenario
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from cotrack import service as svc

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = "urban-2x3"
GOOD_ROLL = math.radians(10.0)
OLD_ROLL = math.radians(-20.0)  # the genuine command the replays carry
EVIL_ROLL = math.radians(-25.0)
N_EACH = 30  # hostile frames per message type and attack


def _q(roll: float) -> list[float]:
    return [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]


def _attitude(d, roll: float, t_ms: int = 0):
    return d.MAVLink_set_attitude_target_message(t_ms, 1, 1, 0b0100_0111, _q(roll), 0.0, 0.0, 0.0, 0.0)


def _gimbal(d, yaw: float):
    return d.MAVLink_gimbal_manager_set_pitchyaw_message(1, 1, d.GIMBAL_MANAGER_FLAGS_YAW_LOCK, 0, -1.2, yaw,
                                                         math.nan, math.nan)


def _sock(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s


def _recv_all(s: socket.socket) -> list[tuple[bytes, tuple]]:
    out = []
    while True:
        try:
            out.append(s.recvfrom(65535))
        except (BlockingIOError, ConnectionRefusedError):
            return out


HOSTILE = textwrap.dedent('''
    """The hostile process: frames from argv's JSON, each sent once from its own socket."""
    import json, socket, sys, time
    spec = json.loads(sys.stdin.read())
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    got = 0
    for hexframe in spec["frames"]:
        s.sendto(bytes.fromhex(hexframe), ("127.0.0.1", spec["port"]))
        time.sleep(0.002)
        try:
            while s.recvfrom(65535):
                got += 1
        except BlockingIOError:
            pass
    t_end = time.time() + 1.0
    while time.time() < t_end:  # anything the vehicle might send back (it must not)
        try:
            while s.recvfrom(65535):
                got += 1
        except BlockingIOError:
            time.sleep(0.02)
    print(json.dumps({"sent": len(spec["frames"]), "received": got}))
''')


@pytest.fixture(scope="module")
def attacked(tmp_path_factory):
    d = load_dialect()
    out = tmp_path_factory.mktemp("signed-sim")
    key_path = codec.write_signing_key(out / "key")
    key = codec.load_signing_key(key_path)
    s = load_scenario(SCENARIO)
    base = svc.free_base_port(s.uavs.count)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    sim = subprocess.Popen(
        [sys.executable, "-m", "sim_bridge", SCENARIO, "--base-port", str(base), "--signing-key", str(key_path),
         "--duration", "600", "--speedup", "1", "--stats", str(out / "sim.stats.json"),
         "--status", str(out / "sim.status.json"), "--trace", str(out / "trace.csv"), "--log-level", "DEBUG"],
        stdout=subprocess.DEVNULL, stderr=(out / "sim.log").open("wb"), env=env, cwd=ROOT)
    agents = {n: codec.MavEndpoint(100 + n, 191, key) for n in (1, 2)}
    station = codec.MavEndpoint(255, 190, key)  # the genuine ground station flying vehicle 1
    gcs_ep = codec.MavEndpoint(200, 190, key)
    socks = {n: _sock() for n in (1, 2)}
    radio = _sock(base)  # we are the gcs: the simulator's truth feed comes here
    dec = codec.Decoder(key)
    rolls: list[tuple[float, float]] = []  # (sim t, roll) of vehicle 1, from signed ATTITUDE
    gimbal_q: list[tuple[float, list[float]]] = []
    sim_addr = None
    sent_att = sent_gim = 0
    result = {}
    try:
        t_end = time.monotonic() + 40.0
        clock = False
        while time.monotonic() < t_end and not clock:
            for n, sk in socks.items():
                sk.sendto(agents[n].encode(d.MAVLink_heartbeat_message(18, 8, 0, 0, 3, 3)), ("127.0.0.1", base + n))
            for data, addr in _recv_all(radio):
                sim_addr = addr
            if sim_addr is not None:
                radio.sendto(gcs_ep.encode(d.MAVLink_heartbeat_message(6, 8, 0, 0, 3, 3)), sim_addr)
            for sk in socks.values():
                _recv_all(sk)
            try:
                clock = json.loads((out / "sim.status.json").read_text()).get("clock_started", False)
            except (OSError, ValueError):
                pass
            assert sim.poll() is None, (out / "sim.log").read_text()[-3000:]
            time.sleep(0.05)
        assert clock, "the signed simulator's clock did not start"

        def fly(seconds: float, roll: float, yaw: float) -> None:
            nonlocal sent_att, sent_gim
            t_stop = time.monotonic() + seconds
            while time.monotonic() < t_stop:
                for n, sk in socks.items():
                    sk.sendto(agents[n].encode(d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)),
                              ("127.0.0.1", base + n))
                socks[1].sendto(station.encode(_attitude(d, roll)), ("127.0.0.1", base + 1))
                socks[1].sendto(station.encode(_gimbal(d, yaw)), ("127.0.0.1", base + 1))
                sent_att += 1
                sent_gim += 1
                for data, _a in _recv_all(socks[1]):
                    for m in dec.feed(data):
                        if m.get_srcSystem() != 1:
                            continue
                        if m.get_type() == "ATTITUDE":
                            rolls.append((m.time_boot_ms / 1e3, m.roll))
                        elif m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS":
                            gimbal_q.append((m.time_boot_ms / 1e3, list(m.q)))
                _recv_all(socks[2])
                _recv_all(radio)
                time.sleep(0.1)

        # The genuine commands the replays will carry, captured as signed frames.
        old = [station.encode(_attitude(d, OLD_ROLL)), station.encode(_gimbal(d, math.pi))]
        for f in old:
            socks[1].sendto(f, ("127.0.0.1", base + 1))
        sent_att += 1
        sent_gim += 1
        time.sleep(0.3)
        fly(3.0, GOOD_ROLL, 0.0)  # settle on the genuine command: roll +10 deg, gimbal north
        t_attack = max(t for t, _r in rolls)
        wrong = codec.MavEndpoint(255, 190, bytes(range(32)))
        unsigned = codec.MavEndpoint(255, 190)
        frames: dict[str, list[bytes]] = {"unsigned": [], "bad_signature": [], "replay": []}
        for _ in range(N_EACH):
            frames["unsigned"] += [unsigned.encode(_attitude(d, EVIL_ROLL)), unsigned.encode(_gimbal(d, math.pi))]
            frames["bad_signature"] += [wrong.encode(_attitude(d, EVIL_ROLL)), wrong.encode(_gimbal(d, math.pi))]
            frames["replay"] += old
        # One genuine frame altered after signing, its checksum made right again: the signature fails.
        tampered = bytearray(station.encode(_attitude(d, GOOD_ROLL)))
        ln = tampered[1]
        tampered[10 + 4] ^= 0x40  # inside q[0]
        crc = mavcrc.x25crc(bytes(tampered[1:10 + ln]))
        crc.accumulate(bytes([d.MAVLink_set_attitude_target_message.crc_extra]))
        tampered[10 + ln:12 + ln] = struct.pack("<H", crc.crc)
        frames["bad_signature"].append(bytes(tampered))
        spec = {"port": base + 1, "frames": [f.hex() for k in ("unsigned", "bad_signature", "replay")
                                             for f in frames[k]]}
        hostile = subprocess.Popen([sys.executable, "-c", HOSTILE], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                   text=True)
        hostile.stdin.write(json.dumps(spec))
        hostile.stdin.close()
        fly(3.5, GOOD_ROLL, 0.0)  # the genuine agent keeps flying through the attack
        hostile_report = json.loads(hostile.stdout.read())
        hostile.wait(10)
        fly(1.0, GOOD_ROLL, 0.0)
        result = {"rolls": rolls, "gimbal_q": gimbal_q, "t_attack": t_attack, "frames": frames,
                  "hostile": hostile_report, "sent_att": sent_att, "sent_gim": sent_gim}
    finally:
        if sim.poll() is None:
            sim.send_signal(signal.SIGTERM)
        sim.wait(20)
        for sk in (*socks.values(), radio):
            sk.close()
    result["stats"] = json.loads((out / "sim.stats.json").read_text())
    result["out"] = out
    result["scenario"] = s
    return result


def test_the_vehicle_never_acts_on_unsigned_forged_or_replayed_commands(attacked):
    rolls = [(t, r) for t, r in attacked["rolls"] if t > attacked["t_attack"] - 1.0]
    assert len(rolls) > 30
    # Through the attack the roll stays on the genuine +10 deg (the exponential roll response has settled).
    assert all(abs(r - GOOD_ROLL) < math.radians(1.0) for _t, r in rolls), min(r for _t, r in rolls)
    st = attacked["stats"]["core"]["counters"]
    # Every genuine command was acted on, and nothing else: the attack added no command.
    assert st["attitude_commands"] == attacked["sent_att"]
    assert st["gimbal_commands"] == attacked["sent_gim"]
    # The truth trace: after the genuine switch the held command is +10 deg in every row.
    with (attacked["out"] / "trace.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if float(r["t"]) >= attacked["t_attack"] - 1.0]
    assert rows and all(abs(float(r["uav1_roll_cmd"]) - GOOD_ROLL) < 1e-6 for r in rows)
    assert all(r["uav1_failsafe"] == "0" for r in rows)


def test_the_gimbal_never_turns_to_the_hostile_yaw(attacked):
    qs = [q for t, q in attacked["gimbal_q"] if t > attacked["t_attack"]]
    assert qs
    for w, x, y, z in qs:
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        assert abs(yaw) < math.radians(5.0), math.degrees(yaw)  # held on north (0), never 180 deg


def test_every_attempt_is_counted_by_reason_on_its_link(attacked):
    drops = attacked["stats"]["link_drops"]
    frames = attacked["frames"]
    assert drops["vehicle1"] == {"unsigned": len(frames["unsigned"]), "bad_signature": len(frames["bad_signature"]),
                                 "replay": len(frames["replay"])}
    assert "vehicle2" not in drops  # per link: vehicle 2 was not attacked
    assert attacked["stats"]["links"]["vehicle1"]["dropped_in"] == drops["vehicle1"]


def test_the_hostile_socket_never_becomes_a_peer(attacked):
    rep = attacked["hostile"]
    assert rep["sent"] == sum(len(v) for v in attacked["frames"].values())
    assert rep["received"] == 0  # no telemetry for a sender that never sent a valid (signed) frame


def test_a_forged_frame_does_not_block_the_genuine_stream():
    """A correctly signed frame with a far-future timestamp but a wrong signature must not poison the stream."""
    from cotrack.mavlink.transport import ReplayWindowDecoder

    d = load_dialect()
    key = bytes(range(1, 33))
    genuine = codec.MavEndpoint(101, 191, key)
    forger = codec.MavEndpoint(101, 191, bytes(32), initial_timestamp=codec.signing_timestamp_now() + 10**9)
    dec = ReplayWindowDecoder(key)
    hb = d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
    assert len(dec.feed(genuine.encode(hb))) == 1
    assert dec.feed(forger.encode(hb)) == [] and dec.errors["bad_signature"] == 1
    assert len(dec.feed(genuine.encode(hb))) == 1  # still accepted


def test_replay_window_keeps_reordered_frames_and_refuses_duplicates_and_old_ones():
    """The radio's jitter reorders frames: accepted once within the window; a copy or an older one is a replay."""
    from cotrack.mavlink.transport import ReplayWindowDecoder

    d = load_dialect()
    key = bytes(range(1, 33))
    ep = codec.MavEndpoint(102, 191, key)
    frames = [ep.encode(d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)) for _ in range(6)]
    dec = ReplayWindowDecoder(key, window_s=2.0)
    order = [0, 2, 1, 4, 3, 5]  # each pair swapped in flight
    got = [len(dec.feed(frames[i])) for i in order]
    assert got == [1] * 6 and dec.reordered == 2 and sum(dec.errors.values()) == 0
    assert dec.feed(frames[3]) == [] and dec.errors["replay"] == 1  # a copy
    old_ep = codec.MavEndpoint(102, 191, key, initial_timestamp=codec.signing_timestamp_now() - 300_000)
    assert dec.feed(old_ep.encode(d.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))) == []  # 3 s older: out of window
    assert dec.errors["replay"] == 2
    # The plain MAVLink rule would have dropped both reordered frames.
    strict = codec.Decoder(key)
    assert [len(strict.feed(frames[i])) for i in order] == [1, 1, 0, 1, 0, 1]


def test_signed_sitl_mission_loses_nothing(tmp_path):
    """Every process with --signing-key: the mission completes, no genuine frame is dropped on any link,
    every frame in the tlogs is signed."""
    key = codec.write_signing_key(tmp_path / "key")
    out = tmp_path / "run"
    base = svc.free_base_port(load_scenario(SCENARIO).uavs.count, start=os.getpid() * 7919 + 71)
    r = subprocess.run([sys.executable, "-m", "missions.sitl", SCENARIO, "--out", str(out), "--base-port", str(base),
                        "--duration", "12", "--speedup", "4", "--seed", "7", "--signing-key", str(key),
                        "--no-forward", "--no-figures", "--quiet"], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["success"] is True and s["failsafe_entries"] == 0
    for name, p in s["processes"].items():
        st = json.loads((out / f"{name}.stats.json").read_text())
        assert st["link_drops"] == {}, (name, st["link_drops"])  # radio reordering included
        assert p["dropped_total"] == 0
    raw = (out / "uav_agent.1.tlog").read_bytes()
    pos = signed = total = 0
    from cotrack.mavlink.transport import TlogWriter

    while pos < len(raw):
        end = TlogWriter.record_end(raw, pos)
        assert end is not None
        total += 1
        signed += bool(raw[pos + 8 + 2] & 0x01)  # MAVLINK_IFLAG_SIGNED
        pos = end
    assert total > 100 and signed == total


# --------------------------------------------------------------------------
# The scenario's signing setting
# --------------------------------------------------------------------------


def _keyed_scenario(tmp_path: Path, key_file: str) -> Path:
    p = tmp_path / "signed.toml"
    p.write_text(f'base = "{SCENARIO}"\n[mission]\nsigning_key_file = "{key_file}"\n')
    return p


def test_the_scenario_signing_key_signs_every_link_and_the_flag_overrides_it(tmp_path):
    from sim_bridge.__main__ import SimService, build_parser

    key = codec.write_signing_key(tmp_path / "key")
    other = codec.write_signing_key(tmp_path / "other")
    scen = _keyed_scenario(tmp_path, str(key))
    for extra, expect in (([], key), (["--signing-key", str(other)], other)):
        args = build_parser().parse_args([str(scen), "--base-port", str(svc.free_base_port(2)), *extra])
        service = SimService(args, svc.scenario_from_args(args))
        try:
            assert service.signing_key == codec.load_signing_key(expect)
            assert service.links and all(link.decoder.signing for link in service.links.values()), list(service.links)
        finally:
            service.close()
    args = build_parser().parse_args([SCENARIO, "--base-port", str(svc.free_base_port(2))])
    service = SimService(args, svc.scenario_from_args(args))
    try:
        assert service.signing_key is None  # the presets are unsigned
    finally:
        service.close()


def test_a_missing_scenario_key_file_is_one_clear_error(tmp_path, capsys):
    from missions.sitl import SitlError, run_sitl
    from sim_bridge.__main__ import main

    scen = _keyed_scenario(tmp_path, str(tmp_path / "nokey"))
    assert main([str(scen), "--base-port", str(svc.free_base_port(2))]) == 2
    err = capsys.readouterr().err
    assert "nokey" in err and "Traceback" not in err
    with pytest.raises(SitlError, match="mission.signing_key_file") as exc:
        run_sitl(str(scen), base_port=0, out=tmp_path / "out", forward=None)
    assert exc.value.code == 2
