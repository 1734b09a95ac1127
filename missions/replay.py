"""Write a filter's record to CSV and re-run the filter from it (``cotrack replay DIR``).

A run directory holds, besides its summary and figures:

* ``estimator.json``: the filter's configuration, start time and road grid (or null);
* ``priors.csv``: every target's prior ``(t, id, x, P)``;
* ``bearings.csv``: every bearing the ground station fused (time, UAV,
  sensor position, azimuth, elevation, sigma, target);
* ``estimates.csv``: the posterior after each update at each bearing time.

Floats are written with 17 significant digits, so a replay reproduces the
recorded estimates to rounding (the test asks 1e-9).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from cotrack.config import EstimatorConfig
from cotrack.estimation import (Bearing, RoadGrid, TraceBearing, TraceInit, TraceStart, TraceUnfuse,
                                TrackEstimator, latest_updates, replay)
from cotrack.files import write_atomic
from missions.text import plural

__all__ = ["write_estimator_trace", "replay_dir", "replay_line"]

_BEARING_COLS = ["t", "uav_id", "p_n", "p_e", "p_d", "az", "el", "sigma", "target_id"]
_STATE_COLS = ["t", "target_id"] + [f"x{i}" for i in range(4)] + [f"P{i}{j}" for i in range(4) for j in range(4)]
# columns written as integers (ids); every other column is a float written by _g
_INT_COLS = frozenset({"uav_id", "target_id"})

_T = TypeVar("_T")


def _g(v: float) -> str:
    return repr(float(v))


def write_estimator_trace(est: TrackEstimator, out_dir: Path) -> None:
    """Write ``estimator.json``, ``priors.csv``, ``bearings.csv``, ``estimates.csv`` from ``est.trace``."""
    out_dir = Path(out_dir)
    records = list(est.trace or [])
    start = next((r for r in records if isinstance(r, TraceStart)), None)
    roads = start.roads if start else est.roads
    meta = {"t0": start.t0 if start else 0.0,
            "cfg": dataclasses.asdict(start.cfg if start else est.cfg),
            "roads": dataclasses.asdict(roads) if roads is not None else None}
    write_atomic(out_dir / "estimator.json", json.dumps(meta, indent=2) + "\n")
    unfused = {id(r.bearing) for r in records if isinstance(r, TraceUnfuse)}
    _write_csv(out_dir / "priors.csv", _STATE_COLS,
               ([_g(r.t), r.target_id, *map(_g, np.ravel(r.x)), *map(_g, np.ravel(r.P))]
                for r in records if isinstance(r, TraceInit)))
    _write_csv(out_dir / "bearings.csv", _BEARING_COLS,
               ([_g(b.t), b.uav_id, *map(_g, b.p_uav_ned), _g(b.az), _g(b.el), _g(b.sigma), b.target_id]
                for b in (r.bearing for r in records
                          if isinstance(r, TraceBearing) and id(r.bearing) not in unfused)))
    _write_csv(out_dir / "estimates.csv", _STATE_COLS,
               ([_g(t), tid, *map(_g, np.ravel(x)), *map(_g, np.ravel(P))]
                for (t, tid), (x, P) in sorted(latest_updates(records).items())))


def _write_csv(path: Path, header: list[str], rows: Iterable[list[Any]]) -> None:
    """One CSV file, whole (:func:`cotrack.files.write_atomic`)."""
    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)

    write_atomic(path, write)


def _parse_row(row: list[str], columns: list[str], where: str) -> list[Any]:
    """One CSV row as :func:`write_estimator_trace` writes it: ints in the id columns, finite floats elsewhere.

    Parameters
    ----------
    row : list of str
        The fields, as :func:`csv.reader` splits them.
    columns : list of str
        The file's header.
    where : str
        ``"<file>: line <n>"``, the start of any error message.

    Raises
    ------
    ValueError
        Wrong number of fields, or a field that is not an integer / a finite number.
    """
    if len(row) != len(columns):
        raise ValueError(f"{where}: expected {len(columns)} fields, got {len(row)}")
    values: list[Any] = []
    for name, text in zip(columns, row):
        is_int = name in _INT_COLS
        try:
            v = int(text) if is_int else float(text)
        except ValueError:
            v = math.nan
        # the writer never records a non-finite value (the filter refuses them), so one is damage
        if not math.isfinite(v):
            raise ValueError(f"{where}: {name}: expected {'an integer' if is_int else 'a finite number'}, "
                             f"got {text!r}")
        values.append(v)
    return values


def _read_csv(path: Path, columns: list[str]) -> list[tuple[int, list[Any]]]:
    """Every data row of a file of :func:`_write_csv`, parsed, with its line number.

    Raises
    ------
    ValueError
        Naming the file (and the line): not UTF-8, another header, a cut-short last line
        or a malformed row (:func:`_parse_row`).
    """
    try:
        with path.open(newline="") as f:
            text = f.read()
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc})") from None
    # _write_csv ends every row with a line break and writes the file whole, so a last
    # line without one was cut short: its last field may still parse, as a wrong number.
    if text and not text.endswith("\n"):
        last = text.count("\n") + 1
        raise ValueError(f"{path}: line {last}: incomplete (no line break at the end of the file: cut short?)")
    r = csv.reader(io.StringIO(text, newline=""))
    rows = []
    try:
        header = next(r, None)
        if header != columns:
            got = "an empty file" if header is None else repr(",".join(header))
            raise ValueError(f"{path}: line 1: expected the header {','.join(columns)!r}, got {got}")
        first = 2  # the line a row starts on (a quoted field could span lines)
        for row in r:
            rows.append((first, _parse_row(row, columns, f"{path}: line {first}")))
            first = r.line_num + 1
    except csv.Error as exc:
        raise ValueError(f"{path}: line {r.line_num}: {exc}") from None
    return rows


def _read_states(path: Path) -> list[tuple[int, float, int, np.ndarray, np.ndarray]]:
    """``(line, t, target_id, x, P)`` of each row of ``priors.csv`` or ``estimates.csv``."""
    return [(line, v[0], v[1], np.array(v[2:6]), np.array(v[6:22]).reshape(4, 4))
            for line, v in _read_csv(path, _STATE_COLS)]


def _json_value(value: Any, tp: Any, where: str) -> Any:
    """``value`` of a JSON object checked against the field type ``tp`` (floats also as JSON integers).

    Types other than float, int and bool are left to the dataclass.
    """
    if tp is bool:
        ok, kind = isinstance(value, bool), "true or false"
    elif tp is int:
        ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        kind = "a finite number"
    else:
        return value
    if not ok:
        raise ValueError(f"{where}: expected {kind}, got {json.dumps(value)[:60]}")
    return float(value) if tp is float else value


def _check_keys(data: Any, names: list[str], where: str, optional: Iterable[str] = ()) -> dict[str, Any]:
    """``data`` if it is a JSON object with the keys ``names`` and no other.

    The writer writes them all; a key in ``optional`` may be missing (a
    record written before that key existed: the reader takes its default).
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object, got {json.dumps(data)[:60]}")
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} (expected {', '.join(names)})")
    missing = [n for n in names if n not in data and n not in set(optional)]
    if missing:
        raise ValueError(f"{where}: missing key {missing[0]!r}")
    return data


