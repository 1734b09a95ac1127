"""Monte Carlo sweeps of the thesis' Scenario I and II statistics (thesis Figures 16, 24, 25).

``cotrack sweep NAME [--runs N] [--workers K] [--scheduler ADDRESS] [--out DIR] [--resume]
[--json] [--duration S]`` (also ``python -m missions.sweep``).

Sweeps
------
``scenario-1`` (thesis 5.1, case 3; Figure 16)
    preset ``urban-2x3`` (2 UAVs, 3 road targets at random intersections,
    UAVs near them, lossless radio); ``camera.range_m`` 150, 200, 250,
    300 m times ``planner.objective`` ``j1`` and ``j1+j2``: 8 cases.
``scenario-2`` (thesis 5.2, case 3; Figures 24, 25)
    preset ``urban-5x9`` (5 UAVs, 9 targets far from the ground station,
    lossy multi-hop radio); communication awareness off (``comm-off``), on
    as in the thesis (beta of eq 47 alone, ``planner.relays_max = 0``:
    ``comm-on``) and on with the relay roles of :mod:`uav_agent.relays`
    (the preset's default, ``comm-on-relays``): 3 cases.

Environment ``i`` is ``mission.seed = i`` for ``i = 0 .. N-1`` (the map,
the targets and the UAV starts all derive from it, see
:mod:`cotrack.worldgen`), the *same* environments in every case, so cases
are paired and compared environment by environment.

Execution and storage
---------------------
Every mission is one task ``(case, seed)`` run by :func:`run_one` on a
:class:`~missions.executors.SweepExecutor` (a local process pool, or a Dask
cluster with ``--scheduler``). The parent appends each finished run to
``DIR/runs.jsonl`` as one JSON line, written with a single ``write`` and
flushed to disk, so an interrupted sweep loses only the runs in flight and
``--resume`` runs what is missing (and retries runs recorded as errors).
A mission that raises becomes an error row with its message; a worker
process that dies stops the sweep (:class:`SweepBroken`, as a full disk
does): the missions it never ran are not errors of theirs. Results are
keyed and sorted by ``(case, seed)``, never by completion order: the same
seeds give the same table on any number of workers. ``DIR/sweep.json``
records what the sweep is (preset, cases, mission length, the resolved
configuration hashes) so a resume cannot mix two different sweeps.

Only a finished sweep writes ``results.csv``, ``results.json``,
``report.md`` and the figures (:mod:`missions.report`); a new invocation
first removes those of an earlier one, so a half-done directory never
shows a stale table as if complete.

Scenario II's cumulative Fisher information over time (Figure 25) is not
in a run's summary (only its final value is); each Scenario II run is
therefore written into a temporary directory and :func:`fim_series_from_run`
reads the series from its ``trace.csv`` (the ground station's own sums,
:meth:`gcs.station.Station.tick`). The run directory is then deleted
(kept with ``--keep-runs``); the worker returns a small row. The temporary
directories are made in one temporary folder of the sweep, which the sweep
removes however it ends (a worker killed mid-run cannot clean up).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import functools
import importlib
import json
import math
import os
import shutil
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cotrack.argtypes import path_arg
from cotrack.config import ConfigError, Scenario, config_sha256, flag_message, load_scenario
from cotrack.files import (LOCK_NAME, claim_output_dir, file_in_the_way, is_disk_full, naming, os_error_text,
                           output_dir_refusal, write_atomic)
from cotrack.mavlink.transport import LineWriter
from missions import stats
from missions.environment import describe_code, describe_environment, reference_loop_s
from missions.executors import ExecutorBroken, ExecutorError, SweepExecutor, check_timeout, make_executor
from missions.interrupts import exit_code, sigterm_as_interrupt, stopped_by
from missions.text import plural

__all__ = ["SWEEPS", "SweepSpec", "Case", "RunTask", "SweepError", "SweepInterrupted", "SweepBroken",
           "sweep_names", "plan_sweep", "run_one", "fim_series_from_run", "read_rows", "aggregate", "run_sweep",
           "register", "add_arguments", "cmd_sweep", "main", "RUNS_FILE", "META_FILE"]

RUNS_FILE = "runs.jsonl"
#: Environments per case when --runs is not given (the thesis' 70).
DEFAULT_RUNS = 70
#: Seconds between the progress lines of a sweep whose stderr is no terminal (a log, a CI job).
PROGRESS_LOG_S = 60.0
META_FILE = "sweep.json"
#: The table files of a finished sweep (:func:`missions.report.write_outputs`), figures aside.
_TABLE_FILES = ("results.csv", "results.json", "report.md")
#: Files of a finished sweep; removed when a sweep (re)starts, written when it ends.
FINAL_FILES = (*_TABLE_FILES, "fig16_success_rate.png", "fig24_link_probability.png", "fig25_fim.png")
_META_FORMAT = 1
#: Simulated seconds of pending missions from which a sweep's wall time is a performance figure:
#: only then is the host's speed timed before and after (``environment.reference_loop_s``, ~1 s each).
HOST_SPEED_MIN_SIM_S = 3600.0
_TIME_TOL_S = 1e-6

#: ``runner(scenario, out_dir, figures=False) -> summary``, :func:`missions.runner.run_mission`'s signature.
Runner = Callable[..., dict[str, Any]]


class SweepError(ValueError):
    """A sweep the user asked for cannot run (bad name, count, directory, scheduler): exit 2."""


class SweepInterrupted(Exception):
    """Ctrl-C or SIGTERM during a sweep: the finished runs are in ``runs.jsonl``, nothing final was written.

    ``exit_code`` is the shell's for the signal (130 Ctrl-C, 143 SIGTERM).
    """

    def __init__(self, done: int, total: int, runs_path: Path, signal_exc: KeyboardInterrupt | None = None) -> None:
        how = stopped_by(signal_exc) if signal_exc is not None else "interrupted"
        super().__init__(f"{how}: {done} of {plural(total, 'run')} recorded in {runs_path}")
        self.done, self.total, self.runs_path = done, total, runs_path
        self.exit_code = exit_code(signal_exc) if signal_exc is not None else 130


class SweepBroken(Exception):
    """The executor lost its workers mid-sweep (a local worker process died): the sweep stopped.

    A state of this machine, like a full disk, not of the environments: the
    missions that never ran get no error row, the finished runs stay in
    ``runs.jsonl`` for ``--resume`` and nothing final is written.
    """

    def __init__(self, reason: str, done: int, total: int, runs_path: Path) -> None:
        super().__init__(f"{reason}, so the sweep stopped: {done} of {plural(total, 'run')} recorded in "
                         f"{runs_path}")
        self.done, self.total, self.runs_path = done, total, runs_path


# ------------------------------------------------------------------ sweep definitions


@dataclass(frozen=True)
class Case:
    """One point of a sweep: dotted scenario overrides shared by all its environments.

    ``case_id`` is the stable key stored in ``runs.jsonl``.
    """

    case_id: str
    overrides: dict[str, Any]


@dataclass(frozen=True)
class SweepSpec:
    """A named sweep: a preset, its cases and what its report shows."""

    name: str
    preset: str
    title: str
    cases: tuple[Case, ...]
    #: Rebuild the FIM time series per run (needs a run directory; Figure 25).
    fim_series: bool
    #: Figures of the report: "success" (Fig 16), "links" (Fig 24), "fim" (Fig 25).
    figures: tuple[str, ...]


def _scenario_1_cases() -> tuple[Case, ...]:
    return tuple(Case(f"range{r}-{obj}", {"camera.range_m": float(r), "planner.objective": obj})
                 for r in (150, 200, 250, 300) for obj in ("j1", "j1+j2"))


def _scenario_2_cases() -> tuple[Case, ...]:
    return (Case("comm-off", {"planner.comm_aware": False}),
            Case("comm-on", {"planner.comm_aware": True, "planner.relays_max": 0}),
            Case("comm-on-relays", {"planner.comm_aware": True}))


SWEEPS: dict[str, SweepSpec] = {
    "scenario-1": SweepSpec("scenario-1", "urban-2x3",
                            "Scenario I: success rate against sensing range, J1 against J1 + J2 (thesis Figure 16)",
                            _scenario_1_cases(), fim_series=False, figures=("success",)),
    "scenario-2": SweepSpec("scenario-2", "urban-5x9",
                            "Scenario II: link probability and ground-station information, communication "
                            "awareness off against on, without and with relay roles (thesis Figures 24, 25)",
                            _scenario_2_cases(), fim_series=True, figures=("links", "fim")),
}


def sweep_names() -> list[str]:
    return sorted(SWEEPS)


def _spec(name: str) -> SweepSpec:
    if name not in SWEEPS:
        raise SweepError(f"unknown sweep {name!r} (sweeps: {', '.join(sweep_names())})")
    return SWEEPS[name]


# ------------------------------------------------------------------ planning


@dataclass(frozen=True)
class RunTask:
    """One mission of a sweep: what a worker needs, picklable."""

    sweep: str
    case_id: str
    seed: int
    scenario: Scenario
    fim_series: bool
    keep_dir: str | None = None
    #: Where a temporary run directory goes (the sweep's own, removed by the sweep on any exit, so a
    #: worker killed mid-run leaves nothing behind); the system's temporary folder where it does not exist
    #: (a Dask worker on another machine).
    tmp_root: str | None = None

    @property
    def key(self) -> tuple[str, int]:
        return (self.case_id, self.seed)


def _check_count(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SweepError(f"{what} must be a positive integer (got {value!r})")
    return value


def _case_scenarios(spec: SweepSpec, duration: float | None) -> dict[str, Scenario]:
    """The resolved scenario of each case at seed 0, validated."""
    out = {}
    for c in spec.cases:
        over = dict(c.overrides)
        if duration is not None:
            over["mission.duration_s"] = duration
        try:
            out[c.case_id] = load_scenario(spec.preset, over)
        except ConfigError as exc:  # the only override a user sets is --duration
            raise SweepError(flag_message(exc, {"mission.duration_s": "--duration"})) from None
    return out


def plan_sweep(name: str, runs: int = DEFAULT_RUNS, duration: float | None = None, *,
               cases: Sequence[str] | None = None, keep_root: str | Path | None = None) -> list[RunTask]:
    """Every task of a sweep, seed-major (environment 0 in every case, then 1, ...).

    Seed-major order means an interrupted sweep holds complete pairs of
    cases for its first environments.

    Parameters
    ----------
    name : str
        A key of :data:`SWEEPS`.
    runs : int
        Environments per case (seeds ``0 .. runs - 1``).
    duration : float, optional
        Mission length in simulated seconds (default: the preset's).
    cases : sequence of str, optional
        A subset of the case ids (default: all).
    keep_root : path, optional
        Keep each run's directory at ``keep_root/<case>/seed-<i>``, made
        absolute here: a worker (a Dask worker's) working directory is not ours.

    Raises
    ------
    SweepError
        Unknown name or case, an empty case list, a bad count or duration.
    """
    spec = _spec(name)
    _check_count(runs, "--runs")
    scen = _case_scenarios(spec, duration)
    chosen = [c.case_id for c in spec.cases]
    if cases is not None and not cases:  # `--cases ,`: a sweep of nothing has no table to write
        raise SweepError(f"--cases lists no case (cases of {name}: {', '.join(chosen)})")
    if cases is not None:
        unknown = [c for c in cases if c not in scen]
        if unknown:
            raise SweepError(f"unknown case(s) {', '.join(unknown)} of {name} (cases: {', '.join(chosen)})")
        chosen = [c for c in chosen if c in set(cases)]
    root = Path(keep_root).absolute() if keep_root is not None else None
    tasks = []
    for seed in range(runs):
        for cid in chosen:
            keep = str(root / cid / f"seed-{seed}") if root is not None else None
            tasks.append(RunTask(name, cid, seed, scen[cid].replace(**{"mission.seed": seed}),
                                 spec.fim_series, keep))
    return tasks


# ------------------------------------------------------------------ the worker


def fim_series_from_run(run_dir: str | Path, s: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative Fisher information at the ground station over time, from a run's ``trace.csv``.

    The station sums :data:`gcs.station.FIM_DEFINITION` (thesis Figures 20,
    25) at every control period ``t_k = k planner.period_s`` (``1 <= k``,
    ``t_k <= mission.duration_s``); the trace's ``fim_trace_cumulative``
    column holds its running value, so the row at ``t_k`` is the series'
    value there and the last one is the summary's ``fim_trace_cumulative``.

    Returns
    -------
    t : ndarray, shape (K,)
        Control-period times [s].
    cumulative : ndarray, shape (K,)
        Cumulative trace of the position Fisher information [1/m^2].
    """
    path = Path(run_dir) / "trace.csv"
    with path.open(newline="") as f:
        r = csv.reader(f)
        header = next(r, None)
        if header is None or "fim_trace_cumulative" not in header:
            raise ValueError(f"{path}: no fim_trace_cumulative column (a trace of an older cotrack?)")
        col = header.index("fim_trace_cumulative")
        rows = np.array([(float(row[0]), float(row[col])) for row in r if row], dtype=float).reshape(-1, 2)
    period = float(s.planner.period_s)
    t_grid = np.arange(1, int(math.floor(s.mission.duration_s / period + 1e-9)) + 1) * period
    at = np.searchsorted(rows[:, 0], t_grid - _TIME_TOL_S)
    if at.size and (at[-1] >= len(rows) or np.any(np.abs(rows[np.minimum(at, len(rows) - 1), 0] - t_grid)
                                                  > _TIME_TOL_S)):
        raise ValueError(f"{path}: the trace does not reach every control period up to {t_grid[-1]:g} s")
    return t_grid, rows[at, 1]


def _default_runner() -> Runner:
    from missions.runner import run_mission

    return run_mission


_PROCESS_LOCK = threading.Lock()


def _prepare_process() -> None:
    """Load the MAVLink dialect once per process, under a lock, before any mission starts.

    A Dask worker with several threads runs missions side by side in one
    process; the dialect's first load (``load_dialect``) is not safe against
    a concurrent first load (a second thread can see the module half
    executed), so the first mission of a process takes it alone.
    """
    with _PROCESS_LOCK:
        from cotrack.mavlink.dialect import load_dialect

        load_dialect()


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _sig(v: float, digits: int = 10) -> float | None:
    """A float rounded to ``digits`` significant digits (short JSON lines; None if not finite)."""
    f = _finite(v)
    return None if f is None else float(f"{f:.{digits}g}")


def _row_base(task: RunTask) -> dict[str, Any]:
    return {"case": task.case_id, "seed": task.seed, "config_sha256": config_sha256(task.scenario)}


def _ok_row(task: RunTask, summary: dict[str, Any], fim: tuple[np.ndarray, np.ndarray] | None,
            wall_s: float) -> dict[str, Any]:
    s = task.scenario
    agents = summary.get("agents") or {}
    row = {
        **_row_base(task), "ok": True,
        "success": bool(summary["success"]),
        "failure_time_s": _finite(summary.get("failure_time_s")),
        "max_uncertainty_m": _finite(summary.get("max_uncertainty_m")),
        "rmse_m": _finite(summary.get("rmse_m")),
        "nees_mean": _finite(summary.get("nees_mean")),
        "agents_success": agents.get("success") if isinstance(agents, dict) else None,
        "link_probability": {str(u): _finite(p) for u, p in (summary.get("link_probability") or {}).items()},
        "delivery_ratio": {str(u): _finite(p) for u, p in (summary.get("delivery_ratio") or {}).items()},
        "fim_trace_cumulative": _finite(summary.get("fim_trace_cumulative")),
        "uncertainty_definition": summary.get("uncertainty_definition"),
        "failure_uncertainty_m": float(s.mission.failure_uncertainty_m),
        "sim_s": _finite(summary.get("sim_s", s.mission.duration_s)),
        "wall_s": round(wall_s, 3),
    }
    if fim is not None:
        row["fim_t"] = [round(float(t), 6) for t in fim[0]]
        row["fim"] = [_sig(v) for v in fim[1]]
    return row


def _error_row(task: RunTask, exc: BaseException, wall_s: float, tb: str | None = None) -> dict[str, Any]:
    text = tb if tb is not None else "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return {**_row_base(task), "ok": False, "error": f"{type(exc).__name__}: {exc}",
            "traceback": "\n".join(lines[-6:]), "wall_s": round(wall_s, 3)}


def _tmp_parent(root: str | None) -> str | None:
    """The folder a run's temporary directory is made in: the sweep's ``root`` where this worker sees it."""
    return root if root is not None and os.path.isdir(root) else None


def run_one(task: RunTask, runner: Runner | None = None) -> dict[str, Any]:
    """Run one mission and return its ``runs.jsonl`` row (never raises for a failing mission).

    Scenario I runs write nothing (``out_dir=None``); a run that needs the
    FIM series (Scenario II) is written into a temporary directory, or
    ``task.keep_dir``, with ``figures=False``, and the series is read from
    its trace (:func:`fim_series_from_run`).

    Parameters
    ----------
    task : RunTask
    runner : callable, optional
        ``runner(scenario, out_dir, figures=False) -> summary``; default
        :func:`missions.runner.run_mission`.
    """
    t0 = time.perf_counter()
    try:
        _prepare_process()
        run = runner if runner is not None else _default_runner()
        if not task.fim_series and task.keep_dir is None:
            return _ok_row(task, run(task.scenario, None, figures=False), None, time.perf_counter() - t0)
        # ignore_cleanup_errors: the sweep may have removed tmp_root already (it stopped: this result is moot)
        with tempfile.TemporaryDirectory(prefix="cotrack-sweep-", dir=_tmp_parent(task.tmp_root),
                                         ignore_cleanup_errors=True) as tmp:
            run_dir = Path(task.keep_dir) if task.keep_dir is not None else Path(tmp)
            summary = run(task.scenario, run_dir, figures=False)
            fim = fim_series_from_run(run_dir, task.scenario) if task.fim_series else None
        return _ok_row(task, summary, fim, time.perf_counter() - t0)
    except Exception as exc:  # recorded as an error row, reported, retried by --resume
        if is_disk_full(exc):
            raise  # not this mission's fault: every later one would fail the same way, so the sweep stops
        return _error_row(task, exc, time.perf_counter() - t0)


# ------------------------------------------------------------------ storage


class _RowWriter:
    """Appends rows to ``runs.jsonl``, each written whole and ``fsync``-ed before the next.

    A :class:`~cotrack.mavlink.transport.LineWriter`: a torn last line left by a
    killed sweep is cut first, and a write or ``fsync`` that fails (a full
    disk) leaves the file at its last whole, confirmed line and is raised as
    the file's ``OSError``.
    """

    def __init__(self, path: Path) -> None:
        self.file = LineWriter(path, append=True, flush_interval_s=0.0)

    def write(self, row: dict[str, Any]) -> None:
        self.file.write_line(json.dumps(row, sort_keys=True, separators=(",", ":"), allow_nan=False))
        self.file.sync()
        if self.file.error is not None:
            raise naming(self.file.error, self.file.path)

    def close(self) -> None:
        self.file.close()


def _parse_rows(data: bytes) -> tuple[list[tuple[int, Any]], list[int]]:
    """The lines of a ``runs.jsonl`` as ``(line number, JSON value)``, and the numbers of those that are no JSON.

    The text after the last line break is a line a kill cut short: it is not
    a row even if it parses (:class:`_RowWriter` cuts it before its next
    append) and not counted as unreadable (the storage expects it).
    """
    values, unreadable = [], []
    for n, line in enumerate(data.split(b"\n")[:-1], start=1):
        if not line.strip():
            continue
        try:
            values.append((n, json.loads(line)))
        except ValueError:  # not JSON, or not UTF-8
            unreadable.append(n)
    return values, unreadable


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a ``runs.jsonl``, in file order; a half-written tail and lines that do not parse are skipped."""
    p = Path(path)
    if not p.exists():
        return []
    values, _ = _parse_rows(p.read_bytes())
    return [v for _, v in values if isinstance(v, dict) and "case" in v and "seed" in v]


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _shown(v: Any) -> str:
    return json.dumps(v)[:40]


def _non_negative(v: Any) -> bool:
    return _is_number(v) and math.isfinite(v) and v >= 0


def _probability(v: Any) -> bool:
    return _is_number(v) and 0.0 <= v <= 1.0


#: Keys every completed row has (:func:`aggregate` indexes them; :func:`run_one` writes them all, a null
#: where the mission had no value: a row without one was cut or edited and would shift a mean unseen).
_OK_ROW_REQUIRED = ("success", "link_probability", "fim_trace_cumulative")
#: Keys of a completed row that :func:`aggregate` reads, and what each may hold.
_OK_ROW_KEYS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "success": ("true or false", lambda v: isinstance(v, bool)),
    "failure_time_s": ("a number >= 0 or null", lambda v: v is None or _non_negative(v)),
    "fim_trace_cumulative": ("a number >= 0 or null", lambda v: v is None or _non_negative(v)),
    "agents_success": ("true, false or null", lambda v: v is None or isinstance(v, bool)),
    "uncertainty_definition": ("a string or null", lambda v: v is None or isinstance(v, str)),
}


def _row_problem(row: Any) -> str | None:
    """What makes ``row`` (one parsed line of ``runs.jsonl``) unusable by a resume and its table, or None.

    Checks what :func:`run_one` writes and :func:`aggregate` reads, so a damaged
    row is refused before anything is run or deleted, not met as a
    ``KeyError`` once the missions are done.
    """
    if not isinstance(row, dict):
        return f"expected a JSON object, got {_shown(row)}"
    if not isinstance(row.get("case"), str):
        return f"case: expected a string, got {_shown(row.get('case'))}"
    seed = row.get("seed")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        return f"seed: expected an integer >= 0, got {_shown(seed)}"
    if not isinstance(row.get("ok"), bool):
        return f"ok: expected true or false, got {_shown(row.get('ok'))}"
    if "config_sha256" in row and not isinstance(row["config_sha256"], str):
        return f"config_sha256: expected a string, got {_shown(row['config_sha256'])}"
    if not row["ok"]:
        return None  # an error row: only its key counts (it is run again)
    missing = [k for k in _OK_ROW_REQUIRED if k not in row]
    if missing:
        return f"missing key {missing[0]!r}"
    for key, (kind, fits) in _OK_ROW_KEYS.items():
        if key in row and not fits(row[key]):
            return f"{key}: expected {kind}, got {_shown(row[key])}"
    lp = row["link_probability"]
    if not isinstance(lp, dict):
        return f"link_probability: expected an object of UAV ids, got {_shown(lp)}"
    for u, v in lp.items():
        if not u.isdigit() or not (v is None or _probability(v)):
            return f"link_probability: expected UAV ids with a probability or null, got {_shown({u: v})}"
    if "fim_t" in row:
        t, f = row["fim_t"], row.get("fim")
        if not (isinstance(t, list) and all(_non_negative(v) for v in t)):
            return f"fim_t: expected a list of times >= 0, got {_shown(t)}"
        if not (isinstance(f, list) and len(f) == len(t) and all(v is None or _non_negative(v) for v in f)):
            return f"fim: expected {len(t)} numbers >= 0 or nulls (as fim_t), got {_shown(f)}"
    return None


def _read_checked(path: Path) -> tuple[list[dict[str, Any]], list[int]]:
    """The rows of ``path`` (none when it does not exist), each checked, and the line numbers that are no JSON.

    Raises
    ------
    SweepError
        A row that parses but is damaged (:func:`_row_problem`), naming the file and the line.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return [], []
    except OSError as exc:
        raise SweepError(f"{path}: cannot read: {exc.strerror or exc}") from None
    values, unreadable = _parse_rows(data)
    for n, row in values:
        why = _row_problem(row)
        if why:
            raise SweepError(f"{path}: line {n}: {why} (mend the line, or delete it to run that mission again)")
    return [row for _, row in values], unreadable


def _latest_by_key(rows: Iterable[dict[str, Any]]) -> dict[tuple[str, int], dict[str, Any]]:
    """The last row per ``(case, seed)``; a success recorded after an error replaces it."""
    out: dict[tuple[str, int], dict[str, Any]] = {}
    for r in rows:
        key = (str(r["case"]), int(r["seed"]))
        if key in out and out[key].get("ok") and not r.get("ok"):
            continue  # never let a later error hide a completed run
        out[key] = r
    return out


def _meta(spec: SweepSpec, scen: dict[str, Scenario], duration: float | None, runs: int,
          cases_asked: list[str] | None = None) -> dict[str, Any]:
    # "runs" and "cases_asked" (None: every case) are what --resume completes without --runs and --cases;
    # neither is checked on resume (a larger --runs or another case extends a sweep, a smaller one reports
    # part of it)
    return {"format": _META_FORMAT, "sweep": spec.name, "preset": spec.preset, "runs": runs,
            "cases_asked": cases_asked,
            "duration_s": next(iter(scen.values())).mission.duration_s,
            "cases": {c.case_id: c.overrides for c in spec.cases},
            "config_sha256_seed0": {cid: config_sha256(s) for cid, s in scen.items()}}


# ------------------------------------------------------------------ aggregation


def _case_params(s: Scenario) -> dict[str, Any]:
    # Imported here, not at the top: it pulls scipy.optimize and networkx (0.5 s),
    # which `cotrack --help` and `cotrack sweep --help` do not need.
    from uav_agent.relays import relay_context

    # the relays that can fly: 0 where the role is off (no comm-awareness, lossless radio, j1)
    return {"sensing_range_m": float(s.camera.range_m), "objective": s.planner.objective,
            "comm_aware": bool(s.planner.comm_aware),
            "relays_max": int(s.planner.relays_max) if relay_context(s) is not None else 0}


def _round(v: Any, digits: int = 6) -> Any:
    f = _finite(v)
    return None if f is None else round(f, digits)


def _fim_grid(rows: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray] | None:
    """Stack the runs' FIM series on their common grid: ``(t (K,), values (R, K))``."""
    series = [r for r in rows if r.get("fim_t")]
    if not series:
        return None
    k = min(len(r["fim_t"]) for r in series)
    t = np.array(series[0]["fim_t"][:k], dtype=float)
    vals = np.array([[np.nan if v is None else v for v in r["fim"][:k]] for r in series], dtype=float)
    return t, vals


def _aggregate_case(case_id: str, s: Scenario, rows: list[dict[str, Any]], runs: int) -> dict[str, Any]:
    ok = [r for r in rows if r.get("ok")]
    errors = [r for r in rows if not r.get("ok")]
    n = len(ok)
    k = sum(1 for r in ok if r["success"])
    lo, hi = stats.wilson_interval(k, n)
    agents_ok = [r["agents_success"] for r in ok if r.get("agents_success") is not None]
    uav_ids = sorted({u for r in ok for u in r["link_probability"]}, key=lambda u: int(u))
    lp = np.array([[np.nan if r["link_probability"].get(u) is None else r["link_probability"][u]
                    for u in uav_ids] for r in ok], dtype=float).reshape(n, len(uav_ids))
    with np.errstate(invalid="ignore"):
        run_avg = np.array([np.nanmean(row) if np.any(~np.isnan(row)) else np.nan for row in lp])
    lp_mean, lp_std = stats.mean_std(run_avg)
    u_mean, u_std = stats.mean_std(lp, axis=0) if n else (np.full(len(uav_ids), np.nan),) * 2
    fim_final = np.array([np.nan if r.get("fim_trace_cumulative") is None else r["fim_trace_cumulative"]
                          for r in ok], dtype=float)
    f_mean, f_std = stats.mean_std(fim_final)
    fail_t = [r["failure_time_s"] for r in ok if not r["success"] and r.get("failure_time_s") is not None]
    out: dict[str, Any] = {
        "case": case_id, **_case_params(s),
        "runs": n, "errors": len(errors), "missing": runs - n - len(errors),
        "successes": k,
        "success_rate": _round(k / n) if n else None,
        "success_ci": [_round(lo), _round(hi)],
        "agents_success_rate": _round(sum(agents_ok) / len(agents_ok)) if agents_ok else None,
        "link_probability_mean": _round(lp_mean),
        "link_probability_std": _round(lp_std),
        "link_probability_per_uav": {u: {"mean": _round(m), "std": _round(sd)}
                                     for u, m, sd in zip(uav_ids, np.atleast_1d(u_mean), np.atleast_1d(u_std))},
        "fim_trace_cumulative_mean": _round(f_mean, 9),
        "fim_trace_cumulative_std": _round(f_std, 9),
        "failure_time_s_median": _round(np.median(fail_t)) if fail_t else None,
    }
    grid = _fim_grid(ok)
    if grid is not None:
        mean, p10, p90 = stats.quantile_band(grid[1], 0.1, 0.9)
        out["fim_trace_series"] = {"t": [_round(v) for v in grid[0]], "mean": [_round(v, 9) for v in mean],
                                   "p10": [_round(v, 9) for v in p10], "p90": [_round(v, 9) for v in p90]}
    out["error_messages"] = [{"seed": r["seed"], "error": r.get("error")} for r in
                             sorted(errors, key=lambda r: r["seed"])]
    return out


def _pairs(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Runs of two cases on the same environments, both completed, by seed."""
    bmap = {r["seed"]: r for r in b if r.get("ok")}
    return [(r, bmap[r["seed"]]) for r in sorted(a, key=lambda r: r["seed"]) if r.get("ok") and r["seed"] in bmap]


def _run_link_avg(r: dict[str, Any]) -> float:
    vals = [v for v in r["link_probability"].values() if v is not None]
    return float(np.mean(vals)) if vals else math.nan


def _comparisons(spec: SweepSpec, by_case: dict[str, list[dict[str, Any]]],
                 scen: dict[str, Scenario]) -> list[dict[str, Any]]:
    """Paired comparisons on shared environments: J1+J2 - J1 per range (I), comm-aware on - off (II)."""
    out = []
    if spec.name == "scenario-1":
        for r in (150, 200, 250, 300):
            a, b = f"range{r}-j1", f"range{r}-j1+j2"
            if a not in by_case or b not in by_case:
                continue
            pairs = _pairs(by_case[a], by_case[b])
            n = len(pairs)
            sa = sum(x["success"] for x, _ in pairs)
            sb = sum(y["success"] for _, y in pairs)
            only_a = sum(x["success"] and not y["success"] for x, y in pairs)
            only_b = sum(y["success"] and not x["success"] for x, y in pairs)
            out.append({"sensing_range_m": float(r), "baseline": a, "treatment": b, "pairs": n,
                        "baseline_rate": _round(sa / n) if n else None,
                        "treatment_rate": _round(sb / n) if n else None,
                        "difference_points": _round(100.0 * (sb - sa) / n, 3) if n else None,
                        "relative_percent": _round(100.0 * (sb - sa) / sa, 3) if sa else None,
                        "only_baseline": only_a, "only_treatment": only_b,
                        "mcnemar_p": _sig(stats.mcnemar_exact(only_a, only_b), 4)})
    elif spec.name == "scenario-2":
        # the thesis' comparison (off against beta alone), ours (off against relays), and what the relays add
        for a, b in (("comm-off", "comm-on"), ("comm-off", "comm-on-relays"), ("comm-on", "comm-on-relays")):
            if a not in by_case or b not in by_case:
                continue
            pairs = _pairs(by_case[a], by_case[b])
            la = np.array([_run_link_avg(x) for x, _ in pairs])
            lb = np.array([_run_link_avg(y) for _, y in pairs])
            d, dlo, dhi = stats.paired_mean_difference(la, lb)
            fa = np.array([np.nan if x.get("fim_trace_cumulative") is None else x["fim_trace_cumulative"]
                           for x, _ in pairs])
            fb = np.array([np.nan if y.get("fim_trace_cumulative") is None else y["fim_trace_cumulative"]
                           for _, y in pairs])
            fd, fdlo, fdhi = stats.paired_mean_difference(fa, fb)
            out.append({"baseline": a, "treatment": b, "pairs": len(pairs),
                        "link_probability_difference": _round(d), "link_probability_difference_ci":
                            [_round(dlo), _round(dhi)],
                        "fim_difference": _round(fd, 9), "fim_difference_ci": [_round(fdlo, 9), _round(fdhi, 9)],
                        "fim_higher_with_treatment": int(np.sum(fb > fa)),
                        "success_baseline": sum(x["success"] for x, _ in pairs),
                        "success_treatment": sum(y["success"] for _, y in pairs)})
    return out


def aggregate(name: str, rows: Iterable[dict[str, Any]], runs: int, duration: float | None = None,
              *, cases: Sequence[str] | None = None) -> dict[str, Any]:
    """The sweep's table from its rows: per case statistics and paired comparisons.

    Only seeds ``0 .. runs - 1`` of the listed cases count; the latest row
    per ``(case, seed)`` wins. Deterministic: rows are grouped by case in the
    sweep's case order and sorted by seed, so the completion order (and the
    number of workers) never changes the result.

    Returns
    -------
    dict
        ``sweep``, ``preset``, ``title``, ``runs_per_case``, ``duration_s``,
        ``uncertainty_definition``, ``failure_uncertainty_m``, ``cases``
        (see :func:`_aggregate_case`), ``comparisons``, ``errors``,
        ``complete``.
    """
    spec = _spec(name)
    scen = _case_scenarios(spec, duration)
    wanted = [c.case_id for c in spec.cases if cases is None or c.case_id in set(cases)]
    latest = _latest_by_key(rows)
    by_case = {cid: [latest[(cid, i)] for i in range(runs) if (cid, i) in latest] for cid in wanted}
    table_cases = [_aggregate_case(cid, scen[cid], by_case[cid], runs) for cid in wanted]
    defs = [r.get("uncertainty_definition") for rs in by_case.values() for r in rs if r.get("ok")]
    s0 = scen[wanted[0]]
    return {
        "sweep": name, "preset": spec.preset, "title": spec.title,
        "runs_per_case": runs, "seeds": [0, runs - 1],
        "duration_s": s0.mission.duration_s,
        "uncertainty_definition": defs[0] if defs else None,
        "failure_uncertainty_m": s0.mission.failure_uncertainty_m,
        "cases": table_cases,
        "comparisons": _comparisons(spec, by_case, scen),
        "errors": sum(c["errors"] for c in table_cases),
        "complete": all(c["missing"] == 0 for c in table_cases),
    }


# ------------------------------------------------------------------ orchestration


def _check_dir(out: Path, meta: dict[str, Any], resume: bool,
               expected_sha: dict[tuple[str, int], str]) -> tuple[list[dict[str, Any]], list[int]]:
    """Read-only check of ``out`` (a folder: :func:`run_sweep` refused anything else and claimed it) against
    the sweep asked for.

    Returns
    -------
    rows : list of dict
        The rows already there, each checked (:func:`_row_problem`).
    unreadable : list of int
        Line numbers of ``runs.jsonl`` that are no JSON (skipped: their runs count as missing).

    Raises
    ------
    SweepError
        Another sweep's directory, runs without ``resume``, a damaged row or ``sweep.json``.
    """
    runs_path, meta_path = out / RUNS_FILE, out / META_FILE
    rows, unreadable = _read_checked(runs_path)
    if rows and not resume:
        raise SweepError(f"{runs_path} already holds {plural(len(rows), 'run')}: pass --resume to complete "
                         f"that sweep, or choose another --out")
    # a resume checks the record even before the first row (a sweep stopped in its first minutes): another
    # sweep's record was taken over, its count and length with it (review)
    if not rows and not (resume and meta_path.exists()):
        return rows, unreadable
    if not meta_path.exists():
        raise SweepError(f"{runs_path} has runs but no {META_FILE}; cannot tell which sweep they belong to")
    try:
        old = json.loads(meta_path.read_bytes())
    except ValueError:  # not JSON, or not UTF-8
        raise SweepError(f"{meta_path}: not valid JSON; cannot resume") from None
    except OSError as exc:
        raise SweepError(f"{meta_path}: cannot read: {exc.strerror or exc}") from None
    if not isinstance(old, dict):
        raise SweepError(f"{meta_path}: expected a JSON object describing the sweep, got {_shown(old)}; "
                         f"cannot resume")
    for k in ("format", "sweep", "preset", "duration_s", "cases", "config_sha256_seed0"):
        if old.get(k) != json.loads(json.dumps(meta[k])):
            raise SweepError(f"{out} holds a different sweep ({k}: {old.get(k)!r} there, {meta[k]!r} asked); "
                             f"choose another --out")
    for r in rows:
        want = expected_sha.get((str(r["case"]), int(r["seed"])))
        if want is not None and r.get("config_sha256") != want:
            raise SweepError(f"{runs_path}: the run of case {r['case']} seed {r['seed']} used another "
                             f"configuration (config_sha256 differs); choose another --out")
    return rows, unreadable


def _outside_rows(rows: list[dict[str, Any]], spec: SweepSpec, runs: int,
                  cases: Sequence[str] | None = None) -> str | None:
    """What of ``rows`` this sweep leaves out of its table, in one line, or None.

    A case the sweep does not have (an edited or foreign line) and seeds at or beyond ``runs`` (a sweep
    resumed with a smaller ``--runs``) are kept in ``runs.jsonl`` but not counted; cases left out by
    ``--cases`` are not reported (asked for).
    """
    known = {c.case_id for c in spec.cases}
    chosen = known if cases is None else known & set(cases)
    keys = _latest_by_key(rows)
    foreign = sorted({k[0] for k in keys if k[0] not in known})
    beyond = sum(1 for case, seed in keys if case in chosen and seed >= runs)
    parts = []
    if foreign:
        parts.append(f"{plural(len(foreign), 'case')} this sweep does not have ({', '.join(foreign[:3])}"
                     f"{', ...' if len(foreign) > 3 else ''})")
    if beyond:
        parts.append(f"{plural(beyond, 'run')} of seeds {runs} and above (this table has {runs} per case)")
    return f"rows of {' and '.join(parts)} are kept but left out of the table" if parts else None


def _unreadable_warning(runs_path: Path, lines: list[int]) -> str:
    """The one-line warning about lines of ``runs.jsonl`` that are no JSON (their runs count as missing)."""
    shown = ", ".join(str(n) for n in lines[:5]) + (", ..." if len(lines) > 5 else "")
    return (f"cotrack sweep: warning: {runs_path}: {plural(len(lines), 'unreadable line')} ignored "
            f"({'line' if len(lines) == 1 else 'lines'} {shown}); a run recorded there is run again")


def _remove_final_files(out: Path) -> None:
    """Remove a sweep's final files (:data:`FINAL_FILES`): no table may look complete before one is.

    A folder standing at one of the names is not the sweep's (:func:`run_sweep` refused it where the sweep
    writes that file) and is left.
    """
    for name in FINAL_FILES:
        if not (out / name).is_dir():
            (out / name).unlink(missing_ok=True)


def _written_files(spec: SweepSpec, figures: bool) -> tuple[str, ...]:
    """The files this sweep writes: its record and its final files (:func:`missions.report.write_outputs`)."""
    from missions.report import figure_file

    return (RUNS_FILE, META_FILE, *_TABLE_FILES, *(figure_file(k) for k in (spec.figures if figures else ())))


def _init_dir(out: Path, meta: dict[str, Any]) -> None:
    """Create ``out``, remove an earlier sweep's final files, record what this sweep is."""
    out.mkdir(parents=True, exist_ok=True)
    _remove_final_files(out)
    write_atomic(out / META_FILE, json.dumps(meta, indent=2) + "\n")


