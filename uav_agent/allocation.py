"""Target clustering, cluster weights and UAV-to-cluster allocation (thesis ch. 4.4-4.5).

Every control period each UAV runs the same three steps on the team's
target estimates (thesis, Figure 9):

1. DBSCAN clustering of the estimated target positions with a radius of
   one city block (thesis, section 4.4): :func:`cluster_targets`;
2. the uncertainty of each cluster, the sum of the determinants of its
   targets' 2x2 position covariances (thesis, Algorithm 2
   ``Calcul_Info_Weight2``): :func:`cluster_info`, and the J2 weight of
   eq 53 as corrected in THESIS-NOTES (rising with uncertainty, 0 at and
   below a threshold, at most ``w2_max``): :func:`w2_weight`;
3. the allocation of UAVs to clusters (thesis, Algorithms 1-2): the
   clusters of highest uncertainty first, and among those the assignment
   of least total travel distance: :func:`allocate`;
4. with communication awareness on a lossy radio, before step 3, the
   relay roles of :mod:`uav_agent.relays` (not in the thesis): spare UAVs
   that hold the team's link to the ground station.

:func:`assign_team` composes them into an :class:`Assignment`.  The whole
computation is deterministic (inputs sorted by id, stable orderings, a
fixed tie rule), so every UAV that holds the same estimates computes the
same team assignment without negotiating it.

The thesis enumerates permutations (``NoC_Greater_NoU``,
``NoC_Less_NoU``); here the same minimum-total-distance assignment comes
from :func:`scipy.optimize.linear_sum_assignment` (Hungarian algorithm),
polynomial instead of factorial.  The tests compare both.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import sklearn
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import DBSCAN

from cotrack.config import PlannerConfig
from uav_agent.relays import RelayContext, assign_relays, plan_relays

__all__ = [
    "cluster_targets",
    "cluster_centres",
    "cluster_info",
    "w2_weight",
    "allocate",
    "Assignment",
    "assign_team",
    "POS",
]

#: Indices of the position components in the target state ``[n, v_n, e, v_e]`` (thesis, eqs 8-9).
POS = np.array([0, 2])


def _renumber(labels: NDArray[np.int64]) -> NDArray[np.int64]:
    """Relabel clusters ``0, 1, ...`` in order of first appearance; each ``-1`` becomes its own cluster."""
    out = np.empty_like(labels)
    mapping: dict[int, int] = {}
    nxt = 0
    for i, lab in enumerate(labels.tolist()):
        if lab < 0:  # DBSCAN noise: a cluster of one target
            out[i] = nxt
            nxt += 1
            continue
        if lab not in mapping:
            mapping[lab] = nxt
            nxt += 1
        out[i] = mapping[lab]
    return out


def cluster_targets(pos_ne: ArrayLike, eps_m: float) -> NDArray[np.int64]:
    """Cluster targets by estimated position with DBSCAN (thesis, section 4.4).

    Parameters
    ----------
    pos_ne : array_like, shape (T, 2)
        Estimated target positions ``[north, east]``, metres, all finite.
    eps_m : float
        Neighbourhood radius (``PlannerConfig.dbscan_eps_m``, one city
        block): two targets at most this far apart share a cluster, and clusters
        chain through such pairs (``min_samples = 1``).  That is
        scikit-learn's ``<= eps``; the thesis says "less than one block",
        which differs only for estimates exactly one block apart.

    Returns
    -------
    ndarray of int, shape (T,)
        Cluster label of each target, ``0 .. C-1`` numbered in order of first
        appearance, so the labels depend only on the input order.  With
        ``min_samples = 1`` DBSCAN marks no noise; a noise point would get a
        cluster of its own.
    """
    p = np.asarray(pos_ne, dtype=float).reshape(-1, 2)
    if p.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.all(np.isfinite(p)):
        raise ValueError("target positions must be finite")
    # DBSCAN with min_samples = 1 depends only on which pairs are within eps (every target is a
    # core point; clusters are the connected groups, labelled in index order), so its labels are
    # kept per neighbourhood pattern: consecutive periods rarely change it (measured: 2 patterns
    # in 181 calls on urban-2x3, 25 in 151 on urban-5x9), and each call costs more than the rest
    # of the allocation (scikit-learn validates its input three times).
    dist = np.sqrt(np.square(p[:, None, :] - p[None, :, :]).sum(axis=-1))
    return np.array(_dbscan_labels(p.shape[0], (dist <= float(eps_m)).tobytes()), dtype=np.int64)


@functools.lru_cache(maxsize=1024)
def _dbscan_labels(n: int, neighbours: bytes) -> tuple[int, ...]:
    """Renumbered DBSCAN labels (min_samples 1) of ``n`` points with the boolean (n, n) neighbour matrix.

    DBSCAN runs on the precomputed distances 0 (neighbours) and 2 (not) with
    ``eps = 1``: the same neighbourhoods as the real distances, hence the
    same labels. Precomputed, because the default ("auto") takes
    scikit-learn's OpenMP brute-force path, whose idle threads then spin for
    milliseconds after every call (measured: ~4 ms of CPU per call on 2
    cores), and a k-d tree costs more to build than a (T, T) matrix of a few
    targets. The input is checked by the caller, so scikit-learn's parameter
    validation is skipped.
    """
    d = np.where(np.frombuffer(neighbours, dtype=bool).reshape(n, n), 0.0, 2.0)
    with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
        raw = DBSCAN(eps=1.0, min_samples=1, metric="precomputed").fit(d).labels_.astype(np.int64)
    return tuple(_renumber(raw).tolist())


def cluster_centres(pos_ne: ArrayLike, labels: ArrayLike, n_clusters: int | None = None) -> NDArray[np.float64]:
    """Centre of each cluster, the mean of its targets' positions (thesis, section 4.5).

    Parameters
    ----------
    pos_ne : array_like, shape (..., T, 2)
    labels : array_like of int, shape (T,)
        Labels ``0 .. C-1`` (negative: target left out).
    n_clusters : int, optional
        ``C``; default ``labels.max() + 1``.

    Returns
    -------
    ndarray, shape (..., C, 2)
        NaN for a cluster without members.
    """
    p = np.asarray(pos_ne, dtype=float)
    lab = np.asarray(labels, dtype=np.int64)
    c = int(lab.max()) + 1 if n_clusters is None else int(n_clusters)
    if c <= 0:
        return np.zeros(p.shape[:-2] + (0, 2))
    onehot = (lab[None, :] == np.arange(c)[:, None]).astype(float)  # (C, T)
    count = onehot.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.einsum("ct,...td->...cd", onehot, p) / count[:, None]


def cluster_info(P_pos: ArrayLike, labels: ArrayLike, n_clusters: int | None = None) -> NDArray[np.float64]:
    """Uncertainty of each cluster (thesis, Algorithm 2, ``Calcul_Info_Weight2``).

    Parameters
    ----------
    P_pos : array_like, shape (T, 2, 2)
        Position covariances of the targets, m^2.
    labels : array_like of int, shape (T,)
        Cluster labels ``0 .. C-1`` (negative: left out).
    n_clusters : int, optional
        ``C``; default ``labels.max() + 1``.

    Returns
    -------
    ndarray, shape (C,)
        ``Info_c = sum over the cluster's targets of det(P_pos)`` in m^4.
    """
    P = np.asarray(P_pos, dtype=float).reshape(-1, 2, 2)
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    c = (int(lab.max()) + 1 if lab.size else 0) if n_clusters is None else int(n_clusters)
    det = P[:, 0, 0] * P[:, 1, 1] - P[:, 0, 1] * P[:, 1, 0]  # closed-form 2x2 determinant
    keep = lab >= 0
    return np.bincount(lab[keep], weights=det[keep], minlength=c)[:c]


def w2_weight(info: ArrayLike, n_uavs: ArrayLike, cfg: PlannerConfig) -> NDArray[np.float64]:
    """J2 weight of a cluster (thesis, eq 53 as corrected in THESIS-NOTES).

    ``x = (Info / N)^(1/4)`` is the geometric-mean position standard
    deviation in metres when ``Info`` is a determinant of a 2x2 position
    covariance, shared among the ``N`` UAVs on the cluster; then::

        w2 = 0                                 for x <= x0
        w2 = w2_max * tanh(a * (x - x0))       for x >  x0

    which is continuous (0 at ``x0``), non-decreasing in ``Info`` and below
    ``w2_max``.  The printed eq 53 falls as ``Info`` grows, the opposite of
    what the text describes.  ``w1 = 1 - w2``.

    Parameters
    ----------
    info : array_like
        Cluster uncertainty (:func:`cluster_info`), m^4; negative values
        (round-off) count as 0, ``+inf`` gives ``w2_max``, NaN gives 0 (no
        usable estimate to steer toward).
    n_uavs : array_like
        UAVs sharing the cluster; values below 1 count as 1.
    cfg : PlannerConfig
        ``w2_threshold_m`` (x0), ``w2_gain_per_m`` (a), ``w2_max``.

    Returns
    -------
    ndarray
        ``w2`` with the broadcast shape of ``info`` and ``n_uavs``.
    """
    info = np.asarray(info, dtype=float)
    n = np.maximum(np.asarray(n_uavs, dtype=float), 1.0)
    q = np.where(np.isnan(info), 0.0, np.maximum(info, 0.0)) / n
    x = np.sqrt(np.sqrt(q))
    excess = np.maximum(x - cfg.w2_threshold_m, 0.0)
    return cfg.w2_max * np.tanh(cfg.w2_gain_per_m * excess)


def _priority(info: NDArray[np.float64]) -> NDArray[np.int64]:
    """Cluster indices by decreasing uncertainty, ties to the lower index (stable)."""
    return np.argsort(-info, kind="stable")


def _min_distance_assignment(uav_ne: NDArray[np.float64], centres: NDArray[np.float64],
                             uavs: NDArray[np.int64], clusters: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Pairs ``(uav, cluster)`` of least total distance, ``min(len(uavs), len(clusters))`` of them.

    ``NoC_Greater_NoU`` / ``NoC_Less_NoU`` of Algorithm 2 (minimum average
    travel distance over a fixed number of pairs is minimum total distance).
    """
    d = np.hypot(*(uav_ne[uavs][:, None, :] - centres[clusters][None, :, :]).transpose(2, 0, 1))
    rows, cols = linear_sum_assignment(d)
    return uavs[rows], clusters[cols]


