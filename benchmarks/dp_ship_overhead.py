"""usvx's overhead on the OSP DP-ship system (docs/method.md section 6.5): `usvx run` of a DP-ship
scenario (whole process: start-up, build, the closed loop, writing) against libcosim alone
simulating fmu/dp_ship/OspSystemStructure.xml (OSOM + ThMPC + NLPobserver) over the same time, fed
the force demand usvx logged in that run (held over each sample; ThMPC's work depends on it:
with zero demand its QPs are cheaper), with no observer and no Python between samples.

    USVX_DP_SHIP=/path/to/osp-dp-ship python benchmarks/dp_ship_overhead.py [scenario] [seconds]

Prints both wall times and usvx's overhead in percent. A benchmark, not a test: figures depend on
the machine and its load.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def libcosim_alone(seconds: float, folder: Path, demand=None, dt: float = 1.0) -> float:
    """Wall time of libcosim alone: load the structure and simulate `seconds`, the demand (n, 3) held
    over each dt (None: zero demand, one simulate_until)."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator

    log_output_level(CosimLogLevel.ERROR)
    text = (ROOT / "fmu" / "dp_ship" / "OspSystemStructure.xml").read_text()
    for name in ("OSOM", "ThMPC", "NLPobserver"):
        text = text.replace(f'source="{name}.fmu"', f'source="{Path(os.environ["USVX_DP_SHIP"]) / (name + ".fmu")}"')
    (folder / "structure.xml").write_text(text)
    t0 = time.perf_counter()
    ex = CosimExecution.from_osp_config_file(str(folder / "structure.xml"))
    if demand is None:
        ex.simulate_until(int(seconds * 1e9))
        return time.perf_counter() - t0
    man = CosimManipulator.create_override()
    ex.add_manipulator(man)
    idx = {i.name.decode(): i.index for i in ex.slave_infos()}
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx["ThMPC"])}
    ins = [refs[n] for n in ("refx", "refy", "refMz")]
    for k, tau in enumerate(demand):
        man.slave_real_values(idx["ThMPC"], ins, [float(x) for x in tau])
        ex.simulate_until(int(round((k + 1) * dt * 1e9)))
    return time.perf_counter() - t0


def usvx_run(scenario: Path, seconds: float, folder: Path) -> float:
    data = yaml.safe_load(scenario.read_text())
    data["simulation"]["duration"] = seconds
    data["plant"]["structure"] = str((scenario.parent / data["plant"]["structure"]).resolve())
    data["output"] = {"dir": str(folder / "run"), "plots": False}
    path = folder / "scenario.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "from usvx.cli import app; app()", "run", str(path), "-q"], check=True)
    return time.perf_counter() - t0


def main() -> None:
    if not os.environ.get("USVX_DP_SHIP"):
        sys.exit("set USVX_DP_SHIP to the osp-dp-ship folder")
    scenario = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "scenarios" / "dp_ship_hold.yaml"
    seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 100.0
    with tempfile.TemporaryDirectory() as tmp:
        whole = usvx_run(scenario, seconds, Path(tmp))
        import pandas as pd

        ts = pd.read_parquet(Path(tmp) / "run" / "timeseries.parquet")
        demand = ts[["tau_X", "tau_Y", "tau_N"]].to_numpy()[:-1]
        dt = float(yaml.safe_load(scenario.read_text())["mpc"]["dt"])
        fed = libcosim_alone(seconds, Path(tmp), demand, dt)
        zero = libcosim_alone(seconds, Path(tmp))
    print(f"{seconds:g} s simulated: usvx run (whole process) {whole:.2f} s; libcosim alone fed usvx's demand "
          f"{fed:.2f} s (overhead {100 * (whole / fed - 1):.0f} %), with zero demand {zero:.2f} s")


if __name__ == "__main__":
    main()
