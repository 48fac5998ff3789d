"""Export the controller of a scenario (docs/method.md section 7.2) as a native Co-Simulation FMU.

The FMU holds the tube MPC of the scenario, compiled: the QP's data function and DAQP (CasADi-generated C,
linked against the DAQP library of the casadi wheel, MIT licence packed in documentation/licenses), the
nominal propagation e_bar*(t) and the law of eq. 27 (CasADi-generated C), the receding-horizon logic and
the fallback of Theorem 1 (usvx/export/c/usvx_controller.c), and the scenario's reference tabulated on usvx's
grid. It needs neither Python nor CasADi at run time.

Variables (value reference = position in variables()): time; inputs x, y, psi; outputs u, v, r, ebar_x,
ebar_y, ebar_psi, ref_x, ref_y, ref_psi, status, solve_time, cost; the fixed parameter dt. With the scenario's
plant.velocity_loop (a force-driven plant, docs/method.md section 6.4) the FMU holds the loop too: further
inputs, the measured velocity (x_dot, y_dot, psi_dot in the earth frame or u_meas, v_meas, r_meas in the
body frame), and outputs tau_X, tau_Y, tau_N (the force demand, in the loop's force frame). With
controller.kind offset_free the sampled disturbance observer (docs/method.md section 5.6) runs in the FMU,
generated from usvx.control.observer, and its estimate is the outputs d_hat_x, d_hat_y, d_hat_psi.

The command is saturated at the scenario's velocity limits (on nu - nu_bar, or on nu itself with
velocity_bounds_on: absolute), and a tracking error outside constraints.error_max is logged once per excursion;
both take their numbers from usvx_config.h (write_config), generated from the experiment's MpcProblem.
For the tube MPC kinds the weights (diagonals), error_max, the velocity limits (tunable) and the tube's
half-widths (fixed) are FMI parameters after dt (parameters()), checked in the FMU on every change
(check_functions). With reference 'inputs' the command is three inputs x_com, y_com, psi_com (last), filtered
in the FMU (predict_function) instead of the table (docs/method.md section 7.2).
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path
from xml.etree import ElementTree as ET

import casadi as ca
import numpy as np

from ..control.kinds import KINDS, named
from ..control.law import ancillary as ancillary_law, compensate, nominal_rate
from ..control.linearization import A_sym, K_sym
from ..control.mpc import EMPTY_TOL, NX, SIZE, VIOLATION_TOL, Numbers, TubeMpc, hessian, input_bounds_sym, window_width
from ..control.nmpc import COLD_ROUNDS, DEFECT_TOL, Nmpc
from ..control.observer import SampledObserver, held_rates, observer_update
from ..control.reference import discretize, filter_system, hermite
from ..control.terminal import TERMINAL_FIT_TOL, terminal_box_sym, terminal_extent
from ..control.velocity_loop import loop_function
from ..errors import FieldError
from ..experiment.build import velocity_loop_design
from ..model.vessel import UNITS, rotation_sym
from ..plant.builtin import nominal_function
from .plant import (PLATFORM, TEMPLATES, ExportError, Var, compile_c, copy_fmi_headers, identifier_of, token_of,
                    unit_definitions, zip_fmu)

__all__ = ["check_exportable", "controller_variables", "export_controller", "kind_header", "variables"]

AXES = ("x", "y", "psi")


def velocity_inputs(loop) -> tuple[str, ...]:
    """The names of the measured-velocity inputs of a loop design (none without a loop)."""
    if loop is None:
        return ()
    return ("x_dot", "y_dot", "psi_dot") if loop.velocity_frame == "earth" else ("u_meas", "v_meas", "r_meas")


def variables(pose0, dt: float, loop=None, observer: bool = False, params: list[Var] = (), com0=None) -> list[Var]:
    """All variables, in value-reference order (usvx_config.h gets the same numbering); loop: the
    VelocityLoopDesign of a force-driven plant, or None; observer: the kind has a disturbance observer
    (outputs d_hat_x, d_hat_y, d_hat_psi); params: the tunable and fixed parameters (parameters()), after dt;
    com0: with the command as inputs (--reference inputs), its start value: inputs x_com, y_com, psi_com last."""
    ax_units = [UNITS[a] for a in AXES]
    nu_units = [UNITS[n] for n in ("u", "v", "r")]
    frame = loop.force_frame if loop else ""
    vel = [Var(n, "input", "continuous", un, f"Measured velocity {n}, {loop.velocity_frame} frame", 0.0)
           for n, un in zip(velocity_inputs(loop), nu_units)]
    forces = [Var(f"tau_{a}", "output", "continuous", un, f"Force demand {a} of the velocity loop, {frame} frame")
              for a, un in zip(("X", "Y", "N"), ("N", "N", "N.m"))] if loop else []
    return [
        Var("time", "independent", "continuous", "s", "Simulation time"),
        *(Var(a, "input", "continuous", un, f"Measured {q} {a}, earth frame", float(p))
          for a, un, q, p in zip(AXES, ax_units, ("position", "position", "heading"), pose0)),
        *vel,
        *(Var(n, "output", "continuous", un, f"Velocity command {n}, body frame: nu_bar + omega_bar + K (e - e_bar), "
              "saturated at the scenario's velocity limits")
          for n, un in zip(("u", "v", "r"), nu_units)),
        *(Var(f"ebar_{a}", "output", "continuous", un, f"Nominal error e_bar*(t) on {a}, earth frame")
          for a, un in zip(AXES, ax_units)),
        *(Var(f"ref_{a}", "output", "continuous", un, f"Reference eta_bar on {a} (the command filter), earth frame")
          for a, un in zip(AXES, ax_units)),
        Var("status", "output", "discrete", "", "0 ok, 1 fallback (the QP failed: the shifted previous plan), "
            "2 failed (a non-finite pose or feedback, or no plan to fall back on)"),
        Var("solve_time", "output", "discrete", "s", "Wall time of the last QP (data and DAQP)"),
        Var("cost", "output", "discrete", "", "Optimal cost of the last QP (NaN when it failed)"),
        *forces,
        *(Var(f"d_hat_{a}", "output", "discrete", un + "/s", f"Disturbance estimate d_hat on {a}, earth frame: the "
              "offset-free law's, updated at each sample and held over the interval")
          for a, un in zip(AXES, ax_units) if observer),
        Var("dt", "parameter", "fixed", "s", "Sample time of the MPC (fixed at export)", float(dt)),
        *params,
        *(Var(f"{a}_com", "input", "continuous", un, f"Command eta_com on {a}, earth frame: filtered by the FMU (the "
              "scenario's command filter), taken at each sample and held over the horizon", float(c))
          for a, un, c in zip(AXES, ax_units, com0 if com0 is not None else ()) ),
    ]


# The controller's parameters (docs/method.md section 7.2, "Tunable parameters"), in the order of the C's par[]
# array: (group, the names' suffixes, unit, what it is). The weights are the diagonals of Q, R, P.
PARAMETERS = (("Q", ("x", "y", "psi"), "", "Weight Q (diagonal) of e_bar in the stage cost"),
              ("R", ("u", "v", "r"), "", "Weight R (diagonal) of omega_bar in the stage cost"),
              ("P", ("x", "y", "psi"), "", "Terminal weight P (diagonal); E_f = {e'Pe <= terminal_level}"),
              ("error_max", AXES, None, "State limit |e| <= error_max (the tube's reach)"),
              ("velocity_min", ("u", "v", "r"), None, "Lower velocity limit"),
              ("velocity_max", ("u", "v", "r"), None, "Upper velocity limit"),
              ("tube_halfwidth", AXES, None, "Half-width of the tube Omega"))
PAR = {g: 3 * i for i, (g, *_) in enumerate(PARAMETERS)}  # offsets into par[]
N_PAR = 3 * len(PARAMETERS)


def parameter_values(pb) -> np.ndarray:
    """par[] of a problem: the diagonals of Q, R, P, error_max, the velocity limits, the tube's half-widths."""
    hw = pb.tube.halfwidth if pb.tube is not None else np.zeros(3)
    return np.concatenate([np.diag(pb.Q), np.diag(pb.R), np.diag(pb.P), pb.error_max, pb.velocity_min,
                           pb.velocity_max, hw]).astype(float)


