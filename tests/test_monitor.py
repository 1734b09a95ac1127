"""The live mission monitor (gcs/monitor.py): snapshot, UDP server, client and terminal view.

The snapshot is taken from the gcs core of a short in-process mission
(``missions.runner.Mission``, 4 simulated seconds of the ``demo`` scenario)
and checked against the sources it summarises: the station's fused
estimate and uncertainty, the simulator's truth, the radio's positions,
routes and counters, the agents' own plans and the vehicles' roll. The
server and client run over real loopback UDP on free ports.
"""

from __future__ import annotations

import io
import json
import math
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import load_scenario
from cotrack.mavlink import codec
from gcs import monitor as mon
from gcs.core import GcsCore
from gcs.station import uncertainty_m
from cotrack import service as svc
from missions.runner import Mission

ROOT = Path(__file__).resolve().parent.parent
STEPS = 41  # 0 .. 4 s at the 10 Hz camera rate

TOP_KEYS = {"kind", "version", "scenario", "seed", "t", "duration_s", "speedup", "truth_feed", "truth_t",
            "failure_uncertainty_m", "uncertainty_definition", "fim_trace_cumulative", "positions_t", "targets",
            "uavs", "packets"}
TARGET_KEYS = {"id", "n", "e", "vn", "ve", "uncertainty_m", "over_threshold", "error_m"}
UAV_KEYS = {"id", "n", "e", "alt", "roll_rad", "roll_t", "mode", "custom_mode", "status", "cluster", "w2", "plan_t",
            "link_p", "path", "hops", "delivery_ratio", "sent", "delivered", "dropped", "in_flight"}
PACKET_KEYS = {"radio", "station_received", "bearings_received", "bearings_fused", "bearings_rejected", "forwarded",
               "rejected"}


def _numbers(obj):
    """Every number in a JSON tree."""
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _numbers(v)


@pytest.fixture(scope="module")
def flown():
    """A 4 s demo mission with a telemetry tap on ``ground`` and the simulator's roll per frame."""
    s = load_scenario("demo")
    m = Mission(s, record=False)
    tap = mon.VehicleTap()
    m.bus.sink = lambda out: tap.observe(out.msg)
    rolls: dict[float, np.ndarray] = {}
    for k in range(STEPS):
        now = round(k * m.dt, 6)
        m.step(now)
        rolls[now] = np.array(m.sim.truth_snapshot()["uav_roll"], dtype=float)
    now = round((STEPS - 1) * m.dt, 6)
    snap = mon.monitor_snapshot(m.gcs, now, speedup=5.0, vehicles=tap)
    return m, tap, rolls, now, snap


# ------------------------------------------------------------------ snapshot


def test_snapshot_has_the_documented_keys_and_finite_numbers(flown):
    m, _tap, _rolls, now, snap = flown
    assert set(snap) == TOP_KEYS
    assert snap["kind"] == mon.SNAPSHOT_KIND and snap["scenario"] == "demo" and snap["seed"] == m.s.mission.seed
    assert snap["t"] == pytest.approx(now) and snap["speedup"] == 5.0 and snap["duration_s"] == 60.0
    assert [r["id"] for r in snap["targets"]] == [int(t) for t in m.initial.target_ids]
    assert [r["id"] for r in snap["uavs"]] == [int(u) for u in m.initial.uav_ids]
    assert all(set(r) == TARGET_KEYS for r in snap["targets"])
    assert all(set(r) == UAV_KEYS for r in snap["uavs"])
    assert set(snap["packets"]) == PACKET_KEYS
    # After 4 s every field of this mission is known: no None anywhere in the rows.
    for r in [*snap["targets"], *snap["uavs"]]:
        assert all(v is not None for v in r.values()), r
    assert all(math.isfinite(x) for x in _numbers(snap))
    data = mon.encode_snapshot(snap)
    assert len(data) < mon.MAX_REPLY_BYTES
    assert json.loads(data) == snap  # strict JSON (allow_nan=False), lossless


