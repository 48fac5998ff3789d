"""An FMU in its own process (docs/method.md section 6.2), as OSP's proxy-fmu runs them.

`IsolatedSession` is a usvx.fmi.interval.Session that forwards each call to an FmuSession (or a
SystemSession) hosted by a child process (`python -m usvx.fmi.isolated`), over two pipes
(multiprocessing.connection framing). `interval` (the S communication steps of a sampling interval
under the control law: one round trip per sample, the plant's hot path) goes as
IntervalRequest.pack() and comes back as IntervalReply.pack(); the other calls, CALLS (the
protocol's OPERATIONS but interval and close), are pickled tuples. Before each step of an interval
the child writes its time into a shared 8-byte file, so that a crash is reported at the step where
it happened.

What the parent guarantees:
- the FMU is unpacked by the parent into a temporary folder the parent removes at close(), on
  every path (an error, a crash of the child, KeyboardInterrupt; at interpreter exit at the latest);
- a child that dies (a signal such as SIGSEGV or SIGABRT, or exit() inside the FMU) or does not
  answer within `step_timeout` seconds (it is killed) raises FmuCrash naming the FMU file, the
  simulation time, the call and the signal, exit code or timeout; an FMI call that fails in the
  child (fmi2Error, ...) raises FmuError;
- the child is always killed and reaped: at close(), after a failure, on KeyboardInterrupt; it
  ignores the stop signals SIGINT, SIGTERM and SIGHUP (the parent handles them, also when they are
  sent to a whole process group, as a terminal's Ctrl-C, `timeout`, systemd and Slurm do) and
  exits by itself when its parent dies;
- whatever the FMU starts goes with the child: the child leads a session (and process group) of its
  own, which the parent kills (SIGKILL) before it reaps the child, on every path, and which the child
  kills itself when its parent is gone (kill -9);
- no process of the FMU holds usvx's stdout or stderr: the child's stdout and stderr are a pipe the
  parent copies onto its own stderr (a thread, `_Relay`), so a grandchild that escapes the group
  holds that pipe at most, and `usvx run ... 2>&1 | tee log` ends when usvx does. What the FMU prints
  reaches usvx's stderr line by line (the child line-buffers its C and Python stdout), before
  the error of a crash.
"""
from __future__ import annotations

import contextlib
import ctypes
import mmap
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from pathlib import Path

from ..errors import STOP_SIGNALS, Failure
from ..proc import kill_group
from .interval import OPERATIONS, IntervalReply, IntervalRequest
from .session import FmuSession, extract
from .system import SystemSession, write_resolved

START_TIMEOUT = 120.0  # s: starting the child, loading the binary and instantiating the FMU
CLOSE_TIMEOUT = 5.0  # s: terminate/freeInstance and the child's exit, before it is killed
RELAY_TIMEOUT = 5.0  # s: at most, to copy what the child's processes wrote once they are killed
_INTERVAL, _PICKLED, _REPLY = b"I", b"P", b"R"  # the first byte of a message: its encoding
# the Session calls sent pickled: all but interval (packed: IntervalRequest.pack) and close (ends the child)
CALLS = tuple(op for op in OPERATIONS if op not in ("interval", "close"))
_OPENERS = ("open", "open_system")  # the child's first request: the session it hosts


class FmuError(Failure, RuntimeError):
    """An FMU call failed; the message names the FMU file, the simulation time and the call."""


class FmuCrash(FmuError):
    """The FMU's process died (a signal, an exit) or did not answer in time (it was killed)."""


def _exit_text(rc: int | None) -> str:
    if rc is None:
        return "its process stopped answering"
    if rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        detail = signal.strsignal(-rc) or ""
        return f"its process was killed by signal {name}" + (f" ({detail})" if detail else "")
    return f"its process exited with code {rc} (exit() called inside the FMU)"


def _t(t: float) -> str:
    return f"{t:.6g}"


