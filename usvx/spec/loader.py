"""Load YAML scenario files and turn every problem into a short, user-facing message (no method:
the fields' meaning is docs/method.md's).

Messages name the file, the line (where possible), the field path and what is allowed, e.g.::

    scenarios/bad.yaml:12: gains.Lambda.1: Input should be less than 0 (got 0.3)

Resource limits, checked before anything large is built: a file over MAX_FILE_MB megabytes (10; the
environment variable USVX_MAX_FILE_MB, or load_yaml's max_mb, raises it), lists and mappings nested
deeper than MAX_DEPTH (100) levels (aliases included), lists and mappings of more than MAX_ITEMS
(100 000) entries, documents whose aliases expand to more than MAX_EXPANDED (5 000 000) values,
integers of more than MAX_INT_DIGITS (30) digits.
"""
from __future__ import annotations

import difflib
import inspect
import os
import stat
from collections.abc import Mapping, Sequence
from types import UnionType
from typing import Annotated, Union, get_args, get_origin

import yaml
from pydantic import BaseModel, ValidationError
from pydantic_core import PydanticCustomError
from yaml.events import MappingEndEvent, MappingStartEvent, SequenceEndEvent, SequenceStartEvent
from yaml.nodes import MappingNode, ScalarNode, SequenceNode

from ..errors import InputError, env_limit

__all__ = ["InputError", "LineMap", "load_yaml", "validate", "load_model", "field_error",
           "MAX_FILE_MB", "MAX_DEPTH", "MAX_INT_DIGITS"]

_MERGE_TAG = "tag:yaml.org,2002:merge"
_INT_TAG = "tag:yaml.org,2002:int"

MAX_FILE_MB = 10.0  # default size limit of a YAML file, MB (10^6 bytes); USVX_MAX_FILE_MB overrides it
MAX_DEPTH = 100  # lists and mappings inside each other, aliases included
MAX_INT_DIGITS = 30  # digits of an integer literal
# a scenario's or a sweep's name, a folder name usvx writes: no path separators, no leading '.', never '.' or '..'
NAME_PATTERN = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]*$"
MAX_ITEMS = 100_000  # entries of one list or mapping (a sweep has at most 100 000 points)
MAX_EXPANDED = 5_000_000  # values of a document with its aliases expanded (a 10 MB file has fewer)


class LineMap:
    """1-based line numbers of the nodes of a loaded YAML document, keyed by path."""

    def __init__(self, lines: dict[tuple, int]):
        self._lines = lines

    def line(self, loc: tuple) -> int | None:
        """Line of the node at `loc`, else of its deepest existing parent."""
        loc = tuple(loc)
        while loc and loc not in self._lines:
            loc = loc[:-1]
        return self._lines.get(loc)

    def within(self, loc: tuple) -> int | None:
        """Line of the node at `loc`, else of its deepest existing parent below the document's root;
        None if even its top-level section is absent from the file."""
        loc = tuple(loc)
        return self.line(loc) if loc[:1] in self._lines else None


# --------------------------------------------------------------------------- YAML


def max_file_mb() -> float:
    """The size limit of a YAML file in MB: USVX_MAX_FILE_MB if set (a positive number), else MAX_FILE_MB."""
    return env_limit("USVX_MAX_FILE_MB", MAX_FILE_MB, "megabytes")


