#!/usr/bin/env python3
"""Golden runs: every shipped single-run scenario that needs no third-party files, through `usvx run`,
kept as reference results (tests/test_golden.py runs them again and compares).

    python tests/golden/record.py                  # record what is missing; never overwrites a recorded value
    python tests/golden/record.py --rerecord NAME  # replace NAME's references (after an intended change of results)

A golden's folder tests/golden/<name>/ holds its references: `timeseries.parquet` and `metrics.json`
(its first recording) and, once columns or metrics were added to usvx's outputs after that,
`timeseries_added.parquet` and `metrics_added.json` with only those. The test compares the union of
them with a fresh run: every column of the timeseries and every metric, but the timings (TIMINGS), and
a fresh column or metric that no reference holds fails it until recorded here.

Who recorded what:

- commit 28117a7 (main before the layout change of issue 7): `timeseries.parquet` and `metrics.json`
  of paper, circle_current, lemniscate_current, offset_start, paper_random, paper_fmu,
  cosim_vessel_paper and cosim_vessel_circle. They are the safety net and are kept byte for byte as
  recorded (snappy Parquet, with a solve_time_us column the test drops).
- commit 3280965 (main; branch gold adds only tests): `metrics_added.json` of those eight (stopped_by,
  w_tilde_max_seen, w_tilde_norm_max_seen, steady_error_xy, steady_window_s: metrics added since;
  their timeseries have no column added since, so no `timeseries_added.parquet`), and both files of
  paper_random_offset_free, cosim_vessel_forces, cosim_vessel_forces_calibrated and paper_nmpc.
- branch observer (the offset-free observer moved from inside the built-in plant to the controller,
  docs/method.md section 5.6): paper_random_offset_free rerecorded, the only golden of
  controller.kind offset_free and the only one whose results change. The estimate is now the
  controller's sampled observer, held over each interval, where it was a continuous observer
  integrated by the plant's RK4: the hold drifts with the random disturbance's rate (0.4 m/s^2), so
  w_tilde_max_seen rose 9 % (0.105, 0.110, 0.053 -> 0.115, 0.119, 0.057), the trajectory moved by up
  to 1.2e-2 m and steady_error_xy went 0.161 -> 0.173 m; the paths without compensation are
  unchanged by construction (checked: paper, paper_fmu, circle_current, lemniscate_current,
  offset_start, paper_random and paper_nmpc reproduce their goldens).

- the structured tube QP (issue 22: `qp_solver: daqp` and `auto` solve the tube MPC's QP with usvx's own C,
  usvx/control/c/tube_qp.c, x within 9e-16 of DAQP's plugin per QP, tests/test_tube_qp.py):
  cosim_vessel_paper and cosim_vessel_forces rerecorded, the two goldens it moves by more than 1e-10:
  through the CyberShip II FMU's closed loop their iae moved by 4.6e-7 and 8.4e-7 (of 1.13 and 0.050),
  rms_error by 4.4e-9. With USVX_COMPILE=0 (the plugin) the old references reproduced to 1e-10.
- the ship-model change (issue 19, `controller.model: dynamic`): both files of cosim_vessel_dynamic, the only
  shipped run of the dynamic model without third-party FMUs; the other goldens are unchanged.
- the model comparison (issue 19 item 4): `metrics_added.json` of every golden (model, steady_rms_xy,
  true_steady_rms_xy, true_steady_max_xy, peak_force, deviation_max_seen: metrics added), and
  cosim_vessel_dynamic rerecorded because its controller.kind became offset_free (the dynamic model's bias
  observer is now chosen by the kind): its timeseries came out byte for byte the same and its metrics differ
  only in `controller` and the added ones; both files of cosim_vessel_dynamic_calibrated (new: the dynamic
  model's tube from `usvx calibrate`).

Files written here are Parquet with zstd (level 22) and byte-stream-split floats, without the
timings, every sample kept (no decimation).

The FMU scenarios get their FMUs built first (usvx export-fmu for paper_fmu, fmu/build.py for the
CyberShip II scenarios) in a temporary folder; the scenario is copied there with plant.fmu pointing at it.
"""
from __future__ import annotations

import argparse
import io
import json
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
SCENARIO_DIR = ROOT / "scenarios"

# The wall-clock fields, the only outputs not compared (never equal between runs): timeseries columns
# and metrics by name (the metric solve_time_us is the dict of their median, p95 and max).
TIMINGS = frozenset({"solve_time_us", "wall_time_s"})
IGNORED = TIMINGS  # the name tests used before


@dataclass(frozen=True)
class Golden:
    scenario: str                 # file in scenarios/
    fmu: str | None = None        # the FMU its plant needs (built by build_fmu)
    overrides: dict = field(default_factory=dict)  # fields changed in the golden run (merged into the file's)
    why: str = ""                 # why the overrides, if any


