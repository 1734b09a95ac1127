"""Tests of cotrack.world: the grid city, line of sight and the targets' truth.

Line of sight is checked against an independent reference that samples
points densely along each segment and tests them for being strictly inside a
box (no slab arithmetic).  Rays whose deepest penetration into any building
lies within a few centimetres of zero (grazing a face) are set apart
explicitly, because there the sampled reference itself is not decisive.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cotrack.config import MapConfig, TargetConfig
from cotrack.world import City, RoadTargets, build_city, line_of_sight

SEED = 20210601

# Reference sampling: points at most 2.5 cm apart along each segment.  The
# depth of a point in a box is 1-Lipschitz in its position, so the sampled
# maximum depth is within 1.25 cm of the true one; a 5 cm band around 0 is
# therefore the only place where the reference can be wrong.
_SAMPLE_SPACING_M = 0.025
_BAND_M = 0.05


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def city() -> City:
    return build_city(MapConfig(), np.random.default_rng(SEED))


def _general_city(rng: np.random.Generator, n_boxes: int = 40) -> City:
    """Randomly placed, overlapping boxes (not a grid): exercises the per-box path."""
    n0 = rng.uniform(0, 450, n_boxes)
    e0 = rng.uniform(0, 450, n_boxes)
    boxes = np.column_stack([n0, n0 + rng.uniform(5, 80, n_boxes), e0, e0 + rng.uniform(5, 80, n_boxes),
                             rng.uniform(5, 70, n_boxes)])
    base = build_city(MapConfig(), rng)
    c = City(size_m=500.0, road_spacing_m=100.0, buildings=boxes, intersections=base.intersections,
             road_graph=base.road_graph, max_height=float(boxes[:, 4].max()))
    assert c._table is None  # the factored table would be far larger than 40 boxes
    return c


# -------------------------------------------------------------- reference


def _max_depth_reference(boxes: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Deepest penetration of each segment into any box, by dense sampling.

    The depth of a point in ``[n0, n1] x [e0, e1] x [-h, 0]`` is the
    smallest distance to a face, positive strictly inside, <= 0 outside.  A
    segment is blocked iff its maximum depth is > 0.  Boxes whose bounding
    box misses the segment's bounding box are skipped (they cannot contain
    any point of it).
    """
    lo = np.column_stack([boxes[:, 0], boxes[:, 2], -boxes[:, 4]])
    hi = np.column_stack([boxes[:, 1], boxes[:, 3], np.zeros(len(boxes))])
    out = np.full(len(p0), -np.inf)
    for k in range(len(p0)):
        a, b = p0[k], p1[k]
        smin, smax = np.minimum(a, b), np.maximum(a, b)
        near = np.all((hi >= smin) & (lo <= smax), axis=1)
        if not near.any():
            continue
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / _SAMPLE_SPACING_M)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = a + t * (b - a)
        for l, h in zip(lo[near], hi[near]):
            depth = np.minimum(pts - l, h - pts).min(axis=1)
            out[k] = max(out[k], depth.max())
    return out


