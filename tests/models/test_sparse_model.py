"""GPInverseDynamics(sparse=True), its constrained ERM, its model file, the CLI wiring, and the
inertia accuracy of `evaluate` (issue 25, items 4 and 5), on the analytic two-link arm."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from pdgp import GPInverseDynamics, load_model
from pdgp.cli import main
from pdgp.data.dataset import save_dataset
from pdgp.errors import PdgpError
from pdgp.experiments.evaluation import evaluate, inertia_accuracy
from pdgp.models import model_io
from pdgp.names import DEFAULT_SPARSE_STEPS as SPARSE_STEPS

from twolink import TwoLinkArm, make_dataset


@pytest.fixture(scope="module")
def data():
    return make_dataset(30, seed=0, noise=0.01), make_dataset(15, seed=1)


@pytest.fixture(scope="module")
def sparse(data):
    # inducing set: 12 of the 30 samples (given indices), every sample in the likelihood
    return GPInverseDynamics("lip", n_steps=15, sparse=True, sparse_steps=2, progress=False).fit(
        data[0], subset=np.arange(0, 30, 30 // 12)[:12])


def _dense_w(model, data):
    """w = (K_ZZ + K_ZX Σ⁻¹ K_XZ)⁻¹ K_ZX Σ⁻¹ y with the whole K_XZ formed (no streaming); K_ZZ
    carries the model's relative jitter (pdgp.gp.sparse.SPARSE_JITTER on every diagonal entry)."""
    from pdgp.gp import sparse as sp

    n = model.n_joints
    theta = model.params_[:-n]
    X = np.concatenate([data.q, data.qd, data.qdd], axis=1)
    Z = model.X_train_
    Kxz = np.asarray(model.kernel_.cross_gram(theta, jnp.asarray(X), jnp.asarray(Z)))
    Kzz = np.asarray(model.kernel_.inducing_gram(theta, jnp.asarray(Z)))
    Kzz = Kzz + sp.SPARSE_JITTER * np.diag(np.diag(Kzz))
    s_inv = np.repeat(np.exp(-2.0 * model.params_[-n:]), X.shape[0])
    y = data.tau.T.reshape(-1)
    H = Kzz + Kxz.T @ (s_inv[:, None] * Kxz)
    b = Kxz.T @ (s_inv * y)
    return H, b, float(y @ (s_inv * y)), Kxz, Kzz, y, s_inv


def test_sparse_with_all_samples_inducing_equals_the_exact_fit(data):
    from pdgp.gp import exact as gp
    from pdgp.gp.posterior import Posterior

    train, test = data
    sp0 = GPInverseDynamics("lip", n_steps=2, sparse=True, sparse_steps=0, progress=False).fit(train, subset="all")
    assert sp0.fit_info_["sparse"]["n_steps"] == 0 and sp0.is_sparse
    # the exact GP with the same hyper-parameters: α = (K + Σ)⁻¹ y on the same samples
    n = sp0.n_joints
    K = sp0.kernel_.training_gram(sp0.params_[:-n], sp0.X_train_)
    alpha, _ = gp.posterior_alpha(K, sp0.y_train_, np.repeat(np.exp(2.0 * sp0.params_[-n:]), 30))
    exact = Posterior(sp0.kernel_, sp0.params_[:-n], sp0.X_train_, np.asarray(alpha), sp0.params_[-n:])
    tau_e, tau_s = exact.predict(test.q, test.qd, test.qdd), sp0.predict(test.q, test.qd, test.qdd)
    np.testing.assert_allclose(tau_s, tau_e, rtol=0, atol=1e-6 * np.abs(tau_e).max())
    M_e = exact.inertia(test.q)
    # (the model's K_ZZ jitter, pdgp.gp.sparse.SPARSE_JITTER, moves M̂ slightly)
    np.testing.assert_allclose(sp0.inertia(test.q), M_e, rtol=0, atol=1e-4 * np.abs(M_e).max())
    # sparse_steps=0 keeps the hyper-parameters of the exact fit on the subset
    ref = GPInverseDynamics("lip", n_steps=0, progress=False)
    assert ref.sparse is False and ref.get_params()["sparse_steps"] == SPARSE_STEPS


