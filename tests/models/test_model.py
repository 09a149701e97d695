"""The estimator: accuracy on the analytic two-link arm, interface, save/load, validation."""

import json
import zipfile

import numpy as np
import pytest

import pdgp
from pdgp import GPInverseDynamics, load_model
from pdgp.errors import PdgpError

from twolink import TwoLinkArm, make_dataset


def nmse(tau_hat, tau):
    return 100 * np.mean((tau_hat - tau) ** 2, axis=0) / np.var(tau, axis=0)


@pytest.fixture(scope="module")
def data():
    return make_dataset(60, seed=0), make_dataset(200, seed=1)


@pytest.fixture(scope="module")
def lip(data):
    return GPInverseDynamics("lip", n_steps=15, progress=False).fit(data[0], subset="all")


@pytest.fixture(scope="module")
def rbf(data):
    return GPInverseDynamics("rbf", n_steps=10, progress=False).fit(data[0], subset=40)


@pytest.fixture(scope="module")
def lip_chain(data):
    return GPInverseDynamics("lip-chain", n_steps=15, progress=False).fit(data[0], subset="all")


@pytest.mark.parametrize("kernel", ["lip", "lip-chain"])
def test_lip_is_essentially_exact_on_two_link_arm(kernel, request, data):
    lip = request.getfixturevalue(kernel.replace("-", "_"))
    test = data[1]
    arm = TwoLinkArm()
    err = nmse(lip.predict(test.q, test.qd, test.qdd), test.tau_true)
    assert np.all(err < 0.01), err
    q, qd = test.q[:20], test.qd[:20]
    M, c, g = lip.dynamics(q, qd)
    np.testing.assert_allclose(M, arm.inertia(q), atol=1e-3 * np.abs(arm.inertia(q)).max())
    np.testing.assert_allclose(g, arm.gravity_torque(q), atol=1e-3 * np.abs(arm.gravity_torque(q)).max())
    np.testing.assert_allclose(c, arm.coriolis(q, qd), atol=1e-3 * np.abs(arm.gravity_torque(q)).max())
    # energies: T̂ matches ½ q̇ᵀ M q̇; V̂ is defined up to a constant, its gradient is ĝ
    np.testing.assert_allclose(lip.kinetic_energy(q, qd), arm.kinetic_energy(q, qd), atol=1e-3)
    assert lip.nll_trace_[-1] < lip.nll_trace_[0]


def test_energy_balance_separates_lagrangian_from_black_box_models(lip, lip_chain, rbf, data):
    """q̇ᵀĉ = ½ q̇ᵀṀq̇ holds for the Lagrangian models (up to the central difference) and for the
    arm itself, and not for the RBF model, whose ĉ and M̂ are read off a black box."""
    from pdgp.experiments.evaluation import energy_balance, evaluate

    test = data[1]

    class Arm:  # the analytic arm behind the same two calls
        inertia = staticmethod(TwoLinkArm().inertia)
        coriolis = staticmethod(TwoLinkArm().coriolis)

    # noise-free data: α nearly interpolates, M̂ is a sum of large cancelling terms, and the
    # central difference amplifies their rounding (on the Panda's noisy data LIP shows ~1e-10)
    for model in (Arm, lip, lip_chain):
        balance = energy_balance(model, test.q, test.qd)
        assert balance["max"] < 1e-4 and balance["median"] < 1e-7, (model, balance)
    black_box = energy_balance(rbf, test.q, test.qd)
    assert black_box["median"] > 1e-2, black_box
    # zero velocity: nothing to balance, residual 0 rather than 0/0
    at_rest = energy_balance(lip, test.q[:3], 0 * test.qd[:3])
    assert (at_rest["max"], at_rest["median"], at_rest["n_at_rest"]) == (0.0, 0.0, 3)
    assert evaluate(lip, test)["energy_balance"] == energy_balance(lip, test.q, test.qd)


