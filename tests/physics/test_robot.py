"""The simulated Panda against independent references: its own identities, finite differences and
the forward dynamics it implies."""

import numpy as np
import pytest

import pdgp
from pdgp.errors import PdgpError
from pdgp.physics.sim import TorqueSimulator


@pytest.fixture(scope="module")
def robot():
    return pdgp.load_robot("panda")


@pytest.fixture(scope="module")
def states(robot):
    rng = np.random.default_rng(1)
    n = 1000
    q = robot.random_configurations(n, rng)
    qd = rng.uniform(-1, 1, (n, 7)) * robot.velocity_limit
    qdd = rng.uniform(-1, 1, (n, 7)) * robot.acceleration_limit
    return q, qd, qdd


def test_facts_are_a_realistic_panda(robot):
    assert robot.n_joints == 7
    assert robot.joint_names[0] == "panda_joint1"
    np.testing.assert_allclose(robot.upper[:4], [2.8973, 1.7628, 2.8973, -0.0698])
    np.testing.assert_allclose(robot.effort_limit, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_allclose(robot.velocity_limit, [2.175] * 4 + [2.61] * 3)
    assert robot.acceleration_limit.shape == (7,)
    assert robot.gravity_constant == 9.81
    assert robot.urdf_path.exists()
    # Not pybullet_data's placeholder model: realistic, distinct link masses are in effect.
    import pybullet

    masses = [pybullet.getDynamicsInfo(robot._body, j, physicsClientId=robot._client)[0] for j in robot.joint_indices]
    np.testing.assert_allclose(masses, [4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522])
    inertias = [pybullet.getDynamicsInfo(robot._body, j, physicsClientId=robot._client)[2] for j in robot.joint_indices]
    assert not np.allclose(inertias, 0.1)


def test_mass_matrix_symmetric_positive_definite(robot, states):
    q = states[0]
    m = robot.mass_matrix(q)
    assert m.shape == (1000, 7, 7)
    np.testing.assert_allclose(m, np.swapaxes(m, 1, 2), atol=1e-12)
    assert np.linalg.eigvalsh(m).min() > 1e-4


def test_inverse_dynamics_decomposes(robot, states):
    q, qd, qdd = states
    q, qd, qdd = q[:300], qd[:300], qdd[:300]
    tau = robot.inverse_dynamics(q, qd, qdd)
    m = robot.mass_matrix(q)
    recon = np.einsum("nij,nj->ni", m, qdd) + robot.coriolis(q, qd) + robot.gravity(q)
    np.testing.assert_allclose(tau, recon, atol=1e-9, rtol=0)
    np.testing.assert_allclose(robot.gravity(q), robot.inverse_dynamics(q, 0 * q, 0 * q), atol=1e-12)


def test_coriolis_is_quadratic_in_velocity(robot, states):
    q, qd, _ = states
    q, qd = q[:200], qd[:200]
    np.testing.assert_allclose(robot.coriolis(q, 2 * qd), 4 * robot.coriolis(q, qd), atol=1e-9)
    np.testing.assert_allclose(robot.coriolis(q, -qd), robot.coriolis(q, qd), atol=1e-9)


def test_mass_matrix_matches_finite_differences_in_acceleration(robot, states):
    q, qd, qdd = (a[:20] for a in states)
    h = 1e-3
    for k in range(len(q)):
        cols = []
        for j in range(7):
            e = np.zeros(7)
            e[j] = h
            cols.append((robot.inverse_dynamics(q[k], qd[k], qdd[k] + e) - robot.inverse_dynamics(q[k], qd[k], qdd[k] - e)) / (2 * h))
        np.testing.assert_allclose(np.stack(cols, axis=1), robot.mass_matrix(q[k]), atol=1e-8)


def test_coriolis_is_the_christoffel_form_of_the_mass_matrix(robot, states):
    """c = Ṁq̇ − ½ ∂(q̇ᵀMq̇)/∂q, with both derivatives of the simulator's M by central finite
    differences: PyBullet's Coriolis vector (RNEA at q̈ = 0 minus g) against its mass matrix (CRBA),
    two routes that share no code. Passivity follows: q̇ᵀ(Ṁ − 2C)q̇ = 0."""
    q, qd, _ = (a[:6] for a in states)
    h = 1e-5
    for qk, vk in zip(q, qd):
        M_dot = (robot.mass_matrix(qk + h * vk) - robot.mass_matrix(qk - h * vk)) / (2 * h)
        grad_E = np.array([vk @ (robot.mass_matrix(qk + h * e) - robot.mass_matrix(qk - h * e)) @ vk / (2 * h)
                           for e in np.eye(7)])
        c = robot.coriolis(qk, vk)
        np.testing.assert_allclose(c, M_dot @ vk - 0.5 * grad_E, atol=1e-6)
        assert abs(vk @ (M_dot @ vk - 2 * c)) < 1e-6


def test_gravity_matches_finite_differences_of_potential_energy(robot):
    """g = ∂V/∂q, with V from link masses and centre-of-mass heights: a route independent of RNEA."""
    import pybullet

    rng = np.random.default_rng(3)
    client, body = robot._client, robot._body
    masses = [pybullet.getDynamicsInfo(body, j, physicsClientId=client)[0] for j in range(pybullet.getNumJoints(body, physicsClientId=client))]

    def potential(qk):
        for j, v in zip(robot.joint_indices, qk):
            pybullet.resetJointState(body, j, float(v), 0.0, physicsClientId=client)
        heights = [pybullet.getLinkState(body, j, physicsClientId=client)[0][2] for j in range(len(masses))]
        return robot.gravity_constant * float(np.dot(masses, heights))

    h = 1e-5
    for qk in robot.random_configurations(5, rng):
        grad = np.array([(potential(qk + h * e) - potential(qk - h * e)) / (2 * h) for e in np.eye(7)])
        np.testing.assert_allclose(robot.gravity(qk), grad, atol=1e-6)


def test_single_state_shapes(robot):
    q = 0.5 * (robot.lower + robot.upper)
    assert robot.mass_matrix(q).shape == (7, 7)
    assert robot.inverse_dynamics(q, q * 0, q * 0).shape == (7,)
    assert robot.coriolis(q, q * 0).shape == (7,)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros(6), "shape"),
        (np.zeros((3, 8)), "shape"),
        (np.full(7, np.nan), "NaN"),
        (np.full((2, 7), np.inf), "NaN"),
    ],
)
def test_bad_states_are_rejected(robot, bad, match):
    with pytest.raises(PdgpError, match=match):
        robot.mass_matrix(bad)


