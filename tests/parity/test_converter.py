"""The OpenVLA converter on bad input, on bf16 checkpoints, and through its command line."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import ml_dtypes
import numpy as np
import pytest

from mosvla_jax.convert.openvla import convert_openvla
from mosvla_jax.convert.safetensors_io import INDEX_NAME, iter_tensors, tensor_shapes, write_sharded
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.pretrained import load_pretrained, read_backbone_params
from tests.convert.test_openvla_config import ATTENTION_POOL, FINAL_NORMS
from tests.parity.conftest import VISION_HEADS, Parity

pytestmark = pytest.mark.slow  # PyTorch reference models

REPO = Path(__file__).resolve().parents[2]


def _rewrite(source: Path, dst: Path, edit) -> Path:
    """Copy checkpoint `source` to `dst` with its tensors passed through `edit(dict) -> dict`."""
    shutil.copytree(source, dst, ignore=shutil.ignore_patterns("*.safetensors", INDEX_NAME))
    tensors = edit(dict(iter_tensors(source, list(tensor_shapes(source)))))
    write_sharded(dst, tensors.items(), max_shard_bytes=200_000)
    return dst


def _convert_fails(src: Path, dst: Path, *needles: str) -> str:
    with pytest.raises(InvalidInputError) as info:
        convert_openvla(src, dst, vision_heads=VISION_HEADS, progress=False)
    message = str(info.value)
    for needle in needles:
        assert needle in message
    assert not dst.exists(), "a failed conversion left files"
    assert not list(dst.parent.glob(f".{dst.name}*")), "a failed conversion left files"
    return message


def test_unused_tensors_are_named_and_skipped(parity: Parity) -> None:
    meta = json.loads((parity.converted / "config.json").read_text())
    unused = meta["unused_tensors"]
    assert sorted(unused) == sorted(ATTENTION_POOL + FINAL_NORMS)  # timm's SigLIP pooling head, the final norms
    assert meta["openvla"]["action_vocab_size"] == parity.torch_model.vocab_size - 64
    assert (parity.converted / "tokenizer.model").read_bytes() == (parity.source / "tokenizer.model").read_bytes()
    assert json.loads((parity.converted / "dataset_statistics.json").read_text()) == json.loads(
        (parity.source / "dataset_statistics.json").read_text()
    )


def test_missing_tensor_is_named(parity: Parity, tmp_path: Path) -> None:
    name = "language_model.model.layers.1.mlp.up_proj.weight"
    src = _rewrite(parity.source, tmp_path / "src", lambda t: {k: v for k, v in t.items() if k != name})
    _convert_fails(src, tmp_path / "dst", "1 missing tensors", name)


def test_unexpected_tensor_is_named(parity: Parity, tmp_path: Path) -> None:
    name = "vision_backbone.featurizer.blocks.0.attn.extra_bias"
    src = _rewrite(parity.source, tmp_path / "src", lambda t: {**t, name: np.zeros(3, np.float32)})
    _convert_fails(src, tmp_path / "dst", "unexpected tensors", name)


def test_wrong_shape_is_named(parity: Parity, tmp_path: Path) -> None:
    name = "projector.fc2.weight"
    src = _rewrite(parity.source, tmp_path / "src", lambda t: {**t, name: t[name][:, :-1]})
    _convert_fails(src, tmp_path / "dst", "unexpected shapes", name)


def test_missing_files_and_existing_destination(parity: Parity, tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(parity.source, src)
    (src / "dataset_statistics.json").unlink()
    _convert_fails(src, tmp_path / "dst", "dataset_statistics.json")
    with pytest.raises(FileExistsError, match="already exists"):
        convert_openvla(parity.source, parity.converted, vision_heads=VISION_HEADS, progress=False)
    with pytest.raises(InvalidInputError, match="not a directory"):
        convert_openvla(tmp_path / "nowhere", tmp_path / "dst2", progress=False)


def test_unknown_head_count_asks_for_the_flag(parity: Parity, tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(parity.source, src)
    config = json.loads((src / "config.json").read_text())
    config["timm_model_ids"][0] = "vit_small_patch14_reg4_dinov2.lvd142m"
    (src / "config.json").write_text(json.dumps(config))
    with pytest.raises(InvalidInputError, match="--vision_heads"):
        convert_openvla(src, tmp_path / "dst", progress=False)


def test_bf16_checkpoint_keeps_bf16_and_loads_exactly(parity: Parity, tmp_path: Path) -> None:
    """OpenVLA ships bf16 weights: they are stored as bf16 and loaded into float32 without further rounding."""

    def to_bf16(tensors: dict) -> dict:
        return {k: v.astype(ml_dtypes.bfloat16) for k, v in tensors.items()}

    src = _rewrite(parity.source, tmp_path / "src", to_bf16)
    convert_openvla(src, tmp_path / "dst", vision_heads=VISION_HEADS, progress=False)
    stored = read_backbone_params(tmp_path / "dst")
    assert {a.dtype for a in stored.values()} == {np.dtype(ml_dtypes.bfloat16)}
    model, _ = load_pretrained(tmp_path / "dst")
    qkv = np.asarray(model.vision["dino"].blocks.attn.qkv.kernel[...])
    source = dict(iter_tensors(src, ["vision_backbone.featurizer.blocks.1.attn.qkv.weight"]))
    np.testing.assert_array_equal(
        qkv[1], source["vision_backbone.featurizer.blocks.1.attn.qkv.weight"].astype(np.float32).T
    )


def test_command_line(parity: Parity, tmp_path: Path) -> None:
    """The README's command, with a destination relative to the working directory (orbax wants absolute)."""
    ok = subprocess.run(
        [
            sys.executable,
            "-m",
            "mosvla_jax.convert.openvla",
            str(parity.source),
            "o",
            "--vision_heads",
            ",".join(map(str, VISION_HEADS)),
            "--quiet",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ok.returncode == 0, ok.stderr
    assert "converted" in ok.stdout
    assert (tmp_path / "o" / "params").is_dir()
    garbled = Path(shutil.copytree(parity.source, tmp_path / "garbled"))
    (garbled / "config.json").write_text('{"arch_specifier": "no-align+fused-gelu-mlp", ')
    for source, needle in ((tmp_path / "missing", "is not a directory"), (garbled, "config.json is not valid JSON")):
        bad = subprocess.run(
            [sys.executable, "-m", "mosvla_jax.convert.openvla", str(source), str(tmp_path / "p")],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert bad.returncode == 2
        assert bad.stderr.strip().startswith("error:"), bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        assert needle in bad.stderr
        assert not (tmp_path / "p").exists()


def test_training_starts_from_the_converted_backbone(parity: Parity) -> None:
    """`config.model.pretrained` initialises the train state's backbone from the converted checkpoint; a config
    whose architecture differs is refused with the field named."""
    from flax import nnx

    from configs import tiny
    from mosvla_jax.training.sharding import make_mesh, state_shardings
    from mosvla_jax.training.state import abstract_train_state, create_train_state

    config = tiny.get_config("mos_vla")
    for key in ("image_size", "vision", "projector_hidden", "llm"):
        config.model[key] = parity.info.model_config[key]
    config.model.lora.rank = 4
    config.model.pretrained = str(parity.converted)
    state = create_train_state(config)
    model, _ = nnx.merge(state.graphdef, state.state)
    stored = read_backbone_params(parity.converted)
    np.testing.assert_array_equal(
        np.asarray(model.llm.layers.mlp.down_proj.kernel[...]), stored[("llm", "layers", "mlp", "down_proj", "kernel")]
    )
    np.testing.assert_array_equal(
        np.asarray(model.vision["siglip"].pos_embed[...]), stored[("vision", "siglip", "pos_embed")]
    )
    # placed straight onto a mesh (as the training loop does): the same values, in the requested shardings
    specs = state_shardings(abstract_train_state(config).state, make_mesh(config), config.mesh.min_shard_size)
    placed = create_train_state(config, specs).state
    for a, b, spec in zip(jax.tree.leaves(state.state), jax.tree.leaves(placed), jax.tree.leaves(specs), strict=True):
        assert b.sharding == spec
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    config.model.llm.rope_theta = 500000.0
    with pytest.raises(InvalidInputError, match=r"config.model.llm.rope_theta"):
        create_train_state(config)
