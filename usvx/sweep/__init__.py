"""Sweeps: parameter grids and Monte-Carlo studies over a base scenario.

grid.py (sweep files -> resolved points), execute.py (local processes or Dask),
report.py (summary table, robustness fractions, plots).
"""
