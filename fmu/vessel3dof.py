"""Vessel3DOF: a dynamic 3-DOF fully actuated surface vessel as a pythonfmu co-simulation FMU.

Plant (Fossen, *Handbook of Marine Craft Hydrodynamics and Motion Control*, 2011, 3-DOF matrices),
with the CyberShip II parameters of Skjetne, Smogeli & Fossen (2004) and the linear damping listed in
fmu/README.md::

    eta_dot = R(psi) nu                                     eta = [x, y, psi] (earth frame, NED-like)
    M nu_r_dot + C(nu_r) nu_r + D nu_r = tau                nu  = [u, v, r]   (body frame, over ground)
    nu_r = nu - nu_c,  nu_c = [Vc cos(beta - psi), Vc sin(beta - psi), 0]     (constant, irrotational current)

M = M_RB + M_A and C = C_RB + C_A. For a constant irrotational current the rigid-body terms satisfy
M_RB nu_dot + C_RB(nu) nu = M_RB nu_r_dot + C_RB(nu_r) nu_r (Fossen's irrotational-current property), so the whole
model can be written in the relative velocity as above. It is integrated in (eta, nu) with
nu_dot = nu_r_dot + nu_c_dot, nu_c_dot = [r v_c, -r u_c, 0].

tau is the output of a low-level velocity controller inside the FMU (continuous time, integrated with
the plant), turning the commanded body velocities (inputs u_ref, v_ref, r_ref) into forces::

    e       = nu_ref - nu_track          (nu_track = nu_r by default, nu if track_ground_velocity)
    tau_cmd = C(nu_ref,r) nu_ref,r + D nu_ref,r + M (Kp e + Ki z)     (feedforward + PI, M nu_ref_dot ~ 0)
    tau     = sat(tau_cmd)               (per axis, |tau_i| <= tau_max_i)
    z_dot   = e + (K_aw / Ki) M^-1 (tau - tau_cmd)                   (back-calculation anti-windup)

where nu_ref,r is the reference expressed relative to the water (nu_ref itself by default).

With the Boolean parameter force_input = true the controller is bypassed: the inputs X, Y (N) and N (N m)
are the body-frame forces, tau = sat([X, Y, N]) (the same per-axis limits tau_max_*), and u_ref, v_ref,
r_ref are ignored; the current acts as before. This is the force-driven plant of usvx's own velocity
loop (usvx.control.velocity_loop, docs/method.md section 6.4).

Run-time imports: math, numpy and pythonfmu, and two of usvx's own standalone files that fmu/build.py packs
into the FMU's resources: usvx/model/integrate.py (the one RK4 step) and usvx/fmi/units.py (the unit table).
The FMU runs inside the importing Python process. xml.etree (standard library) is used when pythonfmu writes
the model description.
"""

from __future__ import annotations

import math
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.variables import Boolean, Real

try:  # inside the FMU: packed into resources/ by fmu/build.py
    from integrate import rk4_step
    from units import BASE_UNITS as UNITS
except ImportError:  # pythonfmu importing this file from the source tree at build time
    from usvx.fmi.units import BASE_UNITS as UNITS
    from usvx.model.integrate import rk4_step

class UnitReal(Real):
    """pythonfmu's Real with a ``unit`` attribute (defined in the model's UnitDefinitions)."""

    def __init__(self, name: str, unit: str | None = None, **kwargs):
        super().__init__(name, **kwargs)
        if unit is not None and unit not in UNITS:
            raise ValueError(f"unit {unit!r} of {name} is not in UNITS")
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        if self.unit is not None:
            node.find("Real").set("unit", self.unit)
        return node


