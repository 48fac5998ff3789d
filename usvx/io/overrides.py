"""`--set FIELD=VALUE` on the command line (README "Commands"): a dotted scenario field (list items
by their 0-based index) and a YAML value, applied to the file's data before it is validated, so an
override is checked as the file is; its messages name the option instead of a line. (The fields'
meaning: docs/method.md.)
"""
from __future__ import annotations

import re

import yaml

from ..errors import InputError

_FIELD = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.([A-Za-z_][A-Za-z0-9_]*|\d+))*$")
MAX_VALUE = 10_000  # characters of one value: a few vectors, never a file


class Override:
    """One --set: its dotted field, its path (keys and list indices) and its parsed value."""

    def __init__(self, text: str):
        field, eq, raw = text.partition("=")
        field = field.strip()
        if not eq or not field:
            raise InputError(f"--set {text}: expected FIELD=VALUE, e.g. --set mpc.horizon=30")
        if not _FIELD.match(field):
            raise InputError(f"--set {text}: {field!r} is not a dotted field name (e.g. gains.Lambda or "
                             "command.waypoints.0.x)")
        if len(raw) > MAX_VALUE:
            raise InputError(f"--set {field}: a value of more than {MAX_VALUE} characters")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as err:
            problem = getattr(err, "problem", None) or str(err).splitlines()[0]
            raise InputError(f"--set {field}: {raw!r} is not a YAML value ({problem})") from None
        self.field, self.value = field, value
        self.path = tuple(int(p) if p.isdigit() else p for p in field.split("."))

    def apply(self, data: dict) -> None:
        """Set the value in data (a scenario file's mapping), making the mappings on the way."""
        cur = data
        for i, key in enumerate(self.path[:-1]):
            nxt = self.path[i + 1]
            here = ".".join(map(str, self.path[:i + 1]))
            if isinstance(cur, list):
                if not isinstance(key, int) or not 0 <= key < len(cur):
                    raise InputError(f"--set {self.field}: {here}: no item {key} (the list has {len(cur)})")
                cur = cur[key]
                continue
            if not isinstance(cur, dict):
                raise InputError(f"--set {self.field}: {here}: the field above it is a value, not a section")
            if key not in cur or cur[key] is None:
                if isinstance(nxt, int):
                    raise InputError(f"--set {self.field}: {here}: not in the file, so it has no item {nxt}")
                cur[key] = {}
            cur = cur[key]
        last = self.path[-1]
        if isinstance(cur, list):
            if not isinstance(last, int) or not 0 <= last < len(cur):
                raise InputError(f"--set {self.field}: no item {last} (the list has {len(cur)})")
        elif not isinstance(cur, dict):
            raise InputError(f"--set {self.field}: the field above it is a value, not a section")
        cur[last] = self.value


def parse(texts: list[str] | None) -> list[Override]:
    """The --set options, in order (a later one on the same field wins)."""
    return [Override(t) for t in texts or []]


def editor(overrides: list[Override]):
    """(edit(data), origin(loc)) for spec.scenario.load_scenario: apply the overrides; name the
    --set option a field at or below an overridden one came from (else None)."""
    def edit(data: dict) -> None:
        for o in overrides:
            o.apply(data)

    def origin(loc: tuple) -> str | None:
        return next((f"--set {o.field}" for o in reversed(overrides) if tuple(loc[:len(o.path)]) == o.path), None)

    return edit, origin
