"""robosuite (MuJoCo) as a source of lab datasets and a closed-loop evaluator: the paper's Table 1.

A Panda lifts a block and opens a door, seen by one front camera, moving only sideways and up/down as in the
paper. Each lab setting reports the same expert's actions in its own convention (settings.py); the lab's robot
executes the inverse of it (conventions.py), so only a demonstration tells a policy how to act there. Success
is robosuite's own `_check_success()`.

robosuite is optional (`make venv-sim`, or `pip install -e '.[sim]'` then `pip install --no-deps
robosuite==1.5.2`); `import_robosuite()` raises SimulatorNotInstalledError saying so when it is missing.
"""