def test_interface_shapes_and_linear_maps(lip, rbf, data):
    test = data[1]
    for model, m in ((lip, 60), (rbf, 40)):
        n, P = 2, 2 * m
        assert model.n_joints == 2 and model.X_train_.shape == (m, 6)
        assert model.alpha_.shape == model.alpha_unconstrained_.shape == (P,)
        K = model.gram()
        assert K.shape == (P, P) and np.allclose(K, K.T)
        assert model.targets().shape == (P,) and model.noise_variances().shape == (P,)
        np.testing.assert_allclose(model.targets().reshape(n, m).T, data[0].tau[model.subset_index_])
        q, qd, qdd = test.q[:7], test.qd[:7], test.qdd[:7]
        A = model.torque_maps(q, qd, qdd)
        assert A.shape == (7, n, P)
        np.testing.assert_allclose(A @ model.alpha_, model.predict(q, qd, qdd), rtol=1e-10, atol=1e-10)
        B = model.inertia_maps(q)
        assert B.shape == (7, n, n, P)
        np.testing.assert_allclose(B @ model.alpha_, model.inertia(q), rtol=1e-9, atol=1e-9)
        lo, hi = model.training_range()
        np.testing.assert_array_equal(lo, data[0].q.min(0))
        np.testing.assert_array_equal(hi, data[0].q.max(0))
        # single state in → unbatched shapes out
        M1, c1, g1 = model.dynamics(q[0], qd[0])
        assert M1.shape == (n, n) and c1.shape == (n,) and g1.shape == (n,)
        M, c, g = model.dynamics(q, qd)
        np.testing.assert_allclose(M[0], M1, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(model.gravity(q), g, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(model.coriolis(q, qd), c, rtol=1e-12, atol=1e-12)
        assert model.predict_var(q, qd, qdd).shape == (7, n)
        assert np.all(model.predict_var(q, qd, qdd) >= 0)
    Bl = lip.inertia_maps(test.q[:5])
    np.testing.assert_array_equal(Bl, np.swapaxes(Bl, 1, 2))  # LIP: exactly symmetric maps
    # subset=40 of 60 picked the informative subset, without repeats
    assert np.unique(rbf.subset_index_).size == 40
    with pytest.raises(PdgpError, match="energy"):
        rbf.kinetic_energy(test.q[:2], test.qd[:2])


def test_with_alpha_and_save_load_round_trip(lip, rbf, data, tmp_path):
    test = data[1]
    q, qd, qdd = test.q[:9], test.qd[:9], test.qdd[:9]
    new_alpha = lip.alpha_ * 1.5
    info = {"points": "training", "margin": 1e-3}
    lc = lip.with_alpha(new_alpha, info)
    assert lc is not lip and lc.constraints_ == info and lip.constraints_ == {}
    np.testing.assert_allclose(lc.predict(q, qd, qdd), 1.5 * lip.predict(q, qd, qdd), rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(lc.alpha_unconstrained_, lip.alpha_unconstrained_)
    for model in (lip, rbf, lc):
        path = tmp_path / f"{model.kernel}_{len(model.constraints_)}.npz"
        model.save(path)
        back = load_model(path)
        assert back.kernel == model.kernel and back.constraints_ == model.constraints_
        np.testing.assert_array_equal(back.predict(q, qd, qdd), model.predict(q, qd, qdd))
        for a, b in zip(back.dynamics(q, qd), model.dynamics(q, qd)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(back.inertia(q), model.inertia(q))
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(z["header"].tobytes().decode())
        assert header["format_version"] == pdgp.models.model_io.FORMAT_VERSION and header["kernel"] == model.kernel
        assert header["package_version"] == pdgp.__version__ and len(header["data_sha256"]) == 64


def _rewrite(src, dst, header=None, drop=(), change=None):
    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k not in drop}
    if header is not None:
        h = json.loads(arrays["header"].tobytes().decode())
        h.update(header)
        arrays["header"] = np.frombuffer(json.dumps(h).encode(), dtype=np.uint8)
    if change:
        arrays.update(change)
    np.savez(dst, **arrays)


def test_load_rejects_bad_files(lip, tmp_path):
    good = tmp_path / "good.npz"
    lip.save(good)
    cases = {
        "newer": (dict(header={"format_version": 99}), "newer"),
        "foreign": (dict(header={"format": "other"}), "not a pdgp model"),
        "missing": (dict(drop=("alpha",)), "lacks"),
        "corrupt": (dict(change={"alpha": lip.alpha_ + 1e-9}), "checksum"),
        "noheader": (dict(drop=("header",)), "no header"),
    }
    for name, (kw, msg) in cases.items():
        p = tmp_path / f"{name}.npz"
        _rewrite(good, p, **kw)
        with pytest.raises(PdgpError, match=msg):
            load_model(p)
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(PdgpError, match="not a readable"):
        load_model(text)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[:200])
    with pytest.raises(PdgpError):
        load_model(trunc)
    with pytest.raises(PdgpError, match="does not exist"):
        load_model(tmp_path / "nope.npz")
    assert issubclass(PdgpError, ValueError)
    assert zipfile.is_zipfile(good)


def test_input_validation_names_the_argument(lip, data):
    test = data[1]
    q, qd, qdd = test.q[:3], test.qd[:3], test.qdd[:3]
    bad_q = q.copy()
    bad_q[1, 0] = np.nan
    with pytest.raises(PdgpError, match="q contains NaN"):
        lip.predict(bad_q, qd, qdd)
    with pytest.raises(PdgpError, match="qdd has 3 joints"):
        lip.predict(q, qd, np.zeros((3, 3)))
    with pytest.raises(PdgpError, match="qd"):
        lip.dynamics(q, np.full((3, 2), np.inf))
    with pytest.raises(PdgpError, match="same number of rows"):
        lip.predict(q, qd[:2], qdd)
    with pytest.raises(PdgpError, match="shape"):
        lip.inertia(np.zeros((2, 2, 2)))
    with pytest.raises(PdgpError, match="alpha must have shape"):
        lip.with_alpha(np.zeros(5), {})
    with pytest.raises(PdgpError, match="kernel"):
        GPInverseDynamics("matern")
    with pytest.raises(PdgpError, match="not fitted"):
        GPInverseDynamics().predict(q, qd, qdd)
    train = data[0]
    broken = pdgp.Dataset(q=train.q, qd=train.qd, qdd=train.qdd, tau=np.where(np.arange(60)[:, None] == 3, np.nan, train.tau),
                          tau_true=train.tau_true, t=train.t, traj=train.traj)
    with pytest.raises(PdgpError, match="dataset.tau"):
        GPInverseDynamics(progress=False).fit(broken)
    with pytest.raises(PdgpError, match="repeated"):
        GPInverseDynamics(progress=False).fit(train, subset=np.array([1, 2, 2]))


def test_lip_learns_distinct_per_joint_noise_and_round_trips_it(tmp_path):
    true_std = np.array([0.3, 0.01])
    train = make_dataset(120, seed=3, noise=true_std)
    model = GPInverseDynamics("lip", n_steps=40, progress=False).fit(train, subset="all")
    m = model.X_train_.shape[0]
    nv = model.noise_variances()
    assert nv.shape == (2 * m,)
    np.testing.assert_array_equal(nv[:m], nv[0])  # joint-major blocks
    np.testing.assert_array_equal(nv[m:], nv[m])
    std = np.sqrt(nv[[0, m]])
    np.testing.assert_allclose(model.hyperparameters["noise_std"], std)
    assert std[0] > 5 * std[1], std  # learned distinctly
    np.testing.assert_allclose(std, true_std, rtol=0.6)
    path = tmp_path / "lip.npz"
    model.save(path)
    back = load_model(path)
    np.testing.assert_array_equal(back.noise_variances(), nv)
    np.testing.assert_array_equal(back.params_, model.params_)


def test_format_version_1_lip_file_still_loads(lip, data, tmp_path):
    import hashlib

    good = tmp_path / "v2.npz"
    lip.save(good)
    n = lip.n_joints
    # a version-1 file: one shared log σ at the end of params
    p1 = np.concatenate([lip.params_[:-n], [lip.params_[-1]]])
    h = hashlib.sha256()
    for a in (lip.X_train_, lip.y_train_, p1, lip.alpha_, lip.alpha_unconstrained_):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    old = tmp_path / "v1.npz"
    _rewrite(good, old, header={"format_version": 1, "data_sha256": h.hexdigest()}, change={"params": p1})
    back = load_model(old)
    np.testing.assert_array_equal(back.noise_variances(), np.full(n * lip.X_train_.shape[0], np.exp(2 * p1[-1])))
    q, qd, qdd = data[1].q[:5], data[1].qd[:5], data[1].qdd[:5]
    np.testing.assert_array_equal(back.predict(q, qd, qdd), lip.predict(q, qd, qdd))
    bad = tmp_path / "v0.npz"
    _rewrite(good, bad, header={"format_version": 0})
    with pytest.raises(PdgpError, match="unknown model format version"):
        load_model(bad)


@pytest.mark.parametrize("kernel", ["lip", "rbf"])
def test_fixed_noise_is_held_and_the_kernel_is_still_trained(kernel, data):
    free = GPInverseDynamics(kernel, n_steps=3, progress=False).fit(data[0], subset=30)
    fixed = GPInverseDynamics(kernel, n_steps=3, progress=False, noise_std=[0.02, 0.05]).fit(data[0], subset=30)
    np.testing.assert_allclose(fixed.hyperparameters["noise_std"], [0.02, 0.05], rtol=1e-12)
    np.testing.assert_allclose(fixed.noise_variances(), np.repeat([0.02**2, 0.05**2], 30))
    assert fixed.fit_info_["noise_fixed"] and not free.fit_info_["noise_fixed"]
    assert fixed.nll_trace_[-1] < fixed.nll_trace_[0]
    assert not np.allclose(free.hyperparameters["noise_std"], [0.02, 0.05])
    scalar = GPInverseDynamics(kernel, n_steps=0, progress=False, noise_std=0.03).fit(data[0], subset=30)
    np.testing.assert_allclose(scalar.hyperparameters["noise_std"], [0.03, 0.03], rtol=1e-12)


def test_learned_noise_respects_the_floor(data):
    train = data[0]
    floor = 0.05  # far above the data's noise: the bound must bind
    model = GPInverseDynamics("lip", n_steps=3, progress=False, noise_floor=floor).fit(train, subset=30)
    assert model.fit_info_["noise_floor"] == floor
    assert np.all(model.hyperparameters["noise_std"] >= floor)
    default = GPInverseDynamics("lip", n_steps=0, progress=False).fit(train, subset=30)
    auto = 1e-4 * float(np.max(default.y_train_.reshape(2, -1).std(axis=1)))
    assert default.fit_info_["noise_floor"] == pytest.approx(auto, rel=1e-12)
    # n_steps=0 keeps the documented initial noise exactly, floor or not
    plain = GPInverseDynamics("lip", n_steps=0, progress=False, noise_floor=0).fit(train, subset=30)
    np.testing.assert_allclose(default.hyperparameters["noise_std"], plain.hyperparameters["noise_std"], rtol=1e-12)
    assert plain.fit_info_["noise_floor"] == 0.0
    for bad in (-1.0, float("nan"), float("inf"), "x", True):
        with pytest.raises(PdgpError, match="noise_floor"):
            GPInverseDynamics("lip", noise_floor=bad)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "x", "Shared", [[0.1]], []])
