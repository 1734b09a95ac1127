"""Outputs of a finished sweep: results table (CSV, JSON), figures (PNG) and ``report.md``.

Figures use a matplotlib :class:`~matplotlib.figure.Figure` on an Agg canvas
(never pyplot, never a user's backend):

* ``fig16_success_rate.png``: mission success rate against sensing range
  with 95 % Wilson error bars, J1 against J1 + J2 (thesis Figure 16);
* ``fig24_link_probability.png``: per-UAV time-averaged probability of
  successful transmission to the ground station, mean over environments
  with standard-deviation error bars, communication awareness off against
  on (thesis Figure 24);
* ``fig25_fim.png``: cumulative trace of the position Fisher information at
  the ground station over time, mean and 10-90 % band over environments,
  off against on (thesis Figure 25, which shows a single environment).

``report.md`` puts the table beside the thesis' reported numbers
(:data:`THESIS`), with the mission length and the success definition.
Every file is written to a temporary name and renamed, so a reader never
sees half a table.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cotrack.files import write_atomic
from missions.environment import environment_line
from missions.figures import new_figure, save_png
from missions.text import plural

__all__ = ["THESIS", "CSV_COLUMNS", "results_csv", "plot_success_rate", "link_legend_label",
           "plot_link_probability", "plot_fim", "report_markdown", "write_outputs", "figure_file"]

#: What the thesis reports (J. Oh, 2021): section 5.1 / Figure 16 and section 5.2 / Figures 24-25, conclusion.
THESIS: dict[str, Any] = {
    "scenario-1": {"runs": 70, "sensing_range_m": [150, 200, 250, 300],
                   "improvement": "J1 + J2 succeeds 30-40 % more often than J1 alone (Figure 16; conclusion); "
                                  "J1 alone falls steeply as the sensing range shrinks",
                   "improvement_points": (30.0, 40.0),
                   # the issue's two numbers to reach (its statement of the thesis' Figure 16)
                   "target_gap_range_m": 150.0, "target_gap_points": 30.0,
                   "target_rate_from_m": 200.0, "target_rate": 0.90},
    "scenario-2": {"runs": 70,
                   "off_mean": 0.55, "off_std": 0.15,
                   "on_gain_points": 30.0,
                   "summary": "without communication awareness about 55 % mean link probability with a standard "
                              "deviation of about 15 %; with it about 30 points higher and a much smaller spread "
                              "(Figure 24); cumulative Fisher information at the ground station higher with it "
                              "(Figure 25, one environment shown)"},
}

CSV_COLUMNS = ["sweep", "case", "sensing_range_m", "objective", "comm_aware", "relays_max", "runs", "errors",
               "successes",
               "success_rate", "success_ci_low", "success_ci_high", "agents_success_rate",
               "link_probability_mean", "link_probability_std", "fim_trace_cumulative_mean",
               "fim_trace_cumulative_std"]

# The thesis' colours: red J1 / comm-aware, blue J1 + J2 / not comm-aware; green the relay roles (ours).
_COLOUR = {"j1": "tab:red", "j1+j2": "tab:blue", "comm-off": "tab:blue", "comm-on": "tab:red",
           "comm-on-relays": "tab:green"}


def _comm_kind(c: dict[str, Any]) -> str:
    """A case's communication setting from its parameters: ``off``, ``on`` (beta only, the thesis) or ``relays``."""
    if not c["comm_aware"]:
        return "off"
    return "relays" if c.get("relays_max") else "on"


#: How the report and figures name each communication setting: in prose, and in the case table.
_COMM_LABELS = {"off": "comm-aware off", "on": "comm-aware on, beta only (thesis)",
                "relays": "comm-aware on, with relays"}
_COMM_CELLS = {"off": "off", "on": "on", "relays": "on, relays"}


def _s2_label(c: dict[str, Any]) -> str:
    """Scenario II's case as the report and figures name it, from its parameters."""
    return _COMM_LABELS[_comm_kind(c)]


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.10g}"
    return str(v)


def _uav_ids(table: dict[str, Any]) -> list[str]:
    return sorted({u for c in table["cases"] for u in c["link_probability_per_uav"]}, key=int)


