"""Tests of the simulator core (sim_bridge.core) and its orbit guidance (sim_bridge.guidance).

Physical properties (turn radius, roll tracking, failsafe and RTL orbits,
camera pointing, visibility) are checked on the truth; the MAVLink face is
checked message by message, including a wire round trip of every emitted
message and random garbage input.
"""

from __future__ import annotations

import functools
import math
import struct
from collections import Counter, defaultdict

import numpy as np
import pymap3d
import pytest
from scipy.spatial.transform import Rotation

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack import camera, world
from cotrack.aircraft import AircraftState, G, step_aircraft
from cotrack.config import scenario_from_dict
from cotrack.geometry import los_az_el, wrap_angle
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from cotrack.nodes import stamp
from cotrack.worldgen import rng_stream
from sim_bridge import guidance
from sim_bridge.core import MODE_GUIDED, MODE_LOITER, MODE_RTL, PARAMS, SimBridgeCore

D = load_dialect()
AGENT1 = (codec.AGENT_SYSID(1), codec.AGENT_COMPID)
GCS_ID = (255, 190)  # an external ground station (MAVProxy / QGroundControl)


def _scenario(**tables):
    base = {
        "uavs": {"count": 1, "start": [[0.0, 0.0, 0.0]], "altitude_m": [100.0]},
        "targets": {"count": 1, "motion": "static", "start": [[3000.0, 3000.0]]},
        "mission": {"seed": 3, "command_timeout_s": 5.0},
    }
    for k, v in tables.items():
        base[k] = {**base.get(k, {}), **v}
    return scenario_from_dict(base)


def _msg(m, src=AGENT1):
    return stamp(m, *src)


def _roll_msg(roll, target=1, src=AGENT1):
    q = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]
    return _msg(D.MAVLink_set_attitude_target_message(0, target, 1, 0b0100_0111, q, 0.0, 0.0, 0.0, 0.0), src)


def _gimbal_msg(pitch, yaw, flags=D.GIMBAL_MANAGER_FLAGS_YAW_LOCK, target=1):
    return _msg(D.MAVLink_gimbal_manager_set_pitchyaw_message(target, 1, flags, 0, pitch, yaw,
                                                              math.nan, math.nan))


def _command(cmd, *params, target=1, src=GCS_ID):
    p = list(params) + [0.0] * (7 - len(params))
    return _msg(D.MAVLink_command_long_message(target, 1, cmd, 0, *p), src)


def _run(sim, t_end, step=0.1, commands=None):
    """Tick to ``t_end``; ``commands(sim, t)`` returns messages handled after each tick."""
    out = []
    k0 = int(round(sim.time / step))
    for k in range(k0, int(round(t_end / step)) + 1):
        t = k * step
        out.extend(sim.tick(t))
        if commands is not None:
            for m in commands(sim, t):
                out.extend(sim.handle(m, t))
    return out


def _of(out, mtype, dest=None):
    return [o.msg for o in out if o.msg.get_type() == mtype and (dest is None or o.dest == dest)]


def _fit_circle(n, e):
    """Least-squares (Kasa) circle: centre and radius."""
    a = np.column_stack([2 * n, 2 * e, np.ones_like(n)])
    (cn, ce, c), *_ = np.linalg.lstsq(a, n**2 + e**2, rcond=None)
    return np.array([cn, ce]), math.sqrt(c + cn**2 + ce**2)


# ------------------------------------------------------------------ guidance


@pytest.mark.parametrize("start", [(0.0, 0.0, 0.0), (20.0, -10.0, 2.5), (450.0, -300.0, 1.0), (-900.0, 50.0, -2.0)])
@pytest.mark.parametrize("direction", [1, -1])
def test_orbit_guidance_converges_to_the_circle(start, direction):
    speed, lim, radius = 15.0, math.radians(30.0), 70.0
    centre = np.array([30.0, -40.0])
    st = AircraftState(n=[start[0]], e=[start[1]], chi=[start[2]], roll=[0.0], alt=[100.0])
    err, turn = [], []
    dt = 0.1
    for k in range(int(240 / dt)):
        u = guidance.orbit_roll_command(st.n, st.e, st.chi, centre, radius, speed, lim, direction)
        assert np.all(np.abs(u) <= lim)
        prev = st.chi.copy()
        st = step_aircraft(st, u, dt, speed=speed, roll_gain=2.0, roll_limit=lim)
        err.append(math.hypot(st.n[0] - centre[0], st.e[0] - centre[1]) - radius)
        turn.append(float(wrap_angle(st.chi - prev)[0]))
    err, turn = np.array(err), np.array(turn)
    late = slice(int(150 / dt), None)  # settled: even the 900 m start arrives within 70 s
    assert np.max(np.abs(err[late])) < 5.0
    # Flown the requested way round: course increasing for clockwise (right turns).
    assert np.all(np.sign(turn[late]) == direction)


def test_orbit_guidance_feed_forward_on_the_circle():
    speed, lim, r = 15.0, math.radians(35.0), 80.0
    # On the circle, on course: exactly the coordinated-turn roll atan(V^2 / (g R)).
    u = guidance.orbit_roll_command(r, 0.0, math.pi / 2, [0.0, 0.0], r, speed, lim, 1)
    assert u == pytest.approx(math.atan(speed**2 / (G * r)), abs=1e-12)
    u = guidance.orbit_roll_command(r, 0.0, -math.pi / 2, [0.0, 0.0], r, speed, lim, -1)
    assert u == pytest.approx(-math.atan(speed**2 / (G * r)), abs=1e-12)
    # The tangent centre puts the aircraft on such a circle.
    c = guidance.tangent_orbit_centre(5.0, 7.0, 0.3, r, 1)
    assert math.hypot(5.0 - c[0], 7.0 - c[1]) == pytest.approx(r)
    u2 = guidance.orbit_roll_command(5.0, 7.0, 0.3, c, r, speed, lim, 1)
    assert u2 == pytest.approx(math.atan(speed**2 / (G * r)), abs=1e-9)
    assert guidance.min_orbit_radius(15.0, math.radians(30.0)) == pytest.approx(15.0**2 / (G * math.tan(math.radians(30.0))))


# ------------------------------------------------------------------ physics


