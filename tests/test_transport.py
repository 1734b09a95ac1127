"""UDP transport and tlog writer (cotrack/mavlink/transport.py), over real loopback sockets."""

from __future__ import annotations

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

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack import nodes
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from cotrack.mavlink.transport import (EndpointPool, MavLink, PortInUseError, TlogWriter, UdpListener, UdpSender,
                                       port_is_free)

D = load_dialect()
KEY = bytes(range(32))


def _hb(sysid: int, compid: int, status: int = 3):
    return nodes.stamp(D.MAVLink_heartbeat_message(18, 8, 0, 0, status, 3), sysid, compid)


def _att(sysid: int, t_ms: int, roll: float):
    return nodes.stamp(D.MAVLink_attitude_message(t_ms, roll, 0.0, 0.5, 0.0, 0.0, 0.0), sysid, 1)


def _poll_until(link: MavLink, n: int, timeout: float = 2.0) -> list:
    out: list = []
    t_end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < t_end:
        out += link.poll()
        time.sleep(0.002)
    return out


@pytest.fixture
def pair():
    pool = EndpointPool()
    lis = MavLink(UdpListener(0), pool, "listener")
    snd = MavLink(UdpSender("127.0.0.1", lis.sock.port), EndpointPool(), "sender")
    yield lis, snd
    lis.close()
    snd.close()


def test_port_in_use_is_one_clear_error():
    a = UdpListener(0)
    try:
        with pytest.raises(PortInUseError) as err:
            UdpListener(a.port)
        text = str(err.value)
        assert str(a.port) in text and "already in use" in text and "\n" not in text
        assert err.value.port == a.port
        assert not port_is_free(a.port)
    finally:
        a.close()
    assert port_is_free(a.port)  # closing frees it at once (no TIME_WAIT for UDP)
    UdpListener(a.port).close()


def test_service_exits_2_naming_the_port_in_use(capsys):
    from gcs.__main__ import main

    blocker = UdpListener(0)
    try:
        code = main(["urban-2x3", "--base-port", str(blocker.port), "--no-forward"])
    finally:
        blocker.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and str(blocker.port) in err[0] and "in use" in err[0]


def test_messages_round_trip_with_the_senders_identity(pair):
    lis, snd = pair
    msgs = [_hb(101, 191), _att(1, 100, 0.25), _att(2, 100, -0.5), _att(1, 200, 0.3)]
    for m in msgs:
        assert snd.send(m) == 1
    got = _poll_until(lis, 4)
    assert [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m, _ in got] == \
        [("HEARTBEAT", 101, 191), ("ATTITUDE", 1, 1), ("ATTITUDE", 2, 1), ("ATTITUDE", 1, 1)]
    # One endpoint (and sequence) per identity: vehicle 1's two frames are 0 and 1.
    seqs = [(m.get_srcSystem(), m.get_seq()) for m, _ in got]
    assert seqs == [(101, 0), (1, 0), (2, 0), (1, 1)]
    assert got[1][0].roll == pytest.approx(0.25)
    assert set(snd.pool.endpoints) == {(101, 191), (1, 1), (2, 1)}
    # The listener learnt the sender's address and answers it.
    assert list(lis.sock.peers) == [snd.sock.local_address]
    assert lis.send(_hb(200, 190)) == 1
    back = _poll_until(snd, 1)
    assert back[0][0].get_srcSystem() == 200


def test_listener_sends_to_every_peer_or_one():
    lis = MavLink(UdpListener(0), EndpointPool(), "lis")
    senders = [MavLink(UdpSender("127.0.0.1", lis.sock.port), EndpointPool(), f"s{i}") for i in range(3)]
    try:
        assert lis.send(_hb(200, 190)) == 0  # nobody heard yet
        assert lis.sock.send_errors["no_peer"] == 1
        for i, s in enumerate(senders):
            s.send(_hb(101 + i, 191))
        _poll_until(lis, 3)
        assert len(lis.sock.peers) == 3
        assert lis.send(_hb(200, 190)) == 3
        assert all(len(_poll_until(s, 1)) == 1 for s in senders)
        assert lis.send(_hb(200, 190), senders[1].sock.local_address) == 1
        assert len(_poll_until(senders[1], 1)) == 1
        assert [len(s.poll()) for s in (senders[0], senders[2])] == [0, 0]
    finally:
        lis.close()
        for s in senders:
            s.close()


