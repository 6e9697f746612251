"""Evaluations that gather the rows of several datasets, runs and draws, each part equal to that part alone.

eval.py scores every run on every dataset: a streamed lab decodes the frames of all its calibration draws in one
pass and forwards them in one batch, then hands each draw its own rows back; the in-memory path shares one frame
cache between datasets and runs; OpenVLA's rows un-normalise every dataset with the checkpoint's statistics of
that dataset; the closed loop rolls out every task of a lab in one lockstep batch and splits it back per task; and
the report writes every run, dataset and method into one CSV, one markdown table and one chart. Where the parts share
everything (the same size, content, flags and settings, as the datasets of every shipped config largely do) "each
part its own" cannot be told from "every part the first part's"; here the parts differ in everything that reaches
a number: datasets in size (smaller and larger than the sample sets and the val cap), content, instructions
(generated tasks or free-form), held-out flag, weight and action statistics; runs in method, seed, basis,
coefficient table and eval settings.

The runs and datasets are synthetic (a fixed random "basis" of each frame's pixels; datasets served by stand-ins
for the two readers, `split_index` and `load_frames`, that keep their contract: frames in file order, their
positions in `frame_index`, skipped frames left out), so the evaluation's own gathering and scattering is what
runs, on many different mixes, in about a second each at most. Three of these tests found real bugs (a table's
span diagnostics and the calibration plot mixed runs; the evaluation's frame cache ignored most data settings),
fixed with them.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import matplotlib.figure
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from configs.tiny import get_config
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.pipeline.statistics import normalize_bounds_q99
from mosvla_jax.data.world.scene import COLORS, TASKS, WorldState, corrective_expert_action, report_action
from mosvla_jax.evaluation import evaluate, l1_table, openvla_rows, report
from mosvla_jax.evaluation.adaptation import CalibrationSet, draw_calibration
from mosvla_jax.evaluation.closed_loop import (
    ClosedLoopRow,
    Policy,
    closed_loop_markdown,
    expert_policy,
    rollout_lockstep,
    sample_scenes,
    variant_label,
    write_closed_loop_csv,
)
from mosvla_jax.evaluation.closed_loop_eval import run_lab
from mosvla_jax.evaluation.evaluate import evaluate_runs
from mosvla_jax.evaluation.l1_table import LabBasis, ResultRow, adapt, scored_val_frames
from mosvla_jax.skills import combine
from mosvla_jax.skills.fits import fit_alpha
from tests.mixed_rows import random_statistics

D_A = 7  # the 7-D EEF action (OpenVLA's rows clip dim 6, the gripper)
MASK = np.array([True] * 6 + [False])  # normalised dims, as pipeline.statistics.EEF_POS_MASK
FREE_FORM = ("wipe the table with the sponge", "put the carrot in the pot", "open the top drawer")
LAD_FITS = ("lad", "lad_span", "lad_prior", "lad_span_prior")  # the solver "highs" (no compile per shape)
EXAMPLES = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- synthetic datasets and runs
@dataclasses.dataclass
class Split:
    """One split of a synthetic dataset in file order: episode lengths (E,), each episode's instruction (E,),
    images (N, 2, 2, 3) uint8 and raw actions (N, D_A) float32."""

    lengths: np.ndarray
    instructions: list[str]
    images: np.ndarray
    actions: np.ndarray


@dataclasses.dataclass
class Dataset:
    """A synthetic dataset: its splits, config entry (held_out, weight), action statistics, and the training
    frames (positions) its reader skips as on_bad_data="skip" would."""

    name: str
    held_out: bool
    weight: float
    train: Split
    val: Split
    statistics: dict
    skipped: np.ndarray


def _split(rng: np.random.Generator, episodes: int, free_form: bool, offset: np.ndarray, scale: float) -> Split:
    """`episodes` episodes of 1-12 steps; generated-world instructions cover every task (a demonstration of any
    task can be scored on the val split), free-form ones are a real dataset's (every frame "any task")."""
    if free_form:
        instructions = [FREE_FORM[int(i)] for i in rng.integers(0, len(FREE_FORM), episodes)]
    else:
        tasks = list(rng.permutation(len(TASKS))) + list(rng.integers(0, len(TASKS), max(0, episodes - len(TASKS))))
        colors = list(COLORS)
        instructions = [TASKS[int(t)].format(color=colors[int(rng.integers(len(colors)))]) for t in tasks]
    lengths = rng.integers(1, 13, len(instructions))
    n = int(lengths.sum())
    images = rng.integers(0, 256, (n, 2, 2, 3), dtype=np.uint8)
    actions = (offset + scale * rng.normal(size=(n, D_A))).astype(np.float32)
    actions[:, 6] = rng.integers(0, 2, n)  # the gripper, open or closed
    return Split(lengths, instructions, images, actions)


def make_dataset(rng: np.random.Generator, name: str, held_out: bool, skip: bool = False) -> Dataset:
    """A dataset of its own size (2-10 training episodes: smaller and larger than the sample sets), content,
    instructions (a third free-form), weight and statistics."""
    free_form = bool(rng.random() < 1 / 3)
    offset, scale = rng.normal(0, 2, D_A), float(rng.uniform(0.2, 3.0))
    train = _split(rng, int(rng.integers(2, 11)), free_form, offset, scale)
    val = _split(rng, int(rng.integers(3, 7)), free_form, offset, scale)
    starts = np.cumsum(train.lengths) - train.lengths
    # one frame of some episodes of 3 steps or more: no draw loses all its frames
    skipped = [
        s + int(rng.integers(n)) for s, n in zip(starts, train.lengths, strict=True) if n >= 3 and rng.random() < 0.4
    ]
    statistics = random_statistics(rng, D_A)
    statistics["mask"] = MASK.tolist()  # as pipeline.trajectories.dataset_statistics sets it
    return Dataset(
        name=name,
        held_out=held_out,
        weight=0.0 if held_out else float(rng.choice([0.5, 1.0, 2.5])),
        train=train,
        val=val,
        statistics=statistics,
        skipped=np.asarray(skipped if skip else [], np.int64),
    )


