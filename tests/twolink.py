"""Analytic two-link planar arm (revolute joints, gravity in the plane), from first principles.

Links i = 1, 2: mass m_i, length l_i, centre of mass at distance r_i along the link, inertia I_i
about the centre of mass. Joint angles q1 (from the horizontal x axis) and q2 (relative). Gravity
acts along −y. With c2 = cos q2:

    M11 = I1 + I2 + m1 r1² + m2 (l1² + r2² + 2 l1 r2 c2)
    M12 = M21 = I2 + m2 (r2² + l1 r2 c2),   M22 = I2 + m2 r2²
    h = −m2 l1 r2 sin q2
    c = [h (2 q̇1 q̇2 + q̇2²), −h q̇1²]                  (Coriolis and centrifugal)
    g = [(m1 r1 + m2 l1) G cos q1 + m2 r2 G cos(q1 + q2),  m2 r2 G cos(q1 + q2)]
    T = ½ q̇ᵀ M q̇,   V = (m1 r1 + m2 l1) G sin q1 + m2 r2 G sin(q1 + q2)

so τ = M q̈ + c + g = d/dt ∂L/∂q̇ − ∂L/∂q with L = T − V. Pure numpy, vectorised over rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TwoLinkArm:
    m1: float = 1.0
    m2: float = 0.8
    l1: float = 0.5
    r1: float = 0.25
    r2: float = 0.2
    I1: float = 0.02
    I2: float = 0.015
    gravity: float = 9.81

    def inertia(self, q):
        q = np.atleast_2d(q)
        c2 = np.cos(q[:, 1])
        M = np.empty((q.shape[0], 2, 2))
        M[:, 0, 0] = self.I1 + self.I2 + self.m1 * self.r1**2 + self.m2 * (self.l1**2 + self.r2**2 + 2 * self.l1 * self.r2 * c2)
        M[:, 0, 1] = M[:, 1, 0] = self.I2 + self.m2 * (self.r2**2 + self.l1 * self.r2 * c2)
        M[:, 1, 1] = self.I2 + self.m2 * self.r2**2
        return M

    def coriolis(self, q, qd):
        q, qd = np.atleast_2d(q), np.atleast_2d(qd)
        h = -self.m2 * self.l1 * self.r2 * np.sin(q[:, 1])
        return np.stack([h * (2 * qd[:, 0] * qd[:, 1] + qd[:, 1] ** 2), -h * qd[:, 0] ** 2], axis=1)

    def gravity_torque(self, q):
        q = np.atleast_2d(q)
        G = self.gravity
        c1, c12 = np.cos(q[:, 0]), np.cos(q[:, 0] + q[:, 1])
        return np.stack([(self.m1 * self.r1 + self.m2 * self.l1) * G * c1 + self.m2 * self.r2 * G * c12,
                         self.m2 * self.r2 * G * c12], axis=1)

    def kinetic_energy(self, q, qd):
        qd = np.atleast_2d(qd)
        return 0.5 * np.einsum("ri,rij,rj->r", qd, self.inertia(q), qd)

    def potential_energy(self, q):
        q = np.atleast_2d(q)
        G = self.gravity
        return (self.m1 * self.r1 + self.m2 * self.l1) * G * np.sin(q[:, 0]) + self.m2 * self.r2 * G * np.sin(q[:, 0] + q[:, 1])

    def inverse_dynamics(self, q, qd, qdd):
        qdd = np.atleast_2d(qdd)
        return np.einsum("rij,rj->ri", self.inertia(q), qdd) + self.coriolis(q, qd) + self.gravity_torque(q)


def sample_states(n: int, seed: int, q_range=2.0, qd_range=1.5, qdd_range=3.0):
    """n random states (q, q̇, q̈) of the two-link arm, uniform in the given ranges."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-q_range, q_range, (n, 2))
    qd = rng.uniform(-qd_range, qd_range, (n, 2))
    qdd = rng.uniform(-qdd_range, qdd_range, (n, 2))
    return q, qd, qdd


def make_dataset(n: int, seed: int, noise: float = 0.0, arm: TwoLinkArm | None = None):
    """A pdgp Dataset of n random states of the arm, torques with optional Gaussian noise."""
    from pdgp.data.dataset import Dataset

    arm = arm or TwoLinkArm()
    q, qd, qdd = sample_states(n, seed)
    tau_true = arm.inverse_dynamics(q, qd, qdd)
    rng = np.random.default_rng(seed + 10_000)
    tau = tau_true + noise * rng.standard_normal(tau_true.shape)
    return Dataset(q=q, qd=qd, qdd=qdd, tau=tau, tau_true=tau_true, t=np.arange(n) * 0.01,
                   traj=np.zeros(n, dtype=np.int64))