def test_constant_roll_flies_the_coordinated_turn_circle_and_roll_tracks():
    s = _scenario()
    sim = SimBridgeCore(s)
    roll = math.radians(20.0)
    positions, rolls = [], []

    def cmd(sim, t):
        return [_roll_msg(roll)] if abs(t / 0.5 - round(t / 0.5)) < 1e-9 else []

    out = []
    for k in range(0, 601):
        t = k * 0.1
        out.extend(sim.tick(t))
        for m in cmd(sim, t):
            sim.handle(m, t)
        if t >= 10.0:
            snap = sim.truth_snapshot()
            positions.append((snap["uav_n"][0], snap["uav_e"][0]))
    att = [m for m in _of(out, "ATTITUDE", "agent:1") if m.time_boot_ms >= 3000]
    rolls = np.array([m.roll for m in att])
    assert np.max(np.abs(rolls - roll)) < math.radians(2.0)
    p = np.array(positions)
    _, r = _fit_circle(p[:, 0], p[:, 1])
    expect = s.uavs.speed_mps**2 / (G * math.tan(roll))
    assert r == pytest.approx(expect, rel=0.02)
    assert sim.counters()["failsafe_entries"] == 0
    assert sim.counters()["attitude_commands"] == 121


def test_out_of_limit_roll_is_clamped_and_counted():
    s = _scenario()
    sim = SimBridgeCore(s)
    lim = s.uavs.roll_limit_rad
    out = _run(sim, 8.0, commands=lambda sim, t: [_roll_msg(math.radians(70.0))] if round(t * 10) % 10 == 0 else [])
    assert sim.counters()["roll_clamped"] == 9
    assert sim.roll_cmd[0] == pytest.approx(lim)
    rolls = np.array([m.roll for m in _of(out, "ATTITUDE", "agent:1")])
    assert np.all(rolls <= lim + 1e-12) and rolls.max() == pytest.approx(lim, abs=1e-3)
    # A command at exactly the limit, through float32 on the wire, is not a clamp.
    sim.handle(_roll_msg(float(np.float32(-lim))), sim.time)
    assert sim.counters()["roll_clamped"] == 9


def test_failsafe_orbit_after_command_timeout_and_recovery():
    s = _scenario(mission={"command_timeout_s": 3.0})
    sim = SimBridgeCore(s)
    out = _run(sim, 2.9)
    assert not sim.failsafe[0]
    out = _run(sim, 3.2)
    assert sim.failsafe[0] and sim.counters()["failsafe_entries"] == 1
    entry = np.array([sim.uav.n[0], sim.uav.e[0]])
    out = _run(sim, 120.0)
    hb = _of(out, "HEARTBEAT", "ground")
    assert all(m.system_status == D.MAV_STATE_CRITICAL for m in hb)
    rc = D.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    assert all(not (m.onboard_control_sensors_health & rc) and m.onboard_control_sensors_present & rc
               for m in _of(out, "SYS_STATUS", "ground"))
    pos = np.array([(m.x, m.y) for m in _of(out, "LOCAL_POSITION_NED", "gcs")])
    radius = sim.params[0]["WP_LOITER_RAD"]
    # Bounded: the whole orbit stays within 2 R (+ the settling) of the entry point ...
    assert np.max(np.hypot(*(pos - entry).T)) < 2 * radius + 10.0
    # ... and once settled it is the circle about the failsafe centre.
    d = np.hypot(*(pos[-300:] - sim.orbit_centre[0]).T)
    assert np.max(np.abs(d - radius)) < 5.0
    assert sim.truth_snapshot()["failsafe"].tolist() == [True]
    # Commands resume: the failsafe ends and the health bit returns.
    out = _run(sim, 122.0, commands=lambda sim, t: [_roll_msg(0.1)])
    assert not sim.failsafe[0] and sim.counters()["failsafe_exits"] == 1
    hb = _of(out, "HEARTBEAT", "agent:1")[-1]
    assert hb.system_status == D.MAV_STATE_ACTIVE
    assert _of(out, "SYS_STATUS", "agent:1")[-1].onboard_control_sensors_health & rc


def test_failsafe_orbit_stays_inside_keep_in():
    # Entering the failsafe at the keep-in edge heading out: the orbit is moved inside.
    s = _scenario(uavs={"start": [[600.0, 250.0, 0.0]]}, keep_in={"margin_m": 150.0, "include_ground_station": False},
                  mission={"command_timeout_s": 1.0})
    sim = SimBridgeCore(s)
    out = _run(sim, 150.0)
    n0, n1, e0, e1 = s.keep_in_box()
    pos = np.array([(m.x, m.y) for m in _of(out, "LOCAL_POSITION_NED", "gcs")])[-400:]
    assert np.all((pos[:, 0] >= n0 - 1) & (pos[:, 0] <= n1 + 1) & (pos[:, 1] >= e0 - 1) & (pos[:, 1] <= e1 + 1))


def test_loiter_and_rtl_change_mode_and_behaviour():
    s = _scenario(uavs={"start": [[0.0, 0.0, 45.0]]})
    sim = SimBridgeCore(s)
    keepalive = lambda sim, t: [_roll_msg(0.0)]  # noqa: E731
    _run(sim, 20.0, commands=keepalive)  # fly straight north-east, away from home
    far = math.hypot(sim.uav.n[0], sim.uav.e[0])
    assert far > 250.0
    # LOITER by SET_MODE: orbit where it is.
    replies = sim.handle(_msg(D.MAVLink_set_mode_message(1, D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_LOITER),
                              GCS_ID), sim.time)
    assert [(o.dest, o.msg.result) for o in replies] == [("ground", D.MAV_RESULT_ACCEPTED)]
    entry = np.array([sim.uav.n[0], sim.uav.e[0]])
    out = _run(sim, 80.0, commands=keepalive)  # attitude targets are ignored outside GUIDED
    assert sim.rejected["not_guided"] > 0
    assert {m.custom_mode for m in _of(out, "HEARTBEAT", "ground")[1:]} == {MODE_LOITER}
    pos = np.array([(m.x, m.y) for m in _of(out, "LOCAL_POSITION_NED", "gcs")])
    r = sim.params[0]["WP_LOITER_RAD"]
    assert np.max(np.hypot(*(pos - entry).T)) <= 2 * r + 1.0
    assert not sim.failsafe[0]
    # RTL by COMMAND_LONG DO_SET_MODE: back home, then orbit it.
    replies = sim.handle(_command(176, D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_RTL), sim.time)
    assert [(o.msg.command, o.msg.result) for o in replies] == [(176, D.MAV_RESULT_ACCEPTED)]
    out = _run(sim, 200.0)
    assert {m.custom_mode for m in _of(out, "HEARTBEAT", "agent:1")[1:]} == {MODE_RTL}
    pos = np.array([(m.x, m.y) for m in _of(out, "LOCAL_POSITION_NED", "gcs")])[-300:]
    assert np.max(np.abs(np.hypot(pos[:, 0], pos[:, 1]) - r)) < 5.0
    assert sim.counters()["failsafe_entries"] == 0  # no failsafe outside GUIDED
    # Back to GUIDED: the command time-out restarts and then applies.
    sim.handle(_command(176, D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_GUIDED), sim.time)
    assert sim.truth_snapshot()["modes"] == ["GUIDED"]
    _run(sim, 204.0)
    assert not sim.failsafe[0]
    _run(sim, 206.0)
    assert sim.failsafe[0]