def weight_map(mpc) -> tuple[list[int], list[float]] | None:
    """H's nonzeros as h_i = scale_i par[src_i] (the Hessian is linear in Q, R, P: its columns found from
    usvx.control.mpc.hessian itself), or None when the weights cannot be tuned: a weight that is not
    diagonal, or a zero on a diagonal (H's sparsity would change)."""
    pb = mpc.problem
    if not weight_map_possible(pb):
        return None
    unit = lambda w: dataclasses.replace(pb, Q=np.diag(w[0:3]), R=np.diag(w[3:6]), P=np.diag(w[6:9]))  # noqa: E731
    base = hessian(unit(np.ones(9)))
    if base.sparsity() != mpc.H.sparsity():
        return None
    h0 = np.asarray(base.nonzeros(), float)
    cols = np.column_stack([np.asarray(hessian(unit(np.eye(9)[j] + 1)).nonzeros(), float) - h0 for j in range(9)])
    if np.any(np.count_nonzero(cols, axis=1) != 1):
        return None
    src = np.argmax(cols != 0, axis=1)
    scale = cols[np.arange(len(src)), src]
    w = parameter_values(pb)[:9]
    if not np.array_equal(scale * w[src], mpc._h):  # the map must give the exported H bit for bit
        return None
    return src.tolist(), scale.tolist()


