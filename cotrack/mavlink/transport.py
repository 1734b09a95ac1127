"""UDP transport for MAVLink 2 frames, and a MAVProxy-compatible telemetry log.

The multi-process SITL (``python -m sim_bridge | uav_agent | gcs``) carries
real MAVLink 2 frames over loopback UDP. This module is the I/O layer under
the sans-I/O cores (:mod:`cotrack.nodes`): plain non-blocking sockets driven
by :mod:`selectors`, no threads.

* :class:`UdpListener` is the *udpin* side: it binds ``host:port``,
  remembers every peer address it has heard and sends to all of them (what a
  pymavlink ``udpin:`` connection does) or to one.
* :class:`UdpSender` is the *udpout* side: it sends to one fixed address
  and receives whatever comes back to its ephemeral port.
* :class:`MavLink` puts a :class:`~cotrack.mavlink.codec.Decoder` and a
  shared :class:`EndpointPool` on one of those sockets: ``poll()`` returns
  decoded messages (never raises; malformed datagrams are counted by reason
  in :attr:`MavLink.errors` and logged at debug level, rate-limited),
  ``send(msg)`` encodes with the endpoint of the message's own header ids,
  ``send_frames(frames)`` packs several frames into one datagram.
* :class:`TlogWriter` writes a ``.tlog`` exactly as pymavlink's
  ``mavlogfile`` does (8-byte big-endian microseconds since the Unix epoch,
  then the raw frame), flushed regularly so a killed process leaves a file
  ``mavlogdump.py`` and ``mavutil.mavlink_connection(path)`` read. Each
  frame has one record, as in MAVProxy's tlogs: a frame sent to several
  links or peers in one send shares a :class:`FrameRecorder`
  (:func:`send_to_all`), and a received frame sent on is not recorded again.
  :class:`LineWriter` does the same for text records (CSV rows). Both write
  whole records only (one ``os.write`` of complete records per flush; a
  short write, e.g. a full disk, is cut back to the last whole record), can
  append to a file left by a killed process (its torn last record is cut
  first), and report a write error in ``error`` instead of raising.

Hostile input
-------------
A listener's peers (who gets its traffic) are, for the services'
listeners (``peers_on_valid=True``), only the addresses that sent at least
one frame that decoded, so random bytes or, with signing, unsigned or
forged frames never subscribe anyone to the telemetry. A udpout socket of a
service (``only_remote=True``) accepts datagrams from its remote address
only (``recv_errors["foreign_source"]``). With signing, links use
:class:`ReplayWindowDecoder`: a correctly signed frame is refused as a
replay when its timestamp was already seen or is more than
``replay_window_s`` older than its stream's newest, so frames the radio's
jitter reordered are kept (MAVLink's strictly increasing rule would drop
them) while duplicates and old frames are still refused.

Encoding identity
-----------------
A process may speak for several MAVLink identities (the simulator for every
vehicle and for its truth source). The :class:`EndpointPool` keeps one
:class:`~cotrack.mavlink.codec.MavEndpoint` per ``(system, component)`` and
encodes a message with the one matching ``msg.get_srcSystem()`` and
``msg.get_srcComponent()``, which the cores set with
:func:`cotrack.nodes.stamp`; each identity therefore has its own sequence
numbers and signing stream. A message that was *received* (decoded by a
:class:`MavLink`) and is sent on, such as a radio relay or the ground
station's telemetry forward, goes out as its original frame: a relay never
re-encodes, so the sender's header, sequence and signature survive (see the
"Signing" decision in ``docs/architecture.md``).
"""

from __future__ import annotations

import collections
import errno
import hashlib
import logging
import os
import selectors
import socket
import struct
import time
from pathlib import Path
from types import ModuleType
from typing import Any, Iterable, Sequence

from .codec import Decoder, MavEndpoint
from .dialect import load_dialect

__all__ = [
    "DEFAULT_HOST",
    "RCVBUF_BYTES",
    "MAX_DATAGRAM",
    "PortInUseError",
    "UdpListener",
    "UdpSender",
    "EndpointPool",
    "MavLink",
    "TlogWriter",
    "LineWriter",
    "FrameRecorder",
    "send_to_all",
    "ReplayWindowDecoder",
    "REPLAY_WINDOW_S",
    "RateLimitedLog",
    "Poller",
    "port_is_free",
    "udp_socket_drops",
]

DEFAULT_HOST = "127.0.0.1"
#: A listener stops sending to a peer silent this long [s, wall] (every MAVLink node heartbeats at 1 Hz).
PEER_EXPIRY_S = 30.0
#: Receive buffer asked for every socket. A 10 Hz camera at 10x speed with a
#: few UAVs is ~1000 datagrams/s; the Linux default (~208 KiB, ~800 frames)
#: overflows during a planner pause of the receiving process.
RCVBUF_BYTES = 4 * 1024 * 1024
#: Largest UDP payload read in one call (MAVLink frames are <= 280 bytes,
#: but a datagram may carry several).
MAX_DATAGRAM = 65535
#: Datagram size limits of :meth:`MavLink.send_frames`.
LOOPBACK_DATAGRAM = 60000
MTU_DATAGRAM = 1472
#: Attribute set on messages decoded by a :class:`MavLink`: their original
#: frame is what a relay sends on.
RX_TAG = "_cotrack_rx"
#: Signed frames up to this much older than their stream's newest are still
#: accepted once (reordered by the radio's jitter, which is tens of ms).
REPLAY_WINDOW_S = 2.0

