"""Atomic file writes: nothing a user saved is ever left half-written.

Temporaries are named after the process that writes them (pid and host), so that the leftovers of
a writer killed mid-write (SIGKILL, SIGTERM, the OOM killer: no ``except`` or ``finally`` runs) can
be told apart from the temporaries of a live writer: the next write of the same target removes the
former and never touches the latter (:func:`sweep_temporaries`).
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import stat
import tempfile
import threading
import zlib
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

# the temporaries this process is writing now: a leftover that carries this process's pid but is not
# one of them is stale too (a killed earlier run whose pid this one got, e.g. pid 1 in a container)
_ACTIVE: set[str] = set()
_ACTIVE_LOCK = threading.Lock()
# the writer's host, so that a writer on another machine sharing the folder (NFS) is never taken for dead
HOST = f"{zlib.crc32(socket.gethostname().encode()) & 0xFFFFFFFF:08x}"


def _alive(pid: int) -> bool:
    """Whether a process with id ``pid`` exists (on this machine)."""
    if pid <= 0:
        return False
    if os.name == "nt":  # os.kill(pid, 0) is no probe there: it sends CTRL_C_EVENT (or terminates the process)
        return _alive_windows(pid)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    except OSError:  # e.g. a platform where os.kill cannot probe: assume alive, never remove its files
        return True
    return True


def _alive_windows(pid: int) -> bool:
    try:
        import ctypes

        kernel32 = ctypes.WinDLL("kernel32", use_last_error=True)
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return ctypes.get_last_error() == 5  # ERROR_ACCESS_DENIED: it exists; else (87) there is none
        try:
            code = ctypes.c_ulong()
            return not kernel32.GetExitCodeProcess(handle, ctypes.byref(code)) or code.value == 259  # STILL_ACTIVE
        finally:
            kernel32.CloseHandle(handle)
    except Exception:  # cannot tell: alive, so that nothing of it is removed or taken over
        return True


def owner() -> str:
    """``<pid>-<host>``: the tag temporaries of this process carry in their names."""
    return f"{os.getpid()}-{HOST}"


@contextlib.contextmanager
def claimed(*paths: str | os.PathLike) -> Iterator[None]:
    """Mark ``paths`` as temporaries this process is writing (so :func:`sweep_temporaries` of
    another thread keeps them) for the duration of the block."""
    names = [os.path.abspath(p) for p in paths]
    with _ACTIVE_LOCK:
        _ACTIVE.update(names)
    try:
        yield
    finally:
        with _ACTIVE_LOCK:
            _ACTIVE.difference_update(names)


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink()
    except OSError:  # best effort: gone already (another process swept it), or not ours to remove
        pass


def sweep_temporaries(directory: str | os.PathLike, pattern: str) -> None:
    """Remove the entries of ``directory`` whose name fully matches ``pattern`` (a regex with a
    ``pid`` group and an optional ``host`` group) and whose writer is gone: a process of this host
    (or of no recorded host) that is not alive, or this very process when it is not writing that
    entry now. Temporaries of a live process, or of another host, are kept."""
    regex = re.compile(pattern)
    try:
        names = os.listdir(directory)
    except OSError:
        return
    me = os.getpid()
    for name in names:
        match = regex.fullmatch(name)
        if match is None:
            continue
        host = match.groupdict().get("host")
        if host is not None and host != HOST:
            continue
        pid = int(match.group("pid"))
        entry = Path(directory) / name
        if pid == me:
            with _ACTIVE_LOCK:
                if os.path.abspath(entry) not in _ACTIVE:
                    _remove(entry)
        elif not _alive(pid):
            _remove(entry)


def _file_mode(path: Path) -> int:
    """The mode ``path`` keeps if it exists, else what ``open(path, "w")`` would give under the umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, flush it to disk, rename it over ``path``.

    The file gets the permissions a plain ``open(path, "w")`` would give it (an existing file keeps
    its own), not the owner-only mode of the temporary file. A ``path`` that is a symbolic link is
    written through, as ``open`` would: the link stays and the file it points to gets the new
    content (the temporary sits beside that file, on its filesystem). The temporary
    (``.<name>.<pid>-<host>.<random>.tmp``) is removed when ``write`` raises; those left by a
    writer that was killed are removed by the next write of the same file.

    >>> import tempfile
    >>> p = atomic_write(tempfile.mkdtemp() + "/a/b.txt", lambda f: f.write(b"hi"))
    >>> p.read_bytes()
    b'hi'
    """
    path = Path(path)
    real = Path(os.path.realpath(path))
    real.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{real.name}."
    sweep_temporaries(real.parent, re.escape(prefix) + r"(?P<pid>\d+)-(?P<host>[0-9a-f]{8})\.[^.]+\.tmp")
    with _ACTIVE_LOCK:  # registered before another thread of this process can sweep it
        fd, tmp = tempfile.mkstemp(prefix=f"{prefix}{owner()}.", suffix=".tmp", dir=real.parent)
        _ACTIVE.add(os.path.abspath(tmp))
    try:
        os.fchmod(fd, _file_mode(real))
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, real)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finally:
        with _ACTIVE_LOCK:
            _ACTIVE.discard(os.path.abspath(tmp))
    return path
