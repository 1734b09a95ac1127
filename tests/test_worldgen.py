"""Tests of cotrack.worldgen: seeded streams and the shared initial conditions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cotrack.config import load_scenario, scenario_from_dict
from cotrack.worldgen import STREAMS, initial_conditions, rng_stream, rng_streams, uav_altitudes


def _scenario(**tables):
    base = {"uavs": {"count": 3}, "targets": {"count": 4}, "mission": {"seed": 11}}
    for k, v in tables.items():
        base[k] = {**base.get(k, {}), **v}
    return scenario_from_dict(base)


def _arrays(ini):
    """Every number of an Initial, flattened into named arrays."""
    u, g = ini.uavs, ini.gimbals
    return {
        "buildings": ini.city.buildings, "target_pos": ini.targets.pos, "target_vel": ini.targets.vel,
        "n": u.n, "e": u.e, "chi": u.chi, "roll": u.roll, "alt": u.alt, "az": g.az, "el": g.el,
        "home": ini.home, "target_ids": ini.target_ids, "uav_ids": ini.uav_ids,
    }


# ------------------------------------------------------------------ streams


def test_stream_names_are_fixed_and_match_spawned_children():
    assert STREAMS == ("map", "targets", "uavs", "motion", "camera", "radio", "planner")
    seed = 987654321
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    streams = rng_streams(seed)
    assert list(streams) == list(STREAMS)
    for name, child in zip(STREAMS, children):
        # Stream i is the i-th spawned child: appending a stream changes none of these.
        expect = np.random.Generator(np.random.PCG64(child)).integers(0, 2**62, size=8)
        assert np.array_equal(streams[name].integers(0, 2**62, size=8), expect)


def test_streams_are_distinct_and_do_not_interact():
    seed = 5
    first = {name: rng_stream(seed, name).standard_normal(64) for name in STREAMS}
    for a in STREAMS:
        for b in STREAMS:
            if a < b:
                assert not np.allclose(first[a], first[b])
    # Draining the camera stream first does not change what the targets stream gives.
    streams = rng_streams(seed)
    streams["camera"].standard_normal(10_000)
    assert np.array_equal(streams["targets"].standard_normal(64), first["targets"])
    # Sub-streams are disjoint from their parent and from each other.
    sub1, sub2 = rng_stream(seed, "planner", 1).random(16), rng_stream(seed, "planner", 2).random(16)
    assert not np.allclose(sub1, sub2)
    assert not np.allclose(sub1, rng_stream(seed, "planner").random(16))
    with pytest.raises(ValueError, match="unknown random stream"):
        rng_stream(seed, "weather")


# ------------------------------------------------------------------ initial conditions


def test_same_scenario_gives_identical_initial_conditions():
    s = load_scenario("urban-5x9")
    a, b = _arrays(initial_conditions(s)), _arrays(initial_conditions(s))
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_different_seeds_differ():
    a = _arrays(initial_conditions(_scenario(mission={"seed": 1})))
    b = _arrays(initial_conditions(_scenario(mission={"seed": 2})))
    for k in ("buildings", "target_vel", "n", "e", "chi"):
        assert not np.array_equal(a[k], b[k]), k


def test_random_target_starts_keep_north_of_the_limit():
    """Scenario II case 3's targets start far from the ground station (the north half of the city)."""
    s = load_scenario("urban-5x9")
    assert s.targets.start_min_north_m == 300.0
    starts = np.vstack([initial_conditions(s.replace(**{"mission.seed": k})).targets.pos for k in range(10)])
    assert starts[:, 0].min() >= 300.0 and set(np.unique(starts[:, 0])) == {300.0, 400.0, 500.0}
    # and the UAVs start near them, far from the ground station too
    uav_n = np.concatenate([initial_conditions(s.replace(**{"mission.seed": k})).uavs.n for k in range(10)])
    assert uav_n.min() > 300.0 - s.uavs.start_spread_m - 1e-6
    # without the limit the starts cover the whole city
    free = np.vstack([initial_conditions(s.replace(**{"mission.seed": k, "targets.start_min_north_m": 0.0}))
                      .targets.pos for k in range(10)])
    assert free[:, 0].min() == 0.0


def test_map_seed_changes_only_the_city():
    a = initial_conditions(_scenario(map={"seed": 100}))
    b = initial_conditions(_scenario(map={"seed": 101}))
    assert not np.array_equal(a.city.buildings[:, 4], b.city.buildings[:, 4])
    # The targets' and UAVs' streams come from mission.seed, not from the map's.
    assert np.array_equal(a.targets.pos, b.targets.pos)
    assert np.array_equal(a.targets.vel, b.targets.vel)
    assert np.array_equal(a.uavs.n, b.uavs.n) and np.array_equal(a.uavs.chi, b.uavs.chi)