def test_noise_std_validated(bad):
    with pytest.raises(PdgpError, match="noise_std"):
        GPInverseDynamics("lip", noise_std=bad)


def test_noise_std_count_must_match_joints(data):
    with pytest.raises(PdgpError, match="noise_std"):
        GPInverseDynamics("lip", n_steps=0, progress=False, noise_std=[0.1, 0.1, 0.1]).fit(data[0], subset=20)


def test_shared_noise_is_one_learned_value(data):
    model = GPInverseDynamics("lip", n_steps=3, progress=False, noise_std="shared").fit(data[0], subset=30)
    sd = model.hyperparameters["noise_std"]
    assert sd.shape == (2,) and sd[0] == sd[1]
    assert model.fit_info_["noise_shared"] and model.nll_trace_[-1] < model.nll_trace_[0]


def test_dead_kinetic_term_is_detected_and_revived(lip):
    """A term switched off (a weights e^-200) has a vanishing NLL gradient; the revival step finds
    it, restarts it from the grid and keeps the restart because the NLL drops."""
    import jax.numpy as jnp

    from pdgp.gp import exact as gp, operators
    from pdgp.kernels import LIPKernel
    from pdgp.kernels.lip_init import lip_revive_dead_terms, lip_term_variances

    kern = LIPKernel(2)
    theta, X = lip.params_[:-2].copy(), lip.X_train_
    noise_var = np.exp(2.0 * lip.params_[-2:])
    # term 2 (the only one carrying q̇_2) is alive in the fitted model; term 1 may be switched off
    # legitimately, since term 2 also covers q̇_1 on a planar arm
    assert lip_term_variances(kern, theta, X, noise_var)[1].max() > 1e-6
    killed = theta.copy()
    killed[[1, 2]] = -200.0  # a[2,1], a[2,2]: term 2, the only one carrying q̇_2
    assert lip_term_variances(kern, killed, X, noise_var)[1].max() < 1e-6

    def nll(th):
        K = operators.torque_gram(kern, jnp.asarray(th), jnp.asarray(X))
        return float(gp.nll(K, jnp.asarray(lip.y_train_), jnp.asarray(lip.noise_variances())))

    revived, log = lip_revive_dead_terms(kern, killed, X, noise_var, nll)
    terms = [entry[0] for entry in log]
    assert 2 in terms and len(set(terms)) == len(terms)
    assert log[0][1] == pytest.approx(nll(killed))
    assert all(after < before for _, before, after in log)  # every kept restart lowered the NLL
    assert lip_term_variances(kern, revived, X, noise_var)[1].max() > 1e-6
    if 1 not in terms:  # (term 1 is off in this fit and may come back once term 2 is gone)
        np.testing.assert_array_equal(revived[[0] + list(range(3, 6))], killed[[0] + list(range(3, 6))])


