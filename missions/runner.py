"""In-process mission runner: every core on one simulated clock, over the in-memory bus.

``run_mission`` builds the scenario's initial conditions once, one
:class:`~sim_bridge.core.SimBridgeCore`, one :class:`~uav_agent.core.AgentCore`
per UAV and one :class:`~gcs.core.GcsCore` (radio + station), and steps them
at the camera frame period. It writes, into ``out_dir``:

* ``summary.json``: the mission figures (keys documented in
  :data:`SUMMARY_KEYS`); the same scenario and seed give the same file byte
  for byte apart from the wall-clock fields ``wall_s`` and ``planner_ms``;
* ``trace.csv``: one row per frame, written as the run goes (a run killed
  half-way leaves a readable trace): truth, ground-station estimates and
  uncertainty, UAV states and commands, link probabilities, and the ground
  station's cumulative Fisher information (``fim_trace_cumulative``, its
  running sum of every control period so far);
* ``bearings.csv`` and ``estimates.csv``: every bearing the ground station
  fused and its estimate after each update, so ``cotrack replay DIR``
  re-runs the filter and reproduces the estimates;
* figures: ``map.png``, ``uncertainty.png``, ``links.png``, ``w2.png``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import cotrack.mavlink  # noqa: F401  (MAVLink 2 before pymavlink)
from cotrack.config import Scenario, config_sha256
from cotrack.files import RUN_OUTPUTS, claim_output_dir, naming, write_json
from cotrack.mavlink.transport import LineWriter
from cotrack.worldgen import initial_conditions, rng_streams
from gcs.core import GcsCore
from gcs.station import mission_summary_head
from missions.bus import InMemoryBus
from missions.text import simulated_time_bar
from sim_bridge.core import SimBridgeCore
from uav_agent.core import AgentCore

__all__ = ["run_mission", "SUMMARY_KEYS", "WALL_CLOCK_KEYS", "RUN_OUTPUTS"]

SUMMARY_KEYS = ("scenario", "seed", "success", "failure_time_s", "uncertainty_definition",
                "max_uncertainty_m", "per_target", "rmse_m", "nees_mean", "agents", "link_probability",
                "delivery_ratio", "fim_trace_cumulative", "planner_ms", "sim_s", "wall_s", "config_sha256")
#: Fields that depend on the machine's speed, not on the mission.
WALL_CLOCK_KEYS = ("wall_s", "planner_ms", "component_s")


class Mission:
    """The cores of one in-process mission and the bus between them."""

    def __init__(self, s: Scenario, *, record: bool = True) -> None:
        self.s = s
        self.initial = initial_conditions(s)
        # Agents and the station read the known initial target positions at
        # construction; the simulator then steps its own copy of the truth.
        self.agents = {int(u): AgentCore(s, int(u), self.initial) for u in self.initial.uav_ids}
        self.gcs = GcsCore(s, self.initial, rng_streams(s.mission.seed)["radio"], record=record)
        self.sim = SimBridgeCore(s, initial_conditions(s))
        routes: dict[str, Any] = {"vehicle": self.sim, "gcs": self.gcs}
        routes.update({f"agent:{u}": a for u, a in self.agents.items()})
        self.bus = InMemoryBus(routes)
        self.order = ["vehicle", *[f"agent:{u}" for u in self.agents], "gcs"]
        self.dt = 1.0 / s.camera.rate_hz

    def step(self, now: float) -> None:
        self.bus.tick(self.order, now)


def _component_seconds(m: Mission) -> dict[str, float]:
    """Wall seconds by component: the simulator, the agents' estimation and planning, the radio."""
    busy = m.bus.busy_s
    agent_total = sum(v for k, v in busy.items() if k.startswith("agent:"))
    planning = sum(sum(a.planner_s) for a in m.agents.values())
    return {"sim": round(busy.get("vehicle", 0.0), 6),
            "estimation": round(max(agent_total - planning, 0.0), 6),
            "planning": round(planning, 6),
            "routing": round(busy.get("gcs", 0.0), 6)}


