"""The inventories a reader trusts, against the code (issue 18 item 7): every module under usvx/ is in
the README's Layout table, every command of the CLI is named in usvx/cli.py's docstring and in the
README's Commands table, and none of them names a module or a command that is not there.

The modules are found on disk and the commands asked from the CLI itself (typer's click group), so a
new module or command fails here until the inventories say what it is.
"""
from __future__ import annotations

import ast
import re

import typer

import usvx.cli
from conftest import ROOT

README = (ROOT / "README.md").read_text()
PACKAGE = ROOT / "usvx"


def section(title: str) -> str:
    """The README's section `## title`, up to the next section."""
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## )", README, re.S | re.M)
    assert match, f"the README has no section '## {title}'"
    return match.group(1)


def table(text: str) -> list[tuple[str, str]]:
    """(first cell, the rest) of each body row of the Markdown tables in text."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not re.match(r"\|\s*-", line):
            first, *rest = re.split(r"(?<!\\)\|", line.strip().strip("|"))  # `\|` is a | inside a cell
            rows.append((first.strip(), "|".join(rest)))
    return rows[1:] if rows else rows  # without the header


def layout() -> dict[str, str]:
    """README Layout table: path (as written, without backticks) -> what the row says it holds."""
    return {first.strip("`"): rest for first, rest in table(section("Layout"))}


def named(text: str) -> set[str]:
    """Every `...` in text."""
    return set(re.findall(r"`([^`]+)`", text))


def modules() -> list[str]:
    """Every Python module under usvx/, as a path from the repository's root."""
    return sorted(p.relative_to(ROOT).as_posix() for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def defines_something(path: str) -> bool:
    """True when the module defines a class or function at its top level (an __init__.py that holds more
    than its package's docstring and re-exports)."""
    tree = ast.parse((ROOT / path).read_text())
    return any(isinstance(n, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) for n in tree.body)


def listed(module: str, rows: dict[str, str]) -> bool:
    """The module has a row of its own, or its package's row names it (by its path inside the package)."""
    if module in rows:
        return True
    for path, holds in rows.items():
        if path.endswith("/") and module.startswith(path) and module[len(path):] in named(holds):
            return True
    return False


def test_every_module_is_in_the_readme_layout():
    rows = layout()
    packages = {m.rsplit("/", 1)[0] + "/" for m in modules() if m.endswith("/__init__.py") and m != "usvx/__init__.py"}
    missing_packages = sorted(p for p in packages if p not in rows)
    assert not missing_packages, f"packages with no row in the README's Layout table: {missing_packages}"
    missing = [m for m in modules() if (not m.endswith("__init__.py") or defines_something(m)) and not listed(m, rows)]
    assert not missing, (f"modules the README's Layout table does not name: {missing}. Name each in its "
                         "package's row (`name.py` (what it holds)) or give it a row")


def test_the_readme_layout_names_only_modules_that_exist():
    stale = []
    for path, holds in layout().items():
        if not path.startswith("usvx/"):
            continue
        if not (ROOT / path).exists():
            stale.append(path)
        elif path.endswith("/"):
            stale += [path + name for name in named(holds)
                      if re.fullmatch(r"[\w/]+\.py|[\w]+/", name) and not (ROOT / path / name).exists()]
    assert not stale, f"the README's Layout table names what is not in usvx/: {stale}"


def commands() -> set[str]:
    """The CLI's commands, as `usvx --help` lists them."""
    return set(typer.main.get_command(usvx.cli.app).commands)


def docstring_commands() -> list[str]:
    """The names after 'Commands:' in usvx/cli.py's docstring, up to the paragraph's next label."""
    match = re.search(r"^Commands:(.*?)(?=^\S[\w ]*:|\Z)", usvx.cli.__doc__, re.S | re.M)
    assert match, "usvx/cli.py's docstring has no 'Commands:' line"
    return [name.strip(" .") for name in match.group(1).replace("\n", " ").split(",") if name.strip(" .")]


def test_the_cli_docstring_names_every_command():
    said = docstring_commands()
    assert len(said) == len(set(said)), f"usvx/cli.py's docstring names a command twice: {said}"
    assert set(said) == commands(), (f"usvx/cli.py's docstring: missing {sorted(commands() - set(said))}, "
                                     f"not a command {sorted(set(said) - commands())}")


def test_the_readme_commands_table_has_every_command():
    said = set()
    for first, _ in table(section("Commands")):
        match = re.fullmatch(r"`usvx ([\w-]+)[^`]*`", first)
        assert match, f"a row of the README's Commands table does not start with `usvx COMMAND ...`: {first}"
        said.add(match.group(1))
    assert said == commands(), (f"README Commands table: missing {sorted(commands() - said)}, "
                                f"not a command {sorted(said - commands())}")


def test_the_inventories_see_what_they_check():
    """The parsers above find the tables and the commands (else every test here would pass on nothing)."""
    assert {"run", "validate", "sweep"} <= commands()
    assert len(modules()) > 40 and "usvx/control/mpc.py" in modules()
    rows = layout()
    assert "usvx/control/" in rows and listed("usvx/control/mpc.py", rows)
    assert not listed("usvx/control/no_such_module.py", rows)
