"""Sparse (inducing-point) model: posterior, variational bound, chunking, constraints; inertia accuracy.

References are independent of the streamed code: the exact GP of `pdgp.gp.exact` on the dense Gram of
`pdgp.gp.operators.torque_gram`, SciPy's Gaussian log-density on dense Q_XX + Σ, finite
differences, and LMIs checked on M̂ from `pdgp.gp.operators.posterior_inertia`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.stats

import pdgp  # noqa: F401  (float64)
from pdgp.constraints import solve_sdp
from pdgp.constraints.sparse import SPARSE_OBJECTIVE, exact_form, sparse_problem_from_posterior
from pdgp.errors import PdgpError
from pdgp.experiments.evaluation import inertia_accuracy
from pdgp.gp import exact as gp, operators, sparse
from pdgp.kernels import LIPKernel, RBFKernel

from twolink import TwoLinkArm, make_dataset

N = 24
_TRAIN = make_dataset(N, seed=3, noise=0.01)
_TEST = make_dataset(10, seed=4)
X = np.concatenate([_TRAIN.q, _TRAIN.qd, _TRAIN.qdd], axis=1)
Y = _TRAIN.tau
XS = np.concatenate([_TEST.q, _TEST.qd, _TEST.qdd], axis=1)
KERNEL = LIPKernel(2)
THETA = jnp.asarray(0.2 * np.random.default_rng(0).standard_normal(KERNEL.n_params) - 1.0)
NOISE = jnp.asarray([1e-2, 4e-3])
#: K_ZZ jitter of the Z = X comparisons with the exact GP (the library's SPARSE_JITTER shifts them by ~1e-8)
TINY_JITTER = 1e-12


@pytest.fixture(scope="module")
def data():
    return X, Y, XS


@pytest.fixture(scope="module")
def lip():
    return KERNEL, THETA, NOISE


@functools.cache
def lip_bound(chunk: int, z_step: int, jitter: float = sparse.SPARSE_JITTER):
    """The LIP bound (θ, σ²) -> V with Z = X[::z_step], compiled once per (chunk, z_step, jitter)."""
    return jax.jit(lambda th, v: sparse.vfe_bound(KERNEL, th, v, X, Y, X[::z_step], chunk=chunk, jitter=jitter))


def stacked(Y):
    return jnp.asarray(np.asarray(Y).T.reshape(-1))  # joint-major


def test_lip_with_every_sample_inducing_equals_the_exact_gp(data, lip):
    X, Y, Xs = data
    k, theta, nv = lip
    K = operators.torque_gram(k, theta, jnp.asarray(X))
    alpha, _ = gp.posterior_alpha(K, stacked(Y), jnp.repeat(nv, N))
    # Z = X is the exact GP up to the jitter on K_ZZ: a tiny one here, to compare to rounding
    post = sparse.sparse_posterior(k, theta, nv, X, Y, X, chunk=5, jitter=TINY_JITTER)  # ragged last chunk
    exact = np.asarray(operators.torque_maps(k, theta, jnp.asarray(Xs), jnp.asarray(X)) @ alpha)
    pred = np.asarray(sparse.sparse_predict(k, theta, X, post.w, Xs))
    np.testing.assert_allclose(pred, exact, rtol=0, atol=1e-8 * np.abs(exact).max())
    bound = float(lip_bound(5, 1, TINY_JITTER)(theta, nv))
    assert bound == pytest.approx(float(gp.nll(K, stacked(Y), jnp.repeat(nv, N))), rel=1e-8)


def test_rbf_with_every_sample_inducing_equals_the_independent_gps(data):
    X, Y, Xs = data
    k = RBFKernel(2)
    params = jnp.asarray(k.init_params(X, Y))
    theta, nv = sparse.split_params(k, params)
    post = sparse.sparse_posterior(k, theta, nv, X, Y, X, chunk=7, jitter=TINY_JITTER)
    pred = np.asarray(sparse.sparse_predict(k, theta, X, post.w, Xs))
    nll = 0.0
    for j in range(2):  # one exact GP per joint
        Kj = k.gram_joint(theta, j, jnp.asarray(X), jnp.asarray(X))
        a, _ = gp.posterior_alpha(Kj, jnp.asarray(Y[:, j]), nv[j])
        np.testing.assert_allclose(pred[:, j], np.asarray(k.gram_joint(theta, j, jnp.asarray(Xs), jnp.asarray(X)) @ a),
                                   rtol=1e-8, atol=1e-10)
        nll += float(gp.nll(Kj, jnp.asarray(Y[:, j]), jnp.full(N, nv[j])))
    # equal up to the jitter on K_ZZ (Q_XX = K (K + εI)⁻¹ K)
    assert float(jax.jit(lambda p: sparse.vfe_loss(k, p, X, Y, X, chunk=7, jitter=TINY_JITTER))(params)) == pytest.approx(nll, rel=1e-7)
    var = np.asarray(sparse.sparse_variance(k, theta, post, X, Xs))
    for j in range(2):  # with Z = X the VFE variance is the exact one
        Kj = np.asarray(k.gram_joint(theta, j, jnp.asarray(X), jnp.asarray(X)))
        ks = np.asarray(k.gram_joint(theta, j, jnp.asarray(Xs), jnp.asarray(X)))
        ref = float(np.exp(k.unpack(theta)[1][j])) - np.einsum(
            "qa,qa->q", ks, np.linalg.solve(Kj + float(nv[j]) * np.eye(N), ks.T).T)
        np.testing.assert_allclose(var[:, j], ref, rtol=1e-6, atol=1e-9)


def _dense_bound(k, theta, nv, X, Y, Z):
    """−log N(y | 0, Q + Σ) + ½ tr(Σ⁻¹(K − Q)) on dense matrices (SciPy)."""
    Kxz = np.asarray(operators.torque_gram(k, theta, jnp.asarray(X), jnp.asarray(Z)))
    Kzz = np.asarray(operators.torque_gram(k, theta, jnp.asarray(Z)))
    Kxx = np.asarray(operators.torque_gram(k, theta, jnp.asarray(X)))
    Q = Kxz @ np.linalg.solve(Kzz + sparse.SPARSE_JITTER * np.diag(np.diag(Kzz)), Kxz.T)
    s = np.repeat(np.asarray(nv), X.shape[0])
    y = np.asarray(stacked(Y))
    logpdf = scipy.stats.multivariate_normal(np.zeros(y.size), Q + np.diag(s), allow_singular=False).logpdf(y)
    return -logpdf + 0.5 * np.sum(np.diag(Kxx - Q) / s), float(gp.nll(jnp.asarray(Kxx), jnp.asarray(y), jnp.asarray(s)))


def test_bound_is_above_the_exact_nll_for_a_subset_and_matches_the_dense_formula(data, lip):
    X, Y, _ = data
    k, theta0, nv = lip
    Z = X[::3]
    f = lip_bound(5, 3)
    rng = np.random.default_rng(1)
    for _ in range(3):
        theta = theta0 + 0.3 * rng.standard_normal(theta0.shape)
        v = nv * np.exp(rng.uniform(-1, 1, 2))
        bound = float(f(theta, v))
        dense, exact = _dense_bound(k, theta, v, X, Y, Z)
        assert bound == pytest.approx(dense, rel=1e-7)
        assert bound >= exact


def test_bound_gradient_matches_finite_differences(lip):
    _, theta, nv = lip
    f = lip_bound(5, 3)
    g_theta, g_noise = jax.jit(jax.grad(f, argnums=(0, 1)))(theta, nv)
    rng = np.random.default_rng(2)
    h = 1e-5
    for d in (rng.standard_normal(theta.shape), np.eye(theta.size)[int(np.argmax(np.abs(g_theta)))]):
        fd = (float(f(theta + h * d, nv)) - float(f(theta - h * d, nv))) / (2 * h)
        assert float(jnp.dot(g_theta, d)) == pytest.approx(fd, rel=1e-5)
    for j in range(2):
        e = jnp.zeros(2).at[j].set(1e-7 * nv[j])
        fd = (float(f(theta, nv + e)) - float(f(theta, nv - e))) / (2e-7 * float(nv[j]))
        assert float(g_noise[j]) == pytest.approx(fd, rel=1e-5)


def test_chunk_size_does_not_change_results(data, lip):
    X, Y, _ = data
    k, theta, nv = lip
    Z = X[::3]
    # chunks of 1 sample: 24 QR updates of 2·1 rows each; chunks of 5: padded, one QR update
    posts = [sparse.sparse_posterior(k, theta, nv, X, Y, Z, chunk=c) for c in (1, 5)]
    H = [np.asarray(p.stats.R).T @ np.asarray(p.stats.R) for p in posts]  # R is unique up to row signs
    np.testing.assert_allclose(H[1], H[0], rtol=1e-11, atol=1e-12 * np.abs(H[0]).max())
    for name in ("rho2", "trace", "prior_sum"):
        np.testing.assert_allclose(np.asarray(getattr(posts[1].stats, name)), np.asarray(getattr(posts[0].stats, name)),
                                   rtol=1e-10)
    np.testing.assert_allclose(np.asarray(posts[1].w), np.asarray(posts[0].w), rtol=1e-8,
                               atol=1e-9 * float(jnp.abs(posts[0].w).max()))
    assert float(lip_bound(1, 3)(theta, nv)) == pytest.approx(float(lip_bound(5, 3)(theta, nv)), rel=1e-11)


def test_square_root_statistics_match_their_dense_definitions(data, lip):
    X, Y, _ = data
    k, theta, nv = lip
    Z = X[::3]
    post = sparse.sparse_posterior(k, theta, nv, X, Y, Z, chunk=5)
    Kxz = np.asarray(operators.torque_gram(k, theta, jnp.asarray(X), jnp.asarray(Z)))
    Kzz = np.asarray(operators.torque_gram(k, theta, jnp.asarray(Z)))
    Kzz = Kzz + sparse.SPARSE_JITTER * np.diag(np.diag(Kzz))
    s = 1.0 / np.repeat(np.asarray(nv), X.shape[0])
    y = np.asarray(stacked(Y))
    A = Kxz.T @ (s[:, None] * Kxz)
    H, b = Kzz + A, Kxz.T @ (s * y)
    R, r = np.asarray(post.stats.R), np.asarray(post.stats.r)
    np.testing.assert_allclose(R.T @ R, H, rtol=1e-10, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(R.T @ r, b, rtol=1e-9, atol=1e-11 * np.abs(b).max())
    assert float(post.stats.rho2) == pytest.approx(float(y @ (s * y) - b @ np.linalg.solve(H, b)), rel=1e-8)
    assert float(post.stats.trace) == pytest.approx(float(np.trace(np.linalg.solve(Kzz, A))), rel=1e-9)
    np.testing.assert_allclose(np.asarray(post.w), np.linalg.solve(H, b), rtol=1e-7, atol=1e-9 * np.abs(post.w).max())


def test_exact_form_reproduces_the_sparse_objective_for_every_w():
    rng = np.random.default_rng(5)
    B = rng.standard_normal((12, 6))
    S = np.exp(rng.uniform(-3, 0, 12))
    G = rng.standard_normal((6, 6))
    Kzz = G @ G.T
    y = rng.standard_normal(12)
    H, b, c = Kzz + B.T @ (B / S[:, None]), B.T @ (y / S), float(y @ (y / S))
    # the root as the sparse posterior builds it: QR of the stacked [chol(K_ZZ)ᵀ 0; S^-½B S^-½y]
    T = np.linalg.qr(np.block([[np.linalg.cholesky(Kzz).T, np.zeros((6, 1))],
                               [B / np.sqrt(S)[:, None], (y / np.sqrt(S))[:, None]]]), mode="r")
    K, yt, d, w_star = exact_form(T[:6, :6], T[:6, 6], T[6, 6] ** 2)
    np.testing.assert_allclose(w_star, np.linalg.solve(H, b), rtol=1e-9)
    assert T[6, 6] ** 2 == pytest.approx(c - b @ np.linalg.solve(H, b), rel=1e-9)
    for _ in range(3):
        w = rng.standard_normal(6)
        js = float((y - B @ w) @ ((y - B @ w) / S) + w @ Kzz @ w)
        je = float((yt - K @ w) @ (yt - K @ w) / d + w @ K @ w)
        assert je == pytest.approx(js, rel=1e-9)
    with pytest.raises(PdgpError):
        exact_form(np.zeros((3, 3)), np.zeros(3), 1.0)
    with pytest.raises(PdgpError):
        exact_form(np.eye(3), np.zeros(3), -1.0)


def test_constrained_sparse_fit_on_the_two_link_arm_has_a_certificate(data):
    X, Y, _ = data
    k = LIPKernel(2)
    theta = jnp.zeros(k.n_params)
    nv = jnp.asarray(1e-2 * Y.var(axis=0))
    Z = X[::2]
    post = sparse.sparse_posterior(k, theta, nv, X, Y, Z)
    q = np.random.default_rng(6).uniform(-2.0, 2.0, (20, 2))
    maps = np.asarray(operators.inertia_maps(k, theta, jnp.asarray(q), jnp.asarray(Z)))
    lam0 = np.linalg.eigvalsh(maps @ np.asarray(post.w))[:, 0]
    margin = max(float(np.quantile(lam0, 0.5)), 1e-3)  # at least half the points violated at w*
    assert np.mean(lam0 < margin) >= 0.5
    problem = sparse_problem_from_posterior(post, maps, margin)
    assert problem.objective_scaling == SPARSE_OBJECTIVE
    res = solve_sdp(problem)
    assert res.succeeded and res.certificate is not None and res.certificate.kind == "optimality"
    M_hat = operators.posterior_inertia(k, theta, jnp.asarray(Z), jnp.asarray(res.alpha))
    lam = np.array([np.linalg.eigvalsh(np.asarray(M_hat(jnp.asarray(x))))[0] for x in q])
    assert lam.min() >= margin - 1e-7
    assert res.objective_before == pytest.approx(sparse.sparse_objective(post, post.w), rel=1e-8)
    assert res.objective_after == pytest.approx(sparse.sparse_objective(post, res.alpha), rel=1e-8)
    assert res.objective_after > res.objective_before
    assert problem.with_maps(maps[:10]).objective_scaling == SPARSE_OBJECTIVE


def test_inertia_accuracy_on_known_ratios():
    rng = np.random.default_rng(7)
    G = rng.standard_normal((5, 3, 3))
    M = G @ np.swapaxes(G, 1, 2) + 0.1 * np.eye(3)
    L = np.linalg.cholesky(M)
    mu = np.array([[1.0, 2.0, 3.0], [0.5, 1.0, 20.0], [0.05, 1.0, 1.0], [1.0, 1.0, 1.0], [9.0, 9.5, 9.9]])
    U = np.linalg.qr(rng.standard_normal((5, 3, 3)))[0]
    M_hat = L @ U @ (mu[:, :, None] * np.swapaxes(U, 1, 2)) @ np.swapaxes(L, 1, 2)  # M⁻¹M̂ has eigenvalues mu
    out = inertia_accuracy(M, M_hat)
    np.testing.assert_allclose(out["eig_min"], mu.min(axis=1), rtol=1e-9)
    np.testing.assert_allclose(out["eig_max"], mu.max(axis=1), rtol=1e-9)
    assert out["range"] == pytest.approx([0.05, 20.0])
    assert out["fraction_inside"] == pytest.approx(3 / 5)
    np.testing.assert_allclose(out["eig_min"][0], scipy.linalg.eigh(M_hat[0], M[0], eigvals_only=True)[0])
    arm = TwoLinkArm()
    Mt = arm.inertia(rng.uniform(-2, 2, (4, 2)))
    assert inertia_accuracy(Mt, Mt)["fraction_inside"] == 1.0
    with pytest.raises(PdgpError):
        inertia_accuracy(Mt, Mt[:2])


def test_bad_inputs_raise_pdgp_errors(data, lip):
    X, Y, _ = data
    k, theta, nv = lip
    with pytest.raises(PdgpError):
        sparse.sparse_posterior(k, theta, nv, X, Y[:, :1], X)
    with pytest.raises(PdgpError):
        sparse.sparse_posterior(k, theta, nv, X, Y, X, chunk=0)


def test_train_vfe_lowers_the_bound(data):
    X, Y, _ = data
    k = RBFKernel(2)
    p0 = k.init_params(X, Y)
    res = sparse.train_vfe(k, p0, X, Y, X[::3], max_steps=3)
    assert np.all(np.isfinite(res.params)) and res.params.shape == p0.shape
    assert res.trace[-1] < res.trace[0]
    assert res.trace[-1] == pytest.approx(float(sparse.vfe_loss(k, jnp.asarray(res.params), X, Y, X[::3])), rel=1e-9)
    np.testing.assert_allclose(sparse.noise_variances(k, res.params), np.exp(2 * res.params[-2:]))


def test_train_vfe_moves_a_noise_started_at_its_floor(data):
    # an exact fit's σ at the floor has free log σ ≈ −15, where dσ²/dp = 2 exp(2p) vanishes: the
    # training starts it at noise_start (σ = √2·floor) and the bound then raises it
    X, Y, _ = data
    k = RBFKernel(2)
    floor = 1e-3
    p0 = np.asarray(k.init_params(X, Y), dtype=np.float64).copy()
    p0[-2:] = -15.0
    np.testing.assert_array_equal(sparse.noise_start(p0[-2:], 0.0), p0[-2:])
    lifted = p0.copy()
    lifted[-2:] = sparse.noise_start(p0[-2:], floor)
    np.testing.assert_allclose(lifted[-2:], np.log(floor))
    res = sparse.train_vfe(k, p0, X, Y, X[::3], max_steps=10, noise_floor=floor)
    start = float(sparse.vfe_loss(k, jnp.asarray(lifted), X, Y, X[::3], noise_floor=floor))
    assert res.trace[0] == pytest.approx(start, rel=1e-9)
    # the simulated noise is 0.01 N·m
    assert np.all(np.sqrt(sparse.noise_variances(k, res.params, floor)) > 10 * floor)
