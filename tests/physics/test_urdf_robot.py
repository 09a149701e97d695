"""Any arm from a URDF (issue 36): one reader for shipped robots and files, dynamics against Pinocchio,
the CLI end to end on a 3-joint arm written here and on the UR5, one clear error per bad file, and an
excitation within the file's limits."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import pdgp
from pdgp import cli
from pdgp.errors import PdgpError
from pdgp.physics.rigid_body import RigidBodyModel
from pdgp.physics.robot import robot_urdf_path
from pdgp.physics.urdf import ACCELERATION_PER_VELOCITY, inertia_margin_rule

# -- a 3-joint arm, written as a user would --------------------------------------------------------

LINK = """  <link name="{name}">
    <visual><geometry><mesh filename="package://nowhere/{name}.stl"/></geometry></visual>
    <inertial>
      <origin xyz="{com}" rpy="0 0 0"/>
      <mass value="{mass}"/>
      <inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>
    </inertial>
  </link>
"""
JOINT = """  <joint name="{name}" type="{kind}">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>
    <limit lower="-2.0" upper="2.5" velocity="{vel}" effort="{effort}"/>
  </joint>
"""
ARM3 = {
    "links": [("base", "0 0 0.05", 2.0, (0.01, 0.01, 0.01)), ("l1", "0 0 0.1", 1.5, (0.02, 0.02, 0.01)),
              ("l2", "0.15 0 0", 1.0, (0.004, 0.012, 0.012)), ("l3", "0.1 0 0", 0.5, (0.002, 0.004, 0.004))],
    "joints": [("j1", "base", "l1", "0 0 0.1", "0 0 0", "0 0 1", 2.0, 60.0),
               ("j2", "l1", "l2", "0 0 0.2", "1.5708 0 0", "0 0 1", 1.5, 40.0),
               ("j3", "l2", "l3", "0.3 0 0", "0 0 0", "0 0 1", 2.5, 20.0)],
}


def arm_urdf(links=None, joints=None, extra: str = "", kinds=None) -> str:
    links = ARM3["links"] if links is None else links
    joints = ARM3["joints"] if joints is None else joints
    kinds = kinds or {}
    text = '<?xml version="1.0"?>\n<robot name="arm3">\n'
    for name, com, mass, (ixx, iyy, izz) in links:
        text += LINK.format(name=name, com=com, mass=mass, ixx=ixx, iyy=iyy, izz=izz)
    for name, parent, child, xyz, rpy, axis, vel, effort in joints:
        text += JOINT.format(name=name, kind=kinds.get(name, "revolute"), parent=parent, child=child, xyz=xyz,
                             rpy=rpy, axis=axis, vel=vel, effort=effort)
    return text + extra + "</robot>\n"


@pytest.fixture(scope="module")
def arm3(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm3") / "arm3.urdf"
    path.write_text(arm_urdf())
    return path


def _dynamics_agree(robot, n_states=15, seed=0):
    """max |PyBullet − Pinocchio| of M, c, g over random states, relative to each quantity's scale."""
    rb = RigidBodyModel.from_robot(robot)
    rng = np.random.default_rng(seed)
    q = robot.random_configurations(n_states, rng)
    qd = rng.uniform(-1, 1, q.shape) * robot.velocity_limit
    zero = np.zeros_like(q)
    m_pb, m_pin = robot.mass_matrix(q), rb.mass_matrix(q)
    g_pb, g_pin = robot.gravity(q), rb.inverse_dynamics(q, zero, zero)
    c_pb, c_pin = robot.coriolis(q, qd), rb.inverse_dynamics(q, qd, zero) - g_pin
    return [np.abs(a - b).max() / max(1.0, np.abs(b).max()) for a, b in ((m_pb, m_pin), (c_pb, c_pin), (g_pb, g_pin))]


# -- one reader for every robot --------------------------------------------------------------------


