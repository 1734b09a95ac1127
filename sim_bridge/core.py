"""The simulator's sans-I/O core: truth, physics, camera and the vehicles' MAVLink face.

:class:`SimBridgeCore` owns the ground truth and the simulated clock.  It
steps the UAVs (thesis eqs 1-6, :func:`cotrack.aircraft.step_aircraft`),
their gimbals (eqs 19-27) and the targets (section 2.2) in fixed physics
steps, renders every camera frame (eqs 10-18, :func:`cotrack.camera.detect`
with occlusion by the city), and speaks MAVLink 2 as N fixed-wing vehicles
(system ids 1..N) that MAVProxy and QGroundControl recognise as ArduPlane.

Outputs (``tick``)
------------------
=================================  ==============  ==================================
message                            rate            to
=================================  ==============  ==================================
HEARTBEAT, SYS_STATUS, SYSTEM_TIME 1 Hz            ``agent:N`` and ``ground``
ATTITUDE, GLOBAL_POSITION_INT,     telemetry_hz    ``agent:N`` and ``ground``
LOCAL_POSITION_NED,
GIMBAL_DEVICE_ATTITUDE_STATUS
COTRACK_TARGET_DETECTION           camera.rate_hz  ``agent:N`` (one per frame, count 0
                                                   when nothing is seen; split in parts)
LOCAL_POSITION_NED (truth feed),   camera.rate_hz  ``gcs`` (radio placement, metrics)
COTRACK_TARGET_TRUTH
=================================  ==============  ==================================

The truth feed's LOCAL_POSITION_NED of vehicle ``N`` comes from component
``codec.SIM_COMPID`` (25) of system ``N``, the vehicle's telemetry from its
autopilot component: the gcs gets both (it forwards the telemetry to the
external ground stations) and takes only the truth feed for its radio.

Rates are realised on the physics grid: an event is sent at the first step
at or after its due time, at most once per step.  Every message is stamped
(:func:`cotrack.nodes.stamp`) with the vehicle's
system id ``N`` and ``MAV_COMP_ID_AUTOPILOT1`` but the truth feed:
COTRACK_TARGET_TRUTH comes from ``codec.SIM_SYSID`` (210) /
``codec.SIM_COMPID`` (25), which is not a vehicle, and the truth feed's
LOCAL_POSITION_NED from system ``N`` / ``codec.SIM_COMPID``.  Every time
field is simulated time since mission start (``time_boot_ms``, ``time_usec``).  The local frame of LOCAL_POSITION_NED
and of the cotrack messages is the scenario's NED frame, whose geodetic
origin (ground level, ``down = 0``) is ``scenario.origin``;
GLOBAL_POSITION_INT converts with :func:`pymap3d.ned2geodetic`'s algorithm
(:class:`LocalGeodetic`, origin precomputed; ``alt`` is the ellipsoidal
height, taken as MSL; ``relative_alt`` the height above the ground).

Inputs (``handle``)
-------------------
Only messages whose ``target_system`` is a vehicle's own id are acted on
(``0`` = every vehicle reachable on the link, see :meth:`SimBridgeCore.handle`,
for COMMAND_LONG / _INT, PARAM_REQUEST_LIST / _READ, MISSION_REQUEST_LIST and
FILE_TRANSFER_PROTOCOL, never for setpoints):

* SET_ATTITUDE_TARGET: the roll of the quaternion becomes the held roll
  command (GUIDED only), clamped to ``phi_max`` (counted).
* GIMBAL_MANAGER_SET_PITCHYAW: pitch (positive up, from the horizon) and
  yaw of the camera axis.  Yaw is from north when GIMBAL_MANAGER_FLAGS_YAW_LOCK
  or _YAW_IN_EARTH_FRAME is set, else from the nose (MAVLink's rule; the
  agents set YAW_LOCK).  The direction is held in that frame and converted
  to body azimuth/elevation commands with the current attitude at every
  physics step (:func:`cotrack.aircraft.gimbal_command`), as a stabilised
  gimbal manager does.
* SET_MODE, COMMAND_LONG or COMMAND_INT MAV_CMD_DO_SET_MODE: GUIDED (15),
  LOITER (12), RTL (11), ArduPlane numbering.
* The ground-station handshakes: PARAM_REQUEST_LIST / _READ / PARAM_SET
  (:data:`PARAMS`), FILE_TRANSFER_PROTOCOL (NAK, so MAVProxy falls back to
  PARAM_REQUEST_LIST), MISSION_REQUEST_LIST (MISSION_COUNT 0), a mission
  upload, clear, item or current-item request (MISSION_ACK
  MAV_MISSION_UNSUPPORTED), COMMAND_LONG / COMMAND_INT REQUEST_MESSAGE /
  REQUEST_AUTOPILOT_CAPABILITIES / GET_HOME_POSITION; any other command is
  answered MAV_RESULT_UNSUPPORTED.
* SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL: the rate of a streamed
  message on the requester's link only (the agent's, or the ground
  stations'), as ArduPilot keeps rates per channel; see
  :meth:`SimBridgeCore._set_message_interval`.

Replies go to ``agent:N`` when the sender is agent ``100 + N``, else to
``ground``.  Anything else is ignored and counted in :attr:`rejected`
(reason -> count); expected traffic without effect (a ground station's
HEARTBEAT, REQUEST_DATA_STREAM, ...) is counted in :attr:`ignored`.
:meth:`SimBridgeCore.handle` never raises.  A command acts at the
simulator's current time (the simulator owns the clock; ``now`` is only the
sender's idea of it).

Flight modes
------------
GUIDED: the agent's roll command is held.  A vehicle in GUIDED without a
SET_ATTITUDE_TARGET for longer than ``mission.command_timeout_s``
(parameter FS_CMD_TMO) enters the failsafe: it orbits (clockwise,
radius WP_LOITER_RAD) a circle tangent to its course where it is, with the
centre moved inside the keep-in box if needed; HEARTBEAT system_status is
MAV_STATE_CRITICAL and the RC-receiver health bit of SYS_STATUS is cleared
(the agent's command stream stands in for a pilot's RC link).  The next
accepted SET_ATTITUDE_TARGET ends it.  LOITER: orbit the tangent circle
where the mode was entered.  RTL: fly to home (the start point) and orbit
it.  All orbits use :func:`sim_bridge.guidance.orbit_roll_command`.
"""

from __future__ import annotations

import copy
import functools
import math
import numbers
import struct
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack import camera, world
from cotrack.aircraft import G, AircraftState, GimbalState, gimbal_command, step_aircraft, step_gimbal
from cotrack.config import Scenario
from cotrack.mavlink import codec
from cotrack.mavlink.dialect import load_dialect
from cotrack.nodes import GCS, GROUND, Outgoing, agent, stamp
from cotrack.worldgen import Initial, initial_conditions, rng_stream
from sim_bridge.guidance import min_orbit_radius, orbit_roll_command, tangent_orbit_centre

__all__ = [
    "MODE_GUIDED",
    "MODE_LOITER",
    "MODE_RTL",
    "MODE_NAMES",
    "NOMINAL_PHYSICS_DT",
    "ParamSpec",
    "PARAMS",
    "LocalGeodetic",
    "SimBridgeCore",
]

# ArduPlane custom_mode numbers (ardupilotmega.xml PLANE_MODE), so MAVProxy
# and QGroundControl show the mode names.
MODE_RTL = 11
MODE_LOITER = 12
MODE_GUIDED = codec.MODE_GUIDED
MODE_NAMES = {MODE_GUIDED: "GUIDED", MODE_LOITER: "LOITER", MODE_RTL: "RTL"}

