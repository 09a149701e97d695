"""The grey box's read-outs: τ̂, M̂, ĉ, ĝ, f̂, the residual and `verify`, on the fitted parameters
(see :mod:`pdgp.models.greybox` for the formulas).

:class:`GreyBoxReadOuts` is mixed into :class:`~pdgp.models.greybox.estimator.GreyBoxInverseDynamics`.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from pdgp.errors import PdgpError
from pdgp.physics.friction import friction_regressor
from pdgp.physics.rigid_body import (
    N_LINK_PARAMETERS,
    pseudo_inertia,
)


def _finite_sum(x) -> bool:
    """Whether the float sum of x is finite: True means every entry is (an overflow says nothing)."""
    try:
        return math.isfinite(math.fsum(x))
    except OverflowError:
        return False


def _as_states(name, x, n):
    if type(x) is np.ndarray and x.shape == (n,) and x.dtype.char == "d" and _finite_sum(x):
        return x[None, :], True  # one finite state, the control-rate call (else: the full check below)
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise PdgpError(f"{name} must be a numeric array, got {type(x).__name__}") from None
    single = a.ndim == 1
    a = a[None, :] if single else a
    if a.ndim != 2 or a.shape[1] != n:
        raise PdgpError(f"{name} must have shape ({n},) or (Q, {n}), got {np.shape(x)}")
    if a.shape[0] == 0:
        raise PdgpError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise PdgpError(f"{name} contains NaN or inf")
    return a, single


def _same_rows(**arrays):
    if len({v.shape[0] for v in arrays.values()}) > 1:
        raise PdgpError("arguments must have the same number of rows: "
                        + ", ".join(f"{k}={v.shape[0]}" for k, v in arrays.items()))


class GreyBoxReadOuts:
    """The read-outs of a fitted grey box (mixed into GreyBoxInverseDynamics)."""

    def _rnea(self, q, qd, qdd):
        return np.stack([np.array(pin.rnea(self._pin, self._pin_data, q[k], qd[k], qdd[k])) for k in range(q.shape[0])])

    def _residual(self, q, qd):
        if self._rbf is None:
            return np.zeros_like(q)
        return self._rbf(q, qd)

    def _crba(self, x):
        """M(x; π̂) (n, n) at one state: Pinocchio's CRBA, symmetrised from the upper triangle it
        fills (a fresh array: Pinocchio's is a view into its workspace)."""
        M = np.array(pin.crba(self._pin, self._pin_data, x))
        lo, up = self._lower
        M[lo, up] = M[up, lo]
        return M

    def _rb_state(self, q, qd):
        """(M, c, g) of the parametric part at ONE state (n,): CRBA, generalised gravity and
        non-linear effects (c = nle − g)."""
        g = np.array(pin.computeGeneralizedGravity(self._pin, self._pin_data, q))
        return self._crba(q), pin.nonLinearEffects(self._pin, self._pin_data, q, qd) - g, g

    def _rb_inertia(self, q):
        """M(q; π̂) (Q, n, n) per row of q."""
        return self._crba(q[0])[None] if q.shape[0] == 1 else np.stack([self._crba(x) for x in q])

    def _rb_gravity(self, q):
        """g(q; π̂) (Q, n): Pinocchio's generalised gravity per row of q."""
        if q.shape[0] == 1:
            return np.array(pin.computeGeneralizedGravity(self._pin, self._pin_data, q[0]))[None]
        return np.stack([pin.computeGeneralizedGravity(self._pin, self._pin_data, x) for x in q])

    def _rb_nonlinear(self, q, qd):
        """c(q, q̇; π̂) + g(q; π̂) (Q, n): Pinocchio's non-linear effects per row."""
        return np.stack([pin.nonLinearEffects(self._pin, self._pin_data, x, v) for x, v in zip(q, qd)])

    def _friction(self, qd):
        if not np.any(self.phi_):
            return np.zeros_like(qd)
        return np.einsum("qjk,k->qj", friction_regressor(qd, self.coulomb_velocity_), self.phi_)

    def _states(self, **kw):
        self._require_fit()
        n = self._n
        out, single = [], None
        for name, x in kw.items():
            a, s = _as_states(name, x, n)
            single = s if single is None else single
            out.append(a)
        if any(a.shape[0] != out[0].shape[0] for a in out[1:]):
            _same_rows(**dict(zip(kw, out)))
        return out, single

    @staticmethod
    def _out(a, single):
        return a[0] if single else a

    def predict(self, q, qd, qdd) -> np.ndarray:
        """τ̂ = RNEA(q, q̇, q̈; π̂) + Φ(q̇) φ̂ + r̂(q, q̇), (Q, n) or (n,)."""
        (q, qd, qdd), single = self._states(q=q, qd=qd, qdd=qdd)
        out = self._rnea(q, qd, qdd) + self._friction(qd) + self._residual(q, qd)
        if self._lip is not None:
            out = out + np.asarray(self._lip.predict(q, qd, qdd))
        return self._out(out, single)

    def inertia(self, q) -> np.ndarray:
        """M̂(q) = M(q; π̂) by Pinocchio's CRBA (symmetric), (Q, n, n) or (n, n)."""
        (q,), single = self._states(q=q)
        out = self._rb_inertia(q)
        if self._lip is not None:
            out = out + np.asarray(self._lip.inertia(q))
        return self._out(out, single)

    def gravity(self, q) -> np.ndarray:
        """ĝ(q) = g(q; π̂) + r̂(q, 0)."""
        (q,), single = self._states(q=q)
        out = self._rb_gravity(q)
        if self._rbf is not None:
            out += self._rbf(q)
        if self._lip is not None:
            out = out + np.asarray(self._lip.gravity(q))
        return self._out(out, single)

    def coriolis(self, q, qd) -> np.ndarray:
        """ĉ(q, q̇) = c(q, q̇; π̂) (+ ĉ_LIP with residual "lip"): the conservative Coriolis and
        centrifugal term, q̇ᵀ(dM̂/dt − 2Ĉ)q̇ = 0. The residual's velocity part is `residual_torque`."""
        return self.dynamics(q, qd)[1]

    def residual_torque(self, q, qd) -> np.ndarray:
        """r̂(q, q̇) − r̂(q, 0): the RBF residual's velocity-dependent part, no Coriolis force (on a
        log without friction features it absorbs joint friction). τ̂ = M̂q̈ + ĉ + ĝ + f̂ + this; the
        controller feeds it forward as it does `friction` (`pdgp.experiments.control.model_residual`). Zeros
        for residual "none" and "lip"."""
        (q, qd), single = self._states(q=q, qd=qd)
        if self._rbf is None:
            return self._out(np.zeros_like(q), single)
        return self._out(self._rbf(q, qd) - self._rbf(q), single)

    @property
    def has_residual(self) -> bool:
        """Whether `residual_torque` can be non-zero (a fitted RBF residual)."""
        return self.residual_Z_.shape[0] > 0

    def dynamics(self, q, qd):
        """(M̂, ĉ, ĝ) with ĉ conservative (see `coriolis`; the residual's velocity part is
        `residual_torque`); a single state (n,) gives unbatched shapes."""
        (q, qd), single = self._states(q=q, qd=qd)
        if single:
            M, c, g = self._rb_state(q[0], qd[0])
        else:
            M, g = self._rb_inertia(q), self._rb_gravity(q)
            c = self._rb_nonlinear(q, qd) - g
        if self._rbf is not None:
            r = self._rbf(q)
            g += r[0] if single else r
        if self._lip is not None:
            M_l, c_l, g_l = self._lip.dynamics(q[0], qd[0]) if single else self._lip.dynamics(q, qd)
            M, c, g = M + np.asarray(M_l), c + np.asarray(c_l), g + np.asarray(g_l)
        return M, c, g

    def rigid_body_dynamics(self, q, qd):
        """(M(q; π̂), c(q, q̇; π̂), g(q; π̂)): the parametric part alone (c energy-conserving)."""
        (q, qd), single = self._states(q=q, qd=qd)
        z = np.zeros_like(q)
        g = self._rnea(q, z, z)
        c = self._rnea(q, qd, z) - g
        M = self._rb.mass_matrix(q, self.pi_)
        return (M[0], c[0], g[0]) if single else (M, c, g)

    def friction(self, qd) -> np.ndarray:
        """f̂(q̇) = Φ(q̇) φ̂ = f_v q̇ + f_c tanh(q̇ / v_s) (zeros without friction features)."""
        (qd,), single = self._states(qd=qd)
        return self._out(self._friction(qd), single)

    def pseudo_inertias(self) -> np.ndarray:
        """J_i(π̂) (n, 4, 4)."""
        self._require_fit()
        return pseudo_inertia(self.pi_.reshape(-1, N_LINK_PARAMETERS))

    def verify(self, probe: int = 1000, seed: int | None = None, box=None) -> dict:
        """Physical consistency of the fitted model (JSON-serialisable).

        inertia_pd_by_construction: every J_i(π̂) ≻ 0 and the residual has no kinetic part, so
        M̂(q) = M(q; π̂) ≻ 0 at every q. Also the per-link λ_min(J_i(π̂)), φ̂ ≥ 0, and λ_min(M̂) on a
        seeded probe of `probe` configurations in `box` (default: the training range).

        Residual "lip": M̂ = M(q; π̂) + M̂_LIP(q; α) has a kinetic residual, so
        inertia_pd_by_construction is False; ``inertia_pd_guarantee`` says what holds: "constraint
        points" (the joint solve converged: M̂(q_r) ⪰ εI at its points, ``constraint_min_eig``) or
        "none" (unconstrained, or the solve did not converge); the probe's λ_min(M̂) is the evidence
        between the points."""
        self._require_fit()
        if isinstance(probe, bool) or not isinstance(probe, (int, np.integer)) or probe < 1:
            raise PdgpError(f"probe must be a positive integer, got {probe!r}")
        lo, hi = self.training_range() if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
        if lo.shape != (self.n_joints,) or hi.shape != lo.shape or not np.all(hi >= lo):
            raise PdgpError(f"box must be (lower, upper) of shape ({self.n_joints},) with lower <= upper")
        rng = np.random.default_rng(self.seed if seed is None else int(seed))
        qs = lo + (hi - lo) * rng.random((int(probe), self.n_joints))
        lam_M = np.linalg.eigvalsh(self.inertia(qs))[:, 0]
        lam_J = np.linalg.eigvalsh(self.pseudo_inertias())[:, 0]
        lip = self._lip is not None
        extra = {}
        if lip:
            info = self.constraints_ or {}
            ok = bool(info) and bool(info.get("result", {}).get("succeeded"))
            extra = {"inertia_pd_guarantee": "constraint points" if ok else "none",
                     "constraints": info.get("points"), "constraint_margin": info.get("margin"),
                     "constraint_status": info.get("result", {}).get("status"),
                     "clarabel_status": info.get("result", {}).get("info", {}).get("clarabel_status")}
            if info.get("q_points"):
                extra["constraint_min_eig"] = float(np.linalg.eigvalsh(
                    self.inertia(np.asarray(info["q_points"], float)))[:, 0].min())
        else:
            extra = {"inertia_pd_guarantee": "construction" if np.all(lam_J > 0) else "none"}
        return {
            "inertia_pd_by_construction": bool(np.all(lam_J > 0)) and not lip,
            "residual_kinetic_part": lip,
            **extra,
            "min_pseudo_inertia_eig": float(lam_J.min()),
            "pseudo_inertia_min_eigs": lam_J.tolist(),
            "friction_nonnegative": bool(np.all(self.phi_ >= -1e-12)),
            "solver_status": self.fit_info_.get("solver_status"),
            "probe_size": int(probe), "probe_seed": int(self.seed if seed is None else seed),
            "probe_min_eig": float(lam_M.min()),
            "probe_nonpositive": int(np.count_nonzero(lam_M <= 0)),
        }