def results_csv(table: dict[str, Any]) -> str:
    """One row per case: parameters, runs, successes, rate, Wilson CI, link probability, FIM; per-UAV link columns."""
    uavs = _uav_ids(table)
    cols = CSV_COLUMNS + [f"link_probability_uav{u}_{k}" for u in uavs for k in ("mean", "std")]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for c in table["cases"]:
        row = {**c, "sweep": table["sweep"], "success_ci_low": c["success_ci"][0],
               "success_ci_high": c["success_ci"][1]}
        for u in uavs:
            pu = c["link_probability_per_uav"].get(u, {})
            row[f"link_probability_uav{u}_mean"] = pu.get("mean")
            row[f"link_probability_uav{u}_std"] = pu.get("std")
        w.writerow([_fmt(row.get(k)) for k in cols])
    return buf.getvalue()


# ------------------------------------------------------------------ figures


#: The report's figures, inches.
_SIZE = (6.4, 4.4)


def _nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def plot_success_rate(path: Path, table: dict[str, Any]) -> Path:
    """Success rate [%] against sensing range with 95 % Wilson error bars, one line per objective (Figure 16)."""
    fig = new_figure(*_SIZE)
    ax = fig.add_subplot(1, 1, 1)
    objectives = [o for o in ("j1", "j1+j2") if any(c["objective"] == o for c in table["cases"])]
    for j, obj in enumerate(objectives):
        cs = sorted((c for c in table["cases"] if c["objective"] == obj), key=lambda c: c["sensing_range_m"])
        x = np.array([c["sensing_range_m"] for c in cs]) + (j - 0.5) * 8.0  # side by side, bars readable
        y = np.array([_nan(c["success_rate"]) for c in cs]) * 100
        lo = np.array([_nan(c["success_ci"][0]) for c in cs]) * 100
        hi = np.array([_nan(c["success_ci"][1]) for c in cs]) * 100
        label = {"j1": "$J_1$", "j1+j2": "$J_1 + J_2$ (proposed)"}[obj]
        # J1 open squares, J1 + J2 filled dots: equal rates stay two markers (QA: J1 was hidden behind J1 + J2)
        ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="s" if obj == "j1" else "o", capsize=4, color=_COLOUR[obj],
                    mfc="white" if obj == "j1" else _COLOUR[obj], label=label)
    ax.set_xlabel("sensing range [m]")
    ax.set_ylabel("mission success rate [%]")
    ax.set_ylim(-2, 102)
    ranges = sorted({c["sensing_range_m"] for c in table["cases"]})
    ax.set_xticks(ranges)
    ax.set_xlim(ranges[0] - 30.0, ranges[-1] + 30.0)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{table['sweep']}: {plural(table['runs_per_case'], 'environment')} per point, "
                 f"95 % Wilson intervals", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    return save_png(fig, path)


def link_legend_label(c: dict[str, Any]) -> str:
    """Figure 24's legend entry of a case: its setting, the mean link probability and its std over environments.

    A std the table holds as None (fewer than two runs, see
    :func:`missions.stats.mean_std`) reads ``n/a``, as in ``report.md``'s
    table, not 0.00: one environment measures no spread.
    """
    overall = (f"mean {c['link_probability_mean']:.2f}, std {_num(c['link_probability_std'], '.2f')}"
               if c["link_probability_mean"] is not None else "no data")
    return f"{_s2_label(c)} ({overall})"


def plot_link_probability(path: Path, table: dict[str, Any]) -> Path:
    """Per-UAV mean link probability to the ground station with std error bars, comm-aware off / on (Figure 24).

    A UAV whose std is undefined (fewer than two environments) gets no error
    bar rather than a zero-length one, which would read as no spread.
    """
    fig = new_figure(*_SIZE)
    ax = fig.add_subplot(1, 1, 1)
    uavs = _uav_ids(table)
    x = np.arange(1, len(uavs) + 1, dtype=float)
    n = len(table["cases"])
    for i, c in enumerate(table["cases"]):
        m = np.array([_nan(c["link_probability_per_uav"].get(u, {}).get("mean")) for u in uavs])
        s = np.array([_nan(c["link_probability_per_uav"].get(u, {}).get("std")) for u in uavs])
        dx = 0.08 * (i - 0.5 * (n - 1))
        # NaN entries of yerr draw no bar (and no caps); with none defined, no error bars at all.
        ax.errorbar(x + dx, m, yerr=s if np.any(np.isfinite(s)) else None, marker="o", capsize=4,
                    color=_COLOUR.get(c["case"]), label=link_legend_label(c))
    ax.set_xticks(x)
    ax.set_xticklabels([f"UAV {u}" for u in uavs])
    ax.set_ylabel("time-averaged P(successful transmission to GS)")
    ax.set_ylim(0, 1.05)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{table['sweep']}: mean and std over {plural(table['runs_per_case'], 'environment')}",
                 fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    return save_png(fig, path)


