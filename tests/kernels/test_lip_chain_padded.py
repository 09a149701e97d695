"""The chain kernel's closed forms, computed for all kinetic terms at once (each padded to n
joints), against nested autodiff of the scalar ``kinetic`` / ``lagrangian`` (an independent route),
at n = 3 on random inputs that include q̇ = 0 and kinetic factors f_im that are exactly zero."""

import jax
import jax.numpy as jnp
import numpy as np

import pdgp  # noqa: F401  (float64)
from pdgp.gp import operators as ops
from pdgp.kernels import ChainLIPKernel, features

from closed_form_pairs import closed_forms_and_autodiff

N = 3
ZERO_FACTORS = ((N - 1, 2), (1, 1))  # (term i, joint m): f_im = 0 at the first pair of points (term 1 is padded)


def _problem():
    rng = np.random.default_rng(2028)
    k = ChainLIPKernel(N)
    T = k.n_tri
    theta = 0.4 * rng.standard_normal(k.n_params)
    for i, m in ZERO_FACTORS:  # bc_im = b0_im, so f_im = −bc + b0 = 0 where s s' = 0, c c' = −1
        row = i * (i + 1) // 2 + m
        theta[T + 3 * row + 2] = theta[T + 3 * row + 1]
    X1 = rng.uniform(-2, 2, (3, 3 * N))
    X2 = rng.uniform(-2, 2, (4, 3 * N))
    for _, m in ZERO_FACTORS:
        X1[0, m], X2[0, m] = 0.0, np.pi
    X1[1, N : 2 * N] = 0.0  # q̇ = 0
    X2[2, N : 2 * N] = 0.0
    return k, jnp.asarray(theta), jnp.asarray(X1), jnp.asarray(X2)


def _close(fast, slow, rtol=1e-10):
    fast, slow = np.asarray(fast), np.asarray(slow)
    np.testing.assert_allclose(fast, slow, rtol=rtol, atol=rtol * float(np.abs(slow).max()))


def test_the_problem_has_exactly_zero_factors():
    k, theta, X1, X2 = _problem()
    W = k.weights(theta)
    f1, f2 = features(X1[0]), features(X2[0])
    f = W.b[..., 0] * (f1.s * f2.s) + W.b[..., 1] * (f1.c * f2.c) + W.b[..., 2]
    for i, m in ZERO_FACTORS:
        assert float(f[i, m]) == 0.0


def test_closed_forms_equal_autodiff_with_zero_factors_and_zero_velocities():
    k, theta, X1, X2 = _problem()
    fast, slow = closed_forms_and_autodiff(k, theta, X1, X2)
    for f, s in zip(fast, slow):
        _close(f, s)
        _close(f[0], s[0])  # the pair with the zero factors, on its own scale
    # the Gram's broadcast pair axes give the same blocks
    G = ops.torque_gram(k, theta, X1, X2).reshape(N, 3, N, 4)
    _close(jnp.transpose(G, (1, 3, 0, 2)).reshape(12, N, N), slow[0])


def test_posterior_read_outs_equal_the_checked_covariances():
    """M̂ = Σ Cov(M, τ_b) α_b and (ĉ, ĝ) from τ̂ = K α at q̈ = 0, against the inertia covariance
    and the torque Gram (both checked against autodiff above), at q̇ = 0 and at a factor f = 0."""
    k, theta, X1, X2 = _problem()
    rng = np.random.default_rng(7)
    alpha = jnp.asarray(rng.standard_normal(N * X2.shape[0]))
    A = alpha.reshape(N, -1)
    pre = k.dynamics_constants(theta, features(X2), A)

    @jax.jit
    def both(q, qd):
        M_ref = jnp.einsum("jklb,lb->jk", k.inertia_cov(theta, q, features(X2)), A)
        g_ref = ops.torque_gram(k, theta, jnp.concatenate([q, jnp.zeros(2 * N)])[None], X2) @ alpha
        tau = ops.torque_gram(k, theta, jnp.concatenate([q, qd, jnp.zeros(N)])[None], X2) @ alpha
        return k.posterior_dynamics(theta, q, qd, pre), k.posterior_inertia(theta, q, features(X2), A), (M_ref, g_ref, tau)

    for x in X1:
        (M, c, g), M_direct, (M_ref, g_ref, tau) = both(x[:N], x[N : 2 * N])
        _close(M, M_ref)
        _close(g, g_ref)
        np.testing.assert_allclose(c, tau - g_ref, rtol=1e-9, atol=1e-10 * float(np.abs(tau).max() + np.abs(g_ref).max()))
        _close(M_direct, M_ref)
