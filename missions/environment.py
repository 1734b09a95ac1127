"""The numerical environment a result came from: library versions, BLAS kernels, CPU.

A mission is a deterministic function of its scenario and seed *on one
numerical environment*. The BLAS behind numpy and scipy picks its kernels by
CPU (OpenBLAS ``DYNAMIC_ARCH``; ``OPENBLAS_CORETYPE`` overrides it), kernels
of different widths round the last bit of a dot product or an eigenvalue
differently, and the closed loop is chaotic, so such a bit can send a mission
down another path (measured in docs/architecture.md, "Reproducibility across
machines"). Sweeps and benchmarks therefore record this description beside
their figures (``results.json``, ``report.md``, ``cotrack bench --json``), so
a reader knows which rows must agree bit for bit and which only statistically.
The code itself is recorded too (:func:`describe_code`: cotrack's version and,
from a git checkout, its commit and whether the tree had changes), so a
recorded sweep names the tree that produced it.

Wall-clock figures have a second dependence: the host's single-core speed,
which on a shared virtual machine varies by 2x from hour to hour (measured
here).  :func:`reference_loop_s` times a fixed pure-Python loop, so a reader
can scale a wall figure to another machine or another hour.
"""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

__all__ = ["describe_code", "describe_environment", "environment_line", "reference_loop_s", "REFERENCE_LOOP_N"]

_PACKAGES = ("numpy", "scipy", "scikit-learn", "networkx", "pymavlink")

#: Iterations of the reference loop (an integer sum in a function: 0.11-0.16 s on the 2-core development VM).
REFERENCE_LOOP_N = 3_000_000


def reference_loop_s(repeats: int = 3, n: int = REFERENCE_LOOP_N) -> float:
    """Seconds of a fixed pure-Python loop (``n`` integer additions), the best of ``repeats``.

    The interpreter's speed on this host now: cotrack's missions are
    interpreter-bound (small arrays, many calls), so their wall time scales
    with this figure.  The best of a few runs is the least disturbed by
    other processes; a benchmark records it before and after its work
    (``environment.reference_loop_s``), and a large difference between the
    two says the host's speed changed meanwhile.
    """
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        total = 0
        for i in range(n):
            total += i
        best = min(best, time.perf_counter() - t0)
    return round(best, 4)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _git(root: Path, *args: str) -> str | None:
    """``git -C root args`` stdout, stripped; None when git is missing, fails or takes over 5 s.

    ``--no-optional-locks``: a status never takes the index lock a user's own git command may want.
    """
    try:
        done = subprocess.run(["git", "--no-optional-locks", "-C", str(root), *args], capture_output=True,
                              text=True, timeout=5.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def describe_code() -> dict[str, Any]:
    """Which cotrack produced a result: ``version`` and, from a git checkout, ``commit`` and ``modified``.

    ``commit`` is the checkout's HEAD and ``modified`` whether tracked files
    differed from it (the result then came from uncommitted code; new
    untracked files are not counted); ``commit`` is None for an installed
    copy outside a git checkout, or without git, and ``modified`` None when
    it could not be told.  A sweep takes it before its missions run; the
    rows a ``--resume`` kept came from earlier invocations, whose code is
    not recorded (their ``config_sha256`` must match).
    """
    try:
        version = importlib.metadata.version("cotrack")
    except importlib.metadata.PackageNotFoundError:
        version = None
    root = Path(__file__).resolve().parent.parent  # the tree holding cotrack/ and missions/
    commit = _git(root, "rev-parse", "HEAD") if (root / ".git").exists() else None
    status = _git(root, "status", "--porcelain", "--untracked-files=no") if commit else None
    return {"version": version, "commit": commit, "modified": None if status is None else bool(status)}


def describe_environment() -> dict[str, Any]:
    """Python and library versions, the BLAS libraries with their CPU kernels, the CPU model, and the code.

    Returns
    -------
    dict
        ``python``, ``packages`` (name -> version), ``blas`` (one entry per
        loaded BLAS: ``library``, ``version``, ``kernel``), ``cpu``, and
        ``code`` (:func:`describe_code`).
    """
    import numpy  # noqa: F401  (loads numpy's and scipy's BLAS so that threadpoolctl sees them)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info

    packages = {}
    for name in _PACKAGES:
        try:
            packages[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            packages[name] = None
    blas = sorted({(str(i.get("internal_api")), str(i.get("version")), str(i.get("architecture")))
                   for i in threadpool_info() if i.get("user_api") == "blas"})
    return {"python": platform.python_version(), "packages": packages,
            "blas": [{"library": lib, "version": ver, "kernel": arch} for lib, ver, arch in blas],
            "cpu": _cpu_model(), "code": describe_code()}


def _commit_text(code: dict[str, Any]) -> str:
    """`` at commit 0123456789ab`` and whether it had changes, or "" without a commit."""
    if not code.get("commit"):
        return ""
    changes = {True: " with uncommitted changes", False: "", None: " (changes unknown)"}[code.get("modified")]
    return f" at commit {code['commit'][:12]}{changes}"


def environment_line(env: dict[str, Any]) -> str:
    """One line for a report: ``Python 3.11.7, numpy 2.4.6, ..., OpenBLAS 0.3.30 (Haswell kernels), CPU``."""
    pk = ", ".join(f"{k} {v}" for k, v in env.get("packages", {}).items() if v)
    blas = ", ".join(f"{b['library']} {b['version']} ({b['kernel']} kernels)" for b in env.get("blas", []))
    line = f"Python {env.get('python')}, {pk}; BLAS {blas or 'n/a'}; CPU {env.get('cpu')}"
    code = env.get("code")
    if code:
        line += f"; cotrack {code.get('version') or '(version unknown)'}{_commit_text(code)}"
    if env.get("code_at_finish"):
        line += f"; at its end the tree was{_commit_text(env['code_at_finish']) or ' no git checkout'}"
    ref = env.get("reference_loop_s")
    if ref:
        line += (f"; host speed: a {REFERENCE_LOOP_N:,}-step Python loop took {ref['before']:.3f} s before "
                 f"and {ref['after']:.3f} s after (wall times scale with it)")
    return line
