"""Output files written whole (cotrack/files.py), and what a full disk does to the in-process commands.

A full disk is emulated without root with ``RLIMIT_FSIZE`` in a child process
(writes past the limit fail with ``EFBIG``, "File too large", exactly where
``ENOSPC`` would), and at unit level by a writer that raises ``ENOSPC``.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cotrack.files import (file_in_the_way, is_disk_full, json_default, os_error_text, output_dir_refusal,
                           write_atomic, write_json)
from missions.executors import Outcome, SweepExecutor
from missions.text import plural

REPO = Path(__file__).resolve().parents[1]


def test_write_atomic_replaces_whole_and_returns_the_path(tmp_path: Path) -> None:
    p = tmp_path / "a" / "b.txt"  # missing parents are created
    assert write_atomic(p, "one\n") == p and p.read_text() == "one\n"
    write_atomic(p, b"two\n")
    write_atomic(p, lambda tmp: tmp.write_text("three\n"))
    assert p.read_text() == "three\n" and sorted(x.name for x in p.parent.iterdir()) == ["b.txt"]


def test_a_failed_write_keeps_the_old_file_leaves_no_temporary_and_names_the_target(tmp_path: Path) -> None:
    p = tmp_path / "summary.json"
    write_json(p, {"ok": 1})

    def full_disk(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError) as info:
        write_atomic(p, full_disk)
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(p)
    assert os_error_text(info.value) == f"{p}: No space left on device"
    assert json.loads(p.read_text()) == {"ok": 1} and [x.name for x in tmp_path.iterdir()] == ["summary.json"]
    with pytest.raises(KeyboardInterrupt):  # any interruption: still no temporary file
        write_atomic(p, lambda tmp: (tmp.write_text("x"), (_ for _ in ()).throw(KeyboardInterrupt)))
    assert [x.name for x in tmp_path.iterdir()] == ["summary.json"]


def test_a_fifo_target_is_written_into_and_stays_a_fifo(tmp_path: Path) -> None:
    """A device or pipe given as an output (``--stats /dev/null``, a FIFO) is written into, never replaced by a
    regular file (the rename turned /dev/full into one for everyone, as root)."""
    import stat
    import threading

    from cotrack.service import OUTPUT_WHOLE, OutputPath, output_refusal

    fifo = tmp_path / "stats.pipe"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    assert output_refusal(OutputPath("--stats", str(fifo), OUTPUT_WHOLE)) is None
    write_json(fifo, {"a": 1})
    reader.join(10)
    assert json.loads(got[0]) == {"a": 1}
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and sorted(p.name for p in tmp_path.iterdir()) == ["stats.pipe"]


def test_dev_stdout_redirected_to_a_log_is_appended_to_not_replaced(tmp_path: Path) -> None:
    """``--stats /dev/stdout >> log``: /dev/stdout is then a link to the log; the rename through it replaced the
    log by the JSON (its earlier lines lost) and the later prints went to the unlinked old file."""
    code = ("import sys\nfrom cotrack.files import write_json\nprint('before')\n"
            "write_json('/dev/stdout', {'a': 1})\nprint('after', flush=True)\n")
    for mode in ("a", "w"):  # `>> log` and `> log`: the shell's offset is the process's, not the file's end
        log = tmp_path / "log.txt"
        log.write_text("earlier\n")
        with log.open(mode) as f:
            if mode == "w":
                f.write("earlier\n")
                f.flush()
            r = subprocess.run([sys.executable, "-c", code], stdout=f, stderr=subprocess.PIPE, text=True,
                               timeout=60)
        assert r.returncode == 0, r.stderr
        text = log.read_text()
        assert text.startswith("earlier\nbefore\n{") and text.endswith("}\nafter\n"), (mode, text)
        assert json.loads(text[len("earlier\nbefore\n"):-len("after\n")]) == {"a": 1}
        assert sorted(p.name for p in tmp_path.iterdir()) == ["log.txt"]


def test_a_symbolic_link_is_written_through(tmp_path: Path) -> None:
    real = tmp_path / "real.json"
    real.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    write_json(link, {"b": 2})
    assert link.is_symlink() and json.loads(real.read_text()) == {"b": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "real.json"]


def test_a_file_in_the_way_of_an_output_folder_is_found_without_creating_anything(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    assert file_in_the_way(tmp_path / "f") == tmp_path / "f"
    assert file_in_the_way(tmp_path / "f" / "a" / "b") == tmp_path / "f"  # a file above the folder
    assert file_in_the_way(tmp_path / "new" / "deeper") is None and not (tmp_path / "new").exists()
    assert file_in_the_way(tmp_path) is None
    assert output_dir_refusal(tmp_path / "f" / "a") == f"cannot use the output directory {tmp_path / 'f' / 'a'}: " \
                                                      "Not a directory"
    (tmp_path / "out" / "summary.json").mkdir(parents=True)
    assert output_dir_refusal(tmp_path / "out", files=("trace.csv", "summary.json")) == \
        f"cannot write {tmp_path / 'out' / 'summary.json'}: Is a directory"
    assert output_dir_refusal(tmp_path / "out", files=("trace.csv",)) is None


def test_json_default_converts_numpy_and_sets_and_refuses_the_rest() -> None:
    text = json.dumps({"a": np.float64(1.5), "b": np.arange(3), "c": {2}, "d": np.int32(4)}, default=json_default)
    assert json.loads(text) == {"a": 1.5, "b": [0, 1, 2], "c": [2], "d": 4}
    with pytest.raises(TypeError, match="object is not JSON serialisable"):
        json.dumps(object(), default=json_default)
    assert os_error_text(OSError(errno.EIO, "Input/output error")) == "Input/output error"
    assert is_disk_full(OSError(errno.ENOSPC, "x")) and is_disk_full(OSError(errno.EFBIG, "x"))
    assert not is_disk_full(OSError(errno.ENOENT, "x")) and not is_disk_full(ValueError("x"))


def _with_file_size_limit(limit: int, code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """Run ``code`` in a child whose files cannot grow past ``limit`` bytes (a disk that fills up)."""
    prelude = ("import resource, signal, sys\n"
               "from cotrack.mavlink.dialect import load_dialect\n"
               "load_dialect()  # its cache is generated (and bigger than the limit) on a fresh machine\n"
               "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of the signal\n"
               f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, timeout=300,
                          cwd=cwd, env=env)


def test_cotrack_run_on_a_full_disk_says_so_in_one_line_and_keeps_whole_trace_rows(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = _with_file_size_limit(40_000, "from missions.cli import main\n"
                                      f"sys.exit(main(['run', 'demo', '--out', {str(out)!r}, '--quiet']))\n",
                              tmp_path)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip() == f"cotrack run: error: {out / 'trace.csv'}: File too large"
    text = (out / "trace.csv").read_text()
    lines = text.splitlines()
    assert text.endswith("\n") and len(lines) > 10  # the rows that fitted, every one whole
    assert len({len(line.split(",")) for line in lines}) == 1
    assert not (out / "summary.json").exists() and not list(out.glob("*.tmp"))


def test_sweep_on_a_full_disk_stops_at_once_keeps_whole_rows_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    args = ["scenario-1", "--runs", "6", "--duration", "3", "--workers", "1", "--cases", "range150-j1",
            "--no-figures", "--out", str(out)]
    limit = 2_500  # bytes per file: sweep.json (1.6 kB) fits, runs.jsonl holds three rows of about 700
    r = _with_file_size_limit(limit, f"from missions.sweep import main\nsys.exit(main({args!r}))\n", tmp_path)
    assert (out / "sweep.json").stat().st_size < limit, "sweep.json grew past the limit: raise it"
    assert r.returncode == 1, r.stderr
    err = r.stderr.strip()
    assert err.startswith(f"cotrack sweep: error: {out / 'runs.jsonl'}: File too large;") and "--resume" in err
    assert len(err.splitlines()) == 1
    text = (out / "runs.jsonl").read_text()
    kept = [json.loads(line) for line in text.splitlines()]
    assert text.endswith("\n") and 1 <= len(kept) < 6
    assert not (out / "results.csv").exists() and not (out / "report.md").exists()
    done = subprocess.run([sys.executable, "-m", "missions.sweep", *args, "--resume"], capture_output=True,
                          text=True, timeout=300, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    assert f"{plural(6 - len(kept), 'run')} in" in done.stdout and (out / "report.md").exists()


class _Recording(SweepExecutor):
    """Runs the tasks in this process, in order, and records whether it was cancelled."""

    kind = "recording-test"

    def __init__(self) -> None:
        self.cancelled = False

    @property
    def workers(self) -> int:
        return 1

    def run_unordered(self, fn, items):
        for i, item in enumerate(items):
            if self.cancelled:
                return
            try:  # as the process pool and Dask hand over a task's exception
                yield Outcome(i, value=fn(item))
            except Exception as exc:
                yield Outcome(i, error=exc)

    def cancel(self) -> None:
        self.cancelled = True

    def close(self) -> None:
        pass


class _NoRoomForRunFiles:
    """A runner whose run directories have no room: what a full /tmp does to a Scenario II mission."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, scenario, out_dir, **kw):
        self.calls += 1
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(Path(out_dir) / "trace.csv"))


