"""Tests for usvx.plots.write_plots on a synthetic run."""

import pathlib

import numpy as np
import pandas as pd
import pytest

from usvx.io.plots import write_plots

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXPECTED = [
    "fig1_error.png",
    "fig2_tracking.png",
    "fig3_control.png",
    "path_xy.png",
    "disturbance.png",
    "solve_time.png",
]


def _synthetic_run(n=200, T=0.1, seed=0):
    """A plausible run: step commands, a first-order filtered reference, a vessel
    that lags it, small errors inside a tube, and a few failed QP solves."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * T
    # step-like command: three waypoints
    com = np.zeros((n, 3))
    com[t >= 0.0] = [5.0, 0.0, 0.0]
    com[t >= 7.0] = [5.0, 5.0, np.pi / 2]
    com[t >= 14.0] = [0.0, 5.0, np.pi]
    # filtered reference (first order)
    ref = np.zeros((n, 3))
    for k in range(1, n):
        ref[k] = ref[k - 1] + 0.08 * (com[k] - ref[k - 1])
    # errors: decaying oscillation + noise; nominal error is a smoothed version
    e = 0.15 * np.exp(-t / 8.0)[:, None] * np.sin(t[:, None] * [1.0, 1.3, 0.7]) \
        + 0.01 * rng.standard_normal((n, 3))
    ebar = 0.9 * e + 0.005 * rng.standard_normal((n, 3))
    eta = ref + e
    nu_bar = np.gradient(ref, T, axis=0)
    omega = np.gradient(e, T, axis=0) * 0.3
    omegabar = 0.9 * omega
    nu = nu_bar + omega
    w = 0.004 * rng.standard_normal((n, 3))
    z = np.linalg.norm(e - ebar, axis=1) / 0.05
    status = np.array(["ok"] * n, dtype=object)
    bad = [n // 5, n // 5 + 1, (3 * n) // 5]
    status[bad] = ["max_iter", "max_iter", "infeasible"]
    solve = rng.lognormal(mean=np.log(80.0), sigma=0.6, size=n)
    solve[bad[:2]] = 2500.0

    d = {"t": t}
    for i, a in enumerate(("x", "y", "psi")):
        d[f"{a}_com"] = com[:, i]
        d[a] = eta[:, i]
        d[f"{a}_bar"] = ref[:, i]
        d[f"e_{a}"] = e[:, i]
        d[f"ebar_{a}"] = ebar[:, i]
        d[f"w_{a}"] = w[:, i]
    for i, a in enumerate(("u", "v", "r")):
        d[a] = nu[:, i]
        d[f"{a}_bar"] = nu_bar[:, i]
        d[f"omega_{a}"] = omega[:, i]
        d[f"omegabar_{a}"] = omegabar[:, i]
    d["w_norm"] = np.linalg.norm(w, axis=1)
    d["z_ratio"] = z
    d["qp_status"] = status
    d["solve_time_us"] = solve
    return pd.DataFrame(d)


def _info(shape, bounds_on):
    if shape == "ball":
        half = [0.05, 0.05, 0.05]
        w_bound = [0.01, 0.01, 0.01]
    else:
        half = [0.04, 0.06, 0.03]
        w_bound = [0.01, 0.012, 0.008]
    if bounds_on == "deviation":
        lo, hi = [-0.3, -0.3, -0.2], [0.3, 0.3, 0.2]
    else:
        lo, hi = [-1.5, -1.0, -0.8], [1.5, 1.0, 0.8]
    return {
        "title": f"synthetic {shape}/{bounds_on}",
        "e_max": [0.5, 0.5, 0.3],
        "input_lower": lo,
        "input_upper": hi,
        "input_bounds_on": bounds_on,
        "tube_shape": shape,
        "tube_halfwidth": half,
        "w_bound": w_bound,
        "w_norm_bound": float(np.linalg.norm(w_bound)) if shape == "box" else 0.01,
    }


@pytest.mark.parametrize("shape, bounds_on", [("ball", "deviation"), ("box", "absolute")])  # figures(): all four
def test_write_plots(tmp_path, shape, bounds_on):
    ts = _synthetic_run()
    out_dir = tmp_path / "figs" / "nested"  # must be created
    paths = write_plots(ts, _info(shape, bounds_on), out_dir)

    assert all(isinstance(p, pathlib.Path) for p in paths)
    assert [p.name for p in paths] == EXPECTED
    written = sorted(p.name for p in out_dir.iterdir())
    assert written == sorted(EXPECTED)
    assert sorted(p.resolve() for p in paths) == sorted(p.resolve() for p in out_dir.iterdir())
    for p in paths:
        assert p.is_file()
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC, p
        assert len(data) > 10_000, (p, len(data))


def test_write_plots_str_dir_and_no_figures_left_open(tmp_path):
    import matplotlib.pyplot as plt

    plt.close("all")
    paths = write_plots(_synthetic_run(n=50), _info("ball", "deviation"), str(tmp_path))
    assert len(paths) == len(EXPECTED)
    assert plt.get_fignums() == []


# ------------------------------------------------------------------ what each figure shows (matplotlib objects)
import re  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from usvx.io.plots import figures  # noqa: E402

UNIT = re.compile(r"\[[^\]]+\]")  # a unit in brackets: [m], [rad/s], [$\mu$s], [-]


def _force_run(n=120, realised=True, true_pose=True):
    """A synthetic run of a force-driven plant: the velocity loop's tau_* and nu_meas_* columns, a realised
    force and a true pose among the fmu_ columns."""
    ts = _synthetic_run(n=n)
    rng = np.random.default_rng(3)
    for a, scale in zip(("X", "Y", "N"), (8.0, 6.0, 2.0)):
        ts[f"tau_{a}"] = scale * np.sin(ts["t"] / 3.0)
        if realised:
            ts[f"fmu_f{a}"] = 0.9 * ts[f"tau_{a}"]
    for a in ("u", "v", "r"):
        ts[f"nu_meas_{a}"] = ts[a] + 0.01 * rng.standard_normal(n)
    info = _info("box", "absolute") | {"force_max": [20.0, 15.0, 5.0], "force_frame": "body"}
    if realised:
        info["realised_force_columns"] = ["fmu_fX", "fmu_fY", "fmu_fN"]
    if true_pose:
        for a in ("x", "y", "psi"):
            ts[f"fmu_q_{a}"] = ts[a] + 0.02
        info["true_pose_columns"] = ["fmu_q_x", "fmu_q_y", "fmu_q_psi"]
    return ts, info


def _all_figures():
    out = {}
    for shape in ("ball", "box"):
        for bounds_on in ("deviation", "absolute"):
            out.update({f"{shape}/{bounds_on}/{k}": v for k, v in figures(_synthetic_run(), _info(shape, bounds_on)).items()})
    ts, info = _force_run()
    out.update({f"force/{k}": v for k, v in figures(ts, info).items()})
    return out


def _x_label(ax) -> str:
    """The x label that applies to ax: its own, or that of an axes sharing its x axis (the bottom row)."""
    return ax.get_xlabel() or next((o.get_xlabel() for o in ax.get_shared_x_axes().get_siblings(ax) if o.get_xlabel()), "")


def test_every_axes_of_every_run_figure_has_labels_with_units():
    figs = _all_figures()
    try:
        assert {k.split("/")[-1] for k in figs} == set(EXPECTED) | {"forces.png", "velocity.png", "true_pose.png"}
        for name, fig in figs.items():
            for ax in fig.axes:
                assert UNIT.search(ax.get_ylabel()), (name, ax.get_ylabel())
                assert UNIT.search(_x_label(ax)), (name, _x_label(ax))
    finally:
        plt.close("all")


def test_the_force_figures_only_for_a_force_driven_plant_and_true_pose_only_when_named():
    try:
        assert "forces.png" not in figures(_synthetic_run(), _info("ball", "deviation"))
        ts, info = _force_run(realised=False, true_pose=False)
        names = set(figures(ts, info))
        assert {"forces.png", "velocity.png"} <= names and "true_pose.png" not in names
    finally:
        plt.close("all")


def _hlines(ax) -> set[float]:
    """The y of the horizontal lines (axhline) on ax."""
    out = set()
    for ln in ax.get_lines():
        x, y = ln.get_xdata(), ln.get_ydata()
        if len(y) == 2 and list(x) == [0, 1] and y[0] == y[1]:
            out.add(round(float(y[0]), 9))
    return out


def test_forces_are_drawn_against_force_max_with_the_realised_force():
    ts, info = _force_run()
    fig = figures(ts, info)["forces.png"]
    try:
        for i, (a, fmax) in enumerate(zip("XYN", info["force_max"])):
            zoomed, limits = fig.axes[2 * i], fig.axes[2 * i + 1]
            assert {fmax, -fmax} <= _hlines(limits)
            assert not _hlines(zoomed)  # the zoomed view has no limit lines (they would set its scale)
            labels = [ln.get_label() for ln in limits.get_lines()]
            assert any(lb.startswith("demanded") for lb in labels) and any("fmu_f" not in lb and "realised" in lb
                                                                         for lb in labels)
            realised = next(ln for ln in limits.get_lines() if ln.get_label().startswith("realised"))
            np.testing.assert_allclose(realised.get_ydata(), ts[f"fmu_f{a}"])
    finally:
        plt.close(fig)


def test_the_velocity_figure_compares_command_and_measurement():
    ts, info = _force_run()
    fig = figures(ts, info)["velocity.png"]
    try:
        for ax, a in zip(fig.axes, "uvr"):
            got = {ln.get_label(): ln.get_ydata() for ln in ax.get_lines()}
            np.testing.assert_allclose(got[f"commanded ${a}$"], ts[a])
            np.testing.assert_allclose(got[f"measured ${a}$"], ts[f"nu_meas_{a}"])
    finally:
        plt.close(fig)


def test_the_error_figure_zooms_to_the_error_then_the_tube_then_the_limits():
    """Errors of a few mm in a tube of 0.05 and limits of 0.5 (as on the DP ship): the left view spans the
    error, the middle the tube, the right the limits."""
    ts = _synthetic_run()
    for a in ("x", "y", "psi"):
        ts[f"e_{a}"] *= 0.02
        ts[f"ebar_{a}"] *= 0.02
    info = _info("ball", "deviation")
    fig = figures(ts, info)["fig1_error.png"]
    try:
        for i, a in enumerate(("x", "y", "psi")):
            left, middle, right = fig.axes[3 * i: 3 * i + 3]
            span = float(max(ts[f"e_{a}"].abs().max(), ts[f"ebar_{a}"].abs().max()))
            lo, hi = left.get_ylim()
            assert lo <= ts[[f"e_{a}", f"ebar_{a}"]].min().min() and hi >= ts[[f"e_{a}", f"ebar_{a}"]].max().max()
            assert hi - lo < 4 * span  # zoomed to the error
            lo, hi = middle.get_ylim()
            assert hi >= info["tube_halfwidth"][i] and hi - lo < 4 * info["tube_halfwidth"][i]
            assert {info["e_max"][i], -info["e_max"][i]} <= _hlines(right)
    finally:
        plt.close(fig)


@pytest.mark.parametrize("bounds_on", ["deviation", "absolute"])
def test_each_control_signal_is_on_one_axis_with_its_limits(bounds_on):
    """No twin axes: the constrained signal and its limits share one axis (omega for deviation bounds,
    nu for absolute ones), drawn from the columns."""
    ts, info = _synthetic_run(), _info("box", bounds_on)
    fig = figures(ts, info)["fig3_control.png"]
    try:
        cols = 2 if bounds_on == "deviation" else 1
        assert len(fig.axes) == 3 * cols
        for i, a in enumerate("uvr"):
            ax = fig.axes[cols * i]
            assert _hlines(ax) == {info["input_lower"][i], info["input_upper"][i]}
            signal = f"omega_{a}" if bounds_on == "deviation" else a
            assert any(np.allclose(ln.get_ydata(), ts[signal]) for ln in ax.get_lines())
    finally:
        plt.close(fig)


def test_the_tube_is_one_outline_at_its_radius_around_the_nominal_path():
    """A ball tube of radius 0.05 m around a straight nominal path from (0, 0) to (5, 0): the outline (one
    contour, whatever the number of samples) lies at distance 0.05 m from the segment, to the grid's step."""
    n = 2000
    ts = _synthetic_run(n=n)
    ts["x_bar"], ts["y_bar"] = np.linspace(0.0, 5.0, n), 0.0
    ts["ebar_x"], ts["ebar_y"] = 0.0, 0.0
    info = _info("ball", "deviation")
    fig = figures(ts, info)["path_xy.png"]
    try:
        ax = fig.axes[0]
        assert len(ax.patches) <= 2 and len(ax.collections) <= 4  # no patch per sample
        outline = [c for c in ax.collections if hasattr(c, "get_paths") and c.get_facecolor().size == 0]
        verts = np.vstack([p.vertices for c in outline for p in c.get_paths() if len(p.vertices)])
        assert len(verts) > 50
        px = np.clip(verts[:, 0], 0.0, 5.0)
        dist = np.hypot(verts[:, 0] - px, verts[:, 1])  # distance to the segment
        step = (5.0 + 3.2 * 0.05) / 700 + 1e-9  # the grid's cell (usvx.io.plots._OUTLINE_CELLS)
        np.testing.assert_allclose(dist, 0.05, atol=max(step, 0.08 * 0.05) * 1.5)
    finally:
        plt.close(fig)