def test_snapshot_targets_match_the_station_and_the_truth(flown):
    m, _tap, _rolls, now, snap = flown
    est = m.gcs.station.estimate(now)
    truth = m.sim.truth_snapshot()["target_truth"]  # (T, 4) [n, vn, e, ve] at `now`
    assert snap["truth_feed"] and snap["truth_t"] == pytest.approx(now)
    for j, r in enumerate(snap["targets"]):
        x, P = est[r["id"]]
        assert [r["n"], r["vn"], r["e"], r["ve"]] == pytest.approx(list(x), abs=5e-4)
        assert r["uncertainty_m"] == pytest.approx(float(uncertainty_m(P)), abs=5e-4)
        assert r["over_threshold"] == (float(uncertainty_m(P)) > m.s.mission.failure_uncertainty_m)
        err = math.hypot(x[0] - truth[j, 0], x[2] - truth[j, 2])
        assert r["error_m"] == pytest.approx(err, abs=1e-3)
    assert snap["fim_trace_cumulative"] == pytest.approx(m.gcs.station.fim_trace_cumulative, rel=1e-6)


def test_snapshot_uavs_match_radio_plans_and_vehicles(flown):
    m, _tap, rolls, now, snap = flown
    truth = m.sim.truth_snapshot()
    radio = m.gcs.radio
    for i, r in enumerate(snap["uavs"]):
        u = r["id"]
        # Position: the radio's truth feed, the simulator's state of this frame.
        assert [r["n"], r["e"], r["alt"]] == pytest.approx(
            [truth["uav_n"][i], truth["uav_e"][i], truth["uav_alt"][i]], abs=1e-3)
        # Roll and mode: the vehicle's ATTITUDE / HEARTBEAT as forwarded to `ground`.
        assert r["roll_t"] in rolls
        assert r["roll_rad"] == pytest.approx(rolls[r["roll_t"]][i], abs=1e-6)
        assert (r["mode"], r["custom_mode"], r["status"]) == ("GUIDED", 15, "ACTIVE")
        # Cluster and w2: the last plan the station tapped is the agent's own last plan.
        t_plan, _roll, w2, cluster = m.agents[u].plan_log[-1][:4]
        assert (r["plan_t"], r["cluster"]) == (pytest.approx(t_plan), cluster)
        assert r["w2"] == pytest.approx(w2, abs=1e-6)
        # Link: the radio's best path (eq 33) and its probability (eq 31).
        assert r["link_p"] == pytest.approx(radio.link_probability(u), abs=1e-6)
        assert 0.0 < r["link_p"] <= 1.0
        assert r["path"] == [p if isinstance(p, str) else int(p) for p in radio.path_to_station(u)]
        assert r["path"][0] == u and r["path"][-1] == "station" and r["hops"] == len(r["path"]) - 1
        assert r["sent"] == r["delivered"] + r["dropped"] + r["in_flight"] > 0
        assert r["delivery_ratio"] == pytest.approx(r["delivered"] / r["sent"], abs=1e-6)
    tot = snap["packets"]["radio"]
    assert tot["sent"] == tot["delivered"] + tot["dropped"] + tot["in_flight"]
    assert tot["sent"] >= sum(r["sent"] for r in snap["uavs"])  # plus the agent-to-agent flows
    assert snap["packets"]["bearings_fused"] == m.gcs.station.estimator.accepted > 0


def test_polling_the_snapshot_does_not_change_the_mission():
    """Two identical missions, one snapshotted after every frame: the same station estimate, bit for bit."""
    s = load_scenario("demo", {"mission.duration_s": 3.0})
    a, b = Mission(s, record=False), Mission(s, record=False)
    for k in range(31):
        now = round(k * a.dt, 6)
        a.step(now)
        b.step(now)
        mon.monitor_snapshot(b.gcs, now)
        mon.monitor_snapshot(b.gcs, now + 0.05)  # between frames, as the gcs loop may ask
    ea, eb = a.gcs.station.estimate(3.0), b.gcs.station.estimate(3.0)
    for tid in ea:
        assert np.array_equal(ea[tid][0], eb[tid][0]) and np.array_equal(ea[tid][1], eb[tid][1])
    assert a.gcs.radio.counters() == b.gcs.radio.counters()


def test_snapshot_before_any_truth_or_position():
    s = load_scenario("demo")
    core = GcsCore(s)
    snap = mon.monitor_snapshot(core, 0.0)
    assert snap["truth_feed"] is False and snap["truth_t"] is None and snap["speedup"] is None
    sigma0 = s.estimator.init_sigma_pos_m
    for r in snap["targets"]:
        assert r["error_m"] is None
        assert r["uncertainty_m"] == pytest.approx(sigma0, rel=1e-9)  # the prior of every agent
    for r in snap["uavs"]:
        assert r["n"] is None and r["path"] == [] and r["hops"] == 0 and r["link_p"] == 0.0
        assert r["mode"] is None and r["roll_rad"] is None and r["cluster"] is None
        assert r["delivery_ratio"] is None and r["sent"] == 0
    json.dumps(snap, allow_nan=False)


