"""A sweep file's expansion into points: every point resolved and validated before anything runs
(each point one experiment of docs/method.md sections 1-6).

The file format is usvx.spec.sweep; a point's id is the hash of its resolved scenario. The grid's
size is checked against a limit (MAX_POINTS, `--max-points`) from the axis lengths, the repeats and
the bases before anything is expanded, and point labels are built within a bounded length (an axis
value may be a YAML alias bomb: a few hundred bytes that stand for billions of items).
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import InputError
from ..spec.loader import LineMap, load_yaml, validate
from ..spec.scenario import Scenario, load_scenario
from ..spec.sweep import SweepFile, Uniform


@dataclass(frozen=True)
class Point:
    index: int
    values: dict  # axis path -> value (plus the drawn random fields)
    repeat: int
    seed: int | None
    scenario: dict  # the resolved scenario, as plain data
    id: str  # hash of the resolved scenario

    def label(self) -> str:
        return _label(self.values, self.seed)


MAX_POINTS = 100_000  # the default limit on a sweep's size (`usvx sweep --max-points` raises it)
LABEL_WIDTH = 40  # characters of one value in a point's label


def _short(v, width: int = LABEL_WIDTH) -> str:
    """v as JSON text, cut to `width` characters: only as much of v is visited as the cut needs
    (a shared or recursive structure is never serialized whole)."""
    out, n = [], 0
    for piece in _json_pieces(v, width + 1):
        out.append(piece)
        n += len(piece)
        if n > width:
            break
    s = "".join(out)
    return s if len(s) <= width else s[:width - 3] + "..."


def _json_pieces(v, room: int):
    """json.dumps(v) as a lazy stream of pieces (each scalar cut to `room` characters)."""
    if isinstance(v, dict):
        yield "{"
        for i, (k, x) in enumerate(v.items()):
            yield (", " if i else "") + _scalar(k if isinstance(k, str) else str(k), room) + ": "
            yield from _json_pieces(x, room)
        yield "}"
    elif isinstance(v, (list, tuple, set, frozenset)):
        yield "["
        for i, x in enumerate(v):
            if i:
                yield ", "
            yield from _json_pieces(x, room)
        yield "]"
    else:
        yield _scalar(v, room)


def _scalar(v, room: int) -> str:
    if isinstance(v, str):
        return json.dumps(v[:room])
    if isinstance(v, int) and not isinstance(v, bool) and v.bit_length() > 256:
        return f"{'-' if v < 0 else ''}2**{v.bit_length() - 1}..."  # str() of it would take long (or raise)
    if v is None or isinstance(v, (bool, int, float)):
        return json.dumps(v)
    if isinstance(v, (bytes, bytearray)):
        v = v[:room]
    return json.dumps(str(v)[:room])  # dates, bytes, ...: as text


def scenario_id(data: dict) -> str:
    """Stable hash of what a point computes: the resolved scenario (canonical JSON), the usvx
    version, and for an FMU plant the FMU file's contents (a rebuilt FMU is a new point)."""
    payload = {"scenario": data, "usvx": __version__}
    fmu = (data.get("plant") or {}).get("fmu")
    if fmu and Path(fmu).is_file():
        payload["fmu_sha256"] = hashlib.sha256(Path(fmu).read_bytes()).hexdigest()
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def set_path(data: dict, path: str, value) -> None:
    """Set a dotted path (dict keys and list indices) inside plain data; raise KeyError if absent."""
    keys = path.split(".")
    node = data
    for i, key in enumerate(keys[:-1]):
        node = _child(node, key, ".".join(keys[:i + 1]))
    last = keys[-1]
    if isinstance(node, list):
        idx = _index(node, last, path)
        node[idx] = value
    elif isinstance(node, dict):
        node[last] = value  # unknown keys are caught by the scenario's validation
    else:
        raise KeyError(f"{path}: {'.'.join(keys[:-1])} is a value, not a section")


def get_path(data, path: str):
    """The value at a dotted path (dict keys and list indices) of plain data; raise KeyError if absent."""
    node = data
    keys = path.split(".")
    for i, key in enumerate(keys):
        node = _child(node, key, ".".join(keys[:i + 1]))
    return node


def _child(node, key, where):
    if isinstance(node, dict):
        if key not in node:
            raise KeyError(f"{where}: no such field (allowed: {', '.join(node)})")
        return node[key]
    if isinstance(node, list):
        return node[_index(node, key, where)]
    raise KeyError(f"{where}: not a section")