#: Physics step aimed at [s]; the step used divides the camera period exactly.
#: The integrators are exact for a held command (aircraft.step_aircraft
#: sub-steps at 0.1 s, the gimbal servo is solved in closed form), so the
#: step only sets how often commands and the orbit guidance are sampled:
#: 10 Hz, ArduPlane's navigation rate, and one step per default camera frame.
NOMINAL_PHYSICS_DT = 0.1

#: Default loiter / failsafe radius [m] (ArduPlane's WP_LOITER_RAD is 60 m).
DEFAULT_LOITER_RADIUS_M = 60.0
#: The loiter radius is kept at least this multiple of the tightest turn.
LOITER_RADIUS_MARGIN = 1.25

# A roll command counts as clamped only beyond this [rad], so that a command
# at exactly phi_max that went through float32 (on the wire) is not counted.
_CLAMP_TOL = 1e-4
# The gimbal command counts as clamped when the reachable axis is further
# than this [rad] from the requested direction.
_GIMBAL_CLAMP_TOL = 1e-3
_EPS_T = 1e-9

# Gimbal command frames.
_GIMBAL_BODY = 0       # hold body az/el angles (the start: straight down)
_GIMBAL_EARTH = 1      # hold an earth-frame direction (yaw from north)
_GIMBAL_VEHICLE = 2    # yaw from the nose, pitch from the horizon

# Message types a ground station or agent sends routinely that need no answer.
_IGNORED_TYPES = frozenset({
    "HEARTBEAT", "REQUEST_DATA_STREAM", "SYSTEM_TIME", "TIMESYNC", "COMMAND_ACK", "PARAM_VALUE",
    "RADIO_STATUS", "MISSION_ACK", "STATUSTEXT", "PING",
})
# Requests that MAVLink allows to be broadcast (target_system 0).
_BROADCAST_OK = frozenset({"COMMAND_LONG", "COMMAND_INT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
                           "MISSION_REQUEST_LIST", "FILE_TRANSFER_PROTOCOL"})
# Mission-protocol requests that would change or read a mission item: refused with MISSION_ACK
# MAV_MISSION_UNSUPPORTED (the vehicle flies no missions), so a ground station does not time out.
_MISSION_REFUSED = frozenset({"MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_ITEM_INT", "MISSION_ITEM",
                              "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_SET_CURRENT"})

# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload) opcodes and errors.
_FTP_NAK = 129
_FTP_OPEN_RO = 4
_FTP_LIST_DIR = 3
_FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_ERR_FILE_NOT_FOUND = 10
_FTP_HEADER = struct.Struct("<HBBBBBBI")
_FTP_PAYLOAD_LEN = 251

#: The messages each vehicle streams, by MAVLink name: at ``mission.telemetry_hz``
#: (:meth:`SimBridgeCore._telemetry_rows`) and at 1 Hz (:meth:`SimBridgeCore._slow_rows`); their rates are
#: what SET/GET_MESSAGE_INTERVAL and REQUEST_MESSAGE reach (a test holds the rows to these lists).
FAST_STREAM = ("ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "GIMBAL_DEVICE_ATTITUDE_STATUS")
SLOW_STREAM = ("HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME")
# MESSAGE_INTERVAL's fields: message_id uint16, interval_us int32 (a reply outside them cannot be encoded).
_MAX_INTERVAL_MSG_ID = 65535
_MAX_INTERVAL_US = 2**31 - 1


def _interval_msg_id(value: float) -> bool:
    """Whether a (finite) SET/GET_MESSAGE_INTERVAL param1 is a message id MESSAGE_INTERVAL can carry (uint16)."""
    return float(value).is_integer() and 0 <= value <= _MAX_INTERVAL_MSG_ID


# MAV_CMD numbers used here (common.xml).
_CMD_DO_SET_MODE = 176
_CMD_GET_HOME_POSITION = 410
_CMD_GET_MESSAGE_INTERVAL = 510
_CMD_SET_MESSAGE_INTERVAL = 511
_CMD_REQUEST_MESSAGE = 512
_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
_MSG_ID_SET_MODE = 11  # ArduPilot acks SET_MODE with this as `command`

#: cotrack's version in AUTOPILOT_VERSION.flight_sw_version (major, minor, patch).
_SW_VERSION = (0, 1, 0)


# ---------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ParamSpec:
    """One vehicle parameter (PARAM_VALUE, MAV_PARAM_TYPE_REAL32).

    ``value`` computes the default from the scenario and the vehicle id;
    read-only parameters mirror the scenario (every process must agree on
    them: the agents plan with the same numbers) and ignore PARAM_SET.
    """

    name: str
    doc: str
    value: Callable[[Scenario, int], float]
    writable: bool = False
    bounds: Callable[[Scenario], tuple[float, float]] | None = None


def _loiter_radius_bounds(s: Scenario) -> tuple[float, float]:
    return (LOITER_RADIUS_MARGIN * min_orbit_radius(s.uavs.speed_mps, s.uavs.roll_limit_rad), 5000.0)


def _default_loiter_radius(s: Scenario) -> float:
    return max(DEFAULT_LOITER_RADIUS_M, _loiter_radius_bounds(s)[0])


#: The parameter set every vehicle reports, in PARAM_VALUE index order.
PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("SYSID_THISMAV", "vehicle system id", lambda s, n: float(n)),
    ParamSpec("AIRSPEED", "constant speed V_g [m/s] (uavs.speed_mps)", lambda s, n: s.uavs.speed_mps),
    ParamSpec("ROLL_LIMIT_DEG", "phi_max [deg] (uavs.roll_limit_deg)", lambda s, n: s.uavs.roll_limit_deg),
    ParamSpec("ROLL_GAIN", "k_roll of eq 4 [1/s] (uavs.roll_gain)", lambda s, n: s.uavs.roll_gain),
    ParamSpec("CAM_FOV", "camera full field of view [deg]", lambda s, n: s.camera.fov_deg),
    ParamSpec("CAM_RANGE", "camera slant range [m]", lambda s, n: s.camera.range_m),
    ParamSpec("CAM_RATE", "camera frame rate [Hz]", lambda s, n: s.camera.rate_hz),
    ParamSpec("FS_CMD_TMO", "command time-out before the failsafe orbit [s]",
              lambda s, n: s.mission.command_timeout_s, True, lambda s: (0.1, 600.0)),
    ParamSpec("WP_LOITER_RAD", "LOITER / RTL / failsafe orbit radius [m]",
              lambda s, n: _default_loiter_radius(s), True, _loiter_radius_bounds),
)
_PARAM_INDEX = {p.name: i for i, p in enumerate(PARAMS)}


def _param_name(raw: Any) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


def _finite(*values: Any) -> bool:
    """True if every value is a real number (not a bool) and finite."""
    return all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(float(v))
               for v in values)


# ---------------------------------------------------------------- the core