def test_unsupported_mode_is_refused():
    sim = SimBridgeCore(_scenario())
    r = sim.handle(_msg(D.MAVLink_set_mode_message(1, D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0), GCS_ID), 0.0)
    assert r[0].msg.result == D.MAV_RESULT_UNSUPPORTED
    r = sim.handle(_command(176, D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 10), 0.0)  # AUTO
    assert r[0].msg.result == D.MAV_RESULT_UNSUPPORTED
    assert sim.truth_snapshot()["modes"] == ["GUIDED"] and sim.rejected["unsupported_mode"] == 2


# ------------------------------------------------------------------ camera


def _pointing_scenario(**extra):
    return _scenario(
        uavs={"count": 1, "start": [[0.0, -120.0, 90.0]], "altitude_m": [100.0]},
        targets={"count": 1, "motion": "static", "start": [[60.0, 0.0]]},
        map={"building_height_m": [0.0, 0.0]},  # nothing occludes
        camera={"noise_deg": 0.0}, gimbal={"gain": 50.0, "rate_limit_dps": 2000.0}, **extra)


@pytest.mark.parametrize("frame", ["earth", "vehicle", "none"])
def test_gimbal_pitchyaw_at_a_target_centres_it(frame):
    s = _pointing_scenario()
    sim = SimBridgeCore(s, physics_dt=0.02)
    target = np.array([60.0, 0.0, 0.0])
    roll = math.radians(25.0)  # banked: the conversion must use the attitude

    def cmd(sim, t):
        p = sim.uav.p_ned[0]
        az, el = los_az_el(p, target)
        if frame == "earth":
            g = _gimbal_msg(-float(el), float(az))
        else:
            flags = D.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME if frame == "vehicle" else 0
            g = _gimbal_msg(-float(el), float(wrap_angle(az - sim.uav.chi[0])), flags)
        return [_roll_msg(roll), g]

    out = _run(sim, 6.0, commands=cmd)
    frames = [m for m in _of(out, "COTRACK_TARGET_DETECTION", "agent:1") if m.time_usec >= 1_500_000]
    assert len(frames) == 46
    assert all(m.count == 1 and m.target_id[0] == 1 for m in frames)
    px = np.array([(m.px[0], m.py[0]) for m in frames])
    # The direction goes stale by at most one command period (0.1 s) of the line-of-sight
    # rate; a yaw in the vehicle frame also turns with the vehicle until the next command.
    bound = 25.0
    if frame != "earth":
        bound += camera.focal_px(s.camera) * G / s.uavs.speed_mps * math.tan(roll) * 0.1
    assert np.max(np.abs(px)) < bound
    assert sim.counters()["gimbal_clamped"] == 0
    # The reported gimbal attitude is the commanded earth-frame direction (MAVLink: pitch up).
    g = _of(out, "GIMBAL_DEVICE_ATTITUDE_STATUS", "agent:1")[-1]
    w, x, y, z = g.q
    axis = Rotation.from_quat([x, y, z, w]).apply([1.0, 0.0, 0.0])  # gimbal x: the optical axis
    los = target - sim.uav.p_ned[0]
    angle = math.acos(min(1.0, axis @ los / np.linalg.norm(los)))
    assert angle < bound / camera.focal_px(s.camera)
    assert g.flags & D.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME


def test_gimbal_quaternion_matches_the_gimbal_angles():
    s = _pointing_scenario()
    sim = SimBridgeCore(s)
    sim.gimbal.az[:] = 0.4
    sim.gimbal.el[:] = 0.6
    out = sim.tick(0.0)
    w, x, y, z = _of(out, "GIMBAL_DEVICE_ATTITUDE_STATUS", "ground")[0].q
    yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
    # Level flight heading east: camera yaw = course + azimuth, pitch = -elevation.
    assert yaw == pytest.approx(math.pi / 2 + 0.4) and pitch == pytest.approx(-0.6) and roll == pytest.approx(0.0, abs=1e-12)
    # Banked, any angles: the same rotation as the camera model's frames (eqs 11-12 corrected).
    rng = np.random.default_rng(4)
    sim = SimBridgeCore(_scenario(uavs={"count": 4, "start": "random", "altitude_m": "auto"}))
    for arr, lo, hi in ((sim.uav.roll, -0.5, 0.5), (sim.uav.chi, -3.1, 3.1), (sim.gimbal.az, -3.1, 3.1),
                        (sim.gimbal.el, 0.0, 1.57)):
        arr[:] = rng.uniform(lo, hi, size=4)
    q = np.array([m.q for m in _of(sim.tick(0.0), "GIMBAL_DEVICE_ATTITUDE_STATUS", "ground")])
    r = camera.R_gimbal_from_body(sim.gimbal.az, sim.gimbal.el) * camera.R_body_from_ned(sim.uav.roll, 0.0, sim.uav.chi)
    xyzw = r.inv().as_quat()
    ref = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    assert np.allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-12)


def test_gimbal_out_of_reach_is_clamped_and_nan_rejected():
    s = _pointing_scenario()
    sim = SimBridgeCore(s)
    sim.handle(_gimbal_msg(math.radians(30.0), 0.0), 0.0)  # 30 deg above the horizon: el limits [0, 90]
    assert sim.counters()["gimbal_clamped"] == 1
    _run(sim, 2.0)
    assert sim.gimbal.el[0] == pytest.approx(0.0, abs=1e-6)
    for bad in (_gimbal_msg(math.nan, 0.0), _gimbal_msg(-0.5, math.inf)):
        assert sim.handle(bad, sim.time) == []
    assert sim.rejected["nan"] == 2 and sim.counters()["gimbal_commands"] == 1


