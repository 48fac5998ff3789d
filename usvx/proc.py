"""Child processes that never outlive usvx (README "Reliability"; no method: docs/method.md section 5.1
names the one compiler run it serves): a child started with `die_with_parent` gets a signal (SIGKILL)
from the kernel when its parent ends, however it ends (kill -9 included); `kill_group` ends a child
started in a session of its own together with everything it started (the compiler's cc1 and as,
whatever an isolated FMU started)."""
from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(sig: int = signal.SIGKILL) -> bool:
    """Ask the kernel to send sig (SIGKILL) to this process when its parent ends (Linux; False elsewhere
    or where a sandbox refuses); kept across exec. For a child's preexec_fn or a worker's initializer."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def kill_group(proc) -> None:
    """SIGKILL the process group of proc (started with start_new_session=True) and reap proc."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(Exception):
        proc.wait()


def pid_alive(pid: int) -> bool:
    """Whether a process with this PID exists (one of another user counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