def test_arm_ur5_and_panda_load_through_the_same_reader(arm3):
    arm = pdgp.load_robot(arm3)
    assert (arm.n_joints, arm.joint_names) == (3, ("j1", "j2", "j3"))
    np.testing.assert_array_equal(arm.lower, [-2.0] * 3)
    np.testing.assert_array_equal(arm.velocity_limit, [2.0, 1.5, 2.5])
    np.testing.assert_array_equal(arm.effort_limit, [60.0, 40.0, 20.0])
    np.testing.assert_allclose(arm.acceleration_limit, ACCELERATION_PER_VELOCITY * arm.velocity_limit)
    assert pdgp.load_robot("ur5").n_joints == 6
    # the shipped Panda's file given by path is the same robot as the Panda by name
    by_name, by_path = pdgp.load_robot("panda"), pdgp.load_robot(str(robot_urdf_path("panda")))
    assert by_path.joint_names == by_name.joint_names
    q = by_name.random_configurations(5, np.random.default_rng(1))
    np.testing.assert_array_equal(by_path.mass_matrix(q), by_name.mass_matrix(q))


def test_acceleration_rule_is_the_excitations_highest_harmonic():
    cfg = pdgp.ExcitationConfig()
    assert math.isclose(ACCELERATION_PER_VELOCITY, cfg.n_sines * cfg.omega_f, rel_tol=1e-12)


def test_inertia_margin_is_a_fifth_of_the_smallest_eigenvalue(arm3):
    arm = pdgp.load_robot(arm3)
    lam = arm.min_inertia_eigenvalue()
    assert arm.inertia_margin == inertia_margin_rule(lam)
    assert 0.15 * lam <= arm.inertia_margin <= 0.25 * lam  # a fifth, to one significant figure
    # the shipped robots' margins follow the same rule (the Panda's 1e-3 rounds 0.0009 up)
    for name in ("panda", "panda-nohand", "ur5"):
        robot = pdgp.load_robot(name)
        assert inertia_margin_rule(robot.min_inertia_eigenvalue()) == pytest.approx(robot.inertia_margin, rel=0.12)


@pytest.mark.parametrize("which", ["arm3", "ur5", "panda"])
def test_dynamics_agree_with_pinocchio(which, arm3):
    robot = pdgp.load_robot(arm3 if which == "arm3" else which)
    # both engines run the same recursions in float64: round-off only, far below 1e-8
    assert max(_dynamics_agree(robot)) < 1e-8


# -- the CLI end to end ----------------------------------------------------------------------------


def _run(argv):
    assert cli.main([str(a) for a in argv]) == 0, argv


@pytest.fixture(scope="module", params=["arm3", "ur5"])
def pipeline(request, arm3, tmp_path_factory):
    """simulate → fit (grey box, the robot's URDF as prior) → evaluate → verify → control, at small sizes."""
    robot = str(arm3) if request.param == "arm3" else "ur5"
    d = tmp_path_factory.mktemp(f"pipe_{request.param}")
    _run(["simulate", "--robot", robot, "--out", d / "data", "--quick", "--n-test", 1, "--n-control", 1])
    data = d / "data"
    # the grey box: the prior is the robot's own URDF; a LIP fit would add ~20 s of compilation per
    # robot, and the LIP models' n-independence is covered by their own tests
    _run(["fit", "--data", data / "train.npz", "--physics", "rigid-body", "--robot", robot, "--subset", 20,
          "--steps", 3, "--constraint-box", "limits", "--out", d / "gb.npz"])
    _run(["evaluate", "--model", d / "gb.npz", "--data", data / "test.npz", "--robot", robot, "--json", d / "gb.json"])
    _run(["verify", "--model", d / "gb.npz", "--probe", 200, "--box", "limits", "--robot", robot, "--json"])
    _run(["control", "--model", d / "gb.npz", "--data", data / "control.npz", "--robot", robot, "--seconds", 1,
          "--json", d / "control.json"])
    return robot, d


def test_pipeline_runs_end_to_end(pipeline):
    robot, d = pipeline
    n = pdgp.load_robot(robot).n_joints
    result = json.loads((d / "gb.json").read_text())
    assert len(result["nmse_percent"]) == n
    assert result["min_eig"]["fraction_nonpositive"] == 0  # the grey box's M̂ is PD by construction
    control = json.loads((d / "control.json").read_text())
    assert control["total"] == 1
    # another robot's limits for this model: one clear error
    other = "panda"  # 7 joints: neither the arm's 3 nor the UR5's 6
    assert cli.main(["verify", "--model", str(d / "gb.npz"), "--box", "limits", "--robot", other]) == 2
    assert cli.main(["evaluate", "--model", str(d / "gb.npz"), "--data", str(d / "data" / "test.npz"),
                     "--robot", other]) == 2