def test_vehicle_tap_ignores_what_is_not_vehicle_telemetry():
    from cotrack.mavlink.dialect import load_dialect
    from cotrack.nodes import Outgoing, stamp

    d = load_dialect()
    tap = mon.VehicleTap()
    hb = stamp(d.MAVLink_heartbeat_message(1, 3, 1 | 128, 12, 5, 3), 2, 1)
    gcs_hb = stamp(d.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 200, 190)
    att = stamp(d.MAVLink_attitude_message(1500, 0.25, 0.0, 1.0, 0.0, 0.0, 0.0), 2, 1)
    bad = stamp(d.MAVLink_attitude_message(1600, float("nan"), 0.0, 1.0, 0.0, 0.0, 0.0), 2, 1)
    tap.observe_outgoing([Outgoing("ground", hb), Outgoing("agent:2", att), Outgoing("ground", gcs_hb)])
    tap.observe(bad)   # a NaN roll keeps the last good one (none yet)
    tap.observe(object())  # not a message: counted, never raised
    assert tap.vehicles == {2: {"custom_mode": 12, "mode": "LOITER", "status": "CRITICAL", "roll_rad": None,
                                "roll_t": None}}
    tap.observe(att)
    assert (tap.vehicles[2]["roll_rad"], tap.vehicles[2]["roll_t"]) == (0.25, 1.5)
    assert tap.ignored == {"not_a_vehicle": 1, "malformed": 1}


def test_encode_snapshot_cuts_rows_to_fit_one_datagram():
    row = {k: 123.456 for k in TARGET_KEYS}
    snap = {"kind": mon.SNAPSHOT_KIND, "version": 1, "targets": [dict(row, id=i) for i in range(900)],
            "uavs": [{"id": i, "path": [i, "station"]} for i in range(50)]}
    data = mon.encode_snapshot(snap)
    assert len(data) <= mon.MAX_REPLY_BYTES < len(json.dumps(snap))
    out = json.loads(data)
    k_t, n_t = out["truncated"]["targets"]
    assert n_t == 900 and 0 < k_t < 900 and out["targets"] == snap["targets"][:k_t]
    assert out["uavs"] == snap["uavs"][: out["truncated"]["uavs"][0]]
    tiny = json.loads(mon.encode_snapshot(snap, limit=80))
    assert "error" in tiny and tiny["kind"] == mon.SNAPSHOT_KIND


# ------------------------------------------------------------------ server


def _client() -> socket.socket:
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.bind(("127.0.0.1", 0))
    return c


def _recv(sock: socket.socket, timeout: float) -> bytes | None:
    r, _, _ = select.select([sock], [], [], timeout)
    return sock.recvfrom(65535)[0] if r else None


