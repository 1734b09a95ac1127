"""Tests of the Monte Carlo sweeps (missions/sweep.py, missions/executors.py, missions/report.py).

Real missions, kept very short (10 s simulated, 2 environments, a subset
of cases): the machinery is what is under test, not the thesis' numbers.
"""

from __future__ import annotations

import argparse
import functools
import gc
import importlib.metadata
import json
import multiprocessing
import os
import socket
import threading
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cotrack import worldgen
from cotrack.config import load_scenario, scenario_to_dict
from missions import sweep
from missions.executors import DaskExecutor, ExecutorBroken, LocalExecutor, Outcome, SweepExecutor
from missions.runner import run_mission

DURATION = 10.0
RUNS = 2
CASES_1 = ["range150-j1", "range150-j1+j2"]
#: Keys that depend on the machine, the executor or the directory, not on the missions.
MACHINE_KEYS = {"wall_s", "workers", "executor", "missions_run", "runs_per_min_per_worker",
                "mission_wall_s_median", "out_dir", "files", "environment"}
REPO = Path(__file__).resolve().parents[1]


def comparable(table: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in table.items() if k not in MACHINE_KEYS}


def rows_without_wall(path: Path) -> list[dict[str, Any]]:
    rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in sweep.read_rows(path)]
    return sorted(rows, key=lambda r: (r["case"], r["seed"]))


@pytest.fixture(scope="module")
def pool() -> Iterator[LocalExecutor]:
    """One 2-process pool for the module's sweeps (worker start-up is most of a short sweep's time)."""
    with LocalExecutor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, pool: LocalExecutor) -> dict[str, Any]:
    """An uninterrupted local sweep on 2 workers: the table every other execution must reproduce."""
    out = tmp_path_factory.mktemp("ref")
    table = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=pool, out=out, cases=CASES_1,
                            figures=True)
    return {"table": table, "out": out}


# ------------------------------------------------------------------ test doubles (tests only)


class ReversedSerialExecutor(SweepExecutor):
    """In-process executor that completes items in *reverse* submission order."""

    kind = "serial-test"

    @property
    def workers(self) -> int:
        return 1

    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        for i in reversed(range(len(items))):
            yield Outcome(i, value=fn(items[i]))

    def cancel(self) -> None:
        pass

    def close(self) -> None:
        pass


def failing_on_seed_1(scenario: Any, out_dir: Any, **kw: Any) -> dict[str, Any]:
    """The real runner, except environment 1 of the J1 case raises."""
    if scenario.mission.seed == 1 and scenario.planner.objective == "j1":
        raise RuntimeError("simulated core failure at seed 1")
    return run_mission(scenario, out_dir, **kw)


def quick_summary(scenario: Any, out_dir: Any, **kw: Any) -> dict[str, Any]:
    """A stand-in for a Scenario I mission (the sweep's machinery is under test, not the missions):
    a fixed summary by seed, and a ``summary.json`` where it is given a folder."""
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "summary.json").write_text(json.dumps({"seed": scenario.mission.seed}))
    return {"success": scenario.mission.seed % 2 == 0, "link_probability": {"1": 1.0, "2": 1.0},
            "fim_trace_cumulative": 1.0 + scenario.mission.seed, "sim_s": scenario.mission.duration_s}


def dies_at_seed_1(scenario: Any, out_dir: Any, **kw: Any) -> dict[str, Any]:
    """:func:`quick_summary`, except that environment 1 kills its worker process (SIGKILL, as the OOM killer)."""
    if scenario.mission.seed == 1:
        if multiprocessing.parent_process() is None:  # never the test process itself
            raise RuntimeError("dies_at_seed_1 runs in a pool worker only")
        os.kill(os.getpid(), signal.SIGKILL)
    return quick_summary(scenario, out_dir, **kw)


class OtherCwdExecutor(ReversedSerialExecutor):
    """In-process executor whose "worker" runs in another working directory, as a Dask worker does."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd

    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        here = os.getcwd()
        for i, item in enumerate(items):
            os.chdir(self.cwd)
            try:
                value = fn(item)
            finally:
                os.chdir(here)
            yield Outcome(i, value=value)


def quick_sweep(monkeypatch: pytest.MonkeyPatch, **fixed: Any) -> None:
    """Make ``cotrack sweep`` (:func:`sweep.cmd_sweep`) run :func:`quick_summary` missions in-process."""
    fixed = {"executor": ReversedSerialExecutor(), "runner": quick_summary, **fixed}
    monkeypatch.setattr(sweep, "run_sweep", functools.partial(sweep.run_sweep, **fixed))


def _descendants(pid: int) -> set[int]:
    """Every live process under ``pid`` (from /proc: children's children included)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:  # gone meanwhile
                continue
            if fields[0] != "Z":
                parents[int(d.name)] = int(fields[1])
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p and c not in out]
        out.update(kids)
        todo.extend(kids)
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # gone meanwhile
        return b""


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie no parent reaps does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ------------------------------------------------------------------ planning and aggregation


def test_plan_is_paired_and_seed_major() -> None:
    tasks = sweep.plan_sweep("scenario-1", runs=3, duration=DURATION)
    assert len(tasks) == 3 * 8
    assert [t.seed for t in tasks] == [i for i in range(3) for _ in range(8)]
    assert len({t.key for t in tasks}) == len(tasks)
    by_seed: dict[int, list[sweep.RunTask]] = {}
    for t in tasks:
        by_seed.setdefault(t.seed, []).append(t)
    for seed, ts in by_seed.items():
        base = scenario_to_dict(ts[0].scenario)
        for t in ts[1:]:
            d = scenario_to_dict(t.scenario)
            changed = {f"{table}.{k}" for table in d if isinstance(d[table], dict)
                       for k in d[table] if d[table][k] != base[table][k]}
            assert changed <= {"camera.range_m", "planner.objective"}
        # The same environment in every case: map, targets and starts from mission.seed alone.
        a = worldgen.initial_conditions(ts[0].scenario)
        b = worldgen.initial_conditions(ts[-1].scenario)
        np.testing.assert_array_equal(a.city.buildings, b.city.buildings)
        np.testing.assert_array_equal(a.targets.pos, b.targets.pos)
        np.testing.assert_array_equal(a.uavs.n, b.uavs.n)
    env0 = worldgen.initial_conditions(by_seed[0][0].scenario)
    env1 = worldgen.initial_conditions(by_seed[1][0].scenario)
    assert not np.array_equal(env0.targets.pos, env1.targets.pos)


def test_scenario_2_cases() -> None:
    tasks = sweep.plan_sweep("scenario-2", runs=2)
    # off, the thesis' beta alone, and beta with the relay roles; seed-major, so each seed's three are adjacent
    assert [(t.case_id, t.scenario.planner.comm_aware, t.scenario.planner.relays_max) for t in tasks[:3]] == [
        ("comm-off", False, 2), ("comm-on", True, 0), ("comm-on-relays", True, 2)]
    assert {t.seed for t in tasks[:3]} == {0}
    s = tasks[0].scenario
    assert (s.uavs.count, s.targets.count, s.channel.lossless) == (5, 9, False)
    assert all(t.fim_series for t in tasks)


