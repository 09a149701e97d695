"""The GP machinery (layer 2, with :mod:`pdgp.kernels`): what every GP model is built from.

:mod:`~pdgp.gp.exact` (exact GP regression: Cholesky, posterior, NLL, training),
:mod:`~pdgp.gp.objective` (the fit's NLL and gradient, compiled once per shape),
:mod:`~pdgp.gp.posterior` (the immutable fitted posterior), :mod:`~pdgp.gp.operators` (the
Lagrange operator: torque kernels, M̂, ĉ, ĝ, T̂, V̂ from an energy kernel),
:mod:`~pdgp.gp.subset` (the informative training subset) and :mod:`~pdgp.gp.sparse` (the
inducing-point model).
"""
