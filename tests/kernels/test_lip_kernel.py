"""LIP kernel: reference values, an independent finite-difference route, algebraic laws."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import pdgp  # noqa: F401  (float64)
from pdgp.gp import operators as ops
from pdgp.kernels import LIPKernel, features

REF = Path(__file__).resolve().parents[3] / "shared" / "reference" / "lip_panda_reference.npz"
if not REF.exists():
    REF = Path("/work/shared/reference/lip_panda_reference.npz")


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.fixture(scope="module")
def ref():
    if not REF.exists():
        pytest.skip("reference values not available")
    return np.load(REF)


def test_parameter_layout_matches_reference(ref):
    k = LIPKernel(7)
    assert k.n_params == 133 == ref["theta"].size
    W = k.weights(ref["theta"])
    ii, kk = np.tril_indices(7)
    np.testing.assert_allclose(np.asarray(W.a)[ii, kk], ref["a"], rtol=1e-14)
    np.testing.assert_allclose(np.asarray(W.b)[ii, kk], ref["b"], rtol=1e-14)
    np.testing.assert_allclose(np.asarray(W.p), ref["p"], rtol=1e-14)
    assert np.all(np.asarray(W.a)[np.triu_indices(7, 1)] == 0)
    assert len(k.param_names()) == 133
    assert np.all(k.init_params() == 0)


@pytest.mark.parametrize("tag", ["ones", "rand"])
def test_reference_values_closed_form(ref, tag):
    theta = np.zeros(133) if tag == "ones" else ref["theta"]
    X1, X2 = jnp.asarray(ref["X1"]), jnp.asarray(ref["X2"])
    K11, K12, T12, V12 = _reference_quantities(jnp.asarray(theta), X1, X2)
    assert rel(K11, ref[f"K11_{tag}"]) < 1e-9
    assert rel(K12, ref[f"K12_{tag}"]) < 1e-9
    assert rel(T12, ref[f"T12_{tag}"]) < 1e-9
    assert rel(V12, ref[f"V12_{tag}"]) < 1e-9


@jax.jit
def _reference_quantities(theta, X1, X2):
    k = LIPKernel(7)
    return (ops.torque_gram(k, theta, X1, X1), ops.torque_gram(k, theta, X1, X2),
            ops.kinetic_maps(k, theta, X1[:, :7], X1[:, 7:14], X2), ops.potential_maps(k, theta, X1[:, :7], X2))


def test_reference_values_autodiff_route(ref):
    """The generic route (nested JAX autodiff of the scalar energy kernel) also matches."""
    k = LIPKernel(7)
    theta = jnp.asarray(ref["theta"])
    energy = lambda a, b, c, d: k.lagrangian(theta, a, b, c, d)  # noqa: E731
    blk = jax.jit(jax.vmap(jax.vmap(lambda x1, x2: ops.torque_block_autodiff(energy, x1, x2, 7), (None, 0)), (0, None)))
    K12 = ops._blocks_to_matrix(blk(jnp.asarray(ref["X1"]), jnp.asarray(ref["X2"])))
    assert rel(K12, ref["K12_rand"]) < 1e-9


# ----------------------------------------------------------------------------- independent FD route
def np_lagrangian_kernel(a, b, p, q1, qd1, q2, qd2):
    """k_T + k_V written directly from DESIGN.md in numpy (separately from pdgp's code)."""
    n = q1.size
    kT = 0.0
    for i in range(n):
        u = sum(a[i, k] * qd1[k] * qd2[k] for k in range(i + 1))
        prod = 1.0
        for m in range(i + 1):
            f = b[i, m, 0] * np.sin(q1[m]) * np.sin(q2[m]) + b[i, m, 1] * np.cos(q1[m]) * np.cos(q2[m]) + b[i, m, 2]
            prod *= f * f
        kT += u * u * prod
    kV = 1.0
    for m in range(n):
        kV *= p[m, 0] * np.sin(q1[m]) * np.sin(q2[m]) + p[m, 1] * np.cos(q1[m]) * np.cos(q2[m]) + p[m, 2]
    return kT + kV


def fd_lagrange(F, q, qd, qdd, h=1e-4):
    """G F by finite differences: ∂/∂q̇ by a unit central difference (exact: F is quadratic in q̇),
    d/dt along the path q + q̇t + ½q̈t², q̇ + q̈t and ∂/∂q by central differences of step h."""
    n = q.size
    E = np.eye(n)

    def dF_dqd(qq, vv, j):
        return 0.5 * (F(qq, vv + E[j]) - F(qq, vv - E[j]))

    out = np.empty(n)
    for j in range(n):
        fwd = dF_dqd(q + qd * h + 0.5 * qdd * h * h, qd + qdd * h, j)
        bwd = dF_dqd(q - qd * h + 0.5 * qdd * h * h, qd - qdd * h, j)
        out[j] = (fwd - bwd) / (2 * h) - (F(q + h * E[j], qd) - F(q - h * E[j], qd)) / (2 * h)
    return out


@pytest.mark.parametrize("n", [1, 2, 3])
def test_torque_block_matches_finite_differences(n):
    rng = np.random.default_rng(n)
    k = LIPKernel(n)
    theta = 0.3 * rng.standard_normal(k.n_params)
    W = k.weights(theta)
    a, b, p = (np.asarray(w) for w in W)
    x1, x2 = rng.uniform(-1.5, 1.5, 3 * n), rng.uniform(-1.5, 1.5, 3 * n)
    q2, qd2, qdd2 = x2[:n], x2[n : 2 * n], x2[2 * n :]
    q1, qd1, qdd1 = x1[:n], x1[n : 2 * n], x1[2 * n :]

    def second(qa, qda):  # G'_l k as a function of the first point, by FD
        return fd_lagrange(lambda qb, qdb: np_lagrangian_kernel(a, b, p, qa, qda, qb, qdb), q2, qd2, qdd2)

    K_fd = np.stack([fd_lagrange(lambda qa, qda: second(qa, qda)[l], q1, qd1, qdd1) for l in range(n)], axis=1)
    K = np.asarray(jax.jit(k.torque_block)(jnp.asarray(theta), features(x1), features(x2)))
    assert rel(K, K_fd) < 1e-6
    # the scalar kernel itself agrees with the separately written formula
    val = float(k.lagrangian(theta, q1, qd1, q2, qd2))
    assert val == pytest.approx(np_lagrangian_kernel(a, b, p, q1, qd1, q2, qd2), rel=1e-13)


def test_closed_form_equals_autodiff_for_every_quantity():
    n = 3
    rng = np.random.default_rng(7)
    k = LIPKernel(n)
    theta = jnp.asarray(0.3 * rng.standard_normal(k.n_params))
    X1 = jnp.asarray(rng.uniform(-2, 2, (4, 3 * n)))
    X2 = jnp.asarray(rng.uniform(-2, 2, (5, 3 * n)))
    energy = lambda a, b, c, d: k.lagrangian(theta, a, b, c, d)  # noqa: E731
    kin = lambda a, b, c, d: k.kinetic(theta, a, b, c, d)  # noqa: E731
    pot = lambda a, b: k.potential(theta, a, b)  # noqa: E731

    @jax.jit
    @jax.vmap
    def both(x1, x2):
        q1, qd1, f2 = x1[:n], x1[n : 2 * n], features(x2)
        fast = (k.torque_block(theta, features(x1), f2), k.kinetic_cov(theta, q1, qd1, f2),
                k.potential_cov(theta, q1, f2), k.inertia_cov(theta, q1, f2))
        slow = (ops.torque_block_autodiff(energy, x1, x2, n), ops.kinetic_cov_autodiff(kin, q1, qd1, x2, n),
                ops.potential_cov_autodiff(pot, q1, x2, n), ops.inertia_cov_autodiff(kin, q1, x2, n))
        return fast, slow

    A = jnp.repeat(X1, X2.shape[0], axis=0)
    B = jnp.tile(X2, (X1.shape[0], 1))
    fast, slow = both(A, B)
    for f, s in zip(fast, slow):
        np.testing.assert_allclose(f, s, rtol=1e-11, atol=1e-11 * float(np.abs(s).max()))


_block2 = jax.jit(LIPKernel(2).torque_block)
_pt = st.lists(st.floats(-3, 3, allow_nan=False), min_size=6, max_size=6)


@settings(max_examples=15, deadline=None)
@given(x1=_pt, x2=_pt, seed=st.integers(0, 1000))
def test_symmetry_laws(x1, x2, seed):
    """k(x, x') = k(x', x) for both energy kernels, and K(x, x') = K(x', x)ᵀ for torque blocks."""
    n = 2
    k = LIPKernel(n)
    theta = jnp.asarray(0.3 * np.random.default_rng(seed).standard_normal(k.n_params))
    x1, x2 = jnp.asarray(x1), jnp.asarray(x2)
    q1, qd1, q2, qd2 = x1[:n], x1[n : 2 * n], x2[:n], x2[n : 2 * n]
    assert float(k.kinetic(theta, q1, qd1, q2, qd2)) == pytest.approx(float(k.kinetic(theta, q2, qd2, q1, qd1)), rel=1e-12, abs=1e-300)
    assert float(k.potential(theta, q1, q2)) == pytest.approx(float(k.potential(theta, q2, q1)), rel=1e-12)
    B12 = np.asarray(_block2(theta, features(x1), features(x2)))
    B21 = np.asarray(_block2(theta, features(x2), features(x1)))
    np.testing.assert_allclose(B12, B21.T, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(B12).max()))


def test_kernel_rejects_zero_joints():
    with pytest.raises(pdgp.PdgpError):
        LIPKernel(0)