def _progress_bar(total: int, done: int, label: str) -> Any:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    bar = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TextColumn("elapsed"),
                   TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(),
                   console=Console(stderr=True), transient=False)
    task = bar.add_task("runs", total=total, completed=done)
    bar.start()
    return bar, task


def _worker_fn(runner: Runner | None) -> Callable[[RunTask], dict[str, Any]]:
    # By module name, so a sweep started as ``python -m missions.sweep`` pickles
    # ``missions.sweep.run_one`` rather than ``__main__.run_one``.
    fn = importlib.import_module("missions.sweep").run_one
    return fn if runner is None else functools.partial(fn, runner=runner)


def _recorded_meta(out_dir: Path) -> dict[str, Any]:
    """``out_dir``'s ``sweep.json`` as an object, or {} (none, unreadable, or no object: :func:`_check_dir`'s
    to report)."""
    try:
        meta = json.loads((out_dir / META_FILE).read_bytes())
    except (OSError, ValueError):
        return {}
    return meta if isinstance(meta, dict) else {}


def _recorded_duration(meta: dict[str, Any]) -> float | None:
    """The mission length a recorded sweep was started with (its ``sweep.json``'s ``duration_s``), or None."""
    d = meta.get("duration_s")
    return float(d) if isinstance(d, (int, float)) and not isinstance(d, bool) and 0 < d < math.inf else None


