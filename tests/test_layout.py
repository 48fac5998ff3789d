"""The rules that hold the layout together (README "Layout"), checked on the source itself.

- model/ and control/ import nothing from spec/, io/ or the CLI;
- every module's docstring cites docs/method.md, and every section it cites exists there;
- nothing in the repository cites a file outside it (the restated method lives in docs/method.md).
"""
from __future__ import annotations

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "usvx"
MODULES = sorted(PACKAGE.rglob("*.py"))


def _imports(path: Path, source: str | None = None) -> set[str]:
    """Absolute names of the usvx modules imported by path (relative imports resolved)."""
    tree = ast.parse(path.read_text() if source is None else source)
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = list(package[:len(package) - node.level + 1]) if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)
    return {n for n in names if n == "usvx" or n.startswith("usvx.")}


@pytest.mark.parametrize("layer", ["model", "control"])
def test_numerics_import_nothing_from_the_file_format_io_or_cli(layer):
    forbidden = ("usvx.spec", "usvx.io", "usvx.cli", "usvx.experiment", "usvx.sweep")
    for path in sorted((PACKAGE / layer).rglob("*.py")):
        bad = sorted(n for n in _imports(path) if n.startswith(forbidden))
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_the_import_check_sees_relative_and_nested_imports():
    """The checker itself: relative imports of the schema from control/, at any depth, are found."""
    source = "from ..spec.scenario import Scenario\ndef f():\n    from ..experiment import columns\n"
    names = _imports(PACKAGE / "control" / "mpc.py", source)
    assert {"usvx.spec.scenario", "usvx.experiment.columns"} <= names
    assert "usvx.control.qp" in _imports(PACKAGE / "control" / "mpc.py")


def _method_sections() -> set[str]:
    text = (ROOT / "docs" / "method.md").read_text()
    return set(re.findall(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", text, flags=re.M))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_module_docstring_cites_docs_method(path):
    doc = ast.get_docstring(ast.parse(path.read_text()))
    assert doc, f"{path} has no docstring"
    assert "docs/method.md" in doc, f"{path}: the docstring does not cite docs/method.md"
    sections = _method_sections()
    for group in re.findall(r"sections? ([\d.,\- and]+\d)", doc):
        for ref in re.findall(r"\d+(?:\.\d+)?", group):
            assert ref in sections, f"{path}: cites docs/method.md section {ref}, which does not exist"


def test_nothing_cites_a_file_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    offenders = []
    for name in tracked.stdout.split():
        path = ROOT / name
        if path.suffix not in (".py", ".md", ".c", ".h", ".yaml", ".toml", ".sh") or not path.is_file():
            continue
        if path == Path(__file__):
            continue
        text = path.read_text(errors="replace")
        if re.search(r"\bMETHOD\.md\b|\.\./shared/", text):
            offenders.append(name)
    assert not offenders, f"files citing METHOD.md or ../shared: {offenders}"
