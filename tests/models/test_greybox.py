"""The grey-box model (pdgp.models.greybox.estimator): against the simulator's own M, c, g (PyBullet, an engine
independent of the Pinocchio regressor the model is built on), the evidence against a dense
Gaussian density, the pseudo-inertia LMIs at the constrained estimate and the repair of an
inconsistent prior, friction, persistence, and the read-out surface pdgp.experiments.control and
pdgp.experiments.evaluation use."""

import numpy as np
import pytest
import scipy.stats

import pdgp
from pdgp.data.dataset import Dataset
from pdgp.errors import PdgpError
from pdgp.experiments.control import ControlConfig, model_friction, run_feedback_linearisation
from pdgp.experiments.evaluation import evaluate
from pdgp.models.greybox.cones import scaled_pseudo_inertia
from pdgp.models.greybox.estimator import GreyBoxInverseDynamics, load_greybox
from pdgp.models.greybox.parametric import log_evidence, parameter_scales
from pdgp.models.greybox.residual import ResidualRBF, residual_predict
from pdgp.physics.rigid_body import perturb_urdf, pseudo_inertia
from pdgp.physics.robot import robot_urdf_path

NOISE = 0.01


@pytest.fixture(scope="module")
def robot():
    return pdgp.load_robot("panda")


def _dataset(robot, n, seed, friction=None):
    """Random states in the robot's limits, torques from PyBullet's inverse dynamics (+ friction) + noise."""
    rng = np.random.default_rng(seed)
    q = robot.random_configurations(n, rng)
    qd = rng.uniform(-0.6, 0.6, (n, 7)) * robot.velocity_limit
    qdd = rng.uniform(-0.6, 0.6, (n, 7)) * robot.acceleration_limit
    tau_true = robot.inverse_dynamics(q, qd, qdd)
    if friction is not None:
        tau_true = tau_true + friction(qd)
    tau = tau_true + NOISE * rng.standard_normal(tau_true.shape)
    return Dataset(q=q, qd=qd, qdd=qdd, tau=tau, tau_true=tau_true, t=np.arange(n) / 100.0,
                   traj=np.zeros(n, dtype=np.int64))


@pytest.fixture(scope="module")
def wrong_urdf(tmp_path_factory):
    path = tmp_path_factory.mktemp("gb") / "panda-wrong.urdf"
    perturb_urdf(robot_urdf_path("panda"), 0, path)
    return path


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_true_prior_with_a_tight_width_reproduces_the_simulator(robot):
    data = _dataset(robot, 40, 0)
    gb = GreyBoxInverseDynamics("panda", prior_width=1e-3, residual_steps=20).fit(data, subset="all")
    test = _dataset(robot, 20, 1)
    M, c, g = gb.dynamics(test.q, test.qd)
    assert _rel(M, robot.mass_matrix(test.q)) < 1e-3
    assert _rel(c, robot.coriolis(test.q, test.qd)) < 2e-3
    assert _rel(g, robot.gravity(test.q)) < 1e-3
    assert _rel(gb.predict(test.q, test.qd, test.qdd), test.tau_true) < 1e-3
    # predict is exactly M̂ q̈ + ĉ + ĝ + f̂ + r̂_v (the controller's torque, residual fed forward)
    np.testing.assert_allclose(gb.predict(test.q, test.qd, test.qdd),
                               np.einsum("qij,qj->qi", M, test.qdd) + c + g + gb.friction(test.qd)
                               + gb.residual_torque(test.q, test.qd), atol=1e-9)
    # a consistent prior and data that agree: the LMIs are inactive, constrained = unconstrained
    np.testing.assert_allclose(gb.pi_, gb.pi_unconstrained_, rtol=1e-5, atol=1e-7)


def test_perturbed_prior_moves_towards_the_truth_as_data_grow(robot, wrong_urdf):
    held_out = robot.random_configurations(30, np.random.default_rng(7))
    M_true = robot.mass_matrix(held_out)
    errors = {}
    for n in (50, 500):
        gb = GreyBoxInverseDynamics(wrong_urdf, residual="none").fit(_dataset(robot, n, 2), subset="all")
        errors[n] = _rel(gb.inertia(held_out), M_true)
        if n == 50:
            from pdgp.physics.rigid_body import RigidBodyModel

            nominal = _rel(RigidBodyModel(wrong_urdf).mass_matrix(held_out), M_true)
    assert errors[500] < 0.5 * errors[50] < 0.5 * nominal
    assert errors[500] < 0.01


