"""MoSVLAPolicy: a trained run as a robot policy. Load it, adapt it to a new setting from one demonstration, act.

    policy = MoSVLAPolicy.load("runs/tiny/mos_vla")
    skill = policy.adapt(images=demo_images, instruction="pick up the red block", actions=demo_actions)
    skill.save("skills/my_lab.json")                                   # later: policy.load_skill(...)
    actions = policy.act(camera_images, ["pick up the red block"], skill)  # (B, 7) in the robot's units

`adapt` forwards the demonstration through the frozen basis (no gradient) and solves one least-absolute-error
fit for the coefficients (`config.eval.fit`, solver `config.calibration.solver`); `act` combines the basis
outputs with each row's coefficients and un-normalises them where the model was trained on normalised actions.
A baseline run (one head) acts without a skill. Images are uint8 frames at any resolution; they are resized to
the model's as the training data were (data.pipeline.frames.resize_images).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from mosvla_jax.data.batch import Batch
from mosvla_jax.data.frame_set import FrameSet
from mosvla_jax.data.loading import prompt_encoder
from mosvla_jax.data.pipeline.frames import resize_images
from mosvla_jax.data.pipeline.statistics import action_statistics, normalize_bounds_q99, unnormalize_bounds_q99
from mosvla_jax.data.prompts import PromptEncoder
from mosvla_jax.errors import InvalidInputError, NonFiniteActionError, UnknownDatasetError
from mosvla_jax.policy.inputs import check_camera_images, check_demo_actions, check_instruction, check_instructions
from mosvla_jax.policy.skill import Skill, check_action_statistics, check_coefficients, statistics_record
from mosvla_jax.policy.trained_run import TrainedRun, load_trained_run
from mosvla_jax.skills import combine
from mosvla_jax.skills.fits import FITS, fit_alpha, unexplained_share
from mosvla_jax.training.calibration import evaluate_basis
from mosvla_jax.training.config_checks import validate_config

if TYPE_CHECKING:  # growing builds on this module; it is imported where it is used
    from mosvla_jax.growing.demonstrations import Demonstration
    from mosvla_jax.growing.new_head import GrowSettings

SkillLike = Skill | str | None  # a Skill, a training dataset's name (its table row), or None (the baseline)


class PoorFitWarning(UserWarning):
    """A demonstration lies poorly in the model's learned span: its fit leaves much of it unexplained."""


