"""Informative subset: deterministic, no repeats, equals brute-force greedy log-det."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pdgp  # noqa: F401
from pdgp.errors import PdgpError
from pdgp.gp import operators as ops
from pdgp.gp.subset import informative_subset, select_informative
from pdgp.kernels import LIPKernel, RBFKernel, lip as lip_module

from twolink import make_dataset


def brute_force_greedy(K, n, m, noise):
    """Greedy log det of the noisy Gram of the chosen set, recomputed from scratch each step."""
    N = K.shape[0] // n
    chosen = []
    for _ in range(m):
        best, best_val = None, -np.inf
        for a in range(N):
            if a in chosen:
                continue
            idx = np.concatenate([np.arange(j * N, (j + 1) * N)[np.array(chosen + [a])] for j in range(n)])
            val = np.linalg.slogdet(K[np.ix_(idx, idx)] + noise * np.eye(idx.size))[1]
            if val > best_val + 1e-12:
                best, best_val = a, val
        chosen.append(best)
    return np.array(chosen)


@pytest.mark.parametrize("chunk", [None, 7])
def test_matches_brute_force_greedy_lip(chunk, monkeypatch):
    """Also with the candidate columns in chunks of 7 samples (25 = 3·7 + 4: a padded tail chunk)."""
    if chunk is not None:
        monkeypatch.setattr(lip_module, "SUBSET_CROSS_CHUNK", chunk)
        jax.clear_caches()  # the chunk is read when the blocks' program is traced
    n, N, m = 2, 25, 6
    data = make_dataset(N, seed=4)
    X = data.inputs()
    k = LIPKernel(n)
    theta = jnp.zeros(k.n_params)
    K = np.asarray(jax.jit(lambda X: ops.torque_gram(k, theta, X, X))(jnp.asarray(X)))
    noise = 1e-2 * float(np.mean(np.diag(K)))
    got = informative_subset(X, m, k, theta, noise_var=noise)
    np.testing.assert_array_equal(got, brute_force_greedy(K, n, m, noise))


@pytest.mark.parametrize("kind", ["lip", "rbf"])
def test_blocks_take_theta_as_an_argument(kind):
    """The subset's compiled blocks equal the kernel's own torque_blocks with θ built in (the
    previous code path), and one program serves two θ (θ an argument, not a constant)."""
    from pdgp.gp import subset as subset_module

    data = make_dataset(30, seed=7)
    X = jnp.asarray(data.inputs())
    k = LIPKernel(2) if kind == "lip" else RBFKernel(2)
    thetas = [np.zeros(k.n_params), np.linspace(-0.3, 0.2, k.n_params)] if kind == "lip" else \
        [k.initial_theta(data.inputs(), data.tau), k.initial_theta(data.inputs(), data.tau) + 0.1]
    sizes = []
    for theta in thetas:
        diag, cross = subset_module._block_fns(k, theta)
        ref_diag, ref_cross = (jax.jit(f) for f in k.torque_blocks(jnp.asarray(theta)))
        # two programs (θ an argument / θ a constant XLA may fold): round-off apart, relative to the
        # blocks' scale (an entry that cancels to ~0 has no relative precision of its own)
        for got, want in ((diag(X), ref_diag(X)), (cross(X, X[3]), ref_cross(X, X[3]))):
            want = np.asarray(want)
            np.testing.assert_allclose(np.asarray(got), want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
        sizes.append(subset_module._cross_blocks._top._cache_size())
    assert sizes[1] == sizes[0]  # the second θ compiled nothing new


def test_deterministic_and_no_repeats():
    data = make_dataset(120, seed=5)
    a = select_informative(data, 40)
    b = select_informative(data, 40)
    np.testing.assert_array_equal(a, b)
    assert a.size == 40 and np.unique(a).size == 40
    assert a.min() >= 0 and a.max() < 120
    r = select_informative(data, 30, kernel="rbf")
    assert np.unique(r).size == 30


def test_rbf_subset_matches_brute_force():
    n, N, m = 2, 20, 5
    data = make_dataset(N, seed=6)
    X = data.inputs()
    k = RBFKernel(n)
    theta = k.init_params(X, data.tau)
    Ks = [np.asarray(k.gram_joint(jnp.asarray(theta), j, jnp.asarray(X), jnp.asarray(X))) for j in range(n)]
    K = np.zeros((n * N, n * N))
    for j in range(n):
        K[j * N:(j + 1) * N, j * N:(j + 1) * N] = Ks[j]
    noise = 1e-3
    np.testing.assert_array_equal(informative_subset(X, m, k, theta, noise_var=noise), brute_force_greedy(K, n, m, noise))


def test_subset_edge_cases():
    data = make_dataset(10, seed=7)
    np.testing.assert_array_equal(select_informative(data, 10), np.arange(10))
    np.testing.assert_array_equal(select_informative(data, 50), np.arange(10))
    for bad in (0, -3, 2.5, True):
        with pytest.raises(PdgpError):
            select_informative(data, bad)
    X = data.inputs().copy()
    X[3, 0] = np.nan
    with pytest.raises(PdgpError, match="NaN"):
        select_informative(X, 3)
