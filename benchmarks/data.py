"""Data pipeline throughput against what the train step consumes: is the streaming pipeline the bottleneck?

    python benchmarks/data.py [--parts A,B,C] [--batches 40] [--batch_size 32] [--image_size 224]
    python benchmarks/data.py --parts D [--resume_batches 1000] --output benchmarks/results/resume.json

A. Pipeline: the streaming training pipeline (`build_mixture(cfg, split="train")` read through `BatchIterator`, so
   host-side prompt tokenisation and the tf -> numpy copy are included) at --image_size (default 224, OpenVLA's
   resolution), with and without OpenVLA's augmentation (`PipelineConfig.augment`), for
   - "bridge": the real BridgeData V2 sample (`bridge_dataset` in --bridge_dir, default ../shared/data/rlds
     beside the repository; the row is skipped with a message when the folder is absent), and
   - "generated": the generated default dataset (--generated_dir, default data/generated; generated with
     `python -m mosvla_jax.data.world.generate --config configs/tiny.py` when the default folder is missing), all
     training labs of configs/tiny.py as one mixture with weights 1.
   Statistics go to a temporary cache folder (`PipelineConfig.statistics_cache`), never next to the data. They are
   computed first and timed on their own ("statistics", cold cache); then "first batch" is build_mixture (warm
   statistics cache) + the first batch: opening the files and filling the shuffle buffer (--shuffle_buffer,
   default 1000 frames, sized to these tiny datasets). After --warmup more batches, --batches batches are timed:
   frames/s = steps/s of one frame each, batches/s at --batch_size.
   Both datasets are tiny (Bridge: 25 + 25 episodes of 10 steps at 64 x 64) and are repeated forever, so after
   the warm-up the figures measure decode + Lanczos3 resize to --image_size + augment + batch + tokenise: the
   per-frame work that matters at scale, not reading from disk (a full Bridge or OXE mix also pays for file
   reads and larger JPEGs).
   Both use the generated dataset's sentencepiece tokenizer (Bridge brings none; Llama-2's is not here). Bridge
   prompts are padded to 160 tokens (byte fallback makes them long), the generated ones to 32.
B. Train steps: configs/tiny.py's MoS-VLA and `benchmarks.model_configs.small_config()` at the model image sizes those
   configs use (32 and 64 pixels; the pipeline of A resizes to --image_size instead, a larger and so dearer
   resize), timed by `benchmarks.model_throughput.model_throughput` (the project's own train step on random inputs,
   compile excluded, median of --steps calls after 2 warm-up calls), and "small_224": the small config at 224 x 224
   with OpenVLA's patch 14 (256 patches per ViT, 1 + 256 + 31 + 7 = 295 decoder tokens; patch 8 would give 784
   patches and 823 decoder tokens, minutes per step on this CPU) over --steps_224 calls.
C. Verdict: pipeline frames/s divided by train-step samples/s, per pipeline row and model; above 1 the pipeline
   keeps up with the train step, below 1 the train step waits for data.
D. Resume: how a resumed run reaches step N of the stream (generated labs, --image_size, with augmentation):
   reading N batches and then one (what resuming cost before) against `build_mixture(start_batch=N)` and its
   first batch (frames before N are sampled and shuffled again, but not decoded); both include building the
   mixture with warm statistics, and the two batches must be identical.
The CPU count and the load average (`os.getloadavg()`) before and after each part are recorded, with the share
of the machine's CPU time other processes used during each part (`benchmarks.cpu_contention.contention`).

Prints a table per part and writes benchmarks/results/data.json (--output).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import jax
import numpy as np
from absl import logging as absl_logging
from ml_collections import ConfigDict

from benchmarks.common import RESULTS_DIR, ROOT, comma_separated, machine_info, write_json
from benchmarks.cpu_contention import contention
from benchmarks.model_configs import MODELS, small_config
from benchmarks.model_throughput import model_throughput
from configs import tiny
from mosvla_jax.data.pipeline.batches import BatchIterator, build_mixture
from mosvla_jax.data.pipeline.config import PipelineConfig
from mosvla_jax.data.pipeline.trajectories import dataset_statistics
from mosvla_jax.data.prompts import TOKENIZER_FILE, PromptEncoder, Tokenizer

RESULTS = RESULTS_DIR / "data.json"
BRIDGE_DIR = ROOT.parent / "shared" / "data" / "rlds"
GENERATED_DIR = ROOT / "data" / "generated"
BRIDGE_NAME = "bridge_dataset"
BRIDGE_MAX_TOKENS = 160  # Bridge prompts through the generated tokenizer's byte fallback (as tests/data do)
PATCH_224 = 14  # OpenVLA's ViT patch at 224 x 224
absl_logging.set_verbosity(absl_logging.ERROR)  # TFDS warns once per lab that shuffled files lose their order


def _relative(path: Path) -> str:
    """`path` relative to the repository (with ../ where it lies beside it), so results carry no machine paths."""
    return os.path.relpath(Path(path).resolve(), ROOT)


# ====================================================================== A. pipeline


def training_labs() -> list[str]:
    """Sorted names of configs/tiny.py's training labs (the held-out ones are not trained on)."""
    labs = tiny.get_config("mos_vla").data.datasets
    return sorted(name for name, lab in labs.items() if not lab.held_out)


