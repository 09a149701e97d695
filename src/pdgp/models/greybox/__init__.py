"""The grey box: a physically consistent rigid-body + friction model and a residual GP.

See :mod:`pdgp.models.greybox.estimator` (``GreyBoxInverseDynamics``) for the model,
:mod:`~pdgp.models.greybox.cones` for the pseudo-inertia and friction cones, and
:mod:`~pdgp.models.greybox.lip_residual` for the LIP residual's joint constrained solve.
"""
