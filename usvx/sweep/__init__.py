"""Sweeps: parameter grids and Monte-Carlo studies over a base scenario (each point one experiment
of docs/method.md sections 1-6).

grid.py (sweep files -> resolved points; the format is usvx.spec.sweep), store.py (the per-point
results on disk), execute.py (local processes or Dask), report.py (summary table, robustness
fractions, plots).
"""