def ensure_generated(data_dir: Path) -> None:
    """Generate the default dataset into data/generated when it is missing (only that folder; any other
    --generated_dir must exist)."""
    if (data_dir / TOKENIZER_FILE).is_file():
        return
    if data_dir.resolve() != GENERATED_DIR.resolve():
        raise FileNotFoundError(f"no generated dataset at {str(data_dir)!r} (no {TOKENIZER_FILE})")
    print(
        f"{_relative(data_dir)} is missing: generating it (python -m mosvla_jax.data.world.generate "
        "--config configs/tiny.py)",
        flush=True,
    )
    subprocess.run(
        [sys.executable, "-m", "mosvla_jax.data.world.generate", "--config", "configs/tiny.py"], cwd=ROOT, check=True
    )


def pipeline_throughput(
    data_dir: Path,
    datasets: Sequence[tuple[str, float]],
    tokenizer: Tokenizer,
    max_tokens: int,
    *,
    image_size: int,
    batch_size: int,
    batches: int,
    warmup: int,
    augment: bool,
    shuffle_buffer: int,
    statistics_cache: Path,
    seed: int = 0,
) -> dict[str, Any]:
    """Throughput of the training stream: `BatchIterator` over `build_mixture(cfg, split="train")`.

    Each batch is {"images": (B, S, S, 3) uint8 with S = image_size, "tokens" / "token_mask": (B, max_tokens),
    "actions": (B, 7), "proprio": (B, P), "dataset_id": (B,)} with B = batch_size.
    Statistics are computed (or read) into `statistics_cache` first, timed as "statistics_s"; "first_batch_s" is
    build_mixture + the first batch (file opening, shuffle-buffer fill); then `warmup` untimed batches and
    `batches` timed ones. Returns {"statistics_s", "first_batch_s", "warmup_batches", "batches", "frames",
    "seconds", "batches_per_s", "frames_per_s", "batch_ms_median", "batch_ms_p90", "batch_ms_max",
    "image_shape", "datasets", "augment", ...}.
    """
    cfg = PipelineConfig(
        data_dir=str(data_dir),
        datasets=tuple(datasets),
        image_size=image_size,
        batch_size=batch_size,
        shuffle_buffer=shuffle_buffer,
        augment=augment,
        seed=seed,
        statistics_cache=str(statistics_cache),
    )
    start = time.perf_counter()
    for name, _ in datasets:
        dataset_statistics(cfg, name, progress=False)
    statistics_s = time.perf_counter() - start

    start = time.perf_counter()
    iterator = BatchIterator(build_mixture(cfg, split="train", progress=False), PromptEncoder(tokenizer, max_tokens))
    first = next(iterator)
    first_batch_s = time.perf_counter() - start
    for _ in range(warmup):
        next(iterator)
    times = []
    begin = time.perf_counter()
    for _ in range(batches):
        tick = time.perf_counter()
        batch = next(iterator)
        times.append(time.perf_counter() - tick)
    seconds = time.perf_counter() - begin
    if batch.images.shape != (batch_size, image_size, image_size, 3) or first.tokens.shape[1] != max_tokens:
        raise AssertionError(f"unexpected batch shapes {batch.images.shape}, {first.tokens.shape}")
    ms = np.asarray(times) * 1e3
    return {
        "datasets": [name for name, _ in datasets],
        "augment": augment,
        "image_size": image_size,
        "batch_size": batch_size,
        "max_tokens": max_tokens,
        "shuffle_buffer": shuffle_buffer,
        "image_shape": list(batch.images.shape),
        "statistics_s": statistics_s,
        "first_batch_s": first_batch_s,
        "warmup_batches": warmup,
        "batches": batches,
        "frames": batches * batch_size,
        "seconds": seconds,
        "batches_per_s": batches / seconds,
        "frames_per_s": batches * batch_size / seconds,
        "batch_ms_median": float(np.median(ms)),
        "batch_ms_p90": float(np.percentile(ms, 90)),
        "batch_ms_max": float(ms.max()),
    }


