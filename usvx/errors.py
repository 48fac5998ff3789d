"""Every error usvx reports to a user, under one base; the CLI prints them without a traceback (one
handler, in usvx.cli) and exits with the error's code.

The consistency conditions behind FieldError are those of docs/method.md sections 4.3 and 5.2.

- UsvxError: the base; str(err) is the message, `exit_code` the CLI's exit code.
- InputError (exit 2): bad input found while reading a file; str(err) is the complete message.
- FieldError (exit 2): a value that is valid on its own but cannot work (a tube too large for the
  constraints, an FMU without the mapped variable, ...); `field` is the dotted scenario path,
  so the CLI can add the file and the line.
- Problems (exit 2): every FieldError of one scenario, for `usvx validate`, which reports them all.
- Failure (exit 1): valid input whose computation failed (an FMU that crashed, a fit that failed).
- Stopped: a stop signal (SIGINT, SIGTERM, SIGHUP) ended the work; exit 128 + the signal's number.
"""
from __future__ import annotations

import signal


class UsvxError(Exception):
    """An error usvx reports to a user: str(err) is the message, exit_code the CLI's exit code."""

    exit_code = 2


class InputError(UsvxError):
    """Bad user input. str(err) is the complete message to print (no traceback)."""


class FieldError(UsvxError, ValueError):
    """An inconsistent setting; `field` names the scenario field at fault (dotted path)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


class Problems(UsvxError):
    """Every FieldError one check of a scenario found (`usvx validate`): `errors`, in the order found."""

    def __init__(self, errors: list[FieldError]):
        super().__init__("; ".join(f"{e.field}: {e}" for e in errors))
        self.errors = list(errors)


class Failure(UsvxError):
    """Valid input whose computation failed (exit 1); str(err) is the message."""

    exit_code = 1


def env_limit(name: str, default: float, unit: str) -> float:
    """A positive, finite limit from the environment variable `name` (default if unset or empty).

    Raises InputError naming the variable for anything else.
    """
    import math
    import os

    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (0 < value < math.inf):
        raise InputError(f"{name}: expected a positive number of {unit}, got {raw!r}")
    return value


# ------------------------------------------------------------- stop signals (README "Reliability")
STOP_EXIT = {"SIGINT": 130, "SIGTERM": 143, "SIGHUP": 129}  # exit code of a run each stop signal ended (128 + n)
STOP_SIGNALS = tuple(getattr(signal, name) for name in STOP_EXIT)  # their numbers


class Stopped(KeyboardInterrupt):
    """A stop signal ended the work: `signal` is its name (SIGINT for Ctrl-C, SIGTERM, SIGHUP).
    A KeyboardInterrupt, so every path that keeps what was computed on Ctrl-C keeps it for all three."""

    def __init__(self, name: str = "SIGINT"):
        super().__init__(name)
        self.signal = name


def stop_exit_code(err: BaseException) -> int:
    """The exit code for a KeyboardInterrupt (a Stopped names its signal; plain Ctrl-C is 130)."""
    return STOP_EXIT.get(getattr(err, "signal", "SIGINT"), 130)


def stop_on_signals() -> None:
    """Make SIGTERM and SIGHUP raise Stopped, as SIGINT raises KeyboardInterrupt, in the main thread,
    so that what `timeout`, systemd, a batch system or a closed terminal sends ends the work the way
    Ctrl-C does (instead of killing the process outright)."""
    def raise_stopped(signum, frame):
        raise Stopped(signal.Signals(signum).name)

    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            try:
                signal.signal(getattr(signal, name), raise_stopped)
            except ValueError:  # not the main thread
                pass
