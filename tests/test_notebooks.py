"""The notebooks execute on the short trained runs (tests/conftest.py) and compute what they claim: the toy's
basis keeps contexts apart where one network merges them, every (lab, task) gets its coefficients, and the policy
API adapts and acts in closed loop. Their committed outputs come from the make-run model."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

pytestmark = pytest.mark.slow  # executes the notebooks

FOLDER = Path(__file__).resolve().parents[1] / "notebooks"


def execute(name: str, monkeypatch, env: dict[str, str]) -> tuple[str, int]:
    """Run notebooks/<name> with `env` set; returns its text outputs joined and the number of images it shows."""
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    notebook = nbformat.read(FOLDER / name, as_version=4)
    NotebookClient(
        notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(FOLDER)}}
    ).execute()
    outputs = [o for cell in notebook.cells for o in cell.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs)
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    return text, images


def run_env(trained_runs) -> dict[str, str]:
    return {
        "MOSVLA_WORKDIR": str(trained_runs["mos_vla"]["workdir"]),
        "MOSVLA_BASELINE": str(trained_runs["baseline"]["workdir"]),
    }


def test_all_notebooks_are_tested():
    assert sorted(p.name for p in FOLDER.glob("*.ipynb")) == [
        "growing_the_skill_space.ipynb",
        "mixed_context_overfitting.ipynb",
        "one_shot_adaptation.ipynb",
        "skill_space.ipynb",
    ]


def test_mixed_context_overfitting(monkeypatch):
    text, images = execute("mixed_context_overfitting.ipynb", monkeypatch, {})
    errors = re.findall(
        r"context [AB] on \[-1, 1\]: mean \|error\| one network ([0-9.]+), learned basis ([0-9.]+)", text
    )
    assert len(errors) == 2, text[-2000:]
    for single, basis in errors:
        assert float(single) > 0.3  # the single network answers |x| on the other context's half
        assert float(basis) < 0.05
    residuals = dict(re.findall(r"([CD]) \(.*?\): calibrated basis .*?relative residual ([0-9.]+)", text))
    assert float(residuals["C"]) < 0.05 < float(residuals["D"]), text[-2000:]
    assert images == 2


def test_skill_space(trained_runs, monkeypatch):
    text, images = execute("skill_space.ipynb", monkeypatch, {**run_env(trained_runs), "MOSVLA_DEMOS": "2"})
    counts = re.search(r"demos: (\d+) \((\d+) labs x (\d+) tasks x up to 2\)", text)
    assert counts, text[-2000:]
    demos, labs, tasks = map(int, counts.groups())
    assert labs == len(trained_runs["mos_vla"]["config"].data.datasets)
    assert tasks == 3
    assert labs * tasks <= demos <= 2 * labs * tasks
    shares = re.findall(r"nearest neighbour from the same (lab|task): (\d+)% \(chance (\d+)%\)", text)
    assert [s[0] for s in shares] == ["lab", "task"]
    assert all(0 <= int(same) <= 100 and 0 < int(chance) < 100 for _, same, chance in shares)
    assert len(re.findall(r"^heldout_\w+: nearest training labs", text, re.M)) == 3
    assert images == 1


def test_one_shot_adaptation(trained_runs, monkeypatch):
    text, images = execute("one_shot_adaptation.ipynb", monkeypatch, {**run_env(trained_runs), "MOSVLA_EPISODES": "4"})
    scores = [float(v) for v in re.findall(r"val L1 = ([0-9.]+)", text)]
    assert len(scores) == 2, text[-2000:]  # the adapted policy and the baseline
    assert all(0.0 < v < 2.0 for v in scores)
    success = dict(re.findall(r"^(expert|baseline|MoS-VLA one-shot)\s+success (\d+)%", text, re.M))
    assert set(success) == {"expert", "baseline", "MoS-VLA one-shot"}, text[-2000:]
    assert int(success["expert"]) >= 80
    assert re.search(r"saved to a \d{3}-byte file", text)
    assert images == 2  # the action comparison and the filmstrip


def test_growing_the_skill_space(trained_runs, monkeypatch):
    text, images = execute(
        "growing_the_skill_space.ipynb", monkeypatch, {**run_env(trained_runs), "MOSVLA_EPISODES": "2"}
    )
    labs = len([d for d in trained_runs["mos_vla"]["config"].data.datasets.values() if not d.held_out])
    assert f"old skills bit-identical: {labs}/{labs}" in text, text[-2000:]
    assert re.search(r"grown from 8 demonstrations in \d+ s: k=16 \+ m=1", text), text[-2000:]
    assert "same model True" in text
    assert re.search(r"the 8 demonstrations together \(\d+ frames\): unexplained share [0-9.]+", text), text[-2000:]
    rates = re.findall(r"(before|after) (\d+)% \(pick up \d+%, touch \d+%, move above \d+%\)", text)
    assert len(rates) == 4, text[-2000:]
    assert images == 1
    shutil.rmtree(Path(trained_runs["mos_vla"]["workdir"]).parent / "grown_mirror_notebook", ignore_errors=True)
