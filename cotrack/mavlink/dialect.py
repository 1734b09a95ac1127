"""Generate, cache, load and install the cotrack MAVLink 2 dialect.

The Python module is never edited by hand: it is generated from
``cotrack/mavlink/cotrack.xml`` (which includes pymavlink's ``common.xml``)
with pymavlink's own generator (``pymavlink.generator.mavgen``, wire protocol
2.0, language Python) into a per-user cache::

    $XDG_CACHE_HOME/cotrack/mavlink/<key>/cotrack.py      (default ~/.cache/...)
    $COTRACK_CACHE_DIR/<key>/cotrack.py                   (override)

``<key>`` hashes the dialect XML, the included XMLs, the pymavlink version and
this module's generation revision, so a changed XML or a pymavlink upgrade
regenerates and stale modules are never picked up.

Generation is lock-free and atomic, so seven services starting at once are
safe: each process generates into its own temporary directory *inside* the
key directory (same file system), then ``os.replace``-s the finished file to
its final name. A rename is atomic, so a reader either finds no module or a
complete one, and writers racing each other rename identical content over one
another. The presence of ``cotrack.py`` is the only "done" signal, and it is
renamed last.

The module's bytecode is written beside it (``__pycache__``, atomically, by
:mod:`py_compile`) the first time it is loaded, even where Python is told not
to write bytecode (``PYTHONDONTWRITEBYTECODE``, common in container images):
compiling the 1.8 MB source costs about 0.3 s of CPU (2-core development
machine) and 10 MB of peak memory in every process that starts, and the SITL
starts seven at once.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.util
import io
import os
import py_compile
import re
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import ModuleType

__all__ = [
    "DIALECT_NAME",
    "XML_PATH",
    "MODULE_NAME",
    "cache_root",
    "cache_key",
    "generate_module",
    "ensure_generated",
    "import_generated",
    "ensure_bytecode",
    "load_dialect",
    "install_dialect",
    "pymavlink_dialects_dir",
    "included_xmls",
    "generate_and_check",
    "main",
]

DIALECT_NAME = "cotrack"
XML_PATH = Path(__file__).with_name(f"{DIALECT_NAME}.xml")
#: Name under which the generated module is registered in ``sys.modules``.
MODULE_NAME = "cotrack.mavlink._generated_cotrack"
#: Bump when the way we call the generator changes (part of the cache key).
_GENERATION_REV = "1"
_INCLUDE_RE = re.compile(rb"<include>\s*([^<\s]+)\s*</include>")


def pymavlink_dialects_dir() -> Path:
    """pymavlink's installed ``dialects/v20`` folder (holds common.xml, ...).

    Imports only the top-level ``pymavlink`` package, never ``mavutil``, so it
    does not fix the MAVLink version before ``cotrack.mavlink`` sets it.
    """
    import pymavlink

    return Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"


def _pymavlink_version() -> str:
    import pymavlink

    version = getattr(pymavlink, "__version__", None)
    if version is None:  # older releases only carry it in the metadata
        from importlib.metadata import version as dist_version

        version = dist_version("pymavlink")
    return str(version)


def included_xmls(xml_path: Path = XML_PATH, search_dir: Path | None = None) -> list[Path]:
    """Every XML that ``xml_path`` includes, transitively, resolved in ``search_dir``.

    pymavlink's generator resolves ``<include>`` relative to the including
    file, so our ``common.xml`` (and its ``standard.xml``, ``minimal.xml``)
    are taken from pymavlink's installed dialects folder.

    Returns
    -------
    list of Path
        In discovery order, without duplicates, excluding ``xml_path``.
    """
    search_dir = pymavlink_dialects_dir() if search_dir is None else Path(search_dir)
    found: list[Path] = []
    pending = [Path(xml_path)]
    seen: set[str] = set()
    while pending:
        current = pending.pop(0)
        for raw in _INCLUDE_RE.findall(current.read_bytes()):
            name = raw.decode()
            if name in seen:
                continue
            seen.add(name)
            path = search_dir / name
            if not path.is_file():
                raise FileNotFoundError(f"{current}: included {name} not found in {search_dir}")
            found.append(path)
            pending.append(path)
    return found


def cache_key(xml_path: Path = XML_PATH) -> str:
    """Hex key of everything the generated module depends on.

    SHA-256 over the dialect XML, the included XMLs, the pymavlink version and
    the generation revision; the first 20 hex digits (80 bits).
    """
    h = hashlib.sha256()
    h.update(f"rev={_GENERATION_REV}\npymavlink={_pymavlink_version()}\n".encode())
    for path in [Path(xml_path), *included_xmls(xml_path)]:
        h.update(path.name.encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()[:20]


def cache_root() -> Path:
    """Root of the dialect cache: ``$COTRACK_CACHE_DIR`` or ``$XDG_CACHE_HOME/cotrack/mavlink``."""
    override = os.environ.get("COTRACK_CACHE_DIR")
    if override:
        return Path(override)
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "cotrack" / "mavlink"


def generate_module(out_dir: Path | str, xml_path: Path = XML_PATH) -> Path:
    """Run pymavlink's generator on ``xml_path`` and write ``<out_dir>/cotrack.py``.

    The XML and its includes are copied side by side into a private
    temporary directory first (the generator resolves includes relative to the
    XML file). Validation against pymavlink's schema is on, with strict SI
    units. The output is deterministic: it depends only on the XML contents
    and the pymavlink version (the generator embeds file *base* names only).

    Parameters
    ----------
    out_dir : path
        Existing directory to write ``cotrack.py`` into (not atomically; see
        :func:`ensure_generated` for the atomic cache).
    xml_path : path
        The dialect XML.

    Returns
    -------
    Path
        The generated module file.

    Raises
    ------
    RuntimeError
        If the generator reports a validation or parse failure (its log is in
        the message).
    """
    from pymavlink.generator import mavgen, mavparse

    out_dir = Path(out_dir)
    xml_path = Path(xml_path)
    with tempfile.TemporaryDirectory(prefix=".mavgen-", dir=out_dir) as work:
        work_dir = Path(work)
        local_xml = work_dir / f"{DIALECT_NAME}.xml"
        shutil.copyfile(xml_path, local_xml)
        for inc in included_xmls(xml_path):
            shutil.copyfile(inc, work_dir / inc.name)
        basename = work_dir / DIALECT_NAME  # DIALECT constant comes from the base name
        opts = mavgen.Opts(str(basename), wire_protocol=mavparse.PROTOCOL_2_0, language="Python",
                           validate=True, strict_units=True)
        log = io.StringIO()
        try:
            # The generator prints progress and calls exit() on some errors.
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                ok = mavgen.mavgen(opts, [str(local_xml)])
        except SystemExit as exc:
            raise RuntimeError(f"mavgen failed ({exc}):\n{log.getvalue()}") from None
        produced = work_dir / f"{DIALECT_NAME}.py"
        if not ok or not produced.is_file():
            raise RuntimeError(f"mavgen failed:\n{log.getvalue()}")
        target = out_dir / f"{DIALECT_NAME}.py"
        os.replace(produced, target)
    return target


def _atomic_copy(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` through a temporary file in ``dst``'s folder and a rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", dir=dst.parent)
    try:
        with os.fdopen(fd, "wb") as f, open(src, "rb") as s:
            shutil.copyfileobj(s, f)
        shutil.copymode(src, tmp)  # mkstemp creates 0600; installed files must stay readable
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def ensure_generated(cache_dir: Path | str | None = None, *, force: bool = False) -> Path:
    """Path of the generated module in the cache, generating it if missing.

    Lock-free and safe under concurrency (see the module docstring): the
    module is generated in a private temporary directory inside
    ``<cache_dir>/<key>/`` and renamed into place; the copy of the XML beside
    it is renamed first, ``cotrack.py`` last.

    Parameters
    ----------
    cache_dir : path, optional
        Cache root; default :func:`cache_root`.
    force : bool
        Regenerate even if the module exists (used to repair a damaged cache).

    Returns
    -------
    Path
        ``<cache_dir>/<key>/cotrack.py``.
    """
    root = cache_root() if cache_dir is None else Path(cache_dir)
    key_dir = root / cache_key()
    target = key_dir / f"{DIALECT_NAME}.py"
    if target.is_file() and not force:
        return target
    key_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".gen-", dir=key_dir) as work:
        produced = generate_module(work)
        _atomic_copy(XML_PATH, key_dir / XML_PATH.name)
        os.replace(produced, target)
    _remove_stale_work_dirs(key_dir)
    return target


def _remove_stale_work_dirs(key_dir: Path, max_age_s: float = 600.0) -> None:
    """Remove temporary directories left by generators that were killed mid-way.

    Only directories older than any generation could take are removed, so a
    concurrent generator's live directory is never touched.
    """
    now = time.time()
    for leftover in key_dir.glob(".gen-*"):
        with contextlib.suppress(OSError):
            if now - leftover.stat().st_mtime > max_age_s:
                shutil.rmtree(leftover, ignore_errors=True)


def import_generated(path: Path | str, module_name: str = MODULE_NAME) -> ModuleType:
    """Import a generated dialect file as ``module_name`` and register it in ``sys.modules``."""
    spec = importlib.util.spec_from_file_location(module_name, str(path))
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import the MAVLink dialect from {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(module_name, None)
        raise
    return module


_LOAD_LOCK = threading.Lock()


def load_dialect() -> ModuleType:
    """The generated cotrack dialect module (common.xml + cotrack.xml), loaded once per process.

    Generates it into the cache on first use (see :func:`ensure_generated`).
    A cached file that fails to import (a damaged cache) is regenerated once.

    Returns
    -------
    module
        pymavlink-style dialect module: ``MAVLink`` class, ``MAVLink_*_message``
        classes, ``MAVLINK_MSG_ID_*`` and enum constants.
    """
    # Two threads importing the module for the first time at once would see a
    # half-initialised module (sys.modules holds it before it has run).
    with _LOAD_LOCK:
        return _load_dialect_once()


def ensure_bytecode(path: Path | str) -> Path | None:
    """Write the bytecode of the module at ``path`` where the import system looks for it, unless it is current.

    Current means what the import system itself checks (PEP 552, timestamp
    mode): the magic number of this Python, and the source's modification
    time and size recorded in the header.  (Comparing file times is not
    enough: a second generator renaming identical content over the source
    after the first compiled it leaves a newer bytecode file with a stale
    header, which the import would reject, and without written bytecode it
    would compile in memory at every start.)  ``py_compile`` writes through a
    temporary file and a rename, so processes racing here each replace the
    file with the same content.  None (and nothing written) when the cache
    folder is read-only or the source does not compile; the import then
    compiles in memory.
    """
    src = Path(path)
    pyc = Path(importlib.util.cache_from_source(str(src)))
    if _bytecode_current(src, pyc):
        return pyc
    try:
        py_compile.compile(str(src), cfile=str(pyc), doraise=True)
    except (OSError, py_compile.PyCompileError):
        return None
    return pyc


def _bytecode_current(src: Path, pyc: Path) -> bool:
    """Whether ``pyc``'s header matches this Python and ``src``'s current mtime and size."""
    try:
        with open(pyc, "rb") as f:
            head = f.read(16)
        st = src.stat()
    except OSError:
        return False
    if len(head) < 16 or head[:4] != importlib.util.MAGIC_NUMBER:
        return False
    flags, mtime, size = (int.from_bytes(head[i:i + 4], "little") for i in (4, 8, 12))
    return flags == 0 and mtime == int(st.st_mtime) & 0xFFFFFFFF and size == st.st_size & 0xFFFFFFFF


@functools.cache
def _load_dialect_once() -> ModuleType:
    path = ensure_generated()
    with contextlib.suppress(OSError):
        ensure_bytecode(path)
    try:
        return import_generated(path)
    except (SyntaxError, ImportError, AttributeError, NameError):
        return import_generated(ensure_generated(force=True))


def install_dialect(target_dir: Path | str | None = None) -> Path:
    """Install the generated module and its XML where pymavlink's tools look for dialects.

    After ``install_dialect()``, ``mavlogdump.py --dialect cotrack`` and
    ``mavproxy.py --dialect cotrack`` decode the cotrack messages (both pick
    pymavlink's MAVLink 2 dialects by default, unless run with ``--mav10``).

    Parameters
    ----------
    target_dir : path, optional
        Destination folder; default pymavlink's installed ``dialects/v20``.
        Included XMLs (common.xml, ...) are copied too when the folder lacks
        them, so that pymavlink could regenerate the module there.

    Returns
    -------
    Path
        The installed ``cotrack.py``.
    """
    target = pymavlink_dialects_dir() if target_dir is None else Path(target_dir)
    target.mkdir(parents=True, exist_ok=True)
    generated = ensure_generated()
    for inc in included_xmls():
        dst = target / inc.name
        if not dst.exists():
            _atomic_copy(inc, dst)
    _atomic_copy(XML_PATH, target / XML_PATH.name)
    installed = target / f"{DIALECT_NAME}.py"
    _atomic_copy(generated, installed)
    return installed


def _round_trip_check(module: ModuleType) -> None:
    """Encode and decode one COTRACK_LINK_STATUS with ``module``'s own MAVLink class.

    Raises
    ------
    RuntimeError
        If the frame does not come back with the same fields.
    """

    class _Sink:
        def write(self, data: bytes) -> int:
            return len(data)

    tx = module.MAVLink(_Sink(), srcSystem=1, srcComponent=68)
    msg = module.MAVLink_cotrack_link_status_message(1, 1, 0.5, 0.25, 2, [2, 200, 0, 0, 0, 0, 0, 0], 3, 2, 1)
    rx = module.MAVLink(_Sink())
    got = rx.parse_buffer(msg.pack(tx)) or []
    if len(got) != 1 or got[0].to_dict() != msg.to_dict():
        raise RuntimeError(f"generated dialect {module.__file__} failed its round trip: {got}")


def generate_and_check(cache_dir: Path | str | None = None) -> str:
    """Ensure the module is in the cache, import it afresh and round-trip one message.

    Imports under a private name, so it is safe to call in a process that
    already loaded the dialect. Used by ``python -m cotrack.mavlink.dialect``
    and by the concurrency test (seven processes at once).

    Returns
    -------
    str
        Path of the generated module.
    """
    path = ensure_generated(cache_dir)
    name = f"_cotrack_dialect_check_{os.getpid()}"
    try:
        _round_trip_check(import_generated(path, name))
    finally:
        sys.modules.pop(name, None)
    return str(path)


def main(argv: list[str] | None = None) -> int:
    """``python -m cotrack.mavlink.dialect [--cache-dir DIR] [--install [DIR]]``.

    Generates (if needed) and checks the dialect, prints the module path;
    with ``--install``, also installs it (default pymavlink's dialects/v20)
    and prints the installed path.
    """
    import argparse

    parser = argparse.ArgumentParser(prog="python -m cotrack.mavlink.dialect", description=main.__doc__)
    parser.add_argument("--cache-dir", default=None, help="cache root (default $COTRACK_CACHE_DIR or $XDG_CACHE_HOME/cotrack/mavlink)")
    parser.add_argument("--install", nargs="?", const="", default=None, metavar="DIR",
                        help="also install into DIR (default pymavlink's dialects/v20)")
    args = parser.parse_args(argv)
    print(generate_and_check(args.cache_dir))
    if args.install is not None:
        if args.cache_dir is not None:
            os.environ["COTRACK_CACHE_DIR"] = args.cache_dir
        print(install_dialect(args.install or None))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
