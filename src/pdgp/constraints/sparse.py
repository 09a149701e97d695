"""The constrained ERM of a sparse (inducing-point) model as a `Problem` the SDP solves unchanged.

The sparse objective over the inducing coefficients w (P,) (see :mod:`pdgp.gp.sparse`) is

    J_s(w) = (y − K_XZ w)ᵀ Σ⁻¹ (y − K_XZ w) + wᵀ K_ZZ w = wᵀ H w − 2 bᵀw + c = ‖R w − r‖² + ρ²,
    H = K_ZZ + K_ZX Σ⁻¹ K_XZ = RᵀR,  b = K_ZX Σ⁻¹ y = Rᵀr,  c = yᵀ Σ⁻¹ y = ‖r‖² + ρ²,

subject to M̂(q_r)(w) ⪰ εI. The sparse posterior gives the square root (R, r, ρ²) from its whitened
statistics and never forms H (accumulated, it is numerically indefinite on the Panda,
docs/sparse.md), so everything here starts from the root: with R = U diag(s) Vᵀ (SVD), H = V diag(λ) Vᵀ with λ = s² and β = Vᵀb = s ∘ (Uᵀr), both
accurate where forming H would round its small eigenvalues away.

`Problem` (and the solvers, which read its ``gram``, ``targets`` and ``noise``) is written for the
exact form J(α) = (ỹ − Kα)ᵀ D⁻¹ (ỹ − Kα) + αᵀKα, whose quadratic form is K D⁻¹ K + K and linear
term K D⁻¹ ỹ. Every J_s is such a J, *identically in w*: with one scalar noise d > 0, take

    K = V diag(k) Vᵀ,  k_i = 2λ_i / (1 + √(1 + 4λ_i/d))   (so k_i²/d + k_i = λ_i: K D⁻¹K + K = H),
    ỹ = d K⁺ b                                               (so K D⁻¹ ỹ = b),

and d the root of d·Σ_i β_i²/k_i² = c (so ỹᵀD⁻¹ỹ = c). The left side grows from bᵀH⁺b = ‖U_kᵀr‖²
(d → 0) to ∞, and c − bᵀH⁺b = ρ² + ‖r − U_k U_kᵀ r‖² = min J_s ≥ 0, so the root exists (a J_s that
interpolates, min J_s = 0 to round-off, takes the smallest d of the search). Directions with
s_i ≤ RANGE_RTOL·max(P, 10)·s_max are R's numerical null space (w there changes no prediction) and
are dropped. Then J(α) = J_s(α) for every α, the maps are the sparse model's M̂ maps on Z, and
`solve_sdp` — whitening, constraint generation, certificates — and adaptive placement run as for
an exact model. The objective the results report is J_s itself (``objective_note``).
"""

from __future__ import annotations

import numpy as np
import scipy.optimize

from pdgp.constraints.problem import DEFAULT_MARGIN, RANGE_RTOL, Problem, make_problem
from pdgp.errors import PdgpError

#: how results label the objective of a sparse problem
SPARSE_OBJECTIVE = "sparse: (y - K_XZ w)^T S^-1 (y - K_XZ w) + w^T K_ZZ w"


def exact_form(root, root_rhs, residual):
    """(K (P, P), ỹ (P,), d, w*) with (ỹ − Kw)ᵀ(ỹ − Kw)/d + wᵀKw = ‖Rw − r‖² + ρ² for every w
    (module docstring): ``root`` R (P, P) with RᵀR = H (any square root: triangular from the
    sparse posterior, L_BᵀLᵀ, or any Cholesky factor's transpose), ``root_rhs`` r with Rᵀr = b,
    ``residual`` ρ² = c − bᵀH⁻¹b ≥ 0; w* = H⁺b, the unconstrained minimiser."""
    R = np.asarray(root, dtype=float)
    r = np.asarray(root_rhs, dtype=float)
    rho2 = float(residual)
    if R.ndim != 2 or R.shape[0] != R.shape[1] or r.shape != (R.shape[0],):
        raise PdgpError(f"root must be (P, P) and root_rhs (P,), got {R.shape} and {r.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(r)) and np.isfinite(rho2)):
        raise PdgpError("root, root_rhs and residual must be finite")
    if rho2 < 0:
        raise PdgpError(f"residual must be >= 0 (a sum of squares), got {rho2}")
    P = R.shape[0]
    U, s, Vt = np.linalg.svd(R)
    top = float(s[0]) if P else 0.0
    if not top > 0:
        raise PdgpError("the sparse problem's Hessian K_ZZ + K_ZX S^-1 K_XZ is zero")
    keep = s > RANGE_RTOL * max(P, 10) * top
    U, s, V = U[:, keep], s[keep], Vt[keep].T
    u = U.T @ r
    lam, beta = s * s, s * u
    w_star = V @ (u / s)
    c = rho2 + float(r @ r)
    floor = float(u @ u)  # the d → 0 limit of the left side, bᵀH⁺b
    gap_min = rho2 + float(np.sum((r - U @ u) ** 2))  # c − floor without cancellation

    def k_of(d):
        return 2.0 * lam / (1.0 + np.sqrt(1.0 + 4.0 * lam / d))

    def gap(log_d):
        d = np.exp(log_d)
        return np.log(d * np.sum((beta / k_of(d)) ** 2)) - np.log(c)

    lam_top = top * top
    lo, hi = np.log(lam_top) - 80.0, np.log(lam_top) + 10.0
    if not (gap_min > 0 and c > floor and gap(lo) < 0):
        d = np.exp(lo)  # J_s interpolates (min J_s ≈ 0): the smallest d of the search
    else:
        while gap(hi) < 0:
            hi += 20.0
        d = float(np.exp(scipy.optimize.brentq(gap, lo, hi, xtol=1e-14, rtol=1e-14)))
    k = k_of(d)
    K = (V * k) @ V.T
    y_tilde = V @ (d * beta / k)
    return 0.5 * (K + K.T), y_tilde, d, w_star


def sparse_problem(root, root_rhs, residual, maps, margin: float = DEFAULT_MARGIN, w_star=None) -> Problem:
    """The sparse constrained problem as a `Problem` (module docstring), from the square root of
    :class:`pdgp.gp.sparse.SparsePosterior` (``stats.R``, ``stats.r``, ``stats.rho2``): ``maps``
    (N_c, n, n, P) the M̂ maps on Z, ``w_star`` the unconstrained w (default H⁺b). Solve with
    `solve_sdp` / `solve_adaptive`; ``problem.with_maps`` keeps the form and its whitening."""
    K, y_tilde, d, w_default = exact_form(root, root_rhs, residual)
    w0 = w_default if w_star is None else np.asarray(w_star, dtype=float)
    return make_problem(K, y_tilde, d, maps, margin, alpha_star=w0, objective_note=SPARSE_OBJECTIVE)


def sparse_problem_from_posterior(post, maps, margin: float = DEFAULT_MARGIN) -> Problem:
    """:func:`sparse_problem` of a :class:`pdgp.gp.sparse.SparsePosterior` (its w as w*)."""
    st = post.stats
    return sparse_problem(np.asarray(st.R), np.asarray(st.r), float(st.rho2), maps, margin,
                          w_star=np.asarray(post.w))