class _Relay(threading.Thread):
    """Copies what the child and its descendants write to their stdout and stderr (one pipe, whose read
    end this thread owns and closes) onto usvx's stderr (fd 2; dropped if there is none or it breaks)."""

    def __init__(self, fd: int):
        super().__init__(name="usvx-fmu-output", daemon=True)
        self.fd = fd
        os.set_blocking(fd, False)
        try:
            os.fstat(2)
            self.out: int | None = 2
        except OSError:
            self.out = None
        self._ending = threading.Event()

    def run(self) -> None:
        poller = select.poll()
        poller.register(self.fd, select.POLLIN)
        try:
            while self._copy():
                if self._ending.is_set():  # the child's group is killed: take what is left, not more
                    self._copy(limit=1 << 20)
                    return
                poller.poll(250)
        finally:
            os.close(self.fd)

    def _copy(self, limit: int | None = None) -> bool:
        """Copy what is in the pipe (up to limit bytes); False at end of file (no writer is left)."""
        copied = 0
        while limit is None or copied < limit:
            try:
                chunk = os.read(self.fd, 65536)
            except BlockingIOError:
                return True
            except OSError:
                return False
            if not chunk:
                return False
            copied += len(chunk)
            self._write(chunk)
        return True

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view and self.out is not None:
            try:
                view = view[os.write(self.out, view):]
            except BlockingIOError:
                select.select([], [self.out], [], 1.0)
            except OSError:  # usvx's stderr is gone (a closed pipe): keep draining, drop the output
                self.out = None

    def stop(self, timeout: float = RELAY_TIMEOUT) -> None:
        """Copy what is left (the writers are killed: end of file, unless one escaped the group) and end."""
        if self.ident is None:  # never started (the child could not be started)
            os.close(self.fd)
            return
        self._ending.set()
        self.join(timeout)


def _exited(proc, timeout: float = 0.0) -> int | None:
    """proc's exit status (as Popen.returncode) once it has ended, waiting up to timeout s; None if it
    still runs. The child is not reaped: its PID stays the ID of its process group (which can then not
    be reused by another process) until _release has killed that group."""
    if proc.returncode is not None:
        return proc.returncode
    deadline, pause = time.monotonic() + timeout, 0.0005
    while True:
        try:
            info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
        except ChildProcessError:  # reaped meanwhile
            return proc.returncode
        if info is not None and info.si_pid == proc.pid:
            return -info.si_status if info.si_code in (os.CLD_KILLED, os.CLD_DUMPED) else info.si_status
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        time.sleep(min(pause, left))
        pause = min(2 * pause, 0.05)


def _release(state: dict) -> None:
    """Kill the child's process group (the child and whatever the FMU started), reap the child, copy
    the rest of their output, close the pipes, remove the unpacked FMU (idempotent)."""
    proc = state.get("proc")
    if proc is not None:
        if proc.returncode is None:  # not reaped yet: its PID is still its group's ID
            kill_group(proc)
        else:
            with contextlib.suppress(Exception):  # noqa: BLE001  (reaping must not fail the caller)
                proc.wait()
    relay = state.pop("relay", None)
    if relay is not None:
        relay.stop()
    pidfd = state.pop("pidfd", None)
    if pidfd is not None:
        with contextlib.suppress(OSError):
            os.close(pidfd)
    for key in ("tx", "rx", "progress"):
        conn = state.pop(key, None)
        if conn is not None:
            try:
                conn.close()
            except OSError:
                pass
    folder = state.pop("dir", None)
    if folder:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)


