"""How long the sweep plots take (of the metrics of docs/method.md sections 5-6): `usvx.sweep.report.plots` on a
finished sweep's summary, and on a synthetic summary of N points made from it.

    python benchmarks/plots.py OUT [--points 10000]

OUT is a sweep's output folder (sweep.json, summary.parquet), e.g. of scenarios/sweep_montecarlo.yaml.
The synthetic summary repeats OUT's rows to N points with new seeds, new draws of every JSON-vector axis
and every float metric scaled by a lognormal factor (sigma 0.05): the shape of an N-point Monte-Carlo
sweep. Figures are drawn into a temporary folder. Prints the wall time of each; nothing is asserted.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from usvx.sweep import report


def synthetic(df: pd.DataFrame, axes: list[str], n: int, seed: int = 0) -> pd.DataFrame:
    """df's rows repeated to n, with seeds 0..n-1, fresh vector draws on the axes and jittered metrics."""
    rng = np.random.default_rng(seed)
    big = pd.concat([df] * int(np.ceil(n / len(df))), ignore_index=True).iloc[:n].copy()
    big["point"] = big["seed"] = big["repeat"] = np.arange(n)
    big["id"] = [f"{i:016x}" for i in range(n)]
    for a in axes:
        first = big[a].iloc[0]
        if isinstance(first, str) and first.startswith("["):
            width = len(json.loads(first))
            big[a] = [json.dumps(list(v)) for v in rng.uniform(-0.05, 0.05, (n, width))]
    for c in big.columns:
        if c not in ("point", "seed", "repeat", "wall_time_s") and pd.api.types.is_float_dtype(big[c]):
            big[c] = big[c] * rng.lognormal(0.0, 0.05, n)
    return big


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--points", type=int, default=10_000)
    args = ap.parse_args()
    meta, df = report.load(args.out)
    axes = meta["axes"]
    with tempfile.TemporaryDirectory() as tmp:
        for label, frame in ((f"{args.out} ({len(df)} points)", df),
                             (f"synthetic ({args.points} points)", synthetic(df, axes, args.points))):
            t0 = time.perf_counter()
            drawn = report.plots(frame, axes, Path(tmp) / f"plots{len(frame)}")
            dt = time.perf_counter() - t0
            sizes = ", ".join(f"{p.name} {p.stat().st_size / 1024:.0f} kB" for p in drawn.paths)
            print(f"{label}: {dt:.2f} s, {len(drawn.paths)} figures ({sizes})")


if __name__ == "__main__":
    main()