def test_aggregate_independent_of_row_order(reference: dict[str, Any]) -> None:
    rows = sweep.read_rows(reference["out"] / sweep.RUNS_FILE)
    rng = np.random.default_rng(7)
    a = sweep.aggregate("scenario-1", rows, RUNS, DURATION, cases=CASES_1)
    for _ in range(3):
        shuffled = [rows[i] for i in rng.permutation(len(rows))]
        assert sweep.aggregate("scenario-1", shuffled, RUNS, DURATION, cases=CASES_1) == a
    assert comparable(reference["table"]) == {**comparable(reference["table"]), **a}


def _synthetic_row(case: str, seed: int, link: dict[str, float], fim: float) -> dict[str, Any]:
    """A completed Scenario II row as :func:`sweep.run_one` writes it (no mission run)."""
    return {"case": case, "seed": seed, "ok": True, "success": True, "failure_time_s": None,
            "agents_success": True, "link_probability": link, "fim_trace_cumulative": fim,
            "fim_t": [2.0, 4.0], "fim": [fim / 2, fim], "uncertainty_definition": "test definition"}


def test_one_run_per_case_has_an_undefined_std_shown_as_n_a(tmp_path: Path) -> None:
    """One environment measures no spread: the std is None (JSON null), "n/a" on the console and in Fig 24."""
    from missions import report

    cases = ["comm-off", "comm-on", "comm-on-relays"]
    rows = [_synthetic_row(c, 0, {"1": 0.25, "2": 0.35}, 1.5) for c in cases]
    table = sweep.aggregate("scenario-2", rows, 1, DURATION)
    for c in table["cases"]:
        assert c["runs"] == 1 and c["link_probability_mean"] == pytest.approx(0.3)
        assert c["link_probability_std"] is None and c["fim_trace_cumulative_std"] is None
        assert all(v["std"] is None for v in c["link_probability_per_uav"].values())
        line = sweep._case_line(c)
        assert line.endswith("link p 0.300 +- n/a") and "0.000" not in line
        assert report.link_legend_label(c).endswith("(mean 0.30, std n/a)")
    # --json prints the table with json.dumps: null, never 0
    assert all(c["link_probability_std"] is None for c in json.loads(json.dumps(table))["cases"])
    # the same n/a as report.md's table and the empty cell of results.csv
    assert "| 0.300 | n/a |" in report.report_markdown(table)
    assert report.results_csv(table).splitlines()[1].split(",")[14] == ""
    # Figure 24 draws (without error bars) rather than failing on the undefined std
    assert report.plot_link_probability(tmp_path / "fig24.png", table).read_bytes()[:4] == b"\x89PNG"
    # with two environments the std is a number, printed as before
    rows += [_synthetic_row(c, 1, {"1": 0.45, "2": 0.55}, 2.5) for c in cases]
    two = sweep.aggregate("scenario-2", rows, 2, DURATION)["cases"][0]
    assert two["link_probability_std"] == pytest.approx(np.std([0.3, 0.5], ddof=1), abs=1e-6)
    assert sweep._case_line(two).endswith("link p 0.400 +- 0.141")
    assert report.link_legend_label(two).endswith("(mean 0.40, std 0.14)")


def test_counts_in_messages_agree_in_number() -> None:
    from missions.executors import LocalExecutor
    from missions.text import plural

    assert [plural(n, "environment") for n in (0, 1, 2)] == ["0 environments", "1 environment",
                                                             "2 environments"]
    assert plural(1, "worker") == "1 worker" and plural(3, "worker") == "3 workers"
    assert plural(1, "process", "processes") == "1 process" and plural(2, "process", "processes") == "2 processes"
    assert LocalExecutor(workers=1).describe().endswith(", 1 worker")
    c = {"case": "comm-off", "success_rate": 1.0, "success_ci": [0.2, 1.0], "link_probability_mean": None,
         "link_probability_std": None, "errors": 1, "successes": 1, "runs": 1}
    assert sweep._case_line(c).endswith("  1 error")
    assert sweep._case_line({**c, "errors": 2}).endswith("  2 errors")


def test_fim_series_is_the_station_sum_of_each_control_period(tmp_path: Path) -> None:
    """The series read from a run's trace is the ground station's own running sum, one value per period."""
    s = load_scenario("relay-2x1", {"mission.duration_s": 12.0})
    summary = run_mission(s, tmp_path, figures=False)
    t, cum = sweep.fim_series_from_run(tmp_path, s)
    np.testing.assert_allclose(t, np.arange(1, 7) * s.planner.period_s)
    assert cum[-1] == pytest.approx(summary["fim_trace_cumulative"], rel=1e-8)
    assert np.all(np.diff(cum) >= 0) and cum[-1] > cum[0] > 0
    # the trace's rows between two control periods repeat the value of the earlier one
    rows = np.loadtxt(tmp_path / "trace.csv", delimiter=",", skiprows=1, usecols=(0, -1))
    between = rows[(rows[:, 0] > t[2] + 1e-6) & (rows[:, 0] < t[3] - 1e-6), 1]
    assert between.size > 0 and np.all(between == cum[2])
    (tmp_path / "trace.csv").write_text("t,x\n0,1\n")
    with pytest.raises(ValueError, match="fim_trace_cumulative"):
        sweep.fim_series_from_run(tmp_path, s)


def test_read_rows_skips_a_half_written_line_and_appends_stay_aligned(tmp_path: Path) -> None:
    p = tmp_path / sweep.RUNS_FILE
    p.write_bytes(b'{"case":"a","seed":0,"ok":true}\n{"case":"a","se')
    assert [r["seed"] for r in sweep.read_rows(p)] == [0]
    w = sweep._RowWriter(p)
    w.write({"case": "a", "seed": 1, "ok": True})
    w.close()
    assert [r["seed"] for r in sweep.read_rows(p)] == [0, 1]
    assert p.read_bytes().count(b"\n") == 2


# ------------------------------------------------------------------ execution


def test_reference_sweep_outputs(reference: dict[str, Any]) -> None:
    table, out = reference["table"], reference["out"]
    assert table["complete"] and table["errors"] == 0 and table["missions_run"] == RUNS * len(CASES_1)
    assert [c["case"] for c in table["cases"]] == CASES_1
    for c in table["cases"]:
        assert c["runs"] == RUNS and 0 <= c["successes"] <= RUNS
        lo, hi = c["success_ci"]
        assert lo <= c["success_rate"] <= hi
        assert c["link_probability_mean"] == pytest.approx(1.0)  # Scenario I: lossless radio
        assert c["fim_trace_cumulative_mean"] > 0
    assert len(table["comparisons"]) == 1 and table["comparisons"][0]["pairs"] == RUNS
    assert len(sweep.read_rows(out / sweep.RUNS_FILE)) == RUNS * len(CASES_1)
    for name in ("results.csv", "results.json", "report.md", "fig16_success_rate.png"):
        assert (out / name).is_file()
    assert (out / "fig16_success_rate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + len(CASES_1) and csv_lines[0].startswith("sweep,case,sensing_range_m")
    report = (out / "report.md").read_text()
    assert "10 s simulated" in report and "500 m" in report and "30-40" in report
    assert table["uncertainty_definition"] in report
    assert table["runs_per_min_per_worker"] > 0
    # What the rows are bit-identical on: the versions and the BLAS kernels picked for this CPU.
    env = table["environment"]
    assert env["packages"]["numpy"] == np.__version__ and env["blas"] and all(b["kernel"] for b in env["blas"])
    assert f"Numerical environment: Python {env['python']}, numpy {np.__version__}" in report
    assert f"({env['blas'][0]['kernel']} kernels)" in report
    # and the code: cotrack's version, and in a git checkout (CI's clone) the commit the rows came from
    code = env["code"]
    assert code["version"] == importlib.metadata.version("cotrack") and f"cotrack {code['version']}" in report
    root = Path(sweep.__file__).resolve().parent.parent
    head = None
    if (root / ".git").exists() and shutil.which("git"):
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True).stdout.strip() or None
    assert code["commit"] == head and "code_at_finish" not in env
    if head:
        assert f"at commit {head[:12]}" in report


