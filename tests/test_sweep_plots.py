"""The sweep plots (usvx.sweep.report.figures / plots) on synthetic summaries: aggregated views whose
artists do not grow with the number of points, the controller-by-scenario chart of a two-axis sweep,
empirical CDFs for a Monte-Carlo sweep, axes that cannot be labelled skipped and said so, and labels
with units on every metric."""
from __future__ import annotations

import json
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from usvx.sweep import report  # noqa: E402

UNIT = re.compile(r"\[[^\]]+\]")


def _metrics(rng, n) -> dict:
    return {"rms_error_x": rng.lognormal(-3, 0.3, n), "rms_error_psi": rng.lognormal(-4, 0.3, n),
            "tube_max_ratio": rng.uniform(0.2, 1.2, n), "w_max_seen_x": rng.uniform(0.05, 0.1, n),
            "w_max_seen_psi": rng.uniform(0.01, 0.05, n), "constraint_violations": np.zeros(n, int),
            "solve_time_us_median": rng.lognormal(3, 0.2, n), "iae": rng.uniform(1, 2, n)}


def _monte_carlo(n, seed=0) -> pd.DataFrame:
    """A Monte-Carlo summary: one random initial pose (a vector, as JSON text) per seed."""
    rng = np.random.default_rng(seed)
    df = pd.DataFrame({"point": np.arange(n), "id": [f"{i:016x}" for i in range(n)],
                       "vessel.initial_pose": [json.dumps(list(v)) for v in rng.uniform(-0.05, 0.05, (n, 3))],
                       "seed": np.arange(n), "repeat": np.arange(n), "status": "ok", "error": None,
                       "wall_time_s": 0.1, **_metrics(rng, n)})
    df.loc[3, ["status", "error"]] = ["failed", "boom"]  # a failed point is left out of every plot
    df.loc[3, "tube_max_ratio"] = 99.0
    return df


BASES = ["paper.yaml", "circle_current.yaml", "lemniscate_current.yaml"]
KINDS = ["tube", "offset_free", "nominal", "nmpc", "feedback"]


def _comparison(rng=None) -> pd.DataFrame:
    """The controller comparison: every base scenario times every controller, one point each."""
    rng = rng or np.random.default_rng(1)
    n = len(BASES) * len(KINDS)
    return pd.DataFrame({"point": np.arange(n), "id": [f"{i:016x}" for i in range(n)],
                         "base": [b for b in BASES for _ in KINDS], "controller.kind": KINDS * len(BASES),
                         "seed": None, "repeat": None, "status": "ok", "error": None, **_metrics(rng, n)})


def _artists(fig) -> int:
    return sum(len(ax.get_children()) for ax in fig.axes)


def test_monte_carlo_draws_ecdfs_whose_artists_do_not_grow_with_the_points():
    small, skipped_small = report.figures(_monte_carlo(200), ["vessel.initial_pose"])
    big, skipped_big = report.figures(_monte_carlo(10_000), ["vessel.initial_pose"])
    try:
        assert set(small) == set(big) == {"montecarlo.png"}
        assert _artists(small["montecarlo.png"]) == _artists(big["montecarlo.png"])  # aggregated, not per point
        for skipped in (skipped_small, skipped_big):
            assert len(skipped) == 1 and skipped[0].startswith("by_vessel_initial_pose.png: each value of "
                                                               "vessel.initial_pose is one point's random draw")
    finally:
        plt.close("all")


def test_the_ecdf_is_the_fraction_of_finished_points_at_or_below_each_value():
    df = _monte_carlo(300)
    fig = report.figures(df, ["vessel.initial_pose"])[0]["montecarlo.png"]
    try:
        ok = df[df.status == "ok"]
        metrics = [m for m in report.PLOTTED if m in df.columns]
        assert [ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()] == [report.PLOTTED[m] for m in metrics]
        ax = fig.axes[metrics.index("tube_max_ratio")]
        line = ax.get_lines()[0]
        x, y = line.get_xdata(), line.get_ydata()
        # at every value v of the metric, the curve is #(values <= v) / #(finished points) (counted here)
        values = ok.tube_max_ratio.to_numpy()
        for v in values[:50]:
            k = np.searchsorted(x, v, side="right") - 1
            assert y[k] == pytest.approx(np.mean(values <= v))
        assert 99.0 not in x  # the failed point
        assert any(ln.get_label().startswith("tube edge") and list(ln.get_xdata()) == [1.0, 1.0]
                   for ln in ax.get_lines())
    finally:
        plt.close(fig)


