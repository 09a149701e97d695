"""Chain-invariant LIP kernel: its defining formula, every closed form against autodiff, and the
physics it encodes (a two-link arm's kinetic energy lies in its span)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pdgp  # noqa: F401  (float64)
from pdgp.gp import operators as ops
from pdgp.kernels import ChainLIPKernel, LIPKernel

from closed_form_pairs import closed_forms_and_autodiff
from random_posterior import random_posterior
from twolink import TwoLinkArm


def np_chain_kinetic(a, b, q1, qd1, q2, qd2):
    """k_T of the chain kernel written directly as a double sum over velocity pairs (numpy)."""
    n = q1.size
    f = b[..., 0] * np.sin(q1) * np.sin(q2) + b[..., 1] * np.cos(q1) * np.cos(q2) + b[..., 2]
    total = 0.0
    for i in range(n):
        for k in range(i + 1):
            for l in range(i + 1):
                prod = np.prod([f[i, m] ** 2 for m in range(min(k, l) + 1, i + 1)])
                total += a[i, k] * a[i, l] * qd1[k] * qd2[k] * qd1[l] * qd2[l] * prod
    return total


@pytest.mark.parametrize("n", [1, 3, 7])
def test_kinetic_matches_double_sum(n):
    rng = np.random.default_rng(n)
    k = ChainLIPKernel(n)
    theta = 0.4 * rng.standard_normal(k.n_params)
    a, b, _ = (np.asarray(w) for w in k.weights(theta))
    q1, qd1, q2, qd2 = (rng.uniform(-2, 2, n) for _ in range(4))
    assert float(k.kinetic(theta, q1, qd1, q2, qd2)) == pytest.approx(np_chain_kinetic(a, b, q1, qd1, q2, qd2), rel=1e-12)
    assert k.n_params == LIPKernel(n).n_params  # same θ layout as LIP


@pytest.mark.parametrize("n", [2])  # n = 3, with zero factors and q̇ = 0: tests/kernels/test_lip_chain_padded.py
def test_closed_forms_equal_autodiff(n):
    rng = np.random.default_rng(10 + n)
    k = ChainLIPKernel(n)
    theta = jnp.asarray(0.4 * rng.standard_normal(k.n_params))
    X1 = jnp.asarray(rng.uniform(-2, 2, (3, 3 * n)))
    X2 = jnp.asarray(rng.uniform(-2, 2, (4, 3 * n)))
    energy = lambda a, b, c, d: k.lagrangian(theta, a, b, c, d)  # noqa: E731
    for f, s in zip(*closed_forms_and_autodiff(k, theta, X1, X2)):
        np.testing.assert_allclose(f, s, rtol=1e-11, atol=1e-11 * float(np.abs(s).max()))
    # batched over a Gram's pair axes, the block equals the per-pair blocks
    G = np.asarray(ops.torque_gram(k, theta, X1, X2))
    Gs = ops._blocks_to_matrix(jax.vmap(jax.vmap(lambda u, v: ops.torque_block_autodiff(energy, u, v, n), (None, 0)),
                                        (0, None))(X1, X2))
    np.testing.assert_allclose(G, Gs, rtol=1e-11, atol=1e-11 * float(np.abs(Gs).max()))


def test_posterior_dynamics_matches_operator_route():
    n = 3
    rng = np.random.default_rng(3)
    k = ChainLIPKernel(n)
    theta, X, alpha = random_posterior(k, 6, rng)
    q, qd = jnp.asarray(rng.uniform(-2, 2, n)), jnp.asarray(rng.uniform(-2, 2, n))
    kin = lambda a, b, c, d: k.kinetic(theta, a, b, c, d)  # noqa: E731
    A = alpha.reshape(n, -1)

    @jax.jit
    def both(q, qd):
        fast = ops.posterior_dynamics(k, theta, X, alpha)(q, qd)
        T_hat = lambda q_, qd_: jnp.sum(jax.vmap(lambda x2: ops.kinetic_cov_autodiff(kin, q_, qd_, x2, n))(X).T * A)  # noqa: E731
        M_ref = jax.hessian(T_hat, argnums=1)(q, jnp.zeros(n))
        tau = ops.torque_gram(k, theta, jnp.concatenate([q, qd, jnp.zeros(n)])[None], X) @ alpha
        g = ops.torque_gram(k, theta, jnp.concatenate([q, jnp.zeros(2 * n)])[None], X) @ alpha
        return fast, (M_ref, tau - g, g)

    (M, c, g), (M_ref, c_ref, g_ref) = both(q, qd)
    np.testing.assert_allclose(M, M_ref, rtol=1e-10, atol=1e-10 * float(np.abs(M_ref).max()))
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-10 * float(np.abs(g_ref).max()))
    np.testing.assert_allclose(c, c_ref, rtol=1e-9, atol=1e-9 * float(np.abs(c_ref).max() + np.abs(g_ref).max()))


def test_span_contains_two_link_kinetic_energy_and_excludes_q1():
    """M_kl of a serial chain depends on q_{min(k,l)+1..} only; the chain kernel's prior samples
    never depend on q_1, and the two-link arm's T = ½ q̇ᵀ M(q_2) q̇ is a combination of its
    kernel sections (exact interpolation of T from 30 random states predicts it elsewhere)."""
    arm = TwoLinkArm()
    k = ChainLIPKernel(2)
    theta = jnp.zeros(k.n_params)
    rng = np.random.default_rng(0)

    def T_true(q, qd):
        return float(arm.kinetic_energy(q, qd)[0])

    Q, QD = rng.uniform(-3, 3, (30, 2)), rng.uniform(-2, 2, (30, 2))
    y = np.array([T_true(q, v) for q, v in zip(Q, QD)])
    kin = jax.jit(jax.vmap(jax.vmap(lambda a, b, c, d: k.kinetic(theta, a, b, c, d), (None, None, 0, 0)), (0, 0, None, None)))
    Kmat = np.asarray(kin(Q, QD, Q, QD))
    coef = np.linalg.lstsq(Kmat, y, rcond=1e-12)[0]
    Qs, QDs = rng.uniform(-3, 3, (20, 2)), rng.uniform(-2, 2, (20, 2))
    pred = np.asarray(kin(Qs, QDs, Q, QD)) @ coef
    truth = np.array([T_true(q, v) for q, v in zip(Qs, QDs)])
    assert np.max(np.abs(pred - truth)) < 1e-6 * np.max(np.abs(truth))
    # no dependence on q_1: shifting q_1 of one argument leaves every kernel value unchanged
    shifted = Qs.copy()
    shifted[:, 0] += 1.234
    np.testing.assert_allclose(np.asarray(kin(shifted, QDs, Q, QD)), np.asarray(kin(Qs, QDs, Q, QD)), rtol=1e-12)


# ----------------------------------------------------------------------------- the estimator
# (its accuracy on the two-link arm is tests/models/test_model.py's, parametrised over both kernels)
@pytest.fixture(scope="module")
def chain_model():
    from twolink import make_dataset

    train, test = make_dataset(60, seed=0), make_dataset(200, seed=1)
    return pdgp.GPInverseDynamics("lip-chain", n_steps=15, progress=False).fit(train, subset="all"), test


def test_chain_model_operators_are_consistent_and_round_trip(chain_model, tmp_path):
    model, test = chain_model
    q, qd, qdd = test.q[:9], test.qd[:9], test.qdd[:9]
    M, c, g = (np.asarray(v) for v in model.dynamics(q, qd))
    tau = np.asarray(model.predict(q, qd, qdd))
    np.testing.assert_allclose(np.einsum("rij,rj->ri", M, qdd) + c + g, tau, rtol=1e-9, atol=1e-9 * np.abs(tau).max())
    np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))
    # the linear maps the constraints use give the same M̂
    A = model.inertia_maps(q)
    np.testing.assert_allclose(A @ model.alpha_, M, rtol=1e-9, atol=1e-9 * np.abs(M).max())
    path = tmp_path / "chain.npz"
    model.save(path)
    back = pdgp.load_model(path)
    assert back.kernel == "lip-chain"
    np.testing.assert_array_equal(back.predict(q, qd, qdd), tau)
    for a, b in zip(back.dynamics(q, qd), model.dynamics(q, qd)):
        np.testing.assert_array_equal(a, b)