def test_excitation_respects_the_urdf_limits(pipeline):
    """Every simulated sample of every trajectory (train, test, control) lies within the file's
    position and velocity limits and the acceleration limit of the rule."""
    robot, d = pipeline
    r = pdgp.load_robot(robot)
    for part in ("train", "test", "control"):
        data = pdgp.load_dataset(d / "data" / f"{part}.npz")
        assert np.all(data.q >= r.lower) and np.all(data.q <= r.upper), part
        assert np.all(np.abs(data.qd) <= r.velocity_limit), part
        assert np.all(np.abs(data.qdd) <= r.acceleration_limit), part
    # and each draw uses its limits: some joint comes within 20 % of its binding limit
    span = np.maximum(np.abs(data.q - 0.5 * (r.lower + r.upper)) / (0.5 * (r.upper - r.lower)),
                      np.abs(data.qd) / r.velocity_limit).max()
    assert span > 0.8


# -- one clear error per bad file ------------------------------------------------------------------

NO_INERTIALS = arm_urdf().replace("<inertial>", "<!--").replace("</inertial>", "-->")
LINK_WITHOUT_INERTIAL = arm_urdf().replace(
    LINK.format(name="l2", com="0.15 0 0", mass=1.0, ixx=0.004, iyy=0.012, izz=0.012), '  <link name="l2"/>\n')