def _recorded_cases(meta: dict[str, Any]) -> list[str] | None:
    """The case ids a recorded sweep was asked for (its ``sweep.json``'s ``cases_asked``), None for all."""
    cases = meta.get("cases_asked")
    return list(cases) if isinstance(cases, list) and cases and all(isinstance(c, str) for c in cases) else None


def _merged_cases(before: list[str] | None, asked: Sequence[str] | None, known: bool) -> list[str] | None:
    """The cases a sweep's record keeps: those asked now and before (None, every case, absorbs the rest).

    ``known``: the record said what it was asked for (one written before ``cases_asked`` existed did not).
    """
    if asked is None or (known and before is None):
        return None
    return [*(before or []), *(c for c in asked if c not in (before or []))]


def _recorded_runs(out_dir: Path, meta: dict[str, Any]) -> int | None:
    """The runs per case of the sweep in ``out_dir`` whose ``sweep.json`` is ``meta``, or None (nothing there).

    Its ``sweep.json``'s ``runs``; for a record written before that key
    existed, the highest seed in ``runs.jsonl`` plus one (a plain
    ``--resume`` of such a folder took the default 70). Read-only and never
    raising: a damaged record is :func:`_check_dir`'s to report.
    """
    runs = meta.get("runs")
    if isinstance(runs, int) and not isinstance(runs, bool) and runs >= 1:
        return runs
    try:
        seeds = [r.get("seed") for r in read_rows(out_dir / RUNS_FILE) if isinstance(r, dict)]
    except (OSError, ValueError):
        return None
    seeds = [v for v in seeds if isinstance(v, int) and not isinstance(v, bool) and v >= 0]
    return max(seeds) + 1 if seeds else None


