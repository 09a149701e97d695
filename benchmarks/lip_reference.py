"""An independent plain-numpy reference of the LIP torque Gram and its NLL + gradient.

Nothing here imports pdgp: the benchmark (``benchmarks/reference.py``) times pdgp against this
route in the same run, and ``tests/gp/test_reference_impl.py`` checks it against the values in
shared/reference/lip_panda_reference.npz (computed with the kernel's published implementation).

**The kernel is written literally** as in DESIGN.md §2, for one pair of points x = (q, q̇, q̈),
x' = (q', q̇', q̈'), weights w = exp(θ) in the reference ordering:

    k_T = Σ_i (Σ_{k≤i} a_ik q̇_k q̇'_k)² Π_{m≤i} (bs_im s_m s'_m + bc_im c_m c'_m + b0_im)²
    k_V = Π_m (ps_m s_m s'_m + pc_m c_m c'_m + p0_m)

**The Lagrange operator by exact truncated Taylor arithmetic** (no symbolic derivation and no
closed form of the torque block): evaluate k at perturbed points

    x  → (q  + ε₂ q̇  − ε₁ε₂ e_j,  q̇  + ε₁ e_j + ε₂ q̈)
    x' → (q' + ε₄ q̇' − ε₃ε₄ e_l,  q̇' + ε₃ e_l + ε₄ q̈')

with nilpotent ε₁..ε₄ (ε_r² = 0, commuting). The ε₁ε₂ coefficient of F(x + ε₁a + ε₂b + ε₁ε₂c)
is D_a D_b F + D_c F, here ∂²F/∂q̇_j∂(q̇, q̈)-direction − ∂F/∂q_j = (G_j F); so the ε₁ε₂ε₃ε₄
coefficient of k is K_jl = G_j G'_l k, and the ε₃ε₄ coefficient of k_T is G'_l k_T.
A "jet" holds the 16 coefficients of a multilinear polynomial in ε₁..ε₄, indexed by a bit mask
(bit 0: ε₁, …, bit 3: ε₄); a coefficient with ε₁ carries the axis j, one with ε₃ the axis l, so
every joint pair (j, l) is one evaluation. Products are subset convolutions.

**NLL gradient**: NLL = ½ yᵀA⁻¹y + ½ log|A| + P/2 log 2π, A = K + σ²I, and
∂NLL/∂θ_k = ½ Σ W ⊙ ∂K/∂θ_k with W = A⁻¹ − ααᵀ. The kernel's dependence on the weights is
differentiated in reverse mode by hand through the jet products (the adjoint of a jet product
x·y with respect to x is the transposed subset convolution with y), so the gradient costs a few
Gram evaluations, not 134.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

_FULL = 15  # mask of ε₁ε₂ε₃ε₄
_J, _L = 1, 4  # bits that carry the j and the l axis
#: (S, A, S ^ A) for every A ⊆ S: the terms of a subset convolution
_TRIPLES = [(S, A, S ^ A) for S in range(16) for A in range(16) if A & S == A]


def _mul(x, y):
    """Product of two jets (lists of 16 arrays or None)."""
    out = [None] * 16
    for S, A, B in _TRIPLES:
        if x[A] is not None and y[B] is not None:
            t = x[A] * y[B]
            out[S] = t if out[S] is None else out[S] + t
    return out


def _add(x, y, cx=1.0, cy=1.0):
    out = []
    for a, b in zip(x, y):
        if a is None:
            out.append(None if b is None else cy * b)
        else:
            out.append(cx * a if b is None else cx * a + cy * b)
    return out


def _scale(x, c):
    return [None if a is None else c * a for a in x]


def _sum_to(t, mask):
    """Reduce an adjoint (P, n|1, n|1) to the natural shape of coefficient ``mask``."""
    if not mask & _J and t.shape[1] != 1:
        t = t.sum(axis=1, keepdims=True)
    if not mask & _L and t.shape[2] != 1:
        t = t.sum(axis=2, keepdims=True)
    return t


def _mul_adjoint(adj, y):
    """Adjoint of x in <adj, x·y>: adj_x[A] = Σ_{S ⊇ A} adj[S] y[S ^ A]."""
    out = [None] * 16
    for S, A, B in _TRIPLES:
        if adj[S] is not None and y[B] is not None:
            t = _sum_to(adj[S] * y[B], A)  # reduce each term: a sum first would broadcast
            out[A] = t if out[A] is None else out[A] + t
    return out


def _pair(adj, x):
    """<adj, x> summed over every coefficient and axis."""
    return sum(float(np.sum(a * b)) for a, b in zip(adj, x) if a is not None and b is not None)


def unpack(theta, n: int):
    """Weights (a (T,), b (T, 3), p (n, 3)) = exp(θ) in the reference ordering."""
    T = n * (n + 1) // 2
    w = np.exp(np.asarray(theta, dtype=np.float64))
    return w[:T], w[T:4 * T].reshape(T, 3), w[4 * T:4 * T + 3 * n].reshape(n, 3)


class _Pairs:
    """The jets of the inputs' per-joint quantities for a batch of pairs (x1[r], x2[r])."""

    def __init__(self, X1, X2, n, first=True, second=True):
        self.n = n
        P = X1.shape[0]
        onehot = np.eye(n)
        q1, qd1, qdd1 = X1[:, :n], X1[:, n:2 * n], X1[:, 2 * n:]
        q2, qd2, qdd2 = X2[:, :n], X2[:, n:2 * n], X2[:, 2 * n:]
        col = lambda v: v.reshape(P, 1, 1)  # noqa: E731
        self.s1, self.c1, self.qd1, self.s2, self.c2, self.qd2 = [], [], [], [], [], []
        for m in range(n):
            dj = onehot[m].reshape(1, n, 1)  # δ_jm along the j axis
            dl = onehot[m].reshape(1, 1, n)  # δ_lm along the l axis
            s, c = np.sin(q1[:, m]), np.cos(q1[:, m])
            sj, cj, vj = [None] * 16, [None] * 16, [None] * 16
            sj[0], cj[0], vj[0] = col(s), col(c), col(qd1[:, m])
            if first:  # q → q + ε₂ q̇ − ε₁ε₂ e_j (sin(q + d) = sin q + cos q · d: d² = 0)
                sj[2], cj[2] = col(c * qd1[:, m]), col(-s * qd1[:, m])
                sj[3], cj[3] = -col(c) * dj, col(s) * dj
                vj[1], vj[2] = dj, col(qdd1[:, m])  # q̇ → q̇ + ε₁ e_j + ε₂ q̈
            self.s1.append(sj)
            self.c1.append(cj)
            self.qd1.append(vj)
            s, c = np.sin(q2[:, m]), np.cos(q2[:, m])
            sj, cj, vj = [None] * 16, [None] * 16, [None] * 16
            sj[0], cj[0], vj[0] = col(s), col(c), col(qd2[:, m])
            if second:
                sj[8], cj[8] = col(c * qd2[:, m]), col(-s * qd2[:, m])
                sj[12], cj[12] = -col(c) * dl, col(s) * dl
                vj[4], vj[8] = dl, col(qdd2[:, m])
            self.s2.append(sj)
            self.c2.append(cj)
            self.qd2.append(vj)
        self.ss = [_mul(self.s1[m], self.s2[m]) for m in range(n)]
        self.cc = [_mul(self.c1[m], self.c2[m]) for m in range(n)]
        self.vv = [_mul(self.qd1[m], self.qd2[m]) for m in range(n)]


