"""The FMU plant's interval in one compiled call (usvx.fmi.interval.CompiledInterval, usvx/fmi/c/fmu_interval.c;
docs/method.md sections 6.2 and 6.4), checked against the second implementation, run_interval's Python loop,
on usvx's own exported plant FMU (FMI 2.0 and 3.0 Co-Simulation, fmpy loading it):

- the same intervals on two sessions of one FMU, one through the C loop and one through the Python loop,
  give the same pose, command, feedback, lumped w, extra outputs and time (the pose bit for bit: the same
  FMI calls with the same inputs; the law's matrix product to 1e-15, numpy's and C's summation order);
- the C loop sets the isolated child's progress time before each step, as the Python loop does;
- an FMU plant run of paper_fmu (isolation: none) is the same through both loops.
"""
from __future__ import annotations

import numpy as np
import pytest

from usvx.control import compiled
from usvx.experiment.build import build
from usvx.experiment.run import run
from usvx.fmi import interval
from usvx.export.plant import export_fmu
from usvx.fmi.interval import IntervalRequest
from usvx.fmi.session import FmuSession, read
from usvx.model.vessel import rotation
from usvx.spec.scenario import load_scenario

from conftest import unavailable

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=[2, 3])
def plant_fmu(request, tmp_path_factory):
    sc, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    return export_fmu(sc, tmp_path_factory.mktemp(f"fmi{request.param}") / "plant.fmu", fmi_version=request.param)


def _session(path, python_loop: bool) -> FmuSession:
    s = FmuSession(path, read(path), "cs")
    s.set({"x0": 0.1, "y0": -0.2, "psi0": 0.3})
    s.initialize()
    if s.compiled is None:
        s.close()
        unavailable("fmu_interval.c could not be compiled here (no C compiler, or USVX_COMPILE=0)")
    if python_loop:
        s.compiled = None  # run_interval's Python loop
    return s


def _request(s: FmuSession, eta, k: int, S: int = 10, h: float = 0.01, on: float = 1.0) -> IntervalRequest:
    """Interval k of a turning reference, with a random nominal error, decision and compensation."""
    rng = np.random.default_rng(k)
    t = (k * S + np.arange(S + 1)) * h
    eta_bar = np.stack([0.5 * t, 0.1 * np.sin(t), 0.3 + 0.2 * t])
    K = np.array([rotation(p).T @ np.diag([-1.0, -1.2, -0.8]) for p in eta_bar[2]])
    return IntervalRequest(s.refs(["u", "v", "r"]), s.refs(["x", "y", "psi"]), s.refs(["d_x", "d_y", "d_psi"]),
                           eta=eta, eta_bar=eta_bar, nu_mid=np.tile([[0.5], [0.05], [0.2]], S + 1), K=K,
                           e_bar=0.01 * rng.standard_normal((3, S + 1)), omega_bar=0.02 * rng.standard_normal(3),
                           on=on, A_mid=0.1 * rng.standard_normal((S, 3, 3)), B_mid=rotation(eta_bar[2, :-1]), h=h,
                           comp=0.001 * rng.standard_normal((3, S + 1)))


def test_the_compiled_interval_is_the_python_loop(plant_fmu):
    c, p = _session(plant_fmu, False), _session(plant_fmu, True)
    try:
        eta = c.get_real(c.refs(["x", "y", "psi"]))
        progress = np.zeros(1)
        for k in range(12):
            on = 0.0 if k == 5 else 1.0
            a = c.interval(_request(c, eta, k, on=on), progress)
            b = p.interval(_request(p, eta, k, on=on))
            assert a.t == b.t and np.array_equal(a.eta, b.eta), k
            for name in ("nu", "omega", "w", "extra"):
                assert np.abs(getattr(a, name) - getattr(b, name)).max() <= 1e-15, (k, name)
            assert abs(progress[0] - (a.t - 0.01)) < 1e-12  # the last step's start
            eta = a.eta[:, -1]
        assert np.abs(eta - [0.1, -0.2, 0.3]).max() > 0.2  # it moved
        assert a.extra.shape == (3,) and np.all(np.isfinite(a.extra))
    finally:
        c.close()
        p.close()


def test_an_fmu_plant_run_is_the_same_through_both_loops(tmp_path, monkeypatch):
    sc, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    fmu = export_fmu(sc, tmp_path / "plant.fmu", fmi_version=2)
    text = (ROOT / "scenarios" / "paper_fmu.yaml").read_text().replace("../build/fmu/paper_fmi2.fmu", str(fmu))
    (tmp_path / "s.yaml").write_text(text.replace("interface: cs", "interface: cs\n  isolation: none"))
    sc2, _ = load_scenario(tmp_path / "s.yaml")
    if compiled.c_library(interval.FMU_INTERVAL_C) is None:
        unavailable("fmu_interval.c could not be compiled here (no C compiler, or USVX_COMPILE=0)")
    a = run(build(sc2)).timeseries
    monkeypatch.setattr(interval.CompiledInterval, "of", classmethod(lambda cls, *args: None))
    b = run(build(sc2)).timeseries
    assert len(a) == len(b) > 100
    for col in ("x", "y", "psi", "u", "v", "r", "w_x", "w_y", "w_psi", "fmu_d_x"):
        assert np.nanmax(np.abs(a[col].to_numpy() - b[col].to_numpy())) <= 1e-12, col
