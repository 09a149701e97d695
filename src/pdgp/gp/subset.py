"""Informative subset selection: greedy information gain = block-pivoted Cholesky.

The rule (DESIGN.md §3): starting from the empty set, repeatedly add the sample a whose n torque
outputs most increase log det of the noisy Gram matrix of the chosen set,

    gain(a) = log det( S_a + σ² I_n ),   S_a = K_aa − K_aS (K_SS + σ² I)⁻¹ K_Sa,

i.e. the sample with the largest posterior (log-)generalised variance given the samples chosen so
far. Maintaining the Cholesky factor of K_SS + σ²I column block by column block gives every S_a
by rank-n downdates, so each step costs one kernel column block K(X, x_a) (N blocks of n × n) and
one O(N · n² · |S|) product; m steps cost O(N m² n²) flops (times n for the block structure) and
O(N n · m n) memory for the factor — never an N × N matrix. Ties go to the lowest index, so the
result is deterministic; chosen samples have their gain set to −∞, so none repeats.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from pdgp import _xla, names
from pdgp.errors import PdgpError


# θ is an argument of the compiled programs, not a constant baked into them: one program per
# kernel and shape serves every θ (the RBF kernel's data-driven θ, each test's subset), and JAX's
# persistent cache can find it again in a later process.
@functools.partial(_xla.jit, static_argnums=0)
def _diag_blocks(kernel, theta, X):
    return kernel.torque_blocks(theta)[0](X)


@functools.partial(_xla.jit, static_argnums=0)
def _cross_blocks(kernel, theta, X, x):
    return kernel.torque_blocks(theta)[1](X, x)


def _block_fns(kernel, theta):
    """(diag(X) -> (N, n, n), cross(X, x) -> (N, n, n)) torque-covariance blocks, compiled: the
    kernel's own :meth:`~pdgp.kernels.base.Kernel.torque_blocks`, θ an argument of the programs
    (one program per kernel and shape); a kernel that cannot be a static argument (not hashable)
    gets programs with its θ built in."""
    try:
        hash(kernel)
    except TypeError:
        diag, cross = kernel.torque_blocks(theta)
        return _xla.jit(diag), _xla.jit(cross)
    th = jnp.asarray(theta, dtype=jnp.float64)
    return (functools.partial(_diag_blocks, kernel, th), functools.partial(_cross_blocks, kernel, th))


def informative_subset(X, m: int, kernel, theta, *, noise_var: float | None = None, relative_noise: float = 1e-4):
    """Indices of the m most informative rows of X (N, 3n) under ``kernel`` with parameters
    ``theta``, chosen greedily by log-det gain (see module docstring).

    ``noise_var`` (σ² in the gain) defaults to ``relative_noise`` × the mean prior variance of
    the outputs, which makes the rule essentially a block-pivoted Cholesky of K while keeping the
    log-determinants finite. Returns an int64 array of m distinct indices in selection order."""
    X = np.asarray(X, dtype=float)
    N = X.shape[0]
    n = kernel.n_joints
    if not (isinstance(m, (int, np.integer)) and 1 <= m <= N):
        raise PdgpError(f"subset size must be an integer in [1, {N}], got {m!r}")
    diag_fn, cross_fn = _block_fns(kernel, theta)
    Xj = jnp.asarray(X)
    S = np.array(diag_fn(Xj))  # (N, n, n) prior blocks
    if noise_var is None:
        noise_var = relative_noise * float(np.mean(np.trace(S, axis1=1, axis2=2)) / n)
    S += noise_var * np.eye(n)
    # The factor is stored transposed, (m·n, N·n): each step appends n contiguous rows, and the
    # update below reads the first r rows as one contiguous block (2.5× faster than the (N, n, m·n)
    # layout's strided columns, the same products).
    Lt = np.zeros((m * n, N * n))
    chosen = np.zeros(N, dtype=bool)
    order = np.empty(m, dtype=np.int64)
    for t in range(m):
        sign, logdet = np.linalg.slogdet(S)
        score = np.where(sign > 0, logdet, -np.inf)
        score[chosen] = -np.inf
        a = int(np.argmax(score))  # first maximum: deterministic tie-breaking
        if not np.isfinite(score[a]):
            raise PdgpError(f"informative subset: no positive-definite candidate left after {t} picks")
        r = t * n
        C = np.array(cross_fn(Xj, Xj[a]))  # (N, n, n) = K(x_b, x_a)
        C[a] += noise_var * np.eye(n)
        if r:
            C -= (Lt[:r, a * n:(a + 1) * n].T @ Lt[:r]).T.reshape(N, n, n)
        try:
            P = np.linalg.cholesky(0.5 * (C[a] + C[a].T))
        except np.linalg.LinAlgError as exc:
            raise PdgpError(f"informative subset: pivot block not positive definite at step {t}") from exc
        # new factor columns: L_b,new = C_b P^{-T}, i.e. the rows P^{-1} C_bᵀ of the stored factor
        Lt[r : r + n] = np.linalg.solve(P, C.reshape(N * n, n).T)
        Lnew = Lt[r : r + n].T.reshape(N, n, n)
        S -= Lnew @ np.swapaxes(Lnew, 1, 2)
        chosen[a] = True
        order[t] = a
    return order


def select_informative(dataset, m: int = names.DEFAULT_SUBSET, *, kernel: str | object = "lip", theta=None, noise_var=None, tau=None):
    """Informative subset of a :class:`~pdgp.data.dataset.Dataset` (or an (N, 3n) input array).

    ``kernel`` is a registered kernel name (:mod:`pdgp.kernels.registry`) — "lip" (default: the
    LIP kernel at its documented initial hyper-parameters θ₀ = 0, one multi-output physics prior
    for every model, as the paper chooses one subset), "lip-chain" (likewise), "rbf" (the
    per-joint RBF kernels at their data-driven initialisation) — whose θ is its
    ``subset_theta(X, τ)`` unless ``theta`` is given, or a kernel object with ``theta``.
    ``tau`` (N, n): the torques, when ``dataset`` is an input array (else ``dataset.tau``).
    Returns int64 indices in selection order; if m ≥ N, all indices 0..N−1."""
    from pdgp.kernels.base import make_kernel

    X = dataset.inputs() if hasattr(dataset, "inputs") else np.asarray(dataset, dtype=float)
    if X.ndim != 2 or X.shape[1] % 3:
        raise PdgpError(f"inputs must be (N, 3n), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise PdgpError("inputs contain NaN or inf")
    N, n = X.shape[0], X.shape[1] // 3
    if isinstance(m, (bool, np.bool_)) or not isinstance(m, (int, np.integer)) or m < 1:
        raise PdgpError(f"subset size must be a positive integer, got {m!r}")
    if m >= N:
        return np.arange(N, dtype=np.int64)
    if isinstance(kernel, str):
        k = make_kernel(kernel, n)  # PdgpError naming the registered kernels
        if theta is None:
            Y = dataset.tau if hasattr(dataset, "tau") else (np.zeros((N, n)) if tau is None else tau)
            theta = k.subset_theta(X, np.asarray(Y, dtype=float))
    else:
        k = kernel
        if theta is None:
            raise PdgpError("a kernel object needs its hyper-parameters theta")
    return informative_subset(X, int(m), k, theta, noise_var=noise_var)
