"""MAVLink 2 codec: endpoints, robust decoding, signing, ids and cotrack message helpers.

Encoding and decoding go through the generated dialect (common.xml +
cotrack.xml, see :mod:`cotrack.mavlink.dialect`). The helpers take plain
numbers and numpy arrays, never project dataclasses, so the codec does not
depend on the estimation or planning code.

System ids (MAVProxy and QGroundControl use 255, mavsdk_server 245, 0 is the
broadcast address: all kept clear):

=================  ================  ==========================================
node               system id         component id
=================  ================  ==========================================
vehicle of UAV n   ``n`` (1..99)     MAV_COMP_ID_AUTOPILOT1 (1); its camera
                                     MAV_COMP_ID_CAMERA (100), gimbal
                                     MAV_COMP_ID_GIMBAL (154), radio
                                     MAV_COMP_ID_TELEMETRY_RADIO (68)
agent of UAV n     ``100 + n``       MAV_COMP_ID_ONBOARD_COMPUTER (191)
ground station     200               MAV_COMP_ID_MISSIONPLANNER (190)
simulator truth    210               MAV_COMP_ID_USER1 (25)
=================  ================  ==========================================

Signing (MAVLink 2, ``https://mavlink.io/en/guide/message_signing.html``) is
pymavlink's: a 32-byte secret key; outgoing frames carry link id, a 48-bit
timestamp in 10 us units since 2015-01-01 and the first 6 bytes of
``sha256(key + frame)``. The :class:`Decoder` checks the signature *before*
pymavlink's timestamp bookkeeping (pymavlink records a stream's timestamp
before comparing signatures, so one forged frame with a far-future timestamp
would make every genuine frame of that stream look like a replay).
"""

from __future__ import annotations

import collections
import hashlib
import math
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Iterable, NamedTuple, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .dialect import load_dialect

__all__ = [
    "ARDUPLANE_MODES",
    "MODE_GUIDED",
    "MAX_UAVS",
    "GCS_SYSID",
    "SIM_SYSID",
    "VEHICLE_SYSID",
    "AGENT_SYSID",
    "uav_number",
    "VEHICLE_COMPID",
    "CAMERA_COMPID",
    "GIMBAL_COMPID",
    "RADIO_COMPID",
    "AGENT_COMPID",
    "GCS_COMPID",
    "SIM_COMPID",
    "RELAY_CLUSTER",
    "MAX_DETECTIONS",
    "MAX_BEARINGS",
    "MAX_TRUTH",
    "PLAN_HORIZON",
    "MAX_PATH",
    "MAX_PAYLOAD",
    "DETECTION_STATE_FIELDS",
    "MavEndpoint",
    "Decoder",
    "signing_key_from_passphrase",
    "load_signing_key",
    "signing_key_problem",
    "signing_timestamp_now",
    "pack_cov4",
    "unpack_cov4",
    "detection_messages",
    "detections_from_message",
    "detection_state",
    "detections_from_messages",
    "bearing_messages",
    "bearings_from_message",
    "truth_messages",
    "truth_from_message",
    "plan_message",
    "plan_from_message",
    "PlanData",
    "estimate_message",
    "estimate_from_message",
    "EstimateData",
    "link_status_message",
    "path_from_link_status",
]

# --------------------------------------------------------------------------
# System and component ids
# --------------------------------------------------------------------------

#: Largest UAV number: agents use 100 + n and must stay below the GCS's 200.
MAX_UAVS = 99
GCS_SYSID = 200
#: Source of the simulator's COTRACK_TARGET_TRUTH feed (not a vehicle).
SIM_SYSID = 210

#: ArduPlane's custom-mode numbering (ardupilotmega.xml PLANE_MODE), which the simulated vehicles report in
#: HEARTBEAT ``custom_mode``; the agents fly GUIDED only.
ARDUPLANE_MODES: dict[int, str] = {
    0: "MANUAL", 1: "CIRCLE", 2: "STABILIZE", 3: "TRAINING", 4: "ACRO", 5: "FBWA", 6: "FBWB", 7: "CRUISE",
    8: "AUTOTUNE", 10: "AUTO", 11: "RTL", 12: "LOITER", 13: "TAKEOFF", 14: "AVOID_ADSB", 15: "GUIDED",
    16: "INITIALISING", 17: "QSTABILIZE", 18: "QHOVER", 19: "QLOITER", 20: "QLAND", 21: "QRTL",
    22: "QAUTOTUNE", 23: "QACRO", 24: "THERMAL", 25: "LOITERALTQLAND", 26: "AUTOLAND",
}
MODE_GUIDED = 15

# Literal values of common.xml's MAV_COMPONENT entries (checked against the
# generated dialect by the tests), so importing the codec does not generate.
VEHICLE_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1
CAMERA_COMPID = 100  # MAV_COMP_ID_CAMERA
GIMBAL_COMPID = 154  # MAV_COMP_ID_GIMBAL
RADIO_COMPID = 68  # MAV_COMP_ID_TELEMETRY_RADIO
AGENT_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
GCS_COMPID = 190  # MAV_COMP_ID_MISSIONPLANNER
SIM_COMPID = 25  # MAV_COMP_ID_USER1

#: COTRACK_PLAN.cluster_id of a UAV flying as a relay (uav_agent.relays); -1 is "no cluster".
RELAY_CLUSTER = -2