def test_detections_at_the_camera_rate_only_for_visible_targets():
    s = _scenario(
        uavs={"count": 2, "start": [[150.0, 50.0, 0.0], [250.0, 450.0, 180.0]], "altitude_m": [100.0, 110.0]},
        targets={"count": 36, "motion": "static", "start": [[float(n), float(e)] for n in range(0, 501, 100)
                                                              for e in range(0, 501, 100)]},
        camera={"rate_hz": 5.0, "fov_deg": 90.0, "range_m": 180.0},
        map={"building_height_m": [40.0, 70.0]})
    sim = SimBridgeCore(s)
    assert sim.frame_period == pytest.approx(0.2)
    commands = lambda sim, t: [_roll_msg(0.35), _roll_msg(-0.3, target=2)]  # noqa: E731
    frames = defaultdict(list)
    visible_total, occluded, wrong = 0, 0, 0
    for k in range(0, 201):
        t = k * 0.05
        out = sim.tick(t)
        for m in commands(sim, t):
            sim.handle(m, t)
        for o in out:
            if o.msg.get_type() == "COTRACK_TARGET_DETECTION":
                frames[o.dest].append(o.msg)
    p_t = np.column_stack([sim.targets.pos, np.zeros(36)])
    for dest, msgs in frames.items():
        times = sorted({m.time_usec for m in msgs})
        # 5 Hz over 10 s, t = 0 included; one frame sequence number per frame.
        assert len(times) == 51 and np.allclose(np.diff(times), 200_000)
        by_frame = defaultdict(list)
        for m in msgs:
            by_frame[m.frame_seq].append(m)
        assert sorted(by_frame) == list(range(51))
        for seq, parts in by_frame.items():
            state, ids, px = codec.detections_from_messages(parts)
            p_uav = state[:3]
            _, vis = camera.project(p_uav, *state[3:8], p_t, s.camera)
            clear = world.line_of_sight(sim.city, np.broadcast_to(p_uav, p_t.shape), p_t)
            expect = set(np.flatnonzero(vis & clear) + 1)
            visible_total += len(expect)
            occluded += int(np.sum(vis & ~clear))
            wrong += len(expect.symmetric_difference(set(ids.tolist())))
            assert np.all(np.abs(px) <= s.camera.image_px / 2 + 4 * s.camera.noise_rad * 1500)
    assert visible_total > 50 and occluded > 10  # both cases happen
    # The pixels are camera.detect's on the "camera" stream, frame after frame, all UAVs at once.
    ref_rng = rng_stream(s.mission.seed, "camera")
    los = functools.partial(world.line_of_sight, sim.city)
    for seq in range(51):
        states = [codec.detections_from_messages([m for m in frames[f"agent:{u}"] if m.frame_seq == seq])
                  for u in (1, 2)]
        st = np.array([x[0] for x in states])
        ref = camera.detect(st[:, :3], st[:, 3], st[:, 4], st[:, 5], st[:, 6], st[:, 7], p_t, s.camera,
                            ref_rng, line_of_sight=los)
        for (_, ids, px), (ref_idx, ref_px) in zip(states, ref):
            assert np.array_equal(ids, ref_idx + 1) and np.array_equal(px, ref_px)
    assert wrong == 0


def test_frames_with_many_targets_are_split_and_empty_frames_sent():
    # 25 targets under a UAV looking straight down with a wide lens.
    pts = [[250.0 + 4 * i, 250.0 + 4 * j] for i in range(-2, 3) for j in range(-2, 3)]
    s = _scenario(uavs={"start": [[250.0, 250.0, 0.0]], "altitude_m": [120.0]},
                  targets={"count": 25, "motion": "static", "start": pts},
                  camera={"fov_deg": 90.0}, map={"building_height_m": [0.0, 0.0]})
    sim = SimBridgeCore(s)
    out = sim.tick(0.0)
    det = _of(out, "COTRACK_TARGET_DETECTION", "agent:1")
    assert [(m.part, m.parts, m.count) for m in det] == [(0, 2, 20), (1, 2, 5)]
    _, ids, _ = codec.detections_from_messages(det)
    assert sorted(ids.tolist()) == list(range(1, 26))
    # Far from everything: still one message per frame, count 0.
    s2 = _scenario()
    out = _run(SimBridgeCore(s2), 1.0)
    det = _of(out, "COTRACK_TARGET_DETECTION", "agent:1")
    assert len(det) == 11 and all(m.count == 0 and m.parts == 1 for m in det)


# ------------------------------------------------------------------ telemetry


def test_telemetry_content_rates_and_stamps():
    s = _scenario(uavs={"count": 2, "start": [[10.0, 20.0, 30.0], [-40.0, 300.0, 200.0]],
                        "altitude_m": [100.0, 130.0]}, mission={"telemetry_hz": 4.0})
    sim = SimBridgeCore(s)
    out = _run(sim, 10.0, commands=lambda sim, t: [_roll_msg(0.2), _roll_msg(-0.1, target=2)])
    counts = Counter((o.dest, o.msg.get_type()) for o in out)
    assert counts[("agent:1", "ATTITUDE")] == 41 and counts[("ground", "ATTITUDE")] == 82
    assert counts[("agent:2", "HEARTBEAT")] == 11 and counts[("agent:1", "SYSTEM_TIME")] == 11
    assert counts[("gcs", "LOCAL_POSITION_NED")] == 2 * 101  # truth feed at the camera rate
    assert counts[("gcs", "COTRACK_TARGET_TRUTH")] == 101
    for o in out:
        m = o.msg
        if m.get_type() == "COTRACK_TARGET_TRUTH":
            assert (m.get_srcSystem(), m.get_srcComponent()) == (codec.SIM_SYSID, codec.SIM_COMPID)
        elif o.dest == "gcs":  # the truth feed's positions: the vehicle's system, the simulator's component
            assert m.get_type() == "LOCAL_POSITION_NED"
            assert m.get_srcSystem() in (1, 2) and m.get_srcComponent() == codec.SIM_COMPID
        else:
            assert m.get_srcSystem() in (1, 2) and m.get_srcComponent() == codec.VEHICLE_COMPID
            if o.dest.startswith("agent:"):
                assert o.dest == f"agent:{m.get_srcSystem()}"
    snap = sim.truth_snapshot()
    last = {t: [m for m in _of(out, t, "agent:2")][-1] for t in
            ("ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT")}
    assert last["ATTITUDE"].time_boot_ms == 10_000 and last["LOCAL_POSITION_NED"].time_boot_ms == 10_000
    lp = last["LOCAL_POSITION_NED"]
    assert (lp.x, lp.y, lp.z) == pytest.approx((snap["uav_n"][1], snap["uav_e"][1], -130.0))
    assert math.atan2(lp.vy, lp.vx) == pytest.approx(snap["uav_chi"][1])
    assert last["ATTITUDE"].roll == pytest.approx(snap["uav_roll"][1])
    assert last["ATTITUDE"].yawspeed == pytest.approx(G / 15.0 * math.tan(snap["uav_roll"][1]))
    gp = last["GLOBAL_POSITION_INT"]
    o = s.origin
    n, e, d = pymap3d.geodetic2ned(gp.lat * 1e-7, gp.lon * 1e-7, gp.alt * 1e-3, o.latitude_deg,
                                   o.longitude_deg, o.altitude_m)
    assert math.hypot(n - snap["uav_n"][1], e - snap["uav_e"][1]) < 0.05 and d == pytest.approx(-130.0, abs=0.01)
    assert gp.relative_alt == 130_000
    assert gp.hdg == round(math.degrees(snap["uav_chi"][1]) % 360 * 100) % 36000
    hb = last["HEARTBEAT"]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (D.MAV_TYPE_FIXED_WING, D.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                        MODE_GUIDED)
    assert hb.base_mode & D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.base_mode & D.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == D.MAV_STATE_ACTIVE


