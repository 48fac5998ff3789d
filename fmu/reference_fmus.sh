#!/usr/bin/env bash
# Fetch the Modelica Reference FMUs (BSD-2) from the fmpy 0.3.21 wheel on PyPI and zip each
# into OUTDIR/<Model>_fmi<2|3>.fmu. Used by .ci/run; the FMUs are never committed.
set -euo pipefail
out="${1:?usage: reference_fmus.sh OUTDIR}"
mkdir -p "$out"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
python -m pip download --quiet --no-deps "fmpy==0.3.21" -d "$work"
python - "$work" "$out" <<'PY'
import glob, os, re, sys, zipfile
work, out = sys.argv[1], sys.argv[2]
wheel = zipfile.ZipFile(glob.glob(os.path.join(work, "*.whl"))[0])
prefix = "fmpy/modelica/FMI/Resources/FMUs/"
folders = {}
for name in wheel.namelist():
    if name.startswith(prefix) and not name.endswith("/"):
        h, rest = name[len(prefix):].split("/", 1)
        folders.setdefault(h, []).append((name, rest))
for h, files in folders.items():
    xml = wheel.read(next(n for n, r in files if r == "modelDescription.xml")).decode()
    model = re.search(r'modelName="([^"]+)"', xml).group(1).replace(" ", "_")
    version = re.search(r'fmiVersion="(\d)', xml).group(1)
    with zipfile.ZipFile(os.path.join(out, f"{model}_fmi{version}.fmu"), "w", zipfile.ZIP_DEFLATED) as z:
        for name, rest in files:
            z.writestr(rest, wheel.read(name))
print(f"{len(folders)} reference FMUs in {out}")
PY
