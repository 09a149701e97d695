"""The grey box's parametric part: prior widths, the linear-Gaussian evidence and the
physically consistent MAP (the pseudo-inertia LMIs and φ ≥ 0, solved by Clarabel).

See :mod:`pdgp.models.greybox` for the model; the cones are :mod:`pdgp.models.greybox.cones`.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pdgp.errors import PdgpError
from pdgp.models.greybox.cones import (
    clarabel_status,
    link_scales,
    parameter_cones,
    solve_whitened,
)
from pdgp.physics.rigid_body import (
    N_LINK_PARAMETERS,
)

#: D_i J_i(π̂) D_i ⪰ PSEUDO_INERTIA_MARGIN · I (scaled_pseudo_inertia; the true Panda's smallest λ is about 2e-5)
PSEUDO_INERTIA_MARGIN = 1e-7
#: the smoothing velocities (rad/s) of the Coulomb feature tanh(q̇ / v_s) the evidence chooses from
COULOMB_VELOCITY_GRID = (0.02, 0.05, 0.1, 0.2, 0.4)
#: bounds of the learned relative prior widths w, w_f
WIDTH_BOUNDS = (1e-4, 10.0)


def parameter_scales(pi0) -> np.ndarray:
    """Unit-width prior stds (L·10,) of inertial parameters: per link [m_s, m_s ℓ (3), m_s ℓ² (6)]
    (see the module docstring); times the relative width w gives s_π."""
    m_s, ell = link_scales(pi0)
    per = np.stack([m_s] + [m_s * ell] * 3 + [m_s * ell**2] * 6, axis=1)
    return per.reshape(-1)


def log_evidence(G, c, rr, n_rows, prior_std, noise_std) -> float:
    """log N(y; A θ₀, A S Aᵀ + D) from per-joint sufficient statistics.

    G (n, p, p) = A_jᵀ A_j, c (n, p) = A_jᵀ r_j, rr (n,) = r_jᵀ r_j with r = y − A θ₀, n_rows the
    samples per joint, S = diag(prior_std²), D = diag(σ_j² per joint block). With
    H = S⁻¹ + Σ_j σ_j⁻² G_j and b = Σ_j σ_j⁻² c_j (Woodbury and the determinant lemma):
    −2 log p = Σ_j rr_j/σ_j² − bᵀH⁻¹b + log det H + log det S + n_rows Σ_j log σ_j² + N log 2π."""
    w = 1.0 / np.asarray(noise_std) ** 2
    s2 = np.asarray(prior_std) ** 2
    H = np.einsum("j,jab->ab", w, G) + np.diag(1.0 / s2)
    b = w @ c
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return -np.inf
    z = np.linalg.solve(L, b)
    val = (w @ rr - z @ z + 2.0 * np.log(np.diag(L)).sum() + np.log(s2).sum()
           + n_rows * np.log(1.0 / w).sum() + n_rows * len(w) * np.log(2.0 * np.pi))
    return float(-0.5 * val)


def consistent_map(H, g, prior_std, n_friction: int, link_mass, link_length, margin: float,
                   tol: float = 1e-8) -> dict:
    """min ½ θᵀHθ − gᵀθ s.t. D_i J_i(π_i) D_i ⪰ margin·I for every link i (see
    :func:`scaled_pseudo_inertia`; link scales link_mass, link_length (L,)), θ_friction ≥ 0, by Clarabel.

    θ = [π (10 L), φ (n_friction)]; solved in x = (θ − θ_u) / prior_std, θ_u = H⁻¹g the
    unconstrained minimiser (well scaled, and exactly θ_u when no constraint binds). Returns {"theta", "status",
    "iterations", "solve_time_s", "objective"}; raises PdgpError unless Clarabel ends Solved or
    AlmostSolved."""
    s = np.asarray(prior_std, dtype=np.float64)
    p = s.size
    H = 0.5 * (np.asarray(H) + np.asarray(H).T)
    theta_u = np.linalg.solve(H, np.asarray(g))
    # x = (θ − θ_u) / s: the objective is ½ xᵀ P x + const, and x = 0 when no constraint binds
    P = s[:, None] * H * s[None, :]
    rows, rhs, cones = parameter_cones(theta_u, s, n_friction, link_mass, link_length, margin, p)
    x, sol = solve_whitened(P, None, np.vstack(rows), np.concatenate(rhs), cones, tol)
    status = clarabel_status(sol)
    if status not in ("Solved", "AlmostSolved"):
        raise PdgpError(f"the physically consistent parameter estimate did not solve: clarabel status {status}")
    return {"theta": theta_u + s * x, "status": status, "iterations": int(sol.iterations),
            "solve_time_s": float(sol.solve_time), "objective": float(sol.obj_val)}


def _model_with(base, pi):
    model = base.copy()
    for i in range(1, model.njoints):
        model.inertias[i] = pin.Inertia.FromDynamicParameters(pi[N_LINK_PARAMETERS * (i - 1):N_LINK_PARAMETERS * i])
    return model, model.createData()


__all__ = ["COULOMB_VELOCITY_GRID", "PSEUDO_INERTIA_MARGIN", "consistent_map", "log_evidence", "parameter_scales"]
