"""CasADi Functions compiled to C, cached on disk by content hash (docs/method.md section 5.1).

`compiled(f)` returns f as an external Function: CasADi generates f's C code, and the shared library
built from it is kept at `<cache>/<name>-<hash>.so`. The SHA-256 covers the generated C source, the compiler
command and casadi's version, so a different graph, a different number inside the graph or another
compiler never reuses a library. A hit costs one `dlopen`; a miss one compiler run (about 0.5 s for
usvx's Functions), written to a temporary file and renamed, so concurrent sweep workers are safe.

The compiler is `$CC`, else `cc`, with `-O2 -ffp-contract=off` and no fast-math: the C evaluates the
same IEEE operations in the same order as CasADi's interpreter (tests/test_compiled.py compares them).

f itself is returned when compiling is off (`USVX_COMPILE=0`), when no compiler is found, when the
cache folder cannot be written, when the compiler fails, or when it gives no result within
`USVX_COMPILE_TIMEOUT` seconds (45; remembered beside the library, so the next process does not
wait again). usvx then says so once per process on stderr and goes on interpreted: the same
numbers, more slowly. The compiler runs in a temporary folder of the cache (its own temporary files
too), in a process group that dies with usvx; the next compile removes what a killed one left.

`by_structure(key, build)` also skips building the graph: an index file, named by a hash of `key` (what
the graph is built from), of usvx's own Python sources, the compiler and casadi's version, names the
library compiled for it before. Any change to usvx's code misses the index, and the graph is built,
hashed and compiled (or found) as above.

`c_library(source)` does the same for a C file of usvx's own (usvx/control/c/tube_qp.c, the structured
tube QP): compiled with the same flags, cached by the same hash, loaded with ctypes; None where the
Functions would run interpreted, and its caller then takes its other path.

The cache folder is `$USVX_CACHE_DIR`, else the user cache directory (`~/.cache/usvx` on Linux).
"""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Callable

import casadi as ca

from ..errors import env_limit
from ..proc import die_with_parent, kill_group, pid_alive

FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
SUFFIX = ".dll" if sys.platform == "win32" else ".so"
_LOADED: dict = {}  # f -> (its compiled Function, library) or (f, None), for this process
MEMO_SIZE = 128
COMPILE_TIMEOUT_S = 45.0  # default limit of one compiler run, s (USVX_COMPILE_TIMEOUT); then interpreted
_SAID: set[str] = set()
_C_LOADED: dict = {}  # C source -> its ctypes library or None, for this process
_ON_COMPILE: list[Callable[[str], contextlib.AbstractContextManager]] = [lambda name: contextlib.nullcontext()]


def on_compile(hook: Callable[[str], contextlib.AbstractContextManager]) -> None:
    """hook(name) is the context each compiler run happens in (the CLI shows it as progress)."""
    _ON_COMPILE[0] = hook


def enabled() -> bool:
    """False when USVX_COMPILE is 0, off, false or no."""
    return os.environ.get("USVX_COMPILE", "1").strip().lower() not in ("0", "off", "false", "no")


def cache_dir() -> Path:
    """Where compiled Functions are kept: $USVX_CACHE_DIR, else the user cache directory of usvx."""
    env = os.environ.get("USVX_CACHE_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("usvx")) / "compiled"


def compiler() -> str | None:
    """The C compiler's path ($CC, else cc), or None when there is none."""
    return shutil.which(os.environ.get("CC") or "cc")


def say_once(message: str) -> None:
    """Write `usvx: message` to stderr, once per process."""
    if message not in _SAID:
        _SAID.add(message)
        print(f"usvx: {message}", file=sys.stderr)


def available() -> bool:
    """True when Functions will be compiled here; when only the compiler is missing, says so (once)."""
    if not enabled():
        return False  # asked for: nothing to say
    if compiler() is None:
        say_once(f"no C compiler ({os.environ.get('CC') or 'cc'}) was found: CasADi Functions run interpreted, "
                 "with the same results, more slowly (install gcc, or set CC)")
        return False
    return True


def compiled(f: ca.Function) -> ca.Function:
    """f compiled to C (from the disk cache, or built now), or f itself when that is not possible."""
    return _compiled(f)[0]


def _compiled(f: ca.Function) -> tuple[ca.Function, Path | None]:
    """(compiled f, its library), or (f, None); remembered for this process."""
    if not enabled():
        return f, None
    if f not in _LOADED:
        if len(_LOADED) >= MEMO_SIZE:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[f] = _compile(f) if available() else (f, None)
    return _LOADED[f]


def by_structure(key: tuple, build: Callable[[], ca.Function]) -> ca.Function:
    """compiled(build()), without calling build when the index records a library for key.

    key: plain values (numbers, strings, tuples) that fix the graph build() returns, given usvx's code."""
    if not enabled() or not available():
        return build()
    folder = cache_dir()
    entry = folder / "index" / (_hash(repr(key), source_version(), compiler(), *FLAGS, ca.__version__)[:40] + ".txt")
    try:
        name, lib = entry.read_text().split("\n")[:2]
        return ca.external(name, str(folder / lib))
    except (OSError, ValueError, RuntimeError):  # no entry yet, or its library is gone or damaged
        pass
    f = build()
    g, lib = _compiled(f)
    if lib is not None:
        try:
            entry.parent.mkdir(parents=True, exist_ok=True)
            _write_atomic(entry, f"{f.name()}\n{lib.name}\n")
        except OSError:  # the library is there; only the next process's shortcut is lost
            pass
    return g


def compile_timeout() -> float:
    """Seconds one compiler run may take: $USVX_COMPILE_TIMEOUT, else COMPILE_TIMEOUT_S."""
    return env_limit("USVX_COMPILE_TIMEOUT", COMPILE_TIMEOUT_S, "seconds")


def _run_compiler(cmd: list[str], folder: Path, timeout: float) -> tuple[bool | str, str]:
    """Run the compiler in folder (its temporary files there too, not in TMPDIR), in a session of its
    own that dies with usvx; (False, stderr) on success, (True, stderr) on failure, ("timeout", "")
    after timeout s. On any exception (a stop signal) the compiler and its children are killed first."""
    if shutil.which("sh"):  # a shell that, told by the kernel that usvx died, kills the compiler's whole group
        cmd = ["sh", "-c", 'trap "kill -KILL 0" TERM; "$@" & wait $!', "sh", *cmd]
    proc = subprocess.Popen(cmd, cwd=folder, env={**os.environ, "TMPDIR": str(folder)}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: die_with_parent(signal.SIGTERM))
    try:
        _, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        return "timeout", ""
    except BaseException:
        kill_group(proc)
        raise
    kill_group(proc)  # anything the compiler left running in its group
    return proc.returncode != 0, stderr


_LEFT = re.compile(r"^\.(build|entry)-(\d+)-")


def tidy(folder: Path) -> None:
    """Remove the temporary build folders and index entries in the cache whose process (the PID in
    the name) is dead: what a killed compile left."""
    for sub in (folder, folder / "index"):
        if not sub.is_dir():
            continue
        for p in sub.iterdir():
            m = _LEFT.match(p.name)
            if m and not pid_alive(int(m[2])):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".entry-{os.getpid()}-")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)  # whole or absent, as the libraries


