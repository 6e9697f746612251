"""robosuite as a dataset source and a closed-loop evaluator: the experts, the datasets through the pipeline,
a short training on them and closed-loop episodes through the policy (skipped without the sim extra)."""

from __future__ import annotations

import numpy as np
import pytest

from mosvla_jax.sim.robosuite.settings import default_settings
from tests.sim.conftest import require_robosuite, small_robosuite_config

pytestmark = pytest.mark.slow  # robosuite scenes, its datasets and a short training in it (~2.5 min): make test runs it


@pytest.fixture(scope="module")
def scenes():
    require_robosuite()
    from mosvla_jax.sim.robosuite.scenes import TaskScene

    made = {name: TaskScene(name, 64) for name in ("lift", "door")}
    yield made
    for scene in made.values():
        scene.close()


@pytest.mark.parametrize("task_name", ["lift", "door"])
def test_the_expert_succeeds_by_robosuites_own_check_in_a_turned_setting(scenes, task_name) -> None:
    from configs.robosuite import get_config
    from mosvla_jax.sim.robosuite.episodes import run_expert
    from mosvla_jax.sim.robosuite.scenes import sample_look

    generator = get_config().data.generator
    lab = default_settings()["rs_rot090_g10_inv"]
    for seed in range(3):
        rng = np.random.default_rng([seed, 99])
        run = run_expert(scenes[task_name], lab, rng, sample_look(rng, lab, generator), execution_noise=0.15)
        assert run.success, (task_name, seed)
        assert scenes[task_name].success()  # robosuite's _check_success() holds in the final state
        steps = len(run.episode.actions)
        assert 10 <= steps <= scenes[task_name].task.max_steps
        assert run.episode.images.shape == (steps, 64, 64, 3)
        assert run.episode.images.dtype == np.uint8
        # the labels are in the setting's convention: turned 90 degrees, sideways shows up in reported x
        assert np.abs(run.episode.actions[:, 0]).max() > 0.3


def test_the_front_camera_sees_the_task_move(scenes) -> None:
    from mosvla_jax.sim.robosuite.experts import make_expert
    from mosvla_jax.sim.robosuite.scenes import Look

    scene = scenes["lift"]
    scene.reset(np.random.default_rng(0), Look(np.ones(3), np.zeros(3)))
    first = scene.image()
    expert = make_expert("lift")
    for _ in range(12):
        scene.step(expert.act(scene))
    moved = scene.image()
    assert first.std() > 10  # not a blank frame
    assert np.abs(moved.astype(int) - first.astype(int)).mean() > 1.0  # the arm moved in view
    scene.reset(np.random.default_rng(0), Look(np.array([0.5, 1.0, 1.0]), np.zeros(3)))
    tinted = scene.image()
    assert tinted[..., 0].mean() < 0.6 * first[..., 0].mean() + 1  # the episode's tint reaches the frame


def test_the_datasets_round_trip_through_the_pipeline(robosuite_data, tmp_path) -> None:
    from mosvla_jax.data.loading import load_split
    from mosvla_jax.data.rlds import open_builder, read_episodes
    from mosvla_jax.sim.robosuite.episodes import run_expert
    from mosvla_jax.sim.robosuite.generate import episode_rng, generate_robosuite_datasets
    from mosvla_jax.sim.robosuite.scenes import TaskScene, sample_look, scene_camera

    config = small_robosuite_config("mos_vla", robosuite_data, tmp_path)
    name = "rs_rot090_g10_inv"
    lab, generator = config.data.datasets[name], config.data.generator
    stored = read_episodes(open_builder(robosuite_data, name), "train")
    assert len(stored) == generator.train_episodes
    # episode 0 does the first task; the same seed gives the same episode again
    rng = episode_rng(generator, name, "train", 0)
    scene = TaskScene(generator.tasks[0], config.data.image_size, scene_camera(generator, generator.tasks[0]))
    again = run_expert(scene, lab, rng, sample_look(rng, lab, generator), float(generator.execution_noise))
    scene.close()
    np.testing.assert_array_equal(stored[0]["observation"]["image"], again.episode.images)
    np.testing.assert_allclose(stored[0]["action"], again.episode.actions)
    assert stored[0]["language_instruction"][0].decode() == "lift the red block"
    assert stored[1]["language_instruction"][0].decode() == "open the door"
    frames = load_split(config, [name], "val")[0]
    assert len(frames) > 0
    # written once: a second call finds every setting up to date
    assert generate_robosuite_datasets(config.data) == []