def frame_set(data: Dataset, split: str, positions: np.ndarray | None, normalize: bool) -> FrameSet:
    """What the reader returns for frames `positions` (None: all) of one split: those it does not skip, in file
    order, episodes numbered from 0 among those materialised, actions normalised with the dataset's own
    statistics when `normalize`."""
    part = data.train if split == "train" else data.val
    episode = np.repeat(np.arange(len(part.lengths)), part.lengths)
    positions = np.arange(len(episode)) if positions is None else np.asarray(positions, np.int64)
    if split == "train":
        positions = positions[~np.isin(positions, data.skipped)]
    episode_ids = np.unique(episode[positions], return_inverse=True)[1].astype(np.int32)
    per_frame = [part.instructions[e] for e in episode[positions]]
    instructions = list(dict.fromkeys(per_frame))
    actions = part.actions[positions]
    if normalize:
        actions = np.asarray(normalize_bounds_q99(actions, data.statistics, MASK), np.float32)
    return FrameSet(
        name=data.name,
        images=part.images[positions],
        actions=actions,
        prompt_ids=np.asarray([instructions.index(i) for i in per_frame], np.int32),
        episode_ids=episode_ids,
        tokens=np.zeros((len(instructions), 4), np.int32),
        token_mask=np.ones((len(instructions), 4), bool),
        instructions=instructions,
        frame_index=positions.astype(np.int64),
    )


@dataclasses.dataclass
class FakeRun:
    """A trained run as the evaluation sees it: method, config, coefficient table (D, k) and a basis that is a
    fixed random function of each frame's pixels alone (so a frame's basis never depends on its batch)."""

    method: str
    config: ConfigDict
    coefficients: np.ndarray
    weights: np.ndarray  # (4, k * D_A)

    @property
    def num_basis(self) -> int:
        return int(self.coefficients.shape[1])

    @property
    def action_dim(self) -> int:
        return D_A

    def frame_basis(self, frames: FrameSet, indices: np.ndarray) -> np.ndarray:
        pixels = frames.images[np.asarray(indices, np.int64)].reshape(len(indices), -1, 3).mean(axis=1) / 255.0
        features = np.concatenate([pixels, np.ones((len(indices), 1))], axis=1)
        return np.tanh(features @ self.weights).reshape(len(indices), self.num_basis, D_A).astype(np.float32)


def make_run(rng: np.random.Generator, method: str, datasets: list[Dataset], normalize: bool = False) -> FakeRun:
    """A run of `method` with a seed, basis size, coefficient table and eval settings of its own."""
    k = int(rng.integers(2, 5)) if method == "mos_vla" else 1
    c = ConfigDict()
    c.seed = int(rng.integers(0, 1000))
    c.method = method
    c.data = ConfigDict()
    c.data.data_dir = "synthetic"
    c.data.datasets = ConfigDict({d.name: ConfigDict(dict(held_out=d.held_out, weight=d.weight)) for d in datasets})
    c.data.source = "memory"
    c.data.max_prompt_tokens = 4
    c.data.normalize_actions = normalize
    c.data.tokenizer = ""
    c.data.statistics_cache = ""
    c.data.on_bad_data = "error"
    c.data.generator = ConfigDict()
    c.model = ConfigDict()
    c.model.image_size = 2
    c.eval = ConfigDict()
    c.eval.demo_counts = tuple(int(n) for n in rng.choice([1, 2, 3], int(rng.integers(1, 3)), replace=False))
    c.eval.sample_counts = tuple(int(n) for n in rng.choice([5, 12, 40], int(rng.integers(1, 3)), replace=False))
    c.eval.draws = int(rng.integers(1, 4))
    c.eval.sample_draws = int(rng.integers(1, 3))
    fits = [str(f) for f in rng.permutation(LAD_FITS)]
    c.eval.fit, c.eval.ablation_fits = fits[0], tuple(fits[1 : int(rng.integers(1, 4))])
    c.eval.prior_weight = float(rng.uniform(0.1, 2.0))
    c.eval.one_shot_min_steps = int(rng.integers(1, 8))
    c.eval.max_val_samples = int(rng.integers(6, 40))  # below some val splits, above others
    c.eval.batch_size = 16
    c.eval.closed_loop_episodes = 1
    c.calibration = ConfigDict()
    c.calibration.solver = "highs"
    table = rng.normal(0, 1, (3, k)).astype(np.float32) if method == "mos_vla" else np.ones((3, 1), np.float32)
    return FakeRun(method, c, table, rng.normal(0, 1, (4, k * D_A)))


def cover_val_tasks(datasets: list[Dataset], runs: list[FakeRun]) -> None:
    """Raise each run's val cap until its scored val frames of every dataset hold every task (a demonstration
    of a task the scored frames lack is refused, as on real data)."""
    for run in runs:
        for data in datasets:
            per_frame = np.repeat([l1_table.instruction_task(i) for i in data.val.instructions], data.val.lengths)
            while True:
                scored = scored_val_frames(len(per_frame), run.config.eval.max_val_samples, run.config.seed)
                if set(per_frame[scored]) == set(per_frame):
                    break
                run.config.eval.max_val_samples += 4