def test_pseudo_inertia_lmis_hold_and_verify_says_so(robot, wrong_urdf):
    gb = GreyBoxInverseDynamics(wrong_urdf, residual="none").fit(_dataset(robot, 60, 3), subset="all")
    lam = np.linalg.eigvalsh(pseudo_inertia(gb.pi_.reshape(7, 10)))[:, 0]
    assert lam.min() > 0
    info = gb.fit_info_
    scaled = scaled_pseudo_inertia(gb.pi_, np.array(info["link_mass_scale"]), np.array(info["link_length_scale"]))
    assert np.linalg.eigvalsh(scaled)[:, 0].min() >= info["pseudo_inertia_margin"] * (1 - 1e-6) > 0
    report = gb.verify(probe=200)
    assert report["inertia_pd_by_construction"] is True and report["residual_kinetic_part"] is False
    assert report["probe_nonpositive"] == 0 and report["probe_min_eig"] > 0
    assert report["solver_status"] in ("Solved", "AlmostSolved")
    assert np.isclose(report["min_pseudo_inertia_eig"], lam.min())


def test_an_inconsistent_prior_is_repaired(robot, tmp_path):
    """π₀: the true Panda with link 3's inertia breaking the triangle inequality (I_xx > I_yy + I_zz)
    and link 5's mass negative."""
    from pdgp.physics.rigid_body import rigid_body_model

    pi0 = rigid_body_model("panda").nominal_parameters().reshape(7, 10).copy()
    pi0[2, 4] = 5.0 * (pi0[2, 6] + pi0[2, 9])
    pi0[4, 0] = -pi0[4, 0]
    gb = GreyBoxInverseDynamics("panda", nominal_parameters=pi0.reshape(-1), prior_width=0.05,
                                residual="none").fit(_dataset(robot, 40, 4), subset="all")
    J0 = np.linalg.eigvalsh(pseudo_inertia(gb.pi_nominal_.reshape(7, 10)))[:, 0]
    Ju = np.linalg.eigvalsh(pseudo_inertia(gb.pi_unconstrained_.reshape(7, 10)))[:, 0]
    J = np.linalg.eigvalsh(gb.pseudo_inertias())[:, 0]
    assert J0[2] < 0 and J0[4] < 0  # the prior is not physical ...
    assert Ju.min() < 0  # ... nor is the unconstrained MAP
    assert J.min() > 0  # the constrained one is
    assert gb.verify(probe=100)["inertia_pd_by_construction"]
    q = robot.random_configurations(50, np.random.default_rng(5))
    assert np.linalg.eigvalsh(gb.inertia(q))[:, 0].min() > 0


def test_log_evidence_is_the_gaussian_density():
    rng = np.random.default_rng(0)
    n, m, p = 3, 6, 4
    A = rng.normal(size=(n, m, p))
    theta0 = rng.normal(size=p)
    y = rng.normal(size=(n, m))
    s = rng.uniform(0.5, 2.0, p)
    sigma = rng.uniform(0.1, 0.5, n)
    r = y - A @ theta0
    G = np.einsum("jma,jmb->jab", A, A)
    c = np.einsum("jma,jm->ja", A, r)
    rr = np.einsum("jm,jm->j", r, r)
    Af = A.reshape(n * m, p)
    cov = Af @ np.diag(s**2) @ Af.T + np.diag(np.repeat(sigma**2, m))
    dense = scipy.stats.multivariate_normal(Af @ theta0, cov).logpdf(y.reshape(-1))
    assert np.isclose(log_evidence(G, c, rr, m, s, sigma), dense, rtol=1e-10)


