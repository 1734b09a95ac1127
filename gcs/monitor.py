"""Live mission monitor: the gcs's picture of a running mission, served over UDP, and its terminal client.

Three parts:

* :func:`monitor_snapshot` turns the state of a :class:`~gcs.core.GcsCore`
  (the station's fused estimates, its truth feed and the plans it taps, the
  radio's positions, routes and counters) plus, optionally, a
  :class:`VehicleTap` (mode, status and roll from the telemetry the gcs
  forwards to ``ground``) into one JSON-ready dictionary. A pure function:
  no I/O, and it never mutates the core (``Station.estimate`` predicts
  without touching the filter's history), so polling it cannot change a
  mission.
* :class:`MonitorServer` answers the datagram ``b"snapshot"`` with that
  dictionary as one compact JSON datagram (< 60 kB). It is a
  :class:`~cotrack.mavlink.transport.UdpListener`: on its own its
  :meth:`~MonitorServer.poll` answers and ignores the rest; under a
  :class:`~cotrack.mavlink.transport.MavLink` (the gcs's monitor port
  ``B + 99``, which also carries MAVLink for ground stations) the requests
  are answered inside the link's receive and every other datagram goes on to
  the MAVLink decoder. A client that only asks for snapshots never becomes a
  MAVLink peer, so it is not sent the ``ground`` telemetry.
* ``cotrack monitor`` (:func:`register`, ``python -m gcs.monitor``): a live
  terminal view (rich) of targets, UAVs and links, or ``--once --json`` for
  scripts. ``echo snapshot | nc -u -w1 127.0.0.1 14699`` works too.

Snapshot (``SNAPSHOT_KIND``, version :data:`SNAPSHOT_VERSION`)
--------------------------------------------------------------
SI units, radians, NED metres; ``None`` where a value is unknown or not
finite. ``t`` is the mission clock (simulated seconds since the start).

==========================  ==================================================
``kind``, ``version``       ``"cotrack.monitor"``, 1
``scenario``, ``seed``      the scenario's name and mission seed
``t``, ``duration_s``       mission clock and planned length [s]
``speedup``                 simulated seconds per wall second (None: unknown)
``truth_feed``, ``truth_t`` whether the simulator's truth reaches the station,
                            and the time of the newest truth
``failure_uncertainty_m``   the mission's failure threshold
``uncertainty_definition``  :data:`gcs.station.UNCERTAINTY_DEFINITION`
``fim_trace_cumulative``    the station's cumulative Fisher information
``positions_t``             time of the radio's newest truth positions
``targets``                 per target (station order): ``id``, fused
                            estimate ``n``, ``e``, ``vn``, ``ve`` at ``t``,
                            ``uncertainty_m`` (the station's definition),
                            ``over_threshold``, ``error_m`` (horizontal error
                            of the estimate at ``truth_t`` against the truth,
                            None without the truth feed)
``uavs``                    per UAV: ``id``, ``n``, ``e``, ``alt`` (radio's
                            truth position), ``roll_rad``, ``roll_t``,
                            ``mode``, ``custom_mode``, ``status`` (from the
                            tap), ``cluster``, ``w2``, ``plan_t`` (the last
                            plan the station tapped), ``link_p`` (best-path
                            probability to the station, thesis eq 31),
                            ``path`` (node labels from the UAV to
                            ``"station"``, eq 33), ``hops``,
                            ``delivery_ratio``, ``sent``, ``delivered``,
                            ``dropped``, ``in_flight`` (its packets to the
                            station)
``packets``                 radio totals over every flow (``sent``,
                            ``delivered``, ``dropped``, ``in_flight``),
                            ``station_received`` by type,
                            ``bearings_received``, ``bearings_fused``,
                            ``bearings_rejected``, ``forwarded`` (to
                            ``ground``), ``rejected`` (the core's)
``truncated``               only when rows were cut to fit one datagram
==========================  ==================================================
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from cotrack.argtypes import positive_float
from cotrack.mavlink.codec import ARDUPLANE_MODES, RELAY_CLUSTER  # ARDUPLANE_MODES re-exported
from cotrack.mavlink.transport import DEFAULT_HOST, UdpListener

from .station import UNCERTAINTY_DEFINITION, uncertainty_m

__all__ = [
    "SNAPSHOT_KIND",
    "SNAPSHOT_VERSION",
    "REQUEST",
    "MAX_REPLY_BYTES",
    "ARDUPLANE_MODES",
    "VehicleTap",
    "monitor_snapshot",
    "encode_snapshot",
    "MonitorServer",
    "MonitorUnavailable",
    "request_snapshot",
    "render",
    "run_live",
    "build_parser",
    "register",
    "cmd_monitor",
    "main",
]

SNAPSHOT_KIND = "cotrack.monitor"
SNAPSHOT_VERSION = 1
#: The one request the server answers (surrounding whitespace allowed, so ``echo snapshot | nc -u`` works).
REQUEST = b"snapshot"
#: Largest reply datagram; loopback carries 64 kB, and the MAVLink links use 60 kB.
MAX_REPLY_BYTES = 60000
#: Refresh of the live view: at least twice a second.
DEFAULT_INTERVAL_S = 0.5
DEFAULT_TIMEOUT_S = 3.0
EXIT_OK, EXIT_NO_GCS, EXIT_INTERRUPTED = 0, 2, 130

#: MAV_STATE names (common.xml) for the HEARTBEAT ``system_status``.
_MAV_STATES = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL",
               6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}
_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
_MAX_VEHICLE_SYSID = 99  # codec.MAX_UAVS: vehicles are systems 1..99


# --------------------------------------------------------------------------
# Vehicle telemetry tap
# --------------------------------------------------------------------------


class VehicleTap:
    """Mode, status and roll of each vehicle, from the telemetry the gcs forwards to ``ground``.

    The gcs core keeps no vehicle attitude or mode (it routes them on); this
    tap reads the same messages an external ground station gets: HEARTBEAT
    (``custom_mode`` in ArduPlane numbering, ``system_status``) and ATTITUDE
    (``roll``, ``time_boot_ms``) from vehicle systems 1..99. Feed it with
    :meth:`observe` (one message) or :meth:`observe_outgoing` (a core's
    output, keeping what is addressed to ``ground``). Never raises.

    Attributes
    ----------
    vehicles : dict
        ``{n: {"custom_mode", "mode", "status", "roll_rad", "roll_t"}}``.
    ignored : collections.Counter
        Messages not used, by reason.
    """

    def __init__(self) -> None:
        self.vehicles: dict[int, dict[str, Any]] = {}
        self.ignored: Counter[str] = Counter()

    def observe(self, msg: Any) -> None:
        """Take one decoded message (anything that is not vehicle HEARTBEAT / ATTITUDE is ignored)."""
        try:
            kind = msg.get_type()
            if kind not in ("HEARTBEAT", "ATTITUDE"):
                return
            n = int(msg.get_srcSystem())
            if not 1 <= n <= _MAX_VEHICLE_SYSID:
                self.ignored["not_a_vehicle"] += 1
                return
            v = self.vehicles.setdefault(n, {"custom_mode": None, "mode": None, "status": None,
                                             "roll_rad": None, "roll_t": None})
            if kind == "HEARTBEAT":
                custom = int(msg.custom_mode)
                v["custom_mode"] = custom
                if int(msg.base_mode) & _MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                    v["mode"] = ARDUPLANE_MODES.get(custom, f"Mode({custom})")
                else:
                    v["mode"] = f"Mode(0x{int(msg.base_mode):02x})"
                v["status"] = _MAV_STATES.get(int(msg.system_status), str(int(msg.system_status)))
            else:
                roll = float(msg.roll)
                if math.isfinite(roll):
                    v["roll_rad"] = roll
                    v["roll_t"] = int(msg.time_boot_ms) / 1e3
        except (AttributeError, TypeError, ValueError, OverflowError):
            self.ignored["malformed"] += 1

    def observe_outgoing(self, outgoing: Iterable[Any]) -> None:
        """Observe every message of a core's output addressed to ``ground``."""
        for out in outgoing:
            if getattr(out, "dest", None) == "ground":
                self.observe(out.msg)