@lru_cache(maxsize=1)
def source_version() -> str:
    """A hash of usvx's own Python sources (the code that builds every graph)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def _hash(*parts: str) -> str:
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


def _compile(f: ca.Function) -> tuple[ca.Function, Path | None]:
    """(the compiled f, its library) or, when that fails (said once), (f, None)."""
    cg = ca.CodeGenerator(f.name() + ".c", {"with_header": False})
    cg.add(f)
    source = cg.dump()
    for attempt in range(2):  # a damaged file in the cache (e.g. a full disk) is built once again
        lib = _library(f.name(), source)
        if lib is None:
            return f, None
        try:
            return ca.external(f.name(), str(lib)), lib
        except RuntimeError as err:  # damaged, or built but not loadable here (another loader, a foreign compiler)
            lib.unlink(missing_ok=True)
            if attempt:
                say_once(f"the compiled library {lib.name} cannot be loaded ({str(err).splitlines()[0][:200]}): "
                         "CasADi Functions run interpreted, with the same results, more slowly")
    return f, None


def c_library(source: Path) -> ctypes.CDLL | None:
    """A C file of usvx's own (no CasADi inside) compiled the same way and cached by the same hash, loaded
    with ctypes; None when compiling is off or not possible (said once), the caller then takes its
    interpreted path. Remembered for this process."""
    if not enabled() or not available():
        return None
    if source not in _C_LOADED:
        _C_LOADED[source] = None
        text = source.read_text()
        for attempt in range(2):  # a damaged file in the cache is built once again
            lib = _library(source.stem, text)
            if lib is None:
                break
            try:
                _C_LOADED[source] = ctypes.CDLL(str(lib))
                break
            except OSError as err:
                lib.unlink(missing_ok=True)
                if attempt:
                    say_once(f"the compiled library {lib.name} cannot be loaded ({str(err)[:200]}): its path runs "
                             "interpreted, with the same results, more slowly")
    return _C_LOADED[source]


def _library(name: str, source: str) -> Path | None:
    """The shared library of a C source, from the cache or compiled now; None when that fails (said once)."""
    cc = compiler()
    key = _hash(source, cc, *FLAGS, ca.__version__)
    folder = cache_dir()
    lib = folder / f"{name}-{key[:32]}{SUFFIX}"
    if lib.exists():
        return lib
    limit = compile_timeout()
    gave_up = lib.with_suffix(".timeout")  # compiling this source took longer than the limit written inside
    try:
        if float(gave_up.read_text()) >= limit:
            say_once(f"compiling {name} took more than {limit:g} s before (USVX_COMPILE_TIMEOUT): CasADi "
                     "Functions run interpreted, with the same results, more slowly")
            return None
    except (OSError, ValueError):
        pass
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tidy(folder)
        with tempfile.TemporaryDirectory(dir=folder, prefix=f".build-{os.getpid()}-") as tmp:
            c = Path(tmp) / f"{name}.c"
            c.write_text(source)
            built = Path(tmp) / lib.name
            with _ON_COMPILE[0](name):
                failed, stderr = _run_compiler([cc, *FLAGS, str(c), "-o", str(built), "-lm"], Path(tmp), limit)
            if failed == "timeout":
                _write_atomic(gave_up, f"{limit:g}\n")
                say_once(f"the C compiler {cc} gave no result within {limit:g} s (USVX_COMPILE_TIMEOUT): CasADi "
                         "Functions run interpreted, with the same results, more slowly")
                return None
            if failed:
                first = (stderr.strip().splitlines() or ["no message"])[0]
                say_once(f"the C compiler {cc} failed ({first}): CasADi Functions run interpreted, with the "
                         "same results, more slowly")
                return None
            os.replace(built, lib)  # atomic: a concurrent worker sees the whole library or none
    except OSError as err:
        say_once(f"compiled Functions cannot be kept in {folder} ({err.strerror or err}): CasADi Functions run "
                 "interpreted, with the same results, more slowly (set USVX_CACHE_DIR)")
        return None
    return lib
