"""The Pinocchio rigid-body model: Y π₀ against Pinocchio's RNEA and against PyBullet (an independent
engine), the pseudo-inertia against its definition, and perturbed URDFs."""

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

import pdgp
from pdgp.errors import PdgpError
from pdgp.physics.rigid_body import (
    RigidBodyModel,
    friction_regressor,
    link_parameters,
    perturb_urdf,
    pseudo_inertia,
    rigid_body_model,
)
from pdgp.physics.robot import ROBOTS, robot_urdf_path


def _states(robot, n, seed):
    rng = np.random.default_rng(seed)
    q = robot.random_configurations(n, rng)
    qd = rng.uniform(-1, 1, (n, robot.n_joints)) * robot.velocity_limit
    qdd = rng.uniform(-1, 1, (n, robot.n_joints)) * robot.acceleration_limit
    return q, qd, qdd


@pytest.fixture(scope="module", params=ROBOTS)
def pair(request):
    return pdgp.load_robot(request.param), rigid_body_model(request.param)


def test_regressor_times_nominal_parameters_is_rnea(pair):
    robot, rb = pair
    q, qd, qdd = _states(robot, 30, 0)
    y = rb.regressor(q, qd, qdd)
    n = robot.n_joints  # 7 for the Pandas, 6 for the UR5
    assert y.shape == (30, n, 10 * n) and rb.n_parameters == 10 * n
    pi0 = rb.nominal_parameters()
    np.testing.assert_allclose(y @ pi0, rb.inverse_dynamics(q, qd, qdd), rtol=0, atol=1e-10)
    # Pinocchio against PyBullet: two engines, one URDF. PyBullet diagonalises each link's
    # inertia tensor iteratively, which costs it ~1e-11 relative on links with products of inertia.
    tau_pb = robot.inverse_dynamics(q, qd, qdd)
    np.testing.assert_allclose(y @ pi0, tau_pb, rtol=0, atol=1e-8 * max(1.0, np.abs(tau_pb).max()))
    np.testing.assert_allclose(rb.mass_matrix(q[:5]), robot.mass_matrix(q[:5]), rtol=0, atol=1e-9)
    # single states
    assert rb.regressor(q[0], qd[0], qdd[0]).shape == (n, 10 * n)


def test_regressor_is_linear_in_other_parameters(pair):
    """RNEA with other inertias (Pinocchio recomputes them) equals the same Y times those π."""
    robot, rb = pair
    q, qd, qdd = _states(robot, 10, 1)
    pi = rb.nominal_parameters() * np.random.default_rng(2).uniform(0.5, 1.5, rb.n_parameters)
    np.testing.assert_allclose(rb.regressor(q, qd, qdd) @ pi, rb.inverse_dynamics(q, qd, qdd, parameters=pi),
                               rtol=0, atol=1e-10)


def test_pseudo_inertia_of_the_shipped_links_is_positive_semidefinite(pair):
    _, rb = pair
    j = rb.pseudo_inertias()
    assert j.shape == (rb.n_joints, 4, 4)
    np.testing.assert_array_equal(j, np.swapaxes(j, 1, 2))
    assert np.linalg.eigvalsh(j)[:, 0].min() > 0


def test_pseudo_inertia_is_its_definition_on_a_point_cloud():
    """J = Σ_k m_k [x_k; 1][x_k; 1]ᵀ for point masses m_k at x_k; π from the cloud's mass, centre of
    mass and inertia (I = Σ m_k (|x_k|² 1 − x_k x_kᵀ) about the origin, shifted to the COM)."""
    rng = np.random.default_rng(5)
    x = rng.normal([0.1, -0.05, 0.2], [0.05, 0.1, 0.02], (40, 3))
    m = rng.uniform(0.01, 0.1, 40)
    xh = np.hstack([x, np.ones((40, 1))])
    j_def = np.einsum("k,ki,kj->ij", m, xh, xh)
    mass, com = m.sum(), (m[:, None] * x).sum(0) / m.sum()
    i_origin = np.einsum("k,kij->ij", m, (x * x).sum(1)[:, None, None] * np.eye(3) - np.einsum("ki,kj->kij", x, x))
    i_com = i_origin - mass * (com @ com * np.eye(3) - np.outer(com, com))
    pi = link_parameters(mass, com, i_com)
    np.testing.assert_allclose(pseudo_inertia(pi), j_def, rtol=1e-12, atol=1e-15)
    # and linear in π, batched
    pis = np.stack([pi, 2 * pi - 0.1])
    np.testing.assert_allclose(pseudo_inertia(pis)[1], 2 * j_def - pseudo_inertia(np.full(10, 0.1)), atol=1e-14)
    # Pinocchio's own parameter vector of the same body
    np.testing.assert_allclose(pin.Inertia(mass, com, i_com).toDynamicParameters(), pi, atol=1e-14)
    # a body with a negative principal second moment is not physical: J is indefinite
    bad = link_parameters(1.0, np.zeros(3), np.diag([0.1, 0.1, 0.5]))  # violates the triangle inequality
    assert np.linalg.eigvalsh(pseudo_inertia(bad))[0] < 0
    with pytest.raises(PdgpError):
        pseudo_inertia(np.zeros(9))