def allocate(uav_ne: ArrayLike, centres: ArrayLike, info: ArrayLike) -> NDArray[np.int64]:
    """Allocate UAVs to target clusters (thesis, Algorithms 1-2).

    * ``C >= U``: the ``U`` clusters of highest uncertainty, one UAV each,
      in the assignment of least total UAV-to-centre distance
      (``NoC_Greater_NoU``).
    * ``C < U``: every cluster gets one UAV, the ``C`` UAVs chosen and
      matched to minimise the total distance (``NoC_Less_NoU``); then the
      ``res = U - C`` others: one remaining UAV goes to the cluster of
      highest uncertainty; more are placed round by round as Algorithm 1's
      loop does (``NoC_Greater_NoU`` on the top-``res`` clusters while
      ``C > res``, else ``NoC_Less_NoU``), with each cluster's uncertainty
      divided by the number of UAVs it already has, which spreads the load.

    Parameters
    ----------
    uav_ne : array_like, shape (U, 2)
        UAV positions ``[north, east]``.
    centres : array_like, shape (C, 2)
        Cluster centres.
    info : array_like, shape (C,)
        Cluster uncertainties (:func:`cluster_info`); non-finite values
        count as the lowest priority.

    Returns
    -------
    ndarray of int, shape (U,)
        Cluster index of each UAV, ``-1`` for all when there is no cluster.
    """
    u_ne = np.asarray(uav_ne, dtype=float).reshape(-1, 2)
    c_ne = np.asarray(centres, dtype=float).reshape(-1, 2)
    inf = np.asarray(info, dtype=float).reshape(-1)
    n_u, n_c = u_ne.shape[0], c_ne.shape[0]
    out = np.full(n_u, -1, dtype=np.int64)
    if n_u == 0 or n_c == 0:
        return out
    if inf.shape[0] != n_c:
        raise ValueError(f"info has {inf.shape[0]} entries for {n_c} clusters")
    inf = np.where(np.isfinite(inf), inf, -np.inf)
    load = np.zeros(n_c)
    all_clusters = np.arange(n_c)
    unassigned = np.arange(n_u)
    first = True
    while unassigned.size:
        res = unassigned.size
        # Priority of the clusters for this round: uncertainty shared by the
        # UAVs already on the cluster (eq 53's Info / N_u^c, section 4.5).
        eff = np.where(load > 0, inf / np.maximum(load, 1.0), inf)
        order = _priority(eff)
        if not first and res == 1:
            # Algorithm 1: a single remaining UAV joins the most uncertain cluster.
            uavs, clusters = unassigned, order[:1]
        elif n_c >= res:
            uavs, clusters = _min_distance_assignment(u_ne, c_ne, unassigned, np.sort(order[:res]))
        else:
            uavs, clusters = _min_distance_assignment(u_ne, c_ne, unassigned, all_clusters)
        out[uavs] = clusters
        np.add.at(load, clusters, 1.0)
        unassigned = unassigned[out[unassigned] < 0]
        first = False
    return out


