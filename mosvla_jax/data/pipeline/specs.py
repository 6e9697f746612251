"""Which standardisation a dataset gets: the Open X-Embodiment registry, or the generated-lab layout.

The generated default dataset (`mosvla_jax.data.world.generate`) is stored already standardised: primary camera
`image`, 7-D `state` as proprio (plus one pad, the 8-wide layout of the OXE encodings), 7-D EEF actions and a
native `language_instruction`; it goes through the same pipeline with an identity transform.
"""

from __future__ import annotations

from pathlib import Path

from mosvla_jax.data.oxe.registry import LANGUAGE_NATIVE, SPECS, DatasetSpec, ProprioEncoding, spec_for
from mosvla_jax.data.rlds import dataset_path
from mosvla_jax.errors import UnknownDatasetError

GENERATED_MARKER = "generation.json"  # written by mosvla_jax.data.world.generate next to dataset_info.json


def generated_lab(trajectory: dict) -> dict:
    """Identity: a generated lab's trajectory already has (T, 7) EEF actions with 1 = open."""
    return trajectory


def generated_spec(name: str) -> DatasetSpec:
    """The DatasetSpec of a generated lab called `name`."""
    return DatasetSpec(
        name=name,
        primary_image="image",
        language=LANGUAGE_NATIVE,
        proprio=("state", None),
        proprio_encoding=ProprioEncoding.POS_EULER,
        transform=generated_lab,
        has_val_split=True,
        version="1.0.0",
    )


def dataset_spec(name: str, data_dir: str | Path) -> DatasetSpec:
    """The spec of dataset `name` in `data_dir`: a registered OXE dataset, or a generated lab (recognised by its
    generation.json). Raises UnknownDatasetError listing the registered names otherwise."""
    if name in SPECS:
        return spec_for(name)
    if (dataset_path(data_dir, name) / GENERATED_MARKER).is_file():
        return generated_spec(name)
    raise UnknownDatasetError(
        f"dataset {name!r} in {str(data_dir)!r} is neither a generated lab nor a registered "
        f"Open X-Embodiment dataset ({', '.join(sorted(SPECS))})"
    )
