"""Helpers the benchmark scripts share: the repository root on sys.path, machine facts, flags and result files.

Importing this module puts the repository root on sys.path (so `benchmarks`, `configs` and `mosvla_jax` import)
and quiets TensorFlow's C++ logging unless TF_CPP_MIN_LOG_LEVEL is set. A script run as a file
(`python benchmarks/<name>.py`) has benchmarks/ on sys.path but not the root, so it starts with

    if not __package__:
        import common

and then imports `benchmarks.common` and everything else as usual. The module imports jax only inside
`machine_info`, so that a script can still set XLA flags after importing it.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
MB = 1e6
IN_SPAN = ("heldout_rot45", "heldout_rot135_inverted")  # the held-out labs inside the training labs' span


def add_repository_root_to_path() -> Path:
    """Put the repository root first on sys.path unless it is there already; returns the root."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return ROOT


add_repository_root_to_path()
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo, or what `platform` knows when that file has none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


# the packages whose versions a result records (constraints.txt pins what `make` installs)
VERSIONED = (
    "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "tensorflow-cpu", "tensorflow-datasets", "numpy",
    "scipy", "cvxpy", "torch", "mujoco", "robosuite", "websockets",
)  # fmt: skip


def package_versions(names: Sequence[str] = VERSIONED) -> dict[str, str | None]:
    """{distribution name: installed version, or None where it is not installed}, read from the installed
    metadata (nothing is imported)."""
    versions: dict[str, str | None] = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine_info() -> dict[str, Any]:
    """What a result was measured on: {"platform", "processor" (`cpu_name()`), "cpu_count", "jax_device" (the
    device kind of jax's first device), "jax" (its version), "versions" (`package_versions()`)}. Imports jax."""
    import jax

    return {
        "platform": platform.platform(),
        "processor": cpu_name(),
        "cpu_count": os.cpu_count(),
        "jax_device": str(jax.devices()[0].device_kind),
        "jax": jax.__version__,
        "versions": package_versions(),
    }


def comma_separated(text: str, parse: Callable[[str], T] = str) -> list[T]:
    """The comma-separated items of a flag value, stripped, empty ones dropped, each passed through `parse`:
    `comma_separated(" 1, 3,", int) == [1, 3]`."""
    return [parse(item.strip()) for item in text.split(",") if item.strip()]


def directory_bytes(path: str | Path) -> int:
    """Total size in bytes of the files under the folder `path`."""
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def display_path(path: str | Path) -> str:
    """`path` relative to the working directory when it lies below it, else as given."""
    path = Path(path)
    return str(path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path)


def write_json(path: str | Path, result: Any, *, indent: int = 2) -> Path:
    """Write `result` as JSON (`indent` spaces, a final newline) to `path`, creating its folder, and print
    "wrote <path>" after an empty line. A dict result without "versions" (its own or its "machine"'s) gets
    `package_versions()` under "versions": every result says which stack it was measured with. Returns the
    path written."""
    if isinstance(result, dict) and "versions" not in result and "versions" not in result.get("machine", {}):
        result = {**result, "versions": package_versions()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=indent) + "\n")
    print(f"\nwrote {display_path(path)}")
    return path