def test_a_comparison_sweep_gets_one_controller_by_scenario_chart_of_the_cell_values():
    df = _comparison()
    figs, skipped = report.figures(df, ["base", "controller.kind"])
    try:
        assert list(figs) == ["by_base_and_controller_kind.png"]
        assert skipped == ["by_base.png, by_controller_kind.png: each would pool the other axis's values"]
        fig = figs["by_base_and_controller_kind.png"]
        metrics = [m for m in report.PLOTTED if m in df.columns]
        ax = fig.axes[metrics.index("rms_error_x")]
        heights = {}
        for container in ax.containers:
            if hasattr(container, "patches"):
                heights[container.get_label()] = [p.get_height() for p in container.patches]
        assert list(heights) == KINDS  # one bar series per controller, in the file's order
        table = df.pivot(index="base", columns="controller.kind", values="rms_error_x")  # a second computation
        for kind in KINDS:
            np.testing.assert_allclose(heights[kind], table.loc[BASES, kind].to_numpy())
        ticks = [t.get_text().replace("\n", "") for t in ax.get_xticklabels()]
        assert ticks == ["paper", "circle_current", "lemniscate_current"]  # whole names (wrapped), not cut
        legend = fig.legends[0]
        assert [t.get_text() for t in legend.get_texts()] == KINDS and legend.get_title().get_text() == "controller.kind"
    finally:
        plt.close("all")


def test_every_metric_panel_has_labels_and_the_metric_its_unit():
    figs = {}
    figs.update(report.figures(_monte_carlo(100), ["vessel.initial_pose"])[0])
    figs.update(report.figures(_comparison(), ["base", "controller.kind"])[0])
    single = _comparison()
    figs.update({f"single/{k}": v for k, v in report.figures(single, ["controller.kind"])[0].items()})
    numeric = _monte_carlo(100).assign(**{"disturbance.speed": np.linspace(0, 0.2, 100)})
    figs.update({f"numeric/{k}": v for k, v in report.figures(numeric, ["disturbance.speed"])[0].items()})
    try:
        assert {"single/by_controller_kind.png", "numeric/by_disturbance_speed.png"} <= set(figs)
        for name, fig in figs.items():
            panels = [ax for ax in fig.axes if ax.axison]
            assert panels, name
            for ax in panels:
                assert ax.get_xlabel() and ax.get_ylabel(), (name, ax.get_xlabel(), ax.get_ylabel())
                metric = ax.get_xlabel() if "montecarlo" in name else ax.get_ylabel()
                assert metric in report.PLOTTED.values() and UNIT.search(metric), (name, metric)
                if "montecarlo" in name:
                    assert ax.get_ylabel() == "fraction of points [-]"
    finally:
        plt.close("all")


def test_an_axis_with_more_values_than_can_be_labelled_is_skipped_and_said_so(tmp_path):
    df = _comparison()
    df = pd.concat([df] * 2, ignore_index=True)
    df["point"] = np.arange(len(df))
    df["gains.Lambda"] = [json.dumps([-0.1 * (i + 1)] * 3) for i in range(len(df))]  # 30 categories, one seed
    drawn = report.plots(df, ["gains.Lambda"], tmp_path / "plots")
    assert drawn.paths == [] and not list((tmp_path / "plots").iterdir())
    assert drawn.skipped == [f"by_gains_Lambda.png: gains.Lambda has 30 distinct values, more than "
                             f"{report.MAX_CATEGORIES} can be labelled"]
    assert drawn.line() == f"plots: 0 written to {tmp_path / 'plots'} (not drawn: {drawn.skipped[0]})"


def test_plots_writes_pngs_says_so_in_one_line_and_removes_stale_ones(tmp_path):
    out = tmp_path / "plots"
    out.mkdir()
    (out / "by_seed.png").write_bytes(b"old")  # an earlier drawing's figure
    (out / "mine.txt").write_text("keep")
    drawn = report.plots(_monte_carlo(50), ["vessel.initial_pose"], out)
    assert [p.name for p in drawn.paths] == ["montecarlo.png"]
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt", "montecarlo.png"]
    assert (out / "montecarlo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    line = drawn.line()
    assert "\n" not in line and line.startswith(f"plots: 1 written to {out} (not drawn: by_vessel_initial_pose.png")
    assert plt.get_fignums() == []
