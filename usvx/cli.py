"""The `usvx` command line: parse, call, print, exit (the method it runs: docs/method.md).

Commands: run, validate, schema, bench, sweep, report, runs, compare, export-fmu, export-controller,
export-system, inspect, identify, calibrate.
Exit codes: 0 success, 1 a run (or a sweep point) that failed, 2 bad input (nothing is run),
130 interrupted by Ctrl-C, 143 by SIGTERM, 129 by SIGHUP (a run keeps its partial results, a sweep
its finished points). Every error goes through one handler (`_handled`): a line, no traceback.
"""
from __future__ import annotations

import contextlib
import functools
import json
from inspect import cleandoc as inspect_cleandoc
import os
import re
import sys
from pathlib import Path
from typing import Optional

import typer

from .errors import STOP_EXIT, FieldError, InputError, Problems, UsvxError, stop_exit_code, stop_on_signals
from .io import progress, provenance
from .io.atomic import LockedError, atomic_write_text

# The schema (pydantic, numpy, yaml) and everything heavier (casadi, scipy, pandas, matplotlib, dask,
# fmpy, libcosimpy) are imported by the commands that use them, so `usvx --help` starts fast.


_SOURCE: dict = {}  # the scenario file this command read, and its LineMap: FieldErrors are located in it


def load_scenario(path, sets: list[str] | None = None):
    """usvx.spec.scenario.load_scenario, imported on first use, with the --set overrides `sets`
    applied; the file (and the overrides) are remembered for messages."""
    from .io.overrides import editor, parse  # lazy: yaml
    from .spec.scenario import load_scenario as load  # lazy: pydantic and numpy

    edit, origin = editor(parse(sets))
    try:
        sc, lines = load(path, edit, origin)
    except InputError:
        _not_a_sweep(path)  # a sweep file: one line saying which command reads it
        raise
    _SOURCE.update(path=path, lines=lines, origin=origin)
    return sc, lines


_SET_HELP = ("Override a scenario field, e.g. --set mpc.horizon=30 or --set gains.Lambda=[-0.3,-0.3,-0.3] (a YAML "
             "value; list items by index: command.waypoints.0.x=1); checked as the file is; repeatable.")


def load_yaml(path):
    """usvx.spec.loader.load_yaml, imported on first use."""
    from .spec.loader import load_yaml as load  # lazy: yaml

    return load(path)


class _Group(typer.core.TyperGroup):
    """usvx's command group: it records the command line it is given, for the outputs' provenance,
    and gives the help its words (_tidy_help)."""

    def parse_args(self, ctx, args):
        _PROCESS["argv"] = ["usvx", *args]
        return super().parse_args(ctx, args)

    def get_command(self, ctx, cmd_name):
        cmd = super().get_command(ctx, cmd_name)
        if cmd is not None:
            _tidy_help(cmd, ctx)
        return cmd

    def get_params(self, ctx):
        params = super().get_params(ctx)
        _tidy_params(params, ctx)
        return params


_METAVARS = {"str": "TEXT", "int": "N", "int range": "N", "float": "X", "float range": "X", "path": "PATH", "bool": ""}  # typer's type names -> the help's


def _tidy_params(params, ctx) -> None:
    """Metavars in the help: none for a flag, FILE for an argument `file`, N / X / PATH / TEXT for values."""
    for p in params:
        if getattr(p, "_usvx_tidy", False) or not hasattr(p, "display_type"):
            continue
        p._usvx_tidy = True
        if isinstance(p, typer.core.TyperArgument):  # FILE in the usage line (typer's {FILE}), no type column
            p.metavar = name = p.metavar or p.name.upper()
            shown = name if p.required else f"[{name}]"
            p._usage_display_name = lambda shown=shown, p=p: shown + ("..." if p.nargs != 1 else "")
            p.display_type_rich = lambda ctx: None
        elif p.metavar is None:
            label = p.display_type(ctx).strip("<>")
            p.metavar = "" if getattr(p, "is_flag", False) else _METAVARS.get(label, label.upper())


def _unwrap(text: str | None) -> str | None:
    """Docstring text without its hard line breaks: paragraphs (blank-line separated) as single lines."""
    if not text:
        return text
    paragraphs = re.split(r"\n\s*\n", inspect_cleandoc(text))
    return "\n\n".join(" ".join(line.strip() for line in p.splitlines()) for p in paragraphs)


def _tidy_help(cmd, ctx) -> None:
    """A command's help without hard line breaks, and its metavars tidied."""
    if getattr(cmd, "_usvx_tidy", False):
        return
    cmd._usvx_tidy = True
    cmd.help = _unwrap(cmd.help)
    plain = cmd.get_params

    def get_params(ctx, plain=plain):  # the command's own and its --help option
        params = plain(ctx)
        _tidy_params(params, ctx)
        return params

    cmd.get_params = get_params


app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, cls=_Group,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Tube MPC experiments for unmanned surface vessels.")
_PROCESS = {"debug": False, "console": False, "argv": []}  # --debug given; run as the console script (main); argv


def _version(value: bool):
    if value:
        from importlib.metadata import version

        typer.echo(f"usvx {version('usvx')}")
        raise typer.Exit()