def test_server_answers_a_request_and_ignores_garbage(flown):
    snap = flown[4]
    calls = []
    server = mon.MonitorServer(0, lambda: calls.append(1) or snap)
    c = _client()
    try:
        addr = ("127.0.0.1", server.port)
        c.sendto(b"snapshot", addr)
        assert _recv(c, 0.0) is None  # nothing until the gcs loop polls
        assert server.poll() == 1
        assert json.loads(_recv(c, 2.0)) == snap
        for junk in (b"hello", b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00", b"", b"snapshots", b"\x00" * 2000):
            c.sendto(junk, addr)
        time.sleep(0.05)
        assert server.poll() == 0
        assert server.ignored == {"not_a_request": 5}
        assert _recv(c, 0.2) is None
        c.sendto(b" snapshot\n", addr)  # `echo snapshot | nc -u` sends a newline
        c.sendto(b"snapshot", addr)
        time.sleep(0.05)
        assert server.poll() == 2 and len(calls) == 2  # one snapshot for the batch of two requests
        assert json.loads(_recv(c, 2.0)) == json.loads(_recv(c, 2.0)) == snap
        assert (server.requests, server.answered, dict(server.errors)) == (3, 3, {})
    finally:
        c.close()
        server.close()


def test_server_survives_a_failing_snapshot():
    def broken():
        raise RuntimeError("boom")

    server = mon.MonitorServer(0, broken)
    c = _client()
    try:
        c.sendto(b"snapshot", ("127.0.0.1", server.port))
        time.sleep(0.05)
        assert server.poll() == 1
        reply = json.loads(_recv(c, 2.0))
        assert reply["kind"] == mon.SNAPSHOT_KIND and "RuntimeError: boom" in reply["error"]
        assert server.errors == {"snapshot_failed": 1}
        # The client shows the error instead of tables.
        from rich.console import Console

        con = Console(record=True, width=120)
        con.print(mon.render(reply, source="x"))
        assert "boom" in con.export_text()
    finally:
        c.close()
        server.close()


def test_server_under_a_mavlink_link_shares_the_port_with_mavlink_peers(flown):
    """The gcs's monitor port: MAVLink peers get `ground` frames, snapshot clients only their replies."""
    from cotrack.mavlink.transport import EndpointPool, MavLink
    from cotrack.nodes import stamp

    snap = flown[4]
    server = mon.MonitorServer(0, lambda: snap)
    pool = EndpointPool()
    link = MavLink(server, pool, "monitor")
    mav_peer, snap_client = _client(), _client()
    try:
        addr = ("127.0.0.1", server.port)
        hb = stamp(pool.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)
        mav_peer.sendto(pool.frame(hb), addr)
        snap_client.sendto(b"snapshot", addr)
        time.sleep(0.05)
        got = link.poll()
        assert [m.get_type() for m, _a in got] == ["HEARTBEAT"] and got[0][0].get_srcSystem() == 255
        assert sum(link.errors.values()) == 0  # the request never reached the MAVLink decoder
        assert json.loads(_recv(snap_client, 2.0)) == snap
        assert list(server.peers) == [mav_peer.getsockname()]
        own = stamp(pool.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 200, 190)
        assert link.send_frame(pool.frame(own)) == 1  # to every peer: the MAVLink one only
        assert _recv(mav_peer, 2.0)[:1] == b"\xfd"
        assert _recv(snap_client, 0.2) is None
    finally:
        mav_peer.close()
        snap_client.close()
        link.close()


def test_junk_on_the_gcs_monitor_port_subscribes_no_one_and_silent_peers_expire(monkeypatch):
    """As in the gcs (peers_on_valid): a junk datagram made its sender a peer for the rest of the run (500
    throw-away ports got 10 MB of telemetry in 3 s); only a frame that decodes subscribes, and a peer
    silent for PEER_EXPIRY_S is sent nothing more."""
    from cotrack.mavlink import transport
    from cotrack.mavlink.transport import EndpointPool, MavLink
    from cotrack.nodes import stamp

    server = mon.MonitorServer(0, lambda: {}, peers_on_valid=True)
    pool = EndpointPool()
    link = MavLink(server, pool, "monitor")
    junk, peer = _client(), _client()
    try:
        addr = ("127.0.0.1", server.port)
        junk.sendto(b"\x00junk", addr)
        peer.sendto(pool.frame(stamp(pool.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)), addr)
        time.sleep(0.05)
        assert [m.get_type() for m, _a in link.poll()] == ["HEARTBEAT"]
        assert list(server.peers) == [peer.getsockname()] and link.errors["bad_prefix"] == 1
        own = pool.frame(stamp(pool.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 200, 190))
        assert link.send_frame(own) == 1 and _recv(peer, 2.0)[:1] == b"\xfd" and _recv(junk, 0.2) is None
        monkeypatch.setattr(transport, "PEER_EXPIRY_S", 0.05)
        time.sleep(0.1)
        server._next_expiry = 0.0  # (pruned once a second at most)
        assert server.live_peers() == []  # what the gcs sends `ground` to, peer by peer
        assert link.send_frame(own) == 0 and not server.peers and server.counters()["expired_peers"] == 1
    finally:
        junk.close()
        peer.close()
        link.close()


# ------------------------------------------------------------------ client


class _ServerThread:
    """A MonitorServer polled by a thread, as the gcs loop would; stops answering after ``answers``."""

    def __init__(self, snapshot_fn, answers: int | None = None) -> None:
        self.server = mon.MonitorServer(0, snapshot_fn)
        self.answers = answers
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            if self.answers is not None and self.server.answered >= self.answers:
                try:  # swallow requests without answering (the raw socket): the gcs has gone
                    while self.server.sock.recvfrom(65535):
                        pass
                except BlockingIOError:
                    pass
                time.sleep(0.02)
                continue
            r, _, _ = select.select([self.server], [], [], 0.05)
            if r:
                self.server.poll()

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        self.server.close()

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.server.port}"


