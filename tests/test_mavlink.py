"""Tests of the cotrack MAVLink 2 dialect, its generation and the codec."""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import os
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cotrack.mavlink  # noqa: F401  (sets MAVLINK20 before pymavlink is imported)
from cotrack.mavlink import codec
from cotrack.mavlink import dialect as dialect_mod
from cotrack.mavlink.codec import (
    AGENT_SYSID,
    GCS_SYSID,
    MAX_BEARINGS,
    MAX_DETECTIONS,
    MAX_TRUTH,
    VEHICLE_SYSID,
    Decoder,
    MavEndpoint,
)

PROJECT_MESSAGES = [
    "COTRACK_TARGET_DETECTION",
    "COTRACK_BEARING",
    "COTRACK_PLAN",
    "COTRACK_TARGET_ESTIMATE",
    "COTRACK_TARGET_TRUTH",
    "COTRACK_LINK_STATUS",
]
STANDARD_MESSAGES = [
    "HEARTBEAT",
    "SYS_STATUS",
    "ATTITUDE",
    "GLOBAL_POSITION_INT",
    "LOCAL_POSITION_NED",
    "SET_ATTITUDE_TARGET",
    "GIMBAL_MANAGER_SET_PITCHYAW",
    "GIMBAL_DEVICE_ATTITUDE_STATUS",
    "SYSTEM_TIME",
    "COMMAND_LONG",
    "COMMAND_ACK",
]
KEY = codec.signing_key_from_passphrase("cotrack test key")
OTHER_KEY = codec.signing_key_from_passphrase("not the key")
T0 = 300_000_000_000  # a fixed signing timestamp (10 us units), so tests need no wall clock


@pytest.fixture(scope="module")
def d():
    return dialect_mod.load_dialect()


def _cls(d, name: str):
    return d.mavlink_map[getattr(d, f"MAVLINK_MSG_ID_{name}")]


# --------------------------------------------------------------------------
# Generic random messages and field comparison
# --------------------------------------------------------------------------

_INT_RANGES = {
    "int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
    "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1),
}


def _array_lengths(cls) -> dict[str, int]:
    # array_lengths is in wire order, fieldtypes in declaration order
    return dict(zip(cls.ordered_fieldnames, cls.array_lengths))


def _random_value(ftype: str, n: int, rng: np.random.Generator):
    base = ftype.split("_mavlink_version")[0]
    def one():
        if base in _INT_RANGES:
            lo, hi = _INT_RANGES[base]
            return int(rng.integers(lo, hi, endpoint=True, dtype=np.int64 if lo < 0 else np.uint64))
        if base == "float":
            return float(rng.normal(0.0, 300.0))
        if base == "double":
            return float(rng.normal(0.0, 1e6))
        raise AssertionError(f"unhandled field type {ftype}")
    if base == "char":
        k = int(rng.integers(1, max(n, 1), endpoint=True))
        return bytes(rng.integers(ord("a"), ord("z"), k, endpoint=True).astype(np.uint8))
    return [one() for _ in range(n)] if n else one()


def _random_message(d, name: str, rng: np.random.Generator):
    cls = _cls(d, name)
    lens = _array_lengths(cls)
    kwargs = {f: _random_value(t, lens[f], rng) for f, t in zip(cls.fieldnames, cls.fieldtypes)}
    return cls(**kwargs)


def _assert_fields_equal(sent, got) -> None:
    """Every field equal, floats to float32 precision (the wire type)."""
    cls = type(sent)
    assert type(got) is cls
    for f, t in zip(cls.fieldnames, cls.fieldtypes):
        a, b = getattr(sent, f), getattr(got, f)
        if t == "float":
            np.testing.assert_array_equal(np.float32(a), np.float32(b), err_msg=f"{cls.msgname}.{f}")
        elif t == "double":
            np.testing.assert_array_equal(np.float64(a), np.float64(b), err_msg=f"{cls.msgname}.{f}")
        else:
            assert a == b, f"{cls.msgname}.{f}: {a!r} != {b!r}"


# --------------------------------------------------------------------------
# Dialect definition
# --------------------------------------------------------------------------


def test_message_ids_and_names_do_not_clash_with_all_xml():
    from pymavlink.generator import mavparse

    v20 = dialect_mod.pymavlink_dialects_dir()
    all_xml = v20 / "all.xml"
    files = [all_xml, *dialect_mod.included_xmls(all_xml, v20)]
    theirs = [mavparse.MAVXML(str(f), mavparse.PROTOCOL_2_0) for f in files]
    their_ids = {m.id for x in theirs for m in x.message}
    their_names = {m.name for x in theirs for m in x.message}
    their_enums = {e.name for x in theirs for e in x.enum}
    assert 0 in their_ids and 52000 in their_ids  # the index really holds all.xml's dialects
    ours = mavparse.MAVXML(str(dialect_mod.XML_PATH), mavparse.PROTOCOL_2_0)
    assert sorted(m.name for m in ours.message) == sorted(PROJECT_MESSAGES)
    for m in ours.message:
        assert m.id not in their_ids, f"{m.name} id {m.id} clashes with all.xml"
        assert m.name not in their_names
        assert 256 <= m.id <= 16777215  # MAVLink 2 only, 24-bit ids
    assert not {e.name for e in ours.enum} & their_enums