def test_worker_count_does_not_change_results(reference: dict[str, Any], tmp_path: Path) -> None:
    one = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, workers=1, out=tmp_path, cases=CASES_1,
                          figures=False)
    assert one["workers"] == 1
    assert comparable(one) == comparable(reference["table"])
    assert rows_without_wall(tmp_path / sweep.RUNS_FILE) == rows_without_wall(reference["out"] / sweep.RUNS_FILE)


def test_dask_local_cluster_gives_the_local_results(reference: dict[str, Any], tmp_path: Path) -> None:
    """The same sweep through ``--scheduler ADDRESS`` (a client opened and closed by the sweep)."""
    distributed = pytest.importorskip("distributed")
    # In-process workers (threads): no process start-up; two run at once, so this also checks that
    # concurrent missions in one process do not share state.
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None,
                                  silence_logs=40) as cluster:
        with DaskExecutor(cluster, connect_timeout=20.0) as ex:
            assert ex.workers == 2 and ex.describe().startswith("dask")
        table = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, scheduler=cluster.scheduler_address,
                                connect_timeout=20.0, out=tmp_path, cases=CASES_1, figures=False)
    assert table["executor"].startswith("dask") and table["workers"] == 2
    assert comparable(table) == comparable(reference["table"])


class _FlippingFuture:
    """A Dask future as the client's loop thread settles it: ``done()`` turns true on its ``flip_at``-th call."""

    def __init__(self, key: str, flip_at: int) -> None:
        self.key, self.calls, self.flip_at = key, 0, flip_at

    def done(self) -> bool:
        self.calls += 1
        return self.calls >= self.flip_at

    def result(self) -> str:
        return self.key

    def release(self) -> None:
        pass


def test_a_dask_mission_finishing_while_the_futures_are_scanned_is_not_lost() -> None:
    """The executor looked at each future twice per round; one finishing between the two looks was in
    neither list and its mission vanished, the sweep ending one short without a word (review, session 13)."""

    class Client:
        status = "running"
        flips = iter([1, 2, 3])  # the first done at once, the others on a later look

        def submit(self, fn: Any, item: Any, key: str, pure: bool, priority: int) -> _FlippingFuture:
            return _FlippingFuture(key, next(self.flips))

        def nthreads(self) -> dict[str, int]:
            return {"w": 1}

    ex = DaskExecutor.__new__(DaskExecutor)  # no cluster: the polling loop alone
    ex.client, ex._timeout, ex._address, ex._nthreads, ex._futures = Client(), 5.0, "fake", {"w": 1}, []
    assert sorted(o.index for o in ex.run_unordered(lambda x: x, ["a", "b", "c"])) == [0, 1, 2]


def _slow_item(x: int) -> int:
    time.sleep(0.3)
    return x


@pytest.mark.parametrize("lose", ["workers", "scheduler"])
def test_a_dask_cluster_that_loses_its_workers_or_scheduler_breaks_the_sweep(lose: str) -> None:
    """Its last worker gone, the sweep waited for ever; its scheduler gone, the missions that never ran came
    back as error rows and the sweep ended in a traceback (QA). Now: ExecutorBroken (one line, the finished
    runs kept, nothing queued reported as failed), within the connect time-out."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                                       silence_logs=50)
    try:
        with DaskExecutor(cluster, connect_timeout=1.0) as ex:
            got = []
            t0 = time.monotonic()
            with pytest.raises(ExecutorBroken, match="Dask scheduler") as broken:
                for out in ex.run_unordered(_slow_item, list(range(20))):
                    assert out.error is None, out.error
                    got.append(out.value)
                    if len(got) == 2:
                        if lose == "workers":
                            cluster.scale(0)
                        else:
                            cluster.close()
            assert 2 <= len(got) < 20 and time.monotonic() - t0 < 30.0, (got, str(broken.value))
            assert ex.workers == 1 and "1 worker process" in ex.describe()  # kept, not asked of a dead scheduler
    finally:
        cluster.close()


def test_resume_after_a_kill_mid_write(reference: dict[str, Any], pool: LocalExecutor, tmp_path: Path) -> None:
    """A runs.jsonl cut inside its second line (a kill mid-write): --resume runs only the missing runs."""
    src = reference["out"]
    shutil.copy(src / sweep.META_FILE, tmp_path / sweep.META_FILE)
    lines = (src / sweep.RUNS_FILE).read_bytes().split(b"\n")
    (tmp_path / sweep.RUNS_FILE).write_bytes(lines[0] + b"\n" + lines[1][: len(lines[1]) // 2])
    (tmp_path / "results.csv").write_text("stale\n")
    with pytest.raises(sweep.SweepError, match="--resume"):
        sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=pool, out=tmp_path, cases=CASES_1)
    table = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=pool, out=tmp_path,
                            cases=CASES_1, resume=True, figures=True)
    assert table["missions_run"] == RUNS * len(CASES_1) - 1
    assert comparable(table) == comparable(reference["table"])
    assert (tmp_path / "results.csv").read_text() == (src / "results.csv").read_text()
    # Nothing left to do: a second resume runs nothing and gives the same table.
    again = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=pool, out=tmp_path,
                            cases=CASES_1, resume=True, figures=False)
    assert again["missions_run"] == 0 and comparable(again) == comparable(reference["table"])
    # A resume with another mission length is another sweep.
    with pytest.raises(sweep.SweepError, match="different sweep"):
        sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION + 1, out=tmp_path, cases=CASES_1,
                        resume=True)


def _signal_when(proc: subprocess.Popen, ready: Callable[[], bool], sig: signal.Signals, *, wait_s: float,
                 settle_s: float = 0.0, group: bool = False) -> bytes:
    """Send ``sig`` to a sweep subprocess (its process group with ``group``) once ``ready()``; its stderr.

    The subprocess must still be running when ready; whatever happens, it is gone on return.
    """
    try:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and proc.poll() is None and not ready():
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        time.sleep(settle_s)
        if group:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        return proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_subprocess_sweep_keeps_runs_and_resumes(reference: dict[str, Any], pool: LocalExecutor,
                                                             tmp_path: Path, sig: signal.Signals) -> None:
    """Stop a real `python -m missions.sweep` after its first run: exit 128 + the signal (130 Ctrl-C, 143
    SIGTERM, as a shell reports it), no table; --resume completes it."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "missions.sweep", "scenario-1", "--runs", str(RUNS), "--duration",
           str(DURATION), "--workers", "1", "--cases", ",".join(CASES_1), "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=tmp_path,
                            start_new_session=True)
    runs = tmp_path / sweep.RUNS_FILE
    err = _signal_when(proc, lambda: runs.exists() and runs.read_bytes().count(b"\n") >= 1, sig, wait_s=60.0)
    assert proc.returncode == 128 + int(sig), err.decode()
    assert (b"interrupted" if sig == signal.SIGINT else b"stopped by SIGTERM") in err and b"--resume" in err
    done = len(sweep.read_rows(runs))
    assert 1 <= done < RUNS * len(CASES_1)
    assert not (tmp_path / "report.md").exists() and not (tmp_path / "results.csv").exists()
    table = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=pool, out=tmp_path,
                            cases=CASES_1, resume=True, figures=False)
    assert table["missions_run"] == RUNS * len(CASES_1) - done
    assert comparable(table) == comparable(reference["table"])


