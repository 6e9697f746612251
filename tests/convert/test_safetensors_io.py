"""Our safetensors reader (plain reads at header offsets) against the safetensors library, and sharding."""

from __future__ import annotations

import json

import ml_dtypes
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors import safe_open

from mosvla_jax.convert.safetensors_io import INDEX_NAME, iter_tensors, tensor_shapes, write_sharded
from mosvla_jax.errors import InvalidInputError

DTYPES = [np.float32, ml_dtypes.bfloat16, np.float16, np.int64, np.int8, np.bool_]


@settings(max_examples=15, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, len(DTYPES) - 1), st.lists(st.integers(1, 4), max_size=3)), min_size=1, max_size=6
    ),
    st.integers(40, 400),
)
def test_reader_agrees_with_the_safetensors_library(tmp_path_factory, specs, shard_bytes):
    root = tmp_path_factory.mktemp("ckpt")
    rng = np.random.default_rng(0)
    tensors = {f"t{i}.weight": rng.standard_normal(shape).astype(DTYPES[d]) for i, (d, shape) in enumerate(specs)}
    shards = write_sharded(root, tensors.items(), max_shard_bytes=shard_bytes)
    index = json.loads((root / INDEX_NAME).read_text())["weight_map"]
    assert set(index) == set(tensors)
    assert {root / f for f in index.values()} == set(shards)
    shapes = tensor_shapes(root)
    for name, array in iter_tensors(root, sorted(tensors, reverse=True)):
        with safe_open(root / index[name], framework="numpy") as f:
            reference = f.get_tensor(name)
        assert array.dtype == reference.dtype
        assert array.shape == reference.shape == shapes[name][0]
        np.testing.assert_array_equal(array, tensors[name])


def test_truncated_shard_is_reported(tmp_path):
    write_sharded(tmp_path, [("a", np.arange(100, dtype=np.float32))])
    shard = next(tmp_path.glob("model-*.safetensors"))
    shard.write_bytes(shard.read_bytes()[:-40])
    with pytest.raises(InvalidInputError, match="truncated"):
        list(iter_tensors(tmp_path, ["a"]))
    (tmp_path / INDEX_NAME).write_text(json.dumps({"weight_map": {"a": "model-00009-of-00009.safetensors"}}))
    with pytest.raises(InvalidInputError, match="incomplete"):
        tensor_shapes(tmp_path)
