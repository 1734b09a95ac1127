"""Tests of the packet-erasure channel and routing (thesis eqs 28-33)."""

from __future__ import annotations

import dataclasses

import networkx as nx
import numpy as np
import pytest

from cotrack.channel import (
    best_paths,
    hop_probabilities,
    link_costs,
    link_matrix,
    link_probability,
    path_costs_each_added,
    path_probability_batch,
    plot_link_curve,
    sample_deliveries,
    sample_delivery,
)
from cotrack.config import ChannelConfig

CFG = ChannelConfig()
LOSSLESS = dataclasses.replace(CFG, lossless=True)


def _random_nodes(rng: np.random.Generator, n: int, span: float = 1500.0) -> np.ndarray:
    """Ground station at the origin on the ground, n - 1 UAVs at 50-150 m altitude."""
    p = np.empty((n, 3))
    p[:, :2] = rng.uniform(-span / 2, span / 2, (n, 2))
    p[:, 2] = -rng.uniform(50.0, 150.0, n)
    p[0] = [0.0, 0.0, -2.0]
    return p


# ------------------------------------------------------------- single links


def test_link_probability_is_one_at_zero_and_decreasing():
    d = np.linspace(0.0, 2000.0, 2001)
    p = link_probability(d, CFG)
    assert p[0] == 1.0
    assert np.all(np.diff(p) < 0.0)  # strictly: P(2000 m) = exp(-37) is still > 0
    assert np.all((p >= 0.0) & (p <= 1.0))


def test_link_probability_matches_reference_range_form():
    d0 = CFG.reference_range_m
    d = np.array([0.0, 1.0, 150.0, 300.0, 500.0, 600.0, 775.0, 1000.0])
    np.testing.assert_allclose(link_probability(d, CFG), np.exp(-(d / d0) ** CFG.path_loss_exponent), rtol=1e-12)
    # P(d0) = 1/e by definition of the reference range
    assert link_probability(d0, CFG) == pytest.approx(np.exp(-1.0), rel=1e-12)


@pytest.mark.parametrize("alpha,noise", [(2.0, 1e-9), (4.0, 3e-12), (3.5, 1e-10)])
def test_link_probability_other_constants(alpha: float, noise: float):
    cfg = dataclasses.replace(CFG, path_loss_exponent=alpha, noise_w=noise)
    d = np.linspace(0.0, 900.0, 37)
    expected = np.exp(-noise * cfg.snr_threshold * d**alpha / (cfg.gain_c * cfg.tx_power_w))
    np.testing.assert_allclose(link_probability(d, cfg), expected, rtol=1e-12)
    np.testing.assert_allclose(link_probability(d, cfg), np.exp(-(d / cfg.reference_range_m) ** alpha), rtol=1e-9)


def test_default_constants_give_600_m_cubic():
    assert CFG.reference_range_m == pytest.approx(600.0, rel=1e-12)
    assert link_probability(300.0, CFG) == pytest.approx(0.8825, abs=5e-5)
    assert link_probability(500.0, CFG) == pytest.approx(0.5606, abs=5e-5)
    # ground station [-275, 250] to the nearest point of the city's far edge [500, 250]
    assert link_probability(500.0 + 275.0, CFG) == pytest.approx(0.1159, abs=5e-5)


def test_lossless_is_one_everywhere():
    d = np.array([0.0, 10.0, 1e3, 1e5])
    np.testing.assert_array_equal(link_probability(d, LOSSLESS), 1.0)
    rng = np.random.default_rng(0)
    p = _random_nodes(rng, 6, span=5000.0)
    np.testing.assert_array_equal(link_matrix(p, LOSSLESS), 1.0)
    prob, paths = best_paths(p, LOSSLESS)
    np.testing.assert_array_equal(prob, 1.0)
    assert paths == [[0]] + [[i, 0] for i in range(1, 6)]  # ties keep the direct link
    np.testing.assert_array_equal(path_probability_batch(p[None], LOSSLESS), 1.0)


def test_negative_distance_rejected():
    with pytest.raises(ValueError):
        link_probability([-1.0, 2.0], CFG)