def test_every_payload_fits_and_capacities_match_the_xml(d):
    for name in PROJECT_MESSAGES:
        cls = _cls(d, name)
        assert cls.unpacker.size <= codec.MAX_PAYLOAD, f"{name} payload {cls.unpacker.size} bytes"
        assert "time_usec" in cls.fieldnames
        assert cls.fieldtypes[cls.fieldnames.index("time_usec")] == "uint64_t"
    lens = {n: _array_lengths(_cls(d, n)) for n in PROJECT_MESSAGES}
    assert lens["COTRACK_TARGET_DETECTION"]["target_id"] == MAX_DETECTIONS
    assert lens["COTRACK_TARGET_DETECTION"]["py"] == MAX_DETECTIONS
    assert lens["COTRACK_BEARING"]["az"] == MAX_BEARINGS
    assert lens["COTRACK_TARGET_TRUTH"]["v_east"] == MAX_TRUTH
    assert lens["COTRACK_PLAN"]["roll_cmd"] == lens["COTRACK_PLAN"]["gimbal_target"] == codec.PLAN_HORIZON
    assert lens["COTRACK_LINK_STATUS"]["path"] == codec.MAX_PATH
    assert lens["COTRACK_TARGET_ESTIMATE"]["covariance"] == 10
    # one more element would no longer fit: the capacities are the largest possible
    det = _cls(d, "COTRACK_TARGET_DETECTION").unpacker.size
    assert det + (2 + 4 + 4) > codec.MAX_PAYLOAD
    assert _cls(d, "COTRACK_BEARING").unpacker.size + 10 > codec.MAX_PAYLOAD
    assert _cls(d, "COTRACK_TARGET_TRUTH").unpacker.size + 18 > codec.MAX_PAYLOAD


def test_system_and_component_ids(d):
    assert codec.VEHICLE_COMPID == d.MAV_COMP_ID_AUTOPILOT1
    assert codec.AGENT_COMPID == d.MAV_COMP_ID_ONBOARD_COMPUTER
    assert codec.GCS_COMPID == d.MAV_COMP_ID_MISSIONPLANNER
    assert codec.RADIO_COMPID == d.MAV_COMP_ID_TELEMETRY_RADIO
    assert codec.CAMERA_COMPID == d.MAV_COMP_ID_CAMERA
    assert codec.GIMBAL_COMPID == d.MAV_COMP_ID_GIMBAL
    assert codec.SIM_COMPID == d.MAV_COMP_ID_USER1
    ids = [VEHICLE_SYSID(n) for n in range(1, codec.MAX_UAVS + 1)]
    ids += [AGENT_SYSID(n) for n in range(1, codec.MAX_UAVS + 1)]
    ids += [GCS_SYSID, codec.SIM_SYSID]
    assert len(set(ids)) == len(ids)
    assert not set(ids) & {0, 245, 255}
    assert all(codec.uav_number(VEHICLE_SYSID(n)) == n == codec.uav_number(AGENT_SYSID(n)) for n in (1, 7, 99))
    for bad in (0, 100, 200, 255):
        with pytest.raises(ValueError):
            codec.uav_number(bad)
    with pytest.raises(ValueError):
        VEHICLE_SYSID(0)
    with pytest.raises(ValueError):
        AGENT_SYSID(100)


# --------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------