def parameters(pb, weights: bool) -> list[tuple[int, Var]]:
    """The FMI parameters of a tube-MPC problem, each with its index in par[]: the weights (with `weights`),
    error_max and the velocity limits (tunable: the QP takes them at each sample), and the tube's
    half-widths (fixed: Omega is the invariant set the run starts in; a ball's three are its one radius,
    tube_radius)."""
    values, out = parameter_values(pb), []
    for group, names, unit, what in PARAMETERS:
        if (group in ("Q", "R", "P") and not weights) or (group == "tube_halfwidth" and pb.tube is None):
            continue
        if group == "tube_halfwidth" and pb.tube.shape == "ball":
            out.append((PAR[group], Var("tube_radius", "parameter", "fixed", "m", "Radius of the ball tube Omega "
                                        "(its half-width on every axis, fixed: set it before initialization ends)",
                                        float(values[PAR[group]]))))
            continue
        for i, n in enumerate(names):
            un = unit if unit is not None else UNITS[n]
            variability = "fixed" if group == "tube_halfwidth" else "tunable"
            out.append((PAR[group] + i, Var(f"{group}_{n}", "parameter", variability, un, f"{what}, {n} "
                                            f"({'fixed: before initialization ends' if variability == 'fixed' else 'tunable'}"
                                            "; checked on every change, refused and logged if it breaks the tube's "
                                            "conditions)", float(values[PAR[group] + i]))))
    return out


def functions(mpc: TubeMpc | Nmpc, substeps: int, loop=None, observer: SampledObserver | None = None,
              level: float = 0.0) -> list[ca.Function]:
    """usvx_ctrl_step(e, ref) -> (x, cost, viol, empty): the QP's data and its solve (for the NMPC
    usvx_ctrl_sqp(e, ref, x0) -> (x, cost, viol, empty, defect): its SQP iterations); usvx_ctrl_zero(e, ref):
    1 when x = 0 is feasible, hence the QP's solution (TubeMpc.zero_feasible); usvx_ctrl_nominal
    (e_bar0, omega_bar, nodes) -> e_bar*(t) at the substeps; usvx_ctrl_law(omega_bar, e, e_bar, on,
    (psi_bar, u_bar, v_bar), d_hat, psi_c) -> omega of eq. 27 minus the offset-free cancellation
    R(psi_c)^T d_hat (d_hat = 0 for the kinds without an observer); with a loop design, usvx_ctrl_loop
    (loop_function); with an observer (docs/method.md section 5.6) usvx_ctrl_held(psi_a, psi_b, nu, h) -> the
    step's kinematic increment h held_rates and usvx_ctrl_observe(eta_hat, d_hat, Q, eta, T) -> (eta_hat, d_hat)
    (observer_update with the design's g1, g2 over an interval of T s: dt on usvx's grid); the reference and
    e_bar*(t) between nodes (between_functions); for the tube MPC the parameters' checks (check_functions, level:
    gains.terminal_level)."""
    e, ref = ca.MX.sym("e", NX), ca.MX.sym("ref", 4, window_width(mpc.problem.horizon))
    if isinstance(mpc, Nmpc):
        x0 = ca.MX.sym("x0", mpc.nv)
        step = ca.Function("usvx_ctrl_sqp", [e, ref, x0], list(mpc.sqp(e, ref, x0)), ["e", "ref", "x0"],
                           ["x", "cost", "viol", "empty", "defect"])
    else:  # the problem's numbers p and H's nonzeros h as inputs: the FMU's tunable parameters
        p, h = ca.MX.sym("p", SIZE), ca.MX.sym("h", len(mpc._h))
        step = ca.Function("usvx_ctrl_step", [e, ref, p, h], list(mpc.functions.step(e, ref, p, h)),
                           ["e", "ref", "p", "h"], ["x", "cost", "viol", "empty"])
        zero = ca.Function("usvx_ctrl_zero", [e, ref, p], [mpc.functions.zero(e, ref, p)], ["e", "ref", "p"], ["zero"])
    nom = nominal_function(mpc.problem.dt, substeps)
    args = [ca.MX.sym(n, nom.size1_in(i), nom.size2_in(i)) for i, n in enumerate(nom.name_in())]
    nominal = ca.Function("usvx_ctrl_nominal", args, [nom(*args)], nom.name_in(), ["e_bar"])
    wbar, ev, ebar, ref3 = (ca.SX.sym(n, 3) for n in ("omega_bar", "e", "e_bar", "ref3"))
    on, d_hat, psi_c = ca.SX.sym("on"), ca.SX.sym("d_hat", 3), ca.SX.sym("psi_c")
    omega = compensate(ancillary_law(wbar, K_sym(mpc.problem.Lambda, ref3[0], ref3[1], ref3[2]), ev, ebar, on),
                       rotation_sym(psi_c), d_hat)
    law = ca.Function("usvx_ctrl_law", [wbar, ev, ebar, on, ref3, d_hat, psi_c], [omega],
                      ["omega_bar", "e", "e_bar", "on", "ref3", "d_hat", "psi_c"], ["omega"])
    return ([step, nominal, law] + ([] if isinstance(mpc, Nmpc) else [zero, *check_functions(mpc.problem, level)])
            + ([loop_function(loop, "usvx_ctrl_loop")] if loop is not None else [])
            + (observer_functions(observer) if observer is not None else []) + between_functions(mpc.problem.dt, substeps))


