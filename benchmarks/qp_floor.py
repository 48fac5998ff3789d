"""The tube QP's floor: DAQP's own C library on the QPs of a run, beside usvx's step (docs/method.md 5.1).

    python benchmarks/qp_floor.py [scenario] [--horizons 20,80] [--repeats 7]

For each horizon, the closed loop of the scenario runs once and every QP that usvx solved (the samples
where x = 0 is not feasible) is kept: its (e, reference window) and, from usvx's data Function, its
matrices H (fixed), A = the dynamics rows (A_d, B_d, -I per interval) and the bounds. Then, in one
process and interleaved QP by QP, `repeats` passes over them in the run's order time:

- floor: DAQP's C library (the libdaqp and headers that the casadi wheel ships: the DAQP that usvx's
  plugin calls; no other package) called from C on the 123-variable form (N = 20; DAQP takes H and A
  dense), set up once with H; per QP only the changed data is given (A and the bounds, update_ldp),
  and the solve starts warm from the previous QP's working set. Timed inside C (clock_gettime), so no
  Python is in the figure. Its parts are printed too: the data update, the re-activation of the
  working set (the dynamics rows are always in it), the iterations;
- usvx: `TubeMpc.solve(e, window)`, the controller's whole solved step (zero check and bounds, A_d and
  B_d, the QP, the checks), timed by perf_counter: the structured path (usvx/control/c/tube_qp.c),
  and the same step through DAQP's CasADi plugin (the path before issue 22).

Prints per horizon the medians over the QPs (each QP's median over the passes), the ratios to the
floor, and the largest |x_usvx - x_floor| (the same QP solved twice: it must be round-off).
A benchmark, not a test: the figures depend on the machine and its load. Needs a C compiler (cc);
without one it says so and exits 0. The scenario's own qp_solver is used (paper.yaml: daqp).
"""
from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SHIM = r"""
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "daqp/api.h"
#include "daqp/utils.h"

typedef struct { DAQPProblem qp; DAQPWorkspace work; DAQPSettings settings; int *sense0; } floor_t;

static double now_us(void){ struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec*1e6 + t.tv_nsec*1e-3; }

/* H: n x n (column-major = row-major, symmetric); A: (m - n) x n row-major; bounds [simple; general] */
floor_t* floor_new(int n, int m, const double* H, const double* A, const double* bu, const double* bl){
    floor_t* f = calloc(1, sizeof(floor_t));
    f->qp.n = n; f->qp.m = m; f->qp.ms = n;
    f->qp.H = malloc(sizeof(double)*n*n); memcpy(f->qp.H, H, sizeof(double)*n*n);
    f->qp.f = NULL;
    f->qp.A = malloc(sizeof(double)*(m-n)*n); memcpy(f->qp.A, A, sizeof(double)*(m-n)*n);
    f->qp.bupper = malloc(sizeof(double)*m); memcpy(f->qp.bupper, bu, sizeof(double)*m);
    f->qp.blower = malloc(sizeof(double)*m); memcpy(f->qp.blower, bl, sizeof(double)*m);
    f->qp.sense = calloc(m, sizeof(int));
    daqp_default_settings(&f->settings);
    f->settings.iter_limit = 2000;
    f->work.settings = &f->settings;
    if (setup_daqp(&f->qp, &f->work, NULL) < 0) return NULL;
    return f;
}

/* one QP: new A and bounds; warm: keep the working set of the previous solve. x: n. Returns the exit flag;
   *us: the time in here (the update of the data, the re-activation of the working set, the iterations). */
int floor_solve(floor_t* f, const double* A, const double* bu, const double* bl, int warm, double* x, double* us){
    double t0 = now_us();
    DAQPWorkspace* work = &f->work, *w = work;
    int m = f->qp.m, n = f->qp.n;
    memcpy(f->qp.A, A, sizeof(double)*(m-n)*n);
    memcpy(f->qp.bupper, bu, sizeof(double)*m);
    memcpy(f->qp.blower, bl, sizeof(double)*m);
    int keep[m];
    for (int i = 0; i < m; i++) keep[i] = warm ? (w->sense[i] & (ACTIVE | LOWER)) : 0;
    int flag = update_ldp(UPDATE_M + UPDATE_d + UPDATE_sense, w);   /* sense back to the problem's */
    if (flag < 0) { *us = now_us() - t0; return flag; }
    for (int i = 0; i < m; i++) if (!IS_IMMUTABLE(i)) w->sense[i] = (w->sense[i] & ~(ACTIVE | LOWER)) | keep[i];
    double t1 = now_us();
    reset_daqp_workspace(w);
    flag = activate_constraints(w);
    double t2 = now_us(); int na = w->n_active;          /* the equalities and (warm) the previous working set */
    DAQPResult res; res.x = x; res.lam = NULL;
    if (flag >= 0) { daqp_solve(&res, w); flag = res.exitflag; }
    *us = now_us() - t0;
    us[1] = t1 - t0; us[2] = t2 - t1; us[3] = na; us[4] = w->iterations; us[5] = w->n_active;
    return flag;
}
"""