def test_every_emitted_message_survives_the_wire():
    s = _scenario(uavs={"count": 2, "start": [[150.0, 50.0, 0.0], [250.0, 450.0, 180.0]], "altitude_m": [100.0, 110.0]},
                  targets={"count": 3, "motion": "roads", "start": "random"})
    sim = SimBridgeCore(s)
    out = _run(sim, 3.0, commands=lambda sim, t: [_roll_msg(0.3)])
    out += sim.handle(_msg(D.MAVLink_param_request_list_message(1, 1), GCS_ID), sim.time)
    out += sim.handle(_command(512, 148), sim.time) + sim.handle(_command(512, 242), sim.time)
    enc = {}
    types = set()
    for o in out:
        m = o.msg
        key = (m.get_srcSystem(), m.get_srcComponent())
        mav = enc.setdefault(key, D.MAVLink(None, srcSystem=key[0], srcComponent=key[1]))
        back = D.MAVLink(None).decode(bytearray(m.pack(mav)))
        types.add(back.get_type())
        for f in m.get_fieldnames():
            a, b = getattr(m, f), getattr(back, f)
            if isinstance(a, float):
                assert b == pytest.approx(a, rel=1e-6, abs=1e-5) or (math.isnan(a) and math.isnan(b)), f
            elif isinstance(a, (list, tuple)):
                assert np.allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=1e-6,
                                   atol=1e-5, equal_nan=True), f
            else:
                assert a == b, f
    assert {"HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED",
            "GIMBAL_DEVICE_ATTITUDE_STATUS", "COTRACK_TARGET_DETECTION", "COTRACK_TARGET_TRUTH", "PARAM_VALUE",
            "COMMAND_ACK", "AUTOPILOT_VERSION", "HOME_POSITION"} <= types


def test_same_scenario_same_outputs():
    s = _scenario(uavs={"count": 2, "start": "random", "altitude_m": "auto"},
                  targets={"count": 4, "motion": "roads", "start": "random"})

    def trace():
        sim = SimBridgeCore(s)
        out = _run(sim, 20.0, commands=lambda sim, t: [_roll_msg(0.2 * math.sin(t))])
        return [(o.dest, str(o.msg)) for o in out]

    assert trace() == trace()


def test_physics_dt_must_divide_the_camera_period():
    s = _scenario()
    assert SimBridgeCore(s, physics_dt=0.02).dt == pytest.approx(0.02)
    with pytest.raises(ValueError, match="divide"):
        SimBridgeCore(s, physics_dt=0.03)
    # Auto: the nearest divisor of a 1/3 s period.
    assert SimBridgeCore(_scenario(camera={"rate_hz": 3.0})).frame_period == pytest.approx(1 / 3)


# ------------------------------------------------------------------ MAVLink input


def test_messages_for_another_system_are_ignored():
    sim = SimBridgeCore(_scenario())
    assert sim.handle(_roll_msg(0.4, target=7), 0.0) == []
    assert sim.handle(_roll_msg(0.4, target=0), 0.0) == []  # a setpoint is never broadcast
    assert sim.handle(_msg(D.MAVLink_param_request_list_message(2, 1), GCS_ID), 0.0) == []
    assert sim.rejected["other_system"] == 2 and sim.rejected["broadcast_setpoint"] == 1
    assert sim.roll_cmd[0] == 0.0 and sim.counters()["attitude_commands"] == 0


def test_nan_and_ignored_attitude_targets_are_rejected():
    sim = SimBridgeCore(_scenario())
    bad = _msg(D.MAVLink_set_attitude_target_message(0, 1, 1, 0, [math.nan, 0, 0, 0], 0, 0, 0, 0))
    zero = _msg(D.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0, 0, 0, 0], 0, 0, 0, 0))
    ignore = _msg(D.MAVLink_set_attitude_target_message(0, 1, 1, 0b1000_0000, [1, 0, 0, 0], 0, 0, 0, 0))
    for m in (bad, zero, ignore):
        assert sim.handle(m, 0.0) == []
    assert (sim.rejected["nan"], sim.rejected["bad_quaternion"], sim.rejected["attitude_ignored"]) == (1, 1, 1)
    assert sim.counters()["attitude_commands"] == 0
    # A rejected command does not keep the vehicle out of the failsafe.
    _run(sim, 6.0, commands=lambda sim, t: [bad])
    assert sim.failsafe[0]


