# Two commands on a fresh machine:
#   make run    set up .venv, generate the default dataset, train MoS-VLA and the baseline, evaluate both
#   make test   set up .venv, lint (ruff check, ruff format, pyright), run the test suite (make test-fast: the
#               inner-loop tier)
#   make table1 set up .venv with robosuite, write its datasets, train both methods, and act in robosuite: the
#               paper's Table 1 (runs/table1/table1.md)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
CONFIG ?= configs/tiny.py
RUNS ?= runs/tiny
export TF_CPP_MIN_LOG_LEVEL := 2
export PYTHONUNBUFFERED := 1

SEEDS ?= 0 1 2
# the tested versions of every package (README, "Versions"); `make constraints` refreshes it
CONSTRAINTS := constraints.txt
PIP := $(PY) -m pip install --quiet -c $(CONSTRAINTS)
# robosuite itself, installed with --no-deps (see venv-sim)
ROBOSUITE := robosuite==1.5.2

.PHONY: run test test-fast venv venv-test venv-sim data train eval lint clean seeds table1 table1-seeds constraints

# make run needs the package's own dependencies only; make test adds the [test] extras (the PyTorch references
# of the parity tests, pytest, ruff, the notebook runner), which would double the download of a fresh make run
$(VENV)/.installed: pyproject.toml $(CONSTRAINTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
	$(PIP) -e . 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -c "import mosvla_jax, jax, flax, tensorflow_datasets, cvxpy"
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	$(PIP) -e '.[test]' 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -c "import pytest, hypothesis; import tests.parity.torch_setup"  # timm needs the torchvision workaround there
	touch $@

# robosuite (the sim extra): its dependencies from the extra, robosuite itself without its numpy < 2 pin of mink
$(VENV)/.installed-sim: $(VENV)/.installed
	$(PIP) -e '.[sim]' 2>&1 | grep -v "^WARNING: Location" || true
	$(PIP) --no-deps $(ROBOSUITE) 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -c "from mosvla_jax.sim.robosuite.install import import_robosuite; import_robosuite()"
	touch $@

venv: $(VENV)/.installed

venv-test: $(VENV)/.installed-test

venv-sim: $(VENV)/.installed-sim

data: venv
	$(PY) -m mosvla_jax.data.world.generate --config $(CONFIG)

train: data
	$(PY) train.py --config $(CONFIG):mos_vla --config.workdir=$(RUNS)/mos_vla
	$(PY) train.py --config $(CONFIG):baseline --config.workdir=$(RUNS)/baseline

eval: venv
	$(PY) eval.py --workdirs $(RUNS)/mos_vla,$(RUNS)/baseline --calibration both --closed_loop --output_dir $(RUNS)/eval

run: train eval

# the make-run table for several training seeds (benchmarks/README.md); runs/seeds/<seed>/{mos_vla,baseline,eval}
seeds: data
	for seed in $(SEEDS); do \
	  $(PY) train.py --config $(CONFIG):mos_vla --config.seed=$$seed --config.workdir=runs/seeds/$$seed/mos_vla && \
	  $(PY) train.py --config $(CONFIG):baseline --config.seed=$$seed --config.workdir=runs/seeds/$$seed/baseline && \
	  $(PY) eval.py --workdirs runs/seeds/$$seed/mos_vla,runs/seeds/$$seed/baseline --calibration both \
	    --closed_loop --output_dir runs/seeds/$$seed/eval || exit 1; \
	done

# the paper's Table 1 in robosuite (configs/robosuite.py): datasets, both methods, the closed loop; runs/table1/
TABLE1_CONFIG ?= configs/robosuite.py
TABLE1 ?= runs/table1

table1: venv-sim
	$(PY) -m mosvla_jax.sim.robosuite.generate --config $(TABLE1_CONFIG)
	$(PY) train.py --config $(TABLE1_CONFIG):mos_vla --config.workdir=$(TABLE1)/mos_vla
	$(PY) train.py --config $(TABLE1_CONFIG):baseline --config.workdir=$(TABLE1)/baseline
	$(PY) eval.py --workdirs $(TABLE1)/mos_vla,$(TABLE1)/baseline --calibration both --closed_loop --output_dir $(TABLE1)

# Table 1 over several training seeds (benchmarks/README.md, "Table 1 in robosuite"): runs/table1_seeds/<seed>/
table1-seeds: venv-sim
	$(PY) -m mosvla_jax.sim.robosuite.generate --config $(TABLE1_CONFIG)
	for seed in $(SEEDS); do \
	  $(PY) train.py --config $(TABLE1_CONFIG):mos_vla --config.seed=$$seed --config.workdir=runs/table1_seeds/$$seed/mos_vla && \
	  $(PY) train.py --config $(TABLE1_CONFIG):baseline --config.seed=$$seed --config.workdir=runs/table1_seeds/$$seed/baseline && \
	  $(PY) eval.py --workdirs runs/table1_seeds/$$seed/mos_vla,runs/table1_seeds/$$seed/baseline --calibration both \
	    --closed_loop --output_dir runs/table1_seeds/$$seed || exit 1; \
	done

lint: venv-test venv-sim
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/pyright -p .  # this folder's pyproject.toml, not a pyrightconfig.json of a folder above

# the suite shared between one worker per core (pytest-xdist); a file stays on one worker, so its module fixtures
# are built once, except the mutants (tests/conftest.py); session fixtures are built once for all workers
TEST_WORKERS ?= auto
PYTEST := $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

test: lint
	$(PYTEST)

# the inner-loop tier (a few of the suite's ~20 minutes on 2 cores): every test not marked `slow` (parity,
# multi-process, kill-and-resume, benchmark, notebook, mutation and long training tests), which make test runs
test-fast: lint
	$(PYTEST) -m "not slow"

# refresh constraints.txt: every extra installed from pyproject's ranges alone into a scratch venv, then frozen
# (local version labels such as torch's +cpu dropped, so the same pins serve any index); run `make test` after it
constraints:
	rm -rf .venv-constraints
	$(PYTHON) -m venv .venv-constraints
	.venv-constraints/bin/python -m pip install --quiet --upgrade pip
	.venv-constraints/bin/python -m pip install --quiet -e '.[test,sim]'
	.venv-constraints/bin/python -m pip install --quiet --no-deps $(ROBOSUITE)
	{ echo "# The tested versions (make constraints; README, \"Versions\"). pyproject.toml keeps the ranges."; \
	  .venv-constraints/bin/python -m pip freeze --exclude-editable | sed 's/+[a-z0-9.]*$$//'; } > $(CONSTRAINTS)
	rm -rf .venv-constraints

clean:
	rm -rf $(RUNS) data/generated $(TABLE1) data/robosuite
