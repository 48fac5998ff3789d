"""Classical fourth-order Runge-Kutta: the one integration step every usvx integrator uses.

Written with arithmetic only, so it serves floats, numpy arrays and CasADi symbols alike
(docs/method.md section 6.1).
"""
from __future__ import annotations


def rk4_step(f, t, x, h):
    """x(t + h) for x_dot = f(t, x), one classical RK4 step of length h (f is called at t, t + h/2, t + h)."""
    k1 = f(t, x)
    k2 = f(t + h / 2, x + h / 2 * k1)
    k3 = f(t + h / 2, x + h / 2 * k2)
    k4 = f(t + h, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
