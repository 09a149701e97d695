"""The grey-box model with an LIP residual and its joint constrained solve (pdgp.models.greybox.lip_residual), on
the two-link arm: a URDF written from tests/twolink.py's parameters, checked against its analytic
M, c, g (first principles, independent of Pinocchio); the constrained solution's pseudo-inertias
and M̂(q_r) by eigen-decomposition of the model's own read-outs (CRBA + the LIP posterior, not the
maps the solve used); the repair of an inconsistent prior; persistence; the CLI."""

import json
import zipfile

import numpy as np
import pytest

from pdgp.errors import PdgpError
from pdgp.models.greybox import lip_residual as greybox_lip
from pdgp.models.greybox.cones import link_scales, scaled_pseudo_inertia
from pdgp.models.greybox.estimator import GreyBoxInverseDynamics, load_greybox
from pdgp.models.greybox.lip_residual import constrain_greybox, inertia_basis
from pdgp.physics.rigid_body import pseudo_inertia

from twolink import TwoLinkArm, make_dataset, sample_states

ARM = TwoLinkArm()
STEPS = 8  # LIP hyper-parameter steps: enough for a residual that is noise
Q = 30  # every batch of states has the training set's size: one compilation of each LIP read-out


def _link(name, m, r, I):
    # iyy is the planar inertia about the COM; ixx, izz make the body strictly consistent
    return (f'<link name="{name}"><inertial><origin xyz="{r} 0 0"/><mass value="{m}"/>'
            f'<inertia ixx="0.001" ixy="0" ixz="0" iyy="{I}" iyz="0" izz="{I + 0.0005}"/></inertial></link>')


def _joint(name, parent, child, x):
    # axis −y: a positive angle lifts the link (x towards +z), gravity along −z = the arm's −y
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{x} 0 0"/><axis xyz="0 -1 0"/><limit lower="-3" upper="3" effort="100" velocity="10"/></joint>')


@pytest.fixture(scope="module")
def urdf(tmp_path_factory):
    path = tmp_path_factory.mktemp("gbl") / "twolink.urdf"
    path.write_text(f'<robot name="twolink"><link name="base"/>{_link("link1", ARM.m1, ARM.r1, ARM.I1)}'
                    f'{_link("link2", ARM.m2, ARM.r2, ARM.I2)}{_joint("j1", "base", "link1", 0)}'
                    f'{_joint("j2", "link1", "link2", ARM.l1)}</robot>')
    return path


@pytest.fixture(scope="module")
def data():
    return make_dataset(30, 0, noise=0.01)


@pytest.fixture(scope="module")
def model(urdf, data):
    return GreyBoxInverseDynamics(urdf, prior_width=1e-3, residual="lip", residual_steps=STEPS).fit(data, subset="all")


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _check_sum_identity(gb, q, qd, qdd):
    M, c, g = gb.dynamics(q, qd)
    np.testing.assert_allclose(gb.predict(q, qd, qdd), np.einsum("qij,qj->qi", M, qdd) + c + g, atol=1e-9)
    np.testing.assert_allclose(M, np.asarray(gb.inertia(q)), atol=1e-12)
    return M, c, g


def test_true_prior_reproduces_the_arm_and_predict_is_the_sum(model):
    q, qd, qdd = sample_states(Q, 5)
    M, c, g = _check_sum_identity(model, q, qd, qdd)
    assert _rel(M, ARM.inertia(q)) < 5e-3
    assert _rel(c, ARM.coriolis(q, qd)) < 3e-2
    assert _rel(g, ARM.gravity_torque(q)) < 5e-3
    assert _rel(model.predict(q, qd, qdd), ARM.inverse_dynamics(q, qd, qdd)) < 5e-3
    # the read-outs are the rigid-body part plus the LIP model's own
    M_rb, c_rb, g_rb = model.rigid_body_dynamics(q, qd)
    M_l, c_l, g_l = model.lip_.dynamics(q, qd)
    np.testing.assert_allclose(M, M_rb + M_l, atol=1e-12)
    np.testing.assert_allclose(c, c_rb + c_l, atol=1e-10)
    np.testing.assert_allclose(g, g_rb + g_l, atol=1e-10)
    check = model.verify(probe=Q)
    assert check["residual_kinetic_part"] and not check["inertia_pd_by_construction"]
    assert check["inertia_pd_guarantee"] == "none"  # unconstrained: no claim


