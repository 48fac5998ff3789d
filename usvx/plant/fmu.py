"""An FMU as the plant (docs/method.md section 6.2): the control law of eq. 27 around an FMU.

A Plant like the built-in one, so the experiment loop does not change. Each sampling interval is split into `substeps` communication steps of h = dt / substeps:
at each communication point t_i the pose is read from the FMU, the law
omega = omega_bar + K(t_i) (e - e_bar(t_i)) is evaluated and nu = nu_bar(t_i + h/2) + omega is
held over the step (the FMU sees piecewise-constant commands; taking the feedforward at the
midpoint keeps the hold second-order accurate in the fast-varying reference). e_bar(t) is propagated by RK4.
The lumped w over a step is estimated from the measured error by central differences:
w = (e_{i+1} - e_i) / h - A e_mid - B omega_i, at the step's midpoint.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..control.law import ancillary as ancillary_law
from ..control.linearization import A_matrix, K_matrix
from ..errors import FieldError
from ..fmi.session import FmuSession, read
from ..fmi.variables import check_mapping
from ..model.vessel import rotation
from . import Interval
from .builtin import SIGNALS, nominal_function


class FmuPlant:
    """An FMU plant for one run (a Plant). Raises FieldError before anything runs."""

    def __init__(self, fmu, *, initial_pose, Lambda, dt: float, substeps: int, inputs: dict, outputs: dict,
                 extra_outputs=(), parameters=None, pose_parameters=None, interface: str = "auto",
                 fmi_version: str = "auto", me_solver: str = "cvode", me_rtol: float = 1e-8, me_substeps: int = 4):
        """fmu: path; inputs {u, v, r} and outputs {x, y, psi} -> FMU variable names; parameters: values set
        before initialization; pose_parameters {x, y, psi} -> FMU parameters that take initial_pose."""
        path = Path(fmu)
        md = read(path)
        if fmi_version != "auto" and not md.fmiVersion.startswith(fmi_version):
            raise FieldError("plant.fmi_version", f"{path}: the FMU implements FMI {md.fmiVersion}, "
                             f"not FMI {fmi_version}")
        values = dict(parameters or {})
        if pose_parameters:
            values.update({pose_parameters[k]: float(initial_pose[i]) for i, k in enumerate(("x", "y", "psi"))})
        interface = check_mapping(md, path, interface, inputs, outputs, extra_outputs, values)
        self.inputs = [inputs[k] for k in ("u", "v", "r")]
        self.outputs = [outputs[k] for k in ("x", "y", "psi")]
        self.extra = list(extra_outputs)
        self.Lambda = np.asarray(Lambda, float)
        self.h = dt / substeps
        self.S = substeps
        self.session = FmuSession(path, md, interface, me_substeps=me_substeps, me_solver=me_solver, me_rtol=me_rtol)
        try:
            self.session.set(values)
            self.session.initialize()
            eta0 = self.session.get_real(self.outputs)
        except Exception as err:
            self.session.close()
            raise FieldError("plant.fmu", f"{path}: initialization failed: {err}") from None
        if not np.allclose(eta0, initial_pose, atol=1e-6):
            self.session.close()
            raise FieldError("vessel.initial_pose", f"the FMU starts at {np.round(eta0, 6).tolist()} but the scenario at "
                           f"{list(initial_pose)}: set plant.pose_parameters (or the FMU's start values) to match")
        self.input_refs = self.session.refs(self.inputs)
        self.output_refs = self.session.refs(self.outputs)
        self._nominal = nominal_function(float(dt), int(substeps))
        self.extra_log: list[np.ndarray] = []

    def step(self, eta0, e_bar0, omega_bar, ancillary, nodes) -> Interval:
        """One sampling interval; eta0 unused (the pose is read from the FMU), d in nodes unused (the FMU
        has its own disturbance)."""
        S, h = self.S, self.h
        eta_bar, nu_bar = nodes[0:3], nodes[3:6]
        out = {k: np.zeros((3, S + 1)) for k in SIGNALS}
        wbar = np.asarray(omega_bar, float)
        # everything that depends only on the reference, for the whole interval at once
        even, odd = slice(0, 2 * S + 1, 2), slice(1, 2 * S, 2)
        K = K_matrix(self.Lambda, eta_bar[2, even], nu_bar[0, even], nu_bar[1, even])
        A_mid = A_matrix(eta_bar[2, odd], nu_bar[0, odd], nu_bar[1, odd])
        B_mid = rotation(eta_bar[2, odd])
        ebar = np.asarray(self._nominal(e_bar0, wbar, nodes))  # e_bar*(t) at the substeps
        eta = self.session.get_real(self.output_refs)
        if self.extra:
            self.extra_log.append(self.session.get_real(self.extra))
        for i in range(S + 1):
            j = 2 * i
            e = eta - eta_bar[:, j]
            omega = ancillary_law(wbar, K[i], e, ebar[:, i], ancillary)
            # the held command: the feedforward nu_bar at the step's midpoint (second-order
            # accurate hold of the fast-varying reference) plus the feedback from t_i
            nu = nu_bar[:, min(j + 1, 2 * S)] + omega
            out["eta"][:, i], out["nu"][:, i], out["omega"][:, i] = eta, nu, omega
            if i == S:
                break
            self.session.set_reals(self.input_refs, nu)
            self.session.step(h)
            eta_next = self.session.get_real(self.output_refs)
            if not np.all(np.isfinite(eta_next)):
                raise FloatingPointError("the FMU returned a non-finite pose")
            e_next = eta_next - eta_bar[:, j + 2]
            out["w"][:, i] = (e_next - e) / h - A_mid[i] @ (0.5 * (e + e_next)) - B_mid[i] @ omega
            eta = eta_next
        out["e_bar"] = ebar
        out["w"][:, S] = out["w"][:, S - 1]
        return Interval(**out)

    def extra_columns(self, n: int) -> dict:
        """Logged extra outputs at the first n samples: {'fmu_<name>': array}."""
        if not self.extra:
            return {}
        log = np.full((n, len(self.extra)), np.nan)
        m = min(n, len(self.extra_log))
        if m:
            log[:m] = np.asarray(self.extra_log[:m])
        return {f"fmu_{name}": log[:, i] for i, name in enumerate(self.extra)}

    def close(self):
        self.session.close()
