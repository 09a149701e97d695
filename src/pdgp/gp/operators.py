"""The Lagrange operator and everything that follows from it: torque kernels, M̂, T̂, V̂, ĝ, ĉ.

For a scalar function F(q, q̇) the Lagrange operator is (paper eq. 13)

    (G F)_j(q, q̇, q̈) = d/dt ∂F/∂q̇_j − ∂F/∂q_j = Σ_m ∂²F/∂q̇_j∂q̇_m q̈_m + ∂²F/∂q̇_j∂q_m q̇_m − ∂F/∂q_j,

written here as a *function transform*: a jvp of ∇_{q̇}F along (q̇, q̈) minus ∇_q F
(:func:`lagrange`). Applied to both arguments of an energy kernel k_L = k_T + k_V it gives the
torque kernel blocks K_jl(x, x') = G_j G'_l k_L(x, x') (paper eq. 16). Further linear operators on
the first argument give cross-covariances with the torques (paper eqs. 17–19):

    Cov(T(x), τ_l(x'))     = G'_l k_T(x, x')
    Cov(V(q), τ_l(x'))     = −G'_l k_V(q, q') = +∂k_V/∂q'_l
    Cov(M_ij(q), τ_l(x'))  = ∂²/∂q̇_i∂q̇_j G'_l k_T(x, x')

Every function here works for ANY energy kernel exposing ``lagrangian`` (and ``kinetic`` /
``potential`` for the energy split) through JAX autodiff — that is what a new kernel gets for
free. Kernels that know their own structure may also provide closed forms (``torque_block``,
``kinetic_cov``, ``potential_cov``, ``inertia_cov`` on features, as :class:`~pdgp.kernels.LIPKernel`
does); the ``*_autodiff`` functions below are the reference they are tested against, and the
dispatchers (:func:`torque_gram`, :func:`torque_maps`, ...) use the closed forms when present.

Multi-output layout, everywhere: **joint-major**. For inputs X (m, 3n) the stacked torque vector
is y[j*m + a] = τ_j(X[a]), and coefficient vectors α (length P = n·m) use the same layout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pdgp.kernels.point_features import features, pair_features


def split(x, n: int):
    """(q, q̇, q̈) from a point x = [q, q̇, q̈] of length 3n."""
    return x[..., :n], x[..., n : 2 * n], x[..., 2 * n : 3 * n]


# --------------------------------------------------------------------------- the operator
def lagrange(F):
    """The Lagrange operator as a function transform.

    ``F(q, qd)`` returns an array of any shape S (a scalar for an energy); the result is
    ``GF(q, qd, qdd)`` of shape S + (n,), with GF[..., j] = d/dt ∂F/∂q̇_j − ∂F/∂q_j along the path
    with velocity q̇ and acceleration q̈. Implemented as the jvp of ∂F/∂q̇ along (q̇, q̈) — the
    total time derivative — minus ∂F/∂q. Reverse mode for scalars (one pass), forward otherwise.
    """

    def GF(q, qd, qdd):
        out = jax.eval_shape(F, q, qd)
        jac = jax.grad if out.shape == () else jax.jacfwd
        dF_dqd = jac(F, argnums=1)
        _, ddt = jax.jvp(dF_dqd, (q, qd), (qd, qdd))
        return ddt - jac(F, argnums=0)(q, qd)

    return GF


# --------------------------------------------------------------------------- generic pair blocks
def torque_block_autodiff(energy, x1, x2, n: int):
    """K_jl(x1, x2) = G_j G'_l energy for one pair, (n, n), by nested autodiff.

    ``energy(q1, qd1, q2, qd2)`` is the Lagrangian kernel with its hyper-parameters bound."""
    q1, qd1, qdd1 = split(x1, n)
    q2, qd2, qdd2 = split(x2, n)

    def second(qa, qda):  # (G'_l k)(x_a, x2) as a function of the first point, (n_l,)
        return lagrange(lambda qb, qdb: energy(qa, qda, qb, qdb))(q2, qd2, qdd2)

    return lagrange(second)(q1, qd1, qdd1).T  # lagrange gives [l, j]; the block is [j, l]


def kinetic_cov_autodiff(kinetic, q1, qd1, x2, n: int):
    """Cov(T(q1, q̇1), τ(x2)) = G' k_T, (n,)."""
    q2, qd2, qdd2 = split(x2, n)
    return lagrange(lambda qb, qdb: kinetic(q1, qd1, qb, qdb))(q2, qd2, qdd2)


