"""Kernels: scalar functions of ONE pair of points (tinygp style).

Energy kernels (``LIPKernel``, ``RBFEnergyKernel``) are priors on the Lagrangian L = T − V;
:mod:`pdgp.operators` turns them into torque kernels and physical quantities. ``RBFKernel`` is the
paper's single-output torque baseline.
"""

from pdgp.kernels.lip import ChainLIPKernel, Features, LIPKernel, LIPWeights, features
from pdgp.kernels.rbf import RBFEnergyKernel, RBFKernel, rbf

__all__ = ["LIPKernel", "ChainLIPKernel", "LIPWeights", "Features", "features", "RBFKernel", "RBFEnergyKernel", "rbf"]
