"""The posterior's M̂, ĉ, ĝ collapsed into its finite feature space: trigonometric polynomials.

An energy kernel whose test-side dependence on every joint angle is a trigonometric polynomial of
known degree (LIP and lip-chain: the kinetic kernel is a product of squared factors
bs s s' + bc c c' + b0, degree 2 in each q_m; the potential kernel a product of such factors,
degree 1) gives a posterior mean whose energies have the same form, whatever the training data:
the training side of every kernel evaluation is contracted with α. So, exactly,

    M̂(q) = Σ_f C_M[f] Φ_f(q),   ĝ(q) = Σ_f C_g[f] Ψ_f(q),   Φ(q) = ⊗_m b_D(q_m)

with the per-joint basis b_D(q) = [1, cos q, sin q, …, cos Dq, sin Dq] (D = 2 for M̂, 1 for ĝ)
and F = (2D + 1)^n coefficients per entry, contracted with α once (:meth:`TrigReadout.of`).
ĉ follows from M̂ alone (the Lagrangian's kinetic part is ½ q̇ᵀM̂q̇): with D_l = ∂M̂/∂q_l (the
basis differentiated in joint l),

    ĉ(q, q̇) = Ṁ q̇ − ½ ∂/∂q (q̇ᵀ M̂ q̇) = Σ_l D_l q̇_l q̇ − ½ [q̇ᵀ D_i q̇]_i .

The coefficients come from the posterior itself: its M̂ and ĝ (a degree-1 polynomial is one of
degree 2) on the tensor grid of five equally spaced angles per joint, where the basis matrix is a
real DFT (orthogonal up to a diagonal), so the solve is exact to round-off; the readout is kept
only if it reproduces the posterior's M̂, ĉ, ĝ at random states to 1e-9 relative (else
:meth:`TrigReadout.of` returns None and the sample route stays). Both come from one batched call
of the sample route.

A readout costs O(n³ F) per state against O(n³ m) for the sample route over m training
samples, so it pays where F = 5^n is not far above m and not at n = 6 or 7 (15 625 and 78 125
coefficients per entry): :func:`pays` is that rule, F ≤ :data:`PAYS_RATIO` · m, set from
benchmarks/dynamics.py (m = 250: at n = 4, F/m = 2.5, the readout was 5× faster at one state and
2.6× at 1000 states; at n = 5, F/m = 12.5, still 2× faster at one state but 1.6× slower at 1000).
"""

from __future__ import annotations

import numpy as np

#: per-joint trigonometric degree of the posterior's M̂ and ĝ that the readout supports
KINETIC_DEGREE, POTENTIAL_DEGREE = 2, 1
#: relative agreement with the posterior's own M̂, ĉ, ĝ a readout must show to be used
ACCEPT_RTOL = 1e-9
#: the readout serves where F = 5^n ≤ PAYS_RATIO · m (see the module docstring for the measurement)
PAYS_RATIO = 4


def basis(q, degree: int) -> np.ndarray:
    """b_D(q) (…, 2D + 1) = [1, cos q, sin q, …, cos Dq, sin Dq]."""
    q = np.asarray(q, dtype=np.float64)
    cols = [np.ones_like(q)]
    for k in range(1, degree + 1):
        cols += [np.cos(k * q), np.sin(k * q)]
    return np.stack(cols, axis=-1)


def basis_derivative(q, degree: int) -> np.ndarray:
    """d b_D / dq (…, 2D + 1) = [0, −sin q, cos q, …, −D sin Dq, D cos Dq]."""
    q = np.asarray(q, dtype=np.float64)
    cols = [np.zeros_like(q)]
    for k in range(1, degree + 1):
        cols += [-k * np.sin(k * q), k * np.cos(k * q)]
    return np.stack(cols, axis=-1)


def n_features(n_joints: int, degree: int = KINETIC_DEGREE) -> int:
    """F = (2D + 1)^n, the coefficients per entry of M̂ (degree 2) or ĝ (degree 1)."""
    return (2 * degree + 1) ** n_joints


def pays(n_joints: int, n_train: int) -> bool:
    """Whether the readout is the cheaper route: F = 5^n coefficients per entry of M̂ at most
    :data:`PAYS_RATIO` times the m training samples the sample route sums over."""
    return n_features(n_joints) <= PAYS_RATIO * n_train


def grid(n_joints: int, degree: int) -> np.ndarray:
    """The (2D + 1)^n configurations of the tensor grid of 2D + 1 equally spaced angles per joint,
    joint 0 the slowest index (the order of :func:`product_features`)."""
    k = 2 * degree + 1
    axes = np.meshgrid(*([2.0 * np.pi * np.arange(k) / k] * n_joints), indexing="ij")
    return np.stack([a.reshape(-1) for a in axes], axis=1)


def product_features(factors) -> np.ndarray:
    """⊗_m factors[m] row by row: factors a list of n arrays (Q, K) → (Q, K^n), joint 0 slowest."""
    out = factors[0]
    for f in factors[1:]:
        out = (out[:, :, None] * f[:, None, :]).reshape(out.shape[0], -1)
    return out


def coefficients(values, n_joints: int, degree: int) -> np.ndarray:
    """C (F, …) with values[g] = Σ_f C[f] Φ_f(grid[g]) for values (F, …) sampled on :func:`grid`:
    the inverse of the per-joint basis matrix applied along every joint's grid axis."""
    k = 2 * degree + 1
    B_inv = np.linalg.inv(basis(2.0 * np.pi * np.arange(k) / k, degree))  # (K, K): rows samples → coefficients
    tail = values.shape[1:]
    C = values.reshape((k,) * n_joints + tail)
    for m in range(n_joints):
        C = np.moveaxis(np.tensordot(B_inv, C, axes=([1], [m])), 0, m)
    return C.reshape((k ** n_joints,) + tail)


