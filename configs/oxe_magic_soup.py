"""MoS-VLA on Open X-Embodiment: OpenVLA-7B shapes, the paper's recipe, the "Magic Soup Plus" mixture streamed
from a local TFDS data_dir, and the registry's evaluation-only datasets (OpenVLA's out-of-mixture ones) held
out: eval.py scores the mixture's 27 datasets and these 6 (Figure 5).

  python train.py --config configs/oxe_magic_soup.py --config.data.data_dir=/path/to/oxe \\
      --config.model.pretrained=checkpoints/openvla-7b

Every dataset is one context (a row of the coefficient table). Dataset facts: shared/oxe/DATASETS.md; their
standardisations: mosvla_jax/data/oxe. Fields not set here keep the meaning documented in configs/tiny.py.
"""

from ml_collections import ConfigDict

from configs import openvla_7b
from mosvla_jax.data.oxe import EVALUATION_ONLY, MIXTURES, SPECS

HELD_OUT = EVALUATION_ONLY  # never trained on (weight 0), evaluated only


def get_config(arg: str = "mos_vla") -> ConfigDict:
    """`arg` = "<method>[,<mixture>]": method "mos_vla" or "baseline", mixture a name in
    mosvla_jax.data.oxe.MIXTURES (default "oxe_magic_soup_plus")."""
    method, _, mixture = arg.partition(",")
    mixture = mixture or "oxe_magic_soup_plus"
    if mixture not in MIXTURES:
        raise ValueError(f"unknown mixture {mixture!r}; choose one of {sorted(MIXTURES)}")
    c = openvla_7b.get_config(method)
    c.workdir = f"runs/oxe/{method}"
    c.data.data_dir = "data/oxe"  # a TFDS data_dir holding the datasets as <name>/<version>/ (see DATASETS.md)
    c.data.mixture = mixture  # for the record; the labs below are built from it
    c.data.datasets = ConfigDict(
        {name: ConfigDict(dict(held_out=False, weight=float(weight))) for name, weight in MIXTURES[mixture]}
    )
    for name in HELD_OUT:
        assert name in SPECS, name
        c.data.datasets[name] = ConfigDict(dict(held_out=True, weight=0.0))
    c.data.generator = ConfigDict()  # real data: nothing to generate
    c.data.tokenizer = "checkpoints/openvla-7b/tokenizer.model"  # the converted checkpoint's Llama-2 tokenizer
    c.data.source = "stream"
    c.data.normalize_actions = True
    c.data.shuffle_buffer = 256_000  # OpenVLA's value for its OXE pretraining mixtures
    c.data.augment = False  # OpenVLA's pretraining default (its fine-tuning turns it on)
    c.data.num_parallel_reads = 8
    c.data.max_prompt_tokens = 64
    return c
