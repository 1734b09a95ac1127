"""Packet-erasure radio channel and most-probable routing (thesis eqs 28-33).

A link between two nodes (UAVs or the ground station) at distance ``d``
delivers a packet with probability (thesis, eq 30, the Rayleigh-fading
outage of eqs 28-29)::

    P(d) = exp(-N gamma d^alpha / (C P_tx)) = exp(-(d / d0)^alpha)

with ``d0 = ChannelConfig.reference_range_m``.  A multi-hop path succeeds
when every hop does, independently (eq 31), so the most probable path to the
ground station (eq 32) is the shortest path under the additive edge cost
``-ln P = (d / d0)^alpha`` (eq 33).

Two routing entry points compute the same probabilities:

* :func:`best_paths` for one set of positions, with the paths themselves
  (Dijkstra with networkx's tie-breaking; the radio calls it once per time step);
* :func:`path_probability_batch` for many sets at once (a min-plus
  Bellman-Ford in numpy over arbitrary leading axes; the planner's beta for
  every candidate and horizon step).

An edge whose probability underflows to 0 (cost beyond ~745) is left out of
:func:`best_paths`' graph, so a node reached only through such edges is
unreachable (probability 0, empty path); in :func:`path_probability_batch`
any path using one costs more than 745 and also comes out with probability 0.
Randomness only through a :class:`numpy.random.Generator` passed in.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cotrack.config import ChannelConfig
from cotrack.files import write_atomic

__all__ = [
    "link_probability",
    "link_matrix",
    "best_paths",
    "dijkstra_dense",
    "path_probability_batch",
    "link_costs",
    "path_costs_each_added",
    "hop_probabilities",
    "sample_delivery",
    "sample_deliveries",
    "plot_link_curve",
    "DISTANCES_OF_INTEREST_M",
]

#: Distances marked on the P(d) figure: 300 m and 500 m (typical relay hops)
#: and 775 m, the ground station at [-275, 250] to the nearest point
#: [500, 250] of the far (north) edge of the 500 m city; 814 m reaches the
#: far corners [500, 0] and [500, 500].
DISTANCES_OF_INTEREST_M: tuple[float, ...] = (300.0, 500.0, 775.0, float(np.hypot(775.0, 250.0)))


def _cost_coefficient(cfg: ChannelConfig) -> float:
    """``k = N gamma / (C P_tx)`` of eq 30, so that ``-ln P = k d^alpha``."""
    return cfg.noise_w * cfg.snr_threshold / (cfg.gain_c * cfg.tx_power_w)


def _sq_dist_to_cost_(d2: NDArray[np.float64], cfg: ChannelConfig,
                      scratch: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """Turn squared distances into edge costs ``-ln P = k d^alpha`` (eqs 30, 33) in place.

    Working from ``d^2`` avoids a square root: ``d^alpha = (d^2)^(alpha/2)``;
    the common exponents skip the slow generic ``pow``.  In place (with an
    optional scratch array of the same shape) because the planner's arrays
    are large enough for allocation to dominate.  Returns ``d2``.
    """
    if cfg.lossless:
        d2.fill(0.0)
        return d2
    alpha = cfg.path_loss_exponent
    if alpha == 3.0:
        root = np.sqrt(d2, out=scratch)
        np.multiply(d2, root, out=d2)
    elif alpha == 4.0:
        np.multiply(d2, d2, out=d2)
    elif alpha != 2.0:
        np.power(d2, 0.5 * alpha, out=d2)
    np.multiply(d2, _cost_coefficient(cfg), out=d2)
    return d2


def _cost_from_sq_dist(d2: NDArray[np.float64], cfg: ChannelConfig) -> NDArray[np.float64]:
    """Edge cost ``-ln P`` (eq 33) from squared distances; ``inf`` where P underflows to 0."""
    w = _sq_dist_to_cost_(np.array(d2, dtype=float), cfg)
    # exp(-w) == 0 in float64 beyond w ~ 745: such an edge can never carry a
    # packet, so it is removed (infinite cost) rather than kept as a zero-probability hop.
    return np.where(np.exp(-w) > 0.0, w, np.inf)


def _sq_dist_matrix(positions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pairwise squared distances ``(..., N, N)`` of ``(..., N, 3)`` positions."""
    diff = positions[..., :, None, :] - positions[..., None, :, :]
    return np.einsum("...k,...k->...", diff, diff)


def _as_positions(positions: ArrayLike) -> NDArray[np.float64]:
    p = np.asarray(positions, dtype=float)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"positions must have shape (..., N, 3), got {p.shape}")
    return p