def _check_uav(n: int) -> int:
    n = int(n)
    if not 1 <= n <= MAX_UAVS:
        raise ValueError(f"UAV number must be in 1..{MAX_UAVS} (got {n})")
    return n


def VEHICLE_SYSID(n: int) -> int:  # noqa: N802 - named like the constant it stands for
    """System id of UAV ``n``'s vehicle (``n`` is 1-based: UAV index ``i`` is ``n = i + 1``)."""
    return _check_uav(n)


def AGENT_SYSID(n: int) -> int:  # noqa: N802
    """System id of UAV ``n``'s onboard agent, ``100 + n``."""
    return 100 + _check_uav(n)


def uav_number(sysid: int) -> int:
    """The UAV number ``n`` of a vehicle (``n``) or agent (``100 + n``) system id.

    Raises
    ------
    ValueError
        For any other system id (ground station, simulator, broadcast).
    """
    sysid = int(sysid)
    if 1 <= sysid <= MAX_UAVS:
        return sysid
    if 101 <= sysid <= 100 + MAX_UAVS:
        return sysid - 100
    raise ValueError(f"system id {sysid} is neither a vehicle nor an agent")


# --------------------------------------------------------------------------
# Array capacities of the batched messages (must match cotrack.xml; tested)
# --------------------------------------------------------------------------

MAX_DETECTIONS = 20  # COTRACK_TARGET_DETECTION: 48 + 10 * 20 = 248 payload bytes
MAX_BEARINGS = 22  # COTRACK_BEARING: 26 + 10 * 22 = 246
MAX_TRUTH = 13  # COTRACK_TARGET_TRUTH: 9 + 18 * 13 = 243
PLAN_HORIZON = 8  # COTRACK_PLAN roll_cmd / gimbal_target
MAX_PATH = 8  # COTRACK_LINK_STATUS path
#: MAVLink's payload limit (the length field is one byte).
MAX_PAYLOAD = 255

# --------------------------------------------------------------------------
# Signing keys
# --------------------------------------------------------------------------

_SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z, the MAVLink signing epoch
_SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)


def signing_key_from_passphrase(passphrase: str) -> bytes:
    """32-byte key as MAVProxy derives it (``signing setup <passphrase>``): SHA-256 of the text."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_signing_key(path: str | Path) -> bytes:
    """Read a signing key file: 64 hex digits, or else a passphrase (hashed like MAVProxy).

    Surrounding whitespace is ignored, so ``echo secret > key`` works.
    """
    try:
        text = Path(path).read_text(encoding="utf-8").strip()
    except UnicodeDecodeError:
        raise ValueError("not a signing key file (64 hex digits, or a passphrase of text)") from None
    if not text:
        raise ValueError("empty signing key file (64 hex digits, or a passphrase)")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    return key if len(key) == 32 else signing_key_from_passphrase(text)


def signing_key_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be read as a signing key (:func:`load_signing_key`), in a few words, or None.

    For the commands that check a key file before they start their services.
    """
    try:
        load_signing_key(path)
    except (OSError, ValueError) as exc:
        return getattr(exc, "strerror", None) or str(exc)
    return None


def write_signing_key(path: str | Path, *, overwrite: bool = False) -> Path:
    """Write a new random 32-byte signing key as 64 hex digits, readable by its owner only.

    The file is created with mode 0600 (never world- or group-readable, even
    for an instant: it is opened with those permissions, not chmod-ed later).

    Raises
    ------
    FileExistsError
        When ``path`` exists and ``overwrite`` is false (a key in use is never
        replaced by accident).
    """
    import os
    import secrets

    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    fd = os.open(p, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (secrets.token_bytes(32).hex() + "\n").encode())
    finally:
        os.close(fd)
    return p


def signing_timestamp_now() -> int:
    """The current MAVLink signing timestamp: 10 us units since 2015-01-01 (wall clock)."""
    return int(max(time.time() - _SIGNING_EPOCH, 0.0) * 100_000)


def _check_key(key: bytes | None) -> bytes | None:
    if key is None:
        return None
    key = bytes(key)
    if len(key) != 32:
        raise ValueError(f"a MAVLink 2 signing key has 32 bytes (got {len(key)})")
    return key


# --------------------------------------------------------------------------
# Endpoint and decoder
# --------------------------------------------------------------------------


class _NullFile:
    """Write sink for the MAVLink objects: encoding returns bytes, nothing is written."""

    def write(self, data: bytes) -> int:
        return len(data)


def _dialect_of(obj: Any) -> ModuleType:
    """The dialect module behind an endpoint, a MAVLink object, a dialect module or None."""
    if obj is None:
        return load_dialect()
    if isinstance(obj, ModuleType):
        return obj
    if isinstance(obj, (MavEndpoint, Decoder)):
        return obj.dialect
    mod = sys.modules.get(type(obj).__module__)
    if mod is None or not hasattr(mod, "MAVLink_cotrack_bearing_message"):
        raise TypeError(f"not a cotrack MAVLink endpoint or object: {obj!r}")
    return mod