def potential_cov_autodiff(potential, q1, x2, n: int):
    """Cov(V(q1), τ(x2)) = −G' k_V, (n,)."""
    q2, qd2, qdd2 = split(x2, n)
    return -lagrange(lambda qb, qdb: potential(q1, qb))(q2, qd2, qdd2)


def inertia_cov_autodiff(kinetic, q1, x2, n: int):
    """Cov(M_jk(q1), τ_l(x2)) = ∂²/∂q̇_j∂q̇_k G'_l k_T, (n, n, n) indexed [j, k, l].

    The kinetic kernel is quadratic in q̇, so the Hessian is taken at q̇ = 0."""
    hess = jax.jacfwd(jax.jacfwd(lambda qd: kinetic_cov_autodiff(kinetic, q1, qd, x2, n)))
    return jnp.transpose(hess(jnp.zeros(n)), (1, 2, 0))


# --------------------------------------------------------------------------- dispatch
def _has_fast(kernel) -> bool:
    return hasattr(kernel, "torque_block")


def pair_block_fn(kernel, theta):
    """A function (x1, x2) -> (n, n) torque block for one pair, closed form when available."""
    n = kernel.n_joints
    if _has_fast(kernel):
        return lambda x1, x2: kernel.torque_block(theta, features(x1), features(x2))
    energy = lambda q1, qd1, q2, qd2: kernel.lagrangian(theta, q1, qd1, q2, qd2)  # noqa: E731
    return lambda x1, x2: torque_block_autodiff(energy, x1, x2, n)


def _blocks_to_matrix(B):
    """(N1, N2, n, n) pair blocks → (n·N1, n·N2) joint-major matrix."""
    N1, N2, n, _ = B.shape
    return jnp.transpose(B, (2, 0, 3, 1)).reshape(n * N1, n * N2)


def _chunk_stack(a, n_items, chunk, fill=None):
    """(n_items, …) → (n_chunks, chunk, …), padded with copies of the first item (or zeros)."""
    n_chunks = -(-n_items // chunk)
    pad = n_chunks * chunk - n_items
    if pad:
        extra = jnp.zeros((pad,) + a.shape[1:], a.dtype) if fill == "zeros" else jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])
        a = jnp.concatenate([a, extra])
    return a.reshape((n_chunks, chunk) + a.shape[1:])