def _index(node: list, key: str, where: str) -> int:
    if not key.isdigit() or int(key) >= len(node):
        raise KeyError(f"{where}: expected a list index below {len(node)}")
    return int(key)


def seed_paths(data, prefix="") -> list[str]:
    """Dotted paths of the integer fields named 'seed' in plain data."""
    out = []
    if isinstance(data, dict):
        for k, v in data.items():
            p = f"{prefix}{k}"
            if k == "seed" and isinstance(v, int):
                out.append(p)
            out += seed_paths(v, p + ".")
    elif isinstance(data, list):
        for i, v in enumerate(data):
            out += seed_paths(v, f"{prefix}{i}.")
    return out


def _draw(spec: Uniform, rng: np.random.Generator):
    lo, hi = (np.asarray(x, float) for x in spec.uniform)
    x = np.asarray(rng.uniform(lo, hi))
    return x.tolist() if x.ndim else float(x)


def combinations(sw: SweepFile) -> list[dict]:
    """The axis combinations, in order: the last axis varies fastest for 'product'."""
    vals = sw.axis_values()
    keys = list(vals)
    if not keys:
        return [{}]
    rows = itertools.product(*vals.values()) if sw.combine == "product" else zip(*vals.values())
    return [dict(zip(keys, row)) for row in rows]


def check_size(sw: SweepFile, path: str | Path = "sweep", max_points: int = MAX_POINTS,
               lines: LineMap | None = None) -> int:
    """The number of points, from the axis lengths, repeat and bases (nothing is built); raise
    InputError naming the largest factor if it is over max_points."""
    n = sw.size()
    if n <= max_points:
        return n
    factors = [(f"axes.{k}", c, ("axes", k)) for k, c in sw.axis_counts().items()]
    if sw.combine == "zip" and factors:
        factors = [(f"combine: zip of {len(factors)} axes", factors[0][1], ("combine",))]
    if sw.repeat > 1:
        factors.append(("repeat", sw.repeat, ("repeat",)))
    if len(sw.bases) > 1:
        factors.append(("base", len(sw.bases), ("base",)))
    field, _, loc = max(factors, key=lambda f: f[1])
    line = lines.line(loc) if lines else None
    detail = " x ".join(f"{c} ({name})" for name, c, _ in factors)
    raise InputError(f"{path}{':' + str(line) if line else ''}: {field}: the sweep would have {n} points ({detail}), "
                     f"more than the limit of {max_points}; --max-points N raises the limit")


def expand(sw: SweepFile, base: dict | list[tuple[str, dict]], path: str | Path = "sweep",
           max_points: int = MAX_POINTS, lines: LineMap | None = None) -> list[Point]:
    """Resolve every point; raise InputError listing every invalid point (nothing runs), or if the
    grid has more than max_points points (checked before anything is expanded).

    base: the base scenario as plain data, or (name, data) per base for a sweep over several."""
    check_size(sw, path, max_points)
    bases = [(None, base)] if isinstance(base, dict) else list(base)
    points, errors = [], []
    index = 0
    for name, data0 in bases:
        seed_fields = sw.seed_fields if sw.seed_fields is not None else seed_paths(data0)
        if sw.repeat > 1 and not seed_fields and not sw.random:
            raise InputError(f"{path}: repeat: {sw.repeat} would run identical copies: the base scenario "
                             f"{name + ' ' if name else ''}has no 'seed' field (e.g. a random disturbance) and the sweep draws no "
                             "random fields")
        index = _expand_base(sw, name, data0, seed_fields, path, index, points, errors, lines)
    if errors:
        n_bad = len({e.split(" ", 2)[1] for e in errors})
        raise InputError(f"{n_bad} of {index} points are invalid; nothing was run:\n" + "\n".join(errors))
    seen = {}
    for p in points:
        if p.id in seen:
            first = points[seen[p.id]]
            field, loc = _duplicate_field(sw, first, p)
            line = lines.line(loc) if lines else None
            raise InputError(f"{path}{':' + str(line) if line else ''}: {field}: points {first.index} and {p.index} "
                             f"resolve to the same scenario ({first.label()} and {p.label()}): remove the duplicate "
                             "values")
        seen[p.id] = p.index
    return points


