"""benchmarks/seeds_table.py: the issue-11 target numbers of one eval folder, on a hand-written results.csv."""

import csv

import numpy as np
import pytest

from benchmarks.seeds_table import summarise
from mosvla_jax.evaluation.report import COLUMNS

LABS = {"lab_a": False, "lab_b": False, "heldout_rot45": True, "heldout_rot135_inverted": True, "heldout_mirror": True}


def _write(folder, l1, unexplained):
    """results.csv with l1[(dataset, calibration)] for fit lad_prior (and an ablation fit that must be ignored)."""
    with (folder / "results.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        for name, held in LABS.items():
            for calibration in ("one_shot", "samples512"):
                for fit, scale in (("lad_prior", 1.0), ("lad", 5.0)):
                    writer.writerow(
                        dict(
                            dataset=name,
                            held_out=str(held).lower(),
                            method="mos_vla",
                            calibration=calibration,
                            num_calib=1,
                            l1=scale * l1[(name, calibration)],
                            l1_q25=0,
                            l1_q75=0,
                            draws=10,
                            fit=fit,
                            relative_residual=0.3,
                            unexplained=unexplained[(name, calibration)],
                        )
                    )
            writer.writerow(
                dict(
                    dataset=name,
                    held_out=str(held).lower(),
                    method="baseline",
                    calibration="none",
                    num_calib=0,
                    l1=0.2,
                    l1_q25=0,
                    l1_q75=0,
                    draws=1,
                    fit="none",
                    relative_residual="nan",
                    unexplained="nan",
                )
            )


def test_ratios_and_span_diagnostics_of_the_main_fit(tmp_path):
    l1 = {(n, c): (0.1 if c == "one_shot" else 0.05) for n in LABS for c in ("one_shot", "samples512")}
    l1[("heldout_rot45", "one_shot")] = 0.08
    unexplained = {(n, c): 0.5 for n in LABS for c in ("one_shot", "samples512")}
    unexplained[("heldout_mirror", "samples512")] = 0.9
    unexplained[("lab_b", "one_shot")] = 0.7
    _write(tmp_path, l1, unexplained)
    out = summarise(tmp_path, "lad_prior")
    assert out["train_one_shot_over_512"] == pytest.approx(2.0)
    assert out["heldout_rot45_one_shot_over_baseline"] == pytest.approx(0.4)
    assert out["heldout_rot135_inverted_512_over_baseline"] == pytest.approx(0.25)
    assert out["heldout_mirror_unexplained_samples512"] == pytest.approx(0.9)
    assert out["train_unexplained_one_shot_max"] == pytest.approx(0.7)
    assert not any(k.startswith("closed_loop") for k in out)  # no closed_loop.csv in the folder
    assert all(np.isfinite(v) for v in out.values())


def test_another_fit_is_read_from_its_own_rows_and_an_absent_fit_is_refused(tmp_path):
    l1 = {(n, c): (0.1 if c == "one_shot" else 0.05) for n in LABS for c in ("one_shot", "samples512")}
    _write(tmp_path, l1, {(n, c): 0.5 for n in LABS for c in ("one_shot", "samples512")})
    assert summarise(tmp_path, "lad")["heldout_rot45_one_shot_over_baseline"] == pytest.approx(2.5)  # 5 x 0.1 / 0.2
    with pytest.raises(SystemExit, match="no rows of fit 'lad_span'"):
        summarise(tmp_path, "lad_span")