def test_solve_time_does_not_count_the_final_end_row():
    ts = _synthetic_run(n=60)
    ts["qp_status"] = ["ok"] * 59 + ["end"]
    fig = figures(ts, _info("ball", "deviation"))["solve_time.png"]
    try:
        assert "(0 of 59 steps not ok)" in fig._suptitle.get_text()
        assert len(fig.axes[0].get_lines()[0].get_ydata()) == 59
    finally:
        plt.close(fig)


def test_disturbance_norm_only_for_a_ball_tube_and_labelled_as_mixed_units():
    try:
        box = figures(_synthetic_run(), _info("box", "deviation"))["disturbance.png"]
        assert len(box.axes) == 3  # per axis only: the box bound is per axis
        ball = figures(_synthetic_run(), _info("ball", "deviation"))["disturbance.png"]
        assert len(ball.axes) == 4 and "mixed" in ball.axes[3].get_ylabel()
        assert [ax.get_ylabel() for ax in ball.axes[:3]] == [r"$w_{x}$ [m/s]", r"$w_{y}$ [m/s]", r"$w_{\psi}$ [rad/s]"]
    finally:
        plt.close("all")


# ------------------------------------------------------------------ the scenario fields the force and pose figures read
import yaml  # noqa: E402

from usvx.errors import InputError  # noqa: E402
from usvx.io.metrics import _plant_info  # noqa: E402
from usvx.spec.scenario import load_scenario  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_the_shipped_force_driven_scenarios_name_their_realised_force_and_true_pose(monkeypatch):
    monkeypatch.setenv("USVX_DP_SHIP", "/nonexistent")  # the fields only: nothing is loaded
    sc, _ = load_scenario(ROOT / "scenarios" / "dp_ship_hold.yaml")
    info = _plant_info(sc.plant)
    assert info["realised_force_columns"] == ["fmu_ThMPC.Fxg", "fmu_ThMPC.Fyg", "fmu_ThMPC.Mzg"]
    assert info["true_pose_columns"] == ["fmu_OSOM.q[1]", "fmu_OSOM.q[2]", "fmu_OSOM.q[3]"]
    assert info["force_max"] == [1.0e6, 8.0e5, 5.0e7] and info["force_frame"] == "earth"
    sc, _ = load_scenario(ROOT / "scenarios" / "cosim_vessel_forces.yaml")
    assert _plant_info(sc.plant)["realised_force_columns"] == ["fmu_tau_X", "fmu_tau_Y", "fmu_tau_N"]
    sc, _ = load_scenario(ROOT / "scenarios" / "paper.yaml")
    assert _plant_info(sc.plant) == {}


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["plant"].update(true_pose={"x": "OSOM.q[1]", "y": "OSOM.q[2]"}),
     "plant.true_pose: must map psi as well"),
    (lambda d: d["plant"].update(true_pose={"x": "OSOM.q[1]", "y": "OSOM.q[2]", "psi": "OSOM.psi"}),
     "plant.true_pose: 'OSOM.psi' must also be in plant.extra_outputs (to be logged)"),
    (lambda d: d["plant"]["velocity_loop"].update(realised_forces={"X": "ThMPC.Fxg", "Y": "nope", "N": "ThMPC.Mzg"}),
     "plant.velocity_loop.realised_forces: 'nope' must also be in plant.extra_outputs (to be logged)"),
])
def test_true_pose_and_realised_forces_must_be_complete_and_logged(tmp_path, monkeypatch, edit, message):
    monkeypatch.setenv("USVX_DP_SHIP", "/nonexistent")
    data = yaml.safe_load((ROOT / "scenarios" / "dp_ship_hold.yaml").read_text())
    data["plant"]["structure"] = str(ROOT / "fmu" / "dp_ship" / "OspSystemStructure.xml")
    edit(data)
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(InputError) as err:
        load_scenario(path)
    assert message in str(err.value) and str(err.value).startswith(f"{path}:")