Address = tuple[str, int]

_log = logging.getLogger("cotrack.transport")


class PortInUseError(OSError):
    """A UDP port that another socket already holds.

    ``str(err)`` is one line naming the port, for a command line to print
    before exiting with code 2.
    """

    def __init__(self, host: str, port: int, detail: str = "") -> None:
        self.host = host
        self.port = int(port)
        msg = f"UDP port {port} on {host} is already in use"
        if detail:
            msg += f" ({detail})"
        super().__init__(errno.EADDRINUSE, msg)

    def __str__(self) -> str:
        return str(self.args[1])


class RateLimitedLog:
    """Log a recurring condition once per key and interval, with the count suppressed.

    Parameters
    ----------
    logger : logging.Logger
    interval_s : float
        Minimum wall time between two records of one key.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self.logger = logger
        self.interval_s = float(interval_s)
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def log(self, level: int, key: str, msg: str, *args: Any) -> None:
        if not self.logger.isEnabledFor(level):
            return
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            self._suppressed[key] += 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        suffix = f" ({n} similar suppressed)" if n else ""
        self.logger.log(level, msg + suffix, *args)


def _make_socket(rcvbuf: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(rcvbuf))
    except OSError:  # a kernel limit: keep the default rather than fail
        pass
    sock.setblocking(False)
    return sock


def udp_socket_drops() -> dict[str, int]:
    """``{socket inode: datagrams dropped}`` of every UDP socket (Linux ``/proc/net/udp``, ``udp6``); else empty."""
    out: dict[str, int] = {}
    for path in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(path) as f:
                next(f, None)  # the header
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13:
                        out[cols[9]] = int(cols[-1])
        except (OSError, ValueError):
            continue
    return out


class _UdpSocket:
    """Common part of the two sides: non-blocking receive and counted sends.

    Attributes
    ----------
    datagrams_in, bytes_in, datagrams_out, bytes_out : int
    send_errors : collections.Counter
        Datagrams not sent, by reason: ``would_block`` (send buffer full),
        ``no_buffers`` (ENOBUFS), ``refused`` (ICMP port unreachable seen on
        the socket), ``no_peer`` (a listener with nobody to send to),
        ``other``.
    """

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.datagrams_in = 0
        self.bytes_in = 0
        self.datagrams_out = 0
        self.bytes_out = 0
        self.send_errors: collections.Counter[str] = collections.Counter()
        self.recv_errors: collections.Counter[str] = collections.Counter()
        self.closed = False

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def local_address(self) -> Address:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def rcvbuf(self) -> int:
        """The receive buffer the kernel granted (Linux reports twice the request)."""
        return int(self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))

    def _on_datagram(self, addr: Address) -> None:
        """Hook for the listener's peer table."""

    def _accept(self, addr: Address) -> bool:
        """Hook: False drops a datagram from ``addr`` unread (a udpout socket's source filter)."""
        return True

    def recv(self, max_datagrams: int = 4096) -> list[tuple[bytes, Address]]:
        """Every datagram waiting (at most ``max_datagrams``), without blocking."""
        out: list[tuple[bytes, Address]] = []
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                # An earlier datagram hit a closed port (ICMP); the socket is fine.
                self.recv_errors["refused"] += 1
                continue
            except OSError as exc:
                self.recv_errors[errno.errorcode.get(exc.errno or 0, "other")] += 1
                break
            addr = (str(addr[0]), int(addr[1]))
            if not self._accept(addr):
                self.recv_errors["foreign_source"] += 1
                continue
            self.datagrams_in += 1
            self.bytes_in += len(data)
            self._on_datagram(addr)
            out.append((data, addr))
        return out

    def kernel_drops(self, table: dict[str, int] | None = None) -> int | None:
        """Datagrams the kernel dropped for this socket (its receive buffer was full), or None where unknown.

        Linux counts them per socket in ``/proc/net/udp`` (column ``drops``,
        matched by the socket's inode); nothing on the receive path pays for
        it.  A flood or a stalled reader loses whole datagrams there, before
        any decoder could count them (QA, session 12).  ``table``: one
        :func:`udp_socket_drops` for many sockets (one read of the file).
        """
        if self.closed:
            return None
        try:
            inode = str(os.fstat(self.sock.fileno()).st_ino)
        except OSError:
            return None
        table = udp_socket_drops() if table is None else table
        return table.get(inode)

    def _sendto(self, data: bytes, addr: Address) -> bool:
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.send_errors["would_block"] += 1
            return False
        except ConnectionRefusedError:
            self.send_errors["refused"] += 1
            return False
        except OSError as exc:
            self.send_errors["no_buffers" if exc.errno == errno.ENOBUFS else "other"] += 1
            return False
        self.datagrams_out += 1
        self.bytes_out += len(data)
        return True

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.sock.close()

    def __enter__(self) -> "_UdpSocket":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def counters(self) -> dict[str, Any]:
        return {"datagrams_in": self.datagrams_in, "bytes_in": self.bytes_in,
                "datagrams_out": self.datagrams_out, "bytes_out": self.bytes_out,
                "send_errors": dict(self.send_errors), "recv_errors": dict(self.recv_errors)}