def _random_rays(city: City, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """UAV-to-ground rays, random 3D pairs, horizontal and vertical segments."""
    s = city.size_m
    sp = city.road_spacing_m
    parts0, parts1 = [], []
    # UAVs at 80-150 m within 250 m of a ground point; half the ground points
    # on road centre lines, half anywhere (often at the foot of, or inside,
    # a building's footprint).
    m = 1500
    g = rng.uniform(0, s, (m, 2))
    on_road = rng.random(m) < 0.5
    axis = rng.integers(0, 2, m)
    snapped = np.round(g / sp) * sp
    g[on_road, axis[on_road]] = snapped[on_road, axis[on_road]]
    ground = np.column_stack([g, np.zeros(m)])
    uav = np.column_stack([g + rng.uniform(-250, 250, (m, 2)), -rng.uniform(80, 150, m)])
    parts0.append(uav)
    parts1.append(ground)
    # Random 3D pairs up to 200 m apart horizontally, low enough to meet
    # the buildings.
    m = 500
    q = rng.uniform(-50, s + 50, (m, 2))
    parts0.append(np.column_stack([q, -rng.uniform(0, 90, m)]))
    parts1.append(np.column_stack([q + rng.uniform(-200, 200, (m, 2)), -rng.uniform(0, 90, m)]))
    # Horizontal segments (d_down = 0 exactly) and vertical ones (d_n = d_e = 0).
    m = 200
    alt = -rng.uniform(0, 80, m)
    parts0.append(np.column_stack([rng.uniform(0, s, (m, 2)), alt]))
    parts1.append(np.column_stack([rng.uniform(0, s, (m, 2)), alt]))
    m = 100
    ne = rng.uniform(0, s, (m, 2))
    parts0.append(np.column_stack([ne, -rng.uniform(0, 120, m)]))
    parts1.append(np.column_stack([ne, -rng.uniform(0, 120, m)]))
    return np.concatenate(parts0), np.concatenate(parts1)


def _check_against_reference(city: City, p0: np.ndarray, p1: np.ndarray) -> None:
    depth = _max_depth_reference(city.buildings, p0, p1)
    ambiguous = np.abs(depth) < _BAND_M
    # The band must stay a small, explicit exception, not a way out.
    assert ambiguous.mean() < 0.02, ambiguous.mean()
    ref_clear = depth <= 0
    got = line_of_sight(city, p0, p1)
    decided = ~ambiguous
    # Both outcomes well represented, so agreement is informative.
    assert 0.2 < ref_clear[decided].mean() < 0.8
    bad = np.flatnonzero(decided & (got != ref_clear))
    assert bad.size == 0, (bad[:5], p0[bad[:5]], p1[bad[:5]], depth[bad[:5]])
    # Symmetric in the endpoints.
    np.testing.assert_array_equal(line_of_sight(city, p1, p0), got)


# -------------------------------------------------------------------- city


def test_grid_city_layout(city: City) -> None:
    cfg = MapConfig()
    assert city.intersections.shape == (36, 2)
    assert city.buildings.shape == (25, 5)
    assert city.n_lines == 6
    h = city.buildings[:, 4]
    assert np.all((h >= cfg.building_height_m[0]) & (h <= cfg.building_height_m[1]))
    assert city.max_height == pytest.approx(h.max())
    assert h.std() > 5.0  # heights drawn, not constant
    # Every block holds one building filling it minus the road half width.
    w, sp = cfg.road_half_width_m, cfg.road_spacing_m
    n_blk = np.floor(city.buildings[:, 0] / sp)
    e_blk = np.floor(city.buildings[:, 2] / sp)
    assert len({(int(i), int(j)) for i, j in zip(n_blk, e_blk)}) == 25
    np.testing.assert_allclose(city.buildings[:, 0], n_blk * sp + w)
    np.testing.assert_allclose(city.buildings[:, 1], (n_blk + 1) * sp - w)
    np.testing.assert_allclose(city.buildings[:, 2], e_blk * sp + w)
    np.testing.assert_allclose(city.buildings[:, 3], (e_blk + 1) * sp - w)
    # Intersections: all multiples of the spacing in [0, size].
    assert set(map(tuple, city.intersections)) == {(i * sp, j * sp) for i in range(6) for j in range(6)}


def test_road_graph(city: City) -> None:
    g = city.road_graph
    assert g.number_of_nodes() == 36
    assert g.number_of_edges() == 2 * 6 * 5
    for (i, j), data in g.nodes(data=True):
        assert data["pos"] == (100.0 * i, 100.0 * j)
    for u, v, data in g.edges(data=True):
        assert abs(u[0] - v[0]) + abs(u[1] - v[1]) == 1
        assert data["length"] == 100.0


def test_city_seeded() -> None:
    a = build_city(MapConfig(), np.random.default_rng(1))
    b = build_city(MapConfig(), np.random.default_rng(1))
    c = build_city(MapConfig(), np.random.default_rng(2))
    np.testing.assert_array_equal(a.buildings, b.buildings)
    assert not np.array_equal(a.buildings[:, 4], c.buildings[:, 4])


def test_city_rejects_bad_spacing() -> None:
    with pytest.raises(ValueError):
        build_city(MapConfig(size_m=500.0, road_spacing_m=120.0), np.random.default_rng(0))


# ------------------------------------------------------------ line of sight


def test_line_of_sight_matches_reference_grid(city: City) -> None:
    rng = np.random.default_rng(SEED + 1)
    p0, p1 = _random_rays(city, rng)
    assert len(p0) >= 2000
    _check_against_reference(city, p0, p1)


def test_line_of_sight_matches_reference_general_boxes() -> None:
    rng = np.random.default_rng(SEED + 2)
    c = _general_city(rng)
    p0, p1 = _random_rays(c, rng)
    keep = rng.permutation(len(p0))[:600]
    _check_against_reference(c, p0[keep], p1[keep])


def test_line_of_sight_grid_and_general_paths_agree(city: City) -> None:
    """The factored-table path equals the per-box path on the grid city."""
    general = City(size_m=city.size_m, road_spacing_m=city.road_spacing_m, buildings=city.buildings,
                   intersections=city.intersections, road_graph=city.road_graph,
                   max_height=city.max_height)
    object.__setattr__(general, "_table", None)
    rng = np.random.default_rng(SEED + 3)
    p0, p1 = _random_rays(city, rng)
    np.testing.assert_array_equal(line_of_sight(general, p0, p1), line_of_sight(city, p0, p1))


def test_line_of_sight_few_segment_path_equals_vectorised_path(city: City, monkeypatch) -> None:
    """Calls of up to _SMALL_RAYS segments (the simulator's) go through plain floats: same answers."""
    import cotrack.world as world

    rng = np.random.default_rng(SEED + 5)
    p0, p1 = _random_rays(city, rng)
    # Exact touches too: segments ending on roof corners, edges and wall feet.
    b = city.buildings[rng.integers(0, len(city.buildings), 300)]
    corner = np.column_stack([b[:, rng.integers(0, 2)], b[:, 2 + rng.integers(0, 2)], -b[:, 4] * rng.integers(0, 2, 300)])
    above = corner + np.column_stack([rng.uniform(-60, 60, (300, 2)), -rng.uniform(0, 120, 300)])
    p0, p1 = np.concatenate([p0, above, corner]), np.concatenate([p1, corner, corner])  # zero-length too
    chunks = [slice(s, s + k) for s, k in zip(range(0, len(p0), 7), rng.integers(1, world._SMALL_RAYS + 1, len(p0)))]
    few = np.concatenate([line_of_sight(city, p0[c], p1[c]) for c in chunks])
    covered = np.concatenate([np.arange(len(p0))[c] for c in chunks])
    monkeypatch.setattr(world, "_SMALL_RAYS", -1)  # everything through the arrays
    np.testing.assert_array_equal(few, line_of_sight(city, p0[covered], p1[covered]))
    assert 0.1 < few.mean() < 0.9


def _building(city: City, i: int, j: int) -> np.ndarray:
    """The building of block (i, j) (north index i, east index j)."""
    b = city.buildings
    k = np.flatnonzero((b[:, 0] < (i + 0.5) * 100) & (b[:, 1] > (i + 0.5) * 100)
                       & (b[:, 2] < (j + 0.5) * 100) & (b[:, 3] > (j + 0.5) * 100))
    assert k.size == 1
    return b[k[0]]


def test_hand_built_cases(city: City) -> None:
    n0, n1, e0, e1, h = _building(city, 2, 3)
    nc, ec = (n0 + n1) / 2, (e0 + e1) / 2
    tallest = city.buildings[np.argmax(city.buildings[:, 4])]
    tn = (tallest[0] + tallest[1]) / 2
    cases = [
        # A ray touching the south roof edge (n = n0, down = -h) from below
        # the roof outside to above the roof: touches, never enters.
        ((n0 - 20.0, ec, -h + 20.0), (n0 + 20.0, ec, -h - 20.0), True),
        # The same line pushed 1 cm into the building is blocked.
        ((n0 - 20.0 + 0.01, ec, -h + 20.0), (n0 + 20.0 + 0.01, ec, -h - 20.0), False),
        # Touching the roof corner vertex diagonally.
        ((n0 - 10.0, e0 - 10.0, -h + 10.0), (n0 + 10.0, e0 + 10.0, -h - 10.0), True),
        # Skimming along the roof plane.
        ((n0 - 30.0, ec, -h), (n1 + 30.0, ec, -h), True),
        # Along street centre lines at 2 m, past every building.
        ((300.0, -50.0, -2.0), (300.0, 550.0, -2.0), True),
        ((-50.0, 200.0, -2.0), (550.0, 200.0, -2.0), True),
        # Along a wall's plane, inside the street.
        ((n1, -50.0, -5.0), (n1, 550.0, -5.0), True),
        # Through the building's middle, horizontally and from a UAV.
        ((nc, e0 - 30.0, -h / 2), (nc, e1 + 30.0, -h / 2), False),
        ((nc - 150.0, ec, -120.0), (nc + 60.0, ec, 0.0), False),
        # Straight down to the street at the foot of the north wall, and to
        # a point 1 cm from it: clear.
        ((n1, ec, -120.0), (n1, ec, 0.0), True),
        ((n1 + 0.01, ec, -120.0), (n1 + 0.01, ec, 0.0), True),
        # Straight down just inside the wall: through the building.
        ((n1 - 0.01, ec, -120.0), (n1 - 0.01, ec, 0.0), False),
        # Straight down onto the roof: ends on it, clear; to the ground under it: blocked.
        ((nc, ec, -120.0), (nc, ec, -h), True),
        ((nc, ec, -120.0), (nc, ec, 0.0), False),
        # A ground point at the foot of a wall seen from across the street.
        ((n1 + 20.0, ec, -3.0), (n1, ec, 0.0), True),
        # High above every roof.
        ((-100.0, -100.0, -(city.max_height + 1.0)), (600.0, 600.0, -(city.max_height + 1.0)), True),
        # Exactly on the ground, across a footprint: touches only the base.
        ((nc, e0 - 30.0, 0.0), (nc, e1 + 30.0, 0.0), True),
        # Just under and just over the tallest roof, horizontally across it.
        ((tn, -50.0, -(city.max_height - 0.5)), (tn, 550.0, -(city.max_height - 0.5)), False),
        ((tn, -50.0, -(city.max_height + 0.5)), (tn, 550.0, -(city.max_height + 0.5)), True),
    ]
    p0 = np.array([c[0] for c in cases])
    p1 = np.array([c[1] for c in cases])
    expect = np.array([c[2] for c in cases])
    np.testing.assert_array_equal(line_of_sight(city, p0, p1), expect)
    np.testing.assert_array_equal(line_of_sight(city, p1, p0), expect)
    # The reference agrees on the cases that are not exact touches.
    depth = _max_depth_reference(city.buildings, p0, p1)
    decided = np.abs(depth) >= 0.004
    np.testing.assert_array_equal((depth <= 0)[decided], expect[decided])


def test_line_of_sight_broadcasting(city: City) -> None:
    rng = np.random.default_rng(SEED + 4)
    uav = np.column_stack([rng.uniform(-100, 600, (7 * 3, 2)), -rng.uniform(80, 150, 7 * 3)]).reshape(7, 3, 1, 3)
    tgt = np.column_stack([rng.uniform(0, 500, (4, 2)), np.zeros(4)]).reshape(1, 1, 4, 3)
    out = line_of_sight(city, uav, tgt)
    assert out.shape == (7, 3, 4) and out.dtype == bool
    flat = line_of_sight(city, np.broadcast_to(uav, (7, 3, 4, 3)).reshape(-1, 3),
                         np.broadcast_to(tgt, (7, 3, 4, 3)).reshape(-1, 3))
    np.testing.assert_array_equal(out.ravel(), flat)
    assert line_of_sight(city, uav[0, 0, 0], tgt[0, 0, 0]).shape == ()
    assert line_of_sight(city, uav[:, 0, 0], tgt[0, 0, 0]).shape == (7,)
    assert line_of_sight(city, np.zeros((0, 3)), tgt[0, 0, 0]).shape == (0,)
    with pytest.raises(ValueError):
        line_of_sight(city, np.zeros((4, 2)), np.zeros((4, 2)))


# ----------------------------------------------------------------- targets


def _on_road(pos: np.ndarray, sp: float, size: float) -> np.ndarray:
    g = pos / sp
    off = np.abs(g - np.round(g)) * sp
    inside = np.all((pos >= -1e-9) & (pos <= size + 1e-9), axis=1)
    return (off.min(axis=1) < 1e-6) & inside


def _roads_cfg(count: int = 12) -> TargetConfig:
    return TargetConfig(count=count, motion="roads", speed_mps=(2.0, 5.0), start="random")


def test_random_starts_distinct_intersections(city: City) -> None:
    t = RoadTargets.from_config(city, _roads_cfg(20), np.random.default_rng(SEED))
    assert t.pos.shape == (20, 2) and t.vel.shape == (20, 2)
    assert len({tuple(p) for p in t.pos}) == 20
    assert set(map(tuple, t.pos)) <= set(map(tuple, city.intersections))
    assert np.all((t.speed >= 2.0) & (t.speed <= 5.0))
    np.testing.assert_allclose(np.hypot(t.vel[:, 0], t.vel[:, 1]), t.speed)
    # More targets than intersections: repeats allowed.
    many = RoadTargets.from_config(city, _roads_cfg(50), np.random.default_rng(SEED))
    assert len(many) == 50


def test_roads_stay_on_roads_and_keep_speed(city: City) -> None:
    rng = np.random.default_rng(SEED + 5)
    t = RoadTargets.from_config(city, _roads_cfg(15), rng)
    dt = 0.7
    for _ in range(1500):
        p0, v0 = t.pos.copy(), t.vel.copy()
        t.step(dt, rng)
        assert _on_road(t.pos, 100.0, 500.0).all()
        # Path length this step: with at most one 90-degree turn per step
        # (speed * dt < spacing) it is the L1 displacement.
        travelled = np.abs(t.pos - p0).sum(axis=1)
        np.testing.assert_allclose(travelled, t.speed * dt, rtol=0, atol=1e-9)
        # Straight runs: Euclidean displacement equals speed * dt too.
        same = np.all(np.isclose(t.vel, v0), axis=1)
        np.testing.assert_allclose(np.hypot(*(t.pos - p0)[same].T), t.speed[same] * dt, atol=1e-9)
        np.testing.assert_allclose(np.hypot(t.vel[:, 0], t.vel[:, 1]), t.speed)
        # Velocity is along a road.
        assert np.all(np.min(np.abs(t.vel), axis=1) == 0.0)


def _classify_turns(t: RoadTargets, rng: np.random.Generator, steps: int, dt: float):
    """Observe (node, choice) at every intersection crossing from kinematics alone.

    Choice 0: forward, 1: left, 2: right (facing north, left is west).
    """
    sp = t.city.road_spacing_m
    events = []
    for _ in range(steps):
        p0, v0 = t.pos.copy(), t.vel.copy()
        t.step(dt, rng)
        h0 = v0 / np.hypot(v0[:, 0], v0[:, 1])[:, None]
        h1 = t.vel / np.hypot(t.vel[:, 0], t.vel[:, 1])[:, None]
        s0 = (p0 * h0).sum(axis=1)  # signed coordinate along the old heading
        nxt = sp * np.floor(s0 / sp + 1.0 + 1e-12)
        crossed = s0 + t.speed * dt >= nxt - 1e-9
        for k in np.flatnonzero(crossed):
            node = p0[k] + h0[k] * (nxt[k] - s0[k])
            dn, de = h0[k]
            if np.allclose(h1[k], h0[k]):
                choice = 0
            elif np.allclose(h1[k], [de, -dn]):
                choice = 1
            elif np.allclose(h1[k], [-de, dn]):
                choice = 2
            else:
                choice = 3  # U-turn: must never happen
            events.append((np.round(node / sp).astype(int), choice))
    return events


def test_turns_uniform_and_never_leave_map(city: City) -> None:
    rng = np.random.default_rng(SEED + 6)
    t = RoadTargets.from_config(city, _roads_cfg(20), rng)
    events = _classify_turns(t, rng, steps=2500, dt=2.0)
    nodes = np.array([e[0] for e in events])
    choices = np.array([e[1] for e in events])
    assert np.all(choices != 3)
    interior = np.all((nodes > 0) & (nodes < 5), axis=1)
    counts = np.bincount(choices[interior], minlength=3)
    n = counts.sum()
    assert n > 1500
    # Chi-square goodness of fit to (1/3, 1/3, 1/3), 2 dof: 13.8 is p = 0.001.
    chi2 = ((counts - n / 3) ** 2 / (n / 3)).sum()
    assert chi2 < 13.8, counts
    # On the border, every option taken points into the map and each of the
    # two allowed options occurs.
    border = ~interior
    assert border.sum() > 500
    assert np.bincount(choices[border], minlength=3).min() > 0


def test_long_step_equals_many_short_steps(city: City) -> None:
    """A step spanning several intersections is exact: one target, same draws."""
    for seed in range(5):
        cfg = TargetConfig(count=1, motion="roads", speed_mps=(4.0, 5.0), start="random")
        a = RoadTargets.from_config(city, cfg, np.random.default_rng(seed))
        b = RoadTargets.from_config(city, cfg, np.random.default_rng(seed))
        ra, rb = np.random.default_rng(100 + seed), np.random.default_rng(100 + seed)
        a.step(400.0, ra)  # ~ 18 intersections in one step
        for _ in range(400):
            b.step(1.0, rb)
        np.testing.assert_allclose(a.pos, b.pos, atol=1e-6)
        np.testing.assert_allclose(a.vel, b.vel)
        assert _on_road(a.pos, 100.0, 500.0).all()


def test_mid_edge_start_and_given_starts(city: City) -> None:
    cfg = TargetConfig(count=3, motion="roads", speed_mps=(3.0, 3.0), start=[(0.0, 250.0), (350.0, 500.0),
                                                                            (200.0, 300.0)])
    t = RoadTargets.from_config(city, cfg, np.random.default_rng(SEED))
    np.testing.assert_allclose(t.pos, [[0.0, 250.0], [350.0, 500.0], [200.0, 300.0]])
    assert t.vel[0, 0] == 0.0 and abs(t.vel[0, 1]) == 3.0   # along the east-west road n = 0
    assert t.vel[1, 1] == 0.0 and abs(t.vel[1, 0]) == 3.0   # along the north-south road e = 500
    with pytest.raises(ValueError):
        RoadTargets.from_config(city, TargetConfig(count=1, motion="roads", start=[(150.0, 250.0)]),
                                np.random.default_rng(0))


def test_straight_and_static(city: City) -> None:
    cfg = TargetConfig(count=2, motion="straight", speed_mps=(2.0, 5.0), start=[(490.0, 0.0), (100.0, 100.0)],
                       heading_deg=[90.0, 45.0])
    rng = np.random.default_rng(SEED)
    t = RoadTargets.from_config(city, cfg, rng)
    p0 = t.pos.copy()
    for _ in range(300):
        t.step(1.0, rng)
    disp = t.pos - p0
    np.testing.assert_allclose(disp, 300.0 * t.vel, atol=1e-9)
    np.testing.assert_allclose(t.vel[0] / t.speed[0], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(t.vel[1] / t.speed[1], [math.sqrt(0.5)] * 2, atol=1e-12)
    assert t.pos[0, 1] > 500.0  # leaves the map east, off the roads
    s = RoadTargets.from_config(city, TargetConfig(count=4, motion="static"), rng)
    p0 = s.pos.copy()
    for _ in range(50):
        s.step(1.0, rng)
    np.testing.assert_array_equal(s.pos, p0)
    np.testing.assert_array_equal(s.vel, 0.0)


def test_same_seed_same_trajectory(city: City) -> None:
    def run(seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        t = RoadTargets.from_config(city, _roads_cfg(9), rng)
        out = []
        for _ in range(300):
            t.step(1.5, rng)
            out.append(t.truth_state())
        return np.array(out)
    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_truth_state_order(city: City) -> None:
    t = RoadTargets.from_config(city, _roads_cfg(5), np.random.default_rng(SEED))
    x = t.truth_state()
    assert x.shape == (5, 4)
    np.testing.assert_array_equal(x[:, 0], t.pos[:, 0])
    np.testing.assert_array_equal(x[:, 1], t.vel[:, 0])
    np.testing.assert_array_equal(x[:, 2], t.pos[:, 1])
    np.testing.assert_array_equal(x[:, 3], t.vel[:, 1])
