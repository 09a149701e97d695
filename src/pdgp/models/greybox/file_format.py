"""The grey box's file format: one NPZ, no pickle, a JSON header (see :mod:`pdgp.models.greybox`).

:class:`GreyBoxFile` is the writing side of :class:`~pdgp.models.greybox.estimator.GreyBoxInverseDynamics`
(``save``); the reader is :func:`pdgp.models.greybox.estimator.load_greybox`.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import numpy as np

from pdgp.models.model_io import GREYBOX_FORMAT_NAME, split_header_arrays

FORMAT_NAME = GREYBOX_FORMAT_NAME
#: 2: residual "lip" (the embedded LIP model and the training torques); 3: the constraint points
#: (and any per-evaluation seconds of the fit) are NPZ arrays, not header lists
#: (pdgp.models.model_io.split_header_arrays); version-1 and -2 files still load
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
_LIP_ARRAYS = ("tau_train",)
_ARRAYS = ("pi", "phi", "pi_nominal", "pi_unconstrained", "phi_unconstrained", "prior_std", "noise_std",
           "residual_Z", "residual_alpha", "residual_params", "z_mean", "z_scale", "q_lower", "q_upper")




class GreyBoxFile:
    """The persistence of a fitted grey box (mixed into GreyBoxInverseDynamics)."""

    def _settings(self) -> dict:
        ns = self.noise_std
        return {"friction_features": bool(self.friction_features), "prior_width": self.prior_width,
                "friction_prior_width": self.friction_prior_width, "coulomb_velocity": self.coulomb_velocity,
                "noise_std": ns.tolist() if isinstance(ns, np.ndarray) else ns, "residual": self.residual,
                "residual_steps": int(self.residual_steps), "pseudo_inertia_margin": float(self.pseudo_inertia_margin),
                "seed": int(self.seed), "constraints": self.constraints,
                "constraint_margin": None if self.constraint_margin is None else float(self.constraint_margin)}

    def _float_arrays(self) -> dict:
        return {k: np.ascontiguousarray(getattr(self, k + "_"), dtype=np.float64) for k in _ARRAYS}

    @staticmethod
    def _checksum(arrays) -> str:
        h = hashlib.sha256()
        for k in _ARRAYS + _LIP_ARRAYS:
            if k in arrays:  # tau_train: residual "lip" only (format 2)
                h.update(arrays[k].tobytes())
        return h.hexdigest()

    def save(self, path) -> None:
        """Write the fitted model (NPZ + JSON header, the URDF's text included; no pickle)."""
        self._require_fit()
        from pdgp import __version__
        from pdgp.data.dataset import write_atomically

        arrays = self._float_arrays()
        extra = {}
        if self._lip is not None:
            from pdgp.models.model_io import save_model

            arrays["tau_train"] = np.ascontiguousarray(self.tau_train_, dtype=np.float64)
            with tempfile.TemporaryDirectory() as tmp:
                save_model(self.lip_, Path(tmp) / "residual_lip.npz")
                lip_bytes = (Path(tmp) / "residual_lip.npz").read_bytes()
            extra = {"residual_lip_sha256": hashlib.sha256(lip_bytes).hexdigest()}
        header = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "kind": "greybox",
                  "n_joints": self.n_joints, "joint_names": list(self._rb.joint_names),
                  "gravity": self._rb.gravity_constant, "coulomb_velocity": self.coulomb_velocity_,
                  "urdf_name": self._rb.urdf_path.name, "package_version": __version__,
                  "settings": self._settings(), "data_sha256": self._checksum(arrays), **extra}
        fit, constraints, record_arrays = split_header_arrays(self.fit_info_,
                                                              self.constraints_ if self._lip is not None else {})
        header["fit"] = fit
        if self._lip is not None:
            header["constraints"] = constraints
            arrays["residual_lip"] = np.frombuffer(lip_bytes, dtype=np.uint8)
        arrays.update(record_arrays)
        arrays["subset_index"] = np.asarray(self.subset_index_, dtype=np.int64)
        arrays["urdf"] = np.frombuffer(self._urdf_bytes, dtype=np.uint8)
        arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
        write_atomically(Path(path), lambda fh: np.savez(fh, **arrays))


__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "READABLE_VERSIONS", "GreyBoxFile"]