def _generate_in_subprocess(out: Path, hashseed: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONHASHSEED=hashseed)
    code = "import sys; from cotrack.mavlink.dialect import generate_module; generate_module(sys.argv[1])"
    return subprocess.Popen([sys.executable, "-c", code, str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_generation_is_deterministic(tmp_path, d):
    """Two generations (different hash seeds, different folders) give byte-identical modules."""
    outs = [tmp_path / "a", tmp_path / "b"]
    procs = []
    for out, seed in zip(outs, ("1", "2")):
        out.mkdir()
        procs.append(_generate_in_subprocess(out, seed))
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err.decode()
    a, b = ((o / "cotrack.py").read_bytes() for o in outs)
    assert a == b
    assert a == Path(d.__file__).read_bytes()  # and equal to the cached module in use
    assert sorted(p.name for o in outs for p in o.iterdir()) == ["cotrack.py", "cotrack.py"]  # no leftovers
    assert b"COTRACK_TARGET_DETECTION" in a and b'DIALECT = "cotrack"' in a and b'WIRE_PROTOCOL_VERSION = "2.0"' in a


def test_concurrent_generation_from_seven_processes(tmp_path, d):
    cache = tmp_path / "empty-cache"
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=7, mp_context=ctx) as pool:
        # each worker generates (or finds) the module, imports it and round-trips a message
        paths = set(pool.map(dialect_mod.generate_and_check, [str(cache)] * 7))
    assert len(paths) == 1
    path = Path(paths.pop())
    assert path.parent.parent == cache
    # one key directory holding exactly the module and its XML: no temporary leftovers
    assert [p.name for p in cache.iterdir()] == [path.parent.name]
    assert sorted(p.name for p in path.parent.iterdir() if p.name != "__pycache__") == ["cotrack.py", "cotrack.xml"]
    assert path.read_bytes() == Path(d.__file__).read_bytes()
    assert (path.parent / "cotrack.xml").read_bytes() == dialect_mod.XML_PATH.read_bytes()


def test_cache_location_and_repair(tmp_path, monkeypatch):
    monkeypatch.setenv("COTRACK_CACHE_DIR", str(tmp_path / "c"))
    assert dialect_mod.cache_root() == tmp_path / "c"
    monkeypatch.delenv("COTRACK_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert dialect_mod.cache_root() == tmp_path / "xdg" / "cotrack" / "mavlink"
    path = dialect_mod.ensure_generated(tmp_path / "c")
    good = path.read_bytes()
    path.write_bytes(b"damaged")
    assert dialect_mod.ensure_generated(tmp_path / "c").read_bytes() == b"damaged"  # trusted as is ...
    # work directories of killed generators are removed once stale, live ones are left alone
    stale, live = path.parent / ".gen-killed", path.parent / ".gen-running"
    stale.mkdir()
    live.mkdir()
    os.utime(stale, (time.time() - 3600, time.time() - 3600))
    assert dialect_mod.ensure_generated(tmp_path / "c", force=True).read_bytes() == good  # ... until forced
    assert not stale.exists() and live.exists()


def test_bytecode_is_cached_even_when_python_writes_none(tmp_path, monkeypatch):
    """A process started with PYTHONDONTWRITEBYTECODE=1 leaves the dialect's bytecode for the next one."""
    import importlib.util
    cache = tmp_path / "cache"
    env = {**os.environ, "COTRACK_CACHE_DIR": str(cache), "PYTHONDONTWRITEBYTECODE": "1"}
    # which loaders compiled source in the process: py_compile's ("<py_compile>") or an import's (module name)
    probe = ("import json, importlib.machinery as m; calls = []; f = m.SourceFileLoader.source_to_code\n"
             "m.SourceFileLoader.source_to_code = lambda self, *a, **k: calls.append(self.name) or f(self, *a, **k)\n"
             "from cotrack.mavlink.dialect import load_dialect\n"
             "print(json.dumps([load_dialect().__file__, calls]))")

    def run() -> tuple[Path, list[str]]:
        r = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        path, calls = json.loads(r.stdout.strip().splitlines()[-1])
        return Path(path), calls

    src, calls = run()
    assert "<py_compile>" in calls and dialect_mod.MODULE_NAME not in calls  # written once, then imported
    pyc = Path(importlib.util.cache_from_source(str(src)))

    def header_matches_source() -> bool:  # what the import system checks before it uses the file
        head, st = pyc.read_bytes()[:16], src.stat()
        return (head[:4] == importlib.util.MAGIC_NUMBER and int.from_bytes(head[4:8], "little") == 0
                and int.from_bytes(head[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF
                and int.from_bytes(head[12:16], "little") == st.st_size)

    assert pyc.is_file() and header_matches_source()
    stamp = pyc.stat().st_mtime_ns
    _, calls = run()  # the next process imports the module without compiling it
    assert "<py_compile>" not in calls and dialect_mod.MODULE_NAME not in calls, calls
    assert pyc.stat().st_mtime_ns == stamp
    # a source replaced after the bytecode was written (a racing generator renaming identical content
    # over it) gets fresh bytecode, even though the bytecode file is the newer one: here the source's time
    # moves 10 s back, so it differs from the header's whole second and stays older than the bytecode file
    t_src = src.stat().st_mtime_ns - 10 * 10**9
    os.utime(src, ns=(t_src, t_src))
    assert not header_matches_source() and pyc.stat().st_mtime_ns > t_src
    assert dialect_mod.ensure_bytecode(src) == pyc and header_matches_source()
    stamp = pyc.stat().st_mtime_ns
    assert dialect_mod.ensure_bytecode(src) == pyc and pyc.stat().st_mtime_ns == stamp  # current: left alone
    pyc.unlink()

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Read-only file system")
    monkeypatch.setattr(dialect_mod.py_compile, "compile", read_only)
    assert dialect_mod.ensure_bytecode(src) is None and not pyc.exists()


def test_mavlink2_is_switched_on_before_mavutil():
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    code = ("import cotrack.mavlink, os; from pymavlink import mavutil; "
            "print(os.environ['MAVLINK20'], mavutil.mavlink.WIRE_PROTOCOL_VERSION)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1", "2.0"]


def test_install_dialect_lets_mavlogdump_decode(tmp_path, d):
    mavlogdump = shutil.which("mavlogdump.py") or str(Path(sys.executable).with_name("mavlogdump.py"))
    assert Path(mavlogdump).is_file(), "mavlogdump.py ships with pymavlink"
    target = tmp_path / "v20"
    installed = dialect_mod.install_dialect(target)
    assert installed == target / "cotrack.py"
    assert installed.read_bytes() == Path(d.__file__).read_bytes()
    assert {"cotrack.xml", "common.xml", "standard.xml", "minimal.xml"} <= {p.name for p in target.iterdir()}
    # a telemetry log: 8-byte big-endian microseconds before each frame
    ep = MavEndpoint(VEHICLE_SYSID(2), codec.CAMERA_COMPID)
    msgs = codec.bearing_messages(ep, 1_500_000, 2, [10, 20, -80], 0.02, [3, 4], [0.1, -2.0], [0.7, 0.6])
    msgs.append(codec.estimate_message(ep, 1_600_000, GCS_SYSID, 3, [1, 2, 3, 4], np.eye(4)))
    log = tmp_path / "flight.tlog"
    log.write_bytes(b"".join(struct.pack(">Q", 1_700_000_000_000_000 + i) + ep.encode(m) for i, m in enumerate(msgs)))
    # mavlogdump imports pymavlink.dialects.v20.<dialect>: point that package at our folder
    code = ("import runpy, sys, pymavlink.dialects.v20 as v; v.__path__.insert(0, sys.argv[1]); "
            "sys.argv = [sys.argv[2], '--dialect', 'cotrack', sys.argv[3]]; runpy.run_path(sys.argv[0], run_name='__main__')")
    out = subprocess.run([sys.executable, "-c", code, str(target), mavlogdump, str(log)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("COTRACK_BEARING") == 1 and out.stdout.count("COTRACK_TARGET_ESTIMATE") == 1
    assert "source_sysid : 2" in out.stdout and "target_id : [3, 4" in out.stdout


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------


@pytest.mark.parametrize("name", PROJECT_MESSAGES + STANDARD_MESSAGES)
def test_every_message_round_trips(d, name):
    rng = np.random.default_rng(sum(map(ord, name)))  # seeded per message type
    tx = MavEndpoint(VEHICLE_SYSID(3), codec.VEHICLE_COMPID)
    rx = Decoder()
    for i in range(5):
        msg = _random_message(d, name, rng)
        frame = tx.encode(msg)
        assert len(frame) <= 10 + codec.MAX_PAYLOAD + 2
        (got,) = rx.feed(frame)
        _assert_fields_equal(msg, got)
        assert (got.get_srcSystem(), got.get_srcComponent(), got.get_seq()) == (3, 1, i)
    assert not rx.errors


def test_heartbeat_of_a_fixed_wing(d):
    tx = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID)
    hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_FIXED_WING, d.MAV_AUTOPILOT_GENERIC,
                                     d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, d.MAV_STATE_ACTIVE, 3)
    (got,) = Decoder().feed(tx.encode(hb))
    assert got.get_type() == "HEARTBEAT" and got.type == d.MAV_TYPE_FIXED_WING and got.system_status == d.MAV_STATE_ACTIVE
    frame = tx.encode(hb)
    assert frame[0] == d.PROTOCOL_MARKER_V2  # MAVLink 2 framing even for an id below 256


def test_helpers_round_trip_through_the_wire(d):
    rng = np.random.default_rng(11)
    tx = MavEndpoint(VEHICLE_SYSID(2), codec.CAMERA_COMPID)
    rx = Decoder()
    f32 = np.float32

    x = rng.normal(size=4) * [100, 5, 100, 5]
    A = rng.normal(size=(4, 4))
    P = A @ A.T + 0.5 * np.eye(4)
    (m,) = rx.feed(tx.encode(codec.estimate_message(tx, 123, AGENT_SYSID(2), 7, x, P, flags=d.COTRACK_ESTIMATE_FLAGS_UPDATED)))
    e = codec.estimate_from_message(m)
    assert (e.time_usec, e.source_sysid, e.target_id, e.flags) == (123, 102, 7, 2)
    np.testing.assert_array_equal(e.x, x.astype(f32))
    np.testing.assert_allclose(e.P, P, rtol=1e-6, atol=0)
    assert np.all(np.linalg.eigvalsh(e.P) > 0)

    state = [10.0, -20.0, 0.3, 0.1, 100.0]
    u = [0.1, -0.2, 0.3]
    (m,) = rx.feed(tx.encode(codec.plan_message(tx, 9_000_000, 2, 1.5, state, u, [4, -1, 6], cluster_id=1, w2=0.25)))
    p = codec.plan_from_message(m)
    assert (p.time_usec, p.uav_sysid, p.cluster_id) == (9_000_000, 2, 1)
    np.testing.assert_array_equal(p.roll_cmd, np.float32(u))
    np.testing.assert_array_equal(p.gimbal_target, [4, -1, 6])
    np.testing.assert_array_equal(p.state, np.float32(state))
    assert m.gimbal_target[3:] == [-1] * 5 and p.period_s == 1.5 and p.w2 == 0.25

    (m,) = rx.feed(tx.encode(codec.link_status_message(tx, 5, 2, 0.8, 0.75, [1, GCS_SYSID], 40, 30, 10)))
    assert codec.path_from_link_status(m) == [1, 200] and m.hops == 2
    assert (m.sent, m.delivered, m.dropped) == (40, 30, 10) and m.link_probability == f32(0.8)
    assert not rx.errors


def test_cov4_packing_order_and_inverse():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4))
    P = A @ A.T
    v = codec.pack_cov4(P)
    assert len(v) == 10
    assert v == [P[0, 0], P[0, 1], P[0, 2], P[0, 3], P[1, 1], P[1, 2], P[1, 3], P[2, 2], P[2, 3], P[3, 3]]
    np.testing.assert_array_equal(codec.unpack_cov4(v), P)
    # asymmetric round-off is averaged, not taken from one triangle
    Q = P.copy()
    Q[0, 1] += 1e-3
    assert codec.pack_cov4(Q)[1] == pytest.approx(P[0, 1] + 5e-4)
    with pytest.raises(ValueError):
        codec.pack_cov4(np.eye(3))
    with pytest.raises(ValueError):
        codec.unpack_cov4([1.0] * 9)


@pytest.mark.parametrize("k", [0, 1, MAX_DETECTIONS, MAX_DETECTIONS + 1, 3 * MAX_DETECTIONS, 57])
def test_detection_frames_split_and_reassemble(k):
    rng = np.random.default_rng(k)
    tx = MavEndpoint(VEHICLE_SYSID(4), codec.CAMERA_COMPID)
    rx = Decoder()
    state = rng.normal(size=8)
    ids = rng.permutation(1000)[:k]
    px = rng.normal(0.0, 400.0, (k, 2))
    msgs = codec.detection_messages(tx, 42_000_000, 17, state, ids, px, camera_id=1)
    parts = max(1, -(-k // MAX_DETECTIONS))
    assert len(msgs) == parts and [m.part for m in msgs] == list(range(parts))
    assert all(m.parts == parts and m.count <= MAX_DETECTIONS for m in msgs)
    got = rx.feed(b"".join(tx.encode(m) for m in msgs))
    assert len(got) == parts and not rx.errors
    # any order and duplicates reassemble to the same frame
    st_, ids_, px_ = codec.detections_from_messages(got[::-1] + got[:1])
    np.testing.assert_array_equal(ids_, ids)
    np.testing.assert_array_equal(px_, px.astype(np.float32).reshape(-1, 2))
    np.testing.assert_array_equal(st_, state.astype(np.float32))
    assert all(got[0].time_usec == 42_000_000 and m.frame_seq == 17 and m.camera_id == 1 for m in got)
    if parts > 1:  # a lost part costs only its own detections
        _, ids_lost, _ = codec.detections_from_messages(got[1:])
        np.testing.assert_array_equal(ids_lost, ids[MAX_DETECTIONS:])
        with pytest.raises(ValueError):
            codec.detections_from_messages([got[0], codec.detection_messages(tx, 1, 18, state, [], [])[0]])


def test_bearing_and_truth_batches_split_and_reassemble():
    rng = np.random.default_rng(5)
    tx = MavEndpoint(AGENT_SYSID(1), codec.AGENT_COMPID)
    rx = Decoder()
    k = 2 * MAX_BEARINGS + 3
    ids = np.arange(k) + 100
    az = rng.uniform(-np.pi, np.pi, k)
    el = rng.uniform(0.1, 1.5, k)
    p = [120.0, -40.0, -100.0]
    msgs = codec.bearing_messages(tx, 77, 1, p, 0.01, ids, az, el)
    assert len(msgs) == 3 and [m.count for m in msgs] == [MAX_BEARINGS, MAX_BEARINGS, 3]
    got = rx.feed(b"".join(tx.encode(m) for m in msgs))
    rows = [r for m in got for r in codec.bearings_from_message(m)]
    assert [r[0] for r in rows] == ids.tolist()
    np.testing.assert_array_equal([r[1] for r in rows], az.astype(np.float32))
    np.testing.assert_array_equal([r[2] for r in rows], el.astype(np.float32))
    assert all((m.source_sysid, m.p_north, m.p_down, m.sigma) == (1, 120.0, -100.0, np.float32(0.01)) for m in got)
    assert codec.bearing_messages(tx, 77, 1, p, 0.01, [], [], []) == []

    t = MAX_TRUTH + 4
    pos = rng.normal(0, 500, (t, 2))
    vel = rng.normal(0, 5, (t, 2))
    msgs = codec.truth_messages(tx, 88, np.arange(t), pos, vel)
    assert [m.count for m in msgs] == [MAX_TRUTH, 4]
    got = rx.feed(b"".join(tx.encode(m) for m in msgs))
    rows = np.array([r for m in got for r in codec.truth_from_message(m)])
    np.testing.assert_array_equal(rows[:, 0], np.arange(t))
    np.testing.assert_array_equal(rows[:, 1:3], pos.astype(np.float32))
    np.testing.assert_array_equal(rows[:, 3:5], vel.astype(np.float32))
    assert not rx.errors


def test_helpers_refuse_inconsistent_input():
    with pytest.raises(ValueError):
        codec.detection_messages(None, 0, 0, np.zeros(7), [1], [[0, 0]])
    with pytest.raises(ValueError):
        codec.detection_messages(None, 0, 0, np.zeros(8), [1, 2], [[0, 0]])
    with pytest.raises(ValueError):
        codec.bearing_messages(None, 0, 1, [0, 0, 0], 0.1, [1, 2], [0.1], [0.1, 0.2])
    with pytest.raises(ValueError):
        codec.bearing_messages(None, 0, 1, [0, 0, 0], 0.1, [70000], [0.1], [0.2])
    with pytest.raises(ValueError, match=r"in 0\.\.65535"):
        codec.bearing_messages(None, 0, 1, [0, 0, 0], 0.1, [3, -1], [0.1, 0.1], [0.2, 0.2])
    with pytest.raises(ValueError, match="integers"):
        codec.bearing_messages(None, 0, 1, [0, 0, 0], 0.1, [1.5], [0.1], [0.2])
    with pytest.raises(ValueError):
        codec.plan_message(None, 0, 1, 1.0, np.zeros(5), np.zeros(9))
    with pytest.raises(ValueError):
        codec.link_status_message(None, 0, 1, 0.5, 0.5, list(range(1, 10)), 0, 0, 0)
    with pytest.raises(ValueError):
        codec.truth_messages(None, -1, [1], [[0, 0]], [[0, 0]])


def test_stamp_gives_in_memory_messages_a_header():
    ep = MavEndpoint(AGENT_SYSID(3), codec.AGENT_COMPID)
    m = codec.bearing_messages(ep, 1, 3, [0, 0, -50], 0.01, [1], [0.0], [0.5])[0]
    assert m.get_srcSystem() == 0
    ep.stamp(m)
    assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (103, 191, 0)
    (got,) = Decoder().feed(ep.encode(m))
    assert got.get_seq() == 1  # stamping advanced the sequence like a send


# --------------------------------------------------------------------------
# Robust decoding
# --------------------------------------------------------------------------


def _frames(n: int = 4) -> tuple[MavEndpoint, list[bytes]]:
    ep = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID)
    rng = np.random.default_rng(9)
    msgs = codec.bearing_messages(ep, 5, 1, [1, 2, -30], 0.01, np.arange(n), rng.normal(size=n), rng.normal(size=n))
    msgs += codec.detection_messages(ep, 6, 1, rng.normal(size=8), [3], [[10.0, -5.0]])
    return ep, [ep.encode(m) for m in msgs]


@settings(max_examples=300, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(min_size=1, max_size=600))
def test_decoder_never_raises_on_random_bytes_and_accounts_for_them(data):
    dec = Decoder()
    out = dec.feed(data)
    # every datagram is accounted for: a message or at least one counted drop
    assert len(out) + sum(dec.errors.values()) >= 1
    assert dec.pending == 0


@settings(max_examples=100, derandomize=True, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=12))
def test_stream_decoder_never_raises_on_random_chunks(chunks):
    dec = Decoder(stream=True)
    _, frames = _frames()
    for c in chunks + frames:
        dec.feed(c)
    assert dec.received <= len(chunks) * 8 + len(frames)


def _parse_char_reference(dec: Decoder, data: bytes) -> list[Any]:
    """pymavlink's own robust parse of one datagram (``parse_char``, as the stream path uses it), with
    the datagram rule that a trailing partial frame is ``truncated``: what :meth:`Decoder.feed` must equal."""
    out = dec.feed(data)
    if dec.pending:
        dec.errors["truncated"] += 1
        dec._reset()
    return out


def _hostile_datagrams(seed: int, n: int) -> list[bytes]:
    """Batches of real frames (plain, signed with the right and a wrong key, MAVLink 1), then mutated:
    flipped bytes, junk before and between frames, cut short, a length or flags byte changed."""
    rng = np.random.default_rng(seed)
    _, frames = _frames()
    signed = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID, KEY, initial_timestamp=T0)
    forged = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID, OTHER_KEY, initial_timestamp=T0)
    hb = dialect_mod.load_dialect().MAVLink_heartbeat_message(1, 0, 0, 0, 0, 3)
    pool = frames + [signed.encode(_bearing(signed, t)) for t in range(6)] + [forged.encode(_bearing(forged))]
    pool.append(hb.pack(MavEndpoint(1, 1).mav, force_mavlink1=True))
    out = []
    for _ in range(n):
        picks = rng.choice(len(pool), int(rng.integers(1, 6)))
        parts = [bytearray(pool[k]) for k in picks]
        if rng.random() < 0.5:  # a fresh signed frame: the old ones are replays by now
            parts.insert(int(rng.integers(0, len(parts) + 1)), bytearray(signed.encode(_bearing(signed))))
        for part in parts:
            kind = rng.integers(0, 6)
            if kind == 1:
                part[int(rng.integers(0, len(part)))] ^= int(rng.integers(1, 256))
            elif kind == 2:
                part[0:0] = rng.integers(0, 256, int(rng.integers(1, 5))).astype(np.uint8).tobytes()
            elif kind == 3:
                part[1] = int(rng.integers(0, 256))
            elif kind == 4:
                part[2] = int(rng.integers(0, 4))
        dg = b"".join(parts)
        if rng.random() < 0.2:
            dg = dg[: int(rng.integers(0, len(dg) + 1))]
        out.append(dg)
    return out


