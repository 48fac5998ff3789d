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


# ------------------------------------------------------------------ the layers (README "Layout")
# Bottom to top; a module may import only from its own layer or below. Layers on one line share a
# rank: exporters and sweeps do not import each other.
LAYERS = [("errors", "proc"), ("model",), ("control",), ("fmi",), ("plant",), ("spec",), ("experiment",), ("io",),
          ("export", "sweep"), ("studies",), ("cli",)]
RANK = {name: k for k, names in enumerate(LAYERS) for name in names}


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "usvx"


KNOWN = {_module(p) for p in MODULES}


def _imports_by_place(path: Path) -> tuple[set[str], set[str], set[str]]:
    """The usvx modules path imports: at the top, inside a function, and inside a function on a line
    that says why it waits (`# lazy: ...`). `from PKG import mod` counts the module mod, not PKG."""
    text = path.read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    top, inner, lazy = set(), set(), set()

    def names(node) -> set[str]:
        if isinstance(node, ast.Import):
            return {a.name for a in node.names}
        base = list(package[:len(package) - node.level + 1]) if node.level else []
        mod = ".".join(base + ([node.module] if node.module else []))
        subs = {f"{mod}.{a.name}" for a in node.names}
        return (subs & KNOWN) | ({mod} if subs - KNOWN else set())

    def visit(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                found = {n for n in names(child) if n in KNOWN}
                said = any("# lazy: " in ln for ln in lines[child.lineno - 1:child.end_lineno])
                (top if not in_function else lazy if said else inner).update(found)
            visit(child, inside)

    visit(tree, False)
    return top, inner, lazy


def _graph() -> dict[str, set[str]]:
    graph = {}
    for path in MODULES:
        top, inner, lazy = _imports_by_place(path)
        graph[_module(path)] = top | inner | lazy
    return graph


def test_every_package_has_a_layer():
    missing = sorted({_layer(_module(p)) for p in MODULES} - set(RANK) - {"usvx"})
    assert not missing, f"packages without a layer in LAYERS (and the README): {missing}"


def test_every_import_goes_down_the_layers():
    up = [f"{m} imports {d}" for m, deps in _graph().items() for d in deps
          if m != "usvx" and RANK.get(_layer(d), -1) > RANK[_layer(m)]]
    same_rank = [f"{m} imports {d}" for m, deps in _graph().items() for d in deps
                 if m != "usvx" and _layer(d) != _layer(m) and RANK.get(_layer(d)) == RANK[_layer(m)]]
    assert not up and not same_rank, "imports against the layer order:\n" + "\n".join(up + same_rank)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter[0]
                    counter[0] += 1
                    stack.append(nxt)
                    on.add(nxt)
                    work.append((nxt, iter(sorted(graph.get(nxt, ())))))
                    break
                if nxt in on:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_no_import_cycles_between_modules_or_packages():
    graph = _graph()
    packages: dict[str, set[str]] = {}
    for m, deps in graph.items():
        packages.setdefault(_layer(m), set()).update(_layer(d) for d in deps if _layer(d) != _layer(m))
    assert _cycles(graph) == [] and _cycles(packages) == []


def test_the_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_usvx_import_inside_a_function_but_the_clis_each_with_its_reason():
    """A lazy import hides a cycle; only the CLI imports its commands' modules on first use (so that
    `usvx --help` starts fast, as its module docstring says), each on a line that says why it waits
    (`# lazy: ...`, what the module pulls in). Lazy or not, every import counts in the layer and cycle
    checks."""
    places = {_module(p): _imports_by_place(p) for p in MODULES}
    unsaid = sorted(places["usvx.cli"][1])
    assert not unsaid, f"usvx.cli imports these inside a function without a '# lazy: reason': {unsaid}"
    assert places["usvx.cli"][2], "the CLI imports its commands' modules on first use"
    bad = sorted(f"{m}: {sorted(inner | lazy)}" for m, (_, inner, lazy) in places.items()
                 if (inner or lazy) and m != "usvx.cli")
    assert not bad, "imports inside functions:\n" + "\n".join(bad)
    assert "imported by the commands that use them" in (PACKAGE / "cli.py").read_text()


def test_the_layer_checks_see_an_upward_import():
    fake = {"usvx.control.x": {"usvx.experiment.build"}, "usvx.experiment.build": {"usvx.control.x"}}
    assert _cycles(fake) == [["usvx.control.x", "usvx.experiment.build"]]
    assert RANK[_layer("usvx.experiment.build")] > RANK[_layer("usvx.control.x")]
