#!/usr/bin/env python3
"""Golden runs: every shipped scenario through `usvx run`, kept as reference results.

    python tests/golden/record.py          # (re)record tests/golden/<scenario>/

Recorded on main before the layout change of issue 7 (commit 28117a7); tests/test_golden.py
runs the same scenarios again and compares. The FMU scenarios get their FMUs built first
(usvx export-fmu for paper_fmu, fmu/build.py for the CyberShip II scenarios) in a temporary
folder; the scenario is copied there with plant.fmu pointing at it.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
SCENARIOS = ["paper", "circle_current", "lemniscate_current", "offset_start", "paper_random",
             "paper_fmu", "cosim_vessel_paper", "cosim_vessel_circle"]
FMU_OF = {"paper_fmu": "paper_fmi2.fmu", "cosim_vessel_paper": "Vessel3DOF.fmu", "cosim_vessel_circle": "Vessel3DOF.fmu"}
IGNORED = {"wall_time_s", "solve_time_us"}  # timings: never equal between runs


def usvx() -> list[str]:
    exe = Path(sys.executable).with_name("usvx")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "usvx.cli"]


def build_fmu(name: str, folder: Path) -> Path:
    """The FMU a scenario's plant needs, built into folder (once)."""
    target = folder / name
    if target.exists():
        return target
    if name == "paper_fmi2.fmu":
        cmd = usvx() + ["export-fmu", str(ROOT / "scenarios" / "paper.yaml"), "--out", str(target), "--fmi", "2"]
    else:
        cmd = [sys.executable, str(ROOT / "fmu" / "build.py"), str(folder)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return target


def run(name: str, work: Path) -> Path:
    """Run scenario `name` (its FMU built into work/) into work/<name>/; return that folder."""
    src = ROOT / "scenarios" / f"{name}.yaml"
    data = yaml.safe_load(src.read_text())
    if name in FMU_OF:
        data["plant"]["fmu"] = str(build_fmu(FMU_OF[name], work))
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = work / name
    res = subprocess.run(usvx() + ["run", str(path), "--out", str(out), "--no-plots", "-q"],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"usvx run {name} failed ({res.returncode}): {res.stderr}")
    return out


def comparable_metrics(folder: Path) -> dict:
    m = json.loads((folder / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in IGNORED}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        for name in SCENARIOS:
            out = run(name, Path(tmp))
            dest = HERE / name
            dest.mkdir(exist_ok=True)
            shutil.copy(out / "timeseries.parquet", dest / "timeseries.parquet")
            (dest / "metrics.json").write_text(json.dumps(comparable_metrics(out), indent=1) + "\n")
            print(f"recorded {name}")


if __name__ == "__main__":
    main()