def test_a_listener_never_subscribes_its_never_peers():
    """The simulator's vehicle port hears the gcs's relayed commands from the gcs's radio port but never
    streams to it (the gcs gets the vehicle's traffic on another socket): valid input, no peer."""
    relay = MavLink(UdpSender("127.0.0.1", 9), EndpointPool(), "relay")  # bound first: its address is excluded
    lis = MavLink(UdpListener(0, peers_on_valid=True, never_peers=[relay.sock.local_address]), EndpointPool(), "lis")
    other = MavLink(UdpSender("127.0.0.1", lis.sock.port), EndpointPool(), "other")
    try:
        relay.send(_hb(255, 190), ("127.0.0.1", lis.sock.port))
        other.send(_hb(250, 190))
        got = _poll_until(lis, 2)
        assert sorted(m.get_srcSystem() for m, _a in got) == [250, 255]  # both heard
        assert list(lis.sock.peers) == [other.sock.local_address]  # one subscribed
        assert lis.counters()["peers"] == 1
        assert lis.send(_hb(1, 1)) == 1 and _poll_until(relay, 1, timeout=0.3) == []
    finally:
        for link in (relay, lis, other):
            link.close()


def test_a_frame_sent_to_several_places_is_recorded_once(tmp_path):
    """One frame on two links sharing a tlog: one record (MAVProxy's tlogs hold each message once); a
    received frame sent on: none (it was recorded when it came in)."""
    from cotrack.mavlink.transport import FrameRecorder, send_to_all

    path = tmp_path / "x.tlog"
    tlog = TlogWriter(path)
    rx = [MavLink(UdpListener(0), EndpointPool(), f"rx{i}") for i in range(2)]
    pool = EndpointPool()
    tx = [MavLink(UdpSender("127.0.0.1", r.sock.port), pool, f"tx{i}", tlog=tlog) for i, r in enumerate(rx)]
    try:
        frames = [pool.frame(_att(1, 100 * k, 0.1)) for k in range(3)]
        assert send_to_all([(link, None) for link in tx], frames) == 2
        assert tlog.records == 3  # sent twice each, recorded once
        assert [len(_poll_until(r, 3)) for r in rx] == [3, 3]
        relayed = pool.frame(_att(2, 700, 0.2))
        send_to_all([(link, None) for link in tx], [relayed], FrameRecorder(tlog, [relayed]))
        assert tlog.records == 3 and [len(_poll_until(r, 1)) for r in rx] == [1, 1]
        tx[0].send_frame(frames[0])  # a send of its own, later: recorded again
        assert tlog.records == 4
    finally:
        tlog.close()
        for link in (*rx, *tx):
            link.close()
    msgs = _tlog_messages(path)
    assert [m.time_boot_ms for m in msgs] == [0, 100, 200, 0]


def test_relayed_message_keeps_its_original_frame(pair):
    """A decoded message sent on goes out as received: header, sequence and signature unchanged."""
    lis, snd = pair
    snd.send(_att(3, 500, 0.1))
    snd.send(_att(3, 600, 0.2))
    (m0, _), (m1, _) = _poll_until(lis, 2)
    relay_pool = lis.pool
    assert relay_pool.frame(m1) == bytes(m1.get_msgbuf())
    out = MavLink(UdpSender("127.0.0.1", snd.sock.local_address[1]), relay_pool, "relay")
    try:
        out.send(m1)
        (r, _), = _poll_until(snd, 1)
        assert (r.get_srcSystem(), r.get_seq(), r.time_boot_ms) == (3, 1, 600)
        assert relay_pool.endpoints == {}  # nothing was re-encoded
    finally:
        out.close()


def test_unstamped_message_is_refused_not_sent(pair):
    lis, snd = pair
    msg = D.MAVLink_heartbeat_message(18, 8, 0, 0, 3, 3)  # no stamp: system 0
    assert snd.send(msg) == 0
    assert snd.pool.errors["unstamped"] == 1
    assert lis.poll() == []


