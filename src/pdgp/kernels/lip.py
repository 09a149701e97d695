"""The Lagrangian Inspired Polynomial (LIP) energy kernel for n revolute joints.

Two independent GP priors, on the kinetic energy T(q, q̇) and the potential energy V(q)
(DESIGN.md §2, ref. [15] of the paper). With s_m = sin q_m, c_m = cos q_m and primes for the
second point of the pair:

    k_T(x, x') = Σ_i ( Σ_{k≤i} a_ik q̇_k q̇'_k )² · Π_{m≤i} ( bs_im s_m s'_m + bc_im c_m c'_m + b0_im )²
    k_V(x, x') = Π_m ( ps_m s_m s'_m + pc_m c_m c'_m + p0_m )

All weights are positive and log-parametrised: weight = exp(θ), and the documented default
initialisation is θ₀ = 0 (every weight 1). The flat vector θ has length
T + 3T + 3n with T = n(n+1)/2 (133 for n = 7), ordered exactly as in
shared/reference/README.md:

    θ[0:T]        a_ik, i = 1..n outer, k = 1..i inner
    θ[T:4T]       b as T rows (i outer, m = 1..i inner) × 3 columns (s, c, 0), row-major
    θ[4T:4T+3n]   p as n rows × 3 columns (s, c, 0)

Two ways to evaluate the same mathematics live here:

* ``kinetic`` / ``potential`` / ``lagrangian``: the scalar energy kernels on ONE pair of points.
  :mod:`pdgp.operators` differentiates them with JAX to get every physical quantity; that
  generic route is what any new energy kernel gets for free, and it is the reference the tests
  check the fast route against.
* ``torque_block`` / ``kinetic_cov`` / ``potential_cov`` / ``inertia_cov``: the same operators
  applied by hand to the LIP structure (quadratic in q̇ and q̇', a product of per-joint factors
  in q and q'), so a torque block costs O(n³) flops instead of nested autodiff (O(n⁵)–O(n⁶)).
  The derivation is written next to each function. They take per-point *features*
  (sin q, cos q, q̇, q̈) so the trigonometry of the training points is computed once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class LIPWeights(NamedTuple):
    """Positive LIP weights. ``a`` (n, n) lower-triangular (zeros above the diagonal),
    ``b`` (n, n, 3) with rows i, joints m ≤ i, columns (s, c, 0) (zeros for m > i),
    ``p`` (n, 3) columns (s, c, 0)."""

    a: jnp.ndarray
    b: jnp.ndarray
    p: jnp.ndarray


class Features(NamedTuple):
    """Per-point features the fast LIP formulas consume: sin q, cos q, q̇, q̈ (each (..., n))."""

    s: jnp.ndarray
    c: jnp.ndarray
    qd: jnp.ndarray
    qdd: jnp.ndarray


def features(X) -> Features:
    """Features of inputs X (..., 3n) = [q, q̇, q̈]."""
    X = jnp.asarray(X)
    n = X.shape[-1] // 3
    q = X[..., :n]
    return Features(jnp.sin(q), jnp.cos(q), X[..., n : 2 * n], X[..., 2 * n :])


def _exclusive_prod(v):
    """Π_{k≠m} v_k along the last axis, without division (prefix × suffix products), so a
    factor that is exactly zero is handled correctly."""
    ones = jnp.ones_like(v[..., :1])
    prefix = jnp.cumprod(jnp.concatenate([ones, v[..., :-1]], axis=-1), axis=-1)
    suffix = jnp.flip(
        jnp.cumprod(jnp.concatenate([ones, jnp.flip(v[..., 1:], -1)], axis=-1), axis=-1), -1
    )
    return prefix * suffix


@dataclass(frozen=True)
class LIPKernel:
    """LIP energy kernel for ``n_joints`` revolute joints (see module docstring).

    Hyper-parameters are a flat vector θ of length :attr:`n_params`; weights are exp(θ).
    Methods are pure functions of (θ, one pair of points) and can be ``vmap``-ped and ``jit``-ed.
    """

    n_joints: int

    def __post_init__(self):
        if int(self.n_joints) < 1:
            from pdgp.errors import PdgpError

            raise PdgpError(f"n_joints must be >= 1, got {self.n_joints}")

    # ------------------------------------------------------------------ parameters
    @property
    def n_tri(self) -> int:
        n = self.n_joints
        return n * (n + 1) // 2

    @property
    def n_params(self) -> int:
        """Length of θ: T velocity weights, 3T kinetic position weights, 3n potential weights."""
        return 4 * self.n_tri + 3 * self.n_joints

    def init_params(self) -> np.ndarray:
        """Documented default initialisation θ₀ = 0 (all weights equal to 1)."""
        return np.zeros(self.n_params)

    def param_names(self) -> list[str]:
        """Human-readable name of every entry of θ (1-based joint indices)."""
        n = self.n_joints
        tri = [(i, k) for i in range(n) for k in range(i + 1)]
        names = [f"a[{i+1},{k+1}]" for i, k in tri]
        names += [f"b{col}[{i+1},{m+1}]" for i, m in tri for col in ("s", "c", "0")]
        names += [f"p{col}[{m+1}]" for m in range(n) for col in ("s", "c", "0")]
        return names

    def weights(self, theta) -> LIPWeights:
        """Unpack θ into positive weights exp(θ) in matrix form (zeros where no weight exists)."""
        n, T = self.n_joints, self.n_tri
        theta = jnp.asarray(theta)
        ii, kk = np.tril_indices(n)  # row-major: i outer, k inner, as in the reference ordering
        w = jnp.exp(theta)
        a = jnp.zeros((n, n)).at[ii, kk].set(w[:T])
        b = jnp.zeros((n, n, 3)).at[ii, kk].set(w[T : 4 * T].reshape(T, 3))
        p = w[4 * T :].reshape(n, 3)
        return LIPWeights(a, b, p)

    @property
    def _mask(self) -> np.ndarray:
        """mask[i, m] = m ≤ i: which joints enter kinetic term i."""
        return np.tril(np.ones((self.n_joints, self.n_joints), dtype=bool))

    # ------------------------------------------------------------------ scalar energy kernels
    def kinetic(self, theta, q1, qd1, q2, qd2):
        """k_T for one pair of points (scalar)."""
        W = self.weights(theta)
        s1, c1, s2, c2 = jnp.sin(q1), jnp.cos(q1), jnp.sin(q2), jnp.cos(q2)
        f = W.b[..., 0] * (s1 * s2) + W.b[..., 1] * (c1 * c2) + W.b[..., 2]  # (i, m)
        h = jnp.prod(jnp.where(self._mask, f * f, 1.0), axis=1)
        u = W.a @ (qd1 * qd2)
        return jnp.sum(u * u * h)

    def potential(self, theta, q1, q2):
        """k_V for one pair of configurations (scalar)."""
        W = self.weights(theta)
        g = W.p[:, 0] * jnp.sin(q1) * jnp.sin(q2) + W.p[:, 1] * jnp.cos(q1) * jnp.cos(q2) + W.p[:, 2]
        return jnp.prod(g)

    def lagrangian(self, theta, q1, qd1, q2, qd2):
        """k_L = k_T + k_V: the kernel of L = T − V (independent priors)."""
        return self.kinetic(theta, q1, qd1, q2, qd2) + self.potential(theta, q1, q2)

    # ------------------------------------------------------------------ fast closed forms
    # Notation for one pair and kinetic term i (a = a_i, h = h_i = Π_m φ_m, φ_m = f_im²):
    #   u = Σ a_k q̇_k q̇'_k,  v' = Σ a_k q̇_k q̈'_k,  w = Σ a_k q̈_k q̈'_k,  z = Σ a_k q̈_k q̇'_k
    #   ∂h, ∂'h: gradients in q and q';  H_mm' = ∂_m ∂'_m' h;  D = q̇·∂,  D' = q̇'·∂'.
    # G'_l (u² h)  = 2 a_l q̇_l (h v' + u D'h) − u² ∂'_l h                      (kinetic_cov)
    # G_j G'_l (u² h) = 2 δ_jl a_l (h w + z D'h + Dh v' + u DD'h)
    #     + 2 a_j (h q̈'_j + D'h q̇'_j) a_l q̈_l
    #     + 2 [a_j (Dh q̈'_j + DD'h q̇'_j) − ∂_j h v' − u (H q̇')_j] a_l q̇_l
    #     − 2 a_j q̇'_j (z ∂'_l h + u (Hᵀ q̇)_l) + u² H_jl                          (torque_block)

    def _kinetic_factors(self, W, s1, c1, s2, c2, second_order: bool):
        """h, ∂h, ∂'h (and H) for every kinetic term, from per-joint factors f_im."""
        mask = self._mask
        bs, bc, b0 = W.b[..., 0], W.b[..., 1], W.b[..., 2]
        f = bs * (s1 * s2) + bc * (c1 * c2) + b0  # (i, m)
        f_q = bs * (c1 * s2) - bc * (s1 * c2)  # ∂f/∂q_m
        f_p = bs * (s1 * c2) - bc * (c1 * s2)  # ∂f/∂q'_m
        phi = jnp.where(mask, f * f, 1.0)
        phi_q = jnp.where(mask, 2.0 * f * f_q, 0.0)
        phi_p = jnp.where(mask, 2.0 * f * f_p, 0.0)
        ex1 = _exclusive_prod(phi)
        h = jnp.prod(phi, axis=-1)
        dh = ex1 * phi_q
        dph = ex1 * phi_p
        if not second_order:
            return h, dh, dph, None
        n = self.n_joints
        eye = np.eye(n, dtype=bool)
        f_qp = bs * (c1 * c2) + bc * (s1 * s2)
        phi_qp = jnp.where(mask, 2.0 * (f_q * f_p + f * f_qp), 0.0)
        # ex2[i, m, m'] = Π_{k ≠ m, m'} φ_ik: exclusive product of φ with entry m set to one.
        ex2 = _exclusive_prod(jnp.where(eye, 1.0, phi[..., None, :]))
        H = jnp.where(eye, (ex1 * phi_qp)[..., :, None], ex2 * phi_q[..., :, None] * phi_p[..., None, :])
        return h, dh, dph, H

    def _potential_factors(self, W, s1, c1, s2, c2, second_order: bool):
        ps, pc, p0 = W.p[:, 0], W.p[:, 1], W.p[:, 2]
        g = ps * s1 * s2 + pc * c1 * c2 + p0
        g_p = ps * s1 * c2 - pc * c1 * s2
        ex1 = _exclusive_prod(g)
        if not second_order:
            return ex1 * g_p, None
        g_q = ps * c1 * s2 - pc * s1 * c2
        g_qp = ps * c1 * c2 + pc * s1 * s2
        n = self.n_joints
        eye = np.eye(n, dtype=bool)
        ex2 = _exclusive_prod(jnp.where(eye, 1.0, g[None, :]))
        HV = jnp.where(eye, jnp.diag(ex1 * g_qp), ex2 * g_q[:, None] * g_p[None, :])
        return ex1 * g_p, HV

    def torque_block(self, theta, f1: Features, f2: Features):
        """K_jl = G_j G'_l k_L for one pair, (n, n), in closed form (see derivation above)."""
        W = self.weights(theta)
        a = W.a
        h, dh, dph, H = self._kinetic_factors(W, f1.s, f1.c, f2.s, f2.c, True)
        qd1, qdd1, qd2, qdd2 = f1.qd, f1.qdd, f2.qd, f2.qdd
        u = a @ (qd1 * qd2)
        v = a @ (qd1 * qdd2)
        w = a @ (qdd1 * qdd2)
        z = a @ (qdd1 * qd2)
        Dh = dh @ qd1
        Dph = dph @ qd2
        Hq2 = H @ qd2  # (i, j): (H q̇')_j
        Hq1 = jnp.einsum("imk,m->ik", H, qd1)  # (i, l): (Hᵀ q̇)_l
        DDh = Hq2 @ qd1
        beta = a * qd1  # a_l q̇_l
        gamma = a * qdd1  # a_l q̈_l
        aq2 = a * qd2  # a_j q̇'_j
        diag = 2.0 * jnp.sum(a * (h * w + z * Dph + Dh * v + u * DDh)[:, None], axis=0)
        left1 = a * (h[:, None] * qdd2 + Dph[:, None] * qd2)
        left2 = a * (Dh[:, None] * qdd2 + DDh[:, None] * qd2) - dh * v[:, None] - u[:, None] * Hq2
        right3 = z[:, None] * dph + u[:, None] * Hq1
        KT = (
            jnp.diag(diag)
            + 2.0 * jnp.einsum("ij,il->jl", left1, gamma)
            + 2.0 * jnp.einsum("ij,il->jl", left2, beta)
            - 2.0 * jnp.einsum("ij,il->jl", aq2, right3)
            + jnp.einsum("i,ijl->jl", u * u, H)
        )
        _, HV = self._potential_factors(W, f1.s, f1.c, f2.s, f2.c, True)
        return KT + HV

    def kinetic_cov(self, theta, q1, qd1, f2: Features):
        """Cov(T(q1, q̇1), τ_l(x2)) = G'_l k_T, (n,). q1 raw so JAX can differentiate in it."""
        W = self.weights(theta)
        a = W.a
        s1, c1 = jnp.sin(q1), jnp.cos(q1)
        h, _, dph, _ = self._kinetic_factors(W, s1, c1, f2.s, f2.c, False)
        u = a @ (qd1 * f2.qd)
        v = a @ (qd1 * f2.qdd)
        Dph = dph @ f2.qd
        return jnp.sum(2.0 * a * qd1 * (h * v + u * Dph)[:, None] - (u * u)[:, None] * dph, axis=0)

    def potential_cov(self, theta, q1, f2: Features):
        """Cov(V(q1), τ_l(x2)) = +∂k_V/∂q'_l (τ contains +∂V/∂q), (n,)."""
        W = self.weights(theta)
        dV, _ = self._potential_factors(W, jnp.sin(q1), jnp.cos(q1), f2.s, f2.c, False)
        return dV

    def inertia_cov(self, theta, q1, f2: Features):
        """Cov(M_jk(q1), τ_l(x2)) = ∂²/∂q̇_j∂q̇_k G'_l k_T, shape (n, n, n) indexed [j, k, l];
        symmetric in (j, k) by construction. From kinetic_cov:
        Σ_i 2 a_l h (δ_lj a_k q̈'_k + δ_lk a_j q̈'_j) + 2 a_l D'h (δ_lj a_k q̇'_k + δ_lk a_j q̇'_j)
            − 2 a_j q̇'_j a_k q̇'_k ∂'_l h."""
        W = self.weights(theta)
        a = W.a
        h, _, dph, _ = self._kinetic_factors(W, jnp.sin(q1), jnp.cos(q1), f2.s, f2.c, False)
        Dph = dph @ f2.qd
        r = a * (2.0 * h[:, None] * f2.qdd + 2.0 * Dph[:, None] * f2.qd)  # (i, k)
        P = jnp.einsum("il,ik->lk", a, r)  # Σ_i a_il r_ik: term δ_lj (first index j = l)
        eye = jnp.eye(self.n_joints)
        # A[j, k, l] = δ_lj P[l, k] + δ_lk P[l, j]
        A = jnp.einsum("jl,lk->jkl", eye, P) + jnp.einsum("kl,lj->jkl", eye, P)
        aq = a * f2.qd
        A = A - 2.0 * jnp.einsum("ij,ik,il->jkl", aq, aq, dph)
        return A