def load_yaml(path, max_mb: float | None = None) -> tuple[dict, LineMap]:
    """Read a YAML mapping from `path`; return the data and its LineMap.

    max_mb: the file size limit in MB (default: max_file_mb()); a larger file is refused unread.
    """
    limit = max_file_mb() if max_mb is None else max_mb
    max_bytes = int(limit * 1e6) if limit != float("inf") else None
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as e:  # a symlink loop, a name too long, no permission on a folder
        raise InputError(f"{path}: cannot read file ({e.strerror or e})") from None
    if stat.S_ISDIR(mode):
        raise InputError(f"{path}: is a directory, expected a YAML file")
    if not stat.S_ISREG(mode):  # a FIFO would block the read until a writer came, a device never end
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else \
            "a socket" if stat.S_ISSOCK(mode) else "not a regular file"
        raise InputError(f"{path}: is {kind}, expected a YAML file")
    try:
        with open(path, "rb") as f:  # at most limit + 1 bytes
            raw = f.read(max_bytes + 1) if max_bytes is not None else f.read()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a YAML file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read file ({e.strerror or e})") from None
    if max_bytes is not None and len(raw) > max_bytes:
        raise InputError(f"{path}: file larger than {limit:g} MB, the limit for a YAML file (set "
                         "USVX_MAX_FILE_MB to a larger number of megabytes to allow it)")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file") from None

    try:
        loader = _Loader(text, path)
        node = loader.get_single_node()
        if node is None:
            raise InputError(f"{path}: file is empty (expected a mapping of 'key: value' entries)")
        if not isinstance(node, MappingNode):
            got = "a list" if isinstance(node, SequenceNode) else "a single value"
            raise InputError(f"{path}:{node.start_mark.line + 1}: top level must be a mapping "
                             f"of 'key: value' entries, got {got}")
        _check_nodes(node, path)  # before construction: depth through aliases, long integers
        lines = {(): node.start_mark.line + 1}
        _index(loader, node, lines, path)  # before construction: it rewrites merges
        data = loader.construct_document(node)
    except yaml.MarkedYAMLError as e:
        raise InputError(_yaml_message(path, e, text)) from None
    except yaml.YAMLError as e:
        raise InputError(f"{path}: invalid YAML: {e}") from None
    return data, LineMap(lines)


_BASE = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser where PyYAML has it: 20-50x faster


class _Loader(_BASE):
    """SafeLoader (libyaml's where available) that first reads the file's events alone and refuses
    lists and mappings nested deeper than MAX_DEPTH, before any node is composed (composing recurses
    once per level)."""

    def __init__(self, text: str, filename):
        _check_depth(text, filename)
        super().__init__(text)


def _check_depth(text: str, filename) -> None:
    """Refuse nesting deeper than MAX_DEPTH and lists or mappings of more than MAX_ITEMS entries from
    the event stream (iterative, nothing composed, stopped at the first excess)."""
    counts = []  # [events so far, events per entry] of each open list or mapping
    try:
        for event in yaml.parse(text, Loader=_BASE):
            _count(event, counts, filename)
    except yaml.MarkedYAMLError as e:  # libyaml stops at 1000 levels by itself, in its scanner
        if "nesting depth" not in str(e.problem):
            raise
        mark = e.problem_mark or e.context_mark
        raise InputError(f"{filename}:{mark.line + 1}: lists and mappings nested deeper than {MAX_DEPTH} levels "
                         "(the limit of a usvx file)") from None


def _count(event, counts: list, filename) -> None:
    """One event of _check_depth: count it in the open collection (a mapping's entry is two events,
    its key and its value) and refuse an excess."""
    if isinstance(event, (SequenceEndEvent, MappingEndEvent)):
        counts.pop()
        return
    if counts:
        counts[-1][0] += 1
        if counts[-1][0] > MAX_ITEMS * counts[-1][1]:
            raise InputError(f"{filename}:{event.start_mark.line + 1}: a list or mapping of more than "
                             f"{MAX_ITEMS} entries (the limit of a usvx file)")
    if isinstance(event, (SequenceStartEvent, MappingStartEvent)):
        counts.append([0, 2 if isinstance(event, MappingStartEvent) else 1])
        if len(counts) > MAX_DEPTH:
            raise InputError(f"{filename}:{event.start_mark.line + 1}: lists and mappings nested deeper than "
                             f"{MAX_DEPTH} levels (the limit of a usvx file)")


def _children(node) -> list:
    if isinstance(node, MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, SequenceNode):
        return list(node.value)
    return []


