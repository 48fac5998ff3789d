"""The sweep file format: a base scenario, axes by dotted field path, repeats and random draws
(every point is one experiment of docs/method.md sections 1-6).

Values are lists or ranges; axes combine as a `product` (default) or `zip`; `repeat: N` runs
each combination N times with seeds seed, seed+1, ..., written into `seed_fields` and used to
draw the `random` axes. Expansion into points is usvx.sweep.grid's job.

Ranges are checked here without being built (their length is `count()`): finite numbers, a step
pointing from start to stop, at least one value. The grid's size limit is checked by
usvx.sweep.grid before anything is expanded.
"""
from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import (AfterValidator, BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, field_validator,
                      model_validator)

from .loader import NAME_PATTERN, field_error



class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _no_bool(value):
    """YAML's yes/no/true/false are not numbers here (pydantic would take true as 1)."""
    if isinstance(value, bool):
        raise ValueError("expected a number, got a boolean")
    if isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value):
        raise ValueError("expected numbers, got a boolean")
    return value


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values) + "]"


class Linspace(_Strict):
    linspace: Annotated[tuple[float, float, int], BeforeValidator(_no_bool)] = Field(
        description="[start, stop, num], both ends included.")

    def check(self) -> None:
        a, b, n = self.linspace
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"linspace: start and stop must be finite numbers (got {_fmt(self.linspace)})")
        if n < 1:
            raise ValueError("linspace: num must be >= 1")

    def count(self) -> int:
        return self.linspace[2]

    def values(self) -> list:
        a, b, n = self.linspace
        if n < 1:
            raise ValueError("linspace: num must be >= 1")
        return [float(x) for x in np.linspace(a, b, n)]


class Arange(_Strict):
    arange: Annotated[tuple[float, float, float], BeforeValidator(_no_bool)] = Field(
        description="[start, stop, step], stop excluded (as numpy.arange).")

    def check(self) -> None:
        a, b, step = v = self.arange
        if not all(math.isfinite(x) for x in v):
            raise ValueError(f"arange: start, stop and step must be finite numbers (got {_fmt(v)})")
        if step == 0 or (b - a) / step < 0:
            raise ValueError("arange: step must be non-zero and point from start towards stop")
        if not math.isfinite((b - a) / step):
            raise ValueError(f"arange: (stop - start) / step overflows (got {_fmt(v)})")

    def count(self) -> int:
        """The number of values, computed without building them."""
        a, b, step = self.arange
        if step == 0 or (b - a) / step < 0:
            raise ValueError("arange: step must be non-zero and point from start towards stop")
        return max(0, math.ceil((b - a) / step - 1e-9))  # stop excluded, robust to rounding of float steps

    def values(self) -> list:
        a, b, step = self.arange
        n = self.count()
        ints = all(float(v).is_integer() for v in (a, b, step))
        return [int(round(a + i * step)) if ints else float(a + i * step) for i in range(n)]


_Bound = Annotated[Union[float, list[float]], BeforeValidator(_no_bool)]


class Uniform(_Strict):
    uniform: tuple[_Bound, _Bound] = Field(
        description="[low, high]: numbers or equal-length lists, drawn per repeat from its seed.")

    @model_validator(mode="after")
    def _check(self):
        lo, hi = self.uniform
        if isinstance(lo, list) and isinstance(hi, list) and len(lo) != len(hi):
            raise ValueError(f"uniform: low and high must have the same length (got {len(lo)} and {len(hi)})")
        if any(isinstance(b, list) and not b for b in (lo, hi)):
            raise ValueError("uniform: empty list of bounds")
        flat = [x for b in (lo, hi) for x in (b if isinstance(b, list) else [b])]
        if not all(math.isfinite(x) for x in flat):
            raise ValueError(f"uniform: low and high must be finite numbers (got {_fmt(flat)})")
        with np.errstate(over="ignore"):
            width = np.asarray(hi, float) - np.asarray(lo, float)
        if not np.all(np.isfinite(width)):
            raise ValueError("uniform: high - low overflows")
        if np.any(width < 0):
            raise ValueError(f"uniform: high must not be below low (got low {_fmt(lo if isinstance(lo, list) else [lo])}, "
                             f"high {_fmt(hi if isinstance(hi, list) else [hi])})")
        return self


