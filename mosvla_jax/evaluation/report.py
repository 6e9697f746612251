"""Write evaluation results: results.csv, a markdown table and a grouped bar chart (as the paper's Figure 5)."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mosvla_jax.evaluation.l1_table import ResultRow  # noqa: E402

COLUMNS = ("dataset", "held_out", "method", "calibration", "num_calib", "l1")


def _variant(row: ResultRow) -> str:
    return row.method if row.calibration == "none" else f"{row.method} ({row.calibration})"


def write_csv(rows: list[ResultRow], path: Path) -> None:
    """results.csv with the columns `dataset,held_out,method,calibration,num_calib,l1`."""
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            record = dataclasses.asdict(row)
            record["held_out"] = str(row.held_out).lower()
            record["l1"] = f"{row.l1:.6f}"
            writer.writerow(record)


def markdown_table(rows: list[ResultRow]) -> str:
    """A markdown table: one line per dataset, one column per method variant, mean L1 (lower is better)."""
    variants = list(dict.fromkeys(_variant(r) for r in rows))
    datasets = list(dict.fromkeys(r.dataset for r in sorted(rows, key=lambda r: (r.held_out, r.dataset))))
    value = {(r.dataset, _variant(r)): r.l1 for r in rows}
    held = {r.dataset: r.held_out for r in rows}
    lines = ["| dataset | held out | " + " | ".join(variants) + " |",
             "|---|---|" + "---|" * len(variants)]
    for name in datasets:
        cells = [f"{value[(name, v)]:.4f}" if (name, v) in value else "" for v in variants]
        lines.append(f"| {name} | {'yes' if held[name] else 'no'} | " + " | ".join(cells) + " |")
    for label, keep in (("mean (training labs)", False), ("mean (held-out labs)", True)):
        cells = []
        for v in variants:
            vals = [value[(n, v)] for n in datasets if held[n] == keep and (n, v) in value]
            cells.append(f"{np.mean(vals):.4f}" if vals else "")
        lines.append(f"| **{label}** | | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bar_chart(rows: list[ResultRow], path: Path) -> None:
    """Grouped bars: one group per dataset (held-out ones shaded and marked), one bar per method variant."""
    variants = list(dict.fromkeys(_variant(r) for r in rows))
    datasets = list(dict.fromkeys(r.dataset for r in sorted(rows, key=lambda r: (r.held_out, r.dataset))))
    value = {(r.dataset, _variant(r)): r.l1 for r in rows}
    held = {r.dataset: r.held_out for r in rows}
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(datasets) + 2), 4.2))
    x = np.arange(len(datasets))
    for i, name in enumerate(datasets):
        if held[name]:
            ax.axvspan(i - 0.5, i + 0.5, color="0.92", zorder=0)
    for j, variant in enumerate(variants):
        heights = [value.get((n, variant), np.nan) for n in datasets]
        ax.bar(x - 0.4 + width * (j + 0.5), heights, width, label=variant, zorder=2)
    ax.set_xticks(x, [f"{n}\n(held out)" if held[n] else n for n in datasets], rotation=60, ha="right",
                  fontsize=7)
    ax.set_ylabel("mean L1 action error (val)")
    ax.set_title("Action error per lab: lower is better; shaded = held out")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(rows: list[ResultRow], output_dir: Path) -> dict[str, Path]:
    """Write results.csv, results.md and results.png into `output_dir`; returns their paths by kind."""
    output_dir.mkdir(parents=True, exist_ok=True)
    paths = {"csv": output_dir / "results.csv", "markdown": output_dir / "results.md",
             "plot": output_dir / "results.png"}
    write_csv(rows, paths["csv"])
    paths["markdown"].write_text(markdown_table(rows) + "\n")
    bar_chart(rows, paths["plot"])
    return paths
