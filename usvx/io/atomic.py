"""Atomic file writes and folder locks (used for every output; docs/method.md section 6): write to a
temporary name unique to this process, sync, then rename into place, so a reader never sees half a
file and two writers never share a temporary file; `folder_lock` keeps a second writer out.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import tempfile
import time
from pathlib import Path

from ..errors import InputError, UsvxError


class LockedError(UsvxError):
    """The lock is held by another process; str(err) names it (the CLI adds the option at fault)."""


def atomic_write(path, write) -> Path:
    """Call write(tmp_path) for a temporary file beside `path`, sync it, then rename it to `path`."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~umask())  # as a plain open() would have created it
        fsync_path(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_json(path: Path, what: str, max_bytes: int):
    """The JSON value of a file usvx wrote (the reading side of atomic_write); InputError naming the file when
    it cannot be read, is over max_bytes, or is not UTF-8 JSON text. what: what the file should be, as in
    'not {what}' (e.g. 'a sweep manifest')."""
    try:
        if path.stat().st_size > max_bytes:
            raise InputError(f"{path}: not {what} (over {max_bytes // 2**20} MB)")
        return json.loads(path.read_bytes().decode("utf-8"))
    except OSError as err:
        raise InputError(f"{path}: cannot read it ({err.strerror or err})") from None
    except (ValueError, RecursionError):  # not UTF-8 or not JSON
        raise InputError(f"{path}: not {what} (not JSON text)") from None


def atomic_write_text(path, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text))


def write_synced(path: Path, data: bytes) -> Path:
    """Write data to path (a file in a folder no reader sees yet) and sync it to disk."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return path


def fsync_path(path: Path) -> None:
    """Sync a file or a folder (its entries) to disk; a no-op where the platform cannot."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def umask() -> int:
    """The process's umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


STOP_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None)


@contextlib.contextmanager
def signals_deferred():
    """Hold back SIGINT, SIGTERM and SIGHUP for the block (delivered when it ends), so that a few
    renames that must happen together are never split by a stop signal. A no-op where the platform
    cannot block signals."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def folder_lock(path: Path, what: str, wait: bool = False, on_wait=None, remove: bool = False, poll: float = 0.2):
    """Hold an exclusive lock on the file `path` for the block: an fcntl.flock, which the kernel
    releases when the holder ends, however it ends (kill -9 included), with the holder's PID written
    inside for the message. If another process holds it, raise LockedError ("another {what} (PID n)
    ..."), or with `wait` wait until it is released (calling on_wait(message) once).

    remove: delete the lock file on release (a lock beside a folder rather than inside it). A waiter
    that locked a file removed meanwhile locks the new one instead (checked by inode).
    A no-op without fcntl (not POSIX)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    announced = False
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)  # no O_TRUNC: the holder's PID stays readable
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            if not wait:
                raise LockedError(f"another {what} ({holder}) is writing to it; wait until it ends, or use --wait") \
                    from None
            if not announced and on_wait is not None:
                on_wait(f"waiting for {holder} to release {path}")
                announced = True
            time.sleep(poll)
            continue
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder removed the file we locked: lock the new one
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        _HELD.add(fd)
        try:
            yield
        finally:
            _HELD.discard(fd)
            if remove:
                with contextlib.suppress(OSError):
                    os.unlink(path)
            else:
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


_HELD: set[int] = set()  # lock fds held by this process


def _close_held_in_child() -> None:
    """A forked child (a worker) must not hold a lock: it would outlive a killed parent."""
    for fd in list(_HELD):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_held_in_child)


def _holder(fd: int) -> str:
    """'PID n' of the lock's holder as written in the lock file (it writes it just after locking)."""
    for _ in range(20):
        text = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if text.isdigit():
            return f"PID {text}"
        time.sleep(0.05)
    return "PID unknown"
