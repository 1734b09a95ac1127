"""Tests of the lossy relay radio (thesis eqs 30-33) in gcs/radio.py."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
from scipy import stats

from cotrack import channel
from cotrack.config import Scenario
from gcs.radio import STATION, Radio, truncated_normal

GS = (-275.0, 250.0)


def _scenario(**changes) -> Scenario:
    base = {"ground_station.position_m": list(GS), "ground_station.altitude_m": 2.0}
    base.update(changes)
    return Scenario().replace(**base)


# A relay geometry: UAV 1 half-way, UAV 2 over the far edge of the city, UAV 3 off to the side.
RELAY = {1: [100.0, 250.0, -100.0], 2: [480.0, 250.0, -110.0], 3: [300.0, 0.0, -120.0]}


def _radio(seed: int = 0, positions=RELAY, **changes) -> Radio:
    r = Radio(_scenario(**changes), sorted(positions), np.random.default_rng(seed))
    r.update_positions(0.0, positions)
    return r


def _node_positions(radio: Radio) -> np.ndarray:
    return np.array([radio.position(lab) for lab in radio.labels])


def _check_conservation(radio: Radio) -> None:
    for key, c in radio.link_counts.items():
        assert c.sent == c.delivered + c.dropped, key
    for key, c in radio.flow_counts.items():
        assert c.in_flight >= 0, key
        assert c.sent == c.delivered + c.dropped + c.in_flight, key
    assert sum(c.in_flight for c in radio.flow_counts.values()) == radio.in_flight


# ------------------------------------------------------------------ counters


def test_counts_conserved_per_link_and_end_to_end_at_every_step():
    radio = _radio(seed=1, **{"channel.latency_s": 0.05, "channel.jitter_s": 0.03})
    rng = np.random.default_rng(2)
    delivered = 0
    for k in range(300):
        t = 0.01 * k
        # UAVs drift so that the routes change over the run.
        radio.update_positions(t, {u: np.add(p, [0.0, 3.0 * k, 0.0]) for u, p in RELAY.items()})
        radio.send(("pkt", k), t, int(rng.integers(1, 4)))
        delivered += len(radio.deliveries(t))
        _check_conservation(radio)
    delivered += len(radio.deliveries(math.inf))
    _check_conservation(radio)
    assert radio.in_flight == 0
    assert delivered == sum(c.delivered for c in radio.flow_counts.values())
    # each packet is copied to the 2 other agents and the station
    assert sum(c.sent for c in radio.flow_counts.values()) == 300 * 3
    # a copy lost on hop k transmitted exactly k + 1 hops, a delivered one all of its hops
    assert sum(c.dropped for c in radio.link_counts.values()) == sum(c.dropped for c in radio.flow_counts.values())


def test_unpositioned_uav_is_not_routed_and_counted_dropped():
    r = Radio(_scenario(), [1, 2], np.random.default_rng(0))
    r.update_positions(0.0, {1: [0.0, 250.0, -100.0]})
    assert r.path_to_station(2) == [] and r.link_probability(2) == 0.0
    r.send("x", 0.0, 2)
    c = r.flow_counts[(2, STATION)]
    assert (c.sent, c.dropped, c.delivered) == (1, 1, 0)
    assert not r.link_counts  # nothing went on the air
    _check_conservation(r)


# ------------------------------------------------------------------ routing


def test_station_paths_are_channel_best_paths():
    radio = _radio()
    pos = _node_positions(radio)
    prob, paths = channel.best_paths(pos, radio.cfg, gs_index=0)
    for k, uav in enumerate(radio.uav_ids, start=1):
        assert radio.path_to_station(uav) == [radio.labels[i] for i in paths[k]]
        assert radio.link_probability(uav) == pytest.approx(prob[k], rel=1e-12)
    # the far UAV relays through UAV 1, which beats its direct link
    assert radio.path_to_station(2) == [2, 1, STATION]
    assert radio.link_probability(2) > float(channel.link_probability(np.linalg.norm(pos[2] - pos[0]), radio.cfg))


def test_packets_follow_the_best_path_hop_by_hop():
    radio = _radio(seed=3)
    for k in range(200):
        radio.send(k, 0.0, 2, recipients=[STATION])
    used = set(radio.link_counts)
    assert used == {(2, 1), (1, STATION)}
    # every packet tries the first hop; only those that survived it try the second
    first, second = radio.link_counts[(2, 1)], radio.link_counts[(1, STATION)]
    assert first.sent == 200 and second.sent == first.delivered


def test_uav_to_uav_path_is_dijkstra_on_minus_log_p():
    radio = _radio()
    pos = _node_positions(radio)
    pm = channel.link_matrix(pos, radio.cfg)
    g = nx.Graph()
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            g.add_edge(i, j, weight=-math.log(pm[i, j]))
    for a in radio.uav_ids:
        for b in radio.uav_ids:
            if a == b:
                continue
            ia, ib = radio.labels.index(a), radio.labels.index(b)
            best = nx.dijkstra_path_length(g, ia, ib)
            mine = radio.path(a, b)
            assert mine[0] == a and mine[-1] == b
            cost = -np.log(radio.hop_probabilities(mine)).sum()
            assert cost == pytest.approx(best, rel=1e-9)
            assert cost <= -math.log(pm[ia, ib]) + 1e-12  # never worse than the direct link


def test_routes_computed_once_per_time_step(monkeypatch):
    calls = []
    real = channel.best_paths

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(channel, "best_paths", counting)
    radio = _radio()
    for k in range(50):
        radio.send(k, 0.0, 1 + k % 3)
        radio.link_probabilities()
        radio.path_to_station(2)
    assert len(calls) == 1 and radio.route_computations == 1
    radio.update_positions(0.1, {u: np.add(p, [1.5, 0.0, 0.0]) for u, p in RELAY.items()})
    for k in range(50):
        radio.send(k, 0.1, 1 + k % 3)
    assert len(calls) == 2 and radio.route_computations == 2
    # an update that repeats the same positions does not invalidate the routes
    radio.update_positions(0.1, {u: np.add(p, [1.5, 0.0, 0.0]) for u, p in RELAY.items()})
    radio.send("y", 0.1, 1)
    assert len(calls) == 2


# ------------------------------------------------------------- statistics


@pytest.mark.parametrize("uav", [1, 2, 3])
def test_station_delivery_ratio_matches_path_probability(uav):
    """Eq 31: a multi-hop path delivers with the product of its hops' probabilities."""
    n = 4000
    radio = _radio(seed=10 + uav)
    for k in range(n):
        radio.send(k, 0.0, uav, recipients=[STATION])
    radio.deliveries(math.inf)
    p = radio.link_probability(uav)
    assert 0.05 < p < 0.98  # the geometry makes the test informative
    ratio = radio.delivery_ratio(uav)
    assert abs(ratio - p) <= 4.0 * math.sqrt(p * (1.0 - p) / n)


