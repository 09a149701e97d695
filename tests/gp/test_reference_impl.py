"""The plain-numpy reference of the LIP torque Gram (benchmarks/lip_reference.py), which the
benchmark times pdgp against: it reproduces the published implementation's values, its NLL
gradient matches central differences, and pdgp's Gram and NLL + gradient agree with it."""

import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pdgp.gp import exact as gp, operators
from pdgp.kernels import LIPKernel

ROOT = Path(__file__).resolve().parents[2]
REFERENCE = Path("/work/shared/reference/lip_panda_reference.npz")


@pytest.fixture(scope="module")
def R():
    spec = importlib.util.spec_from_file_location("lip_reference", ROOT / "benchmarks" / "lip_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _inputs(rng, N, n):
    return np.concatenate([rng.uniform(-2, 2, (N, n)), rng.uniform(-1, 1, (N, n)), rng.uniform(-3, 3, (N, n))], 1)


#: The published Grams were computed on the authors' machine. The kernel's entries are products of
#: sines, cosines and velocities of inputs |x| ≤ 3, whose sums cancel: an input perturbed by 1e-13
#: (another machine's round-off, the roundoff fixture) moved them by up to 3.6e-13 of the largest
#: entry (measured), so a tolerance of 1e-13 held on one machine only. 1e-11 is 30× above that and
#: 1e10 below any error in a formula (O(1) of the entries).
PUBLISHED_RTOL = 1e-11


@pytest.mark.skipif(not REFERENCE.exists(), reason="shared reference values not available")
@pytest.mark.parametrize("weights", ["ones", "rand"])
def test_reference_reproduces_the_published_values(R, weights, roundoff):
    z = np.load(REFERENCE)
    theta = roundoff.perturb(np.zeros(133) if weights == "ones" else z["theta"])
    x1, x2 = roundoff.perturb(z["X1"]), roundoff.perturb(z["X2"])
    T, V = R.energy_covariances(theta, x1, x2)
    for got, key in ((R.torque_gram(theta, x1), "K11"), (R.torque_gram(theta, x1, x2), "K12"),
                     (T, "T12"), (V, "V12")):
        want = z[f"{key}_{weights}"]
        assert np.abs(got - want).max() <= PUBLISHED_RTOL * np.abs(want).max(), key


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


def _pdgp_case(perturb=lambda x: x):
    rng = np.random.default_rng(2)
    n, N = 4, 6
    kern = LIPKernel(n)
    X = perturb(_inputs(rng, N, n))
    params = perturb(np.concatenate([0.3 * rng.standard_normal(kern.n_params), [np.log(0.5)]]))
    y = perturb(rng.standard_normal(n * N))
    return kern, X, params, y


def test_pdgp_gram_agrees_with_the_reference(R, roundoff):
    """At n = 4 (the code paths of n = 7 at less compile time); benchmarks/reference.py
    checks the Panda's n = 7 at N = 100 and 250 each time it runs."""
    kern, X, params, _ = _pdgp_case(roundoff.perturb)
    K = np.asarray(operators.torque_gram(kern, jnp.asarray(params[:-1]), jnp.asarray(X)))
    K_ref = R.torque_gram(params[:-1], X)
    assert np.abs(K - K_ref).max() <= 1e-12 * np.abs(K_ref).max()


def test_pdgp_nll_and_gradient_agree_with_the_reference(R):
    kern, X, params, y = _pdgp_case()

    def loss(p):
        return gp.nll(operators.torque_gram(kern, p[:-1], jnp.asarray(X)), jnp.asarray(y), jnp.exp(2.0 * p[-1]))

    value, grad = jax.jit(jax.value_and_grad(loss))(jnp.asarray(params))
    v_ref, g_ref = R.nll_and_grad(params, X, y)
    # pdgp's NLL adds a relative jitter of gp.NLL_JITTER (1e-10) to the diagonal; the reference does not
    assert float(value) == pytest.approx(v_ref, rel=1e-8)
    assert np.abs(np.asarray(grad) - g_ref).max() <= 1e-7 * max(1.0, np.abs(g_ref).max())