def _check_nodes(root, filename) -> None:
    """Refuse integers of more than MAX_INT_DIGITS digits, nesting deeper than MAX_DEPTH levels
    through aliases (a node's height in the node graph) and more than MAX_EXPANDED values with the
    aliases expanded (an alias bomb), before anything is constructed. Iterative."""
    height: dict = {}  # node -> levels of lists and mappings at and below it
    size: dict = {}  # node -> values at and below it, every alias expanded
    on_path: set = set()  # guards recursive documents (an alias to an enclosing node)
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        if isinstance(node, ScalarNode):
            if node.tag == _INT_TAG and len(node.value.replace("_", "").lstrip("+-")) > MAX_INT_DIGITS:
                raise InputError(f"{filename}:{node.start_mark.line + 1}: integer of "
                                 f"{len(node.value.lstrip('+-'))} digits; at most {MAX_INT_DIGITS} are allowed")
            height[node] = 0
        elif done:
            on_path.discard(node)
            kids = _children(node)
            h = 1 + max((height.get(c, 0) for c in kids), default=0)
            if h > MAX_DEPTH:
                raise InputError(f"{filename}:{node.start_mark.line + 1}: lists and mappings nested deeper than "
                                 f"{MAX_DEPTH} levels through aliases (the limit of a usvx file)")
            n = 1 + sum(size.get(c, 1) for c in kids)
            if n > MAX_EXPANDED:
                raise InputError(f"{filename}:{node.start_mark.line + 1}: aliases expand this to more than "
                                 f"{MAX_EXPANDED} values (the limit of a usvx file)")
            height[node], size[node] = h, n
        elif node not in height and node not in on_path:
            on_path.add(node)
            stack.append((node, True))
            stack.extend((c, False) for c in _children(node))


def _index(loader, root, lines: dict, filename) -> None:
    """Record the line of every key / list item below `root`; reject duplicate keys. Iterative."""
    seen: set = set()  # aliases: index each node once (also guards recursive documents)
    stack = [(root, ())]
    while stack:
        node, path = stack.pop()
        if node in seen:
            continue
        seen.add(node)
        below = []
        if isinstance(node, MappingNode):
            first: dict = {}
            for key_node, value_node in node.value:
                if key_node.tag == _MERGE_TAG or not isinstance(key_node, ScalarNode):
                    continue
                key = loader.construct_object(key_node)
                line = key_node.start_mark.line + 1
                if key in first:
                    raise InputError(f"{filename}:{line}: duplicate key '{key}' "
                                     f"(first defined at line {first[key]})")
                first[key] = lines[path + (key,)] = line
                below.append((value_node, path + (key,)))
        elif isinstance(node, SequenceNode):
            for i, item in enumerate(node.value):
                lines[path + (i,)] = item.start_mark.line + 1
                below.append((item, path + (i,)))
        stack.extend(reversed(below))  # depth-first in document order, as the recursive walk did


def _yaml_message(path, e: yaml.MarkedYAMLError, source: str = "") -> str:
    """'file:line:col: invalid YAML: problem (context at line N)'; for a line indented unlike its
    block, the line at fault (misindented)."""
    mark = e.problem_mark or e.context_mark
    where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
    text = e.problem or e.context or "unknown problem"
    if e.problem and e.context:
        cm = e.context_mark
        text += f" ({e.context}" + (f" at line {cm.line + 1}" if cm else "") + ")"
    fault = misindented(source, mark.line) if mark and e.problem in _INDENT_PROBLEMS else None
    if fault is not None and fault != mark.line:
        return (f"{path}:{fault + 1}: invalid YAML: this line is indented unlike the rest of its block "
                f"(the parser stopped at line {mark.line + 1}: {text})")
    return f"{where}: invalid YAML: {text}"