def resume_cost(
    data_dir: Path,
    datasets: Sequence[tuple[str, float]],
    tokenizer: Tokenizer,
    max_tokens: int,
    *,
    image_size: int,
    batch_size: int,
    shuffle_buffer: int,
    resume_batches: int,
    statistics_cache: Path,
    seed: int = 0,
) -> dict[str, Any]:
    """Seconds to the batch `resume_batches` of the augmented training stream: read up to it ("read_s") or
    start there (`build_mixture(start_batch=...)`, "start_batch_s"). Returns those, "speedup", "identical"
    (the two batches are equal: raises AssertionError otherwise) and the settings."""
    cfg = PipelineConfig(
        data_dir=str(data_dir),
        datasets=tuple(datasets),
        image_size=image_size,
        batch_size=batch_size,
        shuffle_buffer=shuffle_buffer,
        augment=True,
        seed=seed,
        statistics_cache=str(statistics_cache),
    )
    build_mixture(cfg, progress=False)  # statistics computed and cached outside the timings
    start = time.perf_counter()
    iterator = BatchIterator(build_mixture(cfg, progress=False), PromptEncoder(tokenizer, max_tokens))
    for _ in range(resume_batches):
        next(iterator)
    read = next(iterator)
    read_s = time.perf_counter() - start
    start = time.perf_counter()
    started = next(
        BatchIterator(
            build_mixture(cfg, progress=False, start_batch=resume_batches), PromptEncoder(tokenizer, max_tokens)
        )
    )
    start_batch_s = time.perf_counter() - start
    if not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(read), jax.tree.leaves(started), strict=True)):
        raise AssertionError(f"the stream started at batch {resume_batches} differs from the one read up to it")
    return {
        "resume_batches": resume_batches,
        "frames_skipped": resume_batches * batch_size,
        "read_s": read_s,
        "start_batch_s": start_batch_s,
        "speedup": read_s / start_batch_s,
        "identical": True,
        "image_size": image_size,
        "batch_size": batch_size,
        "augment": True,
    }


def pipeline_sources(bridge_dir: Path, generated_dir: Path, names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """{source: {"data_dir", "datasets", "max_tokens"} or {"skipped": reason}} for each of `names`
    ("bridge", "generated")."""
    sources: dict[str, dict[str, Any]] = {}
    for name in names:
        if name == "bridge":
            if not (bridge_dir / BRIDGE_NAME).is_dir():
                sources[name] = {
                    "skipped": f"no {BRIDGE_NAME} in {_relative(bridge_dir)} (the real BridgeData V2 sample is absent)"
                }
            else:
                sources[name] = {
                    "data_dir": bridge_dir,
                    "datasets": [(BRIDGE_NAME, 1.0)],
                    "max_tokens": BRIDGE_MAX_TOKENS,
                }
        elif name == "generated":
            ensure_generated(generated_dir)
            sources[name] = {
                "data_dir": generated_dir,
                "datasets": [(lab, 1.0) for lab in training_labs()],
                "max_tokens": int(tiny.get_config("mos_vla").data.max_prompt_tokens),
            }
        else:
            raise ValueError(f"unknown pipeline source {name!r}; choose bridge or generated")
    return sources


def pipelines(
    sources: dict[str, dict[str, Any]],
    tokenizer: Tokenizer,
    *,
    augment: Sequence[bool],
    image_size: int,
    batch_size: int,
    batches: int,
    warmup: int,
    shuffle_buffer: int,
    busy: dict[str, dict],
) -> dict[str, Any]:
    """Run `pipeline_throughput` for every source and augmentation setting, one statistics cache per source in a
    temporary folder (so the second setting reads cached statistics). Returns {"<source>" or
    "<source>+augment": row or {"skipped": reason}}; `busy` gets each row's `contention` record."""
    rows: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="data_benchmark_statistics_") as cache:
        for source, spec in sources.items():
            for aug in augment:
                key = f"{source}+augment" if aug else source
                if "skipped" in spec:
                    rows[key] = {"skipped": spec["skipped"]}
                    print(f"A. {key}: skipped ({spec['skipped']})", flush=True)
                    continue
                print(
                    f"A. {key}: {len(spec['datasets'])} dataset(s), {warmup} + {batches} batches of "
                    f"{batch_size} at {image_size} x {image_size}",
                    flush=True,
                )
                load_before = os.getloadavg()
                with contention(busy.setdefault(f"A {key}", {})):
                    row = pipeline_throughput(
                        spec["data_dir"],
                        spec["datasets"],
                        tokenizer,
                        spec["max_tokens"],
                        image_size=image_size,
                        batch_size=batch_size,
                        batches=batches,
                        warmup=warmup,
                        augment=aug,
                        shuffle_buffer=shuffle_buffer,
                        statistics_cache=Path(cache) / source,
                    )
                row.update(
                    data_dir=_relative(spec["data_dir"]),
                    load_before=load_before,
                    load_after=os.getloadavg(),
                    other_cpu_fraction=busy[f"A {key}"]["other_cpu_fraction"],
                )
                rows[key] = row
    return rows


