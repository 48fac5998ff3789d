"""The sweep file format: a base scenario, axes by dotted field path, repeats and random draws
(every point is one experiment of docs/method.md sections 1-6).

Values are lists or ranges; axes combine as a `product` (default) or `zip`; `repeat: N` runs
each combination N times with seeds seed, seed+1, ..., written into `seed_fields` and used to
draw the `random` axes. Expansion into points is usvx.sweep.grid's job.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Linspace(_Strict):
    linspace: tuple[float, float, int] = Field(description="[start, stop, num], both ends included.")

    def values(self) -> list:
        a, b, n = self.linspace
        if n < 1:
            raise ValueError("linspace: num must be >= 1")
        return [float(x) for x in np.linspace(a, b, n)]


class Arange(_Strict):
    arange: tuple[float, float, float] = Field(description="[start, stop, step], stop excluded (as numpy.arange).")

    def values(self) -> list:
        a, b, step = self.arange
        if step == 0 or (b - a) / step < 0:
            raise ValueError("arange: step must be non-zero and point from start towards stop")
        n = int(np.ceil((b - a) / step - 1e-9))  # stop excluded, robust to rounding of float steps
        ints = all(float(v).is_integer() for v in (a, b, step))
        return [int(round(a + i * step)) if ints else float(a + i * step) for i in range(n)]


class Uniform(_Strict):
    uniform: tuple[Union[float, list[float]], Union[float, list[float]]] = Field(
        description="[low, high]: numbers or equal-length lists, drawn per repeat from its seed.")


Axis = Union[list[Any], Linspace, Arange]


class SweepFile(_Strict):
    """A parameter grid and/or Monte-Carlo study over a base scenario."""

    name: str = Field(default="sweep", pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    base: Union[str, Annotated[list[str], Field(min_length=1)]] = Field(
        description="Base scenario file, relative to the sweep file; or a list of them: the grid runs on each "
        "(the summary's 'base' column names it).")
    axes: dict[str, Axis] = Field(default_factory=dict, description="Dotted field path -> values.")
    combine: Literal["product", "zip"] = "product"
    repeat: int = Field(default=1, ge=1, le=100000, description="Runs per combination, with seeds seed, seed+1, ...")
    seed: int = Field(default=0, ge=0, description="First seed.")
    seed_fields: Union[list[str], None] = Field(
        default=None, description="Fields set to each repeat's seed; default: every field named 'seed' in the base.")
    random: dict[str, Uniform] = Field(default_factory=dict, description="Fields drawn per repeat (seeded).")
    sort_by: str = Field(default="iae", description="Metric the summary table ranks points by (smaller is better).")

    @model_validator(mode="after")
    def _check(self):
        if not self.axes and self.repeat == 1 and not self.random:
            raise ValueError("a sweep needs axes, repeat > 1 or random fields")
        for key, ax in self.axes.items():
            vals = ax if isinstance(ax, list) else ax.values()
            if not vals:
                raise ValueError(f"axes.{key}: no values")
        if self.combine == "zip":
            lens = {k: len(ax if isinstance(ax, list) else ax.values()) for k, ax in self.axes.items()}
            if len(set(lens.values())) > 1:
                raise ValueError(f"combine: zip needs axes of equal length, got {lens}")
        return self

    @property
    def bases(self) -> list[str]:
        return [self.base] if isinstance(self.base, str) else list(self.base)

    def axis_names(self) -> list[str]:
        """The summary's axis columns: 'base' for several bases, the axes, the random fields."""
        return (["base"] if isinstance(self.base, list) else []) + list(self.axes) + list(self.random)

    def axis_values(self) -> dict[str, list]:
        return {k: (ax if isinstance(ax, list) else ax.values()) for k, ax in self.axes.items()}