def test_link_matrix_pairwise():
    rng = np.random.default_rng(1)
    p = rng.uniform(-500.0, 500.0, (4, 7, 3))
    m = link_matrix(p, CFG)
    assert m.shape == (4, 7, 7)
    np.testing.assert_array_equal(np.diagonal(m, axis1=-2, axis2=-1), 1.0)
    np.testing.assert_allclose(m, np.swapaxes(m, -1, -2), rtol=0, atol=0)
    d = np.linalg.norm(p[:, 2] - p[:, 5], axis=-1)
    np.testing.assert_allclose(m[:, 2, 5], link_probability(d, CFG), rtol=1e-12)


# ------------------------------------------------------------------ routing


def _brute_force_best(p: np.ndarray, cfg: ChannelConfig, gs: int) -> np.ndarray:
    """Best path probability per node by enumerating every simple path (eq 32)."""
    n = len(p)
    g = nx.complete_graph(n)
    m = link_matrix(p, cfg)
    best = np.zeros(n)
    best[gs] = 1.0
    for i in range(n):
        if i == gs:
            continue
        for path in nx.all_simple_paths(g, i, gs):
            best[i] = max(best[i], float(np.prod(m[path[:-1], path[1:]])))
    return best


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7])
def test_best_paths_is_most_probable(n: int):
    rng = np.random.default_rng(100 + n)
    seeds = 40 if n < 7 else 12  # 7 nodes: 326 simple paths per node pair
    for _ in range(seeds):
        p = _random_nodes(rng, n)
        gs = int(rng.integers(n))
        prob, paths = best_paths(p, CFG, gs_index=gs)
        brute = _brute_force_best(p, CFG, gs)
        np.testing.assert_allclose(prob, brute, rtol=1e-9, atol=0)
        for i, path in enumerate(paths):
            assert path[0] == i and path[-1] == gs
            assert len(set(path)) == len(path)  # simple
            # the returned probability is the product over the path's hops (eq 31)
            assert prob[i] == pytest.approx(float(np.prod(hop_probabilities(path, p, CFG))), rel=1e-9)
        assert paths[gs] == [gs] and prob[gs] == 1.0


def test_path_probability_is_product_of_hops():
    p = np.array([[0.0, 0.0, 0.0], [300.0, 0.0, 0.0], [300.0, 400.0, 0.0], [0.0, 400.0, -100.0]])
    hops = hop_probabilities([3, 2, 1, 0], p, CFG)
    d = np.array([np.hypot(300.0, 100.0), 400.0, 300.0])
    np.testing.assert_allclose(hops, link_probability(d, CFG), rtol=1e-12)
    assert hop_probabilities([2], p, CFG).shape == (0,)


def test_midpoint_relay_beats_direct_link():
    far = 900.0
    p = np.array([[0.0, 0.0, 0.0], [far, 0.0, 0.0], [far / 2, 0.0, 0.0]])
    direct = float(link_probability(far, CFG))
    relayed = float(link_probability(far / 2, CFG)) ** 2
    prob_alone, _ = best_paths(p[:2], CFG)
    prob, paths = best_paths(p, CFG)
    assert prob_alone[1] == pytest.approx(direct, rel=1e-12)
    assert paths[1] == [1, 2, 0]
    assert prob[1] == pytest.approx(relayed, rel=1e-12)
    # cubic path loss: two half hops cost 2 (d/2)^3 = d^3 / 4, four times less than one
    assert np.log(prob[1]) == pytest.approx(np.log(direct) / 4.0, rel=1e-12)
    assert prob[1] > 3.0 * direct


def test_unreachable_node():
    p = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [1e5, 0.0, 0.0]])  # 100 km: P underflows to 0
    prob, paths = best_paths(p, CFG)
    assert prob[2] == 0.0 and paths[2] == []
    assert paths[1] == [1, 0]
    np.testing.assert_array_equal(path_probability_batch(p, CFG), prob)


