"""CasADi Functions compiled to C, cached on disk by content hash (docs/method.md section 5.1).

`compiled(f)` returns f as an external Function: CasADi generates f's C code, and the shared library
built from it is kept at `<cache>/<sha256>.so`. The hash covers the generated C source, the compiler
command and casadi's version, so a different graph, a different number inside the graph or another
compiler never reuses a library. A hit costs one `dlopen`; a miss one compiler run (about 0.5 s for
usvx's Functions), written to a temporary file and renamed, so concurrent sweep workers are safe.

The compiler is `$CC`, else `cc`, with `-O2 -ffp-contract=off` and no fast-math: the C evaluates the
same IEEE operations in the same order as CasADi's interpreter (tests/test_compiled.py compares them).

f itself is returned when compiling is off (`USVX_COMPILE=0`), when no compiler is found, when the
cache folder cannot be written or when the compiler fails. usvx then says so once per process on
stderr and goes on interpreted: the same numbers, more slowly.

The cache folder is `$USVX_CACHE_DIR`, else the user cache directory (`~/.cache/usvx` on Linux).
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca

FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
SUFFIX = ".dll" if sys.platform == "win32" else ".so"
_LOADED: dict = {}  # f -> its compiled Function (or f), for this process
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
    if not enabled():
        return f
    if f not in _LOADED:
        if len(_LOADED) >= MEMO_SIZE:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[f] = _compile(f) if available() else f
    return _LOADED[f]


def _compile(f: ca.Function) -> ca.Function:
    cc = compiler()
    cg = ca.CodeGenerator(f.name() + ".c", {"with_header": False})
    cg.add(f)
    source = cg.dump()
    key = hashlib.sha256("\0".join([source, cc, *FLAGS, ca.__version__]).encode()).hexdigest()
    folder = cache_dir()
    lib = folder / f"{f.name()}-{key[:32]}{SUFFIX}"
    if lib.exists():
        try:
            return ca.external(f.name(), str(lib))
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
                return f
            os.replace(built, lib)  # atomic: a concurrent worker sees the whole library or none
    except OSError as err:
        say_once(f"compiled Functions cannot be kept in {folder} ({err.strerror or err}): CasADi Functions run "
                 "interpreted, with the same results, more slowly (set USVX_CACHE_DIR)")
        return f
    try:
        return ca.external(f.name(), str(lib))
    except RuntimeError as err:  # built but not loadable here (another loader, a foreign compiler)
        say_once(f"the compiled library {lib.name} cannot be loaded ({str(err).splitlines()[0][:200]}): CasADi "
                 "Functions run interpreted, with the same results, more slowly")
        return f
