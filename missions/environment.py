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
"""

from __future__ import annotations

import importlib.metadata
import platform
from typing import Any

__all__ = ["describe_environment", "environment_line"]

_PACKAGES = ("numpy", "scipy", "scikit-learn", "networkx", "pymavlink")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def describe_environment() -> dict[str, Any]:
    """Python and library versions, the BLAS libraries with their CPU kernels, and the CPU model.

    Returns
    -------
    dict
        ``python``, ``packages`` (name -> version), ``blas`` (one entry per
        loaded BLAS: ``library``, ``version``, ``kernel``), ``cpu``.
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
            "cpu": _cpu_model()}


def environment_line(env: dict[str, Any]) -> str:
    """One line for a report: ``Python 3.11.7, numpy 2.4.6, ..., OpenBLAS 0.3.30 (Haswell kernels), CPU``."""
    pk = ", ".join(f"{k} {v}" for k, v in env.get("packages", {}).items() if v)
    blas = ", ".join(f"{b['library']} {b['version']} ({b['kernel']} kernels)" for b in env.get("blas", []))
    return f"Python {env.get('python')}, {pk}; BLAS {blas or 'n/a'}; CPU {env.get('cpu')}"