def _duplicate_field(sw: SweepFile, a: Point, b: Point) -> tuple[str, tuple]:
    """The field to blame for two points resolving to the same scenario: the first one whose values
    differ (they mean the same, e.g. 1 and 1.0), else the axis (or base list) holding a value twice."""
    for key in a.values:
        if _short(a.values.get(key), 200) != _short(b.values.get(key), 200):
            return _field_of(sw, key)
    if a.seed != b.seed:
        return "seed_fields", ("seed_fields",) if sw.seed_fields is not None else ("repeat",)
    for key, ax in sw.axes.items():
        if isinstance(ax, list) and len({_short(v, 200) for v in ax}) < len(ax):
            return f"axes.{key}", ("axes", key)
    return ("base", ("base",)) if len(set(sw.bases)) < len(sw.bases) else ("axes", ("axes",))


def _field_of(sw: SweepFile, key: str) -> tuple[str, tuple]:
    if key == "base" and isinstance(sw.base, list):
        return "base", ("base",)
    if key in sw.random:
        return f"random.{key}", ("random", key)
    return f"axes.{key}", ("axes", key)


class _AxisLines:
    """A point's scenario field -> the line, in the sweep file, of the axis or random field that sets it (or
    a field below it); None for the base's own fields. For validate()'s messages."""

    def __init__(self, sw: SweepFile, lines: LineMap | None):
        self._lines = lines
        self._set = [] if lines is None else [(tuple(key.split(".")), (section, key))
                                              for section, keys in (("axes", sw.axes), ("random", sw.random))
                                              for key in keys]

    def line(self, loc: tuple) -> int | None:
        loc = tuple(str(part) for part in loc)
        return next((self._lines.line(where) for parts, where in self._set if loc[:len(parts)] == parts), None)


def _expand_base(sw: SweepFile, name, base: dict, seed_fields, path, index: int, points: list, errors: list,
                 lines: LineMap | None = None) -> int:
    """Append the points of one base scenario (numbered from index on); return the next index."""
    axis_lines = _AxisLines(sw, lines)
    for combo in combinations(sw):
        for r in range(sw.repeat):
            # seeds only for Monte-Carlo sweeps; an axis over a seed field wins over them
            seed = sw.seed + r if (sw.repeat > 1 or sw.random) else None
            data = copy.deepcopy(base)
            values = ({"base": name} if name is not None else {}) | dict(combo)
            key = None
            try:
                if seed is not None:
                    for key in seed_fields:
                        set_path(data, key, seed)
                for key, value in combo.items():
                    set_path(data, key, copy.deepcopy(value))
                if seed is not None:
                    rng = np.random.default_rng(seed)
                    for key, spec in sw.random.items():
                        values[key] = _draw(spec, rng)
                        set_path(data, key, values[key])
                sc = validate(path, Scenario, data, axis_lines, context=f"point {index} ({_label(values, seed)}): ")
            except KeyError as err:  # a path that does not exist in the scenario: at the line that names it
                line = axis_lines.line(tuple(key.split("."))) if key is not None else None
                where = f"{path}:{line}" if line else str(path)
                errors.append(f"point {index} ({_label(values, seed)}): {where}: {err.args[0]}")
            except InputError as err:
                errors.append(str(err))
            else:
                resolved = sc.model_dump(mode="json")
                points.append(Point(index, values, r, seed, resolved, scenario_id(resolved)))
            index += 1
    return index


def _label(values: dict, seed) -> str:
    parts = [f"{k}={_short(v)}" for k, v in values.items()]
    if seed is not None:
        parts.append(f"seed={seed}")
    return ", ".join(parts) or "base"


def load(path: str | Path, max_points: int = MAX_POINTS) -> tuple[SweepFile, list[Point]]:
    """Load a sweep file and its base scenario(s); check the grid's size, then expand and validate
    every point."""
    path = Path(path)
    data, lines = load_yaml(path)
    sw = validate(path, SweepFile, data, lines)
    check_size(sw, path, max_points, lines)
    for i, b in enumerate(sw.bases):
        if not (path.parent / b).is_file():
            line = lines.line(("base",) if isinstance(sw.base, str) else ("base", i))
            field = "base" if isinstance(sw.base, str) else f"base.{i}"
            what = "is a directory" if (path.parent / b).is_dir() else "no such file"
            raise InputError(f"{path}{':' + str(line) if line else ''}: {field}: {path.parent / b}: {what} (the base "
                             "scenario, relative to the sweep file)")
    bases = [(b, load_scenario(path.parent / b)[0].model_dump(mode="json")) for b in sw.bases]
    return sw, expand(sw, bases[0][1] if isinstance(sw.base, str) else bases, path, max_points, lines)