def _dataclass_from_json(cls: type[_T], data: Any, where: str) -> _T:
    """The dataclass ``cls`` from the object :func:`dataclasses.asdict` wrote, every key checked.

    A field with a default may be missing (an older record): it takes the default, as the filter
    of that run had no such setting; the replay's comparison then says whether it still matches.
    """
    fields = dataclasses.fields(cls)
    names = [f.name for f in fields]
    hints = typing.get_type_hints(cls)
    _check_keys(data, names, where, optional=[f.name for f in fields if f.default is not dataclasses.MISSING
                                              or f.default_factory is not dataclasses.MISSING])
    kwargs = {n: _json_value(data[n], hints[n], f"{where}: {n}") for n in names if n in data}
    try:
        return cls(**kwargs)
    except ValueError as exc:  # a dataclass's own check (RoadGrid: the spacing divides the size)
        raise ValueError(f"{where}: {exc}") from None


def _read_start(path: Path) -> TraceStart:
    """The :class:`TraceStart` record ``estimator.json`` holds (``t0``, ``cfg``, ``roads``)."""
    try:
        meta = json.loads(path.read_bytes())
    except ValueError as exc:  # JSONDecodeError, or UnicodeDecodeError on bytes that are no text
        raise ValueError(f"{path}: bad JSON: {exc}") from None
    _check_keys(meta, ["t0", "cfg", "roads"], str(path), optional=["roads"])  # no roads: older records
    cfg = _dataclass_from_json(EstimatorConfig, meta["cfg"], f"{path}: cfg")
    roads = (None if meta.get("roads") is None
             else _dataclass_from_json(RoadGrid, meta["roads"], f"{path}: roads"))
    return TraceStart(_json_value(meta["t0"], float, f"{path}: t0"), cfg, roads)


def _read_priors(path: Path, cfg: EstimatorConfig) -> list[TraceInit]:
    """``priors.csv`` as :class:`TraceInit` records, each prior one the filter accepts."""
    inits = []
    seen: set[int] = set()
    for line, t, tid, x, P in _read_states(path):
        where = f"{path}: line {line}"
        if tid in seen:
            raise ValueError(f"{where}: target {tid} has a second prior")
        seen.add(tid)
        # The replay's add_target would refuse a prior that is not finite or not positive definite
        # without naming the file: the same check on a throwaway filter, here, names the line.
        try:
            TrackEstimator(cfg, t).add_target(tid, x, P, t)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        inits.append(TraceInit(t, tid, x, P))
    return inits


