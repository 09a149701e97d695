"""Squared-exponential (RBF) kernels with ARD lengthscales (paper eq. 10).

    k(x, x') = λ · exp( − Σ_d (x_d − x'_d)² / ℓ_d² )

(no factor ½ in the exponent, as in DESIGN.md; scikit-learn's ``RBF(length_scale=ℓ_sk)`` equals
this kernel with ℓ_sk = ℓ/√2). Parameters are log-parametrised: λ = exp(log_var),
ℓ_d = exp(log_ls[d]).

Two uses:

* :class:`RBFKernel` — the single-output baseline of the paper (eq. 9): one independent GP per
  joint on the raw 3n inputs, each with its own lengthscales, signal variance and noise.
* :class:`RBFEnergyKernel` — an RBF prior on the Lagrangian L(q, q̇) (no structure), a scalar
  energy kernel of one pair: :mod:`pdgp.operators` turns it into a multi-output torque kernel and
  gives it M̂, ĉ, ĝ and energies for free. It is there to show that the operator route is
  kernel-agnostic (and is used by the tests); it is not the paper's baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


def rbf(x1, x2, log_ls, log_var):
    """ARD squared-exponential on one pair of points (scalar)."""
    d = (x1 - x2) * jnp.exp(-log_ls)
    return jnp.exp(log_var - jnp.sum(d * d))


@dataclass(frozen=True)
class RBFKernel:
    """Per-joint ARD RBF kernels on x = [q, q̇, q̈] ∈ R^{3n} (the paper's baseline).

    Hyper-parameters per joint j: ``log_ls[j]`` (3n,), ``log_var[j]``, ``log_noise[j]`` (noise std).
    Flat vector layout (length n(3n+2)): [log_ls (n·3n, joint-major), log_var (n), log_noise (n)].
    """

    n_joints: int

    @property
    def n_inputs(self) -> int:
        return 3 * self.n_joints

    @property
    def n_params(self) -> int:
        return self.n_joints * (self.n_inputs + 2)

    def unpack(self, params):
        """(log_ls (n, 3n), log_var (n,), log_noise (n,)) from the flat vector."""
        n, d = self.n_joints, self.n_inputs
        params = jnp.asarray(params)
        return params[: n * d].reshape(n, d), params[n * d : n * d + n], params[n * d + n :]

    def pack(self, log_ls, log_var, log_noise) -> np.ndarray:
        return np.concatenate([np.ravel(log_ls), np.ravel(log_var), np.ravel(log_noise)])

    def init_params(self, X, Y) -> np.ndarray:
        """Documented default initialisation from the training data:
        ℓ_d = √(3n)·std(x_d) (so the expected squared scaled distance is ~2 whatever n),
        λ_j = var(τ_j), noise std σ_j = 0.1·std(τ_j)."""
        X = np.asarray(X)
        Y = np.asarray(Y)
        sd = np.maximum(X.std(axis=0), 1e-3)
        log_ls = np.tile(np.log(np.sqrt(self.n_inputs) * sd), (self.n_joints, 1))
        var = np.maximum(Y.var(axis=0), 1e-8)
        return self.pack(log_ls, np.log(var), np.log(0.1 * np.sqrt(var)))

    def scalar(self, params, j, x1, x2):
        """k^j(x1, x2): joint j's kernel on one pair."""
        log_ls, log_var, _ = self.unpack(params)
        return rbf(x1, x2, log_ls[j], log_var[j])

    def gram_joint(self, params, j, X1, X2):
        """(N1, N2) Gram matrix of joint j (vectorised distance form)."""
        log_ls, log_var, _ = self.unpack(params)
        A = X1 * jnp.exp(-log_ls[j])
        B = X2 * jnp.exp(-log_ls[j])
        d2 = jnp.sum(A * A, 1)[:, None] + jnp.sum(B * B, 1)[None, :] - 2.0 * A @ B.T
        return jnp.exp(log_var[j] - jnp.maximum(d2, 0.0))


@dataclass(frozen=True)
class RBFEnergyKernel:
    """An ARD RBF prior on the Lagrangian L(q, q̇) as a scalar energy kernel of one pair.

    θ = [log_ls (2n,), log_var]. Only ``lagrangian`` is defined (no kinetic/potential split), so
    the operator route gives torques and, by inspection, M̂, ĉ, ĝ.
    """

    n_joints: int

    @property
    def n_params(self) -> int:
        return 2 * self.n_joints + 1

    def init_params(self) -> np.ndarray:
        return np.zeros(self.n_params)

    def lagrangian(self, theta, q1, qd1, q2, qd2):
        theta = jnp.asarray(theta)
        x1 = jnp.concatenate([q1, qd1])
        x2 = jnp.concatenate([q2, qd2])
        return rbf(x1, x2, theta[:-1], theta[-1])
