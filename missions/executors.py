"""Where the missions of a sweep run: a local process pool or a Dask cluster, behind one interface.

:class:`SweepExecutor` runs one picklable function over a list of items and
yields an :class:`Outcome` per item *as it completes* (completion order is
the executor's business; :mod:`missions.sweep` sorts results by key, so the
number and kind of workers never changes a table).

* :class:`LocalExecutor`: :class:`concurrent.futures.ProcessPoolExecutor`
  with the ``forkserver`` start method where available (``spawn``
  elsewhere): no worker inherits the parent's threads, locks or open
  files, which ``fork`` would copy mid-state. Workers ignore SIGINT so a
  Ctrl-C reaches only the parent, which then cancels what is queued and
  terminates the workers it started.
* :class:`DaskExecutor`: an existing ``dask.distributed`` cluster
  (``distributed.Client(address)``, ``client.submit`` / ``as_completed``),
  or an in-process ``LocalCluster`` for tests. Connecting fails fast (a
  short timeout) with one :class:`ExecutorError`. Each worker needs the
  ``cotrack`` package installed; one thread per worker process suits the
  missions (they hold the GIL most of the time).

:func:`make_executor` picks one from the command-line options.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any

from missions.text import plural

__all__ = ["Outcome", "ExecutorError", "SweepExecutor", "LocalExecutor", "DaskExecutor", "make_executor",
           "available_cores"]


class ExecutorError(RuntimeError):
    """The executor cannot run anything (bad worker count, unreachable scheduler, no workers)."""


@dataclass(frozen=True)
class Outcome:
    """One finished item: ``value`` when it returned, ``error`` when the executor could not get a result.

    ``index`` is the item's position in the submitted sequence.
    """

    index: int
    value: Any = None
    error: BaseException | None = None


def available_cores() -> int:
    """CPU cores this process may use (the affinity mask on Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class SweepExecutor(ABC):
    """Runs ``fn(item)`` for many items in parallel; see the module docstring."""

    kind: str = "abstract"

    @property
    @abstractmethod
    def workers(self) -> int:
        """How many items run at once (worker processes or threads)."""

    @abstractmethod
    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        """Submit every item (in order, earliest first) and yield outcomes as they complete."""

    @abstractmethod
    def cancel(self) -> None:
        """Drop what has not started and stop what is running (after an interrupt)."""

    @abstractmethod
    def close(self) -> None:
        """Release the workers or the connection (idempotent)."""

    def describe(self) -> str:
        return f"{self.kind}, {plural(self.workers, 'worker')}"

    def __enter__(self) -> "SweepExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------ local


def _ignore_sigint() -> None:
    """Pool worker initialiser: Ctrl-C is the parent's to handle (it cancels and terminates us)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _start_method() -> str:
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


class LocalExecutor(SweepExecutor):
    """A process pool on this machine.

    Parameters
    ----------
    workers : int, optional
        Worker processes (default: :func:`available_cores`).
    start_method : {"forkserver", "spawn"}, optional
        Default ``forkserver`` where the platform has it, else ``spawn``.
    """

    kind = "local"

    def __init__(self, workers: int | None = None, start_method: str | None = None) -> None:
        n = available_cores() if workers is None else workers
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ExecutorError(f"--workers must be a positive integer (got {workers!r})")
        method = start_method or _start_method()
        if method not in ("forkserver", "spawn"):
            raise ExecutorError(f"start method must be 'forkserver' or 'spawn' (got {method!r})")
        self._workers = n
        self._context = multiprocessing.get_context(method)
        self._pool: ProcessPoolExecutor | None = None
        self._futures: list[Future[Any]] = []

    @property
    def workers(self) -> int:
        return self._workers

    def describe(self) -> str:
        return f"local process pool ({self._context.get_start_method()}), {plural(self._workers, 'worker')}"

    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        if not items:
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=min(self._workers, len(items)),
                                             mp_context=self._context, initializer=_ignore_sigint)
        index: dict[Future[Any], int] = {}
        for i, item in enumerate(items):
            fut = self._pool.submit(fn, item)
            index[fut] = i
        self._futures = list(index)
        for fut in as_completed(index):
            i = index.pop(fut)
            try:
                yield Outcome(i, value=fut.result())
            except Exception as exc:  # a worker died (BrokenProcessPool) or the result did not unpickle
                yield Outcome(i, error=exc)

    def cancel(self) -> None:
        pool = self._pool
        if pool is None:
            return
        for fut in self._futures:
            fut.cancel()
        # The processes are ours: stop the running missions rather than wait for them.
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5.0)
        self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


# ------------------------------------------------------------------ dask


class DaskExecutor(SweepExecutor):
    """A ``dask.distributed`` cluster.

    Parameters
    ----------
    target : str or distributed.Client or cluster
        A scheduler address (``tcp://host:port``); an existing ``Client``
        (not closed by :meth:`close`); or a cluster object such as
        ``LocalCluster`` (a client is opened on it and closed by :meth:`close`).
    connect_timeout : float
        Seconds to reach the scheduler and to wait for a first worker.
    """

    kind = "dask"

    def __init__(self, target: Any, connect_timeout: float = 5.0) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ExecutorError("--scheduler needs dask.distributed (pip install 'cotrack[dist]')") from None
        self._owns = not isinstance(target, Client)
        self._address = target if isinstance(target, str) else getattr(target, "scheduler_address", "cluster")
        try:
            if isinstance(target, Client):
                self.client = target
            else:
                self.client = Client(target, timeout=connect_timeout, set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise ExecutorError(f"cannot connect to the Dask scheduler at {self._address} "
                                f"within {connect_timeout:g} s: {exc}") from None
        try:
            self.client.wait_for_workers(1, timeout=connect_timeout)
        except (OSError, TimeoutError) as exc:
            self.close()
            raise ExecutorError(f"the Dask scheduler at {self._address} has no workers "
                                f"(waited {connect_timeout:g} s): {exc}") from None
        self._futures: list[Any] = []

    @property
    def workers(self) -> int:
        return max(1, int(sum(self.client.nthreads().values())))

    def describe(self) -> str:
        n_proc = len(self.client.nthreads())
        return (f"dask cluster {self._address}, {plural(n_proc, 'worker process', 'worker processes')}, "
                f"{plural(self.workers, 'thread')}")

    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        from distributed import as_completed as dask_as_completed

        if not items:
            return
        prefix = f"cotrack-sweep-{uuid.uuid4().hex[:12]}"
        index: dict[str, int] = {}
        futures = []
        for i, item in enumerate(items):
            # Higher priority runs first: keep the submission order (earliest seeds first).
            fut = self.client.submit(fn, item, key=f"{prefix}-{i}", pure=False, priority=-i)
            index[fut.key] = i
            futures.append(fut)
        self._futures = futures
        for fut in dask_as_completed(futures, loop=self.client.loop):
            i = index[fut.key]
            try:
                value = fut.result()
            except Exception as exc:  # worker lost (KilledWorker), cancelled, deserialisation
                yield Outcome(i, error=exc)
            else:
                yield Outcome(i, value=value)
            finally:
                fut.release()  # free the result on the cluster as soon as we hold it

    def cancel(self) -> None:
        if self._futures:
            try:
                self.client.cancel(self._futures)
            except Exception:  # the connection may already be gone; nothing else to stop
                pass
            self._futures = []

    def close(self) -> None:
        if self._owns and getattr(self, "client", None) is not None:
            self.client.close()
            self.client = None  # type: ignore[assignment]
            self._owns = False


def make_executor(workers: int | None = None, scheduler: str | None = None, *,
                  connect_timeout: float = 5.0) -> SweepExecutor:
    """The executor the options ask for: Dask when ``scheduler`` is given, else a local pool.

    ``workers`` sizes the local pool only; a cluster brings its own workers.
    """
    if scheduler:
        return DaskExecutor(scheduler, connect_timeout=connect_timeout)
    return LocalExecutor(workers)
