"""Convert an OpenVLA Hugging Face checkpoint into a mosvla_jax checkpoint.

    python -m mosvla_jax.convert.openvla SRC DST [--vision_heads 16,16] [--llm_heads 32] [--llm_kv_heads 32]

SRC is an OpenVLA checkpoint directory: config.json, model-*.safetensors with model.safetensors.index.json
(or one model.safetensors), tokenizer.model and dataset_statistics.json. DST (which must not exist) gets:

    params/                  orbax checkpoint of the backbone parameters (vision, projector, llm), one entry
                             per layer under blocks/<i> and layers/<i>, in the checkpoint's dtype
    config.json              {"format", "model": our config.model, "openvla": facts about the source,
                              "unused_tensors": {name: why}}
    tokenizer.model          the checkpoint's sentencepiece model
    dataset_statistics.json  the checkpoint's action/proprio statistics (for un-normalising actions)

Tensors are read, re-laid out and written one group at a time (orbax partial saves), without torch, so memory
stays bounded by the write group size plus the largest tensor, whatever the checkpoint's size. Every tensor of
SRC must be either used or in a known-unused list (named in the error otherwise), and every parameter must be
found with the right shape; nothing is left at DST when conversion fails.
`mosvla_jax.models.pretrained.load_pretrained(DST)` builds the model from the result.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from flax import nnx
from tqdm import tqdm

from mosvla_jax.convert import openvla_config, openvla_names
from mosvla_jax.convert.safetensors_io import iter_tensors, tensor_shapes
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.models.mosvla import MoSVLA
from mosvla_jax.models.pretrained import BACKBONE_PARTS, FORMAT

REQUIRED_FILES = ("config.json", "tokenizer.model", "dataset_statistics.json")
WRITE_GROUP_BYTES = 256 * 1024**2  # tensors gathered per orbax partial save (bounds memory)
_ALIASES = {"ls1.scale_factor": "ls1.gamma", "ls2.scale_factor": "ls2.gamma"}  # timm's name for LayerScale


def backbone_parameter_shapes(model_cfg: Any) -> dict[tuple[str, ...], tuple[int, ...]]:
    """{path: shape} of the backbone parameters of MoSVLA(model_cfg), stacked layers unstacked, without
    allocating anything (nnx.eval_shape)."""
    abstract = nnx.eval_shape(lambda: MoSVLA(model_cfg, rngs=nnx.Rngs(0)))
    stacked = {}
    for path, leaf in nnx.to_flat_state(nnx.state(abstract, nnx.Param)):
        path = tuple(str(p) for p in path)
        if path[0] in BACKBONE_PARTS:
            stacked[path] = tuple(leaf.shape)
    return openvla_names.unstack_paths(stacked)


def plan_conversion(
    hf_config: dict,
    shapes: dict[str, tuple[tuple[int, ...], str]],
    model_cfg: Any,
) -> tuple[dict[str, tuple[str, ...]], dict[str, str]]:
    """Match checkpoint tensors to parameters.

    Takes config.json, {tensor name: (shape, dtype)} and our model config. Returns ({tensor name: parameter
    path}, {unused tensor name: reason}). Raises InvalidInputError naming every missing tensor, every tensor
    with a wrong shape and every tensor that is neither used nor known to be unused.
    """
    prefixes = openvla_config.featurizer_prefix_map(hf_config, shapes)
    patch = {name: int(v.patch_size) for name, v in model_cfg.vision.items()}
    mapping: dict[str, tuple[str, ...]] = {}
    missing, wrong = [], []
    for path, flax_shape in backbone_parameter_shapes(model_cfg).items():
        name = openvla_names.source_name(path, prefixes)
        alias = next((name[: -len(a)] + b for a, b in _ALIASES.items() if name.endswith(a)), None)
        if name not in shapes and alias in shapes:
            name = alias
        if name not in shapes:
            missing.append(name)
            continue
        want = openvla_names.expected_torch_shape(path, flax_shape, patch.get(path[1]) if path[0] == "vision" else None)
        if tuple(shapes[name][0]) != want:
            wrong.append(f"{name}: {tuple(shapes[name][0])} (expected {want})")
        mapping[name] = path
    unused, unexpected = {}, []
    for name in shapes:
        if name in mapping:
            continue
        reason = openvla_names.is_known_unused(name)
        if reason is None:
            unexpected.append(name)
        else:
            unused[name] = reason
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing tensors: {_first(missing)}")
    if wrong:
        problems.append(f"{len(wrong)} tensors with unexpected shapes: {_first(wrong)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected tensors: {_first(unexpected)}")
    if problems:
        raise InvalidInputError(
            "checkpoint does not match an OpenVLA model of the inferred shape ("
            + "; ".join(problems)
            + "); known unused tensors are listed in "
            "mosvla_jax/convert/openvla_names.py KNOWN_UNUSED"
        )
    return mapping, unused


def _first(items: list[str], n: int = 8) -> str:
    return ", ".join(items[:n]) + (f", ... ({len(items) - n} more)" if len(items) > n else "")


def _nest(tree: dict, path: tuple[str, ...], value: np.ndarray) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def convert_openvla(
    src: str | Path,
    dst: str | Path,
    *,
    vision_heads: tuple[int, ...] | None = None,
    llm_heads: int | None = None,
    llm_kv_heads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Convert the OpenVLA checkpoint directory `src` into a mosvla_jax checkpoint at `dst`.

    Head-count overrides are for checkpoints whose architecture ids the converter does not know (one value per
    featurizer for `vision_heads`). Returns a report: {"tensors", "bytes", "seconds", "unused_tensors",
    "model": config.model as a dict}. Raises InvalidInputError (bad or mismatched SRC) or FileExistsError (DST
    exists); on any failure DST is not created.
    """
    from orbax.checkpoint.experimental.v1 import partial

    src, dst = Path(src), Path(dst).absolute()  # orbax writes only to absolute paths
    if not src.is_dir():
        raise InvalidInputError(f"SRC {src} is not a directory; pass the directory of an OpenVLA checkpoint")
    absent = [f for f in REQUIRED_FILES if not (src / f).is_file()]
    if absent:
        raise InvalidInputError(
            f"SRC {src} lacks {absent}; an OpenVLA checkpoint directory has "
            f"{list(REQUIRED_FILES)} and its safetensors shards"
        )
    if dst.exists():
        raise FileExistsError(f"DST {dst} already exists; remove it or choose another path")
    hf_config = _read_json(src / "config.json", "an OpenVLA config.json")
    statistics = _read_json(src / "dataset_statistics.json", "OpenVLA's dataset_statistics.json")
    shapes = tensor_shapes(src)
    model_cfg = openvla_config.model_config(
        hf_config, shapes, vision_heads=vision_heads, llm_heads=llm_heads, llm_kv_heads=llm_kv_heads
    )
    _check_tokenizer(src / "tokenizer.model", model_cfg.llm.vocab_size)
    mapping, unused = plan_conversion(hf_config, shapes, model_cfg)

    start = time.perf_counter()
    staging = dst.parent / f".{dst.name}.incomplete"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    params_dir = str(staging / "params")  # orbax's PathLike is str | epath.Path, not pathlib.Path
    total_bytes = sum(math.prod(shapes[n][0]) * np.dtype(_np_dtype(shapes[n][1])).itemsize for n in mapping)
    try:
        group: dict = {}
        group_bytes = 0
        bar = tqdm(total=total_bytes, unit="B", unit_scale=True, desc="convert", disable=not progress)
        for name, tensor in iter_tensors(src, _file_order(src, mapping)):
            array = openvla_names.torch_to_flax(mapping[name], tensor)
            _nest(group, mapping[name], array)
            group_bytes += array.nbytes
            bar.update(array.nbytes)
            if group_bytes >= WRITE_GROUP_BYTES:
                partial.save(params_dir, group)
                group, group_bytes = {}, 0
        if group:
            partial.save(params_dir, group)
        partial.finalize(params_dir)
        bar.close()
        report = {
            "format": FORMAT,
            "model": model_cfg.to_dict(),
            "openvla": _source_facts(hf_config, shapes, model_cfg),
            "unused_tensors": unused,
        }
        (staging / "config.json").write_text(json.dumps(_jsonable(report), indent=2) + "\n")
        shutil.copyfile(src / "tokenizer.model", staging / "tokenizer.model")
        (staging / "dataset_statistics.json").write_text(json.dumps(statistics, indent=2) + "\n")
        staging.rename(dst)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return {
        "tensors": len(mapping),
        "bytes": total_bytes,
        "seconds": time.perf_counter() - start,
        "unused_tensors": unused,
        "model": model_cfg.to_dict(),
    }


