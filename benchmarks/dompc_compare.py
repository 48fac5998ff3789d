"""usvx's controller step against a do-mpc NMPC on the paper's scenario, measured in the same run
(docs/method.md sections 5.1 and 9: the same cost, horizon, sampling time and constraints).

    pip install -e .[bench]        # do-mpc, the optional `bench` extra
    python benchmarks/dompc_compare.py [scenario] [--steps N]

The do-mpc controller is a nonlinear MPC of eq. 1 without the disturbance (it does not know it):
states eta = [x, y, psi], inputs nu = [u, v, r] held over each sample, orthogonal collocation
(Radau, degree 2, do-mpc's default) and IPOPT. The reference (eta_bar, nu_bar) is usvx's own
(the filtered command at the samples, a time-varying parameter over the horizon). Cost per
interval dt/2 (e^T Q e + (nu - nu_bar)^T R (nu - nu_bar)) with e = eta - eta_bar, terminal cost
1/2 e_N^T P e_N (section 5.1); |e_i| <= error_max and the velocity limits on nu - nu_bar
(`velocity_bounds_on: deviation`, paper.yaml) or on nu (`absolute`). The plant is eq. 1 with the
scenario's disturbance, integrated by RK4 on usvx's fine grid (simulation.substeps per sample).

Timed: each do-mpc `make_step` (one NLP solve, warm-started from the previous one), and usvx's
controller call per step (usvx.studies.bench.bench_controller: linearization, tightening and
QP). Prints both medians and their ratio, and the tracking error of both runs. A benchmark, not
a test: figures depend on the machine and its load. Without do-mpc installed it says so and
exits 0.
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _import_do_mpc():
    with warnings.catch_warnings():  # do-mpc warns about its optional features (ONNX, OPC UA, torch)
        warnings.simplefilter("ignore")
        try:
            import do_mpc
        except ImportError:
            return None
    return do_mpc


def dompc_run(exp, do_mpc, n_steps: int) -> dict:
    """The closed loop with a do-mpc NMPC; every make_step timed (us)."""
    import casadi as ca

    from usvx.spec.scenario import as_matrix

    sc = exp.scenario
    N, dt, S = sc.mpc.horizon, sc.mpc.dt, sc.simulation.substeps
    Q, R, P = (as_matrix(m) for m in (sc.gains.Q, sc.gains.R, sc.gains.P))
    E = np.asarray(sc.constraints.error_max, float)
    vmin, vmax = (np.asarray(v, float) for v in (sc.constraints.velocity_min, sc.constraints.velocity_max))
    deviation = sc.constraints.velocity_bounds_on == "deviation"
    eta_bar = exp.ref.eta_bar[::2 * S]  # at the samples (the grid spans the run plus one horizon)
    nu_bar = exp.ref.nu_bar[::2 * S]

    model = do_mpc.model.Model("continuous")
    eta = model.set_variable("_x", "eta", (3, 1))
    nu = model.set_variable("_u", "nu", (3, 1))
    ref = model.set_variable("_tvp", "eta_bar", (3, 1))
    nuref = model.set_variable("_tvp", "nu_bar", (3, 1))
    c, s = ca.cos(eta[2]), ca.sin(eta[2])
    model.set_rhs("eta", ca.vertcat(c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]))
    e, om = eta - ref, nu - nuref
    model.set_expression("stage", dt / 2 * (e.T @ Q @ e + om.T @ R @ om))
    model.set_expression("terminal", 0.5 * e.T @ P @ e)
    model.set_expression("e", e)
    model.set_expression("omega", om)
    model.setup()

    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = dt
    mpc.settings.state_discretization = "collocation"
    mpc.settings.collocation_type = "radau"
    mpc.settings.collocation_deg = 2
    mpc.settings.collocation_ni = 1
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    mpc.set_objective(lterm=model.aux["stage"], mterm=model.aux["terminal"])
    mpc.set_rterm(nu=np.zeros(3))
    mpc.set_nl_cons("e_hi", model.aux["e"], ub=E)
    mpc.set_nl_cons("e_lo", -model.aux["e"], ub=E)
    if deviation:
        mpc.set_nl_cons("omega_hi", model.aux["omega"], ub=vmax)
        mpc.set_nl_cons("omega_lo", -model.aux["omega"], ub=-vmin)
    else:
        mpc.bounds["lower", "_u", "nu"] = vmin
        mpc.bounds["upper", "_u", "nu"] = vmax
    tvp = mpc.get_tvp_template()
    k_now = [0]

    def tvp_fun(t_now):
        k = k_now[0]
        for j in range(N + 1):
            tvp["_tvp", j, "eta_bar"] = eta_bar[k + j]
            tvp["_tvp", j, "nu_bar"] = nu_bar[k + j]
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    with warnings.catch_warnings():  # do-mpc's own checks call numpy on CasADi values (CasADi 3.8 warns once)
        warnings.simplefilter("ignore", FutureWarning)
        mpc.setup()

    x = np.asarray(sc.vessel.initial_pose, float).copy()
    mpc.x0 = x.reshape(3, 1)
    mpc.u0 = nu_bar[0].reshape(3, 1)
    mpc.set_initial_guess()
    times, errors, failed = [], [], 0
    for k in range(n_steps):
        k_now[0] = k
        errors.append(x - eta_bar[k])
        t0 = time.perf_counter()
        u = np.asarray(mpc.make_step(x.reshape(3, 1))).ravel()
        times.append(time.perf_counter() - t0)
        failed += not mpc.solver_stats["success"]
        x = _rk4_interval(exp, k, x, u)
    errors.append(x - eta_bar[n_steps])
    e = np.asarray(errors)
    t = np.asarray(times) * 1e6
    return {"median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95)), "steps": n_steps,
            "not_converged": int(failed), "rms_error": np.sqrt(np.mean(e**2, axis=0)).tolist(),
            "max_abs_error": np.abs(e).max(axis=0).tolist(), "loop_s": float(np.sum(times))}


def _rk4_interval(exp, k: int, eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """eq. 1 over sample interval k: nu held, the disturbance at usvx's half-substep nodes."""
    S, h = exp.substeps, exp.scenario.mpc.dt / exp.substeps
    d = exp.d[2 * S * k:2 * S * (k + 1) + 1]

    def f(x, dk):
        c, s = np.cos(x[2]), np.sin(x[2])
        return np.array([c * nu[0] - s * nu[1], s * nu[0] + c * nu[1], nu[2]]) + dk

    x = eta.copy()
    for j in range(S):
        k1 = f(x, d[2 * j])
        k2 = f(x + h / 2 * k1, d[2 * j + 1])
        k3 = f(x + h / 2 * k2, d[2 * j + 1])
        k4 = f(x + h * k3, d[2 * j + 2])
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.yaml"))
    ap.add_argument("--steps", type=int, default=None, help="Samples to run (default: the scenario's, 200).")
    ap.add_argument("--repeats", type=int, default=3, help="usvx: closed-loop runs timed (default 3).")
    args = ap.parse_args(argv)
    do_mpc = _import_do_mpc()
    if do_mpc is None:
        print("do-mpc is not installed (pip install -e .[bench]): nothing to compare")
        return 0

    from usvx.errors import FieldError, InputError
    from usvx.experiment import build
    from usvx.studies.bench import bench_controller
    from usvx.spec.scenario import load_scenario

    try:
        sc, _ = load_scenario(args.scenario)
        exp = build(sc)
    except (InputError, FieldError) as err:
        print(f"error: {getattr(err, 'field', '') and err.field + ': '}{err}", file=sys.stderr)
        return 2
    exp.close()
    n = exp.n_steps if args.steps is None else args.steps
    if not 1 <= n <= exp.n_steps:
        print(f"error: --steps: between 1 and {exp.n_steps}, got {n}", file=sys.stderr)
        return 2

    d = dompc_run(exp, do_mpc, n)
    u = bench_controller(sc, sc.mpc.horizon, sc.mpc.qp_solver, repeats=args.repeats)
    um = build_and_metrics(sc)
    print(f"{sc.name}: N = {sc.mpc.horizon}, dt = {sc.mpc.dt} s, {n} steps (do-mpc {do_mpc.__version__}, "
          f"usvx {sc.controller.kind} MPC on {sc.mpc.qp_solver})")
    print(f"{'controller':<26} {'median us':>10} {'p95 us':>10} {'steps':>6}  rms error [x, y, psi]")
    print(f"{'do-mpc NMPC (IPOPT)':<26} {d['median_us']:>10.1f} {d['p95_us']:>10.1f} {d['steps']:>6}  "
          f"{', '.join(f'{v:.4f}' for v in d['rms_error'])}"
          + (f"  ({d['not_converged']} steps not converged)" if d["not_converged"] else ""))
    print(f"{'usvx ' + sc.controller.kind + ' MPC':<26} {u['median_us']:>10.1f} {u['p95_us']:>10.1f} {u['steps']:>6}  "
          f"{', '.join(f'{v:.4f}' for v in um['rms_error'])}")
    print(f"ratio (do-mpc / usvx, per-step medians): {d['median_us'] / u['median_us']:.1f}x")
    # usvx returns x = 0 without a solver where the bounds admit it (docs/method.md 5.1): the steps that
    # ran the QP solver, apart
    print(f"usvx steps that ran the QP solver: {u['solved']} of {u['steps']}, median {u['solved_median_us']:.1f} us; "
          f"ratio on those: {d['median_us'] / u['solved_median_us']:.1f}x")
    return 0


def build_and_metrics(sc) -> dict:
    """usvx's own run of the scenario (its metrics, for the tracking error printed beside do-mpc's)."""
    from usvx.experiment import build, run
    from usvx.io.metrics import compute

    exp = build(sc)
    return compute(exp, run(exp))


if __name__ == "__main__":
    sys.exit(main())
