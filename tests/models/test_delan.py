"""Deep Lagrangian Networks (pdgp.models.delan.estimator, issue 37) on the analytic two-link arm: positive definite
M̂, accuracy, energy balance of ĉ, the Euler–Lagrange route against M̂q̈ + ĉ + ĝ, file round trip,
determinism, bad input. Small networks and few epochs, and few distinct shapes: compilation, not
arithmetic, is most of the cost (every fit has N_DATA samples, every read-out N_STATES states, so
the compiled programs are shared)."""

import json
from dataclasses import replace

import numpy as np
import pytest

import pdgp
from pdgp.cli import main
from pdgp.data.dataset import Dataset, save_dataset
from pdgp.errors import PdgpError
from pdgp.experiments.evaluation import energy_balance, nmse_percent
from pdgp.models.delan.estimator import DeLaN

from twolink import TwoLinkArm, make_dataset, sample_states

#: the fixture's settings: DeLaN's network and batch size (so `pdgp fit --model delan` on the
#: same data runs the same compiled epoch), a learning rate above the paper's (the arm's 360
#: training samples are one mini-batch: an epoch is one Adam step), 300 epochs: ~7 s of compilation
#: and ~5 s of training on a loaded 2-core CPU
SMALL = dict(learning_rate=3e-3, max_epochs=300, patience=300)
N_DATA = 400
N_STATES = 300


@pytest.fixture(scope="module")
def arm():
    return TwoLinkArm()


@pytest.fixture(scope="module")
def fitted():
    return DeLaN(seed=0, **SMALL).fit(make_dataset(N_DATA, seed=0))


@pytest.fixture(scope="module")
def states():
    # inside the training box (sample_states' defaults), drawn with another seed than the data
    return sample_states(N_STATES, seed=7)


def test_inertia_is_positive_definite_at_every_sampled_state(fitted):
    q = np.random.default_rng(3).uniform(-4.0, 4.0, (N_STATES, 2))  # twice the training range: by construction
    M = fitted.inertia(q)
    assert np.array_equal(M, np.swapaxes(M, 1, 2))
    lam = np.linalg.eigvalsh(M)[:, 0]
    # M̂ = D L Lᵀ D + εI: λ_min ≥ ε, up to eigvalsh's round-off (~1e-16 · ‖M̂‖ ≈ 1e-16 here)
    assert lam.min() >= fitted.diagonal_shift * (1 - 1e-9)
    check = fitted.verify(probe=N_STATES)
    assert check["inertia_pd_by_construction"] and check["probe_nonpositive"] == 0 and check["probe_below_shift"] == 0


def test_torque_error_on_unseen_states_is_small(fitted, arm, states):
    q, qd, qdd = states
    nmse = nmse_percent(arm.inverse_dynamics(q, qd, qdd), fitted.predict(q, qd, qdd))
    # measured: 0.90 % and 0.94 % (joints 1, 2; seed 0, 300 epochs; 0.12 % and 0.17 % after 600).
    # The bound, 10 %, leaves a factor ~10: a machine whose BLAS rounds differently takes another
    # path through 300 Adam steps, and a broken torque (a sign, a missing term) gives ~100 %
    assert np.all(nmse < 10.0), nmse


def test_coriolis_conserves_the_models_kinetic_energy(fitted, states):
    q, qd, _ = states
    # pdgp.experiments.evaluation.energy_balance: |q̇ᵀĉ − ½ q̇ᵀṀq̇| relative, Ṁ by a central difference of
    # step 1e-5 (error ~1e-9 relative); measured max 7e-10 (2e-9 after 600 epochs). An ĉ without
    # the −½∂(q̇ᵀHq̇)/∂q term gives ~1
    assert energy_balance(fitted, q, qd)["max"] < 1e-7