class _TraceWriter:
    """``trace.csv``, one row per frame, written in whole rows at least every wall second.

    A run killed half-way, or stopped by a full disk, leaves whole rows only
    (:class:`~cotrack.mavlink.transport.LineWriter`); a write error is raised
    as the ``OSError`` of the file at the row that met it.
    """

    def __init__(self, path: Path, uav_ids: list[int], target_ids: list[int]) -> None:
        cols = ["t"]
        for u in uav_ids:
            cols += [f"uav{u}_{c}" for c in ("n", "e", "alt", "chi", "roll", "roll_cmd", "failsafe", "link_p")]
        for tid in target_ids:
            cols += [f"target{tid}_{c}" for c in ("n", "vn", "e", "ve", "est_n", "est_vn", "est_e", "est_ve",
                                                   "unc_m")]
        cols.append("fim_trace_cumulative")  # the ground station's cumulative Fisher information (its tick)
        self.file = LineWriter(path, header=",".join(cols), flush_interval_s=1.0)

    def write(self, row: list[float]) -> None:
        self.file.write_line(",".join(f"{v:.9g}" if isinstance(v, float) else str(v) for v in row))
        self.check()

    def check(self) -> None:
        """Raise the write error, if any, as the file's ``OSError``."""
        if self.file.error is not None:
            raise naming(self.file.error, self.file.path)

    def close(self) -> None:
        """Write the last rows and close (never raises: :meth:`check` says whether they fitted)."""
        self.file.close()