@app.callback()
def _options(
    debug: bool = typer.Option(False, "--debug", help="On an error, also print the traceback with its chained "
                               "causes (or set USVX_DEBUG=1)."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
):
    """Tube MPC experiments for unmanned surface vessels."""
    _PROCESS["debug"] = debug


def _debugging() -> bool:
    return _PROCESS["debug"] or os.environ.get("USVX_DEBUG", "").strip().lower() not in ("", "0", "false", "no")


def _message(err: UsvxError) -> str:
    """The error's line: a FieldError located in the scenario file this command read; an error about
    that file as a whole (about_file) prefixed with its name; Problems one such line each, by line."""
    if isinstance(err, Problems):
        errors = sorted(err.errors, key=_line_of) if _SOURCE else err.errors
        return "\nerror: ".join(dict.fromkeys(_message(e) for e in errors))
    if isinstance(err, FieldError):
        if _SOURCE:
            return _design_message(_SOURCE["path"], _SOURCE["lines"], err)
        return f"{err.field}: {err}"
    if getattr(err, "about_file", False) and _SOURCE:
        return f"{_SOURCE['path']}: {err}"
    return str(err)


@contextlib.contextmanager
def _handled():
    """The one place that turns what a command raises into a line on stderr and an exit code: a
    UsvxError its own code, a stop signal 128 + its number, an OSError 2 (naming the file), anything
    else 1 as an internal error; a closed standard output ends quietly. --debug (USVX_DEBUG=1)
    prints the traceback with its chained causes first."""
    import click

    try:
        yield
    except (typer.Exit, typer.Abort, click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
        raise
    except BrokenPipeError:  # `usvx schema | head`: the reader is gone; nothing more to say to it
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise typer.Exit(141) from None
    except BaseException as err:
        if not isinstance(err, (Exception, KeyboardInterrupt)):
            raise  # SystemExit, GeneratorExit
        if _debugging():
            import traceback

            traceback.print_exception(err, file=sys.stderr)
        if isinstance(err, UsvxError):
            _fail(_message(err), err.exit_code)
        if isinstance(err, KeyboardInterrupt):
            _fail("interrupted; nothing was written", stop_exit_code(err))
        if isinstance(err, OSError):
            name = f"{err.filename}: " if err.filename else ""
            _fail(f"{name}{err.strerror or err}")
        if isinstance(err, ValueError) and "null byte" in str(err):  # a path with a NUL character
            _fail(f"a file name holds a NUL character ({err})")
        _fail(f"internal error: {type(err).__name__}: {err} (a bug in usvx: please report it, with the "
              "traceback that --debug or USVX_DEBUG=1 prints)", 1)


def main() -> None:
    """The console script: the app, and a Ctrl-C that lands before any command runs (while Python
    imports, or typer parses) ends quietly with 130 instead of a traceback."""
    _PROCESS["console"] = True
    try:
        app()
    except KeyboardInterrupt:
        sys.stderr.write("error: interrupted; nothing was written\n")
        raise SystemExit(130) from None


def command(name: str | None = None):
    """app.command, with every error handled by _handled."""
    def register(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            _SOURCE.clear()  # a file read by an earlier command in this process locates nothing of this one
            with _handled():
                provenance.set_command(_PROCESS["argv"])
                try:
                    return fn(*args, **kwargs)
                finally:
                    provenance.set_command([])  # what runs later in this process is not this command

        return app.command(name)(wrapper)

    return register


def _fail(message: str, code: int = 2):
    if code in STOP_EXIT.values() and _PROCESS["console"]:  # stopped, what was computed is safe and said:
        import signal  # a further Ctrl-C must not end the process by the signal (the console script only)

        signal.signal(signal.SIGINT, signal.SIG_IGN)
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _line_of(err: FieldError) -> int:
    """The line of the scenario file this command read that err's field is on, else 0 (not in the file)."""
    return _SOURCE["lines"].within(tuple(err.field.split("."))) or 0


def _design_message(path: Path, lines, err) -> str:
    loc = tuple(int(p) if p.isdigit() else p for p in err.field.split("."))
    given = _SOURCE["origin"](loc) if _SOURCE.get("origin") else None
    if given:
        return f"{given}: {err.field}: {err}"
    line = lines.within(tuple(err.field.split(".")))
    where = f"{path}:{line}" if line else str(path)
    return f"{where}: {err.field}: {err}"


def _build(path: Path, solver: Optional[str] = None, collect: bool = False, sets: list[str] | None = None):
    """Load, validate and build; exit 2 with a short message on any bad input (with `collect`, every
    problem the consistency checks find; the first QP is tried once they all pass)."""
    from . import experiment  # lazy: casadi

    exp = None
    try:
        sc, _ = load_scenario(path, sets)
        with progress.job(f"{sc.name}: building and checking"):
            exp = experiment.build(sc, solver, collect)
            experiment.first_step(exp)
    except BaseException as err:
        if exp is not None:
            exp.close()
        if isinstance(err, KeyboardInterrupt):
            _fail("interrupted before the run started; nothing was written", stop_exit_code(err))
        raise
    return exp


def _progress(quiet: bool) -> None:
    """Progress on the terminal for this command (usvx.io.progress), unless quiet or piped: also each
    first compile of a CasADi Function."""
    from .control import compiled  # lazy: casadi

    progress.enable(quiet)
    compiled.on_compile(lambda name: progress.job(f"compiling {name} (first use, then cached)"))


def _warnings(exp) -> list[str]:
    return [f"warning: terminal condition {c.name} fails ({c.detail}; worst {c.worst:.4g})"
            for c in exp.checks if not c.holds]


@command()
def validate(file: Path = typer.Argument(..., help="Scenario YAML file."),
             sets: Optional[list[str]] = typer.Option(None, "--set", metavar="FIELD=VALUE", help=_SET_HELP),
             quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on the terminal.")):
    """Check a scenario: schema, consistency (tube, terminal set, first QP) and terminal conditions 20-22.

    Every problem found is reported, one line each (FILE:LINE: field: message), as fmpy's validation
    does; the first MPC problem is tried once the other checks pass.
    """
    _progress(quiet)
    exp = _build(file, collect=True, sets=sets)
    exp.close()
    for w in _warnings(exp):
        typer.echo(w, err=True)
    t = exp.tube
    typer.echo(f"{file}: ok ({exp.scenario.name}: {exp.n_steps} steps, {t.shape} tube half-widths "
               f"{[round(float(h), 4) for h in t.halfwidth]}, w bound {t.source})")


@command()
def schema():
    """Print the JSON Schema of scenario files."""
    from .spec.scenario import Scenario  # lazy: pydantic and numpy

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
        (f"steady planar error (last {m['steady_window_s']:g} s)", f(m["steady_error_xy"])),
        ("w seen / bound", f"{m['w_norm_max_seen']:.4g} (norm) / {f(m['tube_size']['w_bound'])}"
                           f"{'  EXCEEDED' if m['w_bound_exceeded'] else ''}"),
        ("infeasible steps", str(m["infeasible_steps"])),
        ("solve time us (median, p95, max)", f([m["solve_time_us"][k] for k in ("median", "p95", "max")])),
        ("wall time s", f(m["wall_time_s"])),
    ]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


@command()
def run(
    file: Path = typer.Argument(..., help="Scenario YAML file."),
    out: Optional[str] = typer.Option(None, "--out", help="Output folder (default: the scenario's output.dir)."),
    csv: bool = typer.Option(False, "--csv", help="Also write timeseries.csv."),
    plots: Optional[bool] = typer.Option(None, "--plots/--no-plots", help="Draw the figures (default: output.plots)."),
    solver: Optional[str] = typer.Option(None, "--solver", help="Override mpc.qp_solver."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No summary on the terminal."),
    force: bool = typer.Option(False, "--force", help="Replace an output folder that is not a usvx run folder."),
    wait: bool = typer.Option(False, "--wait", help="If another usvx run is writing to the output folder, wait for "
                              "it to end (default: exit 2 naming its PID)."),
    sets: Optional[list[str]] = typer.Option(None, "--set", metavar="FIELD=VALUE", help=_SET_HELP),
    command_delay: Optional[str] = typer.Option(
        None, "--command-delay", metavar="none|one_step", help="Override plant.command_delay (plant.kind: system): "
        "one_step applies each command one communication step late, as a Jacobi master (libcosim, ecos) does."),
):
    """Run one experiment and write timeseries, metrics, the resolved scenario and plots.

    The outputs are written into a fresh folder next to the destination and put in place when they
    are completely written (the run successful, failed or interrupted), replacing an earlier run
    folder as a whole; if writing fails, the earlier folder stays as it was.
    """
    from .control.qp import CHOICES  # lazy: casadi
    from .io import outputs  # lazy: yaml

    if solver is not None and solver not in CHOICES:
        _fail(f"--solver: {solver!r} is not one of {', '.join(CHOICES)}")
    if command_delay is not None:  # the same as --set plant.command_delay=...
        sets = [*(sets or []), f"plant.command_delay={command_delay}"]
    stop_on_signals()
    _progress(quiet)
    exp = _build(file, solver, sets=sets)
    sc = exp.scenario
    for w in ([] if quiet else _warnings(exp)):
        typer.echo(w, err=True)
    if out is not None and not out.strip():
        exp.close()
        _fail("--out: an empty folder name; give a folder, or leave --out out to use output.dir")
    dest = outputs.output_dir(sc, out)
    if out is not None:
        where = "--out"
    elif _SOURCE.get("origin") and _SOURCE["origin"](("output", "dir")):
        where = _SOURCE["origin"](("output", "dir"))
    else:
        line = load_yaml(file)[1].line(("output", "dir"))
        where = f"{file}:{line}: output.dir" if line and line > 1 else f"{file}: output.dir"
    try:
        with outputs.run_lock(dest, wait=wait, on_wait=lambda msg: typer.echo(msg, err=True)):
            for line in outputs.tidy(dest):
                typer.echo(f"note: {line}", err=True)
            problem = outputs.check_destination(dest, force)
            if problem is not None:
                exp.close()
                _fail(f"{where}: {problem}")
            m, res = _run_into(exp, dest, where, csv or sc.output.csv,
                               plots if plots is not None else sc.output.plots)
    except LockedError as err:
        exp.close()
        _fail(f"{where}: {dest}: {err}")
    except OSError as err:  # the lock or the tidying: the destination's folder cannot be written
        exp.close()
        _fail(f"{where}: cannot write to {dest}: {err.strerror or err}")
    if not quiet:
        typer.echo(f"{sc.name}: {m['steps']} steps, controller {sc.controller.kind} -> {dest}")
        typer.echo(_summary(m))
        if plots if plots is not None else sc.output.plots:
            typer.echo(f"plots: {len(list((dest / 'plots').glob('*.png')))} written to {dest / 'plots'}")
    if res.error:
        typer.echo(f"error: the run stopped early: {res.error} (partial results in {dest})", err=True)
        raise typer.Exit(1)


def _run_into(exp, dest: Path, where: str, csv: bool, plots: bool):
    """The run proper, holding dest's lock: run and write, then the plots; exit 130 / 2 / 1 naming
    where the results are when a stop signal or a write failure ends it."""
    from .io.runner import NotSaved, run_and_write  # lazy: casadi, pandas

    dt, total = exp.problem.dt, exp.n_steps * exp.problem.dt
    try:
        with progress.job(f"{exp.scenario.name}: simulating", total=total, detail=f"t = 0 / {total:g} s") as bar:
            m, res = run_and_write(exp, dest, csv, lambda k: bar.update(k * dt, f"t = {k * dt:.4g} / {total:g} s"))
    except NotSaved as err:
        if err.kept is None:
            kept = "nothing was written"
        elif err.kept == dest:
            kept = f"the partial results are in {dest}"
        else:
            kept = f"{dest} is as it was; the partial results are in {err.kept}"
        if isinstance(err.cause, KeyboardInterrupt):
            _fail(f"stopped while writing the results; {kept}", stop_exit_code(err.cause))
        if isinstance(err.cause, OSError):
            _fail(f"{where}: cannot write to {dest}: {err.cause.strerror or err.cause}; {kept}")
        _fail(f"{type(err.cause).__name__}: {err.cause}; {kept}", 1)
    except KeyboardInterrupt as err:
        _fail(f"interrupted; the partial timeseries and metrics are in {dest}", stop_exit_code(err))
    if plots:
        from .io.plots import draw_plots  # lazy: matplotlib, only when plots are drawn

        try:
            draw_plots(exp, res, dest)
        except KeyboardInterrupt as err:
            _fail(f"interrupted while drawing the plots; the results are in {dest}", stop_exit_code(err))
        except OSError as err:
            _fail(f"{where}: cannot write the plots into {dest / 'plots'}: {err.strerror or err}; the results are in "
                  f"{dest}")
    from .io import report_html  # lazy: light, but only a finished run writes it

    try:
        report_html.write_run(dest)
    except OSError as err:
        _fail(f"{where}: cannot write {dest / report_html.REPORT}: {err.strerror or err}; the results are in {dest}")
    return m, res


@command()
def bench(
    file: Path = typer.Argument(Path("scenarios/paper.yaml"), help="Scenario to time."),
    horizons: str = typer.Option("10,20,40,80", help="Comma-separated horizons."),
    solvers: str = typer.Option("daqp,hpipm", help="Comma-separated QP solvers."),
    plant: Optional[Path] = typer.Option(None, "--plant", help="Instead: time the run of FILE against this "
                                         "scenario (e.g. the same with an FMU plant), median of 7 runs."),
    build_time: bool = typer.Option(False, "--build", help="Instead: the build time of FILE's pipeline (build "
                                    "and first-step check): cold (the first in this process) and warm (median of 7 "
                                    "later builds, each with the --vary field changed)."),
    whole: bool = typer.Option(False, "--whole", help="Instead: in-process build + run time of FILE, median of 7 "
                               "(after a first one)."),
    sweep_points: Optional[int] = typer.Option(None, "--sweep", help="Instead: run N points of FILE, the --vary "
                                               "field varied, through the sweep machinery; print points per second."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Local worker processes for --sweep (default: cores)."),
    vary: Optional[str] = typer.Option(None, "--vary", help="Dotted field that --build and --sweep vary (default: "
                                       "the scenario's first seed field, else tube.w_max)."),
):
    """Print the controller time per step (linearization, tightening and QP) by horizon and solver.

    With --build, --whole and/or --sweep N: those figures instead, for FILE as written (its own horizon and solver)."""
    import os

    from .control.qp import CHOICES  # lazy: casadi
    from .studies.bench import bench_controller, bench_run  # lazy: casadi, scipy

    modes = [m for m, on in (("--build", build_time), ("--whole", whole), ("--sweep", sweep_points is not None)) if on]
    if plant is not None and modes:
        _fail(f"--plant cannot be combined with {', '.join(modes)}")
    if sweep_points is not None and not 1 <= sweep_points <= 100_000:
        _fail(f"--sweep: the number of points must be between 1 and 100000, got {sweep_points}")
    if workers is not None and workers < 1:
        _fail(f"--workers: expected a number of processes >= 1, got {workers}")
    if workers is not None and sweep_points is None:
        _fail("--workers: only used with --sweep N")
    if vary is not None and not (build_time or sweep_points is not None):
        _fail("--vary: only used with --build or --sweep N")
    try:
        hs = [int(h) for h in horizons.split(",")]
    except ValueError:
        _fail(f"--horizons: expected integers separated by commas, got {horizons!r}")
    other = load_scenario(plant)[0] if plant else None
    sc, lines = load_scenario(file)  # the last read: its FieldErrors are located in it
    if any(not 1 <= h <= 400 for h in hs):
        _fail(f"--horizons: each horizon must be between 1 and 400, got {horizons!r}")
    bad = [s_ for s_ in solvers.split(",") if s_.strip() not in CHOICES]
    if bad:
        _fail(f"--solvers: {', '.join(bad)} not among {', '.join(CHOICES)}")
    if modes:
        _bench_modes(file, sc, lines, build_time, whole, sweep_points, workers or os.cpu_count() or 1, vary)
        return
    if other is not None:
        try:
            a, b = bench_run(sc), bench_run(other)
        except FieldError as err:
            _fail(f"{err.field}: {err}")
        typer.echo(f"{'scenario':<28} {'plant':<8} {'run median s':>12} {'min s':>8} {'per step us':>12}")
        for s_, r in ((sc, a), (other, b)):
            typer.echo(f"{s_.name:<28} {s_.plant.kind:<8} {r['median_s']:>12.4f} {r['min_s']:>8.4f} "
                       f"{1e6 * r['median_s'] / r['steps']:>12.1f}")
        typer.echo(f"ratio {b['median_s'] / a['median_s']:.2f}; overhead per sample "
                   f"{1e6 * (b['median_s'] - a['median_s']) / a['steps']:.1f} us")
        return
    typer.echo(f"{'solver':<8} {'N':>4} {'median us':>10} {'p95 us':>10} {'steps':>6} {'ok':>5} "
               f"{'solved':>6} {'solved median us':>17}")
    for s in solvers.split(","):
        for h in hs:
            try:
                r = bench_controller(sc, h, s.strip())
            except FieldError as err:
                _fail(f"{file}: horizon {h}: {err.field}: {err}")
            typer.echo(f"{s:<8} {h:>4} {r['median_us']:>10.1f} {r['p95_us']:>10.1f} {r['steps']:>6} {r['ok']:>5} "
                       f"{r['solved']:>6} {r['solved_median_us']:>17.1f}")
    typer.echo("solved: the steps that ran the QP solver; the others found x = 0 feasible (then the solution)")


def _bench_modes(file, sc, lines, build_time, whole, n_sweep, workers, vary):
    """`usvx bench --build / --whole / --sweep N`: one table each, in that order (the build first, so
    its cold figure is the process's first build)."""
    from .studies import bench as b  # lazy: casadi, scipy

    w = max(8, len(sc.name))
    field = b.vary_field(sc, vary) if (build_time or n_sweep is not None) else None
    if build_time:
        r = b.bench_build(sc, field, path=str(file))
        typer.echo(f"{'build':<{w}} {'cold s':>8} {'warm s':>8} {'warm min s':>10} {'warm builds':>11}  varied")
        typer.echo(f"{sc.name:<{w}} {r['cold_s']:>8.4f} {r['warm_s']:>8.4f} {r['warm_min_s']:>10.4f} "
                   f"{r['warm_builds']:>11}  {field}")
    if whole:
        r = b.bench_whole(sc)
        typer.echo(f"{'whole':<{w}} {'first s':>8} {'median s':>8} {'min s':>8} {'build s':>8} {'run s':>8} "
                   f"{'repeats':>7} {'steps':>6}")
        typer.echo(f"{sc.name:<{w}} {r['first_s']:>8.4f} {r['median_s']:>8.4f} {r['min_s']:>8.4f} "
                   f"{r['build_median_s']:>8.4f} {r['run_median_s']:>8.4f} {r['repeats']:>7} {r['steps']:>6}")
    if n_sweep is not None:
        r = b.bench_sweep(sc, field, n_sweep, workers, str(file))
        typer.echo(f"{'sweep':<{w}} {'points':>6} {'workers':>7} {'wall s':>8} {'points/s':>8} {'point s':>8} "
                   f"{'failed':>6}  varied")
        typer.echo(f"{sc.name:<{w}} {r['points']:>6} {r['workers']:>7} {r['wall_s']:>8.3f} {r['points_per_s']:>8.2f} "
                   f"{r['point_median_s']:>8.3f} {r['failed']:>6}  {field}")
        bad = [x for x in r["results"] if x["status"] != "ok"]
        if bad:
            _fail(f"{len(bad)} of {r['points']} points failed: {bad[0]['error']}", 1)


@command()
def sweep(
    file: Path = typer.Argument(..., help="Sweep YAML file."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: runs/sweeps/<name>)."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Local worker processes (default: cores)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Address of a Dask scheduler, e.g. tcp://127.0.0.1:8786."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List the points and stop."),
    keep_runs: bool = typer.Option(False, "--keep-runs", help="Keep every point's timeseries in OUT/runs/<id>/."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Rerun points that failed in an earlier run."),
    sort_by: Optional[str] = typer.Option(None, "--sort-by", help="Metric the table ranks by (default: the file's sort_by)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar and no table."),
    max_points: int = typer.Option(100_000, "--max-points", min=1, help="Refuse a grid with more points than this "
                                   "(checked before anything is expanded)."),
    wait_lock: bool = typer.Option(False, "--wait", help="If another sweep is writing to OUT, wait for it to end "
                                   "(default: exit 2 naming its PID)."),
):
    """Run a parameter grid or Monte-Carlo sweep; resumable: finished points are never recomputed."""
    from .sweep import grid  # lazy: dask, pandas
    from .sweep.store import LockedError, Store  # lazy: dask, pandas

    if scheduler is not None and not _DASK_ADDRESS.match(scheduler):
        _fail(f"--scheduler: {scheduler!r} is not the address of a Dask scheduler (e.g. tcp://127.0.0.1:8786)")
    stop_on_signals()
    try:
        sw, points = grid.load(file, max_points=max_points)
    except InputError:
        _not_a_scenario(file)  # a scenario file: one line saying which command runs it
        raise
    _check_sort_by(file, sort_by, sw)
    if dry_run:
        for p in points:
            typer.echo(f"{p.index:>5}  {p.id}  {p.label()}")
        typer.echo(f"{len(points)} points")
        return
    if out is None:
        root = Path("runs") / "sweeps"
        dest = root / sw.name
        if dest.parent != root or dest.name in ("", ".", ".."):  # the schema's name pattern ensures it
            _fail(f"{file}: name: {sw.name!r} would put the output outside {root}")
    else:
        dest = out
    store = Store(dest)
    try:
        with store.lock(wait=wait_lock, on_wait=lambda msg: typer.echo(msg, err=True)):
            _sweep_locked(file, sw, points, dest, store, workers, scheduler, keep_runs, retry_failed, sort_by, quiet)
    except LockedError as err:  # another sweep is writing to OUT
        _fail(str(err))
    except OSError as err:
        _fail(f"{'--out' if out is not None else f'{file}: name'}: cannot write to {dest}: {err.strerror or err}")
    except KeyboardInterrupt as err:  # outside the run itself (which reports what it saved): waiting for the lock
        _fail(f"interrupted (the finished points are kept in {dest})", stop_exit_code(err))


def _file_kind(file: Path) -> tuple[str | None, dict]:
    """("scenario" or "sweep" or None, data) of a YAML file by its top-level keys: a sweep names a base
    scenario; a scenario has none but only scenario sections."""
    from .spec.scenario import Scenario  # lazy: pydantic and numpy
    from .spec.sweep import SweepFile  # lazy: pydantic

    data = load_yaml(file)[0]
    keys = set(data)
    if "base" in keys and keys <= set(SweepFile.model_fields) and not keys <= set(Scenario.model_fields):
        return "sweep", data
    if "base" not in keys and keys <= set(Scenario.model_fields) and keys - set(SweepFile.model_fields):
        return "scenario", data
    return None, data


def _not_a_scenario(file: Path) -> None:
    if _file_kind(file)[0] == "scenario":
        _fail(f"{file}: a scenario file, not a sweep (it names no base scenario); run it with `usvx run {file}`")


def _not_a_sweep(file: Path) -> None:
    if _file_kind(file)[0] == "sweep":
        _fail(f"{file}: a sweep file, not a scenario (it names a base scenario); run it with `usvx sweep {file}`")


def _unknown(what: str, name: str, known, where: str = "") -> str:
    """'no WHAT 'name' [where]; did you mean 'x'?' (the closest known name, if one is close)."""
    from .spec.loader import did_you_mean  # lazy: pydantic

    return f"no {what} {name!r}{where}{did_you_mean(name, known)}"


def _check_sort_by(file: Path, option: Optional[str], sw) -> None:
    """Exit 2 before any point runs if --sort-by or the file's sort_by names no summary column."""
    from .sweep.report import known_columns  # lazy: pandas

    known = known_columns(sw.axis_names())
    name = option if option is not None else sw.sort_by
    if name in known or name.startswith("terminal_conditions_"):
        return
    if option is not None:
        _fail(f"--sort-by: {_unknown('metric', name, known)}")
    line = load_yaml(file)[1].line(("sort_by",))
    _fail(f"{file}{f':{line}' if line and line > 1 else ''}: sort_by: {_unknown('metric', name, known)}")


_DASK_ADDRESS = re.compile(r"^((tcp|tls|ws|wss|ucx|inproc)://)?\[?[A-Za-z0-9_.:-]+\]?(:\d{1,5})?$")


def _sweep_page(dest: Path, df) -> None:
    """OUT/report.html of a sweep (its manifest and summary, the plots there are)."""
    from .io import report_html  # lazy: light, but only sweeps and reports write it
    from .sweep.report import load_manifest  # lazy: pandas

    try:
        report_html.write_sweep(dest, load_manifest(dest / "sweep.json"), df)
    except OSError as err:
        _fail(f"cannot write {dest / report_html.REPORT}: {err.strerror or err}")


class StoreFailed(UsvxError):
    """A finished point could not be stored in OUT (its OSError is the cause)."""


def _sweep_locked(file, sw, points, dest, store, workers, scheduler, keep_runs, retry_failed, sort_by, quiet):
    """The sweep proper, while this process holds OUT's lock."""
    import os

    from .sweep import execute, report  # lazy: dask, pandas

    store.write_manifest(str(file), sw, points)
    done = store.done()
    warning = store.rejected_message()
    if warning:
        typer.echo(warning, err=True)
    keep = {pid for pid, rec in done.items() if rec["status"] == "ok" or not retry_failed}
    todo = [p for p in points if p.id not in keep]
    by_id = {p.id: p for p in points}
    if not quiet:
        typer.echo(f"{sw.name}: {len(points)} points, {len(points) - len(todo)} already done, {len(todo)} to run "
                   f"({'Dask at ' + scheduler if scheduler else f'{workers or os.cpu_count()} local workers'}) -> {dest}")
    axes = sw.axis_names()
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    failed = [0]
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} done"),
               TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn()]
    interrupted, refused, code = None, None, 0
    with Progress(*columns, disable=quiet, transient=False) as bar:
        task = bar.add_task(sw.name, total=len(todo), failed=0)

        def on_result(point, result):
            try:
                store.save(point, result)
            except OSError as err:  # OUT cannot take it: rerunning cannot help
                raise StoreFailed(err) from err
            failed[0] += result["status"] != "ok"
            bar.update(task, advance=1, failed=failed[0])

        tasks = execute.tasks_for(todo, keep_runs)
        try:
            if scheduler:
                execute.run_dask(tasks, scheduler, on_result)
            else:
                execute.run_local(tasks, workers or os.cpu_count() or 1, on_result)
        except KeyboardInterrupt as err:
            interrupted, code = "interrupted" if stop_exit_code(err) == 130 else f"stopped by {err}", stop_exit_code(err)
        except StoreFailed as err:
            cause = err.__cause__
            refused = (f"cannot write the results into {dest} ({cause.filename or dest}: {cause.strerror or cause}); "
                       f"the points finished before are saved there")
        except InputError as err:  # --scheduler: nothing answers there; rerunning as is cannot help
            refused = str(err)
        except UsvxError as err:  # a scheduler without workers: keep what finished
            interrupted, code = str(err), err.exit_code
        except Exception as err:  # a dead worker pool, a lost scheduler: keep what finished
            interrupted, code = f"{type(err).__name__}: {err}", 1
    # the current grid's index, values and seed (a stored record may come from an earlier grid)
    records = [{**rec, "index": by_id[pid].index, "values": by_id[pid].values, "seed": by_id[pid].seed,
                "repeat": by_id[pid].repeat} for pid, rec in store.done().items() if pid in by_id]
    df = report.summary_frame(records, axes)
    report.write_summary(dest, df)
    if refused is not None:
        _fail(f"{refused} ({len(records)} of {len(points)} points are saved in {dest})")
    if not quiet and len(df):
        typer.echo(report.table(df, axes, sort_by or sw.sort_by))
        if not interrupted:  # a stopped sweep ends now; `usvx report OUT` draws them
            typer.echo(report.plots(df, axes, dest / "plots").line())
    if not interrupted:
        _sweep_page(dest, df)
    if interrupted:
        _fail(f"the sweep stopped ({interrupted}); {len(records)} of {len(points)} points are saved in {dest}; run "
              "the same command again to finish it", code)
    n_failed = int((df.status != "ok").sum()) if len(df) else 0
    if n_failed:
        bad = [str(p) for p in df.loc[df.status != "ok", "point"]]
        typer.echo(f"error: {n_failed} of {len(points)} points failed (point{'s' if len(bad) > 1 else ''} "
                   f"{', '.join(bad[:20])}{' ...' if len(bad) > 20 else ''}); their errors: usvx report {dest}",
                   err=True)
        raise typer.Exit(1)


@command()
def calibrate(
    file: Path = typer.Argument(..., help="Scenario YAML file with a calibration section."),
    out: Path = typer.Option(..., "--out", help="The calibrated scenario file to write."),
    workers: int = typer.Option(1, "--workers", min=1, help="Runs in parallel (local processes)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on the terminal."),
):
    """Size the tube on the scenario's own plant: run its calibration runs, take the largest lumped w
    seen (w_tilde for offset_free) times the margin, and write the scenario with that tube.w_max
    (controller.model dynamic: the largest deviations from the plan, into dynamics.tube).

    The bound is empirical (it holds on the runs it came from): verify it with a Monte-Carlo sweep
    over other seeds.
    """
    from .studies.calibrate import calibrate as run_calibration  # lazy: casadi, scipy
    from .io.outputs import calibrated_text  # lazy: yaml

    _progress(quiet)
    exp = _build(file)  # every check of `usvx run` first: nothing runs on a bad scenario
    sc = exp.scenario
    exp.close()
    data, _lines = load_yaml(file)
    if out.is_dir():
        _fail(f"--out: {out} is a directory; give the calibrated scenario's file name")
    _check_out_file(out, file, sc)

    def said(k, r):
        if not quiet:
            seen = [float(f"{x:.6g}") for x in r.w_axes_seen]
            what = (f"dynamics.tube {r.w_max} -> max |deviation_i| seen {seen}" if sc.controller.model == "dynamic"
                    else f"tube.w_max {r.w_max} -> max |w_i| seen {seen}, max ||w|| {r.w_norm_seen:.6g}")
            typer.echo(f"round {k}: {what}, tube max ratio {r.tube_max_ratio:.4g}, {r.violations} violations"
                       + (f", {len(r.failed)} failed runs" if r.failed else ""))

    with progress.job(f"{sc.name}: calibrating") as bar:
        def run_done(k, done, total):  # the bar of round k: its runs
            bar.update(done, f"round {k}: {done}/{total} runs", total=total, refresh=True)

        cal = run_calibration(sc, data, file, workers, said, run_done)  # Ctrl-C: the handler says nothing was written
    if cal.rounds[-1].failed:
        _fail(f"{len(cal.rounds[-1].failed)} calibration run(s) failed, nothing was written: "
              + "; ".join(cal.rounds[-1].failed[:3]), 1)
    text = calibrated_text(data, file, out, cal, f"usvx calibrate {file.name}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, text)
    except OSError as err:
        _fail(f"--out: cannot write {out}: {err.strerror or err}")
    if not quiet:
        typer.echo(f"{cal.field} = {cal.w_max} ({cal.margin:g} x the largest {cal.signal} seen over {len(cal.runs)} "
                   f"runs) -> {out}" + ("" if cal.consistent else " (WARNING: not verified: no round stayed within it)"))


@command()
def identify(
    file: Path = typer.Argument(..., help="Scenario YAML file with plant.velocity_loop.identify."),
    out: Optional[Path] = typer.Option(None, "--out", help="YAML file for M and D (default: print them)."),
    diagonal: bool = typer.Option(False, "--diagonal", help="Fit diagonal M and D (default: full 3x3)."),
    strict: bool = typer.Option(False, "--strict", help="Exit 2, writing nothing, when the fit draws a warning."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on the terminal."),
):
    """Estimate the velocity loop's M and D from step responses of the plant (docs/method.md section 6.6):
    one experiment with zero force and one force step per body axis, each on a fresh plant; prints
    (or writes to --out) the M and D to paste into plant.velocity_loop, with the fit error."""
    from .studies.identify import IdentifyFailed, identify as run_identify, snippet  # lazy: casadi, scipy

    if out is not None and out.is_dir():
        _fail(f"--out: {out} is a directory; give the file name for M and D")
    if out is not None and not out.parent.is_dir():
        _fail(f"--out: the folder {out.parent} does not exist")
    sc, _ = load_scenario(file)
    if out is not None:
        _check_out_file(out, file, sc)
    _progress(quiet)
    names = ("zero force", "force step on x", "force step on y", "torque step on psi")
    try:
        with progress.job(f"{sc.name}: identifying", total=None) as bar:
            def step(i, k, n):
                bar.update(i * n + k, f"experiment {i + 1}/4 ({names[i]})", total=4 * n, refresh=k == 1)

            result = run_identify(sc, diagonal, step)
    except IdentifyFailed as err:
        _fail(f"{file}: {err}; nothing was written", 1)
    for w in result.warnings:
        typer.echo(f"warning: {w}", err=True)
    if strict and result.warnings:
        _fail(f"{file}: --strict: the fit drew {len(result.warnings)} warning(s); nothing was written")
    text = snippet(result, str(file))
    if out is None:
        typer.echo(text, nl=False)
        return
    try:
        atomic_write_text(out, text)
    except OSError as err:
        _fail(f"--out: cannot write {out}: {err.strerror or err}")
    typer.echo(f"M and D (fit error {', '.join(f'{e:.3g}' for e in result.fit.error)}) -> {out}")


@command()
def report(
    out: Path = typer.Argument(..., help="Output folder of a sweep."),
    sort_by: Optional[str] = typer.Option(None, "--sort-by", help="Metric the table ranks by."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Re-draw OUT/plots."),
    columns: Optional[str] = typer.Option(None, "--columns", help="Instead of the ranking: every point's values of "
                                          "these summary columns (comma-separated), as a Markdown table."),
):
    """Re-print the table and re-draw the plots of a finished sweep."""
    from .sweep import report as rep  # lazy: dask, pandas

    summary = out / "summary.parquet"
    meta, df = rep.load(out)
    if columns is not None:
        names = [c.strip() for c in columns.split(",") if c.strip()]
        missing = [c for c in names if c not in df.columns]
        if missing:
            _fail(f"--columns: {'; '.join(_unknown('column', c, df.columns, f' in {summary}') for c in missing)}")
        typer.echo(rep.markdown(df.sort_values("point")[names]))
        return
    if sort_by is not None and sort_by not in df.columns:
        _fail(f"--sort-by: {_unknown('column', sort_by, df.columns, f' in {summary}')}")
    bad_types = (TypeError, ValueError, KeyError, AttributeError)  # a summary's columns of the wrong types
    try:
        typer.echo(rep.table(df, meta["axes"], sort_by or meta["sort_by"]))
        if plots:
            typer.echo(rep.plots(df, meta["axes"], out / "plots").line())
        _sweep_page(out, df)
    except bad_types as err:
        _fail(f"{summary}: not a summary written by usvx sweep ({type(err).__name__}: {str(err)[:200]})")
    except OSError as err:
        _fail(f"{out / 'plots'}: cannot write the plots ({err.strerror or err})")


@command("runs")
def runs_cmd(folder: Path = typer.Argument(Path("runs"), help="Folder to look in (default: runs).")):
    """List the run and sweep folders at or below FOLDER with their key metrics and dates."""
    from .io import runs as found  # lazy: light, but only this command needs it

    if not folder.is_dir():
        _fail(f"{folder}: not a folder" if folder.exists() else f"{folder}: no such folder")
    typer.echo(found.listing(folder))


@command()
def compare(runs: list[Path] = typer.Argument(..., help="Run folders (two or more).")):
    """Print the key metrics and the provenance of run folders side by side."""
    from .io import runs as found  # lazy: light, but only this command needs it

    if len(runs) < 2:
        _fail("compare: give two or more run folders")
    typer.echo(found.compare(runs))


@command()
def inspect(fmu: Path = typer.Argument(..., help="FMU file.")):
    """Print an FMU's interfaces and variables (name, causality, type, unit, start) to write a plant mapping."""
    from .fmi.session import read  # lazy: fmpy
    from .fmi.variables import describe, interfaces  # lazy: fmpy

    try:
        md = read(fmu, field="FMU")  # FMI 1.0, 2.0 or 3.0
    except FieldError as err:  # the message names the file: no scenario field
        _fail(str(err))
    typer.echo(f"{fmu}: FMI {md.fmiVersion}, model {md.modelName!r}, interfaces: "
               f"{', '.join({'cs': 'Co-Simulation', 'me': 'Model Exchange'}[i] for i in interfaces(md)) or 'none'}")
    rows = describe(md)
    cols = ["name", "causality", "variability", "type", "unit", "start", "description"]
    cells = [cols] + [[str(r[c]) for c in cols] for r in rows]
    widths = [min(40, max(len(r[i]) for r in cells)) for i in range(len(cols))]
    for r in cells:
        typer.echo("  ".join(c[:40].ljust(w) for c, w in zip(r, widths)).rstrip())


def _check_out_file(out: Path, file: Path, sc=None, fmu: bool = False) -> None:
    """Exit 2 if --out would replace one of the command's inputs (the scenario file, its plant's
    files) or, for an FMU (fmu), an existing file that is not one (not a zip archive)."""
    import zipfile

    if out.parent.exists() and not out.parent.is_dir():
        _fail(f"--out: {out.parent} is a file, not a folder (nothing was written)")
    used = () if sc is None else (getattr(sc.plant, "fmu", None), getattr(sc.plant, "structure", None))
    inputs = [file] + [Path(p) for p in used if p]
    for p in inputs:
        try:
            same = out.exists() and p.exists() and out.samefile(p)
        except OSError:
            same = False
        if same:
            _fail(f"--out: {out} is {'the scenario file' if p == file else 'a file the scenario uses'}; "
                  "give another name (nothing was written)")
    if fmu and out.is_file() and not zipfile.is_zipfile(out):
        _fail(f"--out: {out} exists and is not an FMU (not a zip archive); remove it or give another name "
              "(nothing was written)")


def _check_fmi(fmi: int) -> None:
    if fmi not in (2, 3):
        _fail(f"--fmi: {fmi} is not an FMI version usvx exports (allowed: 2, 3)")


@command("export-fmu")
def export_fmu_cmd(
    file: Path = typer.Argument(..., help="Scenario YAML file (its vessel and disturbance model are exported)."),
    out: Path = typer.Option(..., "--out", help="FMU file to write, e.g. fmu/paper.fmu."),
    fmi: int = typer.Option(2, "--fmi", help="FMI version: 2 or 3."),
):
    """Export the plant (eq. 1 with the scenario's disturbance model as parameters) as a native FMU."""
    _check_fmi(fmi)
    from .export.plant import export_fmu  # lazy: casadi, fmpy, lxml

    sc, _ = load_scenario(file)
    _check_out_file(out, file, sc, fmu=True)
    path = export_fmu(sc, out, fmi_version=fmi)
    typer.echo(f"{path}: FMI {fmi}.0 FMU of {sc.name}'s plant")


def _export_build(file: Path):
    """Load, check and build a scenario for an export (no first-step check: the controller exports whatever
    it plans); exit 2 on bad input."""
    from . import experiment  # lazy: casadi
    from .export.controller import check_exportable  # lazy: casadi, fmpy, lxml

    sc, lines = load_scenario(file)
    check_exportable(sc)
    return experiment.build(sc), lines


@command("export-controller")
def export_controller_cmd(
    file: Path = typer.Argument(..., help="Scenario YAML file (its controller, reference and constraints are exported)."),
    out: Path = typer.Option(..., "--out", help="FMU file to write, e.g. build/paper_controller.fmu."),
    fmi: int = typer.Option(2, "--fmi", help="FMI version: 2 or 3."),
    reference: str = typer.Option("table", "--reference", help="table: the scenario's reference, tabulated up to "
                                  "simulation.duration; inputs: the command (x_com, y_com, psi_com) is an FMU input "
                                  "that the FMU filters itself, for any duration."),
):
    """Export the scenario's tube MPC as a native Co-Simulation FMU: pose in, velocity command out."""
    _check_fmi(fmi)
    if reference not in ("table", "inputs"):
        _fail(f"--reference: '{reference}' is not allowed (allowed: table, inputs)")
    from .export.controller import export_controller  # lazy: casadi, fmpy, lxml

    exp, _ = _export_build(file)
    try:
        _check_out_file(out, file, exp.scenario, fmu=True)
        path = export_controller(exp, out, fmi_version=fmi, reference=reference)
    finally:
        exp.close()
    typer.echo(f"{path}: FMI {fmi}.0 Co-Simulation FMU of {exp.scenario.name}'s {exp.scenario.controller.kind} "
               f"controller (N = {exp.problem.horizon}, dt = {exp.problem.dt:g} s, "
               + ("the command as inputs x_com, y_com, psi_com, any duration)" if reference == "inputs" else
                  f"reference to t = {exp.scenario.simulation.duration:g} s)"))


@command("export-system")
def export_system_cmd(
    file: Path = typer.Argument(..., help="Scenario YAML file (plant.kind builtin, fmu or system)."),
    out: Path = typer.Option(..., "--out", help="Folder to write the FMUs, OspSystemStructure.xml and system.ssp into."),
):
    """Export the closed loop (controller FMU, plant FMU, OspSystemStructure.xml, system.ssp) for other masters."""
    from .export.system import export_system  # lazy: casadi, fmpy, lxml

    if out.exists() and not out.is_dir():
        _fail(f"--out: {out} exists and is not a folder")
    exp, _ = _export_build(file)
    try:
        paths = export_system(exp, out)
    finally:
        exp.close()
    for key in ("controller", "model_description", "plant", "structure", "ssp"):
        if paths[key] is not None:
            typer.echo(f"{paths[key]}")
    step = exp.scenario.mpc.dt / exp.scenario.simulation.substeps
    if paths["ssp"] is not None and paths["plant"] is not None:  # a system's SSP: run by libcosim (tested), not ecos
        typer.echo(f"run it with ecos (the program in the ecospy wheel, copied out and made executable: README "
                   f"\"The controller as an FMU\"): ecos simulate --path {paths['ssp']} --stepSize {step:g} --stopTime "
                   f"{exp.scenario.simulation.duration:g} -l warn")
    typer.echo(f"run it with libcosimpy: CosimExecution.from_osp_config_file('{paths['structure']}')")