def test_param_protocol():
    sim = SimBridgeCore(_scenario())
    out = sim.handle(_msg(D.MAVLink_param_request_list_message(1, 1), GCS_ID), 0.0)
    vals = [o.msg for o in out]
    assert all(o.dest == "ground" for o in out)
    assert [v.param_index for v in vals] == list(range(len(PARAMS)))
    assert {v.param_count for v in vals} == {len(PARAMS)}
    names = [v.param_id for v in vals]
    assert len(set(names)) == len(names) and {"ROLL_LIMIT_DEG", "ROLL_GAIN", "AIRSPEED", "CAM_RANGE",
                                              "CAM_FOV", "WP_LOITER_RAD", "FS_CMD_TMO"} <= set(names)
    by = {v.param_id: v.param_value for v in vals}
    assert by["ROLL_LIMIT_DEG"] == 30.0 and by["AIRSPEED"] == 15.0 and by["SYSID_THISMAV"] == 1.0
    # Broadcast request from the agent: answered to the agent.
    out = sim.handle(_msg(D.MAVLink_param_request_read_message(0, 0, b"CAM_RANGE", -1)), 0.0)
    assert [(o.dest, o.msg.param_id, o.msg.param_value) for o in out] == [("agent:1", "CAM_RANGE", 200.0)]
    out = sim.handle(_msg(D.MAVLink_param_request_read_message(1, 1, b"", 2), GCS_ID), 0.0)
    assert out[0].msg.param_index == 2 and out[0].msg.param_id == names[2]
    assert sim.handle(_msg(D.MAVLink_param_request_read_message(1, 1, b"NOPE", -1), GCS_ID), 0.0) == []
    # Writable: set and echoed; read-only: echoed unchanged; out of range: refused.
    out = sim.handle(_msg(D.MAVLink_param_set_message(1, 1, b"WP_LOITER_RAD", 90.0, 9), GCS_ID), 0.0)
    assert out[0].msg.param_value == 90.0 and sim.params[0]["WP_LOITER_RAD"] == 90.0
    out = sim.handle(_msg(D.MAVLink_param_set_message(1, 1, b"ROLL_LIMIT_DEG", 45.0, 9), GCS_ID), 0.0)
    assert out[0].msg.param_value == 30.0 and sim.counters()["param_read_only"] == 1
    out = sim.handle(_msg(D.MAVLink_param_set_message(1, 1, b"WP_LOITER_RAD", 10.0, 9), GCS_ID), 0.0)
    assert out[0].msg.param_value == 90.0 and sim.rejected["param_out_of_range"] == 1
    out = sim.handle(_msg(D.MAVLink_param_set_message(1, 1, b"FS_CMD_TMO", 2.0, 9), GCS_ID), 0.0)
    assert out[0].msg.param_value == 2.0
    _run(sim, 2.5)
    assert sim.failsafe[0]  # the new time-out is in force
    # The failsafe orbit uses the new radius.
    _run(sim, 120.0)
    assert math.hypot(sim.uav.n[0] - sim.orbit_centre[0, 0], sim.uav.e[0] - sim.orbit_centre[0, 1]) == \
        pytest.approx(90.0, abs=5.0)


