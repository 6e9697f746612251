"""The paper's Table 1 in robosuite as files: table1.csv, table1.md, table1.png (bars) and a filmstrip."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mosvla_jax.evaluation.closed_loop import (
    ClosedLoopRow,
    Rollouts,
    closed_loop_markdown,
    filmstrip,
    variant_label,
    write_closed_loop_csv,
)
from mosvla_jax.evaluation.l1_table import ResultRow
from mosvla_jax.evaluation.robosuite_closed_loop import OneShotFits

# a one-shot fit that leaves more than this share of the demonstration unexplained flags its setting as outside
# the learned span (the in-span settings' fits of the generated world's make-run model: 0.15-0.3)
SPAN_FLAG = 0.5


def span_table(fits: dict[tuple[str, str], OneShotFits]) -> str:
    """Markdown: per (setting, task), the median relative residual and unexplained share of its one-shot fits
    and whether the diagnostic flags the setting as outside the learned span (median residual > SPAN_FLAG)."""
    lines = [
        "| setting | task | fits | median relative residual | median unexplained share | outside the span? |",
        "|---|---|---|---|---|---|",
    ]
    for (name, task), fit in sorted(fits.items()):
        residual = float(np.median(fit.relative_residual))
        lines.append(
            f"| {name} | {task} | {len(fit.relative_residual)} | {residual:.3f} | "
            f"{float(np.median(fit.unexplained)):.3f} | {'flagged' if residual > SPAN_FLAG else 'no'} |"
        )
    return "\n".join(lines)


def success_chart(rows: list[ClosedLoopRow], path: Path) -> None:
    """Grouped bars: one group per (setting, task), one bar per method, success in % with the episode count."""
    variants = list(dict.fromkeys(variant_label(r.method, r.calibration) for r in rows))
    groups = list(dict.fromkeys((r.dataset, r.task) for r in rows))
    value = {(r.dataset, r.task, variant_label(r.method, r.calibration)): r for r in rows}
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(groups) + 2), 4.2))
    x = np.arange(len(groups))
    for j, variant in enumerate(variants):
        heights = [100 * value[(*g, variant)].success_rate if (*g, variant) in value else np.nan for g in groups]
        ax.bar(x - 0.4 + width * (j + 0.5), heights, width, label=variant, zorder=2)
    ax.set_xticks(x, [f"{name}\n{task}" for name, task in groups], rotation=30, ha="right", fontsize=7)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%), robosuite's _check_success()")
    episodes = sorted({r.episodes for r in rows})
    ax.set_title(f"One-shot closed loop in robosuite, {'/'.join(map(str, episodes))} episodes per bar")
    ax.grid(axis="y", alpha=0.3, zorder=0)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # beside the bars, never over one
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_table1(
    rows: list[ClosedLoopRow],
    rollouts: dict[str, dict[str, list[Rollouts]]],
    fits: dict[tuple[str, str], OneShotFits],
    l1_rows: list[ResultRow],
    output_dir: Path,
) -> dict[str, Path]:
    """Write table1.csv (`dataset,held_out,task,method,calibration,episodes,success_rate`), table1.md (success,
    the span diagnostic, the held-out settings' val L1), table1.png and table1_filmstrip.png (episode 0 of each
    task and method in the held-out setting that lies best in the span) into `output_dir`. Returns the paths."""
    output_dir.mkdir(parents=True, exist_ok=True)
    paths = {name: output_dir / name for name in ("table1.csv", "table1.md", "table1.png")}
    write_closed_loop_csv(rows, paths["table1.csv"])
    text = [
        "# Table 1 in robosuite: one demonstration, then closed loop",
        "",
        "Success is robosuite's own `_check_success()` at any step within the horizon; MoS-VLA adapts to one",
        "expert demonstration of its own (another scene of the same setting and task) in every episode.",
        "",
        closed_loop_markdown(rows),
    ]
    if fits:
        text += ["", "## The span diagnostic of the one-shot fits", "", span_table(fits)]
    held = [r for r in l1_rows if r.held_out]
    if held:
        text += [
            "",
            "## Held-out val L1 (median over draws; results.md has every row)",
            "",
            "| setting | method | calibration | L1 |",
            "|---|---|---|---|",
        ]
        text += [f"| {r.dataset} | {r.method} | {r.calibration} | {r.l1:.4f} |" for r in held]
    paths["table1.md"].write_text("\n".join(text) + "\n")
    success_chart(rows, paths["table1.png"])
    if rollouts:
        residual = {
            n: np.median([np.median(f.relative_residual) for (s, _), f in fits.items() if s == n])
            for n in rollouts
            if any(s == n for s, _ in fits)
        }
        shown = min(sorted(rollouts), key=lambda n: residual.get(n, np.inf))
        strips = {}
        for label, per_task in rollouts[shown].items():
            for result in per_task:
                if result.frames is not None:
                    strips[f"{result.instructions[0]}\n{label}"] = result.episode(0)
        if strips:
            paths["table1_filmstrip.png"] = output_dir / "table1_filmstrip.png"
            filmstrip(strips, paths["table1_filmstrip.png"], f"{shown}: episode 0 of each task and method")
    return paths