@pytest.mark.parametrize("key", [None, KEY])
def test_datagram_parsing_equals_pymavlinks_parse_char(key):
    """The datagram path splits frames itself and calls pymavlink's ``decode``: on 3,000 hostile
    datagrams it returns the same messages (byte for byte) and counts the same drops, by reason,
    as pymavlink's ``parse_char``, signing and replay state included."""
    fast = Decoder(key, initial_timestamp=T0)
    ref = Decoder(key, initial_timestamp=T0, stream=True)
    for dg in _hostile_datagrams(7, 3000):
        got = [bytes(m.get_msgbuf()) for m in fast.feed(dg)]
        want = [bytes(m.get_msgbuf()) for m in _parse_char_reference(ref, dg)]
        assert got == want, dg.hex()
        assert fast.errors == ref.errors, dg.hex()
    assert fast.received == ref.received > 500
    assert len(set(fast.errors)) >= (6 if key else 5), fast.errors  # the corpus reaches most drop reasons


def test_truncated_frames_are_counted():
    _, frames = _frames()
    frame = frames[0]
    for k in range(1, len(frame)):
        dec = Decoder()
        assert dec.feed(frame[:k]) == []
        assert dec.errors == {"truncated": 1}
        assert dec.feed(frame) != []  # the parser recovered
    # in stream mode the two halves make the message
    dec = Decoder(stream=True)
    assert dec.feed(frame[:17]) == [] and dec.pending == 17
    assert len(dec.feed(frame[17:])) == 1 and not dec.errors


