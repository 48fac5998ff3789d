"""The README's commands of "The controller as an FMU, run by other co-simulation masters", run as
written (read from README.md) in a fresh folder: export-system, then libcosimpy (which must print the
vessel's last pose, its log at warnings) and ecos (copied out of the ecospy wheel); both against
`usvx run`'s own final pose."""
import csv
import json
import re
import subprocess

import pytest
import yaml

from conftest import ROOT, import_ecospy, usvx_in_process

README = (ROOT / "README.md").read_text()
SECTION = README[README.index("## The controller as an FMU, run by other co-simulation masters"):]
SECTION = SECTION[:SECTION.index("\n## ", 5)]


def _blocks() -> list[str]:
    """The section's indented code blocks, dedented."""
    blocks, cur = [], []
    for line in SECTION.splitlines() + [""]:
        if line.startswith("    ") or (cur and not line.strip()):
            cur.append(line[4:])
        elif cur:
            blocks.append("\n".join(cur).strip() + "\n")
            cur = []
    return [b for b in blocks if b.strip()]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """The README's export commands run in a fresh folder, and `usvx run` of paper.yaml beside them."""
    tmp = tmp_path_factory.mktemp("readme_cosim")
    (tmp / "scenarios").symlink_to(ROOT / "scenarios")
    first = _blocks()[0]
    for line in first.splitlines():
        args = line.split()
        assert args[0] == "usvx", line
        res = usvx_in_process(*args[1:], cwd=tmp)
        assert res.returncode == 0, res.stderr
    res = usvx_in_process("run", "scenarios/paper.yaml", "--out", "run", "--no-plots", "-q", cwd=tmp)
    assert res.returncode == 0, res.stderr
    return tmp


def _final_pose(folder) -> list[float]:
    m = json.loads((folder / "run" / "metrics.json").read_text())
    pose = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())["command"]["pose"]
    return [p + e for p, e in zip(pose, m["final_error"])]


def test_the_libcosimpy_command_prints_the_pose_usvx_ran_to(folder):
    block = next(b for b in _blocks() if b.startswith("python - <<'EOF'"))
    res = subprocess.run(["bash", "-c", block], cwd=folder, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    found = re.search(r"pose at t = 20 s \[x, y, psi\]: \[([^\]]+)\]", res.stdout)
    assert found, res.stdout
    pose = [float(x) for x in found.group(1).split(",")]
    assert pose == pytest.approx(_final_pose(folder), abs=5e-4)  # the four digits the README states
    assert "[debug]" not in res.stdout + res.stderr and "[info]" not in res.stdout + res.stderr


def test_the_ecos_commands_work_as_written(folder):
    import_ecospy()  # skip on a bare machine without ecospy (or libtbb12), fail under CI
    block = next(b for b in _blocks() if b.startswith("cp "))
    res = subprocess.run(["bash", "-e", "-c", block], cwd=folder, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    with open(folder / "system.csv") as f:
        rows = list(csv.reader(f, skipinitialspace=True))
    head, last = [h.strip() for h in rows[0]], rows[-1]
    pose = [float(last[head.index(f"plant::{v}[REAL]")]) for v in ("x", "y", "psi")]
    assert float(last[head.index("time")]) == pytest.approx(19.99)  # the last step's start: 0.01 s before 20
    assert pose == pytest.approx(_final_pose(folder), abs=2e-3)  # 0.01 s before the end