def test_mismatched_rows_rejected(robot):
    with pytest.raises(PdgpError, match="same number of rows"):
        robot.inverse_dynamics(np.zeros((3, 7)), np.zeros((2, 7)), np.zeros((3, 7)))


def test_unknown_robot():
    with pytest.raises(PdgpError, match="unknown robot"):
        pdgp.load_robot("kuka")


@pytest.mark.parametrize("name", ["panda", "panda-pybullet"])
def test_free_fall_from_rest_matches_forward_dynamics(name):
    """Zero torque from rest: the simulator's trajectory agrees with integrating M⁻¹(τ − c − g).

    For pybullet_data's Panda this also checks that the simulator locks the finger joints where
    the model queries hold them."""
    robot = pdgp.load_robot(name)
    q0 = np.array([0.3, -0.4, 0.2, -1.8, 0.1, 1.4, 0.2])
    dt, steps = 1e-3, 100
    sim = TorqueSimulator(robot, physics_dt=dt)
    sim.reset(q0)
    q, qd = q0.copy(), np.zeros(7)
    for _ in range(steps):
        sim.apply(np.zeros(7), dt)
        # Semi-implicit Euler with RK-quality dynamics: the same integrator PyBullet uses.
        qd = qd + dt * robot.forward_dynamics(q, qd, np.zeros(7))
        q = q + dt * qd
    q_sim, qd_sim = sim.state()
    assert np.abs(q_sim - q0).max() > 1e-3  # it did move
    np.testing.assert_allclose(q_sim, q, atol=2e-4)
    np.testing.assert_allclose(qd_sim, qd, atol=5e-3)
    import pybullet

    held = pybullet.getJointStates(sim._body, [j for j, _ in robot.held_joints], physicsClientId=sim._client) or []
    np.testing.assert_allclose([s[0] for s in held], [p for _, p in robot.held_joints], atol=1e-6)
    sim.close()


def test_simulator_holds_torque_and_clips(robot):
    sim = TorqueSimulator(robot, physics_dt=1e-3)
    q0 = 0.5 * (robot.lower + robot.upper)
    sim.reset(q0)
    # Gravity compensation holds the arm still: no hidden motors or damping needed.
    for _ in range(50):
        q, qd = sim.state()
        sim.apply(robot.gravity(q) + robot.coriolis(q, qd), 0.01)
    q, _ = sim.state()
    assert np.abs(q - q0).max() < 1e-3
    report = sim.apply(np.full(7, 1000.0), 0.001)
    assert report.saturated.all()
    np.testing.assert_allclose(report.applied, robot.effort_limit)
    sim.close()
