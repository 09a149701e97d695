"""Kernels: the torque-kernel protocol (:mod:`pdgp.kernels.base`) and its implementations.

Energy kernels (``LIPKernel``, ``ChainLIPKernel``, ``RBFEnergyKernel``, or your own
:class:`EnergyKernel` subclass) are priors on the Lagrangian L = T − V; :mod:`pdgp.gp.operators`
turns them into torque kernels and physical quantities. ``RBFKernel`` is the paper's per-joint
torque baseline. ``SumKernel`` adds torque-only terms (e.g. friction) to any kernel. Names are
registered in :mod:`pdgp.kernels.registry`. Attributes are imported on first use, so importing
the registry does not import JAX.
"""

import importlib

_LAZY = {
    "Kernel": "pdgp.kernels.base",
    "EnergyKernel": "pdgp.kernels.base",
    "TorqueTerm": "pdgp.kernels.base",
    "SumKernel": "pdgp.kernels.base",
    "LIPKernel": "pdgp.kernels.lip",
    "ChainLIPKernel": "pdgp.kernels.lip_chain",
    "LIPWeights": "pdgp.kernels.lip",
    "Features": "pdgp.kernels.lip",
    "features": "pdgp.kernels.lip",  # a function: the module is kernels.point_features (no name clash)
    "RBFKernel": "pdgp.kernels.rbf",
    "RBFEnergyKernel": "pdgp.kernels.rbf",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'pdgp.kernels' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