def _trig_factor(pairs, m, ws, wc, w0):
    """ws s_m s'_m + wc c_m c'_m + w0 as a jet."""
    f = _add(pairs.ss[m], pairs.cc[m], ws, wc)
    f[0] = f[0] + w0
    return f


def _products(fs):
    """(Π f, [Π_{k≠m} f_k]) of a list of jets, by prefix and suffix products."""
    d = len(fs)
    prefix = [None] * d
    suffix = [None] * d
    for k in range(d):
        prefix[k] = fs[0] if k == 0 else _mul(prefix[k - 1], fs[k])
    for k in range(d - 1, -1, -1):
        suffix[k] = fs[d - 1] if k == d - 1 else _mul(fs[k], suffix[k + 1])
    excl = []
    for m in range(d):
        if d == 1:
            one = [None] * 16
            one[0] = np.ones((1, 1, 1))
            excl.append(one)
        elif m == 0:
            excl.append(suffix[1])
        elif m == d - 1:
            excl.append(prefix[d - 2])
        else:
            excl.append(_mul(prefix[m - 1], suffix[m + 1]))
    return prefix[-1], excl


def _kinetic_terms(pairs, a, b):
    """Per kinetic term i: (u jet, F = Π_m f_im jet, [f_im jets]) ."""
    n = pairs.n
    out = []
    r = 0
    for i in range(n):
        u = None
        fs = []
        for k in range(i + 1):
            t = _scale(pairs.vv[k], a[r + k])
            u = t if u is None else _add(u, t)
            fs.append(_trig_factor(pairs, k, *b[r + k]))
        out.append((u, fs))
        r += i + 1
    return out


