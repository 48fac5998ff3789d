"""Tests for usvx.loader: YAML loading with line numbers and readable validation errors."""
from __future__ import annotations

import textwrap
from typing import Annotated, Literal, Optional, Union

import pytest
from pydantic import BaseModel, ConfigDict, Field, model_validator

from usvx.spec import scenario as schema
from usvx.spec.loader import InputError, LineMap, load_model, load_yaml, validate


# ------------------------------------------------------------------ test models


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Gains(Strict):
    Q: list[float]
    Lambda: list[Annotated[float, Field(lt=0)]]
    horizon: int = 10

    @model_validator(mode="after")
    def _same_length(self):
        if len(self.Q) != len(self.Lambda):
            raise ValueError("Q and Lambda must have the same length")
        return self


class Waypoint(Strict):
    x: float
    y: float


class Command(Strict):
    mode: Literal["track", "hold"]
    waypoints: list[Waypoint] = []


class Sinusoid(Strict):
    kind: Literal["sinusoid"]
    amplitude: float
    period: float = 1.0


class Constant(Strict):
    kind: Literal["constant"]
    value: float


Disturbance = Annotated[Union[Sinusoid, Constant], Field(discriminator="kind")]


class Scenario(Strict):
    name: str
    gains: Gains
    command: Command
    disturbance: Optional[Disturbance] = None
    enabled: bool = True


VALID = """\
name: demo            # line 1
gains:                # line 2
  Q: [1.0, 2.0]       # line 3
  Lambda:             # line 4
    - -1.0            # line 5
    - -2.0            # line 6
command:              # line 7
  mode: track         # line 8
  waypoints:          # line 9
    - {x: 0, y: 0}    # line 10
    - x: 5            # line 11
      y: 1            # line 12
    - x: 10           # line 13
      y: 2            # line 14
disturbance:          # line 15
  kind: sinusoid      # line 16
  amplitude: 0.5      # line 17
enabled: off          # line 18
"""