def replay_dir(run_dir: str | Path) -> dict[str, Any]:
    """Re-run the ground station's filter from a run directory's record.

    Every update is a posterior at a ``(t, target)``; the record's
    (``estimates.csv``) and the replay's are paired by that key. An update on
    one side only is missing on the other: a record cut short (``estimates.csv``
    or ``bearings.csv`` truncated at a line) reproduces the updates it still
    holds, so without these counts it would read as reproduced.

    Returns
    -------
    dict
        ``bearings``; ``updates`` (the pairs compared); ``missing_in_replay``
        (recorded updates the replay did not make); ``missing_in_record``
        (updates of the replay that ``estimates.csv`` lacks); ``missing``
        (their sum); ``max_abs_diff_x`` and ``max_abs_diff_P`` over the
        pairs; ``match``: nothing missing on either side, both differences
        below 1e-9.

    Raises
    ------
    FileNotFoundError, ValueError
        When the directory lacks the record or a file is malformed: one line naming the file
        (and the line of a CSV file) and what is wrong.
    """
    d = Path(run_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: {'not a folder' if d.exists() else 'no such folder'} (replay reads the "
                                f"output directory of `cotrack run` or `cotrack sitl`)")
    for name in ("estimator.json", "priors.csv", "bearings.csv", "estimates.csv"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing ({_why_no_record(d)})")
    start = _read_start(d / "estimator.json")
    cfg = start.cfg
    records: list[Any] = [start, *_read_priors(d / "priors.csv", cfg)]
    n_b = 0
    for _, (t, uav, pn, pe, pd, az, el, sig, tid) in _read_csv(d / "bearings.csv", _BEARING_COLS):
        records.append(TraceBearing(Bearing(t, uav, np.array([pn, pe, pd]), az, el, sig, tid)))
        n_b += 1
    rebuilt = latest_updates(replay(records, cfg).trace)
    recorded = _read_states(d / "estimates.csv")
    dx = dP = 0.0
    compared: set[tuple[float, int]] = set()
    in_record = 0
    for _, t, tid, x, P in recorded:
        key = (round(t, 6), tid)  # latest_updates' key
        got = rebuilt.get(key)
        if got is None:
            in_record += 1
            continue
        compared.add(key)
        dx = max(dx, float(np.max(np.abs(got[0] - x))))
        dP = max(dP, float(np.max(np.abs(got[1] - P))))
    in_replay = len(rebuilt.keys() - compared)
    return {"bearings": n_b, "updates": len(recorded) - in_record,
            "missing_in_replay": in_record, "missing_in_record": in_replay, "missing": in_record + in_replay,
            "max_abs_diff_x": dx, "max_abs_diff_P": dP,
            "match": in_record == 0 and in_replay == 0 and dx < 1e-9 and dP < 1e-9}


def _why_no_record(d: Path) -> str:
    """Why ``d`` has no filter record, as far as its ``summary.json`` tells."""
    try:
        summary = json.loads((d / "summary.json").read_bytes())
    except (OSError, ValueError):
        summary = None
    sitl = summary.get("sitl") if isinstance(summary, dict) else None
    if isinstance(sitl, dict) and sitl.get("complete") is False:
        # the gcs writes the record as it stops; a SITL run stopped before that has the station's journal
        return (f"{d} is a SITL run stopped before the ground station wrote its filter record "
                f"(summary.json: sitl.complete false); {d / 'station_journal.csv'} holds what the station had")
    return f"is {d} the output directory of `cotrack run` or `cotrack sitl`?"


def replay_line(run_dir: str | Path, result: dict[str, Any]) -> str:
    """The one-line verdict ``cotrack replay`` prints for :func:`replay_dir`'s ``result``.

    ``reproduced`` only when ``result["match"]``; otherwise ``DIFFERS``, with
    the updates missing on each side when there are any (the differences
    alone, over the pairs compared, may be zero).
    """
    verdict = "reproduced" if result["match"] else "DIFFERS"
    text = (f"{run_dir}: {result['bearings']} bearings, {result['updates']} updates {verdict} "
            f"(max |dx| {result['max_abs_diff_x']:.2e}, max |dP| {result['max_abs_diff_P']:.2e})")
    gaps = []
    if result["missing_in_replay"]:
        gaps.append(f"{plural(result['missing_in_replay'], 'update')} of estimates.csv missing from the replay "
                    f"(bearings.csv cut short?)")
    if result["missing_in_record"]:
        gaps.append(f"{plural(result['missing_in_record'], 'update')} of the replay missing from estimates.csv "
                    f"(cut short?)")
    return "; ".join([text, *gaps])