VESSEL = "Vessel3DOF.fmu"
GOLDENS = {
    "paper": Golden("paper.yaml"),
    "circle_current": Golden("circle_current.yaml"),
    "lemniscate_current": Golden("lemniscate_current.yaml"),
    "offset_start": Golden("offset_start.yaml"),
    "paper_random": Golden("paper_random.yaml"),
    "paper_fmu": Golden("paper_fmu.yaml", fmu="paper_fmi2.fmu"),
    "cosim_vessel_paper": Golden("cosim_vessel_paper.yaml", fmu=VESSEL),
    "cosim_vessel_circle": Golden("cosim_vessel_circle.yaml", fmu=VESSEL),
    "paper_random_offset_free": Golden("paper_random_offset_free.yaml"),  # controller.kind offset_free
    "cosim_vessel_forces": Golden("cosim_vessel_forces.yaml", fmu=VESSEL),  # force-driven: plant.velocity_loop
    "cosim_vessel_forces_calibrated": Golden("cosim_vessel_forces_calibrated.yaml", fmu=VESSEL),
    "cosim_vessel_dynamic": Golden("cosim_vessel_dynamic.yaml", fmu=VESSEL),  # controller.model: dynamic
    "cosim_vessel_dynamic_calibrated": Golden("cosim_vessel_dynamic_calibrated.yaml", fmu=VESSEL),
    "paper_nmpc": Golden("paper.yaml", overrides={"name": "paper_nmpc", "controller": {"kind": "nmpc"}},
                         why="controller.kind nmpc: no shipped single-run scenario uses it (sweep_controllers.yaml "
                             "runs it on paper.yaml among 15 points)"),
}
# No golden shortens simulation.duration: the longest new one (a force-driven 30 s run) takes ~5 s.
SCENARIOS = list(GOLDENS)

# Every other file in scenarios/, and why it has no golden (tests/test_golden.py checks that every file
# is in one of the two lists).
_DP_SHIP = "needs the third-party OSP DP-ship FMUs ($USVX_DP_SHIP), which the repository does not hold"
_SWEEP = "a sweep: its points are its base scenario(s) with fields changed, and each base has a golden"
EXCLUDED = {
    "dp_ship_hold.yaml": _DP_SHIP,
    "dp_ship_move_north.yaml": _DP_SHIP,
    "dp_ship_box.yaml": _DP_SHIP,
    "dp_ship_calibration.yaml": _DP_SHIP,
    "dp_ship_calibrated.yaml": _DP_SHIP,
    "dp_ship_dynamic_hold.yaml": _DP_SHIP,
    "dp_ship_dynamic_move_north.yaml": _DP_SHIP,
    "dp_ship_dynamic_move_east.yaml": _DP_SHIP,
    "dp_ship_dynamic_turn.yaml": _DP_SHIP,
    "dp_ship_dynamic_box.yaml": _DP_SHIP,
    "dp_ship_move_east.yaml": _DP_SHIP,
    "dp_ship_turn.yaml": _DP_SHIP,
    "sweep_dp_models.yaml": _DP_SHIP,
    "sweep_bench100.yaml": _SWEEP,
    "sweep_controllers.yaml": _SWEEP,
    "sweep_cosim_models.yaml": _SWEEP,
    "sweep_cosim_dynamic_mc.yaml": _SWEEP,
    "sweep_cosim_forces_mc.yaml": _SWEEP,
    "sweep_montecarlo.yaml": _SWEEP,
    "sweep_montecarlo_10k.yaml": _SWEEP,
    "sweep_montecarlo_offset_free.yaml": _SWEEP,
    "sweep_paper_grid.yaml": _SWEEP,
}

# a golden's reference files: (timeseries, metrics) of the first recording, then of the additions
FIRST = ("timeseries.parquet", "metrics.json")
ADDED = ("timeseries_added.parquet", "metrics_added.json")


def usvx() -> list[str]:
    exe = Path(sys.executable).with_name("usvx")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "usvx.cli"]


