"""Output files written whole: a reader never sees half of one, a full disk leaves no debris.

Every summary, status, statistics, table, report and figure of cotrack goes
through :func:`write_atomic` (or :func:`write_json`): the content is written
to a temporary file beside the target and renamed over it, so a reader (the
launcher polling a status file, a person opening ``summary.json`` of a run
killed half-way) sees the old file or the new one, never a mix. When the
write fails (``ENOSPC``: disk full, a read-only place) the temporary file is
removed and the error is raised again naming the target, for the one-line
message of :func:`os_error_text`. A device or a FIFO given as the target
(``/dev/null``, ``/dev/full``, a pipe), and ``/dev/stdout`` of a redirected
process, are written into (appended to), never replaced, and a symbolic
link is written through. Append-only records (tlogs, CSV traces,
journals) are :class:`cotrack.mavlink.transport.LineWriter` and
:class:`~cotrack.mavlink.transport.TlogWriter`, which keep whole records.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import stat
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = ["write_atomic", "write_json", "json_default", "naming", "os_error_text", "DISK_FULL_ERRNOS",
           "is_disk_full", "is_special_file", "written_in_place", "file_in_the_way", "folder_in_the_way",
           "usable_output_dir", "output_dir_refusal", "RUN_OUTPUTS", "DirectoryBusy", "DirectoryLock",
           "claim_output_dir", "LOCK_NAME"]

#: The lock file a run holds in its output folder (:func:`claim_output_dir`).
LOCK_NAME = ".cotrack.lock"

#: What a mission run (``cotrack run``, ``cotrack sitl``) writes into its directory at its end, besides its
#: trace: removed when a run starts, so that an interrupted run never leaves an earlier one's beside its own.
RUN_OUTPUTS = ("summary.json", "estimator.json", "priors.csv", "bearings.csv", "estimates.csv",
               "map.png", "uncertainty.png", "links.png", "w2.png")

#: Errors that say there is no room for output (disk full, quota, file size limit), not that one file is bad.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def write_atomic(path: str | Path, data: str | bytes | Callable[[Path], object]) -> Path:
    """Write ``path`` whole: ``data`` (text, bytes, or a function that writes the given file) into a
    temporary file beside it, then renamed over it.

    Parameters
    ----------
    path : str or Path
        The file to create or replace; missing parent directories are created.
    data : str, bytes or callable
        The content, or ``writer(tmp_path)`` that writes it (e.g. a figure's ``savefig``).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    OSError
        The write or the rename failed; the temporary file is gone and the error's
        ``filename`` is ``path`` (the temporary name would only confuse).
    """
    p = Path(path)
    in_place, std_fd = _placement(p)
    if in_place:
        # A device or a pipe (/dev/null, /dev/full, a FIFO) is written into, never replaced: the rename
        # turned /dev/full into a regular file for everyone (as root; QA, session 12).
        try:
            _write_into(p, data, std_fd)
        except OSError as exc:
            raise naming(exc, p) from exc
        return p
    # Through a symbolic link to the file it names (the rename would replace the link itself).
    target = Path(os.path.realpath(p)) if p.is_symlink() else p
    # pid and thread: two processes, or two missions of one Dask worker, never share a temporary file
    tmp = target.with_name(f"{target.name}.{os.getpid()}.{threading.get_native_id()}.tmp")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(data, str):
            tmp.write_text(data)
        elif isinstance(data, (bytes, bytearray)):
            tmp.write_bytes(data)
        else:
            data(tmp)
        tmp.replace(target)
    except OSError as exc:
        _discard(tmp)
        raise naming(exc, p) from exc
    except BaseException:
        _discard(tmp)
        raise
    return p


def _discard(tmp: Path) -> None:
    """Remove a temporary file if it is there; never hide the error that brought us here."""
    with contextlib.suppress(OSError):
        tmp.unlink()


def json_default(o: Any) -> Any:
    """``json.dumps`` ``default=``: numpy scalars and arrays, sets and frozensets as plain JSON."""
    import numpy as np  # here: `cotrack --help` imports this module and needs no numpy

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset)):
        return list(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def is_special_file(path: str | Path) -> bool:
    """Whether ``path`` exists (through links) and is neither a regular file nor a folder: a device, a FIFO."""
    try:
        return _is_special(os.stat(path))
    except (OSError, ValueError):
        return False


def _is_special(st: os.stat_result) -> bool:
    return not (stat.S_ISREG(st.st_mode) or stat.S_ISDIR(st.st_mode))


def written_in_place(p: str | Path) -> bool:
    """Whether :func:`write_atomic` writes into ``p`` rather than replacing it.

    A device or a FIFO, and the file this process's stdout or stderr goes
    to: ``/dev/stdout`` of a shell redirected to a log is a link to that log,
    and the rename put the JSON in its place, losing what it held, while the
    later prints went to the unlinked old file (review, session 13).  A
    regular file elsewhere, ``/dev/shm`` included, is replaced whole.
    """
    return _placement(p)[0]


def _placement(p: str | Path) -> tuple[bool, int | None]:
    """``(written in place, the std stream's descriptor 1 or 2 if p is where it goes)``, from one ``stat``."""
    try:
        st = os.stat(p)
    except (OSError, ValueError):
        return False, None
    if _is_special(st):
        return True, None
    for fd in (1, 2):
        with contextlib.suppress(OSError):
            o = os.fstat(fd)
            if stat.S_ISREG(o.st_mode) and (o.st_dev, o.st_ino) == (st.st_dev, st.st_ino):
                return True, fd
    return False, None


def _write_into(p: Path, data: str | bytes | Callable[[Path], object], fd: int | None = None) -> None:
    """Write ``data`` straight into ``p`` (no temporary file, no rename).

    The file stdout or stderr goes to (``fd`` 1 or 2, from
    :func:`_placement`) is written through that descriptor, after what
    Python holds for it: its offset is the shell's (``>``: not the
    end of the file), and a second opening appended where the next print
    then wrote over the JSON (review, session 13).  Anything else is opened
    to append: the same as writing for a device or a pipe.
    """
    if fd is not None and isinstance(data, (str, bytes, bytearray)):
        stream = sys.stdout if fd == 1 else sys.stderr
        with contextlib.suppress(Exception):  # a closed or replaced stream: nothing of ours to flush
            stream.flush()
        raw = data.encode() if isinstance(data, str) else bytes(data)
        view = memoryview(raw)
        while view:
            view = view[os.write(fd, view):]
        return
    if isinstance(data, str):
        with open(p, "a") as f:
            f.write(data)
    elif isinstance(data, (bytes, bytearray)):
        with open(p, "ab") as f:
            f.write(data)
    else:
        data(p)


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON with :func:`write_atomic` (see :func:`json_default`)."""
    return write_atomic(path, json.dumps(obj, indent=2, default=json_default) + "\n")


def naming(exc: OSError, path: str | Path) -> OSError:
    """``exc`` again, with ``path`` as its file (what :func:`os_error_text` names)."""
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is an ``OSError`` of :data:`DISK_FULL_ERRNOS` (no output can be written)."""
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS


def os_error_text(exc: OSError) -> str:
    """One line for a user, as Unix tools say it: ``PATH: No space left on device`` (no path if none)."""
    reason = exc.strerror or str(exc)
    return f"{exc.filename}: {reason}" if exc.filename else reason


def usable_output_dir(path: str | Path) -> Path:
    """Create ``path`` (with its parents) and check a file can be made in it; returns it.

    Run before a command starts, so that a place it could never write (a
    file where the folder goes, a read-only or forbidden place) is refused
    at once instead of after the work.

    Raises
    ------
    OSError
        Naming ``path`` (:func:`os_error_text` gives the one line).
    """
    out = Path(path)
    try:
        if file_in_the_way(out) is not None:  # mkdir would say "File exists": say what is wrong
            raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(out))
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise naming(exc, out) from None
    return out


def file_in_the_way(path: str | Path) -> Path | None:
    """The nearest of ``path`` and its parents that exists, if it is not a folder (a file where a folder goes).

    Read-only: nothing is created (a sweep checks its folder this way before it owns it).
    """
    p = Path(path)
    there = next((q for q in (p, *p.parents) if q.exists()), None)
    return there if there is not None and not there.is_dir() else None


def output_dir_refusal(path: str | Path, what: str = "output directory",
                       files: tuple[str, ...] = ()) -> str | None:
    """Why ``path`` cannot be a command's output folder, in one line (:func:`usable_output_dir`), or None.

    The commands refuse such a place before they start, with this line and exit code 2.  ``files``: names
    of the files the command writes into it at its end (:data:`RUN_OUTPUTS`); a folder standing at one of
    them would fail only after the work, so it is refused now too.
    """
    try:
        usable_output_dir(path)
    except OSError as exc:
        return f"cannot use the {what} {path}: {exc.strerror or exc}"
    return folder_in_the_way(path, files)


def folder_in_the_way(folder: str | Path, files: Iterable[str]) -> str | None:
    """Why a file of ``files`` cannot be written into ``folder`` (a folder stands at its name), or None."""
    for name in files:
        if (Path(folder) / name).is_dir():
            return f"cannot write {Path(folder) / name}: {os.strerror(errno.EISDIR)}"
    return None


class DirectoryBusy(OSError):
    """Another live process holds the output folder (:func:`claim_output_dir`)."""


class DirectoryLock:
    """An exclusive ``flock`` on ``DIR/.cotrack.lock``, held while a run writes into ``DIR``.

    The kernel drops it when the holder exits, however it exits (a
    SIGKILLed launcher leaves no stale lock); the file itself stays, with
    the last holder's pid and command in it.  Use as a context manager or
    call :meth:`release`.
    """

    def __init__(self, folder: Path, fd: int) -> None:
        self.folder = folder
        self._fd: int | None = fd

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> "DirectoryLock":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def claim_output_dir(path: str | Path, what: str = "cotrack run") -> DirectoryLock:
    """Lock the output folder ``path`` (created if missing) for this process, or raise :class:`DirectoryBusy`.

    Two runs writing into one folder overwrite each other's logs and
    records and each reports the other's summary as its own (QA, session
    12): the second is refused, naming the holder (its ``what`` and pid,
    which the lock file holds).
    """
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    lock_path = folder / LOCK_NAME
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            # A file system without locks (some network mounts: ENOLCK): run unguarded rather than not at all.
            return DirectoryLock(folder, fd)
        holder = "another process"
        with contextlib.suppress(OSError, ValueError):
            pid, _, kind = os.pread(fd, 200, 0).decode().strip().partition(" ")
            holder = f"{kind or 'another process'} (pid {int(pid)})"
        os.close(fd)
        raise DirectoryBusy(errno.EBUSY, f"in use by {holder}; wait for it to end or choose another output "
                                         "directory", str(folder)) from None
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {what}\n".encode(), 0)
    return DirectoryLock(folder, fd)
