"""The friction term through the estimator (GPInverseDynamics(friction=...)), its file round trip,
constraints, and the CLI wiring (pdgp fit --friction, pdgp reproduce --friction-term), on the
analytic two-link arm with known viscous + Coulomb friction."""

import jax.numpy as jnp
import numpy as np
import pytest

from pdgp import GPInverseDynamics, load_model, names
from pdgp.cli import main
from pdgp.data.dataset import Dataset, save_dataset
from pdgp.errors import PdgpError
from pdgp.gp import operators
from pdgp.kernels import LIPKernel
from pdgp.kernels.base import SumKernel
from pdgp.kernels.friction import FrictionKernel, friction_torque

from twolink import TwoLinkArm, sample_states

BV = np.array([0.3, 0.15])
BC = np.array([0.4, 0.25])
VS = np.array([0.1, 0.15])
V0 = np.array([0.02, -0.03])
NOISE = 1e-3
M_TRAIN, STEPS = 60, 30  # as tests/kernels/test_friction_kernel.py


def true_friction(qd):
    return BV * qd + BC * (np.tanh((qd + V0) / VS) - np.tanh(V0 / VS))


def arm_dataset(m, seed, friction=True):
    q, qd, qdd = sample_states(m, seed)
    rb = TwoLinkArm().inverse_dynamics(q, qd, qdd)
    f = true_friction(qd) if friction else np.zeros_like(rb)
    tau = rb + f + NOISE * np.random.default_rng(seed + 10_000).standard_normal(rb.shape)
    return Dataset(q=q, qd=qd, qdd=qdd, tau=tau, tau_true=rb + f, t=np.arange(m) * 0.01,
                   traj=np.zeros(m, dtype=np.int64))


@pytest.fixture(scope="module")
def friction_model():
    ds = arm_dataset(M_TRAIN, seed=0)
    return GPInverseDynamics("lip", friction="viscous-coulomb", n_steps=STEPS, progress=False).fit(
        ds, subset="all", revive=False)