BAD = {
    "floating base": (arm_urdf(links=[("world", "0 0 0", 0.0, (0, 0, 0))] + ARM3["links"], extra=(
        '  <joint name="free" type="floating"><parent link="world"/><child link="base"/></joint>\n')), "floating base"),
    "prismatic in the chain": (arm_urdf(kinds={"j2": "prismatic"}), "joint j2 is prismatic"),
    "continuous": (arm_urdf(kinds={"j2": "continuous"}), "joint j2 is continuous"),
    "continuous at the tip": (arm_urdf(kinds={"j3": "continuous"}), "joint j3 is continuous"),
    "no inertials": (NO_INERTIALS, "no <inertial> on any link"),
    "a link without inertial": (LINK_WITHOUT_INERTIAL, "link l2 has no <inertial>"),
    "negative mass": (arm_urdf(links=ARM3["links"][:3] + [("l3", "0.1 0 0", -0.5, (0.002, 0.004, 0.004))]),
                      "link l3 has a non-physical inertial: mass"),
    "triangle inequality": (arm_urdf(links=ARM3["links"][:2] + [("l2", "0.15 0 0", 1.0, (0.001, 0.001, 0.012))]
                                     + ARM3["links"][3:]), "link l2 has a non-physical inertial"),
    "missing limits": (arm_urdf().replace('<limit lower="-2.0" upper="2.5" velocity="1.5" effort="40.0"/>', ""),
                       "joint j2 has no <limit>"),
    "missing velocity limit": (arm_urdf().replace('velocity="2.5" ', ""), "joint j3's <limit> lacks velocity"),
    "missing file": (None, "does not exist"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_urdf_gives_one_clear_error(case, tmp_path, capfd):
    text, match = BAD[case]
    path = tmp_path / "bad.urdf"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ValueError, match=match):  # PdgpError is a ValueError
        pdgp.load_robot(path)
    capfd.readouterr()
    out = tmp_path / "out"
    assert cli.main(["simulate", "--robot", str(path), "--out", str(out), "--quick"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match.split()[-1] in err[0], err
    assert not out.exists()


def test_a_name_that_is_neither_robot_nor_urdf_is_a_usage_error(capfd):
    assert cli.main(["robot", "--name", "kuka"]) == 2
    assert "or a URDF file's path" in capfd.readouterr().err
    with pytest.raises(PdgpError, match="unknown robot"):
        pdgp.load_robot("kuka")
    with pytest.raises(PdgpError, match="no friction model"):
        pdgp.load_robot("ur5", friction=True)


# -- the energy balance at rest (issue 36, item 6) -------------------------------------------------


def _trajectory_with_stops(robot, rate=100.0):
    """Moves between random waypoints (smoothstep, 1 s each) with a 0.5 s stop at every waypoint."""
    rng = np.random.default_rng(3)
    points = robot.random_configurations(4, rng, margin=0.3)
    s = np.linspace(0.0, 1.0, int(rate), endpoint=False)
    q, qd = [], []
    for a, b in zip(points[:-1], points[1:]):
        q.append(a + np.outer(3 * s**2 - 2 * s**3, b - a))
        qd.append(np.outer((6 * s - 6 * s**2) * 1.0, b - a))  # d/dt with t = s seconds
        q.append(np.repeat(b[None], int(rate / 2), axis=0))
        qd.append(np.zeros((int(rate / 2), robot.n_joints)))
    return np.concatenate(q), np.concatenate(qd)


def test_energy_balance_is_sound_at_rest(pipeline):
    """On a trajectory with stops (a third of its samples at rest), a model whose ĉ is exactly
    conservative balances to ≤ 1e-6: the true arm, and the grey box fitted without a residual and
    without friction (ĉ = Pinocchio's Coriolis term of π̂). The rest samples are counted, left out."""
    from pdgp.experiments.evaluation import ENERGY_BALANCE_MIN_SPEED, energy_balance
    from pdgp.models.greybox.estimator import GreyBoxInverseDynamics

    robot_arg, d = pipeline
    robot = pdgp.load_robot(robot_arg)
    q, qd = _trajectory_with_stops(robot)
    resting = int(np.count_nonzero(np.linalg.norm(qd, axis=1) < ENERGY_BALANCE_MIN_SPEED))
    assert resting >= len(q) // 3

    class Arm:
        inertia = staticmethod(robot.mass_matrix)
        coriolis = staticmethod(robot.coriolis)

    data = pdgp.load_dataset(d / "data" / "train.npz")
    greyboxes = [GreyBoxInverseDynamics(robot_arg, residual=r, friction_features=f, residual_steps=10,
                                        progress=False).fit(data, subset=20)
                 for r, f in (("none", False), ("rbf", False), ("rbf", True))]
    for model in [Arm] + greyboxes:
        balance = energy_balance(model, q, qd)
        assert balance["n_at_rest"] == resting
        # central difference of M̂ (relative error ~1e-9) and float64 round-off: far below 1e-6
        assert balance["max"] <= 1e-6, (model, balance)
    # the RBF residual's velocity part is its own term, not in ĉ: τ̂ = M̂q̈ + ĉ + ĝ + f̂ + r̂_v
    qdd = np.gradient(qd, 0.01, axis=0)
    for gb in greyboxes:
        M, c, g = gb.dynamics(q, qd)
        parts = np.einsum("bij,bj->bi", M, qdd) + c + g + gb.friction(qd) + gb.residual_torque(q, qd)
        tau = gb.predict(q, qd, qdd)
        np.testing.assert_allclose(parts, tau, rtol=0, atol=1e-9 * np.abs(tau).max())
        assert gb.has_residual == (gb.residual_Z_.shape[0] > 0)
    assert np.abs(greyboxes[1].residual_torque(q, qd)).max() > 0 and not np.any(greyboxes[0].residual_torque(q, qd))


def test_every_robot_option_takes_a_urdf_path():
    parser = cli.build_parser()
    for argv in (["robot", "--name"], ["simulate", "--out", "d", "--robot"], ["reproduce", "--out", "d", "--robot"],
                 ["fit", "--data", "x", "--out", "m", "--robot"], ["evaluate", "--model", "m", "--data", "x", "--robot"],
                 ["verify", "--model", "m", "--robot"], ["control", "--model", "m", "--data", "x", "--robot"]):
        args = parser.parse_args(argv + ["my_arm.URDF"])
        assert (args.name if argv[0] == "robot" else args.robot) == "my_arm.URDF"