@contextlib.contextmanager
def served(datasets: list[Dataset], runs: dict[str, FakeRun]) -> Iterator[None]:
    """The evaluation reading `datasets` through stand-ins for its readers and loading `runs` by workdir."""
    by_name = {d.name: d for d in datasets}

    def split_index(config, name, split):
        part = by_name[name].train if split == "train" else by_name[name].val
        return part.lengths.copy(), list(part.instructions)

    def load_frames(config, name, split, frames=None, statistics=None, lengths=None):
        return frame_set(by_name[name], split, frames, bool(config.data.normalize_actions))

    def load_split(config, names, split, statistics=None):
        return [load_frames(config, name, split) for name in names]

    loader = SimpleNamespace(load=lambda workdir, data_dir=None: runs[str(workdir)])
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(l1_table, "split_index", split_index)
        patch.setattr(l1_table, "load_frames", load_frames)
        patch.setattr(evaluate, "load_split", load_split)
        patch.setattr(evaluate, "MoSVLAPolicy", loader)
        yield


def mixed_evaluation(seed: int, num_datasets: int, num_runs: int) -> tuple[list[Dataset], dict[str, FakeRun]]:
    """`num_datasets` datasets (training and held out) and `num_runs` runs (MoS-VLA, some sharing the method,
    and maybe a baseline), all different."""
    rng = np.random.default_rng(seed)
    flags = [False, True] + [bool(f) for f in rng.integers(0, 2, num_datasets - 2)]
    datasets = [make_dataset(rng, f"lab_{i}{'_heldout' if h else ''}", h) for i, h in enumerate(flags)]
    methods = ["mos_vla"] + [str(m) for m in rng.choice(["mos_vla", "baseline"], num_runs - 1)]
    methods = [methods[int(i)] for i in rng.permutation(num_runs)]
    runs = {f"runs/seed{i}/{m}": make_run(rng, m, datasets) for i, m in enumerate(methods)}
    cover_val_tasks(datasets, list(runs.values()))
    return datasets, runs


def _key(row: ResultRow) -> tuple:
    return (row.dataset, row.run, row.calibration, row.fit)


def assert_same_rows(got: list[ResultRow], want: list[ResultRow], what: str) -> None:
    """The same rows in the same order, every field equal (the numbers to float rounding)."""
    assert [_key(r) for r in got] == [_key(r) for r in want], what
    for a, b in zip(got, want, strict=True):
        numbers = ("l1", "l1_q25", "l1_q75", "relative_residual", "unexplained")
        assert dataclasses.replace(a, **{n: 0.0 for n in numbers}) == dataclasses.replace(
            b, **{n: 0.0 for n in numbers}
        )
        np.testing.assert_allclose(
            [getattr(a, n) for n in numbers], [getattr(b, n) for n in numbers], rtol=1e-6, atol=1e-7, err_msg=what
        )


# ----------------------------------------------------------------------------- 1. the streamed evaluation's picks
@EXAMPLES
@given(seed=st.integers(0, 2**16), skip=st.booleans())
def test_each_draw_of_a_streamed_lab_is_fitted_on_exactly_its_own_picks(seed: int, skip: bool) -> None:
    """A streamed lab decodes the frames that every draw of every planned calibration set picks in one pass and
    forwards them in one batch (`LabBasis.stream`); each draw then gets its rows back (`LabBasis.training`) and is
    fitted and scored (`adapt`). For each draw, on a dataset of random size (sample sets larger and smaller than
    its training split), with frames the reader skips: its rows are exactly the frames `draw_calibration` names
    for that draw with the evaluation's seed (config.seed + 1) and min_steps, forwarded alone (a skipped frame
    masked out), and its coefficients, task and val L1 those of fitting them alone; without skipped frames the
    in-memory lab gives the same. False if the draws' picks were mixed in the gather or the scatter: a draw got
    another draw's frames (or the first draw's), another row's basis or action, a skipped frame's neighbour, or
    was scored on another task's val frames."""
    rng = np.random.default_rng(seed)
    data = make_dataset(rng, f"lab_{seed}", bool(rng.integers(2)), skip=skip)
    run = make_run(rng, "mos_vla", [data])
    cover_val_tasks([data], [run])
    ev = run.config.eval
    plan = [(CalibrationSet(demos=n), ev.draws) for n in ev.demo_counts]
    plan += [(CalibrationSet(samples=n), ev.sample_draws) for n in ev.sample_counts]
    every = SimpleNamespace(images=data.train.images)  # every training frame, skipped or not, to forward alone
    episode_ids = np.repeat(np.arange(len(data.train.lengths)), data.train.lengths)
    tasks = [l1_table.instruction_task(i) for i in data.train.instructions]
    val = frame_set(data, "val", None, False)
    scored = scored_val_frames(len(val), ev.max_val_samples, run.config.seed)
    val_basis, val_tasks = run.frame_basis(val, scored), l1_table.frame_tasks(val)[scored]
    with served([data], {}):
        lab = LabBasis.stream(run, data.name, plan)
        memory = None if skip else LabBasis.compute(run, frame_set(data, "train", None, False), val)
    np.testing.assert_allclose(lab.val_basis, val_basis, rtol=1e-6)
    np.testing.assert_array_equal(lab.val_actions, val.actions[scored])
    for calibration, draws in plan:
        fitted = adapt(run, lab, calibration, ev.fit, draws)
        for draw in range(draws):
            what = f"{calibration.name} draw {draw}"
            indices, mask, task = draw_calibration(
                data.name, episode_ids, tasks, calibration, draw, run.config.seed + 1, ev.one_shot_min_steps
            )
            mask = mask & ~np.isin(indices, data.skipped)
            basis, actions, got_mask = lab.training(indices, mask)
            np.testing.assert_array_equal(got_mask, mask, err_msg=what)
            alone = run.frame_basis(every, indices)
            np.testing.assert_allclose(basis[mask], alone[mask], rtol=1e-6, err_msg=what)
            np.testing.assert_array_equal(actions[mask], data.train.actions[indices][mask], err_msg=what)
            # fitted alone: the same inputs where they count (rows masked out are the lab's own, never fitted)
            basis_alone = np.where(mask[:, None, None], alone, basis)
            actions_alone = np.where(mask[:, None], data.train.actions[indices], actions)
            alpha, _ = fit_alpha(basis_alone, actions_alone, mask, ev.fit, run.coefficients, ev.prior_weight, "highs")
            rows = np.arange(len(scored)) if task is None else np.flatnonzero(val_tasks == task)
            l1 = float(np.mean(np.abs(np.asarray(combine(alpha, val_basis[rows])) - val.actions[scored][rows])))
            assert fitted.tasks[draw] == task, what
            np.testing.assert_allclose(fitted.alphas[draw], alpha, rtol=1e-5, atol=1e-6, err_msg=what)
            assert fitted.l1s[draw] == pytest.approx(l1, rel=1e-5, abs=1e-7), what
        if memory is not None:
            in_memory = adapt(run, memory, calibration, ev.fit, draws)
            np.testing.assert_allclose(in_memory.l1s, fitted.l1s, rtol=1e-5, atol=1e-7, err_msg=calibration.name)
            assert in_memory.num_calib == fitted.num_calib