# ====================================================================== B. train steps


def small_224_config(patch: int = PATCH_224) -> ConfigDict:
    """`small_config()` (benchmarks/model_configs.py) at 224 x 224 with ViT patch `patch` (default 14, OpenVLA's:
    16 x 16 = 256 patches per ViT, so the decoder reads 1 + 256 + 31 + 7 = 295 tokens). Everything else as
    small_config."""
    c = small_config()
    c.data.image_size = 224
    c.model.image_size = 224
    c.model.vision.dino.patch_size = patch
    c.model.vision.siglip.patch_size = patch
    return c


TRAIN_MODELS = {**MODELS, "small_224": small_224_config}


def train_steps(
    models: Sequence[str], batch_size: int, steps: int, steps_224: int, busy: dict[str, dict]
) -> dict[str, Any]:
    """`benchmarks.model_throughput.model_throughput` of each model (random batches of `batch_size`): {model: {"params",
    "image_size", "decoder_tokens", "batch_size", "steps", "compile_s", "step_s" (median), "samples_per_s",
    "steps_per_s", "load_before", "load_after", "other_cpu_fraction"}}."""
    rows = {}
    for name in models:
        n = steps_224 if name == "small_224" else steps
        config = TRAIN_MODELS[name]()
        print(
            f"B. {name}: train step at {config.model.image_size} x {config.model.image_size}, batch {batch_size}, "
            f"{n} timed steps",
            flush=True,
        )
        load_before = os.getloadavg()
        with contention(busy.setdefault(f"B {name}", {})):
            result = model_throughput(config, batch_size, n)
        step = result["train_step"]
        rows[name] = {
            "params": result["params"],
            "image_size": result["image_size"],
            "decoder_tokens": result["decoder_tokens"],
            "batch_size": batch_size,
            "steps": n,
            "compile_s": step["compile_s"],
            "step_s": step["median_s"],
            "step_min_s": step["min_s"],
            "samples_per_s": step["samples_per_s"],
            "steps_per_s": 1.0 / step["median_s"],
            "load_before": load_before,
            "load_after": os.getloadavg(),
            "other_cpu_fraction": busy[f"B {name}"]["other_cpu_fraction"],
        }
    return rows


# ====================================================================== C. verdict


def verdict(pipeline_rows: dict[str, Any], model_rows: dict[str, Any]) -> dict[str, dict[str, float]]:
    """{pipeline row: {model: pipeline frames/s / train-step samples/s}} (> 1: the pipeline keeps up)."""
    return {
        key: {name: row["frames_per_s"] / model["samples_per_s"] for name, model in model_rows.items()}
        for key, row in pipeline_rows.items()
        if "skipped" not in row
    }


# ====================================================================== tables and main


def _load(x: Sequence[float]) -> str:
    return f"{x[0]:.2f}"