def run_sweep(name: str, *, runs: int | None = None, workers: int | None = None, scheduler: str | None = None,
              out: str | Path | None = None, resume: bool = False, duration: float | None = None,
              progress: bool = False, executor: SweepExecutor | None = None, runner: Runner | None = None,
              keep_runs: bool = False, connect_timeout: float = 5.0, figures: bool = True,
              cases: Sequence[str] | None = None, log_every_s: float | None = None) -> dict[str, Any]:
    """Run (or complete, with ``resume``) a sweep and write its results into ``out``.

    Parameters
    ----------
    name : str
        ``scenario-1`` or ``scenario-2`` (:data:`SWEEPS`).
    runs : int, optional
        Environments per case (seeds ``0 .. runs - 1``); default
        :data:`DEFAULT_RUNS`, and with ``resume`` the count the sweep in
        ``out`` was started with (its ``sweep.json``), so completing an
        interrupted sweep needs no ``--runs``.
    workers : int, optional
        Local worker processes (default: the core count).
    scheduler : str, optional
        Dask scheduler address; the sweep then runs on that cluster.
    out : path, optional
        Output directory (default ``out/sweep-NAME``; an empty string is
        refused, as on every command line).
    resume : bool
        Keep the runs already in ``out/runs.jsonl`` and run only the missing
        ones (and those recorded as errors); refused where ``out`` holds no
        sweep (neither ``runs.jsonl`` nor ``sweep.json``) or another sweep.
        ``runs``, ``duration`` and ``cases`` not given are the recorded
        sweep's.
    duration : float, optional
        Mission length in simulated seconds (default: the preset's; with
        ``resume`` the length the sweep in ``out`` was started with).
    progress : bool
        A rich progress bar with the time left, on stderr.
    log_every_s : float, optional
        Without the bar: a progress line on stderr at most this often
        (``cotrack sweep`` when stderr is no terminal: every 60 s).
    executor : SweepExecutor, optional
        Use this executor (not closed here) instead of building one.
    runner : callable, optional
        The mission function (default :func:`missions.runner.run_mission`).
    keep_runs : bool
        Keep every run's directory under ``out/runs/`` (needs a file system
        the workers share with this process).
    connect_timeout : float
        Seconds allowed to reach a Dask scheduler (positive and finite).
    figures : bool
        Write the report's PNG figures.
    cases : sequence of str, optional
        A subset of the case ids (default: all).

    Returns
    -------
    dict
        :func:`aggregate`'s table plus ``wall_s``, ``workers``,
        ``executor``, ``missions_run`` (this invocation), ``runs_per_min_per_worker``,
        ``out_dir`` and ``files`` (the outputs written).

    Raises
    ------
    SweepError
        Bad name, count, duration, timeout, case list, directory, damaged
        ``runs.jsonl`` or ``sweep.json``, or scheduler (nothing written).
    SweepInterrupted
        Ctrl-C or SIGTERM once the sweep has started, up to its table
        written: the finished runs stay in ``runs.jsonl``; no table is left.
    SweepBroken
        A worker process died: the finished runs stay; no table is written.
    """
    spec = _spec(name)
    if out is not None and str(out) == "":  # Path("") is the working directory: an unset "$OUT" would write there
        raise SweepError("--out: an empty path names nothing (leave the option out for out/sweep-NAME)")
    out_dir = Path(out) if out is not None else Path("out") / f"sweep-{name}"
    if resume and not any((out_dir / f).exists() for f in (RUNS_FILE, META_FILE)):
        # a mistyped --out would start a whole sweep (560 missions of 180 s for scenario-1) in silence
        raise SweepError(f"--resume: {out_dir} holds no sweep to resume (no {RUNS_FILE} or {META_FILE}); "
                         f"leave out --resume to start one there")
    rec = _recorded_meta(out_dir) if resume else {}
    if (rec.get("sweep"), rec.get("preset")) != (spec.name, spec.preset):
        rec = {}  # none, or another sweep's record (which _check_dir refuses): nothing of it is taken
    recorded = _recorded_runs(out_dir, rec) if rec else None
    if runs is None:
        runs = recorded or DEFAULT_RUNS
    # like the count, the mission length and the cases asked: completing a sweep needs only --resume and --out
    if rec and duration is None:
        duration = _recorded_duration(rec)
    asked_before = _recorded_cases(rec)
    if rec and cases is None:
        cases = asked_before
    _check_count(runs, "--runs")
    if workers is not None and executor is None and not scheduler:
        _check_count(workers, "--workers")
    if duration is not None and (not isinstance(duration, (int, float)) or not duration > 0):
        raise SweepError(f"--duration must be a positive number of seconds (got {duration!r})")
    try:
        connect_timeout = check_timeout(connect_timeout)
    except ExecutorError as exc:
        raise SweepError(str(exc)) from None
    scen = _case_scenarios(spec, duration)
    tasks = plan_sweep(name, runs, duration, cases=cases,
                       keep_root=(out_dir / "runs") if keep_runs else None)
    expected = {t.key: config_sha256(t.scenario) for t in tasks}
    # the record keeps the largest count asked for: a resume with a smaller --runs reports part of the
    # sweep and must not shrink what a later plain --resume completes (review)
    meta = _meta(spec, scen, duration, max(runs, recorded or 0),
                 _merged_cases(asked_before, cases, known="cases_asked" in rec))
    missing = [p for p in (out_dir, *out_dir.parents) if not p.exists()]  # what the claim below creates
    # a place no file can be made in, or a folder where a final file goes: refused like a bad option
    why = output_dir_refusal(out_dir, files=_written_files(spec, figures))
    if why:
        raise SweepError(why)
    if keep_runs:  # a file where a run's folder goes would fail every mission, each after its work
        in_way = next((p for p in (file_in_the_way(t.keep_dir) for t in tasks if t.keep_dir) if p), None)
        if in_way is not None:
            raise SweepError(f"--keep-runs: cannot keep the runs under {out_dir / 'runs'}: {in_way} is not a "
                             f"folder")
    try:  # before its rows are read: a second sweep into the folder would interleave its rows with this
        # one's, and one finishing meanwhile made a --resume run again what it had done (review, session 13)
        lock = claim_output_dir(out_dir, "cotrack sweep")
    except OSError as exc:
        raise SweepError(os_error_text(exc)) from None
    with lock:
        try:
            return _run_claimed(spec, out_dir, meta, tasks, expected, runs=runs, duration=duration, cases=cases,
                                resume=resume, workers=workers, scheduler=scheduler,
                                connect_timeout=connect_timeout, executor=executor, runner=runner,
                                progress=progress, figures=figures, log_every_s=log_every_s)
        except BaseException:
            # refused before its first row (no scheduler): leaves no folder; while still holding it, so
            # no other sweep's claim can come in between and lose its folder (review, session 13)
            _remove_unused(out_dir, missing)
            raise


