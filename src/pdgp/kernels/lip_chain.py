"""The chain LIP kernel (:class:`ChainLIPKernel`, not in the paper): LIP with the invariance of a serial
chain built into the kinetic prior (the coefficient of q̇_k q̇_l in link i's kinetic energy depends on
q_{min(k,l)+1..i} only). Same θ layout, initialisation and training as :class:`pdgp.kernels.lip.LIPKernel`,
whose formulas it reuses.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pdgp.gp import operators
from pdgp.kernels.lip import LIPKernel, _bw, _floor, _term_factors
from pdgp.kernels.point_features import Features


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