class Decoder:
    """Robust MAVLink 2 parser that never raises and counts what it drops.

    Wraps its own dialect ``MAVLink`` object in robust parsing mode: invalid
    input comes back from pymavlink as ``MAVLink_bad_data`` (or
    ``MAVLink_unknown``) and is counted in :attr:`errors` by reason:

    ``bad_prefix``      bytes before a frame start marker (one per run)
    ``bad_crc``         checksum mismatch (corruption, or another dialect)
    ``bad_length``      header length disagrees with the frame
    ``bad_flags``       unknown incompatibility flags
    ``malformed``       payload that cannot be unpacked
    ``unknown_id``      valid frame of a message id not in the dialect
    ``truncated``       a datagram ending inside a frame (datagram mode)
    ``unsigned``        unsigned frame while signing is on
    ``bad_signature``   signature mismatch (wrong key, altered frame)
    ``replay``          correct signature but a timestamp not newer than the
                        stream's last one (or a new stream more than 60 s old)
    ``internal``        any other exception inside pymavlink (never expected)

    Parameters
    ----------
    signing_key : bytes, optional
        32-byte secret; when given, only correctly signed frames pass (plus
        message ids in ``allow_unsigned_ids``).
    dialect : module, optional
        Default :func:`~cotrack.mavlink.dialect.load_dialect`.
    stream : bool
        False (default) for datagram transports: every :meth:`feed` is one
        whole datagram and a trailing partial frame is dropped as
        ``truncated``. True for byte streams: a partial frame waits for the
        next :meth:`feed`.
    allow_unsigned_ids : iterable of int
        Message ids accepted without (or with a wrong) signature, passed to
        pymavlink's ``allow_unsigned_callback`` (e.g. RADIO_STATUS from a
        radio that cannot sign). Empty by default.
    initial_timestamp : int, optional
        Signing timestamp the decoder starts from (10 us units since
        2015-01-01); new streams older than it by 60 s are rejected. Default
        the wall clock, as pymavlink's ``setup_signing``.
    """

    def __init__(
        self,
        signing_key: bytes | None = None,
        *,
        dialect: ModuleType | None = None,
        stream: bool = False,
        allow_unsigned_ids: Iterable[int] = (),
        initial_timestamp: int | None = None,
    ) -> None:
        self.dialect = load_dialect() if dialect is None else dialect
        self.stream = bool(stream)
        self.mav = self.dialect.MAVLink(_NullFile(), 0, 0)
        self.mav.robust_parsing = True
        #: Dropped input by reason (see the class docstring).
        self.errors: collections.Counter[str] = collections.Counter()
        #: Messages returned so far.
        self.received = 0
        self._key = _check_key(signing_key)
        self._allowed = frozenset(int(i) for i in allow_unsigned_ids)
        self._sig_reason = "bad_signature"
        if self._key is not None:
            s = self.mav.signing
            s.secret_key = self._key
            s.sign_outgoing = False
            s.timestamp = signing_timestamp_now() if initial_timestamp is None else int(initial_timestamp)
            s.allow_unsigned_callback = self._allow_unsigned if self._allowed else None
            # Instance attribute shadows the method that MAVLink.decode calls.
            self._pymavlink_check = self.mav.check_signature
            self.mav.check_signature = self._check_signature

    @property
    def signing(self) -> bool:
        """True when a signing key is set."""
        return self._key is not None

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        return msg_id in self._allowed

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Verify the signature first, then let pymavlink check the timestamp (replay)."""
        assert self._key is not None
        if hashlib.sha256(self._key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            self._sig_reason = "bad_signature"
            return False
        if not self._pymavlink_check(msgbuf, src_system, src_component):
            self._sig_reason = "replay"
            return False
        return True

    def _classify(self, bad: Any) -> str:
        reason = str(getattr(bad, "reason", ""))
        if reason.startswith("Bad prefix"):
            return "bad_prefix"
        if reason.startswith("invalid MAVLink CRC"):
            return "bad_crc"
        if reason.startswith("invalid MAVLink message length"):
            return "bad_length"
        if reason.startswith("invalid incompat_flags"):
            return "bad_flags"
        if reason.startswith("Invalid signature"):
            data = bytes(bad.data)
            signed = len(data) > 2 and data[0] == self.dialect.PROTOCOL_MARKER_V2 and bool(
                data[2] & self.dialect.MAVLINK_IFLAG_SIGNED
            )
            out = self._sig_reason if signed else "unsigned"
            self._sig_reason = "bad_signature"
            return out
        if reason.startswith(("Unable to unpack", "Bad message", "Unable to instantiate")):
            return "malformed"
        return "other"

    def _reset(self) -> None:
        """Drop buffered bytes and return the parser to its initial state."""
        m = self.mav
        m.buf = bytearray()
        m.buf_index = 0
        m.expected_length = self.dialect.HEADER_LEN_V1 + 2
        m.have_prefix_error = False

    @property
    def pending(self) -> int:
        """Bytes buffered waiting for the rest of a frame (stream mode)."""
        return self.mav.buf_len()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Any]:
        """Parse ``data`` and return the valid messages in order; never raises.

        Dropped input is counted in :attr:`errors`.
        """
        if not self.stream:
            return self._feed_datagram(bytearray(data))
        out: list[Any] = []
        bad_cls = self.dialect.MAVLink_bad_data
        unknown_cls = self.dialect.MAVLink_unknown
        chunk: bytes | bytearray = bytes(data)
        while True:
            try:
                m = self.mav.parse_char(chunk)
            except Exception:  # robust parsing should prevent this; never let it escape
                self.errors["internal"] += 1
                self._reset()
                break
            chunk = b""
            if m is None:
                break
            if isinstance(m, bad_cls):
                self.errors[self._classify(m)] += 1
            elif isinstance(m, unknown_cls):
                self.errors["unknown_id"] += 1
            else:
                out.append(m)
        self.received += len(out)
        return out

    def _feed_datagram(self, buf: bytearray) -> list[Any]:
        """:meth:`feed` of one whole datagram: frames split here, each decoded by pymavlink's ``decode``.

        The same frames, messages and drop reasons as pymavlink's
        ``parse_char`` in robust mode (the stream path above; the fuzz and
        decoder tests hold both to it), at about half the cost per frame:
        ``parse_char`` re-slices its growing buffer and re-reads the header
        for every frame of a batched datagram, and decoding is most of a
        service's receive cost.  A frame's length comes from its header
        (payload length, plus the signature when the signed flag is set);
        bytes before a start marker are one ``bad_prefix`` per run, and a
        datagram ending inside a frame is ``truncated``.
        """
        d = self.dialect
        v1, v2, signed = d.PROTOCOL_MARKER_V1, d.PROTOCOL_MARKER_V2, d.MAVLINK_IFLAG_SIGNED
        mav, unknown_cls, errors = self.mav, d.MAVLink_unknown, self.errors
        out: list[Any] = []
        n, i = len(buf), 0
        while i < n:
            magic = buf[i]
            if magic != v2 and magic != v1:
                j = i + 1
                while j < n and buf[j] != v2 and buf[j] != v1:
                    j += 1
                errors["bad_prefix"] += 1
                i = j
                continue
            if n - i < 3:
                errors["truncated"] += 1
                break
            flags = buf[i + 2]
            if magic == v2:
                end = i + buf[i + 1] + d.HEADER_LEN_V2 + 2 + (d.MAVLINK_SIGNATURE_BLOCK_LEN if flags & signed else 0)
            else:
                end = i + buf[i + 1] + d.HEADER_LEN_V1 + 2
            if end > n:
                errors["truncated"] += 1
                break
            frame = buf[i:end]
            i = end
            if magic == v2 and flags & ~signed:
                errors["bad_flags"] += 1
                continue
            try:
                m = mav.decode(frame)
            except d.MAVError as exc:
                errors[self._classify(d.MAVLink_bad_data(frame, exc.message))] += 1
                continue
            except Exception:  # robust decoding should prevent this; never let it escape
                errors["internal"] += 1
                break
            if isinstance(m, unknown_cls):
                errors["unknown_id"] += 1
            else:
                out.append(m)
        self.received += len(out)
        return out


class MavEndpoint:
    """One MAVLink node: encodes as ``(system_id, component_id)`` and decodes what it receives.

    Encoding uses a dialect ``MAVLink`` object with a null file (the frame is
    returned, the transport sends it); decoding uses a separate one in the
    :attr:`decoder`, so sequence numbers and signing state of the two
    directions never mix.

    Parameters
    ----------
    system_id, component_id : int
        This node's ids (see the module docstring).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing secret: outgoing frames are signed and
        incoming unsigned or badly signed frames are dropped and counted.
    link_id : int
        Signing link id of this endpoint's outgoing stream (0..255).
    initial_timestamp : int, optional
        Signing timestamp to start from (default the wall clock); it
        increases by one per signed frame.
    stream : bool
        Decoder mode, see :class:`Decoder`.
    allow_unsigned_ids : iterable of int
        See :class:`Decoder`.
    dialect : module, optional
        Default :func:`~cotrack.mavlink.dialect.load_dialect`.
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        signing_key: bytes | None = None,
        *,
        link_id: int = 0,
        initial_timestamp: int | None = None,
        stream: bool = False,
        allow_unsigned_ids: Iterable[int] = (),
        dialect: ModuleType | None = None,
    ) -> None:
        if not 0 <= int(system_id) <= 255 or not 0 <= int(component_id) <= 255:
            raise ValueError(f"system and component ids are bytes (got {system_id}, {component_id})")
        if not 0 <= int(link_id) <= 255:
            raise ValueError(f"link id is a byte (got {link_id})")
        self.dialect = load_dialect() if dialect is None else dialect
        self.mav = self.dialect.MAVLink(_NullFile(), srcSystem=int(system_id), srcComponent=int(component_id))
        key = _check_key(signing_key)
        ts = signing_timestamp_now() if initial_timestamp is None else int(initial_timestamp)
        if key is not None:
            # The same state pymavlink's mavutil.mavfile.setup_signing sets up.
            s = self.mav.signing
            s.secret_key = key
            s.sign_outgoing = True
            s.link_id = int(link_id)
            s.timestamp = ts
        self.decoder = Decoder(
            key,
            dialect=self.dialect,
            stream=stream,
            allow_unsigned_ids=allow_unsigned_ids,
            initial_timestamp=ts,
        )

    @property
    def system_id(self) -> int:
        return int(self.mav.srcSystem)

    @property
    def component_id(self) -> int:
        return int(self.mav.srcComponent)

    def encode(self, msg: Any) -> bytes:
        """One MAVLink 2 frame of ``msg`` from this endpoint (sets its header, advances the sequence).

        When signing, the outgoing timestamp is first raised to the newest one
        received (MAVLink signing spec; what pymavlink's mavfile does with its
        single MAVLink object for both directions).
        """
        s = self.mav.signing
        if s.sign_outgoing:
            s.timestamp = max(s.timestamp, self.decoder.mav.signing.timestamp)
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self.mav.total_bytes_sent += len(buf)
        return buf

    def stamp(self, msg: Any) -> Any:
        """Give ``msg`` this endpoint's header without encoding (for the in-memory bus).

        Receivers then read ``get_srcSystem()`` / ``get_srcComponent()`` /
        ``get_seq()`` as after a real decode; advances the sequence like
        :meth:`encode`.
        """
        h = msg.get_header()
        msg._header = self.dialect.MAVLink_header(
            h.msgId, 0, 0, 0, self.mav.seq, self.mav.srcSystem, self.mav.srcComponent
        )
        self.mav.seq = (self.mav.seq + 1) % 256
        return msg

    def feed(self, data: bytes | bytearray | memoryview) -> list[Any]:
        """Shorthand for ``self.decoder.feed(data)``."""
        return self.decoder.feed(data)

    @property
    def errors(self) -> collections.Counter[str]:
        """The decoder's dropped-input counters."""
        return self.decoder.errors