def link_probability(d: ArrayLike, cfg: ChannelConfig) -> NDArray[np.float64]:
    """Probability that one hop over distance ``d`` delivers a packet (thesis, eq 30).

    Parameters
    ----------
    d : array_like
        Distances in metres, ``>= 0``; any shape.
    cfg : ChannelConfig
        ``noise_w`` (N), ``snr_threshold`` (gamma), ``path_loss_exponent``
        (alpha), ``gain_c`` (C), ``tx_power_w`` (P_tx), ``lossless``.

    Returns
    -------
    ndarray
        ``exp(-N gamma d^alpha / (C P_tx))``, same shape as ``d``; 1 at
        ``d = 0`` and everywhere when ``cfg.lossless``.

    Raises
    ------
    ValueError
        If any distance is negative.
    """
    d = np.asarray(d, dtype=float)
    if np.any(d < 0.0):
        raise ValueError("distances must be >= 0")
    if cfg.lossless:
        return np.ones_like(d)
    return np.exp(-_cost_coefficient(cfg) * np.power(d, cfg.path_loss_exponent))


def link_matrix(positions: ArrayLike, cfg: ChannelConfig) -> NDArray[np.float64]:
    """Pairwise single-hop probabilities (thesis, eq 30).

    Parameters
    ----------
    positions : array_like, shape (..., N, 3)
        Node positions, NED metres.
    cfg : ChannelConfig

    Returns
    -------
    ndarray, shape (..., N, N)
        Symmetric, diagonal 1.
    """
    p = _as_positions(positions)
    return np.exp(-_cost_from_sq_dist(_sq_dist_matrix(p), cfg))


def best_paths(positions: ArrayLike, cfg: ChannelConfig,
               gs_index: int = 0) -> tuple[NDArray[np.float64], list[list[int]]]:
    """Most probable path from every node to the ground station (thesis, eqs 31-33).

    Dijkstra from the ground station on the complete graph with edge weight
    ``-ln P`` (eq 33); edges with ``P = 0`` are left out.  The search is
    :func:`dijkstra_dense`, networkx's algorithm and tie-breaking on the
    dense cost matrix.

    Parameters
    ----------
    positions : array_like, shape (N, 3)
        Node positions, NED metres, the ground station among them.
    cfg : ChannelConfig
    gs_index : int
        Row of the ground station.

    Returns
    -------
    prob : ndarray, shape (N,)
        Delivery probability of the best path of each node (eq 31, the
        product of its hops' probabilities); 1 for the ground station, 0 for
        an unreachable node.
    paths : list of list of int
        ``paths[i]`` lists the node indices from ``i`` to the ground station
        (``paths[gs_index] == [gs_index]``); ``[]`` when unreachable.
    """
    p = _as_positions(positions)
    if p.ndim != 2:
        raise ValueError(f"positions must have shape (N, 3), got {p.shape}")
    n = p.shape[0]
    if not 0 <= gs_index < n:
        raise ValueError(f"gs_index {gs_index} out of range for {n} nodes")
    w = _cost_from_sq_dist(_sq_dist_matrix(p), cfg)
    il = lower_triangle(n)
    w[il] = w.T[il]  # one weight per undirected edge: the upper triangle's
    dist, routes = dijkstra_dense(w.tolist(), gs_index)
    prob = np.zeros(n)
    paths: list[list[int]] = [[] for _ in range(n)]
    for node, cost in dist.items():
        prob[node] = math.exp(-cost)
        paths[node] = routes[node][::-1]  # Dijkstra's paths start at the ground station
    return prob, paths