# --------------------------------------------------------------------------
# Snapshot
# --------------------------------------------------------------------------


def _num(x: Any, digits: int) -> float | None:
    """A JSON number rounded to ``digits`` decimals, or None when missing or not finite."""
    if x is None:
        return None
    x = float(x)
    return round(x, digits) if math.isfinite(x) else None


def _latest_truth(station: Any) -> tuple[float | None, dict[int, np.ndarray]]:
    """The station's newest truth ``{target_id: [n, vn, e, ve]}`` and its time (None: no truth feed).

    The station keeps its latest truth row for scoring (``Station.record_truth``);
    read here without copying the sample history.
    """
    t_all = np.asarray(station._truth_t, dtype=float)  # noqa: SLF001 - the station's newest truth row
    rows = np.asarray(station._truth, dtype=float)     # noqa: SLF001
    have = ~np.isnan(t_all)
    if not have.any():
        return None, {}
    ids = station.target_ids
    return float(t_all[have].max()), {int(ids[j]): rows[j] for j in np.flatnonzero(have)}


def _latest_plan(station: Any, uav: int) -> tuple[float, int, float] | None:
    """``(t, cluster_id, w2)`` of the last plan of ``uav`` the station tapped (``Station.record_plan``)."""
    rows = station._plans.get(int(uav))  # noqa: SLF001 - the station's plan tap
    return rows[-1] if rows else None


