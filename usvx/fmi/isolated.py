"""An FMU in its own process (docs/method.md section 6.2), as OSP's proxy-fmu runs them.

`IsolatedSession` has the methods of usvx.fmi.session.FmuSession that usvx.plant.fmu.FmuPlant
calls, and forwards each to an FmuSession hosted by a child process (`python -m
usvx.fmi.isolated`), over two pipes (multiprocessing.connection framing). `interval` (the S
communication steps of a sampling interval under the control law: one round trip per sample, the
plant's hot path) is packed as raw numbers, the other calls are pickled tuples. Before each step of an interval the child writes
its time into a shared 8-byte file, so that a crash is reported at the step where it happened.

What the parent guarantees:
- the FMU is unpacked by the parent into a temporary folder the parent removes at close(), on
  every path (an error, a crash of the child, KeyboardInterrupt; at interpreter exit at the latest);
- a child that dies (a signal such as SIGSEGV or SIGABRT, or exit() inside the FMU) or does not
  answer within `step_timeout` seconds (it is killed) raises FmuCrash naming the FMU file, the
  simulation time, the call and the signal, exit code or timeout; an FMI call that fails in the
  child (fmi2Error, ...) raises FmuError;
- the child is always killed and reaped: at close(), after a failure, on KeyboardInterrupt; it
  ignores SIGINT (the parent handles Ctrl-C) and exits by itself when its parent dies.
"""
from __future__ import annotations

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

START_TIMEOUT = 120.0  # s: starting the child, loading the binary and instantiating the FMU
CLOSE_TIMEOUT = 5.0  # s: terminate/freeInstance and the child's exit, before it is killed
_OPS = ("set", "set_reals", "get_real", "initialize", "step", "advance", "set_loop", "refs")
_INTERVAL, _PICKLED, _REALS = b"I", b"P", b"R"  # the first byte of a message: its encoding
_HEADER4 = struct.Struct("<IIII")


def _pack_interval(in_refs, out_refs, extra_refs, eta, eta_bar, nu_mid, K, e_bar, omega_bar, on, A_mid, B_mid,
                   h) -> bytes:
    import numpy as np

    ni, no, ne, S = len(in_refs), len(out_refs), len(extra_refs), e_bar.shape[1] - 1
    refs = struct.pack(f"<{ni + no + ne}I", *in_refs, *out_refs, *extra_refs)
    reals = np.concatenate([[h, on], np.ravel(eta), np.ravel(omega_bar), np.ravel(eta_bar), np.ravel(nu_mid),
                            np.ravel(K), np.ravel(e_bar), np.ravel(A_mid), np.ravel(B_mid)]).astype("<f8")
    assert reals.size == 8 + 3 * (S + 1) * 3 + 9 * (S + 1) + 18 * S
    return _INTERVAL + _HEADER4.pack(ni, no, ne, S) + refs + reals.tobytes()


def _unpack_interval(msg: bytes) -> tuple:
    """The arguments of FmuSession.interval (without progress)."""
    import numpy as np

    ni, no, ne, S = _HEADER4.unpack_from(msg, 1)
    at = 1 + _HEADER4.size
    refs = list(struct.unpack_from(f"<{ni + no + ne}I", msg, at))
    x = np.frombuffer(msg, "<f8", offset=at + 4 * (ni + no + ne)).astype(float)  # a copy: aligned, native
    h, on = float(x[0]), float(x[1])
    sizes = [3, 3, 3 * (S + 1), 3 * (S + 1), 9 * (S + 1), 3 * (S + 1), 9 * S, 9 * S]
    parts, k = [], 2
    for n in sizes:
        parts.append(x[k:k + n])
        k += n
    eta, wbar, eta_bar, nu_mid, K, e_bar, A_mid, B_mid = parts
    return (refs[:ni], refs[ni:ni + no], refs[ni + no:], eta, eta_bar.reshape(3, S + 1), nu_mid.reshape(3, S + 1),
            K.reshape(S + 1, 3, 3), e_bar.reshape(3, S + 1), wbar, on, A_mid.reshape(S, 3, 3), B_mid.reshape(S, 3, 3), h)


class FmuError(RuntimeError):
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