def plot_fim(path: Path, table: dict[str, Any]) -> Path:
    """Cumulative FIM trace at the ground station: mean and 10-90 % band per case (Figure 25)."""
    fig = new_figure(*_SIZE)
    ax = fig.add_subplot(1, 1, 1)
    drawn = 0
    for c in table["cases"]:
        series = c.get("fim_trace_series")
        if not series or not series.get("t"):
            continue
        drawn += 1
        colour = _COLOUR.get(c["case"])
        t = np.array(series["t"], dtype=float)
        mean = np.array([_nan(v) for v in series["mean"]])
        lo = np.array([_nan(v) for v in series["p10"]])
        hi = np.array([_nan(v) for v in series["p90"]])
        band = int(c.get("runs") or 0) >= 2  # one environment has no spread: no band, and the legend says so
        if band:
            ax.fill_between(t, lo, hi, color=colour, alpha=0.15, linewidth=0)
        ax.plot(t, mean, color=colour,
                label=f"{_s2_label(c)}: " + ("mean, 10-90 % band" if band else "one environment, no band"))
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"cumulative $\sum$ trace of position FIM [1/m$^2$]")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{table['sweep']}: ground station, {plural(table['runs_per_case'], 'environment')}",
                 fontsize=9)
    if drawn:
        ax.legend(loc="upper left", fontsize=8)
    else:  # say why the axes are empty rather than leave a blank figure
        ax.text(0.5, 0.5, "no series: no run reached the end of a control period\n"
                          "(the missions are shorter than planner.period_s, or none completed)",
                ha="center", va="center", transform=ax.transAxes, fontsize=9)
    return save_png(fig, path)


_PLOTS = {"success": ("fig16_success_rate.png", plot_success_rate),
          "links": ("fig24_link_probability.png", plot_link_probability),
          "fim": ("fig25_fim.png", plot_fim)}


def figure_file(key: str) -> str:
    """The file name of a report figure (``"success"``, ``"links"``, ``"fim"``)."""
    return _PLOTS[key][0]


# ------------------------------------------------------------------ report.md


def _pct(v: Any, digits: int = 1) -> str:
    return "n/a" if v is None else f"{100 * v:.{digits}f} %"


def _num(v: Any, fmt: str = ".3g") -> str:
    return "n/a" if v is None else format(v, fmt)


