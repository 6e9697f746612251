"""Write evaluation results: results.csv, markdown tables, a grouped bar chart (as the paper's Figure 5), L1
against calibration size, and the closed-loop CSV, table and filmstrip."""

from __future__ import annotations

import csv
import dataclasses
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

COLUMNS = (
    "dataset",
    "held_out",
    "method",
    "run",
    "calibration",
    "num_calib",
    "l1",
    "l1_q25",
    "l1_q75",
    "draws",
    "fit",
    "relative_residual",
    "unexplained",
)
TABLE_CALIBRATIONS = ("samples512", "one_shot", "none")  # the columns of the main table, when present


def _variant(row: ResultRow) -> str:
    return variant_label(row.run or row.method, row.calibration)


def main_rows(rows: list[ResultRow], fit: str) -> list[ResultRow]:
    """The rows of the main fit `fit` (ablation fits left out) and the baseline's."""
    return [r for r in rows if r.fit in (fit, "none")]


def write_csv(rows: list[ResultRow], path: Path) -> None:
    """results.csv: one line per (dataset, method, calibration, fit) with the columns of COLUMNS; l1 is the median
    over the draws, l1_q25 / l1_q75 its quartiles, relative_residual the median of the fits' sum|residual| /
    sum|y|, unexplained the median of their unexplained shares (skills.fits.unexplained_share)."""
    with path.open("w", newline="") as handle:
        writer: csv.DictWriter[str] = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            record = dataclasses.asdict(row)
            record["held_out"] = str(row.held_out).lower()
            for key in ("l1", "l1_q25", "l1_q75", "relative_residual", "unexplained"):
                record[key] = f"{record[key]:.6f}"
            writer.writerow(record)


def largest_sample_set(calibrations) -> str | None:
    """The "samples<N>" name with the largest N among `calibrations` (names such as "one_shot"), or None."""
    samples = [c for c in calibrations if c.startswith("samples")]
    return max(samples, key=lambda c: int(c[len("samples") :])) if samples else None


def _diagnostic_columns(fitted: dict[tuple[str, str, str], ResultRow]) -> list[tuple[str, str, str, str]]:
    """The span diagnostics' columns of `markdown_table`, each (header, run, calibration, ResultRow field): per
    run with fits in `fitted` ({(dataset, run, calibration): row}), the one-shot residual and the unexplained
    share of its one-shot fits and of its own largest sample set's. With several such runs each header starts
    with the run's label, as the variant columns do."""
    runs = list(dict.fromkeys(run for _, run, _ in fitted))
    columns = []
    for run in runs:
        present = {c for _, r, c in fitted if r == run}
        diagnosed = [c for c in ("one_shot", largest_sample_set(present)) if c in present]
        prefix = f"{run} " if len(runs) > 1 else ""
        if "one_shot" in diagnosed:
            columns.append((f"{prefix}one-shot residual", run, "one_shot", "relative_residual"))
        columns += [(f"{prefix}unexplained ({c})", run, c, "unexplained") for c in diagnosed]
    return columns