def test_error_rows_are_recorded_reported_and_retried(reference: dict[str, Any], tmp_path: Path) -> None:
    table = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=ReversedSerialExecutor(),
                            runner=failing_on_seed_1, out=tmp_path, cases=CASES_1, figures=False)
    rows = sweep.read_rows(tmp_path / sweep.RUNS_FILE)
    bad = [r for r in rows if not r["ok"]]
    assert [(r["case"], r["seed"]) for r in bad] == [("range150-j1", 1)]
    assert "simulated core failure at seed 1" in bad[0]["error"] and "RuntimeError" in bad[0]["error"]
    assert table["errors"] == 1
    j1 = table["cases"][0]
    assert j1["runs"] == RUNS - 1 and j1["errors"] == 1 and j1["error_messages"][0]["seed"] == 1
    assert "simulated core failure" in (tmp_path / "report.md").read_text()
    # Completion order was reversed; the other case still equals the reference.
    assert table["cases"][1] == reference["table"]["cases"][1]
    fixed = sweep.run_sweep("scenario-1", runs=RUNS, duration=DURATION, executor=ReversedSerialExecutor(),
                            out=tmp_path, cases=CASES_1, resume=True, figures=False)
    assert fixed["missions_run"] == 1 and fixed["errors"] == 0
    assert comparable(fixed) == comparable(reference["table"])


