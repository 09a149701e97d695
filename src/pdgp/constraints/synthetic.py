"""Synthetic constrained-learning problems with a known finite feature map (tests, benchmarks).

A linear-in-features model stands in for the GP: F features with weights w, training outputs
y = Φᵀ w + noise with Φ (F, P), so K = ΦᵀΦ, and an "inertia" M(q) = Σ_f w_f b_f(q) E_f with fixed
symmetric E_f and smooth scalar b_f(q) (a constant feature carries a positive multiple of I, the
others random Fourier features). The GP's estimate of M at q is M̂(q) = Σ_f (Φα)_f b_f(q) E_f, i.e.
maps A(q)[i, j, :] = Σ_f b_f(q) E_f[i, j] Φ[f, :], which lie in range(K) exactly as a GP's do.
With few noisy samples α* gives indefinite M̂ at some q although the true M is positive definite.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pdgp.constraints.problem import DEFAULT_MARGIN, Problem, make_problem


@dataclass(frozen=True)
class SyntheticModel:
    """Feature-model problem generator; `maps_at(q)` gives A (Q, n, n, P) at any configurations."""

    phi: np.ndarray  # (F, P)
    basis: np.ndarray  # (F, n, n)
    freqs: np.ndarray  # (F, n)
    phases: np.ndarray  # (F,)
    targets: np.ndarray  # (P,)
    noise: float
    lower: np.ndarray
    upper: np.ndarray

    @property
    def n_joints(self) -> int:
        return self.basis.shape[1]

    def gram(self) -> np.ndarray:
        return self.phi.T @ self.phi

    def features(self, q: np.ndarray) -> np.ndarray:
        """b_f(q) for q (Q, n) -> (Q, F); feature 0 is the constant 1."""
        b = np.cos(q @ self.freqs.T + self.phases[None, :])
        b[:, 0] = 1.0
        return b

    def maps_at(self, q) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        b = self.features(q)  # (Q, F)
        f, n = self.basis.shape[0], self.n_joints
        # (Q, n², F) @ (F, P): one matrix product (einsum's default path is 50× slower here).
        c = b[:, None, :] * self.basis.reshape(f, n * n).T[None, :, :]
        return (c.reshape(-1, f) @ self.phi).reshape(q.shape[0], n, n, self.phi.shape[1])

    def problem(self, q, margin: float = DEFAULT_MARGIN) -> Problem:
        return make_problem(self.gram(), self.targets, self.noise, self.maps_at(q), margin)


def make_synthetic(
    n: int = 3,
    n_params: int = 60,
    n_features: int = 80,
    noise: float = 0.05,
    offset: float = 1.0,
    spread: float = 0.6,
    seed: int = 0,
) -> SyntheticModel:
    """A random synthetic problem; `offset` is the constant inertia part, `spread` the variation.

    The true weights are w = (offset, spread·N(0, 1/F)...), so the true M(q) stays near offset·I;
    the prior on w is N(0, I), which is why few noisy samples give estimates far from the truth.
    """
    rng = np.random.default_rng(seed)
    phi = rng.standard_normal((n_features, n_params))
    basis = rng.standard_normal((n_features, n, n)) / np.sqrt(n)
    basis = 0.5 * (basis + np.swapaxes(basis, 1, 2))
    basis[0] = np.eye(n)
    freqs = rng.standard_normal((n_features, n))
    phases = rng.uniform(0, 2 * np.pi, n_features)
    w = spread * rng.standard_normal(n_features) / np.sqrt(n_features)
    w[0] = offset
    y = phi.T @ w + np.sqrt(noise) * rng.standard_normal(n_params)
    lower = -np.pi * np.ones(n)
    upper = np.pi * np.ones(n)
    return SyntheticModel(phi, basis, freqs, phases, y, noise, lower, upper)