def test_bad_checksums_are_counted_and_the_next_frame_still_decodes():
    rng = np.random.default_rng(21)
    _, frames = _frames()
    frame, good = frames[0], frames[1]
    for pos in rng.choice(np.arange(10, len(frame)), 30, replace=False):  # payload and CRC bytes
        bad = bytearray(frame)
        bad[pos] ^= int(rng.integers(1, 256))
        dec = Decoder()
        out = dec.feed(bytes(bad) + good)
        assert dec.errors == {"bad_crc": 1}
        assert len(out) == 1 and out[0].get_msgbuf() == bytearray(good)


def test_every_corrupted_byte_is_detected():
    """Flip each byte of a frame: it is never returned as a message, the drop is always counted."""
    _, frames = _frames()
    frame = frames[-1]
    for pos in range(len(frame)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(frame)
            bad[pos] ^= flip
            dec = Decoder()
            out = dec.feed(bytes(bad))
            assert out == [] and sum(dec.errors.values()) >= 1, (pos, flip, out)


def test_junk_and_unknown_ids_are_counted(d):
    ep, frames = _frames()
    dec = Decoder()
    out = dec.feed(b"\x00\x01junk" + frames[0] + b"\x33" * 5 + frames[1])
    assert len(out) == 2 and dec.errors == {"bad_prefix": 2}
    unknown = bytearray(frames[0])
    unknown[7:10] = (59999).to_bytes(3, "little")  # an id in no dialect we know
    dec = Decoder()
    assert dec.feed(bytes(unknown)) == [] and dec.errors == {"unknown_id": 1}


# --------------------------------------------------------------------------
# Signing
# --------------------------------------------------------------------------


def _bearing(ep: MavEndpoint, t: int = 1):
    return codec.bearing_messages(ep, t, 1, [0, 0, -50], 0.01, [1, 2], [0.1, 0.2], [0.3, 0.4])[0]


def test_signing_accepts_signed_and_drops_the_rest(d):
    tx = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID, KEY, initial_timestamp=T0)
    rx = Decoder(KEY, initial_timestamp=T0)
    unsigned = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID)
    wrong = MavEndpoint(VEHICLE_SYSID(1), codec.VEHICLE_COMPID, OTHER_KEY, initial_timestamp=T0 + 10**9)

    good = tx.encode(_bearing(tx))
    assert good[2] & d.MAVLINK_IFLAG_SIGNED and len(good) == len(unsigned.encode(_bearing(unsigned))) + 13
    (m,) = rx.feed(good)
    assert m.get_signed() and not rx.errors

    assert rx.feed(unsigned.encode(_bearing(unsigned))) == []
    hb = d.MAVLink_heartbeat_message(d.MAV_TYPE_FIXED_WING, 0, 0, 0, 0, 3)
    assert rx.feed(hb.pack(unsigned.mav, force_mavlink1=True)) == []  # MAVLink 1 cannot be signed
    assert rx.errors == {"unsigned": 2}

    # a forged frame (wrong key) with a far-future timestamp on the same stream ...
    assert rx.feed(wrong.encode(_bearing(wrong))) == []
    assert rx.errors["bad_signature"] == 1
    # ... does not poison the stream: genuine frames still pass
    assert len(rx.feed(tx.encode(_bearing(tx)))) == 1

    assert rx.feed(good) == []  # replayed frame
    assert rx.errors["replay"] == 1

    # a new stream more than a minute older than the receiver's clock is stale
    old = MavEndpoint(VEHICLE_SYSID(2), codec.VEHICLE_COMPID, KEY, initial_timestamp=T0 - 61 * 100_000)
    assert rx.feed(old.encode(_bearing(old))) == []
    assert rx.errors == {"unsigned": 2, "bad_signature": 1, "replay": 2}
    assert rx.received == 2


