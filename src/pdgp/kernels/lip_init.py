"""Data-driven initialisation and revival of switched-off terms for the LIP family of kernels.

:meth:`pdgp.kernels.LIPKernel.initial_params` and :meth:`~pdgp.kernels.LIPKernel.revive` are
these functions; they live apart from the closed forms because they run marginal likelihoods.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from pdgp import _xla
from pdgp.gp import exact as gp, objective, operators

#: initial noise variance of joint j as a fraction of the training torque variance var(τ_j)
LIP_NOISE_INIT_FRACTION = 1e-2
#: at most this many training samples enter the marginal-likelihood grid of the initial scales
LIP_INIT_SAMPLES = 100


def lip_init_params(kern, X, Y, log_noise=None) -> np.ndarray:
    """Data-driven initial LIP hyper-parameters [θ₀ (kern.n_params), log σ_j (n)].

    Noise: σ_j² = :data:`LIP_NOISE_INIT_FRACTION` · var(τ_j) (floored at 1e-8), one per joint,
    unless ``log_noise`` (n,) gives it (a known, fixed noise).
    Signal scale: θ₀ is the documented default 0 (every weight 1) shifted by two log scales,
    s_T on the kinetic and s_V on the potential kernel, applied as log a += s_T/2 and
    log p += s_V/n — k_T is quadratic in the a weights and k_V a product of n factors linear in
    the p weights, so this multiplies k_T by e^{s_T} and k_V by e^{s_V} while every weight keeps
    its reference meaning (the b weights stay 1). At θ = 0 the prior torque variance is orders of
    magnitude above the data's (1e5–1e7 against 1–450 on the Panda), and matching the mean
    diagonal instead underfits (a few fast samples dominate it), so the scales are chosen by the
    marginal likelihood itself, with the noise at its initial value: a grid over a common
    s = s_T = s_V in [−24, 8] (step 2), refined by ±1, then a grid over the offset s_V − s_T
    in [−12, 12] (step 2): about 30 NLL evaluations (one compile), on at most
    :data:`LIP_INIT_SAMPLES` evenly spaced samples of the training set to keep this cheap."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    d = np.maximum(Y.var(axis=0), 1e-12)
    if log_noise is None:
        log_noise = np.log(np.maximum(LIP_NOISE_INIT_FRACTION * d, 1e-8)) / 2.0
    log_noise = np.asarray(log_noise, dtype=np.float64)
    if X.shape[0] > LIP_INIT_SAMPLES:
        keep = np.unique(np.linspace(0, X.shape[0] - 1, LIP_INIT_SAMPLES).round().astype(int))
        X, Y = X[keep], Y[keep]
    X = jnp.asarray(X)
    m = X.shape[0]
    y = jnp.asarray(Y.T.reshape(-1))
    noise = jnp.repeat(jnp.exp(2.0 * jnp.asarray(log_noise)), m)

    def theta(s_t, s_v):
        return _scaled_theta(kern, s_t, s_v, np)

    shared = objective.hashable(kern)

    def value(s_t, s_v):  # the fit's own compiled Gram (same kernel and shape), the data its arguments
        if shared:
            v = objective.gram_nll(kern, jnp.asarray(theta(s_t, s_v)), X, y, noise)
        else:
            v = float(_scale_nll(kern, jnp.float64(s_t), jnp.float64(s_v), X, y, noise))
        return v if np.isfinite(v) else np.inf

    grid = [(value(s, s), s) for s in np.arange(-24.0, 8.1, 2.0)]
    v0, s0 = min(grid)
    v0, s0 = min([(v0, s0)] + [(value(s, s), s) for s in (s0 - 1.0, s0 + 1.0)])
    best = (v0, s0, s0)
    for u in np.arange(-12.0, 12.1, 2.0):
        if u != 0.0:
            best = min(best, (value(s0, s0 + u), s0, s0 + u))
    if not np.isfinite(best[0]):
        best = (np.inf, 0.0, 0.0)
    return np.concatenate([np.asarray(theta(best[1], best[2])), log_noise])


def _scaled_theta(kern, s_t, s_v, xp=jnp):
    """θ₀ = 0 shifted by the log kinetic scale s_T (log a += s_T/2) and potential scale s_V (log p += s_V/n)."""
    n, T = kern.n_joints, kern.n_tri
    mask_a = np.zeros(kern.n_params)
    mask_a[:T] = 0.5
    mask_p = np.zeros(kern.n_params)
    mask_p[4 * T:] = 1.0 / n
    return xp.asarray(kern.init_params(), dtype=np.float64) + s_t * mask_a + s_v * mask_p