def test_commands_and_handshakes():
    sim = SimBridgeCore(_scenario())
    # Unknown command: UNSUPPORTED, addressed back to the requester.
    out = sim.handle(_command(400, 1.0), 0.0)  # MAV_CMD_COMPONENT_ARM_DISARM
    assert [(o.dest, o.msg.command, o.msg.result, o.msg.target_system) for o in out] == \
        [("ground", 400, D.MAV_RESULT_UNSUPPORTED, 255)]
    assert sim.counters()["unsupported_commands"] == 1
    out = sim.handle(_command(511, 33, 100000), 0.0)
    assert out[0].msg.result == D.MAV_RESULT_ACCEPTED
    out = sim.handle(_command(512, 148), 0.0)
    assert [o.msg.get_type() for o in out] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert out[0].msg.result == D.MAV_RESULT_ACCEPTED
    assert out[1].msg.capabilities & D.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert not out[1].msg.capabilities & D.MAV_PROTOCOL_CAPABILITY_FTP
    out = sim.handle(_command(512, 242), 0.0)
    home = out[1].msg
    assert home.get_type() == "HOME_POSITION" and (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
    o = sim.s.origin
    assert home.latitude == round(o.latitude_deg * 1e7) and home.altitude == round(o.altitude_m * 1e3)
    out = sim.handle(_command(512, 9999), 0.0)
    assert out[0].msg.result == D.MAV_RESULT_UNSUPPORTED
    out = sim.handle(_command(520, 1.0), 0.0)
    assert [m.msg.get_type() for m in out] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    # Broadcast command: every vehicle answers.
    sim2 = SimBridgeCore(_scenario(uavs={"count": 3, "start": "random", "altitude_m": "auto"}))
    out = sim2.handle(_command(400, 1.0, target=0), 0.0)
    assert sorted(o.msg.get_srcSystem() for o in out) == [1, 2, 3]
    # Mission list: empty.
    out = sim.handle(_msg(D.MAVLink_mission_request_list_message(1, 1, 0), GCS_ID), 0.0)
    assert [(o.msg.get_type(), o.msg.count, o.msg.target_system, o.msg.target_component) for o in out] == \
        [("MISSION_COUNT", 0, 255, 190)]


def test_command_int_get_home_and_mission_uploads_are_answered():
    """COMMAND_INT is the same commands as COMMAND_LONG (QGroundControl and MAVSDK send some that way);
    GET_HOME_POSITION is answered with HOME_POSITION; a mission upload or clear gets MISSION_ACK
    UNSUPPORTED instead of silence (the ground station would retry, then time out)."""
    sim = SimBridgeCore(_scenario(uavs={"count": 2, "start": "random", "altitude_m": "auto"}))
    cmd_int = D.MAVLink_command_int_message(2, 1, 0, 176, 0, 0, float(D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 12.0,
                                            0, 0, 0, 0, 0.0)
    out = sim.handle(_msg(cmd_int, GCS_ID), 0.0)
    assert [(o.msg.get_type(), o.msg.command, o.msg.result) for o in out] == \
        [("COMMAND_ACK", 176, D.MAV_RESULT_ACCEPTED)]
    assert sim.mode.tolist() == [15, 12]  # vehicle 2 in LOITER, vehicle 1 still GUIDED
    unsupported = D.MAVLink_command_int_message(1, 1, 0, 192, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)  # DO_REPOSITION
    assert [o.msg.result for o in sim.handle(_msg(unsupported, GCS_ID), 0.0)] == [D.MAV_RESULT_UNSUPPORTED]
    out = sim.handle(_command(410), 0.0)
    assert [o.msg.get_type() for o in out] == ["COMMAND_ACK", "HOME_POSITION"]
    for m in (D.MAVLink_mission_count_message(1, 1, 1, 0), D.MAVLink_mission_clear_all_message(1, 1, 0)):
        (ack,) = sim.handle(_msg(m, GCS_ID), 0.0)
        assert (ack.msg.get_type(), ack.msg.type, ack.msg.target_system) == \
            ("MISSION_ACK", D.MAV_MISSION_UNSUPPORTED, 255)


def test_message_intervals_are_per_link_and_honoured():
    """SET_MESSAGE_INTERVAL changes the requester's stream only (as ArduPilot's per-channel rates): a ground
    station slows or stops a message to itself while the agent keeps the scenario's 10 Hz; 0 restores it;
    GET_MESSAGE_INTERVAL says the rate in force; HEARTBEAT cannot be changed, an unknown message is
    UNSUPPORTED, NaN DENIED."""
    sim = SimBridgeCore(_scenario())
    att, gpos = D.MAVLINK_MSG_ID_ATTITUDE, D.MAVLINK_MSG_ID_GLOBAL_POSITION_INT

    def result(cmd, *params, src=GCS_ID):
        out = sim.handle(_command(cmd, *params, src=src), sim.time)
        return out[0].msg.result, out[1:]

    assert result(511, att, 250_000)[0] == D.MAV_RESULT_ACCEPTED        # 4 Hz to the ground stations
    assert result(511, gpos, -1)[0] == D.MAV_RESULT_ACCEPTED            # off to the ground stations
    assert result(511, 1, 3_000_000)[0] == D.MAV_RESULT_ACCEPTED        # SYS_STATUS every 3 s
    out = _run(sim, 5.9)
    assert len(_of(out, "ATTITUDE", "agent:1")) == 60 and len(_of(out, "ATTITUDE", "ground")) == 24
    times = [m.time_boot_ms for m in _of(out, "ATTITUDE", "ground")]
    # 4 Hz on a 10 Hz stream: every 200 or 300 ms, 250 on average (the due times keep their phase)
    assert set(np.diff(times).tolist()) == {200, 300} and np.diff(times).mean() == pytest.approx(250, abs=10)
    assert len(_of(out, "GLOBAL_POSITION_INT", "agent:1")) == 60 and not _of(out, "GLOBAL_POSITION_INT", "ground")
    assert len(_of(out, "SYS_STATUS", "agent:1")) == 6 and len(_of(out, "SYS_STATUS", "ground")) == 2
    assert len(_of(out, "LOCAL_POSITION_NED", "ground")) == 60  # untouched messages keep their rate

    def interval(mid, src=GCS_ID):
        res, (reply,) = result(510, mid, src=src)
        assert res == D.MAV_RESULT_ACCEPTED and reply.msg.get_type() == "MESSAGE_INTERVAL"
        assert reply.msg.message_id == mid
        return reply.msg.interval_us

    assert (interval(att), interval(gpos), interval(1), interval(0)) == (250_000, -1, 3_000_000, 1_000_000)
    assert (interval(att, AGENT1), interval(gpos, AGENT1)) == (100_000, 100_000)   # the agent's link
    assert interval(74) == -1                                           # VFR_HUD: not streamed
    assert result(511, att, 1_000)[0] == D.MAV_RESULT_ACCEPTED and interval(att) == 100_000  # capped at 10 Hz
    assert result(511, att, 0)[0] == D.MAV_RESULT_ACCEPTED and interval(att) == 100_000
    assert result(511, 0, 500_000)[0] == D.MAV_RESULT_DENIED            # HEARTBEAT
    assert result(511, 74, 500_000)[0] == D.MAV_RESULT_UNSUPPORTED
    assert result(511, att, math.nan)[0] == D.MAV_RESULT_DENIED
    assert result(511, att, -5)[0] == D.MAV_RESULT_DENIED
    assert result(510, math.nan)[0] == D.MAV_RESULT_DENIED
    # beyond MESSAGE_INTERVAL's uint16 id and int32 interval: DENIED, not ACCEPTED with a reply that cannot
    # be encoded (the ground station waited for it)
    for cmd, params in ((510, (70_000,)), (510, (-3,)), (511, (att, 3e9)), (511, (70_000, 500_000))):
        assert result(cmd, *params) == (D.MAV_RESULT_DENIED, []), (cmd, params)
    assert interval(att) == 100_000  # refused requests changed nothing
    t0 = sim.time
    out = _run(sim, t0 + 1.0)
    assert len(_of(out, "ATTITUDE", "ground")) == 10 and not _of(out, "GLOBAL_POSITION_INT", "ground")


def test_the_streamed_message_lists_are_what_the_vehicles_send():
    """SET/GET_MESSAGE_INTERVAL and REQUEST_MESSAGE reach the messages named in FAST_STREAM and SLOW_STREAM:
    a message added to the telemetry but not to them would be UNSUPPORTED for its rate."""
    from sim_bridge.core import FAST_STREAM, SLOW_STREAM

    sim = SimBridgeCore(_scenario())
    assert tuple(m.get_type() for m in sim._telemetry_rows(0.0)[0]) == FAST_STREAM
    assert tuple(m.get_type() for m in sim._slow_rows(0, 0.0)) == SLOW_STREAM
    out = _run(sim, 1.05)
    assert {o.msg.get_type() for o in out if o.dest == "ground"} >= set(FAST_STREAM) | set(SLOW_STREAM)


def test_request_message_sends_a_streamed_message_now():
    """REQUEST_MESSAGE for a streamed message answers ACCEPTED and sends it at once, with the state of now."""
    sim = SimBridgeCore(_scenario())
    sim.handle(_roll_msg(math.radians(20.0)), 0.0)
    _run(sim, 3.05, step=0.05)
    st = sim.truth_snapshot()
    for mid, mtype in ((30, "ATTITUDE"), (32, "LOCAL_POSITION_NED"), (33, "GLOBAL_POSITION_INT"),
                       (285, "GIMBAL_DEVICE_ATTITUDE_STATUS"), (2, "SYSTEM_TIME")):
        ack, reply = sim.handle(_command(512, mid), sim.time)
        assert (ack.msg.result, reply.msg.get_type(), reply.dest) == (D.MAV_RESULT_ACCEPTED, mtype, "ground")
        assert reply.msg.get_srcSystem() == 1
    ack, reply = sim.handle(_command(512, 30), sim.time)
    assert reply.msg.time_boot_ms == round(sim.time * 1e3)
    assert reply.msg.roll == pytest.approx(st["uav_roll"][0]) and reply.msg.yaw == pytest.approx(st["uav_chi"][0])
    ack, reply = sim.handle(_command(512, 32), sim.time)
    assert (reply.msg.x, reply.msg.y) == pytest.approx((st["uav_n"][0], st["uav_e"][0]))


def test_a_vehicle_link_reaches_its_own_vehicle_only():
    """On vehicle N's own port (``vehicle=N``) a broadcast acts on vehicle N alone and a command for
    another vehicle is refused: the gcs relays a broadcast to every port, so each vehicle answers once."""
    sim = SimBridgeCore(_scenario(uavs={"count": 3, "start": "random", "altitude_m": "auto"}))
    loiter = (float(D.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 12.0)
    out = sim.handle(_command(176, *loiter, target=0), 0.0, vehicle=2)
    assert [o.msg.get_srcSystem() for o in out] == [2] and sim.mode.tolist() == [15, 12, 15]
    assert sim.handle(_command(176, *loiter, target=3), 0.0, vehicle=2) == []
    assert sim.rejected["other_system"] == 1 and sim.mode.tolist() == [15, 12, 15]
    answers = [o.msg.get_srcSystem() for n in (1, 2, 3) for o in sim.handle(_command(400, target=0), 0.0, vehicle=n)]
    assert sorted(answers) == [1, 2, 3]


def test_ftp_is_refused_with_a_nak():
    sim = SimBridgeCore(_scenario())
    req = struct.pack("<HBBBBBBI", 41, 0, 4, 13, 0, 0, 0, 0) + b"@PARAM/param.pck"
    payload = list(req) + [0] * (251 - len(req))
    out = sim.handle(_msg(D.MAVLink_file_transfer_protocol_message(0, 1, 1, payload), GCS_ID), 0.0)
    assert len(out) == 1
    m = out[0].msg
    assert (m.target_system, m.target_component) == GCS_ID
    seq, session, opcode, size, req_opcode, _, _, _ = struct.unpack("<HBBBBBBI", bytes(m.payload[:12]))
    assert (seq, session, opcode, size, req_opcode, m.payload[12]) == (42, 0, 129, 1, 4, 10)


def test_garbage_never_raises():
    rng = np.random.default_rng(20210601)
    sim = SimBridgeCore(_scenario(uavs={"count": 2, "start": "random", "altitude_m": "auto"}))
    classes = [c for c in D.mavlink_map.values()]
    # Half the draws are types the simulator acts on, so the handlers see the garbage too.
    handled_types = [D.mavlink_map[getattr(D, f"MAVLINK_MSG_ID_{n}")] for n in (
        "SET_ATTITUDE_TARGET", "GIMBAL_MANAGER_SET_PITCHYAW", "SET_MODE", "COMMAND_LONG", "PARAM_REQUEST_LIST",
        "PARAM_REQUEST_READ", "PARAM_SET", "FILE_TRANSFER_PROTOCOL", "MISSION_REQUEST_LIST")]
    odd = [math.nan, math.inf, -1e30, 0, 1, 2, 255, 65535, -7, "x", None, b"\xff" * 3, [1, 2]]
    handled = 0
    for k in range(1500):
        pool = handled_types if rng.random() < 0.5 else classes
        cls = pool[rng.integers(len(pool))]
        args = []
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # wire order
        for name, t in zip(cls.fieldnames, cls.fieldtypes):  # constructor order
            n = lengths[name]
            if rng.random() < 0.15:
                v = odd[rng.integers(len(odd))]
            elif t.startswith("char"):
                v = bytes(rng.integers(0, 256, size=rng.integers(0, 17)).astype(np.uint8))
            elif "int" in t:
                v = int(rng.integers(0, 3)) if rng.random() < 0.5 else int(rng.integers(0, 256))
            else:
                v = float(rng.normal(scale=10.0))
            if n and not t.startswith("char"):
                v = [v] * n if not isinstance(v, list) else v
            args.append(v)
        try:
            m = cls(*args)
        except Exception:  # noqa: BLE001 - the generator refused this combination
            continue
        m = stamp(m, int(rng.integers(0, 256)), int(rng.integers(0, 256)))
        sim.handle(m, sim.time)
        handled += 1
        if k % 100 == 0:
            sim.tick(sim.time + 0.1)
    for junk in (None, 3, "HEARTBEAT", object()):
        assert sim.handle(junk, 0.0) == []
    assert handled > 1000
    assert sum(sim.rejected.values()) > 0
    assert np.all(np.isfinite(sim.uav.n)) and np.all(np.abs(sim.uav.roll) <= sim.s.uavs.roll_limit_rad + 1e-12)
    assert np.all(np.isfinite(sim.gimbal.az)) and np.all(np.isfinite(sim.gimbal.el))
    sim.tick(sim.time + 1.0)  # still runs


# ------------------------------------------------------- fast paths of the hot loop


@pytest.mark.parametrize("origin", [(47.397742, 8.545594, 488.0), (0.0, 0.0, 0.0), (-33.9, 151.2, 10.0),
                                    (89.9, -179.9, 3000.0)])
def test_local_geodetic_is_pymap3d_ned2geodetic(origin):
    """GLOBAL_POSITION_INT's conversion (origin precomputed, plain floats) equals pymap3d's."""
    from sim_bridge.core import LocalGeodetic

    lat0, lon0, h0 = origin
    geo = LocalGeodetic(lat0, lon0, h0)
    rng = np.random.default_rng(7)
    # The keep-in box and beyond, ground to well above the UAVs.
    for n, e, d in rng.uniform([-1000.0, -1000.0, -500.0], [1500.0, 1500.0, 10.0], (300, 3)):
        lat, lon, h = geo(n, e, d)
        rlat, rlon, rh = (float(v) for v in pymap3d.ned2geodetic(n, e, d, lat0, lon0, h0))
        assert abs(lat - rlat) < 1e-11 and abs(wrap_angle(math.radians(lon - rlon))) < 1e-12
        assert abs(h - rh) < 1e-6


def test_gimbal_clamp_check_equals_the_matrix_computation():
    """The scalar clamp check is the angle between the commanded and the reachable axis (eqs 21-25)."""
    s = _pointing_scenario()
    sim = SimBridgeCore(s)
    rng = np.random.default_rng(12)
    for k in range(300):
        sim.uav.roll[0], sim.uav.chi[0] = rng.uniform(-0.6, 0.6), rng.uniform(-math.pi, math.pi)
        frame = ("earth", "vehicle")[k % 2]
        flags = D.GIMBAL_MANAGER_FLAGS_YAW_LOCK if frame == "earth" else D.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME
        pitch, yaw = rng.uniform(-1.6, 0.6), rng.uniform(-math.pi, math.pi)
        sim.handle(_gimbal_msg(pitch, yaw, flags), sim.time)
        # Reference: gimbal_command's (clamped) angles, the optical axis back in NED.
        az_c, el_c = sim._direction_to_body(np.array([0]))
        axis_b = np.array([math.cos(el_c[0]) * math.cos(az_c[0]), math.cos(el_c[0]) * math.sin(az_c[0]),
                           math.sin(el_c[0])])
        axis = camera.body_from_ned_matrix(sim.uav.roll[0], 0.0, sim.uav.chi[0]).T @ axis_b
        yaw_e = yaw + (sim.uav.chi[0] if frame == "vehicle" else 0.0)
        want = np.array([math.cos(-pitch) * math.cos(yaw_e), math.cos(-pitch) * math.sin(yaw_e), math.sin(-pitch)])
        ref = math.acos(min(1.0, float(axis @ want)))
        assert sim._gimbal_clamp_error(0) == pytest.approx(ref, abs=1e-7)
    assert 0 < sim.counters()["gimbal_clamped"] < 300  # both outcomes exercised
