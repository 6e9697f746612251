"""The package's layers import downwards only: the data pipeline knows nothing of the consumers that hold its
frames in memory, of training or of evaluation; models/ and skills/ know nothing of data/ or training/;
evaluation reaches trained runs only through policy/."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.import_closure import imports_of

PACKAGE = Path(__file__).resolve().parents[1] / "mosvla_jax"

# what each layer may import from the package (prefixes of module names)
ALLOWED = {
    "mosvla_jax.data.pipeline": (
        "mosvla_jax.data.pipeline",
        "mosvla_jax.data.oxe",
        "mosvla_jax.data.batch",
        "mosvla_jax.data.damaged_files",
        "mosvla_jax.data.prompts",
        "mosvla_jax.data.rlds",
        "mosvla_jax.data.tf_setup",
        "mosvla_jax.errors",
    ),
    "mosvla_jax.data.oxe": ("mosvla_jax.data.oxe", "mosvla_jax.data.tf_setup", "mosvla_jax.errors"),
    "mosvla_jax.skills": ("mosvla_jax.skills", "mosvla_jax.errors"),
    "mosvla_jax.data.batch": (),
    # a trained run as a policy: the only door from evaluation (and users) to checkpoints and the basis forward
    "mosvla_jax.policy": (
        "mosvla_jax.policy",
        "mosvla_jax.growing",  # MoSVLAPolicy.grow and loading a grown run, imported where they are used
        "mosvla_jax.data",
        "mosvla_jax.models",
        "mosvla_jax.skills",
        "mosvla_jax.training",
        "mosvla_jax.errors",
    ),
    # growing builds on a policy's trained run: its trunk, its head, its checkpoints' digests
    "mosvla_jax.growing": (
        "mosvla_jax.growing",
        "mosvla_jax.policy",
        "mosvla_jax.data",
        "mosvla_jax.models",
        "mosvla_jax.skills",
        "mosvla_jax.training",
        "mosvla_jax.file_digest",
        "mosvla_jax.errors",
    ),
    # evaluation acts through mosvla_jax.policy and never reaches into training/ or models/; it acts in the
    # simulators of mosvla_jax.sim
    "mosvla_jax.evaluation": (
        "mosvla_jax.evaluation",
        "mosvla_jax.policy",
        "mosvla_jax.growing",
        "mosvla_jax.data",
        "mosvla_jax.sim",
        "mosvla_jax.skills",
        "mosvla_jax.errors",
    ),
    # simulators are sources of datasets (written through data/) and closed-loop worlds; they know no model (cli:
    # the generator's command line)
    "mosvla_jax.sim": ("mosvla_jax.sim", "mosvla_jax.data", "mosvla_jax.errors", "mosvla_jax.cli"),
}
# models/ is used by training and conversion; only its command-line entry point reads a run config
MODELS_ALLOWED = ("mosvla_jax.models", "mosvla_jax.errors")


def module_name(path: Path) -> str:
    """mosvla_jax.a.b for PACKAGE/a/b.py."""
    return ".".join(("mosvla_jax", *path.relative_to(PACKAGE).with_suffix("").parts))


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_a_layer_imports_only_what_is_below_it(layer: str) -> None:
    files = [p for p in PACKAGE.rglob("*.py") if module_name(p) == layer or module_name(p).startswith(layer + ".")]
    assert files, layer
    for path in files:
        for imported in imports_of(path, top_level_only=False):
            assert imported.startswith(ALLOWED[layer]) or imported == "mosvla_jax", (module_name(path), imported)


def test_models_import_neither_data_nor_training_at_module_level() -> None:
    for path in (PACKAGE / "models").rglob("*.py"):
        for imported in imports_of(path, top_level_only=True):
            assert imported.startswith(MODELS_ALLOWED), (module_name(path), imported)


def test_the_checker_sees_a_forbidden_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from mosvla_jax.training.loop import train\n")
    assert imports_of(bad, top_level_only=False) == {"mosvla_jax.training.loop"}
    assert imports_of(bad, top_level_only=True) == set()
