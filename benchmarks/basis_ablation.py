"""What holds the tiny basis back: short training runs of configs/tiny.py variants, training L1 per log interval.

    python benchmarks/basis_ablation.py                       # every variant below (about 1-2 min each)
    python benchmarks/basis_ablation.py --variants gram_1e-2,gram_0 --steps 300

Each variant is (method, training labs, config overrides). It prints one table (training L1 at every log
interval, wall time, calibration time) and writes benchmarks/results/basis_ablation.json. Numbers from one
run are in benchmarks/README.md, "Basis ablations".
"""

from __future__ import annotations

import argparse
import tempfile
import time

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

from benchmarks.common import RESULTS_DIR, comma_separated, write_json
from configs.tiny import get_config

ONE_LAB = ("lab_rot000_g10",)
# Every variant starts from the configs/tiny.py defaults of 2026-12-15, the reference of the table in
# benchmarks/README.md, and then applies its own overrides.
BASE = {
    "data.generator.camera": "top_down",
    "data.generator.block_size": 3.0,
    "data.generator.train_episodes": 48,
    "model.vision.dino.pos_embed_init_std": 0.02,
    "model.vision.siglip.pos_embed_init_std": 0.02,
    "train.steps": 500,
    "train.l2_warmup_steps": 300,
    "train.l2_blend_steps": 0,
    "calibration.every": 16,
    "calibration.buffer_size": 512,
    "calibration.one_hot_warmup_steps": 0,
}
# name: (method, training labs (None = all eight), overrides)
VARIANTS: dict[str, tuple[str, tuple[str, ...] | None, dict]] = {
    "baseline_1lab_l1": ("baseline", ONE_LAB, {"train.l2_warmup_steps": 0}),
    "baseline_1lab_l1_lr3e-3": ("baseline", ONE_LAB, {"train.l2_warmup_steps": 0, "train.learning_rate": 3e-3}),
    "baseline_1lab_l1_pos_init": (
        "baseline",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 0,
            "model.vision.dino.pos_embed_init_std": 1.0,
            "model.vision.siglip.pos_embed_init_std": 1.0,
            "model.vision.dino.layerscale_init": 0.1,
        },
    ),
    "baseline_1lab_l2": ("baseline", ONE_LAB, {"train.l2_warmup_steps": 10**6}),
    "mos_1lab_l2_gram1e-2": ("mos_vla", ONE_LAB, {"train.l2_warmup_steps": 10**6, "train.gram_weight": 1e-2}),
    "mos_1lab_l2_gram0": ("mos_vla", ONE_LAB, {"train.l2_warmup_steps": 10**6, "train.gram_weight": 0.0}),
    "mos_8lab_l2_gram1e-2": ("mos_vla", None, {"train.l2_warmup_steps": 10**6, "train.gram_weight": 1e-2}),
    "mos_8lab_l2_gram1e-4": ("mos_vla", None, {"train.l2_warmup_steps": 10**6, "train.gram_weight": 1e-4}),
    "mos_8lab_l2_lstsq_gram1e-2": (
        "mos_vla",
        None,
        {"train.l2_warmup_steps": 10**6, "train.gram_weight": 1e-2, "calibration.solver": "lstsq"},
    ),
    "mos_8lab_onehot_l2_gram1e-4": (
        "mos_vla",
        None,
        {"train.l2_warmup_steps": 300, "train.gram_weight": 1e-4, "calibration.one_hot_warmup_steps": 300},
    ),
    "mos_8lab_l2_gram0": ("mos_vla", None, {"train.l2_warmup_steps": 10**6, "train.gram_weight": 0.0}),
    "mos_2lab_same_rotation_l2_gram0": (
        "mos_vla",
        ("lab_rot000_g10", "lab_rot000_g06_inv"),
        {"train.l2_warmup_steps": 10**6, "train.gram_weight": 0.0},
    ),
    "mos_2lab_opposite_rotation_l2_gram0": (
        "mos_vla",
        ("lab_rot000_g10", "lab_rot180_g06"),
        {"train.l2_warmup_steps": 10**6, "train.gram_weight": 0.0},
    ),
    # the 2026-12-15 recipe (BASE) with the top-down and the gripper camera
    "mos_8lab_top_down": ("mos_vla", None, {"data.generator.camera": "top_down"}),
    "mos_8lab_gripper_camera": ("mos_vla", None, {"data.generator.camera": "gripper"}),
    "mos_8lab_l2_top_down": ("mos_vla", None, {"train.l2_warmup_steps": 10**6}),
    "mos_8lab_l2_gripper_camera": (
        "mos_vla",
        None,
        {"train.l2_warmup_steps": 10**6, "data.generator.camera": "gripper"},
    ),
    "mos_8lab_l2_gripper_camera_no_distractors": (
        "mos_vla",
        None,
        {"train.l2_warmup_steps": 10**6, "data.generator.camera": "gripper", "data.generator.distractors": 0},
    ),
    "mos_8lab_l2_top_down_no_distractors": (
        "mos_vla",
        None,
        {"train.l2_warmup_steps": 10**6, "data.generator.distractors": 0},
    ),
    # one lab with as many training episodes as the eight labs have together: memorisation or perception?
    "mos_1lab_l2_384_episodes": (
        "mos_vla",
        ONE_LAB,
        {"train.l2_warmup_steps": 10**6, "data.generator.train_episodes": 384},
    ),
    "mos_1lab_l2_384_episodes_gripper_camera": (
        "mos_vla",
        ONE_LAB,
        {"train.l2_warmup_steps": 10**6, "data.generator.train_episodes": 384, "data.generator.camera": "gripper"},
    ),
    "mos_1lab_l2_384_episodes_gripper_camera_patch4": (
        "mos_vla",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 10**6,
            "data.generator.train_episodes": 384,
            "data.generator.camera": "gripper",
            "model.vision.dino.patch_size": 4,
            "model.vision.siglip.patch_size": 4,
        },
    ),
    "mos_1lab_l2_384_episodes_gripper_camera_lr3e-3": (
        "mos_vla",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 10**6,
            "data.generator.train_episodes": 384,
            "data.generator.camera": "gripper",
            "train.learning_rate": 3e-3,
        },
    ),
    "mos_1lab_l2_384_episodes_gripper_camera_pos_init": (
        "mos_vla",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 10**6,
            "data.generator.train_episodes": 384,
            "data.generator.camera": "gripper",
            "model.vision.dino.pos_embed_init_std": 1.0,
            "model.vision.siglip.pos_embed_init_std": 1.0,
        },
    ),
    "mos_1lab_l2_384_episodes_gripper_camera_pos_init_big_blocks": (
        "mos_vla",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 10**6,
            "data.generator.train_episodes": 384,
            "data.generator.camera": "gripper",
            "model.vision.dino.pos_embed_init_std": 1.0,
            "model.vision.siglip.pos_embed_init_std": 1.0,
            "data.generator.block_size": 7.0,
        },
    ),
    "mos_1lab_l2_384_episodes_gripper_camera_pos_init_batch256": (
        "mos_vla",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 10**6,
            "data.generator.train_episodes": 384,
            "data.generator.camera": "gripper",
            "model.vision.dino.pos_embed_init_std": 1.0,
            "model.vision.siglip.pos_embed_init_std": 1.0,
            "train.batch_size": 256,
        },
    ),
    "mos_1lab_l2_384_episodes_gripper_camera_pos_init_big_blocks_llm4": (
        "mos_vla",
        ONE_LAB,
        {
            "train.l2_warmup_steps": 10**6,
            "data.generator.train_episodes": 384,
            "data.generator.camera": "gripper",
            "model.vision.dino.pos_embed_init_std": 1.0,
            "model.vision.siglip.pos_embed_init_std": 1.0,
            "data.generator.block_size": 7.0,
            "model.llm.depth": 4,
        },
    ),
    "baseline_1lab_l2_gripper_camera": (
        "baseline",
        ONE_LAB,
        {"train.l2_warmup_steps": 10**6, "data.generator.camera": "gripper"},
    ),
}


