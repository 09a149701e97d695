"""What every constrained solver returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

STATUSES = ("converged", "infeasible", "iteration_limit", "failed")


@dataclass(frozen=True)
class Certificate:
    """Optimality (or infeasibility) certificate of the convex route, in the reported scaling.

    For an optimum: dual multipliers Λ_r ⪰ 0 give the dual objective, a lower bound on every
    feasible objective (weak duality), so ``duality_gap = primal_objective − dual_objective`` bounds
    how far the returned α can be from the global optimum. ``primal_residual`` is the verified max
    violation over all blocks, ``dual_residual`` the most negative eigenvalue of any Λ_r (clipped to
    zero before the dual objective is evaluated), ``stationarity_residual`` the relative mismatch
    between α − α* and the step the multipliers imply.

    For infeasibility (``kind == "infeasibility"``): Λ_r ⪰ 0 with Σ_r A_r*(Λ_r) ≈ 0 on range(K) and
    Σ_r ⟨Λ_r, εI − M̂_r(α*)⟩ > 0 (Farkas); ``dual_objective`` holds that positive value f for the
    unit-norm Λ and ``stationarity_residual`` the norm ρ of Σ_r A_r*(Λ_r) in whitened coordinates.
    Then no α with J(α) − J(α*) < (f/ρ)² is feasible; the message prints that bound.
    """

    kind: str
    primal_objective: float
    dual_objective: float
    duality_gap: float
    primal_residual: float
    dual_residual: float
    stationarity_residual: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "primal_objective": _num(self.primal_objective),
            "dual_objective": _num(self.dual_objective),
            "duality_gap": _num(self.duality_gap),
            "primal_residual": _num(self.primal_residual),
            "dual_residual": _num(self.dual_residual),
            "stationarity_residual": _num(self.stationarity_residual),
        }


@dataclass(frozen=True)
class ConstraintResult:
    """Outcome of one constrained solve. The status is decided by verification, not by the solver.

    Attributes:
        status: "converged", "infeasible", "iteration_limit" or "failed".
        alpha: the returned coefficients (P,) -- the best iterate even when not converged.
        objective_before: J at α* (the unconstrained posterior), in ``objective_scaling``.
        objective_after: J at ``alpha``.
        objective_scaling: which objective is reported (paper scaling when the noise is constant).
        max_violation: max_r max(0, ε − λ_min(M̂_r(alpha))), by eigen-decomposition of every block.
        min_eig: min_r λ_min(M̂_r(alpha)) (inf with no blocks).
        min_eig_before: the same at α*.
        n_active: blocks with λ_min within ``active_tol`` of ε at ``alpha``.
        n_constraints: number of constraint blocks N_c.
        iterations: solver iterations (for the SDP: interior-point iterations over all rounds).
        wall_time_s: wall-clock time of the solve.
        solver: "sdp", "ipopt-minors" or "ipopt-eig" (the grey box's joint solve: "clarabel").
        margin: ε.
        message: a human-readable account of what happened.
        certificate: the SDP's duality certificate (None for Ipopt).
        info: solver-specific extras (JSON-serialisable), e.g. active-set rounds.
    """

    status: str
    alpha: np.ndarray
    objective_before: float
    objective_after: float
    objective_scaling: str
    max_violation: float
    min_eig: float
    min_eig_before: float
    n_active: int
    n_constraints: int
    iterations: int
    wall_time_s: float
    solver: str
    margin: float
    message: str = ""
    certificate: Certificate | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {self.status!r}")

    @property
    def succeeded(self) -> bool:
        """True only for a verified converged solve."""
        return self.status == "converged"

    @property
    def variables(self) -> np.ndarray:
        """The solve's variable vector, on which adaptive placement evaluates M̂ (its maps' last
        axis): ``alpha`` here; z = [θ, α] for the grey box's joint solve
        (:class:`pdgp.models.greybox.lip_residual.JointSolveResult`)."""
        return self.alpha

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (alpha left out)."""
        return {
            "status": self.status,
            "succeeded": self.succeeded,
            "solver": self.solver,
            "objective_before": _num(self.objective_before),
            "objective_after": _num(self.objective_after),
            "objective_scaling": self.objective_scaling,
            "max_violation": _num(self.max_violation),
            "min_eig": _num(self.min_eig),
            "min_eig_before": _num(self.min_eig_before),
            "n_active": int(self.n_active),
            "n_constraints": int(self.n_constraints),
            "iterations": int(self.iterations),
            "wall_time_s": _num(self.wall_time_s),
            "margin": _num(self.margin),
            "message": self.message,
            "certificate": None if self.certificate is None else self.certificate.to_dict(),
            "info": _jsonable(self.info),
        }


def _num(x) -> float | None:
    """A float for JSON; non-finite values become None (JSON has no inf/nan)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _num(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)
