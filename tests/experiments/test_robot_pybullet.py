"""The second shipped robot, pybullet_data's own Panda (placeholder inertias, diag 0.1 kg·m²): the
paper's PyBullet setup. Its two finger joints are movable in the URDF; the model queries hold them
at mid-range and the simulator locks them there (checked by the free-fall test in test_robot.py)."""

import numpy as np
import pybullet
import pytest

import pdgp
from pdgp.experiments.control import run_feedback_linearisation, true_dynamics

from test_control import TRUE_MODEL_ERROR_BOUND, _reference


@pytest.fixture(scope="module")
def robot():
    return pdgp.load_robot("panda-pybullet")


def test_facts_are_pybullet_datas_placeholder_panda(robot):
    assert robot.name == "panda-pybullet"
    assert robot.n_joints == 7
    assert robot.facts()["n_movable_joints_in_urdf"] == 9
    assert "pybullet_data" in str(robot.urdf_path)
    held = robot.held_joints
    limits = [pybullet.getJointInfo(robot._body, j, physicsClientId=robot._client)[8:10] for j, _ in held]
    assert len(held) == 2 and all(abs(p - 0.5 * (lo + hi)) < 1e-12 for (_, p), (lo, hi) in zip(held, limits))
    inertias = [pybullet.getDynamicsInfo(robot._body, j, physicsClientId=robot._client)[2] for j in robot.joint_indices]
    np.testing.assert_allclose(inertias, 0.1)
    np.testing.assert_allclose(robot.effort_limit, [87, 87, 87, 87, 12, 12, 12])


def test_dynamics_decompose_and_inertia_far_exceeds_the_real_pandas(robot):
    rng = np.random.default_rng(3)
    q = robot.random_configurations(200, rng)
    qd = rng.uniform(-1, 1, q.shape) * robot.velocity_limit
    qdd = rng.uniform(-1, 1, q.shape) * robot.acceleration_limit
    m = robot.mass_matrix(q)
    np.testing.assert_allclose(m, np.swapaxes(m, 1, 2), atol=1e-12)
    recon = np.einsum("nij,nj->ni", m, qdd) + robot.coriolis(q, qd) + robot.gravity(q)
    np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), recon, atol=1e-9, rtol=0)
    # The placeholder inertias make even the last link's M entry ≥ 0.1 kg·m².
    assert np.diagonal(m, axis1=1, axis2=2)[:, 6].min() > 0.1 - 1e-9
    assert np.linalg.eigvalsh(m)[:, 0].min() > 5 * np.linalg.eigvalsh(pdgp.load_robot("panda").mass_matrix(q))[:, 0].max()


def test_true_model_tracks(robot):
    runs = run_feedback_linearisation(true_dynamics(robot), robot, [_reference(robot)], progress=False)
    assert runs[0].succeeded
    assert runs[0].abs_error_max < TRUE_MODEL_ERROR_BOUND


def test_cli_lists_every_shipped_robot(capsys):
    from pdgp import cli
    from pdgp.cli import args
    from pdgp.physics.robot import ROBOTS

    assert args.ROBOT_NAMES == ROBOTS
    assert cli.main(["robot", "--name", "panda-pybullet", "--json"]) == 0
    assert '"n_movable_joints_in_urdf": 9' in capsys.readouterr().out
    assert cli.main(["control", "--model", "true", "--data", "x.npz", "--robot", "kuka"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "or a URDF file's path" in err[0]


@pytest.mark.parametrize("name", ["panda", "panda-nohand", "panda-pybullet"])
def test_inertia_margin_is_a_fifth_of_the_true_minimum(name):
    """Each shipped robot's default ε follows the documented rule: about λ_min(M)/5 over the ranges."""
    r = pdgp.load_robot(name)
    q = r.random_configurations(2000, np.random.default_rng(0))
    lam_min = np.linalg.eigvalsh(r.mass_matrix(q))[:, 0].min()
    assert lam_min / 8 <= r.inertia_margin <= lam_min / 3
    assert r.facts()["inertia_margin"] == r.inertia_margin

