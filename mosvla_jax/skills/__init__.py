"""The function-encoder maths: combining basis functions, the Gram regulariser, coefficient solvers.

Pure maths: jax/numpy arrays in, jax/numpy arrays out.
"""

from mosvla_jax.skills.combine import combine
from mosvla_jax.skills.gram import gram_loss
from mosvla_jax.skills.solvers import SOLVERS, SolveResult, affine_span, l1_objective, solve_coefficients

__all__ = ["SOLVERS", "SolveResult", "affine_span", "combine", "gram_loss", "l1_objective", "solve_coefficients"]