def test_holdout_noise_std_recovers_the_noise_of_the_unused_samples(lip, data):
    from pdgp.experiments.evaluation import holdout_noise_std

    noisy = make_dataset(300, seed=3, noise=0.05)
    model = GPInverseDynamics("lip", n_steps=15, progress=False).fit(noisy, subset=60)
    sigma = holdout_noise_std(model, noisy)
    # 240 unused samples: the std estimate alone is good to ~5 %; LIP is nearly exact on this arm
    assert sigma.shape == (2,) and np.all(np.abs(sigma / 0.05 - 1.0) < 0.2), sigma
    # held at the estimate, the refit keeps it and stays accurate on held-out states
    held = GPInverseDynamics("lip", n_steps=15, noise_std=sigma, progress=False).fit(noisy, subset=60)
    assert np.allclose(np.sqrt(held.noise_variances()[::60]), sigma)
    test = data[1]
    assert np.all(nmse(held.predict(test.q, test.qd, test.qdd), test.tau_true) < 1.0)
    with pytest.raises(PdgpError, match="none are left"):
        holdout_noise_std(lip, data[0])  # fitted on every sample
    with pytest.raises(PdgpError, match="training set"):
        holdout_noise_std(model, data[1])


def test_refit_keeps_the_settings_and_the_subset(data):
    """`refit` with no change repeats the fit exactly; with a change it applies only that."""
    model = GPInverseDynamics("lip", n_steps=3, progress=False, seed=2).fit(data[0], subset=30)
    again = model.refit(data[0])
    np.testing.assert_array_equal(again.subset_index_, model.subset_index_)
    np.testing.assert_array_equal(again.params_, model.params_)
    held = model.refit(data[0], noise_std=[0.02, 0.05])
    np.testing.assert_array_equal(held.subset_index_, model.subset_index_)
    np.testing.assert_allclose(held.hyperparameters["noise_std"], [0.02, 0.05], rtol=1e-12)
    assert (held.n_steps, held.seed, held.optimizer) == (3, 2, "lbfgs")
    with pytest.raises(PdgpError, match="fit"):
        GPInverseDynamics("lip").refit(data[0])