def _finite(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def run_mission(s: Scenario, out_dir: str | Path | None = None, *, progress: bool = False,
                figures: bool = True, on_step: Callable[[float], None] | None = None,
                holder: str = "cotrack run") -> dict[str, Any]:
    """Run one in-process mission and return its summary (also written to ``out_dir``).

    Parameters
    ----------
    s : Scenario
    out_dir : path, optional
        Where summary, trace and figures go; nothing is written when None.
    progress : bool
        Show a progress bar (rich) on stderr.
    figures : bool
        Write the PNG figures (needs ``out_dir``).
    on_step : callable, optional
        Called with the simulated time after every frame (for tests).
    holder : str
        The command named in ``out_dir``'s lock file (what a second run into it is told holds it).

    Raises
    ------
    cotrack.files.DirectoryBusy
        Another live run holds ``out_dir`` (:func:`cotrack.files.claim_output_dir`).
    """
    if out_dir is None:
        return _run_mission(s, None, progress, figures, on_step)
    with claim_output_dir(out_dir, holder):  # two runs into one folder would mix their files
        return _run_mission(s, Path(out_dir), progress, figures, on_step)


def _run_mission(s: Scenario, out: Path | None, progress: bool, figures: bool,
                 on_step: Callable[[float], None] | None) -> dict[str, Any]:
    wall0 = time.perf_counter()
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for name in RUN_OUTPUTS:  # an earlier run's, which an interrupted run would leave beside its trace
            (out / name).unlink(missing_ok=True)
    m = Mission(s, record=out is not None)  # the filter record is only written out
    uav_ids = [int(u) for u in m.initial.uav_ids]
    target_ids = [int(t) for t in m.initial.target_ids]
    trace = _TraceWriter(out / "trace.csv", uav_ids, target_ids) if out is not None else None
    n_steps = int(round(s.mission.duration_s / m.dt))
    uav_track = np.zeros((n_steps + 1, len(uav_ids), 2))
    target_track = np.zeros((n_steps + 1, len(target_ids), 2))

    bar = None
    if progress:
        bar, task = simulated_time_bar(f"{s.name} seed {s.mission.seed}", s.mission.duration_s)
    try:
        for k in range(n_steps + 1):
            now = k * m.dt
            m.step(now)
            snap = m.sim.truth_snapshot()
            uav_track[k] = np.column_stack([snap["uav_n"], snap["uav_e"]])
            target_track[k] = snap["target_truth"][:, [0, 2]]
            if trace is not None:
                trace.write(_trace_row(m, snap, now))
            if on_step is not None:
                on_step(now)
            if bar is not None and k % 10 == 0:
                bar.update(task, completed=now)
    finally:
        if bar is not None:
            bar.stop()
        if trace is not None:
            trace.close()

    summary = _summary(m, s, wall0)
    if trace is not None:
        trace.check()  # the last rows, written at close
    if out is not None:
        _write_replay_files(m, out)
        if figures:
            from missions.figures import write_all

            write_all(out, _figure_data(m, s, uav_track, target_track))
        # Last, whole (atomic): a summary on disk says the run and all its outputs are complete; a run
        # stopped before (a full disk, a signal) leaves none (the start removed the earlier run's).
        write_json(out / "summary.json", summary)
    return summary


def _trace_row(m: Mission, snap: dict[str, Any], now: float) -> list[Any]:
    station = m.gcs.station
    est = station.estimate(now)
    from gcs.station import uncertainty_m

    row: list[Any] = [round(now, 6)]
    link = m.gcs.radio.link_probabilities()
    for i, u in enumerate(int(x) for x in m.initial.uav_ids):
        row += [float(snap["uav_n"][i]), float(snap["uav_e"][i]), float(snap["uav_alt"][i]),
                float(snap["uav_chi"][i]), float(snap["uav_roll"][i]), float(snap["roll_cmd"][i]),
                int(bool(snap["failsafe"][i])), float(link.get(u, math.nan))]
    for j, tid in enumerate(int(x) for x in m.initial.target_ids):
        x_true = snap["target_truth"][j]
        x, P = est.get(tid, (np.full(4, np.nan), np.full((4, 4), np.nan)))
        row += [float(v) for v in x_true] + [float(v) for v in x] + [float(uncertainty_m(P))]
    row.append(float(station.fim_trace_cumulative))
    return row


def _summary(m: Mission, s: Scenario, wall0: float) -> dict[str, Any]:
    st = m.gcs.station.summary()
    ms = np.concatenate([np.asarray(a.planner_s) for a in m.agents.values()]) * 1e3 \
        if m.agents else np.zeros(0)
    out: dict[str, Any] = {
        **mission_summary_head(s, st),
        "planner_ms": {"median": _finite(float(np.median(ms))) if ms.size else None,
                       "p95": _finite(float(np.percentile(ms, 95))) if ms.size else None},
        "sim_s": s.mission.duration_s,
        "wall_s": round(time.perf_counter() - wall0, 3),
        "config_sha256": config_sha256(s),
        "objective": s.planner.objective,
        "comm_aware": s.planner.comm_aware,
        "failsafe_entries": int(m.sim.counters().get("failsafe_entries", 0)),
        "component_s": _component_seconds(m),
        "rejected": {"sim": dict(m.sim.rejected), "gcs": m.gcs.rejections(),
                     **{f"agent{u}": a.rejections() for u, a in m.agents.items()}},
    }
    return out


def _write_replay_files(m: Mission, out: Path) -> None:
    from missions.replay import write_estimator_trace

    write_estimator_trace(m.gcs.station.estimator, out)


def _figure_data(m: Mission, s: Scenario, uav_track: np.ndarray, target_track: np.ndarray) -> dict[str, Any]:
    from missions.figures import mission_title  # matplotlib, only where figures are drawn

    w2 = {u: (np.array([r[0] for r in a.plan_log]), np.array([r[2] for r in a.plan_log]))
          for u, a in m.agents.items() if a.plan_log}
    return m.gcs.figure_data(uav_track, target_track, mission_title(s), w2=w2, t_final=s.mission.duration_s)