def test_parameter_scales_handle_zero_and_negative_nominal_entries():
    pi0 = np.zeros(20)
    pi0[[0, 4, 6, 9]] = [2.0, 0.02, 0.02, 0.02]  # link 1: 2 kg, zero first moments
    pi0[10] = -1.0  # link 2: an inconsistent, negative mass
    s = parameter_scales(pi0)
    assert np.all(s > 0)
    ell = np.sqrt(0.5 * 0.06 / 2.0)
    np.testing.assert_allclose(s[:10], [2.0] + [2.0 * ell] * 3 + [2.0 * ell**2] * 6)
    np.testing.assert_allclose(s[10:], s[:10])  # the inconsistent link borrows the others' scales


def test_friction_features_are_identified_and_nonnegative(robot):
    fv, fc, vs = np.linspace(0.05, 0.2, 7), np.linspace(0.3, 0.6, 7), 0.05
    from pdgp.physics.friction import viscous_coulomb_friction

    data = _dataset(robot, 60, 6, friction=lambda qd: viscous_coulomb_friction(qd, fv, fc, vs))
    gb = GreyBoxInverseDynamics("panda", friction_features=True, prior_width=1e-3, coulomb_velocity=vs,
                                residual="none").fit(data, subset="all")
    assert np.all(gb.phi_ >= -1e-9)
    np.testing.assert_allclose(gb.phi_[:7], fv, atol=0.02)
    np.testing.assert_allclose(gb.phi_[7:], fc, atol=0.02)
    qd = np.random.default_rng(0).uniform(-1, 1, (10, 7))
    np.testing.assert_allclose(gb.friction(qd), viscous_coulomb_friction(qd, fv, fc, vs), atol=0.05)
    assert model_friction(gb) is not None


def test_save_load_round_trip_and_the_model_surface(robot, wrong_urdf, tmp_path):
    data = _dataset(robot, 30, 8)
    gb = GreyBoxInverseDynamics(wrong_urdf, residual_steps=10).fit(data, subset=25)
    assert gb.fit_info_["n_samples"] == 25 and gb.n_joints == 7
    path = tmp_path / "gb.npz"
    gb.save(path)
    back = load_greybox(path)
    test = _dataset(robot, 5, 9)
    np.testing.assert_array_equal(back.predict(test.q, test.qd, test.qdd), gb.predict(test.q, test.qd, test.qdd))
    for a, b in zip(back.dynamics(test.q, test.qd), gb.dynamics(test.q, test.qd)):
        np.testing.assert_array_equal(a, b)
    back.save(tmp_path / "again.npz")  # a loaded model saves again (the URDF travels in the file)
    # single states give unbatched shapes
    M, c, g = gb.dynamics(test.q[0], test.qd[0])
    assert M.shape == (7, 7) and c.shape == g.shape == (7,) and gb.predict(test.q[0], test.qd[0], test.qdd[0]).shape == (7,)
    # the separate read-outs are the same as dynamics() (a setting named `gravity` once hid gravity(q))
    np.testing.assert_array_equal(gb.gravity(test.q[0]), g)
    np.testing.assert_array_equal(gb.inertia(test.q[0]), M)
    np.testing.assert_array_equal(gb.coriolis(test.q[0], test.qd[0]), c)
    # pdgp.experiments.evaluation and pdgp.experiments.control take it unchanged
    result = evaluate(gb, test)
    assert result["min_eig"]["fraction_nonpositive"] == 0.0 and len(result["nmse_percent"]) == 7
    from pdgp.constraints import verify_model

    assert verify_model(gb, probe=50)["probe_nonpositive"] == 0
    ref = Dataset(q=np.repeat(test.q[:1], 20, 0), qd=np.zeros((20, 7)), qdd=np.zeros((20, 7)), tau=np.zeros((20, 7)),
                  tau_true=np.zeros((20, 7)), t=np.arange(20) / 100.0, traj=np.zeros(20, dtype=np.int64))
    runs = run_feedback_linearisation(gb.dynamics, robot, [ref], ControlConfig.from_bandwidth(), progress=False,
                                      friction=model_friction(gb))
    assert runs[0].succeeded and runs[0].abs_error_max < 0.01
    assert set(gb.get_params()) >= {"prior", "friction_features", "prior_width", "residual", "seed"}


