"""Coefficient solvers on the paper's problem size: time, gap to the exact optimum, speed-up over cvxpy.

    python benchmarks/solvers.py [--repeats 5] [--seed 0]

Calibration problem: 27 datasets x 512 samples x 7 action dims (3584 rows), k = 16 basis functions, targets
= basis . alpha + Laplace noise + 5% gross outliers, basis and targets in float32 (as a network would give
them; the float64 solvers read the same values). One-shot problem: one 150-step demo, k = 16. Each solver
is timed through solve_coefficients (input checks included), median of --repeats rounds in which every
solver runs once, after one warm-up run each (jit compilation for the on-device solvers); the device
solvers get jax arrays that already live on the device, the host solvers numpy arrays.
The gap is (objective - best) / best with best the lowest float64 objective any exact solver found, maximised
over datasets. Prints a table and writes benchmarks/results/solvers.json.
"""

from __future__ import annotations

import argparse
import time

if not __package__:
    import common  # noqa: F401  (run as a file: importing it puts the repository root on sys.path)

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from benchmarks.common import RESULTS_DIR, machine_info, write_json
from mosvla_jax.skills import SOLVERS, l1_objective, solve_coefficients

RESULTS = RESULTS_DIR / "solvers.json"
EXACT = ("highs", "cvxpy")


def make_problem(
    seed: int,
    datasets: int,
    samples: int,
    k: int = 16,
    action_dims: int = 7,
    noise: float = 0.1,
    outliers: float = 0.05,
    outlier_scale: float = 10.0,
):
    """basis (datasets, samples, k, action_dims) and targets (datasets, samples, action_dims), float32."""
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(datasets, samples, k, action_dims)).astype(np.float32)
    alpha = rng.normal(size=(datasets, k))
    targets = np.einsum("dmkj,dk->dmj", basis, alpha) + rng.laplace(scale=noise, size=(datasets, samples, action_dims))
    targets += (rng.random(targets.shape) < outliers) * rng.normal(scale=outlier_scale, size=targets.shape)
    return basis, targets.astype(np.float32)


def benchmark(name: str, basis: np.ndarray, targets: np.ndarray, repeats: int, variants: dict) -> dict:
    """Time every variant on one problem; return {variant: {median_s, max_rel_gap, speedup_vs_cvxpy}}.

    Solvers take turns (one run of each per round) so that a load change on the machine hits all alike.
    """
    device_args = (jax.device_put(jnp.asarray(basis)), jax.device_put(jnp.asarray(targets)))

    def run(variant):
        solver, options = variants[variant]
        args = (basis, targets) if solver in EXACT else device_args
        start = time.perf_counter()
        result = solve_coefficients(*args, solver=solver, **options)
        jax.block_until_ready(result.coefficients)
        return time.perf_counter() - start, result

    basis64, targets64 = basis.astype(np.float64), targets.astype(np.float64)
    objectives = {}
    for variant in tqdm(variants, desc=f"{name}: warm-up", unit="solver"):
        _, result = run(variant)
        objectives[variant] = l1_objective(np.asarray(result.coefficients, np.float64), basis64, targets64)
    times = {variant: [] for variant in variants}
    for _ in tqdm(range(repeats), desc=f"{name}: timing", unit="round"):
        for variant in variants:
            times[variant].append(run(variant)[0])
    median = {variant: float(np.median(t)) for variant, t in times.items()}
    best = np.min([objectives[v] for v, (solver, _) in variants.items() if solver in EXACT], axis=0)
    return {
        variant: {
            "median_s": median[variant],
            "max_rel_gap": float(np.max((objectives[variant] - best) / best)),
            "speedup_vs_cvxpy": median["cvxpy"] / median[variant],
        }
        for variant in variants
    }


def cvxpy_default_solver() -> str:
    """The solver cvxpy picks by default for an L1 fit."""
    a = cp.Variable(2)
    problem = cp.Problem(cp.Minimize(cp.norm1(np.ones(3) - np.ones((3, 2)) @ a)))
    problem.solve()
    return problem.solver_stats.solver_name


def print_table(title: str, rows: dict) -> None:
    print(f"\n{title}")
    print(f"{'solver':<18}{'median':>12}{'max rel gap':>14}{'vs cvxpy':>11}")
    for variant, row in rows.items():
        ms, gap, speedup = row["median_s"] * 1e3, row["max_rel_gap"], row["speedup_vs_cvxpy"]
        print(f"{variant:<18}{ms:>10.1f}ms{gap:>14.1e}{speedup:>10.1f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per solver after a warm-up run")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    variants = {solver: (solver, {}) for solver in SOLVERS}
    variants["irls (pivots=0)"] = ("irls", {"pivots": 0})
    problem = {
        "datasets": 27,
        "samples": 512,
        "action_dims": 7,
        "k": 16,
        "rows_per_dataset": 512 * 7,
        "noise": "Laplace(0.1)",
        "outliers": "5% N(0, 10^2)",
        "dtype": "float32",
        "seed": args.seed,
    }
    one_shot = {
        "datasets": 1,
        "samples": 150,
        "action_dims": 7,
        "k": 16,
        "rows_per_dataset": 150 * 7,
        "noise": "Laplace(0.1)",
        "outliers": "5% N(0, 10^2)",
        "dtype": "float32",
        "seed": args.seed + 1,
    }

    calibration = benchmark("calibration (27 x 3584 x 16)", *make_problem(args.seed, 27, 512), args.repeats, variants)
    demo = benchmark("one-shot (1 x 1050 x 16)", *make_problem(args.seed + 1, 1, 150), args.repeats, variants)
    print_table("Calibration: 27 problems of 512 x 7 rows, k = 16", calibration)
    print_table("One-shot: one 150-step demo, k = 16", demo)

    machine = {
        **machine_info(),
        "cvxpy_default_solver": cvxpy_default_solver(),
        "repeats": args.repeats,
    }
    write_json(
        RESULTS,
        {
            "problem": problem,
            "solvers": calibration,
            "one_shot": {"problem": one_shot, "solvers": demo},
            "machine": machine,
        },
    )


if __name__ == "__main__":
    main()
