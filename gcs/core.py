"""The ground-station service core: radio emulation plus station (sans-I/O).

:class:`GcsCore` follows the :class:`cotrack.nodes.Core` contract: it is
driven by decoded MAVLink messages and simulated time and returns
:class:`~cotrack.nodes.Outgoing` messages; it never does I/O and never
raises on bad input.

What it does with each message (``handle``):

=====================================  =======================================
from                                   action
=====================================  =======================================
vehicle ``n`` (system id 1..N),        the truth feed: the radio's position of
component ``codec.SIM_COMPID`` (25),   UAV ``n`` (thesis eq 30's distances),
LOCAL_POSITION_NED                     never forwarded
vehicle ``n``, other telemetry         forwarded to ``ground`` unchanged
(its own LOCAL_POSITION_NED too)
COTRACK_TARGET_TRUTH from the          the station's truth (metrics only); from
simulator (``codec.SIM_SYSID``, 210)   any other system refused
                                       (``truth_from_unknown_source``)
agent ``n`` (system id 100 + n)        :meth:`Radio.send`: to the other agents
                                       and the station, lossy and delayed (a
                                       COTRACK_TARGET_ESTIMATE to the station
                                       only: a report, which no agent fuses);
                                       a COTRACK_TARGET_ESTIMATE or
                                       COTRACK_PLAN is also recorded by the
                                       station's metric tap at its source
anything else                          ignored, counted in :attr:`rejected`
=====================================  =======================================

An agent's message with a ``target_system`` field naming one node (an agent,
a vehicle or the ground station) goes to that node only; otherwise it is
broadcast. A relayed message keeps its sender's MAVLink header, so the
receivers see who sent it.

``tick(now)`` releases the radio's due packets (``agent:M`` outgoings, or
:meth:`Station.deliver`), advances the station, samples the link state at
every new truth-feed time, and sends ``ground`` (the monitor) one
COTRACK_LINK_STATUS per UAV and the station's COTRACK_TARGET_ESTIMATE per
target at 1 Hz, stamped with the ground station's ids.

The truth feed and the vehicle's LOCAL_POSITION_NED telemetry are the same
message from the same system: the component tells them apart
(:func:`is_truth_position`). The telemetry copy is forwarded like the
vehicle's other telemetry and never places the radio: at the telemetry rate
and under a ground station's SET_MESSAGE_INTERVAL it would change the
radio's link sampling, which follows the truth feed (the camera rate, as
in-process). A non-finite position is refused whichever copy it is.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from cotrack import nodes
from cotrack.config import Scenario
from cotrack.mavlink import codec
from cotrack.nodes import Outgoing

from .radio import STATION, Radio
from .station import Station

__all__ = ["GcsCore", "STATUS_PERIOD_S", "TAPPED_TYPES", "is_truth_position"]

#: Period of the COTRACK_LINK_STATUS and station estimate reports to ``ground`` [s].
STATUS_PERIOD_S = 1.0

#: Agent messages the station records at their source (metrics tap) besides relaying them.
TAPPED_TYPES = frozenset({"COTRACK_TARGET_ESTIMATE", "COTRACK_PLAN"})

_ESTIMATE_FLAGS = 1 | 8  # COTRACK_ESTIMATE_FLAGS_INITIALISED | _GROUND_STATION


def is_truth_position(msg: Any) -> bool:
    """Whether ``msg`` is the truth feed's position of a vehicle, not the vehicle's own telemetry.

    Both are LOCAL_POSITION_NED from the vehicle's system id; the simulator
    stamps the truth feed with its own component (``codec.SIM_COMPID``), the
    telemetry with the autopilot's (``codec.VEHICLE_COMPID``).
    """
    return msg.get_type() == "LOCAL_POSITION_NED" and int(msg.get_srcComponent()) == codec.SIM_COMPID


class GcsCore:
    """Radio emulation and ground station behind the :class:`cotrack.nodes.Core` contract.

    Parameters
    ----------
    scenario : Scenario
    initial : cotrack.worldgen.Initial, optional
        Default ``worldgen.initial_conditions(scenario)`` (the same in every process).
    rng : numpy.random.Generator, optional
        The radio's stream; default ``worldgen.rng_streams(mission.seed)["radio"]``.
    record : bool
        Keep the station estimator's trace.

    Attributes
    ----------
    radio : Radio
    station : Station
    rejected : collections.Counter
        Ignored input by reason: ``malformed`` (not a MAVLink message or a
        field that cannot be read), ``bad_data``, ``unknown_source``,
        ``unknown_uav``, ``bad_position``, ``internal`` (a bug caught so the
        service keeps running).
    """

    def __init__(self, scenario: Scenario, initial: Any = None,
                 rng: np.random.Generator | None = None, *, record: bool = False) -> None:
        if initial is None or rng is None:
            from cotrack import worldgen

            if initial is None:
                initial = worldgen.initial_conditions(scenario)
            if rng is None:
                rng = worldgen.rng_streams(scenario.mission.seed)["radio"]
        self.scenario = scenario
        self.uav_ids = tuple(int(u) for u in np.asarray(initial.uav_ids).reshape(-1))
        self.radio = Radio(scenario, self.uav_ids, rng)
        self.station = Station(scenario, initial, record=record)
        self.initial = initial
        self.rejected: Counter[str] = Counter()
        self.forwarded = 0
        self._uav_set = frozenset(self.uav_ids)
        self._dialect = None
        self._next_status = 0.0
        self._last_link_sample: float | None = None
        self._time = 0.0

    # ------------------------------------------------------------- handle

    def handle(self, msg: Any, now: float) -> list[Outgoing]:
        """React to a decoded MAVLink message (see the module table); never raises."""
        try:
            return self._handle(msg, float(now))
        except (TypeError, ValueError, AttributeError, KeyError, IndexError, OverflowError):
            self.rejected["malformed"] += 1
        except Exception:  # noqa: BLE001 - a service must survive any input
            self.rejected["internal"] += 1
        return []

    def _handle(self, msg: Any, now: float) -> list[Outgoing]:
        kind = msg.get_type()
        src = int(msg.get_srcSystem())
        if kind in ("BAD_DATA", "UNKNOWN") or kind.startswith("UNKNOWN_"):
            self.rejected["bad_data"] += 1
            return []
        if kind == "COTRACK_TARGET_TRUTH":
            # The score of the mission: only the simulator's word counts (one forged frame from
            # anywhere else made a good mission a failure at t = 9.2e12 s; QA, session 12).
            if src != codec.SIM_SYSID:
                self.rejected["truth_from_unknown_source"] += 1
            elif not self.station.observe(msg, now):
                self.rejected["malformed"] += 1
            return []
        if 1 <= src <= codec.MAX_UAVS:
            return self._from_vehicle(msg, kind, src, now)
        if 101 <= src <= 100 + codec.MAX_UAVS:
            return self._from_agent(msg, kind, src - 100, now)
        self.rejected["unknown_source"] += 1
        return []

    def _from_vehicle(self, msg: Any, kind: str, n: int, now: float) -> list[Outgoing]:
        if n not in self._uav_set:
            self.rejected["unknown_uav"] += 1
            return []
        if kind == "LOCAL_POSITION_NED":
            p = (float(msg.x), float(msg.y), float(msg.z))
            if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
                self.rejected["bad_position"] += 1
                return []
            if is_truth_position(msg):
                self.radio.update_positions(now, {n: p})
                return []
        self.forwarded += 1
        return [Outgoing(nodes.GROUND, msg)]

    def _from_agent(self, msg: Any, kind: str, n: int, now: float) -> list[Outgoing]:
        if n not in self._uav_set:
            self.rejected["unknown_uav"] += 1
            return []
        if kind in TAPPED_TYPES:
            self.station.observe(msg, now)
        self.radio.send(msg, now, n, recipients=self._recipients(msg, n))
        return []

    def _recipients(self, msg: Any, n: int) -> list[Any] | None:
        """One node when the message names a ``target_system``, else ``None`` (broadcast).

        An agent's COTRACK_TARGET_ESTIMATE is its report to the ground
        station (the agents fuse each other's bearings, never each other's
        estimates), so it goes to the station only, like a unicast on a
        mesh radio: broadcast, it was 40 % of what each agent received and
        discarded.
        """
        if msg.get_type() == "COTRACK_TARGET_ESTIMATE":
            return [STATION]
        target = getattr(msg, "target_system", 0)
        try:
            target = int(target)
        except (TypeError, ValueError):
            return None
        if target == 0:
            return None
        if target == codec.GCS_SYSID:
            return [STATION]
        try:
            m = codec.uav_number(target)
        except ValueError:
            return None
        return [m] if m in self._uav_set and m != n else None

    # --------------------------------------------------------------- tick

    def tick(self, now: float) -> list[Outgoing]:
        """Release due packets, advance the station, report to ``ground`` at 1 Hz; never raises."""
        try:
            return self._tick(float(now))
        except Exception:  # noqa: BLE001
            self.rejected["internal"] += 1
            return []

    def _tick(self, now: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        self._time = now
        for recipient, msg in self.radio.deliveries(now):
            if recipient == STATION:
                self.station.deliver(msg, now)
            else:
                out.append(Outgoing(nodes.agent(int(recipient)), msg))
        self.station.tick(now)
        self.station.update_delivery_ratios(self.radio.delivery_ratios())
        t_pos = self.radio.positions_time
        if t_pos is not None and t_pos != self._last_link_sample:
            self._last_link_sample = t_pos
            self.station.record_links(t_pos, self.radio.link_probabilities(), self.radio.delivery_ratios())
        if now >= self._next_status - 1e-9:
            self._next_status = now + STATUS_PERIOD_S
            out.extend(self._reports(now))
        return out

    def _mav(self) -> Any:
        if self._dialect is None:
            from cotrack.mavlink.dialect import load_dialect

            self._dialect = load_dialect()
        return self._dialect

    def _reports(self, now: float) -> list[Outgoing]:
        """COTRACK_LINK_STATUS per UAV and the station's estimate per target, for the monitor."""
        d = self._mav()
        usec = int(round(now * 1e6))
        out = []
        for u in self.uav_ids:
            path = self.radio.path_to_station(u)[1:]
            ids = [codec.GCS_SYSID if p == STATION else codec.VEHICLE_SYSID(int(p)) for p in path]
            c = self.radio.station_counts(u)
            ratio = self.radio.delivery_ratio(u)
            msg = codec.link_status_message(
                d, usec, codec.VEHICLE_SYSID(u), self.radio.link_probability(u),
                math.nan if ratio is None else ratio,  # NaN: nothing sent yet
                ids[: codec.MAX_PATH], c.sent, c.delivered, c.dropped)
            out.append(Outgoing(nodes.GROUND, nodes.stamp(msg, codec.GCS_SYSID, codec.GCS_COMPID)))
        try:
            estimates = self.station.estimate(now)
        except ValueError:  # ``now`` older than the filter's kept history (a clock jump back)
            self.rejected["estimate_error"] += 1
            estimates = {}
        for tid, (x, P) in estimates.items():
            msg = codec.estimate_message(d, usec, codec.GCS_SYSID, tid, x, P, _ESTIMATE_FLAGS)
            out.append(Outgoing(nodes.GROUND, nodes.stamp(msg, codec.GCS_SYSID, codec.GCS_COMPID)))
        return out

    # ------------------------------------------------------------ results

    def figure_data(self, uav_ne: np.ndarray, target_ne: np.ndarray, title: str, *,
                    w2: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                    t_final: float | None = None) -> dict[str, Any]:
        """The trace dictionary of :func:`missions.figures.write_all`, from the station's records.

        Parameters
        ----------
        uav_ne, target_ne : ndarray, shape (K, U, 2) and (K, T, 2)
            True tracks (the caller's: the simulator's state in-process, the
            truth feed in the SITL).
        title : str
        w2 : dict, optional
            ``{uav_id: (t, w2)}`` of the plans (thesis Figure 15); default the
            plans the station recorded.
        t_final : float, optional
            Time of the final estimates drawn with their ellipses; default the
            last sample's.
        """
        s, ts = self.scenario, self.station.time_series()
        if w2 is None:
            w2 = {int(u): (np.asarray(p["t"]), np.asarray(p["w2"])) for u, p in ts["plans"].items() if len(p["t"])}
        if t_final is None:
            t_final = ts["t"][-1] if len(ts["t"]) else 0.0
        city = self.initial.city
        tids = [int(t) for t in self.initial.target_ids]
        uav_ids = list(self.uav_ids)
        final = self.station.estimate(t_final)
        est_ne = np.array([[final[t][0][0], final[t][0][2]] if t in final else [np.nan, np.nan] for t in tids])
        est_cov = np.array([final[t][1][np.ix_([0, 2], [0, 2])] if t in final else np.full((2, 2), np.nan)
                            for t in tids])
        # relay paths as indices: 0 the station, k the k-th UAV
        paths = [[0 if lab == "station" else uav_ids.index(int(lab)) + 1 for lab in self.radio.path_to_station(u)]
                 for u in uav_ids]
        # The link series has its own sample times (the truth's are none without targets).
        link_t, link_p = ts["link_t"], ts["link_probability"]
        if not len(link_p):
            link_t, link_p = np.zeros(1), np.full((1, len(uav_ids)), np.nan)
        return {
            "buildings": city.buildings, "road_spacing_m": city.road_spacing_m, "size_m": city.size_m,
            "uav_ne": uav_ne, "target_ne": target_ne, "final_est_ne": est_ne, "final_est_cov": est_cov,
            "ground_station_ne": np.array(s.ground_station.position_m), "relay_paths": paths, "title": title,
            "t": ts["t"], "uncertainty": ts["uncertainty_m"], "threshold_m": s.mission.failure_uncertainty_m,
            "target_ids": tids, "uncertainty_definition": self.station.summary()["uncertainty_definition"],
            "link_t": link_t, "link_p": link_p, "uav_ids": uav_ids, "fim_t": ts["fim_t"], "fim_cum": ts["fim_trace_cumulative"],
            "w2": w2,
        }

    def rejections(self) -> dict[str, int]:
        """Everything the gcs refused: this core's counters, the station's (``station:``) and its
        filter's (``filter:``)."""
        return nodes.merge_rejections(self.rejected, station=self.station.rejected,
                                      filter=self.station.estimator.rejected)

    def summary(self) -> dict[str, Any]:
        """The station's mission summary plus the radio's counters and this core's rejections."""
        s = self.station.summary()
        s["radio"] = self.radio.counters()
        s["gcs_rejected"] = {k: int(v) for k, v in sorted(self.rejected.items())}
        return s