@functools.lru_cache(maxsize=32)
def lower_triangle(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``numpy.tril_indices(n, k=-1)``, cached (read-only): it costs more than the routing it serves."""
    il = np.tril_indices(n, k=-1)
    for a in il:
        a.setflags(write=False)
    return il


def dijkstra_dense(cost: Sequence[Sequence[float]], source: int,
                   ) -> tuple[dict[int, float], dict[int, list[int]]]:
    """Single-source Dijkstra on a small dense cost matrix (eq 33's shortest paths).

    The same search, arithmetic and tie-breaking as
    ``networkx.single_source_dijkstra`` on the graph with nodes ``0..N-1``
    and an edge ``i - j`` of weight ``cost[i][j]`` for every finite entry
    (``i != j``), edges added in ascending order (so each node's neighbours
    are scanned in ascending index order): a node keeps the first path that
    reaches it with the smallest distance, heap ties go to the node pushed
    first.  On the radio's 2-10 nodes this is ~10x faster than building a
    networkx graph every time step (tested equal to networkx, ties included).

    Parameters
    ----------
    cost : sequence of sequence of float, shape (N, N)
        Non-negative edge costs; ``inf`` (or NaN) where there is no edge;
        the diagonal is ignored.
    source : int

    Returns
    -------
    dist : dict of int to float
        Distance of every reachable node, in the order settled (the source
        first, with distance 0).
    paths : dict of int to list of int
        Node path from ``source`` to each reachable node.
    """
    n = len(cost)
    dist: dict[int, float] = {}
    seen: dict[int, float] = {source: 0}
    pred: dict[int, int] = {}
    counter = itertools.count()
    fringe: list[tuple[float, int, int]] = [(0, next(counter), source)]
    while fringe:
        d_v, _, v = heapq.heappop(fringe)
        if v in dist:
            continue
        dist[v] = d_v
        row = cost[v]
        for u in range(n):
            w = row[u]
            if u == v or not w < math.inf:  # no self loop, no edge
                continue
            if u in dist:
                continue
            vu = d_v + w
            if u not in seen or vu < seen[u]:
                seen[u] = vu
                heapq.heappush(fringe, (vu, next(counter), u))
                pred[u] = v
    paths: dict[int, list[int]] = {source: [source]}
    for v in itertools.islice(dist, 1, None):
        paths[v] = paths[pred[v]] + [v]
    return dist, paths


def path_probability_batch(positions: ArrayLike, cfg: ChannelConfig, gs_index: int = 0) -> NDArray[np.float64]:
    """Best-path delivery probabilities for many node sets at once (thesis, eqs 31-33).

    Max-product closure in log space: Bellman-Ford from the ground station
    with min-plus relaxation ``c_j <- min_k (c_k + w_kj)`` of the costs
    ``w = -ln P``, vectorised over the leading axes, stopping as soon as a
    round changes nothing (at most ``N - 2`` rounds after the direct links).
    Equal to :func:`best_paths`' probabilities.

    Parameters
    ----------
    positions : array_like, shape (..., N, 3)
        Node positions, NED metres (e.g. ``(C, m, N, 3)``: plan candidates,
        horizon steps, UAVs plus the ground station).
    cfg : ChannelConfig
    gs_index : int
        Index of the ground station along the node axis.

    Returns
    -------
    ndarray, shape (..., N)
        Probability of each node's most probable path to the ground station.
    """
    p = _as_positions(positions)
    lead, n = p.shape[:-2], p.shape[-2]
    if not 0 <= gs_index < n:
        raise ValueError(f"gs_index {gs_index} out of range for {n} nodes")
    if cfg.lossless:
        return np.ones(lead + (n,))
    # Batch-last layout (coordinate, node, graph): every numpy inner loop then
    # runs over the B graphs instead of over 3 coordinates or N ~ 6 nodes,
    # which is ~5x faster for the planner's (C, m, 6, 3) arrays.
    q = np.ascontiguousarray(p.reshape(-1, n, 3).transpose(2, 1, 0))  # (3, N, B)
    buf = np.empty((n, n, q.shape[-1]))
    w = np.empty_like(buf)  # squared distances, then costs w[k, j, b]
    np.subtract(q[0, :, None, :], q[0, None, :, :], out=w)
    np.multiply(w, w, out=w)
    for c in (1, 2):
        np.subtract(q[c, :, None, :], q[c, None, :, :], out=buf)
        np.multiply(buf, buf, out=buf)
        np.add(w, buf, out=w)
    # Edges with P underflowing to 0 need no special case here: any path using
    # one costs > 745 and comes out as exp(-cost) = 0, as in best_paths.
    _sq_dist_to_cost_(w, cfg, scratch=buf)
    if not np.isfinite(q).all():
        # A node at an unknown (non-finite) position has no edge, as in best_paths: its NaN costs would
        # otherwise poison every node's minimum. Only then: the check is cheap, a NaN-safe min is not.
        bad = ~np.isfinite(q).all(axis=0)  # (N, B)
        w[bad[:, None, :] | bad[None, :, :]] = np.inf
        idx = np.arange(n)
        w[idx, idx] = 0.0  # staying put costs nothing
    cost = w[gs_index].copy()  # (N, B): the one-hop paths
    new = np.empty_like(cost)
    for _ in range(n - 2):
        # c_j <- min_k (c_k + w_kj); w has a zero diagonal, so k = j keeps the
        # current cost and the relaxation never increases a cost.
        np.add(cost[:, None, :], w, out=buf)
        np.min(buf, axis=0, out=new)
        if np.array_equal(new, cost):
            break
        cost, new = new, cost
    np.negative(cost, out=cost)
    np.exp(cost, out=cost)
    return cost.T.reshape(lead + (n,))


#: Point pairs per block of :func:`link_costs` (its temporary differences: 3 floats a pair).
_LINK_COST_BLOCK = 65536


def link_costs(a: ArrayLike, b: ArrayLike, cfg: ChannelConfig) -> NDArray[np.float64]:
    """Edge costs ``-ln P`` (eqs 30, 33) between every point of ``a`` and every point of ``b``.

    Parameters
    ----------
    a : array_like, shape (M, 3)
    b : array_like, shape (N, 3)
        NED metres.
    cfg : ChannelConfig

    Returns
    -------
    ndarray, shape (M, N)
        ``k d^alpha`` (0 on a lossless radio); ``exp(-cost)`` is eq 30's probability.
    """
    pa, pb = _as_positions(a), _as_positions(b)
    out = np.empty((pa.shape[0], pb.shape[0]))
    rows = max(1, _LINK_COST_BLOCK // max(pb.shape[0], 1))
    for i in range(0, pa.shape[0], rows):  # in blocks: the (M, N, 3) differences of 1,000 points are 24 MB
        diff = pa[i:i + rows, None, :] - pb[None, :, :]
        out[i:i + rows] = np.einsum("mnk,mnk->mn", diff, diff)
    return _sq_dist_to_cost_(out, cfg)


def path_costs_each_added(base_cost: ArrayLike, added_cost: ArrayLike, gs_index: int = 0,
                          rows: slice | None = None) -> NDArray[np.float64]:
    """Best-path costs to the ground station of a graph with each of many candidate nodes added in turn (eq 33).

    Column ``g`` is what a shortest-path search (``best_paths``,
    ``path_probability_batch``) gives the base nodes, as ``-ln P``, on the
    base graph plus candidate ``g``, without a search per candidate: a best
    path visits the added node ``x`` at most once (every hop has ``P <= 1``),
    so it is either a best path of the base graph or ``i ~> k -> x -> l ~>
    gs`` with base best paths around the two hops::

        min( D[i, gs],  min_k (D[i, k] + w(k, x)) + min_l (w(x, l) + D[l, gs]) )

    with ``D`` the all-pairs min-plus closure (Floyd-Warshall) of the base
    costs: ``O(G N^2)`` for ``G`` candidates, against a search of ``O(N^3)``
    each (the relay placement scores every point of its grid this way).

    Parameters
    ----------
    base_cost : array_like, shape (N, N)
        Edge costs ``-ln P`` among the base nodes (symmetric, zero diagonal:
        :func:`link_costs` of the nodes with themselves).
    added_cost : array_like, shape (N, G)
        Edge costs from each base node to each candidate (candidates last:
        the reductions then run over short axes of long rows, ~5x faster).
    gs_index : int
        The ground station's base node.
    rows : slice, optional
        The base nodes whose costs are wanted (default all).

    Returns
    -------
    ndarray, shape (len(rows), G)
        Equal to the search's costs to rounding (the sums are taken in
        another order); ``exp(-cost)`` is the delivery probability (eq 31).
    """
    d = np.array(base_cost, dtype=float)
    wx = np.asarray(added_cost, dtype=float)
    n = d.shape[0]
    if d.shape != (n, n) or wx.ndim != 2 or wx.shape[0] != n:
        raise ValueError(f"base_cost must be (N, N) and added_cost (N, G), got {d.shape} and {wx.shape}")
    if not 0 <= gs_index < n:
        raise ValueError(f"gs_index {gs_index} out of range for {n} nodes")
    for m in range(n):  # Floyd-Warshall, min-plus
        np.minimum(d, d[:, m, None] + d[None, m, :], out=d)
    sel = slice(None) if rows is None else rows
    to_gs = d[:, gs_index]
    x_to_gs = (wx + to_gs[:, None]).min(axis=0)                   # (G,): the candidate's own best path
    via_x = (d[sel, :, None] + wx[None, :, :]).min(axis=1)        # (R, G): min_k D[i, k] + w(k, x)
    return np.minimum(to_gs[sel, None], via_x + x_to_gs[None, :])


def hop_probabilities(path: Sequence[int], positions: ArrayLike, cfg: ChannelConfig) -> NDArray[np.float64]:
    """Per-hop delivery probabilities along a path (thesis, eq 30 for each hop of eq 31).

    Parameters
    ----------
    path : sequence of int
        Node indices, e.g. one of :func:`best_paths`' paths.
    positions : array_like, shape (N, 3)
    cfg : ChannelConfig

    Returns
    -------
    ndarray, shape (len(path) - 1,)
        Probability of hop ``path[h] -> path[h + 1]``; empty for a path of
        fewer than two nodes.
    """
    p = _as_positions(positions)
    idx = np.asarray(path, dtype=int)
    if idx.size < 2:
        return np.zeros(0)
    seg = p[idx[1:]] - p[idx[:-1]]
    return np.exp(-_cost_from_sq_dist(np.einsum("hk,hk->h", seg, seg), cfg))


def sample_deliveries(hop_probs: ArrayLike, rng: np.random.Generator) -> NDArray[np.int64]:
    """Simulate many packets over multi-hop paths (thesis, eq 31: independent hops).

    Parameters
    ----------
    hop_probs : array_like, shape (K, H)
        Per-hop success probabilities of ``K`` packets; shorter paths are
        padded with 1 (a hop that always succeeds).
    rng : numpy.random.Generator

    Returns
    -------
    ndarray of int, shape (K,)
        Index of the hop where each packet was lost, or -1 when delivered.
    """
    q = np.asarray(hop_probs, dtype=float)
    if q.ndim != 2:
        raise ValueError(f"hop_probs must have shape (K, H), got {q.shape}")
    if np.any((q < 0.0) | (q > 1.0)):
        raise ValueError("hop probabilities must lie in [0, 1]")
    # One uniform per hop even after a loss keeps the draw count fixed, so a
    # seeded run is reproducible whatever the outcomes; u in [0, 1) always
    # passes a hop with P = 1 and never one with P = 0.
    lost = rng.random(q.shape) >= q
    if q.shape[1] == 0:
        return np.full(q.shape[0], -1, dtype=np.int64)
    first = np.argmax(lost, axis=1)
    return np.where(lost.any(axis=1), first, -1).astype(np.int64)


def sample_delivery(hop_probs: ArrayLike, rng: np.random.Generator) -> int:
    """Simulate one packet over a multi-hop path (thesis, eq 31).

    Parameters
    ----------
    hop_probs : array_like, shape (H,)
        Success probability of each hop, in path order.
    rng : numpy.random.Generator

    Returns
    -------
    int
        Index of the hop where the packet was lost, or -1 when delivered.
        Draws the same numbers as ``sample_deliveries(hop_probs[None], rng)``.
    """
    q = np.asarray(hop_probs, dtype=float)
    if q.ndim != 1:
        raise ValueError(f"hop_probs must have shape (H,), got {q.shape}")
    return int(sample_deliveries(q[None, :], rng)[0])


def plot_link_curve(cfg: ChannelConfig, path: str | Path,
                    marks: Sequence[float] = DISTANCES_OF_INTEREST_M,
                    max_distance_m: float = 1000.0) -> Path:
    """Plot the link probability against distance (thesis, Figure 3 for eq 30) to a PNG.

    Parameters
    ----------
    cfg : ChannelConfig
    path : str or Path
        Output PNG file (e.g. ``docs/channel_pd.png``).
    marks : sequence of float
        Distances to mark with their probability.
    max_distance_m : float
        Right end of the distance axis.

    Returns
    -------
    Path
        The file written.
    """
    # Figure + Agg canvas directly: no pyplot global state, no backend switch
    # for whoever imported matplotlib first.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    d = np.linspace(0.0, max_distance_m, 1001)
    prob = link_probability(d, cfg)
    fig = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    label = "lossless" if cfg.lossless else (
        rf"$\exp(-(d/{cfg.reference_range_m:.0f}\,\mathrm{{m}})^{{{cfg.path_loss_exponent:g}}})$")
    ax.plot(d, prob, color="C0", lw=2, label=label)
    previous = -np.inf
    for x in sorted(marks):
        px = float(link_probability(x, cfg))
        ax.plot([x, x], [0.0, px], color="0.5", ls=":", lw=1)
        ax.plot([x], [px], "o", color="C3", ms=5)
        # a label close to the previous mark goes below the curve so the two do not overlap
        offset = (6, -12) if x - previous < 0.1 * max_distance_m else (5, 6)
        ax.annotate(f"{x:.0f} m: {px:.2f}", (x, px), textcoords="offset points", xytext=offset, fontsize=8)
        previous = x
    ax.set_xlim(0.0, max_distance_m)
    ax.set_ylim(0.0, 1.05)
    ax.set_xlabel("distance d [m]")
    ax.set_ylabel("link success probability P(d)")
    ax.set_title("Packet-erasure link (thesis eq 30)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    fig.tight_layout()
    return write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", metadata={"Software": None}))
