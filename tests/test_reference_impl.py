"""The plain-numpy reference of the LIP torque Gram (benchmarks/lip_reference.py), which the
benchmark times pdgp against: it reproduces the published implementation's values, its NLL
gradient matches central differences, and pdgp's Gram and NLL + gradient agree with it."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pdgp import gp, operators
from pdgp.kernels import LIPKernel

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = Path("/work/shared/reference/lip_panda_reference.npz")


@pytest.fixture(scope="module")
def R():
    spec = importlib.util.spec_from_file_location("lip_reference", ROOT / "benchmarks" / "lip_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _inputs(rng, N, n):
    return np.concatenate([rng.uniform(-2, 2, (N, n)), rng.uniform(-1, 1, (N, n)), rng.uniform(-3, 3, (N, n))], 1)


@pytest.mark.skipif(not REFERENCE.exists(), reason="shared reference values not available")
@pytest.mark.parametrize("weights", ["ones", "rand"])
def test_reference_reproduces_the_published_values(R, weights):
    z = np.load(REFERENCE)
    theta = np.zeros(133) if weights == "ones" else z["theta"]
    T, V = R.energy_covariances(theta, z["X1"], z["X2"])
    for got, key in ((R.torque_gram(theta, z["X1"]), "K11"), (R.torque_gram(theta, z["X1"], z["X2"]), "K12"),
                     (T, "T12"), (V, "V12")):
        want = z[f"{key}_{weights}"]
        assert np.abs(got - want).max() <= 1e-13 * np.abs(want).max(), key


def test_reference_gradient_matches_central_differences(R):
    rng = np.random.default_rng(1)
    n, N = 3, 4
    X = _inputs(rng, N, n)
    params = np.concatenate([0.3 * rng.standard_normal(LIPKernel(n).n_params) - 0.5, [np.log(0.3)]])
    y = rng.standard_normal(n * N)
    value, grad = R.nll_and_grad(params, X, y, chunk=3)  # several chunks, mirrored pairs included
    assert value == pytest.approx(R.nll(params, X, y), rel=1e-13)
    h = 1e-6
    for k in range(0, params.size, 3):  # every kind of weight, the noise last
        e = np.zeros(params.size)
        e[k] = h
        fd = (R.nll(params + e, X, y) - R.nll(params - e, X, y)) / (2 * h)
        assert grad[k] == pytest.approx(fd, rel=1e-6, abs=1e-7), k


def test_pdgp_agrees_with_the_reference(R):
    """At n = 4 (the code paths of n = 7 at less compile time); benchmarks/reference.py
    checks the Panda's n = 7 at N = 100 and 250 each time it runs."""
    rng = np.random.default_rng(2)
    n, N = 4, 6
    kern = LIPKernel(n)
    X = _inputs(rng, N, n)
    params = np.concatenate([0.3 * rng.standard_normal(kern.n_params), [np.log(0.5)]])
    y = rng.standard_normal(n * N)
    K = np.asarray(operators.torque_gram(kern, jnp.asarray(params[:-1]), jnp.asarray(X)))
    K_ref = R.torque_gram(params[:-1], X)
    assert np.abs(K - K_ref).max() <= 1e-12 * np.abs(K_ref).max()

    def loss(p):
        return gp.nll(operators.torque_gram(kern, p[:-1], jnp.asarray(X)), jnp.asarray(y), jnp.exp(2.0 * p[-1]))

    value, grad = jax.jit(jax.value_and_grad(loss))(jnp.asarray(params))
    v_ref, g_ref = R.nll_and_grad(params, X, y)
    # pdgp's NLL adds a relative jitter of gp.NLL_JITTER (1e-10) to the diagonal; the reference does not
    assert float(value) == pytest.approx(v_ref, rel=1e-8)
    assert np.abs(np.asarray(grad) - g_ref).max() <= 1e-7 * max(1.0, np.abs(g_ref).max())