def _label(node: Any) -> int | str:
    return node if isinstance(node, str) else int(node)


def monitor_snapshot(core: Any, now: float, *, speedup: float | None = None, scenario: Any = None,
                     vehicles: VehicleTap | None = None) -> dict[str, Any]:
    """A JSON-ready picture of a running mission from a gcs's state (keys in the module docstring).

    Parameters
    ----------
    core : gcs.core.GcsCore
        Read only: ``station`` (fused estimate, truth, tapped plans, counters)
        and ``radio`` (positions, routes, counters).
    now : float
        The mission clock [s]; the estimates are predicted to it.
    speedup : float, optional
        Simulated seconds per wall second, shown as is.
    scenario : cotrack.config.Scenario, optional
        Default ``core.scenario``: name, seed, duration.
    vehicles : VehicleTap, optional
        Mode, status and roll per UAV; without it those are None.

    Returns
    -------
    dict
        Every float finite or None (``json.dumps(..., allow_nan=False)``
        works); metres to 1 mm, probabilities to 1e-6, angles to 1e-6 rad.
    """
    s = scenario if scenario is not None else core.scenario
    station, radio = core.station, core.radio
    now = float(now)
    try:
        est = station.estimate(now)
    except ValueError:  # ``now`` older than the filter's kept history: nothing to show
        est = {}
    truth_t, truth = _latest_truth(station)
    est_truth: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if truth_t is not None:
        try:  # the estimate at the truth's time, as the station scores it
            est_truth = est if abs(truth_t - now) < 1e-9 else station.estimate(truth_t)
        except ValueError:
            est_truth = {}
    threshold = float(station.threshold_m)

    targets = []
    for tid in station.target_ids:
        tid = int(tid)
        x, P = est.get(tid, (None, None))
        unc = float(uncertainty_m(P)) if P is not None else None
        err = None
        if tid in truth and tid in est_truth:
            xt, xe = truth[tid], est_truth[tid][0]
            err = math.hypot(float(xe[0] - xt[0]), float(xe[2] - xt[2]))
        targets.append({
            "id": tid,
            "n": _num(x[0], 3) if x is not None else None,
            "e": _num(x[2], 3) if x is not None else None,
            "vn": _num(x[1], 3) if x is not None else None,
            "ve": _num(x[3], 3) if x is not None else None,
            "uncertainty_m": _num(unc, 3),
            "over_threshold": bool(unc is not None and not unc <= threshold),
            "error_m": _num(err, 3),
        })

    link_p = radio.link_probabilities()
    uavs = []
    tot = Counter()
    for u in core.uav_ids:
        u = int(u)
        p = radio.position(u)
        plan = _latest_plan(station, u)
        tap = vehicles.vehicles.get(u, {}) if vehicles is not None else {}
        path = [_label(x) for x in radio.path_to_station(u)] if p is not None else []
        c = radio.station_counts(u)
        uavs.append({
            "id": u,
            "n": _num(p[0], 3) if p is not None else None,
            "e": _num(p[1], 3) if p is not None else None,
            "alt": _num(-p[2], 3) if p is not None else None,
            "roll_rad": _num(tap.get("roll_rad"), 6),
            "roll_t": _num(tap.get("roll_t"), 3),
            "mode": tap.get("mode"),
            "custom_mode": tap.get("custom_mode"),
            "status": tap.get("status"),
            "cluster": int(plan[1]) if plan is not None else None,
            "w2": _num(plan[2], 6) if plan is not None else None,
            "plan_t": _num(plan[0], 3) if plan is not None else None,
            "link_p": _num(link_p.get(u), 6),
            "path": path,
            "hops": max(len(path) - 1, 0),
            "delivery_ratio": _num(radio.delivery_ratio(u), 6),
            "sent": int(c.sent), "delivered": int(c.delivered), "dropped": int(c.dropped),
            "in_flight": int(c.in_flight),
        })
    for flow in radio.flow_counts.values():
        tot.update(sent=flow.sent, delivered=flow.delivered, dropped=flow.dropped, in_flight=flow.in_flight)

    return {
        "kind": SNAPSHOT_KIND,
        "version": SNAPSHOT_VERSION,
        "scenario": s.name,
        "seed": int(s.mission.seed),
        "t": _num(now, 3),
        "duration_s": _num(s.mission.duration_s, 3),
        "speedup": _num(speedup, 3),
        "truth_feed": truth_t is not None,
        "truth_t": _num(truth_t, 3),
        "failure_uncertainty_m": _num(threshold, 3),
        "uncertainty_definition": UNCERTAINTY_DEFINITION,
        "fim_trace_cumulative": _num(station.fim_trace_cumulative, 9),
        "positions_t": _num(radio.positions_time, 3),
        "targets": targets,
        "uavs": uavs,
        "packets": {
            "radio": {k: int(tot[k]) for k in ("sent", "delivered", "dropped", "in_flight")},
            "station_received": {k: int(v) for k, v in sorted(station.received.items())},
            "bearings_received": int(station.bearings_received),
            "bearings_fused": int(station.estimator.accepted),
            "bearings_rejected": {k: int(v) for k, v in sorted(station.estimator.rejected.items())},
            "forwarded": int(core.forwarded),
            "rejected": {k: int(v) for k, v in sorted(core.rejected.items())},
        },
    }


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_snapshot(snap: Mapping[str, Any], limit: int = MAX_REPLY_BYTES) -> bytes:
    """Compact JSON of a snapshot in at most ``limit`` bytes.

    A snapshot too large for one datagram (hundreds of targets) keeps its
    header and counters and the first rows of ``targets`` and ``uavs``
    that fit, and says so in ``truncated`` (``{"targets": [kept, total],
    "uavs": [kept, total]}``).
    """
    data = _dumps(snap)
    if len(data) <= limit:
        return data
    full = dict(snap)
    n_t, n_u = len(full.get("targets", [])), len(full.get("uavs", []))
    k_t, k_u = n_t, n_u
    while True:
        # Halve the longer list first: the rows are of similar size.
        if k_t >= k_u and k_t > 0:
            k_t //= 2
        elif k_u > 0:
            k_u //= 2
        cut = dict(full, targets=full.get("targets", [])[:k_t], uavs=full.get("uavs", [])[:k_u],
                   truncated={"targets": [k_t, n_t], "uavs": [k_u, n_u]})
        data = _dumps(cut)
        if len(data) <= limit:
            return data
        if k_t == 0 and k_u == 0:  # the header alone is too large (a limit below ~1 kB)
            return _dumps({"kind": SNAPSHOT_KIND, "version": SNAPSHOT_VERSION,
                           "error": f"snapshot larger than {limit} bytes"})


