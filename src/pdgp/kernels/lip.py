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
    #: k_T: squared factors bs s s' + bc c c' + b0 per joint (degree 2); k_V: one factor (degree 1)
    trig_degrees = (2, 1)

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