def test_per_link_drop_rate_matches_eq30():
    n = 3000
    radio = _radio(seed=5)
    for k in range(n):
        radio.send(k, 0.0, 2, recipients=[STATION])
    for (a, b), c in radio.link_counts.items():
        p = float(radio.hop_probabilities([a, b])[0])
        assert abs(c.delivered / c.sent - p) <= 4.0 * math.sqrt(p * (1.0 - p) / c.sent)


def test_lossless_delivers_everything_with_latency():
    radio = _radio(seed=0, **{"channel.lossless": True, "channel.latency_s": 0.03, "channel.jitter_s": 0.0})
    far = {1: [0.0, 0.0, -100.0], 2: [5000.0, 5000.0, -100.0], 3: [-5000.0, 4000.0, -100.0]}
    radio.update_positions(0.0, far)
    for k in range(100):
        radio.send(k, 0.0, 1 + k % 3)
    assert radio.deliveries(0.0) == []  # latency: nothing arrives at once
    got = radio.release(math.inf)
    assert len(got) == 300
    assert all(d.t_due == pytest.approx(d.hops * 0.03) for d in got)
    assert all(c.dropped == 0 for c in radio.link_counts.values())
    assert all(radio.delivery_ratio(u) == 1.0 for u in radio.uav_ids)


