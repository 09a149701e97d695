"""The kernel protocol, for every registered kernel (and two unregistered energy kernels): closed
forms against the autodiff route, linear maps against the predictions, the fitted read-outs
against the analytic two-link arm; a user-defined energy kernel and an additive torque term
written here, with no edit inside pdgp."""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pdgp  # noqa: F401  (float64)
from pdgp import GPInverseDynamics, load_model
from pdgp.constraints import constrain
from pdgp.errors import PdgpError
from pdgp.gp import operators as ops
from pdgp.gp.posterior import Posterior
from pdgp.kernels import EnergyKernel, LIPKernel, RBFEnergyKernel, SumKernel, TorqueTerm, registry
from pdgp.kernels.base import make_kernel

from twolink import TwoLinkArm, make_dataset, sample_states

N = 2  # joints of every kernel here


# --------------------------------------------------------------------------- kernels written here
@dataclass(frozen=True)
class QuadraticSE(EnergyKernel):
    """A user's energy kernel: k_T = (Σ a_k q̇_k q̇'_k)² · SE(q, q'), k_V = λ · SE(q, q')."""

    n_joints: int

    @property
    def n_params(self):
        return 2 * self.n_joints + 2  # log a (n), log ℓ (n), log λ_T, log λ_V

    def _se(self, theta, q1, q2):
        n = self.n_joints
        d = (q1 - q2) * jnp.exp(-theta[n:2 * n])
        return jnp.exp(-jnp.sum(d * d))

    def kinetic(self, theta, q1, qd1, q2, qd2):
        u = jnp.sum(jnp.exp(theta[: self.n_joints]) * qd1 * qd2)
        return jnp.exp(theta[-2]) * u * u * self._se(theta, q1, q2)

    def potential(self, theta, q1, q2):
        return jnp.exp(theta[-1]) * self._se(theta, q1, q2)


@dataclass(frozen=True)
class Viscous(TorqueTerm):
    """A tiny additive term: per-joint linear kernel in q̇_j, k_j = exp(θ_j) q̇_j q̇'_j (viscous friction)."""

    n_joints: int
    name = "friction"

    @property
    def n_theta(self):
        return self.n_joints

    def initial_theta(self, X, Y):
        return np.zeros(self.n_joints)

    def gram(self, theta, X1, X2=None):
        X2 = X1 if X2 is None else X2
        n = self.n_joints
        blocks = [jnp.exp(theta[j]) * jnp.outer(X1[:, n + j], X2[:, n + j]) for j in range(n)]
        return jax.scipy.linalg.block_diag(*blocks)

    def prior_diag(self, theta, Xs):
        n = self.n_joints
        return jnp.exp(theta)[None, :] * Xs[:, n:2 * n] ** 2


def all_kernels():
    """Every registered kernel, plus RBFEnergyKernel (Lagrangian only) and the user's kernel."""
    out = [pytest.param(make_kernel(name, N), id=name) for name in registry.KERNELS]
    out.append(pytest.param(RBFEnergyKernel(N), id="rbf-energy"))
    out.append(pytest.param(QuadraticSE(N), id="user-quadratic-se"))
    return out


def _setup(kernel, m=5, seed=0):
    rng = np.random.default_rng(seed)
    theta = jnp.asarray(0.3 * rng.standard_normal(kernel.n_theta))
    q, qd, qdd = sample_states(m, seed)
    X = jnp.asarray(np.concatenate([q, qd, qdd], axis=1))
    alpha = jnp.asarray(rng.standard_normal(N * m))
    return theta, X, alpha


def _lagrangian_reference(kernel, theta, X, alpha):
    """(M̂, ĉ, ĝ) of one state by plain autodiff of the posterior Lagrangian (no closed form)."""
    lag = lambda a, b, c, d: kernel.lagrangian(theta, a, b, c, d)  # noqa: E731
    A = alpha.reshape(N, -1)

    def L_hat(q, qd):
        cov = jax.vmap(lambda x2: ops.kinetic_cov_autodiff(lag, q, qd, x2, N))(X).T
        return jnp.sum(cov * A)

    def dyn(q, qd):
        z = jnp.zeros_like(qd)
        M = jax.hessian(L_hat, argnums=1)(q, z)
        g = -jax.grad(L_hat, argnums=0)(q, z)
        c = ops.lagrange(L_hat)(q, qd, z) - g
        return M, c, g

    return dyn


