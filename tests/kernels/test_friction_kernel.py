"""The per-joint friction GP term and LIP + friction trained jointly (pdgp.kernels.friction and
the estimator, GPInverseDynamics(LIPKernel + FrictionKernel)), on the analytic two-link arm with
known viscous + Coulomb friction."""

import jax.numpy as jnp
import numpy as np
import pytest

from pdgp import GPInverseDynamics
from pdgp.data.dataset import Dataset
from pdgp.errors import PdgpError
from pdgp.gp import operators
from pdgp.kernels import LIPKernel
from pdgp.kernels.friction import (
    VS_FLOOR,
    FrictionKernel,
    coulomb_feature,
    friction_torque,
)

from twolink import TwoLinkArm, sample_states

# the arm's friction: viscous BV, Coulomb BC with transition VS and offset V0 (inside the model class)
BV = np.array([0.3, 0.15])
BC = np.array([0.4, 0.25])
VS = np.array([0.1, 0.15])
V0 = np.array([0.02, -0.03])
NOISE = 1e-3
M_TRAIN, STEPS = 60, 30


def true_friction(qd):
    return BV * qd + BC * (np.tanh((qd + V0) / VS) - np.tanh(V0 / VS))


def arm_data(n, seed, friction=True):
    q, qd, qdd = sample_states(n, seed)
    rb = TwoLinkArm().inverse_dynamics(q, qd, qdd)
    f = true_friction(qd) if friction else np.zeros_like(rb)
    noise = NOISE * np.random.default_rng(seed + 10_000).standard_normal(rb.shape)
    return np.concatenate([q, qd, qdd], axis=1), rb, f, rb + f + noise


def nmse(a, b):
    return 100 * np.mean((a - b) ** 2, axis=0) / np.var(b, axis=0)


def random_params(kern, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.0, 0.5, kern.n_params)


def reference_gram(kern, params, X1, X2):
    """K[j·N1 + a, l·N2 + b] by the defining formula, one entry at a time (numpy, no pdgp code)."""
    n = kern.n_joints
    p = np.asarray(params).reshape(kern.n_groups, n)
    sv2, sc2 = np.exp(2 * p[0]), np.exp(2 * p[1])
    vs = np.sqrt(VS_FLOOR**2 + np.exp(2 * p[2]))
    v0 = vs * np.tanh(p[3]) if kern.offset else np.zeros(n)
    N1, N2 = len(X1), len(X2)
    K = np.zeros((n * N1, n * N2))
    for j in range(n):
        for a in range(N1):
            for b in range(N2):
                v, w = X1[a, n + j], X2[b, n + j]
                cv = np.tanh((v + v0[j]) / vs[j]) - np.tanh(v0[j] / vs[j])
                cw = np.tanh((w + v0[j]) / vs[j]) - np.tanh(v0[j] / vs[j])
                K[j * N1 + a, j * N2 + b] = sv2[j] * v * w + sc2[j] * cv * cw
    return K


