"""Lossy multi-hop relay radio emulation (thesis eqs 28-33).

Every packet between two UAVs, or between a UAV and the ground station,
passes through a :class:`Radio`. The radio knows the true positions of the
nodes (the simulator's truth feed), routes each packet along the most
probable path (eq 33: Dijkstra on the edge cost ``-ln P``), and delivers it
hop by hop, each hop succeeding independently with the link's probability
``P(d)`` (eqs 30-31) after a per-hop latency with jitter.

Model (the implementer's choices on the thesis' open points)
-------------------------------------------------------------
* Nodes: the ground station is node 0, at ``ground_station.position_m`` and
  ``down = -ground_station.altitude_m``; the UAVs follow in the order given.
  A UAV whose position has not arrived yet is not part of the network: it
  can neither send nor relay (its packets are counted as dropped at the
  source, ``no_route``).
* Routing: source routing on the positions known when the packet is sent.
  The UAV-to-ground tree comes from :func:`cotrack.channel.best_paths`; a
  UAV-to-UAV packet follows the Dijkstra path between the two UAVs on the
  same ``-ln P`` costs, over the whole network (the ground station may
  relay, as a MAVLink router would).
* Broadcast: a packet is delivered to each recipient along that recipient's
  own best path, with independent hop draws per recipient (eq 31 applied per
  path; a radio broadcast's shared first hop is not modelled).
* Timing: each hop takes ``latency_s`` plus Gaussian jitter of std
  ``jitter_s``, truncated at 0 (redrawn while negative), so packets to the
  same recipient can overtake one another. The hop outcomes are drawn when
  the packet is sent, with the positions of that moment: during a 20 ms
  hop a UAV moves 0.3 m, far below any distance the channel resolves.
* Routes are computed at most once per position update (lazily, on the
  first packet or query after it), not once per packet.
* ``channel.lossless``: every hop succeeds (still with latency).

Counters
--------
Per directed link ``i -> j`` (node labels): ``sent``, ``delivered``,
``dropped`` hop transmissions, with ``sent == delivered + dropped``. Per
flow ``(source, recipient)``: ``sent``, ``delivered``, ``dropped``,
``in_flight``, with ``sent == delivered + dropped + in_flight``. A packet
lost at hop ``k`` never transmits hops after ``k``.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Hashable

import networkx as nx
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack import channel
from cotrack.config import Scenario

__all__ = ["STATION", "LinkCounter", "FlowCounter", "Delivery", "Radio", "truncated_normal"]

#: Label of the ground-station node (recipient name in :meth:`Radio.deliveries`).
STATION = "station"

Node = Hashable  # a UAV id (int) or STATION


@dataclass(slots=True)
class LinkCounter:
    """Hop transmissions over one directed link: ``sent == delivered + dropped``."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0