@EXAMPLES
@given(
    seed=st.integers(0, 2**16),
    num_datasets=st.integers(2, 4),
    num_runs=st.integers(2, 3),
    source=st.sampled_from(["stream", "memory"]),
)
def test_each_dataset_and_run_of_an_evaluation_is_that_dataset_and_that_run_evaluated_alone(
    seed: int, num_datasets: int, num_runs: int, source: str
) -> None:
    """`evaluate_runs` of 2-4 datasets (each its own size, content, instructions, held-out flag and weight) and
    2-3 runs (each its own method, seed, basis, coefficients and eval settings: calibration sets, draws, fits,
    min_steps, val cap): every dataset's results.csv rows are those of that dataset evaluated alone, every run's
    those of that run evaluated alone (with the run label of the mix), each row's held_out is its own dataset's
    flag and the weights are each dataset's own; the streamed and the in-memory evaluation give the same rows.
    False if datasets or runs were mixed: a dataset scored on another's (the first's) frames, picks, held-out
    flag or weight (the frame cache, the streamed lab, the dataset loop), or a run fitted with another's
    coefficients, seed or eval settings."""
    datasets, runs = mixed_evaluation(seed, num_datasets, num_runs)
    names = [d.name for d in datasets]
    workdirs = list(runs)
    calibrations = ("samples", "one_shot")
    with served(datasets, runs):
        together = evaluate_runs(workdirs, calibrations, names, source=source)
        other = evaluate_runs(workdirs, calibrations, names, source="memory" if source == "stream" else "stream")
        assert_same_rows(other.rows, together.rows, "stream against memory")
        assert {r.dataset for r in together.rows} == set(names)
        assert together.weights == {d.name: d.weight for d in datasets}
        for row in together.rows:
            assert row.held_out == next(d.held_out for d in datasets if d.name == row.dataset)
        for name in names:
            alone = evaluate_runs(workdirs, calibrations, [name], source=source)
            assert_same_rows([r for r in together.rows if r.dataset == name], alone.rows, f"dataset {name}")
        labels = evaluate.run_labels([r.method for r in runs.values()], workdirs)
        for workdir, label in zip(workdirs, labels, strict=True):
            alone = evaluate_runs([workdir], calibrations, names, source=source)
            mine = [r for r in together.rows if r.run == label]
            assert_same_rows(mine, [dataclasses.replace(r, run=label) for r in alone.rows], f"run {label}")
        assert len(together.rows) == sum(
            len([r for r in together.rows if r.run == label]) for label in labels
        )  # every row is one run's


# ----------------------------------------------------------------------------- 2. the tables' per-run columns
def table_cells(table: str, keys: int = 1) -> dict[tuple[str, ...], str]:
    """{(first `keys` cells of a line..., column header): cell} of a markdown table ("held out" among them)."""
    lines = table.splitlines()
    header = [c.strip() for c in lines[0].strip()[1:-1].split("|")]
    out = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip()[1:-1].split("|")]
        assert len(cells) == len(header), line
        for column, cell in zip(header, cells, strict=True):
            out[(*cells[:keys], column)] = cell
    return out


def random_results(seed: int, num_runs: int) -> tuple[list[ResultRow], list[str]]:
    """results.csv rows of `num_runs` runs (MoS-VLA runs sharing the method, a baseline, maybe OpenVLA), each on
    its own subset of 1-4 datasets (training and held out, one a mirror lab), with calibration sets and fits of
    its own and numbers that differ everywhere. Returns the rows and the run labels."""
    rng = np.random.default_rng(seed)
    datasets = {"lab_a": False, "lab_b": False, "heldout_rot45": True, "heldout_mirror": True}
    methods = ["mos_vla", "mos_vla"] + [str(m) for m in rng.choice(["mos_vla", "baseline", "openvla"], num_runs - 2)]
    labels = evaluate.run_labels(methods, [f"runs/s{i}" for i in range(num_runs)])
    rows = []
    for method, label in zip(methods, labels, strict=True):
        chosen = [str(n) for n in rng.choice(list(datasets), int(rng.integers(1, 5)), replace=False)]
        for name in chosen:
            if method != "mos_vla":
                l1 = float(rng.uniform(0.05, 1.0))
                rows.append(ResultRow(name, datasets[name], method, "none", 0, l1, l1, l1, run=label))
                continue
            calibrations = rng.choice(["one_shot", "demos2", "samples64", "samples512"], int(rng.integers(1, 5)), False)
            for fit in ("lad_span", *rng.choice(["lad", "lstsq"], int(rng.integers(0, 3)), replace=False)):
                for calibration in calibrations:
                    l1 = float(rng.uniform(0.05, 1.0))
                    rows.append(
                        ResultRow(
                            dataset=name,
                            held_out=datasets[name],
                            method=method,
                            calibration=str(calibration),
                            num_calib=int(rng.integers(1, 600)),
                            l1=l1,
                            l1_q25=l1 - float(rng.uniform(0, 0.05)),
                            l1_q75=l1 + float(rng.uniform(0, 0.05)),
                            draws=int(rng.integers(1, 11)),
                            fit=str(fit),
                            relative_residual=float(rng.uniform(0, 1)),
                            unexplained=float(rng.uniform(0, 1)),
                            run=label,
                        )
                    )
    order = rng.permutation(len(rows))  # runs and datasets interleaved, as no evaluation writes them
    return [rows[int(i)] for i in order], labels


