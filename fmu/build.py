#!/usr/bin/env python3
"""Build fmu/vessel3dof.py into OUTDIR/Vessel3DOF.fmu with pythonfmu's command-line builder.

    python fmu/build.py [OUTDIR] [--check]

OUTDIR defaults to build/fmu/ under the repository root (ignored by git; the FMU is never committed).
--check also runs fmpy.validation.validate_fmu on the result and fails on any problem.
Needs the pythonfmu package (and fmpy for --check); no network.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
MODEL = HERE / "vessel3dof.py"
# usvx's own standalone files the model imports inside the FMU (packed into its resources/)
PROJECT_FILES = [ROOT / "usvx" / "model" / "integrate.py", ROOT / "usvx" / "fmi" / "units.py"]
NAME = "Vessel3DOF.fmu"


def build(outdir: str | os.PathLike = ROOT / "build" / "fmu", check: bool = False) -> Path:
    """Build the FMU into outdir and return its path."""
    outdir = Path(outdir).resolve()
    outdir.mkdir(parents=True, exist_ok=True)
    target = outdir / NAME
    if target.exists():
        target.unlink()
    # no __pycache__ next to the model source: pythonfmu imports the script to write the XML
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pythonfmu", "build", "-f", str(MODEL), "-d", str(outdir), *map(str, PROJECT_FILES)]
    res = subprocess.run(cmd, cwd=outdir, env=env, capture_output=True, text=True)
    if res.returncode != 0 or not target.is_file():
        raise RuntimeError(f"pythonfmu build failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
    if check:
        from fmpy.validation import validate_fmu

        problems = validate_fmu(str(target))
        if problems:
            raise RuntimeError(f"{target} does not validate:\n" + "\n".join(problems))
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("outdir", nargs="?", default=str(ROOT / "build" / "fmu"),
                        help="folder for Vessel3DOF.fmu (default: build/fmu/ under the repository root)")
    parser.add_argument("--check", action="store_true", help="validate the FMU with fmpy afterwards")
    args = parser.parse_args(argv)
    try:
        print(build(args.outdir, args.check))
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
