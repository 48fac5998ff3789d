import pathlib
import shutil
import sys

import pytest

from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_model(ROOT / "scenarios" / "paper.yaml", Scenario)


def variant(sc: Scenario, **sections) -> Scenario:
    """A copy of sc with some sections updated, re-validated."""
    data = sc.model_dump(mode="json")
    for key, value in sections.items():
        same_kind = not isinstance(value, dict) or value.get("kind", data.get(key, {}).get("kind")) == data.get(key, {}).get("kind")
        if isinstance(value, dict) and isinstance(data.get(key), dict) and same_kind:
            data[key].update(value)
        else:
            data[key] = value
    return Scenario.model_validate(data)


def console_script(name: str, fallback: list[str]) -> list[str]:
    """A console script of this interpreter's environment (else one on PATH, else `fallback`)."""
    exe = pathlib.Path(sys.executable).with_name(name)
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    return [found] if found else fallback
