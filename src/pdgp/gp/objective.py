"""The marginal-likelihood objective of :meth:`pdgp.models.gp_estimator.GPInverseDynamics.fit`, compiled once
per shape.

The optimiser's free parameters p are [θ, free noise part] and :func:`expand` maps them to the
full vector [θ, log σ_1..σ_n] under one of three noise settings (:data:`NOISE_KINDS`):

* ``"learned"`` — one free log σ_j per joint, floored: log σ = ½ log(floor² + exp(2p)) when the
  floor is > 0 (the floor's value is an argument; whether there is one is part of the setting);
* ``"shared"`` — one free log σ for every joint, floored the same way;
* ``"fixed"`` — no free noise: the known log σ (n,) is appended.

:func:`value_and_grad` and :func:`value` take the training data (X (m, 3n), Y (m, n)), the floor
and the fixed log σ as ARGUMENTS and the kernel and the noise setting as static (hashable)
arguments of their compiled programs. So the same programs serve every L-BFGS evaluation, every
revival round and every later fit of the same kernel and shapes in the process, and, with the
persistent compilation cache of :mod:`pdgp.jax_cache`, in later processes too (a program with the
data baked in as constants is a different program for every data set and is never found again;
a program with a host callback is never stored, hence the host step between programs below).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import _xla

#: the noise settings of a fit (see the module docstring)
NOISE_KINDS = ("learned", "shared", "fixed")


def floored(log_sd, floor, xp=jnp):
    """log of the floored std: ½ log(floor² + exp(2 log_sd)) (the caller applies it only for a floor > 0)."""
    return 0.5 * xp.log(floor**2 + xp.exp(2.0 * log_sd))


def expand(kind: str, has_floor: bool, n: int, p, floor, fixed_log_noise, xp=jnp):
    """Free parameters p → [θ, log σ_1..σ_n] under noise setting ``kind`` (see the module docstring)."""
    if kind == "fixed":
        return xp.concatenate([p, xp.asarray(fixed_log_noise)])
    if kind == "shared":
        tail = floored(p[-1:], floor, xp) if has_floor else p[-1:]
        return xp.concatenate([p[:-1], xp.repeat(tail, n)])
    tail = floored(p[-n:], floor, xp) if has_floor else p[-n:]
    return xp.concatenate([p[:-n], tail])


def nll(kernel, kind: str, has_floor: bool, p, X, Y, floor, fixed_log_noise):
    """Negative log marginal likelihood of torques Y (m, n) at X (m, 3n) at free parameters p
    (traceable: :func:`pdgp.gp.exact.nll` on the kernel's Gram; Adam's mini-batches use it)."""
    n = kernel.n_joints
    full = expand(kind, has_floor, n, p, floor, fixed_log_noise)
    return kernel.nll(full[:-n], full[-n:], X, Y)


@functools.partial(_xla.jit, static_argnums=(0, 1, 2))
def batch_value_and_grad(kernel, kind: str, has_floor: bool, p, X, Y, sel, floor, fixed_log_noise):
    """(NLL, ∂NLL/∂p) of the mini-batch ``sel`` (an int array) of X (m, 3n), Y (m, n): Adam's step
    (:func:`pdgp.gp.exact.train`), the data and the batch ARGUMENTS of one program per kernel, noise
    setting and shapes, so every fit of the same shapes reuses it (a closure over the data compiled
    a program of its own per fit, its data as constants, never found again by the persistent cache)."""
    return jax.value_and_grad(lambda q: nll(kernel, kind, has_floor, q, X[sel], Y[sel], floor, fixed_log_noise))(p)


# ----------------------------------------------------------------------------- L-BFGS's objective
# value_and_grad(p) = three compiled programs and a LAPACK step on the host:
#   K = gram(θ, X)                                        (compiled; the data an argument)
#   A = K + diag(σ²) + jitter, L = chol(A), α = A⁻¹y, NLL (LAPACK dpotrf on the host)
#   W = ½ (A⁻¹ − ααᵀ) with A⁻¹ from L (LAPACK dpotri)  = ∂NLL/∂K, ∂NLL/∂σ² = diag W
#   ∂NLL/∂θ = vjp(gram)(W)                                (compiled)
# and the chain rule through `expand`. The same formulas as pdgp.gp.exact.nll's custom VJP, but no host
# callback inside a compiled program: JAX's persistent cache does not store programs with host
# callbacks, and the NLL + gradient is the one that takes longest to compile.


@functools.partial(_xla.jit, static_argnums=0)
def _gram(kernel, theta, X):
    return kernel.gram(theta, X)


@functools.partial(_xla.jit, static_argnums=0)
def _gram_pullback(kernel, theta, X, W):
    _, pull = jax.vjp(lambda t: kernel.gram(t, X), theta)
    return pull(W)[0]


@functools.partial(_xla.jit, static_argnums=(0, 1, 2))
def _expand(kind, has_floor, n, p, floor, fixed_log_noise):
    return expand(kind, has_floor, n, p, floor, fixed_log_noise)


@functools.partial(_xla.jit, static_argnums=(0, 1, 2))
def _expand_pullback(kind, has_floor, n, p, floor, fixed_log_noise, g_full):
    _, pull = jax.vjp(lambda q: expand(kind, has_floor, n, q, floor, fixed_log_noise), p)
    return pull(g_full)[0]


def _host_nll(K, y, noise, grad: bool):
    """(NLL, W = ∂NLL/∂K or None) of A = K + diag(noise) + jitter by LAPACK; (nan, None) when A
    does not factor. The jitter is :data:`pdgp.gp.exact.NLL_JITTER` × mean diagonal, as in pdgp.gp.exact.nll
    (a constant for the gradient)."""
    import scipy.linalg

    from pdgp.gp.exact import NLL_JITTER

    A = np.array(K, dtype=np.float64)  # C order; A symmetric, so A.T (Fortran order) is A for LAPACK
    P = A.shape[0]
    d = np.einsum("ii->i", A)
    d += noise
    d += NLL_JITTER * d.mean()
    if not np.all(np.isfinite(A)):
        return float("nan"), None
    # upper Cholesky U of the Fortran-order view is Lᵀ: its C-order view is the lower factor L
    U, info = scipy.linalg.lapack.dpotrf(A.T, lower=0, clean=1, overwrite_a=1)
    if info != 0:
        return float("nan"), None
    L = U.T
    z = scipy.linalg.solve_triangular(L, y, lower=True, check_finite=False)
    value = 0.5 * float(z @ z) + float(np.sum(np.log(np.diagonal(L)))) + 0.5 * P * np.log(2.0 * np.pi)
    if not grad:
        return value, None
    alpha = scipy.linalg.solve_triangular(L, z, lower=True, trans=1, check_finite=False)
    inv, info = scipy.linalg.lapack.dpotri(U, lower=0, overwrite_c=1)  # upper (Fortran) = lower (C) of A⁻¹
    if info != 0:
        return float("nan"), None
    low = inv.T  # C order: A⁻¹ on and below the diagonal, zeros above (clean=1)
    W = low + low.T
    np.einsum("ii->i", W)[:] = np.diagonal(low)
    W -= np.outer(alpha, alpha)
    W *= 0.5
    return value, W


def value_and_grad(kernel, kind: str, has_floor: bool, p, X, Y, floor, fixed_log_noise):
    """(NLL, ∂NLL/∂p (numpy)) of :func:`nll`: the same value and gradient as
    ``jax.value_and_grad(nll, argnums=3)`` (to rounding), from programs compiled once per
    (kernel, noise setting, shapes) that JAX's persistent cache can store (see the comment
    above). A factorisation that fails gives (nan, nan gradient), as pdgp.gp.exact.nll does."""
    n = kernel.n_joints
    full = _expand(kind, has_floor, n, p, floor, fixed_log_noise)
    theta, log_sd = full[:-n], np.asarray(full[-n:])
    m = X.shape[0]
    var = np.exp(2.0 * log_sd)
    y = np.asarray(Y).T.reshape(-1)
    K = _gram(kernel, theta, X)
    value, W = _host_nll(np.asarray(K), y, np.repeat(var, m), grad=True)
    if W is None:
        return value, np.full(np.shape(p), np.nan)
    g_theta = _gram_pullback(kernel, theta, X, jnp.asarray(W))
    g_log_sd = 2.0 * var * np.einsum("ii->i", W).reshape(n, m).sum(axis=1)
    g_full = jnp.concatenate([g_theta, jnp.asarray(g_log_sd)])
    return value, np.asarray(_expand_pullback(kind, has_floor, n, p, floor, fixed_log_noise, g_full))


def value(kernel, kind: str, has_floor: bool, p, X, Y, floor, fixed_log_noise) -> float:
    """The NLL alone (the revival's restart grid), as :func:`value_and_grad`'s value. Its LAPACK
    step runs on :data:`pdgp.gp.exact.NLL_BLAS_THREADS` BLAS threads, as L-BFGS's evaluations do
    (:func:`pdgp.gp.exact.train`): the revival calls it outside the optimiser's thread limit, and on the
    shared 2-core machine a second spinning BLAS thread made the quick protocol's 31 restart-grid
    NLLs (560 × 560 Gram) 0.55 s each instead of 0.11 s (docs/fit_speed.md)."""
    from threadpoolctl import threadpool_limits

    from pdgp.gp.exact import NLL_BLAS_THREADS

    n = kernel.n_joints
    full = _expand(kind, has_floor, n, p, floor, fixed_log_noise)
    var = np.exp(2.0 * np.asarray(full[-n:]))
    K = _gram(kernel, full[:-n], X)
    with threadpool_limits(limits=NLL_BLAS_THREADS, user_api="blas"):
        return _host_nll(np.asarray(K), np.asarray(Y).T.reshape(-1), np.repeat(var, X.shape[0]), grad=False)[0]


def gram_nll(kernel, theta, X, y, noise) -> float:
    """NLL of a stacked target y (P,) under K(X, X) at θ plus diag(noise) (P,), by the objective's
    compiled Gram (the program the fit of the same kernel and shape runs) and the host LAPACK step
    on :data:`pdgp.gp.exact.NLL_BLAS_THREADS` threads; nan when it does not factor. The LIP initial-scale
    grid (:func:`pdgp.kernels.lip_init.lip_init_params`) uses it, so it compiles nothing of its own."""
    from threadpoolctl import threadpool_limits

    from pdgp.gp.exact import NLL_BLAS_THREADS

    K = _gram(kernel, theta, X)
    with threadpool_limits(limits=NLL_BLAS_THREADS, user_api="blas"):
        return _host_nll(np.asarray(K), np.asarray(y), np.asarray(noise), grad=False)[0]


def gram(kernel, theta, X):
    """K(X, X) (n·m, n·m) through the objective's compiled Gram (one program per kernel and shape)."""
    return _gram(kernel, theta, X)


def hashable(kernel) -> bool:
    """Whether ``kernel`` can be a static argument (a frozen dataclass can; a user's object may not)."""
    try:
        hash(kernel)
    except TypeError:
        return False
    return True
