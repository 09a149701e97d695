"""The kernel protocol is the only dispatcher (issue 38, item 3): a new torque kernel is one class
plus one registry line, and the estimator fits it, predicts with it, picks its informative subset
and runs the sparse model on it, with no branch for it anywhere in pdgp.

The kernel here is a coupled (intrinsic-coregionalisation) SE kernel on the whole input,
K_jl(x, x') = B_jl · exp(−|x − x'|² / ℓ²), B = diag(λ) + c·11ᵀ: not an energy kernel, not RBF,
with no closed forms beyond ``gram`` and ``prior_diag``. Every check compares with a numpy
computation of the same formulas written here."""

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
import pytest

from pdgp import GPInverseDynamics
from pdgp.data.dataset import Dataset
from pdgp.gp.subset import informative_subset, select_informative
from pdgp.kernels import Kernel, registry

from twolink import make_dataset

NAME = "coupled-se"


@dataclass(frozen=True)
class CoupledSEKernel(Kernel):
    """θ = [log λ (n), log ℓ, log c]."""

    n_joints: int

    @property
    def n_theta(self) -> int:
        return self.n_joints + 2

    def _parts(self, theta):
        n = self.n_joints
        B = jnp.diag(jnp.exp(theta[:n])) + jnp.exp(theta[n + 1]) * jnp.ones((n, n))
        return B, jnp.exp(theta[n])

    def gram(self, theta, X1, X2=None):
        X2 = X1 if X2 is None else X2
        B, ell = self._parts(theta)
        d2 = jnp.sum((X1[:, None, :] - X2[None, :, :]) ** 2, axis=-1)
        return jnp.kron(B, jnp.exp(-d2 / ell**2))  # joint-major: [(j, a), (l, b)] = B_jl k(x_a, x_b)

    def prior_diag(self, theta, Xs):
        B, _ = self._parts(theta)
        return jnp.broadcast_to(jnp.diag(B), (Xs.shape[0], self.n_joints))


def numpy_gram(theta, X1, X2):
    n = len(theta) - 2
    B = np.diag(np.exp(theta[:n])) + np.exp(theta[n + 1])
    d2 = ((X1[:, None, :] - X2[None, :, :]) ** 2).sum(-1)
    return np.kron(B, np.exp(-d2 / np.exp(theta[n]) ** 2))


@pytest.fixture
def registered(monkeypatch):
    """The one registry line, made for this test only."""
    monkeypatch.setitem(registry._ENTRIES, NAME, registry.Entry(__name__, "CoupledSEKernel", False, "test kernel"))
    monkeypatch.setattr(registry, "KERNELS", (*registry.KERNELS, NAME))
    return NAME


@pytest.fixture(scope="module")
def data():
    return make_dataset(40, seed=0), make_dataset(15, seed=1)


def _inputs(ds):
    return np.concatenate([ds.q, ds.qd, ds.qdd], axis=1)


def test_a_registered_torque_kernel_fits_and_predicts(registered, data):
    train, test = data
    model = GPInverseDynamics(registered, n_steps=5, progress=False).fit(train, subset=20)
    assert isinstance(model.kernel_, CoupledSEKernel) and registry.name_of(model.kernel_) == NAME
    n = model.n_joints
    theta = np.asarray(model.params_[:-n])
    X, Xs = model.X_train_, _inputs(test)
    K = numpy_gram(theta, X, X) + np.diag(np.repeat(np.exp(2 * model.params_[-n:]), X.shape[0]))
    alpha = np.linalg.solve(K, model.y_train_)
    np.testing.assert_allclose(model.alpha_, alpha, rtol=1e-6, atol=1e-9 * np.abs(alpha).max())
    expect = (numpy_gram(theta, Xs, X) @ model.alpha_).reshape(n, -1).T
    np.testing.assert_allclose(model.predict(test.q, test.qd, test.qdd), expect, rtol=1e-9, atol=1e-12)
    assert model.nll_trace_[-1] <= model.nll_trace_[0]


def test_its_informative_subset_is_the_greedy_log_det_choice(registered, data):
    train, _ = data
    X = _inputs(train)[:12]
    kern = CoupledSEKernel(2)
    theta = np.array([0.1, -0.3, 0.2, -1.0])
    diag, cross = kern.torque_blocks(jnp.asarray(theta))  # the protocol's default blocks
    K = numpy_gram(theta, X, X)
    N, n = X.shape[0], 2
    blocks = K.reshape(n, N, n, N).transpose(1, 3, 0, 2)  # [a, b, j, l]
    np.testing.assert_allclose(diag(jnp.asarray(X)), blocks[np.arange(N), np.arange(N)], rtol=1e-12)
    np.testing.assert_allclose(cross(jnp.asarray(X), jnp.asarray(X[3])), blocks[:, 3], rtol=1e-12)
    noise = 1e-2
    got = informative_subset(X, 5, kern, jnp.asarray(theta), noise_var=noise)
    chosen = []
    for _ in range(5):  # brute force: the candidate that maximises log det of the chosen set's K + σ²I
        def logdet(c):
            idx = np.concatenate([j * N + np.array(chosen + [c]) for j in range(n)])
            return np.linalg.slogdet(K[np.ix_(idx, idx)] + noise * np.eye(idx.size))[1]
        chosen.append(max((c for c in range(N) if c not in chosen), key=logdet))
    np.testing.assert_array_equal(got, chosen)
    # and through the registry name, as the estimator's subset selection does
    idx = select_informative(train, 6, kernel=registered)
    assert len(set(idx.tolist())) == 6


def test_the_sparse_model_runs_on_it_and_with_every_sample_inducing_is_the_exact_gp(registered, data):
    train, test = data
    m = 25
    small = Dataset(q=train.q[:m], qd=train.qd[:m], qdd=train.qdd[:m], tau=train.tau[:m], tau_true=train.tau_true[:m],
                    t=train.t[:m], traj=train.traj[:m])
    exact = GPInverseDynamics(registered, n_steps=3, progress=False).fit(small, subset="all")
    sparse = GPInverseDynamics(registered, n_steps=3, sparse=True, sparse_steps=0, progress=False).fit(small, subset="all")
    assert sparse.is_sparse
    np.testing.assert_array_equal(sparse.params_, exact.params_)
    a, b = sparse.predict(test.q, test.qd, test.qdd), exact.predict(test.q, test.qd, test.qdd)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(b).max())