@pytest.mark.parametrize("offset", [True, False])
def test_gram_matches_definition_is_psd_and_block_diagonal(offset):
    n = 3
    kern = FrictionKernel(n, offset=offset)
    rng = np.random.default_rng(1)
    X1, X2 = rng.normal(size=(6, 3 * n)), rng.normal(size=(4, 3 * n))
    params = random_params(kern, 2)
    np.testing.assert_allclose(kern.gram(params, X1, X2), reference_gram(kern, params, X1, X2), rtol=1e-12, atol=1e-14)
    K = np.asarray(kern.gram(params, X1))
    np.testing.assert_allclose(K, reference_gram(kern, params, X1, X1), rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(K, K.T)
    assert np.linalg.eigvalsh(K).min() > -1e-12 * np.abs(K).max()
    for j in range(n):  # cov(f_j, f_l) = 0 exactly for j ≠ l
        for l in range(n):
            if j != l:
                assert not np.any(K[j * 6:(j + 1) * 6, l * 6:(l + 1) * 6])
    np.testing.assert_allclose(kern.prior_diag(params, X1), np.diag(K).reshape(n, 6).T, rtol=1e-12)
    # only q̇ matters: changing q and q̈ leaves the Gram unchanged
    X1b = X1.copy()
    X1b[:, :n], X1b[:, 2 * n:] = rng.normal(size=(6, n)), rng.normal(size=(6, n))
    np.testing.assert_array_equal(kern.gram(params, X1b), K)
    assert len(kern.param_names()) == kern.n_params == (4 if offset else 3) * n


def test_coulomb_feature_is_the_gaz_friction_model_and_unpack_inverts_pack():
    # Gaz et al. (RA-L 2019), Panda joint 2: φ1/(1+e^{−φ2(v+φ3)}) − φ1/(1+e^{−φ2 φ3}) = (φ1/2) φ_c(v; 2/φ2, φ3)
    phi1, phi2, phi3 = 0.87224, 9.0657, 0.025882
    v = np.linspace(-2, 2, 41)
    gaz = phi1 / (1 + np.exp(-phi2 * (v + phi3))) - phi1 / (1 + np.exp(-phi2 * phi3))
    np.testing.assert_allclose(0.5 * phi1 * coulomb_feature(v, 2 / phi2, phi3), gaz, rtol=1e-12, atol=1e-15)
    kern = FrictionKernel(2)
    w = kern.unpack(kern.pack([0.2, 0.3], [0.5, 0.1], [0.05, 0.4], [0.01, -0.2]))
    np.testing.assert_allclose(np.stack(w), [[0.2, 0.3], [0.5, 0.1], [0.05, 0.4], [0.01, -0.2]], rtol=1e-12)
    assert FrictionKernel.contributes_to_inertia is False
    assert np.all(np.asarray(kern.unpack(np.full(kern.n_params, -50.0)).v_s) >= VS_FLOOR)
    with pytest.raises(PdgpError):
        kern.pack(0.2, 0.3, VS_FLOOR / 2)
    with pytest.raises(PdgpError):
        FrictionKernel(0)


def test_readouts_agree_maps_predict_and_weight_space():
    n = 2
    kern = FrictionKernel(n)
    rng = np.random.default_rng(3)
    X, Xs = rng.normal(size=(7, 3 * n)), rng.normal(size=(5, 3 * n))
    params, alpha = random_params(kern, 4), rng.normal(size=n * 7)
    f = np.asarray(kern.predict(params, X, alpha, Xs))
    np.testing.assert_allclose(np.asarray(kern.maps(params, Xs, X)) @ alpha, f, rtol=1e-12)
    np.testing.assert_allclose((reference_gram(kern, params, Xs, X) @ alpha).reshape(n, 5).T, f, rtol=1e-12)
    coeffs = kern.coefficients(params, X, alpha)
    np.testing.assert_allclose(friction_torque(coeffs, Xs[:, n:2 * n]), f, rtol=1e-11, atol=1e-14)


def fit_arm(X, tau, kernel, tau_true=None):
    """The estimator on every sample of (X, tau), STEPS L-BFGS steps, no revival."""
    n, m = 2, X.shape[0]
    ds = Dataset(q=X[:, :n], qd=X[:, n:2 * n], qdd=X[:, 2 * n:], tau=tau, tau_true=tau if tau_true is None else tau_true,
                 t=np.arange(m) * 0.01, traj=np.zeros(m, dtype=np.int64))
    return GPInverseDynamics(kernel, n_steps=STEPS, progress=False).fit(ds, subset="all", revive=False)


def split_theta(model):
    """(θ_LIP, θ_friction, log σ) of a fitted LIP + friction estimator."""
    n = model.n_joints
    theta_l, (theta_f,) = model.kernel_.split(np.asarray(model.params_[:-n]))
    return np.asarray(theta_l), np.asarray(theta_f), np.asarray(model.params_[-n:])


def states(X):
    return X[:, :2], X[:, 2:4], X[:, 4:]


@pytest.fixture(scope="module")
def frictional_fit():
    X, _, _, tau = arm_data(M_TRAIN, seed=0)
    return fit_arm(X, tau, LIPKernel(2) + FrictionKernel(2))


@pytest.fixture(scope="module")
def frictionless_fits():
    X, rb, _, tau = arm_data(M_TRAIN, seed=0, friction=False)
    joint = fit_arm(X, tau, LIPKernel(2) + FrictionKernel(2))
    lip = fit_arm(X, tau, "lip", tau_true=rb)
    return joint, lip


def test_lip_plus_friction_recovers_rigid_body_and_friction_separately(frictional_fit):
    model = frictional_fit
    Xt, rb, f, _ = arm_data(200, seed=1)
    tau, tau_f = model.predict(*states(Xt)), model.friction(Xt[:, 2:4])
    theta_l, _, _ = split_theta(model)
    # the Lagrangian part K_LIP(Xt, X) α, from the base kernel alone: τ̂ = τ̂_L + f̂
    tau_l = (np.asarray(operators.torque_gram(model.kernel_.base, jnp.asarray(theta_l), jnp.asarray(Xt),
                                              jnp.asarray(model.X_train_))) @ model.alpha_).reshape(2, -1).T
    np.testing.assert_allclose(tau, tau_l + tau_f, rtol=1e-9, atol=1e-10)
    # held-out states: each part to 0.01 % nMSE and 2 % of its own largest value
    assert np.all(nmse(tau_l, rb) < 1e-2), nmse(tau_l, rb)
    assert np.all(nmse(tau_f, f) < 1e-2), nmse(tau_f, f)
    assert np.all(np.abs(tau_l - rb).max(axis=0) < 0.02 * np.abs(rb).max(axis=0))
    assert np.all(np.abs(tau_f - f).max(axis=0) < 0.02 * np.abs(f).max(axis=0))
    # the weight-space read-out is the same function, and the coefficients are the arm's
    c = model.friction_coefficients()
    np.testing.assert_allclose(friction_torque(c, Xt[:, 2:4]), tau_f, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c.beta_v, BV, rtol=0.05)
    np.testing.assert_allclose(c.beta_c, BC, rtol=0.05)
    np.testing.assert_allclose(c.v_s, VS, rtol=0.1)
    assert model.nll_trace_[-1] < model.nll_trace_[0]


def test_friction_adds_nothing_to_inertia(frictional_fit):
    model = frictional_fit
    n, P = 2, model.alpha_.size
    theta_l, _, _ = split_theta(model)
    q = sample_states(6, seed=5)[0]
    A = model.inertia_maps(q)  # (Q, n, n, P): the LIP part's maps
    A_lip = np.asarray(operators.inertia_maps(model.kernel_.base, jnp.asarray(theta_l), jnp.asarray(q),
                                              jnp.asarray(model.X_train_)))
    np.testing.assert_allclose(A, A_lip, rtol=1e-12, atol=1e-14 * np.abs(A_lip).max())  # compiled vs not: round-off
    np.testing.assert_array_equal(A, np.swapaxes(A, 1, 2))
    rng = np.random.default_rng(6)
    a1, a2 = rng.normal(size=P), rng.normal(size=P)
    np.testing.assert_allclose(A @ (a1 + a2), A @ a1 + A @ a2, rtol=1e-10, atol=1e-10 * np.abs(A @ a1).max())
    # M̂ by inspection of the FULL model's torque (friction included) equals the maps' M̂:
    # τ̂(q, 0, e_j) − τ̂(q, 0, 0) — friction depends on q̇ alone and cancels
    Xi = np.asarray(operators.inspection_inputs(jnp.asarray(q)))
    tau = model.predict(*states(Xi)).reshape(6, n + 1, n)
    M_inspect = np.swapaxes(tau[:, :n] - tau[:, n:], 1, 2)
    M_maps = A @ model.alpha_
    np.testing.assert_allclose(M_inspect, M_maps, atol=1e-9 * np.abs(M_maps).max())
    np.testing.assert_allclose(M_maps, TwoLinkArm().inertia(q), atol=1e-2 * np.abs(TwoLinkArm().inertia(q)).max())


def test_on_frictionless_data_the_likelihood_switches_friction_off(frictionless_fits):
    joint, lip = frictionless_fits
    Xt, rb, _, _ = arm_data(200, seed=1, friction=False)
    tau, tau_f = joint.predict(*states(Xt)), joint.friction(Xt[:, 2:4])
    # the friction prior carries under 1 % of the noise variance and its read-out is tiny
    _, theta_f, log_noise = split_theta(joint)
    prior = np.asarray(joint.kernel_.terms[0].prior_diag(theta_f, joint.X_train_))
    ratio = prior.mean(axis=0) / np.exp(2.0 * log_noise)
    assert np.all(ratio < 1e-2), ratio
    assert np.all(np.abs(tau_f).max(axis=0) < 0.01 * np.abs(rb).max(axis=0))
    # at no cost in accuracy against LIP alone (same data, same steps)
    err_joint = nmse(tau, rb)
    err_lip = nmse(lip.predict(*states(Xt)), rb)
    assert np.all(err_joint < 1e-2) and np.all(err_lip < 1e-2), (err_joint, err_lip)
    assert np.all(err_joint < 1.5 * err_lip + 1e-4), (err_joint, err_lip)


def test_bad_input_raises():
    X, _, _, tau = arm_data(5, seed=0)
    with pytest.raises(PdgpError):
        LIPKernel(2) + FrictionKernel(3)
    with pytest.raises(PdgpError):
        FrictionKernel(2).gram(np.zeros(8), X[:, :5])
