"""Estimating the velocity loop's M and D from step responses (docs/method.md section 6.6).

The model of a force-driven vessel that the velocity loop's feedforward uses (section 6.4) is the
linear 3-DOF model

    M nu_dot + D nu = tau + b,          nu = [u, v, r] (body), tau = [X, Y, N] (body),

with b a constant bias per axis (a current, a drift, an offset of the actuators). Integrating from
the start of each experiment avoids differentiating measured velocities:

    M (nu(t) - nu(0)) + D int_0^t nu ds - b t = int_0^t tau ds.

Each row of M, D and b enters one scalar equation per sample; stacking the samples of all experiments
gives one linear least-squares problem per axis with the same regressor matrix
[nu - nu(0), int nu, -t] (9 columns; 3 with `diagonal`: M and D diagonal). tau is held over each
sample interval (its integral is exact); int nu is the trapezoidal rule on the samples.

Reported: the fit error per axis, the RMS of the residual relative to the RMS of int tau_i (0 for
data from the linear model itself), and the condition number of the regressor matrix with its columns
scaled to unit length. A fit whose regressors are (nearly) dependent - an axis that was not excited,
a velocity that did not change - raises FieldError naming `field`. No I/O here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.dynamics import actuator_step

from ..errors import FieldError

MAX_CONDITION = 1e7  # above it the regressors are too close to dependent to trust the numbers


@dataclass(frozen=True)
class StepRecord:
    """One experiment sampled at the points t (n,), starting at t[0]: nu (n, 3) the body velocity at the
    points, tau (n - 1, 3) the body force held over [t_k, t_k+1]. Units: s; m/s, m/s, rad/s; N, N, N m."""

    t: np.ndarray
    nu: np.ndarray
    tau: np.ndarray
    realised: np.ndarray | None = None  # (n, 3) the force the actuators delivered at the points, body frame


@dataclass(frozen=True)
class Fit:
    """M, D (3x3), b (3,), the relative RMS residual per axis, the condition number (the worst axis's), and
    the structure; conditions: per axis (the full fit's axes share one regressor matrix)."""

    M: np.ndarray
    D: np.ndarray
    b: np.ndarray
    error: np.ndarray
    condition: float
    diagonal: bool
    samples: int
    conditions: np.ndarray | None = None


def regressors(rec: StepRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For the samples k >= 1 of one experiment: nu_k - nu_0 (m, 3), int_0^t_k nu (m, 3), t_k - t_0 (m,) and
    int_0^t_k tau (m, 3)."""
    t = np.asarray(rec.t, float)
    nu = np.asarray(rec.nu, float)
    tau = np.asarray(rec.tau, float)
    if t.ndim != 1 or nu.shape != (len(t), 3) or tau.shape != (len(t) - 1, 3):
        raise ValueError(f"a step record needs t (n,), nu (n, 3), tau (n-1, 3); got {t.shape}, {nu.shape}, "
                         f"{tau.shape}")
    dt = np.diff(t)[:, None]
    int_nu = np.cumsum(0.5 * (nu[1:] + nu[:-1]) * dt, axis=0)
    int_tau = np.cumsum(tau * dt, axis=0)
    return nu[1:] - nu[0], int_nu, t[1:] - t[0], int_tau


def fit(records, diagonal: bool = False, field: str = "plant.velocity_loop.identify",
        max_condition: float = MAX_CONDITION) -> Fit:
    """Least squares of M (nu - nu0) + D int nu - b t = int tau over all records (full 3x3 M and D, or
    diagonal). Raises FieldError(field) when the regressors are singular or ill-conditioned, or the data
    are not finite."""
    parts = [regressors(r) for r in records]
    if not parts or sum(len(p[2]) for p in parts) < 10:
        raise FieldError(field, "too few samples to fit M and D: lengthen the experiments (duration) or shorten "
                         "the communication step")
    dnu = np.vstack([p[0] for p in parts])
    inu = np.vstack([p[1] for p in parts])
    t = np.concatenate([p[2] for p in parts])
    y = np.vstack([p[3] for p in parts])
    if not (np.all(np.isfinite(dnu)) and np.all(np.isfinite(inu)) and np.all(np.isfinite(y))):
        raise FieldError(field, "the step responses contain non-finite values")
    M, D, b = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3)
    error = np.zeros(3)
    conds = np.zeros(3)
    axes = ("surge", "sway", "yaw")
    for i in range(3):
        if diagonal:
            A = np.column_stack([dnu[:, i], inu[:, i], -t])
        else:
            A = np.column_stack([dnu, inu, -t])
        cond = conds[i] = _condition(A)
        if not cond <= max_condition:
            what = (f"the {axes[i]} velocity" if diagonal else "the velocities u, v, r")
            raise FieldError(field, f"the fit of M and D is singular or ill-conditioned (condition number "
                             f"{cond:.3g} > {max_condition:.0e} for the {axes[i]} equation): {what} did not respond "
                             "to the steps in a way that tells inertia, damping and bias apart (an axis not "
                             "excited, a velocity that stays constant); raise amplitude or duration, or check "
                             "the force and velocity mapping")
        theta, *_ = np.linalg.lstsq(A, y[:, i], rcond=None)
        if diagonal:
            M[i, i], D[i, i], b[i] = theta
        else:
            M[i], D[i], b[i] = theta[0:3], theta[3:6], theta[6]
        scale = np.sqrt(np.mean(y[:, i] ** 2))
        if scale == 0.0:
            raise FieldError(field, f"no {axes[i]} force was applied: each amplitude must be > 0")
        error[i] = np.sqrt(np.mean((A @ theta - y[:, i]) ** 2)) / scale
    return Fit(M, D, b, error, float(conds.max()), diagonal, len(t), conds)


def judge(f: Fit, max_error: float = 0.1, max_condition: float = 1e4) -> list[str]:
    """What makes the fit untrustworthy, one message per finding naming the axis and what to do: a damping
    D_ii <= 0 (the model would not settle), a fit error above max_error, a condition number above
    max_condition (nearly dependent regressors: the numbers may be noise). Empty when none."""
    out = []
    names = ("surge (X)", "sway (Y)", "yaw (N)")
    for i, name in enumerate(names):
        if not f.D[i, i] > 0:
            out.append(f"{name}: the fitted damping D{i + 1}{i + 1} = {f.D[i, i]:.4g} is not positive (a linear model "
                       "that would not settle): the plant does not respond like M nu_dot + D nu = tau + b on this axis "
                       "(a lag, a saturation, a nonlinearity); set D there by hand, or lengthen the experiment "
                       "(duration) and lower the amplitude")
    for i, name in enumerate(names):
        if f.error[i] > max_error:
            out.append(f"{name}: the fit error {f.error[i]:.3g} is above {max_error:g} (identify.max_fit_error): the "
                       "linear model leaves that much of the response unexplained; check the axis for a lag or a "
                       "saturation (lower the amplitude), or treat its M and D as rough and rely on the loop's "
                       "integral action")
    conds = f.conditions if f.conditions is not None else np.full(3, f.condition)
    high = [name for name, c in zip(names, conds) if c > max_condition]
    if high:
        shared = not f.diagonal and len(high) == 3
        which = "all axes (the full fit's share their regressors)" if shared else ", ".join(high)
        out.append(f"{which}: the condition number {max(conds):.3g} is above {max_condition:g} "
                   "(identify.max_condition): the responses barely tell inertia, damping and bias apart, so M and "
                   "D may be mostly noise; raise the amplitude or the duration, or fit --diagonal")
    return out


def _condition(A: np.ndarray) -> float:
    """2-norm condition number of A with its columns scaled to unit length (inf if a column is zero)."""
    norms = np.linalg.norm(A, axis=0)
    if np.any(norms == 0) or not np.all(np.isfinite(norms)):
        return float("inf")
    s = np.linalg.svd(A / norms, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def simulate_linear(M, D, b, tau, nu0, t) -> np.ndarray:
    """The exact response of M nu_dot + D nu = tau + b to tau held over [t_k, t_k+1] (zero-order hold,
    matrix exponential): nu at the points t (n,). A reference for tests and for judging a fit."""
    from scipy.linalg import expm

    M, D = np.asarray(M, float), np.asarray(D, float)
    A = -np.linalg.solve(M, D)
    Minv = np.linalg.inv(M)
    nu = np.zeros((len(t), 3))
    nu[0] = nu0
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        # augmented exponential: [[A, Minv f], [0, 0]] gives x(h) = e^{Ah} x0 + int_0^h e^{As} ds Minv f
        E = np.zeros((4, 4))
        E[:3, :3] = A * h
        E[:3, 3] = Minv @ (np.asarray(tau[k], float) + b) * h
        P = expm(E)
        nu[k + 1] = P[:3, :3] @ nu[k] + P[:3, 3]
    return nu


@dataclass(frozen=True)
class ActuatorFit:
    """A first-order lag with a rate limit per axis (docs/method.md sections 6.6 and 10.1): time constant T (s),
    rate limit (N/s, N/s, N m/s), the RMS of the fit's residual relative to the step's amplitude, and whether
    the step reached the rate limit (False: the step was smaller than T rate, the response a pure lag, and the
    rate given is the steepest seen: a lower bound of the limit)."""

    T: np.ndarray
    rate: np.ndarray
    error: np.ndarray
    rate_reached: np.ndarray


def fit_actuator(t: np.ndarray, demand: np.ndarray, realised: np.ndarray) -> tuple[float, float, float]:
    """(T, rate, relative error) of one axis from a step of the demand (n - 1,) held over [t_k, t_k+1] and the
    realised force (n,) at the points: the rate is the steepest change of the realised force, T the least-squares
    fit of usvx.model.dynamics.actuator_step's response (golden-section search on log T)."""
    h = np.diff(t)
    rate = float(np.max(np.abs(np.diff(realised)) / h))
    amp = float(np.max(np.abs(demand))) or 1.0

    def response(T):
        out = np.empty_like(realised)
        out[0] = realised[0]
        for k in range(len(h)):
            out[k + 1] = actuator_step(out[k], demand[k], h[k], T, rate)
        return out

    def cost(logT):
        return float(np.mean((response(np.exp(logT)) - realised) ** 2))

    lo, hi = np.log(0.1 * float(np.min(h))), np.log(max(float(t[-1] - t[0]), float(np.min(h))))
    g = (np.sqrt(5) - 1) / 2
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    for _ in range(60):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    logT = a if fa < fb else b
    return float(np.exp(logT)), rate, float(np.sqrt(cost(logT)) / amp)


def fit_actuators(records) -> ActuatorFit:
    """The actuator of each axis from its own step experiment (records: zero force, then X, Y, N, each with
    `realised`)."""
    T, rate, err, reached = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, bool)
    for axis, rec in enumerate(records[1:4]):
        T[axis], rate[axis], err[axis] = fit_actuator(rec.t, rec.tau[:, axis], rec.realised[:, axis])
        reached[axis] = rate_reached(float(np.max(np.abs(rec.tau[:, axis]))), T[axis], rate[axis])
    return ActuatorFit(T, rate, err, reached)


def rate_reached(amplitude: float, T: float, rate: float) -> bool:
    """Whether a step of `amplitude` ramps at the rate limit before the lag takes over: |step| > T rate
    (with 5 % to spare: a pure lag's steepest slope is amplitude / T, the same as the limit at equality)."""
    return amplitude > 1.05 * T * rate