def _in_chunks(fn, q, qd, chunk: int = 1024):
    """fn(q, qd) → arrays with a leading batch axis, in chunks of at most ``chunk`` rows, the last
    padded with copies of its final row so that every call has one shape (one compiled program)."""
    if len(q) <= chunk:
        return fn(q, qd)
    parts = []
    for start in range(0, len(q), chunk):
        a, b = q[start:start + chunk], qd[start:start + chunk]
        k = len(a)
        if k < chunk:
            a, b = (np.concatenate([x, np.repeat(x[-1:], chunk - k, axis=0)]) for x in (a, b))
        parts.append([np.asarray(x)[:k] for x in fn(a, b)])
    return tuple(np.concatenate(xs) for xs in zip(*parts))


class TrigReadout:
    """M̂, ĉ, ĝ of a fitted energy-kernel posterior from its trigonometric coefficients.

    ``C`` (F, n·n + n): the coefficients of M̂'s entries and of ĝ (a degree-1 polynomial is one of degree 2),
    so one matrix product of the features Φ(q) and of their n joint derivatives gives M̂, ĝ and
    every ∂M̂/∂q_l; built by :meth:`of`. :meth:`dynamics` takes states (Q, n)."""

    def __init__(self, C, n_joints: int):
        self.n = n = int(n_joints)
        self.C = np.ascontiguousarray(C)
        self._k = np.arange(1, KINETIC_DEGREE + 1, dtype=np.float64)
        self._variants = np.arange(n)

    @classmethod
    def of(cls, posterior, seed: int = 0):
        """The readout of ``posterior`` (a :class:`pdgp.gp.posterior.Posterior` whose kernel declares
        ``trig_degrees == (2, 1)``), or None when the kernel declares no such form or the readout
        does not reproduce the posterior's sample route at random states (relative
        :data:`ACCEPT_RTOL`)."""
        if getattr(posterior.kernel, "trig_degrees", None) != (KINETIC_DEGREE, POTENTIAL_DEGREE):
            return None
        n = posterior.n_joints
        q_grid = grid(n, KINETIC_DEGREE)  # ĝ's degree-1 polynomial is a degree-2 one too
        q_check, qd_check = np.random.default_rng(seed).uniform(-np.pi, np.pi, (2, 8, n))
        M, c, g = _in_chunks(posterior.sample_dynamics, np.concatenate([q_grid, q_check]),
                             np.concatenate([np.zeros_like(q_grid), qd_check]))
        G = len(q_grid)
        readout = cls(coefficients(np.concatenate([M[:G].reshape(G, n * n), g[:G]], axis=1), n, KINETIC_DEGREE), n)
        for a, b in zip(readout.dynamics(q_check, qd_check), (M[G:], c[G:], g[G:])):
            if not np.all(np.abs(a - b) <= ACCEPT_RTOL * max(1.0, float(np.abs(b).max()))):
                return None
        return readout

    def _terms(self, q, derivatives: bool):
        """Φ(q) C (Q, 1 + n·derivatives, n·n + n): row 0 the features, row 1 + l those with joint
        l's basis differentiated."""
        Q, n = q.shape
        K = 2 * KINETIC_DEGREE + 1
        kq = q[:, :, None] * self._k  # (Q, n, D)
        cos, sin = np.cos(kq), np.sin(kq)
        B = np.empty((Q, 1 + n * derivatives, n, K))
        B[:, :, :, 0] = 1.0
        B[:, :, :, 1::2] = cos[:, None]
        B[:, :, :, 2::2] = sin[:, None]
        if derivatives:
            v = self._variants
            B[:, 1 + v, v, 0] = 0.0
            B[:, 1 + v, v, 1::2] = -self._k * sin
            B[:, 1 + v, v, 2::2] = self._k * cos
        phi = B[:, :, 0]
        for m in range(1, n):
            phi = (phi[:, :, :, None] * B[:, :, m, None, :]).reshape(Q, B.shape[1], -1)
        return phi @ self.C

    def inertia(self, q) -> np.ndarray:
        """M̂(q) (Q, n, n) at states q (Q, n)."""
        n = self.n
        return self._terms(q, False)[:, 0, : n * n].reshape(-1, n, n)

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) (Q, n)."""
        return self._terms(q, False)[:, 0, self.n * self.n:]

    def dynamics(self, q, qd):
        """(M̂ (Q, n, n), ĉ (Q, n), ĝ (Q, n)) at states q, q̇ (Q, n)."""
        n = self.n
        T = self._terms(q, True)
        M = T[:, 0, : n * n].reshape(-1, n, n)
        Dv = T[:, 1:, : n * n].reshape(-1, n * n, n) @ qd[:, :, None]  # [Q, l·n + i] = (∂M/∂q_l q̇)_i
        Dv = Dv.reshape(-1, n, n)  # [Q, l, i]
        c = (qd[:, None, :] @ Dv)[:, 0] - 0.5 * (Dv @ qd[:, :, None])[:, :, 0]
        return M, c, T[:, 0, n * n:]


__all__ = ["ACCEPT_RTOL", "KINETIC_DEGREE", "PAYS_RATIO", "POTENTIAL_DEGREE", "TrigReadout", "basis", "coefficients", "grid",
           "n_features", "pays", "product_features"]