def check_functions(pb, level: float) -> list[ca.Function]:
    """What a change of the tunable parameters needs (docs/method.md section 7.2): usvx_ctrl_numbers(error_max,
    velocity_min, velocity_max, P_diag, halfwidth) -> (p, state_bound, extent): the QP's numbers
    (Numbers.stack), the tightened state set E (-) Omega and E_f's extent (terminal_extent), the terminal box
    from terminal_box_sym; usvx_ctrl_inputs(ref, p) -> lo - hi of the QP's bounds on omega_bar over one
    interval (input_bounds_sym; ref: its 3 nodes, rows psi_bar, u_bar, v_bar, r_bar): > 0 where V (-) K Omega is
    empty. A ball's initial box keeps its ratio to the half-widths (usvx.control.tube.design)."""
    em, vmin, vmax, Pd, hw = (ca.SX.sym(n, 3) for n in ("error_max", "velocity_min", "velocity_max", "P_diag", "halfwidth"))
    P = ca.diag(Pd) if weight_map_possible(pb) else ca.DM(pb.P)
    tube = None
    if pb.tube is not None:
        ratio = np.where(pb.tube.halfwidth > 0, pb.tube.initial_box / np.where(pb.tube.halfwidth > 0, pb.tube.halfwidth, 1), 1)
        tube = dataclasses.replace(pb.tube, halfwidth=hw, initial_box=ca.DM(ratio) * hw)
    sym = dataclasses.replace(pb, error_max=em, velocity_min=vmin, velocity_max=vmax, tube=tube,
                              terminal_box=terminal_box_sym(P, level))
    p = Numbers.stack(sym, lambda parts: ca.vertcat(*parts), ca.fmin)
    numbers = ca.Function("usvx_ctrl_numbers", [em, vmin, vmax, Pd, hw], [p, sym.state_bound, terminal_extent(P, level)],
                          ["error_max", "velocity_min", "velocity_max", "P_diag", "halfwidth"],
                          ["p", "state_bound", "extent"])
    ref, ps = ca.SX.sym("ref", 4, 3), ca.SX.sym("p", SIZE)
    lo, hi = input_bounds_sym(Numbers.of(pb, ps), ref, 0)
    inputs = ca.Function("usvx_ctrl_inputs", [ref, ps], [lo - hi], ["ref", "p"], ["crossed"])
    return [numbers, inputs]


def weight_map_possible(pb) -> bool:
    """Q, R, P diagonal with a positive diagonal: the weights can be FMI parameters (weight_map)."""
    return not any(np.count_nonzero(W - np.diag(np.diag(W))) or np.any(np.diag(W) <= 0) for W in (pb.Q, pb.R, pb.P))


def between_functions(dt: float, substeps: int) -> list[ca.Function]:
    """What a communication point between usvx's nodes needs (docs/method.md section 7.2, any step):
    usvx_ctrl_refat(row0, row1, x) -> (eta_bar, nu_bar), the reference between two table rows (eta_bar,
    nu_bar, eta_bar_dot) by cubic Hermite of eta_bar on its rate, nu_bar = R(psi_bar)^T eta_bar_dot of the
    interpolant; usvx_ctrl_ebar(e0, e1, omega_bar, ref0, ref1, x) -> e_bar*(t) between two substeps, cubic
    Hermite on the nominal rate A e_bar + B omega_bar at both ends (ref: psi_bar, u_bar, v_bar there)."""
    S = int(substeps)
    r0, r1 = ca.SX.sym("row0", 9), ca.SX.sym("row1", 9)
    x = ca.SX.sym("x")
    p, p_dot = hermite(r0[0:3], r1[0:3], r0[6:9], r1[6:9], x, dt / (2 * S))
    refat = ca.Function("usvx_ctrl_refat", [r0, r1, x], [p, rotation_sym(p[2]).T @ p_dot], ["row0", "row1", "x"],
                        ["eta_bar", "nu_bar"])
    e0, e1, wbar, q0, q1 = (ca.SX.sym(n, 3) for n in ("e0", "e1", "omega_bar", "ref0", "ref1"))
    m0, m1 = (nominal_rate(A_sym(q[0], q[1], q[2]), rotation_sym(q[0]), e, wbar) for q, e in ((q0, e0), (q1, e1)))
    ebar = ca.Function("usvx_ctrl_ebar", [e0, e1, wbar, q0, q1, x], [hermite(e0, e1, m0, m1, x, dt / S)[0]],
                       ["e0", "e1", "omega_bar", "ref0", "ref1", "x"], ["e_bar"])
    return [refat, ebar]


def observer_functions(o: SampledObserver) -> list[ca.Function]:
    """The sampled observer of docs/method.md section 5.6 as CasADi Functions for the C: usvx_ctrl_held (one
    held step's part of Q_k) and usvx_ctrl_observe (the update at a sample)."""
    pa, pb, h = ca.SX.sym("psi_a"), ca.SX.sym("psi_b"), ca.SX.sym("h")
    nu = ca.SX.sym("nu", 3)
    sinc = lambda x: ca.if_else(x == 0, 1.0, ca.sin(x) / x)  # noqa: E731 - numpy's np_sinc, in CasADi
    rates = held_rates(pa, pb, nu[0], nu[1], nu[2], ca.cos, ca.sin, sinc)
    held = ca.Function("usvx_ctrl_held", [pa, pb, nu, h], [h * ca.vertcat(*rates)], ["psi_a", "psi_b", "nu", "h"], ["dQ"])
    eta_hat, d_hat, Q, eta = (ca.SX.sym(n, 3) for n in ("eta_hat", "d_hat", "Q", "eta"))
    T = ca.SX.sym("T")  # the interval's length: dt, or the time between two decisions off the sample times
    new = observer_update(eta_hat, d_hat, Q, eta, ca.DM(o.g1), ca.DM(o.g2), T)
    observe = ca.Function("usvx_ctrl_observe", [eta_hat, d_hat, Q, eta, T], list(new),
                          ["eta_hat", "d_hat", "Q", "eta", "T"], ["eta_hat_next", "d_hat_next"])
    return [held, observe]


