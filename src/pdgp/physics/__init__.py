"""Physics, the bottom layer beside :mod:`pdgp.data`: robot models and what they simulate.

:mod:`~pdgp.physics.robot` (``Robot``, ``load_robot``: Pinocchio dynamics and PyBullet),
:mod:`~pdgp.physics.urdf` (reading a URDF arm), :mod:`~pdgp.physics.rigid_body` (the parametric
rigid-body model, its regressor and pseudo-inertias), :mod:`~pdgp.physics.friction` (joint friction
laws), :mod:`~pdgp.physics.sim` (the PyBullet simulator), :mod:`~pdgp.physics.excitation` (the
excitation trajectories), :mod:`~pdgp.physics.trajectories` (the simulated datasets) and
:mod:`~pdgp.physics.sensor_log` (simulated sensor logs). The robots' files are package data under
``pdgp/robots/``.
"""