def test_initial_targets_are_fresh_objects():
    s = _scenario()
    a, b = initial_conditions(s), initial_conditions(s)
    assert a.targets is not b.targets
    pos0 = b.targets.pos.copy()
    a.targets.step(30.0, np.random.default_rng(0))
    assert np.array_equal(b.targets.pos, pos0)
    assert not np.array_equal(a.targets.pos, pos0)


@pytest.mark.parametrize("seed", range(25))
def test_random_starts_inside_keep_in_and_near_their_target(seed):
    # A small margin and a wide spread make many candidates fall outside the box.
    s = _scenario(uavs={"count": 6, "start_spread_m": 250.0}, keep_in={"margin_m": 0.0,
                                                                      "include_ground_station": False},
                  mission={"seed": seed})
    ini = initial_conditions(s)
    n0, n1, e0, e1 = s.keep_in_box()
    u = ini.uavs
    assert np.all((u.n >= n0) & (u.n <= n1) & (u.e >= e0) & (u.e <= e1))
    centres = ini.targets.pos[np.arange(6) % len(ini.targets)]
    dist = np.hypot(u.n - centres[:, 0], u.e - centres[:, 1])
    assert np.all(dist <= 250.0 + 1e-9)
    assert np.all((u.chi > -math.pi) & (u.chi <= math.pi))
    assert np.array_equal(ini.home, np.column_stack([u.n, u.e]))
    assert np.all(u.roll == 0.0)


def test_random_starts_fill_the_disc():
    # Pooled over seeds, the start-to-target distance is distributed like the
    # radius of a uniform point in a disc: P(r <= R/2) = 1/4.
    dists = []
    for seed in range(200):
        s = _scenario(uavs={"count": 2, "start_spread_m": 100.0}, mission={"seed": seed})
        ini = initial_conditions(s)
        c = ini.targets.pos[:2]
        dists.extend(np.hypot(ini.uavs.n - c[:, 0], ini.uavs.e - c[:, 1]))
    frac = np.mean(np.asarray(dists) <= 50.0)
    # 400 samples: std of the fraction is sqrt(0.25 * 0.75 / 400) = 0.022; allow 4 sigma.
    assert abs(frac - 0.25) < 0.087


def test_auto_altitudes_above_tallest_building_and_separated():
    s = _scenario(uavs={"count": 5, "altitude_clearance_m": 25.0, "altitude_step_m": 7.0})
    ini = initial_conditions(s)
    alt = ini.uavs.alt
    assert np.all(alt > ini.city.max_height)
    assert np.all(alt >= s.map.building_height_m[1] + 25.0)
    assert np.allclose(np.diff(alt), 7.0)
    assert np.array_equal(uav_altitudes(s), alt)


def test_given_starts_and_altitudes_are_used():
    s = _scenario(uavs={"count": 2, "start": [[10.0, 20.0, 90.0], [-50.0, 600.0, 270.0]],
                        "altitude_m": [120.0, 150.0]})
    ini = initial_conditions(s)
    assert np.allclose(ini.uavs.n, [10.0, -50.0]) and np.allclose(ini.uavs.e, [20.0, 600.0])
    assert np.allclose(ini.uavs.chi, [math.pi / 2, -math.pi / 2])
    assert np.allclose(ini.uavs.alt, [120.0, 150.0])


def test_ids_and_gimbals():
    s = _scenario(gimbal={"el_limits_deg": [0.0, 80.0]})
    ini = initial_conditions(s)
    assert ini.target_ids.tolist() == [1, 2, 3, 4]
    assert ini.uav_ids.tolist() == [1, 2, 3]
    assert np.all(ini.gimbals.az == 0.0)
    # Straight down, clipped to the elevation limit.
    assert np.allclose(ini.gimbals.el, math.radians(80.0))


def test_no_targets_starts_near_the_map_centre():
    s = _scenario(targets={"count": 0}, uavs={"count": 2, "start_spread_m": 40.0})
    ini = initial_conditions(s)
    assert len(ini.targets) == 0 and ini.target_ids.size == 0
    c = s.map.size_m / 2
    assert np.all(np.hypot(ini.uavs.n - c, ini.uavs.e - c) <= 40.0)