def print_pipelines(rows: dict[str, Any]) -> None:
    print("\nA. streaming pipeline through BatchIterator (decode + resize + augment + batch + tokenise)")
    print(
        f"{'pipeline':<20}{'image':>8}{'batch':>6}{'stats':>8}{'1st batch':>10}{'frames/s':>10}{'batches/s':>10}"
        f"{'ms/batch':>9}{'p90':>8}{'load':>12}{'others':>7}"
    )
    for key, r in rows.items():
        if "skipped" in r:
            print(f"{key:<20}skipped: {r['skipped']}")
            continue
        print(
            f"{key:<20}{r['image_size']:>5}px{r['batch_size']:>6}{r['statistics_s']:>7.1f}s{r['first_batch_s']:>9.1f}s"
            f"{r['frames_per_s']:>10.0f}{r['batches_per_s']:>10.2f}{r['batch_ms_median']:>9.0f}{r['batch_ms_p90']:>8.0f}"
            f"{_load(r['load_before']) + '->' + _load(r['load_after']):>12}{r['other_cpu_fraction']:>7.0%}"
        )
    print(
        "(stats: statistics, cold cache; 1st batch: build_mixture + first batch; frames/s = steps/s of one frame;"
        "\n ms/batch: median and 90th percentile of one next(); load: 1-min load average before -> after; others:"
        "\n CPU share other processes used meanwhile)"
    )


def print_models(rows: dict[str, Any]) -> None:
    print("\nB. train steps (benchmarks.model_throughput; median, compile excluded)")
    print(
        f"{'model':<12}{'params':>11}{'image':>8}{'tokens':>7}{'batch':>6}{'compile':>9}{'s/step':>8}{'steps/s':>9}"
        f"{'samples/s':>10}{'load':>12}{'others':>7}"
    )
    for name, r in rows.items():
        print(
            f"{name:<12}{r['params']:>11,}{r['image_size']:>5}px{r['decoder_tokens']:>7}{r['batch_size']:>6}"
            f"{r['compile_s']:>8.1f}s{r['step_s']:>8.3f}{r['steps_per_s']:>9.2f}{r['samples_per_s']:>10.1f}"
            f"{_load(r['load_before']) + '->' + _load(r['load_after']):>12}{r['other_cpu_fraction']:>7.0%}"
        )