@pytest.fixture(scope="module")
def small_run(robosuite_data, tmp_path_factory):
    """A 12-step MoS-VLA run on the small robosuite data: its workdir."""
    from mosvla_jax.training.loop import train

    workdir = tmp_path_factory.mktemp("robosuite_run")
    train(small_robosuite_config("mos_vla", robosuite_data, workdir).copy_and_resolve_references())
    return workdir


def test_a_short_training_adapts_from_one_demonstration_and_acts_in_robosuite(small_run) -> None:
    from mosvla_jax.evaluation.robosuite_closed_loop import robosuite_closed_loop
    from mosvla_jax.policy import MoSVLAPolicy

    mos = MoSVLAPolicy.load(small_run)
    # the run as its own "baseline" too (alpha = 1): the baseline's path through the loop, without a second training
    rows, recorded, fits = robosuite_closed_loop(mos.config, mos, mos, ["heldout_rot45"])
    methods = (("expert", "none"), ("baseline", "none"), ("mos_vla", "one_shot"))
    assert {(r.task, r.method, r.calibration) for r in rows} == {
        (t, m, c) for t in ("lift", "door") for m, c in methods
    }
    assert all(r.episodes == 2 and r.held_out and r.dataset == "heldout_rot45" for r in rows)
    # the expert succeeds in its scenes (each is also the other episode's demonstration); 4 actions are too few
    # for a 12-step policy, whose episodes end at the horizon with every frame recorded
    assert all(r.success_rate == 1.0 for r in rows if r.method == "expert")
    for label in ("baseline", "mos_vla (one_shot)"):
        for result in recorded["heldout_rot45"][label]:
            frames, ok = result.episode(0)
            assert len(frames) == (result.steps_to_success[0] + 1 if ok else 5)
    assert set(fits) == {("heldout_rot45", "lift"), ("heldout_rot45", "door")}
    for fit in fits.values():
        assert fit.relative_residual.shape == (2,)
        assert np.all(np.isfinite(fit.unexplained))


def test_two_scenes_in_one_process_render_as_one_alone(scenes) -> None:
    from mosvla_jax.sim.robosuite.scenes import Look, TaskScene

    look = Look(np.ones(3), np.zeros(3))
    scenes["door"].reset(np.random.default_rng(5), look)
    scenes["lift"].reset(np.random.default_rng(5), look)
    scenes["door"].step(np.array([0, 0, 0, 0, 0, 0, 1.0]))  # the door scene's context was made current last
    scenes["lift"].step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    beside = scenes["lift"].image()
    alone = TaskScene("lift", 64)
    alone.reset(np.random.default_rng(5), look)
    alone.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    np.testing.assert_array_equal(beside, alone.image())
    alone.close()


def test_the_wrist_camera_sees_the_block_grow_as_the_hand_descends() -> None:
    require_robosuite()
    from mosvla_jax.errors import InvalidInputError
    from mosvla_jax.sim.robosuite.experts import make_expert
    from mosvla_jax.sim.robosuite.scenes import Look, TaskScene

    with pytest.raises(InvalidInputError, match="unknown camera 'side'"):
        TaskScene("lift", 32, "side")
    scene = TaskScene("lift", 32, "wrist")
    scene.reset(np.random.default_rng(1), Look(np.ones(3), np.zeros(3)))
    expert = make_expert("lift")

    def red_pixels() -> int:
        image = scene.image().astype(int)
        return int(np.sum((image[..., 0] > 120) & (image[..., 1] < 60)))

    before = red_pixels()
    while expert.phase == "approach":
        scene.step(expert.act(scene))
    assert red_pixels() > 3 * max(before, 1)  # the block fills far more of the view at grasp height
    scene.close()


def test_the_failure_diagnosis_reports_every_episode(small_run, tmp_path) -> None:
    from benchmarks import robosuite_failures

    output = tmp_path / "failures.json"
    result = robosuite_failures.main(
        ["--workdir", str(small_run), "--setting", "heldout_rot45", "--task", "lift", "--episodes", "2",
         "--output", str(output)]
    )  # fmt: skip
    assert [r["episode"] for r in result["episodes"]] == [0, 1]
    for record in result["episodes"]:
        assert 1 <= record["steps"] <= 4  # the small config's horizon
        assert abs(record["final_sideways_m"]) < 0.3
        assert record["first_close"] is None or 0 <= record["first_close"]["step"] < record["steps"]