# ------------------------------------------------------------------------------ XML
def model_description(vars_: list[Var], fmi_version: int, model_name: str, identifier: str, token: str,
                      description: str, stop_time: float, step: float) -> ET.Element:
    """The modelDescription.xml tree (FMI 2.0 or 3.0, Co-Simulation). Outputs depend on the pose (direct
    feedthrough), the force demand on the measured velocity too, the reference on time only."""
    fmi2 = fmi_version == 2
    ref = (lambda i: str(i + 1)) if fmi2 else str  # FMI 2: 1-based indices; FMI 3: value references
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": f"{fmi_version}.0", "modelName": model_name, ("guid" if fmi2 else "instantiationToken"): token,
        "description": description, "generationTool": "usvx", "variableNamingConvention": "flat",
        **({"numberOfEventIndicators": "0"} if fmi2 else {})})
    state = "FMUstate" if fmi2 else "FMUState"
    ET.SubElement(root, "CoSimulation", {"modelIdentifier": identifier, f"canGetAndSet{state}": "true",
                                         f"canSerialize{state}": "true", "canHandleVariableCommunicationStepSize": "true"})
    unit_definitions(root, vars_)
    cats = ET.SubElement(root, "LogCategories")
    ET.SubElement(cats, "Category", name="logStatusError", description="Errors")
    ET.SubElement(cats, "Category", name="logStatusWarning",
                  description="Bad inputs, QP fallbacks and a tracking error outside error_max (once per excursion)")
    ET.SubElement(root, "DefaultExperiment", startTime="0", stopTime=repr(stop_time), stepSize=repr(step))
    mv = ET.SubElement(root, "ModelVariables")
    for vr, v in enumerate(vars_):
        attrs = {"name": v.name, "valueReference": str(vr), "description": v.description,
                 "causality": v.causality, "variability": v.variability}
        if v.causality == "output":
            attrs["initial"] = "calculated"
        elif v.causality == "parameter":
            attrs["initial"] = "exact"
        typed = {**({"unit": v.unit} if v.unit else {}), **({"start": repr(v.start)} if v.start is not None else {})}
        if fmi2:
            ET.SubElement(ET.SubElement(mv, "ScalarVariable", attrs), "Real", typed)
        else:
            ET.SubElement(mv, "Float64", {**attrs, **typed})
    ms = ET.SubElement(root, "ModelStructure")
    inputs = [i for i, v in enumerate(vars_) if v.causality == "input"]
    com = [i for i in inputs if vars_[i].name.endswith("_com")]
    pose = [i for i in inputs if vars_[i].name in AXES] + com
    outputs = [i for i, v in enumerate(vars_) if v.causality == "output"]
    for group, tag in (("Outputs", "Output"), ("InitialUnknowns", "InitialUnknown")):
        parent = ET.SubElement(ms, group) if fmi2 else ms
        for i in outputs:  # the force demand also depends on the measured velocity; the reference on time only
            name = vars_[i].name
            deps = com if name.startswith("ref_") else inputs if name.startswith("tau_") else pose
            ET.SubElement(parent, "Unknown" if fmi2 else tag,
                          {"index" if fmi2 else "valueReference": ref(i), "dependencies": " ".join(ref(j) for j in deps)})
    ET.indent(root)
    return root


# -------------------------------------------------------------------------------- C
SOURCES = ("usvx_controller.c", "usvx_ctrl.c", "usvx_reference.c")
REFERENCES = ("table", "inputs")  # --reference: the scenario's, tabulated at export; or the command as inputs


def sources(reference: str) -> tuple[str, ...]:
    """The C files compiled: no table with the command as inputs."""
    return SOURCES if reference == "table" else SOURCES[:2]


def _casadi_dir() -> Path:
    return Path(ca.__file__).parent


def generate_c(exp, mpc: TubeMpc | Nmpc, loop, fmi_version: int, dest: Path, reference: str = "table") -> None:
    """Write the C sources into dest: the FMI wrapper, the controller, the generated functions and the
    reference table, or with reference 'inputs' the command filter's prediction (predict_function) (the identity
    and value references follow in usvx_config.h: write_config)."""
    cg = ca.CodeGenerator("usvx_ctrl.c", {"with_header": True})
    extra = [predict_function(exp.scenario, mpc.problem.horizon)] if reference == "inputs" else []
    for f in functions(mpc, exp.scenario.simulation.substeps, loop, exp.observer, exp.scenario.gains.terminal_level) + extra:
        cg.add(f)
    cg.generate(str(dest) + "/")
    for f in (f"fmi{fmi_version}.c", "usvx_controller.c", "usvx_controller.h"):
        shutil.copy(TEMPLATES / f, dest / f)
    (dest / "usvx_kind.h").write_text(kind_header(exp.scenario.controller.kind))
    copy_fmi_headers(fmi_version, dest)
    if reference == "inputs":
        return
    table = np.column_stack([exp.ref.eta_bar, exp.ref.nu_bar, exp.ref.eta_bar_dot])
    rows = ",\n".join(vec(row) for row in table)
    (dest / "usvx_reference.c").write_text(
        "/* The scenario's reference on usvx's grid of dt / (2 substeps): eta_bar (x, y, psi), nu_bar (u, v, r), "
        "eta_bar_dot. */\n"
        f'#include "usvx_config.h"\nconst double usvx_reference[UC_N_NODES][9] = {{\n{rows}\n}};\n')


