"""benchmarks/eval_speed.py on the short trained run: the frames counted are the ones forwarded, the split adds
up, and the streamed lab forwards fewer training frames than the in-memory one."""

from __future__ import annotations

import pytest

from benchmarks.eval_speed import model_config, time_source
from mosvla_jax import MoSVLAPolicy

FIGURES = ("read_s", "forward_s", "fits_s")


@pytest.mark.slow  # it acts through the shared short trained runs (tests/conftest.py)
def test_both_sources_are_timed_on_the_frames_they_forward(trained_runs):
    policy = MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])
    policy.config.eval.sample_counts, policy.config.eval.demo_counts = (16,), (1,)
    stream, memory = (time_source(policy, "heldout_rot45", source) for source in ("stream", "memory"))
    for result in (stream, memory):
        assert result["frames"] == result["train_frames"] + result["val_frames"]
        assert all(result[key] > 0 for key in FIGURES)
        assert result["total_s"] == pytest.approx(sum(result[key] for key in FIGURES))
        assert result["per_1000_frames_s"]["total_s"] == pytest.approx(result["total_s"] * 1000 / result["frames"])
    assert stream["val_frames"] == memory["val_frames"]
    assert stream["train_frames"] < memory["train_frames"]  # only the draws' picks


def test_the_224_px_model_has_openvlas_patch_grid():
    config = model_config("small_224")
    assert config.model.image_size == 224
    assert {config.model.vision.dino.patch_size, config.model.vision.siglip.patch_size} == {14}