# (name, start, unit, description) of the parameters, grouped by variability
_FIXED = [
    # CyberShip II (Skjetne, Smogeli & Fossen 2004)
    ("m", 23.8, "kg", "rigid-body mass"),
    ("Iz", 1.76, "kg.m2", "moment of inertia about the body z axis"),
    ("xg", 0.046, "m", "longitudinal position of the centre of gravity"),
    ("X_udot", -2.0, "kg", "added mass in surge (hydrodynamic derivative)"),
    ("Y_vdot", -10.0, "kg", "added mass in sway"),
    ("Y_rdot", 0.0, "kg.m", "added mass in sway due to yaw acceleration (0 for CyberShip II)"),
    ("N_vdot", 0.0, "kg.m", "added mass in yaw due to sway acceleration (0 for CyberShip II)"),
    ("N_rdot", -1.0, "kg.m2", "added moment of inertia in yaw"),
    ("d11", 0.7225, "kg/s", "linear surge damping"),
    ("d22", 0.8612, "kg/s", "linear sway damping"),
    ("d23", 0.1079, "kg.m/s", "linear sway damping due to yaw rate"),
    ("d32", -0.1052, "kg.m/s", "linear yaw damping due to sway velocity"),
    ("d33", 1.9, "kg.m2/s", "linear yaw damping"),
    # initial state
    ("x0", 0.0, "m", "initial north/x position (earth frame)"),
    ("y0", 0.0, "m", "initial east/y position (earth frame)"),
    ("psi0", 0.0, "rad", "initial heading"),
    ("u0", 0.0, "m/s", "initial surge velocity over ground"),
    ("v0", 0.0, "m/s", "initial sway velocity over ground"),
    ("r0", 0.0, "rad/s", "initial yaw rate"),
]
_TUNABLE = [
    # thrust limits, per axis
    ("tau_max_X", 2.0, "N", "surge force limit |tau_X| <= tau_max_X"),
    ("tau_max_Y", 1.5, "N", "sway force limit |tau_Y| <= tau_max_Y"),
    ("tau_max_N", 1.0, "N.m", "yaw moment limit |tau_N| <= tau_max_N"),
    # velocity controller: tau = ff + M (Kp e + Ki int e); defaults wn = 6 rad/s, zeta = 1
    ("Kp_u", 12.0, "1/s", "proportional gain, surge velocity loop (acceleration per velocity error)"),
    ("Kp_v", 12.0, "1/s", "proportional gain, sway velocity loop"),
    ("Kp_r", 12.0, "1/s", "proportional gain, yaw-rate loop"),
    ("Ki_u", 36.0, "1/s2", "integral gain, surge velocity loop"),
    ("Ki_v", 36.0, "1/s2", "integral gain, sway velocity loop"),
    ("Ki_r", 36.0, "1/s2", "integral gain, yaw-rate loop"),
    ("K_aw", 3.0, "1/s", "back-calculation anti-windup gain (1/tracking time constant)"),
    # environment
    ("current_speed", 0.0, "m/s", "speed Vc of the constant current (earth frame)"),
    ("current_direction", 0.0, "rad", "direction beta_c the current flows towards (earth frame, from x)"),
    # numerics
    ("max_step", 0.005, "s", "largest RK4 substep inside one communication step"),
]
_INPUTS = [
    ("u_ref", "m/s", "commanded surge velocity (relative to the water unless track_ground_velocity)"),
    ("v_ref", "m/s", "commanded sway velocity (relative to the water unless track_ground_velocity)"),
    ("r_ref", "rad/s", "commanded yaw rate"),
]
_FORCE_INPUTS = [  # used with force_input = true (registered after the outputs: earlier references unchanged)
    ("X", "N", "surge force, body frame (force_input = true)"),
    ("Y", "N", "sway force, body frame (force_input = true)"),
    ("N", "N.m", "yaw moment (force_input = true)"),
]
_OUTPUTS = [
    ("x", "m", "x position, earth frame"),
    ("y", "m", "y position, earth frame"),
    ("psi", "rad", "heading (continuous, not wrapped)"),
    ("u", "m/s", "surge velocity over ground, body frame"),
    ("v", "m/s", "sway velocity over ground, body frame"),
    ("r", "rad/s", "yaw rate"),
    ("u_r", "m/s", "surge velocity relative to the water"),
    ("v_r", "m/s", "sway velocity relative to the water"),
    ("tau_X", "N", "applied (saturated) surge force"),
    ("tau_Y", "N", "applied (saturated) sway force"),
    ("tau_N", "N.m", "applied (saturated) yaw moment"),
]