# --------------------------------------------------------------------------- protocol, every kernel
@pytest.mark.parametrize("kernel", all_kernels())
def test_gram_maps_and_prior_agree_with_each_other(kernel):
    theta, X, alpha = _setup(kernel)
    K = np.asarray(kernel.gram(theta, X))
    P = X.shape[0] * N
    assert K.shape == (P, P)
    np.testing.assert_allclose(K, K.T, atol=1e-10 * np.abs(K).max())
    assert np.linalg.eigvalsh(0.5 * (K + K.T)).min() > -1e-8 * np.abs(K).max()
    np.testing.assert_allclose(np.asarray(kernel.prior_diag(theta, X)).T.reshape(-1), np.diag(K), rtol=1e-10, atol=1e-12)
    Xs = X[:3] + 0.1
    Kc = np.asarray(kernel.gram(theta, Xs, X))
    A = np.asarray(kernel.torque_maps(theta, Xs, X))
    np.testing.assert_allclose(A, np.transpose(Kc.reshape(N, 3, P), (1, 0, 2)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(kernel.predict(theta, X, alpha, Xs)), A @ np.asarray(alpha), rtol=1e-10)
    assert len(kernel.theta_names()) == kernel.n_theta
    assert isinstance(kernel.named_weights(theta), dict)


@pytest.mark.parametrize("kernel", [p for p in all_kernels() if p.values[0].energy])
def test_energy_kernel_closed_forms_match_autodiff(kernel):
    theta, X, alpha = _setup(kernel)
    lag = lambda a, b, c, d: kernel.lagrangian(theta, a, b, c, d)  # noqa: E731
    blocks = jax.jit(jax.vmap(jax.vmap(lambda a, b: ops.torque_block_autodiff(lag, a, b, N), (None, 0)), (0, None)))(X, X)
    K_ref = np.asarray(jnp.transpose(blocks, (2, 0, 3, 1)).reshape(N * X.shape[0], -1))
    K = np.asarray(kernel.gram(theta, X))
    np.testing.assert_allclose(K, K_ref, rtol=1e-9, atol=1e-9 * np.abs(K_ref).max())
    # the posterior read-outs against plain autodiff of the posterior Lagrangian
    ref = jax.jit(_lagrangian_reference(kernel, theta, X, alpha))  # one compile for the states below
    q, qd, _ = sample_states(3, 7)
    pre = kernel.readout_constants(theta, X, alpha)
    M, c, g = (np.asarray(a) for a in kernel.dynamics(theta, pre, jnp.asarray(q), jnp.asarray(qd)))
    np.testing.assert_allclose(np.asarray(kernel.inertia(theta, pre, jnp.asarray(q))), M, rtol=1e-10, atol=1e-12)
    for r in range(3):
        Mr, cr, gr = (np.asarray(a) for a in ref(jnp.asarray(q[r]), jnp.asarray(qd[r])))
        scale = max(np.abs(Mr).max(), np.abs(gr).max(), np.abs(cr).max())
        np.testing.assert_allclose(M[r], Mr, atol=1e-9 * scale)
        np.testing.assert_allclose(c[r], cr, atol=1e-9 * scale)
        np.testing.assert_allclose(g[r], gr, atol=1e-9 * scale)
        np.testing.assert_array_equal(M[r], M[r].T)  # symmetric by construction
    B = np.asarray(kernel.inertia_maps(theta, jnp.asarray(q), X))
    np.testing.assert_allclose(B @ np.asarray(alpha), M, rtol=1e-9, atol=1e-9 * np.abs(M).max())


def test_rbf_read_outs_are_inspection_of_the_prediction():
    kernel = make_kernel("rbf", N)
    theta, X, alpha = _setup(kernel)
    post = Posterior(kernel, theta, X, alpha, np.zeros(N))
    q, qd, _ = sample_states(3, 5)
    z, E = np.zeros_like(q), np.eye(N)
    g = post.predict(q, z, z)
    cols = [post.predict(q, z, np.tile(E[j], (3, 1))) - g for j in range(N)]
    M, c, gg = post.dynamics(q, qd)
    np.testing.assert_allclose(M, np.stack(cols, axis=-1), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(gg, g, rtol=1e-12)
    np.testing.assert_allclose(c, post.predict(q, qd, z) - g, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- fitted, two-link arm
@pytest.fixture(scope="module")
def arm_data():
    return make_dataset(40, seed=0), make_dataset(50, seed=1)


@pytest.mark.parametrize("name", [n for n in registry.KERNELS if registry.entry(n).energy])
def test_registered_energy_kernels_recover_the_two_link_arm(name, arm_data):
    train, test = arm_data
    model = GPInverseDynamics(name, n_steps=10, progress=False).fit(train, subset="all")
    arm = TwoLinkArm()
    q, qd, qdd = test.q[:10], test.qd[:10], test.qdd[:10]
    M, c, g = model.dynamics(q, qd)
    np.testing.assert_allclose(M, arm.inertia(q), atol=2e-2 * np.abs(arm.inertia(q)).max())
    np.testing.assert_allclose(g, arm.gravity_torque(q), atol=2e-2 * np.abs(arm.gravity_torque(q)).max())
    # the read-outs add up to the prediction (τ̂ is G L̂ with L̂ quadratic in q̇)
    tau = model.predict(q, qd, qdd)
    np.testing.assert_allclose(np.einsum("rij,rj->ri", M, qdd) + c + g, tau, atol=1e-8 * np.abs(tau).max())


def test_user_energy_kernel_fits_predicts_and_is_constrained(arm_data):
    """Acceptance: a kernel defined in this file goes through the public API unchanged."""
    train, test = arm_data
    # n_steps=0: the data-driven initial θ (the gradient of a nested-autodiff Gram compiles for minutes)
    model = GPInverseDynamics(QuadraticSE(N), n_steps=0, progress=False).fit(train, subset=12)
    q, qd, qdd = test.q[:6], test.qd[:6], test.qdd[:6]
    assert model.predict(q, qd, qdd).shape == (6, N)
    M, c, g = model.dynamics(q, qd)
    np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))
    assert np.all(np.isfinite(c)) and np.all(np.isfinite(g))
    assert model.kinetic_energy(q, qd).shape == (6,)
    constrained, result = constrain(model, points="train", margin=1e-3)
    assert result.succeeded
    lam = np.linalg.eigvalsh(constrained.inertia(constrained.X_train_[:, :N])).min()
    assert lam >= 1e-3 * (1 - 1e-6), lam
    assert set(model.get_params()) >= {"kernel", "optimizer", "noise_std", "subset_kernel"}


def test_rbf_energy_kernel_fits_and_is_constrained(arm_data):
    """Defect 1 of issue 23: GPInverseDynamics(kernel=RBFEnergyKernel(n)) raised AttributeError n_tri."""
    train, test = arm_data
    model = GPInverseDynamics(kernel=RBFEnergyKernel(N), n_steps=0, progress=False).fit(train, subset=12)
    q, qd, qdd = test.q[:4], test.qd[:4], test.qdd[:4]
    assert np.all(np.isfinite(model.predict(q, qd, qdd)))
    M, c, g = model.dynamics(q, qd)
    np.testing.assert_allclose(M, np.swapaxes(M, 1, 2), rtol=1e-12, atol=1e-12 * np.abs(M).max())
    assert c.shape == g.shape == (4, N)
    with pytest.raises(PdgpError, match="energy"):
        model.kinetic_energy(q, qd)  # a Lagrangian prior without a T / V split
    _, result = constrain(model, points="train", margin=1e-3)
    assert result.succeeded


# --------------------------------------------------------------------------- additive torque terms
def test_additive_term_adds_to_the_torque_and_not_to_the_inertia():
    base = LIPKernel(N)
    kern = base + Viscous(N)
    assert isinstance(kern, SumKernel) and kern.term_names() == ("friction",)
    assert kern.n_theta == base.n_theta + N
    rng = np.random.default_rng(3)
    theta = jnp.asarray(0.3 * rng.standard_normal(kern.n_theta))
    q, qd, qdd = sample_states(6, 2)
    X = jnp.asarray(np.concatenate([q, qd, qdd], axis=1))
    alpha = jnp.asarray(rng.standard_normal(N * 6))
    tb = theta[: base.n_theta]
    # the Gram: the base's plus the term's block-diagonal linear kernel in q̇_j
    lin = np.zeros((N * 6, N * 6))
    for j in range(N):
        lin[j * 6:(j + 1) * 6, j * 6:(j + 1) * 6] = np.exp(theta[base.n_theta + j]) * np.outer(qd[:, j], qd[:, j])
    np.testing.assert_allclose(kern.gram(theta, X), np.asarray(base.gram(tb, X)) + lin, rtol=1e-12)
    with_term = Posterior(kern, theta, X, alpha, np.zeros(N))
    plain = Posterior(base, tb, X, alpha, np.zeros(N))
    qs, qds, qdds = sample_states(4, 9)
    for a, b in zip(with_term.dynamics(qs, qds), plain.dynamics(qs, qds)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(with_term.inertia_maps(qs), plain.inertia_maps(qs))
    # the prediction is the base's plus the term's read-out, here Σ_b exp(θ_j) q̇_j q̇_bj α_jb
    fric = with_term.friction(qds)
    expected = np.stack([np.exp(theta[base.n_theta + j]) * qds[:, j] * (qd[:, j] @ np.asarray(alpha)[j * 6:(j + 1) * 6])
                         for j in range(N)], axis=1)
    np.testing.assert_allclose(fric, expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(with_term.predict(qs, qds, qdds), plain.predict(qs, qds, qdds) + fric, rtol=1e-10,
                               atol=1e-10)
    np.testing.assert_array_equal(with_term.extra_torque(qs, qds), fric)
    np.testing.assert_array_equal(plain.extra_torque(qs, qds), np.zeros((4, N)))
    with pytest.raises(PdgpError, match="friction"):
        plain.friction(qds)


def test_additive_friction_term_is_learned_with_the_rest():
    """Arm data plus viscous friction b ⊙ q̇: LIP + the term recovers b in its read-out, and the
    constrained problem sees only LIP's inertia maps."""
    b = np.array([0.8, 0.5])
    train = make_dataset(40, seed=0)
    train = dataclasses.replace(train, tau=train.tau + b * train.qd)
    model = GPInverseDynamics(LIPKernel(N) + Viscous(N), n_steps=20, progress=False).fit(train, subset="all")
    assert "friction_theta" in model.hyperparameters
    qd = sample_states(5, 4)[1]
    np.testing.assert_allclose(model.friction(qd), b * qd, atol=0.1 * np.abs(b * qd).max())
    arm = TwoLinkArm()
    q = sample_states(5, 4)[0]
    np.testing.assert_allclose(model.inertia(q), arm.inertia(q), atol=5e-2 * np.abs(arm.inertia(q)).max())
    _, result = constrain(model, points="train", margin=1e-3)
    assert result.succeeded
    with pytest.raises(PdgpError, match="registered"):
        model.save("/nonexistent/never-written.npz")  # the test's term is not in the registry


def test_registered_kernel_round_trips_through_a_file_with_its_settings(arm_data, tmp_path):
    train, test = arm_data
    model = GPInverseDynamics("lip-chain", n_steps=2, progress=False, noise_std=0.05, seed=3).fit(train, subset=15)
    path = tmp_path / "m.npz"
    model.save(path)
    back = load_model(path)
    assert back.get_params() == {**model.get_params(), "progress": False}
    np.testing.assert_array_equal(back.predict(test.q[:3], test.qd[:3], test.qdd[:3]),
                                  model.predict(test.q[:3], test.qd[:3], test.qdd[:3]))