def _csv_lines(rows: list[ResultRow], path: Path) -> list[dict[str, str]]:
    report.write_csv(rows, path)
    with path.open() as handle:
        return list(csv.DictReader(handle))


@EXAMPLES
@given(seed=st.integers(0, 2**16), num_runs=st.integers(2, 4))
def test_each_run_of_a_results_table_shows_that_runs_own_numbers(seed: int, num_runs: int, tmp_path_factory) -> None:
    """The rows of 2-4 runs (MoS-VLA runs that share the method, a baseline, OpenVLA; each on its own datasets,
    calibration sets and fits, every number different), written into one results.csv, one results.md table
    (the main calibrations and every calibration set) and one fit-ablation table: each run's CSV lines, table
    columns (every dataset's cell and both mean rows, blank where the run was not evaluated) and ablation lines
    are those of the table of that run alone. False if the tables mixed runs: wrote the first run's (or another
    run's) numbers in a run's column, merged two runs of one method into one column, or averaged a run's mean
    row over another run's datasets."""
    rows, labels = random_results(seed, num_runs)
    folder = tmp_path_factory.mktemp("tables")
    main = report.main_rows(rows, "lad_span")
    written = _csv_lines(rows, folder / "all.csv")
    assert [line["run"] for line in written] == [r.run for r in rows]
    ablation = report.fit_ablation_table(rows)
    several = len({r.run for r in rows if r.fit != "none"}) > 1
    for label in labels:
        mine = [r for r in rows if r.run == label]
        alone_lines = _csv_lines(mine, folder / "alone.csv")
        assert [line for line in written if line["run"] == label] == alone_lines, label
        for calibrations in (report.TABLE_CALIBRATIONS, None):
            combined = table_cells(report.markdown_table(main, calibrations))
            alone_main = [r for r in main if r.run == label]
            if not [r for r in alone_main if calibrations is None or r.calibration in calibrations]:
                assert not any(column.startswith(label) for _, column in combined), label
                continue
            alone = table_cells(report.markdown_table(alone_main, calibrations))
            columns = {column for _, column in alone if column.startswith(label)}
            assert columns, label
            for (name, column), cell in combined.items():
                if column in columns:
                    assert cell == alone.get((name, column), ""), (label, name, column)
            assert {k for k in alone if k[1] in columns} <= set(combined), label
        fitted = [r for r in mine if r.fit != "none"]
        if fitted:
            mine_lines = [line for line in ablation.splitlines()[2:] if several and line.startswith(f"| {label} | ")]
            own = report.fit_ablation_table(fitted).splitlines()[2:]
            if several:
                assert [line.replace(f"| {label} | ", "| ", 1) for line in mine_lines] == own, label
            else:
                assert ablation.splitlines()[2:] == own


def _bars(rows: list[ResultRow], path: Path) -> dict[tuple[str, str], float]:
    """{(dataset, variant): bar height} that `report.bar_chart` draws (not saved)."""
    axes = []
    subplots = report.plt.subplots

    def recording(*args, **kwargs):
        fig, ax = subplots(*args, **kwargs)
        axes.append(ax)
        return fig, ax

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(report.plt, "subplots", recording)
        patch.setattr(matplotlib.figure.Figure, "savefig", lambda self, *a, **k: None)
        patch.setattr(matplotlib.figure.Figure, "tight_layout", lambda self, *a, **k: None)
        report.bar_chart(rows, path)
    (ax,) = axes
    names = [t.get_text().split("\n")[0] for t in ax.get_xticklabels()]
    out = {}
    for container in ax.containers:
        for name, bar in zip(names, container, strict=True):
            if np.isfinite(bar.get_height()):
                out[(name, container.get_label())] = float(bar.get_height())
    return out


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_each_run_of_the_bar_chart_draws_that_runs_own_bars(seed: int, tmp_path_factory) -> None:
    """results.png (the Figure 5 bars) of 3 runs: each run's bars (one per method variant and dataset) have the
    heights of the chart of that run alone. False if the chart drew another run's (the first run's) L1 in a
    run's bar or merged two runs of one method into one bar."""
    rows, labels = random_results(seed, 3)
    main = [r for r in report.main_rows(rows, "lad_span") if r.calibration in report.TABLE_CALIBRATIONS]
    path = tmp_path_factory.mktemp("bars") / "results.png"
    together = _bars(main, path)
    for label in labels:
        mine = [r for r in main if r.run == label]
        if mine:
            alone = _bars(mine, path)
            assert {k: v for k, v in together.items() if k[1].startswith(label)} == pytest.approx(alone), label