# --------------------------------------------------------------------------
# Server
# --------------------------------------------------------------------------


def _is_request(data: bytes) -> bool:
    return data.strip() == REQUEST


class MonitorServer(UdpListener):
    """UDP request/response server for snapshots (one JSON datagram per ``b"snapshot"``).

    Parameters
    ----------
    port : int
        Port to bind (0: a free one, see :attr:`port`).
    snapshot_fn : callable
        Returns the snapshot dictionary (:func:`monitor_snapshot`); called
        at most once per batch of waiting requests.
    host : str
        Address to bind (loopback by default).

    Attributes
    ----------
    requests, answered : int
        Requests seen and replies sent.
    ignored : collections.Counter
        Datagrams that were not a request (``not_a_request``), when polled on
        its own; under a :class:`~cotrack.mavlink.transport.MavLink` they go
        to the decoder instead.
    errors : collections.Counter
        ``snapshot_failed`` (``snapshot_fn`` raised: the reply says so),
        ``encode_failed``, ``send_failed``.

    Notes
    -----
    Never raises after construction. Only the senders of non-request
    datagrams join :attr:`peers` (with ``peers_on_valid``, as in the gcs,
    only those of frames that decode, signed where signing is on: junk
    subscribed its sender to the ground telemetry; QA), so a snapshot
    client gets its replies and nothing of the MAVLink traffic sent to the
    monitor port's peers.
    """

    def __init__(self, port: int, snapshot_fn: Callable[[], Mapping[str, Any]], *,
                 host: str = DEFAULT_HOST, peers_on_valid: bool = False) -> None:
        super().__init__(port, host, peers_on_valid=peers_on_valid)
        self.snapshot_fn = snapshot_fn
        self.requests = 0
        self.answered = 0
        self.ignored: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()

    def _on_datagram(self, addr: tuple[str, int]) -> None:
        """Peers are registered in :meth:`recv`, for non-requests only."""

    def _reply_bytes(self) -> bytes:
        try:
            snap = self.snapshot_fn()
        except Exception as exc:  # noqa: BLE001 - the gcs must survive a monitor bug
            self.errors["snapshot_failed"] += 1
            return _dumps({"kind": SNAPSHOT_KIND, "version": SNAPSHOT_VERSION,
                           "error": f"snapshot failed: {type(exc).__name__}: {exc}"[:500]})
        try:
            return encode_snapshot(snap)
        except (TypeError, ValueError) as exc:
            self.errors["encode_failed"] += 1
            return _dumps({"kind": SNAPSHOT_KIND, "version": SNAPSHOT_VERSION,
                           "error": f"snapshot not encodable: {exc}"[:500]})

    def recv(self, max_datagrams: int = 4096) -> list[tuple[bytes, tuple[str, int]]]:
        """Answer the waiting requests; return every other datagram (their senders become peers)."""
        rest = []
        reply: bytes | None = None
        for data, addr in super().recv(max_datagrams):
            if _is_request(data):
                self.requests += 1
                if reply is None:
                    reply = self._reply_bytes()
                if self._sendto(reply, addr):
                    self.answered += 1
                else:
                    self.errors["send_failed"] += 1
            else:
                if not self.peers_on_valid:  # else the MavLink over it adds the senders of frames that decode
                    self.note_peer(addr)
                rest.append((data, addr))
        return rest

    def poll(self) -> int:
        """Standalone use: answer every waiting request, count and drop the rest; returns replies sent."""
        before = self.answered
        for _data, _addr in self.recv():
            self.ignored["not_a_request"] += 1
        return self.answered - before