@dataclass(frozen=True)
class Assignment:
    """The team's cluster allocation as every UAV computes it (thesis, section 4.5).

    Attributes
    ----------
    uav_ids : ndarray of int, shape (U,)
        Sorted UAV ids.
    target_ids : ndarray of int, shape (T,)
        Sorted target ids.
    labels : ndarray of int, shape (T,)
        Cluster of each target, ``-1`` for a target without a usable
        (finite) estimate.
    centres : ndarray, shape (C, 2)
        Cluster centres ``[north, east]``.
    info : ndarray, shape (C,)
        Cluster uncertainty, sum of det of position covariances, m^4.
    uav_cluster : ndarray of int, shape (U,)
        Cluster of each UAV, ``-1`` when there is none.
    uav_w2 : ndarray, shape (U,)
        Each UAV's J2 weight: eq 53 (corrected) of its cluster's uncertainty
        divided by the number of UAVs on that cluster; 0 without a cluster.
    uav_focus : ndarray of int, shape (U,)
        Id of the J2 target of each UAV: the target of its cluster with the
        largest det of position covariance; ``-1`` without a cluster.
    cluster_load : ndarray of int, shape (C,)
        UAVs on each cluster.
    uav_relay_ne : ndarray, shape (U, 2)
        Relay point ``[north, east]`` of each relay UAV (cluster ``-1``,
        ``w2 = w2_max``, focus ``-1``), NaN for the others
        (:mod:`uav_agent.relays`).
    """

    uav_ids: NDArray[np.int64]
    target_ids: NDArray[np.int64]
    labels: NDArray[np.int64]
    centres: NDArray[np.float64]
    info: NDArray[np.float64]
    uav_cluster: NDArray[np.int64]
    uav_w2: NDArray[np.float64]
    uav_focus: NDArray[np.int64]
    cluster_load: NDArray[np.int64]
    uav_relay_ne: NDArray[np.float64]

    @property
    def n_clusters(self) -> int:
        return int(self.centres.shape[0])

    @property
    def relay_mask(self) -> NDArray[np.bool_]:
        """Which UAVs fly as relays (a finite ``uav_relay_ne`` row), shape (U,)."""
        return np.all(np.isfinite(self.uav_relay_ne), axis=1)

    def for_uav(self, uav_id: int) -> tuple[int, float, int]:
        """``(cluster, w2, focus target id)`` of one UAV; ``(-1, 0.0, -1)`` when it is not in the team."""
        hit = np.flatnonzero(self.uav_ids == uav_id)
        if hit.size == 0:
            return -1, 0.0, -1
        k = int(hit[0])
        return int(self.uav_cluster[k]), float(self.uav_w2[k]), int(self.uav_focus[k])

    def relay_point(self, uav_id: int) -> NDArray[np.float64] | None:
        """``[north, east]`` this UAV relays from, or None when it is not a relay."""
        hit = np.flatnonzero(self.uav_ids == uav_id)
        if hit.size == 0 or not self.relay_mask[hit[0]]:
            return None
        return self.uav_relay_ne[hit[0]].copy()

    @staticmethod
    def empty(uav_ids: ArrayLike = ()) -> "Assignment":
        """No clusters: every UAV unassigned with ``w2 = 0``."""
        u = np.sort(np.asarray(uav_ids, dtype=np.int64).reshape(-1))
        z = np.zeros(0, dtype=np.int64)
        return Assignment(u, z, z, np.zeros((0, 2)), np.zeros(0), np.full(u.size, -1, dtype=np.int64),
                          np.zeros(u.size), np.full(u.size, -1, dtype=np.int64), z, np.full((u.size, 2), np.nan))


