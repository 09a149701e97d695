"""Operator identities: the Lagrange operator, Gram properties, M̂/ĉ/ĝ consistency, inspection."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import pdgp  # noqa: F401
from pdgp.gp import operators as ops
from pdgp.kernels import LIPKernel, RBFEnergyKernel

from random_posterior import random_posterior
from twolink import TwoLinkArm, sample_states


def test_lagrange_operator_gives_two_link_inverse_dynamics():
    arm = TwoLinkArm()
    G = arm.gravity

    def L(q, qd):  # the arm's Lagrangian, written in jax from the same first principles
        c2 = jnp.cos(q[1])
        M11 = arm.I1 + arm.I2 + arm.m1 * arm.r1**2 + arm.m2 * (arm.l1**2 + arm.r2**2 + 2 * arm.l1 * arm.r2 * c2)
        M12 = arm.I2 + arm.m2 * (arm.r2**2 + arm.l1 * arm.r2 * c2)
        M22 = arm.I2 + arm.m2 * arm.r2**2
        T = 0.5 * (M11 * qd[0] ** 2 + 2 * M12 * qd[0] * qd[1] + M22 * qd[1] ** 2)
        V = (arm.m1 * arm.r1 + arm.m2 * arm.l1) * G * jnp.sin(q[0]) + arm.m2 * arm.r2 * G * jnp.sin(q[0] + q[1])
        return T - V

    q, qd, qdd = sample_states(20, 3)
    tau = jax.vmap(ops.lagrange(L))(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd))
    np.testing.assert_allclose(tau, arm.inverse_dynamics(q, qd, qdd), rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def lip3():
    n = 3
    rng = np.random.default_rng(11)
    k = LIPKernel(n)
    theta, X, alpha = random_posterior(k, 12, rng)
    return n, k, theta, X, alpha


def test_gram_symmetric_psd(lip3):
    n, k, theta, X, _ = lip3
    K = np.asarray(jax.jit(lambda th, X: ops.torque_gram(k, th, X, X))(theta, X))
    assert K.shape == (n * 12, n * 12)
    np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-12 * np.abs(K).max())
    assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() > -1e-10 * np.abs(K).max()


@pytest.mark.parametrize("tiles,chunk", [(8, 8192), (5, 10), (None, None)])
def test_training_gram_custom_gradient_matches_autodiff(lip3, tiles, chunk):
    """The hand-written VJP of the symmetric training Gram (ragged tiles, several chunks, one
    chunk) against JAX's own reverse mode through the plain K(X1, X2) route, and a central
    finite difference along a random direction."""
    n, k, theta, X, _ = lip3
    W = jnp.asarray(np.random.default_rng(5).standard_normal((n * 12, n * 12)))
    fast = lambda th: jnp.sum(W * ops.torque_gram(k, th, X, n_tiles=tiles, chunk_pairs=chunk))  # noqa: E731
    ref = lambda th: jnp.sum(W * ops.torque_gram(k, th, X, X))  # noqa: E731
    g, g_ref = jax.jit(jax.grad(fast))(theta), jax.jit(jax.grad(ref))(theta)
    np.testing.assert_allclose(g, g_ref, rtol=1e-11, atol=1e-11 * float(jnp.abs(g_ref).max()))
    d = jnp.asarray(np.random.default_rng(6).standard_normal(theta.shape))
    h = 1e-6
    fast_j = jax.jit(fast)
    fd = (fast_j(theta + h * d) - fast_j(theta - h * d)) / (2 * h)
    np.testing.assert_allclose(float(g @ d), float(fd), rtol=1e-6)


def test_gram_chunking_and_symmetric_tiling_agree(lip3):
    n, k, theta, X, _ = lip3
    full = jax.jit(lambda th, X: ops.torque_gram(k, th, X, X))(theta, X)
    chunked = jax.jit(lambda th, X: ops.torque_gram(k, th, X, X, chunk_pairs=50))(theta, X)
    for tiles, chunk in ((8, 8192), (5, 10), (1, 8192), (None, None)):  # ragged, chunked, defaults
        sym = np.asarray(jax.jit(lambda th, X: ops.torque_gram(k, th, X, n_tiles=tiles, chunk_pairs=chunk))(theta, X))
        np.testing.assert_array_equal(sym, sym.T)
        np.testing.assert_allclose(sym, full, rtol=1e-13, atol=1e-13 * float(np.abs(full).max()))
    np.testing.assert_allclose(np.asarray(full), np.asarray(chunked), rtol=1e-13, atol=1e-13 * float(np.abs(full).max()))


def test_pdgp_compile_options_keep_the_gram_and_its_gradient(lip3):
    """pdgp compiles with XLA's loop emitters (pdgp/_xla.py, for the compile memory); the training
    Gram, the NLL and its gradient agree with XLA's default code generation to rounding."""
    from pdgp import _xla
    from pdgp.gp import exact as gp

    n, k, theta, X, _ = lip3
    y = jnp.asarray(np.random.default_rng(7).standard_normal(n * 12))

    def nll(th):
        return gp.nll(ops.torque_gram(k, th, X), y, 0.01)

    for f, tol in ((lambda th: ops.torque_gram(k, th, X), 1e-13), (jax.value_and_grad(nll), 1e-11)):
        ours, default = _xla.jit(f)(theta), jax.jit(f)(theta)
        for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(default)):
            np.testing.assert_allclose(a, b, rtol=tol, atol=tol * float(jnp.abs(b).max()))
    assert _xla.COMPILER_OPTIONS == {"xla_cpu_use_fusion_emitters": False}


