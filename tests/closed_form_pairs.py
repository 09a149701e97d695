"""An energy kernel's closed forms beside nested autodiff of its scalar energies, on every pair of
two input sets (shared by the chain kernel's tests)."""

import jax
import jax.numpy as jnp

from pdgp.gp import operators as ops
from pdgp.kernels import features


def closed_forms_and_autodiff(k, theta, X1, X2):
    """(fast, slow) for every pair (X1[r], X2[s]), r-major: fast = the kernel's ``torque_block``,
    ``kinetic_cov`` and ``inertia_cov``; slow = :func:`pdgp.gp.operators.torque_block_autodiff`,
    ``kinetic_cov_autodiff`` and ``inertia_cov_autodiff`` of its ``lagrangian`` / ``kinetic``."""
    n = k.n_joints
    energy = lambda a, b, c, d: k.lagrangian(theta, a, b, c, d)  # noqa: E731
    kin = lambda a, b, c, d: k.kinetic(theta, a, b, c, d)  # noqa: E731

    @jax.jit
    @jax.vmap
    def both(x1, x2):
        q1, qd1, f2 = x1[:n], x1[n : 2 * n], features(x2)
        fast = (k.torque_block(theta, features(x1), f2), k.kinetic_cov(theta, q1, qd1, f2), k.inertia_cov(theta, q1, f2))
        slow = (ops.torque_block_autodiff(energy, x1, x2, n), ops.kinetic_cov_autodiff(kin, q1, qd1, x2, n),
                ops.inertia_cov_autodiff(kin, q1, x2, n))
        return fast, slow

    return both(jnp.repeat(X1, X2.shape[0], axis=0), jnp.tile(X2, (X1.shape[0], 1)))
