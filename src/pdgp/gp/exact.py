"""Exact Gaussian-process regression in JAX, float64: factorisation, posterior, NLL, training.

Everything here works on an assembled Gram matrix K (P × P) and a stacked target y (P,) in the
joint-major layout of :mod:`pdgp.gp.operators` (y[j*m + a] = τ_j of sample a), with a per-output noise
variance vector (σ² repeated for a multi-output kernel, σ_j² per joint block for independent GPs).

* :func:`cholesky` — Cholesky of K + diag(noise) with escalating jitter; raises
  :class:`~pdgp.errors.PdgpError` when it never factors.
* :func:`posterior_alpha`, :func:`posterior_mean`, :func:`posterior_variance`.
* :func:`nll` — negative log marginal likelihood, jit/grad-friendly (fixed relative jitter).
* :func:`train` — hyper-parameter optimisation: full-batch L-BFGS (SciPy, default) or optax Adam
  on mini-batches (the authors' recipe); progress bar, NLL trace, NaN → clear error, explicit seed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pdgp import _xla
from pdgp.errors import PdgpError

#: relative jitter (× mean diagonal) added inside the differentiable NLL for round-off safety
NLL_JITTER = 1e-10
#: BLAS/LAPACK threads while L-BFGS evaluates the NLL (the Cholesky factor and the inverse from
#: it run in the BLAS that jaxlib and SciPy share): one, because on a busy machine a second
#: spinning BLAS thread made the factorisation of a 1750 × 1750 Gram 13× slower (docs/fit_speed.md)
NLL_BLAS_THREADS = 1


def cholesky(K, noise, *, max_tries: int = 10, start: float = 1e-12):
    """Lower Cholesky factor of K + diag(noise), escalating jitter ×10 from 0 then ``start``·mean
    diagonal until it factors. Returns (L, jitter_added). Raises PdgpError if it never factors."""
    A, finite, scale = _noisy_gram(jnp.asarray(K), jnp.asarray(noise))
    if not bool(finite):
        raise PdgpError("Gram matrix contains NaN or inf; check the inputs and hyper-parameters")
    scale = float(scale)
    jitter = 0.0
    for attempt in range(max_tries + 1):
        L, ok = _jittered_cholesky(A, jitter)
        if bool(ok):
            return L, jitter
        jitter = start * scale * (10.0**attempt)
    raise PdgpError(
        f"Cholesky of the {A.shape[0]}×{A.shape[0]} Gram matrix failed even with jitter "
        f"{jitter / 10:.3g} (relative {start * 10 ** (max_tries - 1):.1g}); the kernel matrix is "
        "not positive definite — check for duplicated inputs or an extreme hyper-parameter"
    )


# Two compiled programs per shape instead of a dozen single operations, each a program of its own
# (compiled in every process: too quick for the persistent cache to keep); the same operations.
@jax.jit
def _noisy_gram(K, noise):
    A = K + jnp.diag(jnp.broadcast_to(noise, (K.shape[0],)))
    return A, jnp.all(jnp.isfinite(A)), jnp.mean(jnp.diag(A))


@jax.jit
def _jittered_cholesky(A, jitter):
    L = jnp.linalg.cholesky(A + jitter * jnp.eye(A.shape[0]))
    return L, jnp.all(jnp.isfinite(L))


def cho_solve(L, b):
    """(L Lᵀ)⁻¹ b."""
    return jax.scipy.linalg.cho_solve((L, True), b)


def posterior_alpha(K, y, noise):
    """α* = (K + diag(noise))⁻¹ y via a jittered Cholesky. Returns (alpha, L)."""
    L, _ = cholesky(K, noise)
    return cho_solve(L, jnp.asarray(y)), L


def posterior_mean(K_star, alpha):
    """f̂ = K_{*X} α (any leading shape of K_star, last axis P)."""
    return jnp.asarray(K_star) @ alpha


def posterior_variance(k_star_diag, K_star, L):
    """diag Cov = k(x*, x*) − diag(K_{*X} (K + Σ)⁻¹ K_{X*}), K_star (Q, P), L the Cholesky factor."""
    V = jax.scipy.linalg.solve_triangular(L, jnp.asarray(K_star).T, lower=True)
    return jnp.asarray(k_star_diag) - jnp.sum(V * V, axis=0)


def _nll_forward(K, y, noise):
    P = K.shape[0]
    A = K + jnp.diag(jnp.broadcast_to(noise, (P,)))
    A = A + NLL_JITTER * jnp.mean(jnp.diag(A)) * jnp.eye(P)
    L = jnp.linalg.cholesky(A)
    z = jax.scipy.linalg.solve_triangular(L, y, lower=True)
    value = 0.5 * jnp.dot(z, z) + jnp.sum(jnp.log(jnp.diag(L))) + 0.5 * P * jnp.log(2.0 * jnp.pi)
    return value, L, z


def _potri_host(L):
    import scipy.linalg

    inv, info = scipy.linalg.lapack.dpotri(np.asarray(L), lower=1)
    inv = np.tril(inv)
    return (inv + np.tril(inv, -1).T).astype(np.float64)


def _inverse_from_cholesky(L):
    """A⁻¹ from A = L Lᵀ. On CPU, LAPACK's dpotri (n³/3 flops, through a host callback); on an
    accelerator L⁻ᵀL⁻¹ with a triangular solve and a matrix product, which is fast there."""
    if jax.default_backend() == "cpu":
        return jax.pure_callback(_potri_host, jax.ShapeDtypeStruct(L.shape, L.dtype), L, vmap_method="sequential")
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(L.shape[0], dtype=L.dtype), lower=True)
    return Linv.T @ Linv


@jax.custom_vjp
def nll(K, y, noise):
    """Negative log marginal likelihood ½ yᵀA⁻¹y + ½ log|A| + P/2 log 2π, A = K + diag(noise).

    Differentiable and jit-able: a fixed tiny relative jitter stands in for the escalation of
    :func:`cholesky` (a failed factorisation shows up as NaN and :func:`train` reports it).
    The gradient is the closed form ∂/∂K = ½(A⁻¹ − ααᵀ), ∂/∂noise = its diagonal,
    ∂/∂y = α (custom VJP): one Cholesky and one inverse from it, instead of differentiating
    through the factorisation (about half the flops and no stored intermediates)."""
    return _nll_forward(K, y, noise)[0]


def _nll_fwd(K, y, noise):
    value, L, z = _nll_forward(K, y, noise)
    return value, (L, z, jnp.shape(noise))


def _nll_bwd(res, g):
    L, z, noise_shape = res
    P = L.shape[0]
    alpha = jax.scipy.linalg.solve_triangular(L, z, lower=True, trans=1)
    W = 0.5 * (_inverse_from_cholesky(L) - jnp.outer(alpha, alpha))  # jitter treated as a constant
    dK = g * W
    dnoise = jnp.diag(dK)
    if noise_shape == ():
        dnoise = jnp.sum(dnoise)
    else:
        dnoise = jnp.broadcast_to(dnoise, (P,)) if noise_shape == (P,) else jnp.sum(dnoise).reshape(noise_shape)
    return dK, g * alpha, dnoise


nll.defvjp(_nll_fwd, _nll_bwd)


@dataclass
class TrainResult:
    """Outcome of :func:`train`: final parameters, NLL trace (one value per step; for Adam the
    mini-batch NLL per sample), method, step count and (L-BFGS) evaluation count."""

    params: np.ndarray
    trace: list = field(default_factory=list)
    method: str = "lbfgs"
    n_steps: int = 0
    converged: bool = False
    #: L-BFGS: NLL + gradient evaluations at distinct points (line-search trials included)
    n_evals: int = 0
    #: L-BFGS: wall seconds of each of those evaluations, in order (the first one compiles,
    #: unless the program was compiled before)
    eval_seconds: list = field(default_factory=list)


@_xla.jit
def _adam_apply(p, g, state, lr):
    """One Adam update (optax, default moments) with the learning rate an argument: one program
    per parameter shape for every fit, not one per call of :func:`train`."""
    upd, state = optax.adam(lr).update(g, state, p)
    return optax.apply_updates(p, upd), state


def _check_finite(value, grad, step, method):
    if not (np.isfinite(value) and np.all(np.isfinite(grad))):
        raise PdgpError(
            f"hyper-parameter training ({method}) produced a non-finite NLL or gradient at step "
            f"{step} (NLL={value}); try a smaller learning rate, fewer steps, or check the data "
            "for NaN/inf and duplicated samples"
        )


def train(  # noqa: C901  (issue 38: split pending)
    loss,
    params0,
    n_data: int,
    *,
    method: str = "lbfgs",
    max_steps: int = 100,
    learning_rate: float = 0.01,
    batch_size: int = 100,
    seed: int = 0,
    progress: bool = True,
    tol: float = 1e-7,
    desc: str = "NLL",
    value_and_grad=None,
):
    """Minimise ``loss(params, index)`` over params with optax.

    ``loss(params, idx)`` is the NLL of the data subset ``idx`` (an int array). With
    ``method="lbfgs"`` the full index is used every step (SciPy L-BFGS-B on a jit-compiled
    value-and-gradient; deterministic; stops after ``max_steps`` iterations or when the relative
    NLL change falls under ``tol``; a trial step with non-finite NLL is backed off from, a
    non-finite NLL at the start or the end raises PdgpError); with ``method="adam"`` each step uses a mini-batch of
    ``batch_size`` samples drawn without replacement per epoch from ``np.random.default_rng(seed)``
    (the authors' recipe: Adam, lr 0.01, mini-batches of 100 treated as exact GPs);
    ``max_steps`` counts optimiser steps for L-BFGS and epochs for Adam.
    ``value_and_grad``: for L-BFGS, an already compiled ``params -> (NLL, gradient)`` of the full
    index; a caller that trains the same loss several times passes one, so it compiles once. For
    Adam, a compiled ``(params, idx) -> (NLL, gradient)`` of a mini-batch (the same role: e.g.
    :func:`pdgp.gp.objective.batch_value_and_grad` with the data as arguments).
    """
    from tqdm.auto import tqdm

    params = jnp.asarray(params0, dtype=jnp.float64)
    full = jnp.arange(n_data)
    trace: list[float] = []
    if method == "lbfgs":
        # SciPy's L-BFGS-B drives a jit-compiled value-and-gradient: the line search runs in
        # Python, so only the NLL and its gradient are compiled (once), not an unrolled search.
        import scipy.optimize

        vg = value_and_grad if value_and_grad is not None else _xla.jit(jax.value_and_grad(lambda p: loss(p, full)))
        # the first evaluation compiles: the bar says so, and its clock (rate, ETA) restarts after it
        bar = tqdm(total=max_steps, desc=f"{desc} (L-BFGS, compiling)", disable=not progress, leave=False)
        evals = {"n": 0, "bad": 0, "last": None, "distinct": 0}
        eval_seconds: list[float] = []
        # the last few points' (NLL, gradient): the start, SciPy's first call and the end are the
        # same points, evaluated once (identical values, so the optimiser's path is unchanged)
        seen: dict = {}

        def evaluate(x):
            key = np.asarray(x, dtype=np.float64).tobytes()
            if key not in seen:
                t = time.perf_counter()
                v, g = vg(jnp.asarray(x, dtype=jnp.float64))
                v, g = float(v), np.asarray(g, dtype=np.float64)
                eval_seconds.append(time.perf_counter() - t)
                evals["distinct"] += 1
                if len(seen) >= 4:
                    seen.pop(next(iter(seen)))
                seen[key] = (v, g)
            v, g = seen[key]
            return v, g.copy()

        def fun(x):
            v, g = evaluate(x)
            evals["n"] += 1
            if not (np.isfinite(v) and np.all(np.isfinite(g))):
                if evals["n"] == 1:
                    _check_finite(v, g, 0, "L-BFGS")
                # a trial step the line search must back off from: huge value, no direction
                evals["bad"] += 1
                return 1e300, np.zeros_like(g)
            evals["last"] = v
            return v, g

        def callback(xk):
            trace.append(evals["last"])
            bar.update(1)
            bar.set_postfix(nll=f"{evals['last']:.4g}")

        from threadpoolctl import threadpool_limits

        x0 = np.asarray(params, dtype=np.float64)
        with threadpool_limits(limits=NLL_BLAS_THREADS, user_api="blas"):
            trace.append(evaluate(x0)[0])
            _check_finite(trace[0], np.zeros(1), 0, "L-BFGS")
            bar.set_description_str(f"{desc} (L-BFGS)", refresh=False)
            bar.reset(total=max_steps)
            res = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", callback=callback,
                                          options={"maxiter": max_steps, "ftol": tol, "gtol": 1e-9, "maxcor": 20})
            bar.close()
            x = np.asarray(res.x, dtype=np.float64)
            final = evaluate(x)[0]
        if not np.isfinite(final):
            _check_finite(final, np.zeros(1), res.nit, "L-BFGS")
        if trace[-1] != final:
            trace.append(final)
        return TrainResult(x, trace, "lbfgs", int(res.nit), bool(res.success), evals["distinct"], eval_seconds)

    if method != "adam":
        raise PdgpError(f"optimizer must be 'lbfgs' or 'adam', got {method!r}")
    state = optax.adam(learning_rate).init(params)
    grad_fn = value_and_grad if value_and_grad is not None else _xla.jit(jax.value_and_grad(loss))
    lr = jnp.asarray(learning_rate, dtype=jnp.float64)

    def apply(p, g, state):
        return _adam_apply(p, g, state, lr)

    rng = np.random.default_rng(seed)
    bs = max(1, min(batch_size, n_data))
    n_batches = n_data // bs  # drop the ragged tail so every batch has one compiled shape
    # the first batch compiles: the bar says so, and its clock (rate, ETA) restarts after it
    bar = tqdm(total=max_steps, desc=f"{desc} (Adam, compiling)", disable=not progress, leave=False)
    k = 0
    for _epoch in range(max_steps):
        perm = rng.permutation(n_data)
        for b in range(n_batches):
            idx = jnp.asarray(np.sort(perm[b * bs : (b + 1) * bs]))
            v, g = grad_fn(params, idx)
            v = float(v)
            _check_finite(v, np.asarray(g), k, "Adam")
            trace.append(v / bs)
            params, state = apply(params, g, state)
            if k == 0:  # both programs are compiled now
                bar.set_description_str(f"{desc} (Adam)", refresh=False)
                bar.reset(total=max_steps)
            k += 1
        bar.update(1)
        bar.set_postfix(nll=f"{trace[-1]:.4g}")
    bar.close()
    return TrainResult(np.asarray(params), trace, "adam", k, False)
