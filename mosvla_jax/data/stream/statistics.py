"""Dataset statistics of standardised trajectories, computed in one pass and cached on disk.

The cache file is `dataset_statistics_<key>.json` in the dataset's own folder (`<data_dir>/<name>/<version>/`),
or under `~/.cache/mosvla_jax/<name>/` when that folder is read-only. The key is a sha256 over the builder's
dataset_info.json, the standardisation's description (its proprio keys and the source text of its transform)
and STATISTICS_REVISION, so a change of the data or of its standardisation computes them anew.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mosvla_jax.data.statistics import action_statistics
from mosvla_jax.data.stream.validate import numpy_items
from mosvla_jax.data.tf_setup import tf

STATISTICS_REVISION = 1  # bump when the way statistics are computed changes
USER_CACHE = Path(os.environ.get("MOSVLA_CACHE", Path.home() / ".cache" / "mosvla_jax"))


def default_file_mode() -> int:
    """The permissions a plain `open(path, "w")` would give a new file here (0o666 less the umask)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def compute_statistics(
    trajectories: tf.data.Dataset,
    *,
    name: str = "",
    total: int | None = None,
    progress: bool = True,
    data_dir: str = "",
) -> dict[str, Any]:
    """One pass over standardised trajectories ({"action": (T, 7), "proprio": (T, P), ...}) of dataset `name`
    (under `data_dir`, named in the error if a file is damaged).

    Returns {"action": {mean, std, max, min, q01, q99}, "proprio": {same}, "num_transitions",
    "num_trajectories"}, every vector a list of floats (JSON-ready). Empty input raises ValueError.
    """
    slim = trajectories.map(
        lambda t: {"action": t["action"], "proprio": t["proprio"]}, num_parallel_calls=tf.data.AUTOTUNE
    )
    actions, proprios, count = [], [], 0
    items = numpy_items(slim, (data_dir, [name]))
    for t in tqdm(items, total=total, desc=f"statistics {name}", unit="episode", disable=not progress):
        actions.append(t["action"])
        proprios.append(t["proprio"])
        count += 1
    if not count:
        raise ValueError(f"dataset {name!r} has no trajectories to compute statistics on")
    action = action_statistics(np.concatenate(actions), count)
    proprio = action_statistics(np.concatenate(proprios), count)
    keys = ("mean", "std", "max", "min", "q01", "q99")
    return {
        "action": {k: np.asarray(action[k]).tolist() for k in keys},
        "proprio": {k: np.asarray(proprio[k]).tolist() for k in keys},
        "num_transitions": int(action["num_transitions"]),
        "num_trajectories": count,
    }


def statistics_key(builder_dir: Path, standardization: str) -> str:
    """sha256 hex of the builder's dataset_info.json, the standardisation description and the revision."""
    digest = hashlib.sha256()
    digest.update((builder_dir / "dataset_info.json").read_bytes())
    digest.update(standardization.encode())
    digest.update(str(STATISTICS_REVISION).encode())
    return digest.hexdigest()


def cached_statistics(
    builder_dir: Path,
    name: str,
    standardization: str,
    compute: Callable[[], dict[str, Any]],
    cache_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Read the statistics of dataset `name` from the cache, or `compute()` and store them.

    Takes the builder's folder, the dataset name, a text that changes when the standardisation does, a
    function that computes the statistics, and optionally the one folder to cache in (instead of the
    builder's folder, then the user cache). Returns the statistics dict.
    """
    file_name = f"dataset_statistics_{statistics_key(builder_dir, standardization)}.json"
    if cache_dir is not None:
        places = [Path(cache_dir) / name / file_name]
    else:
        places = [builder_dir / file_name, USER_CACHE / name / file_name]
    for path in places:
        if path.is_file():
            return json.loads(path.read_text())
    stats = compute()
    for path in places:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
                json.dump(stats, f)
            os.chmod(f.name, default_file_mode())  # mkstemp's 0600 would hide the cache from other users
            os.replace(f.name, path)
            return stats
        except OSError:
            continue
    return stats