def n_rows(horizon: int, substeps: int) -> int:
    """Nodes of the reference the FMU predicts at each sample with the command as inputs: the QP's window and
    one interval more (the hold's midpoints past the last sample of the horizon)."""
    return 2 * (horizon + 1) * substeps + 1


def predict_function(sc, horizon: int) -> ca.Function:
    """usvx_ctrl_predict(x, com) -> (rows, x_next): the command filter (usvx.control.reference.filter_system,
    discretized as usvx's filter_command does on its grid of dt / (2 S): discretize) from its state x at a sample
    under the command com held, its rows eta_bar, nu_bar = R(psi_bar)^T eta_bar_dot, eta_bar_dot at the
    n_rows nodes from there, and the state one interval on (docs/method.md section 7.2)."""
    S, order = sc.simulation.substeps, sc.filter.order
    A, B = filter_system(sc.filter.zeta, sc.filter.wn, order)
    Ad, Bd0, Bd1 = (ca.DM(M) for M in discretize(A, B, sc.mpc.dt / (2 * S)))
    x0, com = ca.SX.sym("x", 3 * order), ca.SX.sym("com", 3)
    x, rows, x_next = x0.T, [], None
    for i in range(n_rows(horizon, S)):
        if i:
            x = x @ Ad + com.T @ Bd0 + com.T @ Bd1  # the command the same at both ends of the step
        eta, eta_dot = x[0::order].T, x[1::order].T
        rows.append(ca.vertcat(eta, rotation_sym(eta[2]).T @ eta_dot, eta_dot))
        if i == 2 * S:
            x_next = x.T
    return ca.Function("usvx_ctrl_predict", [x0, com], [ca.horzcat(*rows), x_next], ["x", "com"], ["rows", "x_next"])


def vec(values) -> str:
    """A C initializer of doubles, exact (hexadecimal floats)."""
    return "{" + ", ".join(float(x).hex() for x in values) + "}"


def write_config(exp, mpc: TubeMpc | Nmpc, loop, vars_: list[Var], identifier: str, token: str, dest: Path,
                 reference: str = "table") -> None:
    """dest/usvx_config.h: the FMU's identity, sizes, value references and constants, among them the
    scenario's limits as usvx.control.mpc.MpcProblem holds them, in the parameters' start values UC_PAR0 (the
    velocity limits: the command's saturation, with UC_BOUNDS_ABSOLUTE saying what they bound; error_max: the
    tube's reach, whose excursions are logged), the tunable parameters' layout (tunable_config) and, with
    reference 'inputs', the command filter's sizes."""
    sc, pb = exp.scenario, exp.problem
    S = sc.simulation.substeps
    vr = {v.name: i for i, v in enumerate(vars_)}
    n_out = sum(v.causality == "output" for v in vars_)
    config = [
        "/* Generated by usvx.export.controller: identity, sizes, value references and constants of this FMU. */",
        "#ifndef USVX_CONFIG_H", "#define USVX_CONFIG_H",
        f'#define USVX_MODEL_IDENTIFIER "{identifier}"', f'#define USVX_TOKEN "{token}"',
        '#define USVX_CORE_HEADER "usvx_controller.h"', "#define USVX_CS_ONLY 1", "#define USVX_HAS_LOG 1",
        f"#define UC_N {pb.horizon}", f"#define UC_S {S}", f"#define UC_NV {mpc.nv}",
        f"#define UC_N_SAMPLES {exp.n_steps}L", f"#define UC_N_NODES {len(exp.ref.eta_bar)}",
        f"#define UC_DT {float(pb.dt).hex()}",
        f"#define UC_POSE0 {vec(sc.vessel.initial_pose)}",
        f"#define UC_BOUNDS_ABSOLUTE {int(pb.bounds_on == 'absolute')}",
        f"#define UC_N_PAR {N_PAR}", f"#define UC_PAR0 {vec(parameter_values(pb))}",
        *(f"#define UC_PAR_{g.upper()} {i}" for g, i in PAR.items()),
        *tunable_config(mpc, vars_, vr),
        f"#define UC_REF_INPUTS {int(reference == 'inputs')}",
        *([f"#define UC_VR_COM {vr['x_com']}", f"#define UC_COM0 {vec(exp.ref.eta_com[0])}",
           f"#define UC_FILTER_ORDER {sc.filter.order}", f"#define UC_N_ROWS {n_rows(pb.horizon, S)}",
           f"#define UC_FILTER_START_VESSEL {int(sc.filter.start == 'vessel')}"] if reference == "inputs" else []),
        f"#define UC_VR_TIME {vr['time']}", f"#define UC_VR_POSE {vr['x']}", f"#define UC_VR_OUT {vr['u']}",
        f"#define UC_N_OUT {n_out}", f"#define UC_VR_DT {vr['dt']}", f"#define UC_LOOP {int(loop is not None)}",
        *([f"#define UC_VR_VEL {vr[velocity_inputs(loop)[0]]}", f"#define UC_OUT_TAU {vr['tau_X'] - vr['u']}"]
          if loop is not None else []),
        *([f"#define UC_D_HAT0 {vec(exp.observer.d_hat0)}", f"#define UC_OUT_DHAT {vr['d_hat_x'] - vr['u']}"]
          if exp.observer is not None else []),
        *(f"#define UC_OUT_{k} {vr[n] - vr['u']}" for k, n in
          (("NU", "u"), ("EBAR", "ebar_x"), ("REF", "ref_x"), ("STATUS", "status"), ("SOLVE", "solve_time"),
           ("COST", "cost"))),
        "#endif", ""]
    (dest / "usvx_config.h").write_text("\n".join(config))


