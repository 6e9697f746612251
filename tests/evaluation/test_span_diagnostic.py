"""skills.fits.unexplained_share, the span diagnostic: hand-worked values and the invariances it is chosen for."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.skills.fits import unexplained_share


def test_hand_worked_share():
    # k = 1, d_a = 2, three samples; g = (1, 0) everywhere, alpha = 2 -> predictions (2, 0)
    basis = np.array([[[1.0, 0.0]]] * 3)
    targets = np.array([[2.0, 1.0], [3.0, 1.0], [1.0, 4.0]])
    # errors |(0, 1)| + |(1, 1)| + |(-1, 4)| = 1 + 2 + 5 = 8; medians (2, 1): spread 0 + 1 + 1 + 0 + 0 + 3 = 5
    share = unexplained_share(basis, targets, np.ones(3, bool), np.array([2.0]))
    np.testing.assert_allclose(share, 8 / 5)
    # a masked sample counts in neither sum: samples 0 and 1 give errors 1 + 2 = 3, spread |2-2.5| * 2 = 1
    share = unexplained_share(basis, targets, np.array([True, True, False]), np.array([2.0]))
    np.testing.assert_allclose(share, 3 / 1)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), offset=st.floats(-2, 2), gain=st.floats(0.3, 3.0))
def test_exact_fits_score_zero_and_offsets_and_gains_do_not_move_the_share(seed, offset, gain):
    rng = np.random.default_rng(seed)
    basis = rng.normal(size=(20, 3, 4))
    alpha = np.concatenate([[1.0], rng.normal(size=2)])  # function 0 enters with weight 1
    targets = np.einsum("k,nkd->nd", alpha, basis)
    mask = np.ones(20, bool)
    assert unexplained_share(basis, targets, mask, alpha) < 1e-9
    # a constant basis function carries the offset: shifting the targets and that function's output by the
    # same amount (an inverted gripper reports 1 - g) leaves the share of a given fit unchanged
    noisy = targets + rng.normal(scale=0.3, size=targets.shape)
    share = unexplained_share(basis, noisy, mask, alpha)
    shifted_basis = basis.copy()
    shifted_basis[:, 0, :] += offset
    np.testing.assert_allclose(unexplained_share(shifted_basis, noisy + offset, mask, alpha), share, rtol=1e-6)
    np.testing.assert_allclose(unexplained_share(gain * basis, gain * noisy, mask, alpha), share, rtol=1e-6)
    # predicting nothing leaves at least the spread around the median unexplained
    assert unexplained_share(basis, noisy, mask, np.zeros(3)) >= 1.0 - 1e-9
