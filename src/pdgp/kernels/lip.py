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
  :mod:`pdgp.gp.operators` differentiates them with JAX to get every physical quantity; that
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

import jax
import jax.numpy as jnp
import numpy as np

from pdgp.errors import PdgpError
from pdgp.gp import operators
from pdgp.kernels.base import EnergyKernel
from pdgp.kernels.lip_init import lip_init_params, lip_revive_dead_terms
from pdgp.kernels.point_features import Features, features, pair_features


class LIPWeights(NamedTuple):
    """Positive LIP weights. ``a`` (n, n) lower-triangular (zeros above the diagonal),
    ``b`` (n, n, 3) with rows i, joints m ≤ i, columns (s, c, 0) (zeros for m > i),
    ``p`` (n, 3) columns (s, c, 0)."""

    a: jnp.ndarray
    b: jnp.ndarray
    p: jnp.ndarray


def _exclusive_prod(v):
    """[Π_{k≠m} v_k for m] along the FIRST axis, without division (prefix × suffix products), so
    a factor that is exactly zero is handled correctly. Unrolled over the small static axis."""
    n = v.shape[0]
    one = jnp.ones_like(v[0])
    prefix = [one]
    for k in range(n - 1):
        prefix.append(prefix[-1] * v[k])
    suffix = [one]
    for k in range(n - 1, 0, -1):
        suffix.append(suffix[-1] * v[k])
    suffix = suffix[::-1]
    return jnp.stack([prefix[k] * suffix[k] for k in range(n)])


def _pairwise_exclusive_prod(v):
    """E[m, m'] = Π_{k≠m, m'} v_k along the first axis (E[m, m] = Π_{k≠m} v_k), no division."""
    d = v.shape[0]
    eye = np.eye(d, dtype=bool).reshape(d, d, *([1] * (v.ndim - 1)))
    rep = jnp.where(eye, 1.0, v[None])  # row m: v with entry m replaced by one
    return jnp.moveaxis(_exclusive_prod(jnp.moveaxis(rep, 1, 0)), 0, 1)


def _mixed_hessian_of_product(g, g_q, g_p, g_qp):
    """For Φ = Π_m g_m(q_m, q'_m): (Φ, ∂Φ/∂q (d, …), ∂Φ/∂q' (d, …), ∂²Φ/∂q∂q' (d, d, …))."""
    d = g.shape[0]
    ex1 = _exclusive_prod(g)
    phi = ex1[0] * g[0]
    ex2 = _pairwise_exclusive_prod(g)
    eye = np.eye(d, dtype=bool).reshape(d, d, *([1] * (g.ndim - 1)))
    H = jnp.where(eye, (ex1 * g_qp)[:, None], ex2 * g_q[:, None] * g_p[None, :])
    return phi, ex1 * g_q, ex1 * g_p, H


_TINY = 1e-100
#: samples per chunk of an informative-subset candidate column K(X, x_a) (:meth:`LIPKernel.torque_blocks`)
SUBSET_CROSS_CHUNK = 128


def _floor(f):
    """f with |f| floored at _TINY (sign kept), so quotients by a per-joint factor stay finite."""
    return jnp.where(jnp.abs(f) < _TINY, jnp.where(f < 0, -_TINY, _TINY), f)


def _bw(w, nb):
    """Weights (d,) → (d, 1, …, 1) to broadcast against (d, *batch) with nb batch axes."""
    return jnp.reshape(w, w.shape + (1,) * nb)


def _term_factors(W, i, s1, c1, s2, c2, nb):
    """(f, f_q, f_p, f_qp) of kinetic term i on its d = i + 1 joints, f floored (``_floor``)."""
    d = i + 1
    bs, bc, b0 = (_bw(W.b[i, :d, col], nb) for col in range(3))
    s1, c1, s2, c2 = s1[:d], c1[:d], s2[:d], c2[:d]
    f = _floor(bs * (s1 * s2) + bc * (c1 * c2) + b0)
    return f, bs * (c1 * s2) - bc * (s1 * c2), bs * (s1 * c2) - bc * (c1 * s2), bs * (c1 * c2) + bc * (s1 * s2)


