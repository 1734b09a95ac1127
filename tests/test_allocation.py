"""Tests of uav_agent.allocation: DBSCAN clustering, eq 53 (corrected), Algorithms 1-2."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components

from cotrack.config import PlannerConfig
from uav_agent.allocation import (
    POS,
    Assignment,
    allocate,
    assign_team,
    cluster_centres,
    cluster_info,
    cluster_targets,
    w2_weight,
)

CFG = PlannerConfig()


# ------------------------------------------------------------- brute force


def _perm_assign(uav_ne, centres, uavs, clusters):
    """Thesis Algorithm 2 literally: every permutation, the least average travel distance.

    Returns (pairs, unique) where unique says whether the minimum was strict.
    """
    best, second, best_pairs = np.inf, np.inf, None
    if len(clusters) <= len(uavs):
        # NoC_Less_NoU: choose len(clusters) of the UAVs, in order, for the clusters.
        for perm in itertools.permutations(uavs, len(clusters)):
            d = np.mean([np.hypot(*(uav_ne[u] - centres[c])) for u, c in zip(perm, clusters)])
            pairs = list(zip(perm, clusters))
            if d < best - 1e-9:
                best, second, best_pairs = d, best, pairs
            elif d < second:
                second = d
    else:
        for perm in itertools.permutations(clusters, len(uavs)):
            d = np.mean([np.hypot(*(uav_ne[u] - centres[c])) for u, c in zip(uavs, perm)])
            pairs = list(zip(uavs, perm))
            if d < best - 1e-9:
                best, second, best_pairs = d, best, pairs
            elif d < second:
                second = d
    return best_pairs, second - best > 1e-9


def allocate_bruteforce(uav_ne, centres, info):
    """Algorithm 1 with Algorithm 2's permutation searches (the thesis' literal method)."""
    uav_ne = np.asarray(uav_ne, float)
    centres = np.asarray(centres, float)
    info = np.asarray(info, float)
    n_u, n_c = len(uav_ne), len(centres)
    out = -np.ones(n_u, int)
    load = np.zeros(n_c)
    unique = True

    def top(k):
        eff = info / np.maximum(load, 1.0)
        return sorted(sorted(range(n_c), key=lambda c: (-eff[c], c))[:k])

    def run(uavs, clusters):
        nonlocal unique
        pairs, uq = _perm_assign(uav_ne, centres, uavs, clusters)
        unique &= uq
        for u, c in pairs:
            out[u] = c
            load[c] += 1

    if n_c >= n_u:
        run(list(range(n_u)), top(n_u))
        return out, unique
    run(list(range(n_u)), list(range(n_c)))
    res = n_u - n_c
    if res == 1:
        u = int(np.flatnonzero(out < 0)[0])
        out[u] = top(1)[0]
        return out, unique
    while (out < 0).any():
        rest = [int(u) for u in np.flatnonzero(out < 0)]
        res = len(rest)
        if n_c > res:
            run(rest, top(res))
        else:
            run(rest, list(range(n_c)))
    return out, unique


def _total(uav_ne, centres, a):
    return float(np.sum(np.hypot(*(uav_ne - centres[a]).T)))


# ------------------------------------------------------------- clustering


def test_cluster_targets_is_eps_connectivity():
    """With min_samples = 1, DBSCAN clusters are the connected components of the eps graph."""
    rng = np.random.default_rng(0)
    for _ in range(30):
        t = int(rng.integers(1, 15))
        p = rng.uniform(0, 500, size=(t, 2))
        lab = cluster_targets(p, 100.0)
        d = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
        _, comp = connected_components(d <= 100.0, directed=False)
        # same partition
        assert all((lab[i] == lab[j]) == (comp[i] == comp[j]) for i in range(t) for j in range(t))


def test_cluster_labels_in_order_of_first_appearance():
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 800, size=(12, 2))
    lab = cluster_targets(p, 100.0)
    seen = []
    for v in lab:
        if v not in seen:
            assert v == len(seen)
            seen.append(v)
    # a chain of points 90 m apart is one cluster, two points 150 m apart are two
    chain = np.column_stack([np.arange(6) * 90.0, np.zeros(6)])
    assert set(cluster_targets(chain, 100.0)) == {0}
    assert list(cluster_targets([[0, 0], [150, 0]], 100.0)) == [0, 1]
    assert cluster_targets(np.zeros((0, 2)), 100.0).shape == (0,)


def test_cluster_info_and_centres():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(7, 2, 2))
    P = A @ A.transpose(0, 2, 1) * 100.0
    lab = np.array([0, 1, 0, 2, 1, 1, 0])
    info = cluster_info(P, lab)
    for c in range(3):
        assert info[c] == pytest.approx(sum(np.linalg.det(P[i]) for i in range(7) if lab[i] == c))
    p = rng.uniform(size=(7, 2))
    cen = cluster_centres(p, lab)
    for c in range(3):
        assert np.allclose(cen[c], p[lab == c].mean(axis=0))


# ----------------------------------------------------------------- eq 53


@settings(max_examples=200, deadline=None)
@given(x=st.floats(0.0, 2000.0), dx=st.floats(0.0, 50.0), n=st.integers(1, 6),
       x0=st.floats(0.0, 200.0), a=st.floats(1e-4, 1.0))
def test_w2_zero_below_threshold_monotone_continuous_bounded(x, dx, n, x0, a):
    cfg = PlannerConfig(w2_threshold_m=x0, w2_gain_per_m=a)
    info = lambda xx: n * xx ** 4  # noqa: E731  (Info / N)^(1/4) = xx
    w_lo, w_hi = w2_weight(info(x), n, cfg), w2_weight(info(x + dx), n, cfg)
    assert 0.0 <= w_lo <= w_hi <= cfg.w2_max  # monotone, never above 0.9
    if np.sqrt(np.sqrt(info(x) / n)) <= x0:  # x as the function recovers it (round-off of x^4)
        assert w_lo == 0.0
    if x > x0 + 1e-6:
        assert w_lo > 0.0
    # Lipschitz in x with constant w2_max * a: continuous, no jump at x0
    assert w_hi - w_lo <= cfg.w2_max * a * dx * (1 + 1e-9) + 1e-12
    # more UAVs on the cluster share its uncertainty: w2 does not increase
    assert w2_weight(info(x), n + 1, cfg) <= w_lo + 1e-15


def test_w2_vectorised_and_edge_values():
    info = np.array([0.0, -1.0, np.nan, np.inf, 1e8])
    w = w2_weight(info, 1, CFG)
    assert w[0] == w[1] == w[2] == 0.0
    assert w[3] == pytest.approx(CFG.w2_max)
    # sigma 100 m isotropic: x = 100 m, w2 = 0.9 tanh(0.02 * 70)
    assert w[4] == pytest.approx(0.9 * np.tanh(0.02 * 70.0))
    assert w2_weight(np.full((2, 3), 1e8), np.array([1, 2, 4]), CFG).shape == (2, 3)


# ------------------------------------------------------------- Algorithm 1


def test_allocate_matches_bruteforce_permutations():
    rng = np.random.default_rng(3)
    n_unique = 0
    for _ in range(400):
        n_u, n_c = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        u = rng.uniform(0, 500, size=(n_u, 2))
        c = rng.uniform(0, 500, size=(n_c, 2))
        info = rng.uniform(1, 1e8, size=n_c)
        a = allocate(u, c, info)
        b, unique = allocate_bruteforce(u, c, info)
        assert (a >= 0).all()
        assert _total(u, c, a) == pytest.approx(_total(u, c, b), rel=1e-12, abs=1e-9)
        if unique:
            n_unique += 1
            assert list(a) == list(b)
    assert n_unique > 350


def test_allocate_cases():
    # C >= U: the U most uncertain clusters are covered, nearest matching
    u = np.array([[0.0, 0.0], [0.0, 400.0]])
    c = np.array([[0.0, 380.0], [10.0, 0.0], [500.0, 500.0]])
    assert list(allocate(u, c, [5.0, 4.0, 1.0])) == [1, 0]
    # the low-uncertainty cluster is dropped even though it is the nearest to UAV 1
    assert list(allocate(u, c, [1.0, 4.0, 5.0])) == [1, 2]
    # C < U with one UAV left over: it joins the most uncertain cluster, however far
    u3 = np.array([[0.0, 0.0], [0.0, 400.0], [5.0, 5.0]])
    c2 = np.array([[0.0, 10.0], [0.0, 390.0]])
    a = allocate(u3, c2, [1.0, 9.0])
    # UAV 2 (5 m from cluster 0) and UAV 1 are matched first; UAV 0 is left over
    assert a[2] == 0 and a[1] == 1 and a[0] == 1
    # every cluster gets a UAV when UAVs are plenty
    u6 = np.random.default_rng(4).uniform(0, 500, size=(6, 2))
    assert set(allocate(u6, c2, [1.0, 2.0])) == {0, 1}
    assert list(allocate(u, np.zeros((0, 2)), np.zeros(0))) == [-1, -1]
    assert allocate(np.zeros((0, 2)), c, [1, 2, 3]).shape == (0,)


# ------------------------------------------------------------- assign_team


def _belief(rng, t):
    x = np.zeros((t, 4))
    x[:, POS] = rng.uniform(0, 500, size=(t, 2))
    A = rng.normal(size=(t, 4, 4))
    P = A @ A.transpose(0, 2, 1) * rng.uniform(1, 2000, size=(t, 1, 1)) + np.eye(4)
    return x, P


def test_assign_team_consistent_and_order_independent():
    rng = np.random.default_rng(5)
    for _ in range(20):
        t, n_u = int(rng.integers(1, 10)), int(rng.integers(1, 6))
        x, P = _belief(rng, t)
        uid = rng.permutation(np.arange(1, n_u + 1))
        une = rng.uniform(0, 500, size=(n_u, 2))
        tid = rng.permutation(np.arange(10, 10 + t))
        a = assign_team(uid, une, tid, x, P, CFG)
        po, pt = rng.permutation(n_u), rng.permutation(t)
        b = assign_team(uid[po], une[po], tid[pt], x[pt], P[pt], CFG)
        for f in ("uav_ids", "target_ids", "labels", "centres", "info", "uav_cluster", "uav_w2", "uav_focus"):
            assert np.array_equal(getattr(a, f), getattr(b, f)), f
        assert list(a.uav_ids) == sorted(uid)
        # per-UAV w2 is eq 53 of the cluster's info shared by its UAVs, focus is the max det member
        for k, c in enumerate(a.uav_cluster):
            assert c >= 0
            load = int(np.sum(a.uav_cluster == c))
            assert a.uav_w2[k] == pytest.approx(w2_weight(a.info[c], load, CFG))
            order = np.argsort(tid)
            Ppos = P[order][:, POS][:, :, POS]
            dets = np.linalg.det(Ppos)
            members = np.flatnonzero(a.labels == c)
            assert a.uav_focus[k] == a.target_ids[members[np.argmax(dets[members])]]
        cl, w2, foc = a.for_uav(int(a.uav_ids[0]))
        assert cl == a.uav_cluster[0] and w2 == a.uav_w2[0] and foc == a.uav_focus[0]


def test_assign_team_skips_bad_estimates_and_handles_empty():
    rng = np.random.default_rng(6)
    x, P = _belief(rng, 3)
    x[1, 0] = np.nan
    a = assign_team([1, 2], [[0, 0], [100, 100]], [7, 8, 9], x, P, CFG)
    assert a.labels[1] == -1 and (a.labels[[0, 2]] >= 0).all()
    assert 8 not in set(a.uav_focus)
    e = assign_team([1, 2], [[0, 0], [1, 1]], [], np.zeros((0, 4)), np.zeros((0, 4, 4)), CFG)
    assert isinstance(e, Assignment) and list(e.uav_cluster) == [-1, -1] and list(e.uav_w2) == [0, 0]
    assert e.for_uav(3) == (-1, 0.0, -1)
