"""pdgp: Gaussian-process inverse dynamics with physically consistent (positive definite) inertia.

JAX runs in float64 throughout. The flag is set here, before any array exists, without importing
JAX: the public names below are imported on first use (PEP 562), so ``import pdgp.cli`` (argument
parsing, ``--help``) loads neither JAX nor PyBullet.
"""

import importlib
import os
import sys

if "jax" in sys.modules:  # already imported by the caller: switch it now
    sys.modules["jax"].config.update("jax_enable_x64", True)
else:  # read by JAX when it is imported
    os.environ["JAX_ENABLE_X64"] = "1"

__version__ = "0.1.0"

from pdgp.errors import PdgpError  # noqa: E402

#: public name → the module that defines it (imported on first access)
_LAZY = {
    "Robot": "pdgp.physics.robot",
    "load_robot": "pdgp.physics.robot",
    "Dataset": "pdgp.data.dataset",
    "load_dataset": "pdgp.data.dataset",
    "save_dataset": "pdgp.data.dataset",
    "validate_arrays": "pdgp.data.dataset",
    "import_csv": "pdgp.data.log_import",
    "import_log": "pdgp.data.log_import",
    "ExcitationConfig": "pdgp.physics.excitation",
    "sample_excitation": "pdgp.physics.excitation",
    "simulate_datasets": "pdgp.physics.trajectories",
    "GPInverseDynamics": "pdgp.models.gp_estimator",
    "load_model": "pdgp.models.loader",
    "DeLaN": "pdgp.models.delan.estimator",
}

__all__ = ["PdgpError", *_LAZY, "__version__"]


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'pdgp' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