@dataclass(frozen=True)
class LIPKernel(EnergyKernel):
    """LIP energy kernel for ``n_joints`` revolute joints (see module docstring).

    Hyper-parameters are a flat vector θ of length :attr:`n_params`; weights are exp(θ).
    Methods are pure functions of (θ, one pair of points) and can be ``vmap``-ped and ``jit``-ed.
    The closed forms below (``torque_block``, ``kinetic_cov``, ``potential_cov``,
    ``inertia_cov``, ``dynamics_constants``, ``posterior_dynamics``) replace the autodiff route
    of :class:`~pdgp.kernels.base.EnergyKernel` wherever :mod:`pdgp.gp.operators` finds them.
    """

    n_joints: int

    lean = True
    revivable = True

    def __post_init__(self):
        if int(self.n_joints) < 1:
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

    def theta_names(self) -> list[str]:
        return self.param_names()

    def named_weights(self, theta) -> dict:
        """{"a", "b", "p"}: the positive weights in matrix form (see :class:`LIPWeights`)."""
        W = self.weights(theta)
        return {"a": np.asarray(W.a), "b": np.asarray(W.b), "p": np.asarray(W.p)}

    # ------------------------------------------------------------------ covariance, closed form
    def prior_diag(self, theta, Xs):
        f = features(Xs)
        return jnp.diagonal(self.torque_block(theta, f, f), axis1=0, axis2=1)  # (Q, n)

    def cross_gram(self, theta, X1, X2):
        f1, f2 = pair_features(jnp.asarray(X1), jnp.asarray(X2))
        n, N1, N2 = self.n_joints, X1.shape[0], X2.shape[0]
        B = self.torque_block(theta, f1, f2)  # (n, n, N1, N2)
        return jnp.transpose(B, (0, 2, 1, 3)).reshape(n * N1, n * N2)

    def torque_blocks(self, theta):
        """The closed form :meth:`torque_block`; a candidate column in chunks of
        :data:`SUBSET_CROSS_CHUNK` samples (their intermediates stay in cache: one pass over all N
        ran 2× slower), the tail chunk padded with copies of X[0]."""
        n = self.n_joints

        def cross(X, x):
            N, chunk = X.shape[0], SUBSET_CROSS_CHUNK
            fx = Features(*(v[:, None] for v in features(x)))
            if N <= chunk:
                return jnp.moveaxis(self.torque_block(theta, features(X), fx), -1, 0)
            nb = -(-N // chunk)
            Xp = jnp.concatenate([X, jnp.broadcast_to(X[:1], (nb * chunk - N, X.shape[1]))])
            blocks = jax.lax.map(lambda Xc: jnp.moveaxis(self.torque_block(theta, features(Xc), fx), -1, 0),
                                 Xp.reshape(nb, chunk, -1))
            return blocks.reshape(nb * chunk, n, n)[:N]

        def diag(X):
            f = features(X)
            return jnp.moveaxis(self.torque_block(theta, f, f), -1, 0)

        return diag, cross

    def initial_params(self, X, Y, log_noise=None):
        """Data-driven (θ₀, log σ₀): :func:`pdgp.kernels.lip_init.lip_init_params`."""
        p = lip_init_params(self, X, Y, log_noise=log_noise)
        return p[: self.n_params], p[self.n_params :]

    def initial_theta(self, X, Y) -> np.ndarray:
        return self.initial_params(X, Y)[0]

    def subset_theta(self, X, Y) -> np.ndarray:
        """The documented θ₀ = 0: one physics prior picks the subset, whatever the data."""
        return self.init_params()

    def revive(self, theta, X, noise_var, nll_of_theta, current_nll=None):
        """:func:`pdgp.kernels.lip_init.lip_revive_dead_terms`."""
        return lip_revive_dead_terms(self, theta, X, noise_var, nll_of_theta, current_nll=current_nll)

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
        u = jnp.sum(W.a * (qd1 * qd2), axis=-1)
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
    # Notation for one pair and kinetic term i (a = a_i, h = h_i = Π_{m≤i} φ_m, φ_m = f_im²):
    #   u = Σ a_k q̇_k q̇'_k,  v' = Σ a_k q̇_k q̈'_k,  w = Σ a_k q̈_k q̈'_k,  z = Σ a_k q̈_k q̇'_k
    #   ∂h, ∂'h: gradients in q and q';  H_mm' = ∂_m ∂'_m' h;  D = q̇·∂,  D' = q̇'·∂'.
    # G'_l (u² h)  = 2 a_l q̇_l (h v' + u D'h) − u² ∂'_l h                      (kinetic_cov)
    # G_j G'_l (u² h) = 2 δ_jl a_l (h w + z D'h + Dh v' + u DD'h)
    #     + 2 a_j (h q̈'_j + D'h q̇'_j) a_l q̈_l
    #     + 2 [a_j (Dh q̈'_j + DD'h q̇'_j) − ∂_j h v' − u (H q̇')_j] a_l q̇_l
    #     − 2 a_j q̇'_j (z ∂'_l h + u (Hᵀ q̇)_l) + u² H_jl                          (torque_block)
    # Term i involves joints 1..i only, so it is computed on those d = i joints and added into the
    # leading d × d block: Σ_d d³ ≈ n⁴/4 work per pair instead of n⁴.
    # All closed forms take features (n, *batch) and broadcast over the batch axes, so the same
    # code is the one-pair function and, with pair_features, the whole Gram matrix.

    def _kin_term(self, W, i, s1, c1, s2, c2, second_order):
        d = i + 1
        nb = s1.ndim - 1
        bs, bc, b0 = (_bw(W.b[i, :d, col], nb) for col in range(3))
        s1, c1, s2, c2 = s1[:d], c1[:d], s2[:d], c2[:d]
        f = bs * (s1 * s2) + bc * (c1 * c2) + b0
        f_q = bs * (c1 * s2) - bc * (s1 * c2)  # ∂f/∂q_m
        f_p = bs * (s1 * c2) - bc * (c1 * s2)  # ∂f/∂q'_m
        phi, phi_q, phi_p = f * f, 2.0 * f * f_q, 2.0 * f * f_p
        if not second_order:
            ex1 = _exclusive_prod(phi)
            return ex1[0] * phi[0], ex1 * phi_q, ex1 * phi_p, None
        f_qp = bs * (c1 * c2) + bc * (s1 * s2)
        phi_qp = 2.0 * (f_q * f_p + f * f_qp)
        return _mixed_hessian_of_product(phi, phi_q, phi_p, phi_qp)

    def _potential_terms(self, W, s1, c1, s2, c2, second_order):
        nb = s1.ndim - 1
        ps, pc, p0 = (_bw(W.p[:, col], nb) for col in range(3))
        g = ps * s1 * s2 + pc * c1 * c2 + p0
        g_q = ps * c1 * s2 - pc * s1 * c2
        g_p = ps * s1 * c2 - pc * c1 * s2
        if not second_order:
            return _exclusive_prod(g) * g_p, None
        g_qp = ps * c1 * c2 + pc * s1 * s2
        _, _, dV, HV = _mixed_hessian_of_product(g, g_q, g_p, g_qp)
        return dV, HV

    def torque_block(self, theta, f1: Features, f2: Features):
        """K_jl = G_j G'_l k_L in closed form, shape (n, n, *batch) (see derivation above).

        With one pair (features (n,)) this is the (n, n) block; with :func:`pair_features` it is
        every block of a Gram matrix at once, (n, n, N1, N2).

        Speed comes from the product structure: for h = Π_m φ_m the mixed Hessian is
        rank one plus diagonal, H = h (ρ ρ'ᵀ + diag κ) with ρ_m = ∂_m φ_m / φ_m,
        ρ'_m = ∂'_m φ_m / φ_m, κ_m = ∂_m∂'_m φ_m / φ_m − ρ_m ρ'_m — so every term of the block is
        a diagonal plus a few outer products, O(n³) per pair in total with no n × n × n
        intermediates. A factor f = 0 would divide by zero, so |f| is floored at ``_TINY``
        (1e-100): results change by O(1e-100) there and nowhere else."""
        W = self.weights(theta)
        n = self.n_joints
        nb = f1.s.ndim - 1
        batch = jnp.broadcast_shapes(f1.s.shape[1:], f2.s.shape[1:])
        lefts, rights = [], []
        diag = jnp.zeros((n,) + batch)

        def pad(x, d):  # (d, …) → (n, …), zeros for the joints a term does not involve
            x = jnp.broadcast_to(x, (d,) + batch)
            return x if d == n else jnp.pad(x, [(0, n - d)] + [(0, 0)] * nb)

        # potential energy: k_V = Π g_m, its mixed Hessian is k_V (ρ ρ'ᵀ + diag κ)
        ps, pc, p0 = (_bw(W.p[:, col], nb) for col in range(3))
        s1, c1, s2, c2 = f1.s, f1.c, f2.s, f2.c
        g = _floor(ps * s1 * s2 + pc * c1 * c2 + p0)
        rq = (ps * c1 * s2 - pc * s1 * c2) / g
        rp = (ps * s1 * c2 - pc * c1 * s2) / g
        kV = jnp.prod(g, axis=0)
        lefts.append(kV * rq)
        rights.append(rp)
        diag = diag + kV * ((ps * c1 * c2 + pc * s1 * s2) / g - rq * rp)

        for i in range(n):
            d = i + 1
            a = _bw(W.a[i, :d], nb)
            qd1, qdd1, qd2, qdd2 = f1.qd[:d], f1.qdd[:d], f2.qd[:d], f2.qdd[:d]
            f, f_q, f_p, f_qp = _term_factors(W, i, f1.s, f1.c, f2.s, f2.c, nb)
            h = jnp.prod(f * f, axis=0)  # φ = f², so ρ = 2 f_q / f, κ = 2 f_qp / f − ρ ρ' / 2
            rq = 2.0 * f_q / f
            rp = 2.0 * f_p / f
            kap = 2.0 * f_qp / f - 0.5 * rq * rp
            u = jnp.sum(a * qd1 * qd2, 0)
            v = jnp.sum(a * qd1 * qdd2, 0)
            w = jnp.sum(a * qdd1 * qdd2, 0)
            z = jnp.sum(a * qdd1 * qd2, 0)
            Sq1 = jnp.sum(rq * qd1, 0)  # ρ·q̇
            Sp2 = jnp.sum(rp * qd2, 0)  # ρ'·q̇'
            Dh, Dph = h * Sq1, h * Sp2
            Hq2 = h * (rq * Sp2 + kap * qd2)  # (H q̇')_j
            Hq1 = h * (rp * Sq1 + kap * qd1)  # (Hᵀ q̇)_l
            DDh = h * (Sq1 * Sp2 + jnp.sum(kap * qd1 * qd2, 0))
            uu = u * u
            diag = diag + pad(2.0 * a * (h * w + z * Dph + Dh * v + u * DDh) + uu * h * kap, d)
            pairs = (
                (2.0 * a * (h * qdd2 + Dph * qd2), a * qdd1),
                (2.0 * (a * (Dh * qdd2 + DDh * qd2) - h * rq * v - u * Hq2), a * qd1),
                (-2.0 * a * qd2, z * h * rp + u * Hq1),
                (uu * h * rq, rp),
            )
            for left, right in pairs:
                lefts.append(pad(left, d))
                rights.append(pad(right, d))
        # a plain chain of elementwise multiply-adds: XLA fuses it into one loop over the output,
        # where a stacked (R, n, n, …) product would be materialised first
        eye = np.eye(n).reshape(n, n, *([1] * nb))
        K = eye * diag[None]
        for left, right in zip(lefts, rights):
            K = K + left[:, None] * right[None, :]
        return K

    def kinetic_cov(self, theta, q1, qd1, f2: Features):
        """Cov(T(q1, q̇1), τ_l(x2)) = G'_l k_T, shape (n, *batch). q1 (n,) and q̇1 (n,) are raw
        so JAX can differentiate in them (ĉ = G T̂); f2 has any batch shape."""
        W = self.weights(theta)
        n = self.n_joints
        nb = f2.s.ndim - 1
        s1, c1, qd1 = (_bw(v, nb) for v in (jnp.sin(q1), jnp.cos(q1), qd1))
        out = jnp.zeros((n,) + f2.s.shape[1:])
        for i in range(n):
            d = i + 1
            a = _bw(W.a[i, :d], nb)
            h, _, dph, _ = self._kin_term(W, i, s1, c1, f2.s, f2.c, False)
            u = jnp.sum(a * qd1[:d] * f2.qd[:d], 0)
            v = jnp.sum(a * qd1[:d] * f2.qdd[:d], 0)
            Dph = jnp.sum(dph * f2.qd[:d], 0)
            out = out.at[:d].add(2.0 * a * qd1[:d] * (h * v + u * Dph) - (u * u) * dph)
        return out

    def potential_cov(self, theta, q1, f2: Features):
        """Cov(V(q1), τ_l(x2)) = +∂k_V/∂q'_l (τ contains +∂V/∂q), shape (n, *batch)."""
        W = self.weights(theta)
        nb = f2.s.ndim - 1
        dV, _ = self._potential_terms(W, _bw(jnp.sin(q1), nb), _bw(jnp.cos(q1), nb), f2.s, f2.c, False)
        return dV

    def inertia_cov(self, theta, q1, f2: Features):
        """Cov(M_jk(q1), τ_l(x2)) = ∂²/∂q̇_j∂q̇_k G'_l k_T, shape (n, n, n, *batch) indexed
        [j, k, l]; symmetric in (j, k) by construction. From kinetic_cov, per term:
        2 a_l h (δ_lj a_k q̈'_k + δ_lk a_j q̈'_j) + 2 a_l D'h (δ_lj a_k q̇'_k + δ_lk a_j q̇'_j)
        − 2 a_j q̇'_j a_k q̇'_k ∂'_l h."""
        W = self.weights(theta)
        n = self.n_joints
        nb = f2.s.ndim - 1
        s1, c1 = _bw(jnp.sin(q1), nb), _bw(jnp.cos(q1), nb)
        out = jnp.zeros((n, n, n) + f2.s.shape[1:])
        for i in range(n):
            d = i + 1
            a = _bw(W.a[i, :d], nb)
            h, _, dph, _ = self._kin_term(W, i, s1, c1, f2.s, f2.c, False)
            Dph = jnp.sum(dph * f2.qd[:d], 0)
            r = 2.0 * a * (h * f2.qdd[:d] + Dph * f2.qd[:d])  # (k, …)
            ar = a[:, None] * r[None, :]  # [l, k] = a_l r_k
            eye = np.eye(d)
            # A[j, k, l] = δ_lj a_l r_k + δ_lk a_l r_j
            A = jnp.einsum("jl,lk...->jkl...", eye, ar) + jnp.einsum("kl,lj...->jkl...", eye, ar)
            aq = a * f2.qd[:d]
            A = A - 2.0 * aq[:, None, None] * aq[None, :, None] * dph[None, None, :]
            out = out.at[:d, :d, :d].add(A)
        return out

    def dynamics_constants(self, theta, f2: Features, alpha):
        """Everything :meth:`posterior_dynamics` needs that depends only on the training set
        (features ``f2``, (n, m) arrays), the weights and ``alpha`` (n, m): weight × training
        trigonometry products and weighted velocities/accelerations, computed once per α."""
        W = self.weights(theta)
        mask = self._mask[:, :, None]
        bs, bc, b0 = (W.b[:, :, col][:, :, None] for col in range(3))
        a = W.a[:, :, None]
        ps, pc, p0 = (W.p[:, col][:, None] for col in range(3))
        A = alpha[None]
        return {
            # potential: g = Vs s + Vc c + p0, g_q = Vs c − Vc s, g_p = Us s − Uc c, g_qp = Us c + Uc s
            "Vs": ps * f2.s, "Vc": pc * f2.c, "Us": ps * f2.c, "Uc": pc * f2.s, "p0": p0, "alpha": alpha,
            # kinetic, per (term i, joint m, sample b): f = Ps s + Pc c + b0, f_q = Ps c − Pc s,
            # f_p = Qc s − Qs c, f_qp = Qc c + Qs s
            "Ps": bs * f2.s[None], "Pc": bc * f2.c[None], "Qc": bs * f2.c[None], "Qs": bc * f2.s[None],
            "b0": jnp.where(mask, b0, 1.0), "mask": mask,
            "a": a, "aqd": a * f2.qd[None], "aqdd": a * f2.qdd[None], "aal": a * A, "al": A,
            "qd2": f2.qd[None],
        }

    def posterior_dynamics(self, theta, q, qd, pre):
        """(M̂(q), ĉ(q, q̇), ĝ(q)) of the posterior for one state, from
        :meth:`dynamics_constants` ``pre``, in closed form.

        The same quantities as the operator route (M̂ = Σ_b Cov(M, τ_b) α_b, ĉ = G T̂ at q̈ = 0,
        ĝ = ∇V̂), contracted with α term by term: O(n² m) flops and two small matrix products
        per kinetic term (a controller calls this every tick). Term i only involves joints
        1..i, so it works on i × m arrays (a masked n × n × m grid measured 1.6× slower)."""
        n = self.n_joints
        A = pre["alpha"]
        s, c_ = jnp.sin(q)[:, None], jnp.cos(q)[:, None]
        # gravity: ĝ_j = Σ_b k_V (ρ_j (ρ'·α_b) + κ_j α_jb)
        gV = _floor(pre["Vs"] * s + pre["Vc"] * c_ + pre["p0"])
        ig = 1.0 / gV
        rqV = (pre["Vs"] * c_ - pre["Vc"] * s) * ig
        rpV = (pre["Us"] * s - pre["Uc"] * c_) * ig
        kapV = (pre["Us"] * c_ + pre["Uc"] * s) * ig - rqV * rpV
        g = jnp.sum(jnp.prod(gV, axis=0) * (rqV * jnp.sum(rpV * A, 0) + kapV * A), axis=1)
        M = jnp.zeros((n, n))
        c = jnp.zeros(n)
        for i in range(n):
            d = i + 1
            P = {key: pre[key][i, :d] for key in ("Ps", "Pc", "Qc", "Qs", "b0", "a", "aqd", "aqdd", "aal")}
            al, v2, v1, S1, C1 = A[:d], pre["qd2"][0, :d], qd[:d, None], s[:d], c_[:d]
            f = _floor(P["Ps"] * S1 + P["Pc"] * C1 + P["b0"])
            i2 = 2.0 / f
            rq = (P["Ps"] * C1 - P["Pc"] * S1) * i2  # ρ = 2 f_q / f
            rp = (P["Qc"] * S1 - P["Qs"] * C1) * i2  # ρ' = 2 f_p / f
            kap = (P["Qc"] * C1 + P["Qs"] * S1) * i2 - 0.5 * rq * rp
            a, aq2, aqdd, aal = P["a"], P["aqd"], P["aqdd"], P["aal"]
            h = jnp.prod(f * f, axis=0)  # (m,)
            u = jnp.sum(aq2 * v1, 0)
            v = jnp.sum(aqdd * v1, 0)
            Sq1 = jnp.sum(rq * v1, 0)
            Sp2 = jnp.sum(rp * v2, 0)
            Dh, Dph = h * Sq1, h * Sp2
            kv2 = kap * v2
            Hq2 = h * (rq * Sp2 + kv2)  # (H q̇')_j
            Hq1 = h * (rp * Sq1 + kap * v1)  # (Hᵀ q̇)_l
            DDh = h * (Sq1 * Sp2 + jnp.sum(kv2 * v1, 0))
            rpa = jnp.sum(rp * al, 0)  # ρ'·α_b
            # inertia: B + Bᵀ − C, B = Σ_b (a⊙α_b)(2a⊙(h q̈_b + D'h q̇_b))ᵀ, C = Σ_b 2h(ρ'·α_b) w wᵀ
            Bm = aal @ (2.0 * (h * aqdd + Dph * aq2)).T
            Cm = (aq2 * (2.0 * h * rpa)) @ aq2.T
            M = M.at[:d, :d].add(Bm + Bm.T - Cm)
            # Coriolis and centrifugal: the torque block at q̈ = 0 contracted with α
            t1 = (2.0 * a * (Dh * v + u * DDh) + u * u * h * kap) * al
            t2 = 2.0 * (Dh * aqdd + DDh * aq2 - h * rq * v - u * Hq2) * jnp.sum(aal * v1, 0)
            t3 = -2.0 * aq2 * u * jnp.sum(Hq1 * al, 0)
            t4 = u * u * h * rq * rpa
            c = c.at[:d].add(jnp.sum(t1 + t2 + t3 + t4, axis=1))
        return 0.5 * (M + M.T), c, g


# ---------------------------------------------------------------------------------------------
# LIP with the kinematic chain's invariance
def _suffix_sum(x):
    """(d, …) → (d+1, …): out[t] = Σ_{m≥t} x[m], out[d] = 0."""
    c = jnp.cumsum(x[::-1], axis=0)[::-1]
    return jnp.concatenate([c, jnp.zeros_like(x[:1])], axis=0)


def _suffix_prod(x):
    """(d, …) → (d+1, …): out[t] = Π_{m≥t} x[m], out[d] = 1 (no division, so zeros are exact)."""
    c = jnp.cumprod(x[::-1], axis=0)[::-1]
    return jnp.concatenate([c, jnp.ones_like(x[:1])], axis=0)


def _prefix_sum(x):
    """(d, …) indexed by t = 1..d → (d+1, …): out[μ] = Σ_{t=1..μ} x[t−1], out[0] = 0."""
    return jnp.concatenate([jnp.zeros_like(x[:1]), jnp.cumsum(x, axis=0)], axis=0)


class _ChainTerm(NamedTuple):
    """Suffix quantities of one chain kinetic term on its d joints, for one pair (or a batch):
    S[t] = Π_{m≥t} φ_m and its weighted derivative sums, t = 0..d (see :class:`ChainLIPKernel`)."""

    rho: jnp.ndarray
    rhop: jnp.ndarray
    kap: jnp.ndarray
    S: jnp.ndarray
    Qp: jnp.ndarray


@dataclass(frozen=True)
class ChainLIPKernel(LIPKernel):
    """LIP with the invariance of a serial chain built in (not in the paper; an option of pdgp).

    The kinetic energy of link i is ½ q̇ᵀ M⁽ⁱ⁾(q) q̇ with M⁽ⁱ⁾_kl = m_i J_vkᵀJ_vl + J_ωkᵀ I_i J_ωl.
    Turning any joint m ≤ min(k, l) moves joints k, l and link i rigidly, which leaves those dot
    products unchanged: **M⁽ⁱ⁾_kl depends on q_{min(k,l)+1}, …, q_i only** (for every serial chain of
    revolute joints, whatever its geometry; gravity breaks the invariance, so k_V is LIP's). LIP's
    kinetic kernel gives every velocity pair of term i the same position kernel over q_1..q_i;
    this one gives the pair (k, l) only the factors its coefficient can depend on:

        k_T(x, x') = Σ_i Σ_{k,l≤i} a_ik a_il q̇_k q̇'_k q̇_l q̇'_l · Π_{min(k,l) < m ≤ i} f_im(q_m, q'_m)²

    with LIP's f_im = bs_im s_m s'_m + bc_im c_m c'_m + b0_im and the same 133 log-weights θ (the
    b weights of joint 1 never enter: no coefficient depends on q_1, so they get no gradient).
    Its span is a subspace of LIP's that still contains every rigid serial arm's kinetic energy,
    e.g. the constant M_ii of the last joint of term i and no q_1-dependence at all.

    Writing u_s = Σ_{l≥s} a_il q̇_l q̇'_l and S_t = Π_{m≥t} f_im² (0-based, joints 0..i), the term is
    Σ_{t=1}^{i+1} S_t (u_{t−1}² − u_t²): a telescoping sum of LIP-like pieces u² h. Every closed
    form below is LIP's applied piece by piece and summed; the sums over pieces collapse to
    prefix sums over t read at min(j, l) or min(j, l + 1), so a torque block still costs O(n²)
    per term and pair. The tests check each closed form against autodiff of :meth:`kinetic`."""

    # ------------------------------------------------------------------ scalar energy kernel
    def kinetic(self, theta, q1, qd1, q2, qd2):
        """k_T for one pair of points (scalar), in the Horner form of the telescoping sum."""
        W = self.weights(theta)
        s1, c1, s2, c2 = jnp.sin(q1), jnp.cos(q1), jnp.sin(q2), jnp.cos(q2)
        f = W.b[..., 0] * (s1 * s2) + W.b[..., 1] * (c1 * c2) + W.b[..., 2]
        phi = f * f
        r = qd1 * qd2
        total = 0.0
        for i in range(self.n_joints):
            ar = W.a[i, : i + 1] * r[: i + 1]
            u = _suffix_sum(ar)  # u[k] = Σ_{l≥k} a_l r_l
            acc = ar[0] * (ar[0] + 2.0 * u[1])  # pairs with min(k, l) = 0
            for k in range(1, i + 1):
                acc = ar[k] * (ar[k] + 2.0 * u[k + 1]) + phi[i, k] * acc
            total = total + acc
        return total

    # ------------------------------------------------------------------ closed forms
    # Every kinetic term i is padded to all n joints: velocity weights a_ik = 0 for k > i and the
    # factor f_im ≡ 1 (bs = bc = 0, b0 = 1) for m > i, so ρ = ρ' = κ = 0 there, the suffix
    # quantities S, Q, U, … of t ≤ i + 1 are those of the term on its own joints, and every padded
    # row and column of the term's block is exactly zero (each entry has a factor a_j, a_l, ρ or
    # κ of a padded joint). All n terms then have one shape and are computed in one vectorised
    # pass with arrays [joint, term, *batch], summed over the term axis; an entry read at a static
    # index min(j, l) is a select between the row- and the column-broadcast vector (no gather).
    # The torque block keeps one unrolled pass per term on its own joints: padded, its per-pair
    # work is Σ_i n² instead of Σ_i (i+1)², about 2.5× for n = 7, and the Gram's NLL + gradient
    # (what fitting runs) pays that on every pair.
    def _chain_factors(self, W, s1, c1, f2: Features, nb):
        """(a, ρ, ρ', κ, S, Q') of every padded kinetic term, indexed [joint m, term i, *batch]:
        a (n, n, 1…), ρ, ρ', κ (n, n, *batch) and the suffix sums S_t = Π_{m≥t} f_im²,
        Q'_t = Σ_{m≥t} ρ'_m q̇'_m, (n + 1, n, *batch)."""
        s2, c2 = f2.s, f2.c
        bs, bc = (_bw(W.b[:, :, col].T, nb) for col in (0, 1))
        b0 = _bw(jnp.where(self._mask.T, W.b[:, :, 2].T, 1.0), nb)
        ss, cc, cs, sc = (x[:, None] for x in (s1 * s2, c1 * c2, c1 * s2, s1 * c2))
        f = _floor(bs * ss + bc * cc + b0)
        rho = 2.0 * (bs * cs - bc * sc) / f  # ρ = 2 f_q / f
        rhop = 2.0 * (bs * sc - bc * cs) / f  # ρ' = 2 f_p / f
        kap = 2.0 * (bs * cc + bc * ss) / f - 0.5 * rho * rhop  # κ = 2 f_qp / f − ρ ρ' / 2
        return _bw(W.a.T, nb), rho, rhop, kap, _suffix_prod(f * f), _suffix_sum(rhop * f2.qd[:, None])

    def _term(self, W, i, s1, c1, f2: Features, nb) -> tuple:
        f, f_q, f_p, f_qp = _term_factors(W, i, s1, c1, f2.s, f2.c, nb)
        rho, rhop = 2.0 * f_q / f, 2.0 * f_p / f
        kap = 2.0 * f_qp / f - 0.5 * rho * rhop
        S = _suffix_prod(f * f)
        Qp = _suffix_sum(rhop * f2.qd[: i + 1])
        return _ChainTerm(rho, rhop, kap, S, Qp)

    def _potential_block(self, W, f1: Features, f2: Features, nb):
        ps, pc, p0 = (_bw(W.p[:, col], nb) for col in range(3))
        s1, c1, s2, c2 = f1.s, f1.c, f2.s, f2.c
        g = _floor(ps * s1 * s2 + pc * c1 * c2 + p0)
        rq = (ps * c1 * s2 - pc * s1 * c2) / g
        rp = (ps * s1 * c2 - pc * c1 * s2) / g
        kV = jnp.prod(g, axis=0)
        n = self.n_joints
        eye = np.eye(n).reshape(n, n, *([1] * nb))
        return kV * (rq[:, None] * rp[None, :] + eye * ((ps * c1 * c2 + pc * s1 * s2) / g - rq * rp)[None])

    def torque_block(self, theta, f1: Features, f2: Features):
        """K_jl = G_j G'_l k_L in closed form, shape (n, n, *batch), as :meth:`LIPKernel.torque_block`.

        Per term, with lo/hi the pieces of velocity start t − 1 and t (see the class docstring),
        LIP's five kinds of contribution become: the diagonal, read at l + 1 and l; the two
        products with ã q̈ and ã q̇, where the piece sum telescopes to the factor S_{μ+1} of the
        pair, μ = min(j, l); the two with ∂h and ∂'h, prefix sums read at min(j, l + 1) (or
        min(l, j + 1)) minus min(j, l); and ũ² H, a prefix sum read at min(j, l)."""
        W = self.weights(theta)
        n = self.n_joints
        nb = f1.s.ndim - 1
        batch = jnp.broadcast_shapes(f1.s.shape[1:], f2.s.shape[1:])
        K = jnp.broadcast_to(self._potential_block(W, f1, f2, nb), (n, n) + batch)
        for i in range(n):
            d = i + 1
            a = _bw(W.a[i, :d], nb)
            T = self._term(W, i, f1.s, f1.c, f2, nb)
            qd1, qdd1, qd2, qdd2 = f1.qd[:d], f1.qdd[:d], f2.qd[:d], f2.qdd[:d]
            Q, R = _suffix_sum(T.rho * qd1), _suffix_sum(T.kap * qd1 * qd2)
            U, V, Wv, Z = (_suffix_sum(a * x * y) for x, y in ((qd1, qd2), (qd1, qdd2), (qdd1, qdd2), (qdd1, qd2)))
            St, Qt, Qpt, Rt = T.S[1:], Q[1:], T.Qp[1:], R[1:]
            lo, hi = slice(None, -1), slice(1, None)  # velocity start s = t − 1 and s = t, t = 1..d
            DQ = Qt * Qpt + Rt

            def e(s):  # h w̃ + z̃ D'h + Dh ṽ + ũ DD'h of the pieces with velocity start s
                return St * (Wv[s] + Z[s] * Qpt + Qt * V[s] + U[s] * DQ)

            C5 = _prefix_sum(St * (U[lo] ** 2 - U[hi] ** 2))
            idx = np.arange(d)
            diag = 2.0 * a * (_prefix_sum(e(lo))[idx + 1] - _prefix_sum(e(hi))[idx]) + T.kap * C5[idx]
            jj, ll = np.meshgrid(idx, idx, indexing="ij")
            mn, mj, ml = np.minimum(jj, ll), np.minimum(jj, ll + 1), np.minimum(ll, jj + 1)

            def diff(x_lo, x_hi, at_lo):  # Σ_{t ≤ at_lo} x_lo − Σ_{t ≤ min(j, l)} x_hi
                return _prefix_sum(x_lo)[at_lo] - _prefix_sum(x_hi)[mn]

            S1, Q1, Qp1, R1 = T.S[mn + 1], Q[mn + 1], T.Qp[mn + 1], R[mn + 1]
            row = lambda x: x[:, None]  # noqa: E731  indexed by j
            col = lambda x: x[None]  # noqa: E731  indexed by l
            Kt = 2.0 * row(a) * col(a * qdd1) * S1 * (row(qdd2) + Qp1 * row(qd2))
            Kt = Kt + 2.0 * row(a) * col(a * qd1) * S1 * (Q1 * row(qdd2) + (Q1 * Qp1 + R1) * row(qd2))
            Kt = Kt - 2.0 * col(a * qd1) * (row(T.rho) * (diff(St * V[lo], St * V[hi], mj)
                                                        + diff(U[lo] * St * Qpt, U[hi] * St * Qpt, mj))
                                            + row(T.kap * qd2) * diff(U[lo] * St, U[hi] * St, mj))
            Kt = Kt - 2.0 * row(a * qd2) * (col(T.rhop) * (diff(Z[lo] * St, Z[hi] * St, ml)
                                                        + diff(U[lo] * St * Qt, U[hi] * St * Qt, ml))
                                            + col(T.kap * qd1) * diff(U[lo] * St, U[hi] * St, ml))
            Kt = Kt + row(T.rho) * col(T.rhop) * C5[mn] + np.eye(d).reshape(d, d, *([1] * nb)) * diag[None]
            Kt = jnp.broadcast_to(Kt, (d, d) + batch)
            K = K + (Kt if d == n else jnp.pad(Kt, [(0, n - d), (0, n - d)] + [(0, 0)] * len(batch)))
        return K

    def kinetic_cov(self, theta, q1, qd1, f2: Features):
        """Cov(T(q1, q̇1), τ_l(x2)) = G'_l k_T, shape (n, *batch); per piece LIP's
        2 ã_l q̇_l (h ṽ' + ũ D'h) − ũ² ∂'_l h, summed over pieces (all terms at once, padded)."""
        W = self.weights(theta)
        nb = f2.s.ndim - 1
        s1, c1, qd1 = (_bw(v, nb) for v in (jnp.sin(q1), jnp.cos(q1), qd1))
        a, _, rhop, _, S, Qp = self._chain_factors(W, s1, c1, f2, nb)
        x1 = qd1[:, None]
        U = _suffix_sum(a * x1 * f2.qd[:, None])
        V = _suffix_sum(a * x1 * f2.qdd[:, None])
        St, Qpt = S[1:], Qp[1:]
        Jp = _prefix_sum(St * (V[:-1] + U[:-1] * Qpt))
        Jm = _prefix_sum(St * (V[1:] + U[1:] * Qpt))
        C5 = _prefix_sum(St * (U[:-1] ** 2 - U[1:] ** 2))
        out = 2.0 * a * x1 * (Jp[1:] - Jm[:-1]) - rhop * C5[:-1]
        return jnp.broadcast_to(jnp.sum(out, axis=1), (self.n_joints,) + f2.s.shape[1:])

    def _inertia_pieces(self, W, q1, f2: Features):
        """(Y, aq, E) of every padded term, [·, term i, *batch]: Y[l, k, i] = 2 a_l a_k S_{μ+1}
        (q̈'_k + Q'_{μ+1} q̇'_k) with μ = min(l, k), aq = a ⊙ q̇' (n, n, *batch) and
        E[l, k, i] = S_{μ+1}, where Cov(M̂, τ) is made of (see :meth:`inertia_cov`), and ρ'."""
        n = self.n_joints
        nb = f2.s.ndim - 1
        a, _, rhop, _, S, Qp = self._chain_factors(W, _bw(jnp.sin(q1), nb), _bw(jnp.cos(q1), nb), f2, nb)
        le = (np.arange(n)[:, None] <= np.arange(n)[None, :]).reshape(n, n, 1, *([1] * nb))
        at = lambda X: jnp.where(le, X[1:][:, None], X[1:][None])  # noqa: E731  X[min(l, k) + 1]
        qd2, qdd2 = f2.qd[:, None], f2.qdd[:, None]
        S1 = at(S)
        Y = 2.0 * a[:, None] * a[None] * S1 * (qdd2[None] + at(Qp) * qd2[None])
        return Y, a * qd2, S1, rhop

    def inertia_cov(self, theta, q1, f2: Features):
        """Cov(M_jk(q1), τ_l(x2)), shape (n, n, n, *batch) indexed [j, k, l], symmetric in (j, k).

        Per term, summed over pieces: δ_lj Y_lk + δ_lk Y_lj − 2 (a q̇')_j (a q̇')_k ∂'_l h over the
        pieces with velocity start ≤ μ = min(j, k) and factor start ≤ l, which telescopes to
        S_{μ+1} ρ'_l for l > μ and to 0 for l ≤ μ (Y from :meth:`_inertia_pieces`)."""
        W = self.weights(theta)
        n = self.n_joints
        nb = f2.s.ndim - 1
        Y, aq, S1, rhop = self._inertia_pieces(W, q1, f2)
        Ys = jnp.sum(Y, axis=2)  # (l, k, …)
        eye = np.eye(n)
        j_l, k_l = (e.reshape(e.shape + (1,) * nb) for e in (eye[:, None, :], eye[None]))
        A = j_l * Ys[:, :, None] + k_l * jnp.swapaxes(Ys, 0, 1)[:, :, None]  # δ_lj Y_jk + δ_lk Y_kj
        idx = np.arange(n)
        above = (idx[None, None, :] > np.minimum.outer(idx, idx)[:, :, None]).reshape((n, n, n) + (1,) * nb)
        E = aq[:, None] * aq[None] * S1  # (j, k, i, …)
        tail = jnp.sum(E[:, :, None] * rhop[None, None], axis=3)  # (j, k, l, …)
        return A - 2.0 * jnp.where(above, tail, 0.0)

    def posterior_inertia(self, theta, q, f2: Features, alpha):
        """M̂(q) = Σ_{l,b} Cov(M(q), τ_l(x_b)) α_lb contracted in O(n³ m): B + Bᵀ − 2C with
        B_jk = Σ_{i,b} α_jb Y_jk,b and C_jk = Σ_{i,b} (a q̇'_b)_j (a q̇'_b)_k S_{μ+1,b} (Σ_{l>μ} ρ'_l α_l)_b."""
        W = self.weights(theta)
        n = self.n_joints
        Y, aq, S1, rhop = self._inertia_pieces(W, q, f2)
        B = jnp.sum(alpha[:, None] * jnp.sum(Y, axis=2), axis=-1)
        E = _suffix_sum(rhop * alpha[:, None])[1:]  # (μ, i, b): Σ_{l≥μ+1} ρ'_l α_l
        le = (np.arange(n)[:, None] <= np.arange(n)[None, :]).reshape(n, n, 1, 1)
        C = jnp.sum(aq[:, None] * aq[None] * S1 * jnp.where(le, E[:, None], E[None]), axis=(2, 3))
        return B + B.T - 2.0 * C

    def dynamics_constants(self, theta, f2: Features, alpha):
        """What :meth:`posterior_dynamics` needs: the training features and α (n, m)."""
        return {"f2": f2, "alpha": alpha}

    def posterior_dynamics(self, theta, q, qd, pre):
        """(M̂(q), ĉ(q, q̇), ĝ(q)) for one state: M̂ from :meth:`posterior_inertia`, ĝ = ∇V̂ and
        ĉ = G T̂ at q̈ = 0 (:func:`pdgp.gp.operators.lagrange`) on the posterior energies
        T̂ = Σ Cov(T, τ_b) α_b and V̂ likewise, taken from the closed forms :meth:`kinetic_cov` and
        :meth:`potential_cov`: one reverse and one forward pass over O(n² m) arrays, where a
        torque block against the training set would be O(n³ m)."""
        f2, A = pre["f2"], pre["alpha"]
        M = self.posterior_inertia(theta, q, f2, A)
        T_hat = lambda q_, qd_: jnp.sum(self.kinetic_cov(theta, q_, qd_, f2) * A)  # noqa: E731
        V_hat = lambda q_: jnp.sum(self.potential_cov(theta, q_, f2) * A)  # noqa: E731
        c = operators.lagrange(T_hat)(q, qd, jnp.zeros_like(qd))
        g = jax.grad(V_hat)(q)
        return 0.5 * (M + M.T), c, g
