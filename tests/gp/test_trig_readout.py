"""The posterior's M̂, ĉ, ĝ as trigonometric polynomials (pdgp.gp.trig_readout): the coefficient
extraction against its defining formula, the readout against the sample route it replaces (the
posterior's own Σ over training samples, an independent computation) for LIP and lip-chain,
and the rules that decide where it serves."""

import numpy as np
import pytest

import pdgp
from pdgp.data.dataset import Dataset
from pdgp.gp.trig_readout import TrigReadout, basis, basis_derivative, coefficients, grid, n_features, pays


def _dataset(n, N, seed):
    rng = np.random.default_rng(seed)
    q, qd, qdd = rng.uniform(-2.0, 2.0, (3, N, n))
    tau = rng.normal(size=(N, n))
    return Dataset(q=q, qd=qd, qdd=qdd, tau=tau, tau_true=tau, t=np.arange(N) / 100.0, traj=np.zeros(N, dtype=np.int64))


def _close(a, b, rel=1e-10):
    b = np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * max(1.0, float(np.abs(b).max())))


def test_coefficients_invert_the_grid_sampling_of_a_trigonometric_polynomial():
    """Random coefficients of degree 2 in each of 3 joints → values on the 5³ grid → the same
    coefficients; the basis derivative is the derivative (central differences)."""
    rng = np.random.default_rng(0)
    n, D = 3, 2
    C = rng.normal(size=(n_features(n, D), 2))
    q = grid(n, D)
    Phi = basis(q, D)
    feats = Phi[:, 0]
    for m in range(1, n):
        feats = (feats[:, :, None] * Phi[:, m, None, :]).reshape(len(q), -1)
    _close(coefficients(feats @ C, n, D), C, 1e-12)
    x = rng.uniform(-3, 3, 20)
    h = 1e-6
    _close(basis_derivative(x, D), (basis(x + h, D) - basis(x - h, D)) / (2 * h), 1e-8)


def _posterior(kernel, n, m, seed, friction=False):
    """A Posterior with random θ (not the initial one), training inputs and α: no fit."""
    from pdgp import names
    from pdgp.gp.posterior import Posterior
    from pdgp.kernels import registry
    from pdgp.kernels.base import make_kernel

    kern = make_kernel(kernel, n)
    if friction:
        kern = kern + registry.term_class(names.FRICTION_TERM_NAMES["viscous-coulomb"])(n)
    rng = np.random.default_rng(seed)
    theta = 0.3 * rng.standard_normal(kern.n_theta)
    X, alpha = rng.uniform(-2, 2, (m, 3 * n)), rng.standard_normal(n * m)
    return Posterior(kern, theta, X, alpha, np.full(n, -2.0))


@pytest.mark.parametrize("kernel, n, m", [("lip", 2, 25), ("lip-chain", 2, 25), ("lip", 3, 40)])
def test_the_readout_is_the_sample_route(kernel, n, m):
    """For random θ, training inputs and α the readout equals the sample route (the posterior's
    own Σ over training samples) to 1e-10 relative at states far outside the training range."""
    post = _posterior(kernel, n, m, seed=n)
    assert pays(n, m) and isinstance(post.readout(), TrigReadout)
    rng = np.random.default_rng(1)
    q, qd = rng.uniform(-6.0, 6.0, (2, 50, n))
    want = post.sample_dynamics(q, qd)
    for got, ref in zip(post.dynamics(q, qd), want):
        _close(got, ref)
    _close(post.inertia(q), want[0])
    _close(post.gravity(q), want[2])
    _close(post.coriolis(q, qd), want[1])
    M = post.inertia(q)
    _close(M, np.swapaxes(M, 1, 2), 1e-13)  # symmetric


def test_the_model_reads_out_through_it_one_state_and_batched():
    """A fitted two-joint LIP model serves dynamics / inertia / gravity /
    coriolis / predict from the readout, equal to the sample route, one state and batched."""
    n, m = 2, 30
    model = pdgp.GPInverseDynamics("lip", n_steps=0, progress=False).fit(_dataset(n, m, 5), subset="all")
    post = model.posterior_
    assert post.readout() is not None
    q, qd, qdd = np.random.default_rng(2).uniform(-3.0, 3.0, (3, 10, n))
    M, c, g = post.sample_dynamics(q, qd)
    for got, ref in zip(model.dynamics(q, qd), (M, c, g)):
        _close(got, ref)
    for got, ref in zip(model.dynamics(q[4], qd[4]), (M[4], c[4], g[4])):
        _close(got, ref)
    _close(model.inertia(q[4]), M[4])
    _close(model.gravity(q), g)
    _close(model.coriolis(q, qd), c)
    _close(model.predict(q, qd, qdd), np.einsum("qij,qj->qi", M, qdd) + c + g)
    _close(model.predict(q[0], qd[0], qdd[0]), M[0] @ qdd[0] + c[0] + g[0])
    # a new α gets its own readout
    other = post.with_alpha(2.0 * post.alpha)
    assert other.readout() is not post.readout()
    _close(other.inertia(q), 2.0 * post.sample_inertia(q))


def test_with_a_friction_term_predict_keeps_the_sample_route():
    """The friction term is no part of M̂, ĉ, ĝ: predict stays on the sample route (τ̂ = M̂q̈ + ĉ + ĝ
    + f̂), dynamics reads out."""
    n, m = 2, 30
    post = _posterior("lip", n, m, seed=3, friction=True)
    assert post.readout() is not None
    q, qd, qdd = np.random.default_rng(4).uniform(-2.0, 2.0, (3, 10, n))
    M, c, g = post.sample_dynamics(q, qd)
    _close(post.predict(q, qd, qdd), np.einsum("qij,qj->qi", M, qdd) + c + g + post.friction(qd))


def test_no_readout_where_it_does_not_pay_or_the_form_is_not_declared():
    assert pays(2, 7) and not pays(2, 6) and pays(4, 250) and not pays(5, 250) and not pays(7, 250)
    data = _dataset(4, 60, 7)
    lip4 = pdgp.GPInverseDynamics("lip", n_steps=0, progress=False).fit(data, subset="all")
    assert lip4.posterior_.readout() is None  # 625 coefficients per entry against 4 × 60 samples
    rbf = pdgp.GPInverseDynamics("rbf", n_steps=0, progress=False).fit(_dataset(2, 40, 8), subset="all")
    assert rbf.posterior_.readout() is None  # no trigonometric form declared


class _FakePosterior:
    """A posterior-shaped object whose M̂ has degree 3 in q_0: not the declared form."""

    n_joints = 2

    class kernel:  # noqa: N801
        trig_degrees = (2, 1)

    def sample_dynamics(self, q, qd):
        M = np.einsum("q,ij->qij", 2.0 + np.cos(3.0 * q[:, 0]), np.eye(2))
        return M, np.zeros_like(q), np.sin(q)


def test_a_kernel_that_is_not_of_the_declared_degree_is_refused():
    assert TrigReadout.of(_FakePosterior()) is None