class Vessel3DOF(Fmi2Slave):
    """CyberShip II 3-DOF dynamics with thrust limits, constant current and a velocity controller."""

    author = "usvx"
    description = ("3-DOF fully actuated vessel (CyberShip II), M nu_r_dot + C(nu_r) nu_r + D nu_r = sat(tau), "
                   "eta_dot = R(psi) nu, constant current, inner PI velocity controller on u_ref, v_ref, r_ref")
    license = "MIT"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=20.0, step_size=0.05)

        for name, start, _, _ in _FIXED + _TUNABLE:
            setattr(self, name, start)
        self.track_ground_velocity = False
        self.force_input = False
        self.u_ref = self.v_ref = self.r_ref = 0.0
        self.X = self.Y = self.N = 0.0
        self._state = [0.0] * 9  # x, y, psi, u, v, r, z_u, z_v, z_r
        self._minv = None

        for rows, variability in ((_FIXED, Fmi2Variability.fixed), (_TUNABLE, Fmi2Variability.tunable)):
            self._register_reals([(n, u, d) for n, _, u, d in rows], Fmi2Causality.parameter, variability)
        self.register_variable(Boolean(
            "track_ground_velocity", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable,
            description="false: the controller tracks the velocity relative to the water (with zero commands "
                        "the vessel drifts with the current); true: it tracks the velocity over ground"))
        self._register_reals(_INPUTS, Fmi2Causality.input, Fmi2Variability.continuous)
        getters = {
            "x": lambda: self._state[0], "y": lambda: self._state[1], "psi": lambda: self._state[2],
            "u": lambda: self._state[3], "v": lambda: self._state[4], "r": lambda: self._state[5],
            "u_r": lambda: self._relative()[0], "v_r": lambda: self._relative()[1],
            "tau_X": lambda: self._tau()[0], "tau_Y": lambda: self._tau()[1], "tau_N": lambda: self._tau()[2],
        }
        for name, unit, desc in _OUTPUTS:
            self.register_variable(UnitReal(name, unit=unit, description=desc,
                                            causality=Fmi2Causality.output,
                                            variability=Fmi2Variability.continuous,
                                            getter=getters[name], setter=None))
        self.register_variable(Boolean(
            "force_input", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
            description="false: the inner PI controller turns u_ref, v_ref, r_ref into thrust; true: the inputs "
                        "X, Y, N are the body-frame forces (saturated at tau_max_*), the controller is bypassed"))
        self._register_reals(_FORCE_INPUTS, Fmi2Causality.input, Fmi2Variability.continuous)
        self._reset_state()

    def _register_reals(self, rows, causality, variability) -> None:
        """Register (name, unit, description) rows as real variables, in order (the order fixes the
        value references)."""
        for name, unit, desc in rows:
            self.register_variable(UnitReal(name, unit=unit, description=desc, causality=causality,
                                            variability=variability))

    # ------------------------------------------------------------------ FMI life cycle
    def exit_initialization_mode(self):
        self._reset_state()

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self._minv is None:
            self._update_mass()
        if step_size <= 0.0:
            return True
        h_max = self.max_step if self.max_step > 0.0 else 0.005
        n = max(1, int(math.ceil(step_size / h_max - 1e-9)))
        h = step_size / n
        s = np.asarray(self._state, float)
        for i in range(n):
            s = rk4_step(lambda t, x: np.asarray(self._rhs(x)), current_time + i * h, s, h)
        if not all(math.isfinite(a) for a in s):
            return False
        self._state = s
        return True

    # ------------------------------------------------------------------ model
    def _reset_state(self):
        self._state = [self.x0, self.y0, self.psi0, self.u0, self.v0, self.r0, 0.0, 0.0, 0.0]
        self._update_mass()

    def _update_mass(self):
        m, xg = self.m, self.xg
        a, b, c = m - self.X_udot, m - self.Y_vdot, m * xg - self.Y_rdot
        d, e = m * xg - self.N_vdot, self.Iz - self.N_rdot
        det = b * e - c * d
        # M = [[a, 0, 0], [0, b, c], [0, d, e]]
        self._m = (a, b, c, d, e)
        self._minv = (1.0 / a, e / det, -c / det, -d / det, b / det)

    def _current_body(self, psi):
        vc, beta = self.current_speed, self.current_direction
        return vc * math.cos(beta - psi), vc * math.sin(beta - psi)

    def _relative(self):
        uc, vc = self._current_body(self._state[2])
        return self._state[3] - uc, self._state[4] - vc

    def _cd(self, u, v, r):
        """(C(nu) + D) nu for a velocity nu relative to the water (C = C_RB + C_A, Fossen 3 DOF)."""
        m, xg = self.m, self.xg
        a2 = self.Y_vdot * v + 0.5 * (self.Y_rdot + self.N_vdot) * r  # added-mass Coriolis coefficients
        # C_RB(nu) nu
        c1 = -m * (xg * r + v) * r
        c2 = m * u * r
        c3 = m * (xg * r + v) * u - m * u * v
        # C_A(nu) nu
        c1 += a2 * r
        c2 += -self.X_udot * u * r
        c3 += -a2 * u + self.X_udot * u * v
        # D nu
        return (c1 + self.d11 * u,
                c2 + self.d22 * v + self.d23 * r,
                c3 + self.d32 * v + self.d33 * r)

    def _control(self, s):
        """Saturated and unsaturated thrust for the state s and the current inputs."""
        if self.force_input:  # the inputs are the forces: no controller (its integrator stays at rest)
            cmd = (self.X, self.Y, self.N)
            sat = (min(max(cmd[0], -self.tau_max_X), self.tau_max_X),
                   min(max(cmd[1], -self.tau_max_Y), self.tau_max_Y),
                   min(max(cmd[2], -self.tau_max_N), self.tau_max_N))
            return sat, cmd, (0.0, 0.0, 0.0)
        psi, u, v, r = s[2], s[3], s[4], s[5]
        uc, vc = self._current_body(psi)
        if self.track_ground_velocity:
            eu, ev = self.u_ref - u, self.v_ref - v
            fu, fv = self.u_ref - uc, self.v_ref - vc  # reference relative to the water, for the feedforward
        else:
            eu, ev = self.u_ref - (u - uc), self.v_ref - (v - vc)
            fu, fv = self.u_ref, self.v_ref
        er = self.r_ref - r
        ff = self._cd(fu, fv, self.r_ref)
        w1 = self.Kp_u * eu + self.Ki_u * s[6]
        w2 = self.Kp_v * ev + self.Ki_v * s[7]
        w3 = self.Kp_r * er + self.Ki_r * s[8]
        ma, mb, mc, md, me = self._m
        cmd = (ff[0] + ma * w1, ff[1] + mb * w2 + mc * w3, ff[2] + md * w2 + me * w3)
        sat = (min(max(cmd[0], -self.tau_max_X), self.tau_max_X),
               min(max(cmd[1], -self.tau_max_Y), self.tau_max_Y),
               min(max(cmd[2], -self.tau_max_N), self.tau_max_N))
        return sat, cmd, (eu, ev, er)

    def _tau(self):
        if self._minv is None:
            self._update_mass()
        return self._control(self._state)[0]

    def _rhs(self, s):
        psi, u, v, r = s[2], s[3], s[4], s[5]
        tau, cmd, err = self._control(s)
        uc, vc = self._current_body(psi)
        ur, vr = u - uc, v - vc
        cd = self._cd(ur, vr, r)
        f1, f2, f3 = tau[0] - cd[0], tau[1] - cd[1], tau[2] - cd[2]
        ia, i22, i23, i32, i33 = self._minv
        # nu_dot = M^-1 (tau - C(nu_r) nu_r - D nu_r) + nu_c_dot
        du = ia * f1 + r * vc
        dv = i22 * f2 + i23 * f3 - r * uc
        dr = i32 * f2 + i33 * f3
        # back-calculation anti-windup in acceleration units: M^-1 (tau - tau_cmd)
        if self.force_input:
            cpsi, spsi = math.cos(psi), math.sin(psi)
            return [cpsi * u - spsi * v, spsi * u + cpsi * v, r, du, dv, dr, 0.0, 0.0, 0.0]
        g1, g2, g3 = tau[0] - cmd[0], tau[1] - cmd[1], tau[2] - cmd[2]
        a1, a2, a3 = ia * g1, i22 * g2 + i23 * g3, i32 * g2 + i33 * g3
        dz = (err[0] + self.K_aw * a1 / self.Ki_u if self.Ki_u != 0.0 else 0.0,
              err[1] + self.K_aw * a2 / self.Ki_v if self.Ki_v != 0.0 else 0.0,
              err[2] + self.K_aw * a3 / self.Ki_r if self.Ki_r != 0.0 else 0.0)
        cpsi, spsi = math.cos(psi), math.sin(psi)
        return [cpsi * u - spsi * v, spsi * u + cpsi * v, r, du, dv, dr, dz[0], dz[1], dz[2]]

    # ------------------------------------------------------------------ model description
    def to_xml(self, model_options=dict()) -> Element:
        root = super().to_xml(model_options)
        defs = Element("UnitDefinitions")
        used = sorted({v.unit for v in self.vars.values() if getattr(v, "unit", None)})
        for name in used:
            unit = SubElement(defs, "Unit", name=name)
            SubElement(unit, "BaseUnit", {k: str(e) for k, e in UNITS[name].items()})
        # schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, DefaultExperiment, ...
        root.insert(list(root).index(root.find("CoSimulation")) + 1, defs)

        # ModelStructure: direct feedthrough only from the commands to the thrust; every output is an
        # initial unknown (initial="calculated", from the initial-state parameters and the inputs)
        index = {v.name: i + 1 for i, v in enumerate(self.vars.values())}
        inputs = " ".join(str(index[name]) for name, _, _ in _INPUTS + _FORCE_INPUTS)
        structure = root.find("ModelStructure")
        for node in structure.find("Outputs"):
            name = list(self.vars.values())[int(node.get("index")) - 1].name
            node.set("dependencies", inputs if name.startswith("tau_") else "")
        initial = SubElement(structure, "InitialUnknowns")
        for name, _, _ in _OUTPUTS:
            SubElement(initial, "Unknown", index=str(index[name]))
        return root
