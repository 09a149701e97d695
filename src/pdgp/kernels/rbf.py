"""Squared-exponential (RBF) kernels with ARD lengthscales (paper eq. 10).

    k(x, x') = λ · exp( − Σ_d (x_d − x'_d)² / ℓ_d² )

(no factor ½ in the exponent, as in DESIGN.md; scikit-learn's ``RBF(length_scale=ℓ_sk)`` equals
this kernel with ℓ_sk = ℓ/√2). Parameters are log-parametrised: λ = exp(log_var),
ℓ_d = exp(log_ls[d]).

Two uses:

* :class:`RBFKernel` — the single-output baseline of the paper (eq. 9): one independent GP per
  joint on the raw 3n inputs, each with its own lengthscales, signal variance and noise.
* :class:`RBFEnergyKernel` — an RBF prior on the Lagrangian L(q, q̇) (no structure), a scalar
  energy kernel of one pair: :mod:`pdgp.gp.operators` turns it into a multi-output torque kernel and
  gives it M̂, ĉ, ĝ and energies for free. It is there to show that the operator route is
  kernel-agnostic (and is used by the tests); it is not the paper's baseline.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pdgp.kernels.base import EnergyKernel, Kernel


def rbf(x1, x2, log_ls, log_var):
    """ARD squared-exponential on one pair of points (scalar)."""
    d = (x1 - x2) * jnp.exp(-log_ls)
    return jnp.exp(log_var - jnp.sum(d * d))


@functools.partial(jax.jit, static_argnums=0)
def _training_gram(kern, theta, X):
    return kern.gram(theta, X)


@dataclass(frozen=True)
class RBFKernel(Kernel):
    """Per-joint ARD RBF kernels on x = [q, q̇, q̈] ∈ R^{3n} (the paper's baseline).

    Hyper-parameters per joint j: ``log_ls[j]`` (3n,), ``log_var[j]``, ``log_noise[j]`` (noise std).
    Flat vector layout (length n(3n+2)): [log_ls (n·3n, joint-major), log_var (n), log_noise (n)];
    as a :class:`~pdgp.kernels.base.Kernel`, θ is the first n(3n+1) entries (the noise is the
    estimator's). The torque Gram is block-diagonal (independent joints); M̂, ĉ, ĝ come by
    inspection (the protocol's defaults), M̂ not symmetric in general.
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

    # ------------------------------------------------------------------ the kernel protocol
    @property
    def n_theta(self) -> int:
        return self.n_joints * (self.n_inputs + 1)

    def theta_names(self) -> list[str]:
        n, d = self.n_joints, self.n_inputs
        return [f"log_ls[{j+1},{k+1}]" for j in range(n) for k in range(d)] + [f"log_var[{j+1}]" for j in range(n)]

    def named_weights(self, theta) -> dict:
        log_ls, log_var, _ = self.unpack(theta)
        return {"lengthscales": np.exp(np.asarray(log_ls)), "signal_variance": np.exp(np.asarray(log_var))}

    def initial_params(self, X, Y, log_noise=None):
        """(θ₀, log σ₀) from :meth:`init_params`; a given ``log_noise`` replaces the noise."""
        p = self.init_params(X, Y)
        n = self.n_joints
        return p[:-n], (p[-n:] if log_noise is None else np.asarray(log_noise, dtype=np.float64))

    def initial_theta(self, X, Y) -> np.ndarray:
        return self.initial_params(X, Y)[0]

    def gram(self, theta, X1, X2=None):
        """Block-diagonal joint-major K(X1, X2): K[(j, a), (l, b)] = δ_jl k^j(x_a, x_b)."""
        X2 = X1 if X2 is None else X2
        Ks = jax.vmap(lambda j: self.gram_joint(theta, j, X1, X2))(jnp.arange(self.n_joints))
        return jax.scipy.linalg.block_diag(*[Ks[j] for j in range(self.n_joints)])

    def training_gram(self, theta, X):
        """K(X, X) in one compiled program per kernel and shape (XLA's default options, as the
        RBF predictors), not op by op: each of the Gram's ~25 operations was a program of its
        own, compiled in every process (too quick to be kept by the persistent cache)."""
        return _training_gram(self, theta, X)

    def prior_diag(self, theta, Xs):
        log_var = self.unpack(theta)[1]
        return jnp.broadcast_to(jnp.exp(log_var), (Xs.shape[0], self.n_joints))

    def cross_gram(self, theta, X1, X2):
        """Block diagonal over joints (joint j's block is its own Gram), built by a mask."""
        X1, X2 = jnp.asarray(X1), jnp.asarray(X2)
        n, N1, N2 = self.n_joints, X1.shape[0], X2.shape[0]
        Ks = jax.vmap(lambda j: self.gram_joint(theta, j, X1, X2))(jnp.arange(n))  # (n, N1, N2)
        G = jnp.eye(n)[:, None, :, None] * Ks[:, :, None, :]  # (j, a, l, b)
        return G.reshape(n * N1, n * N2)

    def inducing_gram(self, theta, Z):
        K = self.cross_gram(theta, Z, Z)
        return 0.5 * (K + K.T)

    def torque_blocks(self, theta):
        n = self.n_joints

        def cross(X, x):
            k = jax.vmap(lambda j: jax.vmap(lambda xa: self.scalar(theta, j, xa, x))(X))(jnp.arange(n))
            return jax.vmap(jnp.diag)(k.T)

        def diag(X):
            k = jnp.exp(self.unpack(theta)[1])
            return jnp.broadcast_to(jnp.diag(k), (X.shape[0], n, n))

        return diag, cross

    def nll(self, theta, log_noise, X, Y):
        """Σ_j of each joint's own GP marginal likelihood (independent GPs)."""
        from pdgp.gp import exact as gp

        Ks = jax.vmap(lambda j: self.gram_joint(theta, j, X, X))(jnp.arange(self.n_joints))
        return jnp.sum(jax.vmap(gp.nll)(Ks, Y.T, jnp.exp(2.0 * log_noise)))

    def torque_maps(self, theta, Xs, X):
        n = self.n_joints
        Ks = jax.vmap(lambda j: self.gram_joint(theta, j, Xs, X))(jnp.arange(n))  # (n, Q, m)
        eye = jnp.eye(n)
        A = eye[None, :, :, None] * jnp.transpose(Ks, (1, 0, 2))[:, :, None, :]  # (Q, j, l, m)
        return A.reshape(Xs.shape[0], n, n * X.shape[0])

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
class RBFEnergyKernel(EnergyKernel):
    """An ARD RBF prior on the Lagrangian L(q, q̇) as a scalar energy kernel of one pair.

    θ = [log_ls (2n,), log_var]. Only ``lagrangian`` is defined (no kinetic/potential split), so
    the operator route gives the torque kernel and M̂, ĉ, ĝ through the posterior Lagrangian
    (:class:`~pdgp.kernels.base.EnergyKernel`; M̂ symmetric, the inertia at rest).
    """

    n_joints: int

    @property
    def n_params(self) -> int:
        return 2 * self.n_joints + 1

    def init_params(self) -> np.ndarray:
        return np.zeros(self.n_params)

    def theta_names(self) -> list[str]:
        n = self.n_joints
        return [f"log_ls_q[{k+1}]" for k in range(n)] + [f"log_ls_qd[{k+1}]" for k in range(n)] + ["log_var"]

    def named_weights(self, theta) -> dict:
        theta = np.asarray(theta)
        return {"lengthscales": np.exp(theta[:-1]), "signal_variance": np.exp(theta[-1:])}

    def initial_theta(self, X, Y) -> np.ndarray:
        """Lengthscales ℓ_d = √(2n)·std of q and q̇ (floored at 1e-3), then the signal variance
        that makes the mean prior torque variance equal the mean torque variance of the data."""
        X = np.asarray(X, dtype=np.float64)
        n = self.n_joints
        sd = np.maximum(X[:, : 2 * n].std(axis=0), 1e-3)
        theta = np.concatenate([np.log(np.sqrt(2 * n) * sd), [0.0]])
        prior = float(np.mean(np.asarray(jax.jit(self.prior_diag)(jnp.asarray(theta), jnp.asarray(X[:20])))))
        target = float(np.mean(np.maximum(np.asarray(Y, dtype=np.float64).var(axis=0), 1e-12)))
        theta[-1] = np.log(target / prior) if np.isfinite(prior) and prior > 0 else 0.0
        return theta

    def lagrangian(self, theta, q1, qd1, q2, qd2):
        theta = jnp.asarray(theta)
        x1 = jnp.concatenate([q1, qd1])
        x2 = jnp.concatenate([q2, qd2])
        return rbf(x1, x2, theta[:-1], theta[-1])
