"""Scenario configuration: one typed, validated dataclass tree.

A scenario is a TOML file whose tables mirror the dataclasses below
(``[map]``, ``[uavs]``, ``[gimbal]``, ``[camera]``, ``[targets]``,
``[ground_station]``, ``[keep_in]``, ``[origin]``, ``[channel]``,
``[estimator]``, ``[planner]``, ``[mission]``).  Every key is optional; a
missing key takes the default documented on its field.  A preset may name a
``base`` preset whose values it overrides.

Coordinates are ``[north, east]`` in metres in the local north-east-down
(NED) frame whose geodetic origin is ``[origin]``; angles are degrees in the
file and radians everywhere in the code (use the ``*_rad`` properties).

Validation refuses an unknown key, a value of the wrong type or outside its
range with a :class:`ConfigError` that names the file, the key path, the
value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
import unicodedata
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "ConfigError",
    "MapConfig",
    "UavConfig",
    "GimbalConfig",
    "CameraConfig",
    "TargetConfig",
    "GroundStationConfig",
    "KeepInConfig",
    "OriginConfig",
    "ChannelConfig",
    "EstimatorConfig",
    "PlannerConfig",
    "MissionConfig",
    "Scenario",
    "preset_names",
    "load_scenario",
    "scenario_from_dict",
    "scenario_to_dict",
    "config_sha256",
]


class ConfigError(ValueError):
    """A scenario file or value is malformed.

    The message is one line: ``<file>: <key.path>: <reason>``.
    """


def flag_message(exc: ConfigError, flags: Mapping[str, str]) -> str:
    """The message of ``exc`` naming the command-line flag that set the bad value.

    ``flags`` maps a dotted key to its flag (``{"mission.seed": "--seed"}``);
    an override error ``<override>: mission.seed: must be >= 0 (got -1)``
    becomes ``--seed (mission.seed): must be >= 0 (got -1)``. Other errors
    (a scenario file's) are returned as they are.
    """
    text = str(exc)
    for key, flag in flags.items():
        prefix = f"<override>: {key}: "
        if text.startswith(prefix):
            return f"{flag} ({key}): {text[len(prefix):]}"
    return text


def _f(default: Any, *, lo: float | None = None, hi: float | None = None,
       choices: tuple | None = None, doc: str = "", length: int | None = None,
       names: tuple[str, ...] | None = None, factory: bool = False) -> Any:
    """Declare a field with its validation bounds and documentation.

    Parameters
    ----------
    default
        The default value, or with ``factory`` a callable returning it.
    lo, hi
        Inclusive bounds of a number (of each number of a list or tuple).
    choices
        The allowed values of a string.
    doc
        What the field means, shown in the documentation.
    length
        The number of entries of a fixed-size list.
    names
        The names of the entries of a fixed-size list (or of each entry of a
        list of them), e.g. ``("north", "east")``: a malformed entry's error
        then says what the numbers are, not only how many.
    factory
        ``default`` is a default factory.
    """
    meta = {"lo": lo, "hi": hi, "choices": choices, "doc": doc, "length": length, "names": names}
    if factory:
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------- tables


@dataclass(frozen=True)
class MapConfig:
    """The city: a square grid of roads with one building in each block."""

    size_m: float = _f(500.0, lo=100.0, hi=10000.0, doc="side of the square city")
    road_spacing_m: float = _f(100.0, lo=20.0, hi=1000.0, doc="distance between parallel roads")
    road_half_width_m: float = _f(10.0, lo=0.5, hi=50.0,
                                  doc="buildings stand this far back from a road's centre line (targets drive "
                                      "on it: 0 put them on the walls, hidden from most views)")
    building_height_m: tuple[float, float] = _f((10.0, 70.0), lo=0.0, hi=1000.0, length=2,
                                                names=("min", "max"),
                                                doc="[min, max] of the uniformly drawn heights")
    seed: int | None = _f(None, lo=0, doc="seed of the building heights; none: derived from mission.seed")


@dataclass(frozen=True)
class UavConfig:
    """The fixed-wing UAVs (thesis eqs 1-6)."""

    count: int = _f(2, lo=1, hi=50)
    start: Literal["random"] | list[tuple[float, float, float]] = _f(
        "random", names=("north", "east", "heading_deg"),
        doc="'random' or a list of [north, east, heading_deg] per UAV")
    start_spread_m: float = _f(150.0, lo=0.0, hi=5000.0,
                               doc="random starts lie within this distance of a target")
    speed_mps: float = _f(15.0, lo=1.0, hi=100.0, doc="constant ground speed V_g")
    altitude_m: Literal["auto"] | list[float] = _f(
        "auto", doc="'auto' (tallest building + altitude_clearance_m + altitude_step_m * i) or one per UAV")
    altitude_clearance_m: float = _f(30.0, lo=0.0, hi=1000.0)
    altitude_step_m: float = _f(10.0, lo=0.0, hi=500.0, doc="altitude separation between UAVs")
    roll_limit_deg: float = _f(30.0, lo=1.0, hi=60.0, doc="phi_max of eq 5")
    roll_gain: float = _f(2.0, lo=0.05, hi=50.0, doc="k_roll of eq 4 [1/s] (time constant 1/k_roll)")

    @property
    def roll_limit_rad(self) -> float:
        return math.radians(self.roll_limit_deg)


@dataclass(frozen=True)
class GimbalConfig:
    """Pan-tilt gimbal (thesis eqs 19-27). Elevation is positive toward the body's down axis."""

    az_limit_deg: float = _f(180.0, lo=0.0, hi=180.0, doc="|azimuth| limit relative to the nose")
    el_limits_deg: tuple[float, float] = _f((0.0, 90.0), lo=-90.0, hi=90.0, length=2,
                                            names=("min", "max"),
                                            doc="[min, max] elevation; 90 looks straight down")
    gain: float = _f(5.0, lo=0.1, hi=100.0, doc="k_az = k_el of eqs 26-27 [1/s]")
    rate_limit_dps: float = _f(120.0, lo=1.0, hi=2000.0, doc="angular rate limit of each axis")

    @property
    def az_limit_rad(self) -> float:
        return math.radians(self.az_limit_deg)

    @property
    def el_limits_rad(self) -> tuple[float, float]:
        return (math.radians(self.el_limits_deg[0]), math.radians(self.el_limits_deg[1]))

    @property
    def rate_limit_rps(self) -> float:
        return math.radians(self.rate_limit_dps)


#: How often an agent sends its vehicle the roll command again, at the latest (at its next camera frame) [s]:
#: ``mission.command_timeout_s`` must leave it room (:func:`_check_cross`).
COMMAND_RESEND_S = 0.5
#: Most UAV altitude [m] (GLOBAL_POSITION_INT carries millimetres in 32 bits: 2,147 km).
MAX_ALTITUDE_M = 10000.0
#: Most road length of a city [km] (``2 (size / spacing + 1) size``): the planner's search for lost road
#: targets keeps a 10 m cell of it each, 1.2 s and 420 MB per planner at 2,020 km (10 km, 100 m).
MAX_ROAD_KM = 2100.0

#: Most roll sequences the planner searches (``planner.roll_levels ** planner.horizon``): it scores every one
#: each control period; 9^6 = 531,441 took 14 s per 2 s of mission and 21^8 exhausted 24 GB (QA, session 13).
MAX_ROLL_SEQUENCES = 20000

#: Floor of the bearing std of :attr:`CameraConfig.bearing_sigma_rad` [rad] (0.0057 deg).
MIN_BEARING_SIGMA_RAD = 1e-4


@dataclass(frozen=True)
class CameraConfig:
    """Gimbaled camera (thesis eqs 10-18)."""

    rate_hz: float = _f(10.0, lo=0.1, hi=100.0, doc="frame rate")
    fov_deg: float = _f(50.0, lo=1.0, hi=170.0, doc="full field of view of the square image")
    image_px: int = _f(1024, lo=16, hi=20000, doc="M: side of the square image in pixels")
    noise_deg: float = _f(5.0, lo=0.0, hi=45.0,
                          doc="std of each of two angular errors perpendicular to the line of sight "
                              "(0: a noiseless camera, whose bearings the filter takes at 1e-4 rad)")
    range_m: float = _f(200.0, lo=1.0, hi=5000.0, doc="sensing range (slant range)")

    @property
    def fov_rad(self) -> float:
        return math.radians(self.fov_deg)

    @property
    def noise_rad(self) -> float:
        return math.radians(self.noise_deg)

    @property
    def bearing_sigma_rad(self) -> float:
        """The std the filter and the planner give each bearing: :attr:`noise_rad`, at least
        :data:`MIN_BEARING_SIGMA_RAD` (a noiseless camera is simulated exactly, but a bearing of zero
        std would carry infinite information: the filter refuses it)."""
        return max(self.noise_rad, MIN_BEARING_SIGMA_RAD)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels, eq 13: f = M / (2 tan(fov/2))."""
        return self.image_px / (2.0 * math.tan(self.fov_rad / 2.0))


@dataclass(frozen=True)
class TargetConfig:
    """Ground targets."""

    count: int = _f(3, lo=0, hi=200)
    motion: Literal["roads", "straight", "static"] = _f(
        "roads", choices=("roads", "straight", "static"),
        doc="'roads': constant speed on the road grid, forward/left/right at random at each "
            "intersection; 'straight': constant velocity (heading_deg); 'static': stands still")
    speed_mps: tuple[float, float] = _f((2.0, 5.0), lo=0.0, hi=50.0, length=2,
                                        names=("min", "max"),
                                        doc="[min, max] of the uniformly drawn speeds")
    start: Literal["random"] | list[tuple[float, float]] = _f(
        "random", names=("north", "east"),
        doc="'random' (random intersections) or a list of [north, east]")
    start_min_north_m: float = _f(0.0, lo=-1e5, hi=1e5,
                                  doc="'random' starts only at intersections at least this far north (the "
                                      "ground stations of the presets are south of the city: targets far "
                                      "from it, Scenario II case 3)")
    heading_deg: list[float] | None = _f(None, doc="per target, for 'straight' (0 = north, 90 = east)")


@dataclass(frozen=True)
class GroundStationConfig:
    position_m: tuple[float, float] = _f((-275.0, 250.0), lo=-1e5, hi=1e5, length=2,
                                         names=("north", "east"),
                                         doc="[north, east] of the ground station")
    altitude_m: float = _f(2.0, lo=0.0, hi=1000.0, doc="antenna height")


@dataclass(frozen=True)
class KeepInConfig:
    """Rectangle the UAVs must stay in: the city plus a margin, grown to cover the ground station."""

    margin_m: float = _f(150.0, lo=0.0, hi=1e5)
    include_ground_station: bool = _f(True)


@dataclass(frozen=True)
class OriginConfig:
    """Geodetic origin of the local NED frame (for GLOBAL_POSITION_INT)."""

    latitude_deg: float = _f(47.397742, lo=-90.0, hi=90.0)
    longitude_deg: float = _f(8.545594, lo=-180.0, hi=180.0)
    altitude_m: float = _f(488.0, lo=-500.0, hi=9000.0, doc="ground altitude above MSL")


@dataclass(frozen=True)
class ChannelConfig:
    """Packet-erasure radio (thesis eqs 28-33): P(d) = exp(-N gamma d^alpha / (C P))."""

    lossless: bool = _f(False, doc="turn the radio's loss off (P = 1 on every link)")
    tx_power_w: float = _f(0.1, lo=1e-9, hi=1e3, doc="P_i")
    noise_w: float = _f(1e-10, lo=1e-20, hi=1.0, doc="N_j")
    gain_c: float = _f(2.16, lo=1e-9, hi=1e9, doc="C_ij, the mean channel gain constant")
    snr_threshold: float = _f(10.0, lo=1e-6, hi=1e6, doc="gamma (linear)")
    path_loss_exponent: float = _f(3.0, lo=1.0, hi=6.0, doc="alpha")
    latency_s: float = _f(0.02, lo=0.0, hi=5.0, doc="mean per-hop latency")
    jitter_s: float = _f(0.01, lo=0.0, hi=5.0, doc="std of the per-hop latency (truncated at 0)")

    @property
    def reference_range_m(self) -> float:
        """d0 with P(d) = exp(-(d/d0)^alpha): the range at which P = 1/e."""
        k = self.noise_w * self.snr_threshold / (self.gain_c * self.tx_power_w)
        return k ** (-1.0 / self.path_loss_exponent)


@dataclass(frozen=True)
class EstimatorConfig:
    """Information-form EKF (thesis eqs 34-44)."""

    step_s: float = _f(0.1, lo=0.001, hi=10.0,
                       doc="filter step of `cotrack bench estimator` only (in a mission the filter steps "
                           "to each camera frame's time)")
    process_noise_q: float = _f(0.5, lo=0.0, hi=1e4,
                                doc="spectral density q of the white-noise acceleration [m^2/s^3]; "
                                    "0.5: the smallest value not over-confident on average on road "
                                    "targets (2-5 m/s, 90 deg turns), within 1 % of the lowest RMSE "
                                    "(missions/benchmarks/estimator.py q_study; docs/architecture.md)")
    init_sigma_pos_m: float = _f(100.0, lo=0.1, hi=1e5, doc="prior position std ('high')")
    init_sigma_vel_mps: float = _f(5.0, lo=0.01, hi=1e3, doc="prior velocity std")
    late_window_s: float = _f(3.0, lo=0.0, hi=60.0,
                              doc="bearings older than this behind the newest are dropped")
    road_aware: bool = _f(True, doc="predict road targets (targets.motion = 'roads') on the known road "
                                    "grid: forward / left / right moment-matched at each intersection, "
                                    "never off the map (cotrack.estimation.RoadGrid)")
    road_process_noise_q: float = _f(0.1, lo=0.0, hi=1e4,
                                     doc="q [m^2/s^3] of the road-aware filter: the road model explains "
                                         "the turns, so less white acceleration is needed than for the "
                                         "constant-velocity filter (missions/benchmarks/estimator.py road_study)")
    road_iterated_update: bool = _f(True, doc="the road-aware filter re-linearises each update at its "
                                              "posterior (iterated EKF) while that moves the estimate by more "
                                              "than 1 m and 5 % of its horizontal range to the nearest sensor: "
                                              "re-acquiring a target after a long gap (large prior) is far "
                                              "outside the EKF's linear regime")
    road_gate_sigma: float = _f(2.0, lo=0.0, hi=10.0,
                                doc="k: an intersection branches the estimate only if its speed along "
                                    "the road exceeds k velocity stds and it lies within the road's "
                                    "half width + k position stds of the road (else constant velocity)")


@dataclass(frozen=True)
class PlannerConfig:
    """Receding-horizon planner (thesis ch. 4)."""

    period_s: float = _f(2.0, lo=0.1, hi=60.0, doc="control period")
    horizon: int = _f(3, lo=1, hi=8, doc="m, control periods ahead")
    roll_levels: int = _f(5, lo=2, hi=21, doc="discrete roll commands in [-phi_max, phi_max]")
    objective: Literal["j1", "j1+j2"] = _f("j1+j2", choices=("j1", "j1+j2"))
    comm_aware: bool = _f(True, doc="beta on (eq 47); off: beta = 1")
    w2_threshold_m: float = _f(30.0, lo=0.0, hi=1e5,
                               doc="x0: w2 = 0 while (Info/N)^(1/4) <= x0 (eq 53 corrected)")
    w2_gain_per_m: float = _f(0.02, lo=1e-6, hi=100.0, doc="a in w2 = 0.9 tanh(a (x - x0))")
    w2_max: float = _f(0.9, lo=0.0, hi=1.0)
    plan_timeout_periods: int = _f(3, lo=1, hi=100,
                                   doc="a UAV unheard this long leaves allocation and J1")
    dbscan_eps_m: float = _f(100.0, lo=1.0, hi=1e4, doc="one city block")
    stagger: bool = _f(True, doc="offset the UAVs' control periods by period/N")
    lead_frames: int = _f(1, lo=0, hi=100,
                          doc="plan each control period this many camera frames before it starts, from the "
                              "state predicted to its start, and apply it at the start: the planning time "
                              "then delays no command (0: plan at the period's start, the thesis' timing)")
    relays_max: int = _f(2, lo=0, hi=64,
                         doc="comm-aware on a lossy radio: at most this many spare UAVs fly as relays "
                             "toward the ground station (uav_agent.relays); 0: the thesis' method alone")
    relay_min_gain: float = _f(0.1, lo=0.0, hi=64.0,
                               doc="a further relay only while it raises the trackers' summed ground-station "
                                   "link probability (expected trackers whose bearings arrive) by at least this")
    relay_grid_m: float = _f(50.0, lo=5.0, hi=1e4, doc="spacing of the candidate relay points")


@dataclass(frozen=True)
class MissionConfig:
    duration_s: float = _f(120.0, lo=0.1, hi=1e6)
    seed: int = _f(0, lo=0, hi=2**63 - 1)
    failure_uncertainty_m: float = _f(500.0, lo=1.0, hi=1e6,
                                      doc="a run fails once any target's uncertainty exceeds this")
    command_timeout_s: float = _f(5.0, lo=0.1, hi=600.0,
                                  doc="a vehicle with no command this long enters the failsafe orbit")
    telemetry_hz: float = _f(10.0, lo=0.1, hi=100.0)
    signing_key_file: str = _f("", doc="MAVLink 2 signing key file for every link of every process (written by "
                                       "`cotrack keygen FILE`; a relative path is taken from the working "
                                       "directory); empty: unsigned; --signing-key overrides it")


@dataclass(frozen=True)
class Scenario:
    """A whole scenario; the root of the tree."""

    name: str = _f("custom")
    description: str = _f("")
    map: MapConfig = _f(MapConfig, factory=True)
    uavs: UavConfig = _f(UavConfig, factory=True)
    gimbal: GimbalConfig = _f(GimbalConfig, factory=True)
    camera: CameraConfig = _f(CameraConfig, factory=True)
    targets: TargetConfig = _f(TargetConfig, factory=True)
    ground_station: GroundStationConfig = _f(GroundStationConfig, factory=True)
    keep_in: KeepInConfig = _f(KeepInConfig, factory=True)
    origin: OriginConfig = _f(OriginConfig, factory=True)
    channel: ChannelConfig = _f(ChannelConfig, factory=True)
    estimator: EstimatorConfig = _f(EstimatorConfig, factory=True)
    planner: PlannerConfig = _f(PlannerConfig, factory=True)
    mission: MissionConfig = _f(MissionConfig, factory=True)

    @property
    def map_seed(self) -> int:
        return self.map.seed if self.map.seed is not None else self.mission.seed

    def replace(self, **changes: Any) -> "Scenario":
        """Return a copy with dotted-path overrides, validated.

        ``s.replace(**{"camera.range_m": 150, "planner.objective": "j1"})``
        """
        data = scenario_to_dict(self)
        for path, value in changes.items():
            node = data
            keys = path.split(".")
            for k in keys[:-1]:
                if k not in node or not isinstance(node[k], dict):
                    raise ConfigError(f"<override>: {path}: unknown key")
                node = node[k]
            if keys[-1] not in node:
                raise ConfigError(f"<override>: {path}: unknown key")
            node[keys[-1]] = value
        return scenario_from_dict(data, source="<override>")

    def keep_in_box(self) -> tuple[float, float, float, float]:
        """``(n_min, n_max, e_min, e_max)`` of the keep-in rectangle."""
        m = self.keep_in.margin_m
        n0, n1, e0, e1 = -m, self.map.size_m + m, -m, self.map.size_m + m
        if self.keep_in.include_ground_station:
            gn, ge = self.ground_station.position_m
            n0, n1 = min(n0, gn - m), max(n1, gn + m)
            e0, e1 = min(e0, ge - m), max(e1, ge + m)
        return (n0, n1, e0, e1)


# ------------------------------------------------------------------ parsing


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _coerce(value: Any, tp: Any, path: str, meta: dict, source: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and the field's bounds.

    Parameters
    ----------
    value
        The value read from the file.
    tp
        The field's annotation (or, below a list or tuple, its entry's).
    path
        The dotted key path of ``value``, e.g. ``uavs.start[0]``.
    meta
        The field's metadata (see :func:`_f`).
    source
        The file (or ``<dict>``, ``<override>``) named in the error.

    Returns
    -------
    Any
        ``value`` converted to ``tp`` (ints to floats, lists to tuples).

    Raises
    ------
    ConfigError
        ``<source>: <path>: <reason> (got <value>)``, one line.
    """
    def fail(reason: str, *, show: bool = True) -> typing.NoReturn:
        raise ConfigError(f"{source}: {path}: {reason}" + (f" (got {value!r})" if show else ""))

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        arms = typing.get_args(tp)
        shaped: ConfigError | None = None
        for arm in arms:
            try:
                return _coerce(value, arm, path, meta, source)
            except ConfigError as exc:
                if shaped is None and _same_shape(value, arm):
                    shaped = exc
        # The value has the shape of one alternative (a list for a list, a
        # number for a number): what is wrong is inside it, and that arm's
        # own error says what (e.g. the entry with two numbers of three),
        # while "expected 'random' or a list" would contradict the value.
        if shaped is not None:
            raise shaped from None
        allowed = " or ".join(_describe(a, meta) for a in arms)
        hint = ""
        for arm in arms:
            # The commonest slip: one entry written without its brackets.
            if typing.get_origin(arm) is list and not isinstance(value, (list, tuple, dict)):
                try:
                    entry = _coerce(value, typing.get_args(arm)[0], path, meta, source)
                except ConfigError:
                    continue
                hint = f"; a single entry is still a list: [{entry!r}]"
                break
        raise ConfigError(f"{source}: {path}: expected {allowed} (got {value!r}){hint}")
    if tp is type(None):
        if value is not None:
            fail("expected none")
        return None
    if origin is Literal:
        if value not in typing.get_args(tp):
            fail("expected one of " + ", ".join(repr(a) for a in typing.get_args(tp)))
        return value
    if tp is bool:
        if not isinstance(value, bool):
            fail("expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail("expected an integer")
        _bounds(value, meta, fail)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail("expected a number")
        value = float(value)
        if not math.isfinite(value):
            fail("expected a finite number")
        _bounds(value, meta, fail)
        return value
    if tp is str:
        if not isinstance(value, str):
            fail("expected a string")
        if meta.get("choices") and value not in meta["choices"]:
            fail("expected one of " + ", ".join(meta["choices"]))
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        what = f"{len(args)} numbers{_entry_names(meta, len(args))}"
        if not isinstance(value, (list, tuple)):
            fail(f"expected a list of {what}")
        if len(value) != len(args):
            fail(f"expected {what}, got {len(value)}: {value!r}", show=False)
        out = tuple(_coerce(v, a, f"{path}[{i}]", meta, source) for i, (v, a) in enumerate(zip(value, args)))
        if meta.get("length") == 2 and len(out) == 2 and all(isinstance(v, float) for v in out) \
                and "min, max" in meta.get("doc", "") and out[0] > out[1]:
            fail("expected [min, max] with min <= max")
        return out
    if origin is list:
        (arg,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            fail("expected a list")
        return [_coerce(v, arg, f"{path}[{i}]", {**meta, "lo": None, "hi": None} if typing.get_origin(arg) is tuple else meta, source)
                for i, v in enumerate(value)]
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            fail("expected a table")
        return _build(tp, value, path, source)
    fail(f"unsupported type {_type_name(tp)}")


def _entry_names(meta: dict, n: int) -> str:
    """`` [north, east]``: the names of a fixed-size list's ``n`` numbers, or ``""``."""
    names = meta.get("names")
    return f" [{', '.join(names)}]" if names and len(names) == n else ""


def _same_shape(value: Any, tp: Any) -> bool:
    """Whether ``value`` is the kind of thing ``tp`` holds, valid or not.

    A list for a list or tuple, a table for a table, a number for a number,
    and so on.  A ``Literal`` never matches: its error ("expected one of
    'random'") is no more specific than the union's list of alternatives.
    """
    origin = typing.get_origin(tp)
    if origin in (list, tuple):
        return isinstance(value, (list, tuple))
    if dataclasses.is_dataclass(tp):
        return isinstance(value, dict)
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp in (int, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    return False


def _describe(tp: Any, meta: dict) -> str:
    """What ``tp`` accepts, as an alternative in an "expected A or B" message."""
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    if origin is list:
        (arg,) = typing.get_args(tp)
        if typing.get_origin(arg) is tuple:
            n = len(typing.get_args(arg))
            return f"a list of [{', '.join(meta['names'])}]" if _entry_names(meta, n) \
                else f"a list of lists of {n} numbers"
        if arg in (int, float):
            return "a list of numbers"
        return "a list"
    if tp is type(None):
        return "none"
    if tp in (int, float):
        lo, hi = meta.get("lo"), meta.get("hi")
        # A one-sided bound reads ">= 0", not "in [0, None]".
        rng = (f" in [{lo}, {hi}]" if lo is not None and hi is not None
               else f" >= {lo}" if lo is not None else f" <= {hi}" if hi is not None else "")
        return f"{'an integer' if tp is int else 'a number'}{rng}"
    return _type_name(tp)


def _bounds(value: float, meta: dict, fail: typing.Callable[[str], typing.NoReturn]) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and value < lo:
        fail(f"must be >= {lo}")
    if hi is not None and value > hi:
        fail(f"must be <= {hi}")


def _build(cls: type, data: dict, prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            # a file's top level also takes `base` (the preset or file it extends, merged before this)
            allowed = ", ".join(sorted([*fields, *(["base"] if cls is Scenario else [])]))
            raise ConfigError(f"{source}: {path}: unknown key (allowed: {allowed})")
        kwargs[key] = _coerce(value, hints[key], path, dict(fields[key].metadata), source)
    return cls(**kwargs)


def _check_cross(s: Scenario, source: str) -> None:
    """Checks that involve more than one value."""
    def fail(path: str, reason: str) -> typing.NoReturn:
        raise ConfigError(f"{source}: {path}: {reason}")

    if isinstance(s.uavs.start, list) and len(s.uavs.start) != s.uavs.count:
        fail("uavs.start", f"has {len(s.uavs.start)} entries but uavs.count is {s.uavs.count}")
    if isinstance(s.uavs.start, list):
        # a start outside the keep-in box is a typo or a unit slip (a UAV kilometres away, its link at 0
        # for the whole mission); random starts are drawn inside it anyway
        n0, n1, e0, e1 = s.keep_in_box()
        for i, entry in enumerate(s.uavs.start):
            n, e = entry[0], entry[1]
            if not (n0 <= n <= n1 and e0 <= e <= e1):
                fail(f"uavs.start[{i}]", f"[{n:g}, {e:g}] is outside the keep-in box (north {n0:g}..{n1:g} m, "
                                         f"east {e0:g}..{e1:g} m; see [keep_in])")
    if isinstance(s.uavs.altitude_m, list):
        if len(s.uavs.altitude_m) != s.uavs.count:
            fail("uavs.altitude_m", f"has {len(s.uavs.altitude_m)} entries but uavs.count is {s.uavs.count}")
        if min(s.uavs.altitude_m) <= s.map.building_height_m[1]:
            fail("uavs.altitude_m", f"every UAV must fly above the tallest building "
                                    f"({s.map.building_height_m[1]} m)")
        if max(s.uavs.altitude_m) > MAX_ALTITUDE_M:
            fail("uavs.altitude_m", f"at most {MAX_ALTITUDE_M:g} m (got {max(s.uavs.altitude_m):g})")
    elif s.uavs.altitude_clearance_m <= 0.0:  # 'auto': the lowest UAV flies the clearance above the tallest roof
        fail("uavs.altitude_clearance_m", "must be above 0 with altitude_m = 'auto' (every UAV flies above the "
                                          "tallest building)")
    elif s.map.building_height_m[1] + s.uavs.altitude_clearance_m + \
            s.uavs.altitude_step_m * (s.uavs.count - 1) > MAX_ALTITUDE_M:
        fail("uavs.altitude_step_m", f"puts the highest UAV above {MAX_ALTITUDE_M:g} m")
    from cotrack.aircraft import turn_radius  # here: both build on this module
    from cotrack.worldgen import uav_altitudes

    if not s.name.strip() or s.name in (".", "..") or any(c in s.name for c in "/\\") or \
            any(unicodedata.category(c) == "Cc" for c in s.name):  # control characters (NUL, tab, ...) only
        # it names the default output folder out/<name>: "../x" wrote outside out/, "" into out/ itself
        fail("name", f"must name a folder: not empty, no '/', '\\', '..' or control characters "
                     f"(got {s.name!r})")
    seqs = s.planner.roll_levels ** s.planner.horizon
    if seqs > MAX_ROLL_SEQUENCES:
        fail("planner.roll_levels", f"{s.planner.roll_levels}^{s.planner.horizon} (planner.horizon) = {seqs:,} "
                                    f"roll sequences to score every period; at most {MAX_ROLL_SEQUENCES:,}")
    n0, n1, e0, e1 = s.keep_in_box()
    turn_m = 2.0 * float(turn_radius(s.uavs.speed_mps, s.uavs.roll_limit_rad))
    if turn_m > min(n1 - n0, e1 - e0):
        fail("uavs.speed_mps", f"{s.uavs.speed_mps:g} m/s at uavs.roll_limit_deg {s.uavs.roll_limit_deg:g} turns on "
                               f"a {turn_m:,.0f} m circle, wider than the keep-in box ({n1 - n0:g} x {e1 - e0:g} m): "
                               "the UAVs would leave it")
    if s.gimbal.el_limits_deg[1] + s.camera.fov_deg / 2.0 <= 0.0:
        fail("gimbal.el_limits_deg", f"the camera's view ends at {s.gimbal.el_limits_deg[1] + s.camera.fov_deg / 2:g} "
                                     "deg of elevation (0: the horizon, 90: straight down): it never sees the ground")
    lowest = float(uav_altitudes(s).min())
    if s.camera.range_m <= lowest:
        fail("camera.range_m", f"{s.camera.range_m:g} m (slant) cannot reach the ground from the lowest UAV "
                               f"({lowest:g} m up): no target could ever be seen")
    if s.estimator.init_sigma_pos_m > s.mission.failure_uncertainty_m:
        fail("estimator.init_sigma_pos_m", f"{s.estimator.init_sigma_pos_m:g} m is above "
                                           f"mission.failure_uncertainty_m ({s.mission.failure_uncertainty_m:g} m):"
                                           " every mission would fail at its start")
    frame = 1.0 / s.camera.rate_hz
    frames = s.mission.duration_s * s.camera.rate_hz
    if abs(frames - round(frames)) > 1e-6:
        # the simulation steps whole camera frames: 10.6 s at 1 Hz ran 11 s and reported 10.6 (QA, session 13)
        fail("mission.duration_s", f"{s.mission.duration_s:g} s is not a whole number of camera frames "
                                   f"({frame:g} s at camera.rate_hz {s.camera.rate_hz:g})")
    need = max(COMMAND_RESEND_S, frame) + frame  # the agent acts on camera frames; a frame for delivery
    if s.mission.command_timeout_s <= need:
        fail("mission.command_timeout_s", f"must exceed {need:g} s, the agents' command interval (max("
                                          f"{COMMAND_RESEND_S:g} s, one camera frame)) plus a frame: a shorter one "
                                          "puts live vehicles in the failsafe orbit")
    road_km = 2.0 * (s.map.size_m / s.map.road_spacing_m + 1.0) * s.map.size_m / 1e3
    if road_km > MAX_ROAD_KM:
        fail("map.road_spacing_m", f"gives {road_km:,.0f} km of road on a {s.map.size_m:g} m map; at most "
                                   f"{MAX_ROAD_KM:,.0f} km (a wider spacing or a smaller map)")
    if isinstance(s.targets.start, list) and len(s.targets.start) != s.targets.count:
        fail("targets.start", f"has {len(s.targets.start)} entries but targets.count is {s.targets.count}")
    if s.targets.motion == "straight":
        if s.targets.heading_deg is None or len(s.targets.heading_deg) != s.targets.count:
            fail("targets.heading_deg", "'straight' motion needs one heading per target")
    if s.targets.motion == "roads" and isinstance(s.targets.start, list):
        sp = s.map.road_spacing_m
        for i, (n, e) in enumerate(s.targets.start):
            on_n = abs(n / sp - round(n / sp)) < 1e-9
            on_e = abs(e / sp - round(e / sp)) < 1e-9
            if not (on_n or on_e) or not (0 <= n <= s.map.size_m and 0 <= e <= s.map.size_m):
                fail(f"targets.start[{i}]", "a target on roads must start on a road inside the map")
    if s.targets.start_min_north_m > s.map.size_m:
        fail("targets.start_min_north_m", f"leaves no intersection of the map (north 0..{s.map.size_m:g} m)")
    if abs(s.map.size_m / s.map.road_spacing_m - round(s.map.size_m / s.map.road_spacing_m)) > 1e-9:
        fail("map.road_spacing_m", "must divide map.size_m")
    if 2 * s.map.road_half_width_m >= s.map.road_spacing_m:
        fail("map.road_half_width_m", "roads leave no room for buildings")
    if s.gimbal.el_limits_deg[0] >= s.gimbal.el_limits_deg[1]:
        fail("gimbal.el_limits_deg", "min must be below max")
    if s.planner.lead_frames / s.camera.rate_hz >= s.planner.period_s:
        # the three keys named: the one to change may be any (QA: a camera.rate_hz of 0.5 was blamed on
        # planner.lead_frames alone, a key the user never set)
        fail("planner.lead_frames", f"{s.planner.lead_frames} camera frame(s) at camera.rate_hz "
                                    f"{s.camera.rate_hz:g} is {s.planner.lead_frames / s.camera.rate_hz:g} s, "
                                    f"not less than the control period planner.period_s {s.planner.period_s:g} s: "
                                    f"raise camera.rate_hz or planner.period_s, or lower planner.lead_frames")


def scenario_from_dict(data: dict, source: str = "<dict>") -> Scenario:
    """Build and validate a :class:`Scenario` from nested dictionaries."""
    data = dict(data)
    data.pop("base", None)
    s = _build(Scenario, data, "", source)
    _check_cross(s, source)
    return s


def scenario_to_dict(s: Scenario) -> dict:
    """Plain nested dictionaries (tuples as lists), TOML- and JSON-ready."""
    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v
    return plain(s)


def config_sha256(s: Scenario) -> str:
    """Hash of the resolved scenario (canonical JSON), recorded in every summary."""
    blob = json.dumps(scenario_to_dict(s), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


# ------------------------------------------------------------------ presets


def _preset_dir() -> Any:
    return resources.files("cotrack") / "scenarios"


def preset_names() -> list[str]:
    """Names of the embedded presets, sorted."""
    return sorted(p.name[:-5] for p in _preset_dir().iterdir() if p.name.endswith(".toml"))


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_toml(text: str, source: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None


def _resolve(data: dict, source: str, depth: int = 0) -> dict:
    base = data.get("base")
    if base is None:
        return data
    if depth > 8:
        raise ConfigError(f"{source}: base: presets nest too deep")
    if not isinstance(base, str) or base not in preset_names():
        raise ConfigError(f"{source}: base: unknown preset {base!r} (presets: {', '.join(preset_names())})")
    parent_src = f"preset {base}"
    parent = _resolve(_read_toml((_preset_dir() / f"{base}.toml").read_text(), parent_src), parent_src, depth + 1)
    merged = _merge(parent, {k: v for k, v in data.items() if k != "base"})
    return merged


def load_scenario(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load a preset by name or a scenario TOML file by path, validated.

    Parameters
    ----------
    name_or_path
        A preset name (see :func:`preset_names`) or the path of a ``.toml`` file.
    overrides
        Dotted-path values applied after loading, e.g. ``{"mission.seed": 3}``.

    Raises
    ------
    ConfigError
        One line naming the file, the key and the reason.
    """
    text: str
    source: str
    p = Path(name_or_path)
    if not str(name_or_path).strip():
        raise ConfigError(f"no scenario named (presets: {', '.join(preset_names())}; or a .toml file)")
    if str(name_or_path) in preset_names():
        source = f"preset {name_or_path}"
        text = (_preset_dir() / f"{name_or_path}.toml").read_text()
    elif p.suffix == ".toml" or p.exists():
        source = str(p)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise ConfigError(f"{source}: no such scenario file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{source}: cannot read: {exc}") from None
    else:
        raise ConfigError(f"{name_or_path}: unknown preset and no such file "
                          f"(presets: {', '.join(preset_names())})")
    own = _read_toml(text, source)
    # The name is the file's own (or its stem), never inherited from its base preset.
    name = own.get("name", p.stem if source == str(p) else str(name_or_path))
    data = {**_resolve(own, source), "name": name}
    s = scenario_from_dict(data, source)
    if overrides:
        s = s.replace(**overrides)
    return s