# --------------------------------------------------------------------------
# Client
# --------------------------------------------------------------------------


class MonitorUnavailable(TimeoutError):
    """No gcs answered a snapshot request in time."""


def _valid_reply(data: bytes) -> dict[str, Any] | None:
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None  # e.g. a MAVLink frame for a client that is also a MAVLink peer
    return obj if isinstance(obj, dict) and obj.get("kind") == SNAPSHOT_KIND else None


def _ask(sock: socket.socket, addr: tuple[str, int], timeout: float, retry_s: float = 0.5) -> dict[str, Any]:
    """Send requests to ``addr`` (again every ``retry_s``: UDP may lose one) until a reply or ``timeout``."""
    t_end = time.monotonic() + timeout
    next_send = 0.0
    while True:
        t = time.monotonic()
        if t >= t_end:
            raise MonitorUnavailable(f"no gcs answered at {addr[0]}:{addr[1]} within {timeout:g} s")
        if t >= next_send:
            try:
                sock.sendto(REQUEST, addr)
            except OSError:  # refused (ICMP from an earlier request) or unreachable: try again
                pass
            next_send = t + retry_s
        ready, _, _ = select.select([sock], [], [], max(0.0, min(next_send, t_end) - time.monotonic()))
        if not ready:
            continue
        while True:
            try:
                data, _src = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ConnectionRefused after an ICMP port unreachable: nobody there yet
                break
            snap = _valid_reply(data)
            if snap is not None:
                return snap


