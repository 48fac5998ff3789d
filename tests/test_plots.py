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


@pytest.mark.parametrize("bounds_on", ["deviation", "absolute"])
@pytest.mark.parametrize("shape", ["ball", "box"])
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