def test_fit_record_arrays_live_in_the_npz_and_a_version_3_file_still_loads(lip, data, tmp_path):
    """Format 4 (issue 38): the header keeps each fit phase's totals; the per-evaluation seconds and
    the constraint points are NPZ arrays. A version-3 file (them inline in the header) loads alike."""
    from pdgp.constraints import constrain
    from pdgp.models.model_io import EVAL_SECONDS_ARRAY, Q_POINTS_ARRAY

    model, _ = constrain(lip, points="random:6", seed=0)
    phases = model.fit_info_["phases"]
    assert len(phases["optimise"]["eval_seconds"]) == phases["optimise"]["n_evals"] > 0
    new = tmp_path / "v4.npz"
    model.save(new)
    with np.load(new, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes().decode())
    assert header["format_version"] == 4
    for name, phase in header["fit"]["phases"].items():  # the totals stay, the per-evaluation list goes
        assert "eval_seconds" not in phase and {"seconds", "n_evals"} <= set(phase), (name, phase)
        np.testing.assert_array_equal(arrays[EVAL_SECONDS_ARRAY.format(name)], phases[name]["eval_seconds"])
    assert "q_points" not in header["constraints"]
    np.testing.assert_array_equal(arrays[Q_POINTS_ARRAY], model.constraints_["q_points"])
    # the old layout, written here: the lists back in the header, no record arrays, version 3
    old_header = dict(header, format_version=3, fit=model.fit_info_, constraints=model.constraints_)
    old_arrays = {k: v for k, v in arrays.items() if k != Q_POINTS_ARRAY and not k.startswith("fit_eval_seconds__")}
    old_arrays["header"] = np.frombuffer(json.dumps(old_header).encode(), dtype=np.uint8)
    old = tmp_path / "v3.npz"
    np.savez(old, **old_arrays)
    q, qd, qdd = data[1].q[:5], data[1].qd[:5], data[1].qdd[:5]
    for path in (new, old):
        back = load_model(path)
        as_json = json.loads(json.dumps({"fit": model.fit_info_, "constraints": model.constraints_}))
        assert {"fit": back.fit_info_, "constraints": back.constraints_} == as_json, path
        np.testing.assert_array_equal(back.predict(q, qd, qdd), model.predict(q, qd, qdd))
        np.testing.assert_array_equal(back.alpha_, model.alpha_)
