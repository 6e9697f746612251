"""The package's imports read statically: what a file imports (tests/test_layering.py checks the layers with it),
and which modules a module can run, the closure of its imports (tests/test_mutations.py uses it to know when a
mutant cannot change the shared generated labs or trained runs)."""

from __future__ import annotations

import ast
import functools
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


def imports_of(path: Path, top_level_only: bool, *, with_submodules: bool = False) -> set[str]:
    """The mosvla_jax modules `path` imports (module level only, or anywhere in the file). With `with_submodules`,
    `from mosvla_jax.a import b` also gives "mosvla_jax.a.b" (a module or not: the caller tells by its file)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(PACKAGE):
            found.add(node.module)
            if with_submodules:
                found.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith(PACKAGE))
    return found


@functools.cache
def imported_modules(entry: str, root: Path = ROOT) -> frozenset[str]:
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
        todo += imports_of(path, top_level_only=False, with_submodules=True)
    return frozenset(seen)


def module_name(path: str) -> str:
    """The module name of a source path relative to the repository root: "mosvla_jax/data/mixture.py" ->
    "mosvla_jax.data.mixture" (a package's __init__.py -> the package)."""
    parts = list(Path(path).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)