def test_inertia_basis_is_the_crba_of_every_parameter_vector(model):
    q, _, _ = sample_states(Q, 9)
    rng = np.random.default_rng(0)  # a parameter vector unlike the fitted one (masses kept positive)
    pi = model.pi_nominal_ * rng.uniform(0.5, 1.5, model.pi_.size) + 0.01 * rng.normal(size=model.pi_.size)
    B = inertia_basis(model._rb, q)
    np.testing.assert_allclose(B @ pi, model._rb.mass_matrix(q, pi), atol=1e-12)


def test_constrained_solve_binds_the_margin_and_keeps_the_pseudo_inertias(model, data):
    lam_true = np.linalg.eigvalsh(ARM.inertia(data.q))[:, 0]
    eps = 1.3 * float(lam_true.min())  # above the truth at some points: the constraints must bind
    new, res = constrain_greybox(model, points="train", margin=eps)
    assert res.succeeded and res.info["clarabel_status"] in ("Solved", "AlmostSolved"), res.message
    assert res.n_active > 0 and res.n_constraints == len(data)
    # independent of the solve's maps: the model's own M̂ = CRBA(π̂) + M̂_LIP(α̂)
    lam = np.linalg.eigvalsh(new.inertia(data.q))[:, 0]
    assert lam.min() >= eps * (1 - 1e-4)
    assert res.min_eig == pytest.approx(lam.min(), rel=1e-8)
    m_s, ell = link_scales(model.pi_nominal_)
    assert np.linalg.eigvalsh(scaled_pseudo_inertia(new.pi_, m_s, ell))[:, 0].min() >= model.pseudo_inertia_margin * (1 - 1e-4)
    check = new.verify(probe=Q)
    assert check["inertia_pd_guarantee"] == "constraint points" and check["constraint_status"] == "converged"
    assert check["constraint_min_eig"] >= eps * (1 - 1e-4)
    q, qd, qdd = sample_states(Q, 6)
    _check_sum_identity(new, q, qd, qdd)
    # the working set is exact: starting from the violated blocks only (and growing) gives the
    # solution of the full problem (here every block is within 3ε, so the default imposes all)
    assert res.info["working_set"][0]["n_blocks"] == len(data)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(greybox_lip, "WORKING_SET_FACTOR", 1.0)
        small, res_small = constrain_greybox(model, points="train", margin=eps)
    assert res_small.succeeded and res_small.info["working_set"][0]["n_blocks"] < len(data)
    np.testing.assert_allclose(small.predict(q, qd, qdd), new.predict(q, qd, qdd), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(small.pi_, new.pi_, rtol=1e-4, atol=1e-6)
    # an inactive margin leaves the joint MAP, which fits the data at least as well as the two-stage fit
    loose, res_l = constrain_greybox(model, points="random:30", margin=1e-3, seed=3)
    assert res_l.succeeded and res_l.n_active == 0 and res_l.objective_after <= res_l.objective_before + 1e-9
    assert _rel(loose.inertia(q), ARM.inertia(q)) < 5e-3


def test_adaptive_points(model):
    lo, hi = model.training_range()
    eps = 1e-3
    new, res = constrain_greybox(model, points="adaptive", margin=eps,
                                 adaptive={"n_initial": 5, "probe": 400, "search_probe": 200, "max_rounds": 3,
                                           "refine": 0, "refine_added": False})
    assert res.succeeded
    report = new.constraints_["adaptive"]
    assert report["passed"]
    qs = lo + (hi - lo) * np.random.default_rng(11).random((Q, 2))
    assert np.linalg.eigvalsh(new.inertia(qs))[:, 0].min() > 0


def test_an_inconsistent_prior_is_repaired(urdf, data):
    gb0 = GreyBoxInverseDynamics(urdf, residual="none").fit(data, subset="all")
    bad = gb0.pi_nominal_.copy()
    bad[10] *= -1.0  # link 2's mass negative
    bad[4] *= -1.0   # link 1's Ixx negative
    assert np.linalg.eigvalsh(pseudo_inertia(bad.reshape(2, 10)))[:, 0].min() < 0
    gb = GreyBoxInverseDynamics(urdf, residual="lip", residual_steps=STEPS, nominal_parameters=bad,
                                constraints="train").fit(data, subset="all")
    assert gb.fit_info_["min_pseudo_inertia_eig_nominal"] < 0
    assert np.all(np.linalg.eigvalsh(gb.pseudo_inertias())[:, 0] > 0)
    assert gb.constraints_["result"]["succeeded"]
    assert np.linalg.eigvalsh(gb.inertia(data.q))[:, 0].min() >= 1e-3 * (1 - 1e-4)
    q, qd, qdd = sample_states(Q, 8)
    assert _rel(gb.predict(q, qd, qdd), ARM.inverse_dynamics(q, qd, qdd)) < 0.05


def test_save_load_round_trip_and_version_1_files(model, urdf, data, tmp_path):
    new, _ = constrain_greybox(model, points="random:30", margin=1e-3)
    new.save(tmp_path / "gb.npz")
    back = load_greybox(tmp_path / "gb.npz")
    q, qd, qdd = sample_states(Q, 4)
    np.testing.assert_array_equal(back.predict(q, qd, qdd), new.predict(q, qd, qdd))
    for a, b in zip(back.dynamics(q, qd), new.dynamics(q, qd)):
        np.testing.assert_array_equal(a, b)
    assert back.constraints_["result"] == new.constraints_["result"]
    assert back.verify(probe=Q) == new.verify(probe=Q)
    # a format-1 file (no LIP residual) still loads
    rbf = GreyBoxInverseDynamics(urdf, residual="none").fit(data, subset="all")
    rbf.save(tmp_path / "v2.npz")
    with np.load(tmp_path / "v2.npz") as z:
        raw = {k: np.array(z[k]) for k in z.files}
    header = json.loads(raw["header"].tobytes().decode())
    header["format_version"] = 1
    for k in ("constraints", "constraint_margin"):
        header["settings"].pop(k)
    raw["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    np.savez(tmp_path / "v1.npz", **raw)
    old = load_greybox(tmp_path / "v1.npz")
    np.testing.assert_array_equal(old.predict(q, qd, qdd), rbf.predict(q, qd, qdd))
    # a modified embedded LIP model is caught
    with zipfile.ZipFile(tmp_path / "gb.npz") as zf:
        assert "residual_lip.npy" in zf.namelist()
    with np.load(tmp_path / "gb.npz") as z:
        raw = {k: np.array(z[k]) for k in z.files}
    raw["residual_lip"] = raw["residual_lip"].copy()
    raw["residual_lip"][-30] ^= 1
    np.savez(tmp_path / "bad.npz", **raw)
    with pytest.raises(PdgpError, match="residual_lip checksum"):
        load_greybox(tmp_path / "bad.npz")


def test_bad_settings_raise(urdf, data, model):
    with pytest.raises(PdgpError, match="residual='lip'"):
        GreyBoxInverseDynamics(urdf, residual="rbf", constraints="train").fit(data, subset="all")
    with pytest.raises(PdgpError, match="constraints: expected"):
        GreyBoxInverseDynamics(urdf, residual="lip", constraints="everywhere").fit(data, subset="all")
    with pytest.raises(PdgpError, match="residual must be"):
        GreyBoxInverseDynamics(urdf, residual="lipp").fit(data, subset="all")
    rbf = GreyBoxInverseDynamics(urdf, residual="none").fit(data, subset="all")
    with pytest.raises(PdgpError, match="residual='lip'"):
        constrain_greybox(rbf)
    with pytest.raises(PdgpError, match="margin"):
        constrain_greybox(model, margin=-1.0)


def test_cli_fit_residual_lip_with_constraints(urdf, data, tmp_path, capsys):
    from pdgp import cli
    from pdgp.data.dataset import save_dataset

    data_path, out = tmp_path / "train.npz", tmp_path / "gb.npz"
    save_dataset(data_path, data)
    assert cli.main(["fit", "--data", str(data_path), "--physics", "rigid-body", "--urdf", str(urdf),
                     "--residual", "lip", "--constraints", "random:30", "--steps", str(STEPS),
                     "--subset", "all", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "joint constrained solve random:30" in text and "converged" in text and "constraint points" in text
    gb = load_greybox(out)
    assert gb.residual == "lip" and gb.constraints_["n_points"] == 30 and gb.constraints_["result"]["succeeded"]
    assert cli.main(["fit", "--data", str(data_path), "--physics", "rigid-body", "--urdf", str(urdf),
                     "--constraints", "train", "--out", str(tmp_path / "x.npz")]) == 2
    assert "--residual lip takes them" in capsys.readouterr().err
    assert cli.main(["fit", "--data", str(data_path), "--residual", "lip", "--out", str(tmp_path / "y.npz")]) == 2
