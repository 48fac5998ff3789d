"""I/O of a run (its quantities: docs/method.md section 6): atomic writes (atomic.py),
output files (outputs.py), metrics (metrics.py), plots (plots.py), and runner.py, the code path
from a built experiment to its files shared by `usvx run` and sweeps."""