def _case_table(table: dict[str, Any]) -> list[str]:
    lines = ["| case | sensing range [m] | objective | comm-aware | runs | errors | successes | success rate "
             "| 95 % CI | link p mean | link p std | cum. FIM mean [1/m^2] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in table["cases"]:
        ci = c["success_ci"]
        ci_s = "n/a" if ci[0] is None else f"{100 * ci[0]:.1f}-{100 * ci[1]:.1f} %"
        lines.append(f"| {c['case']} | {c['sensing_range_m']:g} | {c['objective']} | "
                     f"{_COMM_CELLS[_comm_kind(c)]} | {c['runs']} | {c['errors']} | {c['successes']} | "
                     f"{_pct(c['success_rate'])} | {ci_s} | {_num(c['link_probability_mean'], '.3f')} | "
                     f"{_num(c['link_probability_std'], '.3f')} | {_num(c['fim_trace_cumulative_mean'], '.4g')} |")
    return lines


def _scenario_1_section(table: dict[str, Any]) -> list[str]:
    th = THESIS["scenario-1"]
    lines = ["## Against the thesis (Figure 16)", "",
             f"Thesis ({th['runs']} environments per point): {th['improvement']}.", "",
             "Paired on the same environments (exact McNemar test on the discordant environments):", "",
             "| sensing range [m] | J1 | J1 + J2 | difference [points] | relative | J1 only / J1+J2 only "
             "| McNemar p | thesis |", "|---|---|---|---|---|---|---|---|"]
    lo, hi = th["improvement_points"]
    gap_at = th["target_gap_range_m"]
    for c in table["comparisons"]:
        rel = "n/a" if c["relative_percent"] is None else f"{c['relative_percent']:+.0f} %"
        diff = "n/a" if c["difference_points"] is None else f"{c['difference_points']:+.1f}"
        # The thesis gives its 30-40 where J1 alone falls (the short range), not at every range.
        thesis = f"+{lo:g} to +{hi:g}" if c["sensing_range_m"] == gap_at else ""
        lines.append(f"| {c['sensing_range_m']:g} | {_pct(c['baseline_rate'])} | {_pct(c['treatment_rate'])} | "
                     f"{diff} | {rel} | {c['only_baseline']} / {c['only_treatment']} | "
                     f"{_num(c['mcnemar_p'], '.3g')} | {thesis} |")
    diffs = [c["difference_points"] for c in table["comparisons"] if c["difference_points"] is not None]
    if diffs:
        lines += ["", f"Here J1 + J2 changes the success rate by {min(diffs):+.1f} to {max(diffs):+.1f} points "
                      f"across sensing ranges (the thesis' \"30-40 %\" read as percentage points; the relative "
                      f"change is listed too)."]
    lines += ["", "The numbers to reach:", ""] + _scenario_1_targets(table, th)
    return lines


def _scenario_1_targets(table: dict[str, Any], th: dict[str, Any]) -> list[str]:
    """Whether the sweep reaches the two Scenario I numbers (J1 + J2's gap at 150 m, its rate from 200 m)."""
    gap = next((c for c in table["comparisons"] if c["sensing_range_m"] == th["target_gap_range_m"]), None)
    out = []
    if gap is None or gap["difference_points"] is None:
        out.append(f"* J1 + J2 at least {th['target_gap_points']:g} points above J1 at "
                   f"{th['target_gap_range_m']:g} m: not measured (no such pair of cases in this sweep).")
    else:
        ok = gap["difference_points"] >= th["target_gap_points"]
        out.append(f"* J1 + J2 at least {th['target_gap_points']:g} points above J1 at {th['target_gap_range_m']:g} "
                   f"m: {gap['difference_points']:+.1f} points, {'reached' if ok else 'not reached'}.")
    far = [c for c in table["cases"] if c["objective"] == "j1+j2" and c["sensing_range_m"] >= th["target_rate_from_m"]
           and c["success_rate"] is not None]
    if not far:
        out.append(f"* J1 + J2 success at least {_pct(th['target_rate'])} from {th['target_rate_from_m']:g} m: "
                   "not measured (no such case in this sweep).")
    else:
        ok = all(c["success_rate"] >= th["target_rate"] for c in far)
        rates = ", ".join(f"{_pct(c['success_rate'])} at {c['sensing_range_m']:g} m" for c in far)
        out.append(f"* J1 + J2 success at least {_pct(th['target_rate'])} from {th['target_rate_from_m']:g} m: "
                   f"{rates}, {'reached' if ok else 'not reached'}.")
    return out


def _scenario_2_section(table: dict[str, Any]) -> list[str]:
    th = THESIS["scenario-2"]
    cases = table["cases"]
    lines = ["## Against the thesis (Figures 24, 25)", "", f"Thesis ({th['runs']} environments): {th['summary']}.",
             "", "`comm-on` is the thesis' method (beta of eq 47 in J1, over the planning horizon); "
                 "`comm-on-relays` adds the relay roles of `uav_agent.relays` (spare UAVs fly to relay points "
                 "chosen for the trackers' links; not in the thesis).", "",
             "| quantity | " + " | ".join(f"{_s2_label(c)} (`{c['case']}`)" for c in cases) + " | thesis off | thesis on |",
             "|---|" + "---|" * (len(cases) + 2)]

    def row(name: str, cells: list[str], thesis: list[str]) -> str:
        return f"| {name} | " + " | ".join(cells + thesis) + " |"

    on_mean = th["off_mean"] + th["on_gain_points"] / 100
    lines += [row("mean link probability (average over UAVs)", [_pct(c["link_probability_mean"]) for c in cases],
                  [_pct(th["off_mean"], 0), f"about {_pct(on_mean, 0)}"]),
              row("std over environments", [_pct(c["link_probability_std"]) for c in cases],
                  [_pct(th["off_std"], 0), "much smaller"]),
              row("final cumulative FIM trace [1/m^2]", [_num(c["fim_trace_cumulative_mean"], ".4g") for c in cases],
                  ["lower", "higher"]),
              row("success rate", [_pct(c["success_rate"]) for c in cases], ["", ""])]
    lines.append("")
    for c in table["comparisons"]:
        ci = c["link_probability_difference_ci"]
        fci = c["fim_difference_ci"]
        d = c["link_probability_difference"]
        lines.append(f"* Paired over {plural(c['pairs'], 'environment')}, `{c['treatment']}` - "
                     f"`{c['baseline']}`: link probability {'n/a' if d is None else f'{100 * d:+.1f}'} points "
                     f"(95 % t-interval "
                     f"{'n/a' if ci[0] is None else f'{100 * ci[0]:+.1f} to {100 * ci[1]:+.1f}'}); cumulative FIM "
                     f"{_num(c['fim_difference'], '.4g')} "
                     f"({'n/a' if fci[0] is None else f'{fci[0]:.4g} to {fci[1]:.4g}'}), higher with "
                     f"`{c['treatment']}` in {c['fim_higher_with_treatment']} of "
                     f"{plural(c['pairs'], 'environment')}.")
    lines += ["", "Figure 25 here shows the mean and the 10-90 % band over all environments (the thesis shows one); "
                  "its series is read from each run's trace "
                  "(`missions.sweep.fim_series_from_run`, the station's own running sums)."]
    lines += ["", "Per UAV (mean +- std over environments):", "",
              "| UAV | " + " | ".join(f"`{c['case']}`" for c in cases) + " |", "|---|" + "---|" * len(cases)]
    for u in _uav_ids(table):
        cells = []
        for c in cases:
            pu = c["link_probability_per_uav"].get(u, {})
            cells.append("n/a" if pu.get("mean") is None else f"{pu['mean']:.3f} +- {_num(pu.get('std'), '.3f')}")
        lines.append(f"| {u} | " + " | ".join(cells) + " |")
    return lines


def report_markdown(table: dict[str, Any], figures: Sequence[str] = ()) -> str:
    """``report.md``: setup, the results table, the thesis side by side, errors, figures."""
    n = table["runs_per_case"]
    # runs read from runs.jsonl rather than run by this invocation (a resumed sweep)
    earlier = sum(c["runs"] + c["errors"] for c in table["cases"]) - int(table.get("missions_run") or 0)
    lines = [f"# Sweep {table['sweep']}", "", table["title"] + ".", "",
             f"* Preset `{table['preset']}`; {plural(n, 'random environment')} per case "
             f"(`mission.seed` = 0..{n - 1}), the same {'environment' if n == 1 else 'environments'} in every "
             f"case (paired).",
             f"* Mission length: {table['duration_s']:g} s simulated.",
             f"* Success: the ground station's uncertainty of every target stays at or below "
             f"`mission.failure_uncertainty_m` = {table['failure_uncertainty_m']:g} m for the whole mission; "
             f"uncertainty = {table['uncertainty_definition'] or 'n/a'}.",
             "* Success-rate intervals: 95 % Wilson score intervals; standard deviations are over environments "
             "(ddof = 1).",
             f"* Ran on {table.get('executor', 'n/a')}: {plural(table.get('missions_run', 0), 'mission')} in "
             f"{table.get('wall_s', 0):.1f} s"
             + (f", {table['runs_per_min_per_worker']:.2f} runs per minute per worker"
                if table.get("runs_per_min_per_worker") else "")
             + (f"; the other {plural(earlier, 'run')} {'was' if earlier == 1 else 'were'} completed by earlier "
                f"invocations (`--resume`) and read from runs.jsonl" if earlier > 0 else "") + ".",
             *([f"* Numerical environment: {environment_line(table['environment'])}. Rows repeat bit for bit "
                f"on the same BLAS kernels; elsewhere a last-bit difference can change a chaotic mission's "
                f"path, so compare other machines' sweeps statistically."] if table.get("environment") else []),
             "", "## Results", "", *_case_table(table), ""]
    if table["sweep"] == "scenario-1":
        lines += _scenario_1_section(table)
    elif table["sweep"] == "scenario-2":
        lines += _scenario_2_section(table)
    errs = [(c["case"], e) for c in table["cases"] for e in c["error_messages"]]
    lines += ["", "## Errors", ""]
    lines += [f"* {case} seed {e['seed']}: `{e['error']}`" for case, e in errs] if errs else \
        ["None: every mission ran to its end."]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: str | Path, table: dict[str, Any], figures: Sequence[str] = ()) -> list[Path]:
    """Write ``results.csv``, ``results.json``, the figures named in ``figures`` and ``report.md`` (last).

    Parameters
    ----------
    figures : sequence of {"success", "links", "fim"}
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_atomic(out / "results.csv", results_csv(table)),
               write_atomic(out / "results.json", json.dumps(table, indent=2) + "\n")]
    names = []
    for key in figures:
        fname, fn = _PLOTS[key]
        written.append(fn(out / fname, table))
        names.append(fname)
    written.append(write_atomic(out / "report.md", report_markdown(table, names)))
    return written