def test_jitter_reorders_but_delivers_each_packet_once_and_never_early():
    radio = _radio(seed=7, **{"channel.lossless": True, "channel.latency_s": 0.02, "channel.jitter_s": 0.02})
    n = 400
    for k in range(n):
        radio.send(k, 0.001 * k, 1, recipients=[STATION])
    got = []
    t = 0.0
    while radio.in_flight:
        t += 0.005
        got.extend(radio.release(t))
        assert all(d.t_due <= t for d in got)
    seqs = [d.msg for d in got]
    assert sorted(seqs) == list(range(n))  # each exactly once
    assert any(b < a for a, b in zip(seqs, seqs[1:]))  # some overtook others
    assert all(d.t_due >= d.t_sent for d in got)  # hop latencies are truncated at 0
    times = [d.t_due for d in got]
    assert times == sorted(times)  # released in arrival order


def test_truncated_normal_is_nonnegative_with_the_truncated_mean():
    rng = np.random.default_rng(11)
    m, s, n = 0.02, 0.015, 20000
    x = truncated_normal(m, s, (n,), rng)
    assert x.min() >= 0.0
    dist = stats.truncnorm((0.0 - m) / s, np.inf, loc=m, scale=s)
    assert abs(x.mean() - dist.mean()) <= 4.0 * dist.std() / math.sqrt(n)
    assert np.all(truncated_normal(0.01, 0.0, (5,), rng) == 0.01)


def test_same_seed_same_outcomes():
    def run(seed):
        radio = _radio(seed=seed)
        for k in range(200):
            radio.send(k, 0.0, 1 + k % 3)
        return [(d.recipient, d.msg, d.t_due) for d in radio.release(math.inf)]

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_lossless_routes_are_recomputed_only_when_a_node_joins():
    """With P = 1 on every link the routes do not depend on the distances (eqs 30-33)."""
    r = Radio(_scenario(**{"channel.lossless": True}), [1, 2, 3], np.random.default_rng(0))
    r.update_positions(0.0, {1: RELAY[1], 2: RELAY[2]})
    assert r.path_to_station(1) == [1, STATION] and r.path(1, 2) == [1, 2] and r.path_to_station(3) == []
    assert r.route_computations == 1
    for k in range(1, 20):  # the UAVs move: nothing to recompute
        r.update_positions(0.1 * k, {u: np.add(RELAY[u], [3.0 * k, 0.0, 0.0]) for u in (1, 2)})
        r.send(k, 0.1 * k, 1)
    assert r.route_computations == 1
    r.update_positions(2.0, {3: RELAY[3]})  # UAV 3 joins
    assert r.path(3, 2) == [3, 2] and r.link_probability(3) == 1.0 and r.route_computations == 2
    assert r.positions_time == 2.0 and r.position(1) is not None


def test_fanout_uses_the_channel_hop_probabilities_and_release_matches_deliveries():
    radio = _radio(seed=5)
    pos = _node_positions(radio)
    src = radio._index[2]
    dests = tuple(i for i in range(len(radio.labels)) if i != src)
    fan = radio._fanout(src, dests)
    for path, row, hops in zip(fan.paths, fan.q_rows, fan.n_hops):
        assert hops == len(path) - 1
        np.testing.assert_array_equal(row[:hops], channel.hop_probabilities(path, pos, radio.cfg))
        assert all(v == 1.0 for v in row[hops:])
    twin = _radio(seed=5)
    for k in range(40):
        radio.send(k, 0.01 * k, 1 + k % 3)
        twin.send(k, 0.01 * k, 1 + k % 3)
    for t in (0.1, 0.3, math.inf):
        full = radio.release(t)
        assert [(d.recipient, d.msg) for d in full] == twin.deliveries(t)
        assert all(d.t_sent <= d.t_due <= t for d in full)
        assert [d.t_due for d in full] == sorted(d.t_due for d in full)
    assert radio.counters() == twin.counters()
