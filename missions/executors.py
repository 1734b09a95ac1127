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
  terminates the workers it started. SIGTERM unwinds a worker's running
  item (its ``finally`` blocks run: a run's temporary directory is removed)
  before the worker exits, and a worker whose sweep is gone (killed with
  SIGKILL) stops itself the same way within about a second, instead of
  waiting for work forever (holding the terminal's or a pipe's stdout). A
  worker that dies (killed, out of memory) breaks the pool:
  :meth:`LocalExecutor.run_unordered` raises :class:`ExecutorBroken`.
* :class:`DaskExecutor`: an existing ``dask.distributed`` cluster
  (``distributed.Client(address)``, ``client.submit`` / ``as_completed``),
  or an in-process ``LocalCluster`` for tests. Connecting fails fast with
  one :class:`ExecutorError`: before a ``Client`` is made, the address is
  parsed and asked for its identity under a deadline of its own
  (``Client`` waits forever for a handshake from a port that accepts and
  says nothing, and reads a banner as a frame length). Each worker needs
  the ``cotrack`` package installed; one thread per worker process suits
  the missions (they hold the GIL most of the time).

:func:`make_executor` picks one from the command-line options.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import socket
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from missions.text import plural

__all__ = ["Outcome", "ExecutorError", "ExecutorBroken", "SweepExecutor", "LocalExecutor", "DaskExecutor",
           "make_executor", "available_cores", "check_timeout"]


class ExecutorError(RuntimeError):
    """The executor cannot run anything (bad worker count, unreachable scheduler, no workers)."""


class ExecutorBroken(RuntimeError):
    """The executor lost its workers while running: nothing submitted can finish on it any more.

    A state of this machine (a worker killed, out of memory), not a fault of
    the items still queued: they never ran and must not be reported as failed.
    """


def check_timeout(value: Any, flag: str = "--connect-timeout") -> float:
    """``value`` as seconds if it is a positive finite number, else :class:`ExecutorError` naming ``flag``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if not ok:
        raise ExecutorError(f"{flag} must be a positive finite number of seconds (got {value!r})")
    return float(value)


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


#: Seconds between a pool worker's checks that its parent still runs.
PARENT_POLL_S = 1.0
#: Seconds a stopping worker gives its running item to unwind before it exits regardless.
STOP_GRACE_S = 10.0
#: Exit status of a worker stopped by SIGTERM (or by the loss of its parent), as a shell reports SIGTERM.
STOP_EXIT = 128 + int(signal.SIGTERM)


class _WorkerStop(BaseException):
    """Raised in a pool worker's running item by SIGTERM: not an ``Exception``, so no mission catches it."""


#: The pool worker's state: is an item running (SIGTERM must unwind it), has a stop begun.
_WORKER = {"busy": False, "stopping": False}


def _on_sigterm(signum: int, frame: Any) -> None:
    """A pool worker's SIGTERM: unwind the running item (its clean-up runs), or exit at once when idle."""
    if _WORKER["stopping"]:
        return  # already unwinding: a second signal must not interrupt the clean-up
    _WORKER["stopping"] = True
    if not _WORKER["busy"]:
        os._exit(STOP_EXIT)
    raise _WorkerStop()


def _proc_stat(pid: int) -> tuple[str, str] | None:
    """``(state, start time)`` of process ``pid`` from ``/proc`` (Linux), or None when there is no such process."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()  # the name may hold spaces
    except (OSError, IndexError):
        return None
    return fields[0], fields[19]


def _alive_check(pid: int) -> Callable[[], bool]:
    """A test of whether process ``pid``, as it is now, still runs.

    On Linux from ``/proc``: a zombie is dead (a killed sweep stays one until
    its parent reaps it, while ``kill(pid, 0)`` still succeeds), and a process
    with another start time is another process that reused the pid. Elsewhere
    ``kill(pid, 0)``.
    """
    if Path("/proc/self/stat").exists():
        first = _proc_stat(pid)
        if first is None:
            return lambda: False  # gone before this worker started
        return lambda: (now := _proc_stat(pid)) is not None and now[0] not in "ZX" and now[1] == first[1]

    def signal_zero() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # exists, another user's
            return True
        return True

    return signal_zero


def _watch_parent(parent_alive: Callable[[], bool], poll_s: float) -> None:
    """Stop this worker once the process that started the pool is gone.

    Nobody will read a result any more, and the worker's blocking read of the
    task queue never ends by itself (every worker holds that queue's writing
    end too). Nor does the forkserver (the worker's parent) go: it waits for
    every holder of its "alive" pipe, and its children, this worker, hold one.
    So the sweep's own process is watched.
    """
    while parent_alive():
        time.sleep(poll_s)
    os.kill(os.getpid(), signal.SIGTERM)  # unwinds the running item in the main thread (_on_sigterm)
    time.sleep(STOP_GRACE_S)
    os._exit(STOP_EXIT)  # the item did not unwind (stuck in native code): exit anyway


def _init_worker(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """Pool worker initialiser: Ctrl-C is the parent's to handle (it cancels and terminates us);
    SIGTERM unwinds the running item; a watchdog stops the worker when the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    threading.Thread(target=_watch_parent, args=(_alive_check(parent_pid), poll_s), daemon=True,
                     name="cotrack-parent-watch").start()


def _call(fn: Callable[[Any], Any], item: Any) -> Any:
    """Run one item in a pool worker; after a SIGTERM (once the item has unwound) the worker exits."""
    try:
        _WORKER["busy"] = True  # inside the try: a SIGTERM before this line finds the worker idle
        return fn(item)
    except _WorkerStop:
        os._exit(STOP_EXIT)  # the item's ``finally`` blocks have run; its result would have no reader
    finally:
        _WORKER["busy"] = False
        if _WORKER["stopping"]:  # the item swallowed the stop: exit all the same
            os._exit(STOP_EXIT)


#: What multiprocessing's forkserver reports for a child whose exit status it could not read.
_FORKSERVER_UNKNOWN = 255


def _dead_worker_text(procs: Sequence[Any]) -> str:
    """Which worker died and how, from the exit codes of the pool's processes (``"a worker process"``
    when none can be told apart from those the pool then stopped itself)."""
    # A signal's death first: the pool may have started a replacement that then exited with a status of
    # its own as the pool broke (status 255 seen beside the SIGKILLed worker), which is not the cause.
    dead = [p for p in procs if p.exitcode is not None and p.exitcode not in (0, STOP_EXIT)]
    if not dead:
        return "a worker process"
    p = min(dead, key=lambda q: q.exitcode >= 0)  # the first killed by a signal, else the first that exited
    code = p.exitcode
    if code < 0:
        try:
            how = f"killed by {signal.Signals(-code).name}"
        except ValueError:
            how = f"killed by signal {-code}"
    elif code == _FORKSERVER_UNKNOWN:
        # multiprocessing's forkserver child: 255 when the forkserver could not pass the status on (seen
        # for a SIGKILLed worker on a loaded host)
        how = "died; the forkserver could not tell how, status 255"
    else:
        how = f"exited with status {code}"
    return f"worker process {p.pid} ({how})"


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
        self._procs: list[Any] = []

    @property
    def workers(self) -> int:
        return self._workers

    def describe(self) -> str:
        return f"local process pool ({self._context.get_start_method()}), {plural(self._workers, 'worker')}"

    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        """See :meth:`SweepExecutor.run_unordered`.

        Raises
        ------
        ExecutorBroken
            A worker process died: the pool fails every item not yet returned,
            those that never started included, so they are not yielded.
        """
        if not items:
            return
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=min(self._workers, len(items)),
                                             mp_context=self._context, initializer=_init_worker,
                                             initargs=(os.getpid(),))
        index: dict[Future[Any], int] = {}
        for i, item in enumerate(items):
            fut = self._pool.submit(_call, fn, item)
            index[fut] = i
        self._futures = list(index)
        # kept to say which worker died: the pool forgets its processes once it is broken
        self._procs = list(getattr(self._pool, "_processes", {}).values())
        for fut in as_completed(index):
            i = index.pop(fut)
            try:
                yield Outcome(i, value=fut.result())
            except BrokenProcessPool as exc:
                raise ExecutorBroken(f"{_dead_worker_text(self._procs)} of the local pool died") from exc
            except Exception as exc:  # the item raised, or its result did not unpickle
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
                p.terminate()  # SIGTERM: the running mission unwinds (its temporary directory goes), then exits
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():  # stuck in native code: the clean-up is not worth a hung Ctrl-C
                p.kill()
                p.join(timeout=5.0)
        self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


# ------------------------------------------------------------------ dask


def _address_problem(address: str) -> str | None:
    """Why ``address`` is not a scheduler address ``distributed`` can dial, in a few words, or None."""
    from distributed.comm import registry
    from distributed.comm.addressing import get_address_host_port, parse_address

    try:
        scheme, _ = parse_address(address)
        registry.get_backend(scheme)
        if scheme in ("tcp", "tls"):
            _, port = get_address_host_port(address)
            if not 0 < port < 65536:
                return f"port {port} is not between 1 and 65535"
    except ValueError as exc:  # "unknown address scheme ...", "missing port number ...", a port not a number
        return str(exc)
    return None


class _Unreachable(Exception):
    """Nothing at all listens at the address (its text says what): known at once, not at the deadline."""


def _dial(address: str, timeout: float) -> None:
    """One plain TCP connection to a ``tcp://`` ``address``; raises :class:`_Unreachable` if refused.

    A refused port is known at once, but ``distributed``'s connect retries it
    until its timeout and then says only that it timed out (session 13); an
    unknown host likewise.  Not for ``tls://``: the scheduler would log a
    failed TLS handshake.  A port that drops the packets just waits: the
    probe's deadline reports it.
    """
    from distributed.comm.addressing import get_address_host_port, parse_address

    if parse_address(address)[0] != "tcp":
        return
    host, port = get_address_host_port(address)
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except ConnectionRefusedError:
        raise _Unreachable(f"connection refused (nothing listens on {host} port {port})") from None
    except socket.gaierror as exc:
        raise _Unreachable(f"cannot resolve the host {host!r} ({exc.strerror or exc})") from None
    except TimeoutError:  # an OSError too, but no proof that nothing listens: the probe's deadline says it
        raise
    except OSError as exc:  # unreachable network or host
        raise _Unreachable(exc.strerror or str(exc)) from None


async def _ask_identity(address: str, timeout: float) -> Any:
    """The ``identity`` reply of whatever listens at ``address`` (a scheduler's names its type)."""
    from distributed.comm import connect
    from distributed.security import Security

    # the TLS settings of the Dask configuration, as the Client takes them (nothing for tcp://)
    comm = await connect(address, timeout=timeout, **Security().get_connection_args("client"))
    try:
        await comm.write({"op": "identity"})
        return await comm.read()
    finally:
        comm.abort()


def _identity_problem(reply: Any) -> str | None:
    """Why ``identity``'s outcome (a reply, or the exception that ended the exchange) is no scheduler's."""
    if isinstance(reply, TimeoutError):  # asyncio.wait_for's deadline (asyncio.TimeoutError is TimeoutError)
        return "nothing answered as a Dask scheduler"
    if isinstance(reply, OSError):  # refused, unreachable, closed mid-handshake (CommClosedError)
        return str(reply) or type(reply).__name__
    if isinstance(reply, TypeError) and "ssl_context" in str(reply):  # tls:// with no TLS configuration
        return ("a tls:// scheduler needs Dask's TLS configuration (distributed.comm.tls in the Dask config: "
                "CA file, certificate, key)")
    if isinstance(reply, BaseException):  # bytes that are not Dask's protocol, read as frames (a banner)
        return f"what answered does not speak the Dask protocol ({type(reply).__name__})"
    if not (isinstance(reply, dict) and "Scheduler" in str(reply.get("type", ""))):
        kind = reply.get("type") if isinstance(reply, dict) else None
        return f"a {kind} answered, not a scheduler" if kind else "what answered is not a Dask scheduler"
    return None


def _probe_scheduler(address: str, timeout: float) -> tuple[str | None, bool]:
    """Why no Dask scheduler answers at ``address`` within ``timeout`` seconds (None when one does), and
    whether that was known at once (a refused port, an unknown host: :func:`_dial`).

    ``distributed.Client`` cannot be trusted with this: its handshake read has
    no deadline (a port that accepts and waits, such as the dashboard's HTTP,
    hangs it for ever), a port that sends a banner makes it allocate the banner
    read as a frame length, and a client that fails half-made spends twice its
    timeout in ``__del__`` printing tracebacks. The dial and the exchange run
    in a daemon thread (the exchange on a loop of its own) joined with one
    deadline, so nothing, a slow name lookup included, can hold the command
    past it.
    """
    import asyncio

    outcome: list[Any] = []
    deadline = time.monotonic() + timeout

    def exchange() -> None:
        try:
            _dial(address, timeout)
            left = max(deadline - time.monotonic(), 0.0)
            outcome.append(asyncio.run(asyncio.wait_for(_ask_identity(address, left), left)))
        except BaseException as exc:  # reported as the reason, whatever it is (see _identity_problem)
            outcome.append(exc)

    th = threading.Thread(target=exchange, name="cotrack-dask-probe", daemon=True)
    th.start()
    th.join(timeout + 1.0)  # the loop's own deadline, plus its tear-down
    if not outcome:
        return "nothing answered as a Dask scheduler", False
    if isinstance(outcome[0], _Unreachable):
        return str(outcome[0]), True
    return _identity_problem(outcome[0]), False


class DaskExecutor(SweepExecutor):
    """A ``dask.distributed`` cluster.

    Parameters
    ----------
    target : str or distributed.Client or cluster
        A scheduler address (``tcp://host:port``); an existing ``Client``
        (not closed by :meth:`close`); or a cluster object such as
        ``LocalCluster`` (a client is opened on it and closed by :meth:`close`).
    connect_timeout : float
        Seconds to reach the scheduler and to wait for a first worker
        (positive and finite).
    """

    kind = "dask"

    def __init__(self, target: Any, connect_timeout: float = 5.0) -> None:
        connect_timeout = check_timeout(connect_timeout)
        try:
            from distributed import Client
        except ImportError:
            raise ExecutorError("--scheduler needs dask.distributed: install the dist extra "
                                "(pip install \".[dist]\" in the cotrack source tree)") from None
        self.client: Any = None
        self._owns = not isinstance(target, Client)
        self._address = target if isinstance(target, str) else getattr(target, "scheduler_address", "cluster")
        if isinstance(target, str):
            # Checked before any Client exists: a Client that fails half-made prints tracebacks for seconds.
            why = _address_problem(target)
            if why:
                raise ExecutorError(f"--scheduler {target!r} is not a scheduler address ({why}; "
                                    f"expected e.g. tcp://host:8786)")
            why, at_once = _probe_scheduler(target, connect_timeout)
            if why:
                within = "" if at_once else f" within {connect_timeout:g} s"
                raise ExecutorError(f"cannot connect to the Dask scheduler at {target}{within}: {why}")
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
        self._timeout = connect_timeout
        # The cluster's size, kept: asked again after a run whose scheduler died, it raised a traceback (QA).
        self._nthreads = dict(self.client.nthreads())

    def _cluster_threads(self) -> dict[str, int] | None:
        """The workers' threads now (the last non-empty kept for :attr:`workers`); None: the scheduler is silent."""
        try:
            threads = dict(self.client.nthreads())
        except Exception:  # noqa: BLE001 - OSError, TimeoutError, CommClosedError: the scheduler is gone
            return None
        if threads:  # the size the sweep ran on, not the empty cluster it may end with
            self._nthreads = threads
        return threads

    @property
    def workers(self) -> int:
        return max(1, int(sum(self._nthreads.values())))

    def describe(self) -> str:
        n_proc = len(self._nthreads)
        return (f"dask cluster {self._address}, {plural(n_proc, 'worker process', 'worker processes')}, "
                f"{plural(self.workers, 'thread')}")

    def run_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Outcome]:
        """See :meth:`SweepExecutor.run_unordered`.

        Raises
        ------
        ExecutorBroken
            The scheduler's connection was lost (its futures are cancelled:
            they are not yielded as failed missions), or the cluster had no
            worker, or no answering scheduler, for longer than the connect
            time-out while missions were queued (it waited for ever; QA).
        """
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
        pending = list(futures)
        quiet_since: float | None = None  # since when the cluster has had no worker, or no scheduler
        while pending:
            # One look at each future: Dask's client thread settles them meanwhile, and one finishing
            # between two looks was in neither list, its mission lost without a word (review, session 13).
            finished = [f.done() for f in pending]
            done = [f for f, d in zip(pending, finished) if d]
            if done:
                pending = [f for f, d in zip(pending, finished) if not d]
                quiet_since = None
            for fut in done:
                i = index[fut.key]
                try:
                    value = fut.result()
                except Exception as exc:  # worker lost (KilledWorker), cancelled, deserialisation
                    if isinstance(exc, CancelledError) and self.client.status != "running":
                        # the scheduler is gone: these missions never ran (not failures of theirs)
                        raise ExecutorBroken(f"the connection to the Dask scheduler at {self._address} was "
                                             f"lost ({self.client.status})") from None
                    yield Outcome(i, error=exc)
                else:
                    yield Outcome(i, value=value)
                finally:
                    fut.release()  # free the result on the cluster as soon as we hold it
            if done or not pending:
                continue
            time.sleep(_DASK_POLL_S)
            threads = self._cluster_threads()
            if threads:
                quiet_since = None
                continue
            now = time.monotonic()
            quiet_since = now if quiet_since is None else quiet_since
            if now - quiet_since > max(self._timeout, _DASK_POLL_S):
                what = "has had no workers" if threads is not None else "has not answered"
                raise ExecutorBroken(f"the Dask scheduler at {self._address} {what} for {now - quiet_since:.0f} s "
                                     f"(--connect-timeout {self._timeout:g} s)")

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
            self.client = None
            self._owns = False


#: How often a Dask sweep looks at its futures and, while none finishes, at its cluster [s].
_DASK_POLL_S = 0.2


def make_executor(workers: int | None = None, scheduler: str | None = None, *,
                  connect_timeout: float = 5.0) -> SweepExecutor:
    """The executor the options ask for: Dask when ``scheduler`` is given, else a local pool.

    ``workers`` sizes the local pool only; a cluster brings its own workers.
    """
    if scheduler:
        return DaskExecutor(scheduler, connect_timeout=connect_timeout)
    return LocalExecutor(workers)