def random_closed_loop(seed: int, num_methods: int) -> tuple[list[ClosedLoopRow], list[str]]:
    """closed_loop.csv rows of `num_methods` method variants, each on its own subset of datasets (training and
    held out) and of the tasks, with success rates that differ everywhere. Returns the rows and variants."""
    rng = np.random.default_rng(seed)
    datasets = {"lab_a": False, "lab_b": False, "heldout_rot45": True, "heldout_mirror": True}
    variants = [("expert", "none"), ("baseline", "none"), ("mos_vla", "one_shot"), ("mos_vla", "samples512")]
    chosen = [variants[int(i)] for i in rng.permutation(len(variants))[:num_methods]]
    episodes = int(rng.integers(2, 30))
    rows = [
        ClosedLoopRow(
            name, datasets[name], task, method, calibration, episodes, int(rng.integers(0, episodes + 1)) / episodes
        )
        for method, calibration in chosen
        for name in rng.choice(list(datasets), int(rng.integers(1, 5)), replace=False)
        for task in rng.choice(["pick up", "touch", "move above"], int(rng.integers(1, 4)), replace=False)
    ]
    order = rng.permutation(len(rows))
    return [rows[int(i)] for i in order], [m if c == "none" else f"{m} ({c})" for m, c in chosen]


@EXAMPLES
@given(seed=st.integers(0, 2**16), num_methods=st.integers(2, 4))
def test_each_method_of_the_closed_loop_table_shows_that_methods_own_success(
    seed: int, num_methods: int, tmp_path_factory
) -> None:
    """closed_loop.csv and the closed-loop markdown table of 2-4 methods (each on its own datasets and tasks,
    success rates that differ everywhere): each method's CSV lines, and its column (every (dataset, task) cell
    and the per-task mean rows, blank where it did not act) are those of the table of that method alone. False
    if the table wrote another method's (the first method's) success in a method's column, or averaged its
    mean rows over another method's labs."""
    rows, variants = random_closed_loop(seed, num_methods)
    folder = tmp_path_factory.mktemp("closed_loop")

    def lines(part: list[ClosedLoopRow]) -> list[dict[str, str]]:
        write_closed_loop_csv(part, folder / "closed_loop.csv")
        with (folder / "closed_loop.csv").open() as handle:
            return list(csv.DictReader(handle))

    written = lines(rows)
    combined = table_cells(closed_loop_markdown(rows), keys=3)
    for variant in variants:
        mine = [r for r in rows if variant_label(r.method, r.calibration) == variant]
        own = lines(mine)
        assert [line for line in written if variant_label(line["method"], line["calibration"]) == variant] == own
        alone = table_cells(closed_loop_markdown(mine), keys=3)
        for key, cell in combined.items():
            if key[-1] == variant:
                assert cell == alone.get(key, ""), key
        assert {k for k in alone if k[-1] == variant} <= set(combined), variant


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_each_run_of_a_results_table_shows_its_own_span_diagnostics(seed: int) -> None:
    """With two MoS-VLA runs' one-shot and sample-set rows on the same datasets, every diagnostic cell (one-shot
    residual, unexplained share) of each run's table alone appears on that dataset's line of the joint table.
    False if a run's diagnostics were replaced by another run's."""
    rows, labels = random_results(seed, 2)
    rows = [r for r in rows if r.calibration in ("one_shot", "samples512") and r.fit == "lad_span"]
    main = report.main_rows(rows, "lad_span")
    together = table_cells(report.markdown_table(main))
    for label in labels:
        alone = table_cells(report.markdown_table([r for r in main if r.run == label]))
        for (name, column), cell in alone.items():
            if column.startswith(("one-shot residual", "unexplained")) and not name.startswith("**"):
                line = {c: v for (n, c), v in together.items() if n == name}
                assert cell in line.values(), (label, name, column)


def _plotted_lines(rows: list[ResultRow], path: Path) -> list[tuple[str, list[float], list[float]]]:
    """(legend label, x, y) of every line that `report.calibration_plot` draws (not saved)."""
    axes = []
    subplots = report.plt.subplots

    def recording(*args, **kwargs):
        fig, ax = subplots(*args, **kwargs)
        axes.append(ax)
        return fig, ax

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(report.plt, "subplots", recording)
        patch.setattr(matplotlib.figure.Figure, "savefig", lambda self, *a, **k: None)
        patch.setattr(matplotlib.figure.Figure, "tight_layout", lambda self, *a, **k: None)
        report.calibration_plot(rows, path)
    (ax,) = axes
    return [
        (line.get_label(), list(map(float, line.get_xdata())), list(map(float, line.get_ydata())))
        for line in ax.get_lines()
        if not line.get_label().startswith("_")  # the baseline's unlabelled dashed lines
    ]


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_each_run_of_the_calibration_plot_draws_that_runs_own_lines(seed: int, tmp_path_factory) -> None:
    """calibration_size.png of two MoS-VLA runs on the same datasets: every line drawn is the line of one run's
    chart alone (its points, L1 against calibration size). False if a line joined two runs' points."""
    rows, labels = random_results(seed, 2)
    main = [r for r in report.main_rows(rows, "lad_span") if r.fit != "none"]
    path = tmp_path_factory.mktemp("calibration") / "calibration_size.png"
    alone = [line for label in labels for line in _plotted_lines([r for r in main if r.run == label], path)]
    for _, x, y in _plotted_lines(main, path):
        assert any(x == xs and y == pytest.approx(ys) for _, xs, ys in alone), (x, y)


