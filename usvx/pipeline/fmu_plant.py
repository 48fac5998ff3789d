"""Stage 5 with an external plant: the control law of eq. 27 around an FMU.

Same call signature and outputs as simulator.interval_function, so the experiment loop does not
change. Each sampling interval is split into `substeps` communication steps of h = dt / substeps:
at each communication point the pose is read from the FMU, the law
omega = omega_bar + K(t) (e - e_bar(t)) is evaluated and nu = nu_bar + omega is held over the
step (a zero-order hold: the FMU sees piecewise-constant commands). e_bar(t) is propagated by RK4.
The lumped w over a step is estimated from the measured error by central differences:
w = (e_{i+1} - e_i) / h - A e_mid - B omega_i, at the step's midpoint.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cosim.fmu import FmuError, FmuSession, check_mapping, read
from ..models.vessel import rotation
from .linearization import A_matrix, K_matrix


class FmuPlant:
    """An FMU plant for one run. Raises FmuError (with the scenario field) before anything runs."""

    def __init__(self, spec, initial_pose, Lambda, dt: float, substeps: int):
        path = Path(spec.fmu)
        md = read(path)
        values = dict(spec.parameters)
        if spec.pose_parameters:
            values.update({spec.pose_parameters[k]: float(initial_pose[i]) for i, k in enumerate(("x", "y", "psi"))})
        interface = check_mapping(md, path, spec.interface, spec.inputs, spec.outputs, spec.extra_outputs, values)
        self.inputs = [spec.inputs[k] for k in ("u", "v", "r")]
        self.outputs = [spec.outputs[k] for k in ("x", "y", "psi")]
        self.extra = list(spec.extra_outputs)
        self.Lambda = np.asarray(Lambda, float)
        self.h = dt / substeps
        self.S = substeps
        self.session = FmuSession(path, md, interface, me_substeps=spec.me_substeps)
        try:
            self.session.set(values)
            self.session.initialize()
            eta0 = self.session.get_real(self.outputs)
        except Exception as err:
            self.session.close()
            raise FmuError("plant.fmu", f"{path}: initialization failed: {err}") from None
        if not np.allclose(eta0, initial_pose, atol=1e-6):
            self.session.close()
            raise FmuError("vessel.initial_pose", f"the FMU starts at {np.round(eta0, 6).tolist()} but the scenario at "
                           f"{list(initial_pose)}: set plant.pose_parameters (or the FMU's start values) to match")
        self.interface, self.fmi_version = interface, md.fmiVersion
        self.extra_log: list[np.ndarray] = []

    def __call__(self, eta0, ebar0, omega_bar, ancillary, nodes):
        """One sampling interval; nodes (9, 2S+1): eta_bar, nu_bar, d (d unused: the FMU has its own)."""
        S, h = self.S, self.h
        eta_bar, nu_bar = nodes[0:3], nodes[3:6]
        out = {k: np.zeros((3, S + 1)) for k in ("eta", "e_bar", "nu", "omega", "w")}
        eta = self.session.get_real(self.outputs)
        ebar = np.asarray(ebar0, float).copy()
        wbar = np.asarray(omega_bar, float)
        if self.extra:
            self.extra_log.append(self.session.get_real(self.extra))
        for i in range(S + 1):
            j = 2 * i
            e = eta - eta_bar[:, j]
            K = K_matrix(self.Lambda, eta_bar[2, j], nu_bar[0, j], nu_bar[1, j])
            omega = wbar + ancillary * (K @ (e - ebar))
            nu = nu_bar[:, j] + omega
            out["eta"][:, i], out["e_bar"][:, i], out["nu"][:, i], out["omega"][:, i] = eta, ebar, nu, omega
            if i == S:
                break
            self.session.set(dict(zip(self.inputs, nu)))
            self.session.step(h)
            eta_next = self.session.get_real(self.outputs)
            if not np.all(np.isfinite(eta_next)):
                raise FloatingPointError("the FMU returned a non-finite pose")
            # lumped w over the step, at its midpoint
            jm = j + 1
            A = A_matrix(eta_bar[2, jm], nu_bar[0, jm], nu_bar[1, jm])
            B = rotation(eta_bar[2, jm])
            e_next = eta_next - eta_bar[:, j + 2]
            out["w"][:, i] = (e_next - e) / h - A @ (0.5 * (e + e_next)) - B @ omega
            ebar = self._nominal_step(ebar, wbar, eta_bar, nu_bar, j)
            eta = eta_next
        out["w"][:, S] = out["w"][:, S - 1]
        return tuple(out[k] for k in ("eta", "e_bar", "nu", "omega", "w"))

    def _nominal_step(self, ebar, wbar, eta_bar, nu_bar, j):
        """RK4 of e_bar_dot = A(t) e_bar + B(t) omega_bar over one communication step."""
        def f(x, jj):
            return A_matrix(eta_bar[2, jj], nu_bar[0, jj], nu_bar[1, jj]) @ x + rotation(eta_bar[2, jj]) @ wbar

        h = self.h
        k1 = f(ebar, j)
        k2 = f(ebar + h / 2 * k1, j + 1)
        k3 = f(ebar + h / 2 * k2, j + 1)
        k4 = f(ebar + h * k3, j + 2)
        return ebar + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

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