@pytest.mark.parametrize("alpha,span,rtol", [
    (3.0, 1500.0, 1e-12),
    (2.0, 1500.0, 1e-12),
    (3.5, 1500.0, 1e-12),
    # 10 km apart: many links underflow to P = 0 and the rest are tiny; the
    # costs reach hundreds, so relative agreement of exp(-cost) is looser
    (3.0, 10000.0, 1e-9),
])
def test_batch_equals_best_paths(alpha: float, span: float, rtol: float):
    cfg = dataclasses.replace(CFG, path_loss_exponent=alpha)
    rng = np.random.default_rng(7)
    for n in (2, 3, 6, 8):
        p = np.stack([_random_nodes(rng, n, span) for _ in range(60)]).reshape(4, 15, n, 3)
        for gs in {0, n - 1}:
            batch = path_probability_batch(p, cfg, gs_index=gs)
            assert batch.shape == (4, 15, n)
            ref = np.array([best_paths(q, cfg, gs_index=gs)[0] for q in p.reshape(-1, n, 3)]).reshape(4, 15, n)
            np.testing.assert_allclose(batch, ref, rtol=rtol, atol=0)
            np.testing.assert_array_equal(batch == 0.0, ref == 0.0)
    if span > 5000.0:
        assert np.any(link_matrix(p, cfg) == 0.0)  # the underflow case is exercised


def test_a_node_at_a_non_finite_position_carries_no_path_in_both_routers():
    """One node at NaN or inf (a UAV whose position is unknown) has probability 0 and relays nothing; the
    others keep theirs (the batch router returned NaN for every node, the ground station included)."""
    rng = np.random.default_rng(11)
    for bad in (np.nan, np.inf):
        for k in range(4):
            p = _random_nodes(rng, 4, 400.0)
            p[k, 0] = bad
            with np.errstate(invalid="ignore"):
                ref = best_paths(p, CFG)[0]
                batch = path_probability_batch(p, CFG)
            assert np.all(np.isfinite(batch)) and batch[k] == (1.0 if k == 0 else 0.0)
            np.testing.assert_allclose(batch, ref, rtol=1e-12, atol=0)


def test_batch_needs_every_round():
    """A chain in which the far end is reached only through N - 1 hops."""
    n = 7
    p = np.zeros((n, 3))
    p[:, 0] = np.arange(n) * 250.0  # 1500 m end to end: one hop P ~ 0, six hops ~ 0.93^6
    prob, paths = best_paths(p, CFG)
    assert paths[n - 1] == list(range(n - 1, -1, -1))
    np.testing.assert_allclose(path_probability_batch(p, CFG), prob, rtol=1e-12)
    np.testing.assert_allclose(prob[n - 1], link_probability(250.0, CFG) ** (n - 1), rtol=1e-12)


@pytest.mark.parametrize("span,rtol", [(1500.0, 1e-12), (10000.0, 1e-9)])
def test_each_added_node_equals_a_search_with_that_node(span: float, rtol: float):
    """path_costs_each_added (closure of the base graph, one node added at a time) against the batch router
    on the base plus each candidate: the same probabilities, zeros where they are zero, the argmax the same;
    a chain that needs the added node in its middle (two hops of 375 m instead of one of 750 m) included."""
    rng = np.random.default_rng(5)
    for n in (2, 4, 7, 10):
        for gs in {0, n - 1}:
            base = _random_nodes(rng, n, span)
            base[[0, gs]] = base[[gs, 0]]
            extra = _random_nodes(rng, 41, span)[1:]
            ref = path_probability_batch(np.concatenate([np.broadcast_to(base, (40, n, 3)), extra[:, None]], 1),
                                         CFG, gs_index=gs)[:, :n]
            got = np.exp(-path_costs_each_added(link_costs(base, base, CFG), link_costs(base, extra, CFG), gs))
            assert got.shape == (n, 40)
            np.testing.assert_allclose(got.T, ref, rtol=rtol, atol=0)
            np.testing.assert_array_equal(got.T == 0.0, ref == 0.0)
            rows = path_costs_each_added(link_costs(base, base, CFG), link_costs(base, extra, CFG), gs,
                                         rows=slice(1, n))
            np.testing.assert_array_equal(np.argmax(np.exp(-rows).sum(0)), np.argmax(ref[:, 1:].sum(1)))
    base = np.array([[0.0, 0.0, 0.0], [750.0, 0.0, 0.0]])
    mid = np.array([[375.0, 0.0, 0.0], [375.0, 300.0, 0.0]])
    got = np.exp(-path_costs_each_added(link_costs(base, base, CFG), link_costs(base, mid, CFG)))
    np.testing.assert_allclose(got[1], [link_probability(375.0, CFG) ** 2,
                                        link_probability(float(np.hypot(375.0, 300.0)), CFG) ** 2], rtol=1e-12)
    assert got[1, 0] > link_probability(750.0, CFG) and np.all(got[0] == 1.0)
    with pytest.raises(ValueError, match="added_cost"):
        path_costs_each_added(np.zeros((3, 3)), np.zeros((2, 5)))


