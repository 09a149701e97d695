"""Why a LIP residual cannot carry friction: every function the LIP kernel represents is even in q̇.

τ = d/dt ∂T/∂q̇ − ∂T/∂q + ∂V/∂q with T = ½ q̇ᵀM(q)q̇ gives τ = M(q)q̈ + C(q, q̇)q̇ + g(q), whose
velocity part is quadratic in q̇: τ(q, −q̇, q̈) = τ(q, q̇, q̈) for every posterior mean of the LIP
kernels. Joint friction is odd in q̇ (f(−v) = −f(v)), so the part of a residual that is friction
(e.g. the friction features' misfit on a real log) is orthogonal to everything a LIP residual can
fit on data that visit ±q̇; an RBF residual on (q, q̇) can fit it. docs/greybox-lip.md has the
measured consequence. The friction term of the GP models (`friction="viscous-coulomb"`) is the
odd part pdgp adds on purpose, and the check below sees it.
"""

import numpy as np
import pytest

from pdgp import GPInverseDynamics

from twolink import make_dataset, sample_states


@pytest.mark.parametrize("kernel", ["lip", "lip-chain"])
def test_lip_posterior_mean_is_even_in_the_joint_velocities(kernel):
    # parity holds at any hyper-parameters: the initial ones (n_steps=0) need no gradient program
    model = GPInverseDynamics(kernel, n_steps=0, progress=False).fit(make_dataset(40, seed=0), subset="all")
    q, qd, qdd = sample_states(50, seed=3)
    plus, minus = model.predict(q, qd, qdd), model.predict(q, -qd, qdd)
    scale = np.max(np.abs(plus))
    np.testing.assert_allclose(minus, plus, rtol=0, atol=1e-12 * scale)  # round-off of the same sums
    # ĉ(q, q̇) is quadratic: ĉ(q, −q̇) = ĉ(q, q̇), ĉ(q, 2q̇) = 4 ĉ(q, q̇)
    _, c, _ = model.dynamics(q, qd)
    _, c_minus, _ = model.dynamics(q, -qd)
    _, c_double, _ = model.dynamics(q, 2 * qd)
    c_scale = np.max(np.abs(c))
    np.testing.assert_allclose(c_minus, c, rtol=0, atol=1e-12 * c_scale)
    np.testing.assert_allclose(c_double, 4 * c, rtol=0, atol=1e-11 * c_scale)


def test_the_friction_term_is_the_odd_part():
    model = GPInverseDynamics("lip", friction="viscous-coulomb", n_steps=0, progress=False).fit(
        make_dataset(40, seed=0), subset="all")
    q, qd, qdd = sample_states(50, seed=3)
    plus = model.predict(q, qd, qdd)
    odd = 0.5 * (plus - model.predict(q, -qd, qdd))
    # the difference of two torques: its round-off is that of the torques, not of the friction
    np.testing.assert_allclose(odd, model.friction(qd), rtol=0, atol=1e-12 * np.max(np.abs(plus)))
    assert np.max(np.abs(model.friction(qd))) > 1e-6 * np.max(np.abs(plus))  # the term is there to be seen