def _read_json(path: Path, what: str) -> dict[str, Any]:
    """The JSON object in `path`; InvalidInputError naming the file if it is not one."""
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except OSError as error:
        raise InvalidInputError(f"{path} cannot be read ({error.strerror or error}); SRC must hold {what}") from None
    except (ValueError, RecursionError) as error:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise InvalidInputError(f"{path} is not valid JSON ({error}); SRC must hold {what}") from None
    if not isinstance(value, dict):
        raise InvalidInputError(f"{path} holds a JSON {type(value).__name__}, not an object; SRC must hold {what}")
    return value


def _np_dtype(safetensors_dtype: str) -> Any:
    import ml_dtypes

    table = {"BF16": ml_dtypes.bfloat16, "F16": np.float16, "F32": np.float32, "F64": np.float64}
    if safetensors_dtype not in table:
        raise InvalidInputError(f"tensor dtype {safetensors_dtype} is not a floating type the converter reads")
    return table[safetensors_dtype]


def _file_order(src: Path, mapping: dict[str, tuple[str, ...]]) -> list[str]:
    """Needed tensors grouped by shard, so each shard file is opened once."""
    from mosvla_jax.convert.safetensors_io import tensor_locations

    locations = tensor_locations(src)
    return sorted(mapping, key=lambda n: (str(locations[n]), n))


