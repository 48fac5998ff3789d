"""The controller FMU at communication steps that are not usvx's (docs/method.md section 7.2, "Any step").

    python benchmarks/controller_fmu_steps.py [SCENARIO]

Exports the scenario's closed loop (`usvx export-system`), runs it through fmpy Gauss-Seidel (pose in, command
out, both step) at h = 1, 3 and 7 ms over the scenario's whole duration, and through libcosim (a Jacobi master)
with the exported OspSystemStructure.xml's base step set to 1 ms; prints, for each, the statuses seen and the
largest deviation of the pose from `usvx run` with the exported plant at the samples both have. Figures only:
nothing is asserted (tests/test_controller_fmu_steps.py tests short runs against bounds).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

POSE = ("x", "y", "psi")


def gauss_seidel(folder: Path, sc, h: float):
    """(times, poses, statuses) of the exported loop in fmpy at the fixed step h (the last one shortened)."""
    import fmpy
    from fmpy.fmi2 import FMU2Slave

    from xml.etree import ElementTree as ET

    ns = {"o": "http://opensimulationplatform.com/MSMI/OSPSystemStructure"}
    root = ET.parse(folder / "OspSystemStructure.xml").getroot()  # the wiring export_system wrote
    to_ctrl, to_plant = {}, {}
    for conn in root.iterfind("o:Connections/o:VariableConnection", ns):
        (a, av), (_, bv) = ((v.get("simulator"), v.get("name")) for v in conn.iterfind("o:Variable", ns))
        (to_ctrl if a == "plant" else to_plant)[av] = bv
    values = {v.get("variable"): float(list(v)[0].get("value"))
              for v in root.iterfind("o:Simulators/o:Simulator[@name='plant']/o:InitialValues/o:InitialValue", ns)}
    slaves = {}
    for name in ("controller", "plant"):
        path = folder / f"{name}.fmu"
        md = fmpy.read_model_description(str(path))
        s = FMU2Slave(guid=md.guid, unzipDirectory=fmpy.extract(str(path)),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        refs = {v.name: v.valueReference for v in md.modelVariables}
        if name == "plant" and values:
            s.setReal([refs[k] for k in values], list(values.values()))
        s.exitInitializationMode()
        slaves[name] = (s, refs)
    (c, cv), (p, pv) = slaves["controller"], slaves["plant"]
    T = sc.simulation.duration
    t, times, poses, status = 0.0, [0.0], [p.getReal([pv[a] for a in POSE])], []
    while T - t > 1e-12:
        step = min(h, T - t)
        c.setReal([cv[b] for b in to_ctrl.values()], p.getReal([pv[a] for a in to_ctrl]))
        p.setReal([pv[b] for b in to_plant.values()], c.getReal([cv[a] for a in to_plant]))  # Gauss-Seidel
        c.doStep(t, step)
        p.doStep(t, step)
        status.append(c.getReal([cv["status"]])[0])
        t += step
        times.append(t)
        poses.append(p.getReal([pv[a] for a in POSE]))
    for s, _ in slaves.values():
        s.terminate()
        s.freeInstance()
    return np.array(times), np.array(poses), np.array(status)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="scenarios/paper.yaml")
    args = ap.parse_args()
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimObserver import CosimObserver

    from usvx.experiment.build import build
    from usvx.experiment.run import run
    from usvx.export.system import export_system
    from usvx.spec.scenario import Scenario, load_scenario

    sc, _ = load_scenario(Path(args.scenario))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        export_system(build(sc), folder)
        data = sc.model_dump(mode="json", exclude_none=True)
        data["plant"] = {"kind": "fmu", "fmu": str(folder / "plant.fmu"), "interface": "cs", "isolation": "none"}
        res = run(build(Scenario.model_validate(data)))
        ref = res.timeseries[["t", *POSE]].to_numpy()
        print(f"{sc.name}: {sc.simulation.duration:g} s, usvx run at dt / substeps = {sc.mpc.dt / sc.simulation.substeps:g} s")
        for h in (0.001, 0.003, 0.007):
            t, poses, status = gauss_seidel(folder, sc, h)
            common = [(i, j) for i, ti in enumerate(ref[:, 0]) for j in np.flatnonzero(np.abs(t - ti) <= 1e-9)]
            dev = max(np.abs(poses[j] - ref[i, 1:]).max() for i, j in common)
            print(f"  fmpy Gauss-Seidel h = {h * 1e3:g} ms: {len(status)} steps, statuses {sorted(set(status.tolist()))}, "
                  f"largest deviation from usvx run at {len(common)} common samples {dev:.3g} m")
        xml = (folder / "OspSystemStructure.xml").read_text()
        base = f"<BaseStepSize>{sc.mpc.dt / sc.simulation.substeps!r}</BaseStepSize>"
        fast = folder / "OspSystemStructure_1ms.xml"
        fast.write_text(xml.replace(base, "<BaseStepSize>0.001</BaseStepSize>"))
        ex = CosimExecution.from_osp_config_file(str(fast))
        obs = CosimObserver.create_last_value()
        ex.add_observer(obs)
        idx = {s.name.decode(): s.index for s in ex.slave_infos()}
        refs = {k: {v.name.decode(): v.reference for v in ex.slave_variables(i)} for k, i in idx.items()}
        n = int(round(sc.simulation.duration / 0.001))
        poses, status = [], []
        for _ in range(n):
            ex.step()
            poses.append(obs.last_real_values(idx["plant"], [refs["plant"][a] for a in POSE]))
            status.append(obs.last_real_values(idx["controller"], [refs["controller"]["status"]])[0])
        poses, status = np.array(poses), np.array(status)
        k = int(round(sc.mpc.dt / 0.001))
        dev = np.abs(poses[k - 1::k][:len(ref) - 1] - ref[1:, 1:]).max()
        bad = (np.flatnonzero(status != 0) + 1) * 0.001
        print(f"  libcosim base step 1 ms (Jacobi): {n} steps, statuses {sorted(set(status.tolist()))}"
              + (f" (not 0 over t = {bad[0]:.3f}-{bad[-1]:.3f} s)" if len(bad) else "")
              + f", largest deviation from usvx run at the samples {dev:.3g} m")
        obs = None  # before the execution (tests/test_controller_fmu.py: the other order corrupts the heap)
        ex = None


if __name__ == "__main__":
    main()