class UdpListener(_UdpSocket):
    """The *udpin* side: bound to ``host:port``, replies to every peer it has heard.

    Parameters
    ----------
    port : int
        Port to bind; 0 picks a free one (see :attr:`port`).
    host : str
        Address to bind, loopback by default.
    rcvbuf : int
        Receive (and send) buffer size asked for, bytes.

    peers_on_valid : bool
        False (default): every address a datagram came from joins
        :attr:`peers`. True: only through :meth:`note_peer`, which
        :class:`MavLink` calls for datagrams holding at least one frame that
        decoded (with signing: correctly signed), so junk, unsigned or forged
        input never subscribes its sender to this socket's traffic.
    never_peers : iterable of (host, port)
        Addresses that may send here but never join :attr:`peers`: a service
        that gets this socket's traffic by another way (the gcs relaying a
        ground station's commands to a vehicle port from its radio port,
        which hears the vehicle's telemetry from the simulator already).

    Raises
    ------
    PortInUseError
        When another socket holds the port (no ``SO_REUSEADDR``: two
        listeners on one port would split the traffic between them).

    Attributes
    ----------
    peers : dict
        ``(host, port) -> wall time (time.monotonic) last heard``, in the
        order first heard.
    """

    def __init__(self, port: int, host: str = DEFAULT_HOST, *, rcvbuf: int = RCVBUF_BYTES,
                 peers_on_valid: bool = False, never_peers: Iterable[Address] = ()) -> None:
        sock = _make_socket(rcvbuf)
        try:
            sock.bind((host, int(port)))
        except OSError as exc:
            sock.close()
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                raise PortInUseError(host, port, exc.strerror or "") from None
            raise
        super().__init__(sock)
        self.host = host
        self.port = self.local_address[1]
        self.peers: dict[Address, float] = {}
        self.peers_on_valid = bool(peers_on_valid)
        self.never_peers = frozenset((str(h), int(p)) for h, p in never_peers)
        self.expired_peers = 0  # peers dropped after PEER_EXPIRY_S of silence
        self._next_expiry = 0.0

    def _on_datagram(self, addr: Address) -> None:
        if not self.peers_on_valid:
            self.note_peer(addr)

    def note_peer(self, addr: Address) -> None:
        """``addr`` sent valid input: it joins (or refreshes) :attr:`peers`, unless one of :attr:`never_peers`."""
        if addr not in self.never_peers:
            self.peers[addr] = time.monotonic()

    def live_peers(self) -> list[Address]:
        """The peers heard within :data:`PEER_EXPIRY_S`; the others leave :attr:`peers` (once a second at most).

        A ground station sends a HEARTBEAT every second; a client that closed its socket (or junk from
        throw-away ports) was sent this socket's traffic for the rest of the run (QA, session 13).
        :meth:`send` to every peer uses it; a service sending to each peer by address must too.
        """
        now = time.monotonic()
        if now >= self._next_expiry:
            self._next_expiry = now + 1.0
            stale = [a for a, heard in self.peers.items() if now - heard > PEER_EXPIRY_S]
            for a in stale:
                del self.peers[a]
            self.expired_peers += len(stale)
        return list(self.peers)

    def counters(self) -> dict[str, Any]:
        return {**super().counters(), "peers": len(self.peers), "expired_peers": self.expired_peers}

    def send(self, data: bytes, addr: Address | None = None) -> int:
        """Send ``data`` to ``addr``, or to every peer heard when ``addr`` is None.

        Returns
        -------
        int
            Datagrams sent (0 with no peer yet: counted as ``no_peer``).
        """
        if addr is not None:
            return int(self._sendto(data, addr))
        peers = self.live_peers()
        if not peers:
            self.send_errors["no_peer"] += 1
            return 0
        return sum(self._sendto(data, a) for a in peers)

    def __repr__(self) -> str:
        return f"UdpListener({self.host}:{self.port}, {len(self.peers)} peers)"


class UdpSender(_UdpSocket):
    """The *udpout* side: sends to ``host:port`` from an ephemeral loopback port.

    The socket is not connected, so an ICMP "port unreachable" (nobody
    listening yet) does not poison later sends. By default it receives
    replies from any address (as pymavlink's ``udpout:``); with
    ``only_remote`` only datagrams from ``host:port`` are read, the others
    are dropped unread and counted in ``recv_errors["foreign_source"]`` (a
    service's link to one known peer: nobody else can inject into it).
    """

    def __init__(self, host: str, port: int, *, rcvbuf: int = RCVBUF_BYTES, bind_host: str | None = None,
                 only_remote: bool = False) -> None:
        sock = _make_socket(rcvbuf)
        try:
            sock.bind((bind_host if bind_host is not None else (DEFAULT_HOST if host.startswith("127.") else ""), 0))
        except OSError:
            sock.close()
            raise
        super().__init__(sock)
        self.remote: Address = (host, int(port))
        self.only_remote = bool(only_remote)
        try:  # compare with what recvfrom reports: a numeric address
            self._remote_ip: Address = (socket.gethostbyname(host), int(port))
        except OSError:
            self._remote_ip = self.remote

    @property
    def remote_ip(self) -> Address:
        """The remote address as ``recvfrom`` reports the remote's datagrams (numeric host)."""
        return self._remote_ip

    def _accept(self, addr: Address) -> bool:
        return not self.only_remote or addr == self._remote_ip

    def send(self, data: bytes, addr: Address | None = None) -> int:
        """Send ``data`` to the remote address (or to ``addr``); returns datagrams sent."""
        return int(self._sendto(data, self.remote if addr is None else addr))

    def __repr__(self) -> str:
        return f"UdpSender(-> {self.remote[0]}:{self.remote[1]})"


