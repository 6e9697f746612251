"""OpenVLA's dataset mixtures and how their weights become sampling probabilities (DATASETS.md §2)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import cast

from mosvla_jax.errors import InvalidInputError

MixtureEntries = tuple[tuple[str, float], ...]

OXE_MAGIC_SOUP_PLUS: MixtureEntries = (
    ("fractal20220817_data", 0.54087122203),
    ("kuka", 0.8341046294),
    ("bridge_orig", 1.0),
    ("taco_play", 2.0),
    ("jaco_play", 1.0),
    ("berkeley_cable_routing", 1.0),
    ("roboturk", 2.0),
    ("viola", 2.0),
    ("berkeley_autolab_ur5", 2.0),
    ("toto", 1.0),
    ("language_table", 0.1),
    ("stanford_hydra_dataset_converted_externally_to_rlds", 2.0),
    ("austin_buds_dataset_converted_externally_to_rlds", 1.0),
    ("nyu_franka_play_dataset_converted_externally_to_rlds", 3.0),
    ("furniture_bench_dataset_converted_externally_to_rlds", 0.1),
    ("ucsd_kitchen_dataset_converted_externally_to_rlds", 2.0),
    ("austin_sailor_dataset_converted_externally_to_rlds", 1.0),
    ("austin_sirius_dataset_converted_externally_to_rlds", 1.0),
    ("dlr_edan_shared_control_converted_externally_to_rlds", 1.0),
    ("iamlab_cmu_pickup_insert_converted_externally_to_rlds", 1.0),
    ("utaustin_mutex", 1.0),
    ("berkeley_fanuc_manipulation", 2.0),
    ("cmu_stretch", 1.0),
    ("bc_z", 0.2),
    ("fmb_dataset", 1.0),
    ("dobbe", 0.2),
    ("droid", 0.06),
)

# the mixture of the registered OpenVLA-7B config: fractal at 1.0, without language_table and droid
OXE_MAGIC_SOUP_PLUS_MINUS: MixtureEntries = tuple(
    (name, 1.0 if name == "fractal20220817_data" else weight)
    for name, weight in OXE_MAGIC_SOUP_PLUS
    if name not in ("language_table", "droid")
)

MIXTURES: dict[str, MixtureEntries] = {
    "oxe_magic_soup_plus": OXE_MAGIC_SOUP_PLUS,
    "oxe_magic_soup_plus_minus": OXE_MAGIC_SOUP_PLUS_MINUS,
}

# Evaluation only (the unseen datasets of the L1 table): OpenVLA's configured datasets outside its mixtures that
# it can load, with EEF actions and a primary camera (DATASETS.md section 3b). Left out: nyu_door_opening (no
# primary camera), berkeley_mvp (joint positions, which OpenVLA skips) and LIBERO (fine-tuning suites, not OXE).
EVALUATION_ONLY: tuple[str, ...] = (
    "columbia_cairlab_pusht_real",
    "ucsd_pick_and_place_dataset_converted_externally_to_rlds",
    "cmu_franka_exploration_dataset_converted_externally_to_rlds",
    "utokyo_xarm_pick_and_place_converted_externally_to_rlds",
    "kaist_nonprehensile_converted_externally_to_rlds",
    "asu_table_top_converted_externally_to_rlds",
)

Weights = Mapping[str, float] | Sequence[tuple[str, float]]


def unique_entries(weights: Weights) -> list[tuple[str, float]]:
    """(name, weight) pairs with repeated names dropped (the first entry of a name is kept), in order."""
    pairs = (
        list(weights.items()) if isinstance(weights, Mapping) else [cast(tuple[str, float], tuple(p)) for p in weights]
    )
    seen: dict[str, float] = {}
    for name, weight in pairs:
        seen.setdefault(name, float(weight))
    return list(seen.items())


def mixture_probabilities(weights: Weights, num_transitions: Mapping[str, int]) -> dict[str, float]:
    """Per-frame sampling probabilities of a mixture: p_i = w_i n_i / sum_j w_j n_j (balance_weights=True).

    Args:
      weights: {name: w} or a sequence of (name, w); repeated names keep their first entry.
      num_transitions: {name: total steps over all splits after the transform}; must cover every name.

    Returns:
      {name: p_i} in the order of `weights`, summing to 1.
    """
    entries = unique_entries(weights)
    missing = [name for name, _ in entries if name not in num_transitions]
    if missing:
        raise InvalidInputError(f"num_transitions lacks the mixture datasets {missing}")
    mass = {name: w * float(num_transitions[name]) for name, w in entries}
    if any(w < 0 for _, w in entries) or any(num_transitions[n] < 0 for n, _ in entries):
        raise InvalidInputError("mixture weights and num_transitions must be non-negative")
    total = sum(mass.values())
    if total <= 0:
        raise InvalidInputError(f"the mixture {[n for n, _ in entries]} has no weighted transitions")
    return {name: m / total for name, m in mass.items()}


def epoch_length(weights: Weights, num_transitions: Mapping[str, int]) -> int:
    """Nominal epoch length in frames: max over the datasets whose weight is exactly 1.0 of n_i / p_i
    (truncated to an int), with p_i from `mixture_probabilities`.

    Raises:
      InvalidInputError if no dataset has weight exactly 1.0.
    """
    probabilities = mixture_probabilities(weights, num_transitions)
    primary = [name for name, w in unique_entries(weights) if w == 1.0]
    if not primary:
        raise InvalidInputError("epoch_length needs at least one mixture dataset with weight exactly 1.0")
    return int(max(num_transitions[name] / probabilities[name] for name in primary))
