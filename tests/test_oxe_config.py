"""configs/oxe_magic_soup.py: every context resolves to a registered standardisation; mixtures and streaming
settings as OpenVLA's."""

import pytest

from configs import oxe_magic_soup
from mosvla_jax.data.loading import dataset_names
from mosvla_jax.data.oxe import EVALUATION_ONLY, MIXTURES, spec_for
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.world.generate import generate_default_dataset
from mosvla_jax.errors import InvalidInputError


def test_magic_soup_plus_config():
    config = oxe_magic_soup.get_config("mos_vla")
    training = dataset_names(config.data, held_out=False)
    assert len(training) == 27
    assert dataset_names(config.data, held_out=True) == sorted(EVALUATION_ONLY)
    assert all(config.data.datasets[n].weight == 0.0 for n in EVALUATION_ONLY)
    in_a_mixture = {name for entries in MIXTURES.values() for name, _ in entries}
    assert not in_a_mixture & set(EVALUATION_ONLY)  # the unseen datasets are unseen by every mixture
    assert {n: config.data.datasets[n].weight for n in training} == dict(MIXTURES["oxe_magic_soup_plus"])
    for name in dataset_names(config.data):
        assert spec_for(name).name == name
    cfg = PipelineConfig.from_config(config, training, process_index=1, process_count=4)
    assert cfg.batch_size == 80
    assert cfg.shuffle_buffer == 256_000
    assert cfg.process_index == 1
    minus = oxe_magic_soup.get_config("baseline,oxe_magic_soup_plus_minus")
    assert len(dataset_names(minus.data, held_out=False)) == 25
    assert minus.model.head.num_basis == 1
    with pytest.raises(ValueError, match="unknown mixture"):
        oxe_magic_soup.get_config("mos_vla,no_such_mix")


def test_real_dataset_config_refuses_to_generate(tmp_path):
    with pytest.raises(InvalidInputError, match="not generated labs"):
        generate_default_dataset(oxe_magic_soup.get_config("mos_vla").data, tmp_path)
    assert not any(tmp_path.iterdir())
