"""FLOP counts of jitted functions: matmul FLOPs counted on the jaxpr, and what XLA's cost analysis reports.

XLA's `cost_analysis()` counts a while-loop body once, so for models whose layers run in an `nnx.scan` it misses
(depth - 1) layers of every stack; `jaxpr_matmul_flops` counts a scan body once per iteration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import jax


def jaxpr_matmul_flops(fn: Callable, *args: Any) -> float:
    """Matmul FLOPs of `fn(*args)`: 2 * prod(output) * prod(contracted dims) summed over every dot_general of
    its jaxpr, with the body of a scan counted `length` times (and the larger branch of a cond)."""
    return _jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)


def _jaxpr_flops(jaxpr: Any) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * math.prod(lhs[d] for d in contract)
            continue
        subs = [_jaxpr_flops(j) for j in _sub_jaxprs(eqn.params)]
        if name == "scan":
            total += eqn.params["length"] * sum(subs)
        elif name == "cond":
            total += max(subs, default=0.0)
        else:  # pjit, remat, custom_jvp/vjp calls, while (body counted once: trip count unknown)
            total += sum(subs)
    return total


def _sub_jaxprs(params: dict[str, Any]) -> Iterator[Any]:
    for value in params.values():
        for item in value if isinstance(value, tuple | list) else (value,):
            if isinstance(item, jax.extend.core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax.extend.core.Jaxpr):
                yield item


def xla_flops(compiled: Any) -> float:
    """FLOPs that XLA's cost analysis reports for a compiled function (while-loop bodies counted once)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):
        cost = cost[0]
    return float(cost.get("flops", 0.0))


def gflops(x: float) -> str:
    """`x` FLOPs (or FLOP/s) in units of 1e9, one decimal, for the tables."""
    return f"{x / 1e9:.1f}"