def test_malformed_datagrams_are_counted_never_raised(pair):
    lis, snd = pair
    good = snd.pool.frame(_att(1, 100, 0.5))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        dest = ("127.0.0.1", lis.sock.port)
        for junk in (b"\x00\x01garbage", bytes(bad_crc), good[:-5], b"", os.urandom(300), bytes(good)):
            raw.sendto(junk, dest)
        got = []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and not got:
            got = [m for m, _ in lis.poll()]
            time.sleep(0.005)
        got += [m for m, _ in lis.poll()]
    finally:
        raw.close()
    assert [m.get_type() for m in got] == ["ATTITUDE"]
    errs = lis.errors
    assert errs["bad_crc"] >= 1 and errs["truncated"] >= 1 and errs["bad_prefix"] >= 1
    assert lis.sock.datagrams_in == 6


def test_signed_link_drops_unsigned_frames():
    lis = MavLink(UdpListener(0), EndpointPool(KEY), "lis", signing_key=KEY)
    signed = MavLink(UdpSender("127.0.0.1", lis.sock.port), EndpointPool(KEY), "signed", signing_key=KEY)
    plain = MavLink(UdpSender("127.0.0.1", lis.sock.port), EndpointPool(), "plain")
    try:
        plain.send(_hb(102, 191))
        signed.send(_hb(101, 191))
        got = []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end and (len(got) < 1 or sum(lis.errors.values()) < 1):
            got += [m for m, _ in lis.poll()]
            time.sleep(0.005)
        assert [m.get_srcSystem() for m in got] == [101]
        assert lis.errors["unsigned"] == 1
    finally:
        for link in (lis, signed, plain):
            link.close()


def _tlog_messages(path: Path):
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = conn.recv_match()
        if m is None:
            break
        out.append(m)
    conn.close()
    return out


def test_tlog_is_readable_by_pymavlink_and_mavlogdump(tmp_path, pair):
    lis, snd = pair
    path = tmp_path / "x.tlog"
    tlog = TlogWriter(path)
    snd.tlog = tlog
    lis.tlog = tlog
    t0 = time.time()
    for k in range(5):
        snd.send(_att(1, 100 * k, 0.1 * k))
    plan = codec.plan_message(D, 123, 1, 2.0, [1, 2, 0.3, 0.1, 100], [0.1, 0.2])
    snd.send(nodes.stamp(plan, 101, 191))
    _poll_until(lis, 6)
    tlog.close()
    raw = path.read_bytes()
    # Record layout: >Q microseconds since the epoch, then the frame.
    (usec,) = struct.unpack(">Q", raw[:8])
    assert abs(usec / 1e6 - t0) < 5.0 and raw[8] == 0xFD
    assert tlog.records == 12  # six sent, six received
    msgs = _tlog_messages(path)
    atts = [m for m in msgs if m.get_type() == "ATTITUDE"]
    # Written as they happened: the six frames sent, then the six received.
    assert [m.time_boot_ms for m in atts] == [0, 100, 200, 300, 400] * 2
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps) and abs(stamps[0] - t0) < 5.0
    assert sum(m.get_type().startswith("UNKNOWN") for m in msgs) == 2  # COTRACK_PLAN is not in common.xml
    dump = subprocess.run([sys.executable, str(Path(sys.executable).with_name("mavlogdump.py")), "--types",
                           "ATTITUDE", str(path)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "MAVLINK20": "1"})
    assert dump.returncode == 0, dump.stderr
    assert dump.stdout.count("ATTITUDE") == 10


