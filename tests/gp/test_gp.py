"""Exact GP pieces: Cholesky with jitter, NLL, posterior, training; RBF = scikit-learn."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import pdgp
from pdgp.errors import PdgpError
from pdgp.gp import exact as gp
from pdgp.kernels import RBFKernel

from twolink import make_dataset


def test_cholesky_escalates_jitter_for_singular_matrix():
    v = np.arange(1.0, 6.0)
    K = np.outer(v, v)  # rank one: needs jitter
    L, jitter = gp.cholesky(jnp.asarray(K), 0.0)
    assert np.all(np.isfinite(np.asarray(L)))
    assert jitter > 0
    L0, j0 = gp.cholesky(jnp.asarray(K), 1.0)
    assert j0 == 0.0


@pytest.mark.parametrize("bad", ["negative", "nan"])
def test_cholesky_failure_is_a_clear_error(bad):
    K = -np.eye(4) if bad == "negative" else np.full((4, 4), np.nan)
    with pytest.raises(PdgpError, match="Cholesky|NaN"):
        gp.cholesky(jnp.asarray(K), 0.0)


def test_nll_matches_scipy_logpdf():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 6))
    K = A @ A.T
    y = rng.standard_normal(6)
    noise = np.full(6, 0.3)
    expected = -scipy.stats.multivariate_normal(np.zeros(6), K + np.diag(noise)).logpdf(y)
    assert float(gp.nll(jnp.asarray(K), jnp.asarray(y), jnp.asarray(noise))) == pytest.approx(expected, rel=1e-9)


@pytest.fixture(scope="module")
def rbf_model():
    data = make_dataset(40, seed=2, noise=0.01)
    return data, pdgp.GPInverseDynamics("rbf", n_steps=0, progress=False).fit(data, subset="all")


def test_rbf_posterior_equals_sklearn(rbf_model):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel

    data, model = rbf_model
    test = make_dataset(25, seed=3)
    log_ls, log_var, log_noise = (np.asarray(a) for a in RBFKernel(2).unpack(model.params_))
    X, Xs = data.inputs(), test.inputs()
    mean = model.predict(test.q, test.qd, test.qdd)
    var = model.predict_var(test.q, test.qd, test.qdd)
    for j in range(2):
        # pdgp's exp(−Σ(Δ/ℓ)²) is sklearn's RBF with length_scale ℓ/√2
        kern = ConstantKernel(np.exp(log_var[j]), "fixed") * RBF(np.exp(log_ls[j]) / np.sqrt(2), "fixed")
        ref = GaussianProcessRegressor(kern, alpha=np.exp(2 * log_noise[j]), optimizer=None, normalize_y=False)
        ref.fit(X, data.tau[:, j])
        mu, sd = ref.predict(Xs, return_std=True)
        np.testing.assert_allclose(mean[:, j], mu, rtol=1e-8, atol=1e-8 * np.abs(mu).max())
        np.testing.assert_allclose(var[:, j], sd**2, rtol=1e-6, atol=1e-8 * np.exp(log_var[j]))


def test_train_lbfgs_and_adam_reduce_nll_and_keep_trace():
    rng = np.random.default_rng(1)
    x = rng.uniform(-2, 2, 30)
    y = jnp.asarray(np.sin(x) + 0.05 * rng.standard_normal(30))
    X = jnp.asarray(x)

    def loss(p, idx):
        d = X[idx][:, None] - X[idx][None, :]
        K = jnp.exp(p[0] - d**2 * jnp.exp(-2 * p[1]))
        return gp.nll(K, y[idx], jnp.exp(2 * p[2]))

    p0 = np.array([0.0, 0.0, np.log(0.5)])
    r1 = gp.train(loss, p0, 30, method="lbfgs", max_steps=30, progress=False)
    assert r1.trace[-1] < r1.trace[0] and len(r1.trace) >= 2
    r2 = gp.train(loss, p0, 30, method="adam", max_steps=20, batch_size=10, seed=3, progress=False)
    r3 = gp.train(loss, p0, 30, method="adam", max_steps=20, batch_size=10, seed=3, progress=False)
    np.testing.assert_array_equal(r2.params, r3.params)  # every random draw from the seed
    assert len(r2.trace) == 20 * 3
    assert float(loss(jnp.asarray(r2.params), jnp.arange(30))) < float(loss(jnp.asarray(p0), jnp.arange(30)))


def test_train_nan_is_a_clear_error():
    loss = lambda p, idx: jnp.sum(p) * jnp.nan  # noqa: E731
    with pytest.raises(PdgpError, match="non-finite"):
        gp.train(loss, np.zeros(2), 10, method="adam", max_steps=2, batch_size=5, progress=False)
    with pytest.raises(PdgpError, match="non-finite"):
        gp.train(loss, np.zeros(2), 10, method="lbfgs", max_steps=2, progress=False)


def test_nll_custom_gradient_matches_autodiff():
    import jax

    rng = np.random.default_rng(4)
    A = rng.standard_normal((7, 7))
    K, y = jnp.asarray(A @ A.T), jnp.asarray(rng.standard_normal(7))

    def ref(K, y, noise):  # plain autodiff through a dense solve, jitter as in gp.nll
        M = K + jnp.diag(jnp.broadcast_to(noise, (7,)))
        M = M + jax.lax.stop_gradient(gp.NLL_JITTER * jnp.mean(jnp.diag(M))) * jnp.eye(7)
        return 0.5 * y @ jnp.linalg.solve(M, y) + 0.5 * jnp.linalg.slogdet(M)[1] + 3.5 * jnp.log(2 * jnp.pi)

    for noise in (jnp.float64(0.2), jnp.linspace(0.1, 0.3, 7)):
        got = jax.grad(gp.nll, argnums=(0, 1, 2))(K, y, noise)
        want = jax.grad(ref, argnums=(0, 1, 2))(K, y, noise)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-12)


def test_lbfgs_evaluates_no_point_twice():
    """The start, SciPy's first call and the end are the same points: each is evaluated once."""
    calls = []
    weights = jnp.arange(1.0, 4.0)

    def vg(p):
        calls.append(np.asarray(p).tobytes())
        return jax.value_and_grad(lambda x: jnp.sum(weights * (x - 1.0) ** 2))(p)

    res = gp.train(None, np.zeros(3), 1, value_and_grad=vg, progress=False, max_steps=20)
    assert len(calls) == len(set(calls)) == res.n_evals
    assert np.allclose(res.params, 1.0, atol=1e-6)
    assert res.trace[0] == pytest.approx(6.0)
    assert res.trace[-1] == pytest.approx(float(np.sum(np.arange(1.0, 4.0) * (res.params - 1.0) ** 2)), abs=1e-14)