@dataclass(slots=True)
class FlowCounter:
    """Packets from one source to one recipient: ``sent == delivered + dropped + in_flight``."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    in_flight: int = 0


@dataclass(frozen=True, slots=True)
class Delivery:
    """A packet released to its recipient.

    Attributes
    ----------
    t_sent, t_due : float
        Simulated send time and arrival time (``t_due >= t_sent``).
    source : int
        UAV id of the sender.
    recipient : int or str
        UAV id or :data:`STATION`.
    msg : Any
        The message object, unchanged.
    hops : int
        Number of hops it travelled.
    seq : int
        Radio-wide packet number (unique per source/recipient copy).
    """

    t_sent: float
    t_due: float
    source: int
    recipient: Node
    msg: Any
    hops: int
    seq: int


def truncated_normal(mean: float, std: float, shape: tuple[int, ...],
                     rng: np.random.Generator) -> NDArray[np.float64]:
    """Normal samples truncated to ``>= 0`` by redrawing the negative ones.

    Parameters
    ----------
    mean, std : float
        Mean and standard deviation of the untruncated normal; ``std == 0``
        gives ``max(mean, 0)`` everywhere without drawing.
    shape : tuple of int
    rng : numpy.random.Generator

    Returns
    -------
    ndarray
        Samples, all ``>= 0``.
    """
    if std <= 0.0:
        return np.full(shape, max(mean, 0.0))
    x = rng.normal(mean, std, shape)
    bad = x < 0.0
    # Acceptance is >= 1/2 whenever mean >= 0 (the config's range), so this
    # loop ends after a handful of rounds.
    while bad.any():
        x[bad] = rng.normal(mean, std, int(bad.sum()))
        bad = x < 0.0
    return x


class Radio:
    """Multi-hop packet-erasure radio between the UAVs and the ground station.

    Parameters
    ----------
    scenario : Scenario
        Uses ``channel`` (eq 30 constants, ``lossless``, ``latency_s``,
        ``jitter_s``) and ``ground_station`` (position of node 0).
    uav_ids : sequence of int
        UAV ids (1-based vehicle numbers); node ``k + 1`` is ``uav_ids[k]``.
    rng : numpy.random.Generator
        The radio's stream (``worldgen.rng_streams(seed)["radio"]``): hop
        outcomes and latencies.
    """

    def __init__(self, scenario: Scenario, uav_ids: Sequence[int], rng: np.random.Generator) -> None:
        ids = [int(u) for u in uav_ids]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate UAV ids: {ids}")
        self.cfg = scenario.channel
        self.rng = rng
        self.uav_ids: tuple[int, ...] = tuple(ids)
        self.labels: tuple[Node, ...] = (STATION, *ids)
        self._index: dict[Node, int] = {lab: i for i, lab in enumerate(self.labels)}
        gn, ge = scenario.ground_station.position_m
        self._pos = np.full((len(self.labels), 3), np.nan)
        self._pos[0] = [gn, ge, -scenario.ground_station.altitude_m]
        self.positions_time: float | None = None
        self._routes_valid = False
        self._gs_prob = np.zeros(len(self.labels))
        self._gs_paths: list[list[int]] = [[] for _ in self.labels]
        self._graph: nx.Graph | None = None
        self._pair_paths: dict[int, dict[int, list[int]]] = {}
        self._fanout_cache: dict[tuple[int, tuple[int, ...]], tuple[Any, Any, Any]] = {}
        #: Number of times the routes were recomputed (once per position update at most).
        self.route_computations = 0
        self.link_counts: dict[tuple[Node, Node], LinkCounter] = {}
        self.flow_counts: dict[tuple[int, Node], FlowCounter] = {}
        self._queue: list[tuple[float, int, Delivery]] = []
        self._seq = itertools.count()

    # ----------------------------------------------------------- positions

    def update_positions(self, now: float, positions: Mapping[int, ArrayLike]) -> None:
        """Set true UAV positions (NED metres) from the truth feed.

        Parameters
        ----------
        now : float
            Simulated time of the positions.
        positions : mapping of int to array_like (3,)
            ``{uav_id: p_ned}``; UAVs not named keep their last position.
            Unknown ids raise ``KeyError``; non-finite positions ``ValueError``.
        """
        changed = False
        for uav, p in positions.items():
            i = None if isinstance(uav, str) else self._index.get(int(uav))
            if not i:  # None (unknown) or 0 (the station is not positioned by the feed)
                raise KeyError(f"not a UAV id: {uav!r}")
            q = np.asarray(p, dtype=float).reshape(3)
            if not np.all(np.isfinite(q)):
                raise ValueError(f"non-finite position for UAV {uav}: {q}")
            if not np.array_equal(q, self._pos[i]):
                self._pos[i] = q
                changed = True
        if self.positions_time is None or now != self.positions_time:
            self.positions_time = float(now)
        if changed:
            self._routes_valid = False

    def position(self, node: Node) -> NDArray[np.float64] | None:
        """Known NED position of a node, ``None`` before its first update."""
        p = self._pos[self._index[node]]
        return None if np.isnan(p).any() else p.copy()

    # ------------------------------------------------------------- routing

    def _known(self) -> NDArray[np.intp]:
        return np.flatnonzero(~np.isnan(self._pos).any(axis=1))

    def _ensure_routes(self) -> None:
        """Recompute the routing of the current positions, at most once per update."""
        if self._routes_valid:
            return
        known = self._known()  # always contains the station, index 0
        sub = self._pos[known]
        # The UAV-to-ground tree: eqs 31-33 via the channel module.
        prob, paths = channel.best_paths(sub, self.cfg, gs_index=0)
        self._gs_prob = np.zeros(len(self.labels))
        self._gs_paths = [[] for _ in self.labels]
        for k, node in enumerate(known):
            self._gs_prob[node] = prob[k]
            self._gs_paths[node] = [int(known[h]) for h in paths[k]]
        # UAV-to-UAV: the same -ln P costs (eq 33) on the same graph; edges
        # whose probability underflows to 0 are left out, as in best_paths.
        pmat = channel.link_matrix(sub, self.cfg)
        graph = nx.Graph()
        graph.add_nodes_from(known.tolist())
        iu, ju = np.triu_indices(len(known), k=1)
        pe = pmat[iu, ju]
        keep = pe > 0.0
        with np.errstate(divide="ignore"):
            cost = -np.log(pe[keep])
        graph.add_weighted_edges_from(
            zip(known[iu[keep]].tolist(), known[ju[keep]].tolist(), np.maximum(cost, 0.0).tolist()))
        self._graph = graph
        self._pair_paths = {}  # per source, filled lazily by _path_indices
        self._fanout_cache = {}
        self._routes_valid = True
        self.route_computations += 1

    def _path_indices(self, src: int, dst: int) -> list[int]:
        """Node-index path ``src -> dst`` (``[]`` when unreachable)."""
        self._ensure_routes()
        if dst == 0:
            return list(self._gs_paths[src])
        if src == 0:
            return list(self._gs_paths[dst][::-1])
        if self._graph is None or src not in self._graph:
            return []
        if src not in self._pair_paths:
            _, routes = nx.single_source_dijkstra(self._graph, src, weight="weight")
            self._pair_paths[src] = routes
        return list(self._pair_paths[src].get(dst, []))

    def _fanout(self, src: int, dests: tuple[int, ...]) -> tuple[list[list[int]], NDArray[np.int64],
                                                                    NDArray[np.float64]]:
        """Paths, hop counts and per-hop probabilities ``(K, H)`` (padded with 1) of one fan-out.

        Cached until the positions change: every UAV broadcasts each frame
        to the same recipients.
        """
        self._ensure_routes()
        key = (src, dests)
        hit = self._fanout_cache.get(key)
        if hit is not None:
            return hit
        paths = [self._path_indices(src, d) for d in dests]
        hops = np.array([max(len(p) - 1, 0) for p in paths], dtype=np.int64)
        width = int(hops.max(initial=0))
        # A hop that always succeeds pads the shorter paths.
        q = np.ones((len(dests), max(width, 1)))
        for k, p in enumerate(paths):
            if len(p) >= 2:
                q[k, : len(p) - 1] = channel.hop_probabilities(p, self._pos, self.cfg)
        q.setflags(write=False)
        hit = (paths, hops, q)
        self._fanout_cache[key] = hit
        return hit

    def path(self, src: Node, dst: Node) -> list[Node]:
        """Current best path between two nodes as labels, ``[]`` when there is none."""
        return [self.labels[i] for i in self._path_indices(self._index[src], self._index[dst])]

    def path_to_station(self, uav: int) -> list[Node]:
        """Current best path of ``uav`` to the ground station (eq 33), ending with :data:`STATION`."""
        return self.path(uav, STATION)

    def link_probability(self, uav: int) -> float:
        """Probability of reaching the ground station over the current best path (eq 31).

        The thesis' probability of successful transmission to the ground
        station (beta_0j of eq 50, Figure 24); 0 before the UAV's first position.
        """
        self._ensure_routes()
        return float(self._gs_prob[self._index[uav]])

    def link_probabilities(self) -> dict[int, float]:
        """:meth:`link_probability` of every UAV."""
        self._ensure_routes()
        return {u: float(self._gs_prob[self._index[u]]) for u in self.uav_ids}

    def hop_probabilities(self, path_labels: Sequence[Node]) -> NDArray[np.float64]:
        """Per-hop probabilities (eq 30) of a label path at the current positions."""
        idx = [self._index[lab] for lab in path_labels]
        return channel.hop_probabilities(idx, self._pos, self.cfg)

    # ------------------------------------------------------------- packets

    def send(self, msg: Any, now: float, src_uav: int,
             recipients: Iterable[Node] | None = None) -> int:
        """Send ``msg`` from UAV ``src_uav`` to every other agent and the station.

        Parameters
        ----------
        msg : Any
            The message object; recipients get this very object.
        now : float
            Simulated send time.
        src_uav : int
            Sending UAV's id (``KeyError`` if unknown).
        recipients : iterable of node labels, optional
            Restrict the broadcast (default: all other UAVs and
            :data:`STATION`); the sender itself is always excluded.

        Returns
        -------
        int
            Number of copies that will be delivered (now in flight).
        """
        src = self._index[int(src_uav)]
        if src == 0:
            raise KeyError("the station does not send through Radio.send")
        if recipients is None:
            dests = [i for i in range(len(self.labels)) if i != src]
        else:
            dests = [self._index[r] for r in recipients]
            dests = list(dict.fromkeys(d for d in dests if d != src))
        if not dests:
            return 0
        paths, hops, q = self._fanout(src, tuple(dests))
        lost = channel.sample_deliveries(q, self.rng).tolist()
        lat = truncated_normal(self.cfg.latency_s, self.cfg.jitter_s, q.shape, self.rng)
        lat[np.arange(q.shape[1])[None, :] >= hops[:, None]] = 0.0
        arrival = (now + lat.sum(axis=1)).tolist()
        n_hops = hops.tolist()
        labels = self.labels
        src_label = labels[src]
        t_sent = float(now)
        put = 0
        # Plain Python ints from here: numpy scalars make this per-recipient loop 3x slower.
        for k, d in enumerate(dests):
            p = paths[k]
            flow = self.flow_counts.setdefault((src_label, labels[d]), FlowCounter())
            flow.sent += 1
            if len(p) < 2:  # no route (an unpositioned node): lost at the source
                flow.dropped += 1
                continue
            lost_at = lost[k]
            n_tx = n_hops[k] if lost_at < 0 else lost_at + 1
            for h in range(n_tx):
                link = self.link_counts.setdefault((labels[p[h]], labels[p[h + 1]]), LinkCounter())
                link.sent += 1
                if h == lost_at:
                    link.dropped += 1
                else:
                    link.delivered += 1
            if lost_at >= 0:
                flow.dropped += 1
                continue
            flow.in_flight += 1
            seq = next(self._seq)
            item = Delivery(t_sent, arrival[k], src_label, labels[d], msg, n_hops[k], seq)
            heapq.heappush(self._queue, (item.t_due, seq, item))
            put += 1
        return put

    def release(self, now: float) -> list[Delivery]:
        """Pop every packet due at or before ``now``, in arrival order."""
        out: list[Delivery] = []
        while self._queue and self._queue[0][0] <= now:
            _, _, item = heapq.heappop(self._queue)
            flow = self.flow_counts[(item.source, item.recipient)]
            flow.in_flight -= 1
            flow.delivered += 1
            out.append(item)
        return out

    def deliveries(self, now: float) -> list[tuple[Node, Any]]:
        """``(recipient, msg)`` of every packet due by ``now``; recipient is a UAV id or :data:`STATION`."""
        return [(d.recipient, d.msg) for d in self.release(now)]

    @property
    def in_flight(self) -> int:
        """Packets scheduled for delivery and not yet released."""
        return len(self._queue)

    # ------------------------------------------------------------ statistics

    def station_counts(self, uav: int) -> FlowCounter:
        """End-to-end counters of ``uav``'s packets to the ground station."""
        return self.flow_counts.get((int(uav), STATION), FlowCounter())

    def delivery_ratio(self, uav: int) -> float | None:
        """Delivered / sent of ``uav``'s packets to the station; ``None`` before any was sent.

        Packets still in flight count as not delivered yet.
        """
        c = self.station_counts(uav)
        return c.delivered / c.sent if c.sent else None

    def delivery_ratios(self) -> dict[int, float | None]:
        """:meth:`delivery_ratio` of every UAV."""
        return {u: self.delivery_ratio(u) for u in self.uav_ids}

    def counters(self) -> dict[str, Any]:
        """JSON-ready copy of the link and flow counters (labels as strings)."""
        def lab(x: Node) -> str:
            return str(x)
        return {
            "links": {f"{lab(a)}->{lab(b)}": {"sent": c.sent, "delivered": c.delivered, "dropped": c.dropped}
                      for (a, b), c in sorted(self.link_counts.items(), key=lambda kv: str(kv[0]))},
            "flows": {f"{lab(a)}->{lab(b)}": {"sent": c.sent, "delivered": c.delivered,
                                             "dropped": c.dropped, "in_flight": c.in_flight}
                      for (a, b), c in sorted(self.flow_counts.items(), key=lambda kv: str(kv[0]))},
        }

