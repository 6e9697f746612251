"""Load a converted OpenVLA checkpoint (written by `python -m mosvla_jax.convert.openvla`) into a MoSVLA.

    model, info = load_pretrained("checkpoints/openvla-7b")            # MoS-VLA: backbone + random basis head
    hidden = model.action_hidden_states(images, tokens, token_mask)   # (B, 7, 4096)

The checkpoint stores one entry per layer (blocks/<i>, layers/<i>); loading stacks them on the leading layer
axis our scanned layers use and casts them to the model's parameter dtype.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from ml_collections import ConfigDict

from mosvla_jax.errors import CheckpointNotFoundError, InvalidInputError
from mosvla_jax.models.mosvla import MoSVLA, create_model

FORMAT = "mosvla_jax.openvla/1"  # written by mosvla_jax.convert.openvla into config.json
STACKED = ("blocks", "layers")  # modules stacked on a leading layer axis in the model, one entry per layer on disk
BACKBONE_PARTS = ("vision", "projector", "llm")  # what a converted checkpoint provides


@dataclasses.dataclass(frozen=True)
class PretrainedInfo:
    """What a converted checkpoint carries besides the weights.

    model_config: our `config.model` for the checkpoint. tokenizer_path: its sentencepiece model.
    statistics: dataset_statistics.json (per dataset: action/proprio mean, std, q01, q99, mask, counts).
    openvla: facts about the source (timm ids, n_action_bins, action_vocab_size, pad_token_id).
    """

    model_config: ConfigDict
    tokenizer_path: Path
    statistics: dict[str, Any]
    openvla: dict[str, Any]


def read_pretrained_info(checkpoint_dir: str | Path) -> PretrainedInfo:
    """Read config.json, statistics and tokenizer location of a converted checkpoint (no weights)."""
    root = Path(checkpoint_dir)
    config_file = root / "config.json"
    if not config_file.is_file() or not (root / "params").is_dir():
        raise CheckpointNotFoundError(
            f"{root} is not a converted OpenVLA checkpoint (no config.json and params/); "
            "create one with `python -m mosvla_jax.convert.openvla SRC DST`"
        )
    meta = json.loads(config_file.read_text())
    if meta.get("format") != FORMAT:
        raise InvalidInputError(
            f"{config_file} has format {meta.get('format')!r}, expected {FORMAT!r}; re-run the converter"
        )
    stats_file = root / "dataset_statistics.json"
    statistics = json.loads(stats_file.read_text()) if stats_file.is_file() else {}
    return PretrainedInfo(ConfigDict(meta["model"]), root / "tokenizer.model", statistics, meta.get("openvla", {}))


def _stack_layers(tree: Any) -> Any:
    """Turn {"blocks": {"0": subtree, "1": ...}} into {"blocks": subtree with leaves stacked on axis 0}."""
    if not isinstance(tree, dict):
        return tree
    out = {}
    for key, value in tree.items():
        if key in STACKED and isinstance(value, dict):
            layers = [_stack_layers(value[str(i)]) for i in range(len(value))]
            out[key] = jax.tree.map(lambda *xs: np.stack(xs), *layers)
        else:
            out[key] = _stack_layers(value)
    return out


def backbone_filter() -> Any:
    """nnx filter of the parameters a converted checkpoint provides: Params (not LoRA factors) of the vision
    encoders, the projector and the llm."""
    return nnx.All(nnx.Param, nnx.Not(nnx.LoRAParam), nnx.Any(*(nnx.PathContains(p) for p in BACKBONE_PARTS)))


def read_backbone_params(checkpoint_dir: str | Path) -> dict[tuple[str, ...], np.ndarray]:
    """{parameter path: array} of a converted checkpoint, layers stacked on axis 0, in the stored dtype."""
    from orbax.checkpoint.experimental import v1

    params_dir = Path(checkpoint_dir) / "params"
    if not params_dir.is_dir():
        raise CheckpointNotFoundError(f"{params_dir} does not exist; convert a checkpoint into {checkpoint_dir} first")
    return dict(_flatten(_stack_layers(v1.load_pytree(params_dir))))


def _fill(
    targets: dict[tuple[str, ...], Any],
    stored: dict[tuple[str, ...], np.ndarray],
    place: Callable[[tuple[str, ...], np.ndarray], Any],
) -> dict:
    """{path: target Variable holding place(path, checkpoint array cast on the host to the target's dtype)} for
    every path of `targets` (abstract Variables); InvalidInputError on a missing, extra or mis-shaped array."""
    extra = sorted(".".join(k) for k in stored if k not in targets)
    missing = sorted(".".join(k) for k in targets if k not in stored)
    if extra or missing:
        raise InvalidInputError(
            f"converted checkpoint and model config disagree: parameters only in the checkpoint "
            f"{extra[:5]}, only in the model {missing[:5]}; build the model from the "
            "checkpoint's config (read_pretrained_info)"
        )
    out = {}
    for key, target in targets.items():
        array = stored[key]
        if tuple(target.shape) != tuple(array.shape):
            raise InvalidInputError(
                f"parameter {'.'.join(key)}: checkpoint shape {tuple(array.shape)}, model "
                f"shape {tuple(target.shape)}; build the model from the checkpoint's config"
            )
        out[key] = target.replace(place(key, np.asarray(array).astype(target.dtype, copy=False)))
    return out


def initialise(
    build: Callable[[], Any],
    backbone_dir: str | Path | None = None,
    *,
    model_path: tuple[Any, ...] = (),
    shardings: Any = None,
    place: Callable[[tuple[Any, ...], np.ndarray], Any] | None = None,
) -> tuple[nnx.GraphDef, nnx.State]:
    """(graphdef, state) of `build()`, initialised by one jitted computation, with the backbone taken from the
    converted checkpoint `backbone_dir` (when given) instead of drawn: left out of the jit's outputs, its random
    draws are dead code, so a 7B backbone is never initialised randomly.

    Args:
      build: returns a MoSVLA, or a graph (e.g. (model, optimizer)) whose entry `model_path` is the MoSVLA.
      shardings: None, or NamedShardings of the whole state: the jitted part is written straight into them.
      place(path in the state, host array) -> array: where each checkpoint array goes (default: the default
        device).
    Raises InvalidInputError for a checkpoint array that is missing, extra or mis-shaped.
    """
    graphdef, abstract = nnx.split(nnx.eval_shape(build))
    fresh_part = nnx.Not(backbone_filter()) if backbone_dir else nnx.Everything()
    out_shardings = None if shardings is None else nnx.filter_state(shardings, fresh_part)
    fresh = jax.jit(lambda: nnx.state(build(), fresh_part), out_shardings=out_shardings)()
    if not backbone_dir:
        return graphdef, fresh
    depth = len(model_path)  # checkpoint paths start at the model
    # backbone paths are attribute names only (the layers are stacked, not a list), as in the checkpoint
    targets = cast(
        dict[tuple[str, ...], Any],
        {key[depth:]: v for key, v in nnx.to_flat_state(nnx.filter_state(abstract, backbone_filter()))},
    )
    put = place or (lambda _, array: jnp.asarray(array))
    placed = _fill(targets, read_backbone_params(backbone_dir), lambda key, array: put((*model_path, *key), array))
    flat = dict(nnx.to_flat_state(abstract))
    flat.update(dict(nnx.to_flat_state(fresh)))
    flat.update({(*model_path, *key): variable for key, variable in placed.items()})
    return graphdef, nnx.from_flat_state(flat)


def _flatten(tree: Any, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    if isinstance(tree, dict):
        return [item for k, v in tree.items() for item in _flatten(v, (*prefix, str(k)))]
    return [(prefix, tree)]


ARCHITECTURE_FIELDS = ("image_size", "vision", "projector_hidden", "llm")


def check_architecture(model_cfg: Any, checkpoint_cfg: Any) -> None:
    """Raise InvalidInputError naming the first field of `config.model` (image size, featurizers, projector,
    llm) that differs from the converted checkpoint's config; head, LoRA and dtype may differ."""
    mine = {k: model_cfg[k] for k in ARCHITECTURE_FIELDS}
    theirs = {k: checkpoint_cfg[k] for k in ARCHITECTURE_FIELDS}
    for key, value in _flatten(json.loads(json.dumps(_plain(theirs)))):
        ours = _lookup(json.loads(json.dumps(_plain(mine))), key)
        if ours != value:
            raise InvalidInputError(
                f"config.model.{'.'.join(key)} = {ours!r} but the pretrained checkpoint has "
                f"{value!r}; set it to the checkpoint's value (see its config.json)"
            )


def _plain(value: Any) -> Any:
    if hasattr(value, "to_dict"):
        value = value.to_dict()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _lookup(tree: Any, key: tuple[str, ...]) -> Any:
    for part in key:
        if not isinstance(tree, dict) or part not in tree:
            return None
        tree = tree[part]
    return tree


def load_pretrained(
    checkpoint_dir: str | Path,
    *,
    head: dict[str, Any] | None = None,
    lora: dict[str, Any] | None = None,
    dtype: str | None = None,
    seed: int = 0,
) -> tuple[MoSVLA, PretrainedInfo]:
    """Build a MoSVLA with a converted OpenVLA backbone.

    Takes the converted checkpoint directory and optional overrides of `config.model.head` (e.g.
    {"num_basis": 16}), `config.model.lora` ({"rank": 32, "alpha": 16}) and the compute dtype; the basis head
    and LoRA factors are initialised from `seed`. Returns (model, PretrainedInfo).
    """
    info = read_pretrained_info(checkpoint_dir)
    cfg = ConfigDict(info.model_config.to_dict())
    if head:
        cfg.head.update(head)
    if lora:
        cfg.lora.update(lora)
    if dtype:
        cfg.dtype = dtype
    model = nnx.merge(*initialise(lambda: create_model(cfg, seed=seed), checkpoint_dir))
    return model, dataclasses.replace(info, model_config=cfg)
