"""Every registered dataset: a tiny real RLDS dataset in its raw layout, standardised inside tf.data.map."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.data.oxe import SPECS, spec_for, standardize_trajectory
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError, UnknownDatasetError
from tests.data.oxe.cases_converted import CASES as CONVERTED
from tests.data.oxe.cases_ood import CASES as OOD
from tests.data.oxe.cases_rt import CASES as RT
from tests.data.oxe.raw_rlds import pixel_codes, read_trajectories, write_rlds

CASES = {case.name: case for case in RT + CONVERTED + OOD}
UNSUPPORTED = {"berkeley_mvp_converted_externally_to_rlds"}


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict:
    """Every case's raw dataset, written once for the module: {name: path of the TFDS build}."""
    root = tmp_path_factory.mktemp("oxe_raw")
    return {
        name: write_rlds(root, name, case.steps, case.T, case.metadata, case.version) for name, case in CASES.items()
    }


def test_every_registered_dataset_has_a_case():
    assert set(CASES) | UNSUPPORTED == set(SPECS)


@pytest.mark.parametrize("name", sorted(CASES))
def test_standardizes_real_rlds_in_graph_mode(name, written):
    case, spec = CASES[name], spec_for(name)
    ds = read_trajectories(written[name], case.steps).map(lambda traj: standardize_trajectory(traj, spec))
    (out,) = list(ds.as_numpy_iterator())
    assert set(out) == {"image", "action", "instruction", "proprio", "dataset_name"}
    n = len(case.action)
    assert out["action"].dtype == np.float32
    assert out["action"].shape == (n, 7)
    np.testing.assert_allclose(out["action"], case.action, rtol=1e-5, atol=1e-6)
    assert out["proprio"].dtype == np.float32
    assert out["proprio"].shape == case.proprio.shape
    np.testing.assert_allclose(out["proprio"], case.proprio, rtol=1e-5, atol=1e-6)
    assert [s.decode("utf-8") for s in out["instruction"]] == [case.instruction] * n
    assert list(out["dataset_name"]) == [name.encode()] * n
    if case.images is None:
        assert list(out["image"]) == [b""] * n
    else:
        assert pixel_codes(out["image"]) == case.images


def test_unknown_dataset_lists_the_known_ones():
    with pytest.raises(UnknownDatasetError, match="bridge_orig"):
        spec_for("no_such_dataset")


def test_joint_pos_dataset_is_refused():
    with pytest.raises(InvalidInputError, match="skips"):
        spec_for("berkeley_mvp_converted_externally_to_rlds")
    traj = {
        "observation": {"pose": tf.zeros([3, 7]), "gripper": tf.zeros([3, 1])},
        "action": tf.zeros([3, 7]),
        "language_instruction": tf.fill([3], "x"),
    }
    with pytest.raises(InvalidInputError, match="JOINT_POS"):
        standardize_trajectory(traj, SPECS["berkeley_mvp_converted_externally_to_rlds"])


def test_missing_field_names_the_dataset_and_the_field():
    traj = {
        "observation": {"image": tf.fill([3], "")},
        "action": tf.zeros([3, 7]),
        "language_instruction": tf.fill([3], "x"),
    }
    with pytest.raises(InvalidInputError, match=r"austin_buds.*'state'"):
        standardize_trajectory(traj, spec_for("austin_buds_dataset_converted_externally_to_rlds"))


def test_eager_call_matches():
    """The same function runs eagerly (no tf.data): Bridge on a hand-made 4-step trajectory."""
    state = tf.constant([[0.0] * 7, [1.0] * 7, [3.0] * 7, [6.0] * 7])
    action = tf.constant([[0.0] * 7, [0.0] * 6 + [1.0], [0.0] * 6 + [0.0], [0.0] * 6 + [1.0]])
    traj = {
        "observation": {"image_0": tf.constant([b"a", b"b", b"c", b"d"]), "state": state},
        "action": action,
        "language_instruction": tf.fill([4], "Go"),
        "episode_metadata": {"id": tf.constant(3)},
    }
    out = standardize_trajectory(traj, spec_for("bridge_orig"))
    np.testing.assert_allclose(out["action"].numpy(), [[2.0] * 6 + [1.0], [3.0] * 6 + [0.0]])
    assert list(out["image"].numpy()) == [b"b", b"c"]
    assert list(out["instruction"].numpy()) == [b"go", b"go"]