def test_a_long_sweep_records_the_host_speed_around_it(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """From HOST_SPEED_MIN_SIM_S of pending missions the reference loop is timed before and after
    the missions (results.json, report.md); a short sweep (every other test here) skips the ~2 s."""
    times = iter([0.25, 0.5])
    monkeypatch.setattr(sweep, "reference_loop_s", lambda: next(times))
    monkeypatch.setattr(sweep, "HOST_SPEED_MIN_SIM_S", 4.0)
    table = sweep.run_sweep("scenario-1", runs=1, duration=4.0, executor=ReversedSerialExecutor(), out=tmp_path,
                            cases=["range300-j1"], figures=False)
    assert table["environment"]["reference_loop_s"] == {"before": 0.25, "after": 0.5}
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["environment"]["reference_loop_s"] == {"before": 0.25, "after": 0.5}
    assert "took 0.250 s before and 0.500 s after" in (tmp_path / "report.md").read_text()
    monkeypatch.setattr(sweep, "HOST_SPEED_MIN_SIM_S", 4.1)
    short = sweep.run_sweep("scenario-1", runs=1, duration=4.0, executor=ReversedSerialExecutor(),
                            out=tmp_path / "short", cases=["range300-j1"], figures=False)
    assert "reference_loop_s" not in short["environment"]


def test_keep_runs_writes_each_run_directory(pool: LocalExecutor, tmp_path: Path) -> None:
    table = sweep.run_sweep("scenario-1", runs=1, duration=4.0, executor=pool, out=tmp_path,
                            cases=["range300-j1"], keep_runs=True, figures=False)
    run_dir = tmp_path / "runs" / "range300-j1" / "seed-0"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["seed"] == 0 and summary["success"] == table["cases"][0]["successes"]
    assert (run_dir / "trace.csv").is_file() and not list(run_dir.glob("*.png"))


def test_keep_runs_with_a_relative_out_lands_there_whatever_the_workers_directory(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """--keep-runs --out rel: the run folders go to ./rel/runs/ of the sweep, not of a worker elsewhere."""
    (tmp_path / "sweep").mkdir()
    (tmp_path / "worker").mkdir()
    monkeypatch.chdir(tmp_path / "sweep")
    sweep.run_sweep("scenario-1", runs=2, duration=4.0, executor=OtherCwdExecutor(tmp_path / "worker"),
                    runner=quick_summary, out="rel", cases=["range300-j1"], keep_runs=True, figures=False)
    for seed in (0, 1):
        kept = tmp_path / "sweep" / "rel" / "runs" / "range300-j1" / f"seed-{seed}" / "summary.json"
        assert json.loads(kept.read_text()) == {"seed": seed}
    assert not any((tmp_path / "worker").iterdir())
    assert all(Path(t.keep_dir).is_absolute() for t in sweep.plan_sweep("scenario-1", 1, keep_root="rel"))


def test_a_dead_pool_worker_stops_the_sweep_and_keeps_the_finished_runs(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A worker killed mid-sweep (SIGKILL) is the machine's state, as a full disk: one line, exit 1, the
    finished run kept, no error row for the missions that never ran, no table; --resume completes it."""
    monkeypatch.setattr(sweep, "run_sweep", functools.partial(sweep.run_sweep, runner=dies_at_seed_1))
    (tmp_path / "results.csv").write_text("stale\n")
    rc, stdout, err = _main(["scenario-1", "--runs", "3", "--duration", "4", "--workers", "1", "--cases",
                             "range300-j1", "--out", str(tmp_path)], capsys)
    assert rc == 1 and len(err.strip().splitlines()) == 1 and stdout == "", err
    # (a loaded host's forkserver may fail to pass the status on: it then says so rather than a wrong cause)
    assert ("killed by SIGKILL" in err or "the forkserver could not tell how" in err), err
    assert "1 of 3 runs recorded" in err and "--resume" in err, err
    rows = sweep.read_rows(tmp_path / sweep.RUNS_FILE)
    assert [(r["seed"], r["ok"]) for r in rows] == [(0, True)]
    assert not [n for n in sweep.FINAL_FILES if (tmp_path / n).exists()]
    table = sweep.run_sweep("scenario-1", runs=3, duration=4.0, executor=ReversedSerialExecutor(),
                            runner=quick_summary, out=tmp_path, cases=["range300-j1"], resume=True, figures=False)
    assert table["missions_run"] == 2 and table["complete"] and table["errors"] == 0


def test_an_empty_out_is_refused_not_taken_for_a_folder(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """--out "" (an unset "$OUT") names nothing: refused with nothing written, not the working or default folder."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(sweep.SweepError, match="empty path"):
        sweep.run_sweep("scenario-1", runs=1, duration=4.0, executor=ReversedSerialExecutor(),
                        runner=quick_summary, out="", cases=["range300-j1"], figures=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_after_every_run_is_recorded_says_what_is_kept(
        sig: signal.Signals, monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    """Ctrl-C or SIGTERM while the table is written: the runs kept and --resume, as mid-sweep; no part of
    the table is left behind."""
    from missions import report

    def interrupted(out_dir: Path, table: dict[str, Any], figures: Sequence[str]) -> list[Path]:
        (out_dir / "results.csv").write_text("half a table\n")
        raise KeyboardInterrupt(int(sig)) if sig == signal.SIGTERM else KeyboardInterrupt()

    quick_sweep(monkeypatch)
    monkeypatch.setattr(report, "write_outputs", interrupted)
    rc, _, err = _main(["scenario-1", "--runs", "2", "--duration", "4", "--cases", "range300-j1", "--out",
                        str(tmp_path)], capsys)
    assert rc == 128 + int(sig) and len(err.strip().splitlines()) == 1, err
    how = "interrupted" if sig == signal.SIGINT else "stopped by SIGTERM"
    assert err.startswith(f"cotrack: {how}: 2 of 2 runs recorded in ") and "--resume" in err, err
    assert not (tmp_path / "results.csv").exists()


def test_fim_figure_of_missions_shorter_than_a_period_says_why_it_is_empty(tmp_path: Path, monkeypatch) -> None:
    """A sweep at --duration 1 (planner period 2 s) has no control period to sum: the figure says so in
    words instead of showing blank axes under a legend of empty lines."""
    from missions import report

    figures: list[Any] = []
    monkeypatch.setattr(report, "save_png", lambda fig, path: figures.append(fig) or path)
    empty = {"t": [], "mean": [], "p10": [], "p90": []}
    table = {"sweep": "scenario-2", "runs_per_case": 1,
             "cases": [{"case": c, "comm_aware": c != "comm-off", "relays_max": 0, "fim_trace_series": empty}
                       for c in ("comm-off", "comm-on")]}
    report.plot_fim(tmp_path / "fig25_fim.png", table)
    (ax,) = figures[0].axes
    assert ax.get_legend() is None and not ax.lines
    assert any("planner.period_s" in t.get_text() for t in ax.texts)


def test_scenario_2_link_probability_and_fim_series(pool: LocalExecutor, tmp_path: Path) -> None:
    table = sweep.run_sweep("scenario-2", runs=RUNS, duration=DURATION, executor=pool, out=tmp_path)
    # relays_max: the relays that can fly (none without communication awareness)
    assert [(c["case"], c["comm_aware"], c["relays_max"]) for c in table["cases"]] == [
        ("comm-off", False, 0), ("comm-on", True, 0), ("comm-on-relays", True, 2)]
    assert [(c["baseline"], c["treatment"]) for c in table["comparisons"]] == [
        ("comm-off", "comm-on"), ("comm-off", "comm-on-relays"), ("comm-on", "comm-on-relays")]
    for c in table["cases"]:
        assert c["runs"] == RUNS and c["errors"] == 0
        per_uav = c["link_probability_per_uav"]
        assert sorted(per_uav, key=int) == ["1", "2", "3", "4", "5"]
        assert all(0.0 <= v["mean"] <= 1.0 for v in per_uav.values())
        assert 0.0 <= c["link_probability_mean"] <= 1.0 and c["link_probability_std"] >= 0.0
        series = c["fim_trace_series"]
        assert series["t"] == [2.0, 4.0, 6.0, 8.0, 10.0]
        mean, lo, hi = (np.array(series[k]) for k in ("mean", "p10", "p90"))
        assert np.all(np.diff(mean) >= 0) and np.all(lo <= mean + 1e-12) and np.all(mean <= hi + 1e-12)
    for r in sweep.read_rows(tmp_path / sweep.RUNS_FILE):
        # The series ends where the station's online sum ended.
        assert r["fim"][-1] == pytest.approx(r["fim_trace_cumulative"], rel=1e-8)
        assert len(json.dumps(r)) < 4000  # a small row per run
    for name in ("fig24_link_probability.png", "fig25_fim.png", "report.md", "results.csv"):
        assert (tmp_path / name).is_file()
    report = (tmp_path / "report.md").read_text()
    assert "55 %" in report and "beta only (thesis)" in report and "with relays" in report
    assert not list(tmp_path.glob("runs/*"))  # run directories were temporary


# ------------------------------------------------------------------ command line


def _main(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = sweep.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize("argv,message", [
    (["nope"], "unknown sweep"),
    (["scenario-1", "--runs", "0"], "--runs must be a positive integer"),
    (["scenario-1", "--runs", "-4"], "--runs must be a positive integer"),
    (["scenario-1", "--workers", "0"], "--workers must be a positive integer"),
    (["scenario-1", "--duration", "-5"], "--duration"),
    (["scenario-1", "--cases", "range999-j1"], "unknown case"),
    (["scenario-1", "--cases", ","], "--cases lists no case"),
    # checked with or without --scheduler (a one-mission sweep, should the check be missing)
    *[(["scenario-1", "--runs", "1", "--duration", "1", "--cases", "range150-j1", "--connect-timeout", bad],
       "--connect-timeout must be a positive finite number") for bad in ("0", "-1", "nan", "inf")],
    (["scenario-1", "--scheduler", "tcp://127.0.0.1:9", "--connect-timeout", "nan"], "--connect-timeout"),
])
def test_bad_input_exits_2_with_one_line(argv: list[str], message: str, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    rc, stdout, err = _main(argv + ["--out", str(out)], capsys)
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1 and stdout == ""
    assert not out.exists()


def test_unreachable_scheduler_fails_fast(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    t0 = time.monotonic()
    rc, _, err = _main(["scenario-1", "--scheduler", "tcp://127.0.0.1:9", "--connect-timeout", "1",
                        "--out", str(out)], capsys)
    assert rc == 2 and "cannot connect to the Dask scheduler" in err and len(err.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 20.0  # --connect-timeout 1 (with the imports on a loaded 2-core box)
    assert not out.exists()


def test_a_refused_scheduler_port_is_named_at_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Dask's connect retried a refused port for the whole --connect-timeout and then said only that nothing
    answered; the refusal is known at once and says what it is."""
    with socket.socket() as s:  # a port bound and not listening: connections to it are refused
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        t0 = time.monotonic()
        rc, _, err = _main(["scenario-1", "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "30",
                            "--out", str(tmp_path / "out")], capsys)
        waited = time.monotonic() - t0
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert f"tcp://127.0.0.1:{port}: connection refused (nothing listens on 127.0.0.1 port {port})" in err
    assert waited < 15.0  # not the 30 s timeout
    assert not (tmp_path / "out").exists()


class _NotAScheduler:
    """A TCP port that accepts and then sends ``banner`` (or nothing, as an HTTP port waits for a request)."""

    def __init__(self, banner: bytes) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.banner, self.conns = banner, []
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:  # closed
                return
            self.conns.append(conn)
            if self.banner:
                conn.sendall(self.banner)

    def close(self) -> None:
        self.sock.close()
        for c in self.conns:
            c.close()


@pytest.mark.parametrize("banner", [b"", b"SSH-2.0-OpenSSH_9.2p1 Debian-2\r\n" * 4], ids=["silent", "banner"])
def test_a_port_that_is_no_scheduler_fails_within_the_timeout(banner: bytes, tmp_path: Path) -> None:
    """A port that answers but is no Dask scheduler (a dashboard's HTTP, a banner): `cannot connect` within
    --connect-timeout, one line, exit 2; Client alone waits for ever or reads the banner as a frame size."""
    server = _NotAScheduler(banner)
    out = tmp_path / "out"
    t0 = time.monotonic()
    try:
        r = subprocess.run([sys.executable, "-m", "missions.sweep", "scenario-1", "--scheduler", server.address,
                            "--connect-timeout", "1", "--out", str(out)], capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60)
    finally:
        server.close()
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith(f"cotrack sweep: error: cannot connect to the Dask scheduler at {server.address}")
    assert time.monotonic() - t0 < 20.0  # 1 s, with the imports on a loaded 2-core box
    assert not out.exists()


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:notaport", "bogus://x", "tcp://127.0.0.1:70000"])
def test_a_malformed_scheduler_address_is_one_line_without_noise(address: str, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """No Client is made for an address that is none: nothing prints its failed __del__ afterwards."""
    t0 = time.monotonic()
    rc, _, err = _main(["scenario-1", "--scheduler", address, "--out", str(tmp_path / "out")], capsys)
    gc.collect()  # a half-made Client would print "Exception ignored in: <function Client.__del__ ..." here
    err += capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "not a scheduler address" in err, err
    assert time.monotonic() - t0 < 5.0 and not (tmp_path / "out").exists()


def _finished_quick_sweep(out: Path) -> None:
    """A finished 2-environment sweep of :func:`quick_summary` missions in ``out``."""
    sweep.run_sweep("scenario-1", runs=2, duration=4.0, executor=ReversedSerialExecutor(), runner=quick_summary,
                    out=out, cases=["range300-j1"], figures=False)
    assert (out / "report.md").is_file()


def _edit_line(path: Path, n: int, edit: Callable[[dict[str, Any]], Any]) -> None:
    lines = path.read_text().splitlines(keepends=True)
    row = json.loads(lines[n - 1])
    lines[n - 1] = json.dumps(edit(row) or row) + "\n"
    path.write_text("".join(lines))


_DAMAGED = {  # what is damaged, the file and line the message names, words it holds
    "seed-not-a-number": (lambda out: _edit_line(out / sweep.RUNS_FILE, 2, lambda r: r.update(seed="x")),
                          f"{sweep.RUNS_FILE}: line 2: seed", "integer"),
    "row-without-success": (lambda out: _edit_line(out / sweep.RUNS_FILE, 1, lambda r: r.pop("success")),
                            f"{sweep.RUNS_FILE}: line 1:", "missing key 'success'"),
    "meta-a-list": (lambda out: (out / sweep.META_FILE).write_text("[]\n"), f"{sweep.META_FILE}:",
                    "expected a JSON object"),
    # a row cut or edited: its FIM would have left the case's mean unseen, a huge negative one overflowed it
    "row-without-fim": (lambda out: _edit_line(out / sweep.RUNS_FILE, 1,
                                               lambda r: r.__delitem__("fim_trace_cumulative")),
                        f"{sweep.RUNS_FILE}: line 1:", "missing key 'fim_trace_cumulative'"),
    "fim-negative": (lambda out: _edit_line(out / sweep.RUNS_FILE, 2,
                                            lambda r: r.update(fim_trace_cumulative=-1e308)),
                     f"{sweep.RUNS_FILE}: line 2: fim_trace_cumulative", "a number >= 0 or null"),
    "link-above-one": (lambda out: _edit_line(out / sweep.RUNS_FILE, 1,
                                              lambda r: r.update(link_probability={"1": 1.5})),
                       f"{sweep.RUNS_FILE}: line 1: link_probability", "probability"),
}


@pytest.mark.parametrize("damage", sorted(_DAMAGED))
def test_resume_refuses_a_damaged_record_before_deleting_anything(
        damage: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    edit, where, words = _DAMAGED[damage]
    _finished_quick_sweep(tmp_path)
    edit(tmp_path)
    quick_sweep(monkeypatch)
    rc, stdout, err = _main(["scenario-1", "--runs", "2", "--duration", "4", "--cases", "range300-j1", "--out",
                             str(tmp_path), "--resume"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and stdout == "", err
    assert str(tmp_path / where.split(":")[0]) in err and where in err and words in err, err
    assert (tmp_path / "report.md").is_file() and (tmp_path / "results.csv").is_file()  # the old table stays


def test_resume_warns_of_an_unreadable_line_and_runs_its_mission_again(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _finished_quick_sweep(tmp_path)
    runs = tmp_path / sweep.RUNS_FILE
    lines = runs.read_bytes().splitlines(keepends=True)
    runs.write_bytes(lines[0][:20] + b"#garbage\n" + lines[1])  # line 1 damaged in the middle of the file
    quick_sweep(monkeypatch)
    rc, stdout, err = _main(["scenario-1", "--runs", "2", "--duration", "4", "--cases", "range300-j1", "--out",
                             str(tmp_path), "--resume"], capsys)
    assert rc == 0, err
    warnings = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and f"{runs}: 1 unreadable line ignored (line 1)" in warnings[0], err
    assert "1 run in" in stdout  # the mission of the damaged line ran again
    assert sorted(r["seed"] for r in sweep.read_rows(runs)) == [0, 1]


def test_resume_without_runs_completes_the_sweep_it_finds(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """--resume without --runs takes the count sweep.json recorded (it grew a 2-run sweep to the default 70);
    a smaller --runs reports part of it, saying what it leaves out; rows of a case the sweep lacks are named."""
    quick_sweep(monkeypatch)
    rc, stdout, err = _main(["scenario-1", "--runs", "3", "--duration", "4", "--cases", "range300-j1", "--out",
                             str(tmp_path)], capsys)
    assert rc == 0 and json.loads((tmp_path / sweep.META_FILE).read_text())["runs"] == 3, err
    rows = tmp_path / sweep.RUNS_FILE
    rows.write_text("".join(rows.read_text().splitlines(keepends=True)[:2]))  # as if killed after 2 of 3
    rc, stdout, err = _main(["scenario-1", "--duration", "4", "--cases", "range300-j1", "--out", str(tmp_path),
                             "--resume", "--json"], capsys)
    assert rc == 0 and json.loads(stdout)["runs_per_case"] == 3 and "1 run in" in err, err
    assert sorted(r["seed"] for r in sweep.read_rows(rows)) == [0, 1, 2]
    with rows.open("a") as f:
        f.write(json.dumps({**sweep.read_rows(rows)[0], "case": "range999-j9"}) + "\n")
    rc, stdout, err = _main(["scenario-1", "--runs", "2", "--duration", "4", "--cases", "range300-j1", "--out",
                             str(tmp_path), "--resume", "--json"], capsys)
    warnings = [ln for ln in err.splitlines() if "warning" in ln]
    assert rc == 0 and json.loads(stdout)["runs_per_case"] == 2, err
    assert len(warnings) == 1 and "1 case this sweep does not have (range999-j9)" in warnings[0] \
        and "1 run of seeds 2 and above (this table has 2 per case)" in warnings[0], err
    # reporting part of it did not shrink the record; a record from before "runs" was kept: the rows tell
    meta = json.loads((tmp_path / sweep.META_FILE).read_text())
    assert meta["runs"] == 3
    del meta["runs"]
    (tmp_path / sweep.META_FILE).write_text(json.dumps(meta))
    rc, stdout, err = _main(["scenario-1", "--duration", "4", "--cases", "range300-j1", "--out", str(tmp_path),
                             "--resume", "--json"], capsys)
    assert rc == 0 and json.loads(stdout)["runs_per_case"] == 3 and "nothing left to run" in err, err


def test_resume_needs_a_sweep_and_takes_its_duration(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """--resume into a folder with no sweep is refused, nothing run (a mistyped --out started all 560
    missions); without --duration and --cases it completes the sweep at its own length and cases (QA: the
    advice printed after Ctrl-C, "run it again with --resume", failed with "a different sweep (duration_s
    ...)", and after a --cases sweep ran every case); another sweep's record is refused, not taken over."""
    ran: list[int] = []

    def counted(scenario: Any, out_dir: Any, **kw: Any) -> dict[str, Any]:
        ran.append(scenario.mission.seed)
        return quick_summary(scenario, out_dir, **kw)

    quick_sweep(monkeypatch, runner=counted)
    rc, _, err = _main(["scenario-1", "--resume", "--out", str(tmp_path / "typo")], capsys)
    assert rc == 2 and "holds no sweep to resume" in err and not (tmp_path / "typo").exists(), err
    assert not ran
    rc, _, err = _main(["scenario-1", "--runs", "2", "--duration", "4", "--cases", "range300-j1", "--out",
                        str(tmp_path / "s")], capsys)
    assert rc == 0, err
    rows = tmp_path / "s" / sweep.RUNS_FILE
    rows.write_text(rows.read_text().splitlines(keepends=True)[0])  # as if killed after 1 of 2
    ran.clear()
    rc, stdout, err = _main(["scenario-1", "--out", str(tmp_path / "s"), "--resume", "--json"], capsys)
    assert rc == 0 and "1 run in" in err, err
    # its length and its one case (a plain resume ran all 8 cases), and no more
    assert {r["sim_s"] for r in sweep.read_rows(rows)} == {4.0} and len(ran) == 1
    assert sorted(r["seed"] for r in sweep.read_rows(rows)) == [0, 1]
    assert json.loads(stdout)["runs_per_case"] == 2 and [c["case"] for c in json.loads(stdout)["cases"]] == \
        ["range300-j1"]
    # another sweep's record, stopped before its first row, is not taken over by a resume
    (tmp_path / "s" / sweep.RUNS_FILE).unlink()
    meta = json.loads((tmp_path / "s" / sweep.META_FILE).read_text())
    (tmp_path / "s" / sweep.META_FILE).write_text(json.dumps({**meta, "sweep": "scenario-2",
                                                              "preset": "urban-5x9"}))
    ran.clear()
    rc, _, err = _main(["scenario-1", "--out", str(tmp_path / "s"), "--resume"], capsys)
    assert rc == 2 and "holds a different sweep" in err and not ran, err


def test_folders_in_the_way_are_refused_before_any_mission(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A folder where results.csv goes, or a file where --keep-runs puts a run's folder: exit 2 before any
    mission (results.csv exited 1; --keep-runs failed all 560 missions, each after its work). A folder at a
    figure's name does not block --no-figures and is left."""
    ran: list[int] = []

    def counting(scenario: Any, out_dir: Any, **kw: Any) -> dict[str, Any]:
        ran.append(scenario.mission.seed)
        return quick_summary(scenario, out_dir, **kw)

    quick_sweep(monkeypatch, runner=counting)
    base = ["scenario-1", "--runs", "2", "--duration", "4", "--cases", "range300-j1"]
    (tmp_path / "a" / "results.csv").mkdir(parents=True)
    rc, _, err = _main([*base, "--out", str(tmp_path / "a")], capsys)
    assert rc == 2 and err.strip() == f"cotrack sweep: error: cannot write {tmp_path / 'a' / 'results.csv'}: " \
                                      "Is a directory", err
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "runs").write_text("x\n")
    rc, _, err = _main([*base, "--keep-runs", "--out", str(tmp_path / "b")], capsys)
    assert rc == 2 and err.strip() == f"cotrack sweep: error: --keep-runs: cannot keep the runs under " \
                                      f"{tmp_path / 'b' / 'runs'}: {tmp_path / 'b' / 'runs'} is not a folder", err
    assert ran == []
    (tmp_path / "c" / "fig16_success_rate.png").mkdir(parents=True)
    rc, _, err = _main([*base, "--no-figures", "--out", str(tmp_path / "c")], capsys)
    assert rc == 0 and sorted(ran) == [0, 1] and (tmp_path / "c" / "fig16_success_rate.png").is_dir(), err


def test_cases_may_be_listed_with_spaces_and_a_log_gets_progress_lines(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`--cases "a, b"` (it said "unknown case(s)  b"); without a terminal the sweep says where it is."""
    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    assert p.parse_args(["scenario-1", "--cases", "range150-j1, range200-j1 ,"]).cases == ["range150-j1",
                                                                                          "range200-j1"]
    monkeypatch.setattr(sweep, "PROGRESS_LOG_S", 0.0)
    quick_sweep(monkeypatch)
    rc, _, err = _main(["scenario-1", "--runs", "3", "--duration", "4", "--cases", "range300-j1", "--out",
                        str(tmp_path)], capsys)
    lines = [ln for ln in err.splitlines() if ln.startswith("cotrack sweep: scenario-1: ")]
    assert rc == 0 and [ln.split(": ")[2].split(",")[0] for ln in lines] == \
        ["1/3 runs recorded", "2/3 runs recorded", "3/3 runs recorded"], err
    assert "min left" in lines[0]


def test_bench_sweep_refuses_what_it_cannot_time_with_one_line(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """`cotrack bench sweep` with a preset for --scenario, or a --figures folder holding a sweep's runs."""
    from missions import cli

    rc = cli.main(["bench", "sweep", "--runs", "1", "--duration", "20", "--scenario", "urban-2x3", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "unknown sweep 'urban-2x3'" in err, err
    _finished_quick_sweep(tmp_path)
    before = (tmp_path / sweep.RUNS_FILE).read_bytes()
    rc = cli.main(["bench", "sweep", "--runs", "1", "--duration", "20", "--figures", str(tmp_path), "--json"])
    cap = capsys.readouterr()
    assert rc == 2 and len(cap.err.strip().splitlines()) == 1 and cap.out == "", cap.err
    assert f"--figures {tmp_path} already holds a sweep's runs" in cap.err
    assert (tmp_path / sweep.RUNS_FILE).read_bytes() == before


def test_workers_exit_when_the_sweep_is_killed(tmp_path: Path) -> None:
    """kill -9 of the sweep: its pool workers notice and exit, so a pipe of its output (`| tee`) ends."""
    cmd = [sys.executable, "-m", "missions.sweep", "scenario-1", "--runs", "2", "--duration", "900", "--workers",
           "1", "--cases", "range150-j1", "--out", str(tmp_path / "out")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    kids: set[int] = set()
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and proc.poll() is None:
            kids = _descendants(proc.pid)  # the forkserver, its worker, the resource tracker
            workers = [k for k in kids if b"forkserver" in _cmdline(k)]
            if len(workers) >= 2:
                break
            time.sleep(0.1)
        assert proc.poll() is None and len(workers) >= 2, proc.communicate()
        time.sleep(1.0)  # the worker is inside its mission
        proc.kill()
        proc.communicate(timeout=30)  # returns once no process holds the pipes
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(_alive(k) for k in kids):
            time.sleep(0.1)
        assert not [k for k in kids if _alive(k)]
    finally:
        for k in kids | {proc.pid}:  # only the processes this test started
            if _alive(k):
                os.kill(k, signal.SIGKILL)
        proc.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stopped_scenario_2_sweep_leaves_no_temporary_run_directory(sig: signal.Signals, tmp_path: Path) -> None:
    """Ctrl-C (to the process group, as a terminal sends it) or SIGTERM mid-mission: the in-flight run's
    temporary directory is removed, by the worker unwinding and by the sweep."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    cmd = [sys.executable, "-m", "missions.sweep", "scenario-2", "--runs", "1", "--duration", "120", "--workers",
           "1", "--cases", "comm-off", "--out", str(tmp_path / "out")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": str(REPO), "TMPDIR": str(tmp)})
    # the mission writes its run; Ctrl-C goes to the process group, as a terminal sends it
    err = _signal_when(proc, lambda: any(p.is_file() for p in tmp.glob("cotrack-sweep-*/**/*")), sig,
                       wait_s=90.0, settle_s=0.5, group=sig == signal.SIGINT)
    assert proc.returncode == 128 + int(sig), err.decode()
    assert not list(tmp.glob("cotrack-sweep-*"))


def test_existing_runs_need_resume(reference: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _main(["scenario-1", "--runs", str(RUNS), "--duration", str(DURATION), "--cases",
                        ",".join(CASES_1), "--out", str(reference["out"])], capsys)
    assert rc == 2 and "--resume" in err
    assert (reference["out"] / "report.md").exists()  # the finished sweep was left alone


def test_json_output_has_the_documented_keys(reference: dict[str, Any], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    shutil.copytree(reference["out"], tmp_path / "copy")
    rc, stdout, err = _main(["scenario-1", "--runs", str(RUNS), "--duration", str(DURATION), "--cases",
                             ",".join(CASES_1), "--out", str(tmp_path / "copy"), "--resume", "--json",
                             "--no-figures"], capsys)
    assert rc == 0
    obj = json.loads(stdout)
    assert list(obj)[:5] == ["sweep", "runs_per_case", "wall_s", "workers", "cases"]
    for c in obj["cases"]:
        for k in ("sensing_range_m", "objective", "comm_aware", "runs", "success_rate", "success_ci",
                  "link_probability_mean", "link_probability_std", "link_probability_per_uav",
                  "fim_trace_cumulative_mean"):
            assert k in c
    assert comparable(obj) == comparable(reference["table"])
    assert "runs per minute per worker" in err or "nothing left to run" in err


def test_register_adds_the_subcommand() -> None:
    parser = argparse.ArgumentParser(prog="cotrack")
    sub = parser.add_subparsers(dest="command")
    sweep.register(sub)
    args = parser.parse_args(["sweep", "scenario-2", "--runs", "3", "--workers", "2", "--resume"])
    assert args.func is sweep.cmd_sweep and (args.name, args.runs, args.workers, args.resume) == \
        ("scenario-2", 3, 2, True)


def test_standalone_help() -> None:
    r = subprocess.run([sys.executable, "-m", "missions.sweep", "--help"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60)
    assert r.returncode == 0
    for opt in ("--runs", "--workers", "--scheduler", "--out", "--resume", "--json", "--duration"):
        assert opt in r.stdout


def test_local_executor_rejects_bad_worker_counts() -> None:
    from missions.executors import ExecutorError

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ExecutorError):
            LocalExecutor(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("sub", ["", "sub"])
def test_a_file_where_the_output_folder_goes_is_refused_as_run_refuses_it(sub: str, tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """A file at --out, or above it: the one line of `cotrack run` ("cannot use the output directory X: Not a
    directory"), exit 2 (it said "X/runs.jsonl: cannot read" for a folder under a file)."""
    blocker = tmp_path / "afile"
    blocker.write_text("keep\n")
    out = blocker / sub if sub else blocker
    rc, stdout, err = _main(["scenario-1", "--runs", "1", "--duration", "3", "--cases", "range300-j1", "--out",
                             str(out)], capsys)
    assert rc == 2 and stdout == "" and err.strip() == f"cotrack sweep: error: cannot use the output directory {out}: " \
                                                     "Not a directory", err
    assert blocker.read_text() == "keep\n"


def test_the_scenario_1_report_says_whether_the_issues_numbers_are_reached() -> None:
    """The thesis' 30-40 points belong to the short range (where J1 alone falls), and the two numbers to
    reach are judged, not left to the reader (the table put +30 to +40 beside every range; QA)."""
    from missions.report import THESIS, _scenario_1_section

    def table(gap_150: float, rate_200: float) -> dict[str, Any]:
        cmp = [{"sensing_range_m": r, "baseline_rate": 0.6, "treatment_rate": 0.6 + d / 100, "difference_points": d,
                "relative_percent": None, "only_baseline": 0, "only_treatment": 1, "mcnemar_p": 0.5}
               for r, d in ((150.0, gap_150), (200.0, 12.0))]
        cases = [{"objective": "j1+j2", "sensing_range_m": 200.0, "success_rate": rate_200},
                 {"objective": "j1", "sensing_range_m": 200.0, "success_rate": 0.5}]
        return {"comparisons": cmp, "cases": cases}

    good = "\n".join(_scenario_1_section(table(32.9, 0.957)))
    assert "+32.9 points, reached" in good and "95.7 % at 200 m, reached" in good
    bad = "\n".join(_scenario_1_section(table(28.6, 0.886)))
    assert "+28.6 points, not reached" in bad and "88.6 % at 200 m, not reached" in bad
    rows = [ln for ln in good.splitlines() if ln.startswith("| 1") or ln.startswith("| 2")]
    lo, hi = THESIS["scenario-1"]["improvement_points"]
    assert rows[0].endswith(f"+{lo:g} to +{hi:g} |") and rows[1].endswith("|  |")


def test_a_sweep_folder_in_use_is_refused_as_busy_before_its_rows_are_read(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """The rows were read before the folder was claimed: a second sweep was told to pass --resume (which a
    running sweep's folder refuses anyway), or with --resume read rows about to change. It is told the
    folder is busy, and by whom, whatever the folder holds."""
    from cotrack.files import claim_output_dir

    out = tmp_path / "sweep"
    out.mkdir()
    (out / sweep.RUNS_FILE).write_text('{"case": "range300-j1", "seed": 0, "ok": true}\n')
    with claim_output_dir(out, "cotrack sweep"):
        for extra in ([], ["--resume"]):
            rc, stdout, err = _main(["scenario-1", "--runs", "1", "--duration", "3", "--cases", "range300-j1",
                                     "--out", str(out), *extra], capsys)
            assert rc == 2 and f"{out}: in use by cotrack sweep (pid {os.getpid()})" in err, err
            assert "--resume" not in err


def test_a_sweep_refused_before_its_first_row_leaves_no_folder(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The folder is claimed (made, locked) first; a sweep that then stops before any row (a scheduler that
    does not answer) takes the folders it made away again."""
    out = tmp_path / "a" / "b"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there once closed
    rc, _, err = _main(["scenario-1", "--runs", "1", "--duration", "3", "--cases", "range300-j1", "--out", str(out),
                        "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1"], capsys)
    assert rc == 2 and "Dask scheduler" in err, err
    assert not (tmp_path / "a").exists()