def _remove_unused(out_dir: Path, created: Sequence[Path]) -> None:
    """Remove ``out_dir`` and the folders of ``created`` above it if nothing but the lock file is in them."""
    with contextlib.suppress(OSError):  # never hides the error the sweep stopped with
        if not created or {p.name for p in out_dir.iterdir()} - {LOCK_NAME}:
            return
        (out_dir / LOCK_NAME).unlink()
        for folder in created:  # deepest first; rmdir refuses a folder that is not empty
            folder.rmdir()


def _run_claimed(spec: SweepSpec, out_dir: Path, meta: dict[str, Any], tasks: list[RunTask],
                 expected: dict[tuple[str, int], str], *, runs: int, duration: float | None,
                 cases: Sequence[str] | None, resume: bool, workers: int | None, scheduler: str | None,
                 connect_timeout: float, executor: SweepExecutor | None, runner: Runner | None,
                 progress: bool, figures: bool, log_every_s: float | None) -> dict[str, Any]:
    """:func:`run_sweep` in its output folder, which this process holds (:func:`claim_output_dir`)."""
    name = spec.name
    rows, unreadable = _check_dir(out_dir, meta, resume, expected)
    if unreadable:
        print(_unreadable_warning(out_dir / RUNS_FILE, unreadable), file=sys.stderr)
    outside = _outside_rows(rows, spec, runs, cases)
    if outside:
        print(f"cotrack sweep: warning: {out_dir / RUNS_FILE}: {outside}", file=sys.stderr)

    own_executor = executor is None
    if own_executor:
        try:
            executor = make_executor(workers, scheduler, connect_timeout=connect_timeout)
        except ExecutorError as exc:
            raise SweepError(str(exc)) from None
    assert executor is not None
    started = False  # from here on the directory is this sweep's: an interrupt says what it keeps
    tmp_root: str | None = None
    try:
        try:
            _init_dir(out_dir, meta)
            started = True
            done = {k for k, r in _latest_by_key(rows).items() if r.get("ok")}
            pending = [t for t in tasks if t.key not in done]
            tmp_root = _make_tmp_root(pending)
            pending = [dataclasses.replace(t, tmp_root=tmp_root) for t in pending]
            timed = sum(t.scenario.mission.duration_s for t in pending) >= HOST_SPEED_MIN_SIM_S
            before = reference_loop_s() if timed else None
            code = describe_code()  # the code the missions run: a commit may land before the sweep ends
            result = _execute(executor, pending, out_dir, runner, progress, len(tasks),
                              len(tasks) - len(pending), name, log_every_s)
            host = {"before": before, "after": reference_loop_s()} if timed else None
            n_workers, described = executor.workers, executor.describe()
        finally:
            if own_executor:
                executor.close()
            if tmp_root is not None:  # what a worker killed mid-run left there
                shutil.rmtree(tmp_root, ignore_errors=True)
        table = _finish(spec, out_dir, runs, duration, cases, len(tasks), result, n_workers, described, host,
                        figures, code)
    except KeyboardInterrupt as exc:  # _execute's own interrupt is a SweepInterrupted already
        if not started:
            raise
        _remove_final_files(out_dir)  # an interrupt inside write_outputs leaves part of the table
        raise SweepInterrupted(_recorded(out_dir / RUNS_FILE, expected), len(tasks), out_dir / RUNS_FILE,
                               exc) from None
    return table