def test_once_json_prints_one_valid_snapshot(flown):
    snap = flown[4]
    with _ServerThread(lambda: snap) as st:
        r = subprocess.run([sys.executable, "-m", "gcs.monitor", "--connect", st.address, "--once", "--json",
                            "--timeout", "10"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == snap


def test_ctrl_c_leaves_the_live_view_with_exit_130(flown):
    """Ctrl-C is how one leaves the live view; it exits 130 like every cotrack command (it said 0)."""
    import signal

    snap = flown[4]
    with _ServerThread(lambda: snap) as st:
        p = subprocess.Popen([sys.executable, "-m", "gcs.monitor", "--connect", st.address, "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        assert json.loads(p.stdout.readline()) == snap  # running: the first snapshot is out
        p.send_signal(signal.SIGINT)
        _out, err = p.communicate(timeout=30)
    assert p.returncode == 130 and "Traceback" not in err, err


def test_no_gcs_is_one_line_and_exit_2(capsys):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    t0 = time.monotonic()
    code = mon.main(["--connect", f"127.0.0.1:{port}", "--once", "--json", "--timeout", "0.6"])
    err = capsys.readouterr().err
    assert code == 2 and time.monotonic() - t0 < 5
    assert err.count("\n") == 1 and f"127.0.0.1:{port}" in err and "no gcs answered" in err
    # The live view fails the same way.
    assert mon.main(["--connect", f"127.0.0.1:{port}", "--timeout", "0.3"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"127.0.0.1:{port}" in err
    assert mon.main(["--connect", "nonsense:port", "--once"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_parser_defaults_follow_the_port_plan():
    import argparse

    plan = svc.PortPlan(svc.DEFAULT_BASE_PORT, (1, 2))
    assert mon._default_connect() == f"127.0.0.1:{plan.monitor}" == "127.0.0.1:14699"
    parser = argparse.ArgumentParser(prog="cotrack")
    sub = parser.add_subparsers(dest="command")
    mon.register(sub)
    args = parser.parse_args(["monitor", "--base-port", "20000", "--once", "--json"])
    assert args.func is mon.cmd_monitor and args.base_port == 20000 and args.interval == 0.5
    assert mon.build_parser().parse_args([]).interval <= 0.5  # the live view refreshes at least twice a second
    with pytest.raises(SystemExit):
        mon.build_parser().parse_args(["--connect", "127.0.0.1:1", "--base-port", "1"])
    with pytest.raises(SystemExit):
        mon.build_parser().parse_args(["--interval", "0"])


# ------------------------------------------------------------------ terminal view


def test_live_view_shows_every_uav_and_target(flown):
    from rich.console import Console

    m, _tap, _rolls, _now, snap = flown
    con = Console(record=True, width=160)
    con.print(mon.render(snap, source="127.0.0.1:14699"))
    text = con.export_text()
    lines = text.splitlines()
    assert "demo seed 7" in lines[0] and "t = 4.0 s / 60 s" in lines[0] and "speedup 5x" in lines[0]
    for r in snap["targets"]:
        row = next(ln for ln in lines if f" T{r['id']} " in ln)
        assert f"{r['uncertainty_m']:.1f}" in row and f"{r['error_m']:.1f}" in row
    for r in snap["uavs"]:
        uav_row = next(ln for ln in lines if f" U{r['id']} " in ln and "GUIDED" in ln)
        assert f"{math.degrees(r['roll_rad']):+.1f}" in uav_row and f"{r['w2']:.2f}" in uav_row
        path = ">".join("GS" if p == "station" else str(p) for p in r["path"])
        link_row = next(ln for ln in lines if f" U{r['id']} " in ln and path in ln)
        assert f"{r['link_p']:.3f}" in link_row

    # a standard 80-column terminal: nothing wraps (the links table wrapped its paths and cut its headers)
    con = Console(record=True, width=80)
    long_path = {**snap, "uavs": [{**r, "path": [r["id"], 2, 3, 4, "station"], "sent": 10 ** 6, "delivered": 10 ** 6,
                                   "dropped": 10 ** 5, "in_flight": 100} for r in snap["uavs"]]}
    con.print(mon.render(long_path, source="127.0.0.1:14699"))
    narrow = con.export_text().splitlines()
    assert max(len(ln.rstrip()) for ln in narrow) <= 80
    for r in long_path["uavs"]:
        assert any(f" U{r['id']} " in ln and f"{r['id']}>2>3>4>GS" in ln and f"{r['link_p']:.3f}" in ln
                   for ln in narrow)
    assert any("delivered" in ln and "in flight" in ln and "ratio" in ln for ln in narrow)  # whole headers
    # a long relay chain keeps its first hop and its last two (the hops column has the count); numbers
    # are never cut to "10000…"
    assert mon._path_text([10, 9, 8, 7, 6, 5, "station"]) == "10>…>5>GS"
    assert mon._path_text([1, 2, 3, 4, "station"]) == "1>2>3>4>GS" and mon._path_text([]) == "no route"
    chain = {**snap, "uavs": [{**snap["uavs"][0], "path": [9, 8, 7, 6, 5, 4, 3, 2, 1, "station"], "hops": 9,
                               "sent": 10 ** 7, "delivered": 10 ** 7, "dropped": 10 ** 6, "in_flight": 10 ** 4}]}
    con = Console(record=True, width=80)
    con.print(mon.render(chain, source="127.0.0.1:14699"))
    narrow = con.export_text().splitlines()
    row = next(ln for ln in narrow if "9>…>1>GS" in ln)
    assert str(10 ** 7) in row and str(10 ** 6) in row and str(10 ** 4) in row
    assert "…" not in row.replace("9>…>1", "")
    assert max(len(ln.rstrip()) for ln in narrow) <= 80

    # a relay (COTRACK_PLAN.cluster_id = RELAY_CLUSTER) is shown as such, not as a cluster number
    relayed = {**snap, "uavs": [{**snap["uavs"][0], "cluster": codec.RELAY_CLUSTER}, *snap["uavs"][1:]]}
    con = Console(record=True, width=160)
    con.print(mon.render(relayed, source="127.0.0.1:14699"))
    u0 = relayed["uavs"][0]["id"]
    row = next(ln for ln in con.export_text().splitlines() if f" U{u0} " in ln and "GUIDED" in ln)
    assert "relay" in row and str(codec.RELAY_CLUSTER) not in row.split("GUIDED")[1]


def test_run_live_refreshes_and_ends_when_the_gcs_stops(flown, capsys):
    from rich.console import Console

    m, tap, _rolls, now, _snap = flown
    buf = io.StringIO()
    con = Console(file=buf, force_terminal=True, width=160, color_system=None)
    ticks = iter(range(10**6))
    # A fresh snapshot per request, the clock advancing as in a running mission.
    with _ServerThread(lambda: mon.monitor_snapshot(m.gcs, now + 0.1 * next(ticks), vehicles=tap)) as st:
        code = mon.run_live(("127.0.0.1", st.server.port), interval=0.1, timeout=5, console=con, max_frames=4)
        assert code == 0 and st.server.answered >= 4
    out = buf.getvalue()
    assert all(f" U{u} " in out for u in m.agents) and all(f" T{t} " in out for t in m.initial.target_ids)
    assert "t = 4.3 s" in out  # the fourth snapshot reached the screen
    with _ServerThread(lambda: mon.monitor_snapshot(m.gcs, now, vehicles=tap), answers=2) as st:
        code = mon.run_live(("127.0.0.1", st.server.port), interval=0.1, timeout=0.5,
                            console=Console(file=io.StringIO(), width=160))
    assert code == 0
    assert "stopped answering" in capsys.readouterr().err


def test_run_live_json_lines_are_an_interval_apart(flown, capsys):
    """``--json`` streams one snapshot per interval, starting with the first: never two at once."""
    m, tap, _rolls, now, _snap = flown
    asked: list[float] = []

    def answer():
        asked.append(time.monotonic())
        return mon.monitor_snapshot(m.gcs, now + 0.1 * len(asked), vehicles=tap)

    with _ServerThread(answer) as st:
        code = mon.run_live(("127.0.0.1", st.server.port), interval=0.2, timeout=5, max_frames=3, json_lines=True)
    assert code == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and len({json.loads(x)["t"] for x in lines}) == 3
    assert len(asked) == 3 and min(b - a for a, b in zip(asked, asked[1:])) >= 0.18