def test_tlog_of_a_killed_process_is_readable(tmp_path):
    """Flushed every 0.1 s: SIGKILL leaves whole records up to the last flush."""
    path = tmp_path / "killed.tlog"
    code = textwrap.dedent(f"""
        import time, sys
        import cotrack.mavlink
        from cotrack import nodes
        from cotrack.mavlink.dialect import load_dialect
        from cotrack.mavlink.transport import EndpointPool, TlogWriter
        d = load_dialect(); pool = EndpointPool()
        tlog = TlogWriter({str(path)!r}, flush_interval_s=0.1)
        k = 0
        while True:
            m = nodes.stamp(d.MAVLink_attitude_message(k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 1, 1)
            tlog.write(pool.frame(m)); k += 1
            if k == 50: print("ready", flush=True)
            time.sleep(0.002)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    msgs = _tlog_messages(path)
    t = [m.time_boot_ms for m in msgs]
    assert len(t) >= 50 and t == list(range(len(t)))  # contiguous, nothing garbled


def test_datagrams_the_kernel_drops_are_counted():
    """A flood beyond the receive buffer loses whole datagrams before any decoder sees them: the socket
    reports them (Linux, /proc/net/udp), so received + dropped = sent (a service lists them: below)."""
    from cotrack.mavlink.transport import UdpListener

    listener = UdpListener(0, "127.0.0.1")
    if listener.kernel_drops() is None:
        pytest.skip("the kernel does not report per-socket drops here")
    sent = _flood(listener.local_address[1], 20000)
    time.sleep(0.2)
    received = len(listener.recv(100000))
    dropped = listener.kernel_drops()
    assert dropped > 0 and received + dropped == sent
    listener.close()
    assert listener.kernel_drops() is None


def _flood(port: int, count: int) -> int:
    """Send ``count`` 1 kB datagrams to ``port`` as fast as possible; how many left this socket."""
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    for _ in range(count):
        try:
            tx.sendto(b"x" * 1000, ("127.0.0.1", port))
            sent += 1
        except BlockingIOError:
            pass
    tx.close()
    return sent


def test_a_service_lists_kernel_drops_per_link_reading_the_table_at_most_as_often_as_asked():
    """Service.link_drops puts the kernel's count under ``receive_buffer_full``; the status file's call
    (max_age_s=1) reuses a table read less than a second ago, the final statistics' (0) read it anew."""
    from types import SimpleNamespace

    from cotrack.service import Service

    listener = UdpListener(0, "127.0.0.1")
    if listener.kernel_drops() is None:
        pytest.skip("the kernel does not report per-socket drops here")
    fake = SimpleNamespace(links={"radio": SimpleNamespace(errors={}, sock=listener)}, _kernel_drops=None)
    try:
        assert Service.link_drops(fake) == {}
        _flood(listener.local_address[1], 20000)
        time.sleep(0.2)
        first = Service.link_drops(fake)["radio"]["receive_buffer_full"]
        assert first == listener.kernel_drops() > 0
        listener.recv(100000)  # room again, then more drops
        _flood(listener.local_address[1], 20000)
        time.sleep(0.2)
        assert Service.link_drops(fake, max_age_s=60.0)["radio"]["receive_buffer_full"] == first  # cached
        assert Service.link_drops(fake)["radio"]["receive_buffer_full"] == listener.kernel_drops() > first
    finally:
        listener.close()


def test_peer_silence_waits_one_round_for_a_backlog_once_per_silence():
    """peer_silent: a silence past the time-out with input waiting (a process resumed after a SIGSTOP has its
    peers' messages queued) is deferred one round; the next round says silent, whatever waits; a peer heard
    again starts afresh."""
    from types import SimpleNamespace

    from cotrack.service import Service

    waiting = [True]
    fake = SimpleNamespace(_silence_deferred=set(), poller=SimpleNamespace(wait=lambda timeout: waiting[0]))

    def silent(heard: float, now: float) -> bool:
        return Service.peer_silent(fake, "vehicle", heard, 5.0, now)

    assert not silent(0.0, 4.0)                     # inside the time-out
    assert not silent(0.0, 6.0)                     # past it, input waiting: deferred
    assert silent(0.0, 6.1)                         # the next round: silent, though input still waits
    assert not silent(6.05, 6.2)                    # heard again
    assert not silent(6.05, 12.0) and silent(6.05, 12.1)  # a new silence is deferred once more
    waiting[0] = False
    assert not silent(13.0, 13.5) and silent(13.0, 20.0)  # nothing waiting: silent at once
    assert Service.peer_silent(fake, "vehicle", None, 5.0, 100.0) is False  # never heard: not silent