def test_welded_and_movable_extras_are_merged_or_locked():
    # the Panda's body 7 is link 7 + hand + fingers; without the hand it is the identified link 7
    hand, nohand = rigid_body_model("panda"), rigid_body_model("panda-nohand")
    assert hand.nominal_parameters()[60] == pytest.approx(0.735522 + 0.73 + 2 * 0.015)
    assert nohand.nominal_parameters()[60] == pytest.approx(0.735522)
    np.testing.assert_array_equal(hand.nominal_parameters()[:60], nohand.nominal_parameters()[:60])
    # pybullet_data's Panda has two prismatic fingers: locked, 7 arm joints remain
    pb = rigid_body_model("panda-pybullet")
    assert pb.n_joints == 7 and pb.pinocchio_model.nq == 7
    assert pb.link_names[-1] == "panda_link7"
    with pytest.raises(PdgpError, match="chain order"):
        RigidBodyModel(robot_urdf_path("panda"), joint_names=["panda_joint2", "panda_joint1"])
    with pytest.raises(PdgpError, match="no movable joints"):
        RigidBodyModel(robot_urdf_path("panda"), joint_names=["elbow"])


def test_friction_features_are_exported():
    qd = np.array([[0.1, -0.2]])
    np.testing.assert_allclose(friction_regressor(qd, 0.1)[0], [[0.1, 0, np.tanh(1.0), 0], [0, -0.2, 0, np.tanh(-2.0)]])


@pytest.mark.parametrize("name", ["panda", "panda-pybullet"])
def test_perturbed_urdf(name, tmp_path):
    src = robot_urdf_path(name)
    a = perturb_urdf(src, 7, tmp_path / "a.urdf")
    perturb_urdf(src, 7, tmp_path / "b.urdf")
    c = perturb_urdf(src, 8)
    assert (tmp_path / "a.urdf").read_text() == (tmp_path / "b.urdf").read_text() == a["urdf"]
    assert c["urdf"] != a["urdf"]
    assert "panda_hand" in a["removed_links"] and "panda_leftfinger" in a["removed_links"]
    factors = np.array(list(a["mass_factor"].values()))
    assert np.all((factors >= 0.7) & (factors <= 1.3)) and np.ptp(factors) > 0.1
    assert np.all(np.abs(np.array(list(a["com_shift"].values()))) <= 0.02)
    wrong = RigidBodyModel(tmp_path / "a.urdf", joint_names=pdgp.physics.robot.robot_spec(name)["joint_names"])
    # the URDF's own link inertials, read from the XML: body i of the wrong model is link i alone
    links = {lk.get("name"): lk.find("inertial") for lk in ET.parse(src).getroot().findall("link")}
    for i in range(1, 8):
        el, p = links[f"panda_link{i}"], wrong.nominal_parameters()[10 * (i - 1):10 * i]
        s, d = a["mass_factor"][f"panda_link{i}"], np.array(a["com_shift"][f"panda_link{i}"])
        assert p[0] == pytest.approx(s * float(el.find("mass").get("value")), rel=1e-12)
        com = np.array([float(v) for v in el.find("origin").get("xyz").split()]) + d
        np.testing.assert_allclose(p[1:4] / p[0], com, atol=1e-12)
    assert np.linalg.eigvalsh(wrong.pseudo_inertias())[:, 0].min() > 0  # still physically consistent
    with pytest.raises(PdgpError, match="seed"):
        perturb_urdf(src, -1)


def test_cli_robot_perturb(tmp_path, capsys):
    from pdgp import cli

    out = tmp_path / "panda-wrong.urdf"
    assert cli.main(["robot", "--perturb", "3", "--out", str(out)]) == 0
    assert "removed panda_hand, panda_leftfinger, panda_rightfinger" in capsys.readouterr().out
    assert out.read_text() == perturb_urdf(robot_urdf_path("panda"), 3)["urdf"]
    assert cli.main(["robot", "--perturb", "3"]) == 2
    assert "--out" in capsys.readouterr().err
