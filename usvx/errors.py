"""The two kinds of user-facing error usvx raises; the CLI prints them without a traceback.

The consistency conditions behind FieldError are those of docs/method.md sections 4.3 and 5.2.

- InputError: bad input found while reading a file; str(err) is the complete message.
- FieldError: a value that is valid on its own but cannot work (a tube too large for the
  constraints, an FMU without the mapped variable, ...); `field` is the dotted scenario path,
  so the CLI can add the file and the line.
"""
from __future__ import annotations


class InputError(Exception):
    """Bad user input. str(err) is the complete message to print (no traceback)."""


class FieldError(ValueError):
    """An inconsistent setting; `field` names the scenario field at fault (dotted path)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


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
