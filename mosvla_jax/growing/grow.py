"""Growing a MoS-VLA's skill space: m new basis functions for settings outside the learned span, trained on a few
demonstrations while the trunk and the k old functions stay frozen (parameter isolation), so that every old
skill is the same policy as before (zero coefficients on the new functions) and adaptation stays a fit.

    grown = policy.grow(demos, "runs/tiny/mos_vla_grown")          # demos: [Demonstration(...), ...]
    skill = grown.adapt(images=..., instruction=..., actions=...)  # one demonstration, as before

The demonstrations' frames are forwarded through the frozen trunk once (with `augment_copies` augmented copies
of each frame); the new head then trains on those cached features (growing/new_head.py). Each new setting's
row of the grown coefficient table is the L1 fit over all k + m functions to its demonstrations.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from flax import nnx

from mosvla_jax.data.pipeline.frames import resize_images
from mosvla_jax.data.pipeline.statistics import action_statistics, normalize_bounds_q99
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.growing.demonstrations import (
    Demonstration,
    check_demonstrations,
    demonstrations_fingerprint,
    settings_of,
    with_augmented_copies,
)
from mosvla_jax.growing.forward import bind_features_fn
from mosvla_jax.growing.grown_run import Growth, grown_model_id, grown_trained_run, save_grown_run
from mosvla_jax.growing.new_head import GrowSettings, make_new_head, train_new_head
from mosvla_jax.policy.skill import check_coefficients, statistics_record
from mosvla_jax.skills.fits import fit_alpha

if TYPE_CHECKING:
    from mosvla_jax.policy.policy import MoSVLAPolicy


def grow_policy(
    policy: MoSVLAPolicy,
    demos: list[Demonstration],
    folder: str | Path,
    settings: GrowSettings | None = None,
    progress: bool = True,
) -> MoSVLAPolicy:
    """Grow `policy` by `settings.new_basis` functions from `demos` and save the grown run to `folder`.

    Args:
      policy: a MoS-VLA policy that was not grown before; demos: demonstrations of one or more new settings
        (their names must not be training datasets of the policy); folder: a new folder for the grown run;
      settings: how to grow (GrowSettings; default GrowSettings()).
    Returns:
      The grown MoSVLAPolicy: k + m functions, datasets = the policy's and then the new settings (each with its
      coefficient row, so `act(..., "<setting>")` acts in it), loadable from `folder` with MoSVLAPolicy.load.
    Raises:
      InvalidInputError for a baseline or already grown policy, bad demonstrations, a setting name that is a
      training dataset, bad settings, or a folder that exists.
    """
    from mosvla_jax.policy.policy import MoSVLAPolicy

    settings = settings or GrowSettings()
    if policy.method != "mos_vla":
        raise InvalidInputError("only a MoS-VLA run has a skill space to grow; this is a baseline run")
    if policy.run.parent_num_basis:
        raise InvalidInputError(
            "this policy was grown already; grow its parent once with the demonstrations of every new setting"
        )
    if policy.run.model_parts is None:
        raise InvalidInputError("this policy holds no model parameters; load it with MoSVLAPolicy.load")
    if Path(folder).exists():
        raise InvalidInputError(f"{str(folder)!r} exists already; grow into a new folder (or delete that one first)")
    parent_folder = _parent_folder(policy)
    demos = check_demonstrations(demos, policy.action_dim)
    names = settings_of(demos)
    clash = sorted(set(names) & set(policy.datasets))
    if clash:
        raise InvalidInputError(
            f"setting(s) {clash} are training datasets of this model, whose skills it has; name the new settings apart"
        )
    settings.check(len(names))
    start = time.perf_counter()

    statistics = {name: _setting_statistics(policy, demos, name) for name in names}
    pixels = np.concatenate([resize_images(d.images, policy.image_size) for d in demos])
    instructions = [d.instruction for d in demos for _ in range(len(d.images))]
    setting_ids = np.concatenate([np.full(len(d.images), names.index(d.setting), np.int32) for d in demos])
    targets = np.concatenate([_targets(d.actions, statistics[d.setting]) for d in demos])
    pixels = with_augmented_copies(pixels, settings.augment_copies, np.random.default_rng([settings.seed, 17]))
    repeat = settings.augment_copies + 1
    assert policy.run.model_parts is not None
    features, parent_basis = policy.batched_forward(
        bind_features_fn(*policy.run.model_parts), pixels, instructions * repeat
    )

    model, _ = nnx.merge(*policy.run.model_parts)
    head = make_new_head(model.head, policy.config.model.head, settings, dtype=str(policy.config.model.dtype))
    history = train_new_head(
        head, features, parent_basis, np.tile(targets, (repeat, 1)), np.tile(setting_ids, repeat), len(names),
        settings, progress,
    )  # fmt: skip

    frames = len(targets)  # the demonstrations' own frames come first
    new = head(features[:frames], parent_basis[:frames])
    basis = np.concatenate([parent_basis[:frames], np.asarray(new, np.float32)], axis=1)
    table = np.pad(policy.coefficients, ((0, 0), (0, settings.new_basis)))
    rows = []
    for index, name in enumerate(names):
        mine = setting_ids == index
        alpha, _ = fit_alpha(
            basis[mine], targets[mine], np.ones(int(mine.sum()), bool), "lad", table, 0.0,
            str(policy.config.calibration.solver),
        )  # fmt: skip
        rows.append(check_coefficients(alpha, f"the fit of setting {name!r}"))
    growth = Growth(
        parent=str(parent_folder),
        parent_model_id=policy.model_id,
        parent_step=int(policy.run.step),
        parent_num_basis=policy.num_basis,
        new_basis=settings.new_basis,
        settings=names,
        coefficients=np.stack(rows),
        statistics={name: stats for name, stats in statistics.items() if stats is not None},
        demonstrations={
            "fingerprint": demonstrations_fingerprint(demos),
            "count": len(demos),
            "frames": frames,
            "per_setting": {name: sum(d.setting == name for d in demos) for name in names},
        },
        grow=settings.to_json(),
        seconds=time.perf_counter() - start,
        history=history,
    )
    saved = save_grown_run(folder, growth, head)
    run = grown_trained_run(policy.run, growth, head, grown_model_id(policy.model_id, saved), saved)
    return MoSVLAPolicy(run, policy.encoder, policy.forward_batch, policy.poor_fit_residual)


def _setting_statistics(policy: MoSVLAPolicy, demos: list[Demonstration], name: str) -> dict[str, Any] | None:
    """A new setting's action statistics (record format) from its demonstrations, where the model normalises."""
    if not policy.normalizes:
        return None
    actions = np.concatenate([d.actions for d in demos if d.setting == name])
    count = sum(d.setting == name for d in demos)
    return statistics_record(action_statistics(actions, count))


def _targets(actions: np.ndarray, statistics: dict[str, Any] | None) -> np.ndarray:
    if statistics is None:
        return np.asarray(actions, np.float32)
    return np.asarray(normalize_bounds_q99(actions, statistics, np.asarray(statistics["mask"], bool)), np.float32)


def _parent_folder(policy: MoSVLAPolicy) -> Path:
    workdir = policy.run.workdir
    if not workdir:
        raise InvalidInputError("this policy was not loaded from a run folder; load it with MoSVLAPolicy.load")
    return Path(workdir).absolute()
