"""Dataset statistics: computed in one pass over standardised trajectories, cached on disk, and OpenVLA's
BOUNDS_Q99 normalisation with them (and its inverse for inference).

The cache file is `dataset_statistics_<key>.json` in the dataset's own folder (`<data_dir>/<name>/<version>/`),
or under `~/.cache/mosvla_jax/<name>/` when that folder is read-only. The key is a sha256 over the builder's
dataset_info.json, the standardisation's description (its proprio keys and the source text of its transform)
and STATISTICS_REVISION, so a change of the data or of its standardisation computes them anew. A cache file that
is unreadable or not statistics (garbage, `{}`, wrong types) is computed anew too, with a one-line warning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mosvla_jax.data.pipeline.validate import numpy_items
from mosvla_jax.data.tf_setup import tf

STATISTICS_REVISION = (
    2  # 2: unlabelled episodes included, as OpenVLA; bump when the way statistics are computed changes
)
USER_CACHE = Path(os.environ.get("MOSVLA_CACHE", Path.home() / ".cache" / "mosvla_jax"))
STATISTIC_KEYS = ("mean", "std", "max", "min", "q01", "q99")
log = logging.getLogger(__name__)


def action_statistics(actions: np.ndarray, num_trajectories: int) -> dict[str, np.ndarray | int]:
    """Per-dimension statistics of all steps of a dataset.

    Args:
      actions: (N, d_a) every step, all splits; num_trajectories: number of episodes they came from.
    Returns:
      {"mean", "std" (population), "min", "max", "q01", "q99"} each (d_a,) float32 (quantiles with numpy's
      default interpolation), plus "num_transitions" and "num_trajectories".
    """
    a = np.asarray(actions, np.float64)
    stats = {
        "mean": a.mean(0),
        "std": a.std(0),
        "min": a.min(0),
        "max": a.max(0),
        "q01": np.quantile(a, 0.01, axis=0),
        "q99": np.quantile(a, 0.99, axis=0),
    }
    return {
        **{k: v.astype(np.float32) for k, v in stats.items()},
        "num_transitions": len(a),
        "num_trajectories": int(num_trajectories),
    }


def normalize_bounds_q99(actions: Any, stats: dict, mask: Any, xp: Any = np) -> Any:
    """y = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1) on dims where `mask` (d_a,) is True, others passed
    through; then every dim whose min equals its max is set to 0 (as OpenVLA does). Takes and returns (..., d_a)
    float32. `xp` is the array namespace: numpy, or `tf.experimental.numpy` inside a tf.data pipeline."""
    x = xp.asarray(actions, dtype=xp.float32)
    q01, q99 = (xp.asarray(stats[k], dtype=xp.float32) for k in ("q01", "q99"))
    scaled = xp.clip(2 * (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)
    y = xp.where(xp.asarray(mask, dtype=bool), scaled, x)
    constant = xp.asarray(np.asarray(stats["min"]) == np.asarray(stats["max"]))
    return xp.where(constant, xp.zeros_like(y), y)


def unnormalize_bounds_q99(normalized: np.ndarray, stats: dict, mask: np.ndarray) -> np.ndarray:
    """Inverse on masked dims: a = (y + 1) / 2 (q99 - q01) + q01; unmasked dims are returned as they are."""
    y = np.asarray(normalized, np.float32)
    q01, q99 = np.asarray(stats["q01"]), np.asarray(stats["q99"])
    return np.where(mask, 0.5 * (y + 1) * (q99 - q01) + q01, y).astype(np.float32)


EEF_POS_MASK = np.array([True] * 6 + [False])  # normalise the 6 deltas, keep the gripper in {0, 1}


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
    return {
        "action": {k: np.asarray(action[k]).tolist() for k in STATISTIC_KEYS},
        "proprio": {k: np.asarray(proprio[k]).tolist() for k in STATISTIC_KEYS},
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


def statistics_problem(stats: Any, action_dim: int = len(EEF_POS_MASK)) -> str | None:
    """What makes `stats` (as read from a cache file) unusable as `compute_statistics` output, or None.

    The layout it checks: {"action": {key: action_dim numbers}, "proprio": {key: P numbers}, "num_transitions",
    "num_trajectories": integers >= 1} for every key of STATISTIC_KEYS, each number finite.
    """
    if not isinstance(stats, dict):
        return f"a JSON {type(stats).__name__}, not an object"
    for group, width in (("action", action_dim), ("proprio", None)):
        entry = stats.get(group)
        if not isinstance(entry, dict):
            return f"no {group!r} object"
        for key in STATISTIC_KEYS:
            values = entry.get(key)
            if not isinstance(values, list) or not all(_is_finite_number(v) for v in values):
                return f"{group}.{key} is not a list of finite numbers"
            width = len(values) if width is None else width
            if len(values) != width:
                return f"{group}.{key} has {len(values)} values, not {width}"
    for key in ("num_transitions", "num_trajectories"):
        value = stats.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            return f"{key} is {value!r}, not an integer >= 1"
    return None


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _read_cache(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """(statistics, None) from cache file `path`, or (None, why it cannot be used)."""
    try:
        stats = json.loads(path.read_bytes().decode("utf-8"))
    except OSError as error:
        return None, f"unreadable: {error.strerror or error}"
    except (ValueError, RecursionError) as error:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        return None, f"not JSON: {error}"
    problem = statistics_problem(stats)
    return (stats, None) if problem is None else (None, problem)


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
    builder's folder, then the user cache). Returns the statistics dict. A damaged cache file (unreadable, not
    JSON, or not the layout `statistics_problem` checks) is logged in one line and replaced by computed ones.
    """
    file_name = f"dataset_statistics_{statistics_key(builder_dir, standardization)}.json"
    if cache_dir is not None:
        places = [Path(cache_dir) / name / file_name]
    else:
        places = [builder_dir / file_name, USER_CACHE / name / file_name]
    for path in places:
        if path.is_file():
            cached, problem = _read_cache(path)
            if cached is not None:
                return cached
            log.warning(
                "the statistics cache %s is damaged (%s); computing the statistics of %s again",
                path,
                " ".join(str(problem).split())[:200],
                name,
            )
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
