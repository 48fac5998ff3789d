"""The `usvx` command line: run, validate, schema, bench.

Exit codes: 0 success, 1 a run that failed, 2 bad input (nothing is run).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from .loader import InputError, LineMap, load_yaml, validate as validate_model
from .scenario import Scenario

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Tube MPC experiments for unmanned surface vessels.")


def _fail(message: str, code: int = 2):
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def load_scenario(path: Path) -> tuple[Scenario, LineMap]:
    data, lines = load_yaml(path)
    return validate_model(path, Scenario, data, lines), lines


def _design_message(path: Path, lines: LineMap, err) -> str:
    loc = tuple(err.field.split("."))
    line = lines.line(loc)
    where = f"{path}:{line}" if line else str(path)
    return f"{where}: {err.field}: {err}"


def _build(path: Path, solver: Optional[str] = None):
    """Load, validate and build; exit 2 with a short message on any bad input."""
    from . import experiment

    try:
        sc, lines = load_scenario(path)
        exp = experiment.build(sc, solver)
        experiment.first_step(exp)
    except InputError as err:
        _fail(str(err))
    except experiment.DesignError as err:
        _fail(_design_message(path, lines, err))
    return exp


def _warnings(exp) -> list[str]:
    return [f"warning: terminal condition {c.name} fails ({c.detail}; worst {c.worst:.4g})"
            for c in exp.checks if not c.holds]


@app.command()
def validate(file: Path = typer.Argument(..., help="Scenario YAML file.")):
    """Check a scenario: schema, consistency (tube, terminal set, first QP) and terminal conditions 20-22."""
    exp = _build(file)
    for w in _warnings(exp):
        typer.echo(w, err=True)
    t = exp.tube
    typer.echo(f"{file}: ok ({exp.scenario.name}: {exp.n_steps} steps, {t.shape} tube half-widths "
               f"{[round(float(h), 4) for h in t.halfwidth]}, w bound {t.source})")


@app.command()
def schema():
    """Print the JSON Schema of scenario files."""
    typer.echo(json.dumps(Scenario.model_json_schema(), indent=2))


def _summary(m: dict) -> str:
    def f(v):
        return ", ".join(f"{x:.4g}" for x in v) if isinstance(v, list) else (f"{v:.4g}" if isinstance(v, float) else str(v))

    rows = [
        ("rms error [x, y, psi]", f(m["rms_error"])),
        ("max |error| [x, y, psi]", f(m["max_abs_error"])),
        ("IAE", f(m["iae"])),
        ("constraint violations", f"{m['constraint_violations']} (max {m['max_constraint_violation']:.3g})"),
        ("tube", f"{m['tube_size']['shape']}, half-widths {f(m['tube_size']['halfwidth'])}"),
        ("tube max ratio", f(m["tube_max_ratio"])),
        ("w seen / bound", f"{m['w_norm_max_seen']:.4g} (norm) / {f(m['tube_size']['w_bound'])}"
                           f"{'  EXCEEDED' if m['w_bound_exceeded'] else ''}"),
        ("infeasible steps", str(m["infeasible_steps"])),
        ("solve time us (median, p95, max)", f([m["solve_time_us"][k] for k in ("median", "p95", "max")])),
        ("wall time s", f(m["wall_time_s"])),
    ]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


@app.command()
def run(
    file: Path = typer.Argument(..., help="Scenario YAML file."),
    out: Optional[str] = typer.Option(None, "--out", help="Output folder (default: the scenario's output.dir)."),
    csv: bool = typer.Option(False, "--csv", help="Also write timeseries.csv."),
    plots: Optional[bool] = typer.Option(None, "--plots/--no-plots", help="Draw the figures (default: output.plots)."),
    solver: Optional[str] = typer.Option(None, "--solver", help="Override mpc.qp_solver."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No summary on the terminal."),
):
    """Run one experiment and write timeseries, metrics, the resolved scenario and plots."""
    from . import experiment, metrics as metrics_mod, outputs

    if solver is not None and solver not in ("daqp", "hpipm", "osqp", "qpoases"):
        _fail(f"--solver: {solver!r} is not one of daqp, hpipm, osqp, qpoases")
    exp = _build(file, solver)
    sc = exp.scenario
    for w in ([] if quiet else _warnings(exp)):
        typer.echo(w, err=True)
    dest = outputs.output_dir(sc, out)
    try:
        outputs.write_scenario(dest, sc)
    except OSError as err:
        _fail(f"--out: cannot write to {dest}: {err.strerror}")
    res = experiment.run(exp)
    m = metrics_mod.compute(exp, res)
    outputs.write_timeseries(dest, res.timeseries, csv or sc.output.csv)
    outputs.write_metrics(dest, m)
    if plots if plots is not None else sc.output.plots:
        from .plots import write_plots

        write_plots(res.timeseries, metrics_mod.plot_info(exp), dest / "plots")
    if not quiet:
        typer.echo(f"{sc.name}: {m['steps']} steps, controller {sc.controller.kind} -> {dest}")
        typer.echo(_summary(m))
    if res.error:
        typer.echo(f"error: the run stopped early: {res.error} (partial results in {dest})", err=True)
        raise typer.Exit(1)


@app.command()
def bench(
    file: Path = typer.Argument(Path("scenarios/paper.yaml"), help="Scenario to time."),
    horizons: str = typer.Option("10,20,40,80", help="Comma-separated horizons."),
    solvers: str = typer.Option("daqp,hpipm", help="Comma-separated QP solvers."),
):
    """Print the controller time per step (linearization, tightening and QP) by horizon and solver."""
    from .bench import bench_controller

    try:
        sc, _ = load_scenario(file)
        hs = [int(h) for h in horizons.split(",")]
    except InputError as err:
        _fail(str(err))
    except ValueError:
        _fail(f"--horizons: expected integers separated by commas, got {horizons!r}")
    typer.echo(f"{'solver':<8} {'N':>4} {'median us':>10} {'p95 us':>10} {'steps':>6} {'ok':>5}")
    for s in solvers.split(","):
        for h in hs:
            r = bench_controller(sc, h, s.strip())
            typer.echo(f"{s:<8} {h:>4} {r['median_us']:>10.1f} {r['p95_us']:>10.1f} {r['steps']:>6} {r['ok']:>5}")


def main():  # pragma: no cover
    sys.exit(app())
