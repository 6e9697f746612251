# Two commands on a fresh machine:
#   make run    set up .venv, generate the default dataset, train MoS-VLA and the baseline, evaluate both
#   make test   set up .venv, lint (ruff check, ruff format, pyright), run the test suite (make test-fast: the
#               inner-loop tier)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
CONFIG ?= configs/tiny.py
RUNS ?= runs/tiny
export TF_CPP_MIN_LOG_LEVEL := 2
export PYTHONUNBUFFERED := 1

SEEDS ?= 0 1 2

.PHONY: run test test-fast venv venv-test data train eval lint clean seeds

# make run needs the package's own dependencies only; make test adds the [test] extras (the PyTorch references
# of the parity tests, pytest, ruff, the notebook runner), which would double the download of a fresh make run
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -m pip install --quiet -e . 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -c "import mosvla_jax, jax, flax, tensorflow_datasets, cvxpy"
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	$(PY) -m pip install --quiet -e '.[test]' 2>&1 | grep -v "^WARNING: Location" || true
	$(PY) -c "import pytest, hypothesis; import tests.parity.torch_setup"  # timm needs the torchvision workaround there
	touch $@

venv: $(VENV)/.installed

venv-test: $(VENV)/.installed-test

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

lint: venv-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/pyright -p .  # this folder's pyproject.toml, not a pyrightconfig.json of a folder above

test: lint
	$(PY) -m pytest -q

# the inner-loop tier (a few of the suite's ~20 minutes on 2 cores): every test not marked `slow` (parity,
# multi-process, kill-and-resume, benchmark, notebook, mutation and long training tests), which make test runs
test-fast: lint
	$(PY) -m pytest -q -m "not slow"

clean:
	rm -rf $(RUNS) data/generated
