"""Growing the skill space past its span (issue 35): heldout_mirror before and after growing, the training labs'
skills through the grown model, one-shot adaptation to a mirror lab no config holds, and fine-tuning the baseline
on the same demonstrations, for each training seed.

    make seeds                                   # or any runs/seeds/<seed>/{mos_vla,baseline}
    python benchmarks/grow.py --seeds 0,1,2
    python benchmarks/grow.py --seeds 0 --ablation "new_basis=1;init=scratch;one_hot_steps=0;augment_copies=0"

Per seed, from runs/seeds/<seed>: `--demos` expert demonstrations of heldout_mirror (tasks cycling) grow the
MoS-VLA run by `--new_basis` functions (saved under runs/seeds/<seed>/grown_mirror); every success rate is closed
loop in the generated world, `eval.closed_loop_episodes` scenes per task (the same scenes for every policy):

- new_setting: heldout_mirror acting with the coefficients fitted to the growth demonstrations, before growing
  (the eval's fit over the old span) and after (the grown model's row of the new setting);
- training_labs: the eight training labs acting with their own skills through the parent and the grown model
  (the actions compared bit for bit on their held-out expert frames, the L1 on them);
- unseen_of_grown_kind: the mirror at gain 0.6 with the gripper inverted (in no config), one-shot: every
  episode acts with the fit to one demonstration of its task, before and after growing;
- finetune_baseline: the baseline fine-tuned on the same demonstrations (all weights, and LoRA rank 8), on
  heldout_mirror and the training labs, with the baseline's own figures before.

Writes benchmarks/results/grow.json ({"seeds": {"<seed>": {"demos", "grow_seconds", "new_setting": {"before",
"after"}, "training_labs": {"before", "after"}, "unseen_of_grown_kind": {"before", "after"},
"finetune_baseline": {"new_setting", "training_labs"}, "detail": {...}}}, "summary", "settings", "machine"}) and
grow.png; with --ablation, each variant ("field=value,field=value", separated by ";") is grown on seed
`--seeds`' first and measured on heldout_mirror and the unseen lab only, into grow_ablation.json; with
--two_reflections, growing on heldout_mirror alone and on it and a second reflection (x and y swapped), then
one-shot in a reflection about a third axis (rotated 45 degrees, gain 0.8), into grow_two_reflections.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path
from typing import Any

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from benchmarks.common import RESULTS_DIR, comma_separated, machine_info, write_json
from mosvla_jax.data.world.labs import lab
from mosvla_jax.evaluation.growth import closed_loop_success, fixed_alphas, joint_fit, one_shot_alphas, skill_l1
from mosvla_jax.growing.finetune import FinetuneSettings, finetune_policy
from mosvla_jax.growing.grown_run import read_growth
from mosvla_jax.growing.new_head import GrowSettings
from mosvla_jax.growing.world_demonstrations import expert_demonstrations
from mosvla_jax.policy import MoSVLAPolicy

NEW_SETTING = "heldout_mirror"
UNSEEN = "mirror_g06_inverted"  # the grown kind at another gain, gripper inverted: in no config
UNSEEN_LAB = lab(rotation_deg=0, mirror_x=True, gain=0.6, gripper_inverted=True, held_out=True)
DEMO_SEED, EVAL_DEMO_SEED = 5, 105  # the growth demonstrations' scenes, and the held-out ones'


def parse_variant(text: str) -> dict[str, Any]:
    """ "new_basis=1,init=scratch" -> {"new_basis": 1, "init": "scratch"} (values typed as GrowSettings' fields)."""
    types = {f.name: type(f.default) for f in dataclasses.fields(GrowSettings)}
    fields = {}
    for item in comma_separated(text):
        name, value = item.split("=", 1)
        if name not in types:
            raise SystemExit(f"error: {name!r} is not a GrowSettings field ({sorted(types)})")
        fields[name] = types[name](value)
    return fields


def mean(rates: dict[str, float]) -> float:
    """The mean over tasks of {task: rate}."""
    return float(np.mean(list(rates.values())))


class Measure:
    """Closed-loop measurements of one seed's runs, on the same scenes for every policy."""

    def __init__(self, mos: MoSVLAPolicy, episodes: int):
        self.config, self.episodes = mos.config, episodes
        self.seed, self.max_steps = int(mos.config.seed) + 2, int(mos.config.eval.closed_loop_max_steps)
        self.generator, self.image_size = mos.config.data.generator, int(mos.config.data.image_size)

    def success(self, policy: MoSVLAPolicy, name: str, lab_config: Any, alphas: list[np.ndarray]) -> dict:
        """{task: rate} of `policy` in lab `name`."""
        return closed_loop_success(
            policy, name, lab_config, self.config, alphas, self.episodes, self.seed, self.max_steps
        )

    def demos(self, name: str, lab_config: Any, count: int, seed: int) -> list:
        """`count` expert demonstrations of lab `name` (tasks cycling)."""
        return expert_demonstrations(lab_config, self.generator, self.image_size, count, seed, name)


def measure_growth(
    mos: MoSVLAPolicy, grown: MoSVLAPolicy, growth_demos: list, measure: Measure, one_shot_count: int
) -> dict[str, Any]:
    """heldout_mirror (before: the parent's fit to the growth demonstrations; after: the grown row) and the
    unseen mirror lab one-shot, before and after."""
    mirror = mos.config.data.datasets[NEW_SETTING]
    before_skill, _ = joint_fit(mos, growth_demos)
    unseen_demos = measure.demos(UNSEEN, UNSEEN_LAB, one_shot_count, EVAL_DEMO_SEED)
    mirror_demos = measure.demos(NEW_SETTING, mirror, one_shot_count, EVAL_DEMO_SEED)
    e = measure.episodes
    return {
        "new_setting": {
            "before": measure.success(mos, NEW_SETTING, mirror, fixed_alphas(before_skill, e)),
            "after": measure.success(
                grown, NEW_SETTING, mirror, fixed_alphas(grown.dataset_skill(NEW_SETTING).coefficients, e)
            ),
        },
        "new_setting_one_shot": {
            "before": measure.success(mos, NEW_SETTING, mirror, one_shot_alphas(mos, mirror_demos, e)),
            "after": measure.success(grown, NEW_SETTING, mirror, one_shot_alphas(grown, mirror_demos, e)),
        },
        "unseen_of_grown_kind": {
            "before": measure.success(mos, UNSEEN, UNSEEN_LAB, one_shot_alphas(mos, unseen_demos, e)),
            "after": measure.success(grown, UNSEEN, UNSEEN_LAB, one_shot_alphas(grown, unseen_demos, e)),
        },
    }


def training_labs(mos: MoSVLAPolicy, grown: MoSVLAPolicy, measure: Measure, l1_demos: int) -> dict[str, Any]:
    """Every training lab acting with its own skill through the parent and the grown model: success per lab,
    whether the actions on held-out expert frames are bit-identical, and the L1 there."""
    out: dict[str, Any] = {"before": {}, "after": {}, "l1_before": {}, "l1_after": {}, "bit_identical": {}}
    for name in mos.datasets:
        lab_config = mos.config.data.datasets[name]
        old, new = mos.dataset_skill(name), grown.dataset_skill(name)
        e = measure.episodes
        out["before"][name] = mean(measure.success(mos, name, lab_config, fixed_alphas(old.coefficients, e)))
        out["after"][name] = mean(measure.success(grown, name, lab_config, fixed_alphas(new.coefficients, e)))
        demos = measure.demos(name, lab_config, l1_demos, EVAL_DEMO_SEED)
        out["l1_before"][name] = skill_l1(mos, demos, old.coefficients)
        out["l1_after"][name] = skill_l1(grown, demos, new.coefficients)
        images = np.concatenate([d.images for d in demos])
        instructions = [d.instruction for d in demos for _ in d.images]
        a = mos.act(images, instructions, name)
        b = grown.act(images, instructions, name)
        out["bit_identical"][name] = bool(np.array_equal(a.view(np.uint32), b.view(np.uint32)))
    return out


def baseline_figures(policy: MoSVLAPolicy, measure: Measure, l1_demos: int) -> dict[str, Any]:
    """A one-head policy on heldout_mirror and the training labs: success per lab, and the L1 on held-out expert
    episodes of each training lab."""
    ones = np.ones(1, np.float32)
    e = measure.episodes
    labs, l1 = {}, {}
    for name in policy.datasets:
        lab_config = policy.config.data.datasets[name]
        labs[name] = mean(measure.success(policy, name, lab_config, fixed_alphas(ones, e)))
        l1[name] = skill_l1(policy, measure.demos(name, lab_config, l1_demos, EVAL_DEMO_SEED), ones)
    mirror = policy.config.data.datasets[NEW_SETTING]
    return {
        "new_setting": mean(measure.success(policy, NEW_SETTING, mirror, fixed_alphas(ones, e))),
        "training_labs": float(np.mean(list(labs.values()))),
        "per_lab": labs,
        "training_l1": float(np.mean(list(l1.values()))),
    }


def finetuned_baseline(
    baseline: MoSVLAPolicy, growth_demos: list, measure: Measure, settings: FinetuneSettings, l1_demos: int
) -> dict[str, Any]:
    """The baseline after fine-tuning on the growth demonstrations (`baseline_figures`), with the seconds the
    fine-tuning took and its settings."""
    tuned, seconds = finetune_policy(baseline, growth_demos, settings, progress=False)
    return {"seconds": seconds, "settings": dataclasses.asdict(settings), **baseline_figures(tuned, measure, l1_demos)}


def run_seed(seed: int, args: argparse.Namespace, settings: GrowSettings) -> dict[str, Any]:
    """Every measurement of one training seed (see the module docstring)."""
    root = Path(args.runs) / str(seed)
    mos = MoSVLAPolicy.load(root / "mos_vla")
    baseline = MoSVLAPolicy.load(root / "baseline")
    measure = Measure(mos, args.episodes or int(mos.config.eval.closed_loop_episodes))
    growth_demos = measure.demos(NEW_SETTING, mos.config.data.datasets[NEW_SETTING], args.demos, DEMO_SEED)
    folder = root / "grown_mirror"
    shutil.rmtree(folder, ignore_errors=True)
    start = time.perf_counter()
    grown = mos.grow(growth_demos, folder, settings, progress=True)
    grow_seconds = time.perf_counter() - start
    reloaded = MoSVLAPolicy.load(folder)
    assert reloaded.model_id == grown.model_id
    growth = measure_growth(mos, grown, growth_demos, measure, args.one_shot_demos)
    labs = training_labs(mos, grown, measure, args.l1_demos)
    before = baseline_figures(baseline, measure, args.l1_demos)
    full = finetuned_baseline(
        baseline, growth_demos, measure, FinetuneSettings(steps=args.finetune_steps, seed=seed), args.l1_demos
    )
    lora_settings = FinetuneSettings(steps=args.finetune_steps, lora_rank=8, learning_rate=1e-3, seed=seed)
    lora = finetuned_baseline(baseline, growth_demos, measure, lora_settings, args.l1_demos)
    row = {
        "demos": args.demos,
        "grow_seconds": grow_seconds,
        "new_setting": {k: mean(v) for k, v in growth["new_setting"].items()},
        "training_labs": {k: float(np.mean(list(labs[k].values()))) for k in ("before", "after")},
        "unseen_of_grown_kind": {k: mean(v) for k, v in growth["unseen_of_grown_kind"].items()},
        "finetune_baseline": {
            "new_setting": full["new_setting"],
            "training_labs": full["training_labs"],
        },
        "detail": {
            "growth": growth,
            "training_labs": labs,
            "baseline": before,
            "finetune_full": full,
            "finetune_lora": lora,
            "history": read_growth(folder).history,
        },
    }
    print_seed(seed, row)
    return row


def print_seed(seed: int, row: dict[str, Any]) -> None:
    """One seed's figures as a table."""
    growth, labs = row["detail"]["growth"], row["detail"]["training_labs"]
    before, full, lora = (row["detail"][key] for key in ("baseline", "finetune_full", "finetune_lora"))
    print(f"\nseed {seed}: grown from {row['demos']} demonstrations in {row['grow_seconds']:.1f} s")
    print("| measure | before | after |\n|---|---|---|")
    for key, label in (("new_setting", "heldout_mirror (demos' fit / grown row)"),
                       ("new_setting_one_shot", "heldout_mirror one-shot"),
                       ("unseen_of_grown_kind", f"{UNSEEN} one-shot")):  # fmt: skip
        b, a = growth[key]["before"], growth[key]["after"]
        print(f"| {label} | {mean(b):.0%} {_tasks(b)} | {mean(a):.0%} {_tasks(a)} |")
    print(
        f"| training labs (own skills) | {row['training_labs']['before']:.0%} | {row['training_labs']['after']:.0%} |"
    )
    print(f"| training labs L1 | {np.mean(list(labs['l1_before'].values())):.4f} | "
          f"{np.mean(list(labs['l1_after'].values())):.4f} |")  # fmt: skip
    same = labs["bit_identical"]
    print(f"| training labs' actions bit-identical | | {sum(same.values())}/{len(same)} |")
    for label, tuned in (("baseline fine-tuned (all weights)", full), ("baseline fine-tuned (LoRA 8)", lora)):
        mirror = f"{before['new_setting']:.0%} | {tuned['new_setting']:.0%}"
        print(f"| {label}, {tuned['seconds']:.0f} s: heldout_mirror | {mirror} |")
        print(f"| {label}: training labs | {before['training_labs']:.0%} | {tuned['training_labs']:.0%} |")
        print(f"| {label}: training L1 | {before['training_l1']:.4f} | {tuned['training_l1']:.4f} |")


def _tasks(rates: dict[str, float]) -> str:
    return "(" + " / ".join(f"{v:.0%}" for v in rates.values()) + ")"


def plot(result: dict[str, Any], path: Path) -> None:
    """Bars of the mean closed-loop success before and after growing, per measure, averaged over seeds (the
    seeds as dots), with the fine-tuned baseline beside them."""
    seeds = list(result["seeds"].values())
    groups = [
        ("heldout_mirror", [s["new_setting"]["before"] for s in seeds], [s["new_setting"]["after"] for s in seeds],
         [s["finetune_baseline"]["new_setting"] for s in seeds]),
        ("training labs", [s["training_labs"]["before"] for s in seeds], [s["training_labs"]["after"] for s in seeds],
         [s["finetune_baseline"]["training_labs"] for s in seeds]),
        (f"{UNSEEN}\n(one-shot)", [s["unseen_of_grown_kind"]["before"] for s in seeds],
         [s["unseen_of_grown_kind"]["after"] for s in seeds], None),
    ]  # fmt: skip
    fig, ax = plt.subplots(figsize=(8, 4), dpi=100)
    width = 0.27
    for i, (_, before, after, tuned) in enumerate(groups):
        for offset, values, color, name in (
            (-width, before, "tab:gray", "MoS-VLA before growing"),
            (0.0, after, "tab:green", "MoS-VLA grown"),
            (width, tuned, "tab:red", "baseline fine-tuned on the demos"),
        ):
            if values is None:
                continue
            ax.bar(i + offset, 100 * np.mean(values), width, color=color, label=name if i == 0 else None)
            ax.scatter([i + offset] * len(values), 100 * np.asarray(values), color="black", s=8, zorder=3)
    ax.set_xticks(range(len(groups)), [g[0] for g in groups])
    ax.set_ylabel("closed-loop success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"Growing the skill space ({len(seeds)} seeds; dots: seeds)")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    print(f"wrote {path}")


def run_ablation(args: argparse.Namespace, base: GrowSettings) -> None:
    """Each variant grown on the first seed: heldout_mirror (grown row) and the unseen lab one-shot."""
    seed = comma_separated(args.seeds, int)[0]
    root = Path(args.runs) / str(seed)
    mos = MoSVLAPolicy.load(root / "mos_vla")
    measure = Measure(mos, args.episodes or int(mos.config.eval.closed_loop_episodes))
    mirror = mos.config.data.datasets[NEW_SETTING]
    growth_demos = measure.demos(NEW_SETTING, mirror, args.demos, DEMO_SEED)
    unseen_demos = measure.demos(UNSEEN, UNSEEN_LAB, args.one_shot_demos, EVAL_DEMO_SEED)
    rows = {}
    for text in ["", *args.ablation.split(";")]:
        settings = dataclasses.replace(base, **parse_variant(text))
        folder = root / "grown_ablation"
        shutil.rmtree(folder, ignore_errors=True)
        start = time.perf_counter()
        grown = mos.grow(growth_demos, folder, settings, progress=False)
        seconds = time.perf_counter() - start
        e = measure.episodes
        row = grown.dataset_skill(NEW_SETTING).coefficients
        mirror_rates = measure.success(grown, NEW_SETTING, mirror, fixed_alphas(row, e))
        unseen_rates = measure.success(grown, UNSEEN, UNSEEN_LAB, one_shot_alphas(grown, unseen_demos, e))
        rows[text or "default"] = {
            "settings": settings.to_json(),
            "seconds": seconds,
            "new_setting": mirror_rates,
            "unseen_of_grown_kind": unseen_rates,
        }
        print(f"| {text or 'default'} | {seconds:.0f} s | {mean(mirror_rates):.0%} {_tasks(mirror_rates)} | "
              f"{mean(unseen_rates):.0%} {_tasks(unseen_rates)} |", flush=True)  # fmt: skip
    shutil.rmtree(root / "grown_ablation", ignore_errors=True)
    write_json(
        Path(args.output).with_name("grow_ablation.json"),
        {"seed": seed, "demos": args.demos, "variants": rows, "machine": machine_info()},
    )


SWAP_LAB = lab(rotation_deg=90, mirror_x=True, gain=1.0)  # (x, y) -> (y, x): the reflection about y = x
THIRD_AXIS_LAB = lab(rotation_deg=45, mirror_x=True, gain=0.8)  # a reflection about a third axis, another gain


def run_two_reflections(args: argparse.Namespace, base: GrowSettings) -> None:
    """One-shot in a reflection about a third axis after growing on heldout_mirror alone (m = 1) and on it and
    the swap reflection (m = 2), on the first seed, into grow_two_reflections.json."""
    seed = comma_separated(args.seeds, int)[0]
    root = Path(args.runs) / str(seed)
    mos = MoSVLAPolicy.load(root / "mos_vla")
    measure = Measure(mos, args.episodes or int(mos.config.eval.closed_loop_episodes))
    mirror = measure.demos(NEW_SETTING, mos.config.data.datasets[NEW_SETTING], args.demos, DEMO_SEED)
    swap = measure.demos("mirror_swap", SWAP_LAB, args.demos, DEMO_SEED)
    third = measure.demos("mirror_rot45_g08", THIRD_AXIS_LAB, args.one_shot_demos, EVAL_DEMO_SEED)
    e = measure.episodes
    rows = {
        "ungrown": {
            "third_axis_one_shot": measure.success(
                mos, "mirror_rot45_g08", THIRD_AXIS_LAB, one_shot_alphas(mos, third, e)
            )
        }
    }
    for label, demos, m in (("heldout_mirror", mirror, 1), ("heldout_mirror and mirror_swap", mirror + swap, 2)):
        folder = root / "grown_two_reflections"
        shutil.rmtree(folder, ignore_errors=True)
        start = time.perf_counter()
        grown = mos.grow(demos, folder, dataclasses.replace(base, new_basis=m), progress=False)
        seconds = time.perf_counter() - start
        rates = measure.success(grown, "mirror_rot45_g08", THIRD_AXIS_LAB, one_shot_alphas(grown, third, e))
        rows[label] = {"seconds": seconds, "third_axis_one_shot": rates}
        shutil.rmtree(folder, ignore_errors=True)
    for label, row in rows.items():
        print(f"| {label} | {mean(row['third_axis_one_shot']):.0%} {_tasks(row['third_axis_one_shot'])} |")
    write_json(
        Path(args.output).with_name("grow_two_reflections.json"),
        {"seed": seed, "rows": rows, "machine": machine_info()},
    )


def main() -> None:
    """Parse the flags and run the seeds (or the ablation)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--runs", default="runs/seeds", help="folder of <seed>/{mos_vla,baseline} runs")
    parser.add_argument("--demos", type=int, default=8, help="demonstrations of heldout_mirror to grow from")
    parser.add_argument("--one_shot_demos", type=int, default=9, help="held-out demonstrations for one-shot fits")
    parser.add_argument("--l1_demos", type=int, default=3, help="held-out expert episodes per lab for the L1")
    parser.add_argument("--episodes", type=int, default=0, help="closed-loop scenes per task (0: the run's eval)")
    parser.add_argument("--finetune_steps", type=int, default=300)
    parser.add_argument("--grow", default="", help="GrowSettings fields, e.g. new_basis=2,steps=1500")
    parser.add_argument("--ablation", default="", help="variants of --grow, separated by ';'")
    parser.add_argument("--two_reflections", action="store_true", help="grow on one and two reflections instead")
    parser.add_argument("--output", default=str(RESULTS_DIR / "grow.json"))
    args = parser.parse_args()
    settings = GrowSettings(**parse_variant(args.grow))
    if args.ablation:
        run_ablation(args, settings)
        return
    if args.two_reflections:
        run_two_reflections(args, settings)
        return
    result: dict[str, Any] = {"seeds": {}, "settings": settings.to_json()}
    for seed in comma_separated(args.seeds, int):
        result["seeds"][str(seed)] = run_seed(seed, args, settings)
    seeds = list(result["seeds"].values())
    result["summary"] = {
        key: {part: float(np.mean([s[key][part] for s in seeds])) for part in seeds[0][key]}
        for key in ("new_setting", "training_labs", "unseen_of_grown_kind", "finetune_baseline")
    }
    result["machine"] = machine_info()
    path = write_json(args.output, result)
    plot(result, path.with_suffix(".png"))


if __name__ == "__main__":
    main()