def test_euler_lagrange_torque_equals_m_qdd_plus_c_plus_g(fitted, states):
    q, qd, qdd = states
    tau = fitted.predict(q, qd, qdd)  # d/dt ∂ℒ/∂q̇ − ∂ℒ/∂q by autodiff of ℒ alone
    M, c, g = fitted.dynamics(q, qd)  # H, Ḣq̇ − ½∂(q̇ᵀHq̇)/∂q, ∂V/∂q: the other route
    rebuilt = np.einsum("rij,rj->ri", M, qdd) + c + g
    # two orders of float64 operations on torques of ~10 N·m: measured 9e-16 absolute
    assert np.abs(tau - rebuilt).max() <= 1e-12 * max(1.0, np.abs(tau).max())
    assert np.allclose(fitted.gravity(q), g, rtol=0, atol=1e-13)
    assert np.allclose(fitted.coriolis(q, qd), c, rtol=0, atol=1e-13)
    # one state gives unbatched shapes
    M1, c1, g1 = fitted.dynamics(q[0], qd[0])
    assert M1.shape == (2, 2) and c1.shape == g1.shape == (2,) and fitted.predict(q[0], qd[0], qdd[0]).shape == (2,)


def test_save_load_round_trip_is_bit_for_bit(fitted, states, tmp_path):
    q, qd, qdd = states
    fitted.save(tmp_path / "d.npz")
    back = pdgp.load_model(tmp_path / "d.npz")
    assert isinstance(back, DeLaN) and back.get_params() == {**fitted.get_params(), "progress": False}
    assert np.array_equal(back.predict(q, qd, qdd), fitted.predict(q, qd, qdd))
    for a, b in zip(back.dynamics(q, qd), fitted.dynamics(q, qd)):
        assert np.array_equal(a, b)
    assert back.fit_info_ == json.loads(json.dumps(fitted.fit_info_))
    with np.load(tmp_path / "d.npz", allow_pickle=False) as z:  # no object arrays anywhere
        assert all(z[k].dtype != object for k in z.files)


def test_a_modified_file_is_refused(fitted, tmp_path):
    fitted.save(tmp_path / "d.npz")
    with np.load(tmp_path / "d.npz") as z:
        arrays = {k: np.array(z[k]) for k in z.files}
    arrays["param_000"][0, 0] += 1.0
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(PdgpError, match="checksum"):
        pdgp.load_model(tmp_path / "bad.npz")


def test_same_seed_same_numbers_other_seed_other_numbers():
    data = make_dataset(N_DATA, seed=1)
    opts = dict(SMALL, max_epochs=3)
    assert DeLaN(seed=5, **dict(opts, learning_rate=1e-3)).fit(data).val_loss_[-1] != \
        DeLaN(seed=5, **opts).fit(data).val_loss_[-1]  # the rate reaches the compiled epoch (in its state)
    a, b = DeLaN(seed=5, **opts).fit(data), DeLaN(seed=5, **opts).fit(data)
    q, qd, qdd = sample_states(N_STATES, seed=2)
    assert np.array_equal(a.predict(q, qd, qdd), b.predict(q, qd, qdd))
    assert np.array_equal(a.val_loss_, b.val_loss_)
    c = DeLaN(seed=6, **opts).fit(data)
    assert not np.array_equal(a.predict(q, qd, qdd), c.predict(q, qd, qdd))


def test_validation_split_block_holds_out_the_end_of_each_trajectory_random_anywhere():
    from pdgp.models.delan.estimator import validation_split

    traj = np.repeat([0, 1, 2], [10, 20, 5])
    val, tr = validation_split("block", 0.1, traj, np.random.default_rng(0))
    assert sorted(np.concatenate([val, tr]).tolist()) == list(range(35))  # a partition of the samples
    np.testing.assert_array_equal(val, [9, 28, 29, 34])  # ⌈0.1·10⌉, ⌈0.1·20⌉, ⌈0.1·5⌉ last samples
    val_r, tr_r = validation_split("random", 0.1, traj, np.random.default_rng(0))
    order = np.random.default_rng(0).permutation(35)  # the reference split: round(0.1·35) = 4 drawn samples
    np.testing.assert_array_equal(val_r, order[:4])
    np.testing.assert_array_equal(tr_r, order[4:])
    with pytest.raises(PdgpError, match="at least 2 samples"):
        validation_split("block", 0.1, np.array([0, 1, 2]), np.random.default_rng(0))