def test_pdgp_jit_nests_and_chooses_options_per_call():
    """JAX refuses compiler options on a nested jit: pdgp's jit inlines a plain one when traced,
    and ``lean`` picks the options per call (XLA's defaults where it says no)."""
    from pdgp import _xla

    f = _xla.jit(lambda k, x: jnp.sin(x) * k, static_argnums=0, lean=lambda args: args[0] > 1)
    x = jnp.linspace(0.0, 1.0, 5)
    outer = jax.jit(lambda x: f(2, x) + f(1, x))  # both calls nested: no compiler options there
    np.testing.assert_allclose(outer(x), 3.0 * np.sin(np.asarray(x)), rtol=1e-15)
    assert f._pick((2, x), {}) is f._top and f._pick((1, x), {}) is f._plain
    np.testing.assert_allclose(f(2, x), 2.0 * np.sin(np.asarray(x)), rtol=1e-15)
    np.testing.assert_allclose(f(1, x), np.sin(np.asarray(x)), rtol=1e-15)


@pytest.fixture(scope="module")
def lip3_posterior(lip3):
    n, k, theta, X, alpha = lip3
    T_hat, V_hat = ops.posterior_energies(k, theta, X, alpha)
    M_hat = ops.posterior_inertia(k, theta, X, alpha)
    dyn = jax.jit(jax.vmap(ops.dynamics_from_energies(T_hat, V_hat, M_hat)))
    torque = lambda Xs: ops.torque_maps(k, theta, Xs, X) @ alpha  # noqa: E731
    return dyn, jax.jit(torque), jax.jit(jax.vmap(T_hat)), jax.jit(jax.vmap(lambda q, qd, qdd: ops.lagrange(T_hat)(q, qd, qdd) - ops.lagrange(lambda q_, qd_: V_hat(q_))(q, qd, qdd)))


def test_decomposition_tau_equals_M_qdd_plus_c_plus_g(lip3, lip3_posterior):
    n, k, theta, X, alpha = lip3
    dyn, torque, _, G_energy = lip3_posterior
    rng = np.random.default_rng(5)
    q, qd, qdd = (jnp.asarray(rng.uniform(-2, 2, (15, n))) for _ in range(3))
    M, c, g = dyn(q, qd)
    tau = torque(jnp.concatenate([q, qd, qdd], axis=1))
    scale = float(np.abs(tau).max())
    recomposed = jnp.einsum("rij,rj->ri", M, qdd) + c + g
    np.testing.assert_allclose(recomposed, tau, rtol=0, atol=1e-9 * scale)
    # and the Lagrange operator on the posterior energies is the Gram-route posterior mean
    np.testing.assert_allclose(G_energy(q, qd, qdd), tau, rtol=0, atol=1e-9 * scale)
    np.testing.assert_array_equal(np.asarray(M), np.asarray(jnp.swapaxes(M, 1, 2)))


