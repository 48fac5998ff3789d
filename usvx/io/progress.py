"""Progress of long jobs on the terminal (README "Commands"): one rich display on standard error,
shared by every job of the process (a run's bar, a compile's spinner inside a build's), drawn only
when standard error is a terminal and the command is not quiet; piped or with --quiet, nothing.
Each bar is removed when its job ends, so the command's own lines stay as they were. A run's bar
counts the simulated time of docs/method.md section 6.
"""
from __future__ import annotations

import contextlib
import os
import sys

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

_STATE = {"quiet": True, "display": None, "open": 0, "pid": None}  # quiet until a command says otherwise (enable)


def terminal() -> bool:
    """Whether standard error is a terminal that can take a live display (not TERM=dumb)."""
    try:
        return sys.stderr.isatty() and os.environ.get("TERM", "") != "dumb"
    except (AttributeError, ValueError):  # a closed or replaced stream
        return False


def enable(quiet: bool = False) -> None:
    """Allow progress for this command: shown if not quiet and standard error is a terminal."""
    _STATE["quiet"], _STATE["pid"] = quiet or not terminal(), os.getpid()


def shown() -> bool:
    """Whether progress is drawn: enabled, and in the process that enabled it (not a forked worker)."""
    return not _STATE["quiet"] and _STATE["pid"] == os.getpid()


def _display() -> Progress:
    if _STATE["display"] is None:
        columns = [SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[detail]}"),
                   TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]
        _STATE["display"] = Progress(*columns, console=Console(file=sys.stderr, force_terminal=True), transient=True)
    return _STATE["display"]


class Task:
    """One job's line: update(completed, detail) as it goes; a no-op when progress is not shown."""

    def __init__(self, display: Progress | None, task_id):
        self._display, self._id = display, task_id

    def update(self, completed: float | None = None, detail: str | None = None, total: float | None = None,
               refresh: bool = False) -> None:
        """Set the job's state; refresh: draw it now (else at the next of 10 redraws a second)."""
        if self._display is None:
            return
        fields = {} if detail is None else {"detail": detail}
        if completed is not None:
            fields["completed"] = completed
        if total is not None:
            fields["total"] = total
        self._display.update(self._id, refresh=refresh, **fields)


@contextlib.contextmanager
def job(description: str, total: float | None = None, detail: str = ""):
    """A line for the block's job (a bar to `total`, else a spinner), removed as the block ends."""
    if not shown():
        yield Task(None, None)
        return
    display = _display()
    if _STATE["open"] == 0:
        display.start()
    _STATE["open"] += 1
    task_id = display.add_task(description, total=total, detail=detail)
    try:
        yield Task(display, task_id)
    finally:
        display.remove_task(task_id)
        _STATE["open"] -= 1
        if _STATE["open"] == 0:
            display.stop()
            _STATE["display"] = None