@functools.partial(_xla.jit, static_argnums=0)
def _scale_nll(kern, s_t, s_v, X, y, noise):
    return gp.nll(operators.torque_gram(kern, _scaled_theta(kern, s_t, s_v), X), y, noise)


#: a kinetic term whose prior torque variance is below this fraction of σ_j² on every joint is "dead"
LIP_DEAD_TERM_RATIO = 1e-6
#: common log a_ik tried for a revived term (its b weights restart at ½, so f(q, q) = 1)
LIP_REVIVE_GRID = np.arange(-12.0, 2.1, 1.0)
#: rounds of revival + continued optimisation after the first optimisation
LIP_REVIVE_ROUNDS = 2


def _kinetic_term_of_a(n: int) -> np.ndarray:
    """Kinetic term (0-based) of every a weight and of every b row, in θ's i-outer order."""
    return np.repeat(np.arange(n), np.arange(1, n + 1))


def lip_term_variances(kern, theta, X, noise_var) -> np.ndarray:
    """(n, n) ratio [term i, joint j] = mean over X of the prior variance that kinetic term i alone
    puts on τ_j, divided by the noise variance σ_j². Term i is isolated by giving every other
    a weight and every p weight the value exp(−800) = 0 exactly."""
    n, T = kern.n_joints, kern.n_tri
    theta = np.asarray(theta, dtype=np.float64)
    rows = _kinetic_term_of_a(n)
    isolated = np.repeat(theta[None], n, axis=0)
    for i in range(n):
        isolated[i, :T][rows != i] = -800.0
        isolated[i, 4 * T:] = -800.0
    prior = np.asarray(_lip_prior_diag_per_theta(kern, jnp.asarray(isolated), jnp.asarray(X)))  # (n, N, n)
    return prior.mean(axis=1) / np.asarray(noise_var)[None, :]


def lip_revive_dead_terms(kern, theta, X, noise_var, nll_of_theta, current_nll=None):
    """Restart kinetic terms the marginal-likelihood optimisation switched off.

    A term whose prior variance fell below :data:`LIP_DEAD_TERM_RATIO` σ_j² on every joint has a
    vanishing gradient (every derivative of the NLL in its weights is proportional to its
    variance), so no gradient method brings it back even when the data need it. Measured on the
    simulated Panda: L-BFGS switched off term 7 (the only one carrying q̇_7), inflated σ_7 to
    0.036 N·m (true 0.01) and left joint 7 at 145 % nMSE; restarting the term lowered the NLL from
    −847 to −1028 before any further optimisation. Each dead term restarts with b = ½ and a
    common log a from :data:`LIP_REVIVE_GRID`; the restart is kept only if it lowers
    ``nll_of_theta`` (kernel θ → NLL on the training subset, noise unchanged); ``current_nll`` is
    its value at ``theta`` when the caller has it (then ``nll_of_theta`` runs only if a term is dead).
    Returns (θ, [(term, NLL before, NLL after), …]) with 1-based term numbers."""
    n, T = kern.n_joints, kern.n_tri
    theta = np.asarray(theta, dtype=np.float64).copy()
    ratio = lip_term_variances(kern, theta, X, noise_var)
    dead = [i for i in range(n) if ratio[i].max() < LIP_DEAD_TERM_RATIO]
    rows = _kinetic_term_of_a(n)
    revived = []
    if not dead:
        return theta, revived
    current = float(nll_of_theta(theta)) if current_nll is None else float(current_nll)
    for i in dead:
        best = (current, None)
        for c in LIP_REVIVE_GRID:
            th = theta.copy()
            th[:T][rows == i] = c
            th[T:4 * T].reshape(T, 3)[rows == i] = np.log(0.5)
            v = float(nll_of_theta(th))
            if np.isfinite(v) and v < best[0]:
                best = (v, th)
        if best[1] is not None:
            revived.append((i + 1, current, best[0]))
            theta, current = best[1], best[0]
    return theta, revived


@functools.partial(_xla.jit, static_argnums=0)
def _lip_prior_diag_per_theta(kern, thetas, Xs):
    return jax.lax.map(lambda th: kern.prior_diag(th, Xs), thetas)