def test_sparse_fit_streams_the_likelihood_and_trains_the_bound(sparse, data):
    train, _ = data
    assert sparse.X_train_.shape == (12, 6) and sparse.X_likelihood_.shape == (30, 6)
    info = sparse.fit_info_["sparse"]
    assert info["n_likelihood"] == 30 and info["n_inducing"] == 12 and 1 <= info["n_steps"] <= 2
    assert info["bound_final"] <= info["bound_initial"]
    H, b, _, *_ = _dense_w(sparse, train)
    w = np.linalg.solve(H, b)
    Kxz = _dense_w(sparse, train)[3]
    # predictions on the training inputs: K_XZ w against the dense formula
    tau = sparse.predict(train.q, train.qd, train.qdd)
    np.testing.assert_allclose(tau, (Kxz @ w).reshape(2, -1).T, rtol=1e-6, atol=1e-6 * np.abs(tau).max())


def test_constrain_a_sparse_model_solves_the_sparse_erm(sparse, data):
    from pdgp.constraints import constrain
    from pdgp.constraints.sparse import SPARSE_OBJECTIVE

    train, _ = data
    margin = 1e-3
    new, result = constrain(sparse, "train", margin=margin)
    assert result.succeeded and result.status == "converged"
    assert result.to_dict().get("certificate") is not None
    assert result.objective_scaling == SPARSE_OBJECTIVE
    lam = np.linalg.eigvalsh(new.inertia(sparse.X_train_[:, :2]))[:, 0]
    assert lam.min() >= margin * (1 - 1e-6)
    # the reported objectives are J_s = (y − K_XZ w)ᵀΣ⁻¹(y − K_XZ w) + wᵀK_ZZ w, formed densely
    _, _, _, Kxz, Kzz, y, s_inv = _dense_w(sparse, train)

    def J(w):
        r = y - Kxz @ w
        return float(r @ (s_inv * r) + w @ Kzz @ w)

    # this toy fit's M̂ needs a large correction: the constrained w reaches |w| ~ 1e7 along K_ZZ's
    # near-null space, where the jitter's wᵀ(ε diag K_ZZ)w is 15 % of J_s (so the dense reference
    # carries the jitter) and rounding in Kw is amplified to ~1e-6 relative
    np.testing.assert_allclose(result.objective_before, J(sparse.alpha_unconstrained_), rtol=1e-6)
    np.testing.assert_allclose(result.objective_after, J(new.alpha_), rtol=2e-5)
    assert result.objective_after >= result.objective_before * (1 - 1e-9)


def test_sparse_model_file_round_trip(sparse, data, tmp_path):
    from pdgp.constraints import constrain

    _, test = data
    path = tmp_path / "sparse.npz"
    sparse.save(path)
    back = load_model(path)
    assert back.is_sparse and back.sparse and back.sparse_steps == 2
    np.testing.assert_array_equal(back.predict(test.q, test.qd, test.qdd), sparse.predict(test.q, test.qd, test.qdd))
    np.testing.assert_array_equal(back.X_likelihood_, sparse.X_likelihood_)
    # the constrained problem's statistics are recomputed from the stored likelihood samples
    np.testing.assert_allclose(back.gram(), sparse.gram(), rtol=1e-10, atol=1e-12 * np.abs(sparse.gram()).max())
    with np.load(path) as z:
        header = json.loads(z["header"].tobytes().decode())
        assert header["format_version"] == model_io.FORMAT_VERSION and header["sparse"] == {"n_likelihood": 30, "n_inducing": 12}
        arrays = {k: z[k] for k in z.files}
    # a sparse file without its likelihood arrays is refused
    del arrays["Y_likelihood"]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    with pytest.raises(PdgpError, match="sparse model file needs"):
        load_model(bad)
    assert constrain is not None


def test_version_2_exact_file_still_loads(data, tmp_path):
    train, test = data
    exact = GPInverseDynamics("rbf", n_steps=1, progress=False).fit(train, subset=10)
    good = tmp_path / "v3.npz"
    exact.save(good)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes().decode())
    header["format_version"] = 2
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    old = tmp_path / "v2.npz"
    np.savez(old, **arrays)
    back = load_model(old)
    assert not back.is_sparse
    np.testing.assert_array_equal(back.predict(test.q, test.qd, test.qdd), exact.predict(test.q, test.qd, test.qdd))


