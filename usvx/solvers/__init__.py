"""Numerics behind one factory: QP solvers (CasADi conic plugins)."""