# --------------------------------------------------------------------------
# Small conversions
# --------------------------------------------------------------------------

_TRIU4 = np.triu_indices(4)  # row-major upper triangle: (0,0) (0,1) (0,2) (0,3) (1,1) ...


def pack_cov4(P: ArrayLike) -> list[float]:
    """Upper triangle of a 4x4 covariance in row-major order (COTRACK_TARGET_ESTIMATE.covariance).

    The matrix is symmetrised first, so round-off asymmetry of a filter's
    covariance does not depend on which triangle is sent.
    """
    P = np.asarray(P, dtype=float)
    if P.shape != (4, 4):
        raise ValueError(f"covariance must be 4x4 (got {P.shape})")
    return (0.5 * (P + P.T))[_TRIU4].tolist()


def unpack_cov4(values: Sequence[float] | ArrayLike) -> NDArray[np.float64]:
    """Symmetric 4x4 covariance from its 10 upper-triangle values (inverse of :func:`pack_cov4`)."""
    v = np.asarray(values, dtype=float).reshape(-1)
    if v.size != 10:
        raise ValueError(f"a packed 4x4 covariance has 10 values (got {v.size})")
    P = np.zeros((4, 4))
    P[_TRIU4] = v
    return P + np.triu(P, 1).T


def _pad(values: NDArray[Any], n: int) -> list[Any]:
    """Python list of ``values`` zero-padded to ``n`` (pymavlink packs exactly-sized lists)."""
    out = values.tolist()
    return out + [0] * (n - len(out))