def _energies(pairs, theta):
    """Jets of k_T and k_V of a batch of pairs."""
    a, b, p = unpack(theta, pairs.n)
    kT = None
    for u, fs in _kinetic_terms(pairs, a, b):
        F = fs[0]
        for f in fs[1:]:
            F = _mul(F, f)
        FF = _mul(F, F)
        term = _mul(_mul(u, u), FF)
        kT = term if kT is None else _add(kT, term)
    kV = None
    for m in range(pairs.n):
        g = _trig_factor(pairs, m, *p[m])
        kV = g if kV is None else _mul(kV, g)
    return kT, kV


def _chunks(N1, N2, symmetric, chunk):
    if symmetric:
        ia, ib = np.triu_indices(N1)
    else:
        ia, ib = (v.ravel() for v in np.meshgrid(np.arange(N1), np.arange(N2), indexing="ij"))
    for s in range(0, ia.size, chunk):
        yield ia[s:s + chunk], ib[s:s + chunk]


#: sample pairs per batch (bounds memory: ~16 coefficients × (chunk, n, n) float64 arrays)
CHUNK = 2048


def torque_gram(theta, X1, X2=None, chunk: int = CHUNK):
    """K (n·N1, n·N2), joint-major: K[j*N1 + a, l*N2 + b] = G_j G'_l (k_T + k_V)(X1[a], X2[b]).
    ``X2=None``: the training Gram of X1, from the pairs a ≤ b and mirrored."""
    X1 = np.asarray(X1, dtype=np.float64)
    n = X1.shape[1] // 3
    sym = X2 is None
    X2 = X1 if sym else np.asarray(X2, dtype=np.float64)
    N1, N2 = X1.shape[0], X2.shape[0]
    K = np.zeros((n, N1, n, N2))
    for ia, ib in _chunks(N1, N2, sym, chunk):
        kT, kV = _energies(_Pairs(X1[ia], X2[ib], n), theta)
        blk = np.broadcast_to(kT[_FULL] + kV[_FULL], (ia.size, n, n))
        K[:, ia, :, ib] = blk
        if sym:
            K[:, ib, :, ia] = np.swapaxes(blk, 1, 2)
    return K.reshape(n * N1, n * N2)


def energy_covariances(theta, X1, X2):
    """(Cov(T(X1[a]), τ_l(X2[b])), Cov(V(X1[a]), τ_l(X2[b]))), each (N1, n·N2) with column
    l*N2 + b: G'_l k_T and −G'_l k_V (= +∂k_V/∂q'_l)."""
    X1 = np.asarray(X1, dtype=np.float64)
    X2 = np.asarray(X2, dtype=np.float64)
    n = X1.shape[1] // 3
    N1, N2 = X1.shape[0], X2.shape[0]
    T = np.zeros((N1, n, N2))
    V = np.zeros((N1, n, N2))
    for ia, ib in _chunks(N1, N2, False, CHUNK):
        kT, kV = _energies(_Pairs(X1[ia], X2[ib], n, first=False), theta)
        T[ia, :, ib] = np.broadcast_to(kT[12], (ia.size, 1, n))[:, 0, :]
        V[ia, :, ib] = -np.broadcast_to(kV[12], (ia.size, 1, n))[:, 0, :]
    return T.reshape(N1, n * N2), V.reshape(N1, n * N2)


