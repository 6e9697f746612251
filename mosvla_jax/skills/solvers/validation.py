"""Input checks for the coefficient solvers: shapes always, values whenever the arrays are concrete."""

from __future__ import annotations

from functools import partial
from types import ModuleType
from typing import Any

import jax
import jax.core
import jax.numpy as jnp
import numpy as np

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.skills.solvers.problem import array_module


def is_traced(*arrays: Any) -> bool:
    """True if any argument is a jax tracer (we are inside jit/vmap/grad), so its values are unknown."""
    return any(isinstance(a, jax.core.Tracer) for a in arrays)


def _check_numeric(name: str, array: Any) -> None:
    dtype = np.dtype(array.dtype)
    if not (np.issubdtype(dtype, np.floating) or np.issubdtype(dtype, np.integer)):
        raise InvalidInputError(f"{name} must hold real numbers; got dtype {dtype}")


def check_shapes(basis: Any, targets: Any, mask: Any = None, warm_start: Any = None) -> None:
    """Raise InvalidInputError unless the shapes fit together.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: (datasets, m) or None;
      warm_start: (datasets, k) or None.
    """
    if basis.ndim != 4:
        raise InvalidInputError(f"basis must have shape (datasets, m, k, d_a); got {tuple(basis.shape)}")
    datasets, m, k, d_a = basis.shape
    if min(datasets, m, k, d_a) == 0:
        raise InvalidInputError(
            f"basis has an empty axis: {tuple(basis.shape)} = (datasets, m, k, d_a); "
            "a fit needs at least one dataset, sample, basis function and action dim"
        )
    if tuple(targets.shape) != (datasets, m, d_a):
        raise InvalidInputError(
            f"targets must have shape (datasets, m, d_a) = {(datasets, m, d_a)} to match "
            f"basis {tuple(basis.shape)}; got {tuple(targets.shape)}"
        )
    if mask is not None and tuple(mask.shape) != (datasets, m):
        raise InvalidInputError(f"mask must have shape (datasets, m) = {(datasets, m)}; got {tuple(mask.shape)}")
    if warm_start is not None and tuple(warm_start.shape) != (datasets, k):
        raise InvalidInputError(
            f"warm_start must have shape (datasets, k) = {(datasets, k)}; got {tuple(warm_start.shape)}"
        )
    _check_numeric("basis", basis)
    _check_numeric("targets", targets)
    if warm_start is not None:
        _check_numeric("warm_start", warm_start)


def _bad_samples(xp: ModuleType, basis: Any, targets: Any, mask: Any) -> tuple[Any, Any, Any]:
    """Per-sample flags (datasets, m): NaN/inf in a valid sample of basis, of targets; and the valid mask."""
    valid = xp.ones(basis.shape[:2], bool) if mask is None else xp.asarray(mask) != 0
    bad_basis = ~xp.all(xp.isfinite(basis), axis=(2, 3)) & valid
    bad_targets = ~xp.all(xp.isfinite(targets), axis=2) & valid
    return bad_basis, bad_targets, valid


_bad_samples_on_device = jax.jit(partial(_bad_samples, jnp))


def check_values(basis: Any, targets: Any, mask: Any = None, warm_start: Any = None) -> None:
    """Raise InvalidInputError for an empty mask or NaN/inf among the valid samples, naming dataset and array.

    The reductions run where the arrays live (numpy on the host, one jitted call on a jax device); only
    per-sample flags come back. Invalid (masked-out) samples may hold anything, e.g. NaN padding.

    Args:
      basis: (datasets, m, k, d_a); targets: (datasets, m, d_a); mask: (datasets, m) bool or None;
      warm_start: (datasets, k) or None. Shapes must already be checked.
    """
    if array_module(basis, targets, mask) is jnp:
        device_mask = None if mask is None else jnp.asarray(mask)
        flags = _bad_samples_on_device(jnp.asarray(basis), jnp.asarray(targets), device_mask)
    else:
        flags = _bad_samples(np, basis, targets, mask)
    bad_basis, bad_targets, valid = (np.asarray(f) for f in flags)
    empty = np.flatnonzero(~valid.any(axis=1))
    if empty.size:
        raise InvalidInputError(
            f"mask selects no samples for dataset {int(empty[0])}; every dataset "
            "needs at least one valid sample to fit its coefficients"
        )
    for name, bad in (("basis", bad_basis), ("targets", bad_targets)):
        datasets = np.flatnonzero(bad.any(axis=1))
        if datasets.size:
            d = int(datasets[0])
            sample = int(np.flatnonzero(bad[d])[0])
            raise InvalidInputError(
                f"{name} contains NaN or inf in dataset {d} (first at sample {sample}); "
                f"fix the {name} or mask those samples out"
            )
    if warm_start is not None:
        bad_datasets = np.flatnonzero(~np.isfinite(np.asarray(warm_start)).all(axis=1))
        if bad_datasets.size:
            raise InvalidInputError(
                f"warm_start contains NaN or inf in dataset {int(bad_datasets[0])}; "
                "pass finite coefficients or warm_start=None"
            )
