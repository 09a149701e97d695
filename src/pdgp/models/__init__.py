"""The models (layer 4): estimators built on the GP machinery, the kernels and the constraints.

:mod:`~pdgp.models.gp_estimator` (``GPInverseDynamics``, its settings and read-outs) with
:mod:`~pdgp.models.gp_training` (its fit), :mod:`~pdgp.models.model_io` (the GP model file format
and the archive helpers every kind shares), :mod:`~pdgp.models.greybox` (the grey box: rigid body +
friction + residual GP), :mod:`~pdgp.models.delan` (Deep Lagrangian Networks) and, at the top of the
layer, :mod:`~pdgp.models.loader` (``pdgp.load_model``, one reader for every kind).
"""