@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_each_run_is_scored_on_frames_read_with_its_own_data_settings(seed: int) -> None:
    """Two runs of one evaluation, one trained on normalised actions and one on raw ones (as an OXE run and its
    ablation), held in memory: each run's rows are those of that run evaluated alone (in its own action units).
    False if a run were scored on the frames another run read."""
    datasets, runs = mixed_evaluation(seed, 2, 2)
    first, second = runs.values()
    first.config.data.normalize_actions, second.config.data.normalize_actions = True, False
    names = [d.name for d in datasets]
    labels = evaluate.run_labels([r.method for r in runs.values()], list(runs))
    with served(datasets, runs):
        together = evaluate_runs(list(runs), ("samples", "one_shot"), names, source="memory")
        for workdir, label in zip(runs, labels, strict=True):
            alone = evaluate_runs([workdir], ("samples", "one_shot"), names, source="memory")
            mine = [r for r in together.rows if r.run == label]
            assert_same_rows(mine, [dataclasses.replace(r, run=label) for r in alone.rows], f"run {label}")


def drifting_policy(lookup: dict[int, np.ndarray], lab: ConfigDict) -> Policy:
    """A closed-loop policy that, like `model_policy`, looks up each running episode's coefficients by its
    world: the expert's canonical action, its xyz scaled by alpha[0] and shifted by alpha[1], reported in the
    lab's convention (so episodes with different coefficients succeed, fail, or take different steps)."""
    quiet = np.random.default_rng(0)  # the lab's action noise is 0: nothing is drawn

    def policy(images: np.ndarray, instructions: list[str], worlds: list[WorldState]) -> np.ndarray:
        actions = []
        for world in worlds:
            alpha = lookup[id(world)]
            canonical = corrective_expert_action(world)[0].copy()
            canonical[:3] = canonical[:3] * alpha[0] + alpha[1]
            actions.append(report_action(canonical, lab, quiet))
        return np.stack(actions)

    return policy


@settings(max_examples=4, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    lab_index=st.integers(0, 2**8),
    episodes=st.integers(1, 3),
    record=st.booleans(),
)
def test_each_task_of_a_closed_loop_lab_is_that_task_rolled_out_alone(
    seed: int, lab_index: int, episodes: int, record: bool
) -> None:
    """`run_lab` rolls out the episodes of every task of a lab in one lockstep batch per method, filling each
    model method's lookup with every episode's own coefficients, then splits the batch back into one Rollouts
    per task. With coefficients that differ per episode and task: each (method, task) Rollouts equals that
    task's scenes rolled out alone with that task's coefficients (success, steps to success, instructions and,
    when recorded, every frame). False if the split gave a task another task's (the first task's) episodes, or
    the lookup gave an episode another episode's or another task's coefficients."""
    config = get_config()
    name = sorted(config.data.datasets)[lab_index % len(config.data.datasets)]
    lab = ConfigDict(config.data.datasets[name].to_dict())
    lab.action_noise = 0.0  # the expert's noise would depend on the order of the rows it is drawn for
    rng = np.random.default_rng(seed)
    per_task = [np.stack([rng.uniform(0.6, 1.4, episodes), rng.uniform(-0.15, 0.15, episodes)], axis=1) for _ in TASKS]
    lookup: dict[int, np.ndarray] = {}
    policies = {"expert": expert_policy(lab, rng), "drifting": drifting_policy(lookup, lab)}
    size, steps, scene_seed = int(config.data.image_size), 30, int(rng.integers(2**16))  # tiny's max steps
    together = run_lab(
        name,
        lab,
        config.data.generator,
        size,
        policies,
        {"drifting": (lookup, per_task)},
        episodes,
        scene_seed,
        steps,
        record,
    )
    assert set(together) == {"expert", "drifting"}
    for label, rollouts in together.items():
        assert len(rollouts) == len(TASKS)
        for task, got in enumerate(rollouts):
            worlds, views = sample_scenes(lab, config.data.generator, task, episodes, scene_seed, name)
            own = {id(w): a for w, a in zip(worlds, per_task[task], strict=True)}
            policy = expert_policy(lab, rng) if label == "expert" else drifting_policy(own, lab)
            alone = rollout_lockstep(policy, worlds, views, lab, size, steps, record=record)
            what = f"{label}, task {task}"
            np.testing.assert_array_equal(got.success, alone.success, err_msg=what)
            np.testing.assert_array_equal(got.steps_to_success, alone.steps_to_success, err_msg=what)
            assert got.instructions == alone.instructions, what
            if record:
                assert got.frames is not None
                assert alone.frames is not None
                np.testing.assert_array_equal(got.frames, alone.frames, err_msg=what)


# ----------------------------------------------------------------------------- 3. per-dataset values
@EXAMPLES
@given(seed=st.integers(0, 2**16), num_runs=st.integers(2, 4))
def test_each_dataset_counts_in_the_mean_of_its_own_held_out_flag(seed: int, num_runs: int) -> None:
    """The mean rows of results.md (training labs, held-out labs) and the fit ablation's groups (training labs,
    in-span held-out labs, the mirror lab): with held-out flags that differ between datasets, each mean is over
    the datasets whose own flag (the "held out" cell of that dataset's table alone) puts them in it, and each
    dataset's line shows its own flag. False if a dataset were counted with another dataset's (the first
    dataset's) flag."""
    rows, _ = random_results(seed, num_runs)
    main = report.main_rows(rows, "lad_span")
    table = table_cells(report.markdown_table(main, None))
    flags = {}
    for name in {r.dataset for r in main}:
        alone = table_cells(report.markdown_table([r for r in main if r.dataset == name], None))
        flags[name] = alone[(name, "held out")] == "yes"
        assert table[(name, "held out")] == alone[(name, "held out")], name
    variants = {report._variant(r) for r in main}
    for label, keep in (("**mean (training labs)**", False), ("**mean (held-out labs)**", True)):
        for variant in variants:
            values = [r.l1 for r in main if report._variant(r) == variant and flags[r.dataset] == keep]
            assert table[(label, variant)] == (f"{np.mean(values):.4f}" if values else ""), (label, variant)
    lines = report.fit_ablation_table(rows).splitlines()
    several = len({r.run for r in rows if r.fit != "none"}) > 1
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip()[1:-1].split("|")]
        run, calibration, fit = (cells[0], cells[1], cells[2]) if several else ("", cells[0], cells[1])
        group = [r for r in rows if r.fit == fit and r.calibration == calibration and (not several or r.run == run)]
        held = {r.dataset: flags.get(r.dataset, r.held_out) for r in group}
        parts = (
            [r.l1 for r in group if not held[r.dataset]],
            [r.l1 for r in group if held[r.dataset] and "mirror" not in r.dataset],
            [r.l1 for r in group if "mirror" in r.dataset],
        )
        assert cells[-3:] == [f"{np.mean(v):.4f}" if v else "" for v in parts], line