def _release(state: dict) -> None:
    """Kill and reap the child, close the pipes, remove the unpacked FMU (idempotent)."""
    proc = state.get("proc")
    if proc is not None:
        if proc.poll() is None:
            try:
                proc.kill()
            except OSError:
                pass
        try:
            proc.wait()
        except Exception:  # noqa: BLE001  (reaping must not fail the caller)
            pass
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
    """One instance of an FMU in a child process, stepped from t = 0 (the FmuSession methods FmuPlant uses)."""

    def __init__(self, path: Path, md, interface: str, *, step_timeout: float = 30.0, instance: str = "usvx_plant",
                 me_substeps: int = 4, me_solver: str = "cvode", me_rtol: float = 1e-8, system=None):
        """system: a usvx.fmi.system.SystemStructure to host as a SystemSession instead of the FMU at path
        (path: the structure file; md, interface unused); its resolved copy and libcosim's unpacked FMUs
        (the child's TMPDIR) are in the folder this session removes."""
        from multiprocessing.connection import Connection

        from .session import extract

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
                from .system import write_resolved

                (root / "tmp").mkdir()
                opening = ("open_system", str(self.path), str(write_resolved(system, root / "fmu")),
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
            if system is not None:
                env["TMPDIR"] = str(root / "tmp")  # libcosim unpacks the FMUs there: removed with the folder
            package = str(Path(__file__).resolve().parents[2])  # the folder holding the usvx package
            env["PYTHONPATH"] = package + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            try:
                os.fstat(2)
                out = 2  # the FMU's prints (fmpy's logger, printf) go to stderr, not into usvx's stdout
            except OSError:
                out = subprocess.DEVNULL
            try:
                self._state["proc"] = subprocess.Popen(
                    [sys.executable, "-m", "usvx.fmi.isolated", str(to_child), str(from_child), str(os.getpid())],
                    pass_fds=(to_child, from_child), stdin=subprocess.DEVNULL, stdout=out, env=env)
            finally:  # the child's ends: closed here, so that its death is seen as end of file
                os.close(to_child)
                os.close(from_child)
            self._poller = select.poll()  # registered once: cheaper per call than Connection.poll
            self._poller.register(to_parent, select.POLLIN | select.POLLHUP | select.POLLERR)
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
                tx.send_bytes(msg if isinstance(msg, bytes) else _PICKLED + pickle.dumps(msg, protocol=5))
                answered = self._wait(timeout, watch=isinstance(what, tuple))
                reply = rx.recv_bytes() if answered else None
            except (EOFError, OSError):  # the child is gone
                what = self._what(what)
                try:
                    rc = proc.wait(timeout=CLOSE_TIMEOUT)
                except subprocess.TimeoutExpired:
                    rc = None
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
        if reply[:1] == _REALS:
            import numpy as np

            return np.frombuffer(reply, "<f8", offset=1).copy()
        reply = pickle.loads(reply[1:])
        if reply[0] == "ok":
            return reply[1]
        raise FmuError(f"{self.label} failed {self._what(what)}: {reply[1]}: {reply[2]}")

    def _wait(self, timeout: float, watch: bool) -> bool:
        """Wait for the child's answer; False after timeout s. watch: the call takes several steps,
        and the timeout applies to each (it restarts whenever the child's progress time changes)."""
        if not watch:
            return bool(self._poller.poll(timeout * 1000.0))
        mm = self._state["progress"]
        last, since = mm[:8], time.monotonic()
        slice_ms = max(1.0, 1000.0 * min(timeout / 4, 0.5))
        while True:
            if self._poller.poll(slice_ms):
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

    def interval(self, in_refs, out_refs, extra_refs, eta, eta_bar, nu_mid, K, e_bar, omega_bar, on: float,
                 A_mid, B_mid, h: float):
        """FmuSession.interval in the child: one round trip per sampling interval."""
        import numpy as np

        S = e_bar.shape[1] - 1
        y = self._call(_pack_interval(in_refs, out_refs, extra_refs, eta, eta_bar, nu_mid, K, e_bar, omega_bar, on,
                                      A_mid, B_mid, h), self.step_timeout, ("interval", float(h)))
        self.t = float(y[0])
        n = 3 * (S + 1)
        eta, nu, omega, w = (np.asarray(y[1 + k * n:1 + (k + 1) * n]).reshape(3, S + 1) for k in range(4))
        return eta, nu, omega, w, np.asarray(y[1 + 4 * n:])

    def close(self) -> None:
        """Terminate the FMU, end the child (killed if it does not exit in CLOSE_TIMEOUT), remove the
        unpacked FMU. Idempotent; never raises for a child that already failed."""
        if self._closed:
            return
        self._closed = True
        try:
            proc = self._state.get("proc")
            if proc is not None and self._failed is None and proc.poll() is None:
                try:
                    self._state["tx"].send_bytes(_PICKLED + pickle.dumps(("close",)))
                    if self._state["rx"].poll(CLOSE_TIMEOUT):
                        self._state["rx"].recv_bytes()
                    proc.wait(timeout=CLOSE_TIMEOUT)
                except (EOFError, OSError, subprocess.TimeoutExpired):
                    pass
        finally:
            _release(self._state)
            self._finalizer.detach()


# ------------------------------------------------------------------------ the child
def _watch_parent(ppid: int) -> None:
    """Exit when the parent is gone (reparented), even while the FMU hangs in C (ctypes releases the GIL)."""
    while True:
        time.sleep(0.5)
        if os.getppid() != ppid:
            os._exit(3)


def main(argv: list[str]) -> int:
    """The child: host one FmuSession and answer the parent's calls until "close" or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    rfd, wfd, ppid = (int(a) for a in argv)
    if os.getppid() != ppid:
        return 3
    threading.Thread(target=_watch_parent, args=(ppid,), daemon=True).start()
    from multiprocessing.connection import Connection

    import numpy as np

    rx, tx = Connection(rfd, writable=False), Connection(wfd, readable=False)

    def send(obj) -> None:
        tx.send_bytes(_PICKLED + pickle.dumps(obj, protocol=5))

    session = progress = None
    while True:
        try:
            raw = rx.recv_bytes()
        except (EOFError, OSError):
            break
        try:
            if raw[:1] == _INTERVAL:
                if session is None:
                    raise RuntimeError("the FMU is not loaded")
                eta, nu, omega, w, extra = session.interval(*_unpack_interval(raw), progress=progress)
                tx.send_bytes(_REALS + np.concatenate([[session.t], eta.ravel(), nu.ravel(), omega.ravel(),
                                                       w.ravel(), extra]).astype("<f8").tobytes())
                continue
            msg = pickle.loads(raw[1:])
            op = msg[0]
            if op == "close":
                if session is not None:
                    session.close()
                send(("ok", None))
                break
            if op == "open":
                from fmpy import read_model_description

                from .session import FmuSession

                folder, progress_file, interface, instance, me_substeps, me_solver, me_rtol = msg[1:]
                with open(progress_file, "r+b") as f:
                    progress = np.frombuffer(mmap.mmap(f.fileno(), 8), "<f8", count=1)
                md = read_model_description(os.path.join(folder, "modelDescription.xml"), validate=False)
                session = FmuSession(folder, md, interface, instance=instance, me_substeps=me_substeps,
                                     me_solver=me_solver, me_rtol=me_rtol, unzip_dir=folder)
                result = None
            elif op == "open_system":
                from .system import SystemSession

                structure, resolved, progress_file = msg[1:]
                with open(progress_file, "r+b") as f:
                    progress = np.frombuffer(mmap.mmap(f.fileno(), 8), "<f8", count=1)
                session = SystemSession(structure, resolved=resolved)
                result = None
            elif op in _OPS and session is not None:
                result = getattr(session, op)(*msg[1:])
                if isinstance(result, np.ndarray):
                    result = result.tolist()
            else:
                raise RuntimeError(f"unknown request {op!r}")
            send(("ok", result))
        except Exception as err:  # an FMI call that failed: the parent raises FmuError with it
            try:
                send(("err", type(err).__name__, str(err)))
            except OSError:
                break
    return 0


if __name__ == "__main__":
    code = main(sys.argv[1:])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # the FMU is freed: skip the interpreter's teardown (the parent waits for this exit)