def variant_config(name: str, steps: int, workdir: str):
    """The tiny config of variant `name`, trained for `steps` steps in `workdir`, logging every 50 steps."""
    method, labs, overrides = VARIANTS[name]
    config = get_config(method)
    if labs is not None:
        for lab in list(config.data.datasets.keys()):
            if lab not in labs and not config.data.datasets[lab].held_out:
                del config.data.datasets[lab]
    for key, value in {**BASE, **overrides}.items():
        node = config
        *path, leaf = key.split(".")
        for part in path:
            node = node[part]
        node[leaf] = value
    generator = config.data.generator
    camera, distractors = generator.get("camera", "top_down"), generator.get("distractors", 2)
    episodes, size = generator.train_episodes, generator.get("block_size", 3.0)
    # each kind of data has its own folder, never make run's (a generator change would rewrite it)
    config.data.data_dir = f"{config.data.data_dir}_ablation_{camera}_{distractors}_distractors_{episodes}_{size}"
    config.train.steps, config.train.log_every = steps, 50
    config.train.checkpoint_every = 10**9
    config.workdir = workdir
    return config


def main() -> None:
    """Run the chosen variants one after another; print the table and write the JSON."""
    from mosvla_jax.data.world.generate import generate_default_dataset
    from mosvla_jax.training.loop import train

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--output", default=str(RESULTS_DIR / "basis_ablation.json"))
    args = parser.parse_args()
    names = comma_separated(args.variants)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"error: unknown variants {unknown}; choose from {list(VARIANTS)}")
    results = {}
    for name in names:
        with tempfile.TemporaryDirectory() as workdir:
            config = variant_config(name, args.steps, workdir)
            generate_default_dataset(config.data)
            curve = []
            start = time.time()
            summary = train(config, log_callback=lambda step, metrics, c=curve: c.append((step, metrics["l1"])))
            results[name] = {
                "l1": curve,
                "seconds": time.time() - start,
                "calibration_seconds": summary["calibration_seconds"],
            }
    steps = sorted({s for r in results.values() for s, _ in r["l1"]})
    print("| variant | " + " | ".join(f"L1 @ {s}" for s in steps) + " | wall s | calibration s |")
    print("|---|" + "---|" * (len(steps) + 2))
    for name, r in results.items():
        at = dict(r["l1"])
        cells = [f"{at[s]:.3f}" if s in at else "" for s in steps]
        print(f"| {name} | " + " | ".join(cells) + f" | {r['seconds']:.0f} | {r['calibration_seconds']:.0f} |")
    write_json(args.output, results, indent=1)


if __name__ == "__main__":
    main()