class FakeOpenVLA:
    """A converted OpenVLA as openvla_rows sees it: image size, the checkpoint's statistics per dataset, and
    normalised actions that are a fixed function of each frame's pixels and instruction alone."""

    def __init__(self, statistics: dict[str, dict], rng: np.random.Generator):
        self.model = SimpleNamespace(image_size=2)
        self.info = SimpleNamespace(statistics={name: {"action": s} for name, s in statistics.items()})
        self.weights = rng.normal(0, 1, (4, D_A))

    def normalized_actions(self, images: np.ndarray, instructions: list[str], pad_to: int | None = None):
        assert pad_to is None or len(images) <= pad_to
        pixels = np.asarray(images).reshape(len(images), -1, 3).mean(axis=1) / 255.0
        length = np.array([[len(i) / 40.0] for i in instructions])
        out = np.tanh(np.concatenate([pixels, length], axis=1) @ self.weights).astype(np.float32)
        out[:, 6] = (out[:, 6] + 1) / 2  # the gripper as trained, in [0, 1]
        return out


@EXAMPLES
@given(
    seed=st.integers(0, 2**16),
    num_datasets=st.integers(2, 4),
    normalize=st.booleans(),
    batch_size=st.integers(2, 5),
)
def test_each_datasets_openvla_row_uses_that_datasets_own_statistics(
    seed: int, num_datasets: int, normalize: bool, batch_size: int
) -> None:
    """OpenVLA's L1 rows of 2-4 datasets whose action statistics differ (some in the checkpoint with statistics
    that differ again, some unseen): each dataset's row equals its row from a checkpoint that holds only that
    dataset's statistics (or none, for an unseen one) and the hand value: the mean |a - y| of its scored val
    frames predicted one by one, un-normalised with the checkpoint's statistics of that dataset (its own when
    the checkpoint has none) and, with normalised actions, normalised with its own like the targets y. False if
    a dataset's actions were (un-)normalised with another dataset's (the first's) statistics, or a batch's
    rows were mixed up."""
    rng = np.random.default_rng(seed)
    datasets = [make_dataset(rng, f"lab_{i}", bool(i % 2)) for i in range(num_datasets)]
    checkpoint = {d.name: random_statistics(rng, D_A) for d in datasets if rng.random() < 0.6}
    run = make_run(rng, "mos_vla", datasets, normalize=normalize)
    policy = FakeOpenVLA(checkpoint, rng)
    by_name = {d.name: d for d in datasets}

    def split_index(config, name, split):
        part = by_name[name].val if split == "val" else by_name[name].train
        return part.lengths.copy(), list(part.instructions)

    def load_frames(config, name, split, frames=None, statistics=None, lengths=None):
        return frame_set(by_name[name], split, frames, bool(config.data.normalize_actions))

    def statistics_for(config, names):
        return {n: {"action": by_name[n].statistics} for n in names}

    def rows(policy: FakeOpenVLA) -> dict[str, float]:
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(openvla_rows, "split_index", split_index)
            patch.setattr(openvla_rows, "load_frames", load_frames)
            patch.setattr(openvla_rows, "dataset_statistics_for", statistics_for)
            return {
                d.name: openvla_rows.openvla_row(policy, run.config, d.name, d.held_out, batch_size).l1
                for d in datasets
            }

    together = rows(policy)
    for data in datasets:
        own_checkpoint = {n: s for n, s in checkpoint.items() if n == data.name}
        alone = FakeOpenVLA(own_checkpoint, rng)
        alone.weights = policy.weights
        assert together[data.name] == pytest.approx(rows(alone)[data.name], rel=1e-6), data.name
        val = frame_set(data, "val", None, False)
        scored = scored_val_frames(len(val), run.config.eval.max_val_samples, run.config.seed)
        instructions = [val.instructions[p] for p in val.prompt_ids[scored]]
        predicted = np.concatenate(
            [policy.normalized_actions(val.images[i : i + 1], instructions[j : j + 1]) for j, i in enumerate(scored)]
        )
        unnorm = checkpoint.get(data.name, data.statistics)
        raw = np.where(
            MASK, 0.5 * (predicted + 1) * (np.asarray(unnorm["q99"]) - unnorm["q01"]) + unnorm["q01"], predicted
        )
        targets = val.actions[scored]
        if normalize:
            raw = np.asarray(normalize_bounds_q99(raw, data.statistics, MASK))
            targets = np.asarray(normalize_bounds_q99(targets, data.statistics, MASK))
        raw[:, 6] = np.clip(raw[:, 6], 0.0, 1.0)
        assert together[data.name] == pytest.approx(float(np.mean(np.abs(raw - targets))), rel=1e-5), data.name
