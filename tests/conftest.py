"""Shared fixtures: a small generated dataset and two short trained runs (MoS-VLA and the baseline)."""

from __future__ import annotations

import atexit
import fcntl
import json
import os
import shutil
import tempfile

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# One XLA compilation cache for the session, shared with the subprocesses the tests start (they inherit the
# environment): the same tiny programs are compiled by many runs (a restarted training, every multi-host worker,
# each train() of a fixture), and a cache hit skips XLA's compile. Keyed by the program, so it cannot change a
# result; removed at exit.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="mosvla_jax_xla_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import pytest
from hypothesis import Phase, settings
from ml_collections import ConfigDict

from configs.tiny import get_config

# The mutation check (tests/test_mutations.py) only needs to know that a test fails on its mutant, not the
# smallest failing example: shrinking a failing property test's example took minutes per mutant.
settings.register_profile("mutation_check", phases=[Phase.explicit, Phase.reuse, Phase.generate])

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def pytest_configure(config) -> None:
    """With MOSVLA_SUITE_TIMING set, record where the suite's time goes (tests/suite_timing.py)."""
    from tests import suite_timing

    suite_timing.pytest_configure(config)


def small_config(method: str, data_dir: Path, workdir: Path) -> ConfigDict:
    """configs/tiny.py shrunk for tests: fewer episodes, short training, small buffers."""
    config = get_config(method)
    config.data.data_dir = str(data_dir)
    config.data.generator.train_episodes = 16
    config.data.generator.val_episodes = 9  # every task has val episodes (scoring a demo needs its task's)
    # The world before the wrist camera's perspective and the demonstrations' noise (both tested in
    # tests/data/test_scene.py): in it 80 steps of the paper's recipe already rank MoS-VLA ahead of the baseline on
    # the in-span held-out labs, as test_eval asks; with either (measured on heldout_rot45, 128 samples against the
    # baseline: 0.163 / 0.166 with the perspective, 0.159 / 0.163 with the noise) the ranking needs longer runs than
    # a test affords. make run measures it on the default world (benchmarks/README.md, "Fifth round").
    config.data.generator.camera_height = 0.0
    config.data.generator.execution_noise = 0.0
    config.workdir = str(workdir)
    config.train.steps = 80
    config.train.batch_size = 32
    config.train.log_every = 20
    # The paper's recipe (L1 from the first step, Gram weight 1e-2): 80 steps are shorter than the default L2
    # warm-up, and with the defaults' Gram 1e-4 the L1 of so short a run falls by less than the 5% that
    # test_loss_goes_down_and_is_logged asks (measured). The warm-up has its own tests (test_loss_terms.py).
    config.train.l2_warmup_steps = 0
    config.train.l2_blend_steps = 0
    config.calibration.every = 16
    config.calibration.one_hot_warmup_steps = 0  # the paper's schedule; the warm-up has test_warmup_tables.py
    # the paper's fits (every dataset's fixed buffer at each fit); the cheaper schemes have their own tests
    # (tests/training/test_recent_training.py, test_calibration_schemes.py, test_multihost.py)
    config.calibration.samples, config.calibration.stagger = "buffers", 1
    config.train.gram_weight = 1e-2 if method == "mos_vla" else 0.0
    config.train.checkpoint_every = 40
    config.calibration.buffer_size = 128
    config.calibration.forward_batch = 128
    config.eval.sample_counts = (16, 128)
    config.eval.demo_counts = (1, 2)
    config.eval.draws = 4
    config.eval.sample_draws = 2
    config.eval.closed_loop_episodes = 4
    config.eval.closed_loop_max_steps = 30
    config.eval.max_val_samples = 256
    config.eval.batch_size = 128
    return config