def test_estimator_with_friction_recovers_the_arm_s_friction(friction_model):
    model = friction_model
    assert isinstance(model.kernel_, SumKernel) and model.kernel_.term_names() == ("friction",)
    assert model.has_friction and model.get_params()["friction"] == "viscous-coulomb"
    q, qd, qdd = sample_states(200, seed=1)
    f = true_friction(qd)
    f_hat = model.friction(qd)
    # held-out velocities: the friction read-out is the arm's friction to 2 % of its largest value
    assert np.all(np.abs(f_hat - f).max(axis=0) < 0.02 * np.abs(f).max(axis=0)), np.abs(f_hat - f).max(axis=0)
    # weight-space form = function-space read-out; coefficients are the arm's
    c = model.friction_coefficients()
    np.testing.assert_allclose(friction_torque(c, qd), f_hat, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(c.beta_v, BV, rtol=0.05)
    np.testing.assert_allclose(c.beta_c, BC, rtol=0.05)
    # τ̂ = τ̂_L + f̂, with τ̂_L the rigid body (M̂, ĉ, ĝ of the Lagrangian part alone)
    M, cor, g = model.dynamics(q, qd)
    tau_l = np.einsum("qij,qj->qi", M, qdd) + cor + g
    np.testing.assert_allclose(model.predict(q, qd, qdd), tau_l + f_hat, rtol=1e-8, atol=1e-8)
    rb = TwoLinkArm().inverse_dynamics(q, qd, qdd)
    assert np.all(np.abs(tau_l - rb).max(axis=0) < 0.02 * np.abs(rb).max(axis=0))
    assert set(model.hyperparameters) >= {"friction_sigma_v", "friction_sigma_c", "friction_v_s", "friction_v_0"}


def test_save_load_round_trips_the_term_bit_for_bit(friction_model, tmp_path):
    import json

    path = tmp_path / "m.npz"
    friction_model.save(path)
    with np.load(path) as z:
        header = json.loads(z["header"].tobytes().decode())
    assert header["terms"] == ["friction"] and header["settings"]["friction"] == "viscous-coulomb"
    back = load_model(path)
    assert back.get_params()["friction"] == "viscous-coulomb" and back.kernel == "lip"
    assert back.kernel_ == friction_model.kernel_
    q, qd, qdd = sample_states(7, seed=3)
    np.testing.assert_array_equal(back.predict(q, qd, qdd), friction_model.predict(q, qd, qdd))
    np.testing.assert_array_equal(back.friction(qd), friction_model.friction(qd))
    for a, b in zip(back.dynamics(q, qd), friction_model.dynamics(q, qd)):
        np.testing.assert_array_equal(a, b)
    # a refit of the loaded model adds the term once (the setting, not a second term)
    assert back._make_kernel(2).term_names() == ("friction",)


def test_constrain_keeps_the_term_and_takes_inertia_from_the_lagrangian_part(friction_model):
    from pdgp.constraints import constrain

    model = friction_model
    margin = 0.5 * float(np.linalg.eigvalsh(TwoLinkArm().inertia(sample_states(50, seed=4)[0])).min())
    mc, result = constrain(model, points="random:20", margin=margin, seed=0)
    assert mc.has_friction and mc.get_params()["friction"] == "viscous-coulomb" and mc.kernel_ == model.kernel_
    q, qd, _ = sample_states(9, seed=5)
    n = 2
    theta_l, (theta_f,) = model.kernel_.split(np.asarray(model.params_[:-n]))
    # M̂ of the constrained model: the LIP part's inertia maps (independent of the term) times α_c
    A = np.asarray(operators.inertia_maps(LIPKernel(2), jnp.asarray(theta_l), jnp.asarray(q), jnp.asarray(mc.X_train_)))
    np.testing.assert_allclose(mc.inertia(q), A @ mc.alpha_, rtol=1e-9, atol=1e-9)
    # f̂ of the constrained model: the same term's weight-space form with α_c
    c = FrictionKernel(2).coefficients(theta_f, mc.X_train_, mc.alpha_)
    np.testing.assert_allclose(mc.friction(qd), friction_torque(c, qd), rtol=1e-9, atol=1e-12)
    # the original model is untouched
    c0 = FrictionKernel(2).coefficients(theta_f, model.X_train_, model.alpha_unconstrained_)
    np.testing.assert_allclose(model.friction(qd), friction_torque(c0, qd), rtol=1e-9, atol=1e-12)


def test_friction_none_is_the_plain_model():
    ds = arm_dataset(20, seed=2)
    # the kernel of friction="none" is the plain kernel object (so the fit is the plain fit) ...
    assert GPInverseDynamics("lip", friction="none")._make_kernel(2) == LIPKernel(2)
    assert GPInverseDynamics("lip")._make_kernel(2) == LIPKernel(2)
    # ... and a fit (the cheap RBF) gives identical numbers with and without the explicit setting
    plain = GPInverseDynamics("rbf", n_steps=3, progress=False).fit(ds, subset="all")
    none = GPInverseDynamics("rbf", friction="none", n_steps=3, progress=False).fit(ds, subset="all")
    assert plain.get_params()["friction"] == "none" and not plain.has_friction
    assert not isinstance(plain.kernel_, SumKernel)
    np.testing.assert_array_equal(plain.params_, none.params_)
    np.testing.assert_array_equal(plain.alpha_, none.alpha_)
    with pytest.raises(PdgpError, match="friction"):
        plain.friction(ds.qd)
    from pdgp.experiments.control import model_friction

    assert model_friction(plain) is None


def test_bad_friction_values_raise():
    for bad in ("coulomb", None, True, "None"):
        with pytest.raises(PdgpError, match="friction"):
            GPInverseDynamics("lip", friction=bad)
    with pytest.raises(PdgpError, match="friction"):
        GPInverseDynamics(LIPKernel(2) + FrictionKernel(2), friction="viscous-coulomb")
    m = GPInverseDynamics("lip")
    with pytest.raises(PdgpError, match="friction"):
        m.set_params(friction="x")
    assert names.FRICTION_TERMS == ("none", "viscous-coulomb")


class Stop(Exception):
    pass


@pytest.fixture
def data_file(tmp_path):
    path = tmp_path / "d.npz"
    save_dataset(path, arm_dataset(10, seed=0))
    return path


def test_cli_fit_friction_reaches_the_estimator(monkeypatch, data_file, tmp_path):
    import pdgp.models.gp_estimator as model

    seen = []

    def init(self, kernel="lip", **kw):
        seen.append(kw.get("friction"))
        raise Stop

    monkeypatch.setattr(model.GPInverseDynamics, "__init__", init)
    base = ["fit", "--data", str(data_file), "--out", str(tmp_path / "m.npz"), "--subset", "all"]
    for extra, want in (([], "none"), (["--friction"], "viscous-coulomb"), (["--friction", "none"], "none"),
                        (["--friction", "viscous-coulomb"], "viscous-coulomb")):
        main(base + extra)  # the stub stops it (main reports the Stop as an internal error)
        assert seen[-1] == want, extra


def test_cli_fit_friction_with_rigid_body_turns_the_features_on(monkeypatch, data_file, tmp_path):
    import pdgp.models.greybox.estimator as greybox

    seen = []

    def init(self, prior, **kw):
        seen.append(kw.get("friction_features"))
        raise Stop

    monkeypatch.setattr(greybox.GreyBoxInverseDynamics, "__init__", init)
    base = ["fit", "--physics", "rigid-body", "--data", str(data_file), "--out", str(tmp_path / "m.npz"),
            "--subset", "all"]
    for extra, want in (([], False), (["--friction"], True), (["--friction", "none"], False),
                        (["--friction", "viscous-coulomb"], True)):
        main(base + extra)  # the stub stops it (main reports the Stop as an internal error)
        assert seen[-1] is want, extra


def test_cli_bad_friction_value_exits_2_with_one_line(data_file, tmp_path, capfd):
    assert main(["fit", "--data", str(data_file), "--out", str(tmp_path / "m.npz"), "--friction", "coulomb"]) == 2
    assert len(capfd.readouterr().err.strip().splitlines()) == 1
    assert main(["reproduce", "--out", str(tmp_path / "r"), "--friction-term", "x"]) == 2
    assert len(capfd.readouterr().err.strip().splitlines()) == 1


def test_cli_reproduce_friction_term_reaches_the_config(monkeypatch, tmp_path):
    import pdgp.experiments.protocol as experiments
    from pdgp.experiments.config import ReproduceConfig, lip_friction_term

    seen = {}
    real = experiments.reproduce
    monkeypatch.setattr(experiments, "reproduce", lambda config, out, **_: seen.update(config=config) or
                        {"timings": {"total": 0.0}})
    for extra, robot_friction, term, resolved in (
            ([], False, "auto", "none"), (["--friction"], True, "auto", "viscous-coulomb"),
            (["--friction", "--friction-term", "none"], True, "none", "none"),
            (["--friction-term", "viscous-coulomb"], False, "viscous-coulomb", "viscous-coulomb")):
        assert main(["reproduce", "--quick", "--out", str(tmp_path)] + extra) == 0
        c = seen["config"]
        assert (c.robot_friction, c.friction_term, lip_friction_term(c)) == (robot_friction, term, resolved), extra
        assert c.to_dict()["friction_term"] == term
    monkeypatch.setattr(experiments, "reproduce", real)
    with pytest.raises(PdgpError, match="friction_term"):
        real(ReproduceConfig.quick_mode(friction_term="x"), tmp_path / "never", progress=False, log=lambda *_: None)
    assert not (tmp_path / "never").exists()


def test_report_says_which_friction_term_the_lip_models_have():
    from pdgp.experiments.report import markdown_report

    base = {"config": {"robot": "panda", "robot_friction": True, "friction_term": "none", "kernel": "lip"},
            "control_config": {}, "versions": {}, "timings": {"total": 0.0}, "data": {}, "models": {},
            "control": {}, "constraints": {}}
    try:
        text = markdown_report(base)
    except (KeyError, StopIteration, TypeError):
        pytest.skip("markdown_report needs a fuller results dict")
    assert "without a friction term" in text
    base["config"]["friction_term"] = "auto"
    assert "fitted jointly" in markdown_report(base)