def test_a_worker_that_finds_no_room_stops_the_sweep_and_cancels_the_rest(tmp_path: Path) -> None:
    """Disk full inside a mission is no error row of that environment: the sweep cancels and says why."""
    from missions import sweep

    ex, runner = _Recording(), _NoRoomForRunFiles()
    with pytest.raises(OSError) as info:
        sweep.run_sweep("scenario-1", runs=4, duration=3.0, executor=ex, runner=runner, out=tmp_path,
                        cases=["range150-j1"], figures=False, keep_runs=True)
    assert info.value.errno == errno.ENOSPC and info.value.filename.endswith("trace.csv")
    assert ex.cancelled and runner.calls == 1
    assert sweep.read_rows(tmp_path / sweep.RUNS_FILE) == []  # no error row blames the environment


def test_an_interrupt_inside_a_buffered_write_keeps_the_file_whole_and_the_writer_usable(tmp_path: Path,
                                                                                      monkeypatch) -> None:
    """Ctrl-C right after a partial write (before it is counted): the torn record is cut, the rest follows."""
    from cotrack.mavlink import transport
    from cotrack.mavlink.transport import LineWriter

    class InterruptedOnce:
        def __getattr__(self, name):
            return getattr(os, name)

        def write(self, fd, data):
            os.write(fd, bytes(data[:7]))  # "t,x\n0,1" of the batch reaches the file ...
            monkeypatch.setattr(transport, "os", os)
            del data
            raise KeyboardInterrupt  # ... and the interrupt comes before the count

    path = tmp_path / "t.csv"
    w = LineWriter(path, header="t,x", flush_interval_s=1e9)
    for k in range(3):
        w.write_row([k, 10 + k])
    monkeypatch.setattr(transport, "os", InterruptedOnce())
    with pytest.raises(KeyboardInterrupt):
        w.flush()
    assert path.read_text() == "t,x\n"  # the torn row is cut
    w.close()  # no BufferError; the rest is written once
    assert path.read_text() == "t,x\n0,10\n1,11\n2,12\n" and w.error is None and w.records == 4
    assert w.bytes == path.stat().st_size