def bucket(count: int, largest: int) -> int:
    """The batch `count` rows are padded to for one forward, at most `largest`: below 32 rows none, then the next
    multiple of 1/16 of count's power of two (50 -> 50, 150 -> 152, 500 -> 512). Padding adds at most 1/16 to a
    forward, and a model compiles at most 16 shapes per doubling of the batch past 32."""
    step = 1 << max(count.bit_length() - 5, 0)
    return min(largest, -(-count // step) * step)


def forward_batches(count: int, largest: int) -> list[tuple[int, int]]:
    """(rows, padded batch) of each forward over `count` rows: full batches of `largest`, then the rest padded to
    its `bucket`."""
    full = [(largest, largest)] * (count // largest)
    rest = count % largest
    return full + ([(rest, bucket(rest, largest))] if rest else [])


@dataclasses.dataclass
class MoSVLAPolicy:
    """A trained run (MoS-VLA or the single-head baseline) with its prompt encoder.

    run: the restored checkpoint (config, basis forward, coefficient table, dataset statistics, model id);
    encoder: the run's prompt tokeniser; forward_batch: the largest batch one forward takes (default
    `config.eval.batch_size`); poor_fit_residual: `adapt` warns (PoorFitWarning) when a demonstration's relative
    residual sum|y - G alpha| / sum|y| exceeds it (well-adapted one-shot fits of the make-run model: 0.15-0.3).
    """

    run: TrainedRun
    encoder: PromptEncoder
    forward_batch: int
    poor_fit_residual: float = 0.5

    @classmethod
    def load(
        cls,
        workdir_or_checkpoint: str | Path,
        *,
        step: int | None = None,
        data_dir: str | None = None,
        tokenizer: str | Path | None = None,
        forward_batch: int | None = None,
        parent: str | Path | None = None,
    ) -> MoSVLAPolicy:
        """Restore a run (its newest checkpoint that restores, or `<workdir>/checkpoints/<step>`), or a grown run
        (a folder written by `grow`; its parent is restored from where it was, or from `parent`).

        Args:
          data_dir / tokenizer: where the run's prompt tokenizer is when it is not where training read it
            (`<data_dir>/tokenizer.model`, or the sentencepiece file `tokenizer`).
        Raises:
          CheckpointNotFoundError / CheckpointError when nothing restores (or a grown run's files changed, or its
            parent is not the model it grew from); DataNotFoundError naming the tokenizer
          path and these two arguments when it is missing; InvalidInputError when the stored config is invalid.
        """
        from mosvla_jax.growing.grown_run import is_grown_run, load_grown_run

        if is_grown_run(workdir_or_checkpoint):
            if step is not None:
                raise InvalidInputError("a grown run has one state; load it without step=")
            run = load_grown_run(workdir_or_checkpoint, parent=parent, data_dir=data_dir)
        else:
            run = load_trained_run(workdir_or_checkpoint, step=step, data_dir=data_dir)
        validate_config(run.config)
        if tokenizer is not None:
            run.config.data.tokenizer = str(tokenizer)
        batch = int(forward_batch or run.config.eval.batch_size)
        if batch < 1:
            raise InvalidInputError(f"forward_batch must be positive, got {batch}")
        return cls(run, prompt_encoder(run.config), batch)

    # ------------------------------------------------------------------ what the model is
    @property
    def config(self) -> Any:
        """The run's training config (ConfigDict)."""
        return self.run.config

    @property
    def method(self) -> str:
        """ "mos_vla" or "baseline"."""
        return self.run.method

    @property
    def model_id(self) -> str:
        """The checkpoint's fingerprint; every skill names the model it was fitted for."""
        return self.run.model_id

    @property
    def datasets(self) -> list[str]:
        """The training datasets, in the order of the coefficient table's rows."""
        return self.run.datasets

    @property
    def coefficients(self) -> np.ndarray:
        """The training coefficient table (D, k)."""
        return self.run.coefficients

    @property
    def num_basis(self) -> int:
        """k, the number of basis functions (1 for the baseline)."""
        return int(self.run.coefficients.shape[1])

    @property
    def action_dim(self) -> int:
        """d_a, the width of an action."""
        return int(self.run.config.model.action_dim)

    @property
    def image_size(self) -> int:
        """The model's input resolution: camera images of any size are resized to (image_size, image_size)."""
        return int(self.run.config.model.image_size)

    @property
    def normalizes(self) -> bool:
        """Whether the model was trained on BOUNDS_Q99-normalised actions (then `act` un-normalises)."""
        return bool(self.run.config.data.normalize_actions)

    # ------------------------------------------------------------------ the basis forward
    def basis_outputs(self, images: Any, instructions: Sequence[str], pad_to: int | None = None) -> np.ndarray:
        """The basis functions at each (image, instruction): (N, k, d_a) float32 (in normalised units where the
        model normalises). Takes images (N, H, W, 3) uint8 and N instructions.

        Rows are forwarded in `forward_batches` of at most forward_batch (one call when N fits); `pad_to` forwards
        batches of exactly that many rows instead (the last one padded).
        """
        images = check_camera_images(images)
        check_instructions(instructions)
        if len(instructions) != len(images):
            raise InvalidInputError(f"got {len(images)} images but {len(instructions)} instructions")
        pixels = resize_images(images, int(self.config.model.image_size))
        return self._forward(pixels, list(instructions), pad_to)

    def _forward(self, pixels: np.ndarray, instructions: list[str], pad_to: int | None = None) -> np.ndarray:
        return self.batched_forward(self.run.basis, pixels, instructions, pad_to)

    def batched_forward(
        self, function: Callable[[Batch], Any], pixels: np.ndarray, instructions: list[str], pad_to: int | None = None
    ) -> Any:
        """`function` (a jitted batch -> array or tuple of arrays, leading axis the batch's) over N rows of pixels
        (N, S, S, 3) uint8 at the model's resolution and N instructions, in `forward_batches` of at most
        forward_batch (or of exactly `pad_to` rows); returns its outputs for the N rows as numpy arrays."""
        count = len(pixels)
        if pad_to is None:
            batches = forward_batches(count, self.forward_batch)
        else:
            batches = [(min(pad_to, count - start), pad_to) for start in range(0, count, pad_to)]
        prompts = sorted(set(instructions))
        tokens, mask = self.encoder(prompts)
        rows = np.array([prompts.index(i) for i in instructions])
        outputs, start = [], 0
        for size, width in batches:
            take = np.concatenate([np.arange(start, start + size), np.full(width - size, start)])
            batch = Batch(
                pixels[take],
                tokens[rows[take]],
                mask[rows[take]],
                actions=np.zeros((width, self.action_dim), np.float32),  # not read by the basis forward
                dataset_id=np.zeros(width, np.int32),
            )
            outputs.append(jax.tree.map(lambda x, size=size: np.asarray(x, np.float32)[:size], function(batch)))
            start += size
        return jax.tree.map(lambda *parts: np.concatenate(parts), *outputs)

    def frame_basis(self, frames: FrameSet, indices: np.ndarray) -> np.ndarray:
        """Basis outputs (len(indices), k, d_a) of frames already at the model's resolution and prompt length
        (a dataset split held in memory), in batches of forward_batch."""
        return evaluate_basis(self.run.basis, frames, np.asarray(indices), self.forward_batch)

    # ------------------------------------------------------------------ adapting
    def adapt(
        self,
        *,
        images: Any,
        instruction: str,
        actions: Any,
        statistics: str | dict | None = None,
        fit: str | None = None,
        solver: str | None = None,
    ) -> Skill:
        """Fit a skill to one demonstration: the frozen basis forwarded over its frames, one L1 fit.

        Args:
          images: (T, H, W, 3) uint8 frames as the camera gave them, T >= 1; instruction: the demonstrated task;
          actions: (T, d_a) the actions taken, in the robot's own convention and units;
          statistics: only for a model trained on normalised actions: the action statistics to normalise the
            demonstration with (a training dataset's name, or a dict with q01, q99, min, max, mask); default:
            the demonstration's own;
          fit / solver: override `config.eval.fit` (skills.fits.FITS) and `config.calibration.solver`.
        Returns:
          The Skill (coefficients (k,) and diagnostics); warns with PoorFitWarning when its relative residual
          exceeds poor_fit_residual.
        Raises:
          InvalidInputError for a baseline run, an empty or mismatched demonstration, a wrong image shape or
          dtype, actions of the wrong width, NaN / inf actions, or statistics on a model that does not normalise.
        """
        if self.method != "mos_vla":
            raise InvalidInputError(
                f"this is a {self.method} run: one head and no coefficients to adapt; call act() without a skill"
            )
        images = check_camera_images(images)
        instruction = check_instruction(instruction)
        actions = check_demo_actions(actions, len(images), self.action_dim)
        fit = fit or str(self.config.eval.fit)
        if fit not in FITS:
            raise InvalidInputError(f"unknown fit {fit!r}; choose one of {FITS}")
        solver = solver or str(self.config.calibration.solver)
        record, targets = self._normalised_targets(actions, statistics)

        start = time.perf_counter()
        basis = self.basis_outputs(images, [instruction] * len(images))
        forward_s = time.perf_counter() - start
        mask = np.ones(len(images), bool)
        start = time.perf_counter()
        alpha, residual = fit_alpha(
            basis, targets, mask, fit, self.coefficients, float(self.config.eval.prior_weight), solver
        )
        solve_s = time.perf_counter() - start
        skill = Skill(
            model_id=self.model_id,
            coefficients=alpha,
            instruction=instruction,
            source="demonstration",
            fit=fit,
            solver=solver,
            samples=len(images),
            relative_residual=residual,
            unexplained=unexplained_share(basis, targets, mask, alpha),
            forward_s=forward_s,
            solve_s=solve_s,
            action_statistics=record,
        )
        if residual > self.poor_fit_residual:
            warnings.warn(
                PoorFitWarning(
                    f"the demonstration of {instruction!r} lies poorly in the learned span: the fit leaves "
                    f"{residual:.0%} of sum|action| unexplained (above {self.poor_fit_residual:.0%}); check that the "
                    "actions are in the robot's convention and match the frames, or give a longer demonstration"
                ),
                stacklevel=2,
            )
        return skill

    def _combine(self, coefficients: np.ndarray, basis: np.ndarray) -> np.ndarray:
        """alpha . g(s) per row: (B, d_a) float32 from coefficients (B, K) and basis (B, K, d_a). In a grown model
        the parent's functions and the new ones are combined apart, and a row whose new coefficients are all zero
        gets the parent's combination alone: an old skill acts bit for bit as it did in the parent, even where a
        new function's output is not finite (0 * inf would make it NaN)."""
        k = self.run.parent_num_basis
        if not k:
            return np.asarray(combine(coefficients, basis), np.float32)
        old = np.asarray(combine(coefficients[:, :k], basis[:, :k]), np.float32)
        new = np.asarray(combine(coefficients[:, k:], basis[:, k:]), np.float32)
        uses_new = (coefficients[:, k:] != 0).any(axis=1)
        return np.where(uses_new[:, None], old + new, old)

    # ------------------------------------------------------------------ growing
    def grow(
        self,
        demos: list[Demonstration],
        folder: str | Path,
        settings: GrowSettings | None = None,
        progress: bool = True,
        **fields: Any,
    ) -> MoSVLAPolicy:
        """Grow the skill space by m basis functions from a few demonstrations of new settings (growing/grow.py):
        the trunk and the k functions stay frozen, so every skill of this model acts as before.

        Args:
          demos: Demonstration(images, instruction, actions, setting) episodes of one or more new settings;
          folder: a new folder the grown run is saved in (MoSVLAPolicy.load(folder) restores it);
          settings / fields: a GrowSettings, or its fields by name (new_basis=2, steps=1500, ...).
        Returns:
          The grown policy (k + m functions; the new settings are datasets of it, with their coefficient rows).
        """
        from mosvla_jax.growing.grow import grow_policy
        from mosvla_jax.growing.new_head import GrowSettings

        if settings is not None and fields:
            raise InvalidInputError("pass either settings=GrowSettings(...) or its fields, not both")
        try:
            chosen = settings or GrowSettings(**fields)
        except TypeError as error:
            raise InvalidInputError(f"grow: {error}; the fields are those of GrowSettings") from None
        return grow_policy(self, demos, folder, chosen, progress)

    def _normalised_targets(self, actions: np.ndarray, statistics: str | dict | None) -> tuple[dict | None, np.ndarray]:
        if not self.normalizes:
            if statistics is not None:
                raise InvalidInputError(
                    "this model was trained on actions in the robots' own units (data.normalize_actions is off): "
                    "adapt without statistics"
                )
            return None, actions
        if statistics is None:
            stats = action_statistics(actions, 1)
        elif isinstance(statistics, str):
            stats = self._dataset_statistics(statistics)
        else:
            stats = statistics
        record = statistics_record(stats)
        check_action_statistics(record, self.action_dim)
        return record, np.asarray(normalize_bounds_q99(actions, record, np.asarray(record["mask"])), np.float32)

    def _dataset_statistics(self, name: str) -> dict:
        self._check_dataset(name)
        if name not in self.run.statistics:
            raise InvalidInputError(f"the checkpoint holds no action statistics of {name!r}; pass them as a dict")
        return self.run.statistics[name]["action"]

    def _check_dataset(self, name: str) -> None:
        if name not in self.datasets:
            raise UnknownDatasetError(
                f"{name!r} is not one of this model's training datasets {self.datasets}; adapt to a new setting "
                "with adapt(images=..., instruction=..., actions=...)"
            )

    # ------------------------------------------------------------------ skills
    def dataset_skill(self, name: str) -> Skill:
        """The skill of training dataset `name`: its row of the coefficient table (and its statistics)."""
        self._check_dataset(name)
        record = statistics_record(self._dataset_statistics(name)) if self.normalizes else None
        row = self.coefficients[self.datasets.index(name)]
        return Skill(
            model_id=self.model_id,
            coefficients=np.asarray(row, np.float32),
            source=f"dataset:{name}",
            action_statistics=record,
        )

    def load_skill(self, path: str | Path) -> Skill:
        """Read a skill file and check that it belongs to this model (InvalidInputError otherwise). A grown
        model reads the skills of the model it grew from too, zero-padded on the new functions."""
        skill = Skill.load(path)
        self.check_skill(skill, repr(str(path)))
        return self.lift_skill(skill)

    def lift_skill(self, skill: Skill) -> Skill:
        """`skill` as a skill of this model: unchanged when fitted for it; a skill of the model this one grew from
        gets zeros for the new functions and this model's id (the same policy: alpha_new . g_new = 0)."""
        if skill.model_id == self.model_id or skill.model_id not in self.run.lineage:
            return skill
        padded = np.pad(np.asarray(skill.coefficients, np.float32), (0, self.num_basis - len(skill.coefficients)))
        return dataclasses.replace(skill, model_id=self.model_id, coefficients=padded)

    def check_skill(self, skill: Skill, where: str = "the skill") -> None:
        """Raise InvalidInputError unless `skill` was fitted for this model (same model id and k), or, for a grown
        model, for the model it grew from (that model's k)."""
        parent = skill.model_id in self.run.lineage
        if skill.model_id != self.model_id and not parent:
            grown = f", nor for the model it grew from ({', '.join(self.run.lineage)})" if self.run.lineage else ""
            raise InvalidInputError(
                f"{where} was fitted for model {skill.model_id}, but this policy is model {self.model_id} "
                f"(step {self.run.step}){grown}; adapt again with this model"
            )
        expected = self.run.parent_num_basis if parent else self.num_basis
        if len(skill.coefficients) != expected:
            raise InvalidInputError(
                f"{where} has {len(skill.coefficients)} coefficients; model {skill.model_id} has k={expected}"
            )
        check_coefficients(skill.coefficients, where)
        if skill.action_statistics is not None:
            check_action_statistics(skill.action_statistics, self.action_dim, where)

    def _resolve(self, skill: SkillLike) -> Skill:
        if isinstance(skill, Skill):
            self.check_skill(skill)
            return self.lift_skill(skill)
        if isinstance(skill, str):
            return self.dataset_skill(skill)
        if skill is not None:
            raise InvalidInputError(
                f"a skill must be a Skill, a training dataset's name or None, got {type(skill).__name__}"
            )
        if self.method == "mos_vla":
            raise InvalidInputError(
                "MoS-VLA acts with a skill: adapt(images=..., instruction=..., actions=...) from a demonstration, "
                f"or pass a training dataset's name ({self.datasets})"
            )
        if self.normalizes and len(self.datasets) > 1:
            raise InvalidInputError(
                f"the baseline was trained on normalised actions of {self.datasets}: pass the name of the dataset "
                "whose units to act in"
            )
        if self.normalizes:
            return self.dataset_skill(self.datasets[0])
        return Skill(model_id=self.model_id, coefficients=np.ones(self.num_basis, np.float32), source="baseline")

    # ------------------------------------------------------------------ acting
    def act(
        self,
        images: Any,
        instructions: Sequence[str],
        skill: SkillLike | list[SkillLike] | tuple[SkillLike, ...] = None,
    ) -> np.ndarray:
        """Actions (B, d_a) float32 in the robot's units for images (B, H, W, 3) uint8 and B instructions.

        skill: one for every row, or a sequence of B (each row acts with its own): a Skill of this model, a
        training dataset's name, or None for the baseline. One forward when B <= forward_batch, padded to its
        `bucket` (jitted once per padded shape).
        """
        images = check_camera_images(images)
        check_instructions(instructions)
        if len(instructions) != len(images):
            raise InvalidInputError(f"got {len(images)} images but {len(instructions)} instructions")
        if isinstance(skill, list | tuple):
            if len(skill) != len(images):
                raise InvalidInputError(f"got {len(images)} images but {len(skill)} skills; pass one or one per image")
            resolved = [self._resolve(s) for s in skill]
        else:  # one skill for every row: resolved once
            resolved = [self._resolve(skill)] * len(images)
        coefficients = np.stack([s.coefficients for s in resolved])
        return self.act_with_coefficients(
            images, list(instructions), coefficients, [s.action_statistics for s in resolved]
        )

    def act_with_coefficients(
        self,
        images: np.ndarray,
        instructions: list[str],
        coefficients: np.ndarray,
        statistics: Sequence[dict | None] | None = None,
        pad_to: int | None = None,
    ) -> np.ndarray:
        """alpha_b . g(s_b), un-normalised with statistics[b] where given: (B, d_a) float32.

        Takes checked images (B, H, W, 3) uint8, B instructions and coefficients (B, k). pad_to: forward in
        batches padded to exactly this size (a rollout whose batch shrinks as episodes end keeps one shape).

        Raises:
          NonFiniteActionError (naming the rows, and holding the batch's actions) if a row's action is NaN/inf:
          a robot never receives one.
        """
        pixels = resize_images(np.asarray(images), int(self.config.model.image_size))
        basis = self._forward(pixels, instructions, pad_to)
        actions = self._combine(np.asarray(coefficients, np.float32), basis)
        for row, stats in enumerate(statistics or []):
            if stats is not None:
                actions[row] = unnormalize_bounds_q99(actions[row], stats, np.asarray(stats["mask"], bool))
        bad = np.flatnonzero(~np.isfinite(actions).all(axis=1))
        if len(bad):
            raise NonFiniteActionError(
                f"the model's actions for row(s) {bad.tolist()} of {len(actions)} are NaN/inf (its basis outputs "
                "or the skill's coefficients overflow); not acted. Check the image and the skill, and restore the "
                "checkpoint again if it persists",
                rows=bad.tolist(),
                actions=actions,
            )
        return actions