def test_evaluate_reports_the_inertia_accuracy(sparse, data):
    _, test = data
    arm = TwoLinkArm()
    out = evaluate(sparse, test, true_inertia=arm.inertia)
    direct = inertia_accuracy(arm.inertia(test.q), sparse.inertia(test.q))
    assert out["inertia_accuracy"] == {"range": direct["range"], "fraction_inside": direct["fraction_inside"],
                                       "band": [0.1, 10.0]}
    # the same from an array of M
    assert evaluate(sparse, test, true_inertia=arm.inertia(test.q))["inertia_accuracy"] == out["inertia_accuracy"]
    # an independent check: generalised eigenvalues by scipy
    import scipy.linalg

    M_hat = sparse.inertia(test.q)
    eig = np.array([scipy.linalg.eigh(0.5 * (Mh + Mh.T), M, eigvals_only=True)
                    for Mh, M in zip(M_hat, arm.inertia(test.q))])
    np.testing.assert_allclose(out["inertia_accuracy"]["range"], [eig.min(), eig.max()], rtol=1e-9)
    assert "inertia_accuracy" not in evaluate(sparse, test)
    with pytest.raises(PdgpError, match="true_inertia"):
        evaluate(sparse, test, true_inertia=np.eye(2)[None])


@pytest.mark.parametrize("bad", [{"sparse": 1}, {"sparse": "yes"}, {"sparse_steps": -1}, {"sparse_steps": 1.5},
                                 {"sparse_steps": True}])
def test_sparse_settings_validated(bad):
    with pytest.raises(PdgpError, match="sparse"):
        GPInverseDynamics("lip", **bad)


def test_cli_fit_sparse_and_evaluate_robot(sparse, data, tmp_path, capsys, monkeypatch):
    train, test = data
    train_path, test_path = tmp_path / "train.npz", tmp_path / "test.npz"
    save_dataset(train_path, train)
    save_dataset(test_path, test)
    out = tmp_path / "m.npz"
    # bad inputs: one line on stderr, exit 2, before any fit
    assert main(["fit", "--data", str(train_path), "--sparse-steps", "1", "--out", str(out)]) == 2
    assert main(["fit", "--data", str(train_path), "--physics", "rigid-body", "--sparse", "--out", str(out)]) == 2
    assert main(["fit", "--data", str(train_path), "--sparse", "--sparse-steps", "-1", "--out", str(out)]) == 2
    capsys.readouterr()
    assert main(["fit", "--data", str(train_path), "--subset", "12", "--steps", "1", "--sparse", "--sparse-steps", "1",
                 "--out", str(out)]) == 0
    model = load_model(out)
    assert model.is_sparse and model.X_train_.shape[0] == 12 and model.X_likelihood_.shape[0] == 30
    assert model.fit_info_["sparse"]["requested_steps"] == 1
    # evaluate --robot: the true M of a (stand-in) robot
    sparse.save(tmp_path / "s.npz")
    arm = TwoLinkArm()

    class Arm:
        n_joints = 2
        mass_matrix = staticmethod(arm.inertia)

    import pdgp.physics.robot

    monkeypatch.setattr(pdgp.physics.robot, "load_robot", lambda name, **kw: Arm())
    js = tmp_path / "e.json"
    assert main(["evaluate", "--model", str(tmp_path / "s.npz"), "--data", str(test_path), "--robot", "panda",
                 "--json", str(js)]) == 0
    assert "M⁻¹M̂" in capsys.readouterr().out
    direct = inertia_accuracy(arm.inertia(test.q), sparse.inertia(test.q))
    got = json.loads(js.read_text())["inertia_accuracy"]
    np.testing.assert_allclose(got["range"], direct["range"], rtol=1e-12)
    assert got["fraction_inside"] == direct["fraction_inside"]
    monkeypatch.undo()
    # a robot with another number of joints
    assert main(["evaluate", "--model", str(tmp_path / "s.npz"), "--data", str(test_path), "--robot", "panda"]) == 2