def _chunked(fn, args, n_items: int, chunk: int, out_axis: int):
    """fn over the leading axis of every array in ``args`` in chunks of ``chunk`` items
    (``lax.map`` over a checkpointed chunk function, so reverse mode recomputes each chunk's
    intermediates instead of storing them); results concatenated along ``out_axis``."""
    if n_items <= chunk:
        return fn(*args)
    n_chunks = -(-n_items // chunk)
    out = jax.lax.map(lambda xs: jax.checkpoint(fn)(*xs), tuple(_chunk_stack(a, n_items, chunk) for a in args))
    out = jnp.moveaxis(out, 0, out_axis)  # chunk axis next to the item axis
    shape = out.shape[:out_axis] + (n_chunks * chunk,) + out.shape[out_axis + 2 :]
    return jax.lax.slice_in_dim(out.reshape(shape), 0, n_items, axis=out_axis)


#: chunking of the training Gram K(X, X): 16 × 16 tiles, 512 sample pairs per chunk, the fastest
#: of the tilings measured (docs/design.md, "Measurements behind the code's constants"): small
#: chunks keep each step of the backward scan's intermediates in cache.
SYMMETRIC_TILES = 16
SYMMETRIC_CHUNK_PAIRS = 512
#: fewest samples a tile holds (N = 250 still gets 16 tiles)
MIN_TILE_SAMPLES = 15
#: sample pairs per chunk of a cross-covariance K(X1, X2)
CROSS_CHUNK_PAIRS = 8192


def _tiling(X, n_tiles, chunk_pairs: int):
    """Tiling of the N samples of X into T tiles of t (the last padded with copies of X[0]):
    (T, t, pad, I, J, Xt, per_chunk) with I ≤ J the static tile pairs, Xt (T, t, 3n) the tiled
    inputs and per_chunk the tile pairs per chunk of at most ``chunk_pairs`` sample pairs.
    ``n_tiles=None``: :data:`SYMMETRIC_TILES`, but tiles of at least :data:`MIN_TILE_SAMPLES`."""
    N = X.shape[0]
    if n_tiles is None:
        # Tiny tiles buy nothing on the test suite's small sets (one chunk holds them all). With 1-sample
        # tiles all in one chunk, XLA also fused the tile computation into both a block and its
        # mirror and rounded them differently (K − Kᵀ up to 5e-13, 3 joints, 12 samples).
        T = max(1, min(SYMMETRIC_TILES, N // MIN_TILE_SAMPLES))
    else:
        T = max(1, min(int(n_tiles), N))
    t = -(-N // T)
    pad = T * t - N
    I, J = np.triu_indices(T)
    Xp = jnp.concatenate([X, jnp.broadcast_to(X[:1], (pad, X.shape[1]))]) if pad else X
    per_chunk = min(I.size, max(1, chunk_pairs // (t * t)))
    return T, t, pad, I, J, Xp.reshape(T, t, X.shape[1]), per_chunk


def _closed_form_tiles(kernel, theta, A, B):
    """(k, t, 3n) × (k, t, 3n) → (n, n, k, t, t) torque blocks from the kernel's closed form."""
    fa, fb = features(A), features(B)
    fa = type(fa)(*(v[..., None] for v in fa))  # (n, k, t, 1)
    fb = type(fb)(*(v[:, :, None, :] for v in fb))  # (n, k, 1, t)
    return kernel.torque_block(theta, fa, fb)


def _swap(B):
    """Block of the mirrored pair: K(x_b, x_a) = K(x_a, x_b)ᵀ, on (n, n, …, t, t) tiles."""
    return jnp.swapaxes(jnp.swapaxes(B, 0, 1), -1, -2)


def _assemble_symmetric(tiles, T, I, J, N, n):
    """(n, n, k, t, t) tiles I ≤ J → the (n·N, n·N) joint-major Gram: tiles below the diagonal
    are the mirrored ones and diagonal tiles are symmetrised, so K is exactly symmetric.

    One gather from [tiles, mirrored tiles, symmetrised diagonal tiles] by a static T × T index
    table, not T² slices and concatenations, which XLA compiles in a third of the time and memory
    (same values, bit for bit; docs/design.md)."""
    k = I.size
    t = tiles.shape[-1]
    position = {(int(i), int(j)): p for p, (i, j) in enumerate(zip(I, J))}
    diagonal = np.asarray([position[(i, i)] for i in range(T)])
    source = np.empty((T, T), dtype=np.int64)  # which of the k + k + T candidate tiles goes at (i, j)
    for i in range(T):
        for j in range(T):
            source[i, j] = 2 * k + i if i == j else (position[(i, j)] if i < j else k + position[(j, i)])
    mirrored = _swap(tiles)
    candidates = jnp.concatenate(
        [tiles, mirrored, 0.5 * (tiles[:, :, diagonal] + mirrored[:, :, diagonal])], axis=2)
    G = candidates[:, :, source.reshape(-1)].reshape(n, n, T, T, t, t)
    G = jnp.transpose(G, (0, 2, 4, 1, 3, 5)).reshape(n, T * t, n, T * t)[:, :N, :, :N]  # (j, a, l, b)
    return G.reshape(n * N, n * N)


def _tile_cotangents(dK, T, t, pad, I, J, N, n):
    """Transpose of :func:`_assemble_symmetric`: the cotangent of every tile I ≤ J, (k, n, n, t, t)."""
    C = jnp.transpose(dK.reshape(n, N, n, N), (0, 2, 1, 3))  # (j, l, a, b)
    if pad:
        C = jnp.pad(C, [(0, 0), (0, 0), (0, pad), (0, pad)])  # padded samples are sliced away
    C = C.reshape(n, n, T, t, T, t)
    upper = C[:, :, I, :, J, :]  # (k, n, n, t, t): advanced indices move to the front
    lower = C[:, :, J, :, I, :]
    weight = np.where(I == J, 0.5, 1.0).reshape(-1, 1, 1, 1, 1)
    return weight * (upper + jnp.swapaxes(jnp.swapaxes(lower, 1, 2), 3, 4))


def _symmetric_gram_autodiff(kernel, theta, X, block, chunk_pairs, n_tiles):
    N, n = X.shape[0], kernel.n_joints
    T, t, pad, I, J, Xt, per_chunk = _tiling(X, n_tiles, chunk_pairs)

    def tiles_fn(A, B):  # (k, t, 3n) × (k, t, 3n) → (n, n, k, t, t)
        Bk = jax.vmap(jax.vmap(jax.vmap(block, in_axes=(None, 0)), in_axes=(0, None)))(A, B)
        return jnp.transpose(Bk, (3, 4, 0, 1, 2))

    tiles = _chunked(tiles_fn, (Xt[I], Xt[J]), I.size, per_chunk, out_axis=2)
    return _assemble_symmetric(tiles, T, I, J, N, n)


def _closed_form_gram(kernel, n_tiles, chunk_pairs, theta, X):
    N, n = X.shape[0], kernel.n_joints
    T, t, pad, I, J, Xt, per_chunk = _tiling(X, n_tiles, chunk_pairs)
    tiles = _chunked(lambda A, B: _closed_form_tiles(kernel, theta, A, B), (Xt[I], Xt[J]), I.size,
                     per_chunk, out_axis=2)
    return _assemble_symmetric(tiles, T, I, J, N, n)


_closed_form_gram_vjp = jax.custom_vjp(_closed_form_gram, nondiff_argnums=(0, 1, 2))


def _closed_form_gram_fwd(kernel, n_tiles, chunk_pairs, theta, X):
    return _closed_form_gram(kernel, n_tiles, chunk_pairs, theta, X), (theta, X)


def _closed_form_gram_bwd(kernel, n_tiles, chunk_pairs, res, dK):
    """θ-cotangent Σ_tiles vjp(tile)(cotangent tile), accumulated chunk by chunk in a scan.

    Written out because JAX's own reverse mode through the chunked ``lax.map`` evaluated the
    linearised forward pass at about ten times the cost of the plain forward (docs/design.md);
    here the forward pass runs plain and each chunk is re-linearised only
    inside the backward scan. X is data: its cotangent is zero (see :func:`torque_gram`)."""
    theta, X = res
    N, n = X.shape[0], kernel.n_joints
    T, t, pad, I, J, Xt, per_chunk = _tiling(X, n_tiles, chunk_pairs)
    cot = _tile_cotangents(dK, T, t, pad, I, J, N, n)  # (k, n, n, t, t)
    A = _chunk_stack(Xt[I], I.size, per_chunk)
    B = _chunk_stack(Xt[J], I.size, per_chunk)
    Cc = _chunk_stack(cot, I.size, per_chunk, fill="zeros")

    def step(acc, xs):
        a, b, c = xs
        _, pull = jax.vjp(lambda th: _closed_form_tiles(kernel, th, a, b), theta)
        return acc + pull(jnp.moveaxis(c, 0, 2))[0], None

    grad, _ = jax.lax.scan(step, jnp.zeros_like(theta), (A, B, Cc))
    return grad, jnp.zeros_like(X)


_closed_form_gram_vjp.defvjp(_closed_form_gram_fwd, _closed_form_gram_bwd)


def torque_gram(kernel, theta, X1, X2=None, *, chunk_pairs: int | None = None, n_tiles: int | None = None):
    """Torque covariance K(X1, X2), (n·N1, n·N2), joint-major, without noise.

    With ``X2=None`` this is the training Gram K(X1, X1), computed from the tiles on and above
    the diagonal of an ``n_tiles`` × ``n_tiles`` tiling (default: see :func:`_tiling`; about half
    the pairs) and exactly
    symmetric (see :func:`_assemble_symmetric`); its θ-gradient has a custom VJP (see
    :func:`_closed_form_gram_bwd`) and X is treated as data (no gradient in X). Pairs are
    processed in chunks of ``chunk_pairs`` (see :func:`_chunked`; default
    :data:`SYMMETRIC_CHUNK_PAIRS` for K(X, X), :data:`CROSS_CHUNK_PAIRS` for K(X1, X2)),
    bounding peak memory — also under reverse-mode differentiation for the NLL gradient."""
    X1 = jnp.asarray(X1)
    if chunk_pairs is None:
        chunk_pairs = SYMMETRIC_CHUNK_PAIRS if X2 is None else CROSS_CHUNK_PAIRS
    n = kernel.n_joints
    fast = _has_fast(kernel)
    block = None if fast else pair_block_fn(kernel, theta)
    if X2 is None:
        if fast:  # X is data, not differentiated: the custom VJP gives the θ-gradient only
            return _closed_form_gram_vjp(kernel, n_tiles, chunk_pairs, theta, jax.lax.stop_gradient(X1))
        return _symmetric_gram_autodiff(kernel, theta, X1, block, chunk_pairs, n_tiles)
    X2 = jnp.asarray(X2)
    N1, N2 = X1.shape[0], X2.shape[0]

    def rows_fn(Xc):  # (r, 3n) against all of X2 → (n, n, r, N2)
        if fast:
            f1, f2 = pair_features(Xc, X2)
            return kernel.torque_block(theta, f1, f2)
        B = jax.vmap(jax.vmap(block, in_axes=(None, 0)), in_axes=(0, None))(Xc, X2)
        return jnp.transpose(B, (2, 3, 0, 1))

    rows = max(1, chunk_pairs // max(N2, 1))
    B = _chunked(rows_fn, (X1,), N1, rows, out_axis=2)  # (n, n, N1, N2)
    return jnp.transpose(B, (0, 2, 1, 3)).reshape(n * N1, n * N2)


def torque_maps(kernel, theta, Xs, X):
    """Linear maps of the torque: τ̂(Xs[r]) = A[r] @ α, A (Q, n, P) joint-major in P."""
    K = torque_gram(kernel, theta, Xs, X)  # (n·Q, n·m)
    Q = Xs.shape[0]
    n = kernel.n_joints
    return jnp.transpose(K.reshape(n, Q, -1), (1, 0, 2))


def kinetic_cov_fn(kernel, theta):
    """(q1, qd1, X) -> Cov(T(q1, q̇1), τ_l(X[b])) as (n_l, m): one state against all of X."""
    n = kernel.n_joints
    if hasattr(kernel, "kinetic_cov"):
        return lambda q1, qd1, X: kernel.kinetic_cov(theta, q1, qd1, features(X))
    kin = lambda a, b, c, d: kernel.kinetic(theta, a, b, c, d)  # noqa: E731
    return lambda q1, qd1, X: jax.vmap(lambda x2: kinetic_cov_autodiff(kin, q1, qd1, x2, n))(X).T


def potential_cov_fn(kernel, theta):
    """(q1, X) -> Cov(V(q1), τ_l(X[b])) as (n_l, m)."""
    n = kernel.n_joints
    if hasattr(kernel, "potential_cov"):
        return lambda q1, X: kernel.potential_cov(theta, q1, features(X))
    pot = lambda a, b: kernel.potential(theta, a, b)  # noqa: E731
    return lambda q1, X: jax.vmap(lambda x2: potential_cov_autodiff(pot, q1, x2, n))(X).T


def inertia_cov_fn(kernel, theta):
    """(q1, X) -> Cov(M_jk(q1), τ_l(X[b])) as (n, n, n_l, m).

    A kernel with only ``lagrangian`` (no energy split) uses it in place of ``kinetic``: the
    potential part does not depend on q̇, so ∂²/∂q̇² of the Lagrangian's covariance at q̇ = 0 is
    the inertia's."""
    n = kernel.n_joints
    if hasattr(kernel, "inertia_cov"):
        return lambda q1, X: kernel.inertia_cov(theta, q1, features(X))
    if hasattr(kernel, "kinetic"):
        kin = lambda a, b, c, d: kernel.kinetic(theta, a, b, c, d)  # noqa: E731
    else:
        kin = lambda a, b, c, d: kernel.lagrangian(theta, a, b, c, d)  # noqa: E731
    return lambda q1, X: jnp.moveaxis(
        jax.vmap(lambda x2: inertia_cov_autodiff(kin, q1, x2, n))(X), 0, -1
    )


def kinetic_maps(kernel, theta, q, qd, X):
    """T̂(q_r, q̇_r) = A[r] @ α; A (Q, P)."""
    f = kinetic_cov_fn(kernel, theta)
    return jax.vmap(lambda a, b: f(a, b, X).reshape(-1))(q, qd)


def potential_maps(kernel, theta, q, X):
    """V̂(q_r) = A[r] @ α; A (Q, P)."""
    f = potential_cov_fn(kernel, theta)
    return jax.vmap(lambda a: f(a, X).reshape(-1))(q)


def inertia_maps(kernel, theta, q, X):
    """M̂(q_r)[i, j] = A[r, i, j] @ α; A (Q, n, n, P), exactly symmetric in (i, j)."""
    f = inertia_cov_fn(kernel, theta)
    n = kernel.n_joints
    A = jax.vmap(lambda a: f(a, X).reshape(n, n, -1))(q)
    return 0.5 * (A + jnp.swapaxes(A, 1, 2))  # removes round-off asymmetry only


# --------------------------------------------------------------------------- posterior energies
def posterior_energies(kernel, theta, X, alpha):
    """The posterior kinetic and potential energy as functions, from training X (m, 3n) and α (P,).

    Returns ``(T_hat(q, qd), V_hat(q))``: T̂ = Σ_b Cov(T(·), τ(x_b)) α_b, V̂ likewise. Everything
    else is an operator on these: τ̂ = G(T̂ − V̂), M̂ = ∂²T̂/∂q̇², ĝ = ∂V̂/∂q, ĉ = G T̂ at q̈ = 0."""
    n = kernel.n_joints
    A = jnp.asarray(alpha).reshape(n, -1)  # [l, b], joint-major
    kc = kinetic_cov_fn(kernel, theta)
    pc = potential_cov_fn(kernel, theta)

    def T_hat(q, qd):
        return jnp.sum(kc(q, qd, X) * A)

    def V_hat(q):
        return jnp.sum(pc(q, X) * A)

    return T_hat, V_hat


def posterior_inertia(kernel, theta, X, alpha):
    """q -> M̂(q) (n, n) = Σ_b Cov(M(q), τ(x_b)) α_b, symmetric by construction."""
    n = kernel.n_joints
    A = jnp.asarray(alpha).reshape(n, -1)
    ic = inertia_cov_fn(kernel, theta)

    def M_hat(q):
        M = jnp.sum(ic(q, X) * A, axis=(-2, -1))
        return 0.5 * (M + M.T)

    return M_hat


def posterior_dynamics(kernel, theta, X, alpha):
    """(q, qd) -> (M̂, ĉ, ĝ) for one state: the kernel's closed form when it has one
    (``posterior_dynamics``, e.g. LIP), else the operator route on the posterior energies."""
    if hasattr(kernel, "posterior_dynamics"):
        pre = kernel.dynamics_constants(theta, features(X), jnp.asarray(alpha).reshape(kernel.n_joints, -1))
        return lambda q, qd: kernel.posterior_dynamics(theta, q, qd, pre)
    T_hat, V_hat = posterior_energies(kernel, theta, X, alpha)
    return dynamics_from_energies(T_hat, V_hat, posterior_inertia(kernel, theta, X, alpha))


def posterior_lagrangian(kernel, theta, X, alpha):
    """(q, qd) -> L̂(q, q̇) = Σ_b Cov(L(q, q̇), τ(x_b)) α_b = Σ_{l,b} (G'_l k_L)(x, x_b) α_lb, for an
    energy kernel with only ``lagrangian`` (no kinetic / potential split)."""
    n = kernel.n_joints
    A = jnp.asarray(alpha).reshape(n, -1)
    lag = lambda a, b, c, d: kernel.lagrangian(theta, a, b, c, d)  # noqa: E731

    def L_hat(q, qd):
        cov = jax.vmap(lambda x2: kinetic_cov_autodiff(lag, q, qd, x2, n))(X).T  # (n_l, m)
        return jnp.sum(cov * A)

    return L_hat


def lagrangian_dynamics(kernel, theta, X, alpha):
    """(q, qd) -> (M̂, ĉ, ĝ) from the posterior Lagrangian L̂ alone: M̂ = ∂²L̂/∂q̇² at q̇ = 0
    (symmetric, :func:`posterior_inertia`), ĝ = −∂L̂/∂q at q̇ = 0 (the torque at rest),
    ĉ = (G L̂)(q, q̇, 0) − ĝ. For an L̂ quadratic in q̇ this is the energy route exactly; otherwise
    M̂ is the inertia at rest (as inspection of τ̂ at q̇ = 0 gives it)."""
    L_hat = posterior_lagrangian(kernel, theta, X, alpha)
    M_hat = posterior_inertia(kernel, theta, X, alpha)

    def dyn(q, qd):
        g = -jax.grad(L_hat, argnums=0)(q, jnp.zeros_like(qd))
        c = lagrange(L_hat)(q, qd, jnp.zeros_like(qd)) - g
        return M_hat(q), c, g

    return dyn


def dynamics_from_energies(T_hat, V_hat, M_hat):
    """(q, qd) -> (M̂, ĉ, ĝ) from posterior energies: ĝ = ∇V̂, ĉ = G T̂ with q̈ = 0."""

    def dyn(q, qd):
        g = jax.grad(V_hat)(q)
        c = lagrange(T_hat)(q, qd, jnp.zeros_like(qd))
        return M_hat(q), c, g

    return dyn


# --------------------------------------------------------------------------- inspection
def inertia_by_inspection(torque, q):
    """M̂(q) of ANY inverse-dynamics model ``torque(q, qd, qdd) -> (n,)``, by inspection:
    τ is affine in q̈, so column j is τ(q, 0, e_j) − τ(q, 0, 0). Not symmetric in general."""
    n = q.shape[-1]
    z = jnp.zeros(n)
    g = torque(q, z, z)
    cols = jax.vmap(lambda e: torque(q, z, e) - g)(jnp.eye(n))  # row j = column j of M
    return cols.T


def gravity_by_inspection(torque, q):
    """ĝ(q) = τ(q, 0, 0)."""
    z = jnp.zeros(q.shape[-1])
    return torque(q, z, z)


def coriolis_by_inspection(torque, q, qd):
    """ĉ(q, q̇) = τ(q, q̇, 0) − τ(q, 0, 0)."""
    z = jnp.zeros(q.shape[-1])
    return torque(q, qd, z) - torque(q, z, z)


def inspection_inputs(q):
    """Inputs whose torque maps give M̂ by inspection: for each q_r (Q, n), the n + 1 states
    (q_r, 0, e_j) for j = 1..n then (q_r, 0, 0). Returns (Q·(n+1), 3n), grouped per q_r."""
    Q, n = q.shape
    E = jnp.concatenate([jnp.eye(n), jnp.zeros((1, n))])  # (n+1, n)
    qq = jnp.repeat(q, n + 1, axis=0)
    qdd = jnp.tile(E, (Q, 1))
    return jnp.concatenate([qq, jnp.zeros_like(qq), qdd], axis=1)


def inertia_maps_from_torque_maps(A_tau, n: int):
    """M̂ maps by inspection from torque maps at :func:`inspection_inputs`: (Q·(n+1), n, P) →
    (Q, n, n, P), with M̂[i, j] = A_τ(q, 0, e_j)[i] − A_τ(q, 0, 0)[i]."""
    A = A_tau.reshape(-1, n + 1, n, A_tau.shape[-1])
    cols = A[:, :n] - A[:, n:]  # (Q, j, i, P)
    return jnp.swapaxes(cols, 1, 2)
