"""An independent solve of a constrained-learning problem: the whole SDP handed to Clarabel at once.

Nothing of pdgp's SDP route is used (no whitening, working set, subspaces or certificate code):
from the problem's raw arrays K, y, d, A and ε,

    min_α  αᵀ H α − 2 bᵀ α + yᵀD⁻¹y,   H = K D⁻¹ K + K,  b = K D⁻¹ y,
    s.t.   svec(A_r α − ε I) ∈ S₊ⁿ    for every block r,

which is J(α) of `pdgp.constraints.problem` expanded. Clarabel's PSD triangle cone takes the upper
triangle column by column with off-diagonal entries scaled by √2.
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse

#: Clarabel's stopping tolerances for the reference, its defaults (1e-9 and 1e-10 end "AlmostSolved" on
#: the hard fixture): the reference's own duality gap, measured, enters the comparison's tolerance.
REFERENCE_TOL = 1e-8


@dataclass(frozen=True)
class ReferenceSolve:
    status: str  # Clarabel's status, e.g. "Solved", "PrimalInfeasible"
    alpha: np.ndarray
    primal: float  # J at Clarabel's α, noise-whitened units
    dual: float  # Clarabel's dual objective (a lower bound on J up to its tolerances), same units
    trace_multipliers: float  # Σ_r tr Λ_r: dJ*/dε, the price of a violation of the margin


def _svec_index(n: int):
    rows, cols = np.triu_indices(n)
    order = np.lexsort((rows, cols))  # column by column, upper triangle
    rows, cols = rows[order], cols[order]
    weight = np.where(rows == cols, 1.0, np.sqrt(2.0))
    return rows, cols, weight


def reference_solve(problem) -> ReferenceSolve:
    k, y, d = problem.gram, problem.targets, problem.noise
    maps, eps = problem.maps, problem.margin
    n_blocks, n = maps.shape[0], maps.shape[1]
    h = k @ (k / d[:, None]) + k
    h = 0.5 * (h + h.T)
    b = k @ (y / d)
    rows, cols, weight = _svec_index(n)
    a = -(weight[None, :, None] * maps[:, rows, cols, :]).reshape(-1, k.shape[0])
    rhs = np.tile(-weight * eps * (rows == cols), n_blocks)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = REFERENCE_TOL
    settings.max_iter = 500
    solver = clarabel.DefaultSolver(scipy.sparse.csc_matrix(np.triu(2.0 * h)), -2.0 * b, scipy.sparse.csc_matrix(a),
                                    rhs, [clarabel.PSDTriangleConeT(n)] * n_blocks, settings)
    sol = solver.solve()
    alpha = np.asarray(sol.x, dtype=float)
    const = float(y @ (y / d))
    status = str(sol.status)
    if status not in ("Solved", "AlmostSolved"):
        return ReferenceSolve(status, alpha, np.nan, np.nan, np.nan)
    r = y - k @ alpha
    primal = float(r @ (r / d) + alpha @ (k @ alpha))
    z = np.asarray(sol.z, dtype=float).reshape(n_blocks, -1)
    trace = float(np.sum(z[:, rows == cols]))
    return ReferenceSolve(status, alpha, primal, float(sol.obj_val_dual) + const, trace)