def _client_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    return sock


def request_snapshot(addr: tuple[str, int], timeout: float = DEFAULT_TIMEOUT_S) -> dict[str, Any]:
    """One snapshot from the monitor server at ``addr``.

    Raises
    ------
    MonitorUnavailable
        Nothing answered within ``timeout`` seconds (the message names the address).
    """
    with _client_socket() as sock:
        return _ask(sock, addr, timeout)


# --------------------------------------------------------------------------
# Terminal view
# --------------------------------------------------------------------------


def _fmt(x: Any, spec: str, none: str = "-") -> str:
    return none if x is None else format(x, spec)


#: Longest relay path shown whole in the live view; a longer one keeps its first hop and its last two.
PATH_TEXT_MAX = 12


def _path_text(path: Sequence[Any]) -> str:
    """``1>3>GS``; past :data:`PATH_TEXT_MAX` characters ``1>…>9>GS`` (the hops column has the count)."""
    if not path:
        return "no route"
    nodes = ["GS" if p == "station" else str(p) for p in path]
    text = ">".join(nodes)
    return text if len(text) <= PATH_TEXT_MAX or len(nodes) <= 3 else ">".join([nodes[0], "…", *nodes[-2:]])


def render(snap: Mapping[str, Any], *, source: str | None = None, stale_s: float | None = None) -> Any:
    """The live view of one snapshot: header, targets, UAVs and links tables (a rich renderable).

    Degrees on screen (roll); everything else in the snapshot's SI units.
    ``stale_s``: seconds since the gcs last answered, shown when given.
    """
    from rich import box
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    def table(title: str, columns: Sequence[str], **kw: Any) -> Any:
        # Light rules and single-space padding: the three tables fit a standard 80-column terminal (with
        # the default box and padding the links table wrapped there, its paths on two lines); a long relay
        # path is shortened (_path_text), and numbers are never cut ("10000…" misreads: review, session 14).
        t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, show_edge=False, collapse_padding=True,
                  **kw)
        for col in columns:
            t.add_column(col, justify="right", no_wrap=True, min_width=len(col))
        return t

    if snap.get("error"):
        return Text(f"gcs{' at ' + source if source else ''}: {snap['error']}", style="bold red")
    sp = snap.get("speedup")
    head = Text()
    head.append(f"cotrack monitor  {snap.get('scenario')} seed {snap.get('seed')}", style="bold")
    head.append(f"   t = {_fmt(snap.get('t'), '.1f')} s / {_fmt(snap.get('duration_s'), 'g')} s")
    head.append(f"   speedup {_fmt(sp, 'g')}x" if sp is not None else "   speedup -")
    head.append(f"   truth {'on' if snap.get('truth_feed') else 'off'}")
    head.append(f"   FIM {_fmt(snap.get('fim_trace_cumulative'), '.4g')} 1/m^2")
    if source:
        head.append(f"   gcs {source}", style="dim")
    if stale_s is not None and stale_s > 2 * DEFAULT_INTERVAL_S:
        head.append(f"   no answer for {stale_s:.1f} s", style="bold red")
    if snap.get("truncated"):
        head.append(f"   truncated {snap['truncated']}", style="yellow")

    thr = snap.get("failure_uncertainty_m")
    targets = table("targets (station's fused estimate)",
                    ("target", "north m", "east m", "v_n m/s", "v_e m/s", "sigma m", "error m", ""), expand=False)
    for r in snap.get("targets", []):
        flag = Text("LOST", style="bold red") if r.get("over_threshold") else Text("ok", style="green")
        targets.add_row(f"T{r['id']}", _fmt(r.get("n"), ".1f"), _fmt(r.get("e"), ".1f"), _fmt(r.get("vn"), ".2f"),
                        _fmt(r.get("ve"), ".2f"), _fmt(r.get("uncertainty_m"), ".1f"), _fmt(r.get("error_m"), ".1f"),
                        flag)
    if thr is not None:
        targets.caption = f"sigma: sqrt(lambda_max(P_pos)); LOST above {thr:g} m"

    uavs = table("UAVs", ("UAV", "north m", "east m", "alt m", "roll deg", "mode", "status", "cluster", "w2"))
    for r in snap.get("uavs", []):
        roll = r.get("roll_rad")
        status = r.get("status")
        uavs.add_row(f"U{r['id']}", _fmt(r.get("n"), ".1f"), _fmt(r.get("e"), ".1f"), _fmt(r.get("alt"), ".1f"),
                     _fmt(None if roll is None else math.degrees(roll), "+.1f"), r.get("mode") or "-",
                     Text(status or "-", style="bold red" if status == "CRITICAL" else ""),
                     "relay" if r.get("cluster") == RELAY_CLUSTER else _fmt(r.get("cluster"), "d"),
                     _fmt(r.get("w2"), ".2f"))

    links = table("links to the ground station",
                  ("UAV", "P(GS)", "path", "hops", "delivered", "sent", "dropped", "in flight", "ratio"))
    for r in snap.get("uavs", []):
        links.add_row(f"U{r['id']}", _fmt(r.get("link_p"), ".3f"), _path_text(r.get("path", [])), str(r.get("hops")),
                      str(r.get("delivered")), str(r.get("sent")), str(r.get("dropped")), str(r.get("in_flight")),
                      _fmt(r.get("delivery_ratio"), ".3f"))

    pk = snap.get("packets", {})
    radio = pk.get("radio", {})
    foot = Text(f"radio: {radio.get('delivered', 0)} delivered / {radio.get('sent', 0)} sent, "
                f"{radio.get('dropped', 0)} dropped, {radio.get('in_flight', 0)} in flight\n"
                f"bearings: {pk.get('bearings_fused', 0)} fused / {pk.get('bearings_received', 0)} received   "
                f"routed to ground stations: {pk.get('forwarded', 0)}", style="dim")
    return Group(head, targets, uavs, links, foot)