def port_is_free(port: int, host: str = DEFAULT_HOST) -> bool:
    """True when a UDP socket can bind ``host:port`` right now."""
    try:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    except OSError:
        return False
    try:
        s.bind((host, int(port)))
        return True
    except OSError:
        return False
    finally:
        s.close()


# --------------------------------------------------------------------------
# Telemetry log
# --------------------------------------------------------------------------


class _RecordFile:
    """An append-only file of whole records (see :class:`TlogWriter`, :class:`LineWriter`).

    Records are buffered and written with ``os.write`` in whole records, so a
    process killed at any instant leaves only complete records on disk. A
    write error (``ENOSPC``: disk full, ``EIO``, ...) never raises: the file
    is cut back to the last whole record that reached it, :attr:`error`
    keeps the exception, and later records are counted in :attr:`lost` and
    dropped; the owner decides whether to stop (the services do, saying
    why). An interrupt inside a write (Ctrl-C) is raised after the same cut,
    and the next flush writes the rest.

    Parameters
    ----------
    path : str or Path
        File to write; parent directories are created.
    flush_interval_s : float
        Buffered records are written at the first record this long (wall
        clock) after the last write, or by :meth:`flush_if_due`.
    append : bool
        Keep the file's content and add to it (a restarted service resumes
        its record); a torn last record left by a killed writer is cut
        first (:attr:`repaired_bytes`). False truncates the file.
    max_buffer : int
        Bytes buffered before a write regardless of the interval.

    Raises
    ------
    OSError
        When the file cannot be opened (a read-only place, a file where a
        directory is expected, no space for the directory entry).
    """

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.5, append: bool = False,
                 max_buffer: int = 256 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.repaired_bytes = self.repair(self.path) if append and self.path.exists() else 0
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
        self._fd: int | None = os.open(self.path, flags, 0o644)
        self._size = os.fstat(self._fd).st_size  # bytes on disk: always a record boundary
        self.flush_interval_s = float(flush_interval_s)
        self.max_buffer = int(max_buffer)
        self._buf = bytearray()
        self._pending = 0  # records in the buffer
        self._last_flush = time.monotonic()
        #: Records and bytes handed to :meth:`_append` and not lost.
        self.records = 0
        self.bytes = 0
        #: Records dropped after a write error.
        self.lost = 0
        #: The write error that stopped the file, or None.
        self.error: OSError | None = None
        self._synced = (self._size, 0)  # bytes on disk and records confirmed by the last sync()

    @staticmethod
    def record_end(data: bytes | memoryview, pos: int) -> int | None:
        """End offset of the whole record starting at ``pos``, or None if it is torn (subclasses)."""
        raise NotImplementedError

    @classmethod
    def repair(cls, path: str | Path) -> int:
        """Cut a torn last record off ``path`` (a writer killed mid-write); returns the bytes cut."""
        p = Path(path)
        data = p.read_bytes()
        pos = 0
        while pos < len(data):
            end = cls.record_end(data, pos)
            if end is None:
                break
            pos = end
        cut = len(data) - pos
        if cut:
            os.truncate(p, pos)
        return cut

    @property
    def closed(self) -> bool:
        return self._fd is None

    def _append(self, rec: bytes) -> None:
        if self._fd is None:
            if self.error is not None:
                self.lost += 1
            return
        self._buf += rec
        self._pending += 1
        self.records += 1
        self.bytes += len(rec)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s or len(self._buf) >= self.max_buffer:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        """Write the buffered records (whole records only, even when the disk fills up)."""
        self._last_flush = time.monotonic() if now is None else now
        if self._fd is None or not self._buf:
            return
        done = 0
        try:
            with memoryview(self._buf) as view:
                while done < len(view):
                    n = os.write(self._fd, view[done:])
                    if n <= 0:  # a regular file never does this, but a loop must not spin
                        raise OSError(errno.EIO, "write returned 0")
                    done += n
        except BaseException as exc:
            # The disk filled up (or Ctrl-C came) inside this batch: keep its whole records that reached
            # the file, cut the torn one. The file's size says what reached it: an interrupt can come
            # between a write and the count.
            try:
                done = os.fstat(self._fd).st_size - self._size
            except OSError:
                pass
            kept, n_kept = self._whole_records(bytes(self._buf[:max(done, 0)]))
            self._size += kept
            self._pending -= n_kept
            del self._buf[:kept]  # the rest starts at a record boundary
            if isinstance(exc, OSError):
                self._fail(exc)
                return
            try:  # an interrupt: the next flush writes the rest
                os.ftruncate(self._fd, self._size)
                os.lseek(self._fd, self._size, os.SEEK_SET)  # (an O_APPEND file writes at its end anyway)
            except OSError:
                pass
            raise
        self._size += done
        self._buf.clear()
        self._pending = 0

    def _whole_records(self, data: bytes) -> tuple[int, int]:
        """Bytes and number of the whole records at the start of ``data`` (after a failed write only)."""
        pos = n = 0
        while pos < len(data):
            end = self.record_end(data, pos)
            if end is None:
                break
            pos, n = end, n + 1
        return pos, n

    def _fail(self, exc: OSError) -> None:
        """Stop after a write error, leaving the file at its last whole record."""
        self.error = exc
        self.lost += self._pending
        self.records -= self._pending
        self.bytes -= len(self._buf)
        self._buf.clear()
        self._pending = 0
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.ftruncate(fd, self._size)  # a short write left part of a record
            except OSError:
                pass
            try:
                os.close(fd)
            except OSError:
                pass

    def sync(self) -> None:
        """Write what is buffered and ``fsync`` it (a journal whose every record must survive a crash).

        Some file systems (NFS) report a full disk only at ``fsync``: a failure
        then cuts what no ``sync`` had confirmed yet and stops the file like a
        write error (:attr:`error`, :attr:`lost`).
        """
        self.flush()
        if self._fd is None:
            return
        try:
            os.fsync(self._fd)
        except OSError as exc:
            size, records = self._synced
            self.lost += self.records - records
            self.bytes -= self._size - size
            self.records, self._size = records, size
            self._fail(exc)
            return
        self._synced = (self._size, self.records)

    def flush_if_due(self) -> None:
        """Write what was buffered more than ``flush_interval_s`` ago (call it from an idle loop)."""
        if self._buf and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def close(self) -> None:
        """Write what is buffered, ``fsync`` and close (idempotent; never raises)."""
        if self._fd is None:
            return
        self.flush()
        if self._fd is None:  # the last write failed
            return
        fd, self._fd = self._fd, None
        try:
            os.fsync(fd)
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> "_RecordFile":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _mavlink_frame_len(data: bytes | memoryview, pos: int) -> int | None:
    """Length of the MAVLink 1 or 2 frame starting at ``data[pos]``, or None when it is cut or not a frame."""
    avail = len(data) - pos
    if avail < 2:
        return None
    marker, plen = data[pos], data[pos + 1]
    if marker == 0xFD:
        if avail < 3:
            return None
        n = 10 + plen + 2 + (13 if data[pos + 2] & 0x01 else 0)
    elif marker == 0xFE:
        n = 6 + plen + 2
    else:
        return None
    return n if n <= avail else None


