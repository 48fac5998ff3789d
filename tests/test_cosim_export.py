"""usvx run with its own exported plant FMU gives the built-in plant's results (FMI 2/3, CS/ME)."""
from pathlib import Path

import numpy as np
import pytest

from usvx import experiment
from usvx.errors import FieldError
from usvx.io import metrics
from usvx.export.plant import export_fmu
from usvx.spec.loader import load_model
from usvx.spec.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def builtin():
    sc = load_model(ROOT / "scenarios" / "paper.yaml", Scenario)
    exp = experiment.build(sc)
    res = experiment.run(exp)
    return sc, res, metrics.compute(exp, res)


@pytest.mark.parametrize("fmi,interface,me_solver", [(2, "cs", "rk4"), (3, "cs", "rk4"), (2, "me", "rk4"),
                                                     (3, "me", "rk4"), (2, "me", "cvode"), (3, "me", "cvode")])
def test_exported_plant_reproduces_the_builtin_run(builtin, tmp_path, fmi, interface, me_solver):
    sc, ref, m_ref = builtin
    fmu = export_fmu(sc, tmp_path / f"paper{fmi}.fmu", fmi_version=fmi)
    data = sc.model_dump(mode="json")
    data["plant"] = {"kind": "fmu", "fmu": str(fmu), "interface": interface, "extra_outputs": ["d_x", "d_y", "d_psi"],
                     "pose_parameters": {"x": "x0", "y": "y0", "psi": "psi0"}, "me_substeps": 2,
                     "me_solver": me_solver}
    exp = experiment.build(Scenario.model_validate(data))
    res = experiment.run(exp)
    m = metrics.compute(exp, res)
    assert res.error is None
    ts, ts_ref = res.timeseries, ref.timeseries
    assert len(ts) == len(ts_ref)
    # the FMU sees the command held over each 0.01 s communication step; the built-in plant
    # applies eq. 27 continuously: the trajectories agree to the hold's error
    diff = np.abs(ts[["x", "y", "psi"]].to_numpy() - ts_ref[["x", "y", "psi"]].to_numpy()).max()
    assert diff < 3e-3
    for key in ("max_abs_error", "rms_error"):
        assert np.allclose(m[key], m_ref[key], atol=1e-3)
    for key in ("constraint_violations", "infeasible_steps", "w_bound_exceeded", "final_error_in_tube"):
        assert m[key] == m_ref[key]
    assert m["tube_max_ratio"] == pytest.approx(m_ref["tube_max_ratio"], abs=1e-3)
    # the disturbance inside the FMU is the scenario's: its logged d equals the model's d(t)
    t = ts.t.to_numpy()[:-1]
    assert np.allclose(ts.fmu_d_x.to_numpy()[:-1], 0.1 * np.sin(0.1 * t), atol=1e-12)
    # the lumped w estimated from the FMU's measurements matches the built-in plant's exact w
    # (to the hold: the midpoint feedforward differs from the mean of r_bar over a step by O(h^2))
    assert np.abs(ts.w_psi.to_numpy()[:-1] - ts_ref.w_psi.to_numpy()[:-1]).max() < 1e-3
    assert np.abs(ts.w_x.to_numpy()[:-1] - ts_ref.w_x.to_numpy()[:-1]).max() < 0.02


def test_fmi_version_the_fmu_lacks(builtin, tmp_path):
    sc, _, _ = builtin
    fmu = export_fmu(sc, tmp_path / "p2.fmu", fmi_version=2)
    data = sc.model_dump(mode="json")
    data["plant"] = {"kind": "fmu", "fmu": str(fmu), "fmi_version": "3"}
    with pytest.raises(FieldError) as err:
        experiment.build(Scenario.model_validate(data))
    assert err.value.field == "plant.fmi_version" and "FMI 2.0" in str(err.value)


@pytest.mark.parametrize("loop", ["python", "compiled"])
def test_fmu_failing_mid_run_keeps_the_partial_timeseries(builtin, tmp_path, monkeypatch, loop):
    """The FMU fails at its 55th doStep: exit 1, the samples before it are saved. python: run_interval's
    loop, FmuSession.step raising; compiled: usvx/fmi/c/fmu_interval.c, given a doStep that returns
    fmi2Error (3) at that call and calls the FMU's own otherwise."""
    import ctypes

    import pandas as pd
    import yaml
    from fmpy.fmi1 import FMICallException
    from typer.testing import CliRunner

    from usvx.cli import app
    from usvx.fmi import interval
    from usvx.fmi.session import FmuSession

    sc, _, _ = builtin
    fmu = export_fmu(sc, tmp_path / "p2.fmu", fmi_version=2)
    data = sc.model_dump(mode="json")
    # isolation none: the patched FmuSession.step must run in this process (not in an FMU child process)
    data["plant"] = {"kind": "fmu", "fmu": str(fmu), "pose_parameters": {"x": "x0", "y": "y0", "psi": "psi0"},
                     "isolation": "none"}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    real_step, calls = FmuSession.step, {"n": 0}

    def failing(self, h):
        calls["n"] += 1
        if calls["n"] == 55:
            raise FMICallException(function="fmi2DoStep", status=3)
        return real_step(self, h)

    step_type = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
    real_of, kept = interval.CompiledInterval.of.__func__, []

    def of(cls, fmu, version, identifier):
        c = real_of(cls, fmu, version, identifier)
        if c is None:
            pytest.skip("fmu_interval.c cannot be compiled here")
        real = step_type(c.functions[1])

        def do_step(component, t, h, flag):
            calls["n"] += 1
            return 3 if calls["n"] == 55 else real(component, t, h, flag)

        kept.append(step_type(do_step))
        c.functions = (c.functions[0], ctypes.cast(kept[-1], ctypes.c_void_p).value, c.functions[2])
        return c

    if loop == "python":
        monkeypatch.setattr(interval.CompiledInterval, "of", classmethod(lambda cls, *args: None))
        monkeypatch.setattr(FmuSession, "step", failing)
    else:
        monkeypatch.setattr(interval.CompiledInterval, "of", classmethod(of))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["run", str(path), "--out", str(out), "--quiet", "--no-plots"])
    assert res.exit_code == 1
    ts = pd.read_parquet(out / "timeseries.parquet")
    # 10 communication steps per sample: samples 0..4 finished, the 6th interval failed
    assert len(ts) == 6 and list(ts.qp_status) == ["ok"] * 5 + ["end"]
    assert (out / "metrics.json").is_file()
    assert "fmi2DoStep failed with status 3 (error)" in res.output and "from t = 0.54 s" in res.output, res.output
