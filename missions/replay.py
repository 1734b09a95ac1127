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
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from cotrack.config import EstimatorConfig
from cotrack.estimation import (Bearing, RoadGrid, TraceBearing, TraceInit, TraceStart, TraceUnfuse,
                                TrackEstimator, latest_updates, replay)
from cotrack.files import write_atomic

__all__ = ["write_estimator_trace", "replay_dir"]

_BEARING_COLS = ["t", "uav_id", "p_n", "p_e", "p_d", "az", "el", "sigma", "target_id"]
_STATE_COLS = ["t", "target_id"] + [f"x{i}" for i in range(4)] + [f"P{i}{j}" for i in range(4) for j in range(4)]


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


def _read_states(path: Path) -> list[tuple[float, int, np.ndarray, np.ndarray]]:
    rows = []
    with path.open(newline="") as f:
        r = csv.reader(f)
        header = next(r)
        if header != _STATE_COLS:
            raise ValueError(f"{path}: unexpected columns")
        for row in r:
            vals = [float(v) for v in row]
            rows.append((vals[0], int(vals[1]), np.array(vals[2:6]), np.array(vals[6:22]).reshape(4, 4)))
    return rows


def replay_dir(run_dir: str | Path) -> dict[str, Any]:
    """Re-run the ground station's filter from a run directory's record.

    Returns
    -------
    dict
        ``bearings``, ``updates`` (compared), ``max_abs_diff_x``,
        ``max_abs_diff_P`` and ``match`` (both below 1e-9).

    Raises
    ------
    FileNotFoundError, ValueError
        When the directory lacks the record or a file is malformed.
    """
    d = Path(run_dir)
    for name in ("estimator.json", "priors.csv", "bearings.csv", "estimates.csv"):
        if not (d / name).is_file():
            raise FileNotFoundError(f"{d / name}: missing (is {d} the output directory of `cotrack run`?)")
    meta = json.loads((d / "estimator.json").read_text())
    cfg = EstimatorConfig(**meta["cfg"])
    roads = RoadGrid(**meta["roads"]) if meta.get("roads") else None
    records: list[Any] = [TraceStart(float(meta["t0"]), cfg, roads)]
    records += [TraceInit(t, tid, x, P) for t, tid, x, P in _read_states(d / "priors.csv")]
    n_b = 0
    with (d / "bearings.csv").open(newline="") as f:
        r = csv.reader(f)
        if next(r) != _BEARING_COLS:
            raise ValueError(f"{d / 'bearings.csv'}: unexpected columns")
        for row in r:
            t, uav, pn, pe, pd, az, el, sig, tid = row
            b = Bearing(float(t), int(uav), np.array([float(pn), float(pe), float(pd)]), float(az), float(el),
                        float(sig), int(tid))
            records.append(TraceBearing(b))
            n_b += 1
    rebuilt = latest_updates(replay(records, cfg).trace)
    recorded = _read_states(d / "estimates.csv")
    dx = dP = 0.0
    missing = 0
    for t, tid, x, P in recorded:
        got = rebuilt.get((round(t, 6), tid))
        if got is None:
            missing += 1
            continue
        dx = max(dx, float(np.max(np.abs(got[0] - x))))
        dP = max(dP, float(np.max(np.abs(got[1] - P))))
    return {"bearings": n_b, "updates": len(recorded) - missing, "missing": missing,
            "max_abs_diff_x": dx, "max_abs_diff_P": dP,
            "match": missing == 0 and dx < 1e-9 and dP < 1e-9}