def _check_tokenizer(path: Path, vocab_size: int) -> None:
    import sentencepiece as spm

    try:
        sp = spm.SentencePieceProcessor(model_file=str(path))
    except (OSError, RuntimeError) as error:
        raise InvalidInputError(f"{path} is not a sentencepiece model ({error})") from error
    if sp.get_piece_size() > vocab_size:
        raise InvalidInputError(
            f"tokenizer {path} has {sp.get_piece_size()} pieces but the embedding has only "
            f"{vocab_size} rows; tokenizer and weights do not belong together"
        )


def _source_facts(hf_config: dict, shapes: dict, model_cfg: Any) -> dict[str, Any]:
    pad_multiple = int(hf_config.get("pad_to_multiple_of", 0) or 0)
    dtypes = sorted({dtype for _, dtype in shapes.values()})
    return {
        "timm_model_ids": hf_config.get("timm_model_ids"),
        "llm_backbone_id": hf_config.get("llm_backbone_id"),
        "n_action_bins": int(hf_config.get("n_action_bins", 256)),
        # OpenVLA's action tokens are the last n_action_bins ids of the unpadded vocabulary
        "action_vocab_size": int(model_cfg.llm.vocab_size) - pad_multiple,
        "pad_token_id": hf_config.get("pad_token_id"),
        "source_dtypes": dtypes,
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _parse_ints(text: str | None) -> tuple[int, ...] | None:
    if not text:
        return None
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError as error:
        raise InvalidInputError(f"expected comma-separated integers, got {text!r}") from error


def main(argv: list[str] | None = None) -> None:
    """CLI entry point: parse SRC DST and the overrides, convert, print a one-line summary."""
    import argparse

    from mosvla_jax.cli import quiet_logs
    from mosvla_jax.errors import MosVlaError

    parser = argparse.ArgumentParser(
        prog="python -m mosvla_jax.convert.openvla", description=(__doc__ or "").split("\n\n")[0]
    )
    parser.add_argument("src", help="OpenVLA Hugging Face checkpoint directory")
    parser.add_argument("dst", help="output directory (must not exist)")
    parser.add_argument("--vision_heads", "--vision-heads", help="attention heads per featurizer, e.g. 16,16")
    parser.add_argument("--llm_heads", "--llm-heads", type=int, help="LLM attention heads")
    parser.add_argument("--llm_kv_heads", "--llm-kv-heads", type=int, help="LLM key/value heads")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    quiet_logs()
    try:
        report = convert_openvla(
            args.src,
            args.dst,
            vision_heads=_parse_ints(args.vision_heads),
            llm_heads=args.llm_heads,
            llm_kv_heads=args.llm_kv_heads,
            progress=not args.quiet,
        )
    except (MosVlaError, FileExistsError) as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    print(
        f"converted {report['tensors']} tensors ({report['bytes'] / 1e9:.2f} GB) in {report['seconds']:.1f} s "
        f"to {args.dst}; skipped {len(report['unused_tensors'])} unused tensors"
    )


if __name__ == "__main__":
    main()
