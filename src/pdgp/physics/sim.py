"""Torque-controlled stepping of the robot in PyBullet, for the closed-loop (control) experiment.

The simulator owns its own PyBullet client, separate from the Robot's model-query client. It
removes what PyBullet adds silently: the default velocity motors on every joint (which would
otherwise act as a strong brake) and the link damping of 0.04 (set to `damping`, 0 by default).
A TORQUE_CONTROL command lasts one physics step, so a torque held for a control period is re-sent
on every step. Effort limits are not enforced by PyBullet; they are clipped here and counted.

Friction: PyBullet has no joint friction of the shape real arms have, so when the robot has a
friction model (`robot.friction_model`, from `load_robot(name, friction=True)`) the simulator
applies it itself: at every physics step the joint receives the motor torque (the command, after
clipping) minus τ_f(q̇), q̇ the joint velocity at the start of the step (explicit in time, like
the rest of PyBullet's step). The motor torque therefore pays for friction, as on a real arm.
Without a friction model the stepping is exactly the frictionless code path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pdgp.errors import PdgpError
from pdgp.physics.robot import Robot, connect_pybullet, pybullet

# Motor force (N or N·m) that locks a held joint; far above what the arm's motion exerts on it.
HELD_JOINT_FORCE = 1e4


@dataclass(frozen=True)
class StepReport:
    """What happened during one control period."""

    applied: np.ndarray  # the motor torque actually applied (after clipping; friction not subtracted), (n,)
    saturated: np.ndarray  # bool (n,), joints whose command was clipped


class TorqueSimulator:
    """A fixed-base arm under pure torque control.

    Parameters
    ----------
    robot: the Robot whose URDF and limits are used.
    physics_dt: physics step in seconds (default 1 ms).
    damping: linear and angular link damping given to PyBullet (default 0: no hidden damping).
    clip_effort: clip commands to the robot's effort limits (default True).
    """

    def __init__(self, robot: Robot, physics_dt: float = 1e-3, damping: float = 0.0, clip_effort: bool = True):
        if not (physics_dt > 0 and np.isfinite(physics_dt)):
            raise PdgpError(f"physics_dt must be a positive number, got {physics_dt}")
        self.robot = robot
        self.physics_dt = float(physics_dt)
        self.clip_effort = bool(clip_effort)
        self._client, self._body = connect_pybullet(robot.urdf_path, robot.gravity_constant)
        pybullet.setPhysicsEngineParameter(fixedTimeStep=self.physics_dt, physicsClientId=self._client)
        self._joints = list(robot.joint_indices)
        for link in range(-1, pybullet.getNumJoints(self._body, physicsClientId=self._client)):
            pybullet.changeDynamics(
                self._body, link, linearDamping=float(damping), angularDamping=float(damping),
                jointDamping=0.0, physicsClientId=self._client,
            )
        # Release the default velocity motors: without this they hold every joint in place.
        pybullet.setJointMotorControlArray(
            self._body, self._joints, pybullet.VELOCITY_CONTROL,
            forces=[0.0] * len(self._joints), physicsClientId=self._client,
        )
        # Movable joints outside the arm (a gripper's fingers) are locked where the model
        # queries hold them, so the simulated arm is the rigid one M, c, g describe.
        self._held = list(robot.held_joints)
        if self._held:
            pybullet.setJointMotorControlArray(
                self._body, [j for j, _ in self._held], pybullet.POSITION_CONTROL,
                targetPositions=[p for _, p in self._held], forces=[HELD_JOINT_FORCE] * len(self._held),
                physicsClientId=self._client,
            )
        self._reset_held()
        self.time = 0.0

    def _reset_held(self) -> None:
        for j, p in self._held:
            pybullet.resetJointState(self._body, j, p, 0.0, physicsClientId=self._client)

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    def reset(self, q, qd=None) -> None:
        """Put the arm at configuration q with velocity qd (default zero); time restarts at 0."""
        q = np.asarray(q, dtype=float).reshape(-1)
        qd = np.zeros_like(q) if qd is None else np.asarray(qd, dtype=float).reshape(-1)
        if q.shape != (self.n_joints,) or qd.shape != (self.n_joints,):
            raise PdgpError(f"reset expects q and qd of shape ({self.n_joints},)")
        for j, qj, vj in zip(self._joints, q, qd):
            pybullet.resetJointState(self._body, j, float(qj), float(vj), physicsClientId=self._client)
        self._reset_held()
        self.time = 0.0

    def state(self):
        """(q, q̇) as two (n,) arrays."""
        states = pybullet.getJointStates(self._body, self._joints, physicsClientId=self._client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def apply(self, tau, duration: float) -> StepReport:
        """Hold torque tau for `duration` seconds (re-sent at every physics step)."""
        tau = np.asarray(tau, dtype=float).reshape(-1)
        if tau.shape != (self.n_joints,):
            raise PdgpError(f"tau must have shape ({self.n_joints},), got {tau.shape}")
        if not np.all(np.isfinite(tau)):
            raise PdgpError("tau contains NaN or inf")
        limit = self.robot.effort_limit
        saturated = np.abs(tau) > limit if self.clip_effort else np.zeros(self.n_joints, dtype=bool)
        applied = np.clip(tau, -limit, limit) if self.clip_effort else tau
        forces = [float(x) for x in applied]
        steps = max(1, int(round(duration / self.physics_dt)))
        friction = self.robot.friction_model
        for _ in range(steps):
            if friction is not None:
                # The joint sees the motor torque minus the friction at its current velocity.
                qd = np.array([st[1] for st in pybullet.getJointStates(self._body, self._joints,
                                                                      physicsClientId=self._client)])
                forces = [float(x) for x in applied - friction.torque(qd)]
            pybullet.setJointMotorControlArray(
                self._body, self._joints, pybullet.TORQUE_CONTROL, forces=forces, physicsClientId=self._client
            )
            pybullet.stepSimulation(physicsClientId=self._client)
        self.time += steps * self.physics_dt
        return StepReport(applied=applied, saturated=saturated)

    def close(self) -> None:
        if getattr(self, "_client", None) is not None:
            try:
                pybullet.disconnect(physicsClientId=self._client)
            except pybullet.error:
                pass
            self._client = None

    def __del__(self):
        self.close()