def test_bad_input_raises_pdgp_error(robot, tmp_path):
    data = _dataset(robot, 10, 10)
    with pytest.raises(PdgpError, match="not fitted"):
        GreyBoxInverseDynamics("panda").predict(data.q, data.qd, data.qdd)
    for kwargs, match in (({"prior_width": -1.0}, "prior_width"), ({"residual": "lipp"}, "residual"),
                          ({"friction_features": "yes"}, "friction_features"), ({"noise_std": 0.0}, "noise_std"),
                          ({"pseudo_inertia_margin": np.nan}, "margin"), ({"residual_steps": -2}, "residual_steps")):
        with pytest.raises(PdgpError, match=match):
            GreyBoxInverseDynamics("panda", **kwargs).fit(data)
    with pytest.raises(PdgpError, match="prior"):
        GreyBoxInverseDynamics("no-such-robot").fit(data)
    with pytest.raises(PdgpError, match="does not exist"):
        GreyBoxInverseDynamics(tmp_path / "missing.urdf").fit(data)
    bad = Dataset(**{**{k: getattr(data, k) for k in ("q", "qd", "qdd", "tau_true", "t", "traj")},
                     "tau": np.where(np.arange(7) == 3, np.nan, data.tau)})
    with pytest.raises(PdgpError, match="NaN"):
        GreyBoxInverseDynamics("panda", residual="none").fit(bad)
    with pytest.raises(PdgpError, match="shape"):
        GreyBoxInverseDynamics("panda").fit(Dataset(q=data.q[:, :6], qd=data.qd[:, :6], qdd=data.qdd[:, :6],
                                                    tau=data.tau[:, :6], tau_true=data.tau_true[:, :6], t=data.t,
                                                    traj=data.traj))
    with pytest.raises(PdgpError, match="subset"):
        GreyBoxInverseDynamics("panda").fit(data, subset=0)
    gb = GreyBoxInverseDynamics("panda", residual="none").fit(data, subset="all")
    with pytest.raises(PdgpError, match="shape"):
        gb.inertia(np.zeros((2, 6)))
    with pytest.raises(PdgpError, match="same number of rows"):
        gb.dynamics(np.zeros((2, 7)), np.zeros((3, 7)))
    with pytest.raises(PdgpError, match="NaN"):
        gb.friction(np.full(7, np.nan))
    not_a_model = tmp_path / "x.npz"
    np.savez(not_a_model, a=np.zeros(3))
    with pytest.raises(PdgpError, match="not a pdgp model"):
        load_greybox(not_a_model)
    gb.save(tmp_path / "gb.npz")
    with np.load(tmp_path / "gb.npz") as z:
        arrays = {k: np.array(z[k]) for k in z.files}
    arrays["pi"] = arrays["pi"] + 1.0
    np.savez(tmp_path / "tampered.npz", **arrays)
    with pytest.raises(PdgpError, match="checksum"):
        load_greybox(tmp_path / "tampered.npz")


def test_cli_fit_physics_rigid_body(robot, wrong_urdf, tmp_path, capsys):
    from pdgp import cli
    from pdgp.data.dataset import save_dataset

    data_path, out = tmp_path / "train.npz", tmp_path / "gb.npz"
    data = _dataset(robot, 30, 11)
    save_dataset(data_path, data)
    assert cli.main(["fit", "--data", str(data_path), "--physics", "rigid-body", "--urdf", str(wrong_urdf),
                     "--subset", "all", "--out", str(out)]) == 0
    assert "positive definite by construction: True" in capsys.readouterr().out
    gb = load_greybox(out)
    direct = GreyBoxInverseDynamics(wrong_urdf).fit(data, subset="all")
    np.testing.assert_allclose(gb.predict(data.q, data.qd, data.qdd), direct.predict(data.q, data.qd, data.qdd),
                               rtol=1e-12, atol=1e-12)
    assert cli.main(["fit", "--data", str(data_path), "--physics", "rigid-body", "--constraints", "train",
                     "--out", str(tmp_path / "x.npz")]) == 2
    assert "by construction" in capsys.readouterr().err