def write(tmp_path, text, name="scenario.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def edit(old, new, text=VALID):
    assert old in text
    return text.replace(old, new, 1)


def error_of(path, model=Scenario) -> str:
    with pytest.raises(InputError) as info:
        load_model(path, model)
    return str(info.value)


# ------------------------------------------------------------------ valid input


def test_valid_file_returns_model(tmp_path):
    sc = load_model(write(tmp_path, VALID), Scenario)
    assert isinstance(sc, Scenario)
    assert sc.gains.Lambda == [-1.0, -2.0]
    assert sc.command.waypoints[2] == Waypoint(x=10, y=2)
    assert isinstance(sc.disturbance, Sinusoid) and sc.disturbance.amplitude == 0.5
    assert sc.enabled is False  # YAML 1.1 'off' stays a bool (SafeLoader behaviour)


def test_line_map(tmp_path):
    data, lines = load_yaml(write(tmp_path, VALID))
    assert isinstance(lines, LineMap)
    assert data["gains"]["Q"] == [1.0, 2.0]
    assert lines.line(()) == 1
    assert lines.line(("gains",)) == 2
    assert lines.line(("gains", "Q", 0)) == 3
    assert lines.line(("gains", "Lambda")) == 4
    assert lines.line(("gains", "Lambda", 1)) == 6
    assert lines.line(("command", "waypoints", 0, "y")) == 10
    assert lines.line(("command", "waypoints", 2)) == 13
    assert lines.line(("command", "waypoints", 2, "y")) == 14
    # missing keys fall back to the deepest existing parent
    assert lines.line(("disturbance", "period")) == 15
    assert lines.line(("command", "waypoints", 7, "x")) == 9
    assert lines.line(("nope",)) == 1


# ------------------------------------------------------------- validation errors


def test_wrong_type_deep_in_file(tmp_path):
    path = write(tmp_path, edit("y: 2 ", "y: abc"))
    assert error_of(path) == (
        f"{path}:14: command.waypoints.2.y: Input should be a valid number, "
        "unable to parse string as a number (got 'abc')")


def test_list_element(tmp_path):
    path = write(tmp_path, edit("- -2.0", "- 0.3 "))
    assert error_of(path) == f"{path}:6: gains.Lambda.1: Input should be less than 0 (got 0.3)"


def test_unknown_key_lists_allowed_names(tmp_path):
    path = write(tmp_path, edit("command:  ", "comand:   "))
    msg = error_of(path)
    assert f"{path}:7: comand: unknown field (allowed: name, gains, command, disturbance, enabled)" in msg
    assert f"{path}:1: command: missing required field" in msg  # parent = top level


def test_unknown_key_in_nested_list_item(tmp_path):
    path = write(tmp_path, edit("y: 1 ", "z: 1 "))
    msg = error_of(path)
    assert f"{path}:12: command.waypoints.1.z: unknown field (allowed: x, y)" in msg.splitlines()
    assert f"{path}:11: command.waypoints.1.y: missing required field" in msg.splitlines()


def test_union_member_field(tmp_path):
    path = write(tmp_path, edit("amplitude: 0.5", "amplitude: big"))
    msg = error_of(path)
    assert msg.startswith(f"{path}:17: disturbance.amplitude: Input should be a valid number")
    assert "sinusoid" not in msg.split(":")[2]  # tag segment dropped from the path


def test_union_member_unknown_and_missing(tmp_path):
    path = write(tmp_path, edit("amplitude: 0.5", "amplitud: 0.5"))
    assert error_of(path).splitlines() == [
        f"{path}:15: disturbance.amplitude: missing required field",
        f"{path}:17: disturbance.amplitud: unknown field (allowed: kind, amplitude, period); did you mean 'amplitude'?",
    ]


def test_union_other_member_picked_by_discriminator(tmp_path):
    path = write(tmp_path, edit("kind: sinusoid", "kind: constant"))
    assert error_of(path).splitlines() == [
        f"{path}:15: disturbance.value: missing required field",
        f"{path}:17: disturbance.amplitude: unknown field (allowed: kind, value)",
    ]


def test_union_bad_tag_points_at_kind(tmp_path):
    path = write(tmp_path, edit("kind: sinusoid", "kind: square  "))
    msg = error_of(path)
    assert msg == f"{path}:16: disturbance.kind: unknown kind 'square' (allowed: sinusoid, constant)"


def test_union_misspelt_tag_gets_its_close_match(tmp_path):
    path = write(tmp_path, edit("kind: sinusoid", "kind: sinusiod"))
    assert error_of(path) == (f"{path}:16: disturbance.kind: unknown kind 'sinusiod' (allowed: sinusoid, constant); "
                              "did you mean 'sinusoid'?")


def test_literal_lists_allowed_values(tmp_path):
    path = write(tmp_path, edit("mode: track", "mode: fly  "))
    assert error_of(path) == f"{path}:8: command.mode: Input should be 'track' or 'hold' (got 'fly')"


def test_model_validator_message(tmp_path):
    path = write(tmp_path, edit("Q: [1.0, 2.0]", "Q: [1.0]"))
    assert error_of(path) == f"{path}:2: gains: Q and Lambda must have the same length"


def test_all_errors_reported_sorted_by_line(tmp_path):
    text = edit("name: demo", "name: [1]")
    text = edit("- -1.0", "- 1.0 ", text)
    text = edit("mode: track", "mode: fly  ", text)
    text = edit("x: 10", "x: [] ", text)
    path = write(tmp_path, text + "extra: 1\n")
    lines = error_of(path).splitlines()
    assert [ln.split(": ")[0:2] for ln in lines] == [
        [f"{path}:1", "name"],
        [f"{path}:5", "gains.Lambda.0"],
        [f"{path}:8", "command.mode"],
        [f"{path}:13", "command.waypoints.2.x"],
        [f"{path}:19", "extra"],
    ]
    assert "(got" not in lines[3]  # non-scalar input is not echoed


def test_long_input_is_shortened(tmp_path):
    path = write(tmp_path, edit("mode: track", "mode: " + "x" * 100))
    msg = error_of(path)
    assert "(got 'xxxxxxxx" in msg and msg.endswith("...)")
    assert len(msg.split("(got ")[1]) == 61


def test_validate_without_lines_and_with_context():
    data = {"name": "p", "gains": {"Q": [1], "Lambda": [0.5]}, "command": {"mode": "hold"}}
    with pytest.raises(InputError) as info:
        validate("points.yaml", Scenario, data, context="point 3: ")
    assert str(info.value) == "point 3: points.yaml: gains.Lambda.0: Input should be less than 0 (got 0.5)"
    assert validate("x.yaml", Scenario, {**data, "gains": {"Q": [1], "Lambda": [-1]}}).name == "p"


# ------------------------------------------------------------------ YAML errors


def test_yaml_syntax_error_reports_file_and_line(tmp_path):
    path = write(tmp_path, "name: demo\ngains:\n  Q: [1, 2\n  Lambda: [-1]\n")
    msg = error_of(path)
    assert msg.startswith(f"{path}:4:")
    assert "invalid YAML" in msg and "flow sequence" in msg


def test_yaml_bad_indentation(tmp_path):
    path = write(tmp_path, "name: demo\ngains:\n  Q: [1]\n Lambda: [-1]\n")
    assert error_of(path).startswith(f"{path}:4:2: invalid YAML:")


def test_duplicate_keys_rejected(tmp_path):
    path = write(tmp_path, "name: a\ngains:\n  Q: [1]\n  Lambda: [-1]\n  Q: [2]\n")
    assert error_of(path) == f"{path}:5: duplicate key 'Q' (first defined at line 3)"


def test_duplicate_keys_in_flow_mapping(tmp_path):
    path = write(tmp_path, "a: {x: 1, y: 2, x: 3}\n")
    with pytest.raises(InputError, match=r":1: duplicate key 'x' \(first defined at line 1\)"):
        load_yaml(path)


def test_merge_keys_are_not_duplicates(tmp_path):
    path = write(tmp_path, "base: &b {x: 1, y: 2}\npoint:\n  <<: *b\n  x: 5\n")
    data, lines = load_yaml(path)
    assert data["point"] == {"x": 5, "y": 2}
    assert lines.line(("point", "x")) == 4


def test_missing_file(tmp_path):
    path = tmp_path / "nope.yaml"
    with pytest.raises(InputError) as info:
        load_yaml(path)
    assert str(info.value) == f"{path}: file not found"


def test_directory_is_not_a_file(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        load_yaml(tmp_path)


@pytest.mark.parametrize("text, got", [("- a\n- b\n", "got a list"), ("hello\n", "got a single value")])
def test_top_level_must_be_mapping(tmp_path, text, got):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        load_yaml(path)
    assert str(info.value).startswith(f"{path}:1: top level must be a mapping")
    assert got in str(info.value)


def test_empty_file(tmp_path):
    path = write(tmp_path, "# only a comment\n")
    with pytest.raises(InputError, match=r"file is empty"):
        load_yaml(path)


def test_unknown_tag_is_input_error(tmp_path):
    path = write(tmp_path, "name: !!python/object:os.system x\n")
    with pytest.raises(InputError) as info:
        load_yaml(path)
    assert str(info.value).startswith(f"{path}:1:7: invalid YAML:")


# ------------------------------------------- the plant union: a tag named like a field
LOOP = "  velocity_loop: {forces: {X: a}, velocity: {u: u, v: v, r: r}, force_max: [1, 1, 1]}\n"


@pytest.mark.parametrize("plant,where", [
    ("  kind: fmu\n  fmu: a.fmu\n  step_timeout: -1.0\n", "plant.step_timeout: "),  # the tag 'fmu' is not the field
    ("  kind: fmu\n  fmu: a.fmu\n" + LOOP, "plant.velocity_loop.forces: must map Y, N"),
    ("  kind: fmu\n  fmu: 3\n", "plant.fmu: "),
    ("  kind: fmu\n", "plant: kind: fmu needs the FMU file in plant.fmu"),
    ("  kind: system\n  structure: s.xml\n  interface: me\n", "plant.interface: libcosim runs"),
    ("  kind: builtin\n" + LOOP, "plant.velocity_loop: the built-in plant takes velocities"),
    ("  bogus: 1\n", "plant.bogus: unknown field (allowed: kind)"),  # no kind: the built-in plant
    ("  kind: bogus\n", "plant.kind: "),
])
def test_plant_errors_name_the_field(tmp_path, plant, where):
    path = write(tmp_path, "plant:\n" + plant)
    assert f": {where}" in error_of(path, schema.Scenario)