def test_coriolis_is_quadratic_in_velocity(lip3, lip3_posterior):
    n = lip3[0]
    dyn = lip3_posterior[0]
    rng = np.random.default_rng(6)
    q, qd = jnp.asarray(rng.uniform(-2, 2, (6, n))), jnp.asarray(rng.uniform(-2, 2, (6, n)))
    _, c1, g1 = dyn(q, qd)
    _, c3, g3 = dyn(q, 3.0 * qd)
    _, c0, _ = dyn(q, 0.0 * qd)
    np.testing.assert_allclose(c3, 9.0 * c1, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(c0, 0.0, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(g1), np.asarray(g3))


def test_inspection_equals_operator_route_for_lip(lip3):
    n, k, theta, X, alpha = lip3
    rng = np.random.default_rng(8)
    q = jnp.asarray(rng.uniform(-2, 2, (5, n)))
    A_op = jax.jit(lambda q: ops.inertia_maps(k, theta, q, X))(q)
    A_tau = jax.jit(lambda Xs: ops.torque_maps(k, theta, Xs, X))(ops.inspection_inputs(q))
    A_insp = ops.inertia_maps_from_torque_maps(A_tau, n)
    np.testing.assert_allclose(A_insp, A_op, rtol=0, atol=1e-10 * float(np.abs(A_op).max()))
    np.testing.assert_array_equal(np.asarray(A_op), np.asarray(jnp.swapaxes(A_op, 1, 2)))
    # function-level inspection on the posterior mean agrees too
    torque = lambda q_, qd_, qdd_: ops.torque_maps(k, theta, jnp.concatenate([q_, qd_, qdd_])[None], X)[0] @ alpha  # noqa: E731
    M_insp = jax.jit(jax.vmap(lambda q_: ops.inertia_by_inspection(torque, q_)))(q)
    np.testing.assert_allclose(M_insp, A_op @ alpha, rtol=0, atol=1e-10 * float(np.abs(M_insp).max()))


def test_new_energy_kernel_gets_everything_for_free():
    """An RBF prior on L (no closed forms): torques, Gram and M̂/ĉ/ĝ by inspection all work."""
    n = 2
    k = RBFEnergyKernel(n)
    theta = jnp.asarray(np.r_[np.log(np.full(2 * n, 1.3)), 0.0])
    rng = np.random.default_rng(9)
    X = jnp.asarray(rng.uniform(-1, 1, (8, 3 * n)))
    K = np.asarray(jax.jit(lambda th, X: ops.torque_gram(k, th, X, X))(theta, X))
    np.testing.assert_allclose(K, K.T, atol=1e-12 * np.abs(K).max())
    assert np.linalg.eigvalsh(K).min() > -1e-10 * np.abs(K).max()
    alpha = jnp.asarray(rng.standard_normal(n * 8))
    torque = lambda q, qd, qdd: ops.torque_maps(k, theta, jnp.concatenate([q, qd, qdd])[None], X)[0] @ alpha  # noqa: E731
    q, qd, qdd = (jnp.asarray(rng.uniform(-1, 1, n)) for _ in range(3))
    insp = jax.jit(lambda q, qd: (ops.inertia_by_inspection(torque, q), ops.coriolis_by_inspection(torque, q, qd),
                                  ops.gravity_by_inspection(torque, q)))
    M, c, g = insp(q, qd)
    torque = jax.jit(torque)
    # a Lagrangian prior is affine in q̈ with M = ∂²L̂/∂q̇² (symmetric); for a non-quadratic L̂
    # that M depends on q̇, so inspection (at q̇ = 0) recomposes τ exactly at q̇ = 0 only
    z = jnp.zeros(n)
    np.testing.assert_allclose(M @ qdd + g, torque(q, z, qdd), atol=1e-10)
    np.testing.assert_allclose(c + g, torque(q, qd, z), atol=1e-10)
    np.testing.assert_allclose(M, M.T, atol=1e-10)


@settings(max_examples=10, deadline=None)
@given(c1=st.floats(-3, 3), c2=st.floats(-3, 3), seed=st.integers(0, 100))
def test_predictions_linear_in_alpha(lip3, c1, c2, seed):
    n, k, theta, X, _ = lip3
    rng = np.random.default_rng(seed)
    a1, a2 = rng.standard_normal(n * 12), rng.standard_normal(n * 12)
    q = jnp.asarray(rng.uniform(-2, 2, (3, n)))
    A = np.asarray(_inertia_maps3(theta, q, X))
    lhs = A @ (c1 * a1 + c2 * a2)
    np.testing.assert_allclose(lhs, c1 * (A @ a1) + c2 * (A @ a2), rtol=1e-9, atol=1e-9 * (1 + np.abs(lhs).max()))


_inertia_maps3 = jax.jit(lambda th, q, X: ops.inertia_maps(LIPKernel(3), th, q, X))


def test_closed_form_posterior_dynamics_equals_operator_route(lip3):
    n, k, theta, X, alpha = lip3
    T_hat, V_hat = ops.posterior_energies(k, theta, X, alpha)
    generic = jax.jit(jax.vmap(ops.dynamics_from_energies(T_hat, V_hat, ops.posterior_inertia(k, theta, X, alpha))))
    closed = jax.jit(jax.vmap(ops.posterior_dynamics(k, theta, X, alpha)))
    rng = np.random.default_rng(12)
    q, qd = jnp.asarray(rng.uniform(-2, 2, (8, n))), jnp.asarray(rng.uniform(-2, 2, (8, n)))
    for a, b in zip(closed(q, qd), generic(q, qd)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * float(np.abs(b).max()))


def christoffel_coriolis(M_hat, q, qd):
    """Ṁq̇ − ½ ∂(q̇ᵀM̂q̇)/∂q by autodiff of an inertia function q -> M̂(q): the Coriolis vector of the
    Lagrangian T = ½ q̇ᵀM̂q̇, computed from M̂ alone."""
    _, M_dot = jax.jvp(M_hat, (q,), (qd,))
    return M_dot @ qd - 0.5 * jax.grad(lambda q_: qd @ M_hat(q_) @ qd)(q)


@pytest.mark.parametrize("kernel", ["lip", "lip-chain"])
def test_coriolis_is_the_christoffel_form_of_the_inertia(kernel):
    """T̂ is quadratic in q̇ (T̂ = ½ q̇ᵀM̂q̇), so the posterior's ĉ must equal the Christoffel form of
    its M̂ and satisfy passivity, q̇ᵀ(dM̂/dt − 2Ĉ)q̇ = 0 — the property passivity-based controllers
    rely on. The closed-form ĉ is checked against autodiff of the operator-route M̂."""
    from pdgp.kernels import ChainLIPKernel

    n = 4
    rng = np.random.default_rng(21)
    k = LIPKernel(n) if kernel == "lip" else ChainLIPKernel(n)
    theta, X, alpha = random_posterior(k, 10, rng)
    M_hat = ops.posterior_inertia(k, theta, X, alpha)
    closed = jax.jit(jax.vmap(ops.posterior_dynamics(k, theta, X, alpha)))
    reference = jax.jit(jax.vmap(lambda q, qd: christoffel_coriolis(M_hat, q, qd)))
    q, qd = jnp.asarray(rng.uniform(-2, 2, (6, n))), jnp.asarray(rng.uniform(-2, 2, (6, n)))
    _, c, _ = closed(q, qd)
    c_ref = reference(q, qd)
    scale = float(np.abs(c_ref).max())
    np.testing.assert_allclose(c, c_ref, rtol=0, atol=1e-10 * scale)
    M_dot_qd = jax.vmap(lambda a, b: jax.jvp(M_hat, (a,), (b,))[1] @ b)(q, qd)
    passivity = jnp.einsum("ri,ri->r", qd, M_dot_qd - 2.0 * c)
    np.testing.assert_allclose(passivity, 0.0, atol=1e-10 * scale * float(np.abs(qd).max()))