def run_live(addr: tuple[str, int], *, interval: float = DEFAULT_INTERVAL_S, timeout: float = DEFAULT_TIMEOUT_S,
             console: Any = None, max_frames: int | None = None, json_lines: bool = False) -> int:
    """Poll the gcs at ``addr`` every ``interval`` seconds and show it live (or print JSON lines).

    Returns the exit code: 2 when the gcs never answered within ``timeout``
    (one line on stderr naming the address), 0 on Ctrl-C, after
    ``max_frames`` snapshots, or once the gcs has stopped answering for
    ``timeout`` seconds (the mission ended: the last view stays on screen).
    """
    from rich.console import Console
    from rich.live import Live

    console = console if console is not None else Console()
    source = f"{addr[0]}:{addr[1]}"
    with _client_socket() as sock:
        try:
            snap = _ask(sock, addr, timeout)
        except MonitorUnavailable as exc:
            print(f"cotrack monitor: error: {exc}", file=sys.stderr)
            return EXIT_NO_GCS
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED
        frames = 1
        last_answer = time.monotonic()
        live = None
        try:  # from the first snapshot on, Ctrl-C anywhere is the way out (130)
            if json_lines:
                print(json.dumps(snap), flush=True)
            else:
                live = Live(render(snap, source=source), console=console,
                            refresh_per_second=max(4.0, 2.0 / interval), transient=False)
                live.start()
            t_next = time.monotonic() + interval  # the next snapshot an interval after the first, not at once
            while max_frames is None or frames < max_frames:
                time.sleep(max(0.0, t_next - time.monotonic()))
                t_next = time.monotonic() + interval
                try:
                    snap = _ask(sock, addr, max(interval, 1e-3), retry_s=interval)
                    last_answer = time.monotonic()
                    frames += 1
                    if json_lines:
                        print(json.dumps(snap), flush=True)
                except MonitorUnavailable:
                    stale = time.monotonic() - last_answer
                    if stale > timeout:
                        if live is not None:
                            live.update(render(snap, source=source, stale_s=stale))
                            live.stop()
                            live = None
                        done = snap.get("t") is not None and snap.get("duration_s") is not None and \
                            snap["t"] >= snap["duration_s"] - 0.5
                        print(f"cotrack monitor: the gcs at {source} stopped answering "
                              f"(last mission time {snap.get('t')} s{', mission complete' if done else ''})",
                              file=sys.stderr)
                        return EXIT_OK
                if live is not None:
                    live.update(render(snap, source=source, stale_s=time.monotonic() - last_answer))
        except KeyboardInterrupt:  # the way out of the live view; 130 as every command's Ctrl-C
            return EXIT_INTERRUPTED
        finally:
            if live is not None:
                live.stop()
    return EXIT_OK


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------