def _ids(target_ids: ArrayLike, lo: int = 0, hi: int = 65535) -> NDArray[np.int64]:
    ids = np.asarray(target_ids).reshape(-1)
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        if not np.all(ids == np.round(ids)):
            raise ValueError("target ids must be integers")
    ids = ids.astype(np.int64)
    vals = ids.tolist()  # a handful of ids: Python's min/max beat numpy's reductions
    if vals and (min(vals) < lo or max(vals) > hi):
        raise ValueError(f"target ids must be in {lo}..{hi}")
    return ids


def _usec(time_usec: int | float) -> int:
    t = int(time_usec)
    if t < 0:
        raise ValueError(f"time_usec must be non-negative (got {time_usec})")
    return t


def _count(msg: Any, capacity: int) -> int:
    """Valid entries of a batched message, never more than the arrays hold."""
    return max(0, min(int(msg.count), capacity))


# --------------------------------------------------------------------------
# COTRACK_TARGET_DETECTION
# --------------------------------------------------------------------------

#: Order of the ``state`` argument / :func:`detection_state` result.
DETECTION_STATE_FIELDS = ("north", "east", "down", "roll", "pitch", "yaw", "gimbal_az", "gimbal_el")


def detection_messages(
    endpoint_or_mav: Any,
    time_usec: int,
    frame_seq: int,
    state: ArrayLike,
    target_ids: ArrayLike,
    px: ArrayLike,
    *,
    camera_id: int = 0,
) -> list[Any]:
    """COTRACK_TARGET_DETECTION messages of one camera frame (thesis eqs 10-15 give the pixels).

    Parameters
    ----------
    endpoint_or_mav : MavEndpoint, MAVLink object, dialect module or None
        Supplies the dialect.
    time_usec : int
        Exposure time, simulated microseconds.
    frame_seq : int
        Frame sequence number (uint32).
    state : array_like, shape (8,)
        Vehicle and gimbal state at exposure, in :data:`DETECTION_STATE_FIELDS`
        order: north, east, down (m), roll, pitch, yaw, gimbal_az, gimbal_el
        (rad).
    target_ids : array_like of int, shape (K,)
    px : array_like, shape (K, 2)
        Pixel coordinates ``[px, py]``, principal point at 0.
    camera_id : int

    Returns
    -------
    list of message
        ``ceil(K / MAX_DETECTIONS)`` messages (one, with count 0, when
        ``K == 0``), numbered ``part = 0 .. parts - 1``, each with the full
        state.
    """
    d = _dialect_of(endpoint_or_mav)
    st = np.asarray(state, dtype=float).reshape(-1)
    if st.size != len(DETECTION_STATE_FIELDS):
        raise ValueError(f"state has {len(DETECTION_STATE_FIELDS)} values {DETECTION_STATE_FIELDS} (got {st.size})")
    ids = _ids(target_ids)
    pix = np.asarray(px, dtype=float).reshape(-1, 2) if ids.size else np.zeros((0, 2))
    if pix.shape[0] != ids.size:
        raise ValueError(f"{ids.size} target ids but {pix.shape[0]} pixel pairs")
    parts = max(1, math.ceil(ids.size / MAX_DETECTIONS))
    if parts > 255:
        raise ValueError(f"{ids.size} detections need more than 255 parts")
    s = st.tolist()
    msgs = []
    for part in range(parts):
        sl = slice(part * MAX_DETECTIONS, (part + 1) * MAX_DETECTIONS)
        k = ids[sl].size
        msgs.append(
            d.MAVLink_cotrack_target_detection_message(
                time_usec=_usec(time_usec), camera_id=int(camera_id), frame_seq=int(frame_seq),
                part=part, parts=parts,
                north=s[0], east=s[1], down=s[2], roll=s[3], pitch=s[4], yaw=s[5],
                gimbal_az=s[6], gimbal_el=s[7], count=k,
                target_id=_pad(ids[sl], MAX_DETECTIONS),
                px=_pad(pix[sl, 0], MAX_DETECTIONS),
                py=_pad(pix[sl, 1], MAX_DETECTIONS),
            )
        )
    return msgs