class TlogWriter(_RecordFile):
    """A MAVProxy-compatible ``.tlog``: per frame, ``>Q`` microseconds since the epoch, then the frame.

    Parameters
    ----------
    path : str or Path
        File to create (truncated, or appended to with ``append``); parent
        directories are created.
    flush_interval_s : float
        The file is written at the first record this long (wall clock) after
        the last write, or by :meth:`flush_if_due` from an idle loop, so a
        killed process leaves at most about this much unwritten, and only
        whole records.
    append : bool
        Add to an existing tlog (a restarted service); a torn last record is
        cut first.

    Notes
    -----
    One record holds exactly one frame (a reader expects a timestamp after
    every frame), so a datagram carrying several frames is written as
    several records. The timestamp is the wall clock, as MAVProxy writes it;
    the simulated time is inside the messages. A write error (disk full) is
    kept in :attr:`error`, the file stays readable to its last whole record.
    """

    @staticmethod
    def record_end(data: bytes | memoryview, pos: int) -> int | None:
        n = _mavlink_frame_len(data, pos + 8) if len(data) - pos > 8 else None
        return None if n is None else pos + 8 + n

    def write(self, frame: bytes | bytearray, t_unix: float | None = None) -> None:
        """Append one frame stamped ``t_unix`` (default now)."""
        if self._fd is None and self.error is None:
            return
        t = time.time() if t_unix is None else float(t_unix)
        self._append(struct.pack(">Q", int(t * 1e6)) + bytes(frame))

    def __enter__(self) -> "TlogWriter":
        return self


class LineWriter(_RecordFile):
    """Text records, one line each (CSV rows, journals), written whole (see :class:`TlogWriter`).

    ``write_line`` takes one line without its newline; :meth:`write_row`
    formats a CSV row. With ``append`` an existing file keeps its lines and a
    torn last line (no newline) is cut; ``header`` is written only when the
    file is empty.
    """

    def __init__(self, path: str | Path, *, header: str | None = None, flush_interval_s: float = 1.0,
                 append: bool = False) -> None:
        super().__init__(path, flush_interval_s=flush_interval_s, append=append)
        if header is not None and self._size == 0:
            self.write_line(header)

    @staticmethod
    def record_end(data: bytes | memoryview, pos: int) -> int | None:
        end = bytes(data[pos:]).find(b"\n")
        return None if end < 0 else pos + end + 1

    def _whole_records(self, data: bytes) -> tuple[int, int]:
        end = data.rfind(b"\n") + 1  # one pass, not a copy per line
        return end, data.count(b"\n", 0, end)

    @classmethod
    def repair(cls, path: str | Path) -> int:
        """Cut a torn last line (no newline) off ``path``; returns the bytes cut."""
        p = Path(path)
        data = p.read_bytes()
        keep = data.rfind(b"\n") + 1
        if keep < len(data):
            os.truncate(p, keep)
        return len(data) - keep

    def write_line(self, line: str) -> None:
        self._append(line.encode("utf-8") + b"\n")

    def write_row(self, row: Sequence[Any]) -> None:
        """One CSV row (values with ``str``; no quoting needed for numbers and plain names)."""
        self.write_line(",".join(str(v) for v in row))

    def __enter__(self) -> "LineWriter":
        return self


