"""``cotrack fuzz TARGET``: a seeded, bounded fuzzer of what the services accept from the network.

Targets
-------
``cores``
    In-process: one mission of the scenario (:class:`missions.runner.Mission`,
    the three cores on the in-memory bus) runs frame by frame, and between
    frames hostile messages, decoded by :class:`~cotrack.mavlink.codec.Decoder`
    exactly as they would arrive, are handed straight to
    :meth:`SimBridgeCore.handle`, :meth:`AgentCore.handle` and
    :meth:`GcsCore.handle` (the ``BAD_DATA`` objects pymavlink's robust parser
    makes from junk too); the junk bytes themselves go to a decoder.
``sim_bridge``, ``gcs``, ``uav_agent``
    Real processes: the fuzzer starts ``cotrack sitl`` on free ports with the
    last UAV's agent left to the fuzzer (``--external-agent``), plays that
    agent (heartbeats, so the mission clock starts) and then sprays the
    target's ports: the simulator's vehicle ports; the gcs's radio and
    monitor ports; the agents' radio traffic (the fuzzer is a hostile team
    member whose frames the radio relays) and their own sockets. With
    ``connect=B`` it fuzzes a SITL already running at base port ``B``
    instead (an outsider then: no agent identity of its own).

Frames
------
At least half are *valid* frames (correct checksum; signed with the key when
signing is on) carrying hostile values: NaN, infinities, float32 extremes,
out-of-range integers, absurd counts and time stamps, in every message type
the target acts on (SET_ATTITUDE_TARGET, GIMBAL_MANAGER_SET_PITCHYAW,
SET_MODE, COMMAND_LONG, PARAM_SET / _REQUEST_*, FILE_TRANSFER_PROTOCOL,
MISSION_REQUEST_LIST, the COTRACK_* messages, telemetry the agents and the
gcs read, HEARTBEAT / SYSTEM_TIME / STATUSTEXT of the runners' own protocol)
from known and unknown system ids, plus floods (bursts of valid frames).
The rest is invalid: random bytes, truncated frames, frames whose length
field claims more than they carry, bad checksums, unknown incompatibility
flags, unknown message ids and, with signing, unsigned, wrongly signed
(another key, or a signed frame altered after signing) and replayed frames.

Checks
------
Every service stays up (process alive; heartbeats still heard from the
simulator's vehicles and the gcs; the agents' status still updated and their
commands still reaching the vehicles), its control loop keeps its deadline
(the simulator's ``deadline`` statistics: frames started late, the agents'
command lags and the services' tick lags in whole control periods; the
agents' plans over their wall-time budget), the vehicles' state stays finite
and within limits (``|roll| <= phi_max`` in every ATTITUDE the fuzzer reads
and every row of the truth trace), and every rejected input is counted by
reason (the decoders' and sockets' per-link drops, the cores' ``rejected``
counters, the runners' dropped impostors). :func:`fuzz` returns all of it
as one JSON-able dictionary (``cotrack fuzz ... --json``).

Everything random comes from one ``numpy.random.Generator`` seeded with
``seed``; the session is bounded by ``seconds`` of wall time (and
``max_packets``).
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.argtypes import path_arg
from cotrack.config import Scenario, load_scenario
from cotrack.files import output_dir_refusal
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from missions.sitl import pid_alive

__all__ = ["TARGETS", "INVALID_KINDS", "SIGNING_KINDS", "VALID_KINDS", "HOSTILE_FLOATS", "FrameFactory",
           "fuzz", "fuzz_cores", "fuzz_service", "flood", "register", "build_parser", "main"]

TARGETS = ("sim_bridge", "uav_agent", "gcs", "cores")
#: The most the paced fuzzer may fall behind its rate and make up at once [s] (a burst of 50 ms of datagrams).
MAX_CATCH_UP_S = 0.05

#: Invalid frame kinds and the decoder reason each must be counted under (None: any reason).
INVALID_KINDS: dict[str, str | None] = {
    "random_bytes": None,
    "truncated": "truncated",
    "oversized": None,      # length field larger than the frame: truncated, or a bad checksum
    "bad_crc": "bad_crc",
    "bad_flags": "bad_flags",
    "unknown_id": "unknown_id",
}
#: Invalid only when signing is on.
SIGNING_KINDS: dict[str, str] = {"unsigned": "unsigned", "bad_signature": "bad_signature", "replay": "replay"}
#: Valid frames: hostile values, unknown system ids, floods (bursts of valid frames).
VALID_KINDS = ("hostile", "unknown_sysid", "flood")

#: Float values a hostile sender favours (float32-representable, so the frame packs).
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45, 1e30, -1e30, 1e6, -1e6,
                  math.pi, -math.pi, 7.0, -7.0, 100.0)

_INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
               "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
               "int64_t": (-2**63, 2**63 - 1), "char": (0, 255), "uint8_t_mavlink_version": (0, 255)}

#: Message types each target acts on (plus a few it must merely survive).
SIM_TYPES = ("SET_ATTITUDE_TARGET", "GIMBAL_MANAGER_SET_PITCHYAW", "SET_MODE", "COMMAND_LONG", "PARAM_SET",
             "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "MISSION_REQUEST_LIST", "FILE_TRANSFER_PROTOCOL",
             "HEARTBEAT", "SYSTEM_TIME", "COTRACK_PLAN", "COTRACK_BEARING", "COTRACK_TARGET_DETECTION")
AGENT_TYPES = ("COTRACK_BEARING", "COTRACK_PLAN", "COTRACK_TARGET_ESTIMATE", "COTRACK_TARGET_DETECTION",
               "LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT", "STATUSTEXT", "SET_ATTITUDE_TARGET")
GCS_TYPES = ("COTRACK_BEARING", "COTRACK_PLAN", "COTRACK_TARGET_ESTIMATE", "COTRACK_LINK_STATUS",
             "COTRACK_TARGET_TRUTH", "LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT", "HEARTBEAT",
             "SYSTEM_TIME", "STATUSTEXT", "SET_ATTITUDE_TARGET", "COMMAND_LONG", "SET_MODE", "PARAM_SET")

_PARAM_NAMES = (b"SYSID_THISMAV", b"AIRSPEED", b"ROLL_LIMIT_DEG", b"ROLL_GAIN", b"CAM_FOV", b"CAM_RANGE",
                b"CAM_RATE", b"FS_CMD_TMO", b"WP_LOITER_RAD", b"NO_SUCH_PARAM", b"")
_COMMANDS = (176, 511, 512, 520, 400, 0, 65535)
_MODES = (11, 12, 15, 0, 10, 99, 2**32 - 1)
#: Share of frames sent as valid (at least half, as the brief of this fuzzer requires).
VALID_SHARE = 0.6
#: A filter's clock further ahead of the mission's than this [s] was pushed by a hostile time stamp.
_CLOCK_SLACK_S = 1.0
#: How long ``--connect`` waits for a heartbeat of the running SITL before refusing to fuzz it [s].
CONNECT_WAIT_S = 5.0


# --------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------


def _crc(frame: bytearray, extra: int) -> int:
    from pymavlink.generator import mavcrc

    ln = frame[1]
    c = mavcrc.x25crc(bytes(frame[1:10 + ln]))
    c.accumulate(bytes([extra & 0xFF]))
    return int(c.crc)


def _recrc(frame: bytes, extra: int) -> bytes:
    """``frame`` (MAVLink 2, unsigned) with its checksum recomputed with CRC extra ``extra``."""
    b = bytearray(frame)
    ln = b[1]
    b[10 + ln:12 + ln] = struct.pack("<H", _crc(b, extra))
    return bytes(b[:12 + ln])


@dataclass
class FrameFactory:
    """Builds the fuzzer's frames from one random generator (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
        For plausible ids (vehicles, agents, targets) and limits.
    rng : numpy.random.Generator
    types : sequence of str
        Message types of the valid hostile frames.
    sources : sequence of (int, int)
        ``(system, component)`` identities the valid frames claim.
    signing_key : bytes, optional
        Valid frames are signed with it, and the signing kinds are used.
    dialect : module, optional
    now : callable, optional
        The simulated time the fuzzer believes it is (for plausible stamps).
    """

    scenario: Scenario
    rng: np.random.Generator
    types: Sequence[str]
    sources: Sequence[tuple[int, int]]
    signing_key: bytes | None = None
    dialect: ModuleType | None = None
    now: Callable[[], float] = lambda: 0.0

    def __post_init__(self) -> None:
        self.d = load_dialect() if self.dialect is None else self.dialect
        self._classes = {t: getattr(self.d, f"MAVLink_{t.lower()}_message") for t in self.types}
        self._endpoints: dict[tuple[int, int], codec.MavEndpoint] = {}
        self._plain: dict[tuple[int, int], codec.MavEndpoint] = {}
        self._wrong: dict[tuple[int, int], codec.MavEndpoint] = {}
        self._wrong_key = bytes(self.rng.integers(0, 256, 32, dtype=np.uint8))
        self._replayable: list[bytes] = []
        # Where each replayable frame went: a replay goes back to the same port, so it tests that link's
        # replay window (the same frame on another link of the process is another link's first sight).
        self.sent_to: dict[bytes, tuple[str, int]] = {}
        self.n_uav = self.scenario.uavs.count
        self.n_targets = self.scenario.targets.count
        self._all_classes = [c for c in self.d.mavlink_map.values()
                             if c.id < 58000 and c.msgname not in ("BAD_DATA", "UNKNOWN")]

    # ---------------------------------------------------------- values

    def _float(self) -> float:
        if self.rng.random() < 0.6:
            return float(HOSTILE_FLOATS[self.rng.integers(len(HOSTILE_FLOATS))])
        return float(np.float32(self.rng.normal() * 10.0 ** self.rng.integers(0, 5)))

    def _int(self, ftype: str) -> int:
        lo, hi = _INT_RANGES.get(ftype, (0, 255))
        r = self.rng.random()
        if r < 0.35:
            return int((lo, hi, 0, 1, hi - 1)[self.rng.integers(5)]) if lo < 0 or hi > 1 else lo
        return int(self.rng.integers(lo, hi, endpoint=True, dtype=np.uint64 if ftype == "uint64_t" else np.int64))

    def _field(self, ftype: str, length: int) -> Any:
        if ftype == "char":
            n = length or 1
            if self.rng.random() < 0.5:
                return _PARAM_NAMES[self.rng.integers(len(_PARAM_NAMES))][:n]
            return bytes(self.rng.integers(0, 256, n, dtype=np.uint8))
        one = self._float if ftype in ("float", "double") else (lambda: self._int(ftype))
        if length:
            if self.rng.random() < 0.3:
                v = one()
                return [v] * length
            return [one() for _ in range(length)]
        return one()

    def _plausible(self, mtype: str, values: dict[str, Any]) -> None:
        """Overwrite some fields with plausible ones, so hostile values get past the shallow checks."""
        rng, n, T = self.rng, self.n_uav, max(1, self.n_targets)
        maybe = lambda: rng.random() < 0.6  # noqa: E731
        t_now = max(0.0, self.now())
        if "target_system" in values and maybe():
            values["target_system"] = int(rng.choice([*range(1, n + 1), 0, *(100 + k for k in range(1, n + 1)), 200]))
        if "target_component" in values and maybe():
            values["target_component"] = int(rng.choice([1, 0, 154, 100, 191]))
        if "time_usec" in values and maybe():
            values["time_usec"] = int(max(0.0, t_now + rng.normal(0.0, 1.0)) * 1e6)
        if "time_boot_ms" in values and maybe():
            values["time_boot_ms"] = int(max(0.0, t_now + rng.normal(0.0, 1.0)) * 1e3) & 0xFFFFFFFF
        if mtype == "SET_ATTITUDE_TARGET":
            if maybe():
                roll = rng.uniform(-3.0, 3.0)
                values["q"] = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]
            values["type_mask"] = int(rng.choice([0, 0b01000111, 128, values["type_mask"]]))
        elif mtype == "GIMBAL_MANAGER_SET_PITCHYAW" and maybe():
            values["flags"] = int(rng.choice([0, 16, 32, 64, values["flags"]]))
        elif mtype == "SET_MODE" and maybe():
            values["base_mode"] = 1
            values["custom_mode"] = int(rng.choice(_MODES))
        elif mtype == "COMMAND_LONG" and maybe():
            values["command"] = int(rng.choice(_COMMANDS))
        elif mtype in ("PARAM_SET", "PARAM_REQUEST_READ") and maybe():
            values["param_id"] = _PARAM_NAMES[rng.integers(len(_PARAM_NAMES))]
        elif mtype in ("COTRACK_BEARING", "COTRACK_TARGET_DETECTION", "COTRACK_TARGET_TRUTH") and maybe():
            values["count"] = int(rng.choice([0, 1, 5, 22, 255]))
            key = "target_id"
            values[key] = [int(rng.integers(0, T + 2)) for _ in values[key]]
            if "source_sysid" in values:
                values["source_sysid"] = int(rng.integers(0, n + 2))
        elif mtype == "COTRACK_PLAN" and maybe():
            values["uav_sysid"] = int(rng.integers(0, n + 2))
            values["horizon"] = int(rng.choice([0, 1, 3, 8, 255]))
            values["period_s"] = float(rng.choice([2.0, 0.0, -1.0, math.nan, 1e30]))
        elif mtype == "COTRACK_TARGET_ESTIMATE" and maybe():
            values["target_id"] = int(rng.integers(0, T + 2))
        elif mtype == "STATUSTEXT" and maybe():
            values["text"] = b"mission complete t=0.0" if rng.random() < 0.5 else values["text"]

    def hostile_message(self, mtype: str | None = None) -> Any:
        """An (unstamped) message of ``mtype`` (default: a random one of :attr:`types`, sometimes any
        common message) with hostile field values."""
        if mtype is None:
            if self.rng.random() < 0.1:
                cls = self._all_classes[self.rng.integers(len(self._all_classes))]
            else:
                cls = self._classes[self.types[self.rng.integers(len(self.types))]]
        else:
            cls = self._classes.get(mtype) or getattr(self.d, f"MAVLink_{mtype.lower()}_message")
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        values = {name: self._field(ftype, lengths.get(name, 0)) for name, ftype in zip(cls.fieldnames, cls.fieldtypes)}
        self._plausible(cls.msgname, values)
        return cls(**values)

    # ---------------------------------------------------------- frames

    def _endpoint(self, src: tuple[int, int], pool: dict, key: bytes | None) -> codec.MavEndpoint:
        ep = pool.get(src)
        if ep is None:
            ep = pool[src] = codec.MavEndpoint(src[0], src[1], key, dialect=self.d)
        return ep

    def encode(self, msg: Any, src: tuple[int, int], *, signed: bool | None = None) -> bytes | None:
        """A valid frame of ``msg`` from ``src`` (signed when the factory has a key); None if it cannot pack."""
        sign = self.signing_key is not None if signed is None else signed
        ep = self._endpoint(src, self._endpoints if sign else self._plain, self.signing_key if sign else None)
        try:
            return ep.encode(msg)
        except (struct.error, OverflowError, ValueError, TypeError):
            return None

    def source(self) -> tuple[int, int]:
        return self.sources[self.rng.integers(len(self.sources))]

    def _sent(self, frames: list[bytes]) -> list[bytes]:
        """Keep some of the valid frames that go out, for later replays (only frames really sent)."""
        for frame in frames:
            if len(self._replayable) < 256:
                self._replayable.append(frame)
            else:
                k = int(self.rng.integers(256))
                self.sent_to.pop(self._replayable[k], None)
                self._replayable[k] = frame
        return frames

    def note_sent(self, frames: list[bytes], port: tuple[str, int]) -> None:
        """Remember the port replayable ``frames`` were sent to (the first one only)."""
        for frame in frames:
            if frame not in self.sent_to and frame in self._replayable:
                self.sent_to[frame] = port

    def valid(self, mtype: str | None = None) -> tuple[bytes, str]:
        """A valid frame with hostile values, and its message type."""
        for _ in range(20):
            msg = self.hostile_message(mtype)
            frame = self.encode(msg, self.source())
            if frame is not None:
                return frame, msg.get_type()
        hb = self.d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)  # a value set that never packs: send a plain one
        return self.encode(hb, self.source()) or b"", "HEARTBEAT"

    def _unsigned_frame(self) -> bytes:
        for _ in range(20):
            f = self.encode(self.hostile_message(), self.source(), signed=False)
            if f is not None:
                return f
        return self.encode(self.d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), self.source(), signed=False) or b""

    def frames(self, kind: str) -> list[bytes]:
        """The datagrams of one fuzz case of ``kind`` (a flood is many)."""
        rng = self.rng
        if kind == "hostile":
            return self._sent([self.valid()[0]])
        if kind == "unknown_sysid":
            src = (int(rng.choice([0, 50, 99, 150, 199, 201, 230, 250, 255])), int(rng.integers(0, 256)))
            frame = self.encode(self.hostile_message(), src)
            return self._sent([frame] if frame is not None else [self.valid()[0]])
        if kind == "flood":
            mtype = self.types[rng.integers(len(self.types))]
            return self._sent([self.valid(mtype)[0] for _ in range(int(rng.integers(20, 100)))])
        if kind == "random_bytes":
            out = bytes(rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8))
            return [out if out[:1] not in (b"\xfd", b"\xfe") else b"\x00" + out]
        base = self._unsigned_frame()
        if kind == "truncated":
            return [base[:int(rng.integers(1, len(base)))]]
        if kind == "oversized":
            b = bytearray(base)
            extra = int(rng.integers(1, 256 - b[1])) if b[1] < 255 else 0
            b[1] = min(255, b[1] + max(extra, 1))
            return [bytes(b)]
        if kind == "bad_crc":
            b = bytearray(base)
            b[-1] ^= 0x5A
            return [bytes(b)]
        if kind == "bad_flags":
            b = bytearray(base)
            b[2] = 0x80 | 0x04  # unknown incompatibility bits
            msgid = b[7] | b[8] << 8 | b[9] << 16
            cls = self.d.mavlink_map.get(msgid)
            return [_recrc(bytes(b), cls.crc_extra if cls is not None else 0)]
        if kind == "unknown_id":
            b = bytearray(base)
            unknown = int(rng.integers(60000, 2**24))
            while unknown in self.d.mavlink_map:
                unknown += 1
            b[7:10] = struct.pack("<I", unknown)[:3]
            return [_recrc(bytes(b), int(rng.integers(0, 256)))]
        if kind == "unsigned":
            return [base]
        if kind == "bad_signature":
            if rng.random() < 0.5:  # signed with another key
                ep = self._endpoint(self.source(), self._wrong, self._wrong_key)
                try:
                    return [ep.encode(self.hostile_message())]
                except (struct.error, OverflowError, ValueError, TypeError):
                    return [self.valid()[0][:-1] + b"\x00"]
            good = bytearray(self.valid()[0])  # altered after signing, checksum fixed: the signature fails
            ln = good[1]
            if ln:
                good[10 + int(rng.integers(ln))] ^= 0x01
                msgid = good[7] | good[8] << 8 | good[9] << 16
                cls = self.d.mavlink_map[msgid]
                good[10 + ln:12 + ln] = struct.pack("<H", _crc(good, cls.crc_extra))
            else:
                good[-1] ^= 0x01
            return [bytes(good)]
        if kind == "replay":
            if not self._replayable:
                raise ValueError("nothing sent yet to replay (draw_kind never draws it then)")
            return [self._replayable[rng.integers(len(self._replayable))]]
        raise ValueError(f"unknown fuzz kind {kind!r}")

    def kinds(self) -> tuple[list[str], np.ndarray]:
        """The kinds and their probabilities: ``VALID_SHARE`` valid, the rest invalid."""
        invalid = list(INVALID_KINDS) + (list(SIGNING_KINDS) if self.signing_key is not None else [])
        valid = list(VALID_KINDS)
        pv = np.array([0.8, 0.1, 0.1]) * VALID_SHARE
        # A flood is ~60 datagrams: weight it down so the valid share of *datagrams* stays near VALID_SHARE.
        pv[2] /= 60.0
        pv = pv / pv.sum() * VALID_SHARE
        pi = np.full(len(invalid), (1.0 - VALID_SHARE) / len(invalid))
        return valid + invalid, np.concatenate([pv, pi])

    def draw_kind(self) -> str:
        """A kind at random (:meth:`kinds`); a replay only once a valid frame has been sent."""
        kinds, p = self.kinds()
        while True:
            kind = kinds[int(self.rng.choice(len(kinds), p=p))]
            if kind != "replay" or self._replayable:
                return kind


def _expected(kind: str) -> str | None:
    return INVALID_KINDS.get(kind, SIGNING_KINDS.get(kind))


# --------------------------------------------------------------------------
# Shared checks
# --------------------------------------------------------------------------


def _state_violations(snap: dict[str, Any], s: Scenario) -> list[str]:
    """What is wrong with a simulator truth snapshot: non-finite values or a roll or gimbal beyond its limit."""
    bad = []
    lim = s.uavs.roll_limit_rad + 1e-9
    for key in ("uav_n", "uav_e", "uav_chi", "uav_roll", "uav_alt", "gimbal_az", "gimbal_el", "roll_cmd"):
        if not np.all(np.isfinite(snap[key])):
            bad.append(f"{key} not finite")
    if np.any(np.abs(snap["uav_roll"]) > lim):
        bad.append("roll beyond the limit")
    if np.any(np.abs(snap["roll_cmd"]) > lim):
        bad.append("roll command beyond the limit")
    lo, hi = s.gimbal.el_limits_rad
    if np.any(snap["gimbal_el"] < lo - 1e-9) or np.any(snap["gimbal_el"] > hi + 1e-9):
        bad.append("gimbal elevation beyond its limits")
    if np.any(np.abs(snap["gimbal_az"]) > s.gimbal.az_limit_rad + 1e-9):
        bad.append("gimbal azimuth beyond its limit")
    return bad


def _counter_total(c: Any) -> int:
    return int(sum(c.values())) if c else 0


# --------------------------------------------------------------------------
# In-process: the cores
# --------------------------------------------------------------------------


def fuzz_cores(scenario: str | Scenario = "urban-2x3", *, seconds: float = 5.0, seed: int = 0,
               per_frame: int = 40, signing_key: bytes | None = None, max_packets: int | None = None,
               mission_seconds: float | None = None) -> dict[str, Any]:
    """Fuzz the three cores in-process (see the module docstring).

    Parameters
    ----------
    scenario : str or Scenario
    seconds : float
        Wall-clock bound of the session.
    seed : int
        Seed of the fuzzer's generator (the mission keeps the scenario's seed).
    per_frame : int
        Fuzz cases between two frames.
    signing_key : bytes, optional
        The junk decoder checks signatures (the signing kinds are used); the
        valid hostile messages reach the cores as a correctly signed link
        would deliver them.
    max_packets : int, optional
        Bound on the fuzz cases.
    mission_seconds : float, optional
        Bound on the simulated time (default: the scenario's duration).

    Returns
    -------
    dict
        ``target``, ``seed``, ``packets`` (``tried``, ``valid``, ``by_kind``,
        ``by_type``), ``decoder`` (drops by reason, ``missed``: invalid cases
        not counted under their expected reason), ``handled`` (per core:
        messages, ``rejected`` by reason, ``raised``), ``deadline`` (per core
        the slowest ``handle`` and ``tick`` in wall ms and in CPU ms, and
        ``misses``: calls whose CPU time exceeded one camera frame: the work
        a hostile input made the core do; on a loaded machine a call's wall
        time also holds other processes' turns), ``state`` (frames checked,
        violations), ``ok``.
    """
    from missions.runner import Mission

    s = load_scenario(scenario) if isinstance(scenario, str) else scenario
    rng = np.random.default_rng(seed)
    m = Mission(s, record=False)
    d = load_dialect()
    n = s.uavs.count
    sources = [(k, 1) for k in range(1, n + 1)] + [(100 + k, 191) for k in range(1, n + 1)] + \
        [(200, 190), (210, 25), (255, 190), (77, 1)]
    types = tuple(dict.fromkeys(SIM_TYPES + AGENT_TYPES + GCS_TYPES))
    now_box = [0.0]
    fac = FrameFactory(s, rng, types, sources, signing_key, d, now=lambda: now_box[0])
    # One link decoder for everything, as a service's link: valid (signed) frames pass and teach it the
    # streams, so a replay of one of them is caught.
    junk = codec.Decoder(signing_key, dialect=d)
    raw = d.MAVLink(None)  # robust parser: junk becomes BAD_DATA objects, handed to the cores too
    raw.robust_parsing = True
    cores: dict[str, Any] = {"sim_bridge": m.sim, "gcs": m.gcs, **{f"uav_agent.{u}": a for u, a in m.agents.items()}}

    def rejections(name: str) -> int:
        c = cores[name]
        total = _counter_total(c.rejected)
        if name.startswith("uav_agent"):
            total += _counter_total(c.estimator.rejected) + _counter_total(c.peers.rejected)
        return total

    handled: dict[str, Counter] = {k: Counter() for k in cores}
    raised: Counter = Counter()
    # max handle s, max tick s (wall), misses (CPU over budget), max handle s, max tick s (CPU)
    slow: dict[str, list[float]] = {k: [0.0, 0.0, 0, 0.0, 0.0] for k in cores}
    budget = 1.0 / s.camera.rate_hz
    packets: Counter = Counter()
    by_type: Counter = Counter()
    missed: Counter = Counter()
    violations: Counter = Counter()
    frames = 0
    valid = 0
    t_end = time.monotonic() + float(seconds)
    limit = s.mission.duration_s if mission_seconds is None else min(mission_seconds, s.mission.duration_s)
    k = 0
    tried = 0
    order = m.order

    def timed(name: str, call: Callable[[], Any], which: int, what: str) -> Any:
        """``call()`` (``handle`` for ``which`` 0, ``tick`` for 1), timed in wall and CPU; [] if it raised."""
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            out = call()
        except Exception as exc:  # noqa: BLE001 - the contract says never; count it if it happens
            raised[f"{name}{what}:{type(exc).__name__}"] += 1
            out = []
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        sl = slow[name]
        sl[which] = max(sl[which], dt)
        sl[3 + which] = max(sl[3 + which], dc)
        if dc > budget:
            sl[2] += 1
        return out

    def deliver(name: str, msg: Any, now: float) -> None:
        replies = timed(name, lambda: cores[name].handle(msg, now), 0, "")
        if replies:
            try:
                m.bus.deliver(list(replies), now)
            except RuntimeError as exc:  # a message storm: the bus stops it, and so do we
                raised[f"storm:{exc}"[:80]] += 1

    quiet = np.errstate(all="ignore")
    quiet.__enter__()
    warn = warnings.catch_warnings()
    warn.__enter__()
    warnings.simplefilter("ignore", RuntimeWarning)
    # As the services do after start-up (cotrack.service): what exists now is not scanned again, so a
    # collection pause inside the timed loop does not depend on the caller's heap (a test session's).
    gc.collect()
    gc.freeze()
    try:
        while (time.monotonic() < t_end and k * m.dt <= limit + 1e-9
               and (max_packets is None or tried < max_packets)):
            now = k * m.dt
            now_box[0] = now
            for key in order:
                core = m.bus.routes[key]
                name = ("sim_bridge" if key == "vehicle"
                        else ("gcs" if key == "gcs" else f"uav_agent.{key.split(':')[1]}"))
                out = timed(name, functools.partial(core.tick, now), 1, ":tick")
                m.bus.deliver(out, now)
            frames += 1
            snap = m.sim.truth_snapshot()
            for v in _state_violations(snap, s):
                violations[v] += 1
            for u, a in m.agents.items():
                if not (math.isfinite(a.roll_cmd) and abs(a.roll_cmd) <= s.uavs.roll_limit_rad + 1e-9):
                    violations[f"agent {u} roll command"] += 1
                if a._estimator.time > now + _CLOCK_SLACK_S:
                    violations[f"agent {u} filter clock ahead of the mission"] += 1
            if m.gcs.station.estimator.time > now + _CLOCK_SLACK_S:
                violations["station filter clock ahead of the mission"] += 1
            for _ in range(per_frame):
                if max_packets is not None and tried >= max_packets:
                    break
                kind = fac.draw_kind()
                datagrams = fac.frames(kind)
                packets[kind] += len(datagrams)
                tried += len(datagrams)
                if kind in VALID_KINDS:
                    valid += len(datagrams)
                    for frame in datagrams:
                        for msg in junk.feed(frame):
                            by_type[msg.get_type()] += 1
                            for name in cores:
                                before = rejections(name)
                                deliver(name, msg, now)
                                handled[name]["rejected" if rejections(name) > before else "accepted"] += 1
                    continue
                for frame in datagrams:
                    before = Counter(junk.errors)
                    got = junk.feed(frame)
                    want = _expected(kind)
                    diff = Counter(junk.errors)
                    diff.subtract(before)
                    if (want is not None and diff[want] < 1) or (want is None and sum(diff.values()) < 1 and not got):
                        missed[kind] += 1
                    try:
                        bad = raw.parse_buffer(frame) or []
                    except Exception:  # noqa: BLE001 - what pymavlink itself raises is the decoder's business
                        bad = []
                    raw.buf = bytearray()
                    raw.buf_index = 0
                    raw.expected_length = d.HEADER_LEN_V1 + 2
                    for obj in bad:
                        if obj.get_type() in ("BAD_DATA", "UNKNOWN") or obj.get_type().startswith("UNKNOWN"):
                            by_type[obj.get_type()] += 1
                            for name in cores:
                                deliver(name, obj, now)
            k += 1
    finally:
        warn.__exit__(None, None, None)
        quiet.__exit__(None, None, None)
        gc.unfreeze()
    # The station's estimates stay finite whatever was fed.
    try:
        est = m.gcs.station.estimate(max(0, k - 1) * m.dt)
    except ValueError as exc:  # its filter's clock was pushed past the mission's
        violations[f"station estimate failed: {exc}"[:120]] += 1
        est = {}
    for tid, (x, P) in est.items():
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
            violations[f"station estimate of target {tid} not finite"] += 1
    rejected: dict[str, dict[str, int]] = {}
    for name, c in cores.items():
        r = {f"core:{k}": int(v) for k, v in c.rejected.items()}
        if name.startswith("uav_agent"):
            r.update({f"estimator:{k}": int(v) for k, v in c.estimator.rejected.items()})
            r.update({f"peers:{k}": int(v) for k, v in c.peers.rejected.items()})
        if name == "gcs":
            r.update({f"station:{k}": int(v) for k, v in getattr(c.station, "rejected", {}).items()})
        rejected[name] = dict(sorted(r.items()))
    deadline = {name: {"max_handle_ms": round(v[0] * 1e3, 3), "max_tick_ms": round(v[1] * 1e3, 3),
                       "max_handle_cpu_ms": round(v[3] * 1e3, 3), "max_tick_cpu_ms": round(v[4] * 1e3, 3),
                       "budget_ms": round(budget * 1e3, 3), "misses": int(v[2])} for name, v in slow.items()}
    sim_s = (k - 1) * m.dt if k else 0.0
    for u, a in m.agents.items():
        # Every control period must produce a plan (a tick that fails plans nothing: a missed period).
        p_s = s.planner.period_s
        offset = a.team_ids.index(u) * p_s / len(a.team_ids) if s.planner.stagger else 0.0
        expected = int(math.floor((sim_s - offset) / p_s + 1e-9)) + 1 if sim_s >= offset else 0
        got = len(a.plan_log)  # plans flown (one more may be computed, a frame ahead of the next period)
        deadline[f"uav_agent.{u}"].update({"plans": got, "periods": expected,
                                           "missed_periods": max(0, expected - got)})
    ok = not raised and not violations and not missed and \
        all(v["misses"] == 0 and v.get("missed_periods", 0) == 0 for v in deadline.values())
    return {
        "target": "cores", "scenario": s.name, "seed": seed, "signing": signing_key is not None,
        "wall_s": round(float(seconds), 3), "sim_s": round(sim_s, 6),
        "packets": {"tried": tried, "valid": valid, "valid_share": round(valid / tried, 4) if tried else None,
                    "by_kind": dict(sorted(packets.items())), "by_type": dict(sorted(by_type.items()))},
        "decoder": {"rejected": dict(sorted(junk.errors.items())), "missed": dict(missed)},
        "handled": {name: {**dict(h), "raised": sum(v for k2, v in raised.items() if k2.startswith(name))}
                    for name, h in handled.items()},
        "rejected": rejected,
        "raised": dict(raised),
        "deadline": deadline,
        "deadline_misses": int(sum(v["misses"] + v.get("missed_periods", 0) for v in deadline.values())),
        "state": {"frames": frames, "violations": dict(violations)},
        "sim_counters": {k2: v for k2, v in m.sim.counters().items()
                         if k2 in ("attitude_commands", "roll_clamped", "gimbal_commands", "gimbal_clamped",
                                   "mode_changes", "param_set", "failsafe_entries", "unsupported_commands")},
        "ok": bool(ok),
        "cores": os.cpu_count(),
    }


# --------------------------------------------------------------------------
# Real services
# --------------------------------------------------------------------------


class _Peer:
    """A plain UDP socket to one port, decoding what comes back (signed with the key when signing)."""

    def __init__(self, port: int, key: bytes | None, host: str = "127.0.0.1") -> None:
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.setblocking(False)
        self.decoder = codec.Decoder(key)

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def send(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        try:
            self.sock.sendto(data, addr or self.addr)
        except OSError:  # refused (nobody there yet) or a full buffer: the fuzzer goes on
            pass

    def recv(self) -> list[Any]:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                break
            except OSError:
                break
            out.extend(self.decoder.feed(data))
        return out

    def close(self) -> None:
        self.sock.close()


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _trace_violations(path: Path, s: Scenario, failsafe: Counter | None = None) -> tuple[int, list[str]]:
    """Rows of the simulator's truth trace, and what is wrong in them (non-finite, roll beyond the limit).

    ``failsafe``, when given, receives per vehicle the rows spent in the failsafe orbit.
    """
    import csv

    bad: Counter = Counter()
    rows = 0
    lim = s.uavs.roll_limit_rad + 1e-9
    try:
        f = path.open(newline="")
    except OSError:
        return 0, ["no truth trace"]
    with f:
        r = csv.reader(f)
        header = next(r, None)
        if header is None:
            return 0, []
        num = [i for i, h in enumerate(header) if not h.endswith("_mode")]
        rolls = [i for i, h in enumerate(header) if h.endswith("_roll") or h.endswith("_roll_cmd")]
        fs_cols = {int(h[3:].split("_")[0]): i for i, h in enumerate(header) if h.endswith("_failsafe")}
        for row in r:
            if len(row) != len(header):
                bad["torn row"] += 1
                continue
            rows += 1
            if failsafe is not None:
                for u, i in fs_cols.items():
                    if row[i] == "1":
                        failsafe[u] += 1
            vals = np.array([float(row[i]) for i in num])
            if not np.all(np.isfinite(vals)):
                bad["non-finite value"] += 1
            if any(abs(float(row[i])) > lim for i in rolls):
                bad["roll beyond the limit"] += 1
    return rows, [f"{k} ({v} rows)" for k, v in bad.items()]


def _service_rejections(stats: dict[str, dict[str, Any]]) -> dict[str, dict[str, int]]:
    """Per service: every dropped or rejected input by reason, from the statistics files."""
    out: dict[str, dict[str, int]] = {}
    for name, st in sorted(stats.items()):
        r: Counter = Counter()
        for link, drops in (st.get("link_drops") or {}).items():
            for k, v in drops.items():
                r[f"{link}:{k}"] += int(v)
        for k, v in (st.get("events") or {}).items():
            if k.startswith("dropped:"):
                r[f"runner:{k.split(':', 1)[1]}"] += int(v)
        core = st.get("core") or {}
        for k, v in (core.get("rejected") or {}).items():
            r[f"core:{k}"] += int(v)
        for k, v in (core.get("estimator_rejected") or {}).items():
            r[f"estimator:{k}"] += int(v)
        for k, v in (core.get("peers_rejected") or {}).items():
            r[f"peers:{k}"] += int(v)
        out[name] = dict(sorted(r.items()))
    return out


def fuzz_service(target: str, scenario: str = "urban-2x3", *, seconds: float = 5.0, seed: int = 0,
                 rate_hz: float = 400.0, signing_key_path: str | None = None, speedup: float = 2.0,
                 connect: int | None = None, sitl_dir: str | Path | None = None, out: str | Path | None = None,
                 max_packets: int | None = None, startup_timeout: float = 60.0, play_agent: bool = True,
                 port_names: Sequence[str] | None = None, rate_factor: float | None = None,
                 measure_s: float = 2.0, pregenerate: int = 0, settle_s: float = 0.0) -> dict[str, Any]:
    """Fuzz one real service (see the module docstring); returns the figures.

    Parameters
    ----------
    target : {"sim_bridge", "gcs", "uav_agent"}
    scenario : str
        Preset or scenario file of the SITL the fuzzer starts (or of the one it connects to).
    seconds : float
        Wall seconds of fuzzing (after the mission clock started).
    seed : int
        Seed of the fuzzer's generator.
    rate_hz : float
        Datagrams per second (floods burst above it).
    signing_key_path : str, optional
        Key file: the SITL is started with it, valid frames are signed.
    speedup : float
        Speedup of the SITL the fuzzer starts.
    connect : int, optional
        Base port of a SITL already running: fuzz it, start nothing.
    sitl_dir : path, optional
        With ``connect``: that SITL's output directory (status files give the figures).
    out : path, optional
        Output directory of the SITL the fuzzer starts (default a temporary one).
    max_packets : int, optional
    startup_timeout : float
    play_agent : bool
        The fuzzer plays the last UAV's agent (``--external-agent``); False:
        every agent is real and the fuzzer is an outsider.
    port_names : sequence of str, optional
        Fuzz only these of the target's ports (``vehicle``, ``radio``,
        ``monitor``, ``agent_socket``).
    rate_factor : float, optional
        A flood: measure the datagram rate the gcs's radio port receives
        for ``measure_s`` wall seconds of normal running, then send
        ``rate_factor`` times that (instead of ``rate_hz``).
    pregenerate : int
        Build this many datagrams before the session and send them in turn
        (a flood faster than the fuzzer builds frames); 0 builds each.
    settle_s : float
        Wall seconds of normal running after the clock started, before the
        fuzzing (or the rate measurement).

    Returns
    -------
    dict
        ``target``, ``packets`` (``tried``, ``valid``, ``by_kind``,
        ``by_port``), ``rejected`` (per service, by ``link:reason``,
        ``runner:reason``, ``core:reason``, ``estimator:reason``,
        ``peers:reason``), ``deadline`` (the simulator's frames and the
        agents' and services' deadline counters, the agents' plans over
        budget), ``deadline_misses``, ``alive``, ``telemetry`` (ATTITUDE
        samples read, state violations), ``trace`` (rows, violations),
        ``ok``, ``cores``.
    """
    if target not in ("sim_bridge", "gcs", "uav_agent"):
        raise ValueError(f"target must be sim_bridge, gcs or uav_agent (got {target!r})")
    s = load_scenario(scenario)
    n = s.uavs.count
    # the SITL it starts signs with the scenario's key when none is given: so does the fuzzer
    signing_key_path = signing_key_path or s.mission.signing_key_file or None
    key = codec.load_signing_key(signing_key_path) if signing_key_path else None
    rng = np.random.default_rng(seed)
    tmp = None
    launcher = None
    own = n if (connect is None and play_agent) else None  # the UAV whose agent the fuzzer plays
    if connect is None:
        from cotrack import service as svc

        base = svc.free_base_port(n)
        if out is None:
            tmp = tempfile.TemporaryDirectory(prefix=f"cotrack-fuzz-{target}-")
            out_dir = Path(tmp.name)
        else:
            out_dir = Path(out)
            why = output_dir_refusal(out_dir, "--out directory")
            if why:
                raise ValueError(why)  # (the check made the folder, as TemporaryDirectory does)
        # whole seconds: a mission lasts a whole number of camera frames (195.54 s was refused)
        duration = float(max(60, math.ceil((seconds + startup_timeout + 30.0) * speedup)))
        cmd = [sys.executable, "-m", "missions.sitl", str(scenario), "--out", str(out_dir), "--base-port", str(base),
               "--speedup", repr(float(speedup)), "--duration", repr(duration), "--no-forward", "--no-figures",
               "--quiet", "--log-level", "WARNING", "--startup-timeout", repr(float(startup_timeout))]
        if own is not None:
            cmd += ["--external-agent", str(own)]
        if signing_key_path:
            cmd += ["--signing-key", str(signing_key_path)]
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        launcher = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    env=env, start_new_session=True)
    else:
        base = int(connect)
        out_dir = Path(sitl_dir) if sitl_dir is not None else None
        if out_dir is not None and not (out_dir / "sim_bridge.status.json").is_file():
            raise ValueError(f"--sitl-dir {out_dir}: no SITL output there (no sim_bridge.status.json)")
    d = load_dialect()
    vehicles = {k: _Peer(base + k, key) for k in range(1, n + 1)}
    radio = _Peer(base, key)
    monitor = _Peer(base + 99, key)
    spray = _Peer(base, key)  # the fuzz socket (its junk never makes it a peer of anyone)
    sim_now = [0.0]
    heard: dict[str, float] = {}
    attitude = {"samples": 0, "violations": Counter()}
    lim = s.uavs.roll_limit_rad + 1e-6  # float32 on the wire
    pool: dict[tuple[int, int], codec.MavEndpoint] = {}

    def frame_of(msg: Any, sysid: int, compid: int) -> bytes:
        ep = pool.get((sysid, compid))
        if ep is None:
            ep = pool[(sysid, compid)] = codec.MavEndpoint(sysid, compid, key, dialect=d)
        return ep.encode(msg)

    def keepalive(state: int) -> None:
        """Heartbeats: as the external agent on its two links, and as a plain observer on the others."""
        hb = d.MAVLink_heartbeat_message(18, 8, 0, 0, state, 3)
        if own is not None:
            f = frame_of(hb, 100 + own, 191)
            vehicles[own].send(f)
            radio.send(f)
        obs = frame_of(d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 250, 190)
        for k, v in vehicles.items():
            if k != own:
                v.send(obs)
        monitor.send(obs)
        if own is None:  # an outsider on the radio port too: it hears the gcs's heartbeats
            radio.send(obs)

    def drain() -> None:
        wall = time.monotonic()
        for k, v in vehicles.items():
            for m in v.recv():
                src = m.get_srcSystem()
                if src != k:
                    continue
                kind = m.get_type()
                if kind == "HEARTBEAT":
                    heard[f"vehicle{k}"] = wall
                elif kind == "ATTITUDE":
                    sim_now[0] = max(sim_now[0], m.time_boot_ms / 1e3)
                    attitude["samples"] += 1
                    if not (math.isfinite(m.roll) and abs(m.roll) <= lim):
                        attitude["violations"]["roll"] += 1
                    if not all(math.isfinite(v2) for v2 in (m.pitch, m.yaw)):
                        attitude["violations"]["attitude not finite"] += 1
                elif kind == "LOCAL_POSITION_NED":
                    if not all(math.isfinite(v2) for v2 in (m.x, m.y, m.z, m.vx, m.vy)):
                        attitude["violations"]["position not finite"] += 1
        for m in radio.recv():
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == codec.GCS_SYSID:
                heard["gcs"] = wall
        for m in monitor.recv():
            if m.get_type() == "COTRACK_TARGET_ESTIMATE" and m.get_srcSystem() == codec.GCS_SYSID:
                e = codec.estimate_from_message(m)
                if not (np.all(np.isfinite(e.x)) and np.all(np.isfinite(e.P))):
                    attitude["violations"]["station estimate not finite"] += 1
        spray.recv()

    # -- start-up: play the external agent until the clock runs
    status_sim = (out_dir / "sim_bridge.status.json") if out_dir is not None else None
    report: dict[str, Any] = {"target": target, "scenario": s.name, "seed": seed, "signing": key is not None,
                              "base_port": base, "connected": connect is not None}
    try:
        t_up = time.monotonic() + startup_timeout
        next_hb = 0.0
        while connect is None:
            if time.monotonic() >= next_hb:
                keepalive(3 if own is not None else 4)
                next_hb = time.monotonic() + 0.25
            drain()
            if status_sim is not None and _read_json(status_sim).get("clock_started"):
                break
            if launcher is not None and launcher.poll() is not None:
                err = launcher.stderr.read().decode(errors="replace") if launcher.stderr else ""
                raise RuntimeError(f"the SITL stopped before its clock started (code {launcher.returncode}): "
                                   f"{err.strip()[-2000:]}")
            if time.monotonic() > t_up:
                raise RuntimeError(f"the SITL's clock did not start within {startup_timeout:g} s")
            time.sleep(0.02)
        # -- a running SITL must answer before it is fuzzed (else every check would fail, blind)
        wait = min(startup_timeout, CONNECT_WAIT_S)
        t_up = time.monotonic() + wait
        while connect is not None and not heard:
            keepalive(4)
            drain()
            if time.monotonic() > t_up:
                raise RuntimeError(f"no SITL answered at base port {base} within {wait:g} s (no vehicle or gcs "
                                   f"heartbeat on ports {base}..{base + n})")
            time.sleep(0.05)
        # -- the targets' ports and identities
        agent_ports: list[int] = []
        if out_dir is not None and target == "uav_agent":
            for k in range(1, n + 1):
                st = _read_json(out_dir / f"uav_agent.{k}.status.json")
                agent_ports += [int(p) for p in (st.get("sockets") or {}).values()]
        if target == "sim_bridge":
            types, ports = SIM_TYPES, [("vehicle", base + k) for k in range(1, n + 1)]
            sources = [(100 + k, 191) for k in range(1, n + 1)] + [(255, 190), (200, 190), (250, 190)]
        elif target == "gcs":
            types, ports = GCS_TYPES, [("radio", base), ("monitor", base + 99)]
            sources = [(100 + k, 191) for k in range(1, n + 1)] + [(k, 1) for k in range(1, n + 1)] + \
                [(210, 25), (200, 190), (255, 190)]
        else:
            types, ports = AGENT_TYPES, [("radio", base)] + [("agent_socket", p) for p in agent_ports]
            sources = ([(100 + own, 191)] * 6 if own else []) + [(100 + k, 191) for k in range(1, n + 1)] + \
                [(k, 1) for k in range(1, n + 1)]
        if port_names is not None:
            ports = [p for p in ports if p[0] in set(port_names)]
            if not ports:
                raise ValueError(f"no port of {target} named {list(port_names)}")
        fac = FrameFactory(s, rng, types, sources, key, d, now=lambda: sim_now[0])
        t_settle = time.monotonic() + settle_s
        while time.monotonic() < t_settle:
            keepalive(4)
            drain()
            time.sleep(0.1)
        normal_rate = None
        if rate_factor is not None:
            gcs_status = out_dir / "gcs.status.json" if out_dir is not None else None
            if gcs_status is None:
                raise ValueError("a flood (rate_factor) needs the SITL's status files (start it, or sitl_dir)")

            def radio_in() -> tuple[float, int]:
                st = _read_json(gcs_status)
                return time.monotonic(), int((st.get("packets_in") or {}).get("radio", 0))

            w0, p0 = radio_in()
            t_m = time.monotonic() + measure_s
            while time.monotonic() < t_m:
                keepalive(4)
                drain()
                time.sleep(0.1)
            w1, p1 = radio_in()
            normal_rate = (p1 - p0) / max(w1 - w0, 1e-3)
            rate_hz = max(1.0, rate_factor * normal_rate)
        pool_frames: list[tuple[str, list[bytes]]] = []
        for _ in range(int(pregenerate)):
            kind = fac.draw_kind()
            pool_frames.append((kind, fac.frames(kind)))
        packets: Counter = Counter()
        by_port: Counter = Counter()
        valid = 0
        tried = 0
        t0 = time.monotonic()
        t_end = t0 + float(seconds)
        t_pace = t0  # the pacing's origin, moved on past a pause of the fuzzer's own (see below)
        next_hb = 0.0
        case = 0
        while time.monotonic() < t_end and (max_packets is None or tried < max_packets):
            if pool_frames:
                kind, datagrams = pool_frames[case % len(pool_frames)]
                case += 1
            else:
                kind = fac.draw_kind()
                datagrams = fac.frames(kind)
            name, port = ports[int(rng.integers(len(ports)))]
            if kind == "replay":  # back to where the original went; not sent if that is unknown
                if datagrams[0] not in fac.sent_to:  # (pregenerated ahead of its original, or evicted)
                    continue
                name, port = fac.sent_to[datagrams[0]]
            elif kind in VALID_KINDS:
                fac.note_sent(datagrams, (name, port))
            for data in datagrams:
                sock = spray
                if own is not None and data[:1] == b"\xfd" and len(data) > 6 and data[5] == 100 + own:
                    # The own agent's frames go out from its own sockets (the addresses the gcs and the
                    # simulator know it by); on another port they are an impostor's anyway.
                    sock = radio if port == base else (vehicles[own] if port == base + own else spray)
                sock.send(data, ("127.0.0.1", port))
            packets[kind] += len(datagrams)
            by_port[name] += len(datagrams)
            tried += len(datagrams)
            if kind in VALID_KINDS:
                valid += len(datagrams)
            if time.monotonic() >= next_hb:
                keepalive(4)
                drain()
                next_hb = time.monotonic() + 0.2
            # Pace to rate_hz (a flood is rate_hz = its factor times the normal rate). A pause of the
            # fuzzer's own (a garbage collection of the test process, the machine) is not made up
            # afterwards: catching up would send a second's datagrams at once, a load several times
            # the one asked for (seen: 400 signed frames in a burst cost the simulator ~1 s of frames).
            ahead = tried / rate_hz - (time.monotonic() - t_pace)
            if ahead > 0:
                time.sleep(min(ahead, 0.05))
            elif ahead < -MAX_CATCH_UP_S:
                t_pace -= -ahead - MAX_CATCH_UP_S
        fuzz_wall = time.monotonic() - t0
        # A second of normal traffic after the storm: everyone must still be there.
        t_check = time.monotonic() + 1.5
        while time.monotonic() < t_check:
            keepalive(4)
            drain()
            time.sleep(0.1)
        wall = time.monotonic()
        alive: dict[str, bool] = {}
        for k in range(1, n + 1):
            alive[f"vehicle{k}"] = wall - heard.get(f"vehicle{k}", -1e9) < 3.0
        alive["gcs"] = wall - heard.get("gcs", -1e9) < 3.0
        if out_dir is not None:
            for k in range(1, n + 1):
                if k == own:
                    continue
                st = _read_json(out_dir / f"uav_agent.{k}.status.json")
                alive[f"uav_agent.{k}"] = st.get("state") == "running" and \
                    time.time() - (out_dir / f"uav_agent.{k}.status.json").stat().st_mtime < 3.0
        procs = _read_json(out_dir / "processes.json").get("children", {}) if out_dir is not None else {}
        for name, pid in procs.items():
            alive[f"process:{name}"] = pid_alive(int(pid))
        report.update({"fuzz_wall_s": round(fuzz_wall, 3), "rate_hz": round(tried / max(fuzz_wall, 1e-9), 1),
                       "normal_radio_rate_hz": None if normal_rate is None else round(normal_rate, 1),
                       # a SITL it connected to runs at its own speedup, which the fuzzer does not know
                       "speedup": speedup if connect is None else None, "played_agent": own, "packets": {
            "tried": tried, "valid": valid, "valid_share": round(valid / tried, 4) if tried else None,
            "by_kind": dict(sorted(packets.items())), "by_port": dict(sorted(by_port.items()))},
            "alive": alive, "telemetry": {"attitude_samples": attitude["samples"],
                                          "violations": dict(attitude["violations"])}})
    finally:
        for p in (*vehicles.values(), radio, monitor, spray):
            p.close()
        if launcher is not None:
            if launcher.poll() is None:
                launcher.send_signal(signal.SIGTERM)
            try:
                launcher.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(launcher.pid, signal.SIGKILL)
                launcher.wait()
    # -- figures from the services' own statistics (written at their exit) or status (connected)
    stats: dict[str, dict[str, Any]] = {}
    if out_dir is not None:
        names = ["sim_bridge", "gcs", *(f"uav_agent.{k}" for k in range(1, n + 1) if k != own)]
        for name in names:
            st = _read_json(out_dir / f"{name}.stats.json") if launcher is not None else {}
            if not st:
                status = _read_json(out_dir / f"{name}.status.json")
                st = {"link_drops": status.get("dropped", {}), "core": {"rejected": status.get("rejected", {})},
                      "deadline": status.get("deadline")}
            stats[name] = st
    sim = stats.get("sim_bridge", {})
    deadline = dict(sim.get("deadline") or {})
    deadline["plans_over_budget"] = {name: (st.get("control") or {}).get("plans_over_budget")
                                     for name, st in stats.items() if name.startswith("uav_agent")}
    misses = 0
    for k2, v in (deadline.get("commands") or {}).items():
        if own is None or int(k2) != own:  # the fuzzer's own "agent" sends what it likes
            misses += int(v.get("missed_periods") or 0)
    for k2, v in (deadline.get("ticks") or {}).items():
        if own is None or k2 != f"agent{own}":  # the fuzzer's own "agent" reports what it likes
            misses += int(v.get("missed_periods") or 0)
    misses += sum(int(v or 0) for v in deadline["plans_over_budget"].values())
    # Every control period of a live agent must produce a plan (a tick that fails plans nothing).
    period = s.planner.period_s
    missed_plans: dict[str, int] = {}
    for name, st in stats.items():
        if not name.startswith("uav_agent") or not st.get("control"):
            continue
        k2 = int(name.split(".")[1])
        offset = (k2 - 1) * period / n if s.planner.stagger else 0.0
        t_run = float(st.get("sim_t") or 0.0)
        expected = int(math.floor((t_run - offset) / period + 1e-9)) + 1 if t_run >= offset else 0
        missed_plans[name] = max(0, expected - int(st["control"]["plans"]) - 1)  # the last may be due as it stops
    deadline["missed_plans"] = missed_plans
    misses += sum(missed_plans.values())
    counters = (sim.get("core") or {}).get("counters") or {}
    deadline["failsafe_entries"] = counters.get("failsafe_entries")
    fs_rows: Counter = Counter()
    trace_rows, trace_bad = (_trace_violations(out_dir / "sim_trace.csv", s, fs_rows) if out_dir is not None and
                             launcher is not None else (0, []))
    # A vehicle of a live agent in its failsafe orbit: that agent's commands stopped (the fuzzer's own
    # vehicle is commanded by the fuzzer only, so it may be there). Not when the simulator itself is the
    # target: valid hostile PARAM_SET FS_CMD_TMO = 0.1 s or SET_MODE are commands it must obey.
    deadline["failsafe_frames"] = {str(u): v for u, v in sorted(fs_rows.items())}
    if target != "sim_bridge":
        misses += sum(v for u, v in fs_rows.items() if u != own)
    report.update({
        "rejected": _service_rejections(stats),
        "deadline": deadline,
        "deadline_misses": misses,
        "frames_missed": deadline.get("frames_missed"),
        "trace": {"rows": trace_rows, "violations": trace_bad},
        "sim_counters": {k2: v for k2, v in ((sim.get("core") or {}).get("counters") or {}).items()
                         if k2 in ("attitude_commands", "roll_clamped", "gimbal_commands", "gimbal_clamped",
                                   "mode_changes", "param_set", "failsafe_entries", "unsupported_commands")},
        "exit_codes": {name: st.get("exit_reason") for name, st in stats.items()},
        "cores": os.cpu_count(),
    })
    report["ok"] = bool(report.get("alive") and all(report["alive"].values()) and misses == 0
                        and not report["telemetry"]["violations"] and not trace_bad)
    if tmp is not None:
        tmp.cleanup()
    return report


def flood(scenario: str = "urban-2x3", *, factor: float = 10.0, seconds: float = 5.0, speedup: float = 5.0,
          seed: int = 0, out: str | Path | None = None, measure_s: float = 2.0, settle_s: float = 2.0,
          signing_key_path: str | None = None, startup_timeout: float = 120.0) -> dict[str, Any]:
    """Flood the gcs's radio port at ``factor`` times its normal datagram rate for ``seconds`` (a whole SITL,
    every agent real) and report whether any agent missed a control period.

    The normal rate is measured on the running mission (``measure_s``
    wall seconds after ``settle_s``); the flood is the fuzzer's frame mix
    (pre-built, sent in turn), from an outsider's socket.

    Returns
    -------
    dict
        :func:`fuzz_service`'s report plus ``agents``: per agent its
        command lag and tick lag deadline counters, plans over budget,
        missed plans and failsafe frames, and ``agents_missed_periods``
        (their total; 0 is the pass).
    """
    r = fuzz_service("gcs", scenario, seconds=seconds, seed=seed, signing_key_path=signing_key_path,
                     speedup=speedup, out=out, play_agent=False, port_names=["radio"], rate_factor=factor,
                     measure_s=measure_s, pregenerate=4000, settle_s=settle_s, startup_timeout=startup_timeout)
    d = r["deadline"]
    agents: dict[str, Any] = {}
    total = 0
    for n in range(1, load_scenario(scenario).uavs.count + 1):
        cmd = (d.get("commands") or {}).get(str(n), {})
        tick = (d.get("ticks") or {}).get(f"agent{n}", {})
        row = {"command_lag": cmd, "tick_lag": tick,
               "plans_over_budget": (d.get("plans_over_budget") or {}).get(f"uav_agent.{n}"),
               "missed_plans": (d.get("missed_plans") or {}).get(f"uav_agent.{n}"),
               "failsafe_frames": (d.get("failsafe_frames") or {}).get(str(n), 0)}
        missed = int(cmd.get("missed_periods") or 0) + int(tick.get("missed_periods") or 0) + \
            int(row["plans_over_budget"] or 0) + int(row["missed_plans"] or 0) + int(row["failsafe_frames"] > 0)
        row["missed_periods"] = missed
        agents[str(n)] = row
        total += missed
    r.update({"flood_factor": factor, "agents": agents, "agents_missed_periods": total,
              "gcs_tick_lag": (d.get("ticks") or {}).get("gcs")})
    return r


def fuzz(target: str, *, seconds: float, seed: int = 0, signing_key: str | None = None,
         scenario: str = "urban-2x3", **options: Any) -> dict[str, Any]:
    """Dispatch to :func:`fuzz_cores` or :func:`fuzz_service` (``signing_key`` is a key file)."""
    if target == "cores":
        key = codec.load_signing_key(signing_key) if signing_key else None
        return fuzz_cores(scenario, seconds=seconds, seed=seed, signing_key=key,
                          **{k: v for k, v in options.items() if k in ("per_frame", "max_packets")})
    return fuzz_service(target, scenario, seconds=seconds, seed=seed, signing_key_path=signing_key, **options)


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", choices=TARGETS, help="what to fuzz: a service of a SITL the fuzzer starts on free "
                                                   "ports, or `cores` in-process")
    p.add_argument("--seconds", type=float, required=True, metavar="S", help="wall seconds of fuzzing")
    p.add_argument("--seed", type=int, default=0, help="seed of the fuzzer's random generator (default 0)")
    p.add_argument("--signing-key", type=path_arg, metavar="FILE",
                   help="sign the SITL and the fuzzer's valid frames with this key")
    p.add_argument("--scenario", default="urban-2x3",
                   help="scenario preset or file (default urban-2x3); with --connect it must be the running "
                        "SITL's (its vehicles and ports)")
    p.add_argument("--rate", type=float, default=400.0, metavar="HZ",
                   help="datagrams per second against a service (default 400; floods burst above it)")
    p.add_argument("--speedup", type=float, default=2.0,
                   help="speedup of the SITL the fuzzer starts (default 2; not used with --connect, and the "
                        "report's speedup is then null)")
    p.add_argument("--max-packets", type=int, metavar="N", help="stop after N datagrams")
    p.add_argument("--per-frame", type=int, default=40, metavar="N", help="cores: fuzz cases per frame (default 40)")
    p.add_argument("--connect", type=int, metavar="B", help="fuzz a SITL already running at base port B")
    p.add_argument("--sitl-dir", type=path_arg, metavar="DIR",
                   help="with --connect: that SITL's output directory (its status files give the drop and "
                        "deadline counters)")
    p.add_argument("--out", metavar="DIR", type=path_arg,
                   help="output directory of the SITL the fuzzer starts (default: temporary)")
    p.add_argument("--flood", type=float, metavar="FACTOR",
                   help="gcs only: flood its radio port at FACTOR times the normal datagram rate (measured on the "
                        "running mission), every agent real, and report whether any agent missed a control period")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")


def cmd_fuzz(args: argparse.Namespace) -> int:
    """Run ``cotrack fuzz``; exit 0 when every check passed, 1 otherwise, 2 on a usage error."""
    prog = "cotrack fuzz"
    if not args.seconds > 0 or not math.isfinite(args.seconds):
        print(f"{prog}: error: --seconds must be positive and finite (got {args.seconds})", file=sys.stderr)
        return 2
    why = codec.signing_key_problem(args.signing_key) if args.signing_key else None
    if why:
        print(f"{prog}: error: --signing-key {args.signing_key}: {why}", file=sys.stderr)
        return 2
    if args.flood is not None and args.target != "gcs":
        print(f"{prog}: error: --flood goes with the gcs target (got {args.target})", file=sys.stderr)
        return 2
    if args.target == "cores":  # in-process: no SITL to connect to, nothing written
        given = [f for f, v in (("--connect", args.connect), ("--sitl-dir", args.sitl_dir), ("--out", args.out))
                 if v is not None]
        if given:
            print(f"{prog}: error: {', '.join(given)} go{'es' if len(given) == 1 else ''} with the service targets "
                  f"(sim_bridge, gcs, uav_agent), not cores", file=sys.stderr)
            return 2
    if args.sitl_dir is not None and args.connect is None:
        print(f"{prog}: error: --sitl-dir goes with --connect (a running SITL's output directory)", file=sys.stderr)
        return 2
    # Counts and rates a run cannot use: refused before anything starts, naming the option.
    for flag, value, whole in (("--flood", args.flood, False), ("--rate", args.rate, False),
                               ("--speedup", args.speedup, False), ("--per-frame", args.per_frame, True),
                               ("--max-packets", args.max_packets, True)):
        if value is not None and not (math.isfinite(value) and value > 0):
            kind = "a positive whole number" if whole else "positive and finite"
            print(f"{prog}: error: {flag} must be {kind} (got {value})", file=sys.stderr)
            return 2
    try:
        if args.flood is not None:
            result = flood(args.scenario, factor=args.flood, seconds=args.seconds, speedup=args.speedup,
                           seed=args.seed, out=args.out, signing_key_path=args.signing_key)
            result["ok"] = result["ok"] and result["agents_missed_periods"] == 0
        elif args.target == "cores":
            result = fuzz("cores", seconds=args.seconds, seed=args.seed, signing_key=args.signing_key,
                          scenario=args.scenario, per_frame=args.per_frame, max_packets=args.max_packets)
        else:
            result = fuzz(args.target, seconds=args.seconds, seed=args.seed, signing_key=args.signing_key,
                          scenario=args.scenario, rate_hz=args.rate, speedup=args.speedup, connect=args.connect,
                          sitl_dir=args.sitl_dir, out=args.out, max_packets=args.max_packets)
    except (RuntimeError, ValueError, OSError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    else:
        _print(result)
    return 0 if result.get("ok") else 1


def _print(r: dict[str, Any]) -> None:
    p = r["packets"]
    print(f"fuzz {r['target']} ({r['scenario']}, seed {r['seed']}, signing {'on' if r['signing'] else 'off'}): "
          f"{p['tried']} datagrams, {p['valid']} valid ({p['valid_share']}), {'OK' if r['ok'] else 'FAILED'}")
    print("  by kind: " + ", ".join(f"{k} {v}" for k, v in p["by_kind"].items()))
    for name, rej in r.get("rejected", {}).items():
        if rej:
            print(f"  {name} rejected: " + ", ".join(f"{k} {v}" for k, v in rej.items()))
    print(f"  deadline misses: {r.get('deadline_misses')}")
    if "alive" in r:
        down = [k for k, v in r["alive"].items() if not v]
        print("  alive: " + ("all" if not down else "NOT " + ", ".join(down)))
    if "state" in r:
        print(f"  state violations: {r['state']['violations'] or 'none'} over {r['state']['frames']} frames")
    if "telemetry" in r:
        print(f"  telemetry: {r['telemetry']['attitude_samples']} ATTITUDE read, violations "
              f"{r['telemetry']['violations'] or 'none'}; trace rows {r['trace']['rows']}, "
              f"violations {r['trace']['violations'] or 'none'}")


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``fuzz`` subcommand to the ``cotrack`` CLI (``subparsers`` from ``add_subparsers``)."""
    p = subparsers.add_parser(
        "fuzz", help="fuzz a service's MAVLink input (seeded, bounded)",
        description="Send a seeded, bounded stream of hostile MAVLink input (random bytes, truncated, oversized, "
                    "badly checksummed, unknown, unsigned / forged / replayed frames, and at least half valid "
                    "frames with NaN, infinite and out-of-range fields) to a service of a SITL the fuzzer starts "
                    "(or --connect), or to the cores in-process, and check that every service stays up, keeps "
                    "its deadlines, keeps the vehicles within limits and counts every rejection by reason.")
    _add_arguments(p)
    p.set_defaults(func=cmd_fuzz)
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m missions.fuzz", description="The cotrack fuzzer (`cotrack fuzz`).")
    _add_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return cmd_fuzz(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