def build_shim(folder: Path) -> ctypes.CDLL | None:
    """Compile the shim against CasADi's DAQP (its headers and libdaqp); None without a compiler."""
    cc = shutil.which("cc")
    if cc is None:
        return None
    root = Path(ca.__file__).parent
    src, lib = folder / "qp_floor.c", folder / "qp_floor.so"
    src.write_text(SHIM)
    subprocess.run([cc, "-O2", "-fPIC", "-shared", f"-I{root / 'include'}", str(src), "-o", str(lib),
                    f"-L{root}", "-ldaqp", f"-Wl,-rpath,{root}"], check=True)
    so = ctypes.CDLL(str(lib))
    P = ctypes.POINTER(ctypes.c_double)
    so.floor_new.restype = ctypes.c_void_p
    so.floor_new.argtypes = [ctypes.c_int, ctypes.c_int, P, P, P, P]
    so.floor_solve.restype = ctypes.c_int
    so.floor_solve.argtypes = [ctypes.c_void_p, P, P, P, ctypes.c_int, P, ctypes.c_void_p]
    return so


def ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def record_qps(sc, horizon: int):
    """Build and run the scenario at `horizon`; the TubeMpc and the (e, window) of every solved QP."""
    from usvx.experiment.build import build
    from usvx.experiment.run import run

    sc = sc.model_copy(deep=True)
    sc.mpc.horizon = horizon
    exp = build(sc)
    mpc = exp.controller.mpc
    inner, qps = mpc.solve, []

    def solve(e, window):
        plan = inner(e, window)
        if plan.solver_called:
            qps.append((np.array(e, float), np.array(window, float)))
        return plan

    mpc.solve = solve
    run(exp)
    mpc.solve = inner
    return mpc, qps


def qp_data(mpc, e, window):
    """(A dense (3N x nv) row-major, upper and lower bounds [simple; general]) of one QP."""
    A, lb, ub, _ = mpc.functions.run_data(e, window.T, mpc.p)
    A = np.ascontiguousarray(np.asarray(ca.DM(A).full(), float))
    z = np.zeros(A.shape[0])
    return A, np.concatenate([np.asarray(ub).ravel(), z]), np.concatenate([np.asarray(lb).ravel(), z])


def measure(so, mpc, qps, repeats: int) -> dict:
    """Interleaved, QP by QP: the floor, usvx's step (structured where it applies) and usvx's step through
    DAQP's plugin (the path before issue 22); medians per QP over the passes, then over the QPs."""
    data = [qp_data(mpc, e, w) for e, w in qps]
    H = np.ascontiguousarray(np.asarray(mpc.H.full(), float))
    n = H.shape[0]
    A0, bu0, bl0 = data[0]
    f = so.floor_new(n, len(bu0), ptr(H), ptr(A0), ptr(bu0), ptr(bl0))
    x, us = np.zeros(n), (ctypes.c_double * 6)()
    structured = mpc.structured
    t = np.zeros((3, repeats, len(qps)))  # floor, usvx, usvx through the plugin
    parts = np.zeros((repeats, len(qps), 5))
    dx, flags = 0.0, set()
    for r in range(repeats):
        for i, ((e, w), (A, bu, bl)) in enumerate(zip(qps, data)):
            plan = mpc.solve(e, w)
            t[1, r, i] = plan.solve_time_us
            mpc.structured = None
            t[2, r, i] = mpc.solve(e, w).solve_time_us
            mpc.structured = structured
            flags.add(so.floor_solve(f, ptr(A), ptr(bu), ptr(bl), 1, ptr(x), us))
            t[0, r, i], parts[r, i] = us[0], us[1:]
            if r == 0:
                dx = max(dx, float(np.max(np.abs(x[mpc.ie] - plan.e_bar))), float(np.max(np.abs(x[mpc.iw] - plan.omega_bar))))
    floor, usvx, plugin = np.median(t, axis=1)
    part = np.median(parts, axis=(0, 1))
    return {"qps": len(qps), "n": n, "floor_us": float(np.median(floor)), "usvx_us": float(np.median(usvx)),
            "plugin_us": float(np.median(plugin)), "ratio": float(np.median(usvx) / np.median(floor)),
            "ratio_plugin": float(np.median(plugin) / np.median(floor)), "update_us": part[0], "activate_us": part[1],
            "active": part[4], "iterations": part[3], "max_dx": dx, "flags": sorted(flags),
            "fallbacks": None if structured is None else structured.fallbacks}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper.yaml"))
    ap.add_argument("--horizons", default="20,80")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    from usvx.spec.scenario import load_scenario

    sc, _ = load_scenario(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        so = build_shim(Path(tmp))
        if so is None:
            print("qp_floor: no C compiler (cc) found; nothing measured")
            return 0
        for N in (int(h) for h in args.horizons.split(",")):
            mpc, qps = record_qps(sc, N)
            if not qps:
                print(f"N = {N}: no QP was solved in this run")
                continue
            m = measure(so, mpc, qps, args.repeats)
            path = "structured (tube_qp.c)" if mpc.structured is not None else "DAQP's plugin (no structured path here)"
            print(f"N = {N}, {m['n']} variables, {m['qps']} solved QPs x {args.repeats} passes, interleaved; medians per QP:")
            print(f"  floor, DAQP's C warm-started     {m['floor_us']:8.1f} us  (data update {m['update_us']:.1f} us, "
                  f"re-activating the working set {m['activate_us']:.1f} us, {m['active']:.0f} active at the end, "
                  f"{m['iterations']:.0f} iterations; exit flags {m['flags']})")
            print(f"  usvx step, {path:28s} {m['usvx_us']:8.1f} us  ratio to the floor {m['ratio']:.2f}"
                  f"  (fallbacks to the plugin: {m['fallbacks']})")
            print(f"  usvx step through DAQP's plugin   {m['plugin_us']:8.1f} us  ratio to the floor {m['ratio_plugin']:.2f}"
                  f"  (the path before issue 22)")
            print(f"  max |x_usvx - x_floor| {m['max_dx']:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
