"""Calling a CasADi Function from numpy without conversions (docs/method.md section 6.1): its numpy buffers.

A Function called with numpy arrays converts every argument to a DM and every result back, which costs
more than evaluating a small Function. `Evaluator(f)` binds numpy arrays to f's inputs and outputs once
(`Function.buffer`) and then only copies the arguments in and the results out. The numbers are those of
`f(*args)`: the same evaluation. Functions with a sparse input or output are called the ordinary way.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


class Evaluator:
    """f(*args) -> list of numpy arrays (each output in its shape), through f's buffers."""

    def __init__(self, f: ca.Function):
        self.f = f
        dense = all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and \
            all(f.sparsity_out(i).is_dense() for i in range(f.n_out()))
        self._buffer = None
        if dense:
            self._ins = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
            self._outs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
            self._shapes = [(f.size1_out(i), f.size2_out(i)) for i in range(f.n_out())]
            self._buffer, self._trigger = f.buffer()
            for i, a in enumerate(self._ins):
                self._buffer.set_arg(i, memoryview(a))
            for i, a in enumerate(self._outs):
                self._buffer.set_res(i, memoryview(a))

    def __call__(self, *args) -> list[np.ndarray]:
        if self._buffer is None:
            return [np.asarray(o) for o in self.f.call([ca.DM(a) if not isinstance(a, ca.DM) else a for a in args])]
        for dst, a in zip(self._ins, args):
            if isinstance(a, np.ndarray) and a.ndim == 1:
                dst[:] = a
            else:
                dst[:] = np.ravel(a, order="F")
        self._trigger()
        return [o.reshape(s, order="F").copy() for o, s in zip(self._outs, self._shapes)]