# ----------------------------------------------------------------- sampling


def test_sampler_delivery_ratio_matches_path_probability():
    rng = np.random.default_rng(2021)
    p = np.array([[0.0, 0.0, -2.0], [350.0, 0.0, -100.0], [700.0, 100.0, -110.0], [1000.0, 0.0, -120.0]])
    hops = hop_probabilities([3, 2, 1, 0], p, CFG)
    k = 20000
    lost_at = sample_deliveries(np.broadcast_to(hops, (k, 3)), rng)
    target = float(np.prod(hops))
    sigma = np.sqrt(target * (1 - target) / k)
    assert abs(np.mean(lost_at == -1) - target) < 4 * sigma
    # the loss hop is geometric-like: P(lost at h) = prod(hops[:h]) (1 - hops[h])
    for h in range(3):
        ph = float(np.prod(hops[:h]) * (1 - hops[h]))
        assert abs(np.mean(lost_at == h) - ph) < 4 * np.sqrt(ph * (1 - ph) / k)
    assert set(np.unique(lost_at)) <= {-1, 0, 1, 2}


def test_sampler_padding_and_extremes():
    rng = np.random.default_rng(3)
    q = np.array([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [1.0, 0.0, 1.0], [0.5, 1.0, 1.0]])
    out = np.stack([sample_deliveries(q, rng) for _ in range(200)])
    assert np.all(out[:, 0] == -1) and np.all(out[:, 1] == 0) and np.all(out[:, 2] == 1)
    assert set(np.unique(out[:, 3])) == {-1, 0}
    assert sample_deliveries(np.zeros((5, 0)), rng).tolist() == [-1] * 5
    with pytest.raises(ValueError):
        sample_deliveries([[1.2]], rng)


def test_single_packet_sampler_matches_batch_stream():
    hops = np.array([0.9, 0.5, 0.7])
    a = [sample_delivery(hops, np.random.default_rng(s)) for s in range(300)]
    b = [int(sample_deliveries(hops[None], np.random.default_rng(s))[0]) for s in range(300)]
    assert a == b
    assert isinstance(a[0], int) and {-1, 0, 1, 2} >= set(a) and len(set(a)) > 1


# ------------------------------------------------------------------- figure


def test_plot_link_curve_writes_png(tmp_path):
    out = plot_link_curve(CFG, tmp_path / "sub" / "pd.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_dense_dijkstra_is_networkx_dijkstra_ties_included():
    """Same distances, settling order and paths as networkx on the same graph (eq 33's search)."""
    from cotrack.channel import dijkstra_dense, lower_triangle

    rng = np.random.default_rng(33)
    for trial in range(600):
        n = int(rng.integers(1, 9))
        kind = trial % 4
        if kind == 0:
            w = rng.uniform(0.0, 3.0, (n, n))  # generic costs
        elif kind == 1:
            w = np.zeros((n, n))  # the lossless radio: every path costs 0
        elif kind == 2:
            w = rng.integers(0, 3, (n, n)).astype(float)  # many exact ties
        else:
            w = rng.uniform(0.0, 1.0, (n, n))
            w[rng.random((n, n)) < 0.4] = np.inf  # missing edges (P underflowed to 0)
        w = np.triu(w, 1)
        w = w + w.T
        iu, ju = np.triu_indices(n, 1)
        keep = np.isfinite(w[iu, ju])
        g = nx.Graph()
        g.add_nodes_from(range(n))
        g.add_weighted_edges_from(zip(iu[keep].tolist(), ju[keep].tolist(), w[iu, ju][keep].tolist()))
        src = int(rng.integers(n))
        dist_nx, paths_nx = nx.single_source_dijkstra(g, src, weight="weight")
        dist, paths = dijkstra_dense(w.tolist(), src)
        assert list(dist.items()) == list(dist_nx.items())
        assert paths == paths_nx
    for n in range(1, 7):
        il = lower_triangle(n)
        for a, b in zip(il, np.tril_indices(n, k=-1)):
            np.testing.assert_array_equal(a, b)