class IsolatedSession:
    """One instance of an FMU (or a system) in a child process, stepped from t = 0 (a usvx.fmi.interval.Session)."""

    def __init__(self, path: Path, md, interface: str, *, step_timeout: float = 30.0, instance: str = "usvx_plant",
                 me_substeps: int = 4, me_solver: str = "cvode", me_rtol: float = 1e-8, system=None):
        """system: a usvx.fmi.system.SystemStructure to host as a SystemSession instead of the FMU at path
        (path: the structure file; md, interface unused); its resolved copy and libcosim's unpacked FMUs
        (the child's TMPDIR) are in the folder this session removes."""
        from multiprocessing.connection import Connection

        self.path, self.md, self.interface = Path(path), md, interface
        self.label = f"the {'system' if system is not None else 'FMU'} {self.path}"
        self.vars = {v.name: v for v in md.modelVariables} if system is None else None
        self.step_timeout = float(step_timeout)
        self.t = 0.0
        self._failed: FmuError | None = None
        self._closed = False
        self._state: dict = {"dir": tempfile.mkdtemp(prefix="usvx-fmu-")}  # holds fmu/ and progress
        self._finalizer = weakref.finalize(self, _release, self._state)
        try:
            root = Path(self._state["dir"])
            (root / "fmu").mkdir()
            if system is None:
                extract(self.path, root / "fmu")
                opening = ("open", str(root / "fmu"), str(root / "progress"), interface, instance, me_substeps,
                           me_solver, me_rtol)
            else:
                opening = ("open_system", str(self.path.resolve()), str(write_resolved(system, root / "fmu")),
                           str(root / "progress"))
            with open(root / "progress", "w+b") as f:  # the time of the child's current step, float64
                f.write(bytes(8))
                f.flush()
                self._state["progress"] = mmap.mmap(f.fileno(), 8)
            to_child, from_parent = os.pipe()
            self._state["tx"] = Connection(from_parent, readable=False)  # owns the fd from here on
            to_parent, from_child = os.pipe()
            self._state["rx"] = Connection(to_parent, writable=False)
            env = dict(os.environ)
            (root / "work").mkdir()  # the child's working folder: what an FMU writes there goes with the folder
            if system is not None:
                (root / "tmp").mkdir()
                env["TMPDIR"] = str(root / "tmp")  # libcosim unpacks the FMUs there: removed with the folder
            package = str(Path(__file__).resolve().parents[2])  # the folder holding the usvx package
            env["PYTHONPATH"] = package + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            # the FMU's prints (fmpy's logger, printf), the child's and its descendants', go to usvx's
            # stderr (not into its stdout) through a pipe the parent relays: none of them holds usvx's own
            output, into_output = os.pipe()
            self._state["relay"] = _Relay(output)  # owns the fd from here on
            try:
                # a session of its own: its process group holds whatever the FMU starts, killed at release
                self._state["proc"] = subprocess.Popen(
                    [sys.executable, "-m", "usvx.fmi.isolated", str(to_child), str(from_child), str(os.getpid())],
                    pass_fds=(to_child, from_child), stdin=subprocess.DEVNULL, stdout=into_output,
                    stderr=into_output, env=env, cwd=root / "work", start_new_session=True)
            finally:  # the child's ends: closed here, so that its death is seen as end of file
                os.close(to_child)
                os.close(from_child)
                os.close(into_output)
            self._state["relay"].start()
            self._poller = select.poll()  # registered once: cheaper per call than Connection.poll
            self._poller.register(to_parent, select.POLLIN | select.POLLHUP | select.POLLERR)
            self._answer_fd = to_parent
            try:  # readable once the child has ended: its death is seen even while a process the FMU
                # started (which inherited the child's ends of the pipes) keeps the answer pipe open
                self._state["pidfd"] = os.pidfd_open(self._state["proc"].pid)
                self._poller.register(self._state["pidfd"], select.POLLIN)
            except (AttributeError, OSError):  # not Linux >= 5.3: the end of file of the pipe alone
                pass
            self._call(opening, max(START_TIMEOUT, self.step_timeout),
                       "loading and instantiating the " + ("FMU" if system is None else "system's FMUs"))
        except BaseException:
            self.close()
            raise

    @property
    def pid(self) -> int | None:
        proc = self._state.get("proc")
        return proc.pid if proc is not None else None

    # -------------------------------------------------------------- the channel
    def _call(self, msg: tuple | bytes, timeout: float, what: str | float):
        """Send msg (a tuple to pickle, or packed bytes), wait up to timeout s for the answer. what: the
        call, for messages: its name, or for a step its size h (the step from self.t to self.t + h)."""
        if self._failed is not None:
            raise FmuError(f"{self.label} cannot be used after its failure ({self._failed})")
        if self._closed:
            raise FmuError(f"{self.label} is closed")
        tx, rx, proc = self._state["tx"], self._state["rx"], self._state["proc"]
        try:
            try:
                tx.send_bytes(msg if isinstance(msg, bytes) else _pickled(msg))
                answered = self._wait(timeout, watch=isinstance(what, tuple))
                reply = rx.recv_bytes() if answered else None
            except (EOFError, OSError):  # the child is gone
                what = self._what(what)
                rc = _exited(proc, CLOSE_TIMEOUT)
                self._fail(FmuCrash(f"{self.label} failed {what}: {_exit_text(rc)}"))
            if reply is None:
                what = self._what(what)
                limit = " (plant.step_timeout)" if timeout == self.step_timeout else ""
                self._fail(FmuCrash(f"{self.label} did not answer within {timeout:g} s{limit} {what}: "
                                    "its process was killed"))
        except FmuError:
            raise
        except BaseException:  # KeyboardInterrupt, SystemExit: the child's state is unknown, end it now
            self._failed = FmuError("interrupted")
            self.close()
            raise
        if reply[:1] == _REPLY:
            return IntervalReply.unpack(memoryview(reply)[1:])
        reply = pickle.loads(reply[1:])
        if reply[0] == "ok":
            return reply[1]
        raise FmuError(f"{self.label} failed {self._what(what)}: {reply[1]}: {reply[2]}")

    def _ready(self, events: list) -> bool:
        """Whether the answer can be read (or its pipe's end of file); EOFError if the child has ended
        without answering."""
        if not events:
            return False
        if any(fd == self._answer_fd for fd, _ in events) or self._state["rx"].poll(0):
            return True
        raise EOFError("the child process ended")

    def _wait(self, timeout: float, watch: bool) -> bool:
        """Wait for the child's answer; False after timeout s. watch: the call takes several steps,
        and the timeout applies to each (it restarts whenever the child's progress time changes)."""
        if not watch:
            return self._ready(self._poller.poll(timeout * 1000.0))
        mm = self._state["progress"]
        last, since = mm[:8], time.monotonic()
        slice_ms = max(1.0, 1000.0 * min(timeout / 4, 0.5))
        while True:
            if self._ready(self._poller.poll(slice_ms)):
                return True
            now = mm[:8]
            if now != last:
                last, since = now, time.monotonic()
            elif time.monotonic() - since >= timeout:
                return False

    def _what(self, what: str | float | tuple) -> str:
        if isinstance(what, str):
            return f"at t = {_t(self.t)} s, in {what}"
        if isinstance(what, tuple):  # ("interval", h): the step the child was in
            t = struct.unpack_from("<d", self._state["progress"], 0)[0] if "progress" in self._state else self.t
            return f"in the step from t = {_t(t)} s to {_t(t + what[1])} s"
        return f"in the step from t = {_t(self.t)} s to {_t(self.t + what)} s"

    def _fail(self, err: FmuError):
        self._failed = err
        _release(self._state)  # kill and reap at once; close() removes nothing more
        raise err

    # -------------------------------------------------------------- FmuSession
    def set(self, values: dict) -> None:
        self._call(("set", dict(values)), self.step_timeout, "setting " + ", ".join(map(str, values)))

    def refs(self, names: list[str]) -> list[int]:
        if self.vars is None:  # a system: the child's SystemSession numbers its variables
            return list(self._call(("refs", list(names)), self.step_timeout, "looking up variables"))
        return [self.vars[n].valueReference for n in names]

    def set_reals(self, refs: list[int], values) -> None:
        self._call(("set_reals", list(refs), [float(x) for x in values]), self.step_timeout, "setting inputs")

    def get_real(self, names):
        import numpy as np

        vrs = [n if isinstance(n, int) else None for n in names]
        if None in vrs:
            vrs = self.refs(names) if self.vars is None else [self.vars[n].valueReference for n in names]
        return np.asarray(self._call(("get_real", vrs), self.step_timeout, "reading outputs"), float)

    def initialize(self) -> None:
        self._call(("initialize",), self.step_timeout, "initialization")

    def set_loop(self, design: dict | None, vel_refs: list[int]) -> None:
        """FmuSession.set_loop in the child (the loop's state lives there)."""
        self._call(("set_loop", design, list(vel_refs)), self.step_timeout, "reading the velocity outputs")

    def step(self, h: float) -> None:
        self._call(("step", float(h)), self.step_timeout, float(h))
        self.t += h

    def advance(self, in_refs: list[int], values, h: float, out_refs: list[int]):
        """Set the real inputs, step by h, read out_refs: one round trip."""
        import numpy as np

        y = self._call(("advance", list(in_refs), [float(x) for x in values], float(h), list(out_refs)),
                       self.step_timeout, float(h))
        self.t += h
        return np.asarray(y, float)

    def interval(self, request: IntervalRequest) -> IntervalReply:
        """The hosted session's interval, in the child: one round trip per sampling interval."""
        reply = self._call(_INTERVAL + request.pack(), self.step_timeout, ("interval", request.h))
        self.t = reply.t
        return reply

    def close(self) -> None:
        """Terminate the FMU, end the child (killed if it does not exit in CLOSE_TIMEOUT), remove the
        unpacked FMU. Idempotent; never raises for a child that already failed."""
        if self._closed:
            return
        self._closed = True
        try:
            proc = self._state.get("proc")
            if proc is not None and self._failed is None and _exited(proc) is None:
                try:
                    self._state["tx"].send_bytes(_pickled(("close",)))
                    if self._wait(CLOSE_TIMEOUT, watch=False):
                        self._state["rx"].recv_bytes()
                    _exited(proc, CLOSE_TIMEOUT)  # then _release kills its group (what the FMU left running)
                except (EOFError, OSError):
                    pass
        finally:
            _release(self._state)
            self._finalizer.detach()