def test_the_batched_residual_is_the_defining_formula():
    """ResidualRBF (the models' code path: one matrix product for every joint, the squared distance
    expanded) equals residual_predict (the per-joint difference tensor) to round-off, at random
    states, at the training inputs themselves (exponent 0, where the expansion is clipped) and far
    outside them (every exponential underflows), for q̇ given and q̇ = 0."""
    rng = np.random.default_rng(3)
    n, m = 3, 40
    d = 2 * n
    X_train = rng.normal(size=(m, d)) * rng.uniform(0.5, 2.0, d) + rng.normal(size=d)
    z_mean, z_scale = X_train.mean(axis=0), X_train.std(axis=0)
    Z_train = (X_train - z_mean) / z_scale
    params = np.column_stack([rng.normal(scale=0.5, size=(n, d)), rng.normal(size=n), rng.normal(size=n)])
    alpha = rng.normal(size=(n, m))
    rbf = ResidualRBF(params, alpha, Z_train, z_mean, z_scale)

    def reference(X):
        return residual_predict(params, alpha, Z_train, (X - z_mean) / z_scale)

    for X in (rng.normal(size=(50, d)) * 2.0, X_train[:7], 1e3 * rng.normal(size=(3, d))):
        want = reference(X)
        got = rbf(X[:, :n], X[:, n:])
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(want).max())))
        static = np.concatenate([X[:, :n], np.zeros_like(X[:, n:])], axis=1)
        np.testing.assert_allclose(rbf(X[:, :n]), reference(static), rtol=1e-12,
                                   atol=1e-12 * max(1.0, float(np.abs(want).max())))
    assert np.all(rbf(1e3 * np.ones((1, n)), 1e3 * np.ones((1, n))) == 0.0)  # underflow, not inf or NaN


def test_dynamics_is_pinocchio_rnea_plus_the_residual_at_one_state_and_in_a_batch(robot, wrong_urdf):
    """dynamics() (CRBA, generalised gravity and non-linear effects, the batched residual; a lean
    path for one state) is the textbook split of RNEA: g = RNEA(q, 0, 0) + r̂(q, 0),
    c = RNEA(q, q̇, 0) − RNEA(q, 0, 0), M symmetric; one state equals its row of a batch, and the
    read-outs agree with it."""
    import pinocchio as pin

    data = _dataset(robot, 30, 11)
    gb = GreyBoxInverseDynamics(wrong_urdf, residual_steps=10).fit(data, subset=25)
    test = _dataset(robot, 6, 12)
    M, c, g = gb.dynamics(test.q, test.qd)
    zero = np.zeros(7)
    Z = np.concatenate([test.q, np.zeros_like(test.qd)], axis=1)
    r0 = residual_predict(gb.residual_params_, gb.residual_alpha_, gb.residual_Z_, (Z - gb.z_mean_) / gb.z_scale_)
    for k in range(len(test.q)):
        g_ref = np.array(pin.rnea(gb._pin, gb._pin_data, test.q[k], zero, zero))
        c_ref = np.array(pin.rnea(gb._pin, gb._pin_data, test.q[k], test.qd[k], zero)) - g_ref
        np.testing.assert_allclose(g[k], g_ref + r0[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c[k], c_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(M[k], M[k].T)
        for a, b in zip(gb.dynamics(test.q[k], test.qd[k]), (M[k], c[k], g[k])):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(M, gb._rb.mass_matrix(test.q, gb.pi_), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(gb.gravity(test.q), g, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(gb.inertia(test.q[0]), M[0], rtol=1e-13, atol=1e-13)
    tau = gb.predict(test.q, test.qd, test.qdd)
    np.testing.assert_allclose(
        tau, np.einsum("qij,qj->qi", M, test.qdd) + c + g + gb.friction(test.qd) + gb.residual_torque(test.q, test.qd),
        rtol=1e-10, atol=1e-10)
    # the one-state fast check still rejects a non-finite state and takes other dtypes and huge values
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(PdgpError, match="NaN"):
            gb.dynamics(np.where(np.arange(7) == 2, bad, test.q[0]), test.qd[0])
        with pytest.raises(PdgpError, match="NaN"):
            gb.dynamics(test.q[0], np.where(np.arange(7) == 6, bad, test.qd[0]))
    gb.dynamics(test.q[0].astype(np.float32), test.qd[0].tolist())
    assert np.all(np.isfinite(gb.inertia(np.full(7, 1e200))))