def test_sigterm_stops_cotrack_run_like_ctrl_c_leaving_whole_rows_and_no_stale_outputs(tmp_path: Path) -> None:
    """A batch system's SIGTERM: exit 143 (128 + SIGTERM, as a shell reports it) with one line, the trace
    flushed to its last whole row, and no
    summary of an earlier run in the directory passing for this one's."""
    import signal
    import time

    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text('{"earlier": true}\n')
    p = subprocess.Popen([sys.executable, "-m", "missions.cli", "run", "urban-5x9", "--duration", "600",
                          "--out", str(out), "--quiet", "--no-figures"], stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)})
    trace = out / "trace.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not trace.exists() or trace.read_text().count("\n") < 3):
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143, err
    assert err.strip() == f"cotrack: stopped by SIGTERM; the trace up to there is in {out}/trace.csv"
    text = trace.read_text()
    lines = text.splitlines()
    assert text.endswith("\n") and len(lines) >= 3 and len({len(x.split(",")) for x in lines}) == 1
    assert float(lines[-1].split(",")[0]) < 600.0 and not (out / "summary.json").exists()


def test_a_run_whose_last_outputs_fail_leaves_no_summary(tmp_path: Path, monkeypatch) -> None:
    """summary.json is written last: a run whose figures (or filter record) met a full disk has none, so
    no summary says "success" beside missing outputs; the trace keeps its rows."""
    import errno

    import missions.figures as figures
    from cotrack.config import load_scenario
    from missions.runner import RUN_OUTPUTS, run_mission

    def full(out, data):
        raise OSError(errno.ENOSPC, "No space left on device", str(out / "map.png"))

    monkeypatch.setattr(figures, "write_all", full)
    out = tmp_path / "run"
    with pytest.raises(OSError) as exc:
        run_mission(load_scenario("demo", {"mission.duration_s": 5.0}), out, figures=True)
    assert exc.value.errno == errno.ENOSPC
    assert not (out / "summary.json").exists() and (out / "bearings.csv").exists()
    assert (out / "trace.csv").read_text().count("\n") > 10
    monkeypatch.undo()
    run_mission(load_scenario("demo", {"mission.duration_s": 5.0}), out, figures=True)
    assert all((out / name).exists() for name in RUN_OUTPUTS)