# --------------------------------------------------------------------------
# Encoding identities and links
# --------------------------------------------------------------------------


class EndpointPool:
    """One :class:`MavEndpoint` per ``(system, component)`` this process speaks for.

    Parameters
    ----------
    signing_key : bytes, optional
        32-byte key: every endpoint signs its frames.
    dialect : module, optional

    Attributes
    ----------
    errors : collections.Counter
        Messages refused: ``unstamped`` (header system id 0: a core forgot
        :func:`cotrack.nodes.stamp`), ``encode`` (pymavlink could not pack a
        field value).
    """

    def __init__(self, signing_key: bytes | None = None, *, dialect: ModuleType | None = None) -> None:
        self.dialect = load_dialect() if dialect is None else dialect
        self.signing_key = signing_key
        self.endpoints: dict[tuple[int, int], MavEndpoint] = {}
        self.errors: collections.Counter[str] = collections.Counter()

    def endpoint(self, system_id: int, component_id: int) -> MavEndpoint:
        key = (int(system_id), int(component_id))
        ep = self.endpoints.get(key)
        if ep is None:
            ep = MavEndpoint(key[0], key[1], self.signing_key, dialect=self.dialect)
            self.endpoints[key] = ep
        return ep

    def frame(self, msg: Any) -> bytes | None:
        """The wire frame of ``msg``: its received frame if it was decoded, else a fresh encoding.

        Returns None (and counts the reason) for a message that cannot be sent.
        """
        if getattr(msg, RX_TAG, False):
            return bytes(msg.get_msgbuf())
        src, comp = int(msg.get_srcSystem()), int(msg.get_srcComponent())
        if src == 0:
            self.errors["unstamped"] += 1
            return None
        try:
            return self.endpoint(src, comp).encode(msg)
        except Exception:  # noqa: BLE001 - struct.error, ValueError, TypeError from pack
            self.errors["encode"] += 1
            return None


class ReplayWindowDecoder(Decoder):
    """A :class:`~cotrack.mavlink.codec.Decoder` whose replay check tolerates reordering.

    MAVLink signing (and pymavlink) refuses a signed frame whose timestamp
    is not newer than its stream's last one. A relay with jitter (the
    SITL's radio) reorders frames, which that rule drops as replays. Here a
    correctly signed frame of a known stream ``(link id, system,
    component)`` is accepted once if its timestamp is newer than the
    stream's newest, or within ``window_s`` below it and not seen before;
    a timestamp seen before (a duplicate: replayed or received twice) or
    older than the window is a ``replay``. A new stream more than 60 s
    behind the decoder's timestamp is a ``replay`` too (pymavlink's rule).
    The signature is checked first, so a forged frame never touches the
    bookkeeping.

    Parameters
    ----------
    signing_key : bytes, optional
        As :class:`~cotrack.mavlink.codec.Decoder`.
    window_s : float
        Reordering accepted, seconds of signing time.
    **kwargs
        Passed to :class:`~cotrack.mavlink.codec.Decoder`.

    Attributes
    ----------
    reordered : int
        Frames accepted below their stream's newest timestamp.
    """

    _NEW_STREAM_SLACK = 6_000_000  # 60 s in 10 us units (pymavlink's)

    def __init__(self, signing_key: bytes | None = None, *, window_s: float = REPLAY_WINDOW_S, **kwargs: Any) -> None:
        super().__init__(signing_key, **kwargs)
        self.window = int(round(float(window_s) * 100_000))
        self.reordered = 0
        # stream -> [newest timestamp, timestamps seen (set), the same in arrival order (deque)]
        self._streams: dict[tuple[int, int, int], list[Any]] = {}

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        key = self._key
        assert key is not None
        if hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            self._sig_reason = "bad_signature"
            return False
        ts = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (int(msgbuf[-13]), int(src_system), int(src_component))
        signing = self.mav.signing
        st = self._streams.get(stream)
        if st is None:
            if ts + self._NEW_STREAM_SLACK < signing.timestamp:
                self._sig_reason = "replay"
                return False
            st = self._streams[stream] = [ts, {ts}, collections.deque([ts])]
        else:
            newest, seen, order = st
            if ts > newest:
                st[0] = newest = ts
            elif ts in seen or ts <= newest - self.window:
                self._sig_reason = "replay"
                return False
            else:
                self.reordered += 1
            seen.add(ts)
            order.append(ts)
            floor = newest - self.window
            while order and order[0] <= floor:  # forget what the window no longer needs
                seen.discard(order.popleft())
        if ts > signing.timestamp:
            signing.timestamp = ts
        return True