def _axis_count(ax) -> int:
    return len(ax) if isinstance(ax, list) else ax.count()


def _check_axis(ax):
    if not isinstance(ax, list):
        ax.check()
    return ax


def _axis_kind(v) -> str | None:
    """Which form an axis takes: a list, {linspace: ...} or {arange: ...} (one error message, not three;
    the tags are no keys of the data, so the loader drops them from the field path)."""
    if isinstance(v, (list, tuple)):
        return "list"
    if isinstance(v, dict):
        return "Linspace" if "linspace" in v else "Arange" if "arange" in v else None
    return type(v).__name__ if isinstance(v, (Linspace, Arange)) else None


Axis = Annotated[
    Union[Annotated[list[Any], Tag("list")], Annotated[Linspace, Tag("Linspace")], Annotated[Arange, Tag("Arange")]],
    Discriminator(_axis_kind, custom_error_type="axis_kind",
                  custom_error_message="an axis is a list of values, {linspace: [start, stop, num]} or "
                                       "{arange: [start, stop, step]}"),
    AfterValidator(_check_axis)]


class SweepFile(_Strict):
    """A parameter grid and/or Monte-Carlo study over a base scenario."""

    name: str = Field(default="sweep", max_length=100, description="Names the output folder runs/sweeps/<name>.")
    description: str = ""
    base: Union[str, Annotated[list[str], Field(min_length=1)]] = Field(
        description="Base scenario file, relative to the sweep file; or a list of them: the grid runs on each "
        "(the summary's 'base' column names it).")
    axes: dict[str, Axis] = Field(
        default_factory=dict, description="Dotted field path -> values.")
    combine: Literal["product", "zip"] = "product"
    repeat: Annotated[int, BeforeValidator(_no_bool)] = Field(
        default=1, ge=1, le=100000, description="Runs per combination, with seeds seed, seed+1, ...")
    seed: Annotated[int, BeforeValidator(_no_bool)] = Field(default=0, ge=0, lt=2**63, description="First seed.")
    seed_fields: Union[list[str], None] = Field(
        default=None, description="Fields set to each repeat's seed; default: every field named 'seed' in the base.")
    random: dict[str, Uniform] = Field(default_factory=dict, description="Fields drawn per repeat (seeded).")
    sort_by: str = Field(default="iae", description="Metric the summary table ranks points by (smaller is better).")

    @field_validator("name")
    @classmethod
    def _check_name(cls, v: str) -> str:
        if not re.fullmatch(NAME_PATTERN, v):  # a folder name under runs/sweeps/, as a scenario's name
            raise ValueError("a sweep name is a folder name: letters, digits, '_', '-' and '.', not starting with "
                             "'.' (so never '.' or '..')")
        return v

    @model_validator(mode="after")
    def _check(self):
        if not self.axes and self.repeat == 1 and not self.random:
            raise field_error("axes", "a sweep needs axes, repeat > 1 or random fields")
        for key, n in self.axis_counts().items():
            if n < 1:
                raise ValueError(f"axes.{key}: no values")
        if self.combine == "zip":
            lens = self.axis_counts()
            if len(set(lens.values())) > 1:
                raise field_error("combine", f"zip needs axes of equal length, got {lens}")
        return self

    @property
    def bases(self) -> list[str]:
        return [self.base] if isinstance(self.base, str) else list(self.base)

    def axis_names(self) -> list[str]:
        """The summary's axis columns: 'base' for several bases, the axes, the random fields."""
        return (["base"] if isinstance(self.base, list) else []) + list(self.axes) + list(self.random)

    def axis_counts(self) -> dict[str, int]:
        """Each axis's number of values (ranges are not built)."""
        return {k: _axis_count(ax) for k, ax in self.axes.items()}

    def size(self) -> int:
        """The number of points, computed without expanding anything (an exact integer, however large)."""
        counts = list(self.axis_counts().values())
        combos = (math.prod(counts) if self.combine == "product" else counts[0]) if counts else 1
        return combos * self.repeat * len(self.bases)

    def axis_values(self) -> dict[str, list]:
        return {k: (ax if isinstance(ax, list) else ax.values()) for k, ax in self.axes.items()}