def _make_tmp_root(pending: Sequence[RunTask]) -> str | None:
    """A temporary folder for the pending runs' temporary directories, when one needs any (see RunTask)."""
    if not any(t.fim_series and t.keep_dir is None for t in pending):
        return None
    return tempfile.mkdtemp(prefix="cotrack-sweep-")


def _recorded(runs_path: Path, keys: Iterable[tuple[str, int]]) -> int:
    """How many of the sweep's ``keys`` have a row in ``runs_path`` (completed or error)."""
    return len(set(_latest_by_key(read_rows(runs_path))) & set(keys))


def _finish(spec: SweepSpec, out_dir: Path, runs: int, duration: float | None, cases: Sequence[str] | None,
            n_tasks: int, result: dict[str, Any], n_workers: int, described: str,
            host: dict[str, float] | None, figures: bool, code: dict[str, Any]) -> dict[str, Any]:
    """The table of a sweep whose missions are all recorded, written as its final files.

    ``code`` is :func:`describe_code` before the missions ran; the tree's
    state at the end is added as ``code_at_finish`` when it differs.
    """
    table = aggregate(spec.name, read_rows(out_dir / RUNS_FILE), runs, duration, cases=cases)
    wall = result["wall_s"]
    n_run = result["missions_run"]
    env = describe_environment()
    if env["code"] != code:
        env["code_at_finish"] = env["code"]
    env["code"] = code
    table.update({
        "wall_s": round(wall, 3), "workers": n_workers, "executor": described,
        "missions": n_tasks, "missions_run": n_run,
        # per worker that had a mission to run (a pool larger than the missions left idles the rest)
        "runs_per_min_per_worker": round(n_run / (wall / 60.0) / min(n_workers, n_run), 4) if wall > 0 and n_run
        else None,
        "mission_wall_s_median": result["mission_wall_s_median"],
        "out_dir": str(out_dir),
        # this process's; a Dask cluster's workers should match it (rows are bit-identical per environment)
        "environment": {**env, **({"reference_loop_s": host} if host else {})},
    })
    from missions.report import write_outputs

    table["files"] = [str(p) for p in write_outputs(out_dir, table, spec.figures if figures else ())]
    return table


