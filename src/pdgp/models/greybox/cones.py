"""The grey box's physically consistent parameter set as conic constraints, and its Clarabel solve.

Shared by the two solves of the grey box: the consistent MAP of the parametric part
(:func:`pdgp.models.greybox.parametric.consistent_map`) and the joint solve of the LIP residual
(:func:`pdgp.models.greybox.lip_residual.solve_joint`). Both constrain θ = [π (10 L), φ (n_f)] written as
θ = θ_ref + s∘x in scaled variables x:

* every link's pseudo-inertia in its own mass and length units, D_i J_i(π_i) D_i ⪰ margin·I
  (:func:`scaled_pseudo_inertia`, a 4 × 4 PSD cone per link; Wensing, Kim, Slotine RA-L 2017),
* φ ≥ 0 (one non-negative cone),

and both whiten their quadratic objective by its Cholesky factor before Clarabel sees it
(:func:`solve_whitened`). svec is Clarabel's (:func:`pdgp.constraints._linalg.svec`: the upper
triangle column by column, off-diagonal entries times √2). This module sits below both solves
and imports neither.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from pdgp.constraints._linalg import svec
from pdgp.physics.rigid_body import N_LINK_PARAMETERS, pseudo_inertia

#: Clarabel's iteration limit in both grey-box solves
MAX_ITER = 500


def link_scaling(link_mass, link_length) -> np.ndarray:
    """d (L, 4) with D_i = diag(d_i) = diag(1/ℓ_i, 1/ℓ_i, 1/ℓ_i, 1)/√m_i (see :func:`scaled_pseudo_inertia`)."""
    link_length = np.asarray(link_length, dtype=np.float64)
    d = np.stack([np.ones_like(link_length) / link_length] * 3 + [np.ones_like(link_length)], axis=1)
    return d / np.sqrt(np.asarray(link_mass, dtype=np.float64))[:, None]


def svec_map(d=None) -> np.ndarray:
    """S (10, 10) with svec(D J(π_i) D) = S π_i, D = diag(d); d defaults to ones (D = I)."""
    d = np.ones(4) if d is None else np.asarray(d)
    J = pseudo_inertia(np.eye(N_LINK_PARAMETERS)) * np.outer(d, d)  # (10, 4, 4): D J D of each unit vector
    return svec(J).T


def scaled_pseudo_inertia(pi, link_mass, link_length) -> np.ndarray:
    """D_i J_i(π_i) D_i (L, 4, 4) with D_i = diag(1/ℓ_i, 1/ℓ_i, 1/ℓ_i, 1)/√m_i: the pseudo-inertia in
    the link's own mass and length units (dimensionless, O(1) for a real link; a congruence, so
    D J D ⪰ 0 ⇔ J ⪰ 0). The LMIs are imposed on it: D_i J_i D_i ⪰ margin·I."""
    d = link_scaling(link_mass, link_length)
    return pseudo_inertia(np.asarray(pi).reshape(-1, N_LINK_PARAMETERS)) * d[:, :, None] * d[:, None, :]


def link_scales(pi0) -> tuple[np.ndarray, np.ndarray]:
    """Per-link mass m_s (L,) and length ℓ (L,) scales of nominal parameters π₀ (L·10,).

    m_s = m₀ and ℓ = sqrt(tr Σ₀ / m₀) = sqrt(½ tr I₀ / m₀) where these are positive; a link where
    either is not (an inconsistent π₀) takes the mean over the others (1 kg, 0.1 m if none is)."""
    pi0 = np.asarray(pi0, dtype=np.float64).reshape(-1, N_LINK_PARAMETERS)
    m = pi0[:, 0]
    half_trace = 0.5 * (pi0[:, 4] + pi0[:, 6] + pi0[:, 9])
    ok_m = m > 0
    m_s = np.where(ok_m, m, m[ok_m].mean() if ok_m.any() else 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ell = np.sqrt(np.where(ok_m & (half_trace > 0), half_trace / m_s, np.nan))
    ok_l = np.isfinite(ell) & (ell > 0)
    ell = np.where(ok_l, ell, ell[ok_l].mean() if ok_l.any() else 0.1)
    return m_s, ell


def parameter_cones(theta_ref, s, n_friction: int, link_mass, link_length, margin: float, n_vars: int):
    """(rows, rhs, cones) of the parameter constraints in the scaled variables x (the first p =
    len(s) of ``n_vars``; θ = θ_ref + s∘x): the friction cone φ ≥ 0 first (when n_friction), then
    one 4 × 4 PSD cone per link, D_i J_i(π_i) D_i − margin·I ⪰ 0, each as Clarabel's
    ``b − A x ∈ cone``."""
    import clarabel

    p = s.size
    rows, rhs, cones = [], [], []
    if n_friction:
        Af = np.zeros((n_friction, n_vars))
        Af[:, p - n_friction:p] = -np.diag(s[p - n_friction:])
        rows.append(Af)
        rhs.append(theta_ref[p - n_friction:p])
        cones.append(clarabel.NonnegativeConeT(n_friction))
    for i in range(len(link_mass)):
        ell = float(link_length[i])
        S = svec_map(np.array([1 / ell, 1 / ell, 1 / ell, 1.0]) / np.sqrt(float(link_mass[i])))
        sl = slice(10 * i, 10 * (i + 1))
        Ai = np.zeros((10, n_vars))
        Ai[:, sl] = -S * s[sl][None, :]
        rows.append(Ai)
        rhs.append(S @ theta_ref[sl] - margin * svec(np.eye(4)))
        cones.append(clarabel.PSDTriangleConeT(4))
    return rows, rhs, cones


def solve_whitened(H, b, A, rhs, cones, tol: float):
    """min ½ vᵀHv + bᵀv s.t. rhs − A v ∈ cones, by Clarabel on the whitened problem: H = C Cᵀ,
    w = Cᵀv, so the objective is ½|w|² + (C⁻¹b)ᵀw (H's condition, up to 1e9 where the data pin
    some directions and only the prior others, stalled Clarabel on the raw form). Returns
    (v, solution): v = C⁻ᵀw (zeros where Clarabel gave no finite point) and Clarabel's solution."""
    import clarabel

    k = H.shape[0]
    C = np.linalg.cholesky(H)
    Aw = scipy.linalg.solve_triangular(C, A.T, lower=True).T  # A C⁻ᵀ
    qw = np.zeros(k) if b is None else scipy.linalg.solve_triangular(C, b, lower=True)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    settings.max_iter = MAX_ITER
    solver = clarabel.DefaultSolver(sp.identity(k, format="csc"), qw, sp.csc_matrix(Aw), rhs, cones, settings)
    sol = solver.solve()
    w = np.asarray(sol.x) if sol.x is not None and len(sol.x) == k else np.zeros(k)
    if not np.all(np.isfinite(w)):
        w = np.zeros(k)
    return scipy.linalg.solve_triangular(C.T, w, lower=False), sol


def clarabel_status(sol) -> str:
    """Clarabel's status name ("Solved", "AlmostSolved", "PrimalInfeasible", ...)."""
    return str(sol.status).split(".")[-1]


__all__ = ["link_scales", "link_scaling", "parameter_cones", "scaled_pseudo_inertia", "solve_whitened", "svec_map"]
