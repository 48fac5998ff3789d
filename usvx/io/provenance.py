"""Where a result came from (README "Outputs"): the versions of usvx and of the libraries that
compute it, the project's git commit when usvx runs from a checkout, the date, the host and the
command line. Written into metrics.json, the header of scenario.resolved.yaml and sweep.json (the
outputs of docs/method.md section 6).

Nothing here touches the network: the commit is read with a local `git` (absent git, or not a
checkout: null).
"""
from __future__ import annotations

import datetime
import functools
import platform
import shlex
import socket
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

PACKAGES = ("usvx", "casadi", "fmpy", "numpy")  # the versions recorded, with Python's
_COMMAND: list[str] = []  # the command line the CLI was given (set_command), else sys.argv


def set_command(argv: list[str]) -> None:
    """Record the command line of this process's usvx command (the CLI calls it as a command starts)."""
    _COMMAND[:] = [str(a) for a in argv]


def command_line() -> str:
    """The command line, shell-quoted: `usvx ...` as the CLI was given it, else this process's argv."""
    return shlex.join(_COMMAND or sys.argv)


def _version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def git_commit() -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout usvx's source is in; (None, None) if it is not in one or git is absent."""
    here = Path(__file__).resolve().parents[2]
    try:
        top = subprocess.run(["git", "-C", str(here), "rev-parse", "--show-toplevel"], capture_output=True,
                             text=True, timeout=10)
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != here:
            return None, None  # not a checkout of this project (e.g. installed into another repository's venv)
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None, None
    if head.returncode != 0:
        return None, None
    return head.stdout.strip() or None, (bool(status.stdout.strip()) if status.returncode == 0 else None)


def collect() -> dict:
    """The provenance record: versions, git commit (and whether the checkout had uncommitted changes),
    UTC date (ISO 8601), host name, platform and command line."""
    commit, dirty = git_commit()
    return {
        **{name: _version(name) for name in PACKAGES},
        "python": platform.python_version(),
        "git_commit": commit,
        "git_dirty": dirty,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "command": command_line(),
    }


def header(record: dict) -> str:
    """The record as a YAML comment block (one `# key: value` line each), for scenario.resolved.yaml."""
    lines = ["# Written by usvx. Provenance:"]
    lines += [f"#   {key}: {'null' if value is None else value}" for key, value in record.items()]
    return "\n".join(lines) + "\n"