def assign_team(uav_ids: ArrayLike, uav_ne: ArrayLike, target_ids: ArrayLike, x: ArrayLike, P: ArrayLike,
                cfg: PlannerConfig, *, relay: RelayContext | None = None,
                previous: Assignment | None = None) -> Assignment:
    """Cluster the targets, weigh the clusters and allocate the UAVs (thesis, Figure 9, Algorithms 1-2).

    Parameters
    ----------
    uav_ids : array_like of int, shape (U,)
        Ids of the UAVs taking part (this UAV and the peers it hears).
    uav_ne : array_like, shape (U, 2)
        Their positions ``[north, east]``.
    target_ids : array_like of int, shape (T,)
    x : array_like, shape (T, 4)
        Target estimates ``[n, v_n, e, v_e]``.
    P : array_like, shape (T, 4, 4)
        Their covariances.
    cfg : PlannerConfig
        ``dbscan_eps_m`` and the eq 53 parameters.
    relay : RelayContext, optional
        Relay roles on (:func:`uav_agent.relays.relay_context`): the UAVs
        nearest the relay points (least total distance) become relays, the
        others are allocated to the clusters as above.
    previous : Assignment, optional
        This UAV's assignment of the last period: its relays and their
        points are the start of this one's (the hysteresis of
        :mod:`uav_agent.relays`).

    Returns
    -------
    Assignment
        Independent of the order of the inputs (sorted by id first).  A
        target whose estimate or covariance is not finite is left out
        (label ``-1``); so is a UAV with a non-finite position (cluster
        ``-1``, ``w2 = 0``).
    """
    uid = np.asarray(uav_ids, dtype=np.int64).reshape(-1)
    une = np.asarray(uav_ne, dtype=float).reshape(-1, 2)
    tid = np.asarray(target_ids, dtype=np.int64).reshape(-1)
    xs = np.asarray(x, dtype=float).reshape(-1, 4)
    Ps = np.asarray(P, dtype=float).reshape(-1, 4, 4)
    if une.shape[0] != uid.size or xs.shape[0] != tid.size or Ps.shape[0] != tid.size:
        raise ValueError("ids, positions, estimates and covariances must have matching lengths")
    uo = np.argsort(uid, kind="stable")
    uid, une = uid[uo], une[uo]
    to = np.argsort(tid, kind="stable")
    tid, xs, Ps = tid[to], xs[to], Ps[to]

    p_ne = xs[:, POS]
    P_pos = Ps[:, POS][:, :, POS]
    ok_t = np.all(np.isfinite(p_ne), axis=1) & np.all(np.isfinite(P_pos), axis=(1, 2))
    labels = np.full(tid.size, -1, dtype=np.int64)
    labels[ok_t] = cluster_targets(p_ne[ok_t], cfg.dbscan_eps_m)
    n_c = int(labels.max()) + 1 if ok_t.any() else 0
    if n_c == 0:
        a = Assignment.empty(uid)
        return Assignment(a.uav_ids, tid, labels, a.centres, a.info, a.uav_cluster, a.uav_w2, a.uav_focus,
                          a.cluster_load, a.uav_relay_ne)
    centres = cluster_centres(p_ne[ok_t], labels[ok_t], n_c)
    info = cluster_info(P_pos, labels, n_c)

    ok_u = np.all(np.isfinite(une), axis=1)
    relay_ne = np.full((uid.size, 2), np.nan)
    if relay is not None:
        prev_ids, prev_pts = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
        if previous is not None:
            was = previous.relay_mask
            prev_ids, prev_pts = previous.uav_ids[was], previous.uav_relay_ne[was]
        pts = plan_relays(int(ok_u.sum()), centres, relay, previous=prev_pts)
        ok = np.flatnonzero(ok_u)
        relay_ne[ok] = assign_relays(uid[ok], une[ok], pts, prev_ids)
    is_relay = np.all(np.isfinite(relay_ne), axis=1)
    trk = ok_u & ~is_relay
    uav_cluster = np.full(uid.size, -1, dtype=np.int64)
    uav_cluster[trk] = allocate(une[trk], centres, info)
    load = np.bincount(uav_cluster[uav_cluster >= 0], minlength=n_c).astype(np.int64)

    uav_w2 = np.zeros(uid.size)
    has = uav_cluster >= 0
    uav_w2[has] = w2_weight(info[uav_cluster[has]], load[uav_cluster[has]], cfg)

    # The J2 target of each cluster: its member of largest det(P_pos);
    # argmax takes the lowest target id on a tie.
    det = P_pos[:, 0, 0] * P_pos[:, 1, 1] - P_pos[:, 0, 1] * P_pos[:, 1, 0]
    member = labels[None, :] == np.arange(n_c)[:, None]  # (C, T)
    focus_idx = np.argmax(np.where(member, det[None, :], -np.inf), axis=1)
    cluster_focus = tid[focus_idx]
    uav_focus = np.where(has, cluster_focus[np.maximum(uav_cluster, 0)], -1).astype(np.int64)
    uav_w2[is_relay] = cfg.w2_max    # the relay's drive to its point (eq 51 with the point as goal)
    return Assignment(uid, tid, labels, centres, info, uav_cluster, uav_w2, uav_focus, load, relay_ne)