class SimBridgeCore:
    """Ground truth, physics and camera of every UAV, behind a MAVLink face.

    Parameters
    ----------
    scenario : Scenario
    initial : Initial, optional
        Initial conditions (:func:`cotrack.worldgen.initial_conditions` of the
        scenario when not given).  The simulator steps its own copies of the
        states and of the targets, so the object can be shared.
    physics_dt : float, optional
        Physics step [s]; must divide the camera period ``1 / camera.rate_hz``
        into a whole number of steps.  Default: the step nearest
        :data:`NOMINAL_PHYSICS_DT` (0.1 s) that does.

    Attributes
    ----------
    rejected : collections.Counter
        Ignored input by reason (``other_system``, ``nan``, ``not_guided``,
        ``unexpected_type``, ``error:<exception>``, ...).
    ignored : collections.Counter
        Expected input that needs no action, by message type.
    """

    def __init__(self, scenario: Scenario, initial: Initial | None = None, *,
                 physics_dt: float | None = None) -> None:
        s = scenario
        self.s = s
        self.d = load_dialect()
        init = initial if initial is not None else initial_conditions(s)
        self.city = init.city
        self.targets = copy.deepcopy(init.targets, memo={id(init.city): init.city})
        self.uav: AircraftState = init.uavs.copy()
        self.gimbal: GimbalState = init.gimbals.copy()
        self.home = np.array(init.home, dtype=float).reshape(-1, 2)
        self.uav_ids = np.asarray(init.uav_ids, dtype=np.int64)
        self.target_ids = np.asarray(init.target_ids, dtype=np.int64)
        n_uav = len(self.uav_ids)
        self._index = {int(u): i for i, u in enumerate(self.uav_ids)}

        # Clock: physics step k is at t = k * dt; a frame every `_frame_steps`.
        period = 1.0 / s.camera.rate_hz
        if physics_dt is None:
            self._frame_steps = max(1, round(period / NOMINAL_PHYSICS_DT))
        else:
            ratio = period / float(physics_dt)
            if physics_dt <= 0 or abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                raise ValueError(f"physics_dt {physics_dt} must divide the camera period {period} s")
            self._frame_steps = int(round(ratio))
        self.dt = period / self._frame_steps
        self._k = 0
        self._events_done = -1
        self._next_telemetry = 0.0
        self._next_slow = 0.0
        # SET_MESSAGE_INTERVAL, per link as ArduPilot keeps it per channel: (destination, vehicle
        # index, message id) -> interval [s] (> 0) or -1.0 (off), and the next time each is due.
        self._intervals: dict[tuple[str, int, int], float] = {}
        self._next_due: dict[tuple[str, int, int], float] = {}
        fast_s = 1.0 / s.mission.telemetry_hz
        self._stream_periods: dict[int, float] = {
            **{getattr(self.d, f"MAVLINK_MSG_ID_{name}"): fast_s for name in FAST_STREAM},
            **{getattr(self.d, f"MAVLINK_MSG_ID_{name}"): 1.0 for name in SLOW_STREAM}}

        # Random streams of the scenario seed (cotrack.worldgen.STREAMS).
        self._motion_rng = rng_stream(s.mission.seed, "motion")
        self._camera_rng = rng_stream(s.mission.seed, "camera")
        self._los = functools.partial(world.line_of_sight, self.city)
        o = s.origin
        self._geodetic = LocalGeodetic(o.latitude_deg, o.longitude_deg, o.altitude_m)

        # Per-vehicle autopilot state.
        self.mode = np.full(n_uav, MODE_GUIDED, dtype=np.int64)
        self.roll_cmd = np.zeros(n_uav)           # held GUIDED roll command
        self._u_applied = np.zeros(n_uav)         # command of the last physics step
        self.last_command_t = np.zeros(n_uav)     # mission start counts as a command
        self.failsafe = np.zeros(n_uav, dtype=bool)
        self.orbit_centre = self.home.copy()
        self._gimbal_frame = np.full(n_uav, _GIMBAL_BODY, dtype=np.int64)
        self._gimbal_body_cmd = np.stack([self.gimbal.az.copy(), self.gimbal.el.copy()], axis=-1)
        self._gimbal_pitch = np.zeros(n_uav)      # MAVLink pitch, positive up
        self._gimbal_yaw = np.zeros(n_uav)
        self.frame_seq = np.zeros(n_uav, dtype=np.int64)
        self.params = [{p.name: float(p.value(s, int(u))) for p in PARAMS} for u in self.uav_ids]

        self.rejected: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self._count: Counter[str] = Counter()
        self._handlers: dict[str, Callable[[Any, int, tuple[str, int, int]], list[Outgoing]]] = {
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "GIMBAL_MANAGER_SET_PITCHYAW": self._on_gimbal_pitchyaw,
            "SET_MODE": self._on_set_mode,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            **{t: self._on_mission_refused for t in _MISSION_REFUSED},
        }

    # ------------------------------------------------------------ clock

    @property
    def time(self) -> float:
        """Simulated time of the current state [s]."""
        return self._k * self.dt

    @property
    def frame_period(self) -> float:
        """Camera frame period [s] (a whole number of physics steps)."""
        return self.dt * self._frame_steps

    def tick(self, now: float) -> list[Outgoing]:
        """Advance the physics in fixed steps up to ``now`` and emit what falls due.

        The events of each step (telemetry, camera frames, truth feed) are
        emitted once, at the step's time; the events of ``t = 0`` on the
        first call.  ``now`` earlier than the current time does nothing.
        """
        out: list[Outgoing] = []
        target_k = math.floor(float(now) / self.dt + 1e-6)
        while True:
            if self._events_done < self._k:
                out.extend(self._events())
                self._events_done = self._k
            if self._k >= target_k:
                return out
            self._step()

    def _step(self) -> None:
        """One physics step of every UAV, gimbal and target (commands held)."""
        u = self._roll_commands()
        az_c, el_c = self._gimbal_commands()
        uc = self.s.uavs
        self.uav = step_aircraft(self.uav, u, self.dt, speed=uc.speed_mps, roll_gain=uc.roll_gain,
                                 roll_limit=uc.roll_limit_rad)
        self.gimbal = step_gimbal(self.gimbal, az_c, el_c, self.dt, self.s.gimbal)
        if len(self.targets):
            self.targets.step(self.dt, self._motion_rng)
        self._u_applied = u
        self._k += 1
        self._count["physics_steps"] += 1
        self._check_failsafe()

    def _roll_commands(self) -> NDArray[np.float64]:
        """Roll command per UAV: the agent's in GUIDED, the orbit guidance otherwise."""
        auto = (self.mode != MODE_GUIDED) | self.failsafe
        lim = self.s.uavs.roll_limit_rad
        u = np.minimum(np.maximum(self.roll_cmd, -lim), lim)  # numpy.clip, without its wrapper's cost
        if auto.any():
            radius = np.array([p["WP_LOITER_RAD"] for p in self.params])
            orbit = orbit_roll_command(self.uav.n, self.uav.e, self.uav.chi, self.orbit_centre, radius,
                                       self.s.uavs.speed_mps, self.s.uavs.roll_limit_rad, 1)
            u = np.where(auto, orbit, u)
        return u

    def _gimbal_commands(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Body az/el commands: held angles, or the held direction under the current attitude."""
        az = self._gimbal_body_cmd[:, 0].copy()
        el = self._gimbal_body_cmd[:, 1].copy()
        held = self._gimbal_frame != _GIMBAL_BODY
        if held.any():
            a, e = self._direction_to_body(np.flatnonzero(held))
            az[held], el[held] = a, e
        return az, el

    def _direction_to_body(self, idx: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Gimbal angles (clamped) that put the camera axis on the held direction of UAVs ``idx``."""
        chi = self.uav.chi[idx]
        vehicle = (self._gimbal_frame[idx] == _GIMBAL_VEHICLE).tolist()
        yaw = [c + g if v else g for c, g, v in zip(chi.tolist(), self._gimbal_yaw[idx].tolist(), vehicle)]
        # MAVLink pitch is positive up; the project's elevation positive down.
        el = (-self._gimbal_pitch[idx]).tolist()
        # geometry.az_el_to_unit on floats (its cosines and sines from numpy, in two calls).
        k = len(yaw)
        cos = np.cos(np.array(el + yaw)).tolist()
        sin = np.sin(np.array(yaw + el)).tolist()
        p = self.uav.p_ned[idx]
        target = [(pn + cos[i] * cos[k + i], pe + cos[i] * sin[i], pd + sin[k + i])
                  for i, (pn, pe, pd) in enumerate(p.tolist())]
        return gimbal_command(p, self.uav.roll[idx], 0.0, chi, np.array(target).reshape(-1, 3), self.s.gimbal)

    def _check_failsafe(self) -> None:
        """Enter the failsafe orbit where GUIDED commands have timed out."""
        timeout = np.array([p["FS_CMD_TMO"] for p in self.params])
        late = (self.mode == MODE_GUIDED) & ~self.failsafe & (self.time - self.last_command_t > timeout + _EPS_T)
        for i in np.flatnonzero(late):
            self.failsafe[i] = True
            self.orbit_centre[i] = self._safe_orbit_centre(i)
            self._count["failsafe_entries"] += 1

    def _tangent_centre(self, i: int) -> NDArray[np.float64]:
        r = self.params[i]["WP_LOITER_RAD"]
        return tangent_orbit_centre(self.uav.n[i], self.uav.e[i], self.uav.chi[i], r, 1)

    def _safe_orbit_centre(self, i: int) -> NDArray[np.float64]:
        """Tangent-circle centre, moved so the whole circle lies in the keep-in box."""
        c = self._tangent_centre(i)
        r = self.params[i]["WP_LOITER_RAD"]
        n0, n1, e0, e1 = self.s.keep_in_box()
        lo = np.array([n0 + r, e0 + r])
        hi = np.array([n1 - r, e1 - r])
        mid = 0.5 * (lo + hi)
        return np.where(lo <= hi, np.clip(c, lo, hi), mid)

    # ------------------------------------------------------------ outputs

    def _events(self) -> list[Outgoing]:
        t = self.time
        out: list[Outgoing] = []
        if t >= self._next_slow - _EPS_T:
            out.extend(self._slow_telemetry(t))
            self._next_slow = math.floor(t + _EPS_T) + 1.0
        hz = self.s.mission.telemetry_hz
        if t >= self._next_telemetry - _EPS_T:
            out.extend(self._telemetry(t))
            self._next_telemetry = (math.floor(t * hz + 1e-6) + 1) / hz
        if self._k % self._frame_steps == 0:
            out.extend(self._camera_frame(t))
            out.extend(self._truth_feed(t))
        return out

    def _vehicle(self, i: int, msg: Any) -> Any:
        return stamp(msg, int(self.uav_ids[i]), codec.VEHICLE_COMPID)

    def _both(self, i: int, msg: Any) -> list[Outgoing]:
        """To the vehicle's agent and to the external ground station (one object), each at its link's rate."""
        m = self._vehicle(i, msg)
        own = agent(int(self.uav_ids[i]))
        if not self._intervals:  # the scenario's rates on every link (the usual case)
            return [Outgoing(own, m), Outgoing(GROUND, m)]
        mid = m.get_msgId()
        return [Outgoing(dest, m) for dest in (own, GROUND) if self._due(dest, i, mid)]

    def _due(self, dest: str, i: int, msg_id: int) -> bool:
        """Whether a streamed message goes to ``dest`` now (its SET_MESSAGE_INTERVAL; at most the stream's rate).

        A set interval keeps its phase (due times ``t0 + k interval``), so an
        interval that is not a multiple of the stream's period averages to its
        rate; after a gap longer than one interval it restarts from now.
        """
        key = (dest, i, msg_id)
        interval = self._intervals.get(key)
        if interval is None:
            return True
        if interval < 0.0:
            return False
        t = self.time
        due = self._next_due.get(key, -math.inf)
        if t < due - _EPS_T:
            return False
        self._next_due[key] = due + interval if t - due < interval else t + interval
        return True

    def _slow_telemetry(self, t: float) -> list[Outgoing]:
        """HEARTBEAT, SYS_STATUS and SYSTEM_TIME of every vehicle (1 Hz)."""
        out: list[Outgoing] = []
        for i in range(len(self.uav_ids)):
            for msg in self._slow_rows(i, t):
                out.extend(self._both(i, msg))
        return out

    def _slow_rows(self, i: int, t: float) -> tuple[Any, ...]:
        """Vehicle ``i``'s 1 Hz messages at ``t`` (:data:`SLOW_STREAM`), not yet stamped with its ids."""
        return self._heartbeat(i), self._sys_status(i), self.d.MAVLink_system_time_message(0, _ms(t))

    def _heartbeat(self, i: int) -> Any:
        d = self.d
        # ArduPlane reports these flags in GUIDED, LOITER and RTL alike.
        base = (d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | d.MAV_MODE_FLAG_SAFETY_ARMED
                | d.MAV_MODE_FLAG_GUIDED_ENABLED | d.MAV_MODE_FLAG_STABILIZE_ENABLED)
        status = d.MAV_STATE_CRITICAL if self.failsafe[i] else d.MAV_STATE_ACTIVE
        return d.MAVLink_heartbeat_message(d.MAV_TYPE_FIXED_WING, d.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                           int(self.mode[i]), status, 3)

    def _sensor_bits(self) -> int:
        d = self.d
        return (d.MAV_SYS_STATUS_SENSOR_3D_GYRO | d.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | d.MAV_SYS_STATUS_SENSOR_3D_MAG | d.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | d.MAV_SYS_STATUS_SENSOR_GPS | d.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | d.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | d.MAV_SYS_STATUS_SENSOR_YAW_POSITION
                | d.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | d.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                | d.MAV_SYS_STATUS_SENSOR_RC_RECEIVER | d.MAV_SYS_STATUS_AHRS)

    def _sys_status(self, i: int) -> Any:
        present = self._sensor_bits()
        health = present & ~self.d.MAV_SYS_STATUS_SENSOR_RC_RECEIVER if self.failsafe[i] else present
        # No geofence (neither present nor enabled) and so never breached: its health bit set, as
        # ArduPilot sets it, because MAVProxy announces "fence breach" on a clear geofence health bit.
        health |= self.d.MAV_SYS_STATUS_GEOFENCE
        # Battery unknown: voltage UINT16_MAX, current and remaining -1.
        return self.d.MAVLink_sys_status_message(present, present, health, 0, 65535, -1, -1, 0, 0, 0, 0, 0, 0)

    def _telemetry(self, t: float) -> list[Outgoing]:
        """ATTITUDE, GLOBAL_POSITION_INT, LOCAL_POSITION_NED, GIMBAL_DEVICE_ATTITUDE_STATUS of every vehicle."""
        out: list[Outgoing] = []
        for i, msgs in enumerate(self._telemetry_rows(t)):
            for m in msgs:
                out.extend(self._both(i, m))
        return out

    def _telemetry_rows(self, t: float) -> list[tuple[Any, ...]]:
        """Per vehicle, its telemetry messages at ``t`` (not yet stamped with its ids)."""
        d, s, st = self.d, self.s, self.uav
        v = s.uavs.speed_mps
        ms = _ms(t)
        chi, roll, alt = st.chi.tolist(), st.roll.tolist(), st.alt.tolist()
        north, east = st.n.tolist(), st.e.tolist()
        vn, ve = (v * np.cos(st.chi)).tolist(), (v * np.sin(st.chi)).tolist()
        yaw_rate = ((G / v) * np.tan(st.roll)).tolist()  # eq 3 corrected
        roll_rate = (s.uavs.roll_gain * (self._roll_commands() - st.roll)).tolist()  # eq 4
        hdg = (np.round(np.degrees(np.mod(st.chi, 2.0 * np.pi)) * 100.0).astype(int) % 36000).tolist()
        q = self._gimbal_quaternions()
        flags = d.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
        lock = d.GIMBAL_DEVICE_FLAGS_YAW_LOCK
        frames = self._gimbal_frame.tolist()
        rows: list[tuple[Any, ...]] = []
        for i in range(len(self.uav_ids)):
            lat, lon, h = self._geodetic(north[i], east[i], -alt[i])
            g_flags = flags | (lock if frames[i] == _GIMBAL_EARTH else 0)
            rows.append((
                d.MAVLink_attitude_message(ms, roll[i], 0.0, chi[i], roll_rate[i], 0.0, yaw_rate[i]),
                d.MAVLink_global_position_int_message(
                    ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(h * 1e3)),
                    int(round(alt[i] * 1e3)), _cm(vn[i]), _cm(ve[i]), 0, hdg[i]),
                d.MAVLink_local_position_ned_message(ms, north[i], east[i], -alt[i], vn[i], ve[i], 0.0),
                d.MAVLink_gimbal_device_attitude_status_message(
                    0, 0, ms, g_flags, q[i], math.nan, math.nan, math.nan, 0, chi[i], yaw_rate[i], 1),
            ))
        return rows

    def _gimbal_quaternions(self) -> list[list[float]]:
        """Earth-frame attitude of each camera (gimbal frame, x = optical axis) as ``[w, x, y, z]``.

        The gimbal axes in NED are ``R_ned_from_body R_body_from_gimbal =
        Rz(chi) Rx(roll) . Rz(az) Ry(-el)`` (active; the inverses of eqs 12
        and 11 corrected, pitch 0), so the quaternion is the Hamilton product
        ``qz(chi) qx(roll) qz(az) qy(-el)``.  Its 3-2-1 Euler angles are the
        camera's yaw from north and pitch (positive up) in MAVLink's sense.
        """
        out = []
        for chi, roll, az, el in zip(self.uav.chi.tolist(), self.uav.roll.tolist(), self.gimbal.az.tolist(),
                                     self.gimbal.el.tolist()):
            # Plain floats, the operations of _q_axis / _q_mul (five UAVs: numpy's
            # per-call overhead was most of the telemetry's cost).
            q = _q_axis_f(chi, 3)
            for angle, axis in ((roll, 1), (az, 3), (-el, 2)):
                q = _q_mul_f(q, _q_axis_f(angle, axis))
            out.append(list(q))
        return out

    def _camera_frame(self, t: float) -> list[Outgoing]:
        """One frame of every camera: COTRACK_TARGET_DETECTION to each agent (eqs 10-18)."""
        st, g = self.uav, self.gimbal
        n_uav = len(self.uav_ids)
        p_uav = st.p_ned
        seen = [(np.zeros(0, dtype=np.int64), np.zeros((0, 2)))] * n_uav
        if len(self.targets):
            p_t = np.column_stack([self.targets.pos, np.zeros(len(self.targets))])
            # Only targets within some camera's slant range can be seen.  detect()
            # draws noise per visible pair in UAV-major, target-ascending order,
            # so passing the in-range subset (in order) gives the same draws.
            rng_m = np.linalg.norm(p_uav[:, None, :] - p_t[None, :, :], axis=-1)
            near = np.flatnonzero((rng_m <= self.s.camera.range_m).any(axis=0))
            if near.size:
                sub = camera.detect(p_uav, st.roll, 0.0, st.chi, g.az, g.el, p_t[near], self.s.camera,
                                    self._camera_rng, line_of_sight=self._los)
                seen = [(near[idx], px) for idx, px in sub]
        usec = _us(t)
        out: list[Outgoing] = []
        for i, (idx, px) in enumerate(seen):
            state = [p_uav[i, 0], p_uav[i, 1], p_uav[i, 2], st.roll[i], 0.0, st.chi[i], g.az[i], g.el[i]]
            msgs = codec.detection_messages(self.d, usec, int(self.frame_seq[i]) & 0xFFFFFFFF, state,
                                            self.target_ids[idx], px)
            self.frame_seq[i] += 1
            self._count["frames"] += 1
            self._count["detections"] += len(idx)
            dest = agent(int(self.uav_ids[i]))
            out.extend(Outgoing(dest, self._vehicle(i, m)) for m in msgs)
        return out

    def _truth_feed(self, t: float) -> list[Outgoing]:
        """Truth to the ground-station process: UAV positions (radio) and targets (metrics).

        A UAV's position is stamped with its system id and ``codec.SIM_COMPID``, not its autopilot's
        component: the gcs also gets the vehicle's own LOCAL_POSITION_NED telemetry (to forward it at
        the telemetry rate and under SET_MESSAGE_INTERVAL), and the component tells the two apart, so
        its radio is placed at the camera rate only, as in-process.
        """
        st = self.uav
        ms = _ms(t)
        v = self.s.uavs.speed_mps
        out = [Outgoing(GCS, stamp(self.d.MAVLink_local_position_ned_message(
            ms, float(st.n[i]), float(st.e[i]), float(-st.alt[i]),
            float(v * math.cos(st.chi[i])), float(v * math.sin(st.chi[i])), 0.0),
            int(self.uav_ids[i]), codec.SIM_COMPID))
            for i in range(len(self.uav_ids))]
        for m in codec.truth_messages(self.d, _us(t), self.target_ids, self.targets.pos, self.targets.vel):
            out.append(Outgoing(GCS, stamp(m, codec.SIM_SYSID, codec.SIM_COMPID)))
        return out

    # ------------------------------------------------------------ inputs

    def handle(self, msg: Any, now: float, *, vehicle: int | None = None) -> list[Outgoing]:
        """Act on one received message (see the module docstring); never raises.

        ``vehicle``: the UAV whose own link (UDP port) the message came on.
        Such a link reaches that vehicle only, as a vehicle's radio: a
        broadcast (target 0) acts on it alone (once per vehicle when the gcs
        relays a broadcast to every port, not once per port and vehicle), and
        a message for another vehicle is ``other_system``.  None (the
        in-memory bus): every vehicle is reachable.
        """
        try:
            return self._dispatch(msg, vehicle)
        except Exception as exc:  # noqa: BLE001 - a service never crashes on a packet
            self.rejected[f"error:{type(exc).__name__}"] += 1
            return []

    def _dispatch(self, msg: Any, vehicle: int | None = None) -> list[Outgoing]:
        get_type = getattr(msg, "get_type", None)
        if not callable(get_type):
            self.rejected["not_a_message"] += 1
            return []
        mtype = get_type()
        handler = self._handlers.get(mtype)
        if handler is None:
            if mtype in _IGNORED_TYPES:
                self.ignored[mtype] += 1
            else:
                self.rejected["unexpected_type"] += 1
            return []
        target = getattr(msg, "target_system", None)
        if not isinstance(target, numbers.Integral) or isinstance(target, bool):
            self.rejected["no_target"] += 1
            return []
        if vehicle is not None and target not in (0, vehicle):
            self.rejected["other_system"] += 1
            return []
        if target == 0:
            if mtype not in _BROADCAST_OK:
                self.rejected["broadcast_setpoint"] += 1
                return []
            targets = [self._index[vehicle]] if vehicle in self._index else list(range(len(self.uav_ids)))
        elif int(target) in self._index:
            targets = [self._index[int(target)]]
        else:
            self.rejected["other_system"] += 1
            return []
        src_sys, src_comp = int(msg.get_srcSystem()), int(msg.get_srcComponent())
        n = src_sys - 100
        dest = agent(n) if n in self._index else GROUND
        out: list[Outgoing] = []
        for i in targets:
            out.extend(handler(msg, i, (dest, src_sys, src_comp)))
        return out

    # -- setpoints

    def _on_set_attitude_target(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        q = [float(x) for x in msg.q]
        if len(q) != 4 or not _finite(*q):
            self.rejected["nan"] += 1
            return []
        if msg.type_mask & self.d.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            self.rejected["attitude_ignored"] += 1
            return []
        w, x, y, z = q
        norm2 = w * w + x * x + y * y + z * z
        if norm2 < 1e-6:
            self.rejected["bad_quaternion"] += 1
            return []
        # Roll of the 3-2-1 Euler angles of the (normalised) quaternion.
        roll = math.atan2(2.0 * (w * x + y * z), norm2 - 2.0 * (x * x + y * y))
        if self.mode[i] != MODE_GUIDED:
            self.rejected["not_guided"] += 1
            return []
        lim = self.s.uavs.roll_limit_rad
        if abs(roll) > lim + _CLAMP_TOL:
            self._count["roll_clamped"] += 1
        self.roll_cmd[i] = min(max(roll, -lim), lim)
        self.last_command_t[i] = self.time
        self._count["attitude_commands"] += 1
        if self.failsafe[i]:
            self.failsafe[i] = False
            self._count["failsafe_exits"] += 1
        return []

    def _on_gimbal_pitchyaw(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        pitch, yaw = msg.pitch, msg.yaw
        if not _finite(pitch, yaw):
            self.rejected["nan"] += 1
            return []
        d = self.d
        flags = int(msg.flags)
        if flags & d.GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME:
            frame = _GIMBAL_VEHICLE
        elif flags & (d.GIMBAL_MANAGER_FLAGS_YAW_LOCK | d.GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME):
            frame = _GIMBAL_EARTH
        else:
            frame = _GIMBAL_VEHICLE  # MAVLink: without YAW_LOCK, yaw follows the vehicle
        self._gimbal_frame[i] = frame
        self._gimbal_pitch[i] = float(pitch)
        self._gimbal_yaw[i] = float(yaw)
        self._count["gimbal_commands"] += 1
        if self._gimbal_clamp_error(i) > _GIMBAL_CLAMP_TOL:
            self._count["gimbal_clamped"] += 1
        return []

    def _gimbal_clamp_error(self, i: int) -> float:
        """Angle [rad] between the held direction of UAV ``i`` and the camera axis the limits allow.

        Scalar closed form of :func:`cotrack.aircraft.gimbal_command` for
        pitch 0: the direction in NED rotated into the body frame (eq 12
        corrected: about down by the course, then about the nose by the
        roll), its azimuth and elevation clamped, and the angle measured in
        the body frame (a rotation keeps angles), without building matrices
        for one vector.
        """
        cfg = self.s.gimbal
        chi, roll = float(self.uav.chi[i]), float(self.uav.roll[i])
        yaw = float(self._gimbal_yaw[i]) + (chi if self._gimbal_frame[i] == _GIMBAL_VEHICLE else 0.0)
        el_ned = -float(self._gimbal_pitch[i])  # MAVLink pitch is positive up
        ce = math.cos(el_ned)
        ln, le, ld = ce * math.cos(yaw), ce * math.sin(yaw), math.sin(el_ned)
        cy, sy, cr, sr = math.cos(chi), math.sin(chi), math.cos(roll), math.sin(roll)
        x1, y1 = cy * ln + sy * le, -sy * ln + cy * le
        lb = (x1, cr * y1 + sr * ld, -sr * y1 + cr * ld)
        az = math.atan2(lb[1], lb[0])
        el = math.asin(min(1.0, max(-1.0, lb[2])))
        if cfg.az_limit_rad < math.pi - 1e-12:  # else the azimuth turns all the way round
            az = min(max(az, -cfg.az_limit_rad), cfg.az_limit_rad)
        lo, hi = cfg.el_limits_rad
        el = min(max(el, lo), hi)
        c = math.cos(el)
        dot = c * math.cos(az) * lb[0] + c * math.sin(az) * lb[1] + math.sin(el) * lb[2]
        return math.acos(max(-1.0, min(1.0, dot)))

    # -- modes

    def _set_mode(self, i: int, mode: int) -> bool:
        """Switch vehicle ``i`` to ``mode``; False if the mode is not supported."""
        if mode not in MODE_NAMES:
            return False
        if mode != self.mode[i]:
            self._count["mode_changes"] += 1
        if mode == MODE_LOITER and self.mode[i] != MODE_LOITER:
            self.orbit_centre[i] = self._tangent_centre(i)
        elif mode == MODE_RTL:
            self.orbit_centre[i] = self.home[i]
        elif mode == MODE_GUIDED and (self.mode[i] != MODE_GUIDED or self.failsafe[i]):
            # Keep the bank it has until the agent's first command; the
            # command time-out starts now.
            self.roll_cmd[i] = float(self._u_applied[i])
            self.last_command_t[i] = self.time
        self.failsafe[i] = False  # the mode now governs
        self.mode[i] = mode
        return True

    def _ack(self, i: int, command: int, result: int, src: tuple[str, int, int]) -> Outgoing:
        dest, sys_id, comp_id = src
        m = self.d.MAVLink_command_ack_message(int(command), int(result), 0, 0, sys_id, comp_id)
        return Outgoing(dest, self._vehicle(i, m))

    def _on_set_mode(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        d = self.d
        ok = bool(msg.base_mode & d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) and self._set_mode(i, int(msg.custom_mode))
        if not ok:
            self.rejected["unsupported_mode"] += 1
        result = d.MAV_RESULT_ACCEPTED if ok else d.MAV_RESULT_UNSUPPORTED
        return [self._ack(i, _MSG_ID_SET_MODE, result, src)]

    def _on_command(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        """COMMAND_LONG or COMMAND_INT (the same commands and parameters 1-2; each answered by a COMMAND_ACK)."""
        d = self.d
        cmd = int(msg.command)
        if cmd == _CMD_DO_SET_MODE:
            if not _finite(msg.param1, msg.param2):
                self.rejected["nan"] += 1
                return [self._ack(i, cmd, d.MAV_RESULT_DENIED, src)]
            custom = int(msg.param1) & d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            ok = bool(custom) and float(msg.param2).is_integer() and self._set_mode(i, int(msg.param2))
            if not ok:
                self.rejected["unsupported_mode"] += 1
            return [self._ack(i, cmd, d.MAV_RESULT_ACCEPTED if ok else d.MAV_RESULT_UNSUPPORTED, src)]
        if cmd == _CMD_REQUEST_MESSAGE:
            if not _finite(msg.param1):
                self.rejected["nan"] += 1
                return [self._ack(i, cmd, d.MAV_RESULT_DENIED, src)]
            reply = self._requested_message(i, int(msg.param1))
            if reply is None:
                return [self._ack(i, cmd, d.MAV_RESULT_UNSUPPORTED, src)]
            return [self._ack(i, cmd, d.MAV_RESULT_ACCEPTED, src), Outgoing(src[0], self._vehicle(i, reply))]
        if cmd == _CMD_GET_HOME_POSITION:  # MAVProxy asks every few seconds
            home = self._vehicle(i, self._home_position(i))
            return [self._ack(i, cmd, d.MAV_RESULT_ACCEPTED, src), Outgoing(src[0], home)]
        if cmd == _CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            reply = self._autopilot_version(i)
            return [self._ack(i, cmd, d.MAV_RESULT_ACCEPTED, src), Outgoing(src[0], self._vehicle(i, reply))]
        if cmd == _CMD_SET_MESSAGE_INTERVAL:
            return [self._ack(i, cmd, self._set_message_interval(i, msg.param1, msg.param2, src[0]), src)]
        if cmd == _CMD_GET_MESSAGE_INTERVAL:
            if not _finite(msg.param1):
                self.rejected["nan"] += 1
                return [self._ack(i, cmd, d.MAV_RESULT_DENIED, src)]
            if not _interval_msg_id(msg.param1):
                # ACCEPTED with a reply that cannot be encoded left the ground station waiting (review)
                self.rejected["bad_message_interval"] += 1
                return [self._ack(i, cmd, d.MAV_RESULT_DENIED, src)]
            mid = int(msg.param1)
            reply = d.MAVLink_message_interval_message(mid, self._interval_us(src[0], i, mid))
            return [self._ack(i, cmd, d.MAV_RESULT_ACCEPTED, src), Outgoing(src[0], self._vehicle(i, reply))]
        self._count["unsupported_commands"] += 1
        return [self._ack(i, cmd, d.MAV_RESULT_UNSUPPORTED, src)]

    def _stream_period_s(self, msg_id: int) -> float | None:
        """The scenario's period of a streamed message (``mission.telemetry_hz`` or 1 Hz), None if not streamed."""
        return self._stream_periods.get(msg_id)

    def _set_message_interval(self, i: int, msg_id: Any, interval_us: Any, dest: str) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for the requester's link; the MAV_RESULT.

        ``interval_us`` -1 stops the message, 0 restores the scenario's rate,
        a positive value sets the interval (no faster than the stream: the
        telemetry is computed at ``mission.telemetry_hz``, the slow messages
        at 1 Hz).  Only the requester's link changes (``agent:N`` or the
        ground stations), as ArduPilot keeps rates per channel: a ground
        station cannot starve the agent of its vehicle's position.  HEARTBEAT
        stays at 1 Hz (the link's liveness: DENIED); a message the vehicle
        does not stream is UNSUPPORTED.
        """
        d = self.d
        if not _finite(msg_id, interval_us):
            self.rejected["nan"] += 1
            return d.MAV_RESULT_DENIED
        if not (_interval_msg_id(msg_id) and interval_us <= _MAX_INTERVAL_US):  # beyond what MESSAGE_INTERVAL says
            self.rejected["bad_message_interval"] += 1
            return d.MAV_RESULT_DENIED
        mid, us = int(msg_id), float(interval_us)
        if self._stream_period_s(mid) is None:
            self._count["message_interval_unsupported"] += 1
            return d.MAV_RESULT_UNSUPPORTED
        if mid == d.MAVLINK_MSG_ID_HEARTBEAT or (us < 0.0 and us != -1.0):
            self.rejected["bad_message_interval"] += 1
            return d.MAV_RESULT_DENIED
        key = (dest, i, mid)
        self._next_due.pop(key, None)
        if us == 0.0:
            self._intervals.pop(key, None)
        else:
            self._intervals[key] = -1.0 if us < 0.0 else us * 1e-6
        self._count["message_interval_set"] += 1
        return d.MAV_RESULT_ACCEPTED

    def _interval_us(self, dest: str, i: int, msg_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us on ``dest``'s link: the rate in force, -1 if off or not streamed."""
        period = self._stream_period_s(msg_id)
        if period is None:
            return -1
        interval = self._intervals.get((dest, i, msg_id))
        if interval is None:
            return int(round(period * 1e6))
        return -1 if interval < 0.0 else int(round(max(interval, period) * 1e6))

    def _requested_message(self, i: int, msg_id: int) -> Any | None:
        """A message MAV_CMD_REQUEST_MESSAGE may ask for (as it is now), or None."""
        d = self.d
        if msg_id == d.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version(i)
        if msg_id == d.MAVLINK_MSG_ID_HOME_POSITION:
            return self._home_position(i)
        if self._stream_period_s(msg_id) is None:
            return None
        # a streamed message as it is now (rare: every row is built, the one asked for sent)
        rows = (*self._slow_rows(i, self.time), *self._telemetry_rows(self.time)[i])
        return next((m for m in rows if m.get_msgId() == msg_id), None)

    def _autopilot_version(self, i: int) -> Any:
        d = self.d
        caps = (d.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | d.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | d.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)  # no FTP: params by PARAM_REQUEST_LIST
        major, minor, patch = _SW_VERSION
        version = (major << 24) | (minor << 16) | (patch << 8) | d.FIRMWARE_VERSION_TYPE_DEV
        return d.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                   int(self.uav_ids[i]))

    def _home_position(self, i: int) -> Any:
        hn, he = (float(v) for v in self.home[i])
        lat, lon, h = self._geodetic(hn, he, 0.0)
        return self.d.MAVLink_home_position_message(
            int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(float(h) * 1e3)),
            hn, he, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _us(self.time))

    # -- parameters

    def _param_value(self, i: int, k: int) -> Outgoing:
        p = PARAMS[k]
        m = self.d.MAVLink_param_value_message(p.name.encode("ascii"), float(self.params[i][p.name]),
                                               self.d.MAV_PARAM_TYPE_REAL32, len(PARAMS), k)
        return m

    def _on_param_request_list(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        return [Outgoing(src[0], self._vehicle(i, self._param_value(i, k))) for k in range(len(PARAMS))]

    def _on_param_request_read(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        k = int(msg.param_index)
        if k < 0:
            k = _PARAM_INDEX.get(_param_name(msg.param_id), -1)
        if not 0 <= k < len(PARAMS):
            self.rejected["unknown_param"] += 1
            return []
        return [Outgoing(src[0], self._vehicle(i, self._param_value(i, k)))]

    def _on_param_set(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        name = _param_name(msg.param_id)
        k = _PARAM_INDEX.get(name)
        if k is None:
            self.rejected["unknown_param"] += 1
            return []
        spec = PARAMS[k]
        value = msg.param_value
        if not _finite(value):
            self.rejected["nan"] += 1
        elif not spec.writable:
            self._count["param_read_only"] += 1
        else:
            lo, hi = spec.bounds(self.s) if spec.bounds is not None else (-math.inf, math.inf)
            if lo <= float(value) <= hi:
                self.params[i][name] = float(value)
                self._count["param_set"] += 1
            else:
                self.rejected["param_out_of_range"] += 1
        # Always echo the value now in force (the ground station's confirmation).
        return [Outgoing(src[0], self._vehicle(i, self._param_value(i, k)))]

    # -- ground-station handshakes

    def _on_ftp(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        """NAK every MAVLink FTP request: no file server (MAVProxy then fetches params by list)."""
        raw = bytes(int(b) & 0xFF for b in list(msg.payload)[:_FTP_HEADER.size])
        if len(raw) < _FTP_HEADER.size:
            self.rejected["malformed"] += 1
            return []
        seq, session, opcode = _FTP_HEADER.unpack(raw)[:3]
        err = _FTP_ERR_FILE_NOT_FOUND if opcode in (_FTP_OPEN_RO, _FTP_LIST_DIR) else _FTP_ERR_UNKNOWN_COMMAND
        head = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, _FTP_NAK, 1, opcode, 0, 0, 0)
        payload = list(head) + [err] + [0] * (_FTP_PAYLOAD_LEN - len(head) - 1)
        _, sys_id, comp_id = src
        reply = self.d.MAVLink_file_transfer_protocol_message(0, sys_id, comp_id, payload)
        self._count["ftp_nak"] += 1
        return [Outgoing(src[0], self._vehicle(i, reply))]

    def _on_mission_request_list(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        _, sys_id, comp_id = src
        reply = self.d.MAVLink_mission_count_message(sys_id, comp_id, 0, int(getattr(msg, "mission_type", 0)))
        return [Outgoing(src[0], self._vehicle(i, reply))]

    def _on_mission_refused(self, msg: Any, i: int, src: tuple[str, int, int]) -> list[Outgoing]:
        _, sys_id, comp_id = src
        self._count["mission_refused"] += 1
        reply = self.d.MAVLink_mission_ack_message(sys_id, comp_id, self.d.MAV_MISSION_UNSUPPORTED,
                                                   int(getattr(msg, "mission_type", 0)))
        return [Outgoing(src[0], self._vehicle(i, reply))]

    # ------------------------------------------------------------ accessors

    def truth_snapshot(self) -> dict[str, Any]:
        """The current truth (copies): for the runner, the trace and tests.

        Keys: ``time``; ``uav_ids``; ``uav_n``, ``uav_e``, ``uav_chi``,
        ``uav_roll``, ``uav_alt`` (U,); ``gimbal_az``, ``gimbal_el`` (U,);
        ``roll_cmd`` (U,, the command in force: the agent's in GUIDED, the
        orbit guidance's otherwise); ``target_truth`` (T, 4) ``[n, v_n, e,
        v_e]``; ``target_ids`` (T,); ``failsafe`` (U,) bool; ``modes`` list of
        mode names.
        """
        st = self.uav
        return {
            "time": self.time,
            "uav_ids": self.uav_ids.copy(),
            "uav_n": st.n.copy(), "uav_e": st.e.copy(), "uav_chi": st.chi.copy(),
            "uav_roll": st.roll.copy(), "uav_alt": st.alt.copy(),
            "gimbal_az": self.gimbal.az.copy(), "gimbal_el": self.gimbal.el.copy(),
            "roll_cmd": self._roll_commands(),
            "target_truth": self.targets.truth_state() if len(self.targets) else np.zeros((0, 4)),
            "target_ids": self.target_ids.copy(),
            "failsafe": self.failsafe.copy(),
            "modes": [MODE_NAMES[int(m)] for m in self.mode],
        }

    def counters(self) -> dict[str, int]:
        """Event counts: ``frames``, ``detections``, ``physics_steps``, ``attitude_commands``,
        ``roll_clamped``, ``gimbal_commands``, ``gimbal_clamped``, ``failsafe_entries``,
        ``failsafe_exits``, ``mode_changes``, ``unsupported_commands``, ``param_set``,
        ``param_read_only``, ``ftp_nak``, ..., plus ``rejected`` (total of :attr:`rejected`)."""
        out = {k: 0 for k in ("frames", "detections", "physics_steps", "attitude_commands", "roll_clamped",
                              "gimbal_commands", "gimbal_clamped", "failsafe_entries", "failsafe_exits",
                              "mode_changes", "unsupported_commands")}
        out.update(self._count)
        out["rejected"] = sum(self.rejected.values())
        return out


def _q_axis(angle: NDArray[np.float64], axis: int) -> NDArray[np.float64]:
    """Quaternions ``[w, x, y, z]`` (N, 4) of rotations by ``angle`` about x (1), y (2) or z (3)."""
    a = np.asarray(angle, dtype=float).reshape(-1)
    q = np.zeros((a.size, 4))
    q[:, 0] = np.cos(a / 2.0)
    q[:, axis] = np.sin(a / 2.0)
    return q


def _q_mul(p: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hamilton product of quaternion stacks ``[w, x, y, z]`` (N, 4)."""
    pw, px, py, pz = p.T
    qw, qx, qy, qz = q.T
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def _q_axis_f(angle: float, axis: int) -> tuple[float, float, float, float]:
    """:func:`_q_axis` of one angle, as a tuple of floats."""
    s = math.sin(angle / 2.0)
    return (math.cos(angle / 2.0), s if axis == 1 else 0.0, s if axis == 2 else 0.0, s if axis == 3 else 0.0)


def _q_mul_f(p: tuple[float, ...], q: tuple[float, ...]) -> tuple[float, float, float, float]:
    """:func:`_q_mul` of one pair of quaternions, as a tuple of floats."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw)


def _ms(t: float) -> int:
    """Simulated milliseconds (time_boot_ms, uint32)."""
    return int(round(t * 1e3)) & 0xFFFFFFFF


def _us(t: float) -> int:
    """Simulated microseconds (time_usec)."""
    return int(round(t * 1e6))


def _cm(v: float) -> int:
    """m/s to the int16 cm/s of GLOBAL_POSITION_INT."""
    return int(max(-32768, min(32767, round(v * 100.0))))


class LocalGeodetic:
    """NED offsets from a fixed geodetic origin to WGS-84 latitude, longitude and height.

    :func:`pymap3d.ned2geodetic` (``enu2ecef`` then ``ecef2geodetic``, the
    closed form with one Newton-like correction of the reduced latitude) on
    plain floats, with the origin's ECEF position and trigonometry computed
    once: pymap3d recomputes them and goes through numpy on every call, which
    made GLOBAL_POSITION_INT the simulator's most expensive message.  Equal
    to pymap3d to rounding (tested to 1e-11 deg and 1e-6 m over the city).

    Parameters
    ----------
    lat0_deg, lon0_deg, h0 : float
        Origin (ground level of the local frame, ``down = 0``): degrees,
        degrees, metres above the ellipsoid.
    """

    A = 6378137.0            # WGS-84 semi-major axis [m] (pymap3d's "wgs84")
    B = 6356752.31424518     # semi-minor axis [m]

    def __init__(self, lat0_deg: float, lon0_deg: float, h0: float) -> None:
        a, b = self.A, self.B
        lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
        self._sl, self._cl = math.sin(lat0), math.cos(lat0)
        self._so, self._co = math.sin(lon0), math.cos(lon0)
        # geodetic2ecef of the origin (radius of curvature of the prime vertical).
        n_prime = a ** 2 / math.hypot(a * self._cl, b * self._sl)
        self._x0 = (n_prime + h0) * self._cl * self._co
        self._y0 = (n_prime + h0) * self._cl * self._so
        self._z0 = (n_prime * (b / a) ** 2 + h0) * self._sl
        self._e = math.sqrt(a ** 2 - b ** 2)  # linear eccentricity
        self._lim = math.pi / 2 - np.finfo(float).eps

    def __call__(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """``(lat_deg, lon_deg, h_m)`` of the point ``[north, east, down]`` of the local frame."""
        up = -down
        t = self._cl * up - self._sl * north          # enu2uvw
        w = self._sl * up + self._cl * north
        x = self._x0 + self._co * t - self._so * east
        y = self._y0 + self._so * t + self._co * east
        z = self._z0 + w
        a, b, e = self.A, self.B, self._e
        r2 = x * x + y * y + z * z
        u = math.sqrt(0.5 * (r2 - e * e) + 0.5 * math.hypot(r2 - e * e, 2.0 * e * z))
        hxy = math.hypot(x, y)
        hue = math.hypot(u, e)
        if abs(u) <= 1e-8 or hxy <= 1e-8:  # on the axis or at the centre (numpy.isclose(., 0))
            beta = 0.0 if abs(z) <= 1e-8 else math.copysign(math.pi / 2, z)
        else:
            beta = math.atan(hue / u * z / hxy)
            beta += ((b * u - a * hue + e * e) * math.sin(beta)) / (a * hue / math.cos(beta) - e * e * math.cos(beta))
        if beta >= self._lim or beta <= -self._lim:
            lat, cos_beta = math.copysign(math.pi / 2, beta), 0.0
        else:
            lat, cos_beta = math.atan(a / b * math.tan(beta)), math.cos(beta)
        h = math.hypot(z - b * math.sin(beta), hxy - a * cos_beta)
        if x * x / a ** 2 + y * y / a ** 2 + z * z / b ** 2 < 1.0:
            h = -h  # inside the ellipsoid
        return math.degrees(lat), math.degrees(math.atan2(y, x)), h
