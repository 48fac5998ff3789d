"""`usvx identify`: step experiments on a force-driven plant and the fit of M and D (docs/method.md
section 6.6; the fit itself is usvx.control.identify).

Four experiments, each on a fresh plant built as `usvx run` builds it (make_plant with the scenario's
plant section, identify=True so that M and D may be missing): one with zero force, then one per body
axis with the force plant.velocity_loop.identify.amplitude on that axis and zero on the others, each
for identify.duration. The force is held over each communication step h of the plant (body frame;
with force_frame: earth rotated by the heading measured at the step's start), and the body velocity
(the mapped velocity outputs, through VelocityLoop.body_velocity) is sampled at every communication
point. The zero-force experiment fixes the bias b: with one constant force per experiment and no
other level, a constant b cannot be told apart from D (the steady states D nu_ss - b = tau give three
equations per axis for four unknowns), and the fit would be singular.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..control import identify as fit_mod
from ..control.velocity_loop import VelocityLoop
from ..errors import Failure, FieldError
from ..model.vessel import rotation
from ..spec.scenario import Scenario
from ..experiment.build import make_plant

FIELD = "plant.velocity_loop.identify"
AXES = ("X", "Y", "N")


class IdentifyFailed(Failure, RuntimeError):
    """The plant failed during a step experiment (str: the complete message)."""


@dataclass
class Identification:
    fit: fit_mod.Fit
    records: list  # StepRecord per experiment: zero force, then X, Y, N
    amplitude: np.ndarray
    duration: float
    h: float
    warnings: list  # what is doubtful about the fit (control.identify.judge): axis and what to do
    actuator: fit_mod.ActuatorFit | None = None  # with plant.velocity_loop.realised_forces: the lag and rate limit


def check(sc: Scenario):
    """The plant.velocity_loop.identify section, or FieldError naming what is missing."""
    if sc.plant.kind == "builtin":
        raise FieldError("plant.kind", "`usvx identify` needs a force-driven plant (plant.kind: fmu or system, with "
                         "plant.velocity_loop); the built-in plant takes velocities")
    vl = sc.plant.velocity_loop
    if vl is None:
        raise FieldError("plant.velocity_loop", "missing: `usvx identify` drives the plant's force inputs named in "
                         "plant.velocity_loop (forces, velocity, force_max, identify)")
    if vl.identify is None:
        raise FieldError(FIELD, "missing: give plant.velocity_loop.identify with amplitude [X, Y, N] (N, N, N m; "
                         "each > 0, within force_max) and duration (s) of the step experiments")
    amp = np.asarray(vl.identify.amplitude, float)
    fmax = np.asarray(vl.force_max, float)
    # in an earth force frame a body step on X or Y has earth components up to its amplitude on x and y
    limit = fmax if vl.force_frame == "body" else np.array([min(fmax[:2])] * 2 + [fmax[2]])
    if np.any(amp > limit):
        raise FieldError(f"{FIELD}.amplitude", f"the step amplitude {amp.tolist()} exceeds force_max "
                         f"{fmax.tolist()}{' (in the earth frame: min of its x, y limits)' if vl.force_frame == 'earth' else ''}"
                         ": the velocity loop could never apply it; lower the amplitude")
    return vl


def _experiment(plant, force: np.ndarray, duration: float, on_step=None, realised=None) -> fit_mod.StepRecord:
    """Hold the body force `force` over round(duration / h) communication steps of a fresh plant;
    on_step(k, n), if given, after each of its n steps. realised: the outputs {X, Y, N} of the force the
    actuators deliver (plant.velocity_loop.realised_forces, in the force frame), recorded in the body frame."""
    session, h = plant.session, plant.h
    loop = VelocityLoop(plant.loop)
    earth = plant.loop.force_frame == "earth"
    extra = [] if not realised else session.refs([realised[a] for a in AXES])
    out_refs = list(plant.output_refs) + list(plant.vel_refs) + list(extra)
    n = max(1, int(round(duration / h)))
    y = np.asarray(session.get_real(out_refs), float)
    t = np.zeros(n + 1)
    nu = np.zeros((n + 1, 3))
    got = np.zeros((n + 1, 3))

    def delivered(y):
        return rotation(y[2]).T @ y[6:9] if earth else y[6:9]

    nu[0] = loop.body_velocity(y[3:6], y[2])
    if extra:
        got[0] = delivered(y)
    for k in range(n):
        values = rotation(y[2]) @ force if earth else force
        try:
            y = np.asarray(session.advance(plant.input_refs, values, h, out_refs), float)
        except Exception as err:  # FmuError (isolated), fmpy's or libcosim's exceptions in-process
            raise IdentifyFailed(f"the plant failed in the step from t = {k * h:.6g} s to {(k + 1) * h:.6g} s of "
                                 f"the experiment with force {force.tolist()}: {type(err).__name__}: {err}") from None
        if not np.all(np.isfinite(y)):
            raise IdentifyFailed(f"the plant returned non-finite outputs {y.tolist()} at t = {(k + 1) * h:.6g} s of "
                                 f"the experiment with force {force.tolist()}")
        t[k + 1] = (k + 1) * h
        nu[k + 1] = loop.body_velocity(y[3:6], y[2])
        if extra:
            got[k + 1] = delivered(y)
        if on_step is not None:
            on_step(k + 1, n)
    return fit_mod.StepRecord(t, nu, np.tile(force, (n, 1)), got if extra else None)


def identify(sc: Scenario, diagonal: bool = False, on_step=None) -> Identification:
    """Run the four experiments and fit M, D and b. Raises FieldError on bad settings or a singular fit,
    IdentifyFailed when the plant fails mid-experiment. on_step(i, k, n), if given, after step k of
    the n of experiment i (0: zero force, 1-3: a step on x, y, psi)."""
    vl = check(sc)
    Lambda = np.asarray(sc.gains.Lambda, float)
    amp = np.asarray(vl.identify.amplitude, float)
    records, h = [], math.nan
    for i, axis in enumerate((None, 0, 1, 2)):
        force = np.zeros(3)
        if axis is not None:
            force[axis] = amp[axis]
        plant = make_plant(sc, Lambda, identify=True)
        try:
            h = plant.h
            step = None if on_step is None else (lambda k, n, i=i: on_step(i, k, n))
            records.append(_experiment(plant, force, float(vl.identify.duration), step, vl.realised_forces))
        finally:
            plant.close()
    fit = fit_mod.fit(records, diagonal=diagonal, field=FIELD)
    if np.any(np.diag(fit.M) <= 0):
        raise FieldError(FIELD, f"the fitted inertia has a diagonal {np.diag(fit.M).tolist()} that is not positive: "
                         "the step responses do not fit M nu_dot + D nu = tau + b (fit error per axis "
                         f"{fit.error.tolist()}); check the force and velocity mapping and their signs")
    warnings = fit_mod.judge(fit, float(vl.identify.max_fit_error), float(vl.identify.max_condition))
    actuator = fit_mod.fit_actuators(records) if vl.realised_forces else None
    return Identification(fit, records, amp, float(vl.identify.duration), float(h), warnings, actuator)


def _num(x: float) -> str:
    return f"{x:.6g}"


def _matrix(m: np.ndarray, indent: str) -> str:
    return "\n".join(f"{indent}- [{', '.join(_num(v) for v in row)}]" for row in m)


def snippet(result: Identification, source: str) -> str:
    """The YAML to paste into plant.velocity_loop: M and D, with where they came from and the fit error as
    comments."""
    f = result.fit
    structure = "diagonal" if f.diagonal else "full 3x3"
    err = ", ".join(f"{a} {e:.3g}" for a, e in zip(AXES, f.error))
    lines = [
        f"# from `usvx identify {source}`: step responses of the plant itself (docs/method.md section 6.6)",
        f"#   experiments: zero force, then one body force step per axis of [{', '.join(_num(a) for a in result.amplitude)}] "
        f"N, N, N m, {_num(result.duration)} s each, sampled every {_num(result.h)} s",
        f"#   fit: M nu_dot + D nu = tau + b, integrated form, least squares, {structure} M and D, "
        f"{f.samples} samples",
        f"#   fit error (RMS residual / RMS of int tau, per axis): {err}",
        f"#   condition number (scaled regressors): {f.condition:.3g}",
        f"#   bias b [N, N, N m]: [{', '.join(_num(v) for v in f.b)}]",
        *(f"#   WARNING: {w}" for w in result.warnings),
        "M:",
        _matrix(f.M, "  "),
        "D:",
        _matrix(f.D, "  "),
    ]
    a = result.actuator
    if a is not None:  # for controller.model: dynamic (the section dynamics, docs/method.md section 10.1)
        lines += [
            "# the actuator, from the realised forces of each axis's step (first-order lag with a rate limit, "
            "body frame; relative RMS residual " + ", ".join(f"{x} {e:.3g}" for x, e in zip(AXES, a.error)) + "):",
            f"# dynamics: {{actuator_lag: [{', '.join(_num(v) for v in a.T)}], "
            f"force_rate_max: [{', '.join(_num(v) for v in a.rate)}]}}",
            *(f"#   WARNING: the {x} step ({_num(amp)}) stayed below T force_rate_max: its rate limit was not reached, "
              f"{_num(r)} is the steepest change seen (a lower bound); raise the amplitude to measure it"
              for x, amp, r, ok in zip(AXES, result.amplitude, a.rate, a.rate_reached) if not ok),
        ]
    return "\n".join(lines) + "\n"