_INDENT_PROBLEMS = ("did not find expected key", "expected <block end>, but found '<block mapping start>'",
                    "expected <block end>, but found '<scalar>'", "did not find expected '-' indicator")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def misindented(source: str, stop: int) -> int | None:
    """The 0-based line the indentation error the parser found at line `stop` comes from: the
    line before it if that line opened a block of its own (the first below its parent key) with an
    indentation step that the file uses nowhere else; else `stop` itself. None without the source."""
    lines = source.splitlines()
    if not 0 <= stop < len(lines):
        return None
    content = [i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    before = [i for i in content if i < stop]
    if len(before) < 2:
        return stop
    prev, parent = before[-1], before[-2]
    step = _indent(lines[prev]) - _indent(lines[parent])
    if step <= 0 or _indent(lines[stop]) >= _indent(lines[prev]):
        return stop  # the line before is not the first of a deeper block, or the line at stop is not shallower
    steps = [_indent(lines[b]) - _indent(lines[a]) for a, b in zip(content, content[1:]) if b != prev]
    steps = [d for d in steps if d > 0]
    usual = max(set(steps), key=steps.count) if steps else step
    return prev if step != usual and _indent(lines[stop]) - _indent(lines[parent]) == usual else stop


# --------------------------------------------------------------------- validation


def validate(path, model_cls, data: dict, lines: LineMap | None = None, context: str = "", origin=None):
    """model_cls.model_validate(data); on failure raise InputError listing all errors. origin(loc),
    if given, names where a value not from the file came from (e.g. "--set mpc.horizon"), else None."""
    try:
        return model_cls.model_validate(data)
    except ValidationError as exc:
        found = []
        for err in exc.errors(include_url=False):
            named = None
            if err["type"] == _FIELD_ERROR:  # a model validator's error about one of its fields
                below = tuple(int(p) if p.isdigit() else p for p in err["ctx"]["field"].split("."))
                err = {**err, "loc": tuple(err["loc"]) + below}
                named = ".".join(map(str, _data_loc(data, {**err, "loc": tuple(err["loc"])[:-len(below)]}) + below))
            loc = _data_loc(data, err)
            given = origin(loc) if origin else None
            line = lines.line(loc) if lines and not given else None
            where = given or (f"{path}:{line}" if line else str(path))
            field = named or ".".join(map(str, loc))  # a named field is named even where the file lacks it
            text = _describe(err, model_cls, data, loc)
            found.append((line or 0, f"{context}{where}: {field + ': ' if field else ''}{text}"))
        messages = dict.fromkeys(m for _, m in sorted(found, key=lambda f: f[0]))
        raise InputError("\n".join(messages)) from None


_FIELD_ERROR = "usvx_field"


def field_error(field: str, message: str) -> PydanticCustomError:
    """The error a model validator raises about one of its model's fields (`field`: a dotted path
    below the model, list indices as numbers): validate() reports it at that field and its line."""
    return PydanticCustomError(_FIELD_ERROR, "{message}", {"field": field, "message": message})


def load_model(path, model_cls):
    """load_yaml + validate."""
    data, lines = load_yaml(path)
    return validate(path, model_cls, data, lines)


def _data_loc(data, err: dict) -> tuple:
    """Error location reduced to keys that exist in the data (drops union tag segments).

    The last segment of a 'missing' error is kept: it names the absent key. A segment equal to the
    dict's `kind` is the tag of its discriminated union (it comes first, before any field), even where
    a key has the same name (plant kind: fmu has a field fmu).
    """
    loc, out, cur, tagged = err["loc"], [], data, False
    for i, seg in enumerate(loc):
        if isinstance(cur, dict) and not tagged and seg == cur.get("kind"):
            tagged = True  # the tag: the next segment is this dict's field
        elif isinstance(cur, dict) and seg in cur:
            tagged = False
            out.append(seg)
            cur = cur[seg]
        elif isinstance(cur, list) and type(seg) is int and 0 <= seg < len(cur):
            out.append(seg)
            cur = cur[seg]
            tagged = False
        elif i == len(loc) - 1 and err["type"] == "missing" and isinstance(cur, dict):
            out.append(seg)
    if err["type"] == "union_tag_invalid" and isinstance(cur, dict):
        key = str(err.get("ctx", {}).get("discriminator", "")).strip("'")
        if key in cur:  # point at the offending 'kind: ...' line
            out.append(key)
    return tuple(out)


def _describe(err: dict, model_cls, data, loc: tuple) -> str:
    """The message part of one error line."""
    kind = err["type"]
    if kind == "extra_forbidden":
        model = _model_at(model_cls, data, loc[:-1])
        if model is None:
            return "unknown field"
        names = _field_names(model)
        return f"unknown field (allowed: {', '.join(names)}){did_you_mean(str(loc[-1]) if loc else '', names)}"
    if kind == "missing":
        return "missing required field"
    ctx = err.get("ctx") or {}
    if kind == "union_tag_invalid":  # pydantic: "Input tag 'x' found using 'kind' does not match any of ..."
        tags = [t.strip().strip("'") for t in str(ctx.get("expected_tags", "")).split(",") if t.strip()]
        key = str(ctx.get("discriminator", "kind")).strip("'")
        return f"unknown {key} {_show(ctx.get('tag'))} (allowed: {', '.join(tags)}){did_you_mean(str(ctx.get('tag')), tags)}"
    if kind in ("too_short", "too_long") and "actual_length" in ctx:  # "List should have at least 3 items after ..."
        bound = ctx.get("min_length" if kind == "too_short" else "max_length")
        got = ctx["actual_length"]
        what = "values" if str(ctx.get("field_type", "List")) in ("List", "Tuple") else "entries"
        return f"expected {'at least' if kind == 'too_short' else 'at most'} {bound} {what}, got {got}"
    text = err["msg"].removeprefix("Value error, ").removeprefix("Assertion failed, ")
    value = err.get("input")
    if value is None or isinstance(value, (str, int, float, bool)):
        text += f" (got {_show(value)})"
    return text


def did_you_mean(word: str, names) -> str:
    """'; did you mean 'x'?' for the closest of names to word (difflib's ratio 0.6 or more), else ''."""
    close = difflib.get_close_matches(word, [str(n) for n in names], n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def _show(value) -> str:
    """Scalar as the user would write it in YAML, at most 60 chars."""
    if value is None:
        s = "null"
    elif isinstance(value, bool):
        s = str(value).lower()
    elif isinstance(value, str):
        s = repr(value)
    else:
        s = str(value)
    return s if len(s) <= 60 else s[:57] + "..."


# ----------------------------------------------------------- model introspection


def _is_model(tp) -> bool:
    return inspect.isclass(tp) and issubclass(tp, BaseModel)


def _field_names(model) -> list[str]:
    return [f.alias or name for name, f in model.model_fields.items()]


def _discriminator(meta) -> str | None:
    """String discriminator of a FieldInfo / Discriminator, if any."""
    d = getattr(meta, "discriminator", None)
    d = getattr(d, "discriminator", d)  # pydantic.Discriminator wraps the field name
    return d if isinstance(d, str) else None


def _resolve(tp, value, disc: str | None = None):
    """Unwrap Annotated / Optional / unions to the single type that applies to `value`."""
    while True:
        origin = get_origin(tp)
        if origin is Annotated:
            tp, *meta = get_args(tp)
            disc = next((d for m in meta if (d := _discriminator(m))), disc)
        elif origin in (Union, UnionType):
            members = [m for m in get_args(tp) if m is not type(None)]
            if len(members) > 1:
                members = [m for m in members if _matches(m, value, disc)]
            if len(members) != 1:
                return None
            tp = members[0]
        else:
            return tp


def _matches(member, value, disc: str | None) -> bool:
    """Whether union `member` is the model picked for `value` (by its discriminator)."""
    member = _resolve(member, value)
    if not _is_model(member):
        return False
    if disc is None:
        return True
    field = member.model_fields.get(disc)
    return (field is not None and isinstance(value, dict)
            and value.get(field.alias or disc, field.default) in get_args(field.annotation))


def _model_at(model_cls, data, loc: tuple):
    """The BaseModel class that validates the data at `loc`, or None if unknown."""
    tp, cur, disc = model_cls, data, None
    for seg in loc:
        tp, disc = _resolve(tp, cur, disc), None
        origin, args = get_origin(tp), get_args(tp)
        if _is_model(tp):
            field = next((f for n, f in tp.model_fields.items() if seg in (n, f.alias)), None)
            if field is None:
                return None
            tp, disc = field.annotation, _discriminator(field)
        elif origin is tuple and args and Ellipsis not in args:
            tp = args[seg] if isinstance(seg, int) and seg < len(args) else None
        elif origin in (list, tuple, set, frozenset, Sequence) and args:
            tp = args[0]
        elif origin in (dict, Mapping) and len(args) == 2:
            tp = args[1]
        else:
            return None
        try:
            cur = cur[seg]
        except (KeyError, IndexError, TypeError):
            cur = None
    tp = _resolve(tp, cur, disc)
    return tp if _is_model(tp) else None