def _progress_line(name: str, done: int, total: int, n: int, pending: int, elapsed_s: float) -> str:
    """One progress line for a log (no terminal for a bar): runs recorded, elapsed, and the time left."""
    left = elapsed_s / n * (pending - n) if n else None
    return (f"cotrack sweep: {name}: {done}/{total} runs recorded, {elapsed_s / 60:.1f} min elapsed"
            + (f", about {left / 60:.1f} min left" if left is not None else ""))


def _execute(executor: SweepExecutor, pending: list[RunTask], out_dir: Path, runner: Runner | None,
             progress: bool, total: int, already: int, name: str,
             log_every_s: float | None = None) -> dict[str, Any]:
    """Run the pending tasks, appending each row as it arrives.

    Without the progress bar, ``log_every_s`` prints a progress line to
    stderr at most that often (a sweep in a log or a CI job says where it is).
    Ctrl-C raises :class:`SweepInterrupted`, a dead worker :class:`SweepBroken`.
    """
    runs_path = out_dir / RUNS_FILE
    writer = _RowWriter(runs_path)
    bar = task_id = None
    if progress and pending:
        bar, task_id = _progress_bar(total, already, f"{name} ({plural(executor.workers, 'worker')})")
    walls: list[float] = []
    n = 0
    t0 = last_log = time.perf_counter()
    try:
        for outcome in executor.run_unordered(_worker_fn(runner), pending):
            task = pending[outcome.index]
            if outcome.error is not None and is_disk_full(outcome.error):
                raise outcome.error  # a worker found no room for a run's files (see run_one)
            if outcome.error is not None:
                row = _error_row(task, outcome.error, 0.0)
            else:
                row = outcome.value
            writer.write(row)
            n += 1
            if row.get("ok"):
                walls.append(float(row.get("wall_s", 0.0)))
            if bar is not None:
                bar.update(task_id, advance=1)
            elif log_every_s is not None and time.perf_counter() - last_log >= log_every_s:
                last_log = time.perf_counter()
                print(_progress_line(name, already + n, total, n, len(pending), last_log - t0), file=sys.stderr,
                      flush=True)
    except KeyboardInterrupt as exc:
        executor.cancel()
        raise SweepInterrupted(already + n, total, runs_path, exc) from None
    except ExecutorBroken as exc:  # every mission not yet returned "failed": none of them ran to an end
        executor.cancel()
        raise SweepBroken(str(exc), already + n, total, runs_path) from None
    except BaseException:  # runs.jsonl could not be written (a full disk): stop the missions, not wait for them
        executor.cancel()
        raise
    finally:
        writer.close()
        if bar is not None:
            bar.stop()
    return {"wall_s": time.perf_counter() - t0, "missions_run": n,
            "mission_wall_s_median": round(float(np.median(walls)), 3) if walls else None}