# ------------------------------------------------------------------------ the child
def _orphaned() -> None:
    """The parent is gone: end the child, and its process group with it (what the FMU started), as the
    parent would have."""
    if os.getpgrp() == os.getpid():  # the leader of its own group, as IsolatedSession starts it
        os.killpg(os.getpid(), signal.SIGKILL)
    os._exit(3)


def _watch_parent(ppid: int) -> None:
    """Exit when the parent is gone (reparented), even while the FMU hangs in C (ctypes releases the GIL)."""
    while True:
        time.sleep(0.5)
        if os.getppid() != ppid:
            _orphaned()


def _line_buffered_output() -> None:
    """stdout a pipe (the parent's relay): flush it at each line, in Python and in C (printf in the FMU),
    as on a terminal, so that what the FMU prints is not lost when the child is killed or os._exit()s."""
    sys.stdout.reconfigure(line_buffering=True)
    with contextlib.suppress(OSError, ValueError, AttributeError):
        libc = ctypes.CDLL(None)
        libc.setvbuf(ctypes.c_void_p.in_dll(libc, "stdout"), None, 1, 0)  # _IOLBF (glibc, musl)


def _flush_c_stdio() -> None:
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).fflush(None)


def _open(op: str, *args):
    """The session the child hosts ("open": an FmuSession, "open_system": a SystemSession) and the
    progress array it writes the time of each step into."""
    import numpy as np

    progress_file = args[1] if op == "open" else args[2]
    with open(progress_file, "r+b") as f:
        progress = np.frombuffer(mmap.mmap(f.fileno(), 8), "<f8", count=1)
    if op == "open":
        from fmpy import read_model_description

        folder, _, interface, instance, me_substeps, me_solver, me_rtol = args
        md = read_model_description(os.path.join(folder, "modelDescription.xml"), validate=False)
        return FmuSession(folder, md, interface, instance=instance, me_substeps=me_substeps, me_solver=me_solver,
                          me_rtol=me_rtol, unzip_dir=folder), progress
    structure, resolved, _ = args
    return SystemSession(structure, resolved=resolved), progress


