"""CasADi Functions compiled to C, cached on disk by content hash (docs/method.md section 5.1).

`compiled(f)` returns f as an external Function: CasADi generates f's C code, and the shared library
built from it is kept at `<cache>/<name>-<hash>.so`. The SHA-256 covers the generated C source, the compiler
command and casadi's version, so a different graph, a different number inside the graph or another
compiler never reuses a library. A hit costs one `dlopen`; a miss one compiler run (about 0.5 s for
usvx's Functions), written to a temporary file and renamed, so concurrent sweep workers are safe.

The compiler is `$CC`, else `cc`, with `-O2 -ffp-contract=off` and no fast-math: the C evaluates the
same IEEE operations in the same order as CasADi's interpreter (tests/test_compiled.py compares them).

f itself is returned when compiling is off (`USVX_COMPILE=0`), when no compiler is found, when the
cache folder cannot be written or when the compiler fails. usvx then says so once per process on
stderr and goes on interpreted: the same numbers, more slowly.

`by_structure(key, build)` also skips building the graph: an index file, named by a hash of `key` (what
the graph is built from), of usvx's own Python sources, the compiler and casadi's version, names the
library compiled for it before. Any change to usvx's code misses the index, and the graph is built,
hashed and compiled (or found) as above.

The cache folder is `$USVX_CACHE_DIR`, else the user cache directory (`~/.cache/usvx` on Linux).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Callable

import casadi as ca

FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
SUFFIX = ".dll" if sys.platform == "win32" else ".so"
_LOADED: dict = {}  # f -> (its compiled Function, library) or (f, None), for this process
MEMO_SIZE = 128
COMPILE_TIMEOUT_S = 600
_SAID: set[str] = set()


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
            fd, tmp = tempfile.mkstemp(dir=entry.parent, prefix=".entry-")
            with os.fdopen(fd, "w") as fh:
                fh.write(f"{f.name()}\n{lib.name}\n")
            os.replace(tmp, entry)  # whole or absent, as the libraries
        except OSError:  # the library is there; only the next process's shortcut is lost
            pass
    return g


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
    cc = compiler()
    cg = ca.CodeGenerator(f.name() + ".c", {"with_header": False})
    cg.add(f)
    source = cg.dump()
    key = _hash(source, cc, *FLAGS, ca.__version__)
    folder = cache_dir()
    lib = folder / f"{f.name()}-{key[:32]}{SUFFIX}"
    if lib.exists():
        try:
            return ca.external(f.name(), str(lib)), lib
        except RuntimeError:  # a damaged file (e.g. a full disk): built again below
            lib.unlink(missing_ok=True)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
            c = Path(tmp) / f"{f.name()}.c"
            c.write_text(source)
            built = Path(tmp) / lib.name
            try:
                proc = subprocess.run([cc, *FLAGS, str(c), "-o", str(built), "-lm"], capture_output=True, text=True,
                                      timeout=COMPILE_TIMEOUT_S)
                failed, stderr = proc.returncode != 0, proc.stderr
            except subprocess.TimeoutExpired:
                failed, stderr = True, f"no result after {COMPILE_TIMEOUT_S} s"
            if failed:
                first = (stderr.strip().splitlines() or ["no message"])[0]
                say_once(f"the C compiler {cc} failed ({first}): CasADi Functions run interpreted, with the "
                         "same results, more slowly")
                return f, None
            os.replace(built, lib)  # atomic: a concurrent worker sees the whole library or none
    except OSError as err:
        say_once(f"compiled Functions cannot be kept in {folder} ({err.strerror or err}): CasADi Functions run "
                 "interpreted, with the same results, more slowly (set USVX_CACHE_DIR)")
        return f, None
    try:
        return ca.external(f.name(), str(lib)), lib
    except RuntimeError as err:  # built but not loadable here (another loader, a foreign compiler)
        say_once(f"the compiled library {lib.name} cannot be loaded ({str(err).splitlines()[0][:200]}): CasADi "
                 "Functions run interpreted, with the same results, more slowly")
        return f, None
