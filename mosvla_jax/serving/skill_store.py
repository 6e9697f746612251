"""The server's skills on disk: one `<skill id>.json` per adaptation (policy.Skill's file), so skills survive a
restart. A skill id is 16 hex digits of sha256 over the skill file's content without its timings, so adapting
again from the same demonstration gives the same id (and keeps one file)."""

from __future__ import annotations

import hashlib
import json
import logging
import re
from pathlib import Path

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy import Skill
from mosvla_jax.serving.servable import ServablePolicy

log = logging.getLogger(__name__)
SKILL_ID = re.compile(r"^[0-9a-f]{16}$")


TIMINGS = ("forward_s", "solve_s")  # how long this adaptation took: not part of what the skill is


def skill_id(skill: Skill) -> str:
    """16 hex digits of sha256 over the skill's JSON (sorted keys) without its TIMINGS."""
    record = {k: v for k, v in skill.to_json().items() if k not in TIMINGS}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


class SkillStore:
    """Skills of one model kept in a folder. A file there that is not a skill of this model (another model's,
    a damaged one, one that cannot be read) is left alone and not served: one warning line names it."""

    def __init__(self, policy: ServablePolicy, directory: str | Path):
        """Open (or create) `directory` and read every skill of `policy`'s model in it."""
        self.policy, self.directory = policy, Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._skills: dict[str, Skill] = {}
        for path in sorted(self.directory.glob("*.json")):
            try:
                skill = policy.load_skill(path)
            except Exception as error:  # whatever is wrong with one file, the others are served
                reason = error if isinstance(error, InvalidInputError) else f"{type(error).__name__}: {error}"
                log.warning("not serving skill file %s: %s", path.name, " ".join(str(reason).split())[:300])
                continue
            self._skills[path.stem] = skill

    def __len__(self) -> int:
        return len(self._skills)

    def add(self, skill: Skill) -> str:
        """Keep `skill` (written atomically to `<id>.json`) and return its id."""
        key = skill_id(skill)
        if key not in self._skills:
            skill.save(self.directory / f"{key}.json")
            self._skills[key] = skill
        return key

    def resolve(self, name: str) -> Skill | str:
        """The skill a request names: a stored skill id, or a training dataset's name (its coefficient row).
        Raises InvalidInputError for anything else."""
        if name in self._skills:
            return self._skills[name]
        if name in self.policy.datasets:
            return name
        kind = "skill id" if SKILL_ID.match(name) else "skill id or dataset name"
        raise InvalidInputError(
            f"unknown {kind} {name!r}: adapt first, or name a training dataset ({self.policy.datasets})"
        )