def _default_connect() -> str:
    from cotrack import service as svc

    return f"127.0.0.1:{svc.DEFAULT_BASE_PORT + svc.MONITOR_OFFSET}"


def _add_arguments(p: argparse.ArgumentParser) -> None:
    from cotrack import service as svc

    where = p.add_mutually_exclusive_group()
    where.add_argument("--connect", metavar="HOST:PORT", default=None,
                       help=f"the gcs's monitor port (default {_default_connect()}: base port "
                            f"{svc.DEFAULT_BASE_PORT} + {svc.MONITOR_OFFSET})")
    where.add_argument("--base-port", type=int, metavar="B",
                       help=f"the SITL's base port: connect to 127.0.0.1:B+{svc.MONITOR_OFFSET}")
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--json", action="store_true",
                   help="print JSON instead of the live view (with --once: one object; else one line per snapshot)")
    p.add_argument("--interval", type=positive_float, default=DEFAULT_INTERVAL_S, metavar="S",
                   help=f"seconds between snapshots (default {DEFAULT_INTERVAL_S:g}: twice a second)")
    p.add_argument("--timeout", type=positive_float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help=f"seconds to wait for the gcs before giving up (exit 2; default {DEFAULT_TIMEOUT_S:g})")


_DESCRIPTION = ("Show a running mission live: the ground station's fused target estimates and their "
                "uncertainty (and error, when the simulator's truth feed is on), each UAV's position, roll, "
                "mode, cluster and w2, its link probability and relay path to the ground station, and the "
                "packet counters, from the gcs's monitor port (UDP, B+99 of the SITL port plan).")


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m gcs.monitor`` (the options of ``cotrack monitor``)."""
    p = argparse.ArgumentParser(prog="python -m gcs.monitor", description=_DESCRIPTION)
    _add_arguments(p)
    return p


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``monitor`` subcommand to the ``cotrack`` CLI (``subparsers`` from ``add_subparsers``)."""
    p = subparsers.add_parser("monitor", help="live view of a running SITL mission (the gcs's monitor port)",
                              description=_DESCRIPTION)
    _add_arguments(p)
    p.set_defaults(func=cmd_monitor)
    return p


def cmd_monitor(args: argparse.Namespace) -> int:
    """Run ``cotrack monitor`` from parsed arguments; returns the exit code."""
    from cotrack import service as svc

    prog = "cotrack monitor"
    try:
        if args.base_port is not None:
            if not 1 <= args.base_port <= 65535 - svc.MONITOR_OFFSET:
                raise ValueError(f"--base-port must be in 1..{65535 - svc.MONITOR_OFFSET} (got {args.base_port})")
            addr = ("127.0.0.1", args.base_port + svc.MONITOR_OFFSET)
        else:
            addr = svc.parse_hostport(args.connect or _default_connect())
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_NO_GCS
    if args.once:
        try:
            snap = request_snapshot(addr, args.timeout)
        except MonitorUnavailable as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return EXIT_NO_GCS
        if args.json:
            print(json.dumps(snap, indent=2))
        else:
            from rich.console import Console

            Console().print(render(snap, source=f"{addr[0]}:{addr[1]}"))
        return EXIT_OK
    return run_live(addr, interval=args.interval, timeout=args.timeout, json_lines=args.json)


def main(argv: Sequence[str] | None = None) -> int:
    return cmd_monitor(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