def _loaded(session):
    if session is None:
        raise RuntimeError("the FMU is not loaded")
    return session


def _serve_interval(session, raw, progress) -> bytes:
    """The child's answer to a packed interval (_INTERVAL + IntervalRequest.pack()): _REPLY +
    IntervalReply.pack(). Raises what the session raises (MessageError for bytes that are no request)."""
    request = IntervalRequest.unpack(memoryview(raw)[1:])
    return _REPLY + _loaded(session).interval(request, progress=progress).pack()


def _serve_call(session, op: str, args) -> bytes:
    """The child's answer to a pickled call (op, *args) of CALLS: the pickled ("ok", result)."""
    import numpy as np

    if op not in CALLS:
        raise RuntimeError(f"unknown request {op!r}")
    result = getattr(_loaded(session), op)(*args)
    return _pickled(("ok", result.tolist() if isinstance(result, np.ndarray) else result))


def _pickled(obj) -> bytes:
    return _PICKLED + pickle.dumps(obj, protocol=5)


def main(argv: list[str]) -> int:
    """The child: host one session and answer the parent's requests until "close" or the pipe closes."""
    for sig in STOP_SIGNALS:  # a stop is the parent's to handle, also when sent to the whole process group
        signal.signal(sig, signal.SIG_IGN)  # (a terminal's Ctrl-C, timeout, systemd, Slurm): it closes this child
    rfd, wfd, ppid = (int(a) for a in argv)
    if os.getppid() != ppid:
        return 3
    threading.Thread(target=_watch_parent, args=(ppid,), daemon=True).start()
    _line_buffered_output()
    from multiprocessing.connection import Connection

    rx, tx = Connection(rfd, writable=False), Connection(wfd, readable=False)
    session = progress = None
    while True:
        try:
            raw = rx.recv_bytes()
        except (EOFError, OSError):  # the parent is gone (its end closes at close() after this one's exit)
            _orphaned()
        try:
            if raw[:1] == _INTERVAL:
                answer = _serve_interval(session, raw, progress)
            else:
                op, *args = pickle.loads(raw[1:])
                if op == "close":
                    if session is not None:
                        session.close()
                    tx.send_bytes(_pickled(("ok", None)))
                    break
                if op in _OPENERS:
                    session, progress = _open(op, *args)
                    answer = _pickled(("ok", None))
                else:
                    answer = _serve_call(session, op, args)
        except Exception as err:  # an FMI call that failed: the parent raises FmuError with it
            answer = _pickled(("err", type(err).__name__, str(err)))
        try:
            tx.send_bytes(answer)
        except OSError:
            break
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    sys.stderr.flush()
    _flush_c_stdio()
    os._exit(code)  # the FMU is freed: skip the interpreter's teardown (the parent waits for this exit)
