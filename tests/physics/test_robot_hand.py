"""The identified Panda with and without the Franka hand: what each URDF carries on link 7, and the
gravity torque the hand's weight adds, against the hand's weight pushed through the arm's
kinematics."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

import pdgp
from pdgp.physics.robot import pybullet, robot_urdf_path

# Gaz et al. (RA-L 2019), identified link 7: mass, centre of mass, inertia about the centre of mass
LINK7_MASS = 0.735522
LINK7_COM = [0.010517, -0.004252, 0.061597]
LINK7_INERTIA = {"ixx": 0.012516, "ixy": -0.000428, "ixz": -0.001196, "iyy": 0.010027, "iyz": -0.000741, "izz": 0.004815}
HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


def _links(name):
    return {lk.get("name"): lk for lk in ET.parse(robot_urdf_path(name)).getroot().findall("link")}


def test_nohand_link7_is_the_identified_link_and_nothing_else():
    links = _links("panda-nohand")
    assert set(links) == {f"panda_link{i}" for i in range(8)}
    inertial = links["panda_link7"].find("inertial")
    assert float(inertial.find("mass").get("value")) == LINK7_MASS
    assert [float(v) for v in inertial.find("origin").get("xyz").split()] == LINK7_COM
    assert {k: float(v) for k, v in inertial.find("inertia").attrib.items()} == LINK7_INERTIA
    # every arm link is the hand model's, byte for byte
    hand = _links("panda")
    for i in range(8):
        assert ET.tostring(links[f"panda_link{i}"]) == ET.tostring(hand[f"panda_link{i}"])
    assert set(HAND_LINKS) <= set(hand)


def _hand_gravity_torque(robot, q):
    """Σ over the hand's parts of m g e_z · (z_j × (p − o_j)) per arm joint j: ∂V/∂q_j of the hand's
    weight, from PyBullet's forward kinematics only (link frames and centres of mass)."""
    c, b = robot._client, robot._body
    for j, qj in zip(robot.joint_indices, q):
        pybullet.resetJointState(b, j, float(qj), 0.0, physicsClientId=c)
    names = {pybullet.getJointInfo(b, j, physicsClientId=c)[12].decode(): j
             for j in range(pybullet.getNumJoints(b, physicsClientId=c))}
    tau = np.zeros(robot.n_joints)
    for part in HAND_LINKS:
        idx = names[part]
        mass = pybullet.getDynamicsInfo(b, idx, physicsClientId=c)[0]
        p = np.array(pybullet.getLinkState(b, idx, computeForwardKinematics=True, physicsClientId=c)[0])
        for k, j in enumerate(robot.joint_indices):
            st = pybullet.getLinkState(b, j, computeForwardKinematics=True, physicsClientId=c)
            o = np.array(st[4])  # the joint's child link frame: origin on the joint axis
            x, y, zq, w = st[5]  # the frame's z axis (the URDF axis "0 0 1") from its quaternion
            z = np.array([2 * (x * zq + w * y), 2 * (y * zq - w * x), 1 - 2 * (x * x + y * y)])
            tau[k] += mass * robot.gravity_constant * np.cross(z, p - o)[2]
    return tau


def test_hand_gravity_is_the_hands_weight_through_the_kinematics():
    hand, nohand = pdgp.load_robot("panda"), pdgp.load_robot("panda-nohand")
    q = hand.random_configurations(20, np.random.default_rng(0))
    diff = hand.gravity(q) - nohand.gravity(q)
    expected = np.stack([_hand_gravity_torque(hand, qk) for qk in q])
    # getLinkState's poses carry single-precision rounding (~1e-7 m): 1e-5 N·m on torques of ~1 N·m
    np.testing.assert_allclose(diff, expected, rtol=0, atol=1e-5)
    rms = np.sqrt((diff**2).mean(0))
    assert rms[0] < 1e-9 and rms[1] > 2.0 and rms[3] > 1.0  # joint 1 is vertical; 2 and 4 carry the hand
    # inertia: the hand adds a positive semi-definite M_hand(q), so M grows
    lam = np.linalg.eigvalsh(hand.mass_matrix(q) - nohand.mass_matrix(q))
    assert lam.min() > -1e-10


@pytest.mark.parametrize("name, words", [("panda", ["hand", "welded to link 7", "Gaz"]),
                                         ("panda-nohand", ["without a hand", "nothing attached to link 7", "Gaz"])])
def test_pdgp_robot_describes_each_truthfully(name, words, capsys):
    from pdgp import cli

    assert cli.main(["robot", "--name", name]) == 0
    out = capsys.readouterr().out
    assert all(w in out for w in words), out
    assert pdgp.load_robot(name).facts()["description"] in out