def test_a_block_validation_fit_records_its_held_out_samples_and_round_trips(tmp_path):
    data = make_dataset(N_DATA, seed=1)
    model = DeLaN(seed=5, **dict(SMALL, max_epochs=2), validation_split="block").fit(data)
    n_val = model.fit_info_["n_validation"]
    np.testing.assert_array_equal(model.validation_index_, np.arange(N_DATA - n_val, N_DATA))
    model.save(tmp_path / "b.npz")
    assert pdgp.load_model(tmp_path / "b.npz").validation_split == "block"


@pytest.mark.parametrize("settings, match", [
    ({"hidden": ()}, "hidden"), ({"hidden": (8, 0)}, "hidden"), ({"activation": "sigmoid"}, "activation"),
    ({"diagonal_shift": 0.0}, "diagonal_shift"), ({"learning_rate": -1.0}, "learning_rate"),
    ({"max_epochs": 0}, "max_epochs"), ({"validation_share": 0.9}, "validation_share"),
    ({"friction": "coulomb"}, "friction"), ({"loss_weighting": "l1"}, "loss_weighting"), ({"seed": -1}, "seed"),
    ({"validation_split": "kfold"}, "validation_split"),
])
def test_bad_settings_raise_a_clear_error(settings, match):
    with pytest.raises(ValueError, match=match):  # PdgpError is a ValueError
        DeLaN(**settings)


def test_friction_term_adds_to_the_torque_only(fitted, states, tmp_path):
    """The friction term beside trained networks (the fixture's, friction coefficients set by hand:
    no second training, whose compilation would double this file's cost)."""
    from pdgp.experiments.control import model_friction
    from pdgp.models.delan.net import init_params

    model = DeLaN(friction="viscous-coulomb", **SMALL)
    for name in ("scales_", "loss_weights_", "q_lower_", "q_upper_", "train_loss_", "val_loss_", "validation_index_",
                 "fit_info_"):
        setattr(model, name, getattr(fitted, name))
    friction = init_params(replace(fitted.arch, friction=True), 0, qd_std=np.ones(2))["friction"]
    model.params_ = {**fitted.params_, "friction": {**friction, "beta_v": np.array([0.3, 0.1]),
                                                     "beta_c": np.array([0.5, 0.2]), "u0": np.array([0.1, -0.2])}}
    model._build()
    q, qd, qdd = states
    assert model.has_friction and model_friction(model) == model.friction
    M, c, g = model.dynamics(q, qd)
    f = model.friction(qd)
    tau = model.predict(q, qd, qdd)
    assert np.abs(tau - (np.einsum("rij,rj->ri", M, qdd) + c + g + f)).max() <= 1e-12 * max(1.0, np.abs(tau).max())
    for a, b in zip((M, c, g), fitted.dynamics(q, qd)):  # M̂, ĉ, ĝ are the networks' alone
        assert np.array_equal(a, b)
    coeffs = model.friction_coefficients()  # the GP term's weight-space form: f̂ = β_v v + β_c φ_c(v)
    from pdgp.kernels.friction import friction_torque

    assert np.allclose(np.asarray(friction_torque(coeffs, qd)), f, rtol=0, atol=1e-14)
    assert np.all(coeffs.v_s > 0) and np.all(np.abs(coeffs.v_0) < coeffs.v_s)
    model.save(tmp_path / "f.npz")
    assert np.array_equal(pdgp.load_model(tmp_path / "f.npz").friction(qd), f)