# ------------------------------------------------------------------ command line


def _int(text: str) -> int:
    """An integer option; its sign is checked by :func:`run_sweep` (one clear error, exit 2)."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer (got {text!r})") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``sweep`` options (shared by ``cotrack sweep`` and ``python -m missions.sweep``)."""
    p.add_argument("name", metavar="NAME", help=f"which sweep: {', '.join(sweep_names())}")
    p.add_argument("--runs", type=_int, default=None, metavar="N",
                   help=f"random environments per case, seeds 0..N-1, shared by every case (default "
                        f"{DEFAULT_RUNS}; with --resume the sweep's own count)")
    p.add_argument("--workers", type=_int, default=None, metavar="K",
                   help="local worker processes (default: the core count; ignored with --scheduler)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask distributed cluster, e.g. tcp://host:8786")
    p.add_argument("--connect-timeout", type=float, default=5.0, metavar="S",
                   help="seconds allowed to reach the scheduler (default 5)")
    p.add_argument("--out", metavar="DIR", type=path_arg, help="output directory (default out/sweep-NAME)")
    p.add_argument("--resume", action="store_true",
                   help="keep the runs in DIR/runs.jsonl and run only the missing ones (and errors), with "
                        "the sweep's own --runs, --duration and --cases unless given; DIR must hold a sweep")
    p.add_argument("--json", action="store_true", help="print the aggregated table as one JSON object")
    p.add_argument("--duration", type=float, metavar="S", help="mission length in simulated seconds "
                                                                "(default: the preset's; with --resume the "
                                                                "sweep's own)")
    p.add_argument("--cases", metavar="ID[,ID...]", type=lambda v: [c.strip() for c in v.split(",") if c.strip()],
                   help="run only these cases (ids as in runs.jsonl, e.g. range150-j1,range150-j1+j2)")
    p.add_argument("--keep-runs", action="store_true",
                   help="keep every run's directory (summary, trace, filter record) under DIR/runs/")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def _table_json(table: dict[str, Any]) -> dict[str, Any]:
    """The ``--json`` object: the documented keys first, everything else after."""
    first = ("sweep", "runs_per_case", "wall_s", "workers", "cases")
    return {**{k: table[k] for k in first}, **{k: v for k, v in table.items() if k not in first}}


def _case_line(c: dict[str, Any]) -> str:
    """One case of the console table (a case of :func:`aggregate`'s ``cases``).

    A standard deviation the table holds as None (fewer than two runs, see
    :func:`missions.stats.mean_std`) reads ``n/a``, as in ``report.md``:
    printing it as 0.000 would claim a spread of zero that was never measured.
    """
    rate = "n/a" if c["success_rate"] is None else f"{100 * c['success_rate']:5.1f} %"
    ci = c["success_ci"]
    ci_s = "" if ci[0] is None else f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
    std = c["link_probability_std"]
    lp = "" if c["link_probability_mean"] is None else \
        f"  link p {c['link_probability_mean']:.3f} +- {'n/a' if std is None else f'{std:.3f}'}"
    err = f"  {plural(c['errors'], 'error')}" if c["errors"] else ""
    return f"  {c['case']:16s} success {c['successes']:3d}/{c['runs']:<3d} {rate}{ci_s}{lp}{err}"


def _print_table(table: dict[str, Any]) -> None:
    print(f"{table['sweep']}: {plural(table['runs_per_case'], 'environment')} per case, "
          f"{table['duration_s']:g} s missions, {table['executor']}")
    for c in table["cases"]:
        print(_case_line(c))
    for f in table.get("files", []):
        if f.endswith("report.md"):
            print(f"  report: {f}")


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run ``cotrack sweep``; returns the exit code (2 for a bad request, 130 Ctrl-C, 143 SIGTERM, 1 with error
    runs)."""
    try:
        with sigterm_as_interrupt():  # SIGTERM stops it like Ctrl-C: cancel, keep runs.jsonl
            table = run_sweep(args.name, runs=args.runs, workers=args.workers, scheduler=args.scheduler,
                              out=args.out, resume=args.resume, duration=args.duration,
                              progress=sys.stderr.isatty(), keep_runs=args.keep_runs,
                              log_every_s=None if sys.stderr.isatty() else PROGRESS_LOG_S,
                              connect_timeout=args.connect_timeout, figures=not args.no_figures,
                              cases=args.cases)
    except (SweepError, ConfigError) as exc:
        print(f"cotrack sweep: error: {exc}", file=sys.stderr)
        return 2
    except SweepInterrupted as exc:
        print(f"cotrack: {exc}; run it again with --resume to complete it (no table written)",
              file=sys.stderr)
        return exc.exit_code
    except SweepBroken as exc:  # as a full disk: this machine's state, the finished runs are kept
        print(f"cotrack sweep: error: {exc}; run it again with --resume to complete it (no table written)",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # before the missions started
        print(f"cotrack: {stopped_by(exc)}", file=sys.stderr)
        return exit_code(exc)
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        # One line; what runs.jsonl holds is kept for --resume.
        print(f"cotrack sweep: error: {os_error_text(exc)}; the runs finished so far are kept: run it again with "
              f"--resume once there is room", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(_table_json(table), indent=2))
    else:
        _print_table(table)
    for c in table["cases"]:
        for e in c["error_messages"]:
            print(f"cotrack: run {c['case']} seed {e['seed']} failed: {e['error']}", file=sys.stderr)
    rate = table["runs_per_min_per_worker"]
    final = (f"{plural(table['missions_run'], 'run')} in {table['wall_s']:.1f} s on "
             f"{plural(table['workers'], 'worker')}: "
             + (f"{rate:.2f} runs per minute per worker" if rate is not None else "nothing left to run"))
    print(final, file=sys.stderr if args.json else sys.stdout)
    return 1 if table["errors"] else 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand to ``cotrack``'s subparsers (``args.func`` is :func:`cmd_sweep`)."""
    p = subparsers.add_parser(
        "sweep", help="Monte Carlo sweep of Scenario I or II (thesis Figures 16, 24, 25)",
        description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=cmd_sweep)
    return p


_DESCRIPTION = """\
Monte Carlo sweep over N random environments (mission.seed = 0..N-1, the same in every case).
  scenario-1  urban-2x3, sensing range 150/200/250/300 m x objective j1 / j1+j2: success rate
              with 95 % Wilson intervals (thesis Figure 16)
  scenario-2  urban-5x9, comm-off / comm-on (beta alone, the thesis' method) / comm-on-relays
              (beta and relay roles): link probability to the ground station per UAV and
              cumulative Fisher information at the ground station (thesis Figures 24, 25)
Each run is appended to DIR/runs.jsonl as it finishes; --resume completes an interrupted sweep.
DIR/results.csv, results.json, report.md and figures are written when the sweep finishes."""


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m missions.sweep", description=_DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return cmd_sweep(args)
    except KeyboardInterrupt:
        print("cotrack: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
