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
  first packet or query after it), not once per packet; with a lossless
  channel (every ``P = 1``) only when a node is positioned for the first time.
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
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Hashable, NamedTuple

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


class _Fanout(NamedTuple):
    """One cached fan-out (a source to its recipients) at the current positions."""

    paths: list[list[int]]                  # node-index path per recipient ([] unreachable)
    n_hops: list[int]                       # hops per recipient
    shape: tuple[int, int]                  # (K, H): recipients, longest path's hops (>= 1)
    q_rows: list[list[float]]               # (K, H) hop probabilities, padded with 1
    flow_keys: list[tuple[Node, Node]]      # (source, recipient) labels
    link_keys: list[list[tuple[Node, Node]]]  # directed link labels along each path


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
        self._known_nodes: list[int] = []
        self._known_pos: dict[int, int] = {}
        self._cost: list[list[float]] = []
        self._hop_rows: list[list[float]] = []
        self._pair_paths: dict[int, dict[int, list[int]]] = {}
        self._fanout_cache: dict[tuple[int, tuple[int, ...]], _Fanout] = {}
        #: Number of times the routes were recomputed (once per position update at most).
        self.route_computations = 0
        self.link_counts: dict[tuple[Node, Node], LinkCounter] = {}
        self.flow_counts: dict[tuple[int, Node], FlowCounter] = {}
        # (t_due, seq, t_sent, source, recipient, msg, hops): a heap on arrival time, then seq.
        self._queue: list[tuple[Any, ...]] = []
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
            q = np.asarray(p, dtype=float).reshape(3).tolist()
            if not (math.isfinite(q[0]) and math.isfinite(q[1]) and math.isfinite(q[2])):
                raise ValueError(f"non-finite position for UAV {uav}: {q}")
            old = self._pos[i].tolist()
            if q != old:
                # With a lossless channel every link has P = 1 whatever the
                # distances, so the routes change only when a node joins.
                if not self.cfg.lossless or math.isnan(old[0]):
                    changed = True
                self._pos[i] = q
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
        # Costs in the known nodes' index space, one value per undirected
        # edge (the upper triangle's), inf for a missing edge.
        pmat = channel.link_matrix(sub, self.cfg)
        il = channel.lower_triangle(len(known))
        pmat[il] = pmat.T[il]
        with np.errstate(divide="ignore"):
            cost = np.where(pmat > 0.0, np.maximum(-np.log(pmat), 0.0), np.inf)
        nodes = known.tolist()
        self._known_nodes = nodes
        self._known_pos = {node: k for k, node in enumerate(nodes)}
        self._cost = cost.tolist()
        # Hop probabilities between node indices (eq 30), for the fan-outs:
        # the same numbers channel.hop_probabilities gives for each hop.
        n_lab = len(self.labels)
        rows = [[math.nan] * n_lab for _ in range(n_lab)]
        for k, row in zip(nodes, pmat.tolist()):
            for j, v in zip(nodes, row):
                rows[k][j] = v
        self._hop_rows = rows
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
        routes = self._pair_paths.get(src)
        if routes is None:
            k = self._known_pos.get(src)
            if k is None:  # not positioned: not in the network
                return []
            nodes = self._known_nodes
            _, sub_routes = channel.dijkstra_dense(self._cost, k)
            routes = {nodes[j]: [nodes[h] for h in path] for j, path in sub_routes.items()}
            self._pair_paths[src] = routes
        return list(routes.get(dst, []))

    def _fanout(self, src: int, dests: tuple[int, ...]) -> _Fanout:
        """Paths, hop counts, per-hop probabilities ``(K, H)`` (padded with 1) and counter keys of one fan-out.

        Cached until the positions change: every UAV broadcasts each frame
        to the same recipients.
        """
        self._ensure_routes()
        key = (src, dests)
        hit = self._fanout_cache.get(key)
        if hit is not None:
            return hit
        paths = [self._path_indices(src, d) for d in dests]
        n_hops = [max(len(p) - 1, 0) for p in paths]
        width = max(1, max(n_hops, default=0))
        # A hop that always succeeds pads the shorter paths.
        hop_p = self._hop_rows
        q_rows = [[hop_p[p[h]][p[h + 1]] for h in range(len(p) - 1)] + [1.0] * (width - max(len(p) - 1, 0))
                  for p in paths]
        labels = self.labels
        src_label = labels[src]
        hit = _Fanout(paths, n_hops, (len(dests), width), q_rows,
                      [(src_label, labels[d]) for d in dests],
                      [[(labels[p[h]], labels[p[h + 1]]) for h in range(len(p) - 1)] for p in paths])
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
        fan = self._fanout(src, tuple(dests))
        shape = fan.shape
        # The draws of channel.sample_deliveries (one uniform per hop, padding
        # included) and of truncated_normal, in that order, on plain floats:
        # numpy's per-call overhead dominated this per-packet path.
        u = self.rng.random(shape).tolist()
        lat = truncated_normal(self.cfg.latency_s, self.cfg.jitter_s, shape, self.rng).tolist()
        t_sent = float(now)
        labels = self.labels
        src_label = labels[src]
        flows, links, n_hops, q_rows = self.flow_counts, self.link_counts, fan.n_hops, fan.q_rows
        put = 0
        for k, d in enumerate(dests):
            flow = flows.get(fan.flow_keys[k])
            if flow is None:
                flow = flows[fan.flow_keys[k]] = FlowCounter()
            flow.sent += 1
            hops = n_hops[k]
            if hops == 0:  # no route (an unpositioned node): lost at the source
                flow.dropped += 1
                continue
            u_k, q_k = u[k], q_rows[k]
            # Index of the first hop whose uniform fails it (u >= P), as sample_deliveries.
            lost_at = next((h for h in range(len(q_k)) if u_k[h] >= q_k[h]), -1)
            n_tx = hops if lost_at < 0 else lost_at + 1
            link_keys = fan.link_keys[k]
            for h in range(n_tx):
                link = links.get(link_keys[h])
                if link is None:
                    link = links[link_keys[h]] = LinkCounter()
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
            lat_k = lat[k]
            total = lat_k[0]
            for h in range(1, hops):  # the hops' latencies summed in order (padding adds 0)
                total += lat_k[h]
            # A plain tuple in the queue; release() builds the Delivery.
            heapq.heappush(self._queue, (t_sent + total, seq, t_sent, src_label, labels[d], msg, hops))
            put += 1
        return put

    def release(self, now: float) -> list[Delivery]:
        """Pop every packet due at or before ``now``, in arrival order."""
        return [Delivery(t_sent, t_due, source, recipient, msg, hops, seq)
                for t_due, seq, t_sent, source, recipient, msg, hops in self._pop_due(now)]

    def deliveries(self, now: float) -> list[tuple[Node, Any]]:
        """``(recipient, msg)`` of every packet due by ``now``; recipient is a UAV id or :data:`STATION`."""
        return [(item[4], item[5]) for item in self._pop_due(now)]

    def _pop_due(self, now: float) -> list[tuple[Any, ...]]:
        """Queue entries due by ``now`` in arrival order, counted as delivered."""
        out = []
        queue, flows = self._queue, self.flow_counts
        while queue and queue[0][0] <= now:
            item = heapq.heappop(queue)
            flow = flows[(item[3], item[4])]
            flow.in_flight -= 1
            flow.delivered += 1
            out.append(item)
        return out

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

