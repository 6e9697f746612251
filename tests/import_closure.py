"""Which of the package's modules a module can run: the static closure of its imports (tests/test_mutations.py
uses it to know when a mutant cannot change the shared generated labs or trained runs)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "mosvla_jax"


def module_file(name: str, root: Path = ROOT) -> Path | None:
    """The source file of module `name` (a module file or a package's __init__.py) under `root`, or None."""
    base = root / Path(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def imported_modules(entry: str, root: Path = ROOT) -> set[str]:
    """Every module of the package that importing `entry` can run: `entry`, every package module named by an import
    statement anywhere in a reached file (inside functions too), the packages above each one (their __init__ runs
    first), and so on. A superset of what runs, since an import inside a function counts whether or not the
    function is called; modules named "pkg.name" where `name` is a function or class are dropped (no file). The
    package's own __init__ is counted but not followed: it only re-exports the policy API for users."""
    seen: set[str] = set()
    todo = [entry]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = module_file(name, root)
        if path is None:
            continue
        seen.add(name)
        if name == PACKAGE:  # its __init__ re-exports the policy API for users; no module calls through it
            continue
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            else:
                continue
            todo += [n for n in names if n == PACKAGE or n.startswith(PACKAGE + ".")]
    return seen


def module_name(path: str) -> str:
    """The module name of a source path relative to the repository root: "mosvla_jax/data/mixture.py" ->
    "mosvla_jax.data.mixture" (a package's __init__.py -> the package)."""
    parts = list(Path(path).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)