def test_signed_endpoints_talk_both_ways_and_unsigned_decoders_still_read():
    a = MavEndpoint(AGENT_SYSID(1), codec.AGENT_COMPID, KEY, link_id=1)
    b = MavEndpoint(GCS_SYSID, codec.GCS_COMPID, KEY, link_id=2)
    for t in range(3):
        assert len(b.feed(a.encode(_bearing(a, t)))) == 1
        assert len(a.feed(b.encode(_bearing(b, t)))) == 1
    assert not a.errors and not b.errors
    assert len(Decoder().feed(a.encode(_bearing(a)))) == 1  # signature ignored without a key
    # outgoing timestamps never fall behind the newest received one
    before = a.mav.signing.timestamp
    ahead = MavEndpoint(GCS_SYSID, codec.GCS_COMPID, KEY, initial_timestamp=before + 10**6)
    assert len(a.feed(ahead.encode(_bearing(ahead)))) == 1
    assert a.mav.signing.timestamp == before  # unchanged until it sends
    a.encode(_bearing(a))
    assert a.mav.signing.timestamp == ahead.mav.signing.timestamp  # raised to the received one, + 1 sent


def test_allow_unsigned_ids(d):
    rx = Decoder(KEY, allow_unsigned_ids=[d.MAVLINK_MSG_ID_RADIO_STATUS], initial_timestamp=T0)
    radio = MavEndpoint(VEHICLE_SYSID(1), codec.RADIO_COMPID)
    rs = d.MAVLink_radio_status_message(200, 190, 50, 255, 40, 0, 0)
    assert len(rx.feed(radio.encode(rs))) == 1
    assert rx.feed(radio.encode(_bearing(radio))) == [] and rx.errors == {"unsigned": 1}


def test_signing_keys(tmp_path):
    with pytest.raises(ValueError):
        MavEndpoint(1, 1, b"short")
    f = tmp_path / "key"
    f.write_text(KEY.hex() + "\n")
    assert codec.load_signing_key(f) == KEY
    f.write_text("cotrack test key\n")
    assert codec.load_signing_key(f) == KEY
    f.write_text("  \n")
    with pytest.raises(ValueError):
        codec.load_signing_key(f)
    assert abs(codec.signing_timestamp_now() - (time.time() - 1420070400) * 1e5) < 1e6
