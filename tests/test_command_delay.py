"""plant.command_delay: one_step (docs/method.md section 7.3): `usvx run` applying each command one
communication step late, against libcosim's run of the system `usvx export-system` writes (the controller
FMU in a Jacobi master, which applies the command computed at t_i from t_i+1 on).

The reference is libcosim itself, driven through libcosimpy's API on the exported OspSystemStructure.xml: no
usvx code steps it. Without the delay the same comparison differs by the delay's effect (README: 0.049 m on
paper.yaml over its whole run).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import ROOT, dp_ship_folder, need_module
from test_system import STRUCTURE, _cli, _dp_scenario

need_module("libcosimpy", "pip install libcosimpy (usvx's system plant runs on libcosim)")
need_module("fmpy", "pip install fmpy")


def _libcosim(structure: Path, instance: str, names: list[str], steps: int) -> np.ndarray:
    """The exported structure run by libcosimpy: the instance's values after each base step, (steps, len(names))."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.ERROR)
    ex = CosimExecution.from_osp_config_file(str(structure))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    idx = ex.slave_index_from_instance_name(instance)
    refs = {v.name.decode(): v.reference for v in ex.slave_variables(idx)}
    rows = []
    for _ in range(steps):
        assert ex.step()
        rows.append(obs.last_real_values(idx, [refs[n] for n in names]))
    del obs, ex
    return np.array(rows)


def _runs(path: Path, tmp: Path) -> dict[str, pd.DataFrame]:
    """`usvx run` of the scenario at path with plant.command_delay none (--set) and one_step (--command-delay)."""
    out = {}
    for delay, flag in (("none", ["--set", "plant.command_delay=none"]), ("one_step", ["--command-delay", "one_step"])):
        r = _cli(["run", path, "-q", *flag, "--set", f"output.dir={tmp / delay}"], tmp / f"tmp_{delay}")
        assert r.returncode == 0, r.stderr
        out[delay] = pd.read_parquet(tmp / delay / "timeseries.parquet")
    return out


def test_paper_with_the_delay_equals_libcosims_run_of_its_exported_system(tmp_path):
    """paper.yaml (3 s) exported; `usvx run` on its exported plant FMU alone (a one-FMU system) with the delay
    equals libcosim's run of the exported controller and plant at every sample to 1e-9 m."""
    data = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())
    data["simulation"]["duration"] = 3.0
    data["output"] = {"plots": False}
    exported = tmp_path / "paper.yaml"
    exported.write_text(yaml.safe_dump(data))
    r = _cli(["export-system", exported, "--out", tmp_path / "system"], tmp_path / "tmp")
    assert r.returncode == 0, r.stderr
    h, S = data["mpc"]["dt"] / data["simulation"]["substeps"], data["simulation"]["substeps"]
    (tmp_path / "plant.xml").write_text(
        f'<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" version="0.1">'
        f'<BaseStepSize>{h!r}</BaseStepSize><Algorithm>fixedStep</Algorithm><Simulators>'
        f'<Simulator name="plant" source="{tmp_path / "system" / "plant.fmu"}"/></Simulators></OspSystemStructure>')
    data["plant"] = {"kind": "system", "structure": str(tmp_path / "plant.xml"),
                     "inputs": {a: f"plant.{a}" for a in ("u", "v", "r")},
                     "outputs": {a: f"plant.{a}" for a in ("x", "y", "psi")}}
    path = tmp_path / "paper_system.yaml"
    path.write_text(yaml.safe_dump(data))
    runs = _runs(path, tmp_path)
    n = int(round(3.0 / data["mpc"]["dt"])) * S
    osp = _libcosim(tmp_path / "system" / "OspSystemStructure.xml", "plant", ["x", "y", "psi"], n)[S - 1::S]
    delayed = np.abs(osp - runs["one_step"][["x", "y", "psi"]].to_numpy()[1:]).max()
    undelayed = np.abs(osp - runs["none"][["x", "y", "psi"]].to_numpy()[1:]).max()
    print(f"paper.yaml, 3 s: libcosim's exported system against usvx run with the delay {delayed:.3g} m, "
          f"without {undelayed:.3g} m")
    assert delayed <= 1e-9
    assert undelayed > 1e-3


def test_dp_ship_with_the_delay_equals_libcosims_run_of_its_exported_system(tmp_path):
    """scenarios/dp_ship_hold.yaml (6 s: the velocity loop's forces into ThMPC, the controller stepping every
    5 base steps of the system): `usvx run` with the delay equals libcosim's run of `usvx export-system`'s
    structure in the ship's true pose (OSOM.q) at every sample to 1e-9 m (rad)."""
    dp_ship = dp_ship_folder()
    data = yaml.safe_load((ROOT / "scenarios" / "dp_ship_hold.yaml").read_text())
    data["simulation"]["duration"] = 6.0
    data["plant"].update(structure=str(STRUCTURE), fmu_dir=str(dp_ship))
    data["output"] = {"plots": False}
    path = tmp_path / "hold.yaml"
    path.write_text(yaml.safe_dump(data))
    r = _cli(["export-system", path, "--out", tmp_path / "system"], tmp_path / "tmp")
    assert r.returncode == 0, r.stderr
    runs = _runs(path, tmp_path)
    every = round(data["mpc"]["dt"] / 0.04)  # base steps per sample
    truth = ["OSOM.q[1]", "OSOM.q[2]", "OSOM.q[3]"]
    osp = _libcosim(tmp_path / "system" / "OspSystemStructure.xml", "OSOM", [n[5:] for n in truth], 6 * every)
    osp = osp[every - 1::every][:-1]  # at t_1 .. t_5: the logged extra outputs are those at each sample's start
    cols = [f"fmu_{n}" for n in truth]
    delayed = np.abs(osp - runs["one_step"][cols].to_numpy()[1:-1]).max()
    undelayed = np.abs(osp - runs["none"][cols].to_numpy()[1:-1]).max()
    print(f"dp_ship_hold, 6 s: libcosim's exported system against usvx run with the delay {delayed:.3g}, "
          f"without {undelayed:.3g}")
    assert delayed <= 1e-9
    assert undelayed > 1e-5


@pytest.mark.parametrize("system, value, words", [(False, "one_step", "unknown field"),
                                                   (True, "two", "'none' or 'one_step'")])
def test_a_bad_command_delay_exits_2(tmp_path, system, value, words):
    """On a built-in plant (no such field), or a value that is not one: one line, exit 2, nothing written."""
    path = _dp_scenario(tmp_path / "s.yaml", **{"plant.fmu_dir": str(tmp_path)}) if system else \
        ROOT / "scenarios" / "paper.yaml"
    r = _cli(["run", path, "-q", "--command-delay", value, "--out", tmp_path / "out"], tmp_path / "tmp")
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "plant.command_delay" in line and words in line and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()