def print_verdict(ratios: dict[str, dict[str, float]], models: Sequence[str]) -> None:
    print("\nC. pipeline frames/s / train-step samples/s (> 1: the pipeline keeps up; < 1: it is the bottleneck)")
    print(f"{'pipeline':<20}" + "".join(f"{m:>12}" for m in models))
    for key, row in ratios.items():
        print(f"{key:<20}" + "".join(f"{row[m]:>11.2f}{'' if row[m] > 1 else '!'}" for m in models))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the parts named by --parts, print their tables, write the JSON (--output) and return it."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--parts",
        default="A,B,C",
        help="comma-separated subset of A (pipeline), B (train steps), C (verdict; needs A and B), D (resume)",
    )
    parser.add_argument("--resume_batches", type=int, default=1000, help="D: the batch a resumed stream starts at")
    parser.add_argument("--batches", type=int, default=40, help="timed batches per pipeline row, after the warm-up")
    parser.add_argument("--warmup", type=int, default=5, help="untimed batches after the first one")
    parser.add_argument("--batch_size", type=int, default=32, help="batch of the pipeline and the train steps")
    parser.add_argument("--image_size", type=int, default=224, help="side the pipeline resizes images to")
    parser.add_argument("--shuffle_buffer", type=int, default=1000, help="frames in the shuffle buffer")
    parser.add_argument("--pipelines", default="bridge,generated", help="comma-separated subset of bridge, generated")
    parser.add_argument("--augment", default="off,on", help="comma-separated augmentation settings: off, on")
    parser.add_argument("--bridge_dir", default=str(BRIDGE_DIR), help="TFDS data_dir holding bridge_dataset")
    parser.add_argument("--generated_dir", default=str(GENERATED_DIR), help="the generated default dataset")
    parser.add_argument("--models", default="tiny,small,small_224", help=f"subset of {sorted(TRAIN_MODELS)}")
    parser.add_argument("--steps", type=int, default=10, help="timed train steps per model, after 2 warm-up steps")
    parser.add_argument("--steps_224", type=int, default=3, help="timed train steps of small_224")
    parser.add_argument("--output", default=str(RESULTS), help="JSON file to write")
    args = parser.parse_args(argv)
    parts = {p.upper() for p in comma_separated(args.parts)}
    if not parts <= {"A", "B", "C", "D"}:
        parser.error(f"--parts must be a subset of A,B,C,D, got {args.parts!r}")
    if "C" in parts and not {"A", "B"} <= parts:
        parser.error("--parts C (the verdict) needs A and B")
    models = comma_separated(args.models)
    if unknown := [m for m in models if m not in TRAIN_MODELS]:
        parser.error(f"unknown --models {unknown}; choose from {sorted(TRAIN_MODELS)}")
    settings = {"off": False, "on": True}
    if unknown := [a for a in comma_separated(args.augment) if a not in settings]:
        parser.error(f"--augment takes off and/or on, got {unknown}")
    augment = [settings[a] for a in comma_separated(args.augment)]

    result: dict[str, Any] = {}
    load = {"start": os.getloadavg()}
    busy: dict[str, dict] = {}
    print(
        f"{os.cpu_count()} CPUs, load average {load['start'][0]:.2f} {load['start'][1]:.2f} {load['start'][2]:.2f}",
        flush=True,
    )
    if "A" in parts:
        generated_dir = Path(args.generated_dir)
        sources = pipeline_sources(Path(args.bridge_dir), generated_dir, comma_separated(args.pipelines))
        ensure_generated(generated_dir)  # its tokenizer serves both sources
        tokenizer = Tokenizer(generated_dir / TOKENIZER_FILE)
        result["pipeline"] = pipelines(
            sources,
            tokenizer,
            augment=augment,
            image_size=args.image_size,
            batch_size=args.batch_size,
            batches=args.batches,
            warmup=args.warmup,
            shuffle_buffer=args.shuffle_buffer,
            busy=busy,
        )
        print_pipelines(result["pipeline"])
        load["after_A"] = os.getloadavg()
    if "B" in parts:
        result["train_steps"] = train_steps(models, args.batch_size, args.steps, args.steps_224, busy)
        print_models(result["train_steps"])
        load["after_B"] = os.getloadavg()
    if "C" in parts:
        result["verdict"] = verdict(result["pipeline"], result["train_steps"])
        print_verdict(result["verdict"], models)
    if "D" in parts:
        generated_dir = Path(args.generated_dir)
        ensure_generated(generated_dir)
        with tempfile.TemporaryDirectory() as cache, contention(busy.setdefault("D resume", {})):
            r = result["resume"] = resume_cost(
                generated_dir,
                [(n, 1.0) for n in training_labs()],
                Tokenizer(generated_dir / TOKENIZER_FILE),
                int(tiny.get_config("mos_vla").data.max_prompt_tokens),
                image_size=args.image_size,
                batch_size=args.batch_size,
                shuffle_buffer=args.shuffle_buffer,
                resume_batches=args.resume_batches,
                statistics_cache=Path(cache),
            )
        print(
            f"\nD. resume at batch {r['resume_batches']} ({r['frames_skipped']} frames, {r['image_size']} px, "
            f"augmented): read up to it {r['read_s']:.2f} s, start there {r['start_batch_s']:.2f} s "
            f"({r['speedup']:.1f}x); identical batch"
        )
    result["machine"] = {
        **machine_info(),
        "load_average_1_5_15": load,
        "contention": busy,
    }
    print(
        f"\n{os.cpu_count()} CPUs; 1-min load average "
        + ", ".join(f"{k} {v[0]:.2f}" for k, v in load.items())
        + "; CPU share used by other processes: "
        + ", ".join(f"{k} {v['other_cpu_fraction']:.0%}" for k, v in busy.items())
    )
    result["settings"] = {
        "parts": sorted(parts),
        "batches": args.batches,
        "warmup": args.warmup,
        "batch_size": args.batch_size,
        "image_size": args.image_size,
        "shuffle_buffer": args.shuffle_buffer,
        "pipelines": comma_separated(args.pipelines),
        "augment": comma_separated(args.augment),
        "models": models,
        "steps": args.steps,
        "steps_224": args.steps_224,
        "resume_batches": args.resume_batches,
    }
    write_json(args.output, result)
    return result


if __name__ == "__main__":
    main()