def build_fmu(name: str, folder: Path) -> Path:
    """The FMU a scenario's plant needs, built into folder (once)."""
    target = folder / name
    if target.exists():
        return target
    if name == "paper_fmi2.fmu":
        cmd = usvx() + ["export-fmu", str(SCENARIO_DIR / "paper.yaml"), "--out", str(target), "--fmi", "2"]
    else:
        cmd = [sys.executable, str(ROOT / "fmu" / "build.py"), str(folder)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return target


def _merge(data: dict, overrides: dict) -> dict:
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            _merge(data[key], value)
        else:
            data[key] = value
    return data


def run(name: str, work: Path) -> Path:
    """Run golden `name` (its FMU built into work/) into work/<name>/; return that folder."""
    g = GOLDENS[name]
    data = _merge(yaml.safe_load((SCENARIO_DIR / g.scenario).read_text()), g.overrides)
    if g.fmu:
        data["plant"]["fmu"] = str(build_fmu(g.fmu, work))
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    out = work / name
    res = subprocess.run(usvx() + ["run", str(path), "--out", str(out), "--no-plots", "-q"],
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"usvx run {name} failed ({res.returncode}): {res.stderr}")
    return out


NOT_COMPARED = TIMINGS | {"provenance"}  # metrics.json's keys that differ from run to run by design


def comparable_metrics(folder: Path) -> dict:
    m = json.loads((folder / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in NOT_COMPARED}


def comparable_timeseries(folder: Path) -> pd.DataFrame:
    ts = pd.read_parquet(folder / "timeseries.parquet")
    return ts.drop(columns=[c for c in ts.columns if c in TIMINGS])


def reference(name: str) -> tuple[dict, pd.DataFrame]:
    """Golden `name`'s recorded metrics and timeseries (its first recording and the additions, joined),
    without the timings."""
    folder = HERE / name
    metrics, ts = {}, None
    for ts_file, m_file in (FIRST, ADDED):
        if (folder / m_file).exists():
            m = json.loads((folder / m_file).read_text())
            assert not m.keys() & metrics.keys(), f"{name}: {m_file} repeats {sorted(m.keys() & metrics.keys())}"
            metrics.update(m)
        if (folder / ts_file).exists():
            part = pd.read_parquet(folder / ts_file)
            part = part.drop(columns=[c for c in part.columns if c in TIMINGS])
            if ts is None:
                ts = part
            else:
                assert len(part) == len(ts) and not set(part.columns) & set(ts.columns), f"{name}: {ts_file}"
                ts = pd.concat([ts, part], axis=1)
    return {k: v for k, v in metrics.items() if k not in TIMINGS}, ts


def write_parquet(df: pd.DataFrame, path: Path) -> None:
    floats = [c for c in df.columns if pd.api.types.is_float_dtype(df[c])]
    buf = io.BytesIO()
    df.to_parquet(buf, index=False, compression="zstd", compression_level=22,
                  use_dictionary=[c for c in df.columns if c not in floats], use_byte_stream_split=floats or False)
    path.write_bytes(buf.getvalue())


def write_json(data: dict, path: Path) -> None:
    path.write_text(json.dumps(data, indent=1) + "\n")


def record(name: str, out: Path, rerecord: bool) -> str:
    """Store the run in out/ as golden `name`'s references: all of it if it has none (or rerecord),
    else only the columns and metrics its references lack. Returns what was done."""
    dest = HERE / name
    fresh_m, fresh_ts = comparable_metrics(out), comparable_timeseries(out)
    if rerecord or not (dest / FIRST[1]).exists():
        shutil.rmtree(dest, ignore_errors=True)
        dest.mkdir()
        write_parquet(fresh_ts, dest / FIRST[0])
        write_json(fresh_m, dest / FIRST[1])
        return "recorded"
    old_m, old_ts = reference(name)
    new_m = {k: v for k, v in fresh_m.items() if k not in old_m}
    new_cols = [c for c in fresh_ts.columns if c not in old_ts.columns]
    if not new_m and not new_cols:
        return "nothing missing"
    if new_m:
        added = json.loads((dest / ADDED[1]).read_text()) if (dest / ADDED[1]).exists() else {}
        write_json({**added, **new_m}, dest / ADDED[1])
    if new_cols:
        if len(fresh_ts) != len(old_ts):
            raise RuntimeError(f"{name}: {len(fresh_ts)} rows, its references {len(old_ts)}: rerecord it")
        part = fresh_ts[new_cols]
        if (dest / ADDED[0]).exists():
            part = pd.concat([pd.read_parquet(dest / ADDED[0]), part], axis=1)
        write_parquet(part, dest / ADDED[0])
    return f"added metrics {sorted(new_m)}, columns {new_cols} (name the commit in this module's docstring)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rerecord", nargs="+", default=[], metavar="NAME", help="replace these goldens' references")
    ap.add_argument("names", nargs="*", help="goldens to record (default: all)")
    args = ap.parse_args()
    names = list(dict.fromkeys(args.names + args.rerecord)) or SCENARIOS
    unknown = set(names) - GOLDENS.keys()
    if unknown:
        ap.error(f"unknown goldens {sorted(unknown)} (known: {', '.join(SCENARIOS)})")
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            print(f"{name}: {record(name, run(name, Path(tmp)), name in args.rerecord)}")


if __name__ == "__main__":
    main()