def tunable_config(mpc, vars_: list[Var], vr: dict) -> list[str]:
    """usvx_config.h's lines for the parameters: the QP's numbers p and H's nonzeros at export (UC_P0, UC_H0),
    H's map from the weights (UC_H_SRC, UC_H_SCALE: weight_map), the parameters' value references, indices into
    par[], names and variability; UC_TUNABLE 0 for the NMPC (its numbers stay compiled in)."""
    if isinstance(mpc, Nmpc):
        return ["#define UC_TUNABLE 0", "#define UC_N_PVARS 0"]
    pb = mpc.problem
    wm = weight_map(mpc)
    pvars = parameters(pb, wm is not None)
    src, scale = wm if wm is not None else ([0] * len(mpc._h), [0.0] * len(mpc._h))
    assert [v.name for v in vars_[vr["dt"] + 1:vr["dt"] + 1 + len(pvars)]] == [v.name for _, v in pvars]
    ints = lambda xs: "{" + ", ".join(str(int(x)) for x in xs) + "}"  # noqa: E731
    return ["#define UC_TUNABLE 1", f"#define UC_WEIGHTS {int(wm is not None)}", f"#define UC_P_SIZE {SIZE}",
            f"#define UC_P0 {vec(Numbers.values(pb))}", f"#define UC_H_NNZ {len(mpc._h)}", f"#define UC_H0 {vec(mpc._h)}",
            f"#define UC_H_SRC {ints(src)}", f"#define UC_H_SCALE {vec(scale)}",
            f"#define UC_TUBE_BALL {int(pb.tube is not None and pb.tube.shape == 'ball')}",
            f"#define UC_CHECK_TERMINAL {int(pb.tube is not None)}", f"#define UC_TERMINAL_TOL {TERMINAL_FIT_TOL!r}",
            f"#define UC_N_PVARS {len(pvars)}", f"#define UC_VR_PAR {vr['dt'] + 1}",
            f"#define UC_PVAR_INDEX {ints(i for i, _ in pvars)}",
            f"#define UC_PVAR_FIXED {ints(v.variability == 'fixed' for _, v in pvars)}",
            "#define UC_PVAR_NAMES {" + ", ".join(f'"{v.name}"' for _, v in pvars) + "}"]


def kind_header(kind: str) -> str:
    """usvx_kind.h: the controller kind's flags (usvx.control.kinds) and the rules by which a plan is accepted
    (plan_status's tolerances, the NMPC's defect tolerance and cold-start rounds), from the Python constants:
    the C holds no copy of them."""
    k = KINDS[kind]
    defines = {"UC_TUBE": int(k.tube), "UC_ANCILLARY": float(k.ancillary), "UC_NMPC": int(k.mpc is Nmpc),
               "UC_OBSERVER": int(k.observer),
               "UC_EMPTY_TOL": EMPTY_TOL, "UC_VIOLATION_TOL": VIOLATION_TOL, "UC_DEFECT_TOL": DEFECT_TOL,
               "UC_COLD_ROUNDS": COLD_ROUNDS}
    return "\n".join([f"/* Generated by usvx.export.controller: the flags of controller kind '{kind}' and the tolerances "
                      "of usvx.control.mpc.plan_status and usvx.control.nmpc. */", "#ifndef USVX_KIND_H",
                      "#define USVX_KIND_H", *(f"#define {n} {v!r}" for n, v in defines.items()), "#endif", ""])