def built_once(request, tmp_path_factory, name: str, build: Callable[[Path], None]) -> Path:
    """A folder `name` that `build(folder)` fills once per test run: under pytest-xdist the first worker to ask
    builds it and the others wait for it (a file lock in the run's shared temp folder), so a session fixture
    costs one build, not one per worker. Returns the folder."""
    if not hasattr(request.config, "workerinput"):  # one process (also a pytest run started by a test)
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    shared = tmp_path_factory.getbasetemp().parent  # this run's folder, above every worker's own
    folder, done = shared / name, shared / f"{name}.done"
    with (shared / f"{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)  # what a worker that failed half-way left
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


# Set by tests/test_mutations.py for a mutant that cannot change what these fixtures build (its module lies outside
# the generator's or the training's imports): the outer run's generated labs, and {method: folder} of its runs.
REUSE_DATA_DIR, REUSE_TRAINED_RUNS = "MOSVLA_TEST_REUSE_DATA_DIR", "MOSVLA_TEST_REUSE_TRAINED_RUNS"


@pytest.fixture(scope="session")
def data_dir(request, tmp_path_factory) -> Path:
    """The default labs generated once per test run (small split sizes)."""
    from mosvla_jax.data.world.generate import generate_default_dataset

    if os.environ.get(REUSE_DATA_DIR):
        return Path(os.environ[REUSE_DATA_DIR])
    return built_once(
        request,
        tmp_path_factory,
        "generated",
        lambda root: generate_default_dataset(small_config("mos_vla", root, root).data),
    )


METHODS = ("mos_vla", "baseline")


class TrainedRuns(Mapping[str, dict]):
    """{"mos_vla": summary, "baseline": summary} (see training.loop.train), each summary with its "config" added;
    a run is trained (once per test run, see `built_once`) when it is first looked up, so a test that needs only
    MoS-VLA (a mutant's, or the fast tier's) does not wait for the baseline, and two workers that need both
    train one each."""

    def __init__(self, train_once: Callable[[str], dict]) -> None:
        self._train_once = train_once
        self._runs: dict[str, dict] = {}

    def __getitem__(self, method: str) -> dict:
        if method not in METHODS:
            raise KeyError(method)
        if method not in self._runs:
            self._runs[method] = self._train_once(method)
        return self._runs[method]

    def __iter__(self) -> Iterator[str]:
        return iter(METHODS)

    def __len__(self) -> int:
        return len(METHODS)


@pytest.fixture(scope="session")
def trained_runs(request, data_dir, tmp_path_factory) -> TrainedRuns:
    """Short training runs of both methods (small_config), each trained once per test run when first used."""

    def train_once(method: str) -> dict:
        from mosvla_jax.training.loop import train

        def build(root: Path) -> None:
            summary = train(small_config(method, data_dir, root / "run").copy_and_resolve_references())
            (root / "summary.json").write_text(json.dumps(summary, default=float))

        reused = json.loads(os.environ.get(REUSE_TRAINED_RUNS) or "{}")
        root = (
            Path(reused[method])
            if method in reused
            else built_once(request, tmp_path_factory, f"trained_{method}", build)
        )
        summary, run = json.loads((root / "summary.json").read_text()), root / "run"
        # the summary names the folder the run was trained in; a reused copy answers for its own
        trained_in = summary["workdir"]
        summary |= {key: summary[key].replace(trained_in, str(run), 1) for key in ("workdir", "checkpoint_dir")}
        return {"config": small_config(method, data_dir, run), **summary}

    return TrainedRuns(train_once)


# test files whose tests share nothing built per module, so that pytest-xdist may spread them over the workers
SPREAD_FILES = ("tests/test_mutations.py",)


def pytest_collection_modifyitems(config, items) -> None:
    """Under pytest-xdist (`--dist loadgroup`, as make test runs it) each test file is one group, kept on one
    worker so that its module fixtures are built once; the files of SPREAD_FILES (the mutation check's mutants,
    each in its own subprocess) are spread over the workers test by test."""
    for item in items:
        path = item.nodeid.split("::")[0]
        if path not in SPREAD_FILES:
            item.add_marker(pytest.mark.xdist_group(path))