def detections_from_message(msg: Any) -> list[tuple[int, float, float]]:
    """``(target_id, px, py)`` of each detection in one COTRACK_TARGET_DETECTION."""
    k = _count(msg, MAX_DETECTIONS)
    return [(int(i), float(x), float(y)) for i, x, y in zip(msg.target_id[:k], msg.px[:k], msg.py[:k])]


def detection_state(msg: Any) -> NDArray[np.float64]:
    """The vehicle and gimbal state at exposure, shape (8,), in :data:`DETECTION_STATE_FIELDS` order."""
    return np.array([float(getattr(msg, f)) for f in DETECTION_STATE_FIELDS])


def detections_from_messages(
    msgs: Iterable[Any],
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Reassemble the parts of one frame: ``(state (8,), target_ids (K,), px (K, 2))``.

    Parts are taken in ``part`` order, duplicates ignored; missing parts
    simply contribute nothing (every part is usable alone).

    Raises
    ------
    ValueError
        If the messages belong to different frames, or there are none.
    """
    by_part: dict[int, Any] = {}
    frame = None
    for m in msgs:
        key = (int(m.frame_seq), int(m.camera_id), int(m.time_usec))
        if frame is None:
            frame = key
        elif key != frame:
            raise ValueError(f"messages of different frames: {frame} and {key}")
        by_part.setdefault(int(m.part), m)
    if frame is None:
        raise ValueError("no detection message")
    ordered = [by_part[p] for p in sorted(by_part)]
    rows = [r for m in ordered for r in detections_from_message(m)]
    ids = np.array([r[0] for r in rows], dtype=np.int64)
    pix = np.array([r[1:] for r in rows], dtype=float).reshape(-1, 2)
    return detection_state(ordered[0]), ids, pix


# --------------------------------------------------------------------------
# COTRACK_BEARING
# --------------------------------------------------------------------------


def bearing_messages(
    endpoint_or_mav: Any,
    time_usec: int,
    source_sysid: int,
    p_uav_ned: ArrayLike,
    sigma: float,
    target_ids: ArrayLike,
    az: ArrayLike,
    el: ArrayLike,
) -> list[Any]:
    """COTRACK_BEARING messages of one frame's bearings (thesis eq 18 convention).

    Parameters
    ----------
    endpoint_or_mav : MavEndpoint, MAVLink object, dialect module or None
    time_usec : int
        Frame time, simulated microseconds.
    source_sysid : int
        Vehicle system id of the measuring UAV.
    p_uav_ned : array_like, shape (3,)
        Sensor position, NED metres.
    sigma : float
        Bearing noise standard deviation, rad.
    target_ids, az, el : array_like, shape (K,)
        Target ids and line-of-sight angles (rad, elevation positive down).

    Returns
    -------
    list of message
        ``ceil(K / MAX_BEARINGS)`` messages; empty when ``K == 0``.
    """
    d = _dialect_of(endpoint_or_mav)
    p = np.asarray(p_uav_ned, dtype=float).reshape(-1)
    if p.size != 3:
        raise ValueError(f"p_uav_ned must have 3 components (got {p.size})")
    ids = _ids(target_ids)
    a = np.asarray(az, dtype=float).reshape(-1)
    e = np.asarray(el, dtype=float).reshape(-1)
    if not ids.size == a.size == e.size:
        raise ValueError(f"lengths differ: {ids.size} ids, {a.size} az, {e.size} el")
    pn, pe, pd = p.tolist()
    msgs = []
    for start in range(0, ids.size, MAX_BEARINGS):
        sl = slice(start, start + MAX_BEARINGS)
        msgs.append(
            d.MAVLink_cotrack_bearing_message(
                time_usec=_usec(time_usec), source_sysid=int(source_sysid),
                p_north=pn, p_east=pe, p_down=pd, sigma=float(sigma), count=ids[sl].size,
                target_id=_pad(ids[sl], MAX_BEARINGS), az=_pad(a[sl], MAX_BEARINGS), el=_pad(e[sl], MAX_BEARINGS),
            )
        )
    return msgs


def bearings_from_message(msg: Any) -> list[tuple[int, float, float]]:
    """``(target_id, az, el)`` of each bearing in one COTRACK_BEARING.

    The common part (time, source, sensor position, sigma) is in the
    message's ``time_usec``, ``source_sysid``, ``p_north/p_east/p_down`` and
    ``sigma`` fields.
    """
    k = _count(msg, MAX_BEARINGS)
    return [(int(i), float(a), float(e)) for i, a, e in zip(msg.target_id[:k], msg.az[:k], msg.el[:k])]


# --------------------------------------------------------------------------
# COTRACK_TARGET_TRUTH
# --------------------------------------------------------------------------


def truth_messages(
    endpoint_or_mav: Any,
    time_usec: int,
    target_ids: ArrayLike,
    pos: ArrayLike,
    vel: ArrayLike,
) -> list[Any]:
    """COTRACK_TARGET_TRUTH messages of the simulator's target truth.

    Parameters
    ----------
    target_ids : array_like of int, shape (T,)
    pos, vel : array_like, shape (T, 2)
        ``[north, east]`` positions (m) and ``[v_north, v_east]`` velocities (m/s).

    Returns
    -------
    list of message
        ``ceil(T / MAX_TRUTH)`` messages; empty when ``T == 0``.
    """
    d = _dialect_of(endpoint_or_mav)
    ids = _ids(target_ids)
    P = np.asarray(pos, dtype=float).reshape(-1, 2) if ids.size else np.zeros((0, 2))
    V = np.asarray(vel, dtype=float).reshape(-1, 2) if ids.size else np.zeros((0, 2))
    if not ids.size == P.shape[0] == V.shape[0]:
        raise ValueError(f"lengths differ: {ids.size} ids, {P.shape[0]} positions, {V.shape[0]} velocities")
    msgs = []
    for start in range(0, ids.size, MAX_TRUTH):
        sl = slice(start, start + MAX_TRUTH)
        msgs.append(
            d.MAVLink_cotrack_target_truth_message(
                time_usec=_usec(time_usec), count=ids[sl].size, target_id=_pad(ids[sl], MAX_TRUTH),
                north=_pad(P[sl, 0], MAX_TRUTH), east=_pad(P[sl, 1], MAX_TRUTH),
                v_north=_pad(V[sl, 0], MAX_TRUTH), v_east=_pad(V[sl, 1], MAX_TRUTH),
            )
        )
    return msgs


def truth_from_message(msg: Any) -> list[tuple[int, float, float, float, float]]:
    """``(target_id, north, east, v_north, v_east)`` of each target in one COTRACK_TARGET_TRUTH."""
    k = _count(msg, MAX_TRUTH)
    cols = zip(msg.target_id[:k], msg.north[:k], msg.east[:k], msg.v_north[:k], msg.v_east[:k])
    return [(int(i), float(n), float(e), float(vn), float(ve)) for i, n, e, vn, ve in cols]


# --------------------------------------------------------------------------
# COTRACK_PLAN
# --------------------------------------------------------------------------


class PlanData(NamedTuple):
    """Contents of a COTRACK_PLAN (arrays cut to the plan's horizon)."""

    time_usec: int
    uav_sysid: int
    period_s: float
    state: NDArray[np.float64]  # (5,) north, east, course, roll, altitude
    roll_cmd: NDArray[np.float64]  # (horizon,)
    gimbal_target: NDArray[np.int64]  # (horizon,), -1 none
    cluster_id: int
    w2: float


def plan_message(
    endpoint_or_mav: Any,
    time_usec: int,
    uav_sysid: int,
    period_s: float,
    state: ArrayLike,
    roll_cmd: ArrayLike,
    gimbal_target: ArrayLike | None = None,
    cluster_id: int = -1,
    w2: float = 0.0,
) -> Any:
    """A COTRACK_PLAN (the receding-horizon plan of thesis ch. 4, eqs 49-52).

    Parameters
    ----------
    state : array_like, shape (5,)
        UAV state at plan start: north, east (m), course, roll (rad), altitude (m).
    roll_cmd : array_like, shape (m,), m <= PLAN_HORIZON
        Roll command per step, rad.
    gimbal_target : array_like of int, shape (m,), optional
        Target id pointed at per step, -1 for none (default all -1).
    cluster_id : int
        Assigned cluster, -1 for none.
    w2 : float
        J2 weight (eq 53).
    """
    d = _dialect_of(endpoint_or_mav)
    st = np.asarray(state, dtype=float).reshape(-1)
    if st.size != 5:
        raise ValueError(f"plan state is (north, east, course, roll, altitude) (got {st.size} values)")
    u = np.asarray(roll_cmd, dtype=float).reshape(-1)
    m = u.size
    if not 1 <= m <= PLAN_HORIZON:
        raise ValueError(f"plan horizon must be 1..{PLAN_HORIZON} (got {m})")
    g = np.full(m, -1, dtype=np.int64) if gimbal_target is None else _ids(gimbal_target, -1, 32767)
    if g.size != m:
        raise ValueError(f"{m} roll commands but {g.size} gimbal targets")
    n, e, chi, phi, alt = st.tolist()
    gt = g.tolist() + [-1] * (PLAN_HORIZON - m)
    return d.MAVLink_cotrack_plan_message(
        time_usec=_usec(time_usec), uav_sysid=int(uav_sysid), period_s=float(period_s), horizon=m,
        north=n, east=e, course=chi, roll=phi, altitude=alt,
        roll_cmd=_pad(u, PLAN_HORIZON), gimbal_target=gt, cluster_id=int(cluster_id), w2=float(w2),
    )


def plan_from_message(msg: Any) -> PlanData:
    """Read a COTRACK_PLAN back (inverse of :func:`plan_message`)."""
    h = max(0, min(int(msg.horizon), PLAN_HORIZON))
    return PlanData(
        time_usec=int(msg.time_usec),
        uav_sysid=int(msg.uav_sysid),
        period_s=float(msg.period_s),
        state=np.array([msg.north, msg.east, msg.course, msg.roll, msg.altitude], dtype=float),
        roll_cmd=np.array(msg.roll_cmd[:h], dtype=float),
        gimbal_target=np.array(msg.gimbal_target[:h], dtype=np.int64),
        cluster_id=int(msg.cluster_id),
        w2=float(msg.w2),
    )


# --------------------------------------------------------------------------
# COTRACK_TARGET_ESTIMATE
# --------------------------------------------------------------------------


class EstimateData(NamedTuple):
    """Contents of a COTRACK_TARGET_ESTIMATE."""

    time_usec: int
    source_sysid: int
    target_id: int
    x: NDArray[np.float64]  # (4,) [north, v_north, east, v_east]
    P: NDArray[np.float64]  # (4, 4)
    flags: int


def estimate_message(
    endpoint_or_mav: Any,
    time_usec: int,
    source_sysid: int,
    target_id: int,
    x: ArrayLike,
    P: ArrayLike,
    flags: int = 0,
) -> Any:
    """A COTRACK_TARGET_ESTIMATE of state ``x = [n, vn, e, ve]`` (thesis eqs 8-9) and covariance ``P``.

    ``flags`` is a COTRACK_ESTIMATE_FLAGS bitmask.
    """
    d = _dialect_of(endpoint_or_mav)
    xv = np.asarray(x, dtype=float).reshape(-1)
    if xv.size != 4:
        raise ValueError(f"target state is [north, v_north, east, v_east] (got {xv.size} values)")
    n, vn, e, ve = xv.tolist()
    return d.MAVLink_cotrack_target_estimate_message(
        time_usec=_usec(time_usec), source_sysid=int(source_sysid), target_id=int(_ids([target_id])[0]),
        north=n, v_north=vn, east=e, v_east=ve, covariance=pack_cov4(P), flags=int(flags),
    )


def estimate_from_message(msg: Any) -> EstimateData:
    """Read a COTRACK_TARGET_ESTIMATE back (inverse of :func:`estimate_message`)."""
    return EstimateData(
        time_usec=int(msg.time_usec),
        source_sysid=int(msg.source_sysid),
        target_id=int(msg.target_id),
        x=np.array([msg.north, msg.v_north, msg.east, msg.v_east], dtype=float),
        P=unpack_cov4(msg.covariance),
        flags=int(msg.flags),
    )


# --------------------------------------------------------------------------
# COTRACK_LINK_STATUS
# --------------------------------------------------------------------------


def link_status_message(
    endpoint_or_mav: Any,
    time_usec: int,
    uav_sysid: int,
    link_probability: float,
    delivery_ratio: float,
    path: Sequence[int],
    sent: int,
    delivered: int,
    dropped: int,
) -> Any:
    """A COTRACK_LINK_STATUS (thesis eqs 30-33: best-path probability to the ground station).

    Parameters
    ----------
    path : sequence of int
        System ids of the nodes after this UAV along the best path, ending
        with the ground station's (``[GCS_SYSID]`` for a direct link); at most
        :data:`MAX_PATH`. ``hops = len(path)``.
    """
    p = [int(s) for s in path]
    if len(p) > MAX_PATH:
        raise ValueError(f"path longer than {MAX_PATH} hops: {p}")
    if any(not 0 <= s <= 255 for s in p):
        raise ValueError(f"system ids are bytes: {p}")
    d = _dialect_of(endpoint_or_mav)
    return d.MAVLink_cotrack_link_status_message(
        time_usec=_usec(time_usec), uav_sysid=int(uav_sysid), link_probability=float(link_probability),
        delivery_ratio=float(delivery_ratio), hops=len(p), path=p + [0] * (MAX_PATH - len(p)),
        sent=int(sent), delivered=int(delivered), dropped=int(dropped),
    )


def path_from_link_status(msg: Any) -> list[int]:
    """The path of a COTRACK_LINK_STATUS, ``path[:hops]``."""
    h = max(0, min(int(msg.hops), MAX_PATH))
    return [int(s) for s in msg.path[:h]]