def check_exportable(sc) -> None:
    """What the controller FMU cannot hold, as FieldErrors naming the field; checked on the scenario alone,
    before anything is built."""
    if sc.controller.model != "kinematic":
        raise FieldError("controller.model", f"'{sc.controller.model}' cannot be exported as an FMU yet: the "
                         "controller FMU holds the kinematic prediction model only (docs/method.md section 7.2)")
    if sc.controller.kind == "nmpc" and sc.mpc.nmpc_scheme != "sqp":
        raise FieldError("mpc.nmpc_scheme", f"'{sc.mpc.nmpc_scheme}' cannot be exported as an FMU yet (allowed: sqp): "
                         "the controller FMU generates the SQP's code, and the real-time iteration's QP is usvx's "
                         "own C (usvx/control/c/tube_qp.c), not linked into it")
    if not KINDS[sc.controller.kind].exportable:
        why = ", ".join(f"{name} {k.not_exported}" for name, k in KINDS.items() if not k.exportable)
        raise FieldError("controller.kind", f"'{sc.controller.kind}' cannot be exported as an FMU yet (allowed: "
                         f"{', '.join(named(exportable=True))}): {why}")


def controller_variables(exp, mpc: TubeMpc | Nmpc, loop=None, reference: str = "table") -> list[Var]:
    """The FMU's variables for a built experiment (variables() with its parameters and, with the command as
    inputs, the command's start value)."""
    wm = None if isinstance(mpc, Nmpc) else weight_map(mpc)
    params = [] if isinstance(mpc, Nmpc) else [v for _, v in parameters(exp.problem, wm is not None)]
    return variables(exp.scenario.vessel.initial_pose, exp.problem.dt, loop, exp.observer is not None, params,
                     exp.ref.eta_com[0] if reference == "inputs" else None)


def export_controller(exp, out: Path, fmi_version: int = 2, model_name: str | None = None,
                      reference: str = "table") -> Path:
    """Export the controller of a built experiment as an FMU at `out` (a .fmu path, or an existing folder to
    write <modelIdentifier>.fmu into); return the path of the FMU. reference: 'table' (the scenario's reference,
    up to simulation.duration) or 'inputs' (the command is an input the FMU filters: any duration)."""
    sc = exp.scenario
    if fmi_version not in PLATFORM:
        raise ExportError(f"FMI version {fmi_version} is not supported: use 2 or 3")
    if reference not in REFERENCES:
        raise ExportError(f"reference '{reference}' is not known: use {' or '.join(REFERENCES)}")
    check_exportable(sc)
    model_name = model_name or f"usvx_{sc.name}_controller"
    identifier = identifier_of(model_name)
    out = Path(out)
    if out.is_dir():
        out = out / f"{identifier}.fmu"
    # DAQP: the QP plugin whose generated C is linked here
    mpc = KINDS[sc.controller.kind].make_mpc(exp.problem, "daqp", sc.mpc.nmpc_iterations)
    vl = getattr(sc.plant, "velocity_loop", None)  # the built-in plant has none
    loop = velocity_loop_design(vl) if vl is not None else None
    vars_ = controller_variables(exp, mpc, loop, reference)
    step = exp.problem.dt / sc.simulation.substeps
    description = (f"usvx {sc.controller.kind} MPC of scenario '{sc.name}' (N = {exp.problem.horizon}, "
                   f"dt = {exp.problem.dt:g} s, DAQP): pose in, "
                   + ("velocity in, force demand out" if loop else "velocity command out")
                   + (", command in (filtered in the FMU)" if reference == "inputs" else ""))
    lib = _casadi_dir() / "libdaqpstat.a"
    if not lib.exists():
        raise ExportError(f"the DAQP library {lib} is missing from the casadi package: reinstall casadi")
    with tempfile.TemporaryDirectory(prefix="usvx-ctrl-") as tmp:
        root = Path(tmp)
        src = root / "sources"
        src.mkdir()
        draft = ET.tostring(model_description(vars_, fmi_version, model_name, identifier, "", description,
                                              sc.simulation.duration, step))
        generate_c(exp, mpc, loop, fmi_version, src, reference)
        code = b"".join((src / f).read_bytes() for f in sources(reference))
        token = token_of(draft, code, (TEMPLATES / f"fmi{fmi_version}.c").read_bytes())
        write_config(exp, mpc, loop, vars_, identifier, token, src, reference)
        md = model_description(vars_, fmi_version, model_name, identifier, token, description,
                               sc.simulation.duration, step)
        ET.ElementTree(md).write(root / "modelDescription.xml", encoding="UTF-8", xml_declaration=True)
        flags = ("-I", str(_casadi_dir() / "include"), "-DCASADI_MAX_NUM_THREADS=64", "-Wl,--exclude-libs,ALL")
        try:
            compile_c(src, [f"fmi{fmi_version}.c", *sources(reference)], root / "binaries" / PLATFORM[fmi_version] / f"{identifier}.so",
                      flags, (str(lib),))
        except RuntimeError as err:
            raise ExportError(str(err)) from None
        licenses = root / "documentation" / "licenses"
        licenses.mkdir(parents=True)
        shutil.copy(_casadi_dir() / "include" / "licenses" / "daqp-external" / "LICENSE", licenses / "DAQP-LICENSE.txt")
        (licenses / "README.txt").write_text(
            "binaries/ link DAQP (Daniel Arnstrom, MIT licence: DAQP-LICENSE.txt), from the casadi wheel's libdaqpstat.a.\n"
            "The rest of the C code is generated by CasADi (not copyrighted) or is usvx's own.\n")
        shutil.rmtree(src)  # the generated C needs DAQP's headers and library to rebuild: shipped as a binary only
        return zip_fmu(root, out)
