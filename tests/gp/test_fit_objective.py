"""pdgp.gp.objective (the fit's NLL + gradient, compiled once per shape) and pdgp.jax_cache."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pdgp import jax_cache
from pdgp.gp import objective
from pdgp.kernels.base import make_kernel

N_JOINTS = 2
M = 6


def _data(seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, size=(M, 3 * N_JOINTS))
    Y = rng.normal(size=(M, N_JOINTS))
    return jnp.asarray(X), jnp.asarray(Y)


def _dense_nll(kern, full, X, Y):
    """The textbook NLL, ½ yᵀA⁻¹y + ½ log|A| + P/2 log 2π, by slogdet and solve (autodiff-able)."""
    from pdgp.gp.exact import NLL_JITTER

    n = kern.n_joints
    K = kern.gram(full[:-n], X)
    A = K + jnp.diag(jnp.repeat(jnp.exp(2.0 * full[-n:]), X.shape[0]))
    A = A + jax.lax.stop_gradient(NLL_JITTER * jnp.mean(jnp.diag(A))) * jnp.eye(A.shape[0])
    y = Y.T.reshape(-1)
    return 0.5 * y @ jnp.linalg.solve(A, y) + 0.5 * jnp.linalg.slogdet(A)[1] + 0.5 * y.size * jnp.log(2 * jnp.pi)


@pytest.mark.parametrize("kind, has_floor, n_free", [("learned", True, N_JOINTS), ("learned", False, N_JOINTS),
                                                     ("shared", True, 1), ("fixed", False, 0)])
def test_value_and_grad_match_the_textbook_nll_and_its_autodiff(kind, has_floor, n_free):
    kern = make_kernel("lip", N_JOINTS)
    X, Y = _data(0)
    rng = np.random.default_rng(1)
    p = jnp.asarray(np.concatenate([rng.normal(size=kern.n_theta) * 0.3 - 1.0, np.full(n_free, -1.0)]))
    floor, fixed = jnp.asarray(0.05), jnp.asarray([-0.7, -1.3])

    def ref(q):
        return _dense_nll(kern, objective.expand(kind, has_floor, N_JOINTS, q, floor, fixed), X, Y)

    v_ref, g_ref = jax.value_and_grad(ref)(p)
    v, g = objective.value_and_grad(kern, kind, has_floor, p, X, Y, floor, fixed)
    assert v == pytest.approx(float(v_ref), rel=1e-10)
    np.testing.assert_allclose(g, np.asarray(g_ref), rtol=1e-7, atol=1e-9 * np.abs(np.asarray(g_ref)).max())
    assert objective.value(kern, kind, has_floor, p, X, Y, floor, fixed) == pytest.approx(v, rel=1e-13)
    # the traceable form (Adam's mini-batches) is the same function
    assert float(objective.nll(kern, kind, has_floor, p, X, Y, floor, fixed)) == pytest.approx(v, rel=1e-10)


def test_the_floor_bounds_the_noise_and_fixed_noise_is_appended():
    p = jnp.asarray([0.3, -50.0, 2.0])
    out = np.asarray(objective.expand("learned", True, 2, p, 0.1, jnp.zeros(2)))
    assert out[0] == 0.3 and out[1] == pytest.approx(np.log(0.1), rel=1e-12) and out[2] > 2.0
    out = np.asarray(objective.expand("fixed", False, 2, p, 0.0, jnp.asarray([-1.0, -2.0])))
    np.testing.assert_array_equal(out, [0.3, -50.0, 2.0, -1.0, -2.0])
    out = np.asarray(objective.expand("shared", False, 2, p, 0.0, jnp.zeros(2)))
    np.testing.assert_array_equal(out, [0.3, -50.0, 2.0, 2.0])


def test_a_gram_that_does_not_factor_gives_nan():
    K = -np.eye(4)
    v, W = objective._host_nll(K, np.ones(4), np.zeros(4), grad=True)
    assert np.isnan(v) and W is None


def test_one_compiled_program_serves_new_data_of_the_same_shape():
    kern = make_kernel("lip", N_JOINTS)
    p = jnp.zeros(kern.n_theta + N_JOINTS)
    args = (jnp.asarray(0.0), jnp.zeros(N_JOINTS))
    before = objective._gram._top._cache_size()
    v1, _ = objective.value_and_grad(kern, "learned", False, p, *_data(2), *args)
    mid = objective._gram._top._cache_size()
    v2, _ = objective.value_and_grad(kern, "learned", False, p, *_data(3), *args)
    assert v1 != v2  # different data, same program
    assert objective._gram._top._cache_size() == mid <= before + 1


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv(jax_cache.ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert jax_cache.cache_dir() == tmp_path / "pdgp" / "jax"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax-own"))
    assert jax_cache.cache_dir() == tmp_path / "jax-own"  # JAX's own setting (the test suite's) is kept
    for off in ("off", "OFF", "0", "none", ""):
        monkeypatch.setenv(jax_cache.ENV_VAR, off)
        assert jax_cache.cache_dir() is None and jax_cache.enable() is None
    monkeypatch.setenv(jax_cache.ENV_VAR, str(tmp_path / "mine"))
    assert jax_cache.cache_dir() == Path(tmp_path / "mine")


def test_gram_nll_is_the_textbook_nll_and_the_lip_init_grid_shares_the_fit_gram(monkeypatch):
    """objective.gram_nll equals the dense NLL; the LIP initial-scale grid through it (the fit's
    compiled Gram) picks the same θ₀ as through its former program of its own (_scale_nll)."""
    from pdgp.kernels import lip_init

    kern = make_kernel("lip", N_JOINTS)
    X, Y = _data(4)
    rng = np.random.default_rng(5)
    full = jnp.asarray(np.concatenate([rng.normal(size=kern.n_theta) * 0.3 - 1.0, [-1.0, -0.5]]))
    noise = jnp.repeat(jnp.exp(2.0 * full[-N_JOINTS:]), M)
    got = objective.gram_nll(kern, full[:-N_JOINTS], X, Y.T.reshape(-1), noise)
    assert got == pytest.approx(float(_dense_nll(kern, full, X, Y)), rel=1e-10)
    before = objective._gram._top._cache_size()
    shared = lip_init.lip_init_params(kern, np.asarray(X), np.asarray(Y))
    assert objective._gram._top._cache_size() <= before + 1  # the grid's ~30 NLLs: one Gram program
    monkeypatch.setattr(objective, "hashable", lambda k: False)  # the former route
    np.testing.assert_array_equal(shared, lip_init.lip_init_params(kern, np.asarray(X), np.asarray(Y)))


def test_adam_with_the_data_as_arguments_equals_the_closure_and_compiles_once():
    """Adam's mini-batch step through objective.batch_value_and_grad (the data and the batch its
    arguments) follows the same path as the former closure over the data, and a second data set
    of the same shapes compiles nothing new."""
    from pdgp.gp import exact as gp

    kern = make_kernel("lip", N_JOINTS)
    floor, fixed = jnp.asarray(0.0), jnp.zeros(N_JOINTS)
    p0 = np.concatenate([np.full(kern.n_theta, -0.5), np.full(N_JOINTS, -1.0)])
    sizes = []
    for seed in (6, 7):
        X, Y = _data(seed)

        def loss(p, sel, X=X, Y=Y):
            return objective.nll(kern, "learned", False, p, X[sel], Y[sel], floor, fixed)

        def batch_vg(p, sel, X=X, Y=Y):
            return objective.batch_value_and_grad(kern, "learned", False, p, X, Y, sel, floor, fixed)

        opts = dict(method="adam", max_steps=4, batch_size=3, seed=seed, progress=False)
        closure = gp.train(loss, p0, M, **opts)
        args = gp.train(loss, p0, M, value_and_grad=batch_vg, **opts)
        np.testing.assert_allclose(args.params, closure.params, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(args.trace, closure.trace, rtol=1e-12)
        sizes.append(objective.batch_value_and_grad._top._cache_size())
    assert sizes[1] == sizes[0]