class FrameRecorder:
    """Writes each frame of one send to several destinations once to a tlog.

    MAVProxy's tlogs hold each message once. A service that sends one frame
    on several links (the simulator's telemetry to the vehicle port and to
    the gcs, the gcs's reports to the forward and to every monitor peer, an
    agent's HEARTBEAT to its vehicle and to the radio) or sends on a frame
    it received (relays, the telemetry forward: recorded when it came in)
    passes one recorder to every :meth:`MavLink.send_frames` of that send.

    Parameters
    ----------
    tlog : TlogWriter, optional
        None: record nothing.
    recorded : iterable of bytes
        Frames already in the tlog (received ones): never written again.

    Notes
    -----
    Frames are told apart by content, so keep a recorder to one send (one
    :meth:`~cotrack.service.Service.route` call, one keep-alive round): an
    identical frame later (a constant HEARTBEAT after its sender's 8-bit
    sequence wrapped) is a new message and needs its own record.
    """

    __slots__ = ("tlog", "_done")

    def __init__(self, tlog: "TlogWriter | None", recorded: Iterable[bytes] = ()) -> None:
        self.tlog = tlog
        self._done: set[bytes] = set(recorded)

    def mark(self, frame: bytes) -> None:
        """``frame`` is in the tlog already (it was received): never write it."""
        self._done.add(frame)

    def __call__(self, frame: bytes, t_unix: float) -> None:
        """Record ``frame`` (sent at ``t_unix``) unless this recorder recorded or was told of it."""
        if self.tlog is None or frame in self._done:
            return
        self._done.add(frame)
        self.tlog.write(frame, t_unix)


def send_to_all(targets: Iterable[tuple["MavLink", Address | None]], frames: Sequence[bytes],
                recorder: FrameRecorder | None = None) -> int:
    """Send ``frames`` to every ``(link, address)`` of ``targets``, each frame recorded once.

    ``recorder``: the send's :class:`FrameRecorder` (default: one on the
    first link's tlog, which a service's links share). Returns the
    datagrams sent.
    """
    sent = 0
    for link, addr in targets:
        if recorder is None:
            recorder = FrameRecorder(link.tlog)
        sent += link.send_frames(frames, addr, recorder=recorder)
    return sent