def markdown_table(rows: list[ResultRow], calibrations: tuple[str, ...] | None = TABLE_CALIBRATIONS) -> str:
    """A markdown table: one line per dataset, one column per method variant (only the `calibrations` given,
    None for all), median L1 (lower is better), then the span diagnostics (medians over the draws) of each run
    with fits: the relative residual sum|r| / sum|y| of its one-shot fits, and the unexplained share
    sum|r| / sum|y - median(y)| of its one-shot fits and of its largest sample set's
    (skills.fits.unexplained_share: high when a lab does not lie in the learned span; one straight
    demonstration cannot show a reflection, many samples can). With several runs with fits, each run's
    diagnostic columns are headed with its label."""
    if calibrations is not None:
        rows = [r for r in rows if r.calibration in calibrations]
    variants = list(dict.fromkeys(_variant(r) for r in rows))
    datasets = list(dict.fromkeys(r.dataset for r in sorted(rows, key=lambda r: (r.held_out, r.dataset))))
    value = {(r.dataset, _variant(r)): r.l1 for r in rows}
    held = {r.dataset: r.held_out for r in rows}
    fitted = {(r.dataset, r.run, r.calibration): r for r in rows if r.fit != "none"}
    diagnostics = _diagnostic_columns(fitted)
    header = [*variants, *(column for column, *_ in diagnostics)]
    lines = ["| dataset | held out | " + " | ".join(header) + " |", "|---|---|" + "---|" * len(header)]
    for name in datasets:
        cells = [f"{value[(name, v)]:.4f}" if (name, v) in value else "" for v in variants]
        cells += [
            f"{getattr(fitted[(name, run, c)], field):.3f}" if (name, run, c) in fitted else ""
            for _, run, c, field in diagnostics
        ]
        lines.append(f"| {name} | {'yes' if held[name] else 'no'} | " + " | ".join(cells) + " |")
    for label, keep in (("mean (training labs)", False), ("mean (held-out labs)", True)):
        cells = []
        for v in variants:
            vals = [value[(n, v)] for n in datasets if held[n] == keep and (n, v) in value]
            cells.append(f"{np.mean(vals):.4f}" if vals else "")
        cells += [""] * (len(header) - len(variants))
        lines.append(f"| **{label}** | | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fit_ablation_table(rows: list[ResultRow]) -> str:
    """Median L1 over the held-out and the training labs, one line per (calibration, fit) of MoS-VLA: the
    ablation of the fit (plain LAD, LAD with a prior pull, LAD on the table's span, least squares)."""
    mos = [r for r in rows if r.fit != "none"]
    keys = list(dict.fromkeys((r.run, r.calibration, r.fit) for r in mos))
    several = len({r.run for r in mos}) > 1
    lines = [
        f"| {'run | ' if several else ''}calibration | fit | training labs | held-out labs (in span) | "
        "heldout_mirror |",
        "|---|---|---|---|---|" + ("---|" if several else ""),
    ]
    for run, calibration, fit in keys:
        group = [r for r in mos if (r.run, r.calibration, r.fit) == (run, calibration, fit)]
        train = [r.l1 for r in group if not r.held_out]
        span = [r.l1 for r in group if r.held_out and "mirror" not in r.dataset]
        mirror = [r.l1 for r in group if "mirror" in r.dataset]
        cells = [f"{np.mean(v):.4f}" if v else "" for v in (train, span, mirror)]
        lines.append(f"| {run + ' | ' if several else ''}{calibration} | {fit} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


RUN_MARKERS = ("o", "s", "^", "D", "v", "P", "X")  # calibration_plot: one per MoS-VLA run, in order
BASELINE_STYLES = ("--", ":", "-.", (0, (5, 1)))  # calibration_plot: one per baseline run, in order


def baseline_l1s(rows: list[ResultRow]) -> dict[str, dict[str, float]]:
    """{run: {dataset: L1}} of the baseline runs among `rows` (OpenVLA's rows left out), runs in row order."""
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        if r.fit == "none" and r.method != "openvla":
            out.setdefault(r.run, {})[r.dataset] = r.l1
    return out


def calibration_plot(rows: list[ResultRow], path: Path) -> None:
    """L1 against the number of calibration samples, one line per (MoS-VLA run, lab) (median over draws,
    quartile band), held-out labs drawn solid and training labs thin, a lab's lines in one colour; the baseline
    as dashed horizontal lines on the held-out labs. With several runs each MoS-VLA run has its own marker and
    its label in the legend, and each baseline run its own line style (and a legend entry: its label)."""
    mos = [r for r in rows if r.fit != "none"]
    baselines = baseline_l1s(rows)
    runs = list(dict.fromkeys(r.run for r in mos))
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    datasets = list(dict.fromkeys(r.dataset for r in sorted(mos, key=lambda r: (r.held_out, r.dataset))))
    colors = plt.cm.tab20(np.linspace(0, 1, max(len(datasets), 2)))
    for color, name in zip(colors, datasets, strict=False):
        held = next(r.held_out for r in mos if r.dataset == name)
        for i, run in enumerate(runs):
            lab = sorted((r for r in mos if r.dataset == name and r.run == run), key=lambda r: r.num_calib)
            if not lab:
                continue
            x = [r.num_calib for r in lab]
            ax.plot(
                x,
                [r.l1 for r in lab],
                marker=RUN_MARKERS[i % len(RUN_MARKERS)],
                lw=2.0 if held else 0.8,
                color=color,
                label=f"{run + ': ' if len(runs) > 1 else ''}{name}{' (held out)' if held else ''}",
            )
            if held:
                ax.fill_between(x, [r.l1_q25 for r in lab], [r.l1_q75 for r in lab], color=color, alpha=0.15)
        if held:
            for j, base in enumerate(baselines.values()):
                if name in base:
                    ax.axhline(base[name], color=color, ls=BASELINE_STYLES[j % len(BASELINE_STYLES)], lw=1.0)
    if len(baselines) > 1:
        for j, run in enumerate(baselines):
            ax.plot([], [], color="0.4", ls=BASELINE_STYLES[j % len(BASELINE_STYLES)], lw=1.0, label=run)
    ax.set_xscale("log")
    ax.set_xlabel("calibration samples (one_shot, 2/4/8 demos, then random samples)")
    ax.set_ylabel("median val L1 (lower is better)")
    ax.set_title("L1 against calibration size; dashed: baseline on the held-out labs")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def figure5_order(rows: list[ResultRow], weights: dict[str, float] | None = None) -> list[str]:
    """Datasets in the order of the paper's Figure 5: training datasets by mixture weight (largest first, then
    by name), then the held-out ones by name. Without `weights` ({dataset: weight}) every weight is equal."""
    weights = weights or {}
    held = {r.dataset: r.held_out for r in rows}
    return sorted(held, key=lambda n: (held[n], -float(weights.get(n, 1.0)), n))


def bar_chart(rows: list[ResultRow], path: Path, weights: dict[str, float] | None = None) -> None:
    """Grouped bars (the paper's Figure 5): one group per dataset in `figure5_order` (held-out ones shaded and
    marked "unseen" below the axis), one bar per method variant (MoS-VLA with its calibration sets, OpenVLA,
    the baseline where it was evaluated)."""
    variants = list(dict.fromkeys(_variant(r) for r in rows))
    datasets = figure5_order(rows, weights)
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
    ax.set_xticks(x, [f"{n}\n(unseen)" if held[n] else n for n in datasets], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("mean L1 action error (val)")
    ordered = " by mixture weight" if weights and len(set(weights.values())) > 1 else ""
    ax.set_title(f"Action error per dataset{ordered}: lower is better; shaded = unseen (held out)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(
    rows: list[ResultRow],
    output_dir: Path,
    fit: str = "lad",
    closed_loop: list[ClosedLoopRow] | None = None,
    rollouts: dict[str, dict[str, list[Rollouts]]] | None = None,
    weights: dict[str, float] | None = None,
) -> dict[str, Path]:
    """Write results.csv (every row), results.md (the main fit's table, the fit ablation and, with closed-loop
    rows, their table), results.png, calibration_size.png and, with closed loop, closed_loop.csv and
    closed_loop.png (one held-out rollout per method) into `output_dir`; `weights` ({dataset: mixture weight})
    orders results.png's datasets. Returns the paths by kind."""
    output_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "csv": output_dir / "results.csv",
        "markdown": output_dir / "results.md",
        "plot": output_dir / "results.png",
        "calibration_plot": output_dir / "calibration_size.png",
    }
    main = main_rows(rows, fit)
    write_csv(rows, paths["csv"])
    text = [
        "## Mean L1 action error on the val split (median over draws)",
        "",
        markdown_table(main),
        "",
        "## Every calibration set",
        "",
        markdown_table(main, None),
    ]
    if any(r.fit not in (fit, "none") for r in rows):
        text += ["", "## Fit ablation (mean over labs of the median L1)", "", fit_ablation_table(rows)]
    if closed_loop:
        paths["closed_loop_csv"] = output_dir / "closed_loop.csv"
        write_closed_loop_csv(closed_loop, paths["closed_loop_csv"])
        text += ["", "## Closed-loop success", "", closed_loop_markdown(closed_loop)]
    if rollouts:
        # the held-out lab that lies best in the learned span by the largest sample set's fits (the mirror lab
        # lies outside it; a single demonstration cannot tell, see markdown_table) of the MoS-VLA run that acted
        # in the closed loop: the first one (evaluate_runs), whose rows come first
        acted = next((r.run for r in main if r.fit != "none"), None)
        fitted = [r for r in main if r.fit != "none" and r.run == acted]
        largest = largest_sample_set({r.calibration for r in fitted})
        unexplained = {r.dataset: r.unexplained for r in fitted if r.calibration == largest}
        name = min(sorted(rollouts), key=lambda n: unexplained.get(n, np.inf))
        strips = {label: per_task[0].episode(0) for label, per_task in rollouts[name].items()}
        instruction = next(iter(rollouts[name].values()))[0].instructions[0]
        paths["filmstrip"] = output_dir / "closed_loop.png"
        filmstrip(strips, paths["filmstrip"], f"{name}: one '{instruction}' episode per method")
    paths["markdown"].write_text("\n".join(text) + "\n")
    bar_chart([r for r in main if r.calibration in TABLE_CALIBRATIONS], paths["plot"], weights)
    calibration_plot(main, paths["calibration_plot"])
    return paths