def _nll_parts(K, y, noise_var):
    P = K.shape[0]
    A = K + noise_var * np.eye(P)
    L = scipy.linalg.cholesky(A, lower=True)
    alpha = scipy.linalg.cho_solve((L, True), y)
    value = 0.5 * y @ alpha + np.sum(np.log(np.diag(L))) + 0.5 * P * np.log(2 * np.pi)
    return value, L, alpha


def nll(params, X, y):
    """NLL of y (joint-major) under K(X, X) + σ²I, params = [θ, log σ]."""
    K = torque_gram(params[:-1], X)
    return _nll_parts(K, np.asarray(y, dtype=np.float64), np.exp(2.0 * params[-1]))[0]


def nll_and_grad(params, X, y, chunk: int = CHUNK):
    """(NLL, ∂NLL/∂params), params = [θ (133 for 7 joints), log σ] (see module docstring)."""
    params = np.asarray(params, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = X.shape[1] // 3
    N = X.shape[0]
    theta = params[:-1]
    a, b, p = unpack(theta, n)
    Tn = a.size
    noise_var = np.exp(2.0 * params[-1])
    K = torque_gram(theta, X, chunk=chunk)
    value, L, alpha = _nll_parts(K, y, noise_var)
    Ainv = scipy.linalg.cho_solve((L, True), np.eye(K.shape[0]))
    W = (0.5 * (Ainv - np.outer(alpha, alpha))).reshape(n, N, n, N)
    ga, gb, gp = np.zeros(Tn), np.zeros((Tn, 3)), np.zeros((n, 3))
    for ia, ib in _chunks(N, N, True, chunk):
        # pair (a, b) with a < b stands for itself and its mirror: weight 2 (W and K symmetric)
        wt = np.where(ia == ib, 1.0, 2.0)[:, None, None]
        adj = [None] * 16
        adj[_FULL] = wt * W[:, ia, :, ib]  # (pairs, j, l)
        pairs = _Pairs(X[ia], X[ib], n)
        r = 0
        for u, fs in _kinetic_terms(pairs, a, b):
            d = len(fs)
            F, excl = _products(fs)
            FF = _mul(F, F)
            U = _mul(u, u)
            adj_u = _scale(_mul_adjoint(_mul_adjoint(adj, FF), u), 2.0)  # k = u²·F²
            adj_F = _scale(_mul_adjoint(_mul_adjoint(adj, U), F), 2.0)
            for k in range(d):
                ga[r + k] += a[r + k] * _pair(adj_u, pairs.vv[k])
                adj_f = _mul_adjoint(adj_F, excl[k])
                gb[r + k, 0] += b[r + k, 0] * _pair(adj_f, pairs.ss[k])
                gb[r + k, 1] += b[r + k, 1] * _pair(adj_f, pairs.cc[k])
                gb[r + k, 2] += b[r + k, 2] * float(np.sum(adj_f[0]))  # ∂f/∂b0 = 1
            r += d
        gs = [_trig_factor(pairs, m, *p[m]) for m in range(n)]
        _, excl = _products(gs)
        for m in range(n):
            adj_g = _mul_adjoint(adj, excl[m])
            gp[m, 0] += p[m, 0] * _pair(adj_g, pairs.ss[m])
            gp[m, 1] += p[m, 1] * _pair(adj_g, pairs.cc[m])
            gp[m, 2] += p[m, 2] * float(np.sum(adj_g[0]))
    g_noise = 2.0 * noise_var * np.trace(W.reshape(n * N, n * N))
    return value, np.concatenate([ga, gb.reshape(-1), gp.reshape(-1), [g_noise]])
