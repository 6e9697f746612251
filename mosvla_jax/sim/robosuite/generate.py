"""Write the robosuite settings as real RLDS/TFDS datasets, one per setting, train and val splits.

    python -m mosvla_jax.sim.robosuite.generate --config configs/robosuite.py

Episode i of a split does task `generator.tasks[i % len(tasks)]`, seeded by (generator.seed, the setting's
name, the split, i), so adding a setting leaves the others' data as it was. Only episodes whose expert succeeded
(robosuite's `_check_success()`) are stored; a failed one is replaced by the next seed and counted in the
dataset's generation.json. A setting already on disk with the same fingerprint is left alone.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import time
import zlib
from pathlib import Path

import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax.data.world.generate import (
    stale_reason,
    write_rlds_dataset,
    write_tokenizer,
)
from mosvla_jax.data.world.scene import Episode
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.sim.robosuite.episodes import run_expert
from mosvla_jax.sim.robosuite.scenes import TASKS, TaskScene, sample_look, scene_camera
from mosvla_jax.sim.robosuite.settings import is_robosuite_setting

GENERATOR_REVISION = 1  # bump when a code change alters the generated data, so stale settings are rewritten
SPLITS = ("train", "val")


def setting_fingerprint(name: str, setting: ConfigDict, generator: ConfigDict, image_size: int) -> str:
    """A hash of everything that determines a setting's data (a change rewrites the setting)."""
    payload = json.dumps(
        {
            "name": name,
            "setting": setting.to_dict(),
            "generator": generator.to_dict(),
            "image_size": image_size,
            "revision": GENERATOR_REVISION,
            "tasks": {t: repr(TASKS[t]) for t in generator.tasks},
        },
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def episode_rng(generator: ConfigDict, name: str, split: str, index: int) -> np.random.Generator:
    """The random stream of episode `index` of one split of one setting."""
    return np.random.default_rng([int(generator.seed), zlib.crc32(name.encode()), zlib.crc32(split.encode()), index])


def check_generator(data_config: ConfigDict) -> None:
    """Raise InvalidInputError naming the first field of `config.data` the robosuite generator cannot use."""
    generator = data_config.generator
    if generator.get("simulator", "") != "robosuite":
        raise InvalidInputError("config.data.generator.simulator must be 'robosuite' (configs/robosuite.py)")
    unknown = [t for t in generator.tasks if t not in TASKS]
    if not generator.tasks or unknown:
        raise InvalidInputError(f"config.data.generator.tasks={tuple(generator.tasks)}: choose from {sorted(TASKS)}")
    for field in ("train_episodes", "val_episodes"):
        if int(generator[field]) < len(generator.tasks):
            raise InvalidInputError(f"config.data.generator.{field} must be at least the number of tasks")
    others = sorted(n for n, s in data_config.datasets.items() if not is_robosuite_setting(s))
    if others:
        raise InvalidInputError(f"config.data.datasets {others[:4]} are not robosuite settings (settings.py)")


def setting_splits(
    name: str, setting: ConfigDict, generator: ConfigDict, scenes: dict[str, TaskScene], bar: tqdm
) -> tuple[dict[str, list[Episode]], int]:
    """Both splits of one setting: ({split: successful expert episodes}, number of failed expert episodes)."""
    splits, failed = {}, 0
    for split in SPLITS:
        count = int(generator.train_episodes if split == "train" else generator.val_episodes)
        episodes: list[Episode] = []
        attempt = 0
        while len(episodes) < count:
            task_name = generator.tasks[len(episodes) % len(generator.tasks)]
            rng = episode_rng(generator, name, split, attempt)
            attempt += 1
            look = sample_look(rng, setting, generator)
            run = run_expert(scenes[task_name], setting, rng, look, float(generator.execution_noise))
            if run.success:
                episodes.append(run.episode)
                bar.update(1)
            else:
                failed += 1
            if attempt > 3 * count + 10:
                raise InvalidInputError(
                    f"the {task_name} expert failed {failed} of {attempt} episodes of {name} ({split}); lower "
                    "config.data.generator.execution_noise"
                )
        splits[split] = episodes
    return splits, failed


_SCENES: dict[tuple[str, int], TaskScene] = {}  # one scene per task and image size in each (worker) process


def write_setting(name: str, setting: dict, generator: dict, image_size: int, fingerprint: str, root: str) -> str:
    """Generate and write one setting's dataset (what one worker process does); returns the setting's name.

    Takes plain dicts (they cross the process boundary) of the setting and `config.data.generator`."""
    setting_config, generator_config = ConfigDict(setting), ConfigDict(generator)
    scenes = {}
    for task_name in generator_config.tasks:
        if (task_name, image_size) not in _SCENES:
            _SCENES[(task_name, image_size)] = TaskScene(
                task_name, image_size, scene_camera(generator_config, task_name)
            )
        scenes[task_name] = _SCENES[(task_name, image_size)]
    start = time.perf_counter()
    bar = tqdm(disable=True)
    splits, failed = setting_splits(name, setting_config, generator_config, scenes, bar)
    seconds = time.perf_counter() - start
    description = f"mosvla_jax robosuite setting '{name}': {json.dumps(setting, default=list)}"
    frames = sum(len(e.actions) for eps in splits.values() for e in eps)
    # recorded in the generation.json as it is written: changed after the digest, it would read as damaged
    facts = {"failed_expert_episodes": failed, "frames": frames, "seconds": round(seconds, 1)}
    write_rlds_dataset(name, setting_config, splits, image_size, fingerprint, Path(root), description, facts)
    return name


def generate_robosuite_datasets(data_config: ConfigDict, data_dir: str | Path | None = None) -> list[str]:
    """Write every setting of `data_config.datasets` that is missing or stale, and the prompt tokenizer.

    Settings are written by `generator.workers` processes at once (each with its own robosuite scenes); the
    data does not depend on how many.

    Args:
      data_config: `config.data` of configs/robosuite.py (datasets, generator, image_size, data_dir).
      data_dir: overrides `data_config.data_dir`.
    Returns:
      The names of the settings written (empty when all were up to date).
    """
    check_generator(data_config)
    generator, size = data_config.generator, int(data_config.image_size)
    root = Path(data_dir or data_config.data_dir)
    root.mkdir(parents=True, exist_ok=True)
    todo = []
    for name, setting in sorted(data_config.datasets.items()):
        fingerprint = setting_fingerprint(name, setting, generator, size)
        reason = stale_reason(root, name, fingerprint)
        if reason is not None:
            if reason.startswith("damaged"):
                print(f"regenerating setting {name!r} in {str(root)!r}: {reason}")
            todo.append((name, setting.to_dict(), generator.to_dict(), size, fingerprint, str(root.resolve())))
    workers = max(1, min(int(generator.get("workers", 1)), len(todo)))
    bar = tqdm(total=len(todo), desc=f"robosuite settings ({workers} processes)", unit="setting", disable=not todo)
    if workers == 1:
        for job in todo:
            bar.set_postfix_str(job[0])
            write_setting(*job)
            bar.update(1)
    elif todo:
        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked renderer or TF state
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
            for name in concurrent.futures.as_completed([pool.submit(write_setting, *job) for job in todo]):
                bar.set_postfix_str(name.result())
                bar.update(1)
    bar.close()
    write_tokenizer(root, int(data_config.tokenizer_vocab_size), [TASKS[t].instruction for t in generator.tasks])
    return [job[0] for job in todo]


def main() -> None:
    """CLI: write the robosuite datasets of a config (`--config configs/robosuite.py`)."""
    from absl import app, flags
    from ml_collections import config_flags

    from mosvla_jax.cli import parse_flags, run_main

    config_flags.DEFINE_config_file("config", "configs/robosuite.py", "Config file with a robosuite `data` section.")
    flags.DEFINE_string("data_dir", None, "Where to write the datasets (default: config.data.data_dir).")

    def run(argv: list[str]) -> None:
        del argv
        config = flags.FLAGS.config
        start = time.time()
        written = generate_robosuite_datasets(config.data, flags.FLAGS.data_dir)
        root = flags.FLAGS.data_dir or config.data.data_dir
        if written:
            print(f"wrote {len(written)} robosuite datasets in {root} ({time.time() - start:.1f} s)")
        else:
            print(f"robosuite datasets up to date in {root}")

    app.run(run_main(run), flags_parser=parse_flags)


if __name__ == "__main__":
    main()