class MavLink:
    """A UDP socket carrying MAVLink 2: decode what arrives, encode what leaves, log both.

    Parameters
    ----------
    sock : UdpListener or UdpSender
    pool : EndpointPool
        Shared by every link of the process (one sequence per identity).
    name : str
        For logs and statistics.
    tlog : TlogWriter, optional
        Every frame received is written to it, and every frame sent (through
        the send's :class:`FrameRecorder`: once per send, however many links
        and peers it went to).
    signing_key : bytes, optional
        When given, incoming frames must be signed with it (see
        :class:`~cotrack.mavlink.codec.Decoder`).
    allow_unsigned_ids : iterable of int
        Message ids accepted unsigned on this link when signing.
    replay_window_s : float
        Reordering of signed frames accepted (see :class:`ReplayWindowDecoder`).

    Attributes
    ----------
    messages_in, messages_out : int
    errors : collections.Counter
        Dropped input by reason (the decoder's), see
        :class:`~cotrack.mavlink.codec.Decoder`.
    """

    def __init__(self, sock: UdpListener | UdpSender, pool: EndpointPool, name: str, *,
                 tlog: TlogWriter | None = None, signing_key: bytes | None = None,
                 allow_unsigned_ids: Iterable[int] = (), logger: logging.Logger | None = None,
                 max_datagram: int | None = None, replay_window_s: float = REPLAY_WINDOW_S) -> None:
        self.sock = sock
        #: Largest datagram :meth:`send_frames` builds: a loopback link takes
        #: ~64 KB, anything else one Ethernet MTU of UDP payload.
        self.max_datagram = int(max_datagram) if max_datagram is not None else (
            LOOPBACK_DATAGRAM if _is_loopback(sock) else MTU_DATAGRAM)
        self.pool = pool
        self.name = name
        self.tlog = tlog
        self.decoder = ReplayWindowDecoder(signing_key, window_s=replay_window_s, dialect=pool.dialect,
                                           stream=False, allow_unsigned_ids=allow_unsigned_ids)
        self.messages_in = 0
        self.messages_out = 0
        self.by_type_in: collections.Counter[str] = collections.Counter()
        self._ids_out: collections.Counter[int] = collections.Counter()
        self._log = logger or _log
        self._rate = RateLimitedLog(self._log)

    @property
    def errors(self) -> collections.Counter[str]:
        return self.decoder.errors

    def fileno(self) -> int:
        return self.sock.fileno()

    def poll(self, max_datagrams: int = 4096) -> list[tuple[Any, Address]]:
        """Decode every waiting datagram; returns ``(msg, from_address)`` in arrival order. Never raises."""
        out: list[tuple[Any, Address]] = []
        for data, addr in self.sock.recv(max_datagrams):
            before = sum(self.decoder.errors.values())
            msgs = self.decoder.feed(data)
            if sum(self.decoder.errors.values()) != before:
                self._rate.log(logging.DEBUG, "malformed", "%s: malformed datagram of %d bytes from %s:%d "
                               "(drops so far: %s)", self.name, len(data), addr[0], addr[1],
                               dict(self.decoder.errors))
            if msgs and isinstance(self.sock, UdpListener) and self.sock.peers_on_valid:
                self.sock.note_peer(addr)  # valid input: the sender may get this socket's traffic
            t = time.time()
            for m in msgs:
                setattr(m, RX_TAG, True)
                self.by_type_in[m.get_type()] += 1
                if self.tlog is not None:
                    self.tlog.write(m.get_msgbuf(), t)
                out.append((m, addr))
            self.messages_in += len(msgs)
        return out

    def send_frame(self, frame: bytes, addr: Address | None = None, *,
                   recorder: FrameRecorder | None = None) -> int:
        """Send one encoded frame as one datagram (to ``addr``, or the socket's default); returns datagrams sent.

        ``recorder``: see :meth:`send_frames`.
        """
        return self.send_frames([frame], addr, recorder=recorder)

    def send_frames(self, frames: Sequence[bytes], addr: Address | None = None, *,
                    recorder: FrameRecorder | None = None) -> int:
        """Send encoded frames in order, packed into as few datagrams of at most :attr:`max_datagram` bytes.

        MAVLink over UDP may carry several frames per datagram (pymavlink and
        MAVProxy parse them in order). The SITL sends each simulator frame's
        traffic for one peer as one datagram, so a receiver never sees half
        of a frame when it drains its socket. Returns the datagrams sent (a
        listener sends each to every peer); a datagram the socket refuses
        loses all its frames (counted by the socket as one send error).

        Each frame sent is written to the tlog through ``recorder`` (one
        :class:`FrameRecorder` shared by the sends of one frame to several
        destinations records it once); by default every frame sent is
        recorded, once however many peers of a listener it went to.
        """
        rec = recorder if recorder is not None else FrameRecorder(self.tlog)
        sent = 0
        batch: list[bytes] = []
        size = 0
        for f in frames:
            if batch and size + len(f) > self.max_datagram:
                sent += self._send_batch(batch, size, addr, rec)
                batch, size = [], 0
            batch.append(f)
            size += len(f)
        if batch:
            sent += self._send_batch(batch, size, addr, rec)
        return sent

    def _send_batch(self, batch: list[bytes], size: int, addr: Address | None, rec: FrameRecorder) -> int:
        data = batch[0] if len(batch) == 1 else b"".join(batch)
        n = self.sock.send(data, addr)
        if not n:
            return 0
        t = time.time()
        for frame in batch:  # recorded once, however many peers it went to
            self.messages_out += 1
            if len(frame) > 9 and frame[0] == 0xFD:  # MAVLink 2: 24-bit message id at bytes 7..9
                self._ids_out[frame[7] | frame[8] << 8 | frame[9] << 16] += 1
            rec(frame, t)
        return n

    def send(self, msg: Any, addr: Address | None = None) -> int:
        """Encode ``msg`` with its own header ids (see :class:`EndpointPool`) and send it."""
        frame = self.pool.frame(msg)
        if frame is None:
            self._rate.log(logging.WARNING, "unsendable", "%s: %s not sent (%s)", self.name, msg.get_type(),
                           dict(self.pool.errors))
            return 0
        return self.send_frame(frame, addr)

    @property
    def by_type_out(self) -> dict[str, int]:
        """Frames sent, by message name (``UNKNOWN_<id>`` outside the dialect)."""
        names = self.pool.dialect.mavlink_map
        out: collections.Counter[str] = collections.Counter()
        for mid, k in self._ids_out.items():
            cls = names.get(mid)
            out[cls.msgname if cls is not None else f"UNKNOWN_{mid}"] += k
        return dict(sorted(out.items()))

    def counters(self) -> dict[str, Any]:
        return {"messages_in": self.messages_in, "messages_out": self.messages_out,
                "dropped_in": dict(self.decoder.errors), "by_type_in": dict(sorted(self.by_type_in.items())),
                "by_type_out": self.by_type_out, **self.sock.counters()}

    def close(self) -> None:
        self.sock.close()


def _is_loopback(sock: "UdpListener | UdpSender") -> bool:
    host = sock.remote[0] if isinstance(sock, UdpSender) else sock.host
    return host.startswith("127.") or host == "localhost"


class Poller:
    """Wait on several links (and a wake-up socket for signals) with one ``select``."""

    def __init__(self) -> None:
        self.sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.sel.register(self._wake_r, selectors.EVENT_READ, None)

    def register(self, link: MavLink) -> None:
        self.sel.register(link.sock.sock, selectors.EVENT_READ, link)

    @property
    def wakeup_fd(self) -> int:
        """Write end for :func:`signal.set_wakeup_fd`: a signal ends the current :meth:`wait`."""
        return self._wake_w.fileno()

    def wait(self, timeout: float | None) -> list[MavLink]:
        """Links with data waiting, after at most ``timeout`` seconds (None: forever)."""
        if timeout is not None and timeout < 0:
            timeout = 0.0
        ready = []
        for key, _ in self.sel.select(timeout):
            if key.data is None:
                try:
                    while self._wake_r.recv(4096):
                        pass
                except (BlockingIOError, InterruptedError):
                    pass
            else:
                ready.append(key.data)
        return ready

    def close(self) -> None:
        self.sel.close()
        self._wake_r.close()
        self._wake_w.close()