def test_no_friction_term_no_friction_read_out(fitted, states):
    from pdgp.experiments.control import model_friction

    assert not fitted.has_friction and model_friction(fitted) is None
    with pytest.raises(PdgpError, match="no friction term"):
        fitted.friction(states[1])


def test_bad_data_and_states_raise_a_clear_error(fitted):
    data = make_dataset(20, seed=0)
    bad = Dataset(q=data.q, qd=data.qd, qdd=data.qdd, tau=np.where(np.arange(20)[:, None] == 3, np.nan, data.tau),
                  tau_true=data.tau_true, t=data.t, traj=data.traj)
    with pytest.raises(PdgpError, match="tau contains NaN"):
        DeLaN(**SMALL).fit(bad)
    with pytest.raises(PdgpError, match="not fitted"):
        DeLaN().predict(np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(PdgpError, match="3 joints, the model has 2"):
        fitted.inertia(np.zeros((4, 3)))
    with pytest.raises(PdgpError, match="same number of rows"):
        fitted.dynamics(np.zeros((4, 2)), np.zeros((3, 2)))
    with pytest.raises(PdgpError, match="NaN"):
        fitted.predict([np.nan, 0.0], [0.0, 0.0], [0.0, 0.0])
    with pytest.raises(PdgpError, match="does not exist"):
        pdgp.load_model("/nonexistent/delan.npz")


# -- the command line: fit, evaluate, verify, control take the model; misuse is exit 2, one line --

@pytest.fixture(scope="module")
def cli_files(tmp_path_factory, arm, states):
    d = tmp_path_factory.mktemp("delan_cli")
    save_dataset(d / "data.npz", make_dataset(N_DATA, seed=0))  # the fixture's data: its compiled epoch
    q, qd, qdd = states
    tau = arm.inverse_dynamics(q, qd, qdd)
    save_dataset(d / "test.npz", Dataset(q=q, qd=qd, qdd=qdd, tau=tau, tau_true=tau, t=np.arange(N_STATES) * 0.01,
                                         traj=np.repeat(np.arange(3), N_STATES // 3)))
    return d


def test_cli_fit_evaluate_verify_take_the_model(cli_files, fitted, capsys):
    """`pdgp fit --model delan`, then `evaluate` and `verify` on the file (`pdgp control` flies a
    DeLaN in tests/experiments/test_reproduce.py: the protocol's control table)."""
    d = cli_files
    assert main(["fit", "--data", str(d / "data.npz"), "--model", "delan", "--steps", "2", "--out", str(d / "m.npz")]) == 0
    out = capsys.readouterr().out
    assert "2 epochs" in out and "positive definite by construction" in out
    model = pdgp.load_model(d / "m.npz")
    assert model.fit_info_["n_dataset"] == N_DATA and model.get_params()["max_epochs"] == 2
    assert main(["evaluate", "--model", str(d / "m.npz"), "--data", str(d / "test.npz"), "--json", str(d / "e.json")]) == 0
    result = json.loads((d / "e.json").read_text())
    assert result["min_eig"]["fraction_nonpositive"] == 0.0 and result["energy_balance"]["max"] < 1e-7
    capsys.readouterr()
    assert main(["verify", "--model", str(d / "m.npz"), "--probe", str(N_STATES), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["inertia_pd_by_construction"] is True and report["probe_nonpositive"] == 0


@pytest.mark.parametrize("extra", [["--subset", "20"], ["--constraints", "train"], ["--sparse"],
                                   ["--noise-std", "0.1"], ["--physics", "rigid-body"], ["--optimizer", "adam"]])
def test_cli_refuses_gp_options_for_delan(cli_files, capfd, extra):
    d = cli_files
    out = d / "never.npz"
    code = main(["fit", "--data", str(d / "data.npz"), "--model", "delan", *extra, "--out", str(out)])
    err = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(err) == 1 and "error" in err[0] and "Traceback" not in err[0]
    assert not out.exists()
