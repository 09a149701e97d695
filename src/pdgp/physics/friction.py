"""Joint friction models: pure functions on arrays, and the two models a robot's JSON can name.

Every model is per joint, τ_f,j = f_j(q̇_j): the torque the motor spends on friction at joint
velocity q̇_j (it opposes motion: f_j(q̇) q̇ ≥ 0 away from the offsets below).

* **"gaz"** — the identified friction of the Franka Emika Panda (Gaz, Cognetti, Oliva, Robuffo
  Giordano, De Luca, IEEE RA-L 4(4), 2019), a shifted sigmoid with zero friction at rest:

      τ_f,j(q̇_j) = φ1_j / (1 + exp(−φ2_j (q̇_j + φ3_j))) − φ1_j / (1 + exp(−φ2_j φ3_j)).

  Since 1/(1 + e^(−x)) = (1 + tanh(x/2))/2 this is ½ φ1_j [tanh(φ2_j (q̇_j + φ3_j)/2) − tanh(φ2_j φ3_j/2)]:
  a smooth Coulomb friction of level ≈ φ1_j/2, transition width 2/φ2_j, offset by φ3_j.

* **"viscous-coulomb"** — τ_f,j = f_v,j q̇_j + f_c,j tanh(q̇_j / v_s,j), v_s,j > 0 the smoothing
  velocity (v_s,j = 0: the discontinuous Coulomb term f_c,j sign(q̇_j)).

`friction_regressor` gives the linear features of the viscous-Coulomb model, τ_f = Y_f(q̇) φ with
φ = [f_v (n), f_c (n)], for identification (pdgp.physics.rigid_body).

Arrays: q̇ of shape (..., n) gives τ_f of shape (..., n); every parameter is an (n,) array (or a
scalar broadcast over the joints).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pdgp.errors import PdgpError

#: The friction models a robot's JSON may name in its "friction" entry ("model" key).
FRICTION_MODELS = ("gaz", "viscous-coulomb")


def _velocities(qd) -> np.ndarray:
    qd = np.asarray(qd, dtype=np.float64)
    if qd.ndim == 0:
        raise PdgpError("qd must have one entry per joint, shape (..., n)")
    if not np.all(np.isfinite(qd)):
        raise PdgpError("qd contains NaN or inf")
    return qd


def _parameter(name: str, value, n: int | None = None, nonnegative: bool = False) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim > 1 or (n is not None and arr.ndim == 1 and arr.size != n):
        raise PdgpError(f"friction parameter {name} must be a scalar or have {n} entries, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PdgpError(f"friction parameter {name} must be finite, got {arr.tolist()}")
    if nonnegative and np.any(arr < 0):
        raise PdgpError(f"friction parameter {name} must be non-negative, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def gaz_friction(qd, phi1, phi2, phi3) -> np.ndarray:
    """τ_f = φ1/(1 + exp(−φ2 (q̇ + φ3))) − φ1/(1 + exp(−φ2 φ3)), per joint (Gaz et al. 2019).

    Evaluated as ½ φ1 [tanh(φ2 (q̇ + φ3)/2) − tanh(φ2 φ3/2)], the same function without overflow.
    τ_f(0) = 0 exactly.
    """
    qd = _velocities(qd)
    phi1, phi2, phi3 = (np.asarray(p, dtype=np.float64) for p in (phi1, phi2, phi3))
    return 0.5 * phi1 * (np.tanh(0.5 * phi2 * (qd + phi3)) - np.tanh(0.5 * phi2 * phi3))


def coulomb_feature(qd, v_s) -> np.ndarray:
    """tanh(q̇/v_s) per joint; sign(q̇) where v_s = 0 (v_s ≥ 0, scalar or (n,))."""
    qd = _velocities(qd)
    v_s = np.asarray(v_s, dtype=np.float64)
    if np.any(v_s < 0) or not np.all(np.isfinite(v_s)):
        raise PdgpError(f"v_s must be finite and >= 0, got {v_s.tolist()}")
    safe = np.where(v_s > 0, v_s, 1.0)
    return np.where(v_s > 0, np.tanh(qd / safe), np.sign(qd))


def viscous_coulomb_friction(qd, viscous, coulomb, v_s) -> np.ndarray:
    """τ_f = f_v q̇ + f_c tanh(q̇ / v_s) per joint (sign(q̇) where v_s = 0)."""
    qd = _velocities(qd)
    return np.asarray(viscous, dtype=np.float64) * qd + np.asarray(coulomb, dtype=np.float64) * coulomb_feature(qd, v_s)


def friction_regressor(qd, v_s) -> np.ndarray:
    """Y_f(q̇), shape (..., n, 2n), with τ_f = Y_f φ for φ = [f_v,1 … f_v,n, f_c,1 … f_c,n].

    Y_f[..., j, j] = q̇_j (viscous), Y_f[..., j, n + j] = tanh(q̇_j / v_s,j) (Coulomb), zero elsewhere:
    joint j's friction depends on q̇_j only.
    """
    qd = _velocities(qd)
    n = qd.shape[-1]
    out = np.zeros(qd.shape + (2 * n,))
    j = np.arange(n)
    out[..., j, j] = qd
    out[..., j, n + j] = coulomb_feature(qd, v_s)
    return out


@dataclass(frozen=True, eq=False)
class GazFriction:
    """The "gaz" model with per-joint φ1 (N·m), φ2 (s/rad), φ3 (rad/s); `torque(qd)` gives τ_f."""

    phi1: np.ndarray
    phi2: np.ndarray
    phi3: np.ndarray
    source: str = ""

    def __post_init__(self):
        phi1 = _parameter("phi1", self.phi1, nonnegative=True)
        n = phi1.size if phi1.ndim else None
        object.__setattr__(self, "phi1", phi1)
        object.__setattr__(self, "phi2", _parameter("phi2", self.phi2, n, nonnegative=True))
        object.__setattr__(self, "phi3", _parameter("phi3", self.phi3, n))

    def torque(self, qd) -> np.ndarray:
        return gaz_friction(qd, self.phi1, self.phi2, self.phi3)

    def to_dict(self) -> dict:
        return {"model": "gaz", "phi1": self.phi1.tolist(), "phi2": self.phi2.tolist(),
                "phi3": self.phi3.tolist(), "source": self.source}


@dataclass(frozen=True, eq=False)
class ViscousCoulombFriction:
    """The "viscous-coulomb" model with per-joint f_v (N·m·s/rad), f_c (N·m), v_s (rad/s)."""

    viscous: np.ndarray
    coulomb: np.ndarray
    v_s: np.ndarray
    source: str = ""

    def __post_init__(self):
        viscous = _parameter("viscous", self.viscous, nonnegative=True)
        n = viscous.size if viscous.ndim else None
        object.__setattr__(self, "viscous", viscous)
        object.__setattr__(self, "coulomb", _parameter("coulomb", self.coulomb, n, nonnegative=True))
        object.__setattr__(self, "v_s", _parameter("v_s", self.v_s, n, nonnegative=True))

    def torque(self, qd) -> np.ndarray:
        return viscous_coulomb_friction(qd, self.viscous, self.coulomb, self.v_s)

    def to_dict(self) -> dict:
        return {"model": "viscous-coulomb", "viscous": self.viscous.tolist(), "coulomb": self.coulomb.tolist(),
                "v_s": self.v_s.tolist(), "source": self.source}


def friction_from_dict(spec: dict, n_joints: int | None = None):
    """A GazFriction or ViscousCoulombFriction from a robot JSON's "friction" entry.

    {"model": "gaz", "phi1": […], "phi2": […], "phi3": […]} or {"model": "viscous-coulomb",
    "viscous": […], "coulomb": […], "v_s": […]}, optionally with a "source" string.
    """
    if not isinstance(spec, dict) or spec.get("model") not in FRICTION_MODELS:
        raise PdgpError(f"friction must be an object whose model is one of {FRICTION_MODELS}, got {spec!r}")
    keys = ("phi1", "phi2", "phi3") if spec["model"] == "gaz" else ("viscous", "coulomb", "v_s")
    unknown = sorted(set(spec) - set(keys) - {"model", "source"})
    missing = [k for k in keys if k not in spec]
    if unknown or missing:
        raise PdgpError(f"friction model {spec['model']!r} needs {list(keys)}; missing {missing}, unknown {unknown}")
    cls = GazFriction if spec["model"] == "gaz" else ViscousCoulombFriction
    model = cls(*(spec[k] for k in keys), source=str(spec.get("source", "")))
    if n_joints is not None:
        for k in keys:
            arr = getattr(model, k)
            if arr.ndim == 1 and arr.size != n_joints:
                raise PdgpError(f"friction parameter {k} has {arr.size} entries; the robot has {n_joints} joints")
    return model


__all__ = [
    "FRICTION_MODELS",
    "GazFriction",
    "ViscousCoulombFriction",
    "coulomb_feature",
    "friction_from_dict",
    "friction_regressor",
    "gaz_friction",
    "viscous_coulomb_friction",
]
